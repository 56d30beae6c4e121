"""One start's walk: a beam of the K best partial chains, ``N - 1`` steps under
``lax.scan``.

The walk's state is a :class:`Beam` (K entries); :func:`first_step` makes it from a
start, :func:`step` extends every entry by one detection (scored by
:mod:`dlojax.labeling.scorer`), skips hidden markers or stops, and keeps the K best;
:func:`walk_start` runs them and judges the first step again once the chain has a
tangent (:func:`rescore_first`). Inside the scan a step reads the state as a
:class:`dlojax.labeling.carry.WalkState` (the beam's fields, the current point and the
last chord), which travels from step to step packed into two arrays: fewer kernels a
step on CPU (:mod:`dlojax.labeling.carry`).
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp

from dlojax import field as F
from dlojax.geometry import safe_div, safe_norm
from dlojax.labeling.arrays import lookup, pick_at, pick_rows, row_point
from dlojax.labeling.carry import Carry, WalkState, pack, unpack, write
from dlojax.labeling.options import FIRST_STEPS
from dlojax.labeling.scorer import StepContext, entry_gains, new_tangent


class Beam(NamedTuple):
    """The state of one start's walk: K partial chains (the beam's entries). Inside the
    walk's scan a step reads it as a :class:`dlojax.labeling.carry.WalkState`, which adds
    the current point and the last chord."""

    score: jax.Array  # (K,) nats
    bend: jax.Array  # (K,) sum of theta^2, radians^2
    alive: jax.Array  # (K,) bool: may still extend
    cur: jax.Array  # (K,) row of the current point
    prev: jax.Array  # (K,) row of the previous point
    prev2: jax.Array  # (K,) row of the one before
    npts: jax.Array  # (K,) points on the chain
    slot: jax.Array  # (K,) relative slot of the current point
    arc_last: jax.Array  # (K,) arc length of the last step, metres
    tan: jax.Array  # (K, 3) tangent at the current point (where npts >= 3)
    visited: jax.Array  # (K, M) bool
    order: jax.Array  # (K, N) row at each relative slot, -1 where none
    head: jax.Array  # (K, 4) rows of the first four chain points (-1 where none yet)
    gain0: jax.Array  # (K,) gain of the first step (theta free), re-scored at the end
    back: jax.Array  # (K,) metres the current point lies before its slot (a merge: half a gap)
    skipped: jax.Array  # (K,) bool: the last step passed over hidden markers


def first_step(pts, valid, start, n, arcl, params, k_beam, max_skip, rank=None) -> Beam:
    """The beam after the first step from row ``start`` of ``pts`` (M, 3) metres.

    The first step has no tangent: theta is the angle that puts the candidate on the
    locus, so every detection within reach fits it, and the choice is only judged once
    the chain has more points (see :func:`rescore_first`). A greedy walk (K = 1) is
    therefore run once per kept first step: ``rank`` r takes the r-th best first step.
    The options are K extensions or stop right away (a lone detection: score 0).
    """
    m = pts.shape[0]
    dt = pts.dtype
    p0 = pick_at(pts, start)
    rho0 = safe_norm(pts - p0)
    mask0 = valid & (jnp.arange(m) != start)
    gain0, k0, theta0 = F.candidate_gain(rho0, None, mask0, 0, arcl, params, max_skip,
                                         with_theta=True)
    opts = jnp.concatenate([gain0, F.null_logit(params, n - 1)[None].astype(dt)])
    if rank is None:
        # a beam wider than the options: the entries beyond them dead (stops at -inf),
        # so that K, and the chains found, do not depend on how many rows are empty
        opts = jnp.concatenate([opts, jnp.full((max(k_beam - m - 1, 0),), -jnp.inf, dt)])
        top, idx = jax.lax.top_k(opts, k_beam)
        idx = jnp.minimum(idx, m)
    else:
        top, idx = jax.lax.top_k(opts, min(FIRST_STEPS, m + 1))
        top, idx = pick_at(top, rank)[None], pick_at(idx, rank)[None]
    is_stop = idx == m
    j = jnp.where(is_stop, start, idx)
    kk = jnp.where(is_stop, 0, lookup(k0, idx))
    # A second "stop" option would duplicate the first: only the first stop lives.
    first_stop = jnp.cumsum(is_stop) <= 1
    score = jnp.where(is_stop & ~first_stop, -jnp.inf, top)
    rows = jnp.arange(m)[None, :]
    visited = (rows == start) | (rows == j[:, None])
    slots = jnp.arange(n)[None, :]
    order = jnp.where(slots == 0, start, jnp.where(slots == kk[:, None], j[:, None], -1))
    order = order.astype(jnp.int32)
    arc_last = jnp.where(is_stop, 1.0, lookup(arcl, kk))
    return Beam(
        score=score,
        bend=jnp.where(is_stop, 0.0, lookup(theta0, idx) ** 2),
        alive=~is_stop,
        cur=j.astype(jnp.int32),
        prev=jnp.full((k_beam,), start, jnp.int32),
        prev2=jnp.full((k_beam,), start, jnp.int32),
        npts=jnp.where(is_stop, 1, 2).astype(jnp.int32),
        slot=kk.astype(jnp.int32),
        arc_last=arc_last.astype(dt),
        tan=jnp.zeros((k_beam, 3), dt),
        visited=visited,
        order=order,
        head=jnp.stack([jnp.full((k_beam,), start), jnp.where(is_stop, -1, j),
                        jnp.full((k_beam,), -1), jnp.full((k_beam,), -1)], 1).astype(jnp.int32),
        gain0=jnp.where(is_stop, 0.0, lookup(gain0, idx)),
        back=jnp.zeros((k_beam,), dt),
        skipped=jnp.zeros((k_beam,), bool),
    )


def walk_start(pts, valid, start, spec, params, k_beam, max_skip, tangent, rank=None,
               merges=False, merge_on=True, compact=False) -> Beam:
    """Beam walk from one start row. Returns the final beam (K entries).

    ``rank`` (greedy walks only, ``k_beam == 1``): which first step to take, 0 = best.
    ``merges`` (static): compile the line-of-sight merge reading; ``merge_on`` (traced):
    read each candidate also as a merge (one compiled walk serves the plain groups and
    the merge groups: each call site of a walk compiles anew, some seconds).
    ``compact`` (static): one frame alone, where a step's few dozen small kernels are
    its cost (latency): the step reads its chosen candidate from one array and writes
    its carry in place (fewer, larger kernels). In a batch, where the arithmetic counts,
    it picks each value on its own (each pick fuses with the work before it) and the
    candidates' tangents and chord directions are not computed.
    """
    n = spec.n_markers
    arcl = spec.arclengths.astype(pts.dtype)
    beam = first_step(pts, valid, start, n, arcl, params, k_beam, max_skip, rank)
    if n > 2:
        ctx = StepContext(pts, valid, arcl, params, n, max_skip, tangent, merges, merge_on,
                          uniform=jnp.ndim(spec.spacing) == 0,
                          spacing=jnp.asarray(spec.spacing, pts.dtype), k_step=k_beam,
                          compact=compact)
        chord = pick_rows(pts, beam.cur) - pick_rows(pts, beam.prev)
        cn = safe_norm(chord)
        carry = pack(WalkState(**beam._asdict(), point=pick_rows(pts, beam.cur),
                               chord_len=cn, chord_dir=safe_div(chord, cn[:, None])))
        # two steps a loop pass: fewer passes for a single frame (its latency)
        carry, _ = jax.lax.scan(functools.partial(step, ctx), carry, None, length=n - 2,
                                unroll=2)
        state = unpack(carry, n)
        beam = Beam(**{f: getattr(state, f) for f in Beam._fields})
    # (an entry that never had a finite score stays -inf: its first gain is -inf too)
    fix = jax.vmap(lambda b: rescore_first(pts, b, arcl, params, tangent))(beam)
    return beam._replace(score=beam.score + jnp.where(jnp.isfinite(beam.score), fix, 0.0))


class Taken(NamedTuple):
    """What a step reads of each entry's chosen option (K,): row, whether it extends,
    skip, merge, theta, the point, the chord to it and the tangent there."""

    row: jax.Array  # (K,) row of the candidate (clipped; a stop reads row M - 1)
    ok: jax.Array  # (K,) bool: the entry extends (did not stop)
    skip: jax.Array  # (K,) slots stepped (0 on a stop)
    merged: jax.Array  # (K,) bool: read as the merge of two slots
    theta: jax.Array  # (K,) radians
    point: jax.Array  # (K, 3) metres
    chord_len: jax.Array  # (K,) metres
    chord_dir: jax.Array  # (K, 3) unit
    tangent: jax.Array  # (K, 3) unit


def step(ctx: StepContext, carry: Carry, _):
    """One step of every entry of a beam (the scan's body): each entry's options are its
    candidates' extensions and a stop; the K best survive (K = 1: the best).

    ``carry``: the beam's :class:`WalkState` packed (:func:`dlojax.labeling.carry.pack`);
    returns the next one, packed."""
    n = ctx.n
    state = unpack(carry, n)
    # (K, M): gains, skips, merges, thetas, chord lengths from the current point
    g, k, mg, theta, a1, rho = jax.vmap(functools.partial(entry_gains, ctx))(state)
    per = (k, mg, theta, rho, a1)
    if ctx.compact:
        per = _candidate_table(ctx, state, g, k, mg, theta, rho, a1)
        g = per[..., 0]
    top, choice, parent = _select(ctx, state, g, k, mg)
    bc = carry
    if parent is not None:
        # the entries each kept option extends: rows of the two packed arrays (two picks,
        # not one a field)
        bc, per = jax.tree_util.tree_map(lambda x: pick_rows(x, parent), (carry, per))
    b = unpack(bc, n)
    taken = _read_choice(ctx, b, choice, per)
    floats, ints, writes = _advance(ctx, b, top, taken)
    if ctx.compact:
        # every column written by one elementwise expression, one kernel (new arrays
        # concatenated were a kernel each)
        return jax.lax.optimization_barrier(write(bc, floats, ints, writes, n)), None
    return _repacked(b, floats, ints, writes), None


def _candidate_table(ctx: StepContext, state: WalkState, g, k, mg, theta, rho, a1):
    """(K, M, 13): all a compact step reads of its chosen candidate, one array: gain,
    skip and merge, theta, the point, the chord to it, the tangent there (every
    candidate's: cheap beside kernels of their own); the barrier keeps XLA from taking
    it apart again. One gather reads the chosen row."""
    pts = ctx.pts
    u2 = safe_div(pts - state.point[:, None], rho[..., None])  # chord directions
    tan_c = jax.vmap(lambda e, r_e, u_e, a_e: jax.vmap(
        lambda r, u: new_tangent(ctx, e, r, u, a_e))(r_e, u_e))(state, rho, u2, a1)
    return jax.lax.optimization_barrier(jnp.concatenate(
        [g[..., None], (2 * k + mg)[..., None].astype(pts.dtype), theta[..., None],
         jnp.broadcast_to(pts, g.shape + (3,)), rho[..., None], u2, tan_c], -1))


def _select(ctx: StepContext, beam: WalkState, g, k, mg):
    """The options kept: (score (K,), choice (K,) a row or M for a stop, parent (K,) the
    entry each extends, None where K = 1)."""
    n, m, params = ctx.n, ctx.pts.shape[0], ctx.params
    ext = beam.score[:, None] + g
    stay = beam.score[:, None] + jnp.where(
        beam.alive, F.null_logit(params, n - 1 - beam.slot), 0.0)[:, None]
    opts = jnp.concatenate([ext, stay], axis=1)
    if ctx.k_step == 1:
        # the first best option, by two plain reductions: XLA on CPU runs argmax's
        # (value, index) reduction element by element
        top = jnp.max(opts, axis=1)
        choice = jnp.min(jnp.where(opts == top[:, None], jnp.arange(m + 1), m + 1), axis=1)
        return top, choice, None
    # Pruning ranks a partial chain by its score plus the most its remaining slots could
    # still gain, one outlier penalty each while detections are left: chains kept at the
    # same depth stand at different slots, and one that skipped a seen marker as hidden
    # (one occlusion penalty) would otherwise stay ahead of the true chain, which took
    # that marker through a short and a long chord, until the true one's last step,
    # after it had been pruned. The best stopped chain is always kept: its score is final.
    left = jnp.sum(ctx.valid & ~beam.visited, -1) - 1
    future = F.outlier_penalty(params) * jnp.minimum(
        n - 1 - (beam.slot[:, None] + k + mg), left[:, None])
    rank = jnp.concatenate([ext + jnp.where(beam.alive[:, None], future, 0.0),
                            stay], axis=1).reshape(-1)
    best_stay = jnp.argmax(stay[:, 0]) * (m + 1) + m
    rank = jnp.where(jnp.arange(rank.shape[0]) == best_stay, jnp.inf, rank)
    _, idx = jax.lax.top_k(rank, ctx.k_step)
    return lookup(opts.reshape(-1), idx), idx % (m + 1), idx // (m + 1)


def _read_choice(ctx: StepContext, b: WalkState, choice, per) -> Taken:
    """The chosen options' values, from the compact table ``per`` or, in a batch, each
    picked on its own (``per``: skips, merges, thetas, chord lengths, half angles);
    ``b``: the state of the entry each option extends."""
    pts, m = ctx.pts, ctx.pts.shape[0]
    is_stop = choice == m
    ok = ~is_stop
    jj = jnp.clip(choice, 0, m - 1)
    if ctx.compact:
        chosen = jnp.take_along_axis(per, jj[:, None, None], axis=1)[:, 0]  # (K, 13)
        code = chosen[:, 1].astype(jnp.int32)
        kk, merged, th = code // 2, ok & (code % 2 == 1), chosen[:, 2]
        q, chord_len, chord_dir, tan_new = (chosen[:, 3:6], chosen[:, 6], chosen[:, 7:10],
                                            chosen[:, 10:13])
    else:
        k, mg, theta, rho, a1 = per
        # one-hot picks: each fuses with the work before it, vectorised over the batch
        kk, th, merged, chord_len = (jax.vmap(pick_at)(x, jj) for x in (k, theta, mg, rho))
        merged = ok & merged
        q = pick_rows(pts, jj)
        chord_dir = safe_div(q - b.point, chord_len[:, None])  # the chosen chord's only
        tan_new = jax.vmap(functools.partial(new_tangent, ctx))(b, chord_len, chord_dir, a1)
    kk = jnp.where(is_stop, 0, kk)
    return Taken(jj, ok, kk, merged, th, q, chord_len, chord_dir, tan_new)


def _advance(ctx: StepContext, b: WalkState, top, t: Taken):
    """The new value of each field of the state (``b``: the state of the entry each
    option extends) and where it is written: ``floats``, ``ints`` (name: (value, hit),
    hit None: everywhere, else where the walk took a step), ``writes`` (the new row's
    place in head, visited and order), as :func:`dlojax.labeling.carry.write` takes
    them."""
    n, m, arcl = ctx.n, ctx.pts.shape[0], ctx.arcl
    ok, jj, merged = t.ok, t.row, t.merged
    # a merge of slots (first, first + 1): the chain goes on from the second
    first = b.slot + t.skip
    new_slot = first + merged.astype(jnp.int32)
    # arc lengths at slots first, new_slot, the current slot and first - 1 (0 past
    # either end), in one lookup
    at_slots = jnp.stack([first, new_slot, b.slot, first - 1], 1)
    arcs = jnp.sum(jnp.where(at_slots[..., None] == jnp.arange(n), arcl, 0.0), -1)
    a_first, a_new, a_cur, a_before = (arcs[:, i] for i in range(4))
    back = jnp.where(merged, 0.5 * (a_new - a_first), 0.0)
    floats = dict(
        score=(top, None), bend=(b.bend + t.theta * t.theta, ok),
        arc_last=(a_first + back - (a_cur - b.back), ok), back=(back, ok),
        gain0=(b.gain0, None), chord_len=(t.chord_len, ok), tan=(t.tangent, ok),
        point=(t.point, ok), chord_dir=(t.chord_dir, ok))
    ints = dict(
        alive=(b.alive & ok, None), cur=(jj, ok), prev=(b.cur, ok), prev2=(b.prev, ok),
        npts=(b.npts + 1, ok), slot=(new_slot, None),
        skipped=(F.stepped_over_hidden(a_first - a_cur, a_first - a_before), ok))
    # one-hot writes of the new row's place in head, visited and order: scatters under
    # vmap are slow on CPU
    writes = (("head", b.npts, jj, ok, 4), ("visited", jj, 1, ok, m),
              ("order", new_slot, jj, ok & ~merged, n))
    return floats, ints, writes


def _repacked(b: WalkState, floats, ints, writes) -> Carry:
    """The carry of the new values (a batch's step: each field its own expression, the
    new state packed whole)."""

    def kept(name, new, hit):
        old = getattr(b, name)
        return new if hit is None else jnp.where(
            hit.reshape(hit.shape + (1,) * (old.ndim - 1)), new, old)

    return pack(WalkState(**{f: kept(f, *v) for f, v in {**floats, **ints}.items()}, **{
        name: jnp.where(hit[:, None] & (jnp.arange(w) == at[:, None]),
                        jnp.expand_dims(jnp.asarray(val), -1), getattr(b, name))
        for name, at, val, hit, w in writes}))


def rescore_first(pts, b: Beam, arcl, params, tangent):
    """Score change when the first step is judged like every other one (one entry).

    The first step had no tangent, so any detection within an arc's reach fitted the
    locus. Once the chain has more points, the tangent at its second point is known
    looking backwards (circle through points 3, 2, 1, or the cone of chord 2 -> 1), and
    the first point is scored with it, as a walk from the other end would.
    """
    p0, p1, p2, p3 = (row_point(pts, b.head[i]) for i in range(4))
    k0 = jnp.argmax(b.order == b.head[1]).astype(jnp.int32)  # slot of the second point
    d = p0 - p1
    rho = safe_norm(d)
    arc = jnp.where(k0 > 0, pick_at(arcl, k0), 1.0)
    chord = p1 - p2
    cn = safe_norm(chord)
    s2 = jnp.argmax(b.order == b.head[2])
    a1 = F.inv_sinc(safe_div(cn, pick_at(arcl, s2) - arc))
    theta = F.cone_theta(safe_div(chord, cn), a1, d, rho)
    if tangent != "chord":
        tb = F.circle_tangent(p3, p2, p1)
        th_c = jnp.arccos(jnp.clip(safe_div(jnp.sum(d * tb), rho), -1.0 + 1e-7, 1.0 - 1e-7))
        theta = jnp.where(b.npts >= 4, th_c, theta)
    g = (F.log_likelihood(rho / arc, theta, params, k0) - F.bend_weight(params) * theta**2
         - F.occlusion_penalty(params) * (k0 - 1) + F.outlier_penalty(params))
    if tangent == "either":  # or a kink at the second point, as the walk reads steps
        # the circle's direction where the walk's rule would know it (see entry_gains)
        arc_last = pick_at(arcl, s2) - arc
        cos_psi = F.turn_cos(d, rho, safe_div(chord, cn), tb, arc, arc_last)
        circle = (b.npts >= 4) & ~F.stepped_over_hidden(arc_last,
                                                        pick_at(arcl, k0 + 1) - arc)
        g = g - jnp.where(circle, F.turn_cost(cos_psi, params), 0.0)
        gk, _ = F.kink_gain(rho, jnp.where(k0 == 1, arc, 0.0), True, params)
        g = jnp.maximum(g, gk)
    return jnp.where(b.npts >= 3, g - b.gain0, 0.0)
