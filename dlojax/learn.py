"""Learning the field's parameters from frames, with or without labels.

The walk of :func:`dlojax.labeling.label` scores each step by the gains of
:func:`dlojax.field.candidate_gain`. Given the true chain of a frame (its ``order``), every
step's context (the last chain points, the slot, the visited rows) is known, so all steps
of all frames are independent: the loss is a ``vmap`` over steps and frames, no greedy
argmax in the gradient path (teacher forcing).

The negative log-likelihood of the true chain has two parts, per step ``t`` from the chain
point at slot ``s_t`` to the next visible one at ``s_{t+1}``:

- selection: ``-log softmax([gains of the unvisited detections, null])[true]``, the walk's
  own logits (:func:`dlojax.field.candidate_gain`: field log-likelihood, bending prior,
  the occlusion penalty of the markers a step skips, the outlier penalty it saves; from
  the second step on, each candidate's smooth reading and its kink reading,
  :func:`dlojax.field.kink_gain`, as a mixture) against "stop here"
  (:func:`dlojax.field.null_logit`, the occlusion penalty of the slots left); the last
  step's target is "stop". Hidden markers enter through the skips,
  ghosts, merged detections and the non-neighbours of looped cables as competitors of the
  true candidate (and of "stop" at the end of the chain). With ``same_skip`` only the
  detections the walk would reach with the true step's skip compete (the labels fix
  which markers are hidden): a local softmax cannot see that skipping a detected marker
  leaves it unexplained, which the walk's chain score charges. The fits use it by
  default: with every skip competing, the fitted field must make the skipping candidates
  lose locally, which the walk does not need, and it labelled looped cables worse than
  the hand-set defaults (measured on simulated recordings while choosing).
  This term fits the
  penalties and the bending weight; it saturates once the true candidate wins clearly,
  so alone it does not fix the scale of Sigma.
- density: ``-log N(e; 0, n^T Sigma n)`` of the true next detection, its residual ``e =
  r - sinc(theta)`` from the PCC locus (the field's Sampson distance) with the proper
  one-dimensional normaliser: the maximum-likelihood term for Sigma. It counts the steps
  where the Gaussian is a calibrated model of the sensor noise: one-slot steps with a
  circle tangent through three consecutive markers (the first step of a chain has no
  tangent, the candidate is put on the locus and ``e = 0``; a tangent or step across a
  hidden gap carries model error that ``k Sigma`` does not describe). ``density_weight``
  defaults to 0 in the fits: on cables that are not piecewise circular the model's error
  is heavy-tailed, and the maximum-likelihood Sigma then makes the walk break chains at
  long gaps (measured on simulated recordings); use 1 to fit the noise model.

``sigma_L`` (the connectivity slack) is a hard gate of the walk: its gradient is zero, so
it is not optimised; the fit holds it at the value derived from geometry and the nominal
tracker noise (:func:`dlojax.field.default_params`), so which true steps are in the walk's
reach does not depend on the start (``refit_slack`` sets it afterwards from the fitted
Sigma instead).

The fit is well posed by a weak prior (:func:`default_prior`): the selection term is a
conditional likelihood that, on steps where the true candidate wins clearly, keeps
improving as the field narrows and as stopping becomes dearer, and sees Sigma's three
entries only through ``n^T Sigma n`` over the small angles of real steps. Minibatch Adam
from starts 5x off in either direction ended at very different points of these flat
valleys; full-batch Newton without a prior converges but still ends at start-dependent
outlier penalties and correlations. The prior, centred on the derived parameters and
counted once against the sum over all steps, decides only those directions, and
:func:`fit_supervised` reaches a minimum by damped Newton on the free coordinates in tens
of iterations. Since the kink reading entered the
selection term the minimum need not be unique: the kink and the residual's tail both
explain steps off the locus, and on frames with few such steps a start with a narrow
tail can end at a second minimum with a thinner one (tests/test_learn.py).

Reading the noise off Sigma: a chord between two points with noise ``sigma`` per
coordinate has length variance ``2 sigma^2``, so ``sigma = delta sqrt(v / 2)`` with ``v``
the field's residual variance ``n^T Sigma n``: at theta = 0 (``Sigma_rr``,
:func:`noise_from_params`) or averaged over the steps of some frames
(:func:`fitted_noise`, robust to how the fit splits ``v`` among Sigma's entries). It is
exact to first order where the cable is piecewise circular (arcs); elsewhere ``v`` also
holds the model's error and the relation gives an upper bound.
"""

from __future__ import annotations

import functools
import json
import math
from pathlib import Path
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax

from dlojax import field as F
from dlojax._ondisk import load_npz
from dlojax.calibrate import calibrated_spec
from dlojax.geometry import safe_arccos, safe_div, safe_norm, sinc_arc
from dlojax.spec import DLOSpec

__all__ = [
    "FitResult",
    "EMResult",
    "chain_loss",
    "frame_loss_terms",
    "fit_supervised",
    "fit_em",
    "consistent_frames",
    "span_consistent",
    "Prior",
    "default_prior",
    "log_prior",
    "scale_params",
    "set_slack",
    "noise_from_params",
    "fitted_noise",
    "save_params",
    "load_params",
    "load_fit",
]

_FORMAT = "dlojax.FieldParams"
_VERSION = 4
_SINCE_V2 = ("log_tail", "tail_logit")  # leaves a version-1 file lacks
_SINCE_V3 = ("log_kink",)  # leaves a version-2 file lacks
_SINCE_V4 = ("log_turn", "turn_logit")  # leaves a version-3 file lacks


class FitResult(NamedTuple):
    """Result of :func:`fit_supervised`.

    Attributes:
        params: the fitted :class:`dlojax.field.FieldParams` (slack set from Sigma).
        loss: the objective (chain NLL plus prior, nats per step) of every Newton
            iteration's start point, full batch; for ``method="adam"`` the minibatch loss
            per step (no prior).
        select: its selection part; density: its density part (same length).
        final_loss: loss of the fitted params on all frames (float), without the prior.
        stopped: why the fit stopped (``"converged"``, ``"no decrease"``,
            ``"max iterations"``, ``"non-finite"``).
        iterations: Newton iterations (or Adam steps) taken.
    """

    params: F.FieldParams
    loss: np.ndarray
    select: np.ndarray
    density: np.ndarray
    final_loss: float
    stopped: str = ""
    iterations: int = 0


