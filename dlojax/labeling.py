"""PCLG labeling: order unordered marker detections along the cable.

One frame at a time (:func:`label_frame`), batched at the public edge (:func:`label`: the
walks of many frames vmapped together, in chunks of :func:`chunk_frames`), a batch cut
over the CPU's cores (:mod:`dlojax.parallel`). For every
start (the most end-like detections, :data:`DEFAULT_STARTS` of them, or all) a beam of the
K best partial chains walks ``N - 1`` steps under ``lax.scan`` (K = 1: one greedy walk
for each of the ``FIRST_STEPS`` best first steps, a choice no tangent informs); each step
scores every detection with the PCC field (:mod:`dlojax.field`) given a local tangent,
may skip over hidden markers, or stops. A chain's score is

    sum over steps [field log-likelihood - w theta^2]
        - occlusion penalty * (hidden markers) - outlier penalty * (detections left out),

(the hidden markers charged as soon as a step skips them or the chain stops, so that
partial chains compare fairly in the beam)

and the chain of highest score wins; among chains within ``tie_margin`` nats of the best
the least bending one (smallest sum of theta^2) is taken. Detections off the chain get
label -1; hidden markers get order -1.

A step over hidden markers takes the slot count nearest the arc its candidate asks for;
once the chain is chosen and placed, its last skip is judged again over the slots left
free after the chain, and the likeliest count wins (see :func:`_last_skip`: the field's
covariance grows with the arcs a step spans, so a longer skip can be the likelier even
where the arc asked for rounds down).

Line-of-sight merges (``merges=True``, the default): a tracker that sees two markers on
nearly the same camera ray reports one detection at their mean. A merge walk reads each
candidate, once the chain has three points (a tangent), also as the merge of the markers
of slots k and k + 1: the field judges it at the arc half a gap past slot k, both
markers are hidden (two occlusion penalties; the detection gets label -1, as it stands
for no single marker) and the detection is explained; the better of the two readings
counts, and the walk goes on from the merged point, half a gap short of the second
slot. Without it a merged detection at a bend fits a marker after a hidden one. The
merge walks are one more group, the two most end-like starts walked again (every start
where starts are not ranked), and their chains join the others: a greedy walk cannot
see that a marker at a sharp bend, read as a merge, leaves the next marker without a
slot, but the plain walk's chain then scores better. A frame that the early exit
settles (every marker labelled) has no merge.

Early exit (greedy walks from ranked starts, the default): the walks go in groups, one
``lax.while_loop`` pass each, the first being the best first step of each of the
:data:`EARLY_STARTS` most end-like starts. When both find the same chain, and that chain
labels all N markers (detections it leaves out are outliers), it has been found from both
of its ends and the other groups are skipped: a clean frame costs 2 walks, where every
start and first step would be 16 (and 4 merge walks). Where they disagree but the
choice labels every marker (the second start is often an interior marker at a sharp
bend), one more walk, back from the far end of the chosen
chain, settles the frame if it finds the same chain. Any doubt left (a hidden marker, a
merge, ends that disagree) walks every start and rank and the merge groups, and the
choice among the chains is then exactly the one without the shortcut (the walk back is
not one of them). On simulated recordings the labels are the same with and without it
in all but a few frames (where both ends agreed on a chain that a walk from elsewhere
beats, or the other way round).
A batch (:func:`label`) keeps a queue of (frame, group) walks: the first group of every
frame, then the other groups of each frame the first leaves in doubt, taken a chunk at a
time, so that no chunk waits for a doubtful frame. Under a user's ``vmap`` of
:func:`label_frame` the loop runs as long as the most doubtful frame needs, and a frame
that is done keeps its result. Either way the labels do not depend on the other frames.

Orientation: with an ``anchor`` (where slot 0 sits, e.g. the clamp) the anchor is scored
as a point of the cable: seen from either chain end with that end's tangent, h hidden
slots away, under the same field (see :func:`_anchor_fit`); the fit joins every chain's
score, and the best placement fixes which end is slot 0 and how many end markers are
hidden before the first detection. Without an anchor, slot 0 is the chain end nearer the
coordinate origin and the chain starts at slot 0 (hidden markers at the ends are all put
after the last detection). A frame with a single detection is labelled only with an
anchor: its slot is the one whose arc from the anchor fits its distance best.
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from dlojax import field as F
from dlojax import xla
from dlojax.geometry import safe_div, safe_norm
from dlojax.parallel import concrete, map_slices
from dlojax.spec import DLOSpec, FrameStatus, Labeling, labels_from_order

__all__ = ["label", "label_frame", "TANGENTS"]

TANGENTS = ("circle", "chord", "reflect", "either")

DEFAULT_TANGENT = "either"
"""The tangent rule by default: each candidate judged by the better of the curvature
continuing through the current marker and the curvature changing at it (``"either"``),
or a kink there (the tangent free, one slot on: :func:`dlojax.field.kink_gain`), which
holds on smooth cables and on cables whose curvature changes at the markers (loops on a
table, stiff cables, tape), where ``"circle"`` alone loses loops (measured on simulated
cables of each of these kinds)."""

# First steps kept per start by the greedy walk (K = 1): the first step has no tangent,
# so the nearest detection on the locus may be a neighbouring turn of a loop; the true
# second marker is then nearly always the runner-up.
FIRST_STEPS = 2

DEFAULT_STARTS = 8
"""Walks per frame by default. A chain has two ends; the rest of the starts are for what
looks like an end without being one (a ghost beside the cable, a merged detection, the
far side of a hidden burst). On simulated recordings of 8 to 32 markers, 8 starts label
nearly as many frames exactly as walks from every detection, at a fraction of their
cost on the longer chains."""

EARLY_STARTS = 2
"""Starts walked first with ``early_exit``: the two most end-like detections (with an
anchor, the one nearest it and the most end-like other)."""

# Counts traces of the batched core (a test checks a second call does not retrace).
_TRACES = {"n": 0}


class _Beam(NamedTuple):
    score: jax.Array  # (K,) nats
    bend: jax.Array  # (K,) sum of theta^2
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


# The walk's carry inside its scan: a _Beam's fields (and the current point, the length
# and direction of the last chord) packed into two arrays, floats and ints. XLA on CPU
# gives every array a step writes a kernel of its own, and for one frame a walk step is
# all small kernels whose launch costs more than their arithmetic: with a field each,
# and each value of the chosen candidate picked on its own, a step at N = 32 ran 68
# kernels; packed, and compact (see _walk_start), about 26 (counted in a profile of the
# labeling).
_Carry = tuple  # (f (K, 15) float, i (K, 11 + M + N) int32)
_FLOATS = {"score": 0, "bend": 1, "arc_last": 2, "back": 3, "gain0": 4, "chord_len": 5,
           "tan": slice(6, 9), "point": slice(9, 12), "chord_dir": slice(12, 15)}
_INTS = {"alive": 0, "cur": 1, "prev": 2, "prev2": 3, "npts": 4, "slot": 5, "skipped": 6,
         "head": slice(7, 11)}  # then visited (M) from _VISITED, then order (the last N)
_VISITED = _INTS["head"].stop
_BOOLS = ("alive", "skipped", "visited")


def _pack(*, tan, point, chord_dir, head, visited, order, **scalar) -> _Carry:
    """The carry of a walk's fields (those of :class:`_Beam` and ``point``, the
    coordinates of row ``cur``; ``chord_len``, ``chord_dir``: length and unit direction
    of the last chord, row ``prev`` to ``cur``), leading axes alike."""
    dt = tan.dtype
    f = jnp.stack([scalar[k].astype(dt) for k, c in _FLOATS.items() if isinstance(c, int)], -1)
    i = jnp.stack([scalar[k].astype(jnp.int32) for k, c in _INTS.items() if isinstance(c, int)],
                  -1)
    return (jnp.concatenate([f, tan, point, chord_dir], -1),
            jnp.concatenate([i, head, visited, order], -1, dtype=jnp.int32))


def _write(carry: _Carry, floats, ints, writes, n) -> _Carry:
    """``carry`` with new values of its fields written column by column in place, each
    array by one elementwise expression (XLA: one kernel): ``floats``, ``ints`` map every
    scalar and 3-vector field to (value, hit): the value is written where ``hit`` (None:
    everywhere); ``writes`` (name, at, value, hit, width): ``value`` into column ``at``
    of field ``name`` (head, visited, order) where ``hit``."""
    f, i = carry

    def put(x, col, val, hit):
        w = jnp.arange(x.shape[-1]) == col
        if hit is not None:
            w = w & hit[..., None]
        return jnp.where(w, val.astype(x.dtype)[..., None], x)

    for name, (val, hit) in floats.items():
        cols = _FLOATS[name]
        if isinstance(cols, int):
            f = put(f, cols, val, hit)
        else:
            for j in range(cols.stop - cols.start):
                f = put(f, cols.start + j, val[..., j], hit)
    for name, (val, hit) in ints.items():
        i = put(i, _INTS[name], val, hit)
    start = {"head": _INTS["head"].start, "visited": _VISITED, "order": i.shape[-1] - n}
    for name, at, val, hit, width in writes:
        c = jnp.arange(i.shape[-1]) - start[name]
        w = (c == at[..., None]) & (c < width) & hit[..., None]
        i = jnp.where(w, jnp.asarray(val, i.dtype)[..., None], i)
    return f, i


class _Walk:
    """Named views of a :data:`_Carry` (``n``: markers, the length of ``order``)."""

    def __init__(self, carry: _Carry, n: int):
        self.f, self.i = carry
        self.n = n

    def __getattr__(self, name):
        if name in _FLOATS:
            return self.f[..., _FLOATS[name]]
        if name in _INTS:
            x = self.i[..., _INTS[name]]
        elif name == "visited":
            x = self.i[..., _VISITED:-self.n]
        elif name == "order":
            return self.i[..., -self.n:]
        else:
            raise AttributeError(name)
        return x.astype(bool) if name in _BOOLS else x


def _sanitize(points):
    """Rows, a validity mask and whether a row is partly or wholly non-finite (not NaN)."""
    empty = jnp.all(jnp.isnan(points), axis=-1)
    finite = jnp.all(jnp.isfinite(points), axis=-1)
    bad = ~finite & ~empty
    pts = jnp.where(finite[:, None], points, 0.0)
    return pts, finite, bad


def _pick(x, i):
    """``x[i]`` for a (possibly traced, batched) index as a one-hot sum over axis 0.

    Under ``vmap`` over frames ``x[i]`` is a gather on a batched operand, which XLA on
    CPU runs slowly; the masked sum fuses with the elementwise work around it.
    """
    hot = jnp.arange(x.shape[0]) == i
    hot = hot.reshape(hot.shape + (1,) * (x.ndim - 1))
    if x.dtype == jnp.bool_:
        return jnp.any(hot & x, axis=0)
    return jnp.sum(jnp.where(hot, x, jnp.zeros((), x.dtype)), axis=0).astype(x.dtype)


# x[i] for each index of a vector i (see _pick)
_pick_rows = jax.vmap(_pick, (None, 0))


def _point(pts, r):
    """The point of row ``r`` of ``pts`` (M, 3); a row of -1 (none) reads row 0, for a
    caller that masks it."""
    return _pick(pts, jnp.clip(r, 0, pts.shape[0] - 1))


def _lookup(table, idx):
    """``table[clip(idx)]`` for a 1-D table and indices of any shape, as a one-hot sum
    (for the same reason as :func:`_pick`: under a vmap over frames a gather is slow)."""
    n = table.shape[0]
    hot = jnp.clip(idx, 0, n - 1)[..., None] == jnp.arange(n)
    return jnp.sum(jnp.where(hot, table, jnp.zeros((), table.dtype)), axis=-1)


# arccos(x) = sqrt(1 - x) * P(x) on [0, 1], |error| <= 2e-8 rad (Abramowitz & Stegun
# 4.4.46): a square root and a polynomial vectorise, where XLA's arccos (an atan2) runs
# element by element and was the costliest piece of a walk step.
_ACOS = (1.5707963050, -0.2145988016, 0.0889789874, -0.0501743046, 0.0308918810,
         -0.0170881256, 0.0066700901, -0.0012624911)


def _fast_arccos(c):
    x = jnp.abs(c)
    poly = jnp.zeros_like(x) + _ACOS[-1]
    for a in _ACOS[-2::-1]:
        poly = poly * x + a
    r = jnp.sqrt(jnp.maximum(1.0 - x, 0.0)) * poly
    return jnp.where(c < 0, jnp.pi - r, r)


def _walk_start(pts, valid, start, spec, params, k_beam, max_skip, tangent, rank=None,
                merges=False, merge_on=True, compact=False):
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
    m = pts.shape[0]
    n = spec.n_markers
    arcl = spec.arclengths.astype(pts.dtype)
    dt = pts.dtype

    # First step: no tangent; theta is the angle that puts the candidate on the locus.
    p0 = _pick(pts, start)
    rho0 = safe_norm(pts - p0)
    mask0 = valid & (jnp.arange(m) != start)
    gain0, k0, theta0 = F.candidate_gain(rho0, None, mask0, 0, arcl, params, max_skip,
                                         with_theta=True)
    # Options: K extensions or stop right away (a lone detection: score 0).
    # The first step has no tangent: every detection within reach fits the locus, and
    # the choice is only judged once the chain has more points (see _rescore_first).
    # A greedy walk (K = 1) is therefore run once per kept first step: ``rank`` r takes
    # the r-th best first step.
    k_step = k_beam
    opts = jnp.concatenate([gain0, F.null_logit(params, n - 1)[None].astype(dt)])
    if rank is None:
        top, idx = jax.lax.top_k(opts, k_beam)
    else:
        top, idx = jax.lax.top_k(opts, min(FIRST_STEPS, m + 1))
        top, idx = _pick(top, rank)[None], _pick(idx, rank)[None]
    is_stop = idx == m
    j = jnp.where(is_stop, start, idx)
    kk = jnp.where(is_stop, 0, _lookup(k0, idx))
    # A second "stop" option would duplicate the first: only the first stop lives.
    first_stop = jnp.cumsum(is_stop) <= 1
    score = jnp.where(is_stop & ~first_stop, -jnp.inf, top)
    rows = jnp.arange(m)[None, :]
    visited = (rows == start) | (rows == j[:, None])
    slots = jnp.arange(n)[None, :]
    order = jnp.where(slots == 0, start, jnp.where(slots == kk[:, None], j[:, None], -1))
    order = order.astype(jnp.int32)
    arc_last = jnp.where(is_stop, 1.0, _lookup(arcl, kk))
    beam = _Beam(
        score=score,
        bend=jnp.where(is_stop, 0.0, _lookup(theta0, idx) ** 2),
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
        gain0=jnp.where(is_stop, 0.0, _lookup(gain0, idx)),
        back=jnp.zeros((k_beam,), dt),
        skipped=jnp.zeros((k_beam,), bool),
    )

    uniform = jnp.ndim(spec.spacing) == 0
    spacing = jnp.asarray(spec.spacing, dt)

    def entry_gains(w: _Walk):
        """Gains (M,) of every candidate for one walk entry, their skips, merges,
        thetas and chord lengths (from the current point); and the last chord's half
        angle."""
        d = pts - w.point
        rho = safe_norm(d)
        # two Newton steps reach float32's floor from inv_sinc's start (4 by default)
        a1 = F.inv_sinc(safe_div(w.chord_len, w.arc_last), iters=2)
        u1 = w.chord_dir
        # One arccos per candidate: against the tangent, or (cone rule) against the last
        # chord, theta = |phi - a1|, with cos/sin of theta by the angle difference.
        # Right after a step over hidden markers the circle through the last three points
        # would assume one curvature across the unseen span and the chord before it; the
        # cone of the last chord assumes only the constant-curvature arc it spans.
        use_cone = (w.npts < 3) | w.skipped if tangent != "chord" else jnp.array(True)
        t = jnp.where(use_cone, u1, w.tan)
        c = jnp.clip(safe_div(jnp.sum(d * t, -1), rho), -1.0 + 1e-7, 1.0 - 1e-7)
        sn = jnp.sqrt(1.0 - c * c)
        phi = _fast_arccos(c)
        ca, sa = jnp.cos(a1), jnp.sin(a1)
        theta = jnp.where(use_cone, jnp.abs(phi - a1), phi)
        cos_t = jnp.where(use_cone, c * ca + sn * sa, c)
        sin_t = jnp.where(use_cone, jnp.abs(sn * ca - c * sa), sn)
        mask = valid & ~w.visited & w.alive
        # a merge is judged once the tangent is known (and it leaves the first three
        # chain points markers, which the first step's re-scoring reads by slot)
        merge = mask & (w.npts >= 3) & merge_on if merges else None
        kmax = jnp.clip(n - 1 - w.slot, 1, max_skip)
        if uniform:
            # k slots span k spacings; past the last slot nothing is reachable.
            arc_k, gap = None, jnp.where(w.slot < n - 1, spacing, 0.0)
        else:
            s0 = _pick(arcl, w.slot)
            ks = w.slot + jnp.arange(1, max_skip + 1)
            hot = (ks[:, None] == jnp.arange(n)[None, :])
            arc_k = jnp.where(ks <= n - 1, jnp.sum(jnp.where(hot, arcl, 0.0), -1) - s0, 0.0)
            gap = arc_k[0]
        if tangent == "either":
            # Two hypotheses for the tangent at the current point: the curvature of the
            # last two spans continues (circle), or it changes at this marker and the
            # tangent is anywhere on the cone of the last chord; each candidate takes
            # the better. Where the cone rule applies anyway both rows are the same.
            c2 = jnp.clip(safe_div(jnp.sum(d * u1, -1), rho), -1.0 + 1e-7, 1.0 - 1e-7)
            sn2 = jnp.sqrt(1.0 - c2 * c2)
            th2 = jnp.abs(_fast_arccos(c2) - a1)
            cc = jnp.stack([cos_t, c2 * ca + sn2 * sa])
            ss = jnp.stack([sin_t, jnp.abs(sn2 * ca - c2 * sa)])
            tt = jnp.stack([theta, th2])
            out2 = F.fast_gain(jnp.stack([rho, rho]), cc, ss, tt, mask, arc_k, gap, kmax,
                               params, back=w.back,
                               merge=None if merge is None else jnp.stack([merge, merge]))
            better = out2[0][1] > out2[0][0]
            g, k = (jnp.where(better, x[1], x[0]) for x in out2[:2])
            mg = jnp.where(better, out2[2][1], out2[2][0]) if merges else None
            theta = jnp.where(better, th2, theta)
            # A third: a kink at the current marker (the tangent free, one slot on), where
            # a loop's apex or a hairpin turns the chain further within one gap than
            # either smooth reading allows. Not from a merged detection, which lies off
            # its slot.
            gk, thk = F.kink_gain(rho, gap, mask & (w.npts >= 2) & (w.back <= 0), params)
            better = gk > g
            g, k, theta = (jnp.where(better, gk, g), jnp.where(better, 1, k),
                           jnp.where(better, thk, theta))
            mg = None if mg is None else mg & ~better
        else:
            out = F.fast_gain(rho, cos_t, sin_t, theta, mask, arc_k, gap, kmax, params,
                              back=w.back, merge=merge)
            g, k = out[:2]
            mg = out[2] if merges else None
        if mg is None:
            mg = jnp.zeros(g.shape, bool)
        return g, k, mg, theta, a1, rho

    def new_tangent(w: _Walk, rho, u2, a1):
        """Tangent at a candidate, reached from the current point by a chord of length
        ``rho`` and direction ``u2`` (npts after the step >= 3)."""
        u1 = w.chord_dir
        if tangent in ("circle", "either"):
            return F.circle_end_tangent(w.chord_len[None], u1, rho[None], u2)
        if tangent == "reflect":
            # At the third point the tangent at the current one comes from the cone,
            # in the plane of the two chords; afterwards it is carried by reflection.
            v = u2 - jnp.sum(u2 * u1) * u1
            vn = safe_norm(v)
            v = jnp.where(vn > 1e-9, safe_div(v, vn), 0.0)
            t_cone = jnp.cos(a1) * u1 + jnp.sin(a1) * v
            t_cur = jnp.where(w.npts >= 3, w.tan, t_cone)
            return F.reflect(t_cur, u2)
        return w.tan

    def step(carry: _Carry, _):
        beam = _Walk(carry, n)
        # (K, M): gains, skips, merges, thetas, chord lengths from the current point
        g, k, mg, theta, a1, rho = jax.vmap(lambda c: entry_gains(_Walk(c, n)))(carry)
        if compact:
            u2 = safe_div(pts - beam.point[:, None], rho[..., None])  # chord directions
            # All a step reads of its chosen candidate, one array: gain, skip and merge,
            # theta, the point, the chord to it, the tangent there (every candidate's:
            # cheap beside kernels of their own); the barrier keeps XLA from taking it
            # apart again. One gather reads the chosen row.
            tan_c = jax.vmap(lambda c, *a: jax.vmap(
                lambda r, u: new_tangent(_Walk(c, n), r, u, a[2]))(*a[:2]))(carry, rho, u2, a1)
            per_cand = jax.lax.optimization_barrier(jnp.concatenate(
                [g[..., None], (2 * k + mg)[..., None].astype(dt), theta[..., None],
                 jnp.broadcast_to(pts, g.shape + (3,)), rho[..., None], u2, tan_c], -1))
            g = per_cand[..., 0]
        ext = beam.score[:, None] + g
        stay = beam.score[:, None] + jnp.where(
            beam.alive, F.null_logit(params, n - 1 - beam.slot), 0.0)[:, None]
        opts = jnp.concatenate([ext, stay], axis=1)
        if k_step == 1:
            # the first best option, by two plain reductions: XLA on CPU runs argmax's
            # (value, index) reduction element by element
            top = jnp.max(opts, axis=1)
            choice = jnp.min(jnp.where(opts == top[:, None], jnp.arange(m + 1), m + 1), axis=1)
            bc = carry
        else:
            # Pruning ranks a partial chain by its score plus the most its remaining slots
            # could still gain, one outlier penalty each while detections are left: chains
            # kept at the same depth stand at different slots, and one that skipped a
            # seen marker as hidden (one occlusion penalty) would otherwise stay ahead of
            # the true chain, which took that marker through a short and a long chord,
            # until the true one's last step, after it had been pruned. The best stopped
            # chain is always kept: its score is final.
            left = jnp.sum(valid & ~beam.visited, -1) - 1
            future = F.outlier_penalty(params) * jnp.minimum(
                n - 1 - (beam.slot[:, None] + k + mg), left[:, None])
            rank = jnp.concatenate([ext + jnp.where(beam.alive[:, None], future, 0.0),
                                    stay], axis=1).reshape(-1)
            best_stay = jnp.argmax(stay[:, 0]) * (m + 1) + m
            rank = jnp.where(jnp.arange(rank.shape[0]) == best_stay, jnp.inf, rank)
            _, idx = jax.lax.top_k(rank, k_step)
            top = _lookup(opts.reshape(-1), idx)
            parent = idx // (m + 1)
            choice = idx % (m + 1)
            per = per_cand if compact else (k, mg, theta, rho, a1)
            bc, per = jax.tree_util.tree_map(lambda x: _pick_rows(x, parent), (carry, per))
            if compact:
                per_cand = per
            else:
                k, mg, theta, rho, a1 = per
        b = _Walk(bc, n)
        is_stop = choice == m
        ok = ~is_stop
        jj = jnp.clip(choice, 0, m - 1)
        if compact:
            chosen = jnp.take_along_axis(per_cand, jj[:, None, None], axis=1)[:, 0]  # (K, 13)
            code = chosen[:, 1].astype(jnp.int32)
            kk, merged, th = code // 2, ok & (code % 2 == 1), chosen[:, 2]
            q, chord_len, chord_dir, tan_new = (chosen[:, 3:6], chosen[:, 6], chosen[:, 7:10],
                                                chosen[:, 10:13])
        else:
            # one-hot picks: each fuses with the work before it, vectorised over the batch
            kk, th, merged, chord_len = (jax.vmap(_pick)(x, jj) for x in (k, theta, mg, rho))
            merged = ok & merged
            q = _pick_rows(pts, jj)
            chord_dir = safe_div(q - b.point, chord_len[:, None])  # the chosen chord's only
            tan_new = jax.vmap(lambda c, *a: new_tangent(_Walk(c, n), *a))(bc, chord_len,
                                                                            chord_dir, a1)
        kk = jnp.where(is_stop, 0, kk)
        # a merge of slots (first, first + 1): the chain goes on from the second
        first = b.slot + kk
        new_slot = first + merged.astype(jnp.int32)
        # arc lengths at slots first, new_slot, the current slot and first - 1 (0 past
        # either end), in one lookup
        at_slots = jnp.stack([first, new_slot, b.slot, first - 1], 1)
        arcs = jnp.sum(jnp.where(at_slots[..., None] == jnp.arange(n), arcl, 0.0), -1)
        a_first, a_new, a_cur, a_before = (arcs[:, i] for i in range(4))
        back = jnp.where(merged, 0.5 * (a_new - a_first), 0.0)
        # the new value of each field, and where it is written (None: everywhere; else
        # where the walk took a step)
        floats = dict(
            score=(top, None), bend=(b.bend + th * th, ok),
            arc_last=(a_first + back - (a_cur - b.back), ok), back=(back, ok),
            gain0=(b.gain0, None), chord_len=(chord_len, ok), tan=(tan_new, ok), point=(q, ok),
            chord_dir=(chord_dir, ok))
        ints = dict(
            alive=(b.alive & ok, None), cur=(jj, ok), prev=(b.cur, ok), prev2=(b.prev, ok),
            npts=(b.npts + 1, ok), slot=(new_slot, None),
            skipped=(F.stepped_over_hidden(a_first - a_cur, a_first - a_before), ok))
        # one-hot writes of the new row's place in head, visited and order: scatters
        # under vmap are slow on CPU
        writes = (("head", b.npts, jj, ok, 4), ("visited", jj, 1, ok, m),
                  ("order", new_slot, jj, ok & ~merged, n))
        if compact:
            # every column written by one elementwise expression, one kernel (new arrays
            # concatenated were a kernel each)
            return jax.lax.optimization_barrier(_write(bc, floats, ints, writes, n)), None

        def kept(name, new, hit):
            old = getattr(b, name)
            return new if hit is None else jnp.where(
                hit.reshape(hit.shape + (1,) * (old.ndim - 1)), new, old)

        return _pack(**{f: kept(f, *v) for f, v in {**floats, **ints}.items()}, **{
            name: jnp.where(hit[:, None] & (jnp.arange(w) == at[:, None]),
                            jnp.expand_dims(jnp.asarray(val), -1), getattr(b, name))
            for name, at, val, hit, w in writes}), None

    if n > 2:
        chord = _pick_rows(pts, beam.cur) - _pick_rows(pts, beam.prev)
        cn = safe_norm(chord)
        carry = _pack(**beam._asdict(), point=_pick_rows(pts, beam.cur), chord_len=cn,
                      chord_dir=safe_div(chord, cn[:, None]))
        # two steps a loop pass: fewer passes for a single frame (its latency)
        carry, _ = jax.lax.scan(step, carry, None, length=n - 2, unroll=2)
        w = _Walk(carry, n)
        beam = _Beam(**{f: getattr(w, f) for f in _Beam._fields})
    # (an entry that never had a finite score stays -inf: its first gain is -inf too)
    fix = jax.vmap(lambda b: _rescore_first(pts, b, arcl, params, tangent))(beam)
    return beam._replace(score=beam.score + jnp.where(jnp.isfinite(beam.score), fix, 0.0))


def _rescore_first(pts, b: _Beam, arcl, params, tangent):
    """Score change when the first step is judged like every other one (one entry).

    The first step had no tangent, so any detection within an arc's reach fitted the
    locus. Once the chain has more points, the tangent at its second point is known
    looking backwards (circle through points 3, 2, 1, or the cone of chord 2 -> 1), and
    the first point is scored with it, as a walk from the other end would.
    """
    p0, p1, p2, p3 = (_point(pts, b.head[i]) for i in range(4))
    k0 = jnp.argmax(b.order == b.head[1]).astype(jnp.int32)  # slot of the second point
    d = p0 - p1
    rho = safe_norm(d)
    arc = jnp.where(k0 > 0, _pick(arcl, k0), 1.0)
    chord = p1 - p2
    cn = safe_norm(chord)
    s2 = jnp.argmax(b.order == b.head[2])
    a1 = F.inv_sinc(safe_div(cn, _pick(arcl, s2) - arc))
    theta = F.cone_theta(safe_div(chord, cn), a1, d, rho)
    if tangent != "chord":
        tb = F.circle_tangent(p3, p2, p1)
        th_c = jnp.arccos(jnp.clip(safe_div(jnp.sum(d * tb), rho), -1.0 + 1e-7, 1.0 - 1e-7))
        theta = jnp.where(b.npts >= 4, th_c, theta)
    g = (F.log_likelihood(rho / arc, theta, params, k0) - F.bend_weight(params) * theta**2
         - F.occlusion_penalty(params) * (k0 - 1) + F.outlier_penalty(params))
    if tangent == "either":  # or a kink at the second point, as the walk reads steps
        gk, _ = F.kink_gain(rho, jnp.where(k0 == 1, arc, 0.0), True, params)
        g = jnp.maximum(g, gk)
    return jnp.where(b.npts >= 3, g - b.gain0, 0.0)


def _orient(order_rel, last_slot, last_row, pts, anchor, arcl, has_anchor, tol):
    """Final (N,) order from relative slots 0..last_slot, oriented and shifted;
    ``last_row``: the chain's last detection (a merge has no slot of its own)."""
    n = order_rel.shape[0]
    first = _pick(pts, order_rel[0])
    last = _pick(pts, last_row)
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
    return _place(order_rel, last_slot, rev, h0)


