"""Tests of dlojax.learn: the teacher-forced chain loss, the fits, parameter files."""

import math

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
    return start, L.fit_supervised(data.points, data.order, SPEC, start, steps=80,
                                   batch_size=64, learning_rate=0.1, density_weight=1.0)


def test_loss_finite_and_decreases(data, fit_from_off):
    _, res = fit_from_off
    assert res.loss.shape == (80,)
    assert np.all(np.isfinite(res.loss))
    assert np.mean(res.loss[-10:]) < np.mean(res.loss[:10]) - 0.5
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


_step_logits = jax.jit(F.step_logits)


def test_selection_term_is_a_softmax_over_walk_logits(data):
    """Step t's selection NLL equals -log softmax([step_logits..., null_logit]) at the
    target, computed independently through the field's public step_logits."""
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
        g, _ = _step_logits(pts[rows[-h:]], cand, mask, SPEC, p, t)
        target = int(order[t + 1]) if t + 1 < N else pts.shape[0]
        null = F.null_logit(p, N - 1 - t)
        logp = jax.nn.log_softmax(jnp.concatenate([g, null[None]]))[target]
        assert float(sw[t]) == 1.0
        np.testing.assert_allclose(float(sel[t]), -float(logp), rtol=1e-4, atol=1e-5)


def test_check_grads_small_case(data):
    order = data.order[:3]
    with jax.enable_x64(True):
        p = jax.tree_util.tree_map(lambda x: jnp.asarray(x, jnp.float64),
                                   F.default_params(SPEC, noise_std=NOISE))
        pts = jnp.asarray(np.asarray(data.points[:3]), jnp.float64)

        def f(sigma_chol, log_occ, log_out, log_bend):
            q = p._replace(sigma_chol=sigma_chol, log_occlusion=log_occ,
                           log_outlier=log_out, log_bend=log_bend)
            return L.chain_loss(q, pts, order, SPEC)

        check_grads(jax.jit(f), (p.sigma_chol, p.log_occlusion, p.log_outlier, p.log_bend),
                    order=1, modes=("rev",), atol=1e-4, rtol=1e-4)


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


def test_em_stops_by_its_rule(data):
    start = F.default_params(SPEC, noise_std=NOISE)
    res = L.fit_em(data.points[:64], SPEC, start, rounds=6, rtol=0.05, steps=20,
                   batch_size=64)
    assert res.stopped in ("labels unchanged", "relative loss change")
    assert 2 <= len(res.history) < 6
    last = res.history[-1]
    if res.stopped == "labels unchanged":
        assert last["changed"] == 0.0
    else:
        prev = res.history[-2]["loss"]
        assert abs(last["loss"] - prev) <= 0.05 * abs(prev)
    assert all(np.isfinite(h["loss"]) for h in res.history)
    with pytest.raises(ValueError):
        L.fit_em(data.points[:4], SPEC, rounds=0)


def test_bad_input():
    p = F.default_params(SPEC)
    with pytest.raises(ValueError):
        L.fit_supervised(np.zeros((2, 5, 3)), np.zeros((2, N + 1), np.int32), SPEC, p)
    with pytest.raises(ValueError):
        L.fit_supervised(np.zeros((2, 5, 3)), np.full((2, N), 7, np.int32), SPEC, p)
    with pytest.raises(ValueError):
        L.fit_supervised(np.zeros((2, 5)), np.zeros((2, N), np.int32), SPEC, p)


def test_fit_command_writes_params_label_reads(data, tmp_path, capsys):
    from dlojax import fit_cli

    rec = tmp_path / "rec.npz"
    np.savez(rec, points=np.asarray(data.points[:64]), labels=np.asarray(data.labels[:64]))
    np.testing.assert_array_equal(
        fit_cli.order_from_labels(np.asarray(data.labels[:64]), N), np.asarray(data.order[:64]))
    out = tmp_path / "p.npz"
    rc = fit_cli.main([str(rec), "--markers", str(N), "--spacing", str(float(SPEC.spacing)),
                       "--steps", "20", "--batch", "64", "--noise", str(NOISE),
                       "--out", str(out)])
    assert rc == 0
    p, spec, meta = L.load_fit(out)
    assert meta["mode"] == "supervised" and spec.n_markers == N
    assert np.all(np.isfinite(np.asarray(p.sigma_chol)))
    np.savez(rec, points=np.asarray(data.points[:64]))
    rc = fit_cli.main([str(rec), "--markers", str(N), "--spacing", str(float(SPEC.spacing)),
                       "--steps", "20", "--batch", "64", "--rounds", "2", "--noise",
                       str(NOISE), "--out", str(out)])
    assert rc == 0
    _, _, meta = L.load_fit(out)
    assert meta["mode"] == "unsupervised" and 1 <= meta["rounds"] <= 2
    assert fit_cli.main([str(rec), "--markers", str(N), "--spacing", "0.1", "--supervised",
                         "--out", str(out)]) == 2
    assert "needs" in capsys.readouterr().err