class EMResult(NamedTuple):
    """Result of :func:`fit_em`.

    Attributes:
        params: the fitted parameters.
        history: one dict per round: ``round``, ``loss`` (final loss of the round's fit on
            its labels), ``changed`` (fraction of frames whose order changed against the
            previous round), ``ok`` (fraction of frames labelled), ``used`` (fraction
            refitted), ``losses`` (the objective per iteration of the round's fit),
            ``stopped`` (why the round's fit stopped), ``params`` (the parameters after
            the round's fit; absent from a skipped last round).
        stopped: why it stopped: ``"labels unchanged"``, ``"labels cycle"``,
            ``"relative loss change"`` or ``"max rounds"``.
        spec: the :class:`DLOSpec` the parameters were fitted with: with ``gaps``, one
            arc length per gap read from the recording (:mod:`dlojax.calibrate`); label
            with it.
    """

    params: F.FieldParams
    history: list
    stopped: str
    spec: DLOSpec | None = None


# ---------------------------------------------------------------------------------------
# The loss


def _locus_variance(theta, params: F.FieldParams):
    """``n^T Sigma n`` of the field's Sampson distance, as the walk uses it."""
    return F.locus_variance(F.dsinc(theta), params)


def _log_add(a, b):
    """``log(e^a + e^b)`` with a zero gradient where both are ``-inf`` (no candidate)."""
    m = jnp.maximum(a, b)
    fin = jnp.isfinite(m)
    m0 = jnp.where(fin, m, 0.0)
    s = jnp.exp(jnp.where(fin, a - m0, -jnp.inf)) + jnp.exp(jnp.where(fin, b - m0, -jnp.inf))
    return jnp.where(fin, m0 + jnp.log(jnp.where(fin, s, 1.0)), -jnp.inf)


def _chain(order):
    """Visible slots in slot order (N,), their rows (N,), and their count.

    Entries past the count are padding (hidden slots)."""
    n = order.shape[0]
    vis = order >= 0
    cslot = jnp.argsort(jnp.where(vis, jnp.arange(n), n + jnp.arange(n)))
    return cslot.astype(jnp.int32), order[cslot], jnp.sum(vis)


def frame_loss_terms(points, order, spec: DLOSpec, params: F.FieldParams,
                     max_skip: int | None = None,
                     same_skip: bool = False):
    """Per-step terms of the true chain's negative log-likelihood, one frame.

    Args:
        points: (M, 3) metres, NaN rows empty.
        order: (N,) int, row of each slot's detection, -1 where hidden.
        spec: the cable's :class:`DLOSpec`.
        params: :class:`dlojax.field.FieldParams`.
        max_skip: largest step in slots, as the walk's (None: any).
        same_skip: only detections at the true step's skip compete (see the module
            docstring; the fits' default); default here all detections.

    Returns:
        ``(sel, sel_w, dens, dens_w)``, each (N,): selection NLL and its weight (1 where
        step t exists and its true target is within the walk's reach), density NLL and its
        weight (1 where step t has a successor and a tangent). Weighted sums over frames,
        divided by the summed weights, give :func:`chain_loss`'s two parts.
    """
    m = points.shape[0]
    n = spec.n_markers
    valid = jnp.all(jnp.isfinite(points), axis=-1)
    pts = jnp.where(valid[:, None], points, 0.0)
    arcl = spec.arclengths.astype(pts.dtype)
    cslot, crow, v = _chain(order)
    crow_safe = jnp.clip(crow, 0, m - 1)
    in_chain = jnp.arange(n) < v
    rank = jnp.full((m,), n, jnp.int32).at[jnp.where(in_chain, crow_safe, m)].set(
        jnp.arange(n, dtype=jnp.int32), mode="drop")
    rel = cslot - cslot[0]

    def step(t):
        tm1 = jnp.maximum(t - 1, 0)
        tm2 = jnp.maximum(t - 2, 0)
        tp1 = jnp.minimum(t + 1, n - 1)
        cur, prev, prev2 = crow_safe[t], crow_safe[tm1], crow_safe[tm2]
        p0 = pts[cur]
        d = pts - p0
        rho = safe_norm(d)
        # The walk's two tangent rules: cone of the last chord (2 points, or right after
        # a step over hidden markers), circle (3+).
        chord = p0 - pts[prev]
        cn = safe_norm(chord)
        prev_arc = arcl[rel[t]] - arcl[rel[tm1]]
        a1 = F.inv_sinc(safe_div(cn, jnp.where(prev_arc > 0, prev_arc, 1.0)))
        cone = F.cone_theta(safe_div(chord, cn), a1, d, rho)
        tan = F.circle_tangent(pts[prev2], pts[prev], p0)
        circ = safe_arccos(safe_div(d @ tan, rho))
        gap1 = jnp.where(rel[t] > 0, arcl[rel[t]] - arcl[jnp.maximum(rel[t] - 1, 0)], 0.0)
        circle = (t >= 2) & ~F.stepped_over_hidden(prev_arc, gap1)
        theta = jnp.where(circle, circ, cone)
        mask = valid & (rank > t)
        g1, k1 = F.candidate_gain(rho, theta, mask, rel[t], arcl, params, max_skip)
        # the smooth reading's turn off the circle's direction, as the walk's rule reads it
        arc1 = arcl[jnp.clip(rel[t] + k1, 0, n - 1)] - arcl[rel[t]]
        cos_psi = F.turn_cos(d, rho, safe_div(chord, cn), tan, arc1, prev_arc)
        g1 = g1 - jnp.where(circle, F.turn_cost(cos_psi, params), 0.0)
        # or as a kink at the current marker (the walk's default rule, either, reads it
        # too): the two readings as a mixture, smooth in the parameters where the walk
        # takes the better one, so that the kink penalty can be fitted by Newton
        gk, _ = F.kink_gain(rho, F.next_gap(arcl, rel[t]), mask, params)
        k1 = jnp.where(gk > g1, 1, k1)
        g1 = _log_add(g1, gk)
        g0, k0 = F.candidate_gain(rho, None, mask, 0, arcl, params, max_skip)
        g = jnp.where(t == 0, g0, g1)
        kc = jnp.where(t == 0, k0, k1)
        has_next = t + 1 < v
        k_true = jnp.maximum(cslot[tp1] - cslot[t], 1)
        # Given the (known) skip, which detection is next: candidates of another skip
        # are judged by the walk's chain score, not locally (see the module docstring).
        if same_skip:
            g = jnp.where(has_next & (kc != k_true), -jnp.inf, g)
        null = F.null_logit(params, n - 1 - rel[t]).astype(g.dtype)
        logits = jnp.concatenate([g, null[None]])
        target = jnp.where(has_next, crow_safe[tp1], m)
        logp = jax.nn.log_softmax(logits)[target]
        sel_w = (t < v) & jnp.isfinite(logp)
        sel = jnp.where(sel_w, -jnp.where(jnp.isfinite(logp), logp, 0.0), 0.0)
        # Density of the true next detection at its true skip.
        j = crow_safe[tp1]
        k = k_true
        arc = arcl[cslot[tp1]] - arcl[cslot[t]]
        r = rho[j] / jnp.where(arc > 0, arc, 1.0)
        th = theta[j]
        e = r - sinc_arc(th)
        var = k.astype(pts.dtype) * _locus_variance(th, params)
        # Where the noise model is calibrated: a one-slot step with a circle tangent
        # through three consecutive markers (a tangent across a gap holds model error).
        dens_w = has_next & (t >= 2) & (cslot[tp1] - cslot[tm2] == 3)
        nll = -F.residual_log_density(e, var, params, k.astype(pts.dtype)) \
            + 0.5 * jnp.log(2.0 * math.pi * var)
        dens = jnp.where(dens_w, nll, 0.0)
        return sel, sel_w.astype(pts.dtype), dens, dens_w.astype(pts.dtype)

    return jax.vmap(step)(jnp.arange(n))


