"""When a frame's chain is in doubt: the checks, the wide search's trigger and the
judgement that sets a frame's status ``IN_DOUBT``."""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from dlojax import field as F
from dlojax.geometry import safe_div, safe_norm
from dlojax.labeling.arrays import lookup, pick_rows, sanitize
from dlojax.spec import FrameStatus, Labeling

TURN_DOUBT = 1.0
"""Radians: a chain that turns by more than this between two consecutive one-gap chords is
in doubt (a greedy walk commits at a crossing of loops, where the chain turns sharply)."""


class ChainChecks(NamedTuple):
    """What :func:`chain_checks` finds wrong with a frame's chain (bools, one frame)."""

    fillable: jax.Array  # a detection left out could fill one of its hidden slots
    too_long: jax.Array  # two seen neighbours lie further apart than their arc allows
    sharp: jax.Array  # it turns by more than TURN_DOUBT between consecutive chords
    # a detection left out could fill a hidden slot between two seen neighbours (a
    # merge hides two slots in a row and leaves its detection out: not this)
    gap_fillable: jax.Array
    # a slot between seen ones is hidden and a detection left out (not read as the
    # merge of two hidden slots in a row) lies within a gap of an end of the chain: a
    # walk that skipped a slot, and the rest of the chain shifted by it, leaves out the
    # marker it had no slot for, beyond the end it shifted towards (a stray elsewhere
    # beside the cable is what a tracker reports, not a sign of a shift)
    left_near: jax.Array


def chain_doubt(pts, valid, order, labels, ok, spec, params):
    """Whether a greedy chain is in doubt, so that the frame is searched wide (one frame).

    A chain is in doubt where it was not found at all (``~ok``); where a detection it left
    out could fill one of its hidden slots (within reach of the seen markers on both sides
    of that slot: a greedy step that skipped a detected marker, e.g. a gap shorter than
    the spacing); where a detection left out lies within a gap of an end of a chain with
    a hidden slot between seen ones (a skipped slot that shifted the rest of the chain,
    see :class:`ChainChecks`); where two seen neighbours lie further apart
    than their arc allows; or where it turns by more than :data:`TURN_DOUBT` between
    consecutive chords (loops, crossings). Such a frame is labelled again by a beam over
    whole chains (:data:`WIDE_BEAM`), and the likelier chain is kept.

    Args:
        pts, valid: (M, 3) rows (metres) and (M,) which are detections.
        order: (N,) the chain, row per slot (-1 hidden); labels: (M,); ok: ().
    """
    c = chain_checks(pts, valid, order, labels, spec, params)
    return ~ok | c.fillable | c.too_long | c.sharp | c.left_near


def chain_checks(pts, valid, order, labels, spec, params) -> ChainChecks:
    """The checks of :func:`chain_doubt` one by one (arguments as there)."""
    n = order.shape[0]
    arcl = spec.arclengths.astype(pts.dtype)
    slots = jnp.arange(n)
    seen = order >= 0
    at = pick_rows(pts, jnp.clip(order, 0, pts.shape[0] - 1))  # (N, 3)
    before = jax.lax.cummax(jnp.where(seen, slots, -1))
    after = jax.lax.cummin(jnp.where(seen, slots, n)[::-1])[::-1]
    left = valid & (labels < 0)
    d = safe_norm(pts[:, None, :] - at[None, :, :])  # (M, N): row to each slot's marker

    def within(nb):
        """(M, N): each row within reach of the seen marker ``nb`` (N,) of each slot."""
        has = (nb >= 0) & (nb < n)
        nbc = jnp.clip(nb, 0, n - 1)
        arc = jnp.abs(arcl - lookup(arcl, nbc))
        dist = jnp.take_along_axis(d, jnp.broadcast_to(nbc, d.shape), axis=1)
        return jnp.where(has, dist <= F.reach(arc, params), True), has

    r_b, has_b = within(before)
    r_a, has_a = within(after)
    fillable = jnp.any(left[:, None] & r_b & r_a & (~seen & (has_b | has_a))[None, :])
    lone = ~seen & (before == slots - 1) & (after == slots + 1)
    gap_fillable = jnp.any(left[:, None] & r_b & r_a & lone[None, :])
    first = jnp.argmax(seen)
    last = n - 1 - jnp.argmax(seen[::-1])
    end = seen & ((slots == first) | (slots == last))
    near = jnp.any(end[None, :] & (d <= F.reach(spec.mean_spacing.astype(pts.dtype),
                                                params)), axis=1)  # (M,) within a gap of an end
    interior = ~seen & (before >= 0) & (after < n)
    # a detection in reach of both seen ends of two hidden slots in a row is their
    # line-of-sight merge, as the labeler read it
    pair_hidden = ~seen & (after - before == 3)
    span = lookup(arcl, after) - lookup(arcl, before)  # (N,) between the seen ends
    d_b = jnp.take_along_axis(d, jnp.broadcast_to(jnp.clip(before, 0, n - 1), d.shape), 1)
    d_a = jnp.take_along_axis(d, jnp.broadcast_to(jnp.clip(after, 0, n - 1), d.shape), 1)
    merged = jnp.any(pair_hidden[None, :] & (d_b <= span) & (d_a <= span), axis=1)
    left_near = jnp.any(interior) & jnp.any(left & near & ~merged)
    # consecutive seen slots: spans no longer than their arcs allow, turning gently
    nxt = jnp.concatenate([after[1:], jnp.full((1,), n, after.dtype)])
    pair = seen & (nxt < n)
    q = lookup(order, nxt)
    chord = pick_rows(pts, jnp.clip(q, 0, pts.shape[0] - 1)) - at
    clen = safe_norm(chord)
    arc = lookup(arcl, nxt) - arcl
    too_long = jnp.any(pair & (clen > F.reach(arc, params)))
    u = safe_div(chord, clen[:, None])
    one_gap = pair & (nxt == slots + 1)
    both = one_gap & jnp.concatenate([one_gap[1:], jnp.zeros((1,), bool)])
    cos_turn = jnp.sum(u * jnp.concatenate([u[1:], u[-1:]]), -1)
    sharp = jnp.any(both & (cos_turn < jnp.cos(TURN_DOUBT)))
    return ChainChecks(fillable, too_long, sharp, gap_fillable, left_near)


