"""Shapes: exact arc length, analytic curvature, physically plausible table loops and
crossings."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dlojax import shapes

KEY = jax.random.PRNGKey(3)


def _lengths(c):
    return np.linalg.norm(np.diff(np.asarray(c, float), axis=1), axis=-1)


def _discrete_curvature(c, m=1):
    """Curvature of the circle through points i, i+m, i+2m, (B, P-2m). A stride m > 1
    keeps float32 rounding of the points out of small curvatures."""
    c = np.asarray(c, float)
    a, b, d = c[:, :-2 * m], c[:, m:-m], c[:, 2 * m:]
    ab, bd, ad = (np.linalg.norm(b - a, axis=-1), np.linalg.norm(d - b, axis=-1),
                  np.linalg.norm(d - a, axis=-1))
    area2 = np.linalg.norm(np.cross(b - a, d - a), axis=-1)
    return 2 * area2 / (ab * bd * ad)


@pytest.fixture(scope="module")
def families():
    ks = jax.random.split(KEY, 4)
    return {
        "line": shapes.line(2, length=0.7),
        "arc": shapes.arc(jnp.array([0.0, 3.0, -12.0]), length=0.7),
        "helix": shapes.helix(jnp.array([0.05, 0.1]), jnp.array([0.02, -0.3]), length=0.7),
        "smooth": shapes.smooth(ks[0], 6, length=0.7),
        "hanging": shapes.hanging(ks[1], 6, length=0.7),
        "loops": shapes.loops(ks[2], 6, spacing=0.7 / 15, length=0.7),
        "crossing_loops": shapes.crossing_loops(ks[3], 6, spacing=0.7 / 15, length=0.7),
    }


@pytest.mark.parametrize("name", ["line", "arc", "helix", "smooth", "hanging", "loops",
                                  "crossing_loops"])
def test_every_family_has_exact_evenly_spaced_length(families, name):
    c = np.asarray(families[name])
    assert c.shape[1:] == (257, 3) and np.isfinite(c).all()
    seg = _lengths(c)
    np.testing.assert_allclose(seg, 0.7 / 256, rtol=1e-4)
    np.testing.assert_allclose(seg.sum(-1), 0.7, rtol=1e-4)


def test_other_point_counts_and_lengths():
    c = shapes.helix(jnp.array([0.1, 0.2, 0.3]), 0.05, length=2.5, n_points=33)
    assert c.shape == (3, 33, 3)
    np.testing.assert_allclose(_lengths(c).sum(-1), 2.5, rtol=1e-4)


def test_arc_curvature_is_analytic():
    k = np.array([1.0, 5.0, 20.0])
    kd = _discrete_curvature(shapes.arc(k, length=1.0), m=8)
    np.testing.assert_allclose(kd, np.broadcast_to(k[:, None], kd.shape), rtol=1e-3)
    c = np.asarray(shapes.arc(5.0))
    np.testing.assert_allclose(c[0, :, 2], 0.0, atol=1e-7)  # planar
    # the centre of the arc is at (0, 1/k): every point is at the radius
    r = np.linalg.norm(c[0, :, :2] - np.array([0.0, 0.2]), axis=-1)
    np.testing.assert_allclose(r, 0.2, rtol=1e-4)


def test_helix_curvature_radius_and_rise():
    r, p = 0.08, 0.1
    c = np.asarray(shapes.helix(r, p, length=1.0))[0]
    h = p / (2 * np.pi)
    kd = _discrete_curvature(c[None], m=8)
    np.testing.assert_allclose(kd, r / (r * r + h * h), rtol=1e-3)
    np.testing.assert_allclose(np.linalg.norm(c[:, :2] - np.array([-r, 0.0]), axis=-1),
                               r, rtol=1e-3)
    s = np.linspace(0, 1, 257)
    np.testing.assert_allclose(c[:, 2], s * h / np.hypot(r, h), atol=1e-5)


def test_smooth_is_smooth_and_bend_bounded():
    c = shapes.smooth(KEY, 6, bend=(2.0, 8.0), length=0.7)
    kd = _discrete_curvature(c)
    assert kd.max() < 8.0 * 1.01
    assert kd.max(-1).min() > 2.0 * 0.99
    # seeded: same key same curves, another key others
    np.testing.assert_array_equal(c, shapes.smooth(KEY, 6, bend=(2.0, 8.0), length=0.7))
    other = shapes.smooth(jax.random.PRNGKey(4), 6, bend=(2.0, 8.0), length=0.7)
    assert not np.allclose(c, other)
    # 3D, not planar: the torsion leaves the plane
    sv = np.linalg.svd(np.asarray(c) - np.asarray(c).mean(1, keepdims=True),
                       compute_uv=False)
    assert (sv[:, 2] > 1e-3).any()


def test_hanging_goes_down_from_a_fixed_end(families):
    c = np.asarray(families["hanging"])  # defaults: base in a 0.3 box around z = 1
    assert (np.abs(c[:, 0, :2]) <= 0.3).all() and (np.abs(c[:, 0, 2] - 1.0) <= 0.3).all()
    # gravity: the end of a limp clamped cable, or the bottom of a catenary, is below
    assert (c[:, :, 2].min(1) < c[:, 0, 2] - 0.05).all()


@pytest.mark.parametrize("n_markers", [8, 16, 32])
def test_loops_meet_the_proximity_band_and_never_intersect(n_markers):
    spacing = 1.0 / (n_markers - 1)
    d = shapes.CABLE_DIAMETER
    c = shapes.loops(jax.random.fold_in(KEY, n_markers), 24, spacing=spacing)
    lo, hi = max(0.2 * spacing, d), max(0.6 * spacing, d)
    near = np.asarray(shapes.nonlocal_min_distance(c, spacing))
    assert (near >= lo).all() and (near <= hi).all(), (near, lo, hi)
    # A tube of diameter d does not pass through itself: curvature <= 2/d, and parts
    # farther apart along it than half a turn of radius d/2 stay at least d apart.
    assert _discrete_curvature(c).max() <= 2 / d * 1.001
    assert (np.asarray(shapes.nonlocal_min_distance(c, np.pi * d / 2)) >= d).all()
    z = np.asarray(c)[..., 2]
    assert np.abs(z - z.mean(1, keepdims=True)).max() < 1e-3  # lies on the table


@pytest.mark.parametrize("n_markers", [8, 32])
def test_crossing_loops_ride_over_themselves(n_markers):
    spacing = 1.0 / (n_markers - 1)
    d = shapes.CABLE_DIAMETER
    c = shapes.crossing_loops(jax.random.fold_in(KEY, n_markers), 16, spacing=spacing)
    flat = np.asarray(c).copy()
    z = flat[..., 2].copy()
    flat[..., 2] = 0.0
    # every cable crosses itself in plan (a loop's exit passes over its entry) ...
    assert (np.asarray(shapes.nonlocal_min_distance(jnp.asarray(flat), 5 * d)) < d).all()
    # ... and rides over: a tube of diameter d that never passes through itself, lying
    # on the table (z = 0) except where it is lifted over a crossing
    assert (np.asarray(shapes.nonlocal_min_distance(c, np.pi * d / 2)) >= 0.95 * d).all()
    assert _discrete_curvature(c).max() <= 2 / d
    assert z.min() > -1e-5 and z.max() < 3.01 * d
    assert (np.mean(z < 1e-4, axis=1) > 0.5).all()
    # the passes bring markers of non-neighbouring slots within a fraction of a spacing
    mk = shapes.markers_on(c, jnp.linspace(0.0, 1.0, n_markers))
    close = np.asarray(shapes.nonlocal_min_distance(mk, 1.5 * spacing)) / spacing
    assert np.median(close) < 0.6, close


def test_markers_on_line_and_arc():
    s = jnp.array([0.0, 0.1, 0.55, 1.0])
    x = np.asarray(shapes.markers_on(shapes.line(2), s))
    assert x.shape == (2, 4, 3)
    np.testing.assert_allclose(x[..., 0], np.broadcast_to(s, (2, 4)), atol=1e-6)
    k = 3.0
    y = np.asarray(shapes.markers_on(shapes.arc(k), s))[0]
    truth = np.stack([np.sin(k * s) / k, (1 - np.cos(k * s)) / k, 0 * s], -1)
    np.testing.assert_allclose(y, truth, atol=2e-5)
    # per-frame arc lengths
    z = shapes.markers_on(shapes.line(2), jnp.array([[0.0, 0.5], [0.25, 0.75]]))
    np.testing.assert_allclose(np.asarray(z)[..., 0], [[0, 0.5], [0.25, 0.75]], atol=1e-6)
    with pytest.raises(ValueError, match="shape"):
        shapes.markers_on(jnp.zeros((4, 3)), s)


def test_random_rigid_is_rigid(families):
    R, t = shapes.random_rigid(KEY, 6)
    R = np.asarray(R)
    np.testing.assert_allclose(R @ np.swapaxes(R, 1, 2), np.broadcast_to(np.eye(3), R.shape),
                               atol=1e-5)
    np.testing.assert_allclose(np.linalg.det(R), 1.0, atol=1e-5)
    c = families["smooth"]
    moved = shapes.apply_rigid(R, t, c)
    np.testing.assert_allclose(_lengths(moved), _lengths(c), rtol=1e-4)
    np.testing.assert_allclose(np.asarray(moved)[:, 0], np.asarray(t), atol=1e-6)


def test_bad_arguments_raise():
    with pytest.raises(ValueError, match="n_points"):
        shapes.line(1, n_points=1)
    with pytest.raises(ValueError, match="batch"):
        shapes.smooth(KEY, -1)


def test_empty_batches():
    for f in (shapes.smooth, shapes.hanging, shapes.loops, shapes.crossing_loops):
        assert f(KEY, 0).shape == (0, 257, 3)
