"""The labeling's structural choices and their defaults."""

from __future__ import annotations

TANGENTS = ("circle", "chord", "reflect", "either")

DEFAULT_TANGENT = "either"
"""The tangent rule by default: each candidate judged by the better of the curvature
continuing through the current marker and the curvature changing at it (``"either"``),
or a kink there (the tangent free, one slot on: :func:`dlojax.field.kink_gain`), which
holds on smooth cables and on cables whose curvature changes at the markers (loops on a
table, stiff cables, tape), where ``"circle"`` alone loses loops (measured on simulated
cables of each of these kinds)."""

# First steps kept per start by the greedy walk (K = 1): the first step has no tangent,
# so the nearest detection on the locus may be a neighbouring turn of a loop; the true
# second marker is then nearly always the runner-up.
FIRST_STEPS = 2

DEFAULT_STARTS = 8
"""Walks per frame by default. A chain has two ends; the rest of the starts are for what
looks like an end without being one (a ghost beside the cable, a merged detection, the
far side of a hidden burst). On simulated recordings of 8 to 32 markers, 8 starts label
nearly as many frames exactly as walks from every detection, at a fraction of their
cost on the longer chains."""

EARLY_STARTS = 2
"""Starts walked first with ``early_exit``: the two most end-like detections (with an
anchor, the one nearest it and the most end-like other)."""


WIDE_BEAM = 4
"""K of the wide search without an anchor: the beam a frame in doubt is labelled again
with from each of its ``n_starts`` starts (see :func:`chain_doubt`)."""

WIDE_BEAM_ANCHORED = 32
"""K of the wide search where an anchor is given: slot 0 lies at the anchor, so the beam
starts from the :data:`WIDE_STARTS_ANCHORED` most end-like detections only (the one
nearest the anchor among them) and keeps this many chains (a loop's crossing or a tight
turn leaves the true chain behind partial chains that look likelier for some steps; on
simulated looped cables a wider beam from two starts found it more often than a narrow
one from every start, for as many walks)."""

WIDE_STARTS_ANCHORED = 2
"""Starts of the wide search where an anchor is given (see :data:`WIDE_BEAM_ANCHORED`)."""


def wide_search(wide_beam, n_starts, has_anchor):
    """``(K, starts)`` of the wide search: ``wide_beam`` None is the default
    (:data:`WIDE_BEAM_ANCHORED` chains from :data:`WIDE_STARTS_ANCHORED` starts with an
    anchor, :data:`WIDE_BEAM` from each of ``n_starts`` without); an int K walks K from
    each of ``n_starts``; K = 0: no wide search."""
    if wide_beam is not None:
        return int(wide_beam), n_starts
    if not has_anchor:
        return WIDE_BEAM, n_starts
    starts = WIDE_STARTS_ANCHORED if n_starts is None else min(WIDE_STARTS_ANCHORED, n_starts)
    return WIDE_BEAM_ANCHORED, starts
