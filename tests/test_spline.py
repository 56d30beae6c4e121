import numpy as np
import pytest
from scipy.interpolate import CubicSpline

import jax
import jax.numpy as jnp

from dlojax import spline as sp


def _circle(s, r):
    th = s / r
    return np.stack([r * np.cos(th), r * np.sin(th), 0 * th], -1)


def _helix(s, r, pitch):
    c = np.sqrt((2 * np.pi * r) ** 2 + pitch**2)
    th = 2 * np.pi * s / c
    return np.stack([r * np.cos(th), r * np.sin(th), pitch * th / (2 * np.pi)], -1)


def test_line_reproduced_exactly_with_hidden_knots_and_ends(rng):
    n = 9
    s = np.linspace(0.0, 0.8, n)
    d = rng.normal(size=3)
    d /= np.linalg.norm(d)
    y = 0.1 + s[:, None] * d
    mask = np.ones((2, n), bool)
    mask[1, [0, 4, 5, 8]] = False  # hidden ends and an interior burst
    yb = np.where(mask[..., None], y, np.nan)
    q = np.linspace(0.0, 0.8, 41)
    for ext in ("line", "arc"):
        spl = sp.fit(s, yb, mask)
        pos, vel, acc = sp.evaluate(spl, q, derivs=2, extrapolate=ext)
        np.testing.assert_allclose(pos, np.broadcast_to(0.1 + q[:, None] * d, pos.shape),
                                   atol=2e-6)
        np.testing.assert_allclose(vel, np.broadcast_to(d, vel.shape), atol=1e-4)
        np.testing.assert_allclose(acc, 0.0, atol=5e-3)


def test_cubic_reproduced_exactly_by_clamped_spline(rng):
    # Natural conditions force y'' = 0 at the ends, so only a clamped spline (given the
    # true end derivatives) reproduces a general cubic in s; hidden interior knots too.
    n = 8
    s = np.linspace(0.0, 1.0, n)
    c = rng.normal(size=(4, 3))
    y = c[0] + s[:, None] * c[1] + s[:, None] ** 2 * c[2] + s[:, None] ** 3 * c[3]
    dy = lambda t: c[1] + 2 * t * c[2] + 3 * t**2 * c[3]  # noqa: E731
    mask = np.ones(n, bool)
    mask[[2, 5]] = False
    spl = sp.fit(s, y[None], mask[None], bc="clamped", d0=dy(0.0)[None], d1=dy(1.0)[None])
    q = np.linspace(0.0, 1.0, 57)
    pos, vel, acc = sp.evaluate(spl, q, derivs=2)
    ref = c[0] + q[:, None] * c[1] + q[:, None] ** 2 * c[2] + q[:, None] ** 3 * c[3]
    np.testing.assert_allclose(pos[0], ref, atol=1e-5)
    np.testing.assert_allclose(vel[0], dy(q[:, None]), atol=1e-4)
    np.testing.assert_allclose(acc[0], 2 * c[2] + 6 * q[:, None] * c[3], atol=2e-3)


def test_natural_spline_matches_scipy_on_observed_knots(rng):
    n, b = 12, 3
    s = np.cumsum(rng.uniform(0.05, 0.15, n))
    y = rng.normal(size=(b, n, 3)) * 0.1
    mask = np.ones((b, n), bool)
    mask[1, [3, 4, 5]] = False
    mask[2, [0, 1, 7, 11]] = False
    spl = sp.fit(s, y, mask)
    q = np.linspace(s[0], s[-1], 101)
    pos, vel, acc = sp.evaluate(spl, q, derivs=2)
    for i in range(b):
        ref = CubicSpline(s[mask[i]], y[i][mask[i]], bc_type="natural")
        inside = (q >= s[mask[i]][0]) & (q <= s[mask[i]][-1])
        np.testing.assert_allclose(pos[i][inside], ref(q[inside]), atol=2e-6)
        np.testing.assert_allclose(vel[i][inside], ref(q[inside], 1), atol=1e-4)
        np.testing.assert_allclose(acc[i][inside], ref(q[inside], 2), rtol=1e-4, atol=2e-3)


def test_c2_continuity_at_knots(rng):
    with jax.enable_x64(True):
        n = 10
        s = np.linspace(0.0, 0.9, n)
        y = rng.normal(size=(1, n, 3)) * 0.05
        spl = sp.fit(s, y)
        eps = 1e-8
        inner = s[1:-1]
        lo = sp.evaluate(spl, inner - eps, derivs=2)
        hi = sp.evaluate(spl, inner + eps, derivs=2)
        # Left and right limits agree up to O(eps) for position, velocity, acceleration.
        for k in range(3):
            np.testing.assert_allclose(lo[k], hi[k], rtol=0, atol=1e-5)
        # The third derivative jumps: C2, not C3 (so the test can fail).
        d = 1e-3
        jerk_lo = (lo[2] - sp.evaluate(spl, inner - d, derivs=2)[2]) / d
        jerk_hi = (sp.evaluate(spl, inner + d, derivs=2)[2] - hi[2]) / d
        assert np.max(np.abs(jerk_lo - jerk_hi)) > 1.0