def _end_theta(pe, p1, p2, arc1, npts, q, tangent):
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


def _anchor_fit(pts, b: _Beam, anchor, arcl, params, tangent):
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
    head = [_point(pts, r) for r in (hd[0], hd[1], hd[2])]
    tail = [_point(pts, r) for r in (b.cur, b.prev, b.prev2)]
    rho_a, th_a = _end_theta(*head, _pick(arcl, s1), b.npts, anchor, tangent)
    rho_b, th_b = _end_theta(*tail, b.arc_last, b.npts, anchor, tangent)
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
    sl = F.slack(params)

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
        ok = (h <= spare) & (at_slot0 | (rho <= arc * (1.0 + sl)))
        return jnp.where(ok, ll, -jnp.inf)

    both = jnp.stack([fit(rho_a, th_a, arc_h, skip_a, h == 0),
                      fit(rho_b, th_b, arc_hb, skip_b, (h == 0) & ~merge_end)])  # (2, N)
    best = jnp.argmax(both.reshape(-1))
    return both.reshape(-1)[best], best // n == 1, (best % n).astype(jnp.int32)


def _place(order_rel, last_slot, rev, h0):
    """Final (N,) order: relative slots 0..last_slot, reversed if ``rev``, shifted by h0."""
    n = order_rel.shape[0]
    i = jnp.arange(n) - h0
    src = jnp.where(rev, last_slot - i, i)
    ok = (i >= 0) & (i <= last_slot)
    return jnp.where(ok, _lookup(order_rel, src), -1)


