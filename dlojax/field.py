"""The PCC probability field of PCLG and its learnable parameters.

A candidate ``q`` seen from the current chain point ``p`` with unit tangent ``t`` at ``p``
has polar coordinates ``rho = |q - p|`` and ``theta = angle(t, q - p)`` in ``[0, pi]``.
Under piecewise constant curvature an arc of length ``L`` leaving ``p`` along ``t`` ends on
the locus ``rho*(theta) = L sin(theta) / theta``. The measurement is Gaussian around that
locus in the dimensionless coordinates ``(r, theta)`` with ``r = rho / L``:

    log p(q | p) = max over mu in [0, pi] of log N([r, theta]; [sinc(mu), mu], Sigma)

(the Gaussian's core; see below for its tail).

The maximum over ``mu`` is taken in closed form to first order (the Sampson distance: the
Mahalanobis distance to the locus linearised at ``mu = theta``), which is exact on the
locus, smooth, and O(1) per pair instead of a grid over ``mu``:

    d^2 = (r - sinc(theta))^2 / (n^T Sigma n),   n = (1, -sinc'(theta)).

The residual ``e = r - sinc(theta)`` is not Gaussian on a real cable: markers placed by
hand sit some per cent off the nominal spacing, and a cable's curvature changes at the
markers (tape, stiff sections), which a tangent from the last points cannot foresee. A
Gaussian tight enough for the sensor noise then calls such a marker an outlier. The
residual's density is therefore a two-part mixture (:func:`residual_log_density`): a core
of variance ``n^T Sigma n`` (sensor noise and the constant-curvature model) and, with
weight ``w``, a tail whose variance adds ``tau^2`` (spacing error and unmodelled bending,
relative to the arc), so that a marker 15 % off the spacing costs a few nats, not twelve.

Making ``r`` relative to the arc length ``L`` keeps one parameter set valid for any
spacing and cable length; only the noise part of ``Sigma`` depends on ``noise / L``
(see :func:`default_params`).

Tangents: the walk estimates the tangent at the current point locally, from the circle
through the last three chain points (:func:`circle_tangent`), or from the last chord and
its known arc length (the cone rule, :func:`cone_theta`); the paper's rule reflects the
previous tangent across the chord (:func:`reflect`), which accumulates error.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import jax
import jax.numpy as jnp

from dlojax.geometry import safe_arccos, safe_div, safe_norm, safe_normalize, sinc_arc

__all__ = [
    "FieldParams",
    "default_params",
    "covariance",
    "slack",
    "reach",
    "occlusion_penalty",
    "outlier_penalty",
    "bend_weight",
    "tail_std",
    "tail_weight",
    "kink_penalty",
    "turn_cos",
    "turn_cost",
    "kink_gain",
    "next_gap",
    "residual_log_density",
    "inv_sinc",
    "fast_inv_sinc",
    "dsinc",
    "locus_variance",
    "log_likelihood",
    "free_angle_log_likelihood",
    "log_likelihood_matrix",
    "polar",
    "reflect",
    "circle_tangent",
    "circle_end_tangent",
    "cone_theta",
    "stepped_over_hidden",
    "skip_of",
    "max_steps",
    "step_logits",
    "null_logit",
]

# The default tracker noise (Polaris-class), metres per coordinate.
NOISE_STD = 0.25e-3

MERGE_OCCLUSIONS = 1.5
"""Occlusion penalties a line-of-sight merge is charged for its two hidden markers: one
event (two markers on one camera ray), dearer than one hidden marker, cheaper than two
independent ones. At two, the residual's tail made a merged detection read as a marker
off the spacing cheaper than the merge (measured on simulated recordings with merges)."""


class FieldParams(NamedTuple):
    """Learnable parameters of the field and the walk (a pytree; every leaf a float array).

    Attributes:
        sigma_chol: (3,) log-Cholesky factor of Sigma over (r, theta):
            ``[log l11, l21, log l22]``, ``Sigma = L L^T``, positive-definite by construction.
        log_slack: log of sigma_L / delta (the connectivity slack relative to the arc length).
        log_occlusion: log of the penalty (nats) per hidden marker (skipped inside the
            chain or missing at its ends).
        log_outlier: log of the penalty (nats) per detection that no chain explains.
        log_bend: log of the weight w of the bending prior ``-w theta^2`` per step.
        log_tail: log of tau, the standard deviation the residual's tail adds, relative
            to the arc (per spanned arc: a step of k arcs adds ``k tau^2``).
        tail_logit: logit of the tail's weight in the residual's mixture.
        log_kink: log of the penalty (nats) for reading a one-slot step as a kink at the
            current marker (:func:`kink_gain`, tangent rule ``"either"``).
        log_turn: log of the angular standard deviation (radians) of a chord about the
            direction the circle of the last two spans predicts (:func:`turn_cost`).
        turn_logit: logit of the weight of that prior's flat part: the steps where the
            curvature changes at the marker.
    """

    sigma_chol: jax.Array
    log_slack: jax.Array
    log_occlusion: jax.Array
    log_outlier: jax.Array
    log_bend: jax.Array
    log_tail: jax.Array
    tail_logit: jax.Array
    log_kink: jax.Array
    log_turn: jax.Array
    turn_logit: jax.Array


def default_params(
    spec=None,
    noise_std: float = NOISE_STD,
    model_r: float = 0.03,
    model_theta: float = 0.15,
    occlusion: float = math.log(10.0),
    outlier: float = 5.0,
    bend: float = 0.5,
    tail: float = 0.15,
    tail_weight: float = 0.3,
    kink: float = 2.5,
    turn: float = 0.3,
    turn_floor: float = 0.1,
) -> FieldParams:
    """Parameters derived from geometry and the tracker noise.

    ``Sigma`` is diagonal: ``var_r = (sqrt(2) noise / delta)^2 + model_r^2`` (a chord
    between two noisy points has sqrt(2) times the per-coordinate noise; ``model_r`` is the
    relative chord-length error of the constant-curvature assumption on a segment whose
    curvature varies) and ``var_theta = (3 noise / delta)^2 + model_theta^2`` (a local
    tangent from three noisy points is off by a few noise/delta; ``model_theta`` (rad) is
    the tangent's model error where the curvature changes between segments).
    The residual's tail (:func:`residual_log_density`) has ``tau = tail``: a user knows the
    spacing to a few per cent at best, hand-placed markers sit up to 15 % off it (one
    tau), and a kink at a marker moves the candidate off the locus by ``1 - sinc(theta)``
    (0.16 at 1 rad); ``tail_weight`` 0.3 says about one step in three may be such a step.
    The slack ``sigma_L`` is :func:`slack_of` the two (a chord is never longer than its
    arc, but a gap may be longer than the nominal spacing). The occlusion penalty is the
    log-odds of a marker being hidden at a tracker that loses about 1 marker in 10; an
    outlier costs 5 nats, so a candidate is accepted up to about 4 sigma off the locus;
    the bending prior is a Gaussian on theta of 1 rad standard deviation, so it breaks
    ties in favour of the straighter continuation without vetoing sharp bends.
    A kink (:func:`kink_gain`: a one-slot step read with the tangent at its marker free)
    costs ``kink`` nats on top of the bending prior of its angle: a priori about 12
    times less likely than a smooth step of the same residual, so it is read where both
    smooth readings miss by well over a tail's standard deviation (a hairpin, a taped
    joint), not to gain a nat or two.
    A smooth step's chord keeps near the direction the circle of the last two spans
    predicts (:func:`turn_cost`): ``turn`` (rad) is the spread of a cable whose curvature
    drifts along it, and ``turn_floor`` the weight of the steps where it changes at the
    marker, which then cost at most ``-log(turn_floor)`` nats (2.3): one such change
    is cheaper than a kink, a cluster of detections turning in random planes pays at
    every step.

    Args:
        spec: a :class:`dlojax.spec.DLOSpec` for the noise term relative to its mean
            spacing; ``None`` uses the model terms only (valid for any spacing where the
            noise is small against the spacing).
        noise_std: tracker noise, metres per coordinate.

    Returns:
        A :class:`FieldParams` of float32 leaves.
    """
    # jnp rather than math: the spacing may be traced (under jit, or differentiated).
    rel = 0.0 if spec is None else jnp.asarray(noise_std, jnp.float32) / spec.mean_spacing
    s_r = jnp.sqrt(2.0 * rel**2 + model_r**2)
    s_t = jnp.sqrt(9.0 * rel**2 + model_theta**2)
    f = jnp.float32
    return FieldParams(
        sigma_chol=jnp.stack([jnp.log(s_r), jnp.zeros_like(s_r), jnp.log(s_t)]).astype(f),
        log_slack=jnp.log(slack_of(s_r, tail)).astype(f),
        log_occlusion=jnp.array(math.log(occlusion), f),
        log_outlier=jnp.array(math.log(outlier), f),
        log_bend=jnp.array(math.log(bend), f),
        log_tail=jnp.array(math.log(tail), f),
        tail_logit=jnp.array(math.log(tail_weight / (1.0 - tail_weight)), f),
        log_kink=jnp.array(math.log(kink), f),
        log_turn=jnp.array(math.log(turn), f),
        turn_logit=jnp.array(math.log(turn_floor / (1.0 - turn_floor)), f),
    )


def slack_of(s_r, tau, n_sigma: float = 4.0):
    """sigma_L / delta for a core standard deviation ``s_r`` of ``r`` and a tail ``tau``:
    ``n_sigma`` of the core and two of the tail's (a gap up to 2 tau longer than the
    nominal spacing stays within reach)."""
    return n_sigma * s_r + 2.0 * tau


def _chol(params: FieldParams):
    c = params.sigma_chol
    return jnp.exp(c[0]), c[1], jnp.exp(c[2])


def covariance(params: FieldParams) -> jax.Array:
    """Sigma over (r, theta), shape (2, 2), positive-definite."""
    l11, l21, l22 = _chol(params)
    return jnp.array([[l11 * l11, l11 * l21], [l11 * l21, l21 * l21 + l22 * l22]])


def slack(params: FieldParams) -> jax.Array:
    """sigma_L relative to the arc length of the step (dimensionless)."""
    return jnp.exp(params.log_slack)


def reach(arc, params: FieldParams) -> jax.Array:
    """The longest chord (metres) over an arc of ``arc`` metres (any shape) that the field
    still judges: the arc times ``1 + slack``. The walk's steps, the checks that put a
    chain in doubt and the anchor's reach share this one bound."""
    return arc * (1.0 + slack(params))


