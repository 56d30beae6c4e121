"""Stray detections from a rigid tool near the cable (a tracked instrument's marker tree),
added to what the tracker reports."""

from __future__ import annotations

import math
from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp

from dlojax import shapes
from dlojax.families._common import check_ranges, uniform
from dlojax.geometry import safe_norm, safe_normalize
from dlojax.sensor import Observation

__all__ = ["StrayRanges", "STRAYS_DEVELOP", "STRAYS_WIDE", "tool_configuration",
           "add_tool_strays"]


class StrayRanges(NamedTuple):
    """Ranges of a tool and of where it is held.

    Attributes:
        distance: distance from the cable of the tool's marker nearest it, metres.
        arm: distance of each tool marker from the tool's axis, metres.
        height: offset of each tool marker along the tool's axis, metres.
        markers: how many markers the tool has, integers, both ends included.
    """

    distance: tuple = (0.02, 0.30)
    arm: tuple = (0.03, 0.06)
    height: tuple = (-0.01, 0.01)
    markers: tuple = (3, 4)


STRAYS_DEVELOP = StrayRanges()
STRAYS_WIDE = StrayRanges(distance=(0.015, 0.35), arm=(0.02, 0.08), height=(-0.02, 0.02),
                          markers=(3, 5))

_CANDIDATES = 32
_JITTER = 0.35  # rad, of each marker's angle about the tool's axis


@partial(jax.jit, static_argnames=("t",))
def _tool(key, ranges, t):
    kc, ka, kr, kh = jax.random.split(key, 4)
    count = jax.random.randint(kc, (), ranges.markers[0], ranges.markers[1] + 1)
    i = jnp.arange(t)
    ang = 2 * math.pi * i / count + uniform(ka, (t,), (-_JITTER, _JITTER))
    arm = uniform(kr, (t,), ranges.arm)
    pts = jnp.stack([arm * jnp.cos(ang), arm * jnp.sin(ang), uniform(kh, (t,), ranges.height)],
                    -1)
    mask = i < count
    centre = jnp.sum(jnp.where(mask[:, None], pts, 0.0), 0) / count
    return jnp.where(mask[:, None], pts - centre, 0.0), mask


def tool_configuration(key, ranges=STRAYS_DEVELOP):
    """A rigid tool: 3-5 markers around an axis, at angles ``2 pi i / count`` (each
    jittered by up to 0.35 rad), ``ranges.arm`` from the axis and ``ranges.height`` along
    it, centred on their mean.

    Returns:
        ``(points, mask)``: float (T, 3) metres in the tool's frame and bool (T,) (the
        first ``count`` rows are markers), T = ``ranges.markers[1]``.
    """
    check_ranges(ranges, StrayRanges)
    if ranges.markers[0] < 1:
        raise ValueError(f"a tool needs at least one marker, got {ranges.markers}")
    return _tool(key, ranges, int(ranges.markers[1]))


def _to_polyline(x, curve):
    """Distance of points x (K, 3) to the polyline curve (P, 3), (K,) metres."""
    p, q = curve[:-1], curve[1:]
    d = q - p
    u = jnp.sum((x[:, None] - p) * d, -1) / jnp.maximum(jnp.sum(d * d, -1), 1e-18)
    foot = p + jnp.clip(u, 0.0, 1.0)[..., None] * d
    return jnp.min(safe_norm(x[:, None] - foot), -1)


def _place(key, curve, tool, mask, dist):
    """Tool marker positions (T, 3) whose nearest to ``curve`` lies within ``dist``."""
    kc, ku, kd, kr = jax.random.split(key, 4)
    k, t = _CANDIDATES, tool.shape[0]
    seg = safe_norm(jnp.diff(curve, axis=0))
    cum = jnp.concatenate([jnp.zeros((1,), seg.dtype), jnp.cumsum(seg)])
    s = jax.random.uniform(kc, (k,)) * cum[-1]
    near = jnp.stack([jnp.interp(s, cum, curve[:, i]) for i in range(3)], -1)
    u = safe_normalize(jax.random.normal(ku, (k, 3), curve.dtype))
    x = jnp.einsum("kij,tj->kti", shapes.random_rotation(kr, k), tool)
    # the marker furthest back along u lies the drawn distance out from the cable point
    back = jnp.max(jnp.where(mask, -jnp.sum(x * u[:, None], -1), -jnp.inf), -1)
    h = uniform(kd, (k,), dist) + back
    x = near[:, None] + h[:, None, None] * u[:, None] + x
    gap = jnp.min(jnp.where(mask, _to_polyline(x.reshape(k * t, 3), curve).reshape(k, t),
                            jnp.inf), -1)
    miss = jnp.maximum(dist[0] - gap, 0.0) + jnp.maximum(gap - dist[1], 0.0)
    return x[jnp.argmin(miss)]  # the first candidate inside (miss 0), else the nearest