def _last_skip(pts, order, npts, arcl, params, tangent, max_skip):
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
    base = _lookup(before, first_after)
    base1, next1 = _lookup(before, base), _lookup(after, first_after)
    base2, next2 = _lookup(before, base1), _lookup(after, next1)
    free = n - 1 - jnp.max(jnp.where(seen, slots, -1))
    # judged from the base's side where it has a tangent, else from the far side's
    near = base1 >= 0
    on = ((first_after >= 0) & (near | (next1 < n)) & (free > 0)
          & (npts == jnp.sum(seen)))

    def row(s):
        return _point(pts, _lookup(order, s))

    end, inner, inner2 = (jnp.where(near, base, first_after), jnp.where(near, base1, next1),
                          jnp.where(near, base2, next2))
    circle = (jnp.abs(end - inner) == 1) & (inner2 >= 0) & (inner2 < n)
    span = jnp.abs(_lookup(arcl, end) - _lookup(arcl, inner))
    rho, theta = _end_theta(row(end), row(inner), row(inner2), span, jnp.where(circle, 3, 2),
                            row(jnp.where(near, first_after, base)), tangent)
    k = first_after - base
    d = slots  # slots the skip might grow by
    kk = k + d
    arc = _lookup(arcl, base + kk) - _lookup(arcl, base)
    arc = jnp.where(arc > 0, arc, 1.0)
    ll = F.log_likelihood(rho / arc, theta, params, kk.astype(pts.dtype))
    ok = (d == 0) | ((d <= free) & (kk <= max_skip) & (rho <= arc * (1.0 + F.slack(params))))
    ll = jnp.where(ok, ll, -jnp.inf)
    grow = jnp.where(on, jnp.argmax(ll), 0)
    gain = jnp.where(on, _lookup(ll, grow) - ll[0], 0.0)
    src = jnp.where(slots >= first_after + grow, slots - grow, slots)
    moved = jnp.where((slots >= first_after) & (slots < first_after + grow), -1,
                      _lookup(order, src))
    return jnp.where(on, moved, order).astype(order.dtype), gain


