"""One frame: :func:`label_frame`, and the loop over its groups of walks (early exit).

Under a user's ``vmap`` of :func:`label_frame` the loop runs as long as the most doubtful
frame needs, and a frame that is done keeps its result.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp

from dlojax import field as F
from dlojax.labeling.arrays import sanitize
from dlojax.labeling.doubt import frame_in_doubt, judged, likelier
from dlojax.labeling.options import DEFAULT_OPTIONS, LabelOptions
from dlojax.labeling.search import early_exit_next, finish_frame, flat_chains, unwalked, walk_group
from dlojax.labeling.starts import plan_walks, walk_starts
from dlojax.spec import DLOSpec


def label_frame(points, spec: DLOSpec, params: F.FieldParams, anchor=None, *,
                options: LabelOptions = DEFAULT_OPTIONS, tie_margin=1.0, compact=False):
    """Label one frame, its chain :func:`judged`: the row :func:`label` gives the frame.

    ``points`` (M, 3) metres, NaN rows empty; ``anchor`` (3,) or None; ``options`` and
    ``tie_margin`` (nats, may be traced) as :func:`label`'s; ``compact`` (static):
    compile for one frame alone, its latency; the default suits a ``vmap`` over frames.
    Under a ``vmap`` the wide search (``options.wide_beam``) runs for every frame (a
    ``lax.cond`` becomes a select); :func:`label` searches only the frames in doubt.

    Returns a :class:`dlojax.spec.Labeling` without the batch axis.
    """
    lab = label_unjudged(points, spec, params, anchor, options, tie_margin, compact=compact)
    return judged(points, lab, spec, params, anchored=anchor is not None)


def label_unjudged(points, spec: DLOSpec, params: F.FieldParams, anchor,
                   options: LabelOptions, tie_margin, *, compact=False):
    """:func:`label_frame` without the judgement: the chain chosen, ``ok`` where one was
    found; where the walk is greedy and the chain in doubt
    (:func:`dlojax.labeling.chain_doubt`), the likelier of it and the wide search's
    (:meth:`LabelOptions.wide`).

    Returns a :class:`dlojax.spec.Labeling` without the batch axis:
    order (N,), labels (M,), score (), ok (), status ().
    """
    wide, wide_starts = options.wide(anchor is not None)
    if wide:
        lab = label_unjudged(points, spec, params, anchor, options.replace(wide_beam=0),
                             tie_margin, compact=compact)
        again = wide_options(options, wide, wide_starts)
        return jax.lax.cond(
            frame_in_doubt(points, lab, spec, params),
            lambda: likelier(lab, label_unjudged(points, spec, params, anchor, again,
                                                 tie_margin, compact=compact)),
            lambda: lab)
    n = spec.n_markers
    max_skip = F.max_steps(n, options.max_skip)
    plan = plan_walks(points.shape[0], options.beam, options.n_starts, options.early_exit,
                      options.merges)
    pts, valid, bad = sanitize(points)
    starts = walk_starts(pts, valid, spec, anchor, plan)
    group = functools.partial(walk_group, pts, valid, starts, anchor=anchor, spec=spec,
                              params=params, plan=plan, max_skip=max_skip,
                              tangent=options.tangent, tie_margin=tie_margin,
                              merges=options.merges, compact=compact)
    if plan.groups == 1:
        chains = group(0).walks()
    else:
        chains = flat_chains(_early_exit_loop(group, plan, n, pts.dtype))
    return finish_frame(pts, valid, bad, chains, spec, params, tie_margin, options.tangent,
                        max_skip, anchor=anchor)


def wide_options(options: LabelOptions, wide: int, wide_starts) -> LabelOptions:
    """The options of the wide search: a beam of ``wide`` chains from each of
    ``wide_starts`` starts, every start walked (no early exit), no wide search of its
    own."""
    return options.replace(beam=wide, n_starts=wide_starts, early_exit=False, wide_beam=0)


def _early_exit_loop(group, plan, n, dtype):
    """The chains (groups, W, ...) of a frame's groups walked one loop pass each until
    the frame is sure; ``group(g, back_from, target)`` walks group ``g``."""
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
        go_back, _ = early_exit_next(c, first, back)
        return (jnp.where(back, g, g + 1), walked, jnp.where(first | back, c.sure, sure),
                jnp.where(first, c.far, far), jnp.where(first, c.chosen, chosen), go_back)

    init = (jnp.asarray(0, jnp.int32), unwalked(plan.groups, plan, n, dtype),
            jnp.asarray(False), jnp.asarray(-1, jnp.int32), jnp.full((n,), -1, jnp.int32),
            jnp.asarray(False))
    return jax.lax.while_loop(lambda c: c[5] | ((c[0] < plan.groups) & ~c[2]), walk_next,
                              init)[1]
