"""Association of one frame's detections to predicted slots: a chain-structured lattice.

Between two frames of a tracker a marker moves a few millimetres while its neighbours are
centimetres away, so each slot's detection is found near where the slot was predicted
to be. Near a crossing of loops, though, two parts of the cable lie within a cable's
diameter of each other, and the nearest detection to a prediction can be the other
part's marker. What settles it is the chain: the chord from a slot to its neighbour
changes little between frames and is never longer than its arc. So the association is
a lattice over the slots ``0 .. N-1``: each slot takes one of its ``C`` nearest
detections or is hidden, with

- a unary term per slot: the log-ratio of the detection's offset from the prediction
  under the motion (a core and a wide tail, relative to the mean spacing) to its density
  as a stray (uniform over the gate); a hidden slot pays the occlusion penalty of
  :class:`dlojax.field.FieldParams`;
- a pair term between neighbouring slots both seen: the field's chord term
  (:func:`dlojax.field.free_angle_log_likelihood`, a chord longer than its arc costs)
  and the log-ratio of the chord's change from its predicted vector (the neighbours move
  together) against a change uniform over the gate.

Its best path (max-sum, Viterbi) is the association; its marginals (sum-product) give
each slot's posterior and the frame's confidence; its log-partition makes the soft form,
:func:`association_log_likelihood`, differentiable in the parameters.

Shapes: ``M`` detection rows, ``N`` slots, ``C`` candidates a slot, ``S = C + 1`` states
(the last one hidden). Metres throughout; the motion parameters are relative to the mean
spacing.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import jax
import jax.numpy as jnp

from dlojax import field as F
from dlojax.geometry import safe_norm

__all__ = ["TrackParams", "default_track_params", "motion_core", "Lattice", "lattice", "best_path",
           "exclusive_path", "marginals", "log_partition", "path_score"]


class TrackParams(NamedTuple):
    """Learnable parameters of the motion model (a pytree of float scalars).

    A slot's offset from its prediction has a core standard deviation per coordinate of
    ``sqrt(floor^2 + spread)`` (relative to the mean spacing), ``spread`` the running mean
    of the slot's own squared offsets (:class:`dlojax.tracking.TrackState`): a slowly
    moving clamp end is held tight, a whipped free end loose, at any frame rate.

    Attributes:
        log_motion: log of the core's floor (the tracker noise and a still cable).
        log_tail_ratio: log of the tail's standard deviation over the core's.
        motion_tail_logit: logit of the tail's weight.
        log_age: log of how much the core widens with the square root of the frames a
            slot has been hidden (at most :data:`AGE_CAP` times).
    """

    log_motion: jax.Array
    log_tail_ratio: jax.Array
    motion_tail_logit: jax.Array
    log_age: jax.Array


def default_track_params(motion: float = 0.02, tail_ratio: float = 4.0,
                         tail_weight: float = 0.1, age: float = 0.25) -> TrackParams:
    """Motion parameters (see :class:`TrackParams`).

    The floor, 2 % of the spacing (1.3 mm at 6.7 cm), is several times a Polaris-class
    tracker's noise; the tail, four cores wide and one step in ten, keeps a whip or a
    marker seen again after a while associated (and doubted: such a frame is labelled
    afresh as well); a hidden slot's core widens by a quarter of itself times the square
    root of the frames it has been hidden (twice as wide after 16 frames).
    """
    f = jnp.float32
    return TrackParams(
        log_motion=jnp.array(math.log(motion), f),
        log_tail_ratio=jnp.array(math.log(tail_ratio), f),
        motion_tail_logit=jnp.array(math.log(tail_weight / (1.0 - tail_weight)), f),
        log_age=jnp.array(math.log(age), f),
    )


AGE_CAP = 4.0
"""Most a hidden slot's core widens."""


def motion_core(spread, age, tparams: TrackParams):
    """Core standard deviation (N,) of each slot's offset, relative to the spacing, from
    its running mean squared offset ``spread`` (N,) and the frames ``age`` (N,) it has
    been hidden."""
    # a hidden slot moves with its seen neighbours: its error grows like a random walk's
    grow = 1.0 + jnp.exp(tparams.log_age) * jnp.sqrt(age.astype(spread.dtype))
    return jnp.sqrt(jnp.exp(2.0 * tparams.log_motion) + spread) * jnp.minimum(grow, AGE_CAP)


