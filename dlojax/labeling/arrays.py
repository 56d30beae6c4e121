"""Small array helpers of the walk: one-hot picks (gathers are slow under a vmap on CPU),
a vectorising arccos, and a frame's rows made safe."""

from __future__ import annotations

import jax
import jax.numpy as jnp


def sanitize(points):
    """Rows, a validity mask and whether a row is partly or wholly non-finite (not NaN)."""
    empty = jnp.all(jnp.isnan(points), axis=-1)
    finite = jnp.all(jnp.isfinite(points), axis=-1)
    bad = ~finite & ~empty
    pts = jnp.where(finite[:, None], points, 0.0)
    return pts, finite, bad


def pick_at(x, i):
    """``x[i]`` for a (possibly traced, batched) index as a one-hot sum over axis 0.

    Under ``vmap`` over frames ``x[i]`` is a gather on a batched operand, which XLA on
    CPU runs slowly; the masked sum fuses with the elementwise work around it.
    """
    hot = jnp.arange(x.shape[0]) == i
    hot = hot.reshape(hot.shape + (1,) * (x.ndim - 1))
    if x.dtype == jnp.bool_:
        return jnp.any(hot & x, axis=0)
    return jnp.sum(jnp.where(hot, x, jnp.zeros((), x.dtype)), axis=0).astype(x.dtype)


# x[i] for each index of a vector i (see pick_at)
pick_rows = jax.vmap(pick_at, (None, 0))


def row_point(pts, r):
    """The point of row ``r`` of ``pts`` (M, 3); a row of -1 (none) reads row 0, for a
    caller that masks it."""
    return pick_at(pts, jnp.clip(r, 0, pts.shape[0] - 1))


def lookup(table, idx):
    """``table[clip(idx)]`` for a 1-D table and indices of any shape, as a one-hot sum
    (for the same reason as :func:`pick_at`: under a vmap over frames a gather is slow)."""
    n = table.shape[0]
    hot = jnp.clip(idx, 0, n - 1)[..., None] == jnp.arange(n)
    return jnp.sum(jnp.where(hot, table, jnp.zeros((), table.dtype)), axis=-1)


# arccos(x) = sqrt(1 - x) * P(x) on [0, 1], |error| <= 2e-8 rad (Abramowitz & Stegun
# 4.4.46): a square root and a polynomial vectorise, where XLA's arccos (an atan2) runs
# element by element and was the costliest piece of a walk step.
_ACOS = (1.5707963050, -0.2145988016, 0.0889789874, -0.0501743046, 0.0308918810,
         -0.0170881256, 0.0066700901, -0.0012624911)


def fast_arccos(c):
    x = jnp.abs(c)
    poly = jnp.zeros_like(x) + _ACOS[-1]
    for a in _ACOS[-2::-1]:
        poly = poly * x + a
    r = jnp.sqrt(jnp.maximum(1.0 - x, 0.0)) * poly
    return jnp.where(c < 0, jnp.pi - r, r)