@pytest.mark.parametrize("shape", ["circle", "helix"])
def test_arc_length_matches_analytic_curve(shape):
    length = 1.0
    if shape == "circle":
        f = lambda t: _circle(t, 0.2)  # noqa: E731
    else:
        f = lambda t: _helix(t, 0.1, 0.15)  # curvature 9.5 /m, torsion 1.4 /m  # noqa: E731
    errs = []
    with jax.enable_x64(True):
        for n in (16, 32):
            s = np.linspace(0.0, length, n)
            # Exact end tangents (unit speed: s is arc length): the clamped spline then
            # converges at O(h^4); natural ends would leave an O(h^2) error at the ends.
            t0 = (f(np.array([1e-7])) - f(np.array([0.0])))[0] / 1e-7
            t1 = (f(np.array([length])) - f(np.array([length - 1e-7])))[0] / 1e-7
            spl = sp.fit(s, f(s)[None], bc="clamped", d0=t0[None], d1=t1[None])
            spans = np.asarray(sp.span_lengths(spl, s))[0]
            errs.append(np.max(np.abs(spans / np.diff(s) - 1.0)))
            if n == 16:
                # The quadrature itself, against a fine polyline of the same spline.
                fine = np.linspace(0.0, length, 20001)
                pos = np.asarray(sp.evaluate(spl, fine))[0]
                poly = np.sum(np.linalg.norm(np.diff(pos, axis=0), axis=-1))
                np.testing.assert_allclose(spans.sum(), poly, rtol=1e-7)
                assert np.max(np.linalg.norm(pos - f(fine), axis=-1)) < 1e-4
    assert errs[0] < 3e-4 and errs[1] < 2e-5
    assert errs[0] / errs[1] > 10  # fourth order: ~16 for half the spacing


def test_resample_is_even_in_arc_length(rng):
    with jax.enable_x64(True):
        n = 8
        s = np.linspace(0.0, 1.0, n)
        # A wiggly curve whose speed |dy/ds| varies: chord parametrisation would fail.
        y = np.stack([s, 0.3 * np.sin(4 * s), 0.2 * s**2], -1)
        y = y + rng.normal(size=y.shape) * 0.01
        spl = sp.fit(s, y[None])
        pts, params, total = sp.resample(spl, 33)
        fine = np.linspace(0.0, 1.0, 50001)
        pos = np.asarray(sp.evaluate(spl, fine))[0]
    cum = np.concatenate([[0], np.cumsum(np.linalg.norm(np.diff(pos, axis=0), axis=-1))])
    arc_at = np.interp(np.asarray(params)[0], fine, cum)
    np.testing.assert_allclose(np.asarray(total)[0], cum[-1], rtol=1e-7)
    np.testing.assert_allclose(np.diff(arc_at), cum[-1] / 32, atol=1e-8)
    np.testing.assert_allclose(pts[0, 0], y[0], atol=1e-12)
    np.testing.assert_allclose(pts[0, -1], y[-1], atol=1e-12)
    # The float32 default: even to about a micrometre on this 1.4 m curve.
    spl32 = sp.fit(s.astype(np.float32), y[None].astype(np.float32))
    _, p32, _ = sp.resample(spl32, 33)
    arc32 = np.interp(np.asarray(p32, float)[0], fine, cum)
    np.testing.assert_allclose(np.diff(arc32), cum[-1] / 32, atol=2e-6)


def test_hidden_knots_ignored_and_ends_extrapolated():
    n = 10
    s = np.linspace(0.0, 0.9, n)
    y = _circle(s, 0.25)
    mask = np.ones(n, bool)
    mask[[0, 1, 5, 9]] = False
    garbage = np.where(mask[:, None], y, 1e3)  # values at hidden slots must not matter
    nan = np.where(mask[:, None], y, np.nan)
    a = sp.evaluate(sp.fit(s, garbage[None], mask[None]), s, extrapolate="arc")
    b = sp.evaluate(sp.fit(s, nan[None], mask[None]), s, extrapolate="arc")
    np.testing.assert_array_equal(a, b)
    # On a circle the constant-curvature continuation past hidden ends is exact; the
    # straight one is not.
    err_arc = np.linalg.norm(np.asarray(a)[0] - y, axis=-1)
    assert err_arc[[0, 1, 9]].max() < 2e-3
    line = sp.evaluate(sp.fit(s, nan[None], mask[None]), s, extrapolate="line")
    err_line = np.linalg.norm(np.asarray(line)[0] - y, axis=-1)
    assert err_line[0] > 5 * err_arc[0]
    # Arc-length parametrisation is kept past the ends: unit speed.
    _, vel = sp.evaluate(sp.fit(s, nan[None], mask[None]), s[:2], derivs=1, extrapolate="arc")
    np.testing.assert_allclose(np.linalg.norm(vel, axis=-1), 1.0, atol=1e-5)


