"""Scenario families (dlojax.families) against truths measured independently from the
curves they return: arc length, marker placement, gaps, curvature, loop geometry, run
distances, tool rigidity and distance, and the Observation's row conventions."""

import math

import jax
import numpy as np
import pytest

from dlojax import families as F
from dlojax import sensor, shapes

KEY = jax.random.PRNGKey(11)
B, N = 4, 16


def _interp_markers(curve, s):
    """Independent marker placement: numpy interpolation in the polyline's own length."""
    out = np.empty(s.shape + (3,))
    for b, c in enumerate(curve):
        cum = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(c, axis=0), axis=-1))])
        out[b] = np.stack([np.interp(s[b], cum, c[:, d]) for d in range(3)], -1)
    return out


def _heading(curve):
    """Unwrapped heading (B, P-1) of each segment in the xy plane, radians."""
    d = np.diff(np.asarray(curve, float), axis=1)
    return np.unwrap(np.arctan2(d[..., 1], d[..., 0]), axis=-1)


def _turning(curve):
    """Angle (B, P-2) between consecutive segments, radians."""
    d = np.diff(np.asarray(curve, float), axis=1)
    d /= np.linalg.norm(d, axis=-1, keepdims=True)
    return np.arccos(np.clip(np.sum(d[:, 1:] * d[:, :-1], -1), -1.0, 1.0))


def _runs(mask):
    """(start, stop) index pairs of the True stretches of a 1-D bool array."""
    m = np.concatenate([[False], mask, [False]]).astype(int)
    edges = np.flatnonzero(np.diff(m))
    return list(zip(edges[::2], edges[1::2], strict=True))


@pytest.fixture(scope="module")
def scenes():
    ks = jax.random.split(KEY, 5)
    return {
        "hand": F.hand_placed(ks[0], B, N, n_points=129),
        "hand shared": F.hand_placed(ks[0], B, N, shared=True, n_points=129),
        "stiff": F.stiff(ks[1], B, N),
        "loops": F.loops(ks[2], B, N),
        "serpentine": F.serpentine(ks[3], B, N),
    }


@pytest.mark.parametrize("name", ["hand", "hand shared", "stiff", "loops", "serpentine"])
def test_exact_arc_length_and_markers_at_their_arclengths(scenes, name):
    sc = scenes[name]
    c, s, x = (np.asarray(a, float) for a in (sc.curve, sc.arclengths, sc.markers))
    assert c.shape[0] == B and c.shape[2] == 3 and s.shape == (B, N) and x.shape == (B, N, 3)
    assert np.isfinite(c).all() and np.isfinite(x).all()
    cum = np.asarray(shapes.arclength(sc.curve))
    np.testing.assert_allclose(cum[:, -1], sc.length, rtol=1e-5)
    seg = np.linalg.norm(np.diff(c, axis=1), axis=-1)
    np.testing.assert_allclose(seg, sc.length / (c.shape[1] - 1), rtol=1e-3)
    assert np.all(s[:, 0] == 0) and np.all(np.diff(s, axis=-1) > 0)
    assert np.all(s[:, -1] <= sc.length * (1 + 1e-6))
    np.testing.assert_allclose(x, _interp_markers(c, s), atol=2e-6)
    assert sc.spacing == pytest.approx(1.0 / (N - 1))
    # a chord is never longer than its arc
    chord = np.linalg.norm(np.diff(x, axis=1), axis=-1)
    assert np.all(chord <= np.diff(s, axis=-1) * (1 + 1e-4))


def test_hand_placed_gaps_off_the_nominal_within_range(scenes):
    lo, hi = F.HAND_DEVELOP.gap_error
    for name in ("hand", "hand shared"):
        sc = scenes[name]
        err = np.diff(np.asarray(sc.arclengths, float), axis=-1) / sc.spacing - 1.0
        assert np.all(err >= lo - 1e-5) and np.all(err <= hi + 1e-5)
        assert np.abs(err).max() > 0.1  # the range is used, not just allowed
        assert sc.length == pytest.approx(1.0 + hi)
    per_frame = np.diff(np.asarray(scenes["hand"].arclengths), axis=-1)
    shared = np.diff(np.asarray(scenes["hand shared"].arclengths), axis=-1)
    assert not np.allclose(per_frame[0], per_frame[1])
    np.testing.assert_allclose(shared, np.broadcast_to(shared[0], shared.shape), atol=1e-7)
    exact = F.hand_placed(KEY, B, N, F.CABLE_DEVELOP, n_points=129)
    np.testing.assert_allclose(np.diff(np.asarray(exact.arclengths), axis=-1), exact.spacing,
                               rtol=1e-5)
    assert exact.length == pytest.approx(1.0)


