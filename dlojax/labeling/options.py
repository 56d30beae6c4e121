"""The labeling's structural choices (:class:`LabelOptions`) and their defaults."""

from __future__ import annotations

import dataclasses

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
with from each of its ``n_starts`` starts (see :func:`dlojax.labeling.chain_doubt`)."""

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


@dataclasses.dataclass(frozen=True)
class LabelOptions:
    """The labeling's structural choices: static (each set of options compiles its own
    program) and hashable, so that a jitted function may take it as a static argument.
    Built with ``LabelOptions(beam=4)`` or ``opts.replace(merges=False)``; each checks
    its fields (ValueError where one is out of range) and keeps plain Python values.
    The defaults are the labeling's own.

    Attributes:
        beam: K, partial chains kept per start and step (1 = the paper's greedy walk).
        max_skip: largest step in slots; a step skips up to ``max_skip - 1`` hidden
            markers. None (default): any step along the cable, so a burst of any length
            is bridged (a limit of 8 slots broke the chain or shifted its far part in
            some frames of simulated 32-marker cables, where a hand-sized occlusion hides
            8 or more markers in a row).
        tangent: ``"either"`` (the default, :data:`DEFAULT_TANGENT`: each candidate
            judged by the best of the two that follow and a kink at the current marker,
            :func:`dlojax.field.kink_gain`: the curvature continues, or it changes
            there), ``"circle"`` (circle through the last three points: about half the
            time, and loses loops whose curvature changes at the markers), ``"chord"``
            (cone of the last chord) or ``"reflect"`` (the paper's reflection rule).
        n_starts: walks from that many of the most end-like detections (see
            :func:`dlojax.labeling.end_scores`; with an anchor the detection nearest it
            is always one); None walks from every detection. The default,
            :data:`DEFAULT_STARTS`.
        early_exit: walk first from the :data:`EARLY_STARTS` most end-like starts
            (greedy walks, ``beam=1``, their best first steps); when each finds the same
            chain, one with no marker hidden, it was found from both of its ends and the
            other starts are skipped (a clean frame then costs 2 walks instead of 20);
            where the two disagree, a walk back from the far end of the better chain can
            still settle it. Otherwise every start is walked, in groups, and the choice
            is as with False (which walks them all at once: faster on frames with hidden
            markers or loops).
        merges: walk the two most end-like starts again reading each candidate also as
            a line-of-sight merge of two neighbouring markers (see
            :mod:`dlojax.labeling.scorer`); False for a tracker that never merges
            (faster: the merge walks are skipped).
        wide_beam: where the walk is greedy (``beam=1``), each frame whose chain is in
            doubt (:func:`dlojax.labeling.chain_doubt`: a detection left out that could
            fill a hidden slot, a span longer than its arc, a sharp turn, no chain) is
            labelled again by a beam of this many chains a start over whole chains, and
            the likelier chain is kept; 0 turns it off. None (default): with an anchor,
            :data:`WIDE_BEAM_ANCHORED` chains from the :data:`WIDE_STARTS_ANCHORED` most
            end-like detections, without one :data:`WIDE_BEAM` from each of the
            ``n_starts`` (see :func:`wide_search`).
    """

    beam: int = 1
    max_skip: int | None = None
    tangent: str = DEFAULT_TANGENT
    n_starts: int | None = DEFAULT_STARTS
    early_exit: bool = True
    merges: bool = True
    wide_beam: int | None = None

    def __post_init__(self):
        if self.tangent not in TANGENTS:
            raise ValueError(f"tangent must be one of {TANGENTS}, got {self.tangent!r}")
        if int(self.beam) < 1:
            raise ValueError(f"beam must be >= 1, got {self.beam}")
        for name, low in (("wide_beam", 0), ("max_skip", 1), ("n_starts", 1)):
            value = getattr(self, name)
            if value is not None and int(value) < low:
                raise ValueError(f"{name} must be >= {low} or None, got {value}")
        # plain values, so that equal options hash alike (numpy ints, bools of any kind)
        for name, kind in (("beam", int), ("tangent", str), ("early_exit", bool),
                           ("merges", bool)):
            object.__setattr__(self, name, kind(getattr(self, name)))
        for name in ("max_skip", "n_starts", "wide_beam"):
            value = getattr(self, name)
            object.__setattr__(self, name, None if value is None else int(value))

    def replace(self, **changes) -> LabelOptions:
        """These options with some fields changed (checked as a new one)."""
        return dataclasses.replace(self, **changes)

    def wide(self, has_anchor: bool) -> tuple[int, int | None]:
        """``(K, starts)`` of the wide search of these options (:func:`wide_search`); K is
        0 (none) where the walk is not greedy."""
        k, starts = wide_search(self.wide_beam, self.n_starts, has_anchor)
        return (k if self.beam == 1 else 0), starts


DEFAULT_OPTIONS = LabelOptions()
"""The labeling's defaults, :class:`LabelOptions` ``()``."""
