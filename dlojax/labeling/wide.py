"""The wide search of a concrete batch's frames in doubt, compiled apart.

:func:`dlojax.labeling.label` on concrete frames labels the batch greedily first; the
frames whose chains are in doubt (:func:`dlojax.labeling.doubt.chain_doubt`) are then
labelled again by a beam over whole chains in a program of their own (so that a batch
without a frame in doubt never compiles it), and the likelier chain is kept. Under a
caller's trace the search runs inside the batched core instead
(:func:`dlojax.labeling.batch.search_wide`).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from dlojax import field as F
from dlojax import xla
from dlojax.labeling.batch import chunk_frames
from dlojax.labeling.doubt import frame_in_doubt
from dlojax.labeling.frame import label_unjudged
from dlojax.labeling.options import LabelOptions
from dlojax.labeling.starts import plan_walks
from dlojax.sharding import map_frames
from dlojax.spec import Labeling


def widen(pts, a, greedy: Labeling, spec, params, tie_margin, options: LabelOptions, *,
          has_anchor, most) -> Labeling:
    """``greedy`` (concrete) with its frames in doubt searched wide, by a program
    compiled apart, so that a batch without a frame in doubt never compiles it. The
    frames in doubt go as one batch padded to a power of two (at least
    :data:`WIDE_MIN_BATCH`, at most ``most`` frames): few shapes, few compiles.

    ``pts`` (B, M, 3) and ``a`` (B, 3) metres as :func:`dlojax.labeling.label` checked
    them; ``options``: the wide search's (:func:`dlojax.labeling.frame.wide_options`)."""
    doubt = np.asarray(doubt_core(pts, greedy, spec, params))
    idx = np.flatnonzero(doubt)
    if idx.size == 0:
        return greedy

    def pow2(x):
        return 1 << int(x - 1).bit_length()

    # (never more than the batch's own power of two: a single frame walks alone)
    size = min(max(pow2(idx.size), WIDE_MIN_BATCH), pow2(pts.shape[0]), most)
    shared = (spec, params, tie_margin)
    static = dict(options=options, has_anchor=has_anchor)
    pts, a = np.asarray(pts), np.asarray(a)
    got = []
    for lo in range(0, idx.size, size):
        part = idx[np.minimum(np.arange(lo, lo + size), idx.size - 1)]
        found = map_frames(wide_core, (pts[part], a[part]), shared, static)
        got.append(jax.tree_util.tree_map(np.asarray, found))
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


def _wide_batch(points, anchor, spec, params, tie_margin, *, options: LabelOptions,
                has_anchor):
    """Every frame of ``points`` (b, M, 3) labelled under ``options`` (unjudged), vmapped
    over chunks of :func:`chunk_frames` frames, the chunks one after another."""
    params = F.default_params(spec) if params is None else params
    b, m = points.shape[0], points.shape[1]
    plan = plan_walks(m, options.beam, options.n_starts, False, options.merges)
    c = chunk_frames(m, plan.width * plan.groups, b)
    k = -(-b // c)
    idx = jnp.minimum(jnp.arange(k * c), b - 1).reshape(k, c)

    def chunk(i):
        return jax.vmap(lambda p, q: label_unjudged(
            p, spec, params, q if has_anchor else None, options, tie_margin))(
                points[i], anchor[i])

    out = jax.lax.map(chunk, idx)
    return jax.tree_util.tree_map(lambda x: x.reshape((k * c,) + x.shape[2:])[:b], out)


wide_core = xla.jit(_wide_batch, static_argnames=("options", "has_anchor"))
doubt_core = xla.jit(_doubt_batch)