def test_stiff_curvature_concentrated_at_a_few_short_bends(scenes):
    sc, r = scenes["stiff"], F.STIFF_DEVELOP
    c = np.asarray(sc.curve, float)
    ds = sc.length / (c.shape[1] - 1)
    turn = _turning(c)
    d = np.diff(c, axis=1)
    d /= np.linalg.norm(d, axis=-1, keepdims=True)
    counts = []
    for b in range(B):
        bends = _runs(turn[b] > 1e-3)
        counts.append(len(bends))
        assert r.bends[0] <= len(bends) <= r.bends[1]
        for i, j in bends:
            angle = np.arccos(np.clip(d[b, i] @ d[b, j], -1, 1))
            assert r.angle[0] - 0.01 <= angle <= r.angle[1] + 0.01
            assert r.bend_arc[0] - ds <= (j - i) * ds <= r.bend_arc[1] + ds
        straight = np.ones(turn.shape[1], bool)
        for i, j in bends:
            straight[max(i - 1, 0):j + 1] = False
        # straight runs: no curvature beyond float32 rounding, over most of the length
        assert straight.mean() > 0.8 and turn[b, straight].max() < 1e-3
    # in 3D: the bends do not share one plane
    assert max(np.linalg.svd(cb - cb.mean(0), compute_uv=False)[2] for cb in c) > 0.01


def test_loops_radius_advance_and_markers_a_loop(scenes):
    sc, r = scenes["loops"], F.LOOPS_DEVELOP
    b, a = (np.asarray(v, float) for v in F.loop_parameters(jax.random.split(KEY, 5)[2],
                                                            B, N))
    assert np.all((b >= r.radius[0]) & (b <= r.radius[1]))
    assert np.all((a >= r.advance[0]) & (a <= r.advance[1]) & (a < b))
    c = np.asarray(sc.curve, float)
    ds = sc.length / (c.shape[1] - 1)
    phi = _heading(c)
    kappa = np.abs(np.diff(phi, axis=-1)) / ds
    # the trochoid's radius of curvature runs from (b - a)^2 / b to (a + b)^2 / b
    r_min, r_max = 1 / kappa.max(-1), 1 / kappa.min(-1)
    np.testing.assert_allclose(r_min, (b - a) ** 2 / b, rtol=0.03)
    np.testing.assert_allclose(r_max, (a + b) ** 2 / b, rtol=0.03)
    b_m = ((np.sqrt(r_min) + np.sqrt(r_max)) / 2) ** 2
    a_m = np.sqrt(r_max * b_m) - b_m
    np.testing.assert_allclose(b_m, b, rtol=0.03)
    np.testing.assert_allclose(a_m, a, rtol=0.05)
    assert np.all(r_min >= r.min_bend * 0.97)
    # markers a loop: the arc over which the heading turns once, measured on the curve
    s_mid = (np.arange(phi.shape[1]) + 0.5) * ds
    for k in range(B):
        turned = np.abs(phi[k] - phi[k, 0])
        assert turned[-1] > 2 * np.pi
        arc = np.interp(2 * np.pi, turned, s_mid) - s_mid[0]
        np.testing.assert_allclose(arc, float(F.loop_arc(b[k], a[k])), rtol=0.01)
        assert arc / sc.spacing >= r.per_loop[0] * 0.99


def test_loops_lie_on_the_table_and_ride_over_their_crossings(scenes):
    c = np.asarray(scenes["loops"].curve, float)
    d = shapes.CABLE_DIAMETER
    assert c[..., 2].min() > -1e-6 and c[..., 2].max() < 4.5 * d
    ds = 1.0 / (c.shape[1] - 1)
    crossings = 0
    for cb in c[:, ::2]:
        sep = np.abs(np.arange(len(cb))[:, None] - np.arange(len(cb))[None]) * 2 * ds
        plan = np.linalg.norm(cb[:, None, :2] - cb[None, :, :2], axis=-1)
        i, j = np.nonzero((plan < 0.2 * d) & (sep > 0.1))
        crossings += len(i)
        assert np.all(np.abs(cb[i, 2] - cb[j, 2]) > 0.8 * d)
    assert crossings > 0


def test_tight_loops_and_ranges_that_cannot_hold(scenes):
    r = F.TIGHT_LOOPS_DEVELOP
    b, a = F.loop_parameters(KEY, 64, N, r)
    per = np.asarray(F.loop_arc(b, a)) * (N - 1)
    assert np.all(per < 5.0) and np.all(per > 0)
    with pytest.raises(ValueError, match="markers a loop"):
        F.loop_parameters(KEY, 2, 32, r)
    with pytest.raises(ValueError, match="markers a loop"):
        F.loop_parameters(KEY, 2, 8, F.LOOPS_DEVELOP)
    b, a = F.loop_parameters(KEY, 64, 32, F.LOOPS_WIDE)
    # the wide range is drawn past the develop one
    assert np.asarray(b).max() > F.LOOPS_DEVELOP.radius[1]
    assert np.asarray(a).max() > F.LOOPS_DEVELOP.advance[1]


