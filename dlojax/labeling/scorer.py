"""The candidate scorer of a walk step: every detection's gain as the next point of one
walk entry, under the tangent rule, with its skip over hidden markers and its reading as
a line-of-sight merge; and the tangent at a candidate once it is taken.

The one-frame step and the batched step (:func:`dlojax.labeling.walk.step`, ``compact``
or not) both call :func:`entry_gains` and :func:`new_tangent`, on one entry's
:class:`~dlojax.labeling.carry.WalkState` (vmapped over the beam's K entries).

Line-of-sight merges: a tracker that sees two markers on nearly the same camera ray
reports one detection at their mean. Once the chain has three points (a tangent), a
merge walk reads each candidate also as the merge of the markers of slots k and k + 1:
the field judges it at the arc half a gap past slot k, both markers are hidden (two
occlusion penalties; the detection gets label -1, as it stands for no single marker) and
the detection is explained; the better of the two readings counts, and the walk goes on
from the merged point, half a gap short of the second slot.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from dlojax import field as F
from dlojax.geometry import safe_div, safe_norm
from dlojax.labeling.arrays import fast_arccos, lookup, pick_at
from dlojax.labeling.carry import WalkState


class StepContext(NamedTuple):
    """What every step of one walk reads: the frame and the walk's static choices."""

    pts: jax.Array  # (M, 3) rows, metres
    valid: jax.Array  # (M,) bool: which rows are detections
    arcl: jax.Array  # (N,) arc length of each slot, metres
    params: F.FieldParams
    n: int  # N, slots
    max_skip: int  # largest step in slots
    tangent: str  # the tangent rule, one of TANGENTS
    merges: bool  # compile the merge reading
    merge_on: jax.Array  # () bool, traced: read merges in this walk
    uniform: bool  # one spacing for every gap
    spacing: jax.Array  # () or (N - 1,) metres
    k_step: int  # K, entries of the beam
    compact: bool  # one frame alone: fewer, larger kernels


def _cone(d, rho, u, a1):
    """cos, |sin| and theta of each candidate against the cone of half angle ``a1`` about
    the last chord ``u``: theta = |phi - a1|, phi the angle to the chord."""
    c = jnp.clip(safe_div(jnp.sum(d * u, -1), rho), -1.0 + 1e-7, 1.0 - 1e-7)
    sn = jnp.sqrt(1.0 - c * c)
    ca, sa = jnp.cos(a1), jnp.sin(a1)
    return c * ca + sn * sa, jnp.abs(sn * ca - c * sa), jnp.abs(fast_arccos(c) - a1)


def _reach(ctx: StepContext, entry: WalkState):
    """(arc_k, gap): arc lengths of steps of 1..max_skip slots from the current slot (None
    where every gap is one spacing: k slots span k spacings) and the next gap (0 past the
    last slot, where nothing is reachable)."""
    n = ctx.n
    if ctx.uniform:
        return None, jnp.where(entry.slot < n - 1, ctx.spacing, 0.0)
    s0 = pick_at(ctx.arcl, entry.slot)
    ks = entry.slot + jnp.arange(1, ctx.max_skip + 1)
    hot = (ks[:, None] == jnp.arange(n)[None, :])
    arc_k = jnp.where(ks <= n - 1, jnp.sum(jnp.where(hot, ctx.arcl, 0.0), -1) - s0, 0.0)
    return arc_k, arc_k[0]


def _either(ctx: StepContext, entry: WalkState, d, rho, u1, a1, smooth, mask, merge, arc_k,
            gap, kmax):
    """Gains under the ``"either"`` rule: each candidate takes the better of the circle
    (``smooth``: cos, sin, theta of the circle's rule) and the cone of the last chord,
    less the turn away from the circle's direction (:func:`dlojax.field.turn_cost`), or
    else a kink at the current marker."""
    cos_t, sin_t, theta = smooth
    # Two hypotheses for the tangent at the current point: the curvature of the last two
    # spans continues (circle), or it changes at this marker and the tangent is anywhere
    # on the cone of the last chord; each candidate takes the better. Where the cone rule
    # applies anyway both rows are the same.
    c2, s2, th2 = _cone(d, rho, u1, a1)
    cc = jnp.stack([cos_t, c2])
    ss = jnp.stack([sin_t, s2])
    tt = jnp.stack([theta, th2])
    out2 = F.fast_gain(jnp.stack([rho, rho]), cc, ss, tt, mask, arc_k, gap, kmax,
                       ctx.params, back=entry.back,
                       merge=None if merge is None else jnp.stack([merge, merge]))
    better = out2[0][1] > out2[0][0]
    g, k = (jnp.where(better, x[1], x[0]) for x in out2[:2])
    mg = jnp.where(better, out2[2][1], out2[2][0]) if ctx.merges else None
    theta = jnp.where(better, th2, theta)
    # Either smooth reading keeps near the direction the circle of the last two spans
    # predicts, where there is one (not after a skip, nor from a merged detection).
    arc = k.astype(rho.dtype) * gap if arc_k is None else lookup(arc_k, k - 1)
    cos_psi = F.turn_cos(d, rho, u1, entry.tan, arc, entry.arc_last)
    circle = (entry.npts >= 3) & ~entry.skipped & (entry.back <= 0)
    g = g - jnp.where(circle, F.turn_cost(cos_psi, ctx.params), 0.0)
    # A third: a kink at the current marker (the tangent free, one slot on), where a
    # loop's apex or a hairpin turns the chain further within one gap than either smooth
    # reading allows. Not from a merged detection, which lies off its slot.
    gk, thk = F.kink_gain(rho, gap, mask & (entry.npts >= 2) & (entry.back <= 0),
                          ctx.params)
    better = gk > g
    g, k, theta = (jnp.where(better, gk, g), jnp.where(better, 1, k),
                   jnp.where(better, thk, theta))
    mg = None if mg is None else mg & ~better
    return g, k, mg, theta


