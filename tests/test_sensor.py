"""The tracker model: noise level, occlusion bursts, ghosts, merges, label conventions."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dlojax import shapes
from dlojax.sensor import TrackerModel, n_rows_of, observe

KEY = jax.random.PRNGKey(11)
EVERYTHING = TrackerModel(hide_fraction=0.2, n_ghosts=3, exact_ghosts=True,
                          merge_fraction=0.3, n_rows=24)


def _helices(b, n, n_points=65):
    r = jnp.linspace(0.05, 0.2, b)
    c = shapes.helix(r, 0.1, length=1.0, n_points=n_points)
    return c, shapes.markers_on(c, jnp.linspace(0.0, 1.0, n))


@pytest.fixture(scope="module")
def cable16():
    return _helices(200, 16)


def _np(obs):
    return jax.tree.map(np.asarray, obs)


def _check_conventions(obs, n):
    b = np.arange(obs.points.shape[0])[:, None]
    lab, order, vis = obs.labels, obs.order, obs.visible
    np.testing.assert_array_equal(vis, order >= 0)
    rows_of = lab[b, np.where(vis, order, 0)]
    np.testing.assert_array_equal(rows_of[vis], np.broadcast_to(np.arange(n), vis.shape)[vis])
    assert ((lab >= -1) & (lab < n)).all()
    np.testing.assert_array_equal((lab >= 0).sum(1), vis.sum(1))  # each slot at most once
    assert np.isfinite(obs.points[lab >= 0]).all()
    assert obs.labels.dtype == np.int32 and obs.order.dtype == np.int32
    assert obs.visible.dtype == bool


def test_noise_has_the_requested_std(cable16):
    _, x = cable16
    sigma = 0.5e-3
    obs = _np(observe(KEY, x, TrackerModel(noise_std=sigma)))
    _check_conventions(obs, 16)
    assert obs.visible.all()
    b = np.arange(x.shape[0])[:, None]
    err = (obs.points[b, obs.order] - np.asarray(x)).reshape(-1)
    n = err.size
    # sample std of n Gaussian values has relative standard error 1 / sqrt(2 n)
    assert abs(err.std() / sigma - 1) < 5 / np.sqrt(2 * n)
    assert abs(err.mean()) < 5 * sigma / np.sqrt(n)


def test_occlusion_fraction_and_bursts(cable16):
    _, x = cable16
    h, burst = 0.3, 3.0
    obs = _np(observe(KEY, x, TrackerModel(hide_fraction=h, burst_length=burst)))
    _check_conventions(obs, 16)
    hidden = ~obs.visible
    n = hidden.size
    # runs make neighbours correlated: inflate the binomial error by ~ 2 burst
    assert abs(hidden.mean() - h) < 5 * np.sqrt(h * (1 - h) * 2 * burst / n)
    # Burst structure, free of truncation at the ends: a hidden slot's successor is hidden
    # with probability 1 - 1/burst (geometric runs of mean burst), a visible slot's with
    # h / (burst (1 - h)).
    prev, nxt = hidden[:, :-1].reshape(-1), hidden[:, 1:].reshape(-1)
    for cond, p in ((prev, 1 - 1 / burst), (~prev, h / (burst * (1 - h)))):
        assert abs(nxt[cond].mean() - p) < 5 * np.sqrt(p * (1 - p) / cond.sum())
    # the ends are hidden as often as any slot
    for end in (0, -1):
        assert abs(hidden[:, end].mean() - h) < 5 * np.sqrt(h * (1 - h) / hidden.shape[0])
    none = _np(observe(KEY, x, TrackerModel(hide_fraction=0.0)))
    assert none.visible.all()


def _dist_to_polyline(p, poly):
    a, b = poly[:-1], poly[1:]
    ab = b - a
    u = np.clip(np.einsum("pk,sk->ps", p, ab) - np.einsum("sk,sk->s", a, ab)[None], 0, None)
    u = np.minimum(u / np.einsum("sk,sk->s", ab, ab)[None], 1.0)
    q = a[None] + u[..., None] * ab[None]
    return np.linalg.norm(p[:, None] - q, axis=-1).min(1)


def test_ghosts_lie_within_radius_of_the_cable(cable16):
    c, x = cable16
    radius = 0.02
    model = EVERYTHING._replace(hide_fraction=0.0, merge_fraction=0.0, exact_ghosts=False,
                                ghost_radius=radius)
    obs = _np(observe(KEY, x, model, curve=c))
    _check_conventions(obs, 16)
    ghost = (obs.labels == -1) & np.isfinite(obs.points[..., 0])
    counts = ghost.sum(1)
    assert set(counts) == {0, 1, 2, 3}  # uniform in 0..G
    assert abs(counts.mean() - 1.5) < 5 * np.sqrt(1.25 / counts.size)
    cn = np.asarray(c)
    for bi in range(0, 200, 10):
        d = _dist_to_polyline(obs.points[bi][ghost[bi]], cn[bi])
        assert (d <= radius + 1e-6).all()


def test_merge_takes_the_closest_rays_and_hides_both(cable16):
    _, x = cable16
    n = 16
    cam = (0.3, -0.2, 1.5)
    obs = _np(observe(KEY, x, TrackerModel(noise_std=0.0, merge_fraction=1.0, camera=cam)))
    _check_conventions(obs, n)
    assert obs.points.shape[1] == n + 0 + 2  # the default M = N + n_ghosts + 2
    xn = np.asarray(x)
    assert (obs.visible.sum(1) == n - 2).all()
    for bi in range(xn.shape[0]):
        rays = xn[bi] - np.array(cam)
        rays /= np.linalg.norm(rays, axis=1, keepdims=True)
        ang = np.arccos(np.clip(rays @ rays.T, -1, 1)) + 9 * np.eye(n)
        i, j = np.flatnonzero(~obs.visible[bi])
        assert ang[i, j] <= ang.min() + 1e-5  # the pair closest in angle (up to rounding)
        rows = np.flatnonzero((obs.labels[bi] == -1) & np.isfinite(obs.points[bi, :, 0]))
        assert len(rows) == 1
        np.testing.assert_allclose(obs.points[bi, rows[0]], 0.5 * (xn[bi, i] + xn[bi, j]),
                                   atol=1e-7)
    half = _np(observe(KEY, x, TrackerModel(merge_fraction=0.5)))
    rate = (half.visible.sum(1) == n - 2).mean()
    assert abs(rate - 0.5) < 5 * np.sqrt(0.25 / x.shape[0])


def test_everything_at_once_keeps_the_conventions(cable16):
    c, x = cable16
    model = EVERYTHING
    obs = _np(observe(KEY, x, model, curve=c))
    assert obs.points.shape == (200, 24, 3) and obs.order.shape == (200, 16)
    _check_conventions(obs, 16)
    n_ghosts = ((obs.labels == -1) & np.isfinite(obs.points[..., 0])).sum(1)
    assert ((n_ghosts == 3) | (n_ghosts == 4)).all()  # exactly 3 ghosts, maybe 1 merge
    b = np.arange(200)[:, None]
    err = obs.points[b, np.maximum(obs.order, 0)] - np.asarray(x)
    assert np.abs(err[obs.visible]).max() < 8 * model.noise_std
    # shuffled: the slot order is not the row order, and empty rows are spread
    assert (obs.order[obs.visible.all(1)] != np.arange(16)).any()
    empty = np.isnan(obs.points[..., 0])
    assert empty[:, 0].any()
    last = _np(observe(KEY, x, model._replace(pad_last=True), curve=c))
    _check_conventions(last, 16)
    empty = np.isnan(last.points[..., 0])
    np.testing.assert_array_equal(np.sort(empty, axis=1), empty)  # NaN rows at the end


def test_seeded_batched_and_small_batches(cable16):
    c, x = cable16
    m = EVERYTHING
    a, b = observe(KEY, x, m, curve=c), observe(KEY, x, m, curve=c)
    np.testing.assert_array_equal(a.points, b.points)
    other = observe(jax.random.PRNGKey(12), x, m, curve=c)
    assert not np.array_equal(np.asarray(a.labels), np.asarray(other.labels))
    one = jax.jit(lambda k, y, z: observe(k, y, m, curve=z))(KEY, x[:1], c[:1])
    assert one.points.shape == (1, n_rows_of(m, 16), 3)
    assert one.labels.shape == (1, 24) and one.order.shape == (1, 16)


@pytest.mark.parametrize(
    "model, match",
    [
        (TrackerModel(hide_fraction=0.8, burst_length=2.0), "hide_fraction"),
        (TrackerModel(burst_length=0.5), "burst_length"),
        (TrackerModel(n_ghosts=3, n_rows=18), "n_rows"),
        (TrackerModel(merge_fraction=1.5), "merge_fraction"),
        (TrackerModel(noise_std=-1.0), "noise_std"),
    ],
)
def test_bad_models_raise(model, match):
    with pytest.raises(ValueError, match=match):
        observe(KEY, jnp.zeros((2, 16, 3)), model)


def test_bad_markers_raise():
    with pytest.raises(ValueError, match="markers"):
        observe(KEY, jnp.zeros((16, 3)))
