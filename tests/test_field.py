import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.test_util import check_grads

from dlojax import field as F
from dlojax.geometry import sinc_arc
from dlojax.spec import DLOSpec


@pytest.fixture(scope="module")
def params():
    return F.default_params(DLOSpec(16, 1.0 / 15))


@pytest.fixture(scope="module")
def core_params(params):
    """The defaults with a negligible tail: the field is then the Gaussian alone."""
    return params._replace(tail_logit=jnp.asarray(-40.0, jnp.float32))


def _mixture_np(e, var, arcs, p):
    """The residual's mixture density, as a density (numpy, float64): core and tail."""
    tau2 = math.exp(2 * float(p.log_tail)) * arcs
    w = 1.0 / (1.0 + math.exp(-float(p.tail_logit)))
    vt = var + tau2
    dens = ((1 - w) * np.exp(-0.5 * e * e / var) / np.sqrt(2 * math.pi * var)
            + w * np.exp(-0.5 * e * e / vt) / np.sqrt(2 * math.pi * vt))
    return np.log(dens)


def test_residual_mixture_is_a_density_and_heavy_tailed(params):
    # against numpy: the log of the two Gaussians' mixture, less the core's normaliser
    rng = np.random.default_rng(1)
    e = rng.normal(0.0, 0.2, 500)
    var = rng.uniform(5e-4, 5e-3, 500)
    arcs = rng.integers(1, 4, 500).astype(float)
    got = np.asarray(F.residual_log_density(jnp.asarray(e, jnp.float32),
                                            jnp.asarray(var, jnp.float32), params,
                                            jnp.asarray(arcs, jnp.float32)), float)
    want = _mixture_np(e, var, arcs, params) + 0.5 * np.log(2 * math.pi * var)
    np.testing.assert_allclose(got, want, atol=1e-4, rtol=1e-5)
    # it integrates to one over e (a proper density, so that fits cannot cheat)
    x = np.linspace(-3, 3, 200001)
    dens = np.exp(_mixture_np(x, 1e-3, 1.0, params))
    np.testing.assert_allclose(np.sum(dens) * (x[1] - x[0]), 1.0, rtol=1e-4)
    # a marker 15 % off the spacing costs far less than under the core alone, and less
    # than the default outlier penalty
    core_only = -0.5 * 0.15**2 / 1e-3
    heavy = float(F.residual_log_density(jnp.float32(0.15), jnp.float32(1e-3), params))
    assert heavy > core_only + 5.0
    assert -heavy < float(F.outlier_penalty(params))
    check_grads(lambda p: F.residual_log_density(jnp.array([0.0, 0.1, 0.5]), 1e-3, p).sum(),
                (params,), order=1, modes=["rev"], eps=1e-2, atol=1e-2, rtol=1e-2)


def test_defaults_positive_definite_and_relative(params):
    cov = np.asarray(F.covariance(params))
    assert np.all(np.linalg.eigvalsh(cov) > 0)
    for f in (F.slack, F.occlusion_penalty, F.outlier_penalty, F.bend_weight):
        assert float(f(params)) > 0
    # dimensionless: the noise share grows as the spacing shrinks, and the model-only
    # defaults are the limit of a large spacing
    small = F.covariance(F.default_params(DLOSpec(64, 1.0 / 63)))
    big = F.covariance(F.default_params(DLOSpec(4, 10.0)))
    none = F.covariance(F.default_params(None))
    assert small[0, 0] > big[0, 0]
    np.testing.assert_allclose(big, none, rtol=1e-3)


def test_any_cholesky_leaf_gives_positive_definite():
    rng = np.random.default_rng(0)
    p = F.default_params()
    for _ in range(20):
        q = p._replace(sigma_chol=jnp.asarray(rng.normal(size=3) * 3, jnp.float32))
        assert np.all(np.linalg.eigvalsh(np.asarray(F.covariance(q), float)) > 0)


def test_inv_sinc_inverts_sinc():
    th = jnp.linspace(0.0, math.pi - 1e-3, 200)
    np.testing.assert_allclose(F.inv_sinc(sinc_arc(th)), th, atol=2e-3)