def occlusion_penalty(params: FieldParams) -> jax.Array:
    """Nats per skipped hidden marker."""
    return jnp.exp(params.log_occlusion)


def outlier_penalty(params: FieldParams) -> jax.Array:
    """Nats per unexplained detection."""
    return jnp.exp(params.log_outlier)


def bend_weight(params: FieldParams) -> jax.Array:
    """Weight w of the bending prior ``-w theta^2`` per step."""
    return jnp.exp(params.log_bend)


def tail_std(params: FieldParams) -> jax.Array:
    """tau, the standard deviation the residual's tail adds per arc (relative)."""
    return jnp.exp(params.log_tail)


def kink_penalty(params: FieldParams) -> jax.Array:
    """Nats a step read as a kink at its marker pays (:func:`kink_gain`)."""
    return jnp.exp(params.log_kink)


def turn_cos(d, rho, chord_dir, tangent, arc, arc_last):
    """Cosine of the angle between chords ``d`` (..., 3) of lengths ``rho`` (...) and the
    direction the circle of the last two spans predicts for a step of ``arc`` metres
    (...): the tangent ``tangent`` (3,) at the current point turned on, in the plane of
    the last chord (unit ``chord_dir`` (3,), over an arc of ``arc_last`` metres) and the
    tangent, by the tangent's angle to that chord times ``arc / arc_last`` (a circle's
    chords leave a point at half their arc's turn). On a circle or a line it is 1; a
    chord into another plane, or bending the other way, turns away from it."""
    nrm = jnp.cross(chord_dir, tangent)
    sn = safe_norm(nrm, keepdims=True)
    half = jnp.arctan2(sn[..., 0], jnp.sum(chord_dir * tangent, -1))
    # toward the circle's centre; none on a straight line, where the tangent is the chord
    inward = jnp.where(sn > 1e-9, jnp.cross(safe_div(nrm, sn), tangent), 0.0)
    turn = half * safe_div(arc, arc_last)
    return safe_div(jnp.sum(d * tangent, -1) * jnp.cos(turn)
                    + jnp.sum(d * inward, -1) * jnp.sin(turn), rho)


