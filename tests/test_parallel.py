"""A batch cut over the cores gives what the whole batch gives, frame by frame."""

import _synth as S
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dlojax.labeling import label
from dlojax.parallel import map_slices, workers
from dlojax.spec import DLOSpec


def _frame_fn(x, y):
    # a frame-wise function with a pytree output
    return {"s": jnp.sum(x, axis=1) + y, "p": x * 2.0}


@pytest.mark.parametrize("b,w", [(130, 2), (257, 3), (64, 4), (10, 2)])
def test_map_slices_equals_whole_call(b, w):
    rng = np.random.default_rng(b)
    x = rng.normal(size=(b, 4)).astype(np.float32)
    y = rng.normal(size=(b,)).astype(np.float32)
    got = map_slices(_frame_fn, x, y, n_workers=w, min_slice=8)
    want = _frame_fn(x, y)
    for k in want:
        assert got[k].shape == want[k].shape
        np.testing.assert_allclose(np.asarray(got[k]), np.asarray(want[k]), rtol=1e-6)


def test_map_slices_calls_whole_under_a_trace():
    seen = []

    def fn(x):
        seen.append(x.shape[0])
        return x + 1.0

    x = jnp.ones((256, 3))
    out = jax.jit(lambda a: map_slices(fn, a, n_workers=4, min_slice=8))(x)
    assert seen == [256]
    np.testing.assert_array_equal(np.asarray(out), 2.0)
    seen.clear()
    map_slices(fn, x, n_workers=4, min_slice=8)
    assert seen == [64, 64, 64, 64]


def test_workers_from_environment(monkeypatch):
    monkeypatch.setenv("DLOJAX_THREADS", "3")
    assert workers() == 3
    monkeypatch.delenv("DLOJAX_THREADS")
    assert workers() >= 1
    for bad in ("0", "two"):
        monkeypatch.setenv("DLOJAX_THREADS", bad)
        with pytest.raises(ValueError, match="DLOJAX_THREADS"):
            workers()


def test_label_cut_over_threads_equals_one_call(monkeypatch):
    n, m, b = 6, 8, 150
    spec = DLOSpec(n, 1.0 / (n - 1))
    rng = np.random.default_rng(3)
    frames = [S.observe(rng, S.smooth(rng, n), m_rows=m) for _ in range(b)]
    pts = np.stack([f[0] for f in frames]).astype(np.float32)
    monkeypatch.setenv("DLOJAX_DEVICES", "1")  # the one-device path: threads
    monkeypatch.setenv("DLOJAX_THREADS", "1")
    whole = label(pts, spec)
    monkeypatch.setenv("DLOJAX_THREADS", "2")  # 75 frames a slice
    cut = label(pts, spec)
    S.assert_same_batch_result(whole, cut)


def test_label_in_vmapped_chunks_equals_frame_by_frame():
    # The batched core walks (frame, group of starts) pairs in vmapped chunks: first
    # group of every frame, then the other groups of the frames it leaves in doubt,
    # queued. Clean frames leave the early exit at once, frames with hidden markers or a
    # ghost walk every start; mixed in chunks, each must still get the labels it gets
    # alone (one frame: label_frame's loop over the groups).
    n, m, b = 16, 18, 21
    spec = DLOSpec(n, 1.0 / (n - 1))
    from dlojax.labeling import EARLY_STARTS, FIRST_STEPS, chunk_frames
    assert 1 < chunk_frames(m, EARLY_STARTS * FIRST_STEPS, b) < b // 2
    rng = np.random.default_rng(5)
    frames = []
    for i in range(b):
        mk = S.smooth(rng, n)
        hide = (0, 7, 8) if i % 3 == 1 else ()
        ghosts = [mk[5] + [0.0, 0.02, 0.0]] if i % 3 == 2 else []
        frames.append(S.observe(rng, mk, m_rows=m, hide=hide, ghosts=ghosts)[0])
    pts = np.stack(frames).astype(np.float32)
    pts[4] = np.nan  # an empty frame in the first chunk
    anchor = pts[:, :1].copy()[:, 0]
    anchor[np.isnan(anchor)] = 0.0
    whole = label(pts, spec, anchor=anchor)
    # every frame but the empty one has a chain (some of these random frames are in doubt)
    assert not bool(whole.labelled[4]) and int(np.sum(np.asarray(whole.labelled))) == b - 1
    # inside a user's jit (here with the frames as constants of the trace) the core
    # compiles into the user's computation, without dlojax's compiler options
    # (scores to rounding: XLA folds the constant frames)
    inside = jax.jit(lambda: label(pts, spec, anchor=anchor))()
    for f in ("order", "labels", "ok", "status"):
        np.testing.assert_array_equal(getattr(whole, f), getattr(inside, f))
    np.testing.assert_allclose(whole.score, inside.score, rtol=1e-5, atol=1e-4)
    # one frame alone compiles as its own program (label_frame(compact=True): fewer,
    # larger kernels), so its score agrees to float32 rounding; the labels exactly
    for i in range(b):
        one = label(pts[i], spec, anchor=anchor[i])
        for f in ("order", "labels", "ok", "status"):
            np.testing.assert_array_equal(np.asarray(getattr(whole, f))[i],
                                          np.asarray(getattr(one, f))[0])
        np.testing.assert_allclose(np.asarray(whole.score)[i], np.asarray(one.score)[0],
                                   rtol=1e-5, atol=1e-4)


def test_long_batch_in_pieces_equals_one_call(monkeypatch):
    from dlojax.labeling import api as labeling
    n, b = 8, 21
    spec = DLOSpec(n, 1.0 / (n - 1))
    rng = np.random.default_rng(9)
    pts = np.stack([S.observe(rng, S.smooth(rng, n), m_rows=n + 2,
                              hide=(3,) if i % 4 == 0 else ())[0] for i in range(b)])
    pts = pts.astype(np.float32)
    whole = label(pts, spec)
    monkeypatch.setattr(labeling, "BATCH_FRAMES", 8)  # pieces of 8, 8 and 5 (+3 copies)
    cut = label(pts, spec)
    for a, c in zip(whole, cut, strict=True):
        a, c = np.asarray(a), np.asarray(c)
        if np.issubdtype(a.dtype, np.floating):  # programs of other batch shapes round
            np.testing.assert_allclose(a, c, rtol=1e-6)  # in their own order
        else:
            np.testing.assert_array_equal(a, c)