def test_too_few_knots_give_finite_values():
    s = np.linspace(0.0, 1.0, 5)
    y = np.ones((2, 5, 3))
    mask = np.zeros((2, 5), bool)
    mask[1, 2] = True
    spl = sp.fit(s, y, mask)
    pos = sp.evaluate(spl, s, extrapolate="arc")
    assert np.all(np.isfinite(pos))
    np.testing.assert_allclose(pos[1], 1.0)
    pts, _, total = sp.resample(spl, 9)
    assert np.all(np.isfinite(pts)) and np.all(np.isfinite(total))


def test_batched_matches_per_frame_and_jit(rng):
    n = 7
    s = np.linspace(0.0, 0.6, n)
    y = rng.normal(size=(3, n, 3)) * 0.05
    mask = rng.uniform(size=(3, n)) > 0.3
    mask[:, :2] = True
    q = np.linspace(0.0, 0.6, 13)

    def batched(y, mask):
        spl = sp.fit(s, y, mask)
        return sp.evaluate(spl, q, extrapolate="arc"), sp.resample(spl, 17)[0]

    out = jax.jit(batched)(y, mask)
    @jax.jit
    def single(y, mask):
        spl_i = sp.fit_frame(s, y, mask)
        return sp.evaluate_frame(spl_i, q, extrapolate="arc"), sp.resample_frame(spl_i, 17)[0]

    for i in range(3):
        one = single(y[i], mask[i])
        np.testing.assert_allclose(out[0][i], one[0], atol=1e-6)
        np.testing.assert_allclose(out[1][i], one[1], atol=1e-6)
    e0 = batched(y[:0], mask[:0])
    assert e0[0].shape == (0, 13, 3)


def test_gradients_finite_on_degenerate_input():
    # A straight cable (collinear knots: the end circle has zero curvature), hidden ends.
    n = 6
    s = np.linspace(0.0, 0.5, n)
    y = np.stack([s, 0 * s, 0 * s], -1)[None]
    mask = np.array([[False, True, True, True, True, False]])

    def f(y):
        spl = sp.fit(s, y, mask)
        pts, _, total = sp.resample(spl, 11, extrapolate="arc")
        return jnp.sum(pts**2) + total.sum() + jnp.sum(sp.span_lengths(spl, s, extrapolate="arc"))

    grad = jax.jit(jax.grad(f))
    g = grad(jnp.asarray(y, jnp.float32))
    assert np.all(np.isfinite(g))
    # Coincident observed markers.
    y2 = np.zeros((1, n, 3))
    g2 = grad(jnp.asarray(y2, jnp.float32))
    assert np.all(np.isfinite(g2))


def test_check_grads_of_spline_length():
    from jax.test_util import check_grads

    with jax.enable_x64(True):
        n = 6
        s = jnp.linspace(0.0, 0.5, n, dtype=jnp.float64)
        y = jnp.asarray(_helix(np.asarray(s), 0.1, 0.1))[None]
        mask = jnp.array([[True, True, False, True, True, True]])

        def f(y):
            spl = sp.fit(s, y, mask)
            pts, _, total = sp.resample(spl, 9)
            return total.sum() + jnp.sum(pts[:, 4] ** 2)

        check_grads(jax.jit(f), (y,), order=1, modes=("rev",), atol=1e-5, rtol=1e-5)


def test_rejects_bad_arguments():
    with pytest.raises(ValueError, match="bc"):
        sp.fit_frame(np.arange(3.0), np.zeros((3, 3)), bc="periodic")
    with pytest.raises(ValueError, match="d0"):
        sp.fit(np.arange(3.0), np.zeros((1, 3, 3)), bc="clamped")
    with pytest.raises(ValueError, match="shape"):
        sp.fit(np.arange(3.0), np.zeros((3, 3)))
    with pytest.raises(ValueError, match="samples"):
        sp.resample_frame(sp.fit_frame(np.arange(3.0), np.zeros((3, 3))), 1)
