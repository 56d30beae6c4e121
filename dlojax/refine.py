"""Refinement of the markers under known length and least bending (optax, batched).

The spline through the observed markers only interpolates: across a hidden gap it cuts
the corner, and its spans have whatever length the data give them. Refinement moves all N
markers (the hidden ones start where that spline puts them) to minimise

    E(X) = 1/2 sum_obs |X_k - P_k|^2 / sigma^2                     (data)
         + 1/2 sum_k ((l_k(X) - g_k) / sigma_l)^2                  (length)
         + 1/2 w_b * h * integral kappa(s)^2 ds                    (bending)

where ``l_k`` is the arc length of span k of the natural spline through X in arc length,
``g_k`` the known gap, ``h`` the mean gap and ``kappa`` the curvature of that spline.

Weights from first principles (``RefineParams`` defaults):

- data: the tracker's per-coordinate noise std ``sigma`` (0.25 mm, Polaris class), so the
  term is a chi-square, ~3/2 per observed marker at the truth;
- length: ``sigma_l = sigma``: a gap is known at least as well as one detection
  measures it (the span length of a fit through two noisy markers scatters by
  ``sqrt(2) sigma``), so the known spacing sharpens the fit along the cable;
- bending: dimensionless, ``w_b h integral kappa^2 ds``. A span that turns by ``phi = kappa h``
  costs ``w_b phi^2 / 2``, so ``1 / sqrt(w_b)`` is a tolerance on the turning angle per
  gap. It must sit well above the angle resolution of the data, ``~ 2 sigma / h`` (8e-3
  rad for 16 markers on 1 m), or it would straighten observed shapes; and it must not be
  so loose that, across a hidden gap where no data term acts, it stops choosing among
  the length-satisfying shapes the least bent one (the elastica's principle, what fills
  a gap) or leaves that choice ill-conditioned for a fixed number of steps. The default
  ``w_b = 100`` (a 0.1 rad tolerance) is an order of magnitude above the data's angle
  resolution for 8-32 markers per metre; a tenfold stronger weight measurably biases
  observed markers, a hundredfold weaker one leaves gaps poorly filled.

Optimisation: a fixed number of optax steps under ``lax.scan`` (Adam with a cosine-decayed
learning rate by default: 100 steps from 0.02 h to 2e-4 h), vmapped over frames. With the
length tolerance at its final value from the start, the problem is stiff: a hidden
marker's distances to its neighbours are pinned to ~sigma while its sideways position is
set only by the weak bending term, and Adam needs ~1000 steps to settle it. Penalty
continuation removes that: the length tolerance starts 100 times looser (``relax_decades
= 2``: 25 mm for the default noise, a fraction of any spacing) and tightens geometrically
over the first half of the steps, so the gap is arranged by bending first and then pulled
to length. 100 such steps reach a lower energy than 1000 plain ones (measured on 1 m
cables with 16 and 8 markers and hidden bursts). The variables are displacements
from the initial spline in units of the mean gap, so the step size is relative to the
spacing and float32 keeps ~1e-7 h resolution. With every marker a knot at fixed arc
lengths the spline is linear in the markers (:class:`SplineBasis`), so one step costs two
small matrix products and the quadrature.
"""

from __future__ import annotations

import dataclasses
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import optax

from dlojax import spline as sp
from dlojax.geometry import safe_div, safe_norm

