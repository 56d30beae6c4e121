"""The batched core: a queue of (frame, group) walks taken a chunk of frames at a time,
and the wide search of the frames in doubt.

A batch keeps a queue of (frame, group) walks: the first group of every frame, then the
other groups of each frame the first leaves in doubt, taken a chunk at a time, so that no
chunk waits for a doubtful frame. The labels of a frame do not depend on the other
frames.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from dlojax import field as F
from dlojax import xla
from dlojax.labeling.arrays import sanitize
from dlojax.labeling.doubt import frame_in_doubt, likelier
from dlojax.labeling.frame import label_unjudged, wide_options
from dlojax.labeling.options import LabelOptions
from dlojax.labeling.search import early_exit_next, finish_frame, unwalked, walk_group
from dlojax.labeling.starts import plan_walks, walk_starts
from dlojax.spec import Labeling

# Counts traces of the batched core (a test checks a second call does not retrace).
_TRACES = {"n": 0}


def label_batch(points, anchor, spec, params, tie_margin=1.0, *, options: LabelOptions,
                has_anchor) -> Labeling:
    """Label every frame of ``points`` (B, M, 3) metres (NaN rows empty), unjudged.

    ``anchor`` (B, 3) metres, read where ``has_anchor`` (static); ``params`` None for
    the defaults of ``spec``; ``options`` (static) and ``tie_margin`` (nats, traced) as
    :func:`dlojax.labeling.label`'s. The wide search (:meth:`LabelOptions.wide`) runs
    inside, on the frames in doubt. Returns a :class:`dlojax.spec.Labeling` (B, ...).
    """
    _TRACES["n"] += 1
    if params is None:
        # Built here rather than eagerly per call: a dozen small ops cost more than a
        # frame of labeling.
        params = F.default_params(spec)
    if points.shape[0] == 1:  # no loop around a single frame (latency)
        one = label_unjudged(points[0], spec, params, anchor[0] if has_anchor else None,
                             options, tie_margin, compact=True)
        return jax.tree_util.tree_map(lambda x: x[None], one)
    plan = plan_walks(points.shape[1], options.beam, options.n_starts, options.early_exit,
                      options.merges)
    max_skip = F.max_steps(spec.n_markers, options.max_skip)
    kw = dict(spec=spec, params=params, plan=plan, max_skip=max_skip, tangent=options.tangent,
              tie_margin=tie_margin, merges=options.merges)

    def walk(p, a, g, back, target):
        pts, valid, _ = sanitize(p)
        a = a if has_anchor else None
        return walk_group(pts, valid, walk_starts(pts, valid, spec, a, plan), g, a,
                          back_from=back, target=target, **kw)

    per_frame = _walk_queue(walk, points, anchor, plan, spec.n_markers)

    def finish(p, ch, a):
        pts, valid, bad = sanitize(p)
        return finish_frame(pts, valid, bad, ch, spec, params, tie_margin, options.tangent,
                            max_skip, anchor=a if has_anchor else None)

    greedy = jax.vmap(finish)(points, per_frame, anchor)
    wide, wide_starts = options.wide(has_anchor)
    if not wide:
        return greedy
    return search_wide(points, anchor, greedy, spec, params, tie_margin, has_anchor=has_anchor,
                       options=wide_options(options, wide, wide_starts))


def _walk_queue(walk, points, anchor, plan, n):
    """The chains (B, groups * W, ...) of every frame's groups of walks, walked from a
    queue of (frame, group) walks; ``walk(p, a, g, back_from, target)`` walks group g of
    one frame (:func:`dlojax.labeling.search.walk_group`).

    The queue is taken c at a time and vmapped: first group 0 of every frame; a frame
    its first group leaves in doubt (early exit) queues the walk back from its choice's
    far end (group -1) where there is one, and a frame still in doubt its other groups
    at the tail. Every chunk is full of walks that are needed (none waits for a doubtful
    frame of its chunk), and each frame gets the labels it gets alone.
    """
    b, m = points.shape[0], points.shape[1]
    gs = plan.groups
    c = chunk_frames(m, plan.width, b)
    rows = b * gs  # row f * gs + g of the results: group g of frame f; one more for waste
    size = b * (gs + 1) + c
    queue_f = jnp.concatenate([jnp.arange(b, dtype=jnp.int32),
                               jnp.zeros((size - b,), jnp.int32)])
    queue_g = jnp.zeros((size,), jnp.int32)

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
            tail, qf, qg, far, target = _requeue(plan, b, got, f, g, live, is_back,
                                                 (tail, qf, qg, far, target))
        return head + c, tail, qf, qg, far, target, done

    init = (jnp.asarray(0, jnp.int32), jnp.asarray(b, jnp.int32), queue_f, queue_g,
            jnp.full((b,), -1, jnp.int32), jnp.full((b, n), -1, jnp.int32),
            unwalked(rows + 1, plan, n, points.dtype))
    done = jax.lax.while_loop(lambda s: s[0] < s[1], take, init)[6]
    return jax.tree_util.tree_map(lambda x: x[:rows].reshape((b, -1) + x.shape[2:]), done)


def _queued(q, doubt, at, value):
    """``q`` with ``value`` at places ``at`` of the frames in doubt."""
    return q.at[jnp.where(doubt, at, q.shape[0])].set(value, mode="drop")


def _requeue(plan, b, got, f, g, live, is_back, state):
    """The queue after a chunk's walks ``got`` of frames ``f``, groups ``g`` (c,): the
    early exit's next walks queued at the tail. ``state``: (tail, frames, groups, far
    ends, targets) of the queue."""
    tail, qf, qg, far, target = state
    gs = plan.groups
    first = live & (g == 0)
    go_back, doubt = early_exit_next(got, first, live & is_back)
    if plan.early:
        at = jnp.where(first, f, b)
        far = far.at[at].set(got.far, mode="drop")
        target = target.at[at].set(got.chosen, mode="drop")
        at = tail + jnp.cumsum(go_back) - 1
        qf, qg = _queued(qf, go_back, at, f), _queued(qg, go_back, at, -1)
        tail = tail + jnp.sum(go_back, dtype=jnp.int32)
    at = tail + (jnp.cumsum(doubt) - 1) * (gs - 1)
    for j in range(1, gs):
        qf, qg = _queued(qf, doubt, at + j - 1, f), _queued(qg, doubt, at + j - 1, j)
    tail = tail + (gs - 1) * jnp.sum(doubt, dtype=jnp.int32)
    return tail, qf, qg, far, target


def search_wide(points, anchor, greedy: Labeling, spec, params, tie_margin, *, has_anchor,
                options: LabelOptions) -> Labeling:
    """``greedy`` with each frame whose chain is in doubt
    (:func:`dlojax.labeling.chain_doubt`) labelled again under ``options`` (the wide
    search's, :func:`dlojax.labeling.frame.wide_options`), the likelier chain kept: the
    frames in doubt are gathered to the front and walked a chunk at a time (a
    ``while_loop`` that runs no pass where no frame is in doubt)."""
    b, m = points.shape[0], points.shape[1]

    doubt = jax.vmap(lambda p, lab: frame_in_doubt(p, lab, spec, params))(points, greedy)
    count = jnp.sum(doubt, dtype=jnp.int32)
    plan = plan_walks(m, options.beam, options.n_starts, False, options.merges)
    c = chunk_frames(m, plan.width * plan.groups, b)
    queue = jnp.concatenate([jnp.nonzero(doubt, size=b, fill_value=b)[0].astype(jnp.int32),
                             jnp.full((c,), b, jnp.int32)])

    def walk(p, a):
        return label_unjudged(p, spec, params, a if has_anchor else None, options, tie_margin)

    def take(state):
        head, out = state
        f = jax.lax.dynamic_slice(queue, (head,), (c,))
        fc = jnp.minimum(f, b - 1)
        mine = jax.tree_util.tree_map(lambda x: x[fc], out)
        got = likelier(mine, jax.vmap(walk)(points[fc], anchor[fc]))
        out = jax.tree_util.tree_map(lambda acc, x: acc.at[f].set(x, mode="drop"), out, got)
        return head + c, out

    return jax.lax.while_loop(lambda st: st[0] < count, take,
                              (jnp.asarray(0, jnp.int32), greedy))[1]


batched_core = xla.jit(label_batch, static_argnames=("options", "has_anchor"))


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


def trace_count() -> int:
    """How often the batched core has been traced (compiled) so far in this process."""
    return _TRACES["n"]
