"""Tests of dlojax.learn: the teacher-forced chain loss, the fits, parameter files."""

import math
import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.test_util import check_grads

from dlojax import field as F
from dlojax import learn as L
from dlojax import sensor, shapes
from dlojax.spec import DLOSpec

N = 8
SPEC = DLOSpec(N, 1.0 / (N - 1))
NOISE = 1e-3


def _arcs(key, b):
    k1, k2 = jax.random.split(key)
    curv = jax.random.uniform(k1, (b,), minval=-4.0, maxval=4.0)
    return shapes.apply_rigid(*shapes.random_rigid(k2, b), shapes.arc(curv))


@pytest.fixture(scope="module")
def data():
    """Arcs (the PCC model holds exactly: residuals are the sensor noise only), with
    hidden markers and ghosts."""
    curve = _arcs(jax.random.PRNGKey(0), 128)
    mk = shapes.markers_on(curve, SPEC.arclengths)
    model = sensor.TrackerModel(noise_std=NOISE, hide_fraction=0.1, n_ghosts=1)
    return sensor.observe(jax.random.PRNGKey(1), mk, model)


@pytest.fixture(scope="module")
def fit_from_off(data):
    start = L.scale_params(F.default_params(SPEC, noise_std=NOISE), 5.0)
    return start, L.fit_supervised(data.points, data.order, SPEC, start, density_weight=1.0)


@pytest.fixture(scope="module")
def selection_fits(data):
    """The selection NLL from 5x off in both directions (the labeling's fit)."""
    default = F.default_params(SPEC, noise_std=NOISE)
    return {f: L.fit_supervised(data.points, data.order, SPEC, L.scale_params(default, f))
            for f in (5.0, 0.2)}


def test_newton_converges_monotonically(fit_from_off):
    _, res = fit_from_off
    assert res.stopped == "converged", res.stopped
    assert 2 <= res.iterations < 50
    assert np.all(np.isfinite(res.loss))
    # Backtracking keeps every accepted iterate below the previous one.
    assert np.all(np.diff(res.loss) <= 1e-6 * np.abs(res.loss[:-1]) + 1e-7)
    assert res.loss[-1] < res.loss[0] - 0.5
    assert np.isfinite(res.final_loss)
    assert res.params.sigma_chol.dtype == jnp.float32


def test_fit_moves_noise_towards_truth(data, fit_from_off):
    start, res = fit_from_off
    s0 = L.noise_from_params(start, SPEC)
    s1 = L.fitted_noise(res.params, data.points, data.order, SPEC)
    assert s0 > 4 * NOISE
    assert abs(s1 / NOISE - 1) < 0.1, s1
    # Positivity by construction: every penalty stays positive, Sigma positive-definite.
    assert np.all(np.linalg.eigvalsh(np.asarray(F.covariance(res.params))) > 0)
    assert float(F.slack(res.params)) > 0


def test_fit_ends_at_a_stationary_point_from_either_start(data, selection_fits):
    """Both starts end at a minimum: there the gradient of the objective (chain NLL +
    prior / steps, recomputed through the public functions) vanishes against its size at
    the start. They agree on Sigma's radial entry; since the kink reading entered the
    loss they need not agree on the rest (the narrow start ends with a far thinner tail,
    a second minimum of the objective, which the kink reading and the tail share)."""
    a, b = selection_fits[5.0], selection_fits[0.2]
    assert a.stopped == b.stopped == "converged"
    va, vb = np.asarray(L._to_vec(a.params)), np.asarray(L._to_vec(b.params))
    assert abs(va[0] - vb[0]) < 0.05, (va, vb)
    prior = L.default_prior(SPEC)
    n_steps = float(np.sum(np.asarray(data.order) >= 0))

    def objective(p):
        return (L.chain_loss(p, data.points, data.order, SPEC, density_weight=0.0,
                             same_skip=True) + L.log_prior(p, prior) / n_steps)

    grad = jax.jit(jax.grad(objective))
    for f, res in ((5.0, a), (0.2, b)):
        start = L.scale_params(F.default_params(SPEC, noise_std=NOISE), f)._replace(
            log_slack=res.params.log_slack)
        g0 = np.asarray(L._to_vec(grad(start)))
        g1 = np.asarray(L._to_vec(grad(res.params)))
        assert np.linalg.norm(g1) < 1e-2 * np.linalg.norm(g0), (f, g0, g1)


