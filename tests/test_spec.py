import numpy as np
import pytest

import jax
import jax.numpy as jnp

from dlojax import DLOSpec, FrameStatus, status_summary


def test_spec_arclengths_even_and_per_gap():
    spec = DLOSpec(n_markers=5, spacing=0.25)
    np.testing.assert_allclose(spec.arclengths, [0, 0.25, 0.5, 0.75, 1.0], rtol=1e-6)
    spec = DLOSpec(n_markers=3, spacing=np.array([0.1, 0.3]))
    np.testing.assert_allclose(spec.arclengths, [0, 0.1, 0.4], rtol=1e-6)
    np.testing.assert_allclose(spec.length, 0.4, rtol=1e-6)


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(n_markers=1, spacing=0.1), "at least 2"),
        (dict(n_markers=4.0, spacing=0.1), "integer"),
        (dict(n_markers=4, spacing=0.0), "positive"),
        (dict(n_markers=4, spacing=-1.0), "positive"),
        (dict(n_markers=4, spacing=float("nan")), "positive"),
        (dict(n_markers=4, spacing=[0.1, 0.2]), "shape"),
    ],
)
def test_spec_rejects_bad_geometry(kwargs, match):
    with pytest.raises(ValueError, match=match):
        DLOSpec(**kwargs)


def test_spec_is_a_pytree_with_static_count():
    spec = DLOSpec(n_markers=4, spacing=0.1)
    leaves, treedef = jax.tree_util.tree_flatten(spec)
    assert len(leaves) == 1
    # The spacing can be traced and differentiated; the count stays static.
    g = jax.grad(lambda s: DLOSpec(4, s).length)(0.1)
    np.testing.assert_allclose(g, 3.0)
    out = jax.jit(lambda sp: sp.length)(spec)
    np.testing.assert_allclose(out, 0.3, rtol=1e-6)


def test_status_summary_counts_by_reason():
    s = status_summary(jnp.array([0, 0, 2, 1, 2]))
    assert s == {"ok": 2, "non-finite coordinates": 1, "too few detections": 2}
    assert FrameStatus.NAMES[FrameStatus.NO_CHAIN]


def test_labels_from_order_and_slot_points_against_loops():
    from dlojax.spec import labels_from_order, slot_points

    rng = np.random.default_rng(0)
    b, n, m = 5, 4, 7
    order = np.full((b, n), -1)
    for i in range(b):
        rows = rng.permutation(m)[:n]
        order[i] = np.where(rng.random(n) < 0.3, -1, rows)
    points = rng.normal(size=(b, m, 3))
    want_labels = np.full((b, m), -1)
    want_points = np.full((b, n, 3), np.nan)
    for i in range(b):
        for k in range(n):
            if order[i, k] >= 0:
                want_labels[i, order[i, k]] = k
                want_points[i, k] = points[i, order[i, k]]
    got = labels_from_order(order, m)
    assert got.dtype == jnp.int32
    np.testing.assert_array_equal(got, want_labels)
    np.testing.assert_allclose(slot_points(points, order), want_points, rtol=1e-6)
    np.testing.assert_array_equal(labels_from_order(order[0], m), want_labels[0])