__all__ = [
    "RefineParams",
    "RefineResult",
    "SplineBasis",
    "energy_terms",
    "residuals",
    "spline_basis",
    "refine",
    "refine_frame",
]


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class RefineParams:
    """Weights (pytree leaves, differentiable) and the optimiser setup (static).

    Attributes:
        noise_std: per-coordinate noise of a detection, metres (data term scale).
        length_std: tolerance of each span's arc length, metres; ``None`` = ``noise_std``.
        bending_weight: dimensionless weight ``w_b`` of ``h * integral kappa^2 ds``;
            ``1 / w_b`` is the variance of the turning angle per gap (radians^2) that costs
            one sigma: the default 100 is a 0.1 rad tolerance (see the module docstring).
        steps: number of optimiser steps (static).
        learning_rate: initial step size in units of the mean gap (static); decays by a
            cosine schedule to ``final_fraction`` of it.
        final_fraction: end of the schedule, relative (static).
        nodes: Gauss-Legendre nodes per span for lengths and bending (static).
        optimizer: an ``optax.GradientTransformation`` to use instead of the default Adam
            schedule (static; it sees displacements in units of the mean gap;
            ``optax.lbfgs`` works too: the step passes ``value``/``grad``/``value_fn``).
        relax_decades: penalty continuation (static): the length tolerance starts this
            many decades looser and tightens geometrically to ``length_std`` over the
            first ``relax_fraction`` of the steps; 0 turns it off.
        relax_fraction: see ``relax_decades`` (static).
    """

    noise_std: Any = 0.25e-3
    length_std: Any = None
    bending_weight: Any = 100.0
    steps: int = dataclasses.field(default=100, metadata=dict(static=True))
    learning_rate: float = dataclasses.field(default=0.02, metadata=dict(static=True))
    final_fraction: float = dataclasses.field(default=0.01, metadata=dict(static=True))
    nodes: int = dataclasses.field(default=6, metadata=dict(static=True))
    relax_decades: float = dataclasses.field(default=2.0, metadata=dict(static=True))
    relax_fraction: float = dataclasses.field(default=0.5, metadata=dict(static=True))
    optimizer: Any = dataclasses.field(default=None, metadata=dict(static=True))

    def __post_init__(self):
        if not isinstance(self.steps, int) or self.steps < 0:
            raise ValueError(f"steps must be a non-negative integer, got {self.steps!r}")
        if not isinstance(self.nodes, int) or self.nodes < 1:
            raise ValueError(f"nodes must be a positive integer, got {self.nodes!r}")

    def make_optimizer(self) -> optax.GradientTransformation:
        if self.optimizer is not None:
            return self.optimizer
        sched = optax.cosine_decay_schedule(
            self.learning_rate, max(self.steps, 1), alpha=self.final_fraction
        )
        # eps_root keeps the square root differentiable where a gradient is exactly zero
        # (a straight cable), so gradients through the refinement stay finite.
        return optax.adam(sched, eps_root=1e-12)


class RefineResult(NamedTuple):
    """Refined markers and how far each constraint is from satisfied (batched with B).

    Attributes:
        markers: float (B, N, 3), metres.
        data_rms: float (B,): RMS distance of observed markers from their detections, m.
        length_error: float (B,): spline length minus the known length, metres.
        span_rms: float (B,): RMS of span length minus gap, metres.
        bending: float (B,): integral of squared curvature, 1/metre.
        loss_start, loss_end: float (B,): energy E before and after refinement.
    """

    markers: jax.Array
    data_rms: jax.Array
    length_error: jax.Array
    span_rms: jax.Array
    bending: jax.Array
    loss_start: jax.Array
    loss_end: jax.Array


class SplineBasis(NamedTuple):
    """Linear maps from the N markers to the natural spline's derivatives at quadrature nodes.

    With every marker a knot at fixed arc lengths, the natural spline is linear in the
    markers: ``dy/ds`` and ``d2y/ds2`` at the Gauss-Legendre nodes are fixed (Q, N)
    matrices times X (N, 3). Built once per batch (they depend only on ``s``), they turn
    each refinement step into two small matrix products.

    Attributes:
        vel, acc: float (N-1, G, N).
        weights: float (N-1, G): quadrature weights times the half-width of each span.
    """

    vel: jax.Array
    acc: jax.Array
    weights: jax.Array