def test_prior_decides_where_the_data_do_not(data):
    """A dominating prior returns its centre; one frame cannot move the fit far from it;
    log_prior is zero at the centre and quadratic around it."""
    prior = L.default_prior(SPEC)
    start = L.scale_params(F.default_params(SPEC), 3.0)
    res = L.fit_supervised(data.points, data.order, SPEC, start, prior=prior,
                           prior_weight=1e6)
    np.testing.assert_allclose(np.asarray(L._to_vec(res.params)), np.asarray(prior.center),
                               atol=1e-2)
    p0 = F.default_params(SPEC)
    assert float(L.log_prior(p0, prior)) == pytest.approx(0.0, abs=1e-10)
    p1 = p0._replace(log_bend=p0.log_bend + 2.0)
    assert float(L.log_prior(p1, prior)) == pytest.approx(0.5 * 4.0, rel=1e-5)


def test_newton_step_is_exact_on_a_quadratic_and_descends_on_saddles():
    rng = np.random.default_rng(0)
    a = rng.normal(size=(6, 6))
    h = a @ a.T + 0.1 * np.eye(6)
    x_star = rng.normal(size=6)
    g = h @ (np.zeros(6) - x_star)
    np.testing.assert_allclose(L._newton_step(g, h, max_step=1e9), x_star, rtol=1e-8)
    h2 = np.diag([1.0, -2.0, 0.5, 3.0, 1e-14, 2.0])
    g2 = rng.normal(size=6)
    s = L._newton_step(g2, h2, max_step=0.3)
    assert float(g2 @ s) < 0
    assert np.linalg.norm(s) <= 0.3 + 1e-12


def test_consistent_frames():
    nan = np.nan
    pts = np.zeros((3, 4, 3))
    pts[2, 3] = nan
    order = np.array([[0, 1, 2],      # full chain, one detection left over (a ghost)
                      [0, -1, 1],     # a slot empty and two detections unexplained
                      [0, -1, 1]])    # a slot empty, every detection on the chain
    np.testing.assert_array_equal(
        np.asarray(L.consistent_frames(jnp.asarray(pts), jnp.asarray(order))),
        [True, False, False])
    pts[2, 2] = nan
    np.testing.assert_array_equal(
        np.asarray(L.consistent_frames(jnp.asarray(pts), jnp.asarray(order))),
        [True, False, True])


def test_adam_variant_still_runs(data):
    start = L.scale_params(F.default_params(SPEC, noise_std=NOISE), 5.0)
    res = L.fit_supervised(data.points, data.order, SPEC, start, method="adam", steps=40,
                           batch_size=64, learning_rate=0.1, density_weight=1.0)
    assert res.loss.shape == (40,) and np.all(np.isfinite(res.loss))
    assert np.mean(res.loss[-5:]) < np.mean(res.loss[:5])


_step_logits = jax.jit(F.step_logits)


def _with_kink(g, pts, rows, mask, p, slot):
    """Walk logits ``g`` with each candidate also read as a kink at the current marker
    (the loss's mixture of the two readings), from the field's public kink_gain."""
    if len(rows) < 2:
        return np.asarray(g)
    arcl = np.asarray(SPEC.arclengths)
    gap = arcl[slot + 1] - arcl[slot] if slot < N - 1 else 0.0
    rho = jnp.linalg.norm(jnp.nan_to_num(pts) - pts[rows[-1]], axis=-1)
    gk, _ = F.kink_gain(rho, jnp.float32(gap), mask, p)
    return np.logaddexp(np.asarray(g, np.float64), np.asarray(gk, np.float64))


def _with_turn(g, k, pts, rows, p, slot):
    """Circle-rule logits ``g`` (skips ``k``) less the turn prior's cost, where the walk
    reads it (three chain points, no skip before), from the field's public turn_cos and
    turn_cost."""
    if len(rows) < 3:
        return g
    arcl = np.asarray(SPEC.arclengths)
    a, b, c = (pts[r] for r in rows[-3:])
    u1 = (c - b) / jnp.linalg.norm(c - b)
    d = jnp.nan_to_num(pts) - c
    arc = jnp.asarray(arcl[np.minimum(slot + np.asarray(k), N - 1)] - arcl[slot])
    cos_psi = F.turn_cos(d, jnp.linalg.norm(d, axis=-1), u1, F.circle_tangent(a, b, c), arc,
                         jnp.float32(arcl[slot] - arcl[slot - 1]))
    return g - F.turn_cost(cos_psi, p)


