"""Labelled detections -> markers and centerline: spline in arc length, then refinement.

``reconstruct`` is the second half of ``estimate``: given which detection row sits at each
slot (an ``order``, -1 where the marker is hidden), it

1. fits the natural C2 spline in arc length through the observed markers (hidden slots are
   not knots; past a hidden end the spline continues on the circle through the three
   outermost observed markers, the piecewise-constant-curvature guess);
2. optionally refines all N markers under known span lengths and least bending
   (:mod:`dlojax.refine`), hidden markers starting on that spline; hidden markers past
   the outermost observed ones, where no data act and least bending would only
   straighten the guess, are then placed again on the continuation of the refined
   observed section;
3. samples the centerline at S points evenly spaced in its own arc length, from slot 0
   to slot N-1.

Everything is jitted and batched; bad frames (fewer than two usable observed markers)
get a ``FrameStatus`` code and NaN markers/curve rather than an exception.
"""

from __future__ import annotations

from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp

from dlojax import spline as sp
from dlojax.refine import RefineParams, spline_basis
from dlojax.refine import refine as _refine
from dlojax.refine import residuals as _residuals
from dlojax.spec import DLOSpec, FrameStatus

__all__ = ["Reconstruction", "reconstruct", "gather_slots"]


class Reconstruction(NamedTuple):
    """Diagnostics of :func:`reconstruct` (batched with B).

    Attributes:
        observed: bool (B, N): slot had a usable detection.
        ok: bool (B,): at least two observed markers (else markers/curve are NaN).
        status: int32 (B,): ``FrameStatus.OK`` or ``FrameStatus.TOO_FEW``.
        data_rms: float (B,): RMS distance of observed markers from their detections, m.
        length_error: float (B,): length of the spline through the markers minus the
            known length, metres.
        span_rms: float (B,): RMS of (span arc length - gap), metres.
        bending: float (B,): integral of squared curvature, 1/metre.
        loss_start, loss_end: float (B,): refinement energy before and after (equal
            without refinement), before the ends past the outermost observed markers
            are predicted again (see below).
        curve_length: float (B,): arc length of the returned curve, metres.

    The residuals are those of the natural spline through all N returned markers.
    """

    observed: jax.Array
    ok: jax.Array
    status: jax.Array
    data_rms: jax.Array
    length_error: jax.Array
    span_rms: jax.Array
    bending: jax.Array
    loss_start: jax.Array
    loss_end: jax.Array
    curve_length: jax.Array


def gather_slots(points, order):
    """Detections at each slot: ``points`` (B, M, 3), ``order`` int (B, N) -> (B, N, 3), (B, N).

    Returns the positions (0 where hidden) and the mask of slots with a finite detection.
    """
    idx = jnp.clip(order, 0, points.shape[1] - 1)
    p = jnp.take_along_axis(points, idx[..., None], axis=1)
    finite = jnp.all(jnp.isfinite(p), axis=-1)
    mask = (order >= 0) & finite
    return jnp.where(mask[..., None], p, 0.0), mask


def _observed_span(mask):
    """bool (B, N): slots from the first observed one to the last (gaps inside included)."""
    n = mask.shape[-1]
    idx = jnp.arange(n)
    first = jnp.argmax(mask, axis=-1)
    last = n - 1 - jnp.argmax(mask[..., ::-1], axis=-1)
    return (idx >= first[..., None]) & (idx <= last[..., None])


