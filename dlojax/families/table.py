"""Cables lying on a table: overlapping loops (prolate trochoids) whose crossings ride
over the part beneath, and serpentines of straight runs joined by tight U-turns."""

from __future__ import annotations

import functools
import math
from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from dlojax import shapes
from dlojax.families._common import (
    Scene,
    check_ranges,
    check_sizes,
    even_arclengths,
    mid_s,
    on_table,
    scene,
    table_origin,
    uniform,
)

__all__ = ["LoopRanges", "SerpentineRanges", "LOOPS_DEVELOP", "LOOPS_WIDE",
           "TIGHT_LOOPS_DEVELOP", "TIGHT_LOOPS_WIDE", "SERPENTINE_DEVELOP",
           "SERPENTINE_WIDE", "loops", "loop_parameters", "loop_arc", "serpentine"]


class LoopRanges(NamedTuple):
    """Ranges of :func:`loops`: the trochoid ``x = a t - b sin t, y = b (1 - cos t)``.

    Attributes:
        radius: loop radius b, metres.
        advance: advance a per radian of the rolling angle t, metres.
        per_loop: markers a loop, ``loop_arc(b, a) / spacing`` (the arc of one full turn
            over the spacing), allowed range: a filter, not a drawn parameter.
        min_bend: smallest radius of curvature allowed, metres: ``(b - a)^2 / b``, the
            curvature at the loop's inner apex (a filter; a < b then always holds, so that
            the curve loops).
    """

    radius: tuple = (0.04, 0.09)
    advance: tuple = (0.025, 0.06)
    per_loop: tuple = (5.0, math.inf)
    min_bend: float = 0.005


LOOPS_DEVELOP = LoopRanges()
LOOPS_WIDE = LoopRanges(radius=(0.03, 0.11), advance=(0.02, 0.07), min_bend=0.004)
TIGHT_LOOPS_DEVELOP = LoopRanges(per_loop=(0.0, 5.0))
"""The loops of :data:`LOOPS_DEVELOP`'s radius and advance with fewer than 5 markers a
loop (none at N = 32)."""
TIGHT_LOOPS_WIDE = LOOPS_WIDE._replace(per_loop=(0.0, 5.0))

_ARC_SAMPLES = 128  # the periodic trapezoid rule converges exponentially
_CANDIDATES = 64
_GRID = 241


def _arc(b, a, xp):
    t = xp.arange(_ARC_SAMPLES) * (2 * math.pi / _ARC_SAMPLES)
    a, b = a[..., None], b[..., None]
    return 2 * math.pi * xp.mean(xp.sqrt(xp.maximum(a * a + b * b - 2 * a * b * xp.cos(t), 0.0)),
                                  -1)


def loop_arc(radius, advance):
    """Arc length of one turn (one period 2 pi of t) of the trochoid, metres.

    Args:
        radius: b, (...,) metres.
        advance: a, (...,) metres per radian.

    Returns:
        (...,) metres: between 2 pi b (a = 0, a circle) and 8 b (a = b, a cycloid).
    """
    return _arc(jnp.asarray(radius), jnp.asarray(advance), jnp)


def _feasible(b, a, ranges, spacing, xp):
    per = _arc(b, a, xp) / spacing
    return ((b >= ranges.radius[0]) & (b <= ranges.radius[1]) & (a >= ranges.advance[0])
            & (a <= ranges.advance[1]) & (a < b) & ((b - a) ** 2 >= ranges.min_bend * b)
            & (per >= ranges.per_loop[0]) & (per <= ranges.per_loop[1]))


@functools.lru_cache(maxsize=64)
def _loop_box(ranges, spacing):
    """Bounding box (b_lo, b_hi, a_lo, a_hi) of the loops these ranges allow, and one
    allowed (b, a), from a grid (static, in numpy)."""
    b, a = np.meshgrid(np.linspace(*ranges.radius, _GRID), np.linspace(*ranges.advance, _GRID),
                       indexing="ij")
    ok = _feasible(b, a, ranges, spacing, np)
    if not ok.any():
        raise ValueError(f"no loop of {ranges} has {ranges.per_loop} markers a loop at "
                         f"spacing {spacing:.4f} m")
    db = (ranges.radius[1] - ranges.radius[0]) / (_GRID - 1)
    da = (ranges.advance[1] - ranges.advance[0]) / (_GRID - 1)
    box = (max(b[ok].min() - db, ranges.radius[0]), min(b[ok].max() + db, ranges.radius[1]),
           max(a[ok].min() - da, ranges.advance[0]), min(a[ok].max() + da, ranges.advance[1]))
    centre = np.array([b[ok].mean(), a[ok].mean()])
    i = np.argmin((b[ok] - centre[0]) ** 2 + (a[ok] - centre[1]) ** 2)
    return tuple(float(x) for x in box), (float(b[ok][i]), float(a[ok][i]))


