"""The public entry point :func:`label` and its input checks."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from dlojax import field as F
from dlojax import xla
from dlojax.labeling.batch import batched_core, search_wide
from dlojax.labeling.doubt import judged
from dlojax.labeling.frame import wide_options
from dlojax.labeling.options import DEFAULT_OPTIONS, LabelOptions
from dlojax.labeling.wide import widen
from dlojax.parallel import concrete
from dlojax.sharding import map_frames
from dlojax.spec import DLOSpec, Labeling


def _asarray(x):
    # numpy stays numpy until the jitted call moves it: an eager jnp op per argument
    # costs as much as labeling a small frame.
    return x if isinstance(x, jax.Array) else np.asarray(x)


def check_inputs(points, spec, anchor):
    """``label``'s inputs checked and brought to one form (ValueError where they are not).

    Returns ``(pts, a, has_anchor, single)``: ``pts`` (B, M, 3) float (a single frame
    (M, 3) gets B = 1, integers become float32, float64 without x64 float32), ``a`` (B, 3)
    the anchors in ``pts``' dtype (zeros without one), whether an anchor was given, and
    whether ``points`` was a single frame. Numpy stays numpy (see :func:`_asarray`).
    """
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


def _check_margin(tie_margin):
    """``tie_margin`` as the jitted cores take it: a concrete one checked (a finite
    number >= 0), a traced one passed on."""
    if not concrete(tie_margin):
        return tie_margin
    t = np.asarray(tie_margin)
    if t.shape != () or not np.issubdtype(t.dtype, np.number) or not np.isfinite(t) or t < 0:
        raise ValueError(f"tie_margin must be a finite number >= 0 (nats), got {tie_margin!r}")
    return float(t)


def label(points, spec: DLOSpec, params: F.FieldParams | None = None, anchor=None, *,
          options: LabelOptions = DEFAULT_OPTIONS, tie_margin=1.0) -> Labeling:
    """Order unordered detections along the cable (PCLG), batched and jitted.

    Args:
        points: (M, 3) or (B, M, 3) float, metres; NaN rows are empty slots.
        spec: the cable's :class:`dlojax.spec.DLOSpec` (N markers, spacing).
        params: :class:`dlojax.field.FieldParams`; default
            ``dlojax.field.default_params(spec)``.
        anchor: None, (3,) or (B, 3) metres: where slot 0 sits (e.g. the clamp).
        options: :class:`LabelOptions`, the walk's structural choices (beam, tangent
            rule, starts, early exit, merges, wide search); each set compiles its own
            program.
        tie_margin: nats within which the least-bending chain wins, >= 0: a number or
            a scalar array, traced (a new margin compiles nothing).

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
    if not isinstance(options, LabelOptions):
        raise ValueError(f"options must be a LabelOptions, got {type(options).__name__}")
    pts, a, has_anchor, _ = check_inputs(points, spec, anchor)
    if pts.shape[0] == 0:  # an empty batch: nothing to walk (the walk's queue needs a frame)
        return _empty_labeling(pts.shape[1], spec.n_markers, pts.dtype)
    tie = _check_margin(tie_margin)
    kw = dict(spec=spec, params=params, tie_margin=tie, has_anchor=has_anchor)
    if not (concrete(pts) and concrete(a) and all(map(concrete, jax.tree_util.tree_leaves(
            (spec, params, tie))))):
        # under the caller's jit or vmap: one program, the wide search inside it
        lab = batched_core(pts, a, options=options, **kw)
        return _judge_batch(pts, lab, spec, params, anchored=has_anchor)
    greedy = _label_greedy(pts, a, options.replace(wide_beam=0), kw)
    wide, wide_starts = options.wide(has_anchor)
    if wide and not concrete(greedy.order):
        # concrete inputs, traced by the caller's jit all the same (constants of a trace):
        # the wide search inside the trace
        p = F.default_params(spec) if params is None else params
        greedy = search_wide(jnp.asarray(pts), jnp.asarray(a), greedy, spec, p, tie,
                             has_anchor=has_anchor,
                             options=wide_options(options, wide, wide_starts))
    elif wide:
        greedy = widen(pts, a, greedy, spec, params, tie,
                       wide_options(options, wide, wide_starts), has_anchor=has_anchor,
                       most=BATCH_FRAMES)
    return _judge_core(pts, greedy, spec, params, anchored=has_anchor)


def _label_greedy(pts, a, options: LabelOptions, kw) -> Labeling:
    """The batched core on concrete frames ``pts`` (B, M, 3), anchors ``a`` (B, 3),
    sharded over the devices (:func:`dlojax.sharding.map_frames`); a batch longer than
    :data:`BATCH_FRAMES` in pieces of that many (the last filled up with copies of its
    final frame, so that every piece has one compiled shape): the core keeps every chain
    it walked for each frame until the frame's choice is made."""
    shared = (kw["spec"], kw["params"], kw["tie_margin"])
    static = dict(options=options, has_anchor=kw["has_anchor"])
    b = pts.shape[0]
    if b <= BATCH_FRAMES:
        return map_frames(batched_core, (pts, a), shared, static)
    parts = []
    for lo in range(0, b, BATCH_FRAMES):
        idx = np.minimum(np.arange(lo, lo + BATCH_FRAMES), b - 1)
        parts.append(map_frames(batched_core, (pts[idx], a[idx]), shared, static))
    return jax.tree_util.tree_map(lambda *x: jnp.concatenate(x)[:b], *parts)


def _empty_labeling(m: int, n: int, dtype) -> Labeling:
    """The :class:`Labeling` of a batch of no frames, M rows and N slots."""
    return Labeling(order=jnp.zeros((0, n), jnp.int32), labels=jnp.zeros((0, m), jnp.int32),
                    score=jnp.zeros((0,), dtype), ok=jnp.zeros((0,), bool),
                    status=jnp.zeros((0,), jnp.int32), confidence=jnp.zeros((0,), dtype))


def _judge_batch(points, lab: Labeling, spec, params, anchored):
    params = F.default_params(spec) if params is None else params
    return jax.vmap(lambda p, q: judged(p, q, spec, params, anchored=anchored))(points, lab)


_judge_core = xla.jit(_judge_batch, static_argnames=("anchored",))


BATCH_FRAMES = 65536
"""Most frames :func:`label` hands the batched core at once; a longer batch goes in
pieces. The core holds each frame's walked chains (about 16 N + 48 values a frame with
the defaults) until the frame's choice, so this bounds its memory (some 140 MiB at
N = 32)."""
