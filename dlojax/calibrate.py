"""Calibration from the recording alone: the arc length of every gap.

Markers taped by hand sit some per cent off the nominal spacing, and each gap stays off
by the same amount over a whole recording. Given labelled frames (the labeler's own, no
truth), each gap's arc length is read from the geometry around it: the circle through a
gap's two markers and a neighbour of either (slots k - 1, k, k + 1, and k, k + 1, k + 2)
holds the gap's arc,

    arc = chord * alpha / sin(alpha),

with ``alpha`` the angle that the chord subtends at the third point (an inscribed angle:
half the central one). A straight cable gives the chord itself, a bend the longer arc of
the circle, so the estimate does not mistake the cable's bending for a short gap, which a
chord alone would (a loop of radius 4 cm shortens the chords of 6 cm gaps by 9 %). The
median over the frames is robust to the frames the labeler got wrong.

Where the cable turns between two markers more than a circle can hold (a U-turn of a
serpentine between markers), the estimate is short, and it changes with the cable's
shape from frame to frame: only a gap whose estimates agree over the frames is given
their median, any other keeps the arc it had.
"""

from __future__ import annotations

import numpy as np

from dlojax.spec import DLOSpec

__all__ = ["gap_arcs", "calibrated_spec"]

MIN_FRAMES = 20
"""Frames a gap needs (with its markers and a neighbour seen) before it is calibrated;
a gap with fewer keeps the spec's arc."""

SPREAD = 0.05
"""Relative interquartile range of a gap's estimates over the frames up to which they
are taken to agree (see :func:`calibrated_spec`)."""


def _inscribed(a, b, c):
    """The angle at ``c`` (..., 3) subtended by chord ``a``-``b``, radians."""
    u, v = a - c, b - c
    nu, nv = np.linalg.norm(u, axis=-1), np.linalg.norm(v, axis=-1)
    cos = np.sum(u * v, -1) / np.maximum(nu * nv, 1e-300)
    return np.arccos(np.clip(cos, -1.0, 1.0))


def _arc_of_chord(chord, alpha):
    """``chord alpha / sin(alpha)``, the chord where ``alpha`` is ~0."""
    small = alpha < 1e-4
    s = np.where(small, 1.0, alpha) / np.where(small, 1.0, np.sin(alpha))
    return chord * np.where(small, 1.0 + alpha**2 / 6.0, s)


def gap_arcs(points, order):
    """Per frame, each gap's arc on the circles through its markers and a neighbour.

    Args:
        points: (B, M, 3) detections, metres, NaN rows empty.
        order: (B, N) int, the row of each slot (-1 hidden).

    Returns:
        (B, N - 1) arc lengths, metres: the mean of the estimates from the circle through
        slots k - 1, k, k + 1 and from the one through k, k + 1, k + 2 (either alone where
        the other's marker is hidden or off the chain's end); NaN where neither exists. A
        third point that lies further round than a half circle (alpha over pi / 2: a
        turn the circle cannot hold between markers) gives no estimate.
    """
    pts = np.asarray(points, float)
    order = np.asarray(order)
    if pts.ndim != 3 or pts.shape[-1] != 3 or order.ndim != 2 or order.shape[0] != pts.shape[0]:
        raise ValueError(f"points (B, M, 3) and order (B, N) expected, got {pts.shape} and "
                         f"{order.shape}")
    at = np.take_along_axis(pts, np.clip(order, 0, None)[..., None], axis=1)
    at = np.where((order >= 0)[..., None], at, np.nan)  # (B, N, 3)
    a, b = at[:, :-1], at[:, 1:]
    chord = np.linalg.norm(b - a, axis=-1)
    nan = np.full_like(at[:, :1], np.nan)
    before = np.concatenate([nan, at[:, :-2]], 1)  # slot k - 1 of gap k
    after = np.concatenate([at[:, 2:], nan], 1)  # slot k + 2
    est = []
    for third in (before, after):
        alpha = _inscribed(a, b, third)
        arc = _arc_of_chord(chord, alpha)
        est.append(np.where(np.isfinite(alpha) & (alpha <= np.pi / 2), arc, np.nan))
    est = np.stack(est)
    n_est = np.sum(np.isfinite(est), 0)
    total = np.nansum(est, 0)
    return np.where(n_est > 0, total / np.maximum(n_est, 1), np.nan)


def calibrated_spec(points, order, spec: DLOSpec, *, min_frames: int = MIN_FRAMES,
                    spread: float = SPREAD) -> DLOSpec:
    """``spec`` with one arc length per gap, read from labelled frames.

    A gap whose estimates (:func:`gap_arcs`) agree over the frames gets their median: the
    interquartile range within ``spread`` of the median, over at least ``min_frames``
    frames. Any other gap keeps the spec's arc: where the cable turns between two markers
    more than a circle through them can hold (a U-turn between markers), the estimates
    move with the cable's shape from frame to frame, while a gap taped off the spacing
    stays off by the same amount in every frame.

    Args:
        points: (B, M, 3) metres, NaN rows empty.
        order: (B, N) int, -1 hidden (frames not to use: all -1).
        spec: the nominal :class:`DLOSpec`.
        min_frames: frames a gap needs.
        spread: the relative interquartile range up to which a gap's estimates agree.
    """
    gaps = np.array(spec.gaps, float)
    arcs = gap_arcs(points, order)
    if arcs.shape[1] != gaps.shape[0]:
        raise ValueError(f"order has {arcs.shape[1] + 1} slots, the spec {spec.n_markers}")
    for k in range(gaps.shape[0]):
        a = arcs[np.isfinite(arcs[:, k]), k]
        if a.size < min_frames:
            continue
        lo, med, hi = np.percentile(a, [25, 50, 75])
        if hi - lo <= spread * med:
            gaps[k] = med
    return DLOSpec(spec.n_markers, gaps)
