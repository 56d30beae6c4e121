"""Cables in the air: hand-placed markers on smooth or hanging cables, and stiff cables
whose curvature is concentrated at a few short bends."""

from __future__ import annotations

import math
from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp

from dlojax import shapes
from dlojax.families._common import (
    Scene,
    axis_angle,
    check_ranges,
    check_sizes,
    even_arclengths,
    mid_s,
    scene,
    uniform,
)

__all__ = ["HandRanges", "StiffRanges", "HAND_DEVELOP", "HAND_WIDE", "CABLE_DEVELOP",
           "CABLE_WIDE", "STIFF_DEVELOP", "STIFF_WIDE", "hand_placed", "stiff"]


# ---------------------------------------------------------------------------------------
# Hand-placed markers


class HandRanges(NamedTuple):
    """Ranges of :func:`hand_placed`.

    Attributes:
        gap_error: fraction by which each gap's arc length is off the nominal spacing.
        bend: largest curvature of a smooth cable, 1/m (:func:`dlojax.shapes.smooth`).
        twist: largest twist rate of a smooth cable, rad/m.
        relax: bending length of a clamped hanging cable, fraction of its length
            (:func:`dlojax.shapes.hanging`).
        sag: catenary parameter of a cable hanging from both ends, fraction of its length.
    """

    gap_error: tuple = (-0.15, 0.15)
    bend: tuple = (0.0, 10.0)
    twist: tuple = (-10.0, 10.0)
    relax: tuple = (0.05, 1.5)
    sag: tuple = (0.05, 0.6)


HAND_DEVELOP = HandRanges()
HAND_WIDE = HandRanges(gap_error=(-0.2, 0.2), bend=(0.0, 13.0), twist=(-13.0, 13.0),
                       relax=(0.03, 2.0), sag=(0.03, 0.8))
CABLE_DEVELOP = HAND_DEVELOP._replace(gap_error=(0.0, 0.0))
"""Smooth and hanging cables with markers exactly at the nominal spacing (the cable of
the tool-stray and line-of-sight-merge cells)."""
CABLE_WIDE = HAND_WIDE._replace(gap_error=(0.0, 0.0))


@partial(jax.jit, static_argnames=("batch", "n_markers", "n_points"))
def _hand_kernel(key, batch, n_markers, ranges, shared, spacing, cable, n_points, p_hang):
    # the ranges are traced: a new range or mode does not recompile
    ks, kh, kc, kg = jax.random.split(key, 4)
    smooth = shapes.smooth(ks, batch, length=cable, n_points=n_points, bend=ranges.bend,
                           twist=ranges.twist)
    hang = shapes.hanging(kh, batch, length=cable, n_points=n_points, relax=ranges.relax,
                          sag=ranges.sag)
    curve = jnp.where(jax.random.uniform(kc, (batch, 1, 1)) < p_hang, hang, smooth)
    err = uniform(kg, (batch, n_markers - 1), ranges.gap_error)
    err = jnp.where(shared, err[:1], err)
    gaps = jnp.broadcast_to(spacing * (1.0 + err), (batch, n_markers - 1))
    s = jnp.concatenate([jnp.zeros((batch, 1), gaps.dtype), jnp.cumsum(gaps, -1)], -1)
    return curve, s


def hand_placed(key, batch, n_markers, ranges=HAND_DEVELOP, *, shared=False, length=1.0,
                n_points=257, hanging=0.5) -> Scene:
    """Smooth or hanging cables whose markers were placed by hand.

    Gap k's arc length is ``spacing (1 + e_k)``, ``e_k`` uniform in ``ranges.gap_error``,
    ``spacing = length / (N - 1)`` the nominal spacing. The cable is
    ``length (1 + max(gap_error[1], 0))`` long, so that it holds all markers; slot 0 sits at
    point 0 (the clamp), the rest of the cable runs past the last marker.

    Args:
        key: a ``jax.random`` key.
        batch: B, static.
        n_markers: N, static.
        ranges: a :class:`HandRanges` (its values are traced: a new range does not
            recompile).
        shared: one set of gaps for every cable of the batch (a cable taped once) rather
            than a set per cable.
        length: the nominal length, metres (the nominal markers span it).
        n_points: P, static.
        hanging: probability of a hanging cable (:func:`dlojax.shapes.hanging`) rather
            than a smooth one (:func:`dlojax.shapes.smooth`).

    Returns:
        :class:`Scene`; ``length`` is the cable's, ``spacing`` the nominal one.
    """
    check_sizes(batch, n_markers, n_points, length)
    check_ranges(ranges, HandRanges)
    if ranges.gap_error[0] <= -1:
        raise ValueError(f"gap_error must stay above -1, got {ranges.gap_error}")
    spacing = length / (n_markers - 1)
    cable = length * (1.0 + max(ranges.gap_error[1], 0.0))
    curve, s = _hand_kernel(key, batch, n_markers, ranges, bool(shared), spacing, cable,
                            n_points, hanging)
    return scene(curve, s, spacing, cable)


