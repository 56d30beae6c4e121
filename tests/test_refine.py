import numpy as np
import pytest

import jax
import jax.numpy as jnp

from dlojax import shapes
from dlojax.reconstruction import reconstruct
from dlojax.refine import RefineParams, energy_terms, spline_basis
from dlojax.sensor import TrackerModel, observe
from dlojax.spec import DLOSpec, FrameStatus

N, B, SIGMA = 16, 24, 0.25e-3
SPEC = DLOSpec(n_markers=N, spacing=1.0 / (N - 1))


@pytest.fixture(scope="module")
def scene():
    """Smooth 1 m cables, 0.25 mm noise; in half the frames two interior slots hidden."""
    key = jax.random.PRNGKey(3)
    k1, k2 = jax.random.split(key)
    curve = shapes.smooth(k1, B, bend=(2.0, 8.0))
    true = shapes.markers_on(curve, SPEC.arclengths)
    obs = observe(k2, true, TrackerModel(noise_std=SIGMA))
    order = np.array(obs.order)
    hidden = np.zeros((B, N), bool)
    rng = np.random.default_rng(0)
    for b in range(0, B, 2):
        k = rng.integers(2, N - 3)
        hidden[b, k : k + 2] = True
    order[hidden] = -1
    on = reconstruct(obs.points, order, SPEC, samples=64)
    off = reconstruct(obs.points, order, SPEC, samples=64, refine=False)
    return dict(curve=curve, true=np.asarray(true), points=obs.points, order=order,
                hidden=hidden, on=on, off=off)


def test_refinement_lowers_its_loss(scene):
    # (refine keeps the better of its start and its end, so loss_end <= loss_start holds
    # by construction and says nothing: how far the loss falls is the test)
    d = scene["on"][2]
    h = scene["hidden"].any(-1)
    # Hidden gaps start far from the known span lengths: the energy drops there (the
    # bending energy of these curved cables, which stays, bounds how far).
    assert np.median(d.loss_end[h] / d.loss_start[h]) < 0.85
    assert np.median(d.loss_end[~h] / d.loss_start[~h]) < 1.0


def test_observed_markers_stay_within_the_noise(scene):
    x = np.asarray(scene["on"][0])
    obs = ~scene["hidden"]
    err = np.linalg.norm(x - scene["true"], axis=-1)[obs]
    # Each detection is off by sigma * sqrt(3) ~ 0.43 mm RMS; refinement keeps the markers
    # at least that close to the truth.
    assert np.sqrt(np.mean(err**2)) < np.sqrt(3) * SIGMA
    assert np.all(np.asarray(scene["on"][2].data_rms) < 2 * SIGMA)


def test_total_length_restored(scene):
    h = scene["hidden"].any(-1)
    on, off = scene["on"][2], scene["off"][2]
    # Across a hidden gap the interpolating spline is short or long by millimetres.
    assert np.mean(np.abs(off.length_error[h])) > 2 * np.mean(np.abs(on.length_error[h]))
    assert np.mean(np.abs(on.length_error)) < 5e-4
    assert np.max(np.abs(on.length_error)) < 2e-3
    assert np.max(np.abs(on.span_rms)) < 2 * SIGMA
    # The returned curve (resampled) has that length too.
    np.testing.assert_allclose(on.curve_length, SPEC.length, atol=2e-3)


def test_hidden_markers_filled_within_a_few_mm(scene):
    hid = scene["hidden"]
    e_on = np.linalg.norm(np.asarray(scene["on"][0]) - scene["true"], axis=-1)[hid]
    e_off = np.linalg.norm(np.asarray(scene["off"][0]) - scene["true"], axis=-1)[hid]
    assert np.mean(e_on) < 3e-3
    assert np.mean(e_on) < 0.8 * np.mean(e_off)


def test_hidden_ends_continue_the_refined_shape():
    # Circle arcs with both end pairs hidden: no data act past the outermost observed
    # markers, and least bending would straighten the guess there (by ~2 cm at two
    # spans); the returned ends continue the refined arc.
    k = jnp.linspace(1.5, 3.0, B)
    curve = shapes.arc(k)
    true = np.asarray(shapes.markers_on(curve, SPEC.arclengths))
    obs = observe(jax.random.PRNGKey(9), true, TrackerModel(noise_std=SIGMA))
    order = np.array(obs.order)
    order[:, [0, 1, N - 2, N - 1]] = -1
    x = np.asarray(reconstruct(obs.points, order, SPEC, samples=64)[0])
    err = np.linalg.norm(x - true, axis=-1)
    ends = err[:, [0, 1, N - 2, N - 1]]
    # the circle through three noisy markers 6.7 cm apart sets the end's error
    assert np.max(ends) < 1.2e-2 and np.mean(ends) < 4e-3
    assert np.mean(err[:, 2:N - 2]) < np.sqrt(3) * SIGMA


def test_curve_is_close_to_truth(scene):
    from dlojax.metrics import cross_section_error

    cs = cross_section_error(scene["on"][1], scene["curve"]).per_frame
    assert np.mean(cs) < 1.5e-3


def test_single_frame_agrees_with_batch(scene):
    # reconstruct is jitted inside; a single frame goes through the same vmapped kernel.
    b = 1
    m1, c1, _ = reconstruct(scene["points"][b], scene["order"][b], SPEC, samples=64)
    np.testing.assert_allclose(m1, scene["on"][0][b], atol=2e-6)
    np.testing.assert_allclose(c1, scene["on"][1][b], atol=2e-6)