def turn_cost(cos_psi, params: FieldParams):
    """Nats a smooth step pays whose chord lies at angle psi (its cosine ``cos_psi``, any
    shape, from :func:`turn_cos`) to the predicted direction: ``-log((1 - e)
    exp(-(1 - cos psi) / s^2) + e)``, a von Mises-Fisher core of spread ``s``
    (``log_turn``) mixed with a flat part of weight ``e`` (``turn_logit``). Zero for a
    step on the circle, at most ``-log e`` however the chord turns."""
    kappa = jnp.exp(-2.0 * params.log_turn)
    return -jnp.logaddexp(jax.nn.log_sigmoid(-params.turn_logit) - kappa * (1.0 - cos_psi),
                          jax.nn.log_sigmoid(params.turn_logit))


def tail_weight(params: FieldParams) -> jax.Array:
    """w, the tail's weight in the residual's mixture, in (0, 1)."""
    return jax.nn.sigmoid(params.tail_logit)


def residual_log_density(e, var, params: FieldParams, arcs=1.0):
    """Log-density of the locus residual ``e`` of core variance ``var`` (any shapes that
    broadcast), relative to the core Gaussian's normaliser at ``var``.

    The mixture ``(1 - w) N(e; 0, var) + w N(e; 0, var + arcs tau^2)``: without a tail
    (``w -> 0``) it is ``-e^2 / (2 var)``, the Gaussian's exponent; the caller adds the
    normaliser it always did. ``arcs``: the arcs the step spans (the tail's variance grows
    with them, as the core's does).
    """
    tau2 = jnp.exp(2.0 * params.log_tail) * arcs
    ratio = 1.0 + tau2 / var  # (var + arcs tau^2) / var
    core = jax.nn.log_sigmoid(-params.tail_logit) - 0.5 * e * e / var
    tail = (jax.nn.log_sigmoid(params.tail_logit) - 0.5 * e * e / (var * ratio)
            - 0.5 * jnp.log(ratio))
    return jnp.logaddexp(core, tail)


def dsinc(theta):
    """d/dtheta of sin(theta)/theta, finite (-theta/3) near 0."""
    small = jnp.abs(theta) < 1e-3
    t = jnp.where(small, 1.0, theta)
    return jnp.where(small, -theta / 3.0, (t * jnp.cos(t) - jnp.sin(t)) / (t * t))