def test_serpentine_runs_parallel_two_radii_apart(scenes):
    sc, r = scenes["serpentine"], F.SERPENTINE_DEVELOP
    c = np.asarray(sc.curve, float)
    assert np.abs(c[..., 2]).max() < 1e-9
    ds = sc.length / (c.shape[1] - 1)
    phi = _heading(c)
    dphi = np.diff(phi, axis=-1)
    for k in range(B):
        runs = [(i, j) for i, j in _runs(np.abs(dphi[k]) < 1e-4) if j - i > 3]
        assert len(runs) >= 4
        turn_r = ds / np.abs(dphi[k][np.abs(dphi[k]) > 1e-4]).max()  # exact inside a turn
        assert r.turn_radius[0] * 0.999 <= turn_r <= r.turn_radius[1] * 1.001
        for (i0, j0), (i1, j1) in zip(runs[:-1], runs[1:], strict=True):
            u0 = c[k, j0] - c[k, i0]
            u0 /= np.linalg.norm(u0)
            u1 = c[k, j1] - c[k, i1]
            u1 /= np.linalg.norm(u1)
            assert u0 @ u1 < -0.99999  # antiparallel
            off = c[k, (i1 + j1) // 2] - c[k, i0]
            dist = abs(off[0] * u0[1] - off[1] * u0[0])
            np.testing.assert_allclose(dist, 2 * turn_r, rtol=0.01)
            turned = phi[k, i1 + 1] - phi[k, j0 - 1]
            np.testing.assert_allclose(abs(turned), np.pi, atol=1e-3)
        for i, j in runs[1:-1]:  # whole runs
            assert r.run[0] - 2 * ds <= (j - i + 1) * ds <= r.run[1] + 2 * ds


def _seg_distance(x, curve):
    p, q = curve[:-1], curve[1:]
    d = q - p
    u = np.clip(np.sum((x[:, None] - p) * d, -1) / np.sum(d * d, -1), 0, 1)
    return np.min(np.linalg.norm(x[:, None] - (p + u[..., None] * d), axis=-1), -1)


@pytest.fixture(scope="module")
def strays():
    sc = F.hand_placed(jax.random.PRNGKey(4), B, N, F.CABLE_DEVELOP, n_points=129)
    obs = sensor.observe(KEY, sc.markers, sensor.TrackerModel(hide_fraction=0.2, n_ghosts=1),
                         curve=sc.curve)
    tool = F.tool_configuration(jax.random.PRNGKey(5))
    out = F.add_tool_strays(jax.random.PRNGKey(6), obs, sc.curve, tool=tool, noise_std=0.0)
    return sc, obs, tool, out


def test_tool_strays_rigid_near_the_cable_and_labelled_minus_one(strays):
    sc, obs, (tool, mask), out = strays
    tool, mask = np.asarray(tool, float), np.asarray(mask)
    r = F.STRAYS_DEVELOP
    assert r.markers[0] <= mask.sum() <= r.markers[1] and mask.shape == (r.markers[1],)
    cfg = tool[mask]
    np.testing.assert_allclose(cfg.mean(0), 0.0, atol=1e-7)
    pair = np.linalg.norm(cfg[:, None] - cfg[None], axis=-1)[np.triu_indices(len(cfg), 1)]
    assert pair.min() > 0.02
    p, lab = np.asarray(out.points, float), np.asarray(out.labels)
    op, olab = np.asarray(obs.points, float), np.asarray(obs.labels)
    for b in range(p.shape[0]):
        fin, ofin = np.isfinite(p[b]).all(-1), np.isfinite(op[b]).all(-1)
        extra = fin & (lab[b] < 0)
        # the tool rows: exactly the original -1 detections plus the tool's markers
        assert extra.sum() == (ofin & (olab[b] < 0)).sum() + mask.sum()
        new = np.array([not np.any(np.all(np.isclose(q, op[b][ofin], atol=0), -1))
                        for q in p[b]]) & fin
        assert new.sum() == mask.sum() and np.all(lab[b][new] == -1)
        x = p[b][new]
        got = np.linalg.norm(x[:, None] - x[None], axis=-1)[np.triu_indices(len(x), 1)]
        np.testing.assert_allclose(np.sort(got), np.sort(pair), atol=2e-6)
        near = _seg_distance(x, np.asarray(sc.curve[b], float)).min()
        assert r.distance[0] - 1e-5 <= near <= r.distance[1] + 1e-5


def test_tool_strays_keep_the_observation_conventions(strays):
    _, obs, (_, mask), out = strays
    m0 = obs.points.shape[1]
    p, lab, order = np.asarray(out.points), np.asarray(out.labels), np.asarray(out.order)
    assert p.shape[1] == m0 + mask.shape[0] and lab.dtype == np.int32
    assert order.dtype == np.int32 and out.visible.dtype == bool
    np.testing.assert_array_equal(out.visible, obs.visible)
    np.testing.assert_array_equal(out.visible, order >= 0)
    op = np.asarray(obs.points)
    for b in range(p.shape[0]):
        vis = order[b] >= 0
        np.testing.assert_array_equal(lab[b, order[b, vis]], np.flatnonzero(vis))
        np.testing.assert_array_equal(p[b, order[b, vis]], op[b, obs.order[b][vis]])
        assert np.all(lab[b][~np.isfinite(p[b]).all(-1)] == -1)
        assert np.sum(lab[b] >= 0) == vis.sum()
    # every row shuffled (tool rows not all at the end), or detections first
    assert not np.all(np.isfinite(p[:, m0:]).all(-1) == mask[None])
    ordered = F.add_tool_strays(jax.random.PRNGKey(6), obs, strays[0].curve, pad_last=True)
    fin = np.isfinite(np.asarray(ordered.points)).all(-1)
    assert np.all(np.diff(fin.astype(int), axis=-1) <= 0)


def test_tool_strays_with_noise_stay_rigid_to_the_noise(strays):
    sc, obs, tool, _ = strays
    out = F.add_tool_strays(jax.random.PRNGKey(7), obs, sc.curve, tool=tool, noise_std=1e-4)
    cfg = np.asarray(tool[0], float)[np.asarray(tool[1])]
    want = np.sort(np.linalg.norm(cfg[:, None] - cfg[None], axis=-1)[np.triu_indices(len(cfg), 1)])
    p, lab = np.asarray(out.points, float), np.asarray(out.labels)
    olab_neg = [set(map(tuple, np.asarray(obs.points[b])[np.asarray(obs.labels[b]) < 0]))
                for b in range(p.shape[0])]
    for b in range(p.shape[0]):
        x = np.array([q for q, lb in zip(p[b], lab[b], strict=True)
                      if lb < 0 and np.isfinite(q).all() and tuple(q) not in olab_neg[b]])
        got = np.sort(np.linalg.norm(x[:, None] - x[None], axis=-1)[np.triu_indices(len(x), 1)])
        np.testing.assert_allclose(got, want, atol=1e-3)
        assert np.abs(got - want).max() > 1e-6  # the noise is there


PAIRS = [(F.HAND_DEVELOP, F.HAND_WIDE), (F.CABLE_DEVELOP, F.CABLE_WIDE),
         (F.STIFF_DEVELOP, F.STIFF_WIDE), (F.LOOPS_DEVELOP, F.LOOPS_WIDE),
         (F.TIGHT_LOOPS_DEVELOP, F.TIGHT_LOOPS_WIDE),
         (F.SERPENTINE_DEVELOP, F.SERPENTINE_WIDE), (F.STRAYS_DEVELOP, F.STRAYS_WIDE)]
FILTERS = {"per_loop"}  # what a range keeps, not what it draws


@pytest.mark.parametrize("dev,wide", PAIRS, ids=lambda r: type(r).__name__)
def test_wide_ranges_contain_and_widen_the_develop_ones(dev, wide):
    assert type(dev) is type(wide)
    for name, d, w in zip(dev._fields, dev, wide, strict=True):
        if isinstance(d, tuple):
            assert w[0] <= d[0] and w[1] >= d[1], name
            if name in FILTERS:
                assert w == d, name
            elif d[0] < d[1]:  # every drawn parameter is drawn wider
                assert w[0] < d[0] or w[1] > d[1], name
        else:  # a lower limit (min_bend): the wide range allows less
            assert name.startswith("min_") and w <= d, name


def test_bad_arguments_raise():
    with pytest.raises(ValueError):
        F.hand_placed(KEY, 2, 1)
    with pytest.raises(ValueError):
        F.stiff(KEY, 2, 8, F.SERPENTINE_DEVELOP)
    with pytest.raises(ValueError):
        F.serpentine(KEY, 2.0, 8)
    with pytest.raises(ValueError):
        F.stiff(KEY, 2, 8, F.StiffRanges(bend_arc=(0.03, 0.01)))
    with pytest.raises(ValueError):
        F.stiff(KEY, 2, 8, F.StiffRanges(bends=(2, 30), bend_arc=(0.01, 0.05)))
    assert math.isinf(F.LOOPS_DEVELOP.per_loop[1])


def test_a_family_runs_under_an_outer_jit_with_a_traced_key(scenes):
    markers = jax.jit(lambda k: F.serpentine(k, B, N).markers)(jax.random.split(KEY, 5)[3])
    np.testing.assert_allclose(markers, scenes["serpentine"].markers, atol=1e-6)
