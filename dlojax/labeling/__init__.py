"""PCLG labeling: order unordered marker detections along the cable.

One frame at a time (:func:`label_frame`), batched at the public edge (:func:`label`: the
walks of many frames vmapped together, in chunks of :func:`chunk_frames`), a batch cut
over the CPU's cores (:mod:`dlojax.parallel`). For every start (the most end-like
detections, :data:`DEFAULT_STARTS` of them, or all) a beam of the K best partial chains
walks ``N - 1`` steps under ``lax.scan`` (K = 1: one greedy walk for each of the
``FIRST_STEPS`` best first steps, a choice no tangent informs); each step scores every
detection with the PCC field (:mod:`dlojax.field`) given a local tangent, may skip over
hidden markers, or stops. A chain's score is

    sum over steps [field log-likelihood - w theta^2]
        - occlusion penalty * (hidden markers) - outlier penalty * (detections left out),

(the hidden markers charged as soon as a step skips them or the chain stops, so that
partial chains compare fairly in the beam) and the chain of highest score wins; among
chains within ``tie_margin`` nats of the best the least bending one (smallest sum of
theta^2) is taken. Detections off the chain get label -1; hidden markers get order -1.

The pieces, one module each:

- :mod:`~dlojax.labeling.options`: :class:`LabelOptions`, the static choices (beam,
  tangent rule, starts, early exit, merges, wide search) and their defaults;
- :mod:`~dlojax.labeling.walk`: one start's walk, its state, first step and step;
  :mod:`~dlojax.labeling.scorer`: the candidate scorer a step calls (gains, skips,
  merges under the tangent rules); :mod:`~dlojax.labeling.carry`: the state a walk
  step reads and writes (:class:`~dlojax.labeling.carry.WalkState`), packed between
  steps;
- :mod:`~dlojax.labeling.starts`: how end-like each detection is, which starts are
  walked, in which groups (:class:`~dlojax.labeling.starts.Plan`);
- :mod:`~dlojax.labeling.placement`: the anchor's fit, orientation and placement of a
  chain along the slots, the last skip judged again;
- :mod:`~dlojax.labeling.search`: a group of walks scored and placed, the choice among
  all the chains of a frame, its confidence;
- :mod:`~dlojax.labeling.doubt`: the checks that put a chain in doubt, the judgement;
- :mod:`~dlojax.labeling.frame`: one frame (:func:`label_frame`), the early exit's loop
  over groups; :mod:`~dlojax.labeling.batch`: the batched core, a queue of (frame, group)
  walks in vmapped chunks, the wide search of frames in doubt;
  :mod:`~dlojax.labeling.wide`: that search compiled apart for concrete batches;
- :mod:`~dlojax.labeling.api`: :func:`label` and its input checks.

A frame's labels do not depend on the other frames of its batch.
"""

from dlojax.labeling.api import check_inputs, label
from dlojax.labeling.arrays import fast_arccos, sanitize
from dlojax.labeling.batch import chunk_frames, label_batch, trace_count
from dlojax.labeling.doubt import (CONFIDENT, TURN_DOUBT, ChainChecks, chain_checks,
                                   chain_doubt, frame_in_doubt, judged)
from dlojax.labeling.frame import label_frame
from dlojax.labeling.options import (DEFAULT_OPTIONS, DEFAULT_STARTS, DEFAULT_TANGENT,
                                     EARLY_STARTS, FIRST_STEPS, TANGENTS, WIDE_BEAM,
                                     WIDE_BEAM_ANCHORED, WIDE_STARTS_ANCHORED, LabelOptions,
                                     wide_search)
from dlojax.labeling.placement import last_skip
from dlojax.labeling.search import chain_confidence
from dlojax.labeling.starts import END_NEIGHBOURS, end_scores

__all__ = [
    "CONFIDENT", "DEFAULT_OPTIONS", "DEFAULT_STARTS", "DEFAULT_TANGENT", "EARLY_STARTS",
    "END_NEIGHBOURS", "FIRST_STEPS", "TANGENTS", "TURN_DOUBT", "WIDE_BEAM",
    "WIDE_BEAM_ANCHORED", "WIDE_STARTS_ANCHORED", "ChainChecks", "LabelOptions",
    "chain_checks", "chain_confidence", "chain_doubt", "check_inputs", "chunk_frames",
    "end_scores", "fast_arccos", "frame_in_doubt", "judged", "label", "label_batch",
    "label_frame", "last_skip", "sanitize", "trace_count", "wide_search",
]