@partial(jax.jit, static_argnames=("samples", "refine", "extrapolate"))
def _reconstruct(points, order, s, params, samples, refine, extrapolate):
    p, mask = gather_slots(points, order)
    count = jnp.sum(mask, axis=-1)
    ok = count >= 2
    spl0 = sp.fit(s, p, mask)
    x0 = sp.evaluate(spl0, s, extrapolate=extrapolate)
    basis = spline_basis(s, params.nodes)

    def residuals(xx, pp, mm):
        r = _residuals(xx, pp, mm, s, params, basis)
        return (r["data_rms"], r["length_error"], r["span_rms"], r["bending"], r["energy"])

    if refine:
        res = _refine(x0, p, mask, s, params)
        # Frames without two observed markers keep the (meaningless) start; flagged below.
        x = jnp.where(ok[:, None, None], res.markers, x0)
        # Past the outermost observed marker no data act, and least bending would only
        # straighten the guessed end: it is predicted again from the refined observed
        # section, by the same continuation as the start (measured closer than the
        # straightened end on simulated smooth random and hanging cables).
        span = _observed_span(mask)
        # Frames with both ends observed keep x; the continuation is not differentiated
        # for them (its unused branch need not have a finite gradient).
        ends_hidden = ~jnp.all(span, axis=-1)[:, None, None]
        xc = jnp.where(ends_hidden, x, jax.lax.stop_gradient(x))
        x = jnp.where(span[..., None], x,
                      sp.evaluate(sp.fit(s, xc, span), s, extrapolate=extrapolate))
        spl = sp.fit(s, x)
        curve, _, total = sp.resample(spl, samples)
        *diag, _ = jax.vmap(residuals)(x, p, mask)
        diag = (*diag, res.loss_start, res.loss_end)
    else:
        x = x0
        curve, _, total = sp.resample(spl0, samples, extrapolate=extrapolate)
        *diag, e = jax.vmap(residuals)(x, p, mask)
        diag = (*diag, e, e)
    nan = jnp.asarray(jnp.nan, x.dtype)
    x = jnp.where(ok[:, None, None], x, nan)
    curve = jnp.where(ok[:, None, None], curve, nan)
    status = jnp.where(ok, FrameStatus.OK, FrameStatus.TOO_FEW).astype(jnp.int32)
    recon = Reconstruction(mask, ok, status, *diag, curve_length=total)
    return x, curve, recon


def reconstruct(points, order, spec: DLOSpec, samples: int = 128, refine: bool = True,
                refine_params: RefineParams | None = None, extrapolate: str = "arc"):
    """Markers and centerline of each frame from its labelled detections.

    Args:
        points: float (B, M, 3) detections, metres (NaN rows allowed), or (M, 3).
        order: int (B, N): row of ``points`` at each slot, -1 where hidden; or (N,).
        spec: the cable's :class:`~dlojax.spec.DLOSpec` (N and the spacing).
        samples: S, points on the returned centerline (static).
        refine: refine under known length and least bending (static).
        refine_params: :class:`~dlojax.refine.RefineParams` (defaults if ``None``).
        extrapolate: ``"arc"`` or ``"line"``: the start shape past a hidden end (static).

    Returns:
        ``(markers (B, N, 3), curve (B, S, 3), Reconstruction)``: all N markers, hidden
        ones filled in; the centerline from slot 0 to slot N-1 at S points evenly spaced
        in arc length; diagnostics. Frames with fewer than two observed markers are NaN
        and flagged (``ok`` false, ``status`` ``TOO_FEW``).

    Example:
        >>> spec = DLOSpec(n_markers=4, spacing=0.1)
        >>> pts = jnp.array([[[0.0, 0, 0], [0.1, 0, 0], [0.2, 0, 0], [0.3, 0, 0]]])
        >>> markers, curve, diag = reconstruct(pts, jnp.array([[0, 1, 2, 3]]), spec, 5)
        >>> curve.shape
        (1, 5, 3)
    """
    points = jnp.asarray(points)
    order = jnp.asarray(order)
    single = points.ndim == 2
    if single:
        points, order = points[None], order[None]
    if points.ndim != 3 or points.shape[-1] != 3:
        raise ValueError(f"points must have shape (B, M, 3), got {points.shape}")
    if order.ndim != 2 or order.shape[0] != points.shape[0]:
        raise ValueError(f"order must have shape (B, N) with B = {points.shape[0]}, "
                         f"got {order.shape}")
    if order.shape[1] != spec.n_markers:
        raise ValueError(f"order has {order.shape[1]} slots but spec.n_markers is "
                         f"{spec.n_markers}")
    if not jnp.issubdtype(order.dtype, jnp.integer):
        raise ValueError(f"order must be an integer array, got dtype {order.dtype}")
    if not isinstance(samples, int) or samples < 2:
        raise ValueError(f"samples must be an integer >= 2, got {samples!r}")
    if extrapolate not in ("arc", "line"):
        raise ValueError(f"extrapolate must be 'arc' or 'line', got {extrapolate!r}")
    params = RefineParams() if refine_params is None else refine_params
    if not jnp.issubdtype(points.dtype, jnp.floating):
        points = points.astype(float)
    s = jnp.asarray(spec.arclengths, points.dtype)
    out = _reconstruct(points, order.astype(jnp.int32), s, params, samples, bool(refine),
                       extrapolate)
    if single:
        out = jax.tree_util.tree_map(lambda a: a[0], out)
    return out
