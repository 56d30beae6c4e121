"""A batch sharded over the devices gives what the whole batch gives, frame by frame.

The suite runs with two CPU devices (conftest); ``DLOJAX_DEVICES=1`` takes the
one-device path (threads over the cores, :mod:`dlojax.parallel`)."""

import _synth as S
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dlojax import estimate
from dlojax.labeling import label
from dlojax.sharding import frame_mesh, map_frames, use_cpu_cores
from dlojax.spec import DLOSpec

SEEN = []


def _kernel(x, y, w, *, scale):
    SEEN.append(x.shape[0])  # at trace time: the rows one device sees
    return {"s": jnp.sum(x, axis=1) * scale + y + w, "p": x * 2.0}


def test_two_devices_in_the_suite():
    assert len(jax.local_devices()) == 2
    assert frame_mesh().devices.size == 2


@pytest.mark.parametrize("b", [131, 16])
def test_map_frames_equals_the_whole_call_on_a_ragged_batch(b):
    rng = np.random.default_rng(b)
    x = rng.normal(size=(b, 4)).astype(np.float32)
    y = rng.normal(size=(b,)).astype(np.float32)
    SEEN.clear()
    got = map_frames(_kernel, (x, y), (jnp.float32(0.5),), dict(scale=3.0), min_frames=8)
    want = _kernel(x, y, 0.5, scale=3.0)
    assert SEEN[0] == -(-b // 2)  # each device its half, the odd batch padded by one
    for k in want:
        assert got[k].shape == want[k].shape
        np.testing.assert_allclose(np.asarray(got[k]), np.asarray(want[k]), rtol=1e-6)
    SEEN.clear()
    map_frames(_kernel, (x, y), (jnp.float32(0.5),), dict(scale=3.0), min_frames=b)
    assert SEEN == [b]  # fewer frames than two devices' minimum: one call, whole


def test_map_frames_calls_whole_under_a_trace_and_passes_none_on():
    x = jnp.ones((256, 3))

    def k(a, none, *, scale):
        assert none is None
        return a * scale

    SEEN.clear()
    out = jax.jit(lambda a: map_frames(k, (a, None), (), dict(scale=2.0), min_frames=8))(x)
    np.testing.assert_array_equal(np.asarray(out), 2.0)
    np.testing.assert_array_equal(
        np.asarray(map_frames(k, (x, None), (), dict(scale=2.0), min_frames=8)), 2.0)


def _frames(n, m, b, seed):
    rng = np.random.default_rng(seed)
    frames = []
    for i in range(b):
        mk = S.smooth(rng, n)
        hide = (2,) if i % 4 == 1 else ()
        ghosts = [mk[3] + [0.0, 0.03, 0.0]] if i % 4 == 2 else []
        frames.append(S.observe(rng, mk, m_rows=m, hide=hide, ghosts=ghosts)[0])
    return np.stack(frames).astype(np.float32)


def test_label_and_estimate_sharded_equal_one_device(monkeypatch):
    n, m, b = 6, 8, 150
    spec = DLOSpec(n, 1.0 / (n - 1))
    pts = _frames(n, m, b, 3)
    sharded = label(pts, spec), estimate(pts, spec, samples=16)
    monkeypatch.setenv("DLOJAX_DEVICES", "1")
    monkeypatch.setenv("DLOJAX_THREADS", "1")
    assert frame_mesh().devices.size == 1
    one = label(pts, spec), estimate(pts, spec, samples=16)
    for s, o in zip(sharded, one):
        S.assert_same_batch_result(s, o)


def test_bad_device_counts(monkeypatch):
    monkeypatch.setenv("DLOJAX_DEVICES", "none")
    with pytest.raises(ValueError, match="DLOJAX_DEVICES"):
        frame_mesh()
    monkeypatch.delenv("DLOJAX_DEVICES")
    monkeypatch.setenv("DLOJAX_CPU_DEVICES", "two")
    with pytest.raises(ValueError, match="DLOJAX_CPU_DEVICES"):
        use_cpu_cores()
    with pytest.raises(ValueError, match=">= 1"):
        use_cpu_cores(0)
    # the backend has started: asking changes nothing, and says what there is
    monkeypatch.delenv("DLOJAX_CPU_DEVICES")
    assert use_cpu_cores(4) == len(jax.devices("cpu"))
