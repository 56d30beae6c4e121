"""Gradient-safe geometry: norms, divisions and angles that keep finite gradients.

``jnp.where`` evaluates both branches and differentiates both, so a NaN on the unused
side (a norm of a zero vector, ``sin x / x`` at 0) poisons the gradient. Each function
here feeds the dangerous operation a harmless value where it is not used (the
"double where").
"""

from __future__ import annotations

import jax.numpy as jnp

__all__ = ["safe_norm", "safe_normalize", "safe_div", "sinc_arc", "safe_arccos"]

_TINY = 1e-12


def safe_norm(x, axis=-1, keepdims=False, eps=_TINY):
    """Euclidean norm along ``axis`` whose gradient is 0 (not NaN) at ``x = 0``."""
    sq = jnp.sum(x * x, axis=axis, keepdims=keepdims)
    nonzero = sq > eps * eps
    return jnp.where(nonzero, jnp.sqrt(jnp.where(nonzero, sq, 1.0)), 0.0)


def safe_normalize(x, axis=-1, eps=_TINY):
    """``x / |x|`` along ``axis``; zero vectors map to zero with a finite gradient."""
    n = safe_norm(x, axis=axis, keepdims=True, eps=eps)
    return x / jnp.where(n > 0, n, 1.0)


def safe_div(num, den, eps=_TINY):
    """``num / den`` where ``|den| > eps``, else 0, with finite gradients on both sides."""
    ok = jnp.abs(den) > eps
    return jnp.where(ok, num / jnp.where(ok, den, 1.0), 0.0)


def sinc_arc(theta):
    """``sin(theta) / theta``, equal to 1 at ``theta = 0``, with a finite gradient there.

    This is the PCC locus ``rho*(theta) / delta_L``: the chord of an arc of unit length
    whose end tangent has turned by ``2 theta``.
    """
    small = jnp.abs(theta) < 1e-4
    t = jnp.where(small, 1.0, theta)
    # Taylor series below the threshold: 1 - t^2/6 + t^4/120.
    t2 = theta * theta
    return jnp.where(small, 1.0 - t2 / 6.0 + t2 * t2 / 120.0, jnp.sin(t) / t)


def safe_arccos(c, eps=1e-7):
    """``arccos`` of ``c`` clipped into ``[-1 + eps, 1 - eps]``: finite value and gradient."""
    return jnp.arccos(jnp.clip(c, -1.0 + eps, 1.0 - eps))