def test_inv_sinc_gradient_finite_where_chord_exceeds_arc():
    # Noise makes chords longer than their arcs (x >= 1): the clip's flat side must not
    # leak a NaN from the unused small-x branch.
    g = jax.vmap(jax.grad(F.inv_sinc))(jnp.array([0.3, 0.9, 1.0, 1.02]))
    assert np.all(np.isfinite(np.asarray(g)))


def test_fast_inv_sinc_against_bisection():
    # the true angle of each float32 argument by bisection in float64 (sinc falls on [0, pi])
    x = np.linspace(0.0, 1.0, 20001).astype(np.float32)
    lo, hi = np.zeros(x.shape), np.full(x.shape, math.pi)
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        above = np.sin(mid) / mid > x
        lo, hi = np.where(above, mid, lo), np.where(above, hi, mid)
    got = np.asarray(F.fast_inv_sinc(jnp.asarray(x)), float)
    np.testing.assert_allclose(got, 0.5 * (lo + hi), atol=1e-6)
    np.testing.assert_allclose(F.fast_inv_sinc(jnp.array([-0.2, 1.3])), [math.pi, 0.0],
                               atol=1e-6)  # clipped
    assert np.all(np.isfinite(np.asarray(jax.vmap(jax.grad(F.fast_inv_sinc))(
        jnp.array([0.0, 0.4, 0.99, 1.0, 1.3])))))  # finite at and beyond reach too


def test_free_angle_likelihood_is_the_field_at_the_locus_angle(params, core_params):
    # the first step's closed form against the field at theta = inv_sinc(r), r within
    # reach (zero residual) and beyond it (theta = 0, residual r - 1), skips 1 to 4
    rng = np.random.default_rng(4)
    r = jnp.asarray(rng.uniform(0.0, 1.3, 400), jnp.float32)
    k = jnp.asarray(rng.integers(1, 5, 400))
    want = F.log_likelihood(r, F.inv_sinc(r), core_params, k)
    np.testing.assert_allclose(F.free_angle_log_likelihood(r, core_params, k), want,
                               atol=2e-5, rtol=1e-5)
    # with the tail, the residual's mixture is taken at the core variance k Sigma_11
    s11 = float(F.covariance(params)[0, 0])
    kn = np.asarray(k, float)
    e = np.maximum(np.asarray(r, float) - 1.0, 0.0)
    logdet = float(jnp.linalg.slogdet(F.covariance(params))[1])
    want = (_mixture_np(e, kn * s11, kn, params) + 0.5 * np.log(2 * math.pi * kn * s11)
            - math.log(2 * math.pi) - 0.5 * logdet - np.log(kn))
    np.testing.assert_allclose(F.free_angle_log_likelihood(r, params, k), want, atol=1e-4)
    check_grads(lambda p: F.free_angle_log_likelihood(jnp.array([0.5, 1.1]), p, 2).sum(),
                (params,), order=1, modes=["rev"], eps=1e-2, atol=1e-2, rtol=1e-2)


def test_field_peaks_on_locus_and_matches_grid_max(core_params):
    params = core_params
    th = jnp.linspace(0.05, 2.5, 9)
    on = F.log_likelihood(sinc_arc(th), th, params)
    peak = -math.log(2 * math.pi) - 0.5 * float(jnp.linalg.slogdet(F.covariance(params))[1])
    np.testing.assert_allclose(on, peak, atol=1e-4)
    # near the locus, the closed form equals a brute-force max over mu on a fine grid
    cov = np.asarray(F.covariance(params), float)
    inv = np.linalg.inv(cov)
    mu = np.linspace(0, math.pi, 200001)
    loc = np.stack([np.sinc(mu / math.pi), mu], -1)
    for t, dr in [(0.3, 0.02), (1.0, -0.03), (2.0, 0.01)]:
        x = np.array([np.sinc(t / math.pi) + dr, t])
        e = x - loc
        d2 = np.min(np.einsum("ni,ij,nj->n", e, inv, e))
        ref = -0.5 * d2 - math.log(2 * math.pi) - 0.5 * np.log(np.linalg.det(cov))
        assert abs(float(F.log_likelihood(x[0], x[1], params)) - ref) < 0.05 * abs(ref) + 0.05


