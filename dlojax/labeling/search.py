"""The chains of a frame: a group of walks scored and placed, the choice among all the
chains walked, and how sure it is.

The chain of highest score wins; among chains within ``tie_margin`` nats of the best the
least bending one is taken. Early exit (greedy walks from ranked starts, the default):
the walks go in groups, the first being the best first step of each of the
:data:`~dlojax.labeling.options.EARLY_STARTS` most end-like starts. When both find the
same chain, and that chain labels all N markers, it has been found from both of its ends
and the other groups are skipped. Where they disagree but the choice labels every
marker, one more walk, back from the far end of the chosen chain, settles the frame if it
finds the same chain. Any doubt left walks every start and rank and the merge groups,
and the choice among the chains is then exactly the one without the shortcut.
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp

from dlojax import field as F
from dlojax.geometry import safe_norm
from dlojax.labeling.arrays import pick_at, pick_rows
from dlojax.labeling.placement import anchor_fit, last_skip, orient, place
from dlojax.labeling.starts import Plan, merge_starts
from dlojax.labeling.walk import walk_start
from dlojax.spec import FrameStatus, Labeling, labels_from_order


class Chains(NamedTuple):
    """The chains one group of starts walked, W = plan.width of them."""

    score: jax.Array  # (W,) nats, the anchor's fit included; -inf where none
    bend: jax.Array  # (W,) sum of theta^2
    npts: jax.Array  # (W,) int, detections on the chain
    order: jax.Array  # (W, N) int, final order (oriented, shifted)
    sure: jax.Array  # () bool: the early exit may skip the other groups
    far: jax.Array  # () int: first group: row to walk back from to be sure, -1 if none
    chosen: jax.Array  # (N,) int: the group's choice (its order)

    def walks(self):
        """The chains alone (what a frame keeps of each group it walked)."""
        return self._replace(sure=None, far=None, chosen=None)


def choose(score, bend, tie_margin):
    """The best chain; least bending among those within ``tie_margin`` nats."""
    best = jnp.max(score)
    return jnp.argmin(jnp.where(score >= best - tie_margin, bend, jnp.inf)), best


def walk_group(pts, valid, starts, g, anchor, spec, params, plan: Plan, *, max_skip,
               tangent, tie_margin, merges, back_from=None, target=None,
               compact=False) -> Chains:
    """Walk group ``g`` (traced) of a frame's ``starts``: a plain group, or (``merges``,
    g >= plan.plain) a merge group, the first block's rank g - plan.plain read with
    merges. Every chain is scored (the anchor's fit included) and placed; and whether
    the group settles the frame (early exit).

    ``back_from`` (traced row, early exit): where >= 0, the group is the
    walk back from that row instead (the far end of the first group's choice, best first
    step), and it settles the frame if it finds ``target`` (N,), that choice's order.
    """
    n = spec.n_markers
    e = plan.per_group
    arcl = spec.arclengths.astype(pts.dtype)
    merge_on = g >= plan.plain
    g = jnp.where(merge_on, g - plan.plain, g)
    block = g // plan.passes  # a merge group's is 0
    sub = pick_at(starts.reshape(plan.blocks, e), block)
    at = block * e + jnp.arange(e)  # places of the group's starts, most end-like first
    use = pick_rows(valid, sub) & (at < plan.n_walk)
    use = use & (~merge_on | (at < merge_starts(plan)))
    if back_from is not None:
        is_back = back_from >= 0
        sub = jnp.where(is_back, back_from, sub)
        use = jnp.where(is_back, jnp.arange(e) == 0, use)
        g = jnp.where(is_back, 0, g)
    walk = functools.partial(walk_start, pts, valid, spec=spec, params=params,
                             k_beam=plan.k_beam, max_skip=max_skip, tangent=tangent,
                             merges=merges, merge_on=merge_on, compact=compact)
    if plan.k_beam == 1:
        # one greedy walk per start and first-step rank: leaves (S, ranks, ...)
        ranks = (g % plan.passes) * plan.ranks + jnp.arange(plan.ranks)
        beams = jax.vmap(lambda s: jax.vmap(lambda r: walk(start=s, rank=r))(ranks))(sub)
        beams = jax.tree_util.tree_map(lambda x: x.reshape(x.shape[:2] + x.shape[3:]),
                                       beams)
    else:
        beams = jax.vmap(lambda s: walk(start=s))(sub)  # each leaf (S, K, ...)
    score = jnp.where(use[:, None], beams.score, -jnp.inf).reshape(-1)
    flat = jax.tree_util.tree_map(lambda x: x.reshape((-1,) + x.shape[2:]), beams)
    a = jnp.zeros((3,), pts.dtype) if anchor is None else jnp.asarray(anchor, pts.dtype)
    tol = F.slack(params) * spec.mean_spacing.astype(pts.dtype)
    order = jax.vmap(lambda o, s, c: orient(o, s, c, pts, a, arcl, anchor is not None, tol))(
        flat.order, flat.slot, flat.cur)
    if anchor is not None:
        # The anchor is a point of the cable at slot 0: each chain is also judged by how
        # well it explains it (h = 0 always can, so the fit is finite).
        fit, rev, h0 = jax.vmap(lambda b: anchor_fit(pts, b, a, arcl, params, tangent))(flat)
        score = score + jnp.where(jnp.isfinite(fit), fit, 0.0)
        order = jnp.where(jnp.isfinite(fit)[:, None],
                          jax.vmap(place)(flat.order, flat.slot, rev, h0), order)
    if plan.early:
        # Sure (read after the first group: the best first step of each of the most
        # end-like starts): each start's chain is the group's choice, one that leaves
        # no marker hidden, so it was found from both of its ends.
        # Else, where the choice leaves no marker hidden, the walk back from its far end
        # (another group, best first step) settles the frame if it finds the same chain:
        # the second most end-like start is often an interior marker at a sharp bend.
        pick, _ = choose(score, flat.bend, tie_margin)
        chosen = pick_at(order, pick)
        per = score.reshape(e, -1)
        own = jnp.argmax(per, axis=1) + per.shape[1] * jnp.arange(e)
        complete = pick_at(flat.npts, pick) == n
        sure = (jnp.all(pick_rows(order, own) == chosen[None]) & complete
                & jnp.all(jnp.isfinite(per.max(1))))
        far = jnp.where(complete & ~sure, pick_at(flat.cur, pick), -1).astype(jnp.int32)
        if back_from is not None:
            found = jnp.all(order[0] == target) & jnp.isfinite(score[0])
            sure = jnp.where(is_back, found, sure)
            far = jnp.where(is_back, -1, far)
    else:
        sure = jnp.asarray(plan.groups == 1)
        chosen, far = jnp.full((n,), -1, jnp.int32), jnp.asarray(-1, jnp.int32)
    return Chains(score, flat.bend, flat.npts, order, sure, far, chosen)


def finish_frame(pts, valid, bad, chains: Chains, spec, params, tie_margin, tangent,
                 max_skip, anchor=None) -> Labeling:
    """The frame's labeling from all the chains walked (unwalked ones score -inf), its
    last skip judged again (:func:`last_skip`); ``pts``, ``valid``, ``bad`` (M,) from
    :func:`sanitize`. With an anchor (3,) one detection is a chain (the anchor places it);
    without (None), a chain needs two. A chain whose first seen slot lies beyond the cable's
    reach from the anchor (:func:`beyond_anchor`) is no chain."""
    m = valid.shape[0]
    fewest = 1 if anchor is not None else 2
    n_valid = jnp.sum(valid)
    pick, best = choose(chains.score, chains.bend, tie_margin)
    order, npts = pick_at(chains.order, pick), pick_at(chains.npts, pick)
    order, regain = last_skip(pts, order, npts, spec.arclengths.astype(pts.dtype), params,
                              tangent, max_skip)
    chain_score = (pick_at(chains.score, pick) + regain
                   - F.outlier_penalty(params) * (n_valid - 1).astype(chains.score.dtype))
    far = False if anchor is None else beyond_anchor(pts, order, anchor, spec, params)
    status = jnp.where(
        jnp.any(bad), FrameStatus.NON_FINITE,
        jnp.where(n_valid < fewest, FrameStatus.TOO_FEW,
                  jnp.where(~jnp.isfinite(best) | (npts < fewest) | far, FrameStatus.NO_CHAIN,
                            FrameStatus.OK))).astype(jnp.int32)
    ok = status == FrameStatus.OK
    order = jnp.where(ok, order, -1).astype(jnp.int32)
    labels = jnp.where(ok, labels_from_order(order, m), -1)
    chain_score = jnp.where(ok, chain_score, -jnp.inf)
    confidence = jnp.where(ok, chain_confidence(chains.score, chains.order, pick), 0.0)
    return Labeling(order=order, labels=labels, score=chain_score, ok=ok, status=status,
                    confidence=confidence.astype(chain_score.dtype))


def beyond_anchor(pts, order, anchor, spec, params):
    """Whether the first seen slot k of ``order`` (N,) lies farther from the anchor (3,)
    than the cable reaches: its arc to slot k and one spacing more (the clamp may sit off
    slot 0's marker), times the field's slack. The anchor fit judges each chain's
    placement but cannot rule the frame's best chain out (no chain would be left where
    the clamp track lags); a stray or a cable several lengths from the clamp is no
    labeling of it."""
    k = jnp.argmax(order >= 0)
    first = pick_at(pts, jnp.maximum(pick_at(order, k), 0))
    arcl = spec.arclengths.astype(pts.dtype)
    reach = F.reach(pick_at(arcl, k) + spec.mean_spacing, params)
    return jnp.any(order >= 0) & (safe_norm(first - anchor) > reach)


def chain_confidence(score, order, pick):
    """The posterior of chain ``pick`` among the distinct chains a frame walked.

    ``exp(s_pick) / sum_c exp(s_c)`` over the distinct chains c (a chain found from
    several starts or ranks counts once, at its best score): 1 where every walk found the
    same chain, 1/2 where another chain is as likely. Chains the walks did not find have
    no say, so this is an upper bound on the chain's posterior under the field.

    Args:
        score: (W,) nats, -inf for chains not walked; order: (W, N) each chain's order;
        pick: () the chosen chain.
    """
    w = score.shape[0]
    live = jnp.isfinite(score)
    same = jnp.all(order[:, None, :] == order[None, :, :], axis=-1) & live[None, :]
    idx = jnp.arange(w)
    # chain i stands for its order unless a chain of the same order scores higher (or
    # the same, earlier)
    beaten = same & ((score[None, :] > score[:, None])
                     | ((score[None, :] == score[:, None]) & (idx[None, :] < idx[:, None])))
    distinct = live & ~jnp.any(beaten, axis=1)
    total = jax.nn.logsumexp(jnp.where(distinct, score, -jnp.inf))
    mine = jnp.max(jnp.where(same[pick], score, -jnp.inf))
    return jnp.where(jnp.isfinite(total), jnp.exp(mine - total), 0.0)


def unwalked(groups, plan: Plan, n, dtype):
    """Chains of ``groups`` groups not walked yet: (groups, W, ...) leaves, no ``sure``
    (only the walk's loop reads it)."""
    w = plan.width
    return Chains(jnp.full((groups, w), -jnp.inf, dtype), jnp.zeros((groups, w), dtype),
                  jnp.zeros((groups, w), jnp.int32), jnp.full((groups, w, n), -1, jnp.int32),
                  None, None, None)


def flat_chains(chains: Chains) -> Chains:
    """(groups, W, ...) chains as (groups * W, ...)."""
    return jax.tree_util.tree_map(lambda x: x.reshape((-1,) + x.shape[2:]), chains)


def early_exit_next(c: Chains, first, back):
    """The early exit's rule after a frame's first group (``first``) or its walk back
    (``back``), from that walk's chains ``c``: (walk back next, walk the other groups
    next). The walk back comes where the first group is not sure but its choice labels
    every marker (``c.far`` >= 0); a frame that neither settles is in doubt."""
    go_back = first & ~c.sure & (c.far >= 0)
    return go_back, (first | back) & ~c.sure & ~go_back