def _batch_terms(points, order, spec, params, max_skip, same_skip=False):
    sel, sw, dens, dw = jax.vmap(
        lambda p, o: frame_loss_terms(p, o, spec, params, max_skip, same_skip))(points, order)
    s = jnp.sum(sel) / jnp.maximum(jnp.sum(sw), 1.0)
    d = jnp.sum(dens) / jnp.maximum(jnp.sum(dw), 1.0)
    return s, d


def chain_loss(params: F.FieldParams, points, order, spec: DLOSpec, *,
               max_skip: int | None = None,
               select_weight: float = 1.0, density_weight: float = 1.0,
               same_skip: bool = False):
    """Negative log-likelihood of the true chains, nats per step (differentiable).

    Args:
        params: :class:`dlojax.field.FieldParams` (the argument to differentiate).
        points: (B, M, 3) metres, NaN rows empty.
        order: (B, N) int, the true row of each slot, -1 where hidden.
        spec: :class:`DLOSpec`.
        max_skip: largest step in slots (as :func:`dlojax.labeling.label`).
        select_weight, density_weight: weights of the two parts.

    Returns:
        Scalar ``select_weight * select + density_weight * density`` (each a mean over
        its steps).
    """
    s, d = _batch_terms(points, order, spec, params, max_skip, same_skip)
    return select_weight * s + density_weight * d


# ---------------------------------------------------------------------------------------
# Parameter helpers


def set_slack(params: F.FieldParams, n_sigma: float = 4.0) -> F.FieldParams:
    """``sigma_L`` set from the fitted Sigma and tail (:func:`dlojax.field.slack_of`:
    ``n_sigma`` standard deviations of ``r``'s core, two of its tail)."""
    s_r = jnp.exp(params.sigma_chol[0])
    sl = F.slack_of(s_r, F.tail_std(params), n_sigma)
    return params._replace(log_slack=jnp.log(sl).astype(params.log_slack.dtype))


def scale_params(params: F.FieldParams, factor: float) -> F.FieldParams:
    """Every positive quantity scaled by ``factor``: the standard deviations of Sigma
    (so Sigma by ``factor^2``), the slack, the penalties and the bending weight."""
    lf = math.log(factor)
    c = params.sigma_chol
    return F.FieldParams(
        sigma_chol=jnp.array([c[0] + lf, c[1], c[2] + lf], c.dtype),
        log_slack=params.log_slack + lf,
        log_occlusion=params.log_occlusion + lf,
        log_outlier=params.log_outlier + lf,
        log_bend=params.log_bend + lf,
        log_tail=params.log_tail + lf,
        tail_logit=params.tail_logit,
        log_kink=params.log_kink + lf,
        log_turn=params.log_turn + lf,
        turn_logit=params.turn_logit,
    )


@jax.jit
def _mean_locus_var(params, points, order, spec):
    th, w = jax.vmap(lambda p, o: _density_thetas(p, o, spec))(points, order)
    v = _locus_variance(th, params)
    return jnp.sum(jnp.where(w, v, 0.0)) / jnp.maximum(jnp.sum(w), 1)


def _density_thetas(points, order, spec):
    """theta (N,) of each density step of the true chain and its weight (N,) bool."""
    m = points.shape[0]
    n = spec.n_markers
    valid = jnp.all(jnp.isfinite(points), axis=-1)
    pts = jnp.where(valid[:, None], points, 0.0)
    cslot, crow, v = _chain(order)
    crow = jnp.clip(crow, 0, m - 1)

    def step(t):
        tm1, tm2, tp1 = jnp.maximum(t - 1, 0), jnp.maximum(t - 2, 0), jnp.minimum(t + 1, n - 1)
        p0 = pts[crow[t]]
        d = pts[crow[tp1]] - p0
        tan = F.circle_tangent(pts[crow[tm2]], pts[crow[tm1]], p0)
        th = safe_arccos(safe_div(d @ tan, safe_norm(d)))
        w = (t + 1 < v) & (t >= 2) & (cslot[tp1] - cslot[tm2] == 3)
        return th, w

    return jax.vmap(step)(jnp.arange(n))


def fitted_noise(params: F.FieldParams, points, order, spec: DLOSpec) -> float:
    """Tracker noise per coordinate (metres) that the fitted field implies on these frames.

    The field's variance of the residual from the locus, ``n^T Sigma n`` at each step's
    theta, averaged over the calibrated steps of the true chains (one-slot steps with a
    tangent from three consecutive markers, as in the density term), against the chord
    noise ``2 sigma^2 / delta^2``: ``sigma = delta sqrt(mean(n^T Sigma n) / 2)``. Unlike
    Sigma_rr alone (:func:`noise_from_params`) it does not depend on how the fit splits
    the variance between Sigma's entries, which one-dimensional residuals fix only
    loosely. Exact to first order on piecewise circular cables; elsewhere it also holds
    the model's error.
    """
    pts, o = _check_data(points, order, spec)
    v = float(_mean_locus_var(params, pts, o, spec))
    return float(spec.mean_spacing) * math.sqrt(v / 2.0)


def noise_from_params(params: F.FieldParams, spec: DLOSpec) -> float:
    """Tracker noise per coordinate (metres) implied by Sigma: ``delta sqrt(Sigma_rr / 2)``.

    Exact to first order where the cable is piecewise circular between markers (the
    residual from the locus is then the noise of the chord length, variance
    ``2 sigma^2 / delta^2``); on other shapes Sigma_rr also holds the model's error, and
    this is an upper bound.
    """
    s_rr = float(F.covariance(params)[0, 0])
    return float(spec.mean_spacing) * math.sqrt(s_rr / 2.0)