def test_circle_tangent_on_analytic_circle_and_line():
    r = 0.3
    a, b, c = (np.array([r * np.cos(t), r * np.sin(t), 0.0]) for t in (0.0, 0.2, 0.5))
    t = np.asarray(F.circle_tangent(a, b, c))
    np.testing.assert_allclose(t, [-np.sin(0.5), np.cos(0.5), 0.0], atol=1e-5)
    line = [np.array([0.0, 0, 0]), np.array([0.1, 0.1, 0]), np.array([0.3, 0.3, 0])]
    np.testing.assert_allclose(F.circle_tangent(*line), [2**-0.5, 2**-0.5, 0], atol=1e-6)
    # the paper's rule: the start tangent reflected across the chord is the end tangent
    t0 = np.array([0.0, 1.0, 0.0])
    u = (b - a) / np.linalg.norm(b - a)
    np.testing.assert_allclose(F.reflect(t0, u), [-np.sin(0.2), np.cos(0.2), 0], atol=1e-5)


def test_matrix_shape_and_vmap(params):
    rng = np.random.default_rng(1)
    p = jnp.asarray(rng.normal(size=(3, 5, 3)) * 0.1, jnp.float32)
    t = jnp.asarray(rng.normal(size=(3, 5, 3)), jnp.float32)
    t = t / jnp.linalg.norm(t, axis=-1, keepdims=True)
    mats = jax.vmap(F.log_likelihood_matrix, (0, 0, None, None))(p, t, 0.1, params)
    assert mats.shape == (3, 5, 5)
    np.testing.assert_allclose(mats[1], F.log_likelihood_matrix(p[1], t[1], 0.1, params),
                               rtol=1e-6)


def test_fast_gain_equals_candidate_gain(params):
    rng = np.random.default_rng(2)
    arcl = jnp.asarray(np.arange(16) / 15.0, jnp.float32)
    rho = jnp.asarray(rng.uniform(0, 0.2, 50), jnp.float32)
    theta = jnp.asarray(rng.uniform(0, 3.0, 50), jnp.float32)
    mask = jnp.ones(50, bool)
    g1, k1 = F.candidate_gain(rho, theta, mask, 3, arcl, params, 4)
    arc_k = arcl[4:8] - arcl[3]
    g2, k2 = F.fast_gain(rho, jnp.cos(theta), jnp.sin(theta), theta, mask, arc_k, arc_k[0], 4,
                         params)
    np.testing.assert_array_equal(k1, k2)
    fin = np.isfinite(np.asarray(g1))
    assert fin.sum() > 5
    np.testing.assert_array_equal(fin, np.isfinite(np.asarray(g2)))
    np.testing.assert_allclose(np.asarray(g1)[fin], np.asarray(g2)[fin], rtol=1e-4, atol=1e-3)


def test_first_step_angles_put_the_candidates_on_the_locus(params):
    """with_theta: the same gains and skips, and the first step's angles (no tangent) are
    the ones whose locus point lies at each candidate's distance: sinc(theta) = rho / arc."""
    rng = np.random.default_rng(3)
    arcl = jnp.asarray(np.arange(16) / 15.0, jnp.float32)
    rho = jnp.asarray(rng.uniform(0.01, 0.3, 50), jnp.float32)
    mask = jnp.ones(50, bool)
    g, k = F.candidate_gain(rho, None, mask, 0, arcl, params, 4)
    g2, k2, theta = F.candidate_gain(rho, None, mask, 0, arcl, params, 4, with_theta=True)
    np.testing.assert_array_equal(g, g2)
    np.testing.assert_array_equal(k, k2)
    r = np.asarray(rho) / np.asarray(arcl)[np.asarray(k)]
    on = r < 1.0  # a chord longer than its arc (within the slack) has theta ~ 0
    assert on.sum() > 10
    np.testing.assert_allclose(np.sin(np.asarray(theta)[on]) / np.asarray(theta)[on], r[on],
                               atol=1e-5)
    np.testing.assert_allclose(np.asarray(theta)[~on], 0.0, atol=1e-5)
    # given angles come back as they are
    th = jnp.asarray(rng.uniform(0, 3.0, 50), jnp.float32)
    np.testing.assert_array_equal(F.candidate_gain(rho, th, mask, 3, arcl, params, 4,
                                                   with_theta=True)[2], th)