def test_selection_term_is_a_softmax_over_walk_logits(data):
    """Step t's selection NLL equals -log softmax([step_logits..., null_logit]) at the
    target, computed independently through the field's public step_logits (each
    candidate's smooth reading, less the turn prior's cost, and its kink reading as a
    mixture)."""
    p = F.default_params(SPEC)
    b = int(np.argmax(np.sum(np.asarray(data.order) >= 0, 1) == N))  # a frame, no hidden
    pts, order = data.points[b], data.order[b]
    sel, sw, _, _ = jax.jit(L.frame_loss_terms)(pts, order, SPEC, p)
    valid = np.all(np.isfinite(np.asarray(pts)), -1)
    cand = jnp.nan_to_num(pts)
    for t in (0, 1, 3, 4, N - 1):
        rows = np.asarray(order[: t + 1])
        h = min(t + 1, 3)
        mask = jnp.asarray(valid & ~np.isin(np.arange(pts.shape[0]), rows))
        g, k = _step_logits(pts[rows[-h:]], cand, mask, SPEC, p, t)
        g = _with_kink(_with_turn(g, k, pts, rows, p, t), pts, rows, mask, p, t)
        target = int(order[t + 1]) if t + 1 < N else pts.shape[0]
        null = F.null_logit(p, N - 1 - t)
        logp = jax.nn.log_softmax(jnp.concatenate([jnp.asarray(g), null[None]]))[target]
        assert float(sw[t]) == 1.0
        np.testing.assert_allclose(float(sel[t]), -float(logp), rtol=1e-4, atol=1e-5)


def test_selection_after_a_skip_uses_the_walks_cone_rule(data):
    """Right after a step over a hidden marker the walk judges the next candidate by the
    cone of the last chord; the selection term must score that step the same way."""
    p = F.default_params(SPEC)
    arcl = np.asarray(SPEC.arclengths)
    order_np = np.asarray(data.order)
    found = 0
    for b in range(order_np.shape[0]):
        slots = np.flatnonzero(order_np[b] >= 0)
        rows = order_np[b][slots]
        ts = [t for t in range(2, len(slots) - 1) if slots[t] - slots[t - 1] > 1]
        if not ts:
            continue
        t = ts[0]
        pts = data.points[b]
        sel, sw, _, _ = jax.jit(L.frame_loss_terms)(pts, data.order[b], SPEC, p)
        valid = np.all(np.isfinite(np.asarray(pts)), -1)
        rel = slots - slots[0]
        mask = jnp.asarray(valid & ~np.isin(np.arange(pts.shape[0]), rows[: t + 1]))
        prev_arcs = jnp.asarray([arcl[rel[t - 1]] - arcl[rel[t - 2]],
                                 arcl[rel[t]] - arcl[rel[t - 1]]])
        g, _ = _step_logits(pts[rows[t - 2:t + 1]], jnp.nan_to_num(pts), mask, SPEC, p,
                            int(rel[t]), prev_arcs)
        g = _with_kink(g, pts, rows[: t + 1], mask, p, int(rel[t]))
        null = F.null_logit(p, N - 1 - int(rel[t]))
        logp = jax.nn.log_softmax(jnp.concatenate([jnp.asarray(g), null[None]]))[
            int(rows[t + 1])]
        assert float(sw[t]) == 1.0
        np.testing.assert_allclose(float(sel[t]), -float(logp), rtol=1e-4, atol=1e-5)
        found += 1
        if found == 2:
            break
    assert found == 2


def test_check_grads_small_case(data):
    order = data.order[:3]
    with jax.enable_x64(True):
        p = jax.tree_util.tree_map(lambda x: jnp.asarray(x, jnp.float64),
                                   F.default_params(SPEC, noise_std=NOISE))
        pts = jnp.asarray(np.asarray(data.points[:3]), jnp.float64)

        def f(sigma_chol, log_occ, log_out, log_bend, log_kink):
            q = p._replace(sigma_chol=sigma_chol, log_occlusion=log_occ,
                           log_outlier=log_out, log_bend=log_bend, log_kink=log_kink)
            return L.chain_loss(q, pts, order, SPEC)

        # a kink penalty low enough that some candidates take the kink reading, so that
        # its gradient is not zero
        args = (p.sigma_chol, p.log_occlusion, p.log_outlier, p.log_bend,
                jnp.asarray(np.log(0.05), jnp.float64))
        assert float(jax.grad(f, argnums=4)(*args)) != 0.0
        check_grads(jax.jit(f), args, order=1, modes=("rev",), atol=1e-4, rtol=1e-4)