def entry_gains(ctx: StepContext, entry: WalkState):
    """Gains (M,) of every candidate for one walk entry (its state, the fields of
    :class:`~dlojax.labeling.carry.WalkState` without the K axis), their skips (slots),
    merges (bool), thetas (radians) and chord lengths (metres, from the current point);
    and the last chord's half angle (radians)."""
    d = ctx.pts - entry.point
    rho = safe_norm(d)
    # two Newton steps reach float32's floor from inv_sinc's start (4 by default)
    a1 = F.inv_sinc(safe_div(entry.chord_len, entry.arc_last), iters=2)
    u1 = entry.chord_dir
    # One arccos per candidate: against the tangent, or (cone rule) against the last
    # chord, theta = |phi - a1|, with cos/sin of theta by the angle difference.
    # Right after a step over hidden markers the circle through the last three points
    # would assume one curvature across the unseen span and the chord before it; the
    # cone of the last chord assumes only the constant-curvature arc it spans.
    use_cone = ((entry.npts < 3) | entry.skipped if ctx.tangent != "chord"
                else jnp.array(True))
    t = jnp.where(use_cone, u1, entry.tan)
    c = jnp.clip(safe_div(jnp.sum(d * t, -1), rho), -1.0 + 1e-7, 1.0 - 1e-7)
    sn = jnp.sqrt(1.0 - c * c)
    phi = fast_arccos(c)
    ca, sa = jnp.cos(a1), jnp.sin(a1)
    theta = jnp.where(use_cone, jnp.abs(phi - a1), phi)
    cos_t = jnp.where(use_cone, c * ca + sn * sa, c)
    sin_t = jnp.where(use_cone, jnp.abs(sn * ca - c * sa), sn)
    mask = ctx.valid & ~entry.visited & entry.alive
    # a merge is judged once the tangent is known (and it leaves the first three chain
    # points markers, which the first step's re-scoring reads by slot)
    merge = mask & (entry.npts >= 3) & ctx.merge_on if ctx.merges else None
    kmax = jnp.clip(ctx.n - 1 - entry.slot, 1, ctx.max_skip)
    arc_k, gap = _reach(ctx, entry)
    if ctx.tangent == "either":
        g, k, mg, theta = _either(ctx, entry, d, rho, u1, a1, (cos_t, sin_t, theta),
                                  mask, merge, arc_k, gap, kmax)
    else:
        out = F.fast_gain(rho, cos_t, sin_t, theta, mask, arc_k, gap, kmax, ctx.params,
                          back=entry.back, merge=merge)
        g, k = out[:2]
        mg = out[2] if ctx.merges else None
    if mg is None:
        mg = jnp.zeros(g.shape, bool)
    return g, k, mg, theta, a1, rho


def new_tangent(ctx: StepContext, entry: WalkState, rho, u2, a1):
    """Tangent (3,) at a candidate, reached from the current point of ``entry`` by a
    chord of length ``rho`` (metres) and unit direction ``u2`` (npts after the step >= 3);
    ``a1``: the last chord's half angle."""
    u1 = entry.chord_dir
    if ctx.tangent in ("circle", "either"):
        return F.circle_end_tangent(entry.chord_len[None], u1, rho[None], u2)
    if ctx.tangent == "reflect":
        # At the third point the tangent at the current one comes from the cone, in the
        # plane of the two chords; afterwards it is carried by reflection.
        v = u2 - jnp.sum(u2 * u1) * u1
        vn = safe_norm(v)
        v = jnp.where(vn > 1e-9, safe_div(v, vn), 0.0)
        t_cone = jnp.cos(a1) * u1 + jnp.sin(a1) * v
        t_cur = jnp.where(entry.npts >= 3, entry.tan, t_cone)
        return F.reflect(t_cur, u2)
    return entry.tan