def test_gradients_finite_including_degenerate(params):
    def f(p, r, th):
        return jnp.sum(F.log_likelihood(r, th, p))

    r = jnp.array([1.0, 0.9, 0.5, 0.0])
    th = jnp.array([0.0, 0.4, 1.5, math.pi])
    check_grads(lambda p: f(p, r, th), (params,), order=1, modes=["rev"], atol=1e-2, rtol=1e-2)
    g = jax.grad(f, argnums=(0, 1, 2))(params, r, th)
    assert all(np.all(np.isfinite(np.asarray(x))) for x in jax.tree_util.tree_leaves(g))


def test_step_logits_teacher_forcing_and_degenerate_geometry(params):
    spec = DLOSpec(8, 0.1)
    s = np.arange(4) * 0.1
    prev = jnp.asarray(np.stack([s, 0 * s, 0 * s], -1)[:3], jnp.float32)  # collinear
    cands = jnp.asarray([[0.3, 0, 0], [0.2, 0.0, 0.0], [0.25, 0.05, 0], [0.5, 0, 0]],
                        jnp.float32)  # includes the current point itself
    mask = jnp.array([True, False, True, True])
    lg, k = F.step_logits(prev, cands, mask, spec, params, slot=2)
    assert int(jnp.argmax(lg)) == 0 and int(k[0]) == 1 and int(k[3]) == 3
    assert not np.isfinite(float(lg[1]))

    def loss(p, x):
        lg, _ = F.step_logits(x, cands, mask, spec, p, slot=2)
        full = jnp.concatenate([lg, F.null_logit(p, 5)[None]])
        return -jax.nn.log_softmax(full)[0]

    g = jax.grad(loss, argnums=(0, 1))(params, prev)
    assert all(np.all(np.isfinite(np.asarray(x))) for x in jax.tree_util.tree_leaves(g))
    # coincident previous points: still finite
    g = jax.grad(loss, argnums=(0, 1))(params, jnp.zeros((3, 3)))
    assert all(np.all(np.isfinite(np.asarray(x))) for x in jax.tree_util.tree_leaves(g))


def test_defaults_trace_with_the_spacing():
    # The chunked command line compiles the whole estimator with the spec inside: the
    # defaults must follow a traced spacing and equal the eager ones.
    eager = F.default_params(DLOSpec(8, 0.1))
    traced = jax.jit(lambda s: F.default_params(DLOSpec(8, s)))(0.1)
    for a, b in zip(eager, traced, strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-6)
    g = jax.grad(lambda s: F.covariance(F.default_params(DLOSpec(8, s)))[0, 0])(0.1)
    assert np.isfinite(g) and g < 0  # more spacing, less relative noise


def test_skip_of_nearest_and_reaching_step():
    even = 0.1 * jnp.arange(1, 9)
    arc = jnp.array([0.04, 0.14, 0.26, 0.349, 0.351, 5.0, jnp.inf, jnp.nan])
    # even spacing: round(arc / spacing) in 1..kmax; non-finite: the longest step left
    np.testing.assert_array_equal(F.skip_of(arc, even, 8), [1, 1, 3, 3, 4, 8, 8, 8])
    np.testing.assert_array_equal(F.skip_of(arc, even, 3), [1, 1, 3, 3, 3, 3, 3, 3])
    # gaps 0.1, 0.3, 0.1, 0.4: the step whose arc length is nearest the asked one
    uneven = jnp.array([0.1, 0.4, 0.5, 0.9])
    np.testing.assert_array_equal(F.skip_of(jnp.array([0.2, 0.3, 0.44, 0.46]), uneven, 4),
                                  [1, 2, 2, 3])
    # reach: the shortest step whose arc length is at least the asked one
    np.testing.assert_array_equal(
        F.skip_of(jnp.array([0.05, 0.1, 0.11, 0.45, 2.0]), uneven, 4, reach=True),
        [1, 1, 2, 3, 4])