def inv_sinc(x, iters: int = 4):
    """theta in [0, pi] with sin(theta)/theta = x, for x in [0, 1] (clipped).

    Newton from the series guess ``sqrt(6 (1 - x))``; differentiable, shapes preserved.
    """
    x = jnp.clip(x, 0.0, 1.0)
    th = jnp.minimum(jnp.sqrt(6.0 * (1.0 - x) + 1e-12), math.pi)
    # A better start far from 0: the guess above overshoots for small x.
    # The unused branch is fed x <= 0.5: (1 - x) ** 0.72 has an infinite slope at x = 1,
    # which would poison the gradient through the where.
    th = jnp.where(x < 0.5, math.pi * (1.0 - jnp.minimum(x, 0.5)) ** 0.72, th)
    for _ in range(iters):
        d = dsinc(th)
        th = th - safe_div(sinc_arc(th) - x, jnp.where(jnp.abs(d) > 1e-6, d, -1e-6))
        th = jnp.clip(th, 0.0, math.pi)
    return th


# theta = sqrt(1 - x) * P(x) on [0, 1] for sin(theta)/theta = x: P is smooth there (its
# nearest singularity is the branch point at x = sinc(4.493) = -0.217, where sinc turns),
# and a Chebyshev fit of degree 12 in float64, here in powers of x - 1/2 (small terms:
# a fused multiply-add or not changes the float32 result by one unit in the last place),
# is within 3e-7 rad. Evaluated in float32 it is within 7e-7 rad of the true angle on
# [0, 1] (inv_sinc's four Newton steps: 2e-5 near x = 1).
_INV_SINC = (2.6806337613, -0.59232898543, 0.36151623281, -0.29593557799, 0.27911594876,
             -0.26932393527, 0.27300356138, -0.51622666278, 0.72477127326, 0.55368229982,
             -1.1292384035, -3.1269090181, 4.4626111490)


def fast_inv_sinc(x):
    """:func:`inv_sinc` as one polynomial and a square root (no sin or cos, which XLA on
    CPU runs element by element): for the walk, where it is taken for every candidate.
    ``x`` clipped to [0, 1]; within 7e-7 rad in float32 (see ``_INV_SINC``)."""
    x = jnp.clip(x, 0.0, 1.0)
    t = x - 0.5
    p = jnp.zeros_like(x) + _INV_SINC[-1]
    for a in _INV_SINC[-2::-1]:
        p = p * t + a
    # the floor keeps the gradient finite at x = 1 (a chord as long as its arc, or longer)
    return jnp.sqrt(jnp.maximum(1.0 - x, 1e-14)) * p


def locus_variance(dsinc_theta, params: FieldParams):
    """``n^T Sigma n`` with ``n = (1, -sinc'(theta))``: the variance of the residual
    ``r - sinc(theta)`` from the PCC locus, to first order in the measurement noise.

    Args:
        dsinc_theta: ``dsinc(theta)`` (any shape).
    """
    l11, l21, l22 = _chol(params)
    s11, s12, s22 = l11 * l11, l11 * l21, l21 * l21 + l22 * l22
    return s11 - 2.0 * s12 * dsinc_theta + s22 * dsinc_theta * dsinc_theta


def log_likelihood(r, theta, params: FieldParams, skip=1):
    """Field log-likelihood of a candidate at dimensionless ``(r, theta)`` (any shape).

    Args:
        r: rho / L, the chord to the candidate over the arc length of the step.
        theta: angle between the tangent and the chord, radians in [0, pi].
        skip: k, the step in slots (any shape broadcasting with ``r``): a step over
            k - 1 hidden markers spans k arcs, and its covariance is ``k Sigma`` (the
            constant-curvature model's error grows with the arc it spans).

    Returns:
        ``log N`` at the nearest point of the PCC locus (closed-form max over mu_theta),
        including the Gaussian's normaliser; same shape as ``r``.
    """
    ds = dsinc(theta)
    kf = jnp.asarray(skip, ds.dtype)
    var = kf * locus_variance(ds, params)
    e = r - sinc_arc(theta)
    logdet = 2.0 * (params.sigma_chol[0] + params.sigma_chol[2]) + 2.0 * jnp.log(kf)
    return (residual_log_density(e, var, params, kf) - math.log(2.0 * math.pi)
            - 0.5 * logdet)


def free_angle_log_likelihood(r, params: FieldParams, skip=1):
    """:func:`log_likelihood` at the angle that puts the candidate on the locus,
    ``theta = inv_sinc(r)`` (a chain's first step, which has no tangent), in closed form.

    Within reach (``r <= 1``) the residual is zero, and what is left is the Gaussian's
    normaliser; beyond it theta is 0 and the residual ``r - 1``, of variance
    ``k Sigma_11`` (``sinc'(0) = 0``).
    """
    kf = jnp.asarray(skip, jnp.asarray(r).dtype)
    l11 = _chol(params)[0]
    e = jnp.maximum(r - 1.0, 0.0)
    logdet = 2.0 * (params.sigma_chol[0] + params.sigma_chol[2]) + 2.0 * jnp.log(kf)
    return (residual_log_density(e, kf * l11 * l11, params, kf) - math.log(2.0 * math.pi)
            - 0.5 * logdet)