def test_too_few_markers_flagged_without_spoiling_the_batch(scene):
    order = scene["order"].copy()
    order[1, 1:] = -1
    m, c, d = reconstruct(scene["points"], order, SPEC, samples=64)  # same shapes: no compile
    status = np.asarray(d.status)
    assert status[1] == FrameStatus.TOO_FEW and np.all(status[[0, 2]] == FrameStatus.OK)
    assert np.all(np.isnan(m[1])) and np.all(np.isnan(c[1]))
    keep = np.arange(B) != 1
    np.testing.assert_allclose(np.asarray(m)[keep], np.asarray(scene["on"][0])[keep], atol=2e-6)


def test_finite_gradients_on_straight_cable_with_hidden_markers():
    spec = DLOSpec(n_markers=6, spacing=0.1)
    s = np.asarray(spec.arclengths)
    pts = jnp.asarray(np.stack([s, 0 * s, 0 * s], -1)[None], jnp.float32)
    pts = jnp.concatenate([pts, pts])
    # hidden ends (predicted again after refinement); both ends seen, gaps inside
    order = jnp.array([[-1, 1, -1, 3, 4, -1], [0, -1, 2, -1, -1, 5]])
    params = RefineParams(steps=5)

    @jax.jit
    def f(pts, w, spacing):
        p = RefineParams(bending_weight=w, steps=5)
        m, c, _ = reconstruct(pts, order, DLOSpec(6, spacing), samples=16, refine_params=p)
        return jnp.sum(c[..., 1] ** 2 + c[..., 0]) + jnp.sum(m)

    g = jax.grad(f, argnums=(0, 1, 2))(pts, jnp.float32(params.bending_weight),
                                       jnp.float32(0.1))
    assert all(np.all(np.isfinite(x)) for x in jax.tree_util.tree_leaves(g))


def test_check_grads_against_finite_differences():
    from jax.test_util import check_grads

    with jax.enable_x64(True):
        spec = DLOSpec(n_markers=6, spacing=0.1)
        s = np.asarray(spec.arclengths)
        th = s / 0.3
        pts = jnp.asarray(np.stack([0.3 * np.sin(th), 0.3 * (1 - np.cos(th)), 0.02 * s], -1))
        pts = pts + 1e-3 * jnp.asarray(np.random.default_rng(1).normal(size=pts.shape))
        order = jnp.array([0, 1, 2, -1, 4, 5])
        # Plain gradient descent keeps the unrolled steps smooth for finite differences.
        import optax

        def f(pts, w_bend, w_len):
            p = RefineParams(noise_std=1e-3, length_std=w_len, bending_weight=w_bend,
                                steps=5, optimizer=optax.sgd(1e-6))
            m, c, _ = reconstruct(pts, order, spec, samples=16, refine_params=p)
            return jnp.sum(c[5] ** 2) + jnp.sum(m[3])

        check_grads(jax.jit(f), (pts, 10.0, 1e-3), order=1, modes=("rev",), atol=1e-6,
                    rtol=1e-4, eps=1e-6)
        # The energy itself, w.r.t. markers and weights, with the default parametrisation.
        mask = jnp.array([True, True, True, False, True, True])

        def e(x, w_bend, sigma):
            p = RefineParams(noise_std=sigma, bending_weight=w_bend)
            t = energy_terms(x, pts, mask, jnp.asarray(s), p)
            return t["data"] + t["length"] + t["bending"]

        check_grads(jax.jit(e), (pts + 1e-4, 100.0, 1e-3), order=1, modes=("rev",),
                    atol=1e-4, rtol=1e-4, eps=1e-7)


def test_spline_basis_matches_direct_spline(rng):
    from dlojax import spline as sp

    s = jnp.asarray(np.cumsum(rng.uniform(0.05, 0.1, 7)))
    x = jnp.asarray(rng.normal(size=(7, 3)) * 0.1, jnp.float32)
    basis = jax.jit(spline_basis, static_argnums=1)(s, 5)
    gx, _ = sp.gauss_legendre(5)
    lo, hi = s[:-1], s[1:]
    q = (0.5 * (hi + lo))[:, None] + (0.5 * (hi - lo))[:, None] * gx[None, :]
    _, v, a = jax.jit(lambda x, q: sp.evaluate_frame(sp.fit_frame(s, x), q, derivs=2))(
        x, q.reshape(-1))
    np.testing.assert_allclose(jnp.einsum("jgn,nc->jgc", basis.vel, x).reshape(-1, 3), v,
                               atol=1e-5)
    np.testing.assert_allclose(jnp.einsum("jgn,nc->jgc", basis.acc, x).reshape(-1, 3), a,
                               rtol=1e-4, atol=1e-3)


def test_rejects_bad_arguments(scene):
    with pytest.raises(ValueError, match="slots"):
        reconstruct(scene["points"], scene["order"][:, :5], SPEC)
    with pytest.raises(ValueError, match="samples"):
        reconstruct(scene["points"], scene["order"], SPEC, samples=1)
    with pytest.raises(ValueError, match="integer"):
        reconstruct(scene["points"], scene["order"].astype(float), SPEC)
    with pytest.raises(ValueError, match="steps"):
        RefineParams(steps=-1)