@partial(jax.jit, static_argnames=("batch",))
def _draw_loops(key, batch, ranges, box, fallback, spacing):
    kb, ka = jax.random.split(key)
    b = uniform(kb, (batch, _CANDIDATES), box[:2])
    a = uniform(ka, (batch, _CANDIDATES), box[2:])
    ok = _feasible(b, a, ranges, spacing, jnp)
    first = jnp.argmax(ok, -1)[:, None]
    found = jnp.any(ok, -1)
    pick = lambda x, f: jnp.where(found, jnp.take_along_axis(x, first, -1)[:, 0], f)  # noqa: E731
    return pick(b, fallback[0]), pick(a, fallback[1])


def loop_parameters(key, batch, n_markers, ranges=LOOPS_DEVELOP, *, length=1.0):
    """The loop radius b and advance a that :func:`loops` draws with the same arguments.

    Uniform over the (b, a) of the ranges' rectangle that pass the filters (by rejection
    among 64 candidates a cable, within the allowed set's bounding box; should none pass,
    a fixed allowed pair is used, so that every cable is allowed).

    Returns:
        ``(radius, advance)``, each float (B,), metres (advance per radian).

    Raises:
        ValueError: where no loop of the ranges passes the filters at this N.
    """
    check_sizes(batch, n_markers, 2, length)
    check_ranges(ranges, LoopRanges)
    spacing = length / (n_markers - 1)
    box, fallback = _loop_box(ranges, spacing)
    return _draw_loops(key, batch, ranges, box, fallback, spacing)


@partial(jax.jit, static_argnames=("batch", "n_points", "depth"))
def _loops_kernel(key, b, a, batch, length, n_points, diameter, ramp, extent, depth):
    k = jax.random.split(jax.random.fold_in(key, 1), 5)
    b, a = b[:, None], a[:, None]
    # t at each segment's mid arc length, by inverting s(t) tabulated on a fine grid
    t0 = uniform(k[0], (batch, 1), (0.0, 2 * math.pi))
    span = 2 * math.pi * (length / loop_arc(b, a) + 1.0)  # a whole turn to spare
    t = t0 + span * jnp.linspace(0.0, 1.0, 4096)
    speed = jnp.sqrt(a * a + b * b - 2 * a * b * jnp.cos(t))
    s = jnp.cumsum(0.5 * (speed[:, 1:] + speed[:, :-1]) * jnp.diff(t, axis=-1), -1)
    s = jnp.concatenate([jnp.zeros((batch, 1), s.dtype), s], -1)
    tq = jax.vmap(jnp.interp, (None, 0, 0))(mid_s(length, n_points), s, t)
    mirror = jnp.where(jax.random.uniform(k[1], (batch, 1)) < 0.5, -1.0, 1.0)
    phi = jnp.arctan2(mirror * b * jnp.sin(tq), a - b * jnp.cos(tq))
    phi = phi + uniform(k[2], (batch, 1), (0.0, 2 * math.pi))
    origin = table_origin(k[3], batch, extent)
    lengths = jnp.full((batch,), length)
    planar = shapes.integrate_tangents(on_table(phi, 0.0), lengths, origin)
    z = shapes.ride_over(planar, length, diameter, ramp, depth=depth)
    ds = length / (n_points - 1)
    curve = shapes.integrate_tangents(on_table(phi, jnp.diff(z, axis=-1) / ds), lengths,
                                      origin)
    flip = jax.random.bernoulli(k[4], 0.5, (batch, 1, 1))
    return jnp.where(flip, curve[:, ::-1], curve)


