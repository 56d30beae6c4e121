"""A walked chain put on the slots: its orientation, the anchor's fit and placement, and
its last skip judged again once the slots after it are known.

Orientation: with an ``anchor`` (where slot 0 sits, e.g. the clamp) the anchor is scored
as a point of the cable: seen from either chain end with that end's tangent, h hidden
slots away, under the same field (see :func:`anchor_fit`); the fit joins every chain's
score, and the best placement fixes which end is slot 0 and how many end markers are
hidden before the first detection. Without an anchor, slot 0 is the chain end nearer the
coordinate origin and the chain starts at slot 0 (hidden markers at the ends are all put
after the last detection). A frame with a single detection is labelled only with an
anchor: its slot is the one whose arc from the anchor fits its distance best.

A step over hidden markers takes the slot count nearest the arc its candidate asks for;
once the chain is chosen and placed, its last skip is judged again over the slots left
free after the chain, and the likeliest count wins (see :func:`last_skip`: the field's
covariance grows with the arcs a step spans, so a longer skip can be the likelier even
where the arc asked for rounds down).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from dlojax import field as F
from dlojax.geometry import safe_div, safe_norm
from dlojax.labeling.arrays import lookup, pick_at, row_point
from dlojax.labeling.walk import Beam


def orient(order_rel, last_slot, last_row, pts, anchor, arcl, has_anchor, tol):
    """Final (N,) order from relative slots 0..last_slot, oriented and shifted;
    ``last_row``: the chain's last detection (a merge has no slot of its own)."""
    n = order_rel.shape[0]
    first = pick_at(pts, order_rel[0])
    last = pick_at(pts, last_row)
    if has_anchor:
        d0 = safe_norm(first - anchor)
        d1 = safe_norm(last - anchor)
        rev = d1 < d0
        dnear = jnp.minimum(d0, d1)
        spare = n - 1 - last_slot
        h = jnp.arange(n)
        # A chord is never longer than its arc: the first slot whose arc length reaches
        # the anchor distance (less the slack) counts the hidden slots before the chain.
        reach = (arcl >= dnear - tol) & (h <= spare)
        h0 = jnp.where(jnp.any(reach), jnp.argmax(reach), spare)
    else:
        rev = safe_norm(last) < safe_norm(first)
        h0 = 0
    return place(order_rel, last_slot, rev, h0)


def end_theta(pe, p1, p2, arc1, npts, q, tangent):
    """Angle at chain end ``pe`` between its outward tangent and ``q - pe``.

    ``p1``, ``p2``: the next two chain points inward (``arc1``: arc length pe-p1); the
    tangent is the circle's through p2, p1, pe where the chain has 3+ points (and the
    tangent rule is not ``"chord"``), else the cone of the chord p1 -> pe.
    """
    d = q - pe
    rho = safe_norm(d)
    chord = pe - p1
    cn = safe_norm(chord)
    a1 = F.inv_sinc(safe_div(cn, jnp.where(arc1 > 0, arc1, 1.0)))
    theta = F.cone_theta(safe_div(chord, cn), a1, d, rho)
    if tangent != "chord":
        t = F.circle_tangent(p2, p1, pe)
        th_c = jnp.arccos(jnp.clip(safe_div(jnp.sum(d * t), rho), -1.0 + 1e-7, 1.0 - 1e-7))
        theta = jnp.where(npts >= 3, th_c, theta)
    return rho, theta


def anchor_fit(pts, b: Beam, anchor, arcl, params, tangent):
    """How well one chain explains the anchor (where slot 0 sits), and where it puts it.

    The anchor is one more point of the cable, at slot 0: seen from either end of the
    chain with that end's outward tangent, ``h`` hidden slots away (h = 0 .. the slots
    the chain leaves free), it is scored by the same field as a step of h arcs (the
    bending prior included). h = 0 means the end detection is slot 0 itself: its
    distance to the anchor is then judged by the field's chord noise alone. Every hidden
    marker is charged by the walk already, so only the fit differs between placements.

    Returns:
        (gain, rev, h0): the best placement's log-likelihood (``-inf`` if none is within
        reach), whether the chain's last point is slot 0's end, and the slot of the end
        detection nearest the anchor.
    """
    n = arcl.shape[0]
    last_slot = b.slot
    spare = n - 1 - last_slot

    def slot_of(r):
        return jnp.argmax(b.order == r)

    hd = b.head
    s1 = slot_of(hd[1])
    head = [row_point(pts, r) for r in (hd[0], hd[1], hd[2])]
    tail = [row_point(pts, r) for r in (b.cur, b.prev, b.prev2)]
    rho_a, th_a = end_theta(*head, pick_at(arcl, s1), b.npts, anchor, tangent)
    rho_b, th_b = end_theta(*tail, b.arc_last, b.npts, anchor, tangent)
    h = jnp.arange(n)
    arc_h = jnp.where(h >= 1, arcl, 1.0)
    # A chain that ends in a merge: its last point lies ``back`` short of its slot, so
    # even h = 0 (the merge of slots 0 and 1) is a field step, of half a gap.
    merge_end = b.back > 0
    arc_hb = jnp.where(merge_end, arcl + b.back, arc_h)
    skip_a = jnp.maximum(h, 1)
    skip_b = jnp.where(merge_end, h + 0.5, skip_a)
    g1 = arcl[1] - arcl[0] if n > 1 else jnp.asarray(1.0, pts.dtype)
    l11 = jnp.exp(params.sigma_chol[0])
    logdet = 2.0 * (params.sigma_chol[0] + params.sigma_chol[2])
    # A chain of one detection has no tangent: like a walk's first step, the angle is
    # the one that puts the anchor on the locus of each span (both "ends" are that
    # detection, so each span's angle serves both), and the field takes its closed form
    # there (no sines and cosines for every span of every chain: most are not lone).
    lone = b.npts < 2

    def fit(rho, theta, arc, skip, at_slot0):
        r = rho / arc
        # the field at the end's own angle (one per end, not one per span) where the chain
        # has a tangent; the lone detection's angle only in the bending prior
        ll = jnp.where(lone, F.free_angle_log_likelihood(r, params, skip),
                       F.log_likelihood(r, theta, params, skip))
        theta = jnp.where(lone, F.fast_inv_sinc(r), theta)
        ll = ll - F.bend_weight(params) * theta * theta
        at = (-0.5 * (rho / g1) ** 2 / (l11 * l11) - jnp.log(2.0 * jnp.pi) - 0.5 * logdet)
        ll = jnp.where(at_slot0, at, ll)
        ok = (h <= spare) & (at_slot0 | (rho <= F.reach(arc, params)))
        return jnp.where(ok, ll, -jnp.inf)

    both = jnp.stack([fit(rho_a, th_a, arc_h, skip_a, h == 0),
                      fit(rho_b, th_b, arc_hb, skip_b, (h == 0) & ~merge_end)])  # (2, N)
    best = jnp.argmax(both.reshape(-1))
    return both.reshape(-1)[best], best // n == 1, (best % n).astype(jnp.int32)