def polar(base, tangent, q):
    """(rho, theta) of ``q`` (..., 3) seen from ``base`` (..., 3) with unit ``tangent``."""
    d = q - base
    rho = safe_norm(d)
    cos_t = safe_div(jnp.sum(d * tangent, axis=-1), rho)
    return rho, safe_arccos(cos_t)


def reflect(tangent, chord_dir):
    """The paper's rule: tangent at the chord's end, the start tangent reflected across it."""
    return 2.0 * jnp.sum(tangent * chord_dir, -1, keepdims=True) * chord_dir - tangent


def circle_tangent(a, b, c):
    """Unit tangent at ``c`` (pointing onward) of the circle through ``a, b, c`` (..., 3).

    The tangent at the middle point is ``|e2| e1/|e1| + |e1| e2/|e2|`` (it splits the
    turning angle in the ratio of the half arc angles); reflecting it across the chord
    ``b -> c`` gives the tangent at ``c``. Collinear points give the line's direction, with
    no division by the (infinite) radius.
    """
    e1 = b - a
    e2 = c - b
    n1 = safe_norm(e1, keepdims=True)
    n2 = safe_norm(e2, keepdims=True)
    return circle_end_tangent(n1, safe_div(e1, n1), n2, safe_div(e2, n2))


def circle_end_tangent(n1, u1, n2, u2):
    """:func:`circle_tangent` from the two chords' lengths ``n1``, ``n2`` (..., 1) and
    unit directions ``u1``, ``u2`` (..., 3) (zero for a zero chord), for a caller that
    has them already."""
    m = safe_normalize(n2 * u1 + n1 * u2)
    return safe_normalize(reflect(m, u2))


def stepped_over_hidden(prev_arc, gap):
    """Whether the last step (arc length ``prev_arc``) skipped hidden markers, given the
    gap ``gap`` of one slot before the current point (metres; any shapes that broadcast).

    Right after such a step the walk takes the next angle from the cone of the last chord
    rather than the circle through the last three points (that circle would assume one
    curvature across the unseen span).
    """
    return prev_arc > 1.5 * gap


def cone_theta(prev_dir, prev_half_angle, d, rho):
    """theta of chords ``d`` (..., 3) (lengths ``rho``) from the cone of tangents.

    The last chord (unit ``prev_dir``) of an arc with half angle ``a`` leaves its end at
    angle ``a`` to the chord, in a plane the two points do not fix: the tangent lies on a
    cone around ``prev_dir``. The angle of ``d`` to the nearest tangent on it is
    ``|phi - a|`` with ``phi = angle(prev_dir, d)``.
    """
    cos_phi = safe_div(jnp.sum(d * prev_dir, axis=-1), rho)
    return jnp.abs(safe_arccos(cos_phi) - prev_half_angle)


def null_logit(params: FieldParams, remaining) -> jax.Array:
    """Gain of stopping the chain with ``remaining`` slots after the current one.

    Those slots' markers are then hidden: ``-occlusion * remaining``. A candidate's logit
    (see :func:`step_logits`) counts the outlier penalty its detection saves, so every
    detection left over after a stop is already accounted for.
    """
    return -occlusion_penalty(params) * jnp.asarray(remaining, params.log_occlusion.dtype)


