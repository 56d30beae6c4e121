"""Say when the cable is not what the user said: the spacing, the marker count and a fixed
end, against the recording.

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

__all__ = ["seen_markers", "gap_ratios", "GapFinding", "SpacingCheck", "MarkerCountCheck",
           "FixedEndCheck", "SlotJumpCheck"]

_EDGES = np.linspace(0.0, 2.0, 801)  # chord / spacing, bins of 0.25 %


def seen_markers(points, order) -> np.ndarray:
    """(B, N, 3) the detection of each slot, metres, NaN where the slot is hidden.

    Args:
        points: (B, M, 3) detections (NaN rows empty); order: (B, N) int, row of each
            slot (-1 hidden).
    """
    pts = np.asarray(points, float)
    order = np.asarray(order)
    at = np.take_along_axis(pts, np.clip(order, 0, None)[..., None], axis=1)
    return np.where((order >= 0)[..., None], at, np.nan)


def gap_ratios(points, order, spacing):
    """Chord over spacing of every gap, (B, N - 1), NaN where either marker is hidden.

    Args:
        points: (B, M, 3) detections, metres (NaN rows empty).
        order: (B, N) int, row of each slot (-1 hidden).
        spacing: scalar or (N - 1,) arc length of each gap, metres.
    """
    chord = np.linalg.norm(np.diff(seen_markers(points, order), axis=1), axis=-1)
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


def _end_markers(points, order):
    """(B, 2, 3) the markers of slot 0 and slot N-1 (NaN where hidden), and (B, 2, 3) the
    seen marker next to each end (NaN where none), metres."""
    at = seen_markers(points, order)
    return at[:, [0, -1]], at[:, [1, -2]]


class MarkerCountCheck:
    """Whether the cable has more markers than the labeler was told.

    With N given for a cable of N + 1 markers, a frame that shows all of them is labelled
    with one end marker left out: a detection outside the chain about one spacing beyond
    an end of it, continuing the cable. A stray reflection sits there now and then; a
    marker the labeler was not told of, in every frame that shows it. Counted over the
    labelled frames whose end markers were seen.

    Args:
        spacing: scalar or (N - 1,) metres.
        share: the share of judged frames that must show such a detection.
        min_frames: judged frames needed before anything is said.
    """

    def __init__(self, spacing, share: float = 0.2, min_frames: int = 20):
        self.gaps = np.atleast_1d(np.asarray(spacing, float))
        self.share, self.min_frames = float(share), int(min_frames)
        self.judged = self.beyond = 0

    def add(self, points, order, labels, ok) -> None:
        """Fold in a chunk: points (B, M, 3), order (B, N), labels (B, M), ok (B,)."""
        pts = np.asarray(points, float)
        ends, inner = _end_markers(pts, order)
        ok = np.asarray(ok, bool) & np.all(np.isfinite(ends), axis=(1, 2))
        left = (np.asarray(labels) < 0) & np.all(np.isfinite(pts), axis=-1)  # (B, M)
        gap = np.array([self.gaps[0], self.gaps[-1]])
        off = pts[:, None, :, :] - ends[:, :, None, :]  # (B, 2, M, 3): end to each row
        dist = np.linalg.norm(off, axis=-1)
        # beyond the end: away from its neighbour (where that one is seen)
        outward = np.einsum("bemk,bek->bem", off, ends - inner)
        outward = np.where(np.isnan(outward), 1.0, outward) > 0
        near = (dist > 0.5 * gap[None, :, None]) & (dist < 1.15 * gap[None, :, None])
        hit = np.any(near & outward & left[:, None, :], axis=(1, 2)) & ok
        self.judged += int(ok.sum())
        self.beyond += int(hit.sum())

    def message(self, n_markers: int) -> str | None:
        """The finding and the fix, or None where nothing points at another count."""
        if (self.judged < self.min_frames or self.beyond < self.share * self.judged
                or self.beyond < 10):
            return None
        return (f"in {self.beyond} of {self.judged} labelled frames "
                f"({100 * self.beyond / self.judged:.0f} %) a detection left out sits about "
                f"one spacing beyond an end of the chain: has the cable more than "
                f"{n_markers} markers? (--markers)")


class FixedEndCheck:
    """Whether one end of the cable stays put while the rest moves (a clamp), in a
    recording labelled without an anchor: an anchor there tells the ends apart in every
    frame, which no frame's shape alone can.

    Args:
        spacing: scalar or (N - 1,) metres.
        max_frames: end positions kept (every frame until then, then every other, ...).
    """

    def __init__(self, spacing, max_frames: int = 2000):
        self.gaps = np.atleast_1d(np.asarray(spacing, float))
        self.max_frames = int(max_frames)
        self.ends: list[np.ndarray] = []
        self.step, self.seen = 1, 0

    def add(self, points, order, ok) -> None:
        """Fold in a chunk: points (B, M, 3), order (B, N), ok (B,)."""
        ends, _ = _end_markers(points, order)
        keep = np.asarray(ok, bool) & np.all(np.isfinite(ends), axis=(1, 2))
        for e in ends[keep]:
            if self.seen % self.step == 0:
                self.ends.append(e)
            self.seen += 1
            if len(self.ends) >= 2 * self.max_frames:
                self.ends, self.step = self.ends[::2], self.step * 2

    def fixed_end(self, tol: float = 0.25, share: float = 0.9):
        """(3,) where one end stays within ``tol`` spacings in ``share`` of the frames
        while the other end moves by more than a spacing, else None."""
        if len(self.ends) < 20:
            return None
        e = np.asarray(self.ends)  # (F, 2, 3)
        s = float(np.mean(self.gaps))
        flat = e.reshape(-1, 3)
        cand = flat[np.linspace(0, len(flat) - 1, min(len(flat), 64)).astype(int)]
        d = np.linalg.norm(e[None] - cand[:, None, None], axis=-1)  # (C, F, 2)
        near = d.min(-1) <= tol * s
        best = int(np.argmax(near.mean(1)))
        if near[best].mean() < share:
            return None
        centre = np.median(flat[(np.linalg.norm(flat - cand[best], axis=-1) <= tol * s)], 0)
        far = np.where(d[best, :, :1] <= d[best, :, 1:], e[:, 1], e[:, 0])  # the other end
        if np.linalg.norm(far.std(0)) <= s:
            return None  # the whole cable still: nothing to swap
        return centre

    def message(self, to_units: float, units: str) -> str | None:
        c = self.fixed_end()
        if c is None:
            return None
        xyz = " ".join(f"{v / to_units:.4g}" for v in c)
        return (f"one end of the cable stays at ({xyz}) {units} in the labelled frames while "
                f"the rest moves, but no anchor was given: give --anchor {xyz} so that slot 0 "
                "is that end in every frame (the ends cannot be told apart otherwise)")


class SlotJumpCheck:
    """Whether the slots move to other markers from one frame to the next, in a recording
    labelled without an anchor: each frame's chain is read from whichever end its shape
    favours, and where an end marker is hidden nothing in the frame says which slot the
    first seen one is; a slot's label then means another marker from frame to frame.

    Consecutive labelled frames (across chunks too) are compared marker by marker: a
    frame jumps where its seen markers lie much closer to the previous frame's with the
    slots shifted (by up to two) or reversed than as they are.

    Args:
        share: the share of consecutive pairs that must jump before anything is said.
        min_pairs: pairs needed before anything is said.
    """

    def __init__(self, share: float = 0.05, min_pairs: int = 20):
        self.share, self.min_pairs = float(share), int(min_pairs)
        self.pairs = self.jumps = 0
        self._last = None  # (N, 3) the seen markers of the previous chunk's last frame

    def add(self, points, order, ok) -> None:
        """Fold in a chunk (consecutive frames): points (B, M, 3), order (B, N), ok (B,)."""
        at = seen_markers(points, order)
        at = np.where(np.asarray(ok, bool)[:, None, None], at, np.nan)
        if len(at) == 0:
            return
        first = self._last if self._last is not None else np.full(at.shape[1:], np.nan)
        prev = np.concatenate([first[None], at[:-1]])
        n = at.shape[1]

        def mean_dist(mapped):
            d = np.linalg.norm(at - mapped, axis=-1)  # (B, N), NaN where either hidden
            both = np.isfinite(d)
            with np.errstate(invalid="ignore"):
                return np.where(both.sum(1) >= 3, np.nansum(d, 1) / np.maximum(both.sum(1), 1),
                                np.nan)

        def shifted(a, k):
            out = np.full_like(a, np.nan)
            if k >= 0:
                out[:, k:] = a[:, : n - k]
            else:
                out[:, :k] = a[:, -k:]
            return out

        same = mean_dist(prev)
        other = np.stack([mean_dist(shifted(p, k)) for p in (prev, prev[:, ::-1])
                          for k in (-2, -1, 0, 1, 2) if (p is not prev or k != 0)])
        best = np.nanmin(np.where(np.isfinite(other), other, np.inf), axis=0)
        judged = np.isfinite(same)
        self.pairs += int(judged.sum())
        self.jumps += int((judged & (best < 0.5 * same)).sum())
        self._last = at[-1]

    def message(self, tracked: bool = False) -> str | None:
        """The finding and the fix (``tracked``: the labels came from tracking), or None."""
        if self.pairs < self.min_pairs or self.jumps < self.share * self.pairs:
            return None
        return (f"the slots move to other markers between {self.jumps} of {self.pairs} pairs "
                f"of consecutive labelled frames ({100 * self.jumps / self.pairs:.0f} %): "
                "without an anchor neither which end is slot 0 nor which slot a hidden end "
                "leaves out can be told; give --anchor X Y Z or --anchor-track (where the "
                "cable is held)" + ("" if tracked else ", or --track"))
