"""The paper's measures (Section IV): label accuracy, match score, length and shape errors.

Every function takes batched arrays (leading axis B) and returns one value per frame, so
that tables can report mean / std / max over frames with :func:`summarize`. Distances are
in metres unless a name says otherwise (``length_error`` is in percent).
"""

from __future__ import annotations

from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from dlojax.geometry import safe_norm

__all__ = [
    "Accuracy",
    "CrossSection",
    "label_accuracy",
    "order_accuracy",
    "match_score",
    "curve_length",
    "length_error",
    "resample",
    "cross_section_error",
    "coverage",
    "curve_coverage",
    "summarize",
]


class Accuracy(NamedTuple):
    """Label accuracy, one value per frame (a pytree).

    Attributes:
        frame_exact: bool (B,): in each frame, every counted entry is right.
        frame_marker_fraction: float (B,): in each frame, the fraction of the true
            markers' entries that are right (1 where a frame has none).

    The recording's figures (outside ``jit``) are :attr:`exact_fraction` and
    :attr:`marker_fraction`; :func:`summarize` gives more (std, over chosen frames).
    """

    frame_exact: jax.Array
    frame_marker_fraction: jax.Array

    @property
    def exact_fraction(self) -> float:
        """Fraction of the frames that are exact: one number for the recording."""
        return summarize(self.frame_exact)["mean"]

    @property
    def marker_fraction(self) -> float:
        """``frame_marker_fraction`` averaged over the frames: one number."""
        return summarize(self.frame_marker_fraction)["mean"]


class CrossSection(NamedTuple):
    """Cross-section error, one value per frame, metres (a pytree).

    Attributes:
        per_frame: float (B,): in each frame, the mean distance between the curves.
        per_frame_max: float (B,): in each frame, the largest distance.

    The recording's figures (outside ``jit``, frames with a NaN left out) are
    :attr:`overall` and :attr:`overall_max`; :func:`summarize` gives more.
    """

    per_frame: jax.Array
    per_frame_max: jax.Array

    @property
    def overall(self) -> float:
        """``per_frame`` averaged over the frames, metres: one number."""
        return summarize(self.per_frame)["mean"]

    @property
    def overall_max(self) -> float:
        """The largest distance in any frame, metres: one number."""
        return summarize(self.per_frame_max)["max"]


def _ratio(num, den):
    return jnp.where(den > 0, num / jnp.maximum(den, 1), 1.0)


def label_accuracy(pred_labels, true_labels, valid=None) -> Accuracy:
    """Accuracy of the slot assigned to every detection row.

    Args:
        pred_labels: int (B, M) estimated slot of each row, -1 for "not a marker".
        true_labels: int (B, M) true slot of each row, -1 for ghosts, merged detections
            and empty rows.
        valid: optional bool (B, M): rows to count (default all; -1 rows included, so a
            ghost given a slot makes the frame inexact).

    Returns:
        :class:`Accuracy`: ``frame_exact`` over the valid rows; ``frame_marker_fraction``
        over the valid rows whose true label is a slot (>= 0).
    """
    pred, true = jnp.asarray(pred_labels), jnp.asarray(true_labels)
    if pred.shape != true.shape or pred.ndim != 2:
        raise ValueError(f"labels must both be (B, M), got {pred.shape} and {true.shape}")
    valid = jnp.ones(pred.shape, bool) if valid is None else jnp.asarray(valid, bool)
    right = pred == true
    exact = jnp.all(right | ~valid, axis=-1)
    marker = valid & (true >= 0)
    per = _ratio(jnp.sum(right & marker, -1), jnp.sum(marker, -1))
    return Accuracy(exact, per)


def order_accuracy(pred_order, true_order) -> Accuracy:
    """Accuracy of the row found for every slot (both orders index the same rows).

    Args:
        pred_order: int (B, N) estimated row of each slot, -1 for "hidden".
        true_order: int (B, N) true row, -1 where hidden or merged.

    Returns:
        :class:`Accuracy`: ``frame_exact`` over all slots (a hidden slot must be -1);
        ``frame_marker_fraction`` over the visible slots (true row >= 0).
    """
    pred, true = jnp.asarray(pred_order), jnp.asarray(true_order)
    if pred.shape != true.shape or pred.ndim != 2:
        raise ValueError(f"orders must both be (B, N), got {pred.shape} and {true.shape}")
    right = pred == true
    vis = true >= 0
    return Accuracy(jnp.all(right, -1), _ratio(jnp.sum(right & vis, -1), jnp.sum(vis, -1)))


def match_score(pred_markers, true_markers, observed=None, tol=2e-3):
    """The paper's match: a slot matches when its estimate lies within ``tol`` of the truth.

    Args:
        pred_markers: float (B, N, 3) estimated slot positions (NaN never matches).
        true_markers: float (B, N, 3) true positions.
        observed: optional bool (B, N): slots to count (default all).
        tol: metres (the paper: 2 mm).

    Returns:
        float (B,): fraction of counted slots matched in each frame (1 where none is
        counted). The paper's normalized score M over a recording is the mean over frames.
    """
    p, t = jnp.asarray(pred_markers), jnp.asarray(true_markers)
    if p.shape != t.shape or p.ndim != 3:
        raise ValueError(f"markers must both be (B, N, 3), got {p.shape} and {t.shape}")
    obs = jnp.ones(p.shape[:2], bool) if observed is None else jnp.asarray(observed, bool)
    return _match(p, t, obs, tol)


