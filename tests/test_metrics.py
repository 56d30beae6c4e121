"""Metrics: zero on perfect estimates, known values on constructed ones."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dlojax import metrics, shapes


@pytest.fixture(scope="module")
def curves():
    return shapes.helix(jnp.array([0.05, 0.1, 0.3]), jnp.array([0.05, 0.2, 0.0]))


def test_perfect_estimates_have_zero_error(curves):
    np.testing.assert_allclose(metrics.length_error(curves, 1.0), 0.0, atol=1e-3)
    cs = metrics.cross_section_error(curves, curves)
    np.testing.assert_allclose(cs.per_frame, 0.0, atol=1e-7)
    np.testing.assert_allclose(cs.per_frame_max, 0.0, atol=1e-7)
    x = shapes.markers_on(curves, jnp.linspace(0, 1, 8))
    np.testing.assert_array_equal(metrics.match_score(x, x), 1.0)
    lab = jnp.array([[2, -1, 0, 1, -1]])
    acc = metrics.label_accuracy(lab, lab)
    assert bool(acc.frame_exact[0]) and float(acc.frame_marker_fraction[0]) == 1.0
    np.testing.assert_allclose(metrics.curve_coverage(curves, curves, tol=1e-6), 1.0)


def test_constant_offset_of_1mm_is_1mm_cross_section_error(curves):
    off = curves + jnp.array([0.0, 0.6e-3, 0.8e-3])
    cs = metrics.cross_section_error(off, curves)
    np.testing.assert_allclose(cs.per_frame, 1e-3, rtol=1e-3)
    np.testing.assert_allclose(cs.per_frame_max, 1e-3, rtol=1e-3)
    np.testing.assert_allclose(metrics.length_error(off, 1.0), 0.0, atol=1e-3)


def test_scaled_curve_has_1_percent_length_error(curves):
    np.testing.assert_allclose(metrics.length_error(curves * 1.01, 1.0), 1.0, rtol=1e-3)
    np.testing.assert_allclose(metrics.length_error(curves * 0.99, 1.0, signed=True), -1.0,
                               rtol=1e-3)
    np.testing.assert_allclose(metrics.length_error(curves, jnp.array([0.5, 1.0, 2.0])),
                               [100.0, 0.0, 50.0], rtol=1e-3, atol=1e-3)


def test_cross_section_compares_equal_fractions_of_arc_length():
    # a line 2 % too long, from the same start: at fraction u the gap is 0.02 u
    est = shapes.line(1, length=1.02, n_points=50)
    true = shapes.line(1, length=1.0, n_points=257)
    cs = metrics.cross_section_error(est, true)
    np.testing.assert_allclose(cs.per_frame, 0.01, rtol=1e-3)
    np.testing.assert_allclose(cs.per_frame_max, 0.02, rtol=1e-3)
    # a coarse polyline of the same arc: only the chord sag k ds^2 / 8 remains
    k = 5.0
    coarse, fine = shapes.arc(k, n_points=64), shapes.arc(k, n_points=257)
    assert float(metrics.cross_section_error(coarse, fine).per_frame_max[0]) < 2 * k / 63**2 / 8
    # the direction matters: a reversed estimate is far off
    assert float(metrics.cross_section_error(fine[:, ::-1], fine).per_frame[0]) > 0.1


def test_match_score_counts_slots_within_2mm():
    true = jnp.zeros((2, 4, 3))
    off = jnp.array([1e-3, 1e-3, 3e-3, 3e-3])
    pred = true.at[..., 0].add(off)
    np.testing.assert_allclose(metrics.match_score(pred, true), [0.5, 0.5])
    obs = jnp.array([[True, True, False, False], [False, False, True, True]])
    np.testing.assert_allclose(metrics.match_score(pred, true, obs), [1.0, 0.0])
    np.testing.assert_allclose(metrics.match_score(pred, true, tol=5e-3), [1.0, 1.0])
    nan = pred.at[:, 0].set(jnp.nan)
    np.testing.assert_allclose(metrics.match_score(nan, true), [0.25, 0.25])


def test_label_and_order_accuracy_on_constructed_cases():
    true = jnp.array([[0, 1, 2, -1, -1]] * 3)
    pred = jnp.array([[1, 0, 2, -1, -1],   # two swapped
                      [0, 1, 2, 2, -1],    # a ghost given a slot
                      [0, 1, 2, -1, -1]])  # right
    acc = metrics.label_accuracy(pred, true)
    np.testing.assert_array_equal(acc.frame_exact, [False, False, True])
    np.testing.assert_allclose(acc.frame_marker_fraction, [1 / 3, 1.0, 1.0])
    # the recording's figures are plain numbers, named apart from the per-frame arrays
    assert isinstance(acc.exact_fraction, float)
    np.testing.assert_allclose([acc.exact_fraction, acc.marker_fraction], [1 / 3, 7 / 9])
    valid = jnp.array([[True] * 5, [True, True, True, False, True], [True] * 5])
    np.testing.assert_array_equal(metrics.label_accuracy(pred, true, valid).frame_exact,
                                  [False, True, True])
    t_order = jnp.array([[3, 0, -1, 1]] * 2)
    p_order = jnp.array([[3, 0, 2, 1], [0, 3, -1, 1]])
    oacc = metrics.order_accuracy(p_order, t_order)
    np.testing.assert_array_equal(oacc.frame_exact, [False, False])
    np.testing.assert_allclose(oacc.frame_marker_fraction, [1.0, 1 / 3])
    with pytest.raises(ValueError, match="labels"):
        metrics.label_accuracy(pred, true[:, :3])


def test_coverage_and_summarize():
    assert float(metrics.coverage(jnp.array([True, False, True, True]))) == 0.75
    true = shapes.line(1, length=1.0)
    half = shapes.line(1, length=0.5)
    np.testing.assert_allclose(metrics.curve_coverage(half, true, tol=1e-3), 129 / 257,
                               atol=1e-6)
    x = np.array([1.0, 2.0, np.nan, 4.0])
    s = metrics.summarize(x)
    assert s["n"] == 3
    np.testing.assert_allclose([s["mean"], s["std"], s["max"]],
                               [7 / 3, np.std([1, 2, 4]), 4.0])
    assert metrics.summarize(x, mask=np.array([1, 0, 1, 0], bool))["max"] == 1.0


def test_cross_section_of_a_recording_is_one_number_over_its_frames(curves):
    # per frame: (B,) arrays; overall: the mean over the frames that have one (a failed
    # frame's NaN curve left out), overall_max the largest distance in any frame
    off = curves + jnp.array([0.0, 0.6e-3, 0.8e-3]) * jnp.array([1.0, 2.0, 3.0])[:, None, None]
    off = off.at[2].set(jnp.nan)
    cs = metrics.cross_section_error(off, curves)
    assert cs.per_frame.shape == cs.per_frame_max.shape == (3,)
    assert isinstance(cs.overall, float) and isinstance(cs.overall_max, float)
    np.testing.assert_allclose([cs.overall, cs.overall_max], [1.5e-3, 2e-3], rtol=1e-3)


def test_metrics_jit_and_agree(curves):
    off = curves + 1e-3
    f = jax.jit(lambda a, b: (metrics.length_error(a, 1.0),
                              metrics.cross_section_error(a, b).per_frame))
    le, cs = f(off, curves)
    np.testing.assert_allclose(le, metrics.length_error(off, 1.0), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(cs, metrics.cross_section_error(off, curves).per_frame, rtol=1e-5)
