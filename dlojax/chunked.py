"""Estimating a recording longer than memory allows, K frames at a time.

The estimator is compiled once for the chunk shape (K, M', 3): every chunk, the last and
a recording shorter than K included, is padded to K frames with empty ones (sliced off
again), and its rows to M', the next multiple of :data:`ROW_BUCKET` (empty rows, which
change no label). A frame's result does not depend on where the chunk boundaries fall,
and recordings of other lengths and a few rows more or less reuse the compiled program
(in a later process too, through :func:`dlojax.use_compile_cache`).
"""

from __future__ import annotations

from collections.abc import Callable, Iterator

import jax
import numpy as np

from dlojax.sharding import map_frames

__all__ = ["estimate_chunks", "track_chunks", "DEFAULT_CHUNK", "ROW_BUCKET", "bucket_rows"]

DEFAULT_CHUNK = 512
"""Frames per chunk by default: as fast a frame as larger chunks on a CPU (the batch is
cut over the cores and walked in vmapped groups either way), a progress bar that moves
every fraction of a second, and little padding for a short recording."""

ROW_BUCKET = 8
"""Rows a frame are padded to a multiple of this: recordings with a few detections more
or less in their fullest frame share one compiled program."""


def bucket_rows(m: int) -> int:
    """The padded row count M' for M rows (the next multiple of :data:`ROW_BUCKET`)."""
    return max(ROW_BUCKET, -(-int(m) // ROW_BUCKET) * ROW_BUCKET)


def _pad_rows(a: np.ndarray, m: int) -> np.ndarray:
    if a.shape[1] == m:
        return a
    pad = np.full((a.shape[0], m - a.shape[1]) + a.shape[2:], np.nan, a.dtype)
    return np.concatenate([a, pad], axis=1)


def _pad(a: np.ndarray, k: int, fill) -> np.ndarray:
    if a.shape[0] == k:
        return a
    pad = np.empty((k - a.shape[0],) + a.shape[1:], dtype=a.dtype)
    pad[...] = fill if fill is not None else a[-1]
    return np.concatenate([a, pad])


def _spec_key(spec):
    return (type(spec), spec.n_markers, tuple(np.asarray(spec.gaps, dtype=np.float64).tolist()))


# Compiled estimators by (estimator, spec, S, refine): the spec is a constant of the
# compiled code (some stages need its spacing as a concrete number), and a second recording
# with the same spec and chunk shape in the same process compiles nothing.
_COMPILED: dict = {}
_UNTRACEABLE = ("ConcretizationTypeError", "TracerBoolConversionError",
                "TracerArrayConversionError", "TracerIntegerConversionError")


def _compiled(estimate, spec, samples, refine):
    key = (estimate, _spec_key(spec), int(samples), bool(refine))
    if key not in _COMPILED:
        from dlojax import xla

        def run(points, anchor, params):
            return estimate(points, spec, params=params, anchor=anchor, samples=samples,
                            refine=refine)

        if len(_COMPILED) > 16:
            _COMPILED.clear()
        _COMPILED[key] = xla.jit(run)
    return _COMPILED[key]


def estimate_chunks(
    estimate: Callable,
    get_points: Callable[[int, int], np.ndarray],
    n_frames: int,
    spec,
    chunk: int = DEFAULT_CHUNK,
    anchor=None,
    params=None,
    samples: int = 128,
    refine: bool = True,
    jit: bool = True,
    start: int = 0,
) -> Iterator[tuple[int, int, dict[str, np.ndarray]]]:
    """Runs ``estimate`` over frames ``0..n_frames-1`` in chunks, in order.

    Args:
        estimate: ``estimate(points (K,M,3), spec, params=, anchor=, samples=, refine=)``
            returning an :class:`dlojax.spec.Estimate` (normally :func:`dlojax.estimate`).
        get_points: ``get_points(a, b)`` -> float (b-a, M, 3) detections of frames a..b-1,
            metres, NaN rows where nothing was seen.
        n_frames: T.
        spec: the :class:`dlojax.spec.DLOSpec`.
        chunk: K, frames per call (a shorter recording is padded to K).
        anchor: None, a point (3,), or ``get_anchor(a, b)`` -> (b-a, 3), metres.
        params, samples, refine: passed on to ``estimate``.
        jit: compile ``estimate`` once for the chunk shape (set False for a function that
            cannot be traced).
        start: the first frame (a multiple of ``chunk``, e.g. where an interrupted run
            stopped): frames before it are not estimated.

    Yields:
        ``(a, b, est)`` with ``est`` a dict of numpy arrays (the Estimate's fields) for
        frames a..b-1.
    """
    if chunk < 1:
        raise ValueError(f"chunk must be at least 1 frame, got {chunk}")
    k = int(chunk)
    anchor_fn = anchor if callable(anchor) else None
    fixed_anchor = None if anchor_fn is not None or anchor is None else np.asarray(anchor)

    def direct(pts, anc, prm):
        return estimate(pts, spec, params=prm, anchor=anc, samples=samples, refine=refine)

    state = {"call": _compiled(estimate, spec, samples, refine) if jit else direct}

    def call(pts, anc, prm):
        try:
            if state["call"] is direct:  # its own stages shard their batches
                return direct(pts, anc, prm)
            # each chunk sharded over the devices (the compiled estimator runs on one)
            return map_frames(state["call"], (pts, anc), (prm,))
        except Exception as e:
            # An estimator whose Python side needs concrete values cannot be traced as a
            # whole; it is then called as it is (its own jitted stages still compile once
            # for the padded chunk shape).
            if state["call"] is direct or type(e).__name__ not in _UNTRACEABLE:
                raise
            state["call"] = direct
            return direct(pts, anc, prm)

    def submit(a):
        b = min(a + k, n_frames)
        pts = np.asarray(get_points(a, b))
        rows = pts.shape[1]
        # empty frames and rows: flagged, sliced off
        pts = _pad(_pad_rows(pts, bucket_rows(rows)), k, np.nan)
        if anchor_fn is not None:
            anc = _pad(np.asarray(anchor_fn(a, b)), k, None)
        else:
            anc = None if fixed_anchor is None else np.broadcast_to(fixed_anchor, (k, 3))
        return a, b, rows, call(pts, anc, params)

    def finish(job):
        a, b, rows, out = job
        fields = out._asdict() if hasattr(out, "_asdict") else dict(out)
        fields = {name: np.asarray(v)[: b - a] for name, v in fields.items()}
        if "labels" in fields:
            fields["labels"] = fields["labels"][:, :rows]
        return a, b, fields

    # each chunk handed on as soon as it is done (a batch cut over the cores is computed
    # by the time the call returns: holding one back would only delay what a progress
    # bar and an interrupted run see)
    if start % k:
        raise ValueError(f"start must be a multiple of the chunk ({k}), got {start}")
    for a in range(int(start), n_frames, k):
        yield finish(submit(a))


def track_chunks(
    get_points: Callable[[int, int], np.ndarray],
    n_frames: int,
    spec,
    chunk: int = DEFAULT_CHUNK,
    anchor=None,
    params=None,
    samples: int = 128,
    refine: bool = True,
    options=None,
    start: int = 0,
    state=None,
) -> Iterator[tuple[int, int, dict[str, np.ndarray]]]:
    """As :func:`estimate_chunks`, the frames labelled by tracking
    (:func:`dlojax.tracking.track`), the tracker's state carried from chunk to chunk,
    so that the labels are those of one call over the whole recording; each chunk is then
    reconstructed from its tracked labels by :func:`dlojax.estimate`. Chunks are rounded
    up to whole tracking windows (:attr:`dlojax.tracking.TrackOptions.window`), which is
    what makes their labels those of one call, and padded as :func:`estimate_chunks`
    pads them. Each chunk's dict also holds ``track_state``, the tracker's
    :class:`~dlojax.tracking.TrackState` after it: with ``start`` (a multiple of the
    rounded chunk) and that ``state``, a run goes on from where it stopped with the labels
    of one call."""
    from dlojax.estimator import estimate
    from dlojax.tracking import TrackOptions, track

    if chunk < 1:
        raise ValueError(f"chunk must be at least 1 frame, got {chunk}")
    options = TrackOptions() if options is None else options
    window = options.window
    k = -(-int(chunk) // window) * window
    if start % k:
        raise ValueError(f"start must be a multiple of the chunk ({k} frames), got {start}")
    for a in range(int(start), n_frames, k):
        b = min(a + k, n_frames)
        # the last chunk padded with empty frames (after the real ones: a tracker looks
        # back only), and the rows as estimate_chunks pads them, so that every chunk, of
        # any recording, has one shape
        pts = np.asarray(get_points(a, b))
        rows = pts.shape[1]
        pts = _pad(_pad_rows(pts, bucket_rows(rows)), k, np.nan)
        if callable(anchor):
            anc = _pad(np.asarray(anchor(a, b)), k, None)
        else:
            anc = None if anchor is None else np.asarray(anchor)
        tr = track(pts, spec, params, anc, options=options, state=state)
        state = tr.state
        est = estimate(pts, spec, params=params, anchor=anc, samples=samples, refine=refine,
                       labeling=tr.labeling)
        fields = est._asdict()
        fields["fresh"] = tr.fresh
        fields = {name: np.asarray(v)[: b - a] for name, v in fields.items()}
        fields["labels"] = fields["labels"][:, :rows]
        fields["track_state"] = jax.tree_util.tree_map(np.asarray, state)
        yield a, b, fields
