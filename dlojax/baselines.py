"""Baselines with the API and output of :func:`dlojax.labeling.label`, for comparisons.

- :func:`label_none`: no labelling, the detections in input order.
- :func:`label_naive`: the nearest-neighbour chain of Ge et al. (2015): from one end,
  repeatedly join the nearest unvisited detection closer than a distance bound;
  consecutive slots, no skips, the rest unlabelled.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp

from dlojax.geometry import safe_norm
from dlojax.labeling import check_inputs, sanitize
from dlojax.spec import DLOSpec, FrameStatus, Labeling, labels_from_order

__all__ = ["label_none", "label_naive"]


def _status(bad, n_valid):
    return jnp.where(jnp.any(bad), FrameStatus.NON_FINITE,
                     jnp.where(n_valid < 2, FrameStatus.TOO_FEW, FrameStatus.OK)).astype(jnp.int32)


def _finish(order, m, status):
    ok = status == FrameStatus.OK
    order = jnp.where(ok, order, -1).astype(jnp.int32)
    labels = labels_from_order(order, m)
    score = jnp.where(ok, 0.0, -jnp.inf)
    # a baseline has no model to say how sure it is
    return Labeling(order=order, labels=labels, score=score, ok=ok, status=status,
                    confidence=jnp.full(score.shape, jnp.nan, score.dtype))


@functools.partial(jax.jit, static_argnames=("n",))
def _none_batch(points, n):
    def one(p):
        m = p.shape[0]
        _, valid, bad = sanitize(p)
        rank = jnp.cumsum(valid) - 1
        slot = jnp.where(valid & (rank < n), rank, n)
        order = jnp.full((n,), -1, jnp.int32).at[slot].set(jnp.arange(m, dtype=jnp.int32),
                                                           mode="drop")
        return _finish(order, m, _status(bad, jnp.sum(valid)))

    return jax.vmap(one)(points)


def label_none(points, spec: DLOSpec, params=None, anchor=None) -> Labeling:
    """No labelling: slot i is the i-th non-empty row (up to N), in input order.

    Same arguments and output as :func:`dlojax.labeling.label` (``params`` and
    ``anchor`` are accepted and ignored).
    """
    pts, _, _, _ = check_inputs(points, spec, anchor)
    return _none_batch(pts, spec.n_markers)


@functools.partial(jax.jit, static_argnames=("has_anchor",))
def _naive_batch(points, anchor, spec, bound, has_anchor):
    n = spec.n_markers

    def one(p, a):
        m = p.shape[0]
        pts, valid, bad = sanitize(p)
        n_valid = jnp.sum(valid)
        if has_anchor:
            d = safe_norm(pts - a)
        else:
            # the detection farthest from the centroid: an end of a cable that is not coiled
            c = jnp.sum(jnp.where(valid[:, None], pts, 0.0), 0) / jnp.maximum(n_valid, 1)
            d = -safe_norm(pts - c)
        start = jnp.argmin(jnp.where(valid, d, jnp.inf))
        dist = safe_norm(pts[:, None, :] - pts[None, :, :])
        limit = bound * spec.mean_spacing

        def step(carry, _):
            cur, visited, alive = carry
            dd = jnp.where(valid & ~visited, dist[cur], jnp.inf)
            j = jnp.argmin(dd)
            go = alive & (dd[j] <= limit)
            visited = visited.at[j].set(visited[j] | go)
            return (jnp.where(go, j, cur), visited, go), jnp.where(go, j, -1)

        visited = jnp.zeros((m,), bool).at[start].set(True)
        _, rows = jax.lax.scan(step, (start, visited, jnp.array(True)), None, length=n - 1)
        order = jnp.concatenate([start[None], rows]).astype(jnp.int32)
        return _finish(order, m, _status(bad, n_valid))

    return jax.vmap(one)(points, anchor)


def label_naive(points, spec: DLOSpec, params=None, anchor=None, *, bound: float = 1.25
                ) -> Labeling:
    """Nearest-neighbour chain with a distance bound (Ge et al. 2015).

    Starts at the detection nearest the ``anchor`` (without one, the detection farthest
    from the centroid), then joins the nearest unvisited detection while it is within
    ``bound`` spacings; slots are consecutive from 0 and the chain stops at N markers.

    Args: as :func:`dlojax.labeling.label`; ``bound`` is the distance bound in spacings.

    Returns:
        :class:`dlojax.spec.Labeling` (score 0 for labelled frames).
    """
    pts, a, has_anchor, _ = check_inputs(points, spec, anchor)
    if not bound > 0:
        raise ValueError(f"bound must be positive, got {bound}")
    return _naive_batch(pts, a, spec, jnp.asarray(bound, pts.dtype), has_anchor)