# ---------------------------------------------------------------------------------------
# Fitting


def _check_data(points, order, spec):
    if not isinstance(spec, DLOSpec):
        raise ValueError(f"spec must be a DLOSpec, got {type(spec).__name__}")
    pts = jnp.asarray(points)
    if pts.ndim != 3 or pts.shape[-1] != 3:
        raise ValueError(f"points must have shape (B, M, 3), got {pts.shape}")
    if not jnp.issubdtype(pts.dtype, jnp.floating):
        pts = pts.astype(jnp.float32)
    o = jnp.asarray(order)
    if o.shape != (pts.shape[0], spec.n_markers):
        raise ValueError(
            f"order must have shape ({pts.shape[0]}, {spec.n_markers}), got {o.shape}")
    if not jnp.issubdtype(o.dtype, jnp.integer):
        raise ValueError(f"order must be integer, got dtype {o.dtype}")
    o = o.astype(jnp.int32)
    if pts.shape[0] == 0:
        raise ValueError("need at least one frame")
    if int(jnp.max(o)) >= pts.shape[1]:
        raise ValueError("order holds a row index >= M")
    return pts, o


@functools.partial(jax.jit, static_argnames=("max_skip", "fixed_slack", "same_skip", "hold"))
def _fit_scan(params, points, order, idx, lr, weights, spec, max_skip, fixed_slack,
              same_skip=False, hold=()):
    opt = optax.adam(lr)
    state = opt.init(params)

    def loss_fn(p, pts, o):
        s, d = _batch_terms(pts, o, spec, p, max_skip, same_skip)
        return weights[0] * s + weights[1] * d, (s, d)

    def body(carry, ib):
        p, st = carry
        (loss, (s, d)), g = jax.value_and_grad(loss_fn, has_aux=True)(
            p, points[ib], order[ib])
        # The slack is a hard gate (zero gradient); keep it out of Adam's state.
        g = g._replace(log_slack=jnp.zeros_like(g.log_slack), **{
            leaf: jnp.zeros_like(getattr(g, leaf)) for name in hold
            for leaf in HOLD_GROUPS[name][1]})
        upd, st = opt.update(g, st, p)
        p = optax.apply_updates(p, upd)
        if not fixed_slack:
            p = set_slack(p)
        return (p, st), (loss, s, d)

    (params, _), hist = jax.lax.scan(body, (params, state), idx)
    return params, hist


@functools.partial(jax.jit, static_argnames=("max_skip", "same_skip"))
def _full_loss(params, points, order, spec, weights, max_skip, same_skip=False):
    s, d = _batch_terms(points, order, spec, params, max_skip, same_skip)
    return weights[0] * s + weights[1] * d


# ---------------------------------------------------------------------------------------
# The prior and the full-batch Newton fit

HOLD_GROUPS = {
    "sigma": ((0, 1, 2), ("sigma_chol",)),
    "penalties": ((3, 4), ("log_occlusion", "log_outlier")),
    "bend": ((5,), ("log_bend",)),
    "tail": ((6, 7), ("log_tail", "tail_logit")),
    "kink": ((8,), ("log_kink",)),
    "turn": ((9, 10), ("log_turn", "turn_logit")),
}
"""Parameters a fit can hold at their start (``hold=``): each group's coordinates of the
fitted vector (:func:`_to_vec`) and its leaves of :class:`dlojax.field.FieldParams`."""


def _check_hold(hold):
    hold = (hold,) if isinstance(hold, str) else tuple(hold)
    bad = [h for h in hold if h not in HOLD_GROUPS]
    if bad:
        raise ValueError(f"hold takes names of {tuple(HOLD_GROUPS)}, got {bad}")
    return tuple(sorted(set(hold)))


# The fit moves these eleven coordinates; the slack is a hard gate (zero gradient), held.
def _to_vec(p: F.FieldParams):
    return jnp.concatenate([p.sigma_chol, p.log_occlusion[None], p.log_outlier[None],
                            p.log_bend[None], p.log_tail[None], p.tail_logit[None],
                            p.log_kink[None], p.log_turn[None], p.turn_logit[None]])


def _from_vec(v, log_slack) -> F.FieldParams:
    return F.FieldParams(sigma_chol=v[:3], log_slack=log_slack, log_occlusion=v[3],
                         log_outlier=v[4], log_bend=v[5], log_tail=v[6], tail_logit=v[7],
                         log_kink=v[8], log_turn=v[9], turn_logit=v[10])


class Prior(NamedTuple):
    """A Gaussian prior on the free coordinates of the parameters (see :func:`default_prior`).

    Attributes:
        center: (11,) ``[log l11, l21, log l22, log occlusion, log outlier, log bend,
            log tau, tail logit, log kink, log turn, turn logit]``.
        scale: (11,) standard deviation of each coordinate.
    """

    center: jax.Array
    scale: jax.Array


def default_prior(spec: DLOSpec | None = None, noise_std: float = F.NOISE_STD,
                  log_std: float = 1.0) -> Prior:
    """The weak prior of the fits, centred on the parameters derived from geometry and the
    tracker noise (:func:`dlojax.field.default_params`).

    Every positive quantity (the two standard deviations of Sigma's Cholesky factor, the
    occlusion and outlier penalties, the bending weight) is log-normal around its derived
    value with ``log_std`` (1: the derivations are order-of-magnitude arguments, right
    within a factor of e at one standard deviation); the off-diagonal ``l21`` is normal
    around 0 with the derived ``sqrt(Sigma_tt)`` as its standard deviation (a correlation
    of about +-0.7 at one standard deviation); the tail's logit is normal around its
    derived value with ``log_std`` too (a weight of 0.2 then spans about 0.08-0.4). It
    enters the fit as a proper prior: its
    negative log-density is added to the summed negative log-likelihood of all steps (so
    to the per-step mean divided by the number of steps), which makes it negligible where
    the frames determine a parameter and decisive where they do not.

    Why a prior at all: the selection term is a conditional (discriminative) likelihood.
    Where the true candidate wins clearly, it keeps decreasing as the field narrows and
    as "stop" becomes dearer (the outlier penalty grows): on separable steps it has no
    finite minimum in those directions, and Sigma's three entries are seen only through
    ``n^T Sigma n`` over the small angles of real steps. Without a prior, fits from
    different starts end at different points of these flat valleys.
    """
    c = _to_vec(F.default_params(spec, noise_std=noise_std))
    s = jnp.full(c.shape, float(log_std), jnp.float32)
    s = s.at[1].set(jnp.exp(c[2]))
    return Prior(center=c.astype(jnp.float32), scale=s)