def spline_basis(s, nodes: int = 6) -> SplineBasis:
    """The :class:`SplineBasis` for knots ``s`` (N,) and ``nodes`` per span (static)."""
    s = jnp.asarray(s)
    n = s.shape[0]
    gx, gw = sp.gauss_legendre(nodes)
    lo, hi = s[:-1], s[1:]
    half = 0.5 * (hi - lo)
    q = (0.5 * (hi + lo))[:, None] + half[:, None] * jnp.asarray(gx, s.dtype)[None, :]

    def derivs(y):
        _, v, a = sp.evaluate_frame(sp.fit_frame(s, y[:, None] * jnp.ones((1, 3), s.dtype)),
                                    q.reshape(-1), derivs=2)
        return jnp.stack([v[:, 0], a[:, 0]])

    jac = jax.jacfwd(derivs)(jnp.zeros((n,), s.dtype))  # (2, Q, N)
    shape = (n - 1, nodes, n)
    return SplineBasis(
        vel=jac[0].reshape(shape),
        acc=jac[1].reshape(shape),
        weights=half[:, None] * jnp.asarray(gw, s.dtype)[None, :],
    )


def _geometry(x, basis: SplineBasis):
    """Span lengths (N-1,) and integral of kappa^2 ds of the natural spline through x."""
    vel = jnp.einsum("jgn,nc->jgc", basis.vel, x)
    acc = jnp.einsum("jgn,nc->jgc", basis.acc, x)
    speed = safe_norm(vel)
    cross = jnp.cross(vel, acc)
    # kappa^2 ds = |v x a|^2 / |v|^6 * |v| dt
    k2ds = safe_div(jnp.sum(cross * cross, axis=-1), speed**5)
    lengths = jnp.sum(speed * basis.weights, axis=-1)
    bending = jnp.sum(k2ds * basis.weights)
    return lengths, bending


def energy_terms(x, p, mask, s, params: RefineParams, basis: SplineBasis | None = None,
                 length_relax=1.0):
    """The three terms of E for one frame (each already weighted), and raw residuals.

    Args:
        x: float (N, 3): marker positions, metres.
        p: float (N, 3): detections at each slot (ignored where not ``mask``).
        mask: bool (N,): slot observed.
        s: float (N,): arc length of each slot.
        params: :class:`RefineParams`.
        basis: :func:`spline_basis` of ``s`` (built here if ``None``).

    Returns:
        dict with ``data``, ``length``, ``bending`` (weighted energies), ``lengths``
        (N-1,) span lengths, ``bending_raw`` (integral kappa^2 ds), ``sq`` (N,) squared
        data distances.
    """
    sigma = jnp.asarray(params.noise_std, x.dtype)
    sigma_l = sigma if params.length_std is None else jnp.asarray(params.length_std, x.dtype)
    sigma_l = sigma_l * length_relax
    gaps = jnp.diff(s)
    h = jnp.mean(gaps)
    d = jnp.where(mask[:, None], x - jnp.where(mask[:, None], p, 0.0), 0.0)
    sq = jnp.sum(d * d, axis=-1)
    basis = spline_basis(s, params.nodes) if basis is None else basis
    lengths, bend = _geometry(x, basis)
    return dict(
        data=0.5 * jnp.sum(sq) / sigma**2,
        length=0.5 * jnp.sum(((lengths - gaps) / sigma_l) ** 2),
        bending=0.5 * params.bending_weight * h * bend,
        lengths=lengths,
        bending_raw=bend,
        sq=sq,
    )


def _energy(x, p, mask, s, params, basis, length_relax=1.0):
    t = energy_terms(x, p, mask, s, params, basis, length_relax)
    return t["data"] + t["length"] + t["bending"]