def test_degenerate_inputs_have_finite_gradients():
    """A straight cable (theta = 0 everywhere, collinear circle tangents), hidden markers
    (ends included), coincident detections and an all-empty frame."""
    line = np.zeros((N, 3))
    line[:, 0] = np.arange(N) * float(SPEC.spacing)
    m = N + 2
    pts = np.full((4, m, 3), np.nan)
    order = np.full((4, N), -1, np.int32)
    pts[0, :N] = line
    order[0] = np.arange(N)
    hid = [0, 3, 4, N - 1]
    keep = [k for k in range(N) if k not in hid]
    pts[1, : len(keep)] = line[keep]
    order[1, keep] = np.arange(len(keep))
    pts[2, :N] = line
    pts[2, N] = line[2]  # a ghost exactly on a marker
    order[2] = np.arange(N)
    # frame 3: nothing seen
    p = F.default_params(SPEC)
    loss, g = jax.jit(jax.value_and_grad(L.chain_loss))(
        p, jnp.asarray(pts, jnp.float32), jnp.asarray(order), SPEC)
    for leaf in jax.tree_util.tree_leaves(g):
        assert np.all(np.isfinite(np.asarray(leaf)))
    assert np.isfinite(float(loss))


def test_save_load_round_trip(tmp_path):
    p = L.scale_params(F.default_params(SPEC), 1.7)._replace(
        sigma_chol=jnp.array([-4.0, 0.25, -2.0], jnp.float32))
    path = tmp_path / "params.npz"
    L.save_params(path, p, SPEC, meta={"frames": 12})
    q = L.load_params(path)
    for a, b in zip(p, q, strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    q2, spec, meta = L.load_fit(path)
    assert spec.n_markers == N and math.isclose(float(spec.spacing), float(SPEC.spacing))
    assert meta == {"frames": 12}
    bad = tmp_path / "bad.npz"
    np.savez(bad, points=np.zeros((1, 3, 3)))
    with pytest.raises(ValueError):
        L.load_params(bad)
    # a version-2 file (before the kink reading) reads with the default kink penalty; a
    # version-3 file without it is broken
    with np.load(path) as z:
        old = {k: z[k] for k in z.files if k != "param_log_kink"}
    np.savez(tmp_path / "v2.npz", **{**old, "version": np.array(2)})
    q = L.load_params(tmp_path / "v2.npz")
    assert float(q.log_kink) == float(F.default_params().log_kink)
    assert float(q.log_bend) == pytest.approx(float(p.log_bend))
    np.savez(tmp_path / "v3.npz", **old)
    with pytest.raises(ValueError, match="log_kink"):
        L.load_params(tmp_path / "v3.npz")


def test_em_stops_by_its_rule(data):
    from dlojax.labeling import LabelOptions

    start = F.default_params(SPEC, noise_std=NOISE)
    # the rule that ends the rounds is under test, not the wide search (the walk labels)
    res = L.fit_em(data.points, SPEC, start, rounds=6, rtol=0.05,
                   label_kwargs=dict(options=LabelOptions(wide_beam=0)))
    assert res.stopped in ("labels unchanged", "labels cycle", "relative loss change")
    assert 2 <= len(res.history) < 6
    last = res.history[-1]
    if res.stopped == "labels unchanged":
        assert last["changed"] == 0.0
    elif res.stopped == "labels cycle":  # the orders of two rounds back, found again
        assert len(res.history) >= 3 and last["stopped"] == "skipped"
        assert last["changed"] == res.history[-2]["changed"] > 0.0
    else:
        prev = res.history[-2]["loss"]
        assert abs(last["loss"] - prev) <= 0.05 * abs(prev)
    assert all(np.isfinite(h["loss"]) for h in res.history)
    # Every M-step runs to convergence, on the frames the labeling could label.
    assert all(h["stopped"] in ("converged", "no decrease", "skipped") for h in res.history)
    assert all(0 < h["used"] <= h["ok"] for h in res.history)
    with pytest.raises(ValueError):
        L.fit_em(data.points[:4], SPEC, rounds=0)
    with pytest.raises(ValueError):
        L.fit_em(data.points[:4], SPEC, refit="all")


def test_em_from_far_off_recovers_the_labels(data):
    """From parameters 5x too wide or too narrow, hard EM on the points alone relabels
    the frames as well as the parameters fitted to the true labels do."""
    from dlojax import metrics
    from dlojax.labeling import LabelOptions, label

    pts = data.points
    truth = data.labels
    start = L.scale_params(F.default_params(SPEC, noise_std=NOISE), 5.0)
    anchor = _arcs(jax.random.PRNGKey(0), 128)[:, 0]  # the data's slot-0 ends
    sup = L.fit_supervised(pts, data.order, SPEC, start)
    # EM's rounds, not the wide search, are under test: the walk alone labels (the wide
    # search's compile for the off parameters' many frames in doubt doubled the test)
    kw = dict(anchor=anchor, options=LabelOptions(wide_beam=0))

    def acc(p):
        lab = label(pts, SPEC, p, **kw)
        return float(jnp.mean(metrics.label_accuracy(lab.labels, truth).frame_marker_fraction))

    a_sup = acc(sup.params)
    assert a_sup > 0.9, a_sup
    for factor in (5.0, 0.2):
        off = L.scale_params(F.default_params(SPEC, noise_std=NOISE), factor)
        a_off = acc(off)
        # The default refits the labelings whose spans match the spacing.
        # (every parameter fitted: the penalties and tail are off by the factor too)
        em = L.fit_em(pts, SPEC, off, rounds=4, hold=(), label_kwargs=kw)
        assert em.history[0]["stopped"] == "converged"
        assert all(0 < h["used"] <= h["ok"] for h in em.history)
        fitted = [h["params"] for h in em.history if "params" in h]
        assert np.allclose(np.asarray(fitted[-1].sigma_chol), np.asarray(em.params.sigma_chol))
        # On these arcs (ghosts and hidden bursts, no side-by-side parts) the wrong
        # labelings of the narrow start keep the spacing and the span test keeps them:
        # EM ends as when refitting every labelled frame, no worse than it started.
        a_em = acc(em.params)
        assert a_em >= a_off, (factor, a_off, a_em)
        # On these frames (a ghost in most) the consistency filter keeps the labelings
        # that do not trade a marker for a ghost, and EM reaches the supervised fit.
        em_c = L.fit_em(pts, SPEC, off, rounds=4, refit="consistent", hold=(),
                        label_kwargs=kw)
        a_c = acc(em_c.params)
        assert a_c >= a_sup - 0.03, (factor, a_off, a_c, a_sup)


def test_em_reads_the_gaps_of_a_taped_cable():
    """Markers taped up to 12 % off the nominal spacing (the same in every frame): hard EM
    on the points alone, given the nominal spacing, returns each gap's arc length to 1 %,
    and the default field labels at least as well with them as with the nominal spacing;
    with ``gaps=False`` the spec stays nominal."""
    from dlojax import metrics
    from dlojax.labeling import label

    rng = np.random.default_rng(5)
    gaps = float(SPEC.spacing) * (1.0 + rng.uniform(-0.12, 0.12, N - 1))
    taped = DLOSpec(N, gaps)
    curve = _arcs(jax.random.PRNGKey(0), 128)
    mk = shapes.markers_on(curve, taped.arclengths)
    model = sensor.TrackerModel(noise_std=NOISE, hide_fraction=0.1, n_ghosts=1)
    obs = sensor.observe(jax.random.PRNGKey(1), mk, model)
    anchor = curve[:, 0]
    em = L.fit_em(obs.points, SPEC, rounds=3, label_kwargs=dict(anchor=anchor))
    np.testing.assert_allclose(np.asarray(em.spec.gaps), gaps, rtol=0.01)
    assert all("spec" in h for h in em.history if "params" in h)

    def acc(spec, p):
        lab = label(obs.points, spec, p, anchor=anchor)
        return float(jnp.mean(metrics.label_accuracy(lab.labels, obs.labels).frame_exact))

    default = F.default_params(SPEC, noise_std=NOISE)
    # within two frames of the 128: which few the nominal spacing happens to label right
    # is chance (with the turn prior it labels 121, the true gaps 119)
    assert acc(em.spec, default) >= acc(SPEC, default) - 2.0 / 128
    # the fitted field with its gaps labels no worse than the nominal start; the tail
    # and the penalties are held where they started (EM_HOLD)
    assert acc(em.spec, em.params) >= acc(SPEC, default)
    for leaf in ("log_tail", "tail_logit", "log_occlusion", "log_outlier"):
        assert float(getattr(em.params, leaf)) == float(getattr(default, leaf)), leaf
    assert float(em.params.log_bend) != float(default.log_bend)  # the rest is fitted
    fixed = L.fit_em(obs.points, SPEC, rounds=1, gaps=False, label_kwargs=dict(anchor=anchor))
    np.testing.assert_array_equal(np.asarray(fixed.spec.gaps), np.asarray(SPEC.gaps))


def test_span_consistent_rejects_the_walks_wrong_labelings_on_loops():
    """On looped cables (side-by-side parts closer than a spacing) the labelings the walk
    gets wrong, checked against the true order, do not reconstruct a cable of the known
    spacing; the right ones do."""
    from dlojax.labeling import LabelOptions, label

    n = 16
    spec = DLOSpec(n, 1.0 / (n - 1))
    curve = shapes.loops(jax.random.PRNGKey(3), 32, spacing=float(spec.mean_spacing))
    obs = sensor.observe(jax.random.PRNGKey(4), shapes.markers_on(curve, spec.arclengths),
                         sensor.TrackerModel())
    # the circle's tangent rule and the greedy walk alone, which get enough of these
    # frames wrong to test with (a wide search of 4 chains from each start, or the
    # default, labels one more frame right, a labeling the span test rejects: 12 of 13
    # kept)
    lab = label(obs.points, spec, F.default_params(spec), anchor=curve[:, 0],
                options=LabelOptions(tangent="circle", wide_beam=0))
    order = jnp.where(lab.labelled[:, None], lab.order, -1)
    right = np.asarray(jnp.all(order == obs.order, axis=1))
    assert 0.1 < right.mean() < 0.9, right.mean()  # both kinds occur on these frames
    keep = np.asarray(L.span_consistent(obs.points, order, spec))
    assert keep[right].mean() >= 0.95, keep[right].mean()
    assert keep[~right].mean() <= 0.25, keep[~right].mean()
    # A chain broken off early (the rest hidden) is consistent: the spline fills the
    # hidden slots at their arc lengths. The true chain with two rows swapped is not.
    short = np.asarray(obs.order).copy()
    short[:, n // 2:] = -1
    swapped = np.asarray(obs.order).copy()
    swapped[:, [3, 9]] = swapped[:, [9, 3]]
    assert np.all(np.asarray(L.span_consistent(obs.points, short, spec))[right])
    assert np.mean(np.asarray(L.span_consistent(obs.points, swapped, spec))) <= 0.1


def test_bad_input():
    p = F.default_params(SPEC)
    with pytest.raises(ValueError):
        L.fit_supervised(np.zeros((2, 5, 3)), np.zeros((2, N + 1), np.int32), SPEC, p)
    with pytest.raises(ValueError):
        L.fit_supervised(np.zeros((2, 5, 3)), np.full((2, N), 7, np.int32), SPEC, p)
    with pytest.raises(ValueError):
        L.fit_supervised(np.zeros((2, 5)), np.zeros((2, N), np.int32), SPEC, p)
    ok = (np.zeros((2, 5, 3)), np.zeros((2, N), np.int32), SPEC, p)
    with pytest.raises(ValueError):
        L.fit_supervised(*ok, method="lbfgs")
    with pytest.raises(ValueError):
        L.fit_supervised(*ok, prior_weight=-1.0)


def test_fit_command_writes_params_label_reads(data, tmp_path, capsys):
    from dlojax import cli
    from dlojax.cli import fit as fit_cli

    rec = tmp_path / "rec.npz"
    np.savez(rec, points=np.asarray(data.points), labels=np.asarray(data.labels))
    np.testing.assert_array_equal(
        fit_cli.order_from_labels(np.asarray(data.labels), N), np.asarray(data.order))
    out = tmp_path / "p.npz"
    rc = cli.main(["fit", str(rec), "--markers", str(N), "--spacing",
                   str(float(SPEC.spacing)), "--steps", "20", "--noise", str(NOISE),
                   "--out", str(out)])
    assert rc == 0
    p, spec, meta = L.load_fit(out)
    assert meta["mode"] == "supervised" and spec.n_markers == N and meta["hold"] == []
    assert meta["stopped"] in ("converged", "no decrease", "max iterations")
    assert np.all(np.isfinite(np.asarray(p.sigma_chol)))
    # ``dlojax label --params`` reads the file and labels as the library does with it.
    from dlojax.labeling import label

    est = tmp_path / "est.npz"
    few = tmp_path / "few.npz"
    np.savez(few, points=np.asarray(data.points[:8]))
    assert cli.main(["label", str(few), "--markers", str(N), "--spacing",
                     str(float(SPEC.spacing)), "--no-refine", "--no-progress", "--params",
                     str(out), "--out", str(est)]) == 0
    with np.load(est) as z:
        got = z["labels"]
    # the file's spec: the gaps the fit read from the recording (here its noise only)
    np.testing.assert_allclose(np.asarray(spec.gaps), np.asarray(SPEC.gaps), rtol=0.01)
    np.testing.assert_array_equal(got, np.asarray(label(data.points[:8], spec, p).labels))
    np.savez(rec, points=np.asarray(data.points))
    rc = cli.main(["fit", str(rec), "--markers", str(N), "--spacing",
                   str(float(SPEC.spacing)), "--steps", "20", "--rounds", "2", "--noise",
                   str(NOISE), "--out", str(out)])
    assert rc == 0
    _, _, meta = L.load_fit(out)
    assert meta["mode"] == "unsupervised" and 1 <= meta["rounds"] <= 2
    assert meta["hold"] == list(L.EM_HOLD)  # hard EM's default; the supervised fit's none
    assert fit_cli.HOLD_NAMES == tuple(L.HOLD_GROUPS) and fit_cli.EM_HOLD_NAMES == L.EM_HOLD
    assert cli.main(["fit", str(rec), "--markers", str(N), "--spacing",
                     str(float(SPEC.spacing)), "--hold", "tail,noise", "--out", str(out)]) == 1
    assert "--hold takes" in capsys.readouterr().err
    assert cli.main(["fit", str(rec), "--markers", str(N), "--spacing", "0.1", "--supervised",
                     "--out", str(out)]) == 1
    assert "needs" in capsys.readouterr().err


def _same_fit(a, b):
    """Two parameter files hold the same fit (parameters and gaps) to rounding."""
    pa, sa, _ = L.load_fit(a)
    pb, sb, _ = L.load_fit(b)
    for name in F.FieldParams._fields:
        np.testing.assert_allclose(np.asarray(getattr(pa, name)), np.asarray(getattr(pb, name)),
                                   rtol=1e-3, atol=1e-5, err_msg=name)
    np.testing.assert_allclose(np.asarray(sa.gaps), np.asarray(sb.gaps), rtol=1e-5)


def _csv_mm(data, tmp_path):
    """The recording as a CSV in millimetres, as read back (T, M', 3) metres, and the
    labels of its rows: a CSV holds the detections only, in their order, so empty rows go
    and the rows after them move up. An .npz of the read-back points is the same
    recording in metres, with the same rows (and shapes: one compilation for both)."""
    from dlojax import io

    pts, lab = np.asarray(data.points, np.float64), np.asarray(data.labels)
    csv = tmp_path / "rec.csv"
    io.write_points(csv, pts, units="mm")
    back = io.read_points(csv, units="mm").chunk(0, pts.shape[0])
    keep = ~np.all(np.isnan(pts), axis=-1)
    csv_lab = np.full(back.shape[:2], -1, np.int32)
    for t in range(pts.shape[0]):
        k = int(keep[t].sum())
        csv_lab[t, :k] = lab[t, keep[t]]
        np.testing.assert_allclose(back[t, :k], pts[t, keep[t]], rtol=1e-12)
    return csv, back, csv_lab


def test_fit_reads_a_csv_in_mm_as_the_npz_in_metres(data, tmp_path):
    # `dlojax fit` reads its input as every command does: a CSV in mm with --units mm
    # (spacing and noise in mm too) and its truth from --truth fit what the .npz in
    # metres, carrying its own labels, fits
    from dlojax import cli

    csv, back, csv_lab = _csv_mm(data, tmp_path)
    npz, truth = tmp_path / "rec.npz", tmp_path / "truth.npz"
    np.savez(npz, points=back, labels=csv_lab)
    np.savez(truth, labels=csv_lab)
    out_m, out_mm = tmp_path / "m.npz", tmp_path / "mm.npz"
    common = ["--markers", str(N), "--steps", "20"]
    assert cli.main(["fit", str(npz), *common, "--spacing", str(float(SPEC.spacing)),
                     "--noise", str(NOISE), "--out", str(out_m)]) == 0
    assert cli.main(["fit", str(csv), *common, "--truth", str(truth), "--units", "mm",
                     "--spacing", str(float(SPEC.spacing) * 1e3), "--noise",
                     str(NOISE * 1e3), "--out", str(out_mm)]) == 0
    assert L.load_fit(out_m)[2]["mode"] == L.load_fit(out_mm)[2]["mode"] == "supervised"
    _same_fit(out_m, out_mm)


def test_fit_on_a_csv_without_truth_runs_hard_em(data, tmp_path):
    # no truth: hard EM, with the anchor track in the recording's unit as for `label`
    from dlojax import cli

    csv, back, csv_lab = _csv_mm(data, tmp_path)
    t = np.arange(back.shape[0])
    anchor = back[t, np.argmin(np.where(csv_lab >= 0, csv_lab, N), axis=1)]  # lowest slot seen
    npz, out_m, out_mm = tmp_path / "rec.npz", tmp_path / "m.npz", tmp_path / "mm.npz"
    np.savez(npz, points=back)
    np.save(tmp_path / "a_m.npy", anchor)
    np.save(tmp_path / "a_mm.npy", anchor * 1e3)
    common = ["--markers", str(N), "--steps", "20", "--rounds", "1"]
    assert cli.main(["fit", str(npz), *common, "--spacing", str(float(SPEC.spacing)),
                     "--noise", str(NOISE), "--anchor-track", str(tmp_path / "a_m.npy"),
                     "--out", str(out_m)]) == 0
    assert cli.main(["fit", str(csv), *common, "--units", "mm",
                     "--spacing", str(float(SPEC.spacing) * 1e3), "--noise", str(NOISE * 1e3),
                     "--anchor-track", str(tmp_path / "a_mm.npy"), "--out", str(out_mm)]) == 0
    _, _, meta = L.load_fit(out_mm)
    assert meta["mode"] == "unsupervised" and meta["rounds"] == 1
    _same_fit(out_m, out_mm)


def test_fit_reports_object_arrays_in_one_line(tmp_path, capsys):
    # numpy's "allow_pickle" message names neither the file nor the array: fit says which
    from dlojax import cli

    good = np.zeros((3, 4, 3))
    cases = {"points.npz": dict(points=np.array([[1.0, "a"]], dtype=object)),
             "labels.npz": dict(points=good, labels=np.array([None] * 3, dtype=object))}
    for name, arrays in cases.items():
        np.savez(tmp_path / name, **arrays)
    np.savez(tmp_path / "good.npz", points=good)
    np.savez(tmp_path / "truth.npz", labels=np.zeros((3, 4), int),
             meta=np.array({"by": "hand"}, dtype=object))
    runs = [[str(tmp_path / "points.npz")], [str(tmp_path / "labels.npz")],
            [str(tmp_path / "good.npz"), "--truth", str(tmp_path / "truth.npz")]]
    for run in runs:
        argv = [*run, "--markers", "4", "--spacing", "0.1", "--out", str(tmp_path / "p.npz")]
        rc, err = cli.main(["fit", *argv]), capsys.readouterr().err
        assert rc == 1, err
        assert err.startswith("dlojax fit: error: ") and err.count("\n") == 1, err
        assert "pickle" not in err and "Python objects" in err, err
        assert os.path.basename(run[-1]) in err, err
    assert not (tmp_path / "p.npz").exists()



@pytest.mark.parametrize("method", ["newton", "adam"])
def test_a_fit_holds_what_it_is_told_to(data, method):
    """``hold`` keeps the named groups' leaves exactly where they started, whichever the
    method, and fits the rest; an unknown name is an error."""
    start = L.scale_params(F.default_params(SPEC, noise_std=NOISE), 2.0)
    res = L.fit_supervised(data.points[:32], data.order[:32], SPEC, start, method=method,
                           steps=5 if method == "newton" else 20, hold=("tail", "bend"))
    for leaf in ("log_tail", "tail_logit", "log_bend"):
        assert float(getattr(res.params, leaf)) == float(getattr(start, leaf)), leaf
    assert not np.allclose(np.asarray(res.params.sigma_chol), np.asarray(start.sigma_chol))
    with pytest.raises(ValueError, match="hold"):
        L.fit_supervised(data.points[:4], data.order[:4], SPEC, hold=("noise",))