def place(order_rel, last_slot, rev, h0):
    """Final (N,) order: relative slots 0..last_slot, reversed if ``rev``, shifted by h0."""
    n = order_rel.shape[0]
    i = jnp.arange(n) - h0
    src = jnp.where(rev, last_slot - i, i)
    ok = (i >= 0) & (i <= last_slot)
    return jnp.where(ok, lookup(order_rel, src), -1)


def last_skip(pts, order, npts, arcl, params, tangent, max_skip):
    """The chosen chain's last skip, judged again once the slots after the chain are known.

    Walking, a step over hidden markers takes the slot count nearest the arc its
    candidate asks for, before anyone knows where the chain ends. Once it is chosen and
    placed, the ``t`` slots left free after its last detection could as well be hidden
    inside its last skip: that step is judged by the field at every count from the
    walk's ``k`` to ``k + t``, with the tangent at its base (the circle through the two
    detections before it, or the cone of the last chord where that came over hidden
    markers; where the skip leaves the chain's first detection, the tangent at its far
    side, from the detections after it), and the likeliest count is kept, the
    detections after the skip moved up the slots to match. A chain with a merge, with no
    skip, with no free slot after it, or of two detections (no tangent) is kept as it
    is. No step grows past ``max_skip`` slots.

    Args:
        pts: (M, 3) rows, metres; order: (N,) the placed chain (row per slot, -1 hidden);
        npts: points the walk put on the chain (more than ``order`` shows: a merge).

    Returns:
        ``(order, gain)``: the order (N,) and the change of the chain's score, nats.
    """
    n = order.shape[0]
    slots = jnp.arange(n)
    seen = order >= 0
    # the slots of the seen markers before and after each slot (-1, n where none)
    before = jnp.concatenate([jnp.full((1,), -1, slots.dtype),
                              jax.lax.cummax(jnp.where(seen, slots, -1))[:-1]])
    after = jnp.concatenate([jax.lax.cummin(jnp.where(seen, slots, n)[::-1])[::-1][1:],
                             jnp.full((1,), n, slots.dtype)])
    after_skip = seen & (before >= 0) & (slots - before > 1)
    first_after = jnp.max(jnp.where(after_skip, slots, -1))  # the last skip's far side
    base = lookup(before, first_after)
    base1, next1 = lookup(before, base), lookup(after, first_after)
    base2, next2 = lookup(before, base1), lookup(after, next1)
    free = n - 1 - jnp.max(jnp.where(seen, slots, -1))
    # judged from the base's side where it has a tangent, else from the far side's
    near = base1 >= 0
    on = ((first_after >= 0) & (near | (next1 < n)) & (free > 0)
          & (npts == jnp.sum(seen)))

    def row(s):
        return row_point(pts, lookup(order, s))

    end, inner, inner2 = (jnp.where(near, base, first_after), jnp.where(near, base1, next1),
                          jnp.where(near, base2, next2))
    circle = (jnp.abs(end - inner) == 1) & (inner2 >= 0) & (inner2 < n)
    span = jnp.abs(lookup(arcl, end) - lookup(arcl, inner))
    rho, theta = end_theta(row(end), row(inner), row(inner2), span, jnp.where(circle, 3, 2),
                           row(jnp.where(near, first_after, base)), tangent)
    k = first_after - base
    d = slots  # slots the skip might grow by
    kk = k + d
    arc = lookup(arcl, base + kk) - lookup(arcl, base)
    arc = jnp.where(arc > 0, arc, 1.0)
    ll = F.log_likelihood(rho / arc, theta, params, kk.astype(pts.dtype))
    ok = (d == 0) | ((d <= free) & (kk <= max_skip) & (rho <= F.reach(arc, params)))
    ll = jnp.where(ok, ll, -jnp.inf)
    grow = jnp.where(on, jnp.argmax(ll), 0)
    gain = jnp.where(on, lookup(ll, grow) - ll[0], 0.0)
    src = jnp.where(slots >= first_after + grow, slots - grow, slots)
    moved = jnp.where((slots >= first_after) & (slots < first_after + grow), -1,
                      lookup(order, src))
    return jnp.where(on, moved, order).astype(order.dtype), gain