def refine_frame(x0, p, mask, s, params: RefineParams = RefineParams(),
                 basis: SplineBasis | None = None):
    """Refine one frame. Shapes as in :func:`energy_terms`; ``x0`` (N, 3) the start.

    Returns ``(markers (N, 3), diagnostics dict of scalars)``.
    """
    opt = params.make_optimizer()
    basis = spline_basis(s, params.nodes) if basis is None else basis
    scale = jnp.mean(jnp.diff(s))
    p = jnp.where(mask[:, None], p, 0.0)

    def loss(z, relax=1.0):
        return _energy(x0 + scale * z, p, mask, s, params, basis, relax)

    z0 = jnp.zeros_like(x0)
    state0 = opt.init(z0)

    opt = optax.with_extra_args_support(opt)

    n_relax = max(int(params.steps * params.relax_fraction), 1)

    def step(carry, i):
        z, state = carry
        # Penalty continuation: the length tolerance starts `relax_decades` looser and
        # tightens geometrically to its value over the first `relax_fraction` of the steps.
        frac = jnp.clip(1.0 - i / n_relax, 0.0, 1.0)
        relax = 10.0 ** (params.relax_decades * frac)
        fn = lambda zz: loss(zz, relax)  # noqa: E731
        v, g = jax.value_and_grad(fn)(z)
        # Line-search optimisers (optax.lbfgs) read value / grad / value_fn; others
        # ignore them.
        upd, state = opt.update(g, state, z, value=v, grad=g, value_fn=fn)
        return (optax.apply_updates(z, upd), state), None

    (z, _), _ = jax.lax.scan(step, (z0, state0), jnp.arange(params.steps, dtype=x0.dtype))
    x = x0 + scale * z
    # Adam's normalised steps never stop dead: started at (or near) the optimum it can
    # end a hair worse than it began. Keep the better of start and end.
    e0, e1 = loss(z0), loss(z)
    x = jnp.where(e1 <= e0, x, x0)
    r = residuals(x, p, mask, s, params, basis)
    diag = dict(data_rms=r["data_rms"], length_error=r["length_error"],
                span_rms=r["span_rms"], bending=r["bending"], loss_start=e0,
                loss_end=r["energy"])
    return x, diag


def residuals(x, p, mask, s, params: RefineParams, basis: SplineBasis | None = None):
    """How far one frame's markers are from each constraint (shapes as in
    :func:`energy_terms`).

    Returns a dict of scalars: ``data_rms`` (RMS distance of observed markers from their
    detections, m), ``length_error`` (spline length minus the known length, m),
    ``span_rms`` (RMS of span length minus gap, m), ``bending`` (integral of kappa^2 ds,
    1/m) and ``energy`` (E).
    """
    t = energy_terms(x, p, mask, s, params, basis)
    n_obs = jnp.maximum(jnp.sum(mask), 1)
    return dict(
        data_rms=jnp.sqrt(jnp.sum(t["sq"]) / n_obs),
        length_error=jnp.sum(t["lengths"]) - (s[-1] - s[0]),
        span_rms=jnp.sqrt(jnp.mean((t["lengths"] - jnp.diff(s)) ** 2)),
        bending=t["bending_raw"],
        energy=t["data"] + t["length"] + t["bending"],
    )


def refine(x0, points, mask, s, params: RefineParams | None = None) -> RefineResult:
    """Batched refinement.

    Args:
        x0: float (B, N, 3): starting markers (e.g. the spline through the observed ones).
        points: float (B, N, 3): detection at each slot (anything where hidden).
        mask: bool (B, N): slot observed.
        s: float (N,): arc length of each slot (``spec.arclengths``).
        params: :class:`RefineParams` (default weights if ``None``).

    Returns:
        :class:`RefineResult`.
    """
    params = RefineParams() if params is None else params
    x0 = jnp.asarray(x0)
    if x0.ndim != 3 or x0.shape[-1] != 3:
        raise ValueError(f"x0 must have shape (B, N, 3), got {x0.shape}")
    s = jnp.asarray(s, x0.dtype)
    basis = spline_basis(s, params.nodes)
    x, diag = jax.vmap(lambda a, b, c: refine_frame(a, b, c, s, params, basis))(
        x0, jnp.asarray(points, x0.dtype), jnp.asarray(mask, bool)
    )
    return RefineResult(markers=x, **diag)