def _prior_nll(vec, center, scale):
    z = (vec - center) / scale
    return 0.5 * jnp.sum(z * z)


def log_prior(params: F.FieldParams, prior: Prior):
    """Negative log-density (nats, up to a constant) of ``params`` under ``prior``."""
    return _prior_nll(_to_vec(params), prior.center, prior.scale)


@functools.partial(jax.jit, static_argnames=("max_skip", "same_skip"))
def _objective(vec, log_slack, points, order, spec, weights, center, scale, n_steps,
               max_skip, same_skip):
    p = _from_vec(vec, log_slack)
    s, d = _batch_terms(points, order, spec, p, max_skip, same_skip)
    return weights[0] * s + weights[1] * d + _prior_nll(vec, center, scale) / n_steps, (s, d)


@functools.partial(jax.jit, static_argnames=("max_skip", "same_skip"))
def _newton_parts(vec, log_slack, points, order, spec, weights, center, scale, n_steps,
                  max_skip, same_skip):
    def f(v):
        return _objective(v, log_slack, points, order, spec, weights, center, scale,
                          n_steps, max_skip, same_skip)

    # value and gradient from one forward pass; the Hessian by forward over reverse
    (val, (s, d)), g = jax.value_and_grad(f, has_aux=True)(vec)
    h = jax.jacfwd(jax.grad(lambda v: f(v)[0]))(vec)
    return val, s, d, g, h


def _newton_step(g, h, max_step):
    """Saddle-free Newton direction: ``-H^-1 g`` with H's eigenvalues taken in absolute
    value and floored (a direction of negative or vanishing curvature is still a descent
    direction), then cut to ``max_step`` in the log-parameters."""
    w, v = np.linalg.eigh(h)
    w = np.maximum(np.abs(w), max(1e-9, 1e-9 * float(np.max(np.abs(w)))))
    step = -v @ ((v.T @ g) / w)
    n = float(np.linalg.norm(step))
    if n > max_step:
        step *= max_step / n
    return step


def fit_supervised(points, order, spec: DLOSpec, params: F.FieldParams | None = None, *,
                   method: str = "newton", steps: int | None = None, tol: float = 1e-6,
                   prior: Prior | None = None, prior_weight: float = 1.0,
                   batch_size: int = 256, learning_rate: float = 0.05,
                   seed: int = 0, max_skip: int | None = None, select_weight: float = 1.0,
                   density_weight: float = 0.0, fixed_slack: bool = False,
                   same_skip: bool = True, refit_slack: bool = False,
                   hold: tuple = ()) -> FitResult:
    """Fit the field's parameters to frames of known order.

    The objective is the chain NLL of :func:`chain_loss` (nats per step) plus the weak
    prior of :func:`default_prior` (its negative log-density over the number of steps of
    the frames, i.e. the posterior mode): a well-posed minimum, the same from any start.

    Methods:
        ``"newton"`` (default): full-batch damped Newton on the six free coordinates
        (exact gradient and Hessian, eigenvalues in absolute value, backtracking line
        search). The data of a fit (thousands of frames) fit in memory and the parameter
        vector is tiny, so one Hessian costs a few gradients and the fit converges in
        tens of iterations whatever the conditioning; it stops when the Newton decrement
        (the predicted decrease, ``g^T H^-1 g / 2``) falls under ``tol`` nats per step,
        when the line search finds no decrease (float32 resolution), or after ``steps``
        iterations (default 50).
        ``"adam"``: optax Adam on minibatches of ``batch_size`` frames for ``steps``
        steps (default 300), for data that do not fit in memory; no convergence test.

    The slack ``sigma_L`` is a hard gate: it is held during the fit at the value of the
    prior's centre (4 standard deviations of ``r``, so which steps are in reach does not
    depend on the start), and set afterwards from the fitted Sigma by the same rule
    (unless ``fixed_slack``, which keeps the start's slack throughout).

    Args:
        points: (B, M, 3) metres, NaN rows empty.
        order: (B, N) int: the true row of each slot, -1 where hidden (e.g.
            :class:`dlojax.sensor.Observation` ``.order``).
        spec: :class:`DLOSpec`.
        params: start; default ``dlojax.field.default_params(spec)``.
        method: ``"newton"`` or ``"adam"``.
        steps: most Newton iterations, or Adam steps.
        tol: Newton's stopping threshold on the decrement, nats per step.
        prior: :class:`Prior`; default ``default_prior(spec)`` (nominal tracker noise).
        prior_weight: multiplies the prior's log-density (0: maximum likelihood).
        batch_size, learning_rate, seed: Adam's minibatches and step size.
        max_skip: as :func:`dlojax.labeling.label` (use the same value when labelling).
        select_weight, density_weight: weights of the two parts of the loss (see the
            module docstring: 0 for the density fits the labeling, 1 the noise model).
        same_skip: see :func:`frame_loss_terms`.
        fixed_slack: keep ``sigma_L`` as given instead of 4 std of ``r`` of the fitted Sigma.
        hold: names of :data:`HOLD_GROUPS` (``"sigma"``, ``"penalties"``, ``"bend"``,
            ``"tail"``) whose parameters stay as given.

    Returns:
        :class:`FitResult` (``loss``: the objective per Newton iteration, or the minibatch
        loss per Adam step).
    """
    pts, o = _check_data(points, order, spec)
    if method not in ("newton", "adam"):
        raise ValueError(f"method must be 'newton' or 'adam', got {method!r}")
    hold = _check_hold(hold)
    if steps is None:
        steps = 50 if method == "newton" else 300
    if int(steps) < 1:
        raise ValueError(f"steps must be >= 1, got {steps}")
    if int(batch_size) < 1:
        raise ValueError(f"batch_size must be >= 1, got {batch_size}")
    if float(prior_weight) < 0:
        raise ValueError(f"prior_weight must be >= 0, got {prior_weight}")
    if params is None:
        params = F.default_params(spec)
    if prior is None:
        prior = default_prior(spec)
    params = jax.tree_util.tree_map(lambda x: jnp.asarray(x, pts.dtype), params)
    w = jnp.asarray([select_weight, density_weight], pts.dtype)
    ms, ss = F.max_steps(spec.n_markers, max_skip), bool(same_skip)
    if method == "adam":
        return _fit_adam(pts, o, spec, params, int(steps), int(batch_size), learning_rate,
                         seed, ms, w, bool(fixed_slack), ss, hold)
    center = jnp.asarray(prior.center, pts.dtype)
    scale = jnp.asarray(prior.scale, pts.dtype) / math.sqrt(max(float(prior_weight), 1e-30))
    if float(prior_weight) == 0.0:
        scale = jnp.full_like(scale, jnp.inf)
    # The prior is one term against the sum over every step of the frames.
    n_steps = jnp.asarray(max(int(jnp.sum(o >= 0)), 1), pts.dtype)
    log_slack = (params.log_slack if fixed_slack
                 else set_slack(_from_vec(center, params.log_slack)).log_slack)
    args = (log_slack, pts, o, spec, w, center, scale, n_steps)
    vec = _to_vec(params)
    held = np.zeros(vec.shape[0], bool)
    for name in hold:
        held[list(HOLD_GROUPS[name][0])] = True
    hist, sel, den = [], [], []
    stopped = "max iterations"
    for _ in range(int(steps)):
        val, s, d, g, h = _newton_parts(vec, *args, max_skip=ms, same_skip=ss)
        val, g, h = float(val), np.asarray(g, np.float64), np.asarray(h, np.float64)
        # a held coordinate: no gradient, unit curvature and none shared, so no step
        g = np.where(held, 0.0, g)
        h = np.where(held[:, None] | held[None, :], np.diag(held.astype(float)), h)
        hist.append(val)
        sel.append(float(s))
        den.append(float(d))
        if not (np.isfinite(val) and np.all(np.isfinite(g)) and np.all(np.isfinite(h))):
            stopped = "non-finite"
            break
        step = np.where(held, 0.0, _newton_step(g, h, max_step=2.0))  # eigh may mix them
        slope = float(g @ step)
        if -0.5 * slope < tol:
            stopped = "converged"
            break
        t = 1.0
        for _ in range(30):
            cand = vec + jnp.asarray(t * step, vec.dtype)
            fv = float(_objective(cand, *args, max_skip=ms, same_skip=ss)[0])
            if np.isfinite(fv) and fv <= val + 1e-4 * t * slope:
                break
            t *= 0.5
        else:
            stopped = "no decrease"
            break
        vec = cand
    new = _from_vec(vec, log_slack)
    if refit_slack:
        new = set_slack(new)
    final = float(_full_loss(new, pts, o, spec, w, max_skip=ms, same_skip=ss))
    return FitResult(new, np.asarray(hist), np.asarray(sel), np.asarray(den), final,
                     stopped, len(hist))