def test_a_kink_reads_a_hairpin_the_smooth_rules_miss(params):
    """A candidate a short chord behind the current point (a hairpin within one gap):
    circle and cone put it two gaps or more away at a large residual; the kink reading
    puts it one slot on at the angle where it lies on the locus, for the kink penalty."""
    spec = DLOSpec(8, 0.1)
    prev = jnp.asarray([[0.0, 0, 0], [0.1, 0, 0], [0.2, 0, 0]], jnp.float32)
    cands = jnp.asarray([[0.16, 0.02, 0.0], [0.3, 0.0, 0.0], [0.2, 0.3, 0.0]], jnp.float32)
    mask = jnp.array([True, True, True])
    smooth, _ = F.step_logits(prev, cands, mask, spec, params, slot=2, tangent="circle")
    either, k = F.step_logits(prev, cands, mask, spec, params, slot=2, tangent="either")
    rho = jnp.linalg.norm(cands - prev[-1], axis=-1)
    gk, theta = F.kink_gain(rho, jnp.float32(0.1), mask, params)
    r = float(rho[0]) / 0.1
    assert float(sinc_arc(theta[0])) == pytest.approx(r, abs=1e-5)  # on the locus
    expect = (float(F.free_angle_log_likelihood(r, params, 1))
              - math.exp(float(params.log_bend)) * float(theta[0]) ** 2
              + math.exp(float(params.log_outlier)) - math.exp(float(params.log_kink)))
    assert float(gk[0]) == pytest.approx(expect, abs=1e-4)
    assert float(either[0]) == pytest.approx(float(gk[0]), abs=1e-5) and int(k[0]) == 1
    assert float(smooth[0]) < float(gk[0]) - 1.0
    # the straight continuation keeps its smooth reading, beyond reach there is no kink
    assert float(either[1]) == pytest.approx(float(smooth[1]), abs=1e-5)
    assert not np.isfinite(float(gk[2]))
    # the penalty is paid in full, and past the last slot (gap 0) nothing is a kink
    dear = params._replace(log_kink=params.log_kink + math.log(2.0))
    g2, _ = F.kink_gain(rho, jnp.float32(0.1), mask, dear)
    assert float(gk[0] - g2[0]) == pytest.approx(math.exp(float(params.log_kink)), abs=1e-4)
    assert not np.isfinite(float(F.kink_gain(rho, jnp.float32(0.0), mask, params)[0][0]))


def _circle(radius, angles):
    """Points (len(angles), 3) on a circle in the xy plane, metres."""
    a = np.asarray(angles, float)
    return np.stack([radius * np.cos(a), radius * np.sin(a), 0 * a], -1)


def _rotate(v, axis, angle):
    """Rodrigues: ``v`` (..., 3) turned by ``angle`` about the unit ``axis`` (numpy)."""
    axis = np.asarray(axis, float) / np.linalg.norm(axis)
    return (v * math.cos(angle) + np.cross(axis, v) * math.sin(angle)
            + np.outer(v @ axis, axis).reshape(np.shape(v)) * (1 - math.cos(angle)))


@pytest.mark.parametrize("k", [1, 2])
def test_turn_cos_is_one_along_the_circle_and_rigid_motion_keeps_it(k):
    """The next point of the circle through the last three, one arc on or k, lies in the
    predicted direction; off the plane at the same angle to the tangent, or bending the
    other way (an S-bend), it does not; a rotation and a shift of everything change
    nothing."""
    step = 0.3  # radians of the circle a gap
    p = _circle(0.2, [0.0, step, 2 * step, (2 + k) * step])
    tan = np.array([-math.sin(2 * step), math.cos(2 * step), 0.0])  # at p[2]
    v = p[3] - p[2]
    cands = np.stack([p[3], p[2] + _rotate(v, tan, 0.9), p[2] + _rotate(v, tan, math.pi)])

    def cosines(pts, cands):
        pts, cands = (jnp.asarray(x, jnp.float32) for x in (pts, cands))
        u1 = (pts[2] - pts[1]) / jnp.linalg.norm(pts[2] - pts[1])
        t = F.circle_tangent(pts[0], pts[1], pts[2])
        d = cands - pts[2]
        return np.asarray(F.turn_cos(d, jnp.linalg.norm(d, axis=-1), u1, t,
                                     k * 0.2 * step, 0.2 * step))

    c = cosines(p, cands)
    assert c[0] == pytest.approx(1.0, abs=1e-5)
    # at angle theta to the tangent, turned phi about it: cos = cos^2 theta + sin^2 cos phi
    theta = k * step / 2
    expect = [math.cos(theta) ** 2 + math.sin(theta) ** 2 * math.cos(a) for a in (0.9, math.pi)]
    np.testing.assert_allclose(c[1:], expect, atol=2e-5)
    rot = np.array([0.3, -1.1, 0.7])

    def move(x):
        return _rotate(x, rot, 1.3) + np.array([1.0, -2.0, 0.5])

    np.testing.assert_allclose(cosines(move(p), move(cands)), c, atol=2e-5)