def _mixture(u2, core, tail, logit):
    """Log-density in 3D of an offset of squared length ``u2`` (relative units) under a
    two-part Gaussian mixture of standard deviations ``core`` and ``tail`` per coordinate,
    the tail's weight ``sigmoid(logit)``."""
    c = jax.nn.log_sigmoid(-logit) - 0.5 * u2 / core**2 - 3.0 * jnp.log(core)
    t = jax.nn.log_sigmoid(logit) - 0.5 * u2 / tail**2 - 3.0 * jnp.log(tail)
    return jnp.logaddexp(c, t) - 1.5 * math.log(2.0 * math.pi)


def _log_stray_density(gate):
    """Log-density of a detection that is not the slot's, uniform over the gate's ball
    (relative units): what a candidate's motion density is weighed against."""
    return -jnp.log(4.0 / 3.0 * math.pi * gate**3)


class Lattice(NamedTuple):
    """One frame's association lattice.

    Attributes:
        rows: int32 (N, S): detection row of each state, -1 for hidden (the last state)
            and for candidates that do not exist.
        unary: float (N, S), nats.
        pair: float (N-1, S, S), nats: slot n in state i, slot n+1 in state j.
        within: bool (N, S): the candidate lies inside its slot's motion core (4 of its
            standard deviations): an association in the tail is kept but doubted.
    """

    rows: jax.Array
    unary: jax.Array
    pair: jax.Array
    within: jax.Array


def lattice(pts, valid, predicted, core, gaps, spacing, params: F.FieldParams,
            tparams: TrackParams, n_candidates: int, gate: float) -> Lattice:
    """The lattice of one frame (see the module docstring).

    Args:
        pts: (M, 3) detection rows, metres (rows that are not ``valid`` are ignored).
        valid: bool (M,).
        predicted: (N, 3) predicted slot positions, metres.
        core: (N,) each slot's motion core, relative to the spacing (:func:`motion_core`).
        gaps: (N-1,) arc of each gap, metres; ``spacing``: the mean gap, metres.
        n_candidates: C, detections a slot considers (its nearest); at most M.
        gate: the least radius within which a slot takes candidates, in spacings; a slot
            whose core is wide takes them within 5 cores (at most 1.5 spacings).
    """
    m, n = pts.shape[0], predicted.shape[0]
    c = min(int(n_candidates), m)
    d2 = jnp.sum((pts[None, :, :] - predicted[:, None, :]) ** 2, -1) / spacing**2  # (N, M)
    d2 = jnp.where(valid[None, :], d2, jnp.inf)
    neg, rows = jax.lax.top_k(-d2, c)  # (N, C) nearest first
    u2 = -neg
    tail = core * jnp.exp(tparams.log_tail_ratio)
    radius = jnp.clip(5.0 * core, gate, 1.5)
    reach = jnp.isfinite(u2) & (u2 <= radius[:, None] ** 2)
    # a detection's motion density against its density as a stray (the slot hidden)
    motion = _mixture(jnp.where(reach, u2, 0.0), core[:, None], tail[:, None],
                      tparams.motion_tail_logit) - _log_stray_density(radius)[:, None]
    seen = jnp.where(reach, motion, -jnp.inf)
    hidden = jnp.full((n, 1), -F.occlusion_penalty(params), pts.dtype)
    unary = jnp.concatenate([seen, hidden], 1)
    rows = jnp.concatenate([jnp.where(reach, rows, -1), jnp.full((n, 1), -1, rows.dtype)], 1)
    pos = jnp.concatenate([pts[rows[:, :c].clip(0)], predicted[:, None, :]], 1)  # (N, S, 3)

    chord = pos[1:, None, :, :] - pos[:-1, :, None, :]  # (N-1, S, S, 3)
    clen = safe_norm(chord)
    r = clen / gaps[:, None, None].astype(pts.dtype)
    stretch = (F.free_angle_log_likelihood(r, params)
               - F.free_angle_log_likelihood(jnp.zeros((), pts.dtype), params))
    want = (predicted[1:] - predicted[:-1])[:, None, None, :]
    # neighbours move together: the chord's change is about as wide as the wider of
    # the two slots' motions
    ch = jnp.maximum(core[1:], core[:-1])[:, None, None]
    change = (_mixture(jnp.sum((chord - want) ** 2, -1) / spacing**2, ch,
                       ch * jnp.exp(tparams.log_tail_ratio), tparams.motion_tail_logit)
              - _log_stray_density(jnp.clip(5.0 * ch, gate, 1.5)))
    both = (rows[:-1, :, None] >= 0) & (rows[1:, None, :] >= 0)
    same = rows[:-1, :, None] == rows[1:, None, :]
    pair = jnp.where(both, jnp.where(same, -jnp.inf, stretch + change), 0.0)
    within = jnp.concatenate([u2 <= (4.0 * core[:, None]) ** 2, jnp.ones((n, 1), bool)], 1)
    return Lattice(rows.astype(jnp.int32), unary, pair, within)