# ---------------------------------------------------------------------------------------
# Stiff cables


class StiffRanges(NamedTuple):
    """Ranges of :func:`stiff`.

    Attributes:
        bends: number of bends, integers, both ends included.
        angle: angle of each bend, radians.
        bend_arc: arc length of each bend, metres (constant curvature over it).
    """

    bends: tuple = (2, 5)
    angle: tuple = (math.radians(20.0), math.radians(90.0))
    bend_arc: tuple = (0.01, 0.03)


STIFF_DEVELOP = StiffRanges()
STIFF_WIDE = StiffRanges(bends=(1, 6), angle=(math.radians(10.0), math.radians(120.0)),
                         bend_arc=(0.005, 0.04))


@partial(jax.jit, static_argnames=("batch", "j_max", "n_points"))
def _stiff_kernel(key, batch, ranges, j_max, length, n_points, base_box, base_height):
    # j_max = ranges.bends[1] fixes shapes; the ranges themselves are traced
    k = jax.random.split(key, 7)
    count = jax.random.randint(k[0], (batch, 1), ranges.bends[0], ranges.bends[1] + 1)
    active = jnp.arange(j_max)[None] < count
    arc = jnp.where(active, uniform(k[1], (batch, j_max), ranges.bend_arc), 0.0)
    angle = jnp.where(active, uniform(k[2], (batch, j_max), ranges.angle), 0.0)
    psi = uniform(k[3], (batch, j_max), (0.0, 2 * math.pi))
    # straight runs before, between and after the bends share what the bends leave
    w = uniform(k[4], (batch, j_max + 1), (0.2, 1.0))
    w = jnp.where(jnp.arange(j_max + 1)[None] <= count, w, 0.0)
    runs = w / jnp.sum(w, -1, keepdims=True) * (length - jnp.sum(arc, -1, keepdims=True))
    starts = jnp.cumsum(runs[:, :j_max], -1) + jnp.cumsum(arc, -1) - arc
    s = mid_s(length, n_points)[None, :, None]
    frac = jnp.clip((s - starts[:, None]) / jnp.where(arc > 0, arc, 1.0)[:, None], 0.0, 1.0)
    # bend j turns the tangent (the frame's third axis) about a body axis normal to it
    axis = jnp.stack([jnp.cos(psi), jnp.sin(psi), jnp.zeros_like(psi)], -1)
    rot = shapes.random_rotation(k[5], batch)[:, None]
    for j in range(j_max):
        rot = rot @ axis_angle(axis[:, None, j] * (angle[:, None, j] * frac[..., j])[..., None])
    origin = uniform(k[6], (batch, 3), (-base_box, base_box))
    origin = origin + jnp.array([0.0, 0.0, base_height])
    return shapes.integrate_tangents(rot[..., :, 2], jnp.full((batch,), length), origin)


def stiff(key, batch, n_markers, ranges=STIFF_DEVELOP, *, length=1.0, n_points=513,
          base_box=0.3, base_height=1.0) -> Scene:
    """Stiff cables in 3D: straight runs joined by a few short bends.

    Each cable has a number of bends drawn from ``ranges.bends``; bend j turns the
    tangent by an angle from ``ranges.angle`` at constant curvature over an arc from
    ``ranges.bend_arc``, in a plane at a uniform random angle about the tangent from the
    previous bend's; the straight runs before, between and after the bends share the rest
    of the length at random (each at least ~3 % of it). The tangent is exact at every
    segment's middle, so the runs are straight to rounding and each bend turns by its
    angle. Point 0 lies in a box of half-width ``base_box`` around (0, 0, ``base_height``),
    the cable in a uniformly random direction. ``n_points`` 513 resolves 1 cm bends.

    Returns:
        :class:`Scene` with markers at ``k length / (N - 1)``.
    """
    check_sizes(batch, n_markers, n_points, length)
    check_ranges(ranges, StiffRanges)
    if ranges.bends[0] < 0 or ranges.bends[1] * ranges.bend_arc[1] >= length:
        raise ValueError(f"bends must fit on the cable, got {ranges}")
    curve = _stiff_kernel(key, batch, ranges, int(ranges.bends[1]), length, n_points,
                          base_box, base_height)
    spacing = length / (n_markers - 1)
    return scene(curve, even_arclengths(batch, n_markers, spacing), spacing, length)
