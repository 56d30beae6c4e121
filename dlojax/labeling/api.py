"""The public entry point :func:`label` and its input checks."""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from dlojax import field as F
from dlojax import xla
from dlojax.labeling.batch import batched_core, search_wide
from dlojax.labeling.doubt import judged
from dlojax.labeling.options import DEFAULT_STARTS, DEFAULT_TANGENT, TANGENTS, wide_search
from dlojax.labeling.wide import widen
from dlojax.parallel import concrete, map_slices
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
    pts, a, has_anchor, _ = check_inputs(points, spec, anchor)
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
        lab = batched_core(pts, a, beam=int(beam), early_exit=bool(early_exit),
                           wide_beam=wide, wide_starts=wide_starts, **kw)
        return _judge_batch(pts, lab, spec, params, anchored=has_anchor)
    core = functools.partial(batched_core, beam=int(beam), early_exit=bool(early_exit),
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
        greedy = search_wide(jnp.asarray(pts), jnp.asarray(a), greedy, spec, p,
                             has_anchor=has_anchor, beam=wide, **rest)
    elif wide:
        greedy = widen(pts, a, greedy, wide, dict(kw, n_starts=wide_starts), BATCH_FRAMES)
    return _judge_core(pts, greedy, spec, params, anchored=has_anchor)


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