def frame_in_doubt(points, lab: Labeling, spec, params):
    """:func:`chain_doubt` of one frame's detection rows ``points`` (M, 3), NaN rows empty,
    and its labeling ``lab`` (no batch axis). A frame with too few detections for any
    chain, or flagged non-finite, is not in doubt: no wider search changes its status
    (and an empty frame, such as the padding of a batch, would otherwise cost a wide
    search)."""
    pts, valid, _ = sanitize(points)
    # a frame flagged too few or non-finite keeps its status whatever a search finds
    return (chain_doubt(pts, valid, lab.order, lab.labels, lab.ok, spec, params)
            & (lab.status != FrameStatus.TOO_FEW) & (lab.status != FrameStatus.NON_FINITE))


CONFIDENT = 0.5
"""A chain whose confidence (:func:`chain_confidence`) is below this, one other chain
walked being about as likely, is in doubt."""


def judged(points, lab: Labeling, spec, params, *, anchored: bool = True) -> Labeling:
    """``lab`` (one frame) with status ``IN_DOUBT`` (and ``ok`` False, its labels kept)
    where its chain fits badly (:func:`chain_checks`): a detection left out could fill a
    hidden slot between two seen neighbours, or lies within a gap of an end of a chain
    with a hidden slot between seen ones; two seen neighbours lie further apart
    than their arc allows; or another chain the labeler walked is nearly as likely
    (confidence under :data:`CONFIDENT`).

    ``anchored`` (static): whether slot 0's place was given. Without it, on a cable of
    equal gaps, a chain that leaves ``h`` slots hidden at its ends fits ``h + 1``
    placements along the slots equally well (one hidden end marker: is it slot 0 or
    slot N-1?): its slots are a guess, so the frame is in doubt and its confidence at most
    ``1 / (h + 1)``. Gaps of their own (``DLOSpec`` with one spacing a gap, e.g. from
    ``dlojax fit``) tell the placements apart."""
    pts, valid, _ = sanitize(points)
    c = chain_checks(pts, valid, lab.order, lab.labels, spec, params)
    doubt = lab.ok & (c.gap_fillable | c.left_near | c.too_long
                      | (lab.confidence < CONFIDENT))
    conf = lab.confidence
    if not anchored:
        n = lab.order.shape[-1]
        seen = lab.order >= 0
        first = jnp.argmax(seen)
        last = n - 1 - jnp.argmax(seen[::-1])
        spare = jnp.where(jnp.any(seen), first + n - 1 - last, 0)
        gaps = jnp.diff(spec.arclengths)
        equal = jnp.all(jnp.abs(gaps - gaps[0]) <= 1e-6 * spec.mean_spacing)
        placed_by_guess = lab.ok & equal & (spare > 0)
        doubt = doubt | placed_by_guess
        conf = jnp.where(placed_by_guess, jnp.minimum(conf, 1.0 / (spare + 1.0)), conf)
    status = jnp.where(doubt, FrameStatus.IN_DOUBT, lab.status).astype(jnp.int32)
    return lab._replace(status=status, ok=status == FrameStatus.OK,
                        confidence=conf.astype(lab.confidence.dtype))


def likelier(a: Labeling, b: Labeling) -> Labeling:
    """The labeling of the higher score, ``a`` on a tie (one frame or a batch)."""
    take_b = b.score > a.score
    return jax.tree_util.tree_map(
        lambda x, y: jnp.where(take_b.reshape(take_b.shape + (1,) * (x.ndim - take_b.ndim)),
                               y, x), a, b)