def step_logits(
    prev_points,
    candidates,
    mask,
    spec,
    params: FieldParams,
    slot=0,
    prev_arcs=None,
    tangent="circle",
    max_skip: int | None = None,
):
    """Log-likelihood gain of each candidate as the next chain point (differentiable).

    This is the exact per-step score the walk of :func:`dlojax.labeling.label` uses for
    its local tangent modes, for a candidate read as a marker (the walk may also read it
    as a line-of-sight merge, see :func:`fast_gain`); softmax over it (with
    :func:`null_logit` appended for "the chain ends here") is the teacher-forced
    next-point distribution of a known chain.

    Args:
        prev_points: (H, 3) metres, H in {1, 2, 3}: the last chain points, oldest first,
            the current point last. NaN-free; H fixes which rule applies (H = 1: first
            step, theta free; H = 2: cone rule; H = 3: circle or cone, per ``tangent``).
        candidates: (C, 3) metres.
        mask: (C,) bool, candidates that may be chosen.
        spec: :class:`dlojax.spec.DLOSpec`.
        params: :class:`FieldParams`.
        slot: slot of the current point (int; sets the arc lengths of each skip).
        prev_arcs: (H-1,) arc lengths between consecutive ``prev_points`` (metres);
            default: one spacing each.
        tangent: ``"circle"``, ``"chord"`` or ``"either"`` (each candidate the better of
            the circle and the cone of the last chord, less :func:`turn_cost` where the
            circle is known, or else a kink, :func:`kink_gain`).
        max_skip: largest step in slots (skips over up to ``max_skip - 1`` hidden markers);
            None: any step along the cable (N - 1 slots).

    Returns:
        logits (C,) (``-inf`` where masked or out of reach) and skips (C,) int32, the
        number of slots each candidate would advance.
    """
    prev_points = jnp.asarray(prev_points)
    h = prev_points.shape[0]
    arcl = spec.arclengths
    if prev_arcs is None:
        prev_arcs = jnp.broadcast_to(spec.mean_spacing, (max(h - 1, 0),))
    p0 = prev_points[-1]
    d = candidates - p0
    rho = safe_norm(d)
    tan = None
    if h >= 2:
        chord = p0 - prev_points[-2]
        cn = safe_norm(chord)
        a1 = inv_sinc(safe_div(cn, prev_arcs[-1]))
        cone = cone_theta(safe_div(chord, cn), a1, d, rho)
    if h >= 3 and tangent in ("circle", "either"):
        tan = circle_tangent(prev_points[-3], prev_points[-2], p0)
    if h == 1:
        theta = None
    elif tan is not None:
        # right after a step over hidden markers the walk uses the cone of the last chord
        n = arcl.shape[0]
        s = jnp.asarray(slot)
        gap1 = jnp.where(s > 0, jnp.take(arcl, jnp.clip(s, 0, n - 1))
                         - jnp.take(arcl, jnp.clip(s - 1, 0, n - 1)), 0.0)
        circ = safe_arccos(safe_div(jnp.sum(d * tan, -1), rho))
        after_skip = stepped_over_hidden(prev_arcs[-1], gap1)
        theta = jnp.where(after_skip, cone, circ)
    else:
        theta = cone
    gain, k = candidate_gain(rho, theta, mask, slot, arcl, params, max_skip)
    if tangent == "either" and h >= 2:
        # the better of the readings the walk's default rule takes: the circle (or the
        # cone after a skip), the cone of the last chord, and a kink at the current marker
        gc, kc = candidate_gain(rho, cone, mask, slot, arcl, params, max_skip)
        better = gc > gain
        gain, k = jnp.where(better, gc, gain), jnp.where(better, kc, k)
        if tan is not None:
            # the smooth readings keep near the circle's direction (not after a skip)
            n = arcl.shape[0]
            s = jnp.asarray(slot)
            arc = (jnp.take(arcl, jnp.clip(s + k, 0, n - 1))
                   - jnp.take(arcl, jnp.clip(s, 0, n - 1)))
            cos_psi = turn_cos(d, rho, safe_div(chord, cn), tan, arc, prev_arcs[-1])
            gain = gain - jnp.where(after_skip, 0.0, turn_cost(cos_psi, params))
        gk, _ = kink_gain(rho, next_gap(arcl, slot), mask, params)
        better = gk > gain
        gain, k = jnp.where(better, gk, gain), jnp.where(better, 1, k)
    return gain, k


def max_steps(n_markers: int, max_skip: int | None) -> int:
    """The longest step in slots a walk considers: ``max_skip``, or with None every step
    along a cable of ``n_markers`` (N - 1: a burst may hide all the markers between
    the two ends)."""
    return max(int(n_markers) - 1, 1) if max_skip is None else int(max_skip)


def skip_of(arc, arc_k, kmax, reach: bool = False):
    """Steps in slots, int32 in ``1..kmax``, whose arc length best explains ``arc``.

    Args:
        arc: the arc length a candidate asks for, metres (any shape): ``rho / sinc(theta)``
            for a chord ``rho`` at angle ``theta``; non-finite means "as far as possible".
        arc_k: (S,) arc lengths of steps of 1..S slots from the current one; entries
            past ``kmax`` are ignored.
        kmax: the longest step left (int scalar).
        reach: if true, the shortest step whose arc length reaches ``arc``; else the one
            nearest ``arc`` (thresholds half-way between consecutive steps), which for an
            even spacing is ``round(arc / spacing)``.
    """
    lo, hi = arc_k[:-1], arc_k[1:]
    thr = lo if reach else 0.5 * (lo + hi)
    a = jnp.where(jnp.isfinite(arc), arc, jnp.inf)[..., None]
    above = (jnp.arange(1, arc_k.shape[0]) < kmax) & (thr < a)
    return (1 + jnp.sum(above, -1)).astype(jnp.int32)