def _strays_frame(key, points, labels, curve, tool, mask, dist, noise_std, pad_last):
    kp, kn, k1, k2 = jax.random.split(key, 4)
    x = _place(kp, curve, tool, mask, dist)
    x = x + noise_std * jax.random.normal(kn, x.shape, x.dtype)
    pts = jnp.concatenate([points, jnp.where(mask[:, None], x, jnp.nan)])
    lab = jnp.concatenate([labels, jnp.full(mask.shape, -1, labels.dtype)])
    valid = jnp.all(jnp.isfinite(pts), -1)
    m = pts.shape[0]
    if pad_last:  # detections first, in random order, then the NaN rows
        rows = jnp.argsort(jnp.where(valid, jax.random.uniform(k1, (m,)), 2.0))
    else:
        rows = jax.random.permutation(k2, m)
    return pts[rows], lab[rows]


@partial(jax.jit, static_argnames=("n", "pad_last"))
def _add_strays(key, points, labels, curve, tool, mask, dist, noise_std, n, pad_last):
    keys = jax.random.split(key, points.shape[0])
    frame = lambda a: _strays_frame(*a, tool, mask, dist, noise_std, pad_last)  # noqa: E731
    pts, lab = jax.lax.map(frame, (keys, points, labels, curve), batch_size=32)
    rows = jnp.arange(pts.shape[1], dtype=jnp.int32)
    slot = jnp.where(lab >= 0, lab, n)
    order = jax.vmap(lambda s: jnp.full((n + 1,), -1, jnp.int32).at[s].set(rows))(slot)
    return Observation(pts, lab, order[:, :n], order[:, :n] >= 0)


def add_tool_strays(key, obs: Observation, curve, ranges=STRAYS_DEVELOP, *, tool=None,
                    noise_std=0.25e-3, pad_last=False) -> Observation:
    """Add the detections of a rigid tool held near the cable to a tracker's observation.

    One tool for the whole batch (:func:`tool_configuration`, drawn from ``key`` unless
    ``tool`` is given), in every frame at a new uniformly random orientation, on the far
    side of a point uniform in arc length on the cable, so that its marker nearest the
    cable lies ``ranges.distance`` from it (by rejection among 32 placements a frame;
    should none fit, the nearest fit). Each tool detection gets Gaussian noise
    ``noise_std`` per coordinate and label -1.

    Args:
        key: a ``jax.random`` key.
        obs: an :class:`dlojax.sensor.Observation` (B frames, M rows, N slots).
        curve: float (B, P, 3) the cable the tool is kept away from, metres.
        ranges: a :class:`StrayRanges`.
        tool: optional ``(points (T, 3), mask (T,))`` from :func:`tool_configuration`.
        noise_std: metres.
        pad_last: the row convention of ``obs``: detections first, then NaN rows
            (``TrackerModel(pad_last=True)``); else every row shuffled.

    Returns:
        An :class:`dlojax.sensor.Observation` with M + T rows (the T tool rows, NaN where
        the tool has fewer markers, shuffled in with the others), labels and order kept
        consistent (``labels[order[k]] == k`` for every visible slot k).
    """
    check_ranges(ranges, StrayRanges)
    points, labels = jnp.asarray(obs.points), jnp.asarray(obs.labels)
    curve = jnp.asarray(curve, points.dtype)
    if curve.ndim != 3 or curve.shape[0] != points.shape[0] or curve.shape[-1] != 3:
        raise ValueError(f"curve must have shape ({points.shape[0]}, P, 3), got {curve.shape}")
    if tool is None:
        tool = tool_configuration(jax.random.fold_in(key, 0), ranges)
    pts, mask = jnp.asarray(tool[0], points.dtype), jnp.asarray(tool[1], bool)
    return _add_strays(jax.random.fold_in(key, 1), points, labels, curve, pts, mask,
                       jnp.asarray(ranges.distance, points.dtype),
                       jnp.asarray(noise_std, points.dtype), obs.order.shape[1],
                       bool(pad_last))