def _fit_adam(pts, o, spec, params, steps, batch_size, learning_rate, seed, max_skip, w,
              fixed_slack, same_skip, hold=()):
    b = pts.shape[0]
    bs = min(batch_size, b)
    rng = np.random.default_rng(seed)
    per_epoch = b // bs
    n_epochs = -(-steps // per_epoch)
    idx = np.concatenate([rng.permutation(b)[: per_epoch * bs].reshape(per_epoch, bs)
                          for _ in range(n_epochs)])[:steps]
    new, (loss, s, d) = _fit_scan(params, pts, o, jnp.asarray(idx, jnp.int32),
                                  jnp.asarray(learning_rate, pts.dtype), w, spec,
                                  max_skip=max_skip, fixed_slack=fixed_slack,
                                  same_skip=same_skip, hold=hold)
    final = float(_full_loss(new, pts, o, spec, w, max_skip=max_skip, same_skip=same_skip))
    return FitResult(new, np.asarray(loss), np.asarray(s), np.asarray(d), final,
                     "max iterations", steps)


def span_consistent(points, order, spec: DLOSpec):
    """(B,) bool: the spline through the labelled detections has the cable's spacing.

    A labeling that puts detections at the wrong slots (a step to a side-by-side part of
    a looped cable, markers out of order) makes spans of the natural spline through the
    labelled detections, in slot order at their known arc lengths, miss their gaps by a
    good part of a spacing; a correct one misses by the sensor noise and the spline's
    model error. The decision is the midpoint for one span: the RMS over the N - 1 spans
    that one span off by half a spacing gives, ``delta / (2 sqrt(N - 1))`` (``delta`` the
    mean spacing). Independent of the field's parameters. Labelings wrong in a way that
    keeps the spacing pass: a chain broken off early (the spline fills the hidden slots at
    their arc lengths), a ghost taken for a marker it lies next to. A correct labeling of
    a turn tighter than the spline through the markers can follow fails.

    Args:
        points: (B, M, 3) metres, NaN rows empty; order: (B, N) int, -1 where hidden.
        spec: :class:`DLOSpec`.
    """
    from dlojax.reconstruction import reconstruct

    _, _, rec = reconstruct(points, order, spec, samples=2, refine=False)
    n = spec.n_markers
    lim = float(spec.mean_spacing) / (2.0 * math.sqrt(max(n - 1, 1)))
    return rec.ok & (rec.span_rms <= lim)


def consistent_frames(points, order):
    """(B,) bool: the labeling fills every slot or puts every detection on the chain.

    Args:
        points: (B, M, 3) metres, NaN rows empty; order: (B, N) int, -1 where no detection.
    """
    n_valid = jnp.sum(jnp.all(jnp.isfinite(points), axis=-1), axis=-1)
    n_lab = jnp.sum(order >= 0, axis=-1)
    return (n_lab == order.shape[-1]) | (n_lab == n_valid)


EM_HOLD = ("tail", "penalties", "kink", "turn")
"""What hard EM keeps at its start by default: the residual's tail (its weight and
width), the occlusion and outlier penalties and the kink penalty. Hard EM refits the
chains the current field labelled, and cannot see what that selection leaves out. The
tail stands for what the field does not model (a spacing off the nominal, curvature that
changes at a marker); the refitted chains' residuals are short-tailed by selection, so each round
would thin the tail and the next label less robustly. The penalties are pulled down by
the stops of chains the walk broke off (see :func:`fit_em`). The kink penalty, like
the tail, stands for steps the smooth readings miss: a chain the walk did not find
because it read no kink is not among the refitted ones; so for the turn prior: a chain
that turns where the prior says it should not was not found. Sigma, the bending weight
and the gaps are fitted (tests/test_learn.py checks the fitted field against the
nominal start)."""


def fit_em(points, spec: DLOSpec, params: F.FieldParams | None = None, *, rounds: int = 8,
           rtol: float = 1e-3, steps: int | None = None, tol: float = 1e-6,
           prior: Prior | None = None, prior_weight: float = 1.0, method: str = "newton",
           batch_size: int = 256, learning_rate: float = 0.05, seed: int = 0,
           max_skip: int | None = None, density_weight: float = 0.0, same_skip: bool = True,
           refit: str = "spans", calibrate: bool = True, gaps: bool = True,
           hold: tuple = EM_HOLD, label_kwargs: dict | None = None) -> EMResult:
    """Hard EM on unlabelled frames: label with the current parameters, refit, repeat.

    Each round labels every frame with :func:`dlojax.labeling.label` (frames it cannot
    label are left out of the refit), then fits the parameters to those orders by
    :func:`fit_supervised` from the current parameters, run to convergence (the
    full-batch Newton fit with the weak prior, so that each M-step reaches the maximum of
    the round's objective instead of stopping after a fixed number of steps). Stops when
    no frame's order changed (a fixed point), when every frame's order is that of two
    rounds before (a cycle: the next fit would repeat the one before; the last fit's
    parameters are kept), when the round's objective (chain NLL plus
    prior, nats per step) changed by less than ``rtol`` relative to the previous round's,
    or after ``rounds`` rounds.

    Which frames are refitted (``refit``): ``"spans"`` (default) keeps the labelled
    frames whose labeling reconstructs a cable of the known spacing
    (:func:`span_consistent`: the spline through the labelled detections misses the gaps
    by less than one span off by half a spacing would). The test is independent of the
    field, so a labeling the current parameters got wrong is not refitted as if it were
    right: on looped cables a wrong labeling steps between side-by-side parts, those
    steps lie off the field's locus, and refitting them as true steps widened Sigma round
    after round (measured on simulated training frames from parameters far too wide:
    Sigma ended far wider than the supervised fit's, and looped cables were labelled worse
    than with the hand-set defaults). It keeps the frames where the field is too narrow
    and breaks chains off (a short chain, the rest hidden, has consistent spans), so the
    evidence against a narrow field stays in the refit. On the same frames hard EM from
    starts too wide and too narrow then reached most of the supervised fit's accuracy gain
    (more than when every labelled frame was refitted), with Sigma wider than the
    supervised fit's (far narrower than refitting the wrong labelings left it), and
    occlusion and outlier penalties below the derived ones and the supervised fit's. The
    stops of broken-off chains pull the penalties down; they are also the evidence against
    a field too narrow: leaving the stop step of such labelings out of the refit brought the
    penalties and Sigma to the supervised values on some training frames, and on others
    kept a field 5x too narrow where it started (measured while choosing).
    ``"ok"`` keeps every frame the labeling could label (the former default).
    ``"consistent"`` keeps only the frames whose labeling fills every slot or puts every
    detection on the chain (a labeling that leaves a slot empty *and* a detection
    unexplained is more often a chain the walk broke off than a hidden marker beside a
    ghost). It selects a biased subset: it drops exactly the broken-off chains of a field
    too narrow, the field fitted to the rest narrows further, and on simulated training
    frames it collapsed to labelling few clean frames right, where ``"ok"`` and
    ``"spans"`` label them all.

    Calibration (``calibrate``, default on): the first round's M-step fits the full NLL
    (selection and density, whatever ``density_weight``), so that Sigma is first set from
    the data's own residuals from the locus (the density term is the maximum-likelihood
    term for Sigma, which the noise recovery shows reaches the same value from any start)
    rather than carried over from the start; the later rounds fit the selection term
    (``density_weight``) from there. The loss of that first round is not compared with
    the next one's by the stopping rule.

    Args:
        points: (B, M, 3) metres, NaN rows empty.
        spec, params, steps, tol, prior, prior_weight, method, batch_size, learning_rate,
            seed, max_skip, density_weight, same_skip: as :func:`fit_supervised` (per
            round).
        refit: ``"spans"``, ``"ok"`` or ``"consistent"``, see above.
        calibrate: fit the first round's M-step to the full NLL, see above.
        gaps: read every gap's arc length from the recording, see above.
        hold: parameters every round keeps at their start (see :data:`EM_HOLD`; names
            of :data:`HOLD_GROUPS`), ``()`` to fit them all.
        label_kwargs: extra keyword arguments of ``label`` (e.g. ``anchor``, ``options``:
            a :class:`dlojax.labeling.LabelOptions`, whose ``max_skip``, where None, is
            ``max_skip``).

    Returns:
        :class:`EMResult`.
    """
    from dlojax.labeling import DEFAULT_OPTIONS, label

    pts = jnp.asarray(points)
    if pts.ndim != 3 or pts.shape[-1] != 3:
        raise ValueError(f"points must have shape (B, M, 3), got {pts.shape}")
    if int(rounds) < 1:
        raise ValueError(f"rounds must be >= 1, got {rounds}")
    if refit not in ("spans", "ok", "consistent"):
        raise ValueError(f"refit must be 'spans', 'ok' or 'consistent', got {refit!r}")
    hold = _check_hold(hold)
    if params is None:
        params = F.default_params(spec)
    kw = dict(label_kwargs or {})
    opts = kw.get("options", DEFAULT_OPTIONS)
    # the refit's max_skip where the labeling's options leave it open
    kw["options"] = opts if opts.max_skip is not None else opts.replace(max_skip=max_skip)
    history = []
    prev_order = None
    older_order = None  # the orders two rounds back
    prev_loss = None
    moved = False  # whether the last round's gaps changed the spec
    stopped = "max rounds"
    for r in range(int(rounds)):
        lab = label(pts, spec, params, **kw)
        order = jnp.where(lab.labelled[:, None], lab.order, -1)
        changed = 1.0 if prev_order is None else float(jnp.mean(
            jnp.any(order != prev_order, axis=1)))
        keep = lab.labelled
        if refit == "spans":
            keep = keep & span_consistent(pts, order, spec)
        elif refit == "consistent":
            keep = keep & consistent_frames(pts, order)
        fit_order = jnp.where(keep[:, None], order, -1)
        if prev_order is not None and changed == 0.0 and not moved:
            history.append(dict(round=r, loss=prev_loss, changed=0.0,
                                ok=float(jnp.mean(lab.labelled)), used=float(jnp.mean(keep)),
                                losses=np.zeros(0), stopped="skipped"))
            stopped = "labels unchanged"
            break
        if older_order is not None and not moved and not bool(jnp.any(order != older_order)):
            history.append(dict(round=r, loss=prev_loss, changed=changed,
                                ok=float(jnp.mean(lab.labelled)), used=float(jnp.mean(keep)),
                                losses=np.zeros(0), stopped="skipped"))
            stopped = "labels cycle"
            break
        if gaps:
            new_spec = calibrated_spec(np.asarray(pts), np.asarray(fit_order), spec)
            moved = not np.allclose(np.asarray(new_spec.gaps), np.asarray(spec.gaps),
                                    rtol=1e-3, atol=0.0)
            spec = new_spec
        dw = 1.0 if (calibrate and r == 0) else density_weight
        res = fit_supervised(pts, fit_order, spec, params, method=method, steps=steps, tol=tol,
                             prior=prior, prior_weight=prior_weight, batch_size=batch_size,
                             learning_rate=learning_rate, seed=seed + r, max_skip=max_skip,
                             density_weight=dw, same_skip=same_skip, hold=hold)
        params = res.params
        loss = float(res.loss[-1]) if method == "newton" else res.final_loss
        history.append(dict(round=r, loss=loss, changed=changed,
                            ok=float(jnp.mean(lab.labelled)), used=float(jnp.mean(keep)),
                            losses=res.loss, params=params, spec=spec,
                            stopped=res.stopped))
        # The calibrating round's objective (with the density) is not comparable.
        comparable = not (calibrate and r == 1)
        if prev_loss is not None and comparable and not moved and abs(
                loss - prev_loss) <= rtol * max(abs(prev_loss), 1e-12):
            stopped = "relative loss change"
            break
        prev_loss = loss
        older_order, prev_order = prev_order, order
    return EMResult(params, history, stopped, spec)


# ---------------------------------------------------------------------------------------
# Files


def save_params(path, params: F.FieldParams, spec: DLOSpec | None = None,
                meta: dict | None = None) -> None:
    """Write parameters to an ``.npz``: one array per leaf (``param_<name>``), the format
    name and version, the spec it was fitted for (``n_markers``, ``spacing``) if given,
    and ``meta`` as JSON (e.g. how it was fitted)."""
    if not isinstance(params, F.FieldParams):
        raise ValueError(f"params must be a FieldParams, got {type(params).__name__}")
    out = {f"param_{k}": np.asarray(v, np.float64) for k, v in params._asdict().items()}
    out["format"] = np.array(_FORMAT)
    out["version"] = np.array(_VERSION)
    if spec is not None:
        out["n_markers"] = np.array(int(spec.n_markers))
        out["spacing"] = np.asarray(spec.spacing, np.float64)
    out["meta"] = np.array(json.dumps(meta or {}))
    with open(path, "wb") as f:
        np.savez(f, **out)


def load_fit(path):
    """Read a file written by :func:`save_params`.

    Returns:
        ``(params, spec, meta)``: :class:`dlojax.field.FieldParams` of float32 leaves, the
        :class:`DLOSpec` it was fitted for (or None) and the meta dict.

    Raises:
        FileNotFoundError: no such file.
        ValueError: the file is not a parameter file of a known version, lacks a leaf, or
            holds one that is not finite numbers of the leaf's shape (the message names
            the file).
    """
    if not Path(path).is_file():
        raise FileNotFoundError(f"parameter file '{path}' does not exist")
    try:
        z = load_npz(path)
    except (OSError, ValueError) as e:
        raise ValueError(f"'{path}' is not a dlojax parameter file (written by dlojax fit): "
                         f"{e}") from None
    fmt = z.get("format")
    if fmt is None or fmt.dtype.kind not in "US" or fmt.ndim or str(fmt) != _FORMAT:
        raise ValueError(f"'{path}' is not a dlojax parameter file (no format {_FORMAT!r}; "
                         f"it has: {', '.join(sorted(z)) or 'no arrays'})")

    def number(key, kinds="iu"):
        a = z[key]
        if a.dtype.kind not in kinds or a.size != 1 or not np.isfinite(a).all():
            raise ValueError(f"'{path}': '{key}' must be one number, got "
                             f"{a.item() if a.size == 1 else a.shape!r}")
        return a.item()

    if "version" not in z:
        raise ValueError(f"'{path}' is not a dlojax parameter file (no 'version')")
    version = int(number("version"))
    if version > _VERSION:
        raise ValueError(f"'{path}': parameter file version {version} is newer than this "
                         f"dlojax reads ({_VERSION})")
    leaves = {}
    ref = F.default_params()
    for name in F.FieldParams._fields:
        k = f"param_{name}"
        if k in z:
            a = z[k]
            want = np.shape(getattr(ref, name))
            if a.dtype.kind not in "fiu":
                raise ValueError(f"'{path}': parameter {name!r} must hold numbers, got "
                                 f"dtype {a.dtype}")
            if a.shape != want:
                raise ValueError(f"'{path}': parameter {name!r} has shape {a.shape}, "
                                 f"expected {want}")
            if not np.all(np.abs(a) <= np.finfo(np.float32).max):  # False for NaN too
                raise ValueError(f"'{path}': parameter {name!r} holds numbers that are not "
                                 f"finite ({a.tolist()})")
            leaves[name] = jnp.asarray(a, jnp.float32)
        elif name in _SINCE_V2 and version < 2:
            # a fit from before the residual's tail: it had none, so the default one
            leaves[name] = getattr(ref, name)
        elif name in _SINCE_V3 and version < 3:
            # a fit from before the kink reading: its walk read none, so the default
            leaves[name] = getattr(ref, name)
        elif name in _SINCE_V4 and version < 4:
            # a fit from before the turn prior: the default one
            leaves[name] = getattr(ref, name)
        else:
            raise ValueError(f"'{path}': missing parameter {name!r}")
    spec = None
    if "n_markers" in z:
        sp = z.get("spacing")
        if sp is None or sp.dtype.kind not in "fiu" or sp.ndim > 1:
            raise ValueError(f"'{path}': 'spacing' must be one number, or one a gap")
        try:
            spec = DLOSpec(int(number("n_markers")),
                           float(sp) if sp.ndim == 0 else sp.astype(float))
        except ValueError as e:
            raise ValueError(f"'{path}': its 'n_markers' and 'spacing' are no cable ({e})"
                             ) from None
    meta = {}
    if "meta" in z:
        try:
            meta = json.loads(str(z["meta"])) if z["meta"].dtype.kind in "US" else None
        except ValueError:
            meta = None
        if not isinstance(meta, dict):
            raise ValueError(f"'{path}': 'meta' is not the JSON object dlojax fit writes")
    return F.FieldParams(**leaves), spec, meta


def load_params(path) -> F.FieldParams:
    """The :class:`dlojax.field.FieldParams` of a file written by :func:`save_params`."""
    return load_fit(path)[0]