def candidate_gain(rho, theta, mask, slot, arclengths, params: FieldParams,
                   max_skip: int | None, with_theta: bool = False):
    """Gains of candidates at chord lengths ``rho`` (metres) and angles ``theta``.

    ``theta=None`` marks the first step of a chain (no tangent yet): theta is then the
    angle that puts the candidate on the locus (:func:`fast_inv_sinc`, and the
    likelihood :func:`free_angle_log_likelihood`), and the skip assumes a nearly
    straight step. Shared by the walk and :func:`step_logits`.

    Returns:
        (gain, skip): gain = field log-likelihood - occlusion penalty (k - 1)
        - w theta^2 + outlier penalty (``-inf`` where masked, out of reach or past the
        last slot), and the skip k in slots, int32; both of the shape of ``rho``. With
        ``with_theta``, (gain, skip, theta): the angles too (the first step's, from the
        locus, which the walk's bending sum needs).
    """
    n = arclengths.shape[0]
    max_skip = max_steps(n, max_skip)
    slot = jnp.asarray(slot)
    s0 = jnp.take(arclengths, jnp.clip(slot, 0, n - 1))
    sl = slack(params)
    # A step never runs past the last slot: a candidate whose skip would, is judged as
    # the longest step left (rounding by a poor tangent must not veto it).
    kmax = jnp.clip(n - 1 - slot, 1, max_skip)
    arc_k = (jnp.take(arclengths, jnp.clip(slot + jnp.arange(1, max_skip + 1), 0, n - 1))
             - s0)
    if theta is None:
        k = skip_of(rho / (1.0 + sl), arc_k, kmax, reach=True)
    else:
        k = skip_of(safe_div(rho, sinc_arc(theta)), arc_k, kmax)
    arc = jnp.take(arc_k, k - 1)
    arc_ok = (slot + k) <= n - 1
    arc = jnp.where(arc > 0, arc, 1.0)
    r = rho / arc
    if theta is None:
        theta = fast_inv_sinc(r)
        ll = free_angle_log_likelihood(r, params, k)
    else:
        ll = log_likelihood(r, theta, params, k)
    # Every marker off the chain is hidden (occlusion penalty each) and every detection
    # off it an outlier. A step charges the k - 1 markers it skips at once (and a chain
    # that stops pays for the slots left after it, see null_logit), so that partial
    # chains compare fairly in the beam; it saves the detection from being an outlier.
    gain = (
        ll
        - occlusion_penalty(params) * (k - 1).astype(ll.dtype)
        - bend_weight(params) * theta * theta
        + outlier_penalty(params)
    )
    gain = jnp.where(mask & arc_ok & (rho <= reach(arc, params)), gain, -jnp.inf)
    return (gain, k, theta) if with_theta else (gain, k)


def next_gap(arclengths, slot):
    """Arc length (metres) of the gap from ``slot`` to the next slot; 0 at the last."""
    n = arclengths.shape[0]
    s = jnp.asarray(slot)
    return jnp.where(s < n - 1, jnp.take(arclengths, jnp.clip(s + 1, 0, n - 1))
                     - jnp.take(arclengths, jnp.clip(s, 0, n - 1)), 0.0)


def kink_gain(rho, gap, mask, params: FieldParams):
    """Gains of candidates read as a one-slot step with the tangent at the current marker
    free: a kink there (a hairpin tighter than the spacing resolves, a taped or stiff
    joint), where the curvature of neither neighbouring span says where the chain goes.

    The candidate is judged as a chain's first step is (:func:`free_angle_log_likelihood`
    at one slot), at the angle that puts it on the locus, with the bending prior of that
    angle and :func:`kink_penalty`. A kink never skips a marker: a step over hidden
    markers with an unknown tangent is too loose a reading (it would explain a
    line-of-sight merge at a bend as a marker).

    Args:
        rho: chord lengths to the candidates, metres (any shape).
        gap: arc length of the next gap from the current slot, metres (broadcasting with
            ``rho``; 0 past the last slot).
        mask: which candidates may be chosen (the shape of ``rho``).

    Returns:
        (gain, theta), the shape of ``rho``: ``-inf`` where masked, past the last slot or
        where the chord is longer than the gap.
    """
    ok = gap > 0
    g = jnp.where(ok, gap, 1.0)
    r = rho / g
    theta = fast_inv_sinc(r)
    # Within reach the point lies on the locus at that angle: the likelihood is the
    # residual density at zero, one number for every candidate (not a density each).
    on_locus = free_angle_log_likelihood(jnp.zeros((), r.dtype), params, 1)
    gain = (on_locus - bend_weight(params) * theta * theta
            + outlier_penalty(params) - kink_penalty(params))
    # A kink bends the cable, so its chord is no longer than its arc: a longer chord off
    # the tangent is a step over a hidden marker, or noise the smooth readings judge.
    ok = mask & ok & (r <= 1.0)
    return jnp.where(ok, gain, -jnp.inf), theta


def log_likelihood_matrix(points, tangents, arc, params: FieldParams):
    """The field as a matrix: entry (i, j) is log p(q_j | p_i, t_i) for an arc ``arc``.

    Args:
        points: (M, 3) metres; tangents: (M, 3) unit tangents at each point;
        arc: scalar arc length of the step (metres).

    Returns:
        (M, M) log-likelihoods (the diagonal is meaningless: a point is no neighbour of
        itself). Batch with ``jax.vmap`` for (B, M, M).
    """
    rho, theta = polar(points[:, None, :], tangents[:, None, :], points[None, :, :])
    return log_likelihood(rho / arc, theta, params)


