"""What the scenario families share: the :class:`Scene` they return, argument checks and
small geometric helpers."""

from __future__ import annotations

import math
from typing import NamedTuple

import jax
import jax.numpy as jnp

from dlojax import shapes
from dlojax.geometry import safe_norm, safe_normalize


class Scene(NamedTuple):
    """A batch of cables with markers on them.

    Attributes:
        curve: float (B, P, 3), metres: true centreline, P points evenly spaced in arc
            length, point 0 at slot 0's end.
        arclengths: float (B, N), metres: true arc length of each marker from point 0.
        markers: float (B, N, 3), metres: true marker positions, slot order.
        spacing: the nominal spacing, ``length / (N - 1)`` of the nominal cable, metres:
            what a user would tell the labeler.
        length: arc length of ``curve``, metres.
    """

    curve: jax.Array
    arclengths: jax.Array
    markers: jax.Array
    spacing: float
    length: float


def check_sizes(batch, n_markers, n_points, length):
    """ValueError unless B >= 0, N >= 2, P >= 2 are integers and the length positive."""
    for name, v, lo in (("batch", batch, 0), ("n_markers", n_markers, 2),
                        ("n_points", n_points, 2)):
        if not isinstance(v, int) or isinstance(v, bool) or v < lo:
            raise ValueError(f"{name} must be an integer >= {lo}, got {v!r}")
    if not (isinstance(length, (int, float)) and math.isfinite(length) and length > 0):
        raise ValueError(f"length must be a positive number, got {length!r}")


def check_ranges(ranges, kind):
    """ValueError unless ``ranges`` is a ``kind`` whose tuples are (low <= high)."""
    if not isinstance(ranges, kind):
        raise ValueError(f"ranges must be a {kind.__name__}, got {type(ranges).__name__}")
    for name, r in zip(ranges._fields, ranges, strict=True):
        if isinstance(r, tuple) and not (len(r) == 2 and r[0] <= r[1]):
            raise ValueError(f"{kind.__name__}.{name} must be (low, high), got {r!r}")


def uniform(key, shape, r):
    """Uniform draws in ``r = (low, high)``."""
    return jax.random.uniform(key, shape, minval=r[0], maxval=r[1])


def mid_s(length, n_points):
    """Mid arc length of each of the P-1 segments, (P-1,), metres."""
    return length * (jnp.arange(n_points - 1) + 0.5) / (n_points - 1)


def on_table(phi, slope):
    """Unit tangents (..., 3): heading ``phi`` (rad) in the xy plane, rising at ``slope``
    (dz/ds) out of it."""
    lean = jnp.broadcast_to(jnp.arctan(slope), jnp.shape(phi))
    return jnp.stack([jnp.cos(phi) * jnp.cos(lean), jnp.sin(phi) * jnp.cos(lean),
                      jnp.sin(lean)], -1)


def table_origin(key, batch, extent):
    """(B, 3) points uniform in a square of half-width ``extent`` on the table z = 0."""
    xy = jax.random.uniform(key, (batch, 2), minval=-extent, maxval=extent)
    return jnp.concatenate([xy, jnp.zeros((batch, 1), xy.dtype)], -1)


def axis_angle(v):
    """Rotation matrices (..., 3, 3) of rotation vectors v (..., 3), radians (Rodrigues;
    the identity at v = 0)."""
    th = safe_norm(v)[..., None, None]
    k = safe_normalize(v)
    z = jnp.zeros_like(k[..., 0])
    kx = jnp.stack([jnp.stack([z, -k[..., 2], k[..., 1]], -1),
                    jnp.stack([k[..., 2], z, -k[..., 0]], -1),
                    jnp.stack([-k[..., 1], k[..., 0], z], -1)], -2)
    return jnp.eye(3, dtype=v.dtype) + jnp.sin(th) * kx + (1 - jnp.cos(th)) * (kx @ kx)


def even_arclengths(batch, n_markers, spacing):
    """(B, N) arc lengths ``k spacing``."""
    return jnp.broadcast_to(jnp.arange(n_markers) * spacing, (batch, n_markers))


def scene(curve, s, spacing, length):
    """The :class:`Scene` of curves (B, P, 3) with markers at arc lengths s (B, N)."""
    return Scene(curve, s, shapes.markers_on(curve, s), float(spacing), float(length))
