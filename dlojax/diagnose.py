"""Say when the cable is not what the user said: the spacing against the recording.

The labeler is given a nominal spacing; markers placed by hand sit some per cent off it,
steadily over a recording. :class:`SpacingCheck` gathers, over the labelled frames of a
recording (chunk by chunk, in bounded memory), the chord between every pair of
neighbouring seen markers against its gap's spacing, and reports the gaps whose chord
stays off:

    the chord of gap 9 (slots 9-10) is 13 % short of the spacing in 98 % of frames

A chord is never longer than its arc, and a bent cable's chords are a little shorter:
each gap is judged against the median ratio of all gaps (which holds the cable's typical
bending), and the recording as a whole against the spacing itself.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

__all__ = ["gap_ratios", "GapFinding", "SpacingCheck"]

_EDGES = np.linspace(0.0, 2.0, 801)  # chord / spacing, bins of 0.25 %


def gap_ratios(points, order, spacing):
    """Chord over spacing of every gap, (B, N - 1), NaN where either marker is hidden.

    Args:
        points: (B, M, 3) detections, metres (NaN rows empty).
        order: (B, N) int, row of each slot (-1 hidden).
        spacing: scalar or (N - 1,) arc length of each gap, metres.
    """
    pts = np.asarray(points, float)
    order = np.asarray(order)
    at = np.take_along_axis(pts, np.clip(order, 0, None)[..., None], axis=1)
    at = np.where((order >= 0)[..., None], at, np.nan)
    chord = np.linalg.norm(np.diff(at, axis=1), axis=-1)
    gaps = np.broadcast_to(np.asarray(spacing, float), chord.shape[-1:])
    return chord / gaps


class GapFinding(NamedTuple):
    """A gap whose chord disagrees with the spacing (``gap`` -1: the whole recording).

    Attributes:
        gap: k, the gap between slots k and k + 1; -1 for all gaps together.
        deviation: the median chord's relative deviation (negative: short).
        share: the share of the gap's frames off by more than the tolerance that way.
        frames: frames in which both of its markers were seen.
    """

    gap: int
    deviation: float
    share: float
    frames: int

    def describe(self) -> str:
        way = "short of" if self.deviation < 0 else "longer than"
        what = ("the chords of all gaps are" if self.gap < 0 else
                f"the chord of gap {self.gap} (slots {self.gap}-{self.gap + 1}) is")
        return (f"{what} {abs(self.deviation) * 100:.0f} % {way} the spacing in "
                f"{self.share * 100:.0f} % of frames")


class SpacingCheck:
    """Per-gap histograms of chord / spacing over a recording, and what they say.

    Args:
        n_markers: N.
        spacing: scalar or (N - 1,) metres, the spacing the labeler was given.
        tol: a relative deviation that counts (default 5 %: a chord 5 % short of its arc
            takes a turn of over 1 rad between two markers).
        share: the share of a gap's frames that must be off the same way.
        min_frames: frames a gap needs before it is judged.
    """

    def __init__(self, n_markers: int, spacing, tol: float = 0.05, share: float = 0.8,
                 min_frames: int = 20):
        self.spacing = spacing
        self.tol, self.share, self.min_frames = float(tol), float(share), int(min_frames)
        self.counts = np.zeros((int(n_markers) - 1, _EDGES.size - 1), np.int64)

    def add(self, points, order, ok=None) -> None:
        """Fold in a chunk: points (B, M, 3), order (B, N), ok (B,) bool (frames to use)."""
        r = gap_ratios(points, order, self.spacing)
        if ok is not None:
            r = np.where(np.asarray(ok, bool)[:, None], r, np.nan)
        idx = np.clip(np.searchsorted(_EDGES, r, side="right") - 1, 0, _EDGES.size - 2)
        for k in range(r.shape[1]):
            seen = np.isfinite(r[:, k])
            self.counts[k] += np.bincount(idx[seen, k], minlength=_EDGES.size - 1)

    @staticmethod
    def _median(counts):
        c = np.cumsum(counts)
        i = int(np.searchsorted(c, 0.5 * c[-1]))
        return 0.5 * (_EDGES[i] + _EDGES[i + 1])

    def _off(self, counts, ref):
        """(median deviation, share off that way) of a histogram against ``ref``."""
        dev = self._median(counts) / ref - 1.0
        mid = 0.5 * (_EDGES[1:] + _EDGES[:-1]) / ref - 1.0
        way = mid < -self.tol if dev < 0 else mid > self.tol
        return dev, float(counts[way].sum() / max(counts.sum(), 1))

    def findings(self) -> list[GapFinding]:
        """The recording's chords against the spacing, then each gap against the others."""
        total = self.counts.sum(0)
        if total.sum() < self.min_frames:
            return []
        out = []
        dev, share = self._off(total, 1.0)
        # all gaps together: only a chord longer than its arc says the spacing is short
        # for sure; a short one may be bending
        if dev > self.tol and share >= self.share:
            out.append(GapFinding(-1, dev, share, int(self.counts.sum(1).max())))
        ref = self._median(total)
        for k, counts in enumerate(self.counts):
            if counts.sum() < self.min_frames:
                continue
            dev, share = self._off(counts, ref)
            if abs(dev) > self.tol and share >= self.share:
                out.append(GapFinding(k, dev, share, int(counts.sum())))
        return out

    def messages(self) -> list[str]:
        """One line a finding, and the remedy, or nothing where the spec agrees."""
        found = self.findings()
        if not found:
            return []
        return [f.describe() for f in found] + [
            "the spacing given does not fit this cable: give --spacing one arc length per "
            "gap (N - 1 values), or fit the field to the recording with `dlojax fit`"]