def test_turn_cos_on_a_line_is_the_angle_to_it():
    line = np.array([[0.0, 0, 0], [0.1, 0, 0], [0.2, 0, 0]], np.float32)
    tan = F.circle_tangent(*(jnp.asarray(x) for x in line))
    d = jnp.asarray([[0.1, 0.0, 0.0], [0.0, 0.1, 0.0], [-0.1, 0.0, 0.0]], jnp.float32)
    c = F.turn_cos(d, jnp.linalg.norm(d, axis=-1), jnp.asarray([1.0, 0, 0]), tan, 0.1, 0.1)
    np.testing.assert_allclose(np.asarray(c), [1.0, 0.0, -1.0], atol=1e-6)


def test_turn_cost_is_zero_on_the_circle_bounded_and_has_gradients(params):
    e = 1.0 / (1.0 + math.exp(-float(params.turn_logit)))
    kappa = math.exp(-2.0 * float(params.log_turn))
    c = jnp.asarray([1.0, 0.99, 0.5, -1.0], jnp.float32)
    cost = np.asarray(F.turn_cost(c, params))
    expect = -np.log((1 - e) * np.exp(-kappa * (1 - np.asarray(c, float))) + e)
    np.testing.assert_allclose(cost, expect, rtol=1e-5, atol=1e-6)
    assert cost[0] == pytest.approx(0.0, abs=1e-6)
    assert np.all(np.diff(cost) > 0) and cost[-1] <= -math.log(e) + 1e-5
    check_grads(lambda lt, tl: F.turn_cost(c, params._replace(log_turn=lt, turn_logit=tl)),
                (params.log_turn, params.turn_logit), order=1, modes=["rev"], eps=1e-2,
                atol=1e-2, rtol=1e-2)


def test_either_rule_prefers_the_circle_to_a_turn_into_another_plane(params):
    """Two candidates at the same distance and the same angle to the circle's tangent,
    one on the circle, one turned about the tangent out of its plane: the old rules see
    them alike; the either rule charges the second the turn prior's cost."""
    spec = DLOSpec(8, 0.06)
    step = 0.8  # radians of a circle whose arcs are the spacing: a tight loop
    p = _circle(0.075, [0.0, step, 2 * step, 3 * step]).astype(np.float32)
    tan = np.asarray(F.circle_tangent(*(jnp.asarray(x) for x in p[:3])), float)
    v = p[3] - p[2]
    # v turned by 90 degrees about the tangent
    along = np.dot(v, tan) * tan
    perp = v - along
    out = p[2] + along + np.linalg.norm(perp) * np.cross(tan, perp / np.linalg.norm(perp))
    cands = jnp.asarray(np.stack([p[3], out]), jnp.float32)
    mask = jnp.array([True, True])
    prev = jnp.asarray(p[:3])
    circle, _ = F.step_logits(prev, cands, mask, spec, params, slot=2, tangent="circle")
    either, _ = F.step_logits(prev, cands, mask, spec, params, slot=2, tangent="either")
    assert float(circle[0]) == pytest.approx(float(circle[1]), abs=1e-4)
    rho = jnp.linalg.norm(cands - prev[-1], axis=-1)
    u1 = (prev[2] - prev[1]) / jnp.linalg.norm(prev[2] - prev[1])
    cost = F.turn_cost(F.turn_cos(cands - prev[-1], rho, u1, jnp.asarray(tan, jnp.float32),
                                  0.06, 0.06), params)
    assert float(cost[0]) < 1e-3 and float(cost[1]) > 0.5
    # (the cone of the last chord reads the second a little straighter: hundredths of a nat)
    assert float(either[0] - either[1]) == pytest.approx(float(cost[1] - cost[0]), abs=0.05)
