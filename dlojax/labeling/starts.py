"""Where the walks of a frame start: how end-like each detection is, which detections
are walked, in which groups (the :class:`Plan`)."""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from dlojax.geometry import safe_div, safe_norm
from dlojax.labeling.options import EARLY_STARTS, FIRST_STEPS

END_NEIGHBOURS = 10
"""Detections per row that :func:`end_scores` pairs up: the nearest within its ring."""
ISOLATED = 0.0
"""The end score of a detection with no other within its ring: below an end's (1, one
neighbour), as a marker at a right-angle bend scores. A stray far from the cable, or a
marker whose neighbours are hidden, has none, and where they tied with the true ends the
starts went to the lowest rows among them and could miss the cable's ends."""


def end_scores(pts, valid, spacing):
    """How end-like each detection is (M,), higher = more end-like.

    An interior marker has detections at about one spacing on both sides; an end has
    them on one side only. The score is minus the best "opposite pair": the most negative
    cosine between the directions to two detections within 0.3-1.3 spacings (of those,
    the :data:`END_NEIGHBOURS` nearest: a ring holds a few, so the pairs cost O(M) rather
    than O(M^2) per row); a detection with none in its ring scores :data:`ISOLATED`.
    Used to restrict the starts of the walk.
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
    # ends tie exactly, whatever the rounding of u.u, and ranked_starts breaks the tie)
    worst = jnp.ones(ux.shape, ux.dtype)
    partner = jnp.arange(ux.shape[1])
    for j in range(ux.shape[1]):
        c = ux[:, j:j + 1] * ux + uy[:, j:j + 1] * uy + uz[:, j:j + 1] * uz
        worst = jnp.minimum(worst, jnp.where(near[:, j:j + 1] & near & (partner != j), c, 1.0))
    lone = ~jnp.any(near, -1)
    return jnp.where(valid, jnp.where(lone, ISOLATED, jnp.min(worst, -1)), -jnp.inf)


class Plan(NamedTuple):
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


def plan_walks(m, beam, n_starts, early_exit, merges=True) -> Plan:
    """The :class:`Plan` of :func:`label_frame`'s arguments for frames of ``m`` rows.

    With the early exit a group is one first-step rank of a block of
    :data:`EARLY_STARTS` starts, the best first steps of the most end-like starts
    first: a clean frame needs only those. Otherwise one group walks every start and
    rank. With ``merges`` the first block's groups are walked again, reading merges (see
    :func:`merge_starts`)."""
    k_beam = int(beam)  # (not capped by the rows: empty rows would widen the beam)
    ranked = not (n_starts is None or n_starts >= m)
    early = bool(early_exit and ranked and k_beam == 1 and n_starts > EARLY_STARTS)
    first_steps = min(FIRST_STEPS, m + 1) if k_beam == 1 else 1
    ranks = 1 if early else first_steps
    passes = first_steps // ranks
    n_walk = int(n_starts) if ranked else m
    e = EARLY_STARTS if early else n_walk
    blocks = -(-n_walk // e)
    plain = blocks * passes
    return Plan(k_beam, ranked, early, e, ranks, passes, blocks,
                plain + passes * int(bool(merges)), plain, n_walk, e * ranks * k_beam)


def merge_starts(plan: Plan) -> int:
    """Starts the merge groups walk: the :data:`EARLY_STARTS` most end-like (every
    start where they are not ranked), whether or not the early exit is on, so that a
    frame in doubt gets the same chains either way."""
    return min(EARLY_STARTS, plan.n_walk) if plan.ranked else plan.n_walk


def ranked_starts(es, pts, valid, k):
    """The ``k`` rows of highest end score ``es`` (M,), ties broken by the distance from
    the centroid of the detections, the farthest first (an end with one neighbour scores
    exactly 1, a detection with none :data:`ISOLATED`, and at a cable's ends the far one
    is the more end-like): which rows start does not depend on their order, nor on a
    rigid motion of the frame. Rows tied in both (duplicate detections) go by row."""
    m = pts.shape[0]
    w = valid.astype(pts.dtype)[:, None]
    centre = jnp.sum(pts * w, 0) / jnp.maximum(jnp.sum(w), 1.0)
    far = jnp.where(valid, safe_norm(pts - centre), -jnp.inf)
    # above[i, j]: row j ranks above row i
    above = (es[None, :] > es[:, None]) | ((es[None, :] == es[:, None])
                                           & (far[None, :] > far[:, None]))
    place = jnp.sum(above, axis=1, dtype=jnp.int32) * m + jnp.arange(m, dtype=jnp.int32)
    _, rows = jax.lax.top_k(-place, k)  # distinct places: the row breaks what is left
    return rows


def walk_starts(pts, valid, spec, anchor, plan: Plan):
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
        starts = ranked_starts(es, pts, valid, plan.n_walk)
    pad = plan.blocks * plan.per_group - plan.n_walk
    return jnp.concatenate([starts, jnp.zeros((pad,), starts.dtype)]).astype(jnp.int32)