def loops(key, batch, n_markers, ranges=LOOPS_DEVELOP, *, length=1.0, n_points=513,
          diameter=shapes.CABLE_DIAMETER, ramp=0.03, extent=0.3, depth=4) -> Scene:
    """Overlapping loops on a table: prolate trochoids re-parametrised by arc length.

    The planar curve is ``x = a t - b sin t, y = b (1 - cos t)`` (b > a: it loops once
    per period 2 pi of t; successive loops overlap where 2 pi a < 2 b), the loop radius b
    and advance a drawn by :func:`loop_parameters`, the start phase uniform. Each
    segment's tangent is the trochoid's exact tangent at the segment's mid arc length (t
    found by inverting the arc length s(t)), so the arc length is ``length`` exactly. It
    lies on the table z = 0, mirrored or not, turned by a uniform angle, point 0 in a square
    of half-width ``extent``, either end first; where a part passes over a part laid before
    it, it rides one ``diameter`` above it on ramps ``ramp`` long
    (:func:`dlojax.shapes.ride_over`, up to ``depth`` parts stacked).

    Markers a loop, the arc of one turn (:func:`loop_arc`) over the spacing of a 1 m cable,
    over the (b, a) that :data:`LOOPS_DEVELOP`'s radius, advance and ``min_bend`` allow
    (arcs 27.7-63.0 cm): 1.9-4.4 at N = 8, 4.1-9.5 at N = 16 (96 % of them at least 5),
    8.6-19.5 at N = 32; over :data:`LOOPS_WIDE`'s (21.7-76.3 cm): 1.5-5.3, 3.3-11.4 (95 %
    at least 5), 6.7-23.7. The ``per_loop`` filter of :data:`LOOPS_DEVELOP` and
    :data:`LOOPS_WIDE` keeps loops of at least 5 markers (the bar of issue 24; N = 8 raises
    for :data:`LOOPS_DEVELOP`), :data:`TIGHT_LOOPS_DEVELOP` those of fewer (N = 8, and at
    N = 16 the smallest loops, b near 4 cm; N = 32 raises).

    Args:
        key, batch, n_markers: as the other families; ``ranges`` a :class:`LoopRanges`.
        n_points: P, static; 513 resolves the tightest bends (``min_bend``). Memory goes
            as B P^2 (the ride-over).

    Returns:
        :class:`Scene` with markers at ``k length / (N - 1)``.
    """
    check_sizes(batch, n_markers, n_points, length)
    b, a = loop_parameters(key, batch, n_markers, ranges, length=length)
    curve = _loops_kernel(key, b, a, batch, length, n_points, diameter, ramp, extent,
                          int(depth))
    spacing = length / (n_markers - 1)
    return scene(curve, even_arclengths(batch, n_markers, spacing), spacing, length)


# ---------------------------------------------------------------------------------------
# Serpentines


class SerpentineRanges(NamedTuple):
    """Ranges of :func:`serpentine`.

    Attributes:
        run: length of each straight run, metres (the first and last are cut short).
        turn_radius: radius r of the U-turns, metres (one per cable): neighbouring runs
            lie 2 r apart.
    """

    run: tuple = (0.10, 0.20)
    turn_radius: tuple = (0.008, 0.016)


SERPENTINE_DEVELOP = SerpentineRanges()
SERPENTINE_WIDE = SerpentineRanges(run=(0.08, 0.25), turn_radius=(0.006, 0.02))


@partial(jax.jit, static_argnames=("batch", "n_points", "n_runs"))
def _serpentine_kernel(key, batch, ranges, length, n_points, n_runs, extent):
    k = jax.random.split(key, 6)
    r = uniform(k[0], (batch, 1), ranges.turn_radius)
    runs = uniform(k[1], (batch, n_runs), ranges.run)
    runs = runs.at[:, 0].multiply(jax.random.uniform(k[2], (batch,)))
    half = math.pi * r  # arc of a U-turn
    starts = jnp.cumsum(runs[:, :-1], -1) + jnp.arange(n_runs - 1) * half
    hand = jnp.where(jax.random.uniform(k[3], (batch, 1)) < 0.5, -1.0, 1.0)
    sign = hand * jnp.where(jnp.arange(n_runs - 1) % 2 == 0, 1.0, -1.0)
    u = (mid_s(length, n_points)[None, :, None] - starts[:, None]) / half[..., None]
    phi = jnp.sum(sign[:, None] * math.pi * jnp.clip(u, 0.0, 1.0), -1)
    phi = phi + uniform(k[4], (batch, 1), (0.0, 2 * math.pi))
    return shapes.integrate_tangents(on_table(phi, 0.0), jnp.full((batch,), length),
                                     table_origin(k[5], batch, extent))


def serpentine(key, batch, n_markers, ranges=SERPENTINE_DEVELOP, *, length=1.0,
               n_points=513, extent=0.3) -> Scene:
    """Serpentines on a table: straight runs joined by U-turns alternately left and right.

    Run lengths are drawn from ``ranges.run`` one by one (the cable starts part-way along
    its first run, and ends part-way along its last), the U-turns are semicircles of one
    radius r from ``ranges.turn_radius`` per cable, so that every run is parallel to the
    previous one at a centre distance 2 r and the cable never crosses itself. Flat on the
    table (z = 0), turned by a uniform angle, point 0 in a square of half-width
    ``extent``. The heading is exact at every segment's middle; ``n_points`` 513 resolves
    6 mm turns.

    Returns:
        :class:`Scene` with markers at ``k length / (N - 1)``.
    """
    check_sizes(batch, n_markers, n_points, length)
    check_ranges(ranges, SerpentineRanges)
    if ranges.run[0] <= 0 or ranges.turn_radius[0] <= 0:
        raise ValueError(f"runs and turn radii must be positive, got {ranges}")
    n_runs = math.ceil((length + ranges.run[1]) /
                       (ranges.run[0] + math.pi * ranges.turn_radius[0])) + 1
    curve = _serpentine_kernel(key, batch, ranges, length, n_points, n_runs, extent)
    spacing = length / (n_markers - 1)
    return scene(curve, even_arclengths(batch, n_markers, spacing), spacing, length)