def fast_gain(rho, cos_t, sin_t, theta, mask, arc_k, gap, kmax, params: FieldParams,
              back=None, merge=None):
    """:func:`candidate_gain` for the walk's inner loop, given cos and sin of theta.

    The same quantity with fewer transcendental functions: ``sin`` and ``cos`` of theta
    come from the chord's dot product, the arc length of each skip from a per-entry
    table ``arc_k`` (max_skip,) (``arc_k[k-1]`` = arc length of a step of k slots; ``None``
    for an even spacing, where a step of k slots spans ``k * gap``: no table lookup in the
    inner loop), and ``kmax`` (the longest step left) is a per-entry scalar.

    ``back`` (metres, per entry): the current point lies that far before its slot (half
    a gap after a line-of-sight merge, see below); every step is that much longer.
    ``merge`` (bool, the shape of ``rho``): candidates that may also be read as a
    line-of-sight merge, one detection at the mean of the markers of slots k and k + 1:
    it sits half a gap past slot k, both markers are hidden (the convention of the labels:
    a merged detection stands for no single marker; charged :data:`MERGE_OCCLUSIONS`
    occlusion penalties) and the detection is explained. Each such candidate takes the
    better of its two readings.

    Returns:
        (gain, k), or (gain, k, merged) with ``merge``: the first slot the step reaches
        (for a merge, the first of the pair), and which candidates are read as merges.
    """
    small = theta < 1e-4
    th = jnp.where(small, 1.0, theta)
    t2 = theta * theta
    sinc = jnp.where(small, 1.0 - t2 / 6.0 + t2 * t2 / 120.0, sin_t / th)
    dsinc = jnp.where(theta < 1e-3, -theta / 3.0, (th * cos_t - sin_t) / (th * th))
    lvar = locus_variance(dsinc, params)
    logdet = 2.0 * (params.sigma_chol[0] + params.sigma_chol[2])
    occ = occlusion_penalty(params)
    base = -bend_weight(params) * t2 + outlier_penalty(params) - math.log(2.0 * math.pi) \
        - 0.5 * logdet
    # A step from a merged detection starts half a gap early: its covariance grows by the
    # half arc (as a skip's grows with its arcs).
    half = 0.0 if back is None else jnp.where(back > 0, 0.5, 0.0)
    b = 0.0 if back is None else back

    def judged(arc, arcs, hidden):
        """Gain at a step of ``arc`` metres spanning ``arcs`` spacings, ``hidden`` markers
        charged."""
        ok = arc > 0
        arc = jnp.where(ok, arc, 1.0)
        e = rho / arc - sinc
        ll = residual_log_density(e, arcs * lvar, params, arcs) - jnp.log(arcs)
        gain = ll + base - occ * hidden
        return gain, ok & (rho <= reach(arc, params))

    def entry(table, i):
        """``table[i - 1]`` per candidate, as a one-hot sum."""
        onehot = i[..., None] == jnp.arange(1, table.shape[-1] + 1)
        return jnp.sum(jnp.where(onehot, table, 0.0), -1)

    # the arc, from the current point's slot, that the candidate asks for (in gaps for
    # an even spacing)
    want = rho if back is None else rho - b * sinc
    want = safe_div(want, gap * sinc) if arc_k is None else safe_div(want, sinc)
    if arc_k is None:
        kf = jnp.round(want)
        k = jnp.clip(jnp.where(jnp.isfinite(kf), kf, kmax), 1, kmax).astype(jnp.int32)
        kk = k.astype(rho.dtype)
        arc = kk * gap
    else:
        k = skip_of(want, arc_k, kmax)
        kk = k.astype(rho.dtype)
        arc = entry(arc_k, k)
    gain, ok = judged(jnp.where(arc > 0, arc + b, 0.0), kk + half, kk - 1.0)
    gain = jnp.where(mask & ok, gain, -jnp.inf)
    if merge is None:
        return gain, k
    # The pair (k, k + 1) sits half a gap past slot k; both slots must exist.
    if arc_k is None:
        km = jnp.round(want - 0.5)
        km = jnp.clip(jnp.where(jnp.isfinite(km), km, kmax - 1), 1, kmax - 1).astype(jnp.int32)
        kmf = km.astype(rho.dtype)
        arc_m = (kmf + 0.5) * gap
    else:
        mid = 0.5 * (arc_k[..., :-1] + arc_k[..., 1:])
        km = skip_of(want, mid, kmax - 1)
        kmf = km.astype(rho.dtype)
        arc_m = entry(mid, km)
    gain_m, ok_m = judged(jnp.where(arc_m > 0, arc_m + b, 0.0), kmf + 0.5 + half,
                          kmf - 1.0 + MERGE_OCCLUSIONS)
    better = merge & mask & ok_m & (kmax >= 2) & (gain_m > gain)
    return jnp.where(better, gain_m, gain), jnp.where(better, km, k), better
