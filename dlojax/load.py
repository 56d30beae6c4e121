"""The cable's weight: its centre of mass, and the force and moment it puts on the clamp.

From a sampled centerline (the estimate's ``curve``, slot 0 first) and a linear density,
each frame's mass is integrated over arc length by the trapezoid rule on the samples,
which is exact for the polyline through them: a segment of length ``l`` between samples
``a`` and ``b`` weighs ``density * l`` at its midpoint. On the estimator's 128 samples of a
1 m cable the polyline lies within a few hundredths of a millimetre of the spline (the
sagitta of a chord, ``kappa * h^2 / 8``), far below the shape's own error. Point masses
(the markers' own, a connector) sit at given arc lengths along the same polyline.

Gravity is uniform, so the weight acts at the centre of mass: the force on the clamp is
``mass * g`` and its moment about the clamp ``(centre_of_mass - clamp) x force``. The
clamp is the slot-0 end of the curve unless given (the anchor, the robot's flange).

Only the sampled section counts: a cable that runs on past its last marker weighs more.

Everything is batched over frames (a leading axis), jit- and vmap-friendly and
differentiable in the curve, the density, the point masses and gravity.

Example:
    >>> import jax.numpy as jnp
    >>> s = jnp.linspace(0.0, 1.0, 11)
    >>> line = jnp.stack([s, 0 * s, 0 * s], -1)          # 1 m along x, (11, 3)
    >>> w = weight(line, density=0.1)                   # 0.1 kg/m
    >>> [round(float(v), 4) for v in w.centre_of_mass], round(float(w.mass), 4)
    ([0.5, 0.0, 0.0], 0.1)
    >>> round(float(w.moment[1]), 4)                  # N m about y, at the slot-0 end
    0.4905
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from dlojax.geometry import safe_norm

__all__ = ["Weight", "weight", "centre_of_mass", "GRAVITY"]

GRAVITY = (0.0, 0.0, -9.81)
"""Default gravity, m/s^2: z up, as in :mod:`dlojax.sim`."""


class Weight(NamedTuple):
    """The weight of the cable in each frame (leading axes: the frames').

    Attributes:
        centre_of_mass: (..., 3) metres.
        mass: (...,) kg.
        force: (..., 3) N, the weight ``mass * gravity`` the clamp holds.
        moment: (..., 3) N m, the weight's moment about the clamp.
    """

    centre_of_mass: jax.Array
    mass: jax.Array
    force: jax.Array
    moment: jax.Array


def _along(curve, cum, s):
    """Points at arc lengths ``s`` (K,) on the polyline ``curve`` (S, 3) whose cumulative
    length is ``cum`` (S,): (K, 3), clamped to the ends."""
    s = jnp.clip(s, 0.0, cum[-1])
    i = jnp.clip(jnp.searchsorted(cum, s, side="right") - 1, 0, cum.shape[0] - 2)
    span = cum[i + 1] - cum[i]
    ok = span > 0
    f = jnp.where(ok, (s - cum[i]) / jnp.where(ok, span, 1.0), 0.0)
    return curve[i] + f[:, None] * (curve[i + 1] - curve[i])


def _weight_frame(curve, clamp, density, masses, at, gravity):
    """One frame: curve (S, 3) m, clamp (3,) m -> :class:`Weight` of scalars and (3,)."""
    seg = safe_norm(curve[1:] - curve[:-1])  # (S-1,) m
    mid = 0.5 * (curve[1:] + curve[:-1])
    cum = jnp.concatenate([jnp.zeros((1,), seg.dtype), jnp.cumsum(seg)])
    lumped = _along(curve, cum, at)  # (K, 3)
    mass = density * jnp.sum(seg) + jnp.sum(masses)
    first = density * jnp.sum(seg[:, None] * mid, axis=0) + jnp.sum(masses[:, None] * lumped, 0)
    has = mass > 0
    # no mass (a curve of zero length, no point masses): the samples' mean, finite gradients
    com = jnp.where(has, first / jnp.where(has, mass, 1.0), jnp.mean(curve, axis=0))
    force = mass * gravity
    out = Weight(com, mass, force, jnp.cross(com - clamp, force))
    # a frame without a curve (NaN samples: not reconstructed) weighs NaN, not nothing
    # (safe_norm reads a NaN segment as of no length)
    whole = jnp.all(jnp.isfinite(curve))
    return jax.tree_util.tree_map(lambda a: jnp.where(whole, a, jnp.nan), out)


_weight_batch = jax.jit(jax.vmap(_weight_frame, in_axes=(0, 0, None, None, None, None)))


def _concrete(x):
    """``x`` as numpy if it is a concrete array (not traced), else None."""
    try:
        return np.asarray(x)
    except (jax.errors.TracerArrayConversionError, jax.errors.ConcretizationTypeError):
        return None


def weight(curve, density=1.0, gravity=GRAVITY, clamp=None, point_masses=None,
           point_arclengths=None) -> Weight:
    """Centre of mass, mass, and the force and moment of the weight on the clamp.

    Args:
        curve: float (B, S, 3) or (S, 3) centerline samples, metres, slot 0 first
            (``Estimate.curve``); S >= 2. A frame with a NaN sample gives NaN.
        density: linear density, kg/m, a scalar (>= 0).
        gravity: (3,) m/s^2, default (0, 0, -9.81) (z up).
        clamp: None (the curve's first sample), (3,) or (B, 3) metres: the point the
            moment is taken about.
        point_masses: None, or (K,) kg at ``point_arclengths`` (K,) metres from the
            curve's first sample along it (clamped to the curve's ends).

    Returns:
        :class:`Weight`: centre_of_mass (B, 3) m, mass (B,) kg, force (B, 3) N and
        moment (B, 3) N m; without the batch axis for (S, 3) input.
    """
    curve = jnp.asarray(curve)
    shape = tuple(curve.shape)
    if not jnp.issubdtype(curve.dtype, jnp.floating):
        curve = curve.astype(float)
    single = curve.ndim == 2
    if single:
        curve = curve[None]
    if curve.ndim != 3 or curve.shape[-1] != 3 or curve.shape[1] < 2:
        raise ValueError(f"curve must have shape (B, S, 3) or (S, 3) with S >= 2, got {shape}")
    dtype, b = curve.dtype, curve.shape[0]
    density = jnp.asarray(density, dtype)
    if density.shape != ():
        raise ValueError(f"density must be one number (kg/m), got shape {density.shape}")
    d = _concrete(density)
    if d is not None and not (np.isfinite(d) and d >= 0):
        raise ValueError(f"density must be a finite number >= 0 (kg/m), got {float(d)!r}")
    gravity = jnp.asarray(gravity, dtype)
    if gravity.shape != (3,):
        raise ValueError(f"gravity must have shape (3,) (m/s^2), got {gravity.shape}")
    if (point_masses is None) != (point_arclengths is None):
        raise ValueError("give point_masses and point_arclengths together")
    masses = jnp.zeros((0,), dtype) if point_masses is None else jnp.asarray(point_masses, dtype)
    at = jnp.zeros((0,), dtype) if point_arclengths is None else jnp.asarray(point_arclengths,
                                                                            dtype)
    if masses.ndim != 1 or at.shape != masses.shape:
        raise ValueError(f"point_masses and point_arclengths must both have shape (K,), got "
                         f"{masses.shape} and {at.shape}")
    m = _concrete(masses)
    if m is not None and not np.all(np.isfinite(m) & (m >= 0)):
        raise ValueError("point_masses must be finite and >= 0 (kg)")
    if clamp is None:
        clamp = curve[:, 0]
    else:
        clamp = jnp.asarray(clamp, dtype)
        if clamp.shape == (3,):
            clamp = jnp.broadcast_to(clamp, (b, 3))
        if clamp.shape != (b, 3):
            raise ValueError(f"clamp must have shape (3,) or ({b}, 3), got {clamp.shape}")
    out = _weight_batch(curve, clamp, density, masses, at, gravity)
    return jax.tree_util.tree_map(lambda a: a[0], out) if single else out


def centre_of_mass(curve, density=1.0, point_masses=None, point_arclengths=None):
    """Centre of mass of each frame's cable: (B, 3) or (3,) metres.

    ``curve`` (B, S, 3) or (S, 3) metres; ``density`` kg/m (it matters only beside point
    masses); ``point_masses`` (K,) kg at ``point_arclengths`` (K,) m. See :func:`weight`.
    """
    return weight(curve, density, point_masses=point_masses,
                  point_arclengths=point_arclengths).centre_of_mass