def best_path(lat: Lattice):
    """The max-sum path: (state (N,) int32, its score ())."""
    def fwd(acc, x):
        pair, un = x
        tot = acc[:, None] + pair  # (S, S)
        back = jnp.argmax(tot, 0)
        return jnp.max(tot, 0) + un, back

    last, backs = jax.lax.scan(fwd, lat.unary[0], (lat.pair, lat.unary[1:]))
    end = jnp.argmax(last)

    def bwd(s, back):
        prev = back[s]
        return prev, prev

    _, states = jax.lax.scan(bwd, end, backs, reverse=True)
    return jnp.concatenate([states, end[None]]).astype(jnp.int32), last[end]


def exclusive_path(lat: Lattice, rounds: int = 2):
    """The max-sum path with no detection taken by two slots (the lattice forbids it
    only between neighbours): each round, where two slots share a detection, the
    likelier of the two best paths that deny it to one of them (a greedy branch over the
    conflicts; ``rounds`` static).

    Returns:
        ``(state (N,) int32, its score (), the lattice with the denials, whether a
        denial was needed ())``: the path's posterior is the one in that lattice (whose
        paths the denials made impossible do not count against it).
    """
    states, best = best_path(lat)
    n = lat.rows.shape[0]
    other = ~jnp.eye(n, dtype=bool)
    needed = jnp.zeros((), bool)
    for _ in range(rounds):
        rows = jnp.take_along_axis(lat.rows, states[:, None], 1)[:, 0]
        clash = (rows[:, None] == rows[None, :]) & (rows[:, None] >= 0) & other
        a = jnp.argmax(jnp.any(clash, 1))
        b = jnp.argmax(clash[a])

        def denied(k, det=rows[a]):
            un = lat.unary.at[k].set(jnp.where(lat.rows[k] == det, -jnp.inf, lat.unary[k]))
            return (un,) + best_path(lat._replace(unary=un))

        ua, sa, va = denied(a)
        ub, sb, vb = denied(b)
        take_a = va >= vb
        fix = jnp.any(clash)
        needed = needed | fix
        states = jnp.where(fix, jnp.where(take_a, sa, sb), states)
        best = jnp.where(fix, jnp.maximum(va, vb), best)
        lat = lat._replace(unary=jnp.where(fix, jnp.where(take_a, ua, ub), lat.unary))
    return states, best, lat, needed


def _forward(lat: Lattice):
    def fwd(acc, x):
        pair, un = x
        new = jax.nn.logsumexp(acc[:, None] + pair, 0) + un
        return new, new

    last, alphas = jax.lax.scan(fwd, lat.unary[0], (lat.pair, lat.unary[1:]))
    return jnp.concatenate([lat.unary[0][None], alphas]), last


def log_partition(lat: Lattice):
    """log of the sum over all paths of exp(score) ()."""
    return jax.nn.logsumexp(_forward(lat)[1])


def marginals(lat: Lattice):
    """Posterior of each slot's state (N, S), by sum-product."""
    alphas, last = _forward(lat)

    def bwd(beta, x):
        pair, un = x
        new = jax.nn.logsumexp(pair + (un + beta)[None, :], 1)
        return new, new

    zero = jnp.zeros_like(lat.unary[-1])
    _, betas = jax.lax.scan(bwd, zero, (lat.pair, lat.unary[1:]), reverse=True)
    betas = jnp.concatenate([betas, zero[None]])
    return jnp.exp(alphas + betas - jax.nn.logsumexp(last))


def path_score(lat: Lattice, states):
    """The score () of the path ``states`` (N,) int32 through the lattice."""
    n = states.shape[0]
    un = jnp.take_along_axis(lat.unary, states[:, None], 1)[:, 0]
    pr = lat.pair[jnp.arange(n - 1), states[:-1], states[1:]]
    return jnp.sum(un) + jnp.sum(pr)