@jax.jit
def _match(p, t, obs, tol):
    hit = jnp.linalg.norm(p - t, axis=-1) <= tol  # NaN compares False
    return _ratio(jnp.sum(hit & obs, -1), jnp.sum(obs, -1))


@jax.jit
def curve_length(curve):
    """Polyline arc length of curves (B, S, 3) -> (B,), metres."""
    return jnp.sum(safe_norm(jnp.diff(jnp.asarray(curve), axis=-2)), axis=-1)


def length_error(curve, true_length, signed=False):
    """Total length error in percent of the true length.

    Args:
        curve: float (B, S, 3) estimated centerline.
        true_length: scalar or (B,), metres.
        signed: if true, estimated minus true (negative: too short); else absolute.

    Returns:
        float (B,), percent.
    """
    true_length = jnp.asarray(true_length)
    e = 100.0 * (curve_length(curve) - true_length) / true_length
    return e if signed else jnp.abs(e)


@partial(jax.jit, static_argnames=("n",))
def resample(curve, n):
    """Resample polylines (B, S, 3) at n points evenly spaced in their own arc length."""
    curve = jnp.asarray(curve)
    seg = safe_norm(jnp.diff(curve, axis=-2))
    cum = jnp.concatenate([jnp.zeros(seg.shape[:-1] + (1,), seg.dtype),
                           jnp.cumsum(seg, -1)], -1)
    u = jnp.linspace(0.0, 1.0, n, dtype=curve.dtype)

    def one(c, cs):
        q = u * cs[-1]
        return jnp.stack([jnp.interp(q, cs, c[:, d]) for d in range(3)], -1)

    return jax.vmap(one)(curve, cum)


def cross_section_error(curve, true_curve, n_samples=None) -> CrossSection:
    """Distance between estimated and true centerline at the same fraction of arc length.

    Both curves are resampled at ``n_samples`` points (default max(S, P)) evenly spaced in
    their own arc length, from point 0 to the last point, and compared point by point.

    Args:
        curve: float (B, S, 3) estimated centerline.
        true_curve: float (B, P, 3) true centerline, same direction (slot 0 first).

    Returns:
        :class:`CrossSection`: ``per_frame`` (B,) the mean distance in each frame and
        ``per_frame_max`` (B,) the largest, metres; ``.overall`` is the recording's mean.
    """
    curve, true_curve = jnp.asarray(curve), jnp.asarray(true_curve)
    if curve.ndim != 3 or true_curve.ndim != 3 or curve.shape[0] != true_curve.shape[0]:
        raise ValueError(f"curves must be (B, S, 3) and (B, P, 3), got {curve.shape} "
                         f"and {true_curve.shape}")
    n = n_samples or max(curve.shape[1], true_curve.shape[1])
    return _cross_section(curve, true_curve, n)


@partial(jax.jit, static_argnames=("n",))
def _cross_section(curve, true_curve, n):
    d = jnp.linalg.norm(resample(curve, n) - resample(true_curve, n), axis=-1)
    return CrossSection(jnp.mean(d, -1), jnp.max(d, -1))


def coverage(ok):
    """Fraction of frames that got an estimate: bool (B,) -> float scalar."""
    return jnp.mean(jnp.asarray(ok, jnp.float32))


@jax.jit
def curve_coverage(curve, true_curve, tol=5e-3):
    """Fraction of the true centerline within ``tol`` (metres) of the estimated one.

    Args:
        curve: (B, S, 3) estimate; true_curve: (B, P, 3). Distance is from each true
            point to the nearest estimated point (dense S makes it the distance to the
            curve).

    Returns:
        float (B,).
    """
    d = jnp.linalg.norm(jnp.asarray(true_curve)[:, :, None] - jnp.asarray(curve)[:, None],
                        axis=-1)
    return jnp.mean(jnp.min(d, -1) <= tol, -1)


def summarize(x, mask=None) -> dict[str, float]:
    """Mean, std, min, max and count over frames for a table (NaN entries ignored).

    Args:
        x: (B,) values; mask: optional bool (B,) of frames to include.
    """
    x = np.asarray(x, dtype=float).reshape(-1)
    keep = np.isfinite(x) if mask is None else np.isfinite(x) & np.asarray(mask).reshape(-1)
    x = x[keep]
    if x.size == 0:
        return dict(mean=float("nan"), std=float("nan"), min=float("nan"),
                    max=float("nan"), n=0)
    return dict(mean=float(x.mean()), std=float(x.std()), min=float(x.min()),
                max=float(x.max()), n=int(x.size))