END_NEIGHBOURS = 10
"""Detections per row that :func:`end_scores` pairs up: the nearest within its ring."""


def end_scores(pts, valid, spacing):
    """How end-like each detection is (M,), higher = more end-like.

    An interior marker has detections at about one spacing on both sides; an end has
    them on one side only. The score is minus the best "opposite pair": the most negative
    cosine between the directions to two detections within 0.3-1.3 spacings (of those,
    the :data:`END_NEIGHBOURS` nearest: a ring holds a few, so the pairs cost O(M) rather
    than O(M^2) per row). Used to restrict the starts of the walk.
    """
    m = pts.shape[0]
    d = pts[None, :, :] - pts[:, None, :]
    rho = safe_norm(d)
    near = valid[None, :] & valid[:, None] & (rho > 0.3 * spacing) & (rho < 1.3 * spacing)
    if m - 1 > END_NEIGHBOURS:
        _, idx = jax.lax.top_k(jnp.where(near, -rho, -jnp.inf), END_NEIGHBOURS)
        d = jnp.take_along_axis(d, idx[..., None], axis=1)
        rho = jnp.take_along_axis(rho, idx, axis=1)
        near = jnp.take_along_axis(near, idx, axis=1)
    u = safe_div(d, rho[..., None])
    # The directions' components apart and materialised, and the pairs of one partner
    # at a time (an elementwise minimum): a reduction over the pairs' two axes ran
    # element by element on CPU, each pair normalising its two directions again
    # (a fifth of a batch's kernel time at N = 8, in a profile of the labeling).
    ux, uy, uz, near = jax.lax.optimization_barrier((u[..., 0], u[..., 1], u[..., 2], near))
    # (a direction with itself is no pair: a lone neighbour scores exactly 1, so that
    # ends tie exactly and the lower row starts first, whatever the rounding of u.u)
    worst = jnp.ones(ux.shape, ux.dtype)
    partner = jnp.arange(ux.shape[1])
    for j in range(ux.shape[1]):
        c = ux[:, j:j + 1] * ux + uy[:, j:j + 1] * uy + uz[:, j:j + 1] * uz
        worst = jnp.minimum(worst, jnp.where(near[:, j:j + 1] & near & (partner != j), c, 1.0))
    return jnp.where(valid, jnp.min(worst, -1), -jnp.inf)


class _Plan(NamedTuple):
    """How the starts of a frame of ``m`` rows are walked (static)."""

    k_beam: int  # K, entries of each start's beam
    ranked: bool  # starts are the most end-like detections (else every row)
    early: bool  # groups of EARLY_STARTS, the rest skipped once the first is sure
    per_group: int  # starts a group walks together (a block of the ranked starts)
    ranks: int  # first steps a group walks from each of its starts (greedy walks)
    passes: int  # groups per block: its first-step ranks one group each, or all at once
    blocks: int  # blocks of per_group starts over all the starts
    groups: int  # groups walked in all: the plain ones, then the merge groups
    plain: int  # groups of walks without the merge reading, over all the starts
    n_walk: int  # starts in all
    width: int  # walks (beam entries) a group steps together


def _plan(m, beam, n_starts, early_exit, merges=True) -> _Plan:
    """The :class:`_Plan` of :func:`label_frame`'s arguments for frames of ``m`` rows.

    With the early exit a group is one first-step rank of a block of
    :data:`EARLY_STARTS` starts, the best first steps of the most end-like starts
    first: a clean frame needs only those. Otherwise one group walks every start and
    rank. With ``merges`` the first block's groups are walked again, reading merges (see
    :func:`_merge_starts`)."""
    k_beam = int(min(beam, m + 1))
    ranked = not (n_starts is None or n_starts >= m)
    early = bool(early_exit and ranked and k_beam == 1 and n_starts > EARLY_STARTS)
    first_steps = min(FIRST_STEPS, m + 1) if k_beam == 1 else 1
    ranks = 1 if early else first_steps
    passes = first_steps // ranks
    n_walk = int(n_starts) if ranked else m
    e = EARLY_STARTS if early else n_walk
    blocks = -(-n_walk // e)
    plain = blocks * passes
    return _Plan(k_beam, ranked, early, e, ranks, passes, blocks,
                 plain + passes * int(bool(merges)), plain, n_walk, e * ranks * k_beam)


def _merge_starts(plan: _Plan) -> int:
    """Starts the merge groups walk: the :data:`EARLY_STARTS` most end-like (every
    start where they are not ranked), whether or not the early exit is on, so that a
    frame in doubt gets the same chains either way."""
    return min(EARLY_STARTS, plan.n_walk) if plan.ranked else plan.n_walk


class _Chains(NamedTuple):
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


def _starts(pts, valid, spec, anchor, plan: _Plan):
    """(groups * per_group,) rows the walks start from, most end-like first (padding:
    row 0, never walked)."""
    m = pts.shape[0]
    if not plan.ranked:
        starts = jnp.arange(m)
    else:
        es = end_scores(pts, valid, spec.mean_spacing.astype(pts.dtype))
        if anchor is not None:
            # slot 0 sits at the anchor: the detection nearest it always starts a walk.
            da = jnp.where(valid, safe_norm(pts - jnp.asarray(anchor, pts.dtype)), jnp.inf)
            es = jnp.where(jnp.arange(m) == jnp.argmin(da), jnp.inf, es)
        _, starts = jax.lax.top_k(es, plan.n_walk)
    pad = plan.blocks * plan.per_group - plan.n_walk
    return jnp.concatenate([starts, jnp.zeros((pad,), starts.dtype)]).astype(jnp.int32)


def _choose(score, bend, tie_margin):
    """The best chain; least bending among those within ``tie_margin`` nats."""
    best = jnp.max(score)
    return jnp.argmin(jnp.where(score >= best - tie_margin, bend, jnp.inf)), best


def _walk_group(pts, valid, starts, g, anchor, spec, params, plan: _Plan, *, max_skip,
                tangent, tie_margin, merges, back_from=None, target=None,
                compact=False) -> _Chains:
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
    sub = _pick(starts.reshape(plan.blocks, e), block)
    at = block * e + jnp.arange(e)  # places of the group's starts, most end-like first
    use = _pick_rows(valid, sub) & (at < plan.n_walk)
    use = use & (~merge_on | (at < _merge_starts(plan)))
    if back_from is not None:
        is_back = back_from >= 0
        sub = jnp.where(is_back, back_from, sub)
        use = jnp.where(is_back, jnp.arange(e) == 0, use)
        g = jnp.where(is_back, 0, g)
    walk = functools.partial(_walk_start, pts, valid, spec=spec, params=params,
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
    order = jax.vmap(lambda o, s, c: _orient(o, s, c, pts, a, arcl, anchor is not None, tol))(
        flat.order, flat.slot, flat.cur)
    if anchor is not None:
        # The anchor is a point of the cable at slot 0: each chain is also judged by how
        # well it explains it (h = 0 always can, so the fit is finite).
        fit, rev, h0 = jax.vmap(lambda b: _anchor_fit(pts, b, a, arcl, params, tangent))(flat)
        score = score + jnp.where(jnp.isfinite(fit), fit, 0.0)
        order = jnp.where(jnp.isfinite(fit)[:, None],
                          jax.vmap(_place)(flat.order, flat.slot, rev, h0), order)
    if plan.early:
        # Sure (read after the first group: the best first step of each of the most
        # end-like starts): each start's chain is the group's choice, one that leaves
        # no marker hidden, so it was found from both of its ends.
        # Else, where the choice leaves no marker hidden, the walk back from its far end
        # (another group, best first step) settles the frame if it finds the same chain:
        # the second most end-like start is often an interior marker at a sharp bend.
        pick, _ = _choose(score, flat.bend, tie_margin)
        chosen = _pick(order, pick)
        per = score.reshape(e, -1)
        own = jnp.argmax(per, axis=1) + per.shape[1] * jnp.arange(e)
        complete = _pick(flat.npts, pick) == n
        sure = (jnp.all(_pick_rows(order, own) == chosen[None]) & complete
                & jnp.all(jnp.isfinite(per.max(1))))
        far = jnp.where(complete & ~sure, _pick(flat.cur, pick), -1).astype(jnp.int32)
        if back_from is not None:
            found = jnp.all(order[0] == target) & jnp.isfinite(score[0])
            sure = jnp.where(is_back, found, sure)
            far = jnp.where(is_back, -1, far)
    else:
        sure = jnp.asarray(plan.groups == 1)
        chosen, far = jnp.full((n,), -1, jnp.int32), jnp.asarray(-1, jnp.int32)
    return _Chains(score, flat.bend, flat.npts, order, sure, far, chosen)


def _finish(pts, valid, bad, chains: _Chains, spec, params, tie_margin, has_anchor,
            tangent, max_skip) -> Labeling:
    """The frame's labeling from all the chains walked (unwalked ones score -inf), its
    last skip judged again (:func:`_last_skip`); ``pts``, ``valid``, ``bad`` (M,) from
    :func:`_sanitize`. With an anchor one detection is a chain (the anchor places it);
    without, a chain needs two."""
    m = valid.shape[0]
    fewest = 1 if has_anchor else 2
    n_valid = jnp.sum(valid)
    pick, best = _choose(chains.score, chains.bend, tie_margin)
    order, npts = _pick(chains.order, pick), _pick(chains.npts, pick)
    order, regain = _last_skip(pts, order, npts, spec.arclengths.astype(pts.dtype), params,
                               tangent, max_skip)
    chain_score = (_pick(chains.score, pick) + regain
                   - F.outlier_penalty(params) * (n_valid - 1).astype(chains.score.dtype))
    status = jnp.where(
        jnp.any(bad), FrameStatus.NON_FINITE,
        jnp.where(n_valid < fewest, FrameStatus.TOO_FEW,
                  jnp.where(~jnp.isfinite(best) | (npts < fewest), FrameStatus.NO_CHAIN,
                            FrameStatus.OK))).astype(jnp.int32)
    ok = status == FrameStatus.OK
    order = jnp.where(ok, order, -1).astype(jnp.int32)
    labels = jnp.where(ok, labels_from_order(order, m), -1)
    chain_score = jnp.where(ok, chain_score, -jnp.inf)
    confidence = jnp.where(ok, chain_confidence(chains.score, chains.order, pick), 0.0)
    return Labeling(order=order, labels=labels, score=chain_score, ok=ok, status=status,
                    confidence=confidence.astype(chain_score.dtype))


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


def _unwalked(groups, plan: _Plan, n, dtype):
    """Chains of ``groups`` groups not walked yet: (groups, W, ...) leaves, no ``sure``
    (only the walk's loop reads it)."""
    w = plan.width
    return _Chains(jnp.full((groups, w), -jnp.inf, dtype), jnp.zeros((groups, w), dtype),
                   jnp.zeros((groups, w), jnp.int32), jnp.full((groups, w, n), -1, jnp.int32),
                   None, None, None)


def _flat(chains: _Chains) -> _Chains:
    """(groups, W, ...) chains as (groups * W, ...)."""
    return jax.tree_util.tree_map(lambda x: x.reshape((-1,) + x.shape[2:]), chains)


def _early_exit_next(c: _Chains, first, back):
    """The early exit's rule after a frame's first group (``first``) or its walk back
    (``back``), from that walk's chains ``c``: (walk back next, walk the other groups
    next). The walk back comes where the first group is not sure but its choice labels
    every marker (``c.far`` >= 0); a frame that neither settles is in doubt."""
    go_back = first & ~c.sure & (c.far >= 0)
    return go_back, (first | back) & ~c.sure & ~go_back


WIDE_BEAM = 4
"""K of the wide search without an anchor: the beam a frame in doubt is labelled again
with from each of its ``n_starts`` starts (see :func:`chain_doubt`)."""

WIDE_BEAM_ANCHORED = 32
"""K of the wide search where an anchor is given: slot 0 lies at the anchor, so the beam
starts from the :data:`WIDE_STARTS_ANCHORED` most end-like detections only (the one
nearest the anchor among them) and keeps this many chains (a loop's crossing or a tight
turn leaves the true chain behind partial chains that look likelier for some steps; on
simulated looped cables a wider beam from two starts found it more often than a narrow
one from every start, for as many walks)."""

WIDE_STARTS_ANCHORED = 2
"""Starts of the wide search where an anchor is given (see :data:`WIDE_BEAM_ANCHORED`)."""


def wide_search(wide_beam, n_starts, has_anchor):
    """``(K, starts)`` of the wide search: ``wide_beam`` None is the default
    (:data:`WIDE_BEAM_ANCHORED` chains from :data:`WIDE_STARTS_ANCHORED` starts with an
    anchor, :data:`WIDE_BEAM` from each of ``n_starts`` without); an int K walks K from
    each of ``n_starts``; K = 0: no wide search."""
    if wide_beam is not None:
        return int(wide_beam), n_starts
    if not has_anchor:
        return WIDE_BEAM, n_starts
    starts = WIDE_STARTS_ANCHORED if n_starts is None else min(WIDE_STARTS_ANCHORED, n_starts)
    return WIDE_BEAM_ANCHORED, starts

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
    # merge of two hidden slots in a row) lies within a gap of a seen marker: a walk
    # that skipped a slot, and the rest of the chain shifted by it, leaves out the
    # marker it had no slot for
    left_near: jax.Array


def chain_doubt(pts, valid, order, labels, ok, spec, params):
    """Whether a greedy chain is in doubt, so that the frame is searched wide (one frame).

    A chain is in doubt where it was not found at all (``~ok``); where a detection it left
    out could fill one of its hidden slots (within reach of the seen markers on both sides
    of that slot: a greedy step that skipped a detected marker, e.g. a gap shorter than
    the spacing); where a detection left out lies within a gap of a seen marker of a
    chain with a hidden slot between seen ones (a skipped slot that shifted the rest of
    the chain, see :class:`ChainChecks`); where two seen neighbours lie further apart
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
    sl = F.slack(params)
    slots = jnp.arange(n)
    seen = order >= 0
    at = _pick_rows(pts, jnp.clip(order, 0, pts.shape[0] - 1))  # (N, 3)
    before = jax.lax.cummax(jnp.where(seen, slots, -1))
    after = jax.lax.cummin(jnp.where(seen, slots, n)[::-1])[::-1]
    left = valid & (labels < 0)
    d = safe_norm(pts[:, None, :] - at[None, :, :])  # (M, N): row to each slot's marker

    def within(nb):
        """(M, N): each row within reach of the seen marker ``nb`` (N,) of each slot."""
        has = (nb >= 0) & (nb < n)
        nbc = jnp.clip(nb, 0, n - 1)
        arc = jnp.abs(arcl - _lookup(arcl, nbc))
        dist = jnp.take_along_axis(d, jnp.broadcast_to(nbc, d.shape), axis=1)
        return jnp.where(has, dist <= arc * (1.0 + sl), True), has

    r_b, has_b = within(before)
    r_a, has_a = within(after)
    fillable = jnp.any(left[:, None] & r_b & r_a & (~seen & (has_b | has_a))[None, :])
    lone = ~seen & (before == slots - 1) & (after == slots + 1)
    gap_fillable = jnp.any(left[:, None] & r_b & r_a & lone[None, :])
    reach = spec.mean_spacing.astype(pts.dtype) * (1.0 + sl)
    near = jnp.any(seen[None, :] & (d <= reach), axis=1)  # (M,) within a gap of a marker
    interior = ~seen & (before >= 0) & (after < n)
    # a detection in reach of both seen ends of two hidden slots in a row is their
    # line-of-sight merge, as the labeler read it
    pair_hidden = ~seen & (after - before == 3)
    span = _lookup(arcl, after) - _lookup(arcl, before)  # (N,) between the seen ends
    d_b = jnp.take_along_axis(d, jnp.broadcast_to(jnp.clip(before, 0, n - 1), d.shape), 1)
    d_a = jnp.take_along_axis(d, jnp.broadcast_to(jnp.clip(after, 0, n - 1), d.shape), 1)
    merged = jnp.any(pair_hidden[None, :] & (d_b <= span) & (d_a <= span), axis=1)
    left_near = jnp.any(interior) & jnp.any(left & near & ~merged)
    # consecutive seen slots: spans no longer than their arcs allow, turning gently
    nxt = jnp.concatenate([after[1:], jnp.full((1,), n, after.dtype)])
    pair = seen & (nxt < n)
    q = _lookup(order, nxt)
    chord = _pick_rows(pts, jnp.clip(q, 0, pts.shape[0] - 1)) - at
    clen = safe_norm(chord)
    arc = _lookup(arcl, nxt) - arcl
    too_long = jnp.any(pair & (clen > arc * (1.0 + sl)))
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
    pts, valid, _ = _sanitize(points)
    # a frame flagged too few or non-finite keeps its status whatever a search finds
    return (chain_doubt(pts, valid, lab.order, lab.labels, lab.ok, spec, params)
            & (lab.status != FrameStatus.TOO_FEW) & (lab.status != FrameStatus.NON_FINITE))


CONFIDENT = 0.5
"""A chain whose confidence (:func:`chain_confidence`) is below this, one other chain
walked being about as likely, is in doubt."""


def judged(points, lab: Labeling, spec, params, *, anchored: bool = True) -> Labeling:
    """``lab`` (one frame) with status ``IN_DOUBT`` (and ``ok`` False, its labels kept)
    where its chain fits badly (:func:`chain_checks`): a detection left out could fill a
    hidden slot between two seen neighbours, or lies within a gap of a seen marker of a
    chain with a hidden slot between seen ones; two seen neighbours lie further apart
    than their arc allows; or another chain the labeler walked is nearly as likely
    (confidence under :data:`CONFIDENT`).

    ``anchored`` (static): whether slot 0's place was given. Without it, on a cable of
    equal gaps, a chain that leaves ``h`` slots hidden at its ends fits ``h + 1``
    placements along the slots equally well (one hidden end marker: is it slot 0 or
    slot N-1?): its slots are a guess, so the frame is in doubt and its confidence at most
    ``1 / (h + 1)``. Gaps of their own (``DLOSpec`` with one spacing a gap, e.g. from
    ``dlojax fit``) tell the placements apart."""
    pts, valid, _ = _sanitize(points)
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


def _likelier(a: Labeling, b: Labeling) -> Labeling:
    """The labeling of the higher score, ``a`` on a tie (one frame or a batch)."""
    take_b = b.score > a.score
    return jax.tree_util.tree_map(
        lambda x, y: jnp.where(take_b.reshape(take_b.shape + (1,) * (x.ndim - take_b.ndim)),
                               y, x), a, b)


def label_frame(points, spec: DLOSpec, params: F.FieldParams, anchor=None, *, beam=1,
                max_skip=None, tangent=DEFAULT_TANGENT, n_starts=DEFAULT_STARTS,
                tie_margin=1.0, early_exit=True, merges=True, compact=False, wide_beam=None):
    """Label one frame, its chain :func:`judged`: the row :func:`label` gives the frame.

    ``points`` (M, 3) metres, NaN rows empty; ``anchor`` (3,) or None; the keywords as
    :func:`label`'s (``compact``: compile for one frame alone, its latency; the default
    suits a ``vmap`` over frames). Under a ``vmap`` the wide search (``wide_beam``) runs
    for every frame (a ``lax.cond`` becomes a select); :func:`label` searches only the
    frames in doubt.

    Returns a :class:`dlojax.spec.Labeling` without the batch axis.
    """
    wide, wide_starts = wide_search(wide_beam, n_starts, anchor is not None)
    lab = _label_frame(points, spec, params, anchor, beam=beam, max_skip=max_skip,
                       tangent=tangent, n_starts=n_starts, tie_margin=tie_margin,
                       early_exit=early_exit, merges=merges, compact=compact,
                       wide_beam=wide, wide_starts=wide_starts)
    return judged(points, lab, spec, params, anchored=anchor is not None)


def _label_frame(points, spec: DLOSpec, params: F.FieldParams, anchor=None, *, beam=1,
                 max_skip=None, tangent=DEFAULT_TANGENT, n_starts=DEFAULT_STARTS,
                 tie_margin=1.0, early_exit=True, merges=True, compact=False, wide_beam=WIDE_BEAM,
                 wide_starts=DEFAULT_STARTS):
    """:func:`label_frame` without the judgement: the chain chosen, ``ok`` where one was
    found. ``wide_beam``: K of the wide search of a chain in doubt (:func:`chain_doubt`),
    where the walk is greedy (``beam=1``), from ``wide_starts`` starts; 0 for none.

    Returns a :class:`dlojax.spec.Labeling` without the batch axis:
    order (N,), labels (M,), score (), ok (), status ().
    """
    n = spec.n_markers
    max_skip = F.max_steps(n, max_skip)
    if int(beam) == 1 and wide_beam:
        kw = dict(max_skip=max_skip, tangent=tangent, tie_margin=tie_margin, merges=merges,
                  compact=compact)
        lab = _label_frame(points, spec, params, anchor, early_exit=early_exit, wide_beam=0,
                           n_starts=n_starts, **kw)
        return jax.lax.cond(
            frame_in_doubt(points, lab, spec, params),
            lambda: _likelier(lab, _label_frame(points, spec, params, anchor, beam=wide_beam,
                                                early_exit=False, wide_beam=0,
                                                n_starts=wide_starts, **kw)),
            lambda: lab)
    plan = _plan(points.shape[0], beam, n_starts, early_exit, merges)
    pts, valid, bad = _sanitize(points)
    starts = _starts(pts, valid, spec, anchor, plan)
    group = functools.partial(_walk_group, pts, valid, starts, anchor=anchor, spec=spec,
                              params=params, plan=plan, max_skip=max_skip, tangent=tangent,
                              tie_margin=tie_margin, merges=merges, compact=compact)
    if plan.groups == 1:
        return _finish(pts, valid, bad, group(0).walks(), spec, params, tie_margin,
                       anchor is not None, tangent, max_skip)

    # The early exit: the first group; if it is not sure, where its choice labels every
    # marker, the walk back from that chain's far end; if still not sure, the other
    # groups one loop pass each, most end-like first, the merge groups last. The choice
    # among all chains is then the same as in one pass. (A hidden marker keeps the
    # doubt: both ends may take a merged detection for the marker beside a hidden one,
    # where only a walk from elsewhere finds the better chain that leaves it out.) One
    # loop, one walk in it: each call site of a walk compiles anew.
    def walk_next(carry):
        g, walked, sure, far, chosen, back = carry
        c = group(g, back_from=jnp.where(back, far, -1), target=chosen)
        # group g's rows written by a mask, not dynamic_update_slice: under a user's vmap
        # g is batched, and that becomes a scatter (slow on CPU); a walk back keeps g
        # and is not one of the frame's chains
        here = (jnp.arange(plan.groups) == g) & ~back
        walked = jax.tree_util.tree_map(
            lambda acc, x: jnp.where(here.reshape((-1,) + (1,) * x.ndim), x[None], acc),
            walked, c.walks())
        first = (g == 0) & ~back
        go_back, _ = _early_exit_next(c, first, back)
        return (jnp.where(back, g, g + 1), walked, jnp.where(first | back, c.sure, sure),
                jnp.where(first, c.far, far), jnp.where(first, c.chosen, chosen), go_back)

    init = (jnp.asarray(0, jnp.int32), _unwalked(plan.groups, plan, n, pts.dtype),
            jnp.asarray(False), jnp.asarray(-1, jnp.int32), jnp.full((n,), -1, jnp.int32),
            jnp.asarray(False))
    walked = jax.lax.while_loop(lambda c: c[5] | ((c[0] < plan.groups) & ~c[2]), walk_next,
                                init)[1]
    return _finish(pts, valid, bad, _flat(walked), spec, params, tie_margin,
                   anchor is not None, tangent, max_skip)


def _label_batch(points, anchor, spec, params, *, beam, max_skip, tangent, n_starts,
                 has_anchor, tie_margin, early_exit=True, merges=True, wide_beam=WIDE_BEAM,
                 wide_starts=DEFAULT_STARTS):
    _TRACES["n"] += 1
    if params is None:
        # Built here rather than eagerly per call: a dozen small ops cost more than a
        # frame of labeling.
        params = F.default_params(spec)
    b, m = points.shape[0], points.shape[1]
    n = spec.n_markers
    if b == 1:  # no loop around a single frame (latency)
        one = _label_frame(points[0], spec, params, anchor[0] if has_anchor else None,
                          beam=beam, max_skip=max_skip, tangent=tangent, n_starts=n_starts,
                          tie_margin=tie_margin, early_exit=early_exit, merges=merges,
                          compact=True, wide_beam=wide_beam, wide_starts=wide_starts)
        return jax.tree_util.tree_map(lambda x: x[None], one)

    plan = _plan(m, beam, n_starts, early_exit, merges)
    kw = dict(spec=spec, params=params, plan=plan, max_skip=max_skip, tangent=tangent,
              tie_margin=tie_margin, merges=merges)

    def walk(p, a, g, back, target):
        pts, valid, _ = _sanitize(p)
        a = a if has_anchor else None
        return _walk_group(pts, valid, _starts(pts, valid, spec, a, plan), g, a,
                           back_from=back, target=target, **kw)

    # A queue of (frame, group) walks, taken c at a time and vmapped: first group 0 of
    # every frame; a frame its first group leaves in doubt (early exit) queues the walk
    # back from its choice's far end (group -1) where there is one, and a frame still in
    # doubt its other groups at the tail. Every chunk is full of walks that are needed
    # (none waits for a doubtful frame of its chunk), and each frame gets the labels it
    # gets alone.
    gs = plan.groups
    c = chunk_frames(m, plan.width, b)
    rows = b * gs  # row f * gs + g of the results: group g of frame f; one more for waste
    size = b * (gs + 1) + c
    queue_f = jnp.concatenate([jnp.arange(b, dtype=jnp.int32),
                               jnp.zeros((size - b,), jnp.int32)])
    queue_g = jnp.zeros((size,), jnp.int32)

    def queued(q, doubt, at, value):
        """``q`` with ``value`` at places ``at`` of the frames in doubt."""
        return q.at[jnp.where(doubt, at, q.shape[0])].set(value, mode="drop")

    def take(state):
        head, tail, qf, qg, far, target, done = state
        f = jax.lax.dynamic_slice(qf, (head,), (c,))
        g = jax.lax.dynamic_slice(qg, (head,), (c,))
        live = head + jnp.arange(c) < tail
        is_back = g < 0
        got = jax.vmap(walk)(points[f], anchor[f], jnp.maximum(g, 0),
                             jnp.where(is_back, far[f], -1), target[f])
        # a walk back only decides; its chain is not one of the frame's
        row = jnp.where(live & ~is_back, f * gs + g, rows)
        done = jax.tree_util.tree_map(lambda acc, x: acc.at[row].set(x), done, got.walks())
        if gs > 1:
            first = live & (g == 0)
            go_back, doubt = _early_exit_next(got, first, live & is_back)
            if plan.early:
                at = jnp.where(first, f, b)
                far = far.at[at].set(got.far, mode="drop")
                target = target.at[at].set(got.chosen, mode="drop")
                at = tail + jnp.cumsum(go_back) - 1
                qf, qg = queued(qf, go_back, at, f), queued(qg, go_back, at, -1)
                tail = tail + jnp.sum(go_back, dtype=jnp.int32)
            at = tail + (jnp.cumsum(doubt) - 1) * (gs - 1)
            for j in range(1, gs):
                qf, qg = queued(qf, doubt, at + j - 1, f), queued(qg, doubt, at + j - 1, j)
            tail = tail + (gs - 1) * jnp.sum(doubt, dtype=jnp.int32)
        return head + c, tail, qf, qg, far, target, done

    init = (jnp.asarray(0, jnp.int32), jnp.asarray(b, jnp.int32), queue_f, queue_g,
            jnp.full((b,), -1, jnp.int32), jnp.full((b, n), -1, jnp.int32),
            _unwalked(rows + 1, plan, n, points.dtype))
    done = jax.lax.while_loop(lambda s: s[0] < s[1], take, init)[6]
    per_frame = jax.tree_util.tree_map(lambda x: x[:rows].reshape((b, -1) + x.shape[2:]),
                                       done)

    def finish(p, ch):
        pts, valid, bad = _sanitize(p)
        return _finish(pts, valid, bad, ch, spec, params, tie_margin, has_anchor, tangent,
                       max_skip)

    greedy = jax.vmap(finish)(points, per_frame)
    if beam != 1 or not wide_beam:
        return greedy
    return _search_wide(points, anchor, greedy, spec, params, has_anchor=has_anchor,
                        beam=wide_beam, max_skip=max_skip, tangent=tangent,
                        n_starts=wide_starts, tie_margin=tie_margin, merges=merges)


def _search_wide(points, anchor, greedy: Labeling, spec, params, *, has_anchor, beam,
                 **kw) -> Labeling:
    """``greedy`` with each frame whose chain is in doubt (:func:`chain_doubt`) labelled
    again by a beam of ``beam`` chains a start, the likelier chain kept: the frames in
    doubt are gathered to the front and walked a chunk at a time (a ``while_loop``
    that runs no pass where no frame is in doubt)."""
    b, m = points.shape[0], points.shape[1]

    doubt = jax.vmap(lambda p, lab: frame_in_doubt(p, lab, spec, params))(points, greedy)
    count = jnp.sum(doubt, dtype=jnp.int32)
    plan = _plan(m, beam, kw["n_starts"], False, kw["merges"])
    c = chunk_frames(m, plan.width * plan.groups, b)
    queue = jnp.concatenate([jnp.nonzero(doubt, size=b, fill_value=b)[0].astype(jnp.int32),
                             jnp.full((c,), b, jnp.int32)])

    def walk(p, a):
        return _label_frame(p, spec, params, a if has_anchor else None, beam=beam,
                            early_exit=False, wide_beam=0, **kw)

    def take(state):
        head, out = state
        f = jax.lax.dynamic_slice(queue, (head,), (c,))
        fc = jnp.minimum(f, b - 1)
        mine = jax.tree_util.tree_map(lambda x: x[fc], out)
        got = _likelier(mine, jax.vmap(walk)(points[fc], anchor[fc]))
        out = jax.tree_util.tree_map(lambda acc, x: acc.at[f].set(x, mode="drop"), out, got)
        return head + c, out

    return jax.lax.while_loop(lambda st: st[0] < count, take,
                              (jnp.asarray(0, jnp.int32), greedy))[1]


_STATIC = ("beam", "max_skip", "tangent", "n_starts", "has_anchor", "tie_margin",
           "early_exit", "merges", "wide_beam", "wide_starts")
_batched_core = xla.jit(_label_batch, static_argnames=_STATIC)


CHUNK_ENTRIES = 16384
"""Most (frame, walk, detection) entries in one step of a vmapped chunk of walks."""

CHUNK_FRAMES = 1024
"""Most frames (walks of a group of starts) in one vmapped chunk."""


def chunk_frames(m, width, b):
    """Frames whose walks the batched core vmaps together, for a batch of ``b``.

    ``m`` rows a frame, ``width`` walks (or beam entries) stepped together a frame. XLA on
    CPU runs a step of the walk as some sixty small kernels, and their launch costs
    more than their arithmetic: a chunk of frames shares the launches. Capped at
    :data:`CHUNK_ENTRIES` entries a step and :data:`CHUNK_FRAMES` frames, and at an
    eighth of the batch, so that the last chunk, part empty, wastes little.
    """
    c = min(CHUNK_FRAMES, CHUNK_ENTRIES // (width * m), -(-b // 8))
    return int(max(1, c))


def _asarray(x):
    # numpy stays numpy until the jitted call moves it: an eager jnp op per argument
    # costs as much as labeling a small frame.
    return x if isinstance(x, jax.Array) else np.asarray(x)


def _check_inputs(points, spec, anchor):
    if not isinstance(spec, DLOSpec):
        raise ValueError(f"spec must be a DLOSpec, got {type(spec).__name__}")
    pts = _asarray(points)
    if not np.issubdtype(pts.dtype, np.floating):
        if np.issubdtype(pts.dtype, np.integer):
            pts = pts.astype(np.float32)
        else:
            raise ValueError(f"points must be a float array, got dtype {pts.dtype}")
    if pts.dtype != jax.dtypes.canonicalize_dtype(pts.dtype):  # float64 without x64
        pts = pts.astype(jax.dtypes.canonicalize_dtype(pts.dtype))
    single = pts.ndim == 2
    if pts.ndim not in (2, 3) or pts.shape[-1] != 3:
        raise ValueError(f"points must have shape (M, 3) or (B, M, 3), got {pts.shape}")
    if single:
        pts = pts[None]
    b, m = pts.shape[0], pts.shape[1]
    if m < 1:
        raise ValueError("points must have at least one row (M >= 1)")
    has_anchor = anchor is not None
    if has_anchor:
        a = _asarray(anchor).astype(pts.dtype)
        if a.shape == (3,):
            # (np.broadcast_to costs as much as a small frame's labeling)
            a = jnp.broadcast_to(a, (b, 3)) if isinstance(a, jax.Array) else np.tile(a, (b, 1))
        elif a.shape != (b, 3):
            raise ValueError(f"anchor must have shape (3,) or ({b}, 3), got {a.shape}")
    else:
        a = np.zeros((b, 3), pts.dtype)
    return pts, a, has_anchor, single


def label(points, spec: DLOSpec, params: F.FieldParams | None = None, anchor=None, *,
          beam: int = 1, max_skip: int | None = None, tangent: str = DEFAULT_TANGENT,
          n_starts: int | None = DEFAULT_STARTS, tie_margin: float = 1.0,
          early_exit: bool = True, merges: bool = True,
          wide_beam: int | None = None) -> Labeling:
    """Order unordered detections along the cable (PCLG), batched and jitted.

    Args:
        points: (M, 3) or (B, M, 3) float, metres; NaN rows are empty slots.
        spec: the cable's :class:`dlojax.spec.DLOSpec` (N markers, spacing).
        params: :class:`dlojax.field.FieldParams`; default
            ``dlojax.field.default_params(spec)``.
        anchor: None, (3,) or (B, 3) metres: where slot 0 sits (e.g. the clamp).
        beam: K, partial chains kept per start and step (1 = the paper's greedy walk).
        max_skip: largest step in slots; a step skips up to ``max_skip - 1`` hidden markers.
            None (default): any step along the cable, so a burst of any length is
            bridged (a limit of 8 slots broke the chain or shifted its far part in some
            frames of simulated 32-marker cables, where a hand-sized occlusion hides 8 or
            more markers in a row).
        tangent: ``"either"`` (the default, :data:`DEFAULT_TANGENT`: each candidate
            judged by the best of the two that follow and a kink at the current marker,
            :func:`dlojax.field.kink_gain`: the curvature continues, or it changes
            there), ``"circle"`` (circle through the last three
            points: about half the time, and loses loops whose curvature changes at the
            markers), ``"chord"`` (cone of the last chord) or ``"reflect"`` (the paper's
            reflection rule).
        n_starts: walks from that many of the most end-like detections (see
            :func:`end_scores`; with an anchor the detection nearest it is always one);
            None walks from every detection. The default, :data:`DEFAULT_STARTS`.
        tie_margin: nats within which the least-bending chain wins.
        merges: walk the two most end-like starts again reading each candidate also as a
            line-of-sight merge of two neighbouring markers (see the module docstring);
            False for a tracker that never merges (faster: the merge walks are
            skipped).
        early_exit: walk first from the :data:`EARLY_STARTS` most end-like starts
            (greedy walks, ``beam=1``, their best first steps); when each finds the same
            chain, one with no marker hidden, it was found from both of its ends and the
            other starts are skipped (a clean frame then costs 2 walks instead of 20);
            where the two disagree, a walk back from the far end of the better chain can
            still settle it. Otherwise every start is walked, in groups, and the choice is
            as with False (which walks them all at once: faster on frames with hidden
            markers or loops).
        wide_beam: where the walk is greedy (``beam=1``), each frame whose chain is in
            doubt (:func:`chain_doubt`: a detection left out that could fill a hidden
            slot, a span longer than its arc, a sharp turn, no chain) is labelled again
            by a beam of this many chains a start over whole chains, and the likelier
            chain is kept; 0 turns it off. None (default): with an anchor,
            :data:`WIDE_BEAM_ANCHORED` chains from the :data:`WIDE_STARTS_ANCHORED` most
            end-like detections, without one :data:`WIDE_BEAM` from each of the
            ``n_starts`` (see :func:`wide_search`).

    Returns:
        :class:`dlojax.spec.Labeling` with a leading batch axis (also for a single frame
        (M, 3): B = 1 then). ``ok`` is False (and ``status`` says why) for frames with
        non-finite coordinates, fewer than 2 detections (1 with an ``anchor``, which
        places a lone detection by its distance), or no plausible chain.

    Called inside your own ``jax.jit``, the labeling compiles into your computation with
    your jit's compiler options: see :mod:`dlojax.xla` for the ones dlojax uses.

    Example:
        >>> import numpy as np
        >>> from dlojax.spec import DLOSpec
        >>> spec = DLOSpec(4, 0.1)
        >>> pts = np.array([[0.2, 0, 0], [0, 0, 0], [0.3, 0, 0], [0.1, 0, 0]])
        >>> label(pts, spec, anchor=[0, 0, 0]).order.tolist()
        [[1, 3, 0, 2]]
    """
    pts, a, has_anchor, _ = _check_inputs(points, spec, anchor)
    if tangent not in TANGENTS:
        raise ValueError(f"tangent must be one of {TANGENTS}, got {tangent!r}")
    if int(beam) < 1:
        raise ValueError(f"beam must be >= 1, got {beam}")
    if wide_beam is not None and int(wide_beam) < 0:
        raise ValueError(f"wide_beam must be >= 0 or None, got {wide_beam}")
    if max_skip is not None and int(max_skip) < 1:
        raise ValueError(f"max_skip must be >= 1 or None, got {max_skip}")
    if n_starts is not None and int(n_starts) < 1:
        raise ValueError(f"n_starts must be >= 1 or None, got {n_starts}")
    if pts.shape[0] == 0:  # an empty batch: nothing to walk (the walk's queue needs a frame)
        return _empty_labeling(pts.shape[1], spec.n_markers, pts.dtype)
    kw = dict(spec=spec, params=params, max_skip=F.max_steps(spec.n_markers, max_skip),
              tangent=tangent, n_starts=None if n_starts is None else int(n_starts),
              has_anchor=has_anchor, tie_margin=float(tie_margin), merges=bool(merges))
    wide, wide_starts = wide_search(wide_beam, kw["n_starts"], has_anchor)
    wide = wide if int(beam) == 1 else 0
    if not (concrete(pts) and concrete(a) and all(map(concrete, jax.tree_util.tree_leaves(
            (spec, params))))):
        # under the caller's jit or vmap: one program, the wide search inside it
        lab = _batched_core(pts, a, beam=int(beam), early_exit=bool(early_exit),
                            wide_beam=wide, wide_starts=wide_starts, **kw)
        return _judge_batch(pts, lab, spec, params, anchored=has_anchor)
    core = functools.partial(_batched_core, beam=int(beam), early_exit=bool(early_exit),
                             wide_beam=0, **kw)
    b = pts.shape[0]
    if b <= BATCH_FRAMES:
        greedy = map_slices(core, pts, a)
    else:
        # A long batch in pieces of BATCH_FRAMES (the last filled up with copies of its
        # final frame, so that every piece has one compiled shape): the core keeps every
        # chain it walked for each frame until the frame's choice is made.
        parts = []
        for lo in range(0, b, BATCH_FRAMES):
            idx = np.minimum(np.arange(lo, lo + BATCH_FRAMES), b - 1)
            parts.append(map_slices(core, pts[idx], a[idx]))
        greedy = jax.tree_util.tree_map(lambda *x: jnp.concatenate(x)[:b], *parts)
    if wide and not concrete(greedy.order):
        # concrete inputs, traced by the caller's jit all the same (constants of a trace):
        # the wide search inside the trace
        rest = {k: v for k, v in kw.items() if k not in ("spec", "params", "has_anchor")}
        p = F.default_params(spec) if params is None else params
        rest["n_starts"] = wide_starts
        greedy = _search_wide(jnp.asarray(pts), jnp.asarray(a), greedy, spec, p,
                              has_anchor=has_anchor, beam=wide, **rest)
    elif wide:
        greedy = _widen(pts, a, greedy, wide, dict(kw, n_starts=wide_starts))
    return _judge_core(pts, greedy, spec, params, anchored=has_anchor)


def _empty_labeling(m: int, n: int, dtype) -> Labeling:
    """The :class:`Labeling` of a batch of no frames, M rows and N slots."""
    return Labeling(order=jnp.zeros((0, n), jnp.int32), labels=jnp.zeros((0, m), jnp.int32),
                    score=jnp.zeros((0,), dtype), ok=jnp.zeros((0,), bool),
                    status=jnp.zeros((0,), jnp.int32), confidence=jnp.zeros((0,), dtype))


def _widen(pts, a, greedy: Labeling, wide, kw) -> Labeling:
    """``greedy`` (concrete) with its frames in doubt searched wide, by a program
    compiled apart, so that a batch without a frame in doubt never compiles it. The
    frames in doubt go as one batch padded to a power of two (at least
    :data:`WIDE_MIN_BATCH`): few shapes, few compiles."""
    doubt = np.asarray(_doubt_core(pts, greedy, kw["spec"], kw["params"]))
    idx = np.flatnonzero(doubt)
    if idx.size == 0:
        return greedy
    def pow2(x):
        return 1 << int(x - 1).bit_length()

    # (never more than the batch's own power of two: a single frame walks alone)
    size = min(max(pow2(idx.size), WIDE_MIN_BATCH), pow2(pts.shape[0]), BATCH_FRAMES)
    core = functools.partial(_wide_core, beam=wide, **kw)
    pts, a = np.asarray(pts), np.asarray(a)
    got = []
    for lo in range(0, idx.size, size):
        part = idx[np.minimum(np.arange(lo, lo + size), idx.size - 1)]
        got.append(jax.tree_util.tree_map(np.asarray, map_slices(core, pts[part], a[part])))
    # the frames in doubt put back in numpy: eager JAX indexing would compile a gather
    # and a scatter for every count of frames in doubt
    got = jax.tree_util.tree_map(lambda *x: np.concatenate(x)[:idx.size], *got)
    out = jax.tree_util.tree_map(lambda x: np.array(x), greedy)
    take = got.score > out.score[idx]
    for acc, x in zip(out, got, strict=True):
        acc[idx[take]] = x[take]
    return jax.tree_util.tree_map(jnp.asarray, out)


WIDE_MIN_BATCH = 16
"""Fewest frames the wide search's program is compiled for (frames in doubt padded)."""


def _doubt_batch(points, lab: Labeling, spec, params):
    params = F.default_params(spec) if params is None else params
    return jax.vmap(lambda p, q: frame_in_doubt(p, q, spec, params))(points, lab)


def _wide_batch(points, anchor, spec, params, *, beam, max_skip, tangent, n_starts,
                has_anchor, tie_margin, merges):
    """Every frame of ``points`` (b, M, 3) labelled by a beam of ``beam`` chains a start,
    vmapped over chunks of :func:`chunk_frames` frames, the chunks one after another."""
    params = F.default_params(spec) if params is None else params
    b, m = points.shape[0], points.shape[1]
    plan = _plan(m, beam, n_starts, False, merges)
    c = chunk_frames(m, plan.width * plan.groups, b)
    k = -(-b // c)
    idx = jnp.minimum(jnp.arange(k * c), b - 1).reshape(k, c)

    def chunk(i):
        return jax.vmap(lambda p, q: _label_frame(
            p, spec, params, q if has_anchor else None, beam=beam, max_skip=max_skip,
            tangent=tangent, n_starts=n_starts, tie_margin=tie_margin, early_exit=False,
            merges=merges, wide_beam=0))(points[i], anchor[i])

    out = jax.lax.map(chunk, idx)
    return jax.tree_util.tree_map(lambda x: x.reshape((k * c,) + x.shape[2:])[:b], out)


_wide_core = xla.jit(_wide_batch, static_argnames=("beam", "max_skip", "tangent", "n_starts",
                                                   "has_anchor", "tie_margin", "merges"))
def _judge_batch(points, lab: Labeling, spec, params, anchored):
    params = F.default_params(spec) if params is None else params
    return jax.vmap(lambda p, q: judged(p, q, spec, params, anchored=anchored))(points, lab)


_doubt_core = xla.jit(_doubt_batch)
_judge_core = xla.jit(_judge_batch, static_argnames=("anchored",))


BATCH_FRAMES = 65536
"""Most frames :func:`label` hands the batched core at once; a longer batch goes in
pieces. The core holds each frame's walked chains (about 16 N + 48 values a frame with
the defaults) until the frame's choice, so this bounds its memory (some 140 MiB at
N = 32)."""


def trace_count() -> int:
    """How often the batched core has been traced (compiled) so far in this process."""
    return _TRACES["n"]

