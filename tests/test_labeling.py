"""Labeling on analytic and random cables; every case of one shape shares a compile."""

import _synth as S
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dlojax.baselines import label_naive, label_none
from dlojax.labeling import LabelOptions, label, trace_count
from dlojax.spec import DLOSpec, FrameStatus

N = 8
M = 11
SPACING = 1.0 / (N - 1)
SPEC = DLOSpec(N, SPACING)


def _cases():
    rng = np.random.default_rng(7)
    shapes = {
        "line": S.line(N, SPACING),
        "arc": S.arc(N, SPACING, 4.0),
        "helix": S.helix(N, SPACING, 0.15, 0.3),
    }
    for i in range(6):
        shapes[f"smooth{i}"] = S.smooth(rng, N)
    cases = {}
    for name, mk in shapes.items():
        cases[name] = (S.observe(rng, mk, m_rows=M), mk)
    mk = S.smooth(rng, N)
    cases["hidden_ends"] = (S.observe(rng, mk, m_rows=M, hide=(0, 4, 7)), mk)
    mk = S.arc(N, SPACING, 3.0)
    cases["hidden_pair"] = (S.observe(rng, mk, m_rows=M, hide=(3, 4)), mk)
    mk = S.smooth(rng, N)
    off = np.array([0.0, 0.0, 0.04])
    g = [mk[2] + off, (mk[5] + mk[6]) / 2 + np.array([0.03, -0.02, 0.0])]
    cases["outliers"] = (S.observe(rng, mk, m_rows=M, ghosts=g), mk)
    mk = S.helix(N, SPACING, 0.2, 0.2)
    cases["outlier_hidden"] = (S.observe(rng, mk, m_rows=M, hide=(7,), ghosts=g[:1]), mk)
    return cases


@pytest.fixture(scope="module")
def batch():
    cases = _cases()
    names = list(cases)
    pts = np.stack([cases[k][0][0] for k in names])
    labels = np.stack([cases[k][0][1] for k in names])
    anchors = np.stack([cases[k][1][0] for k in names])
    res = label(pts, SPEC, anchor=anchors)
    return names, pts, labels, anchors, res


def test_exact_on_analytic_and_random_curves(batch):
    names, _, labels, _, res = batch
    got = np.asarray(res.labels)
    assert res.labels.dtype == jnp.int32 and res.order.shape == (len(names), N)
    for i, name in enumerate(names):
        assert res.ok[i], name
        np.testing.assert_array_equal(got[i], labels[i], err_msg=name)
    # order and labels are inverse of each other
    o = np.asarray(res.order)
    for i in range(len(names)):
        for slot, row in enumerate(o[i]):
            if row >= 0:
                assert got[i, row] == slot


def test_permutation_and_rigid_motion_change_nothing(batch):
    names, pts, labels, anchors, res = batch
    rng = np.random.default_rng(3)
    perm = rng.permutation(M)
    r2 = label(pts[:, perm], SPEC, anchor=anchors)
    np.testing.assert_array_equal(np.asarray(r2.labels), np.asarray(res.labels)[:, perm])
    R = S.random_rotation(rng)
    t = np.array([0.3, -1.0, 2.0])
    r3 = label(pts @ R.T + t, SPEC, anchor=anchors @ R.T + t)
    np.testing.assert_array_equal(np.asarray(r3.labels), np.asarray(res.labels))
    np.testing.assert_allclose(np.asarray(r3.score), np.asarray(res.score), atol=1e-2)


def test_no_recompilation_on_same_shape(batch):
    _, pts, _, anchors, _ = batch
    n0 = trace_count()
    label(pts[::-1], SPEC, anchor=anchors[::-1])
    assert trace_count() == n0


def test_single_frame_matches_batch_row(batch):
    names, pts, _, anchors, res = batch
    i = names.index("outliers")
    one = label(pts[i], SPEC, anchor=anchors[i])
    assert one.labels.shape == (1, M)
    np.testing.assert_array_equal(one.labels[0], res.labels[i])
    np.testing.assert_allclose(one.score[0], res.score[i], rtol=1e-5)


def test_bad_frames_flagged_without_disturbing_others(batch):
    names, pts, _, anchors, res = batch
    bad = pts[:4].copy()
    bad[0] = np.nan  # empty frame
    bad[1, :] = np.nan
    bad[1, 0] = pts[1, 0] if np.all(np.isfinite(pts[1, 0])) else pts[1, 1]  # one detection
    bad[2, np.where(np.isfinite(bad[2, :, 0]))[0][0], 1] = np.inf  # a non-finite value
    r = label(np.concatenate([bad, pts[4:]]), SPEC, anchor=anchors)
    st = np.asarray(r.status)
    assert st[0] == FrameStatus.TOO_FEW and st[2] == FrameStatus.NON_FINITE
    assert not np.any(np.asarray(r.ok)[[0, 2]])
    assert np.all(np.asarray(r.labels)[[0, 2]] == -1)
    assert np.all(np.asarray(r.order)[[0, 2]] == -1)
    np.testing.assert_array_equal(np.asarray(r.labels)[3:], np.asarray(res.labels)[3:])
    # One detection: the anchor places it (where, test_labeling_anchor checks); without
    # an anchor nothing says where on the cable it is.
    lone = np.where(np.isfinite(bad[1, :, 0]))[0]
    assert st[1] == FrameStatus.OK and len(lone) == 1
    assert np.sum(np.asarray(r.labels)[1] >= 0) == 1 and np.asarray(r.labels)[1, lone[0]] >= 0
    # (B = 1 without an anchor: the no-anchor test's compile)
    assert label(bad[1], SPEC).status[0] == FrameStatus.TOO_FEW


def test_no_anchor_rule_slot0_nearer_origin(batch):
    names, pts, labels, anchors, _ = batch
    i = names.index("line")
    r = label(pts[i], SPEC)
    o = np.asarray(r.order[0])
    assert np.linalg.norm(pts[i][o[0]]) < np.linalg.norm(pts[i][o[-1]])
    # the line starts at the origin, so this is also the true orientation
    np.testing.assert_array_equal(r.labels[0], labels[i])


def test_beam_and_tangent_modes_on_line():
    rng = np.random.default_rng(5)
    pts, lab, _ = S.observe(rng, S.arc(N, SPACING, 2.0), m_rows=M)
    for kw in (dict(beam=1, tangent="reflect"), dict(beam=2, tangent="chord"),
               dict(beam=1, n_starts=3)):
        r = label(pts, SPEC, anchor=np.zeros(3), options=LabelOptions(**kw))
        np.testing.assert_array_equal(r.labels[0], lab, err_msg=str(kw))


def test_a_beam_keeps_the_chain_through_a_short_and_a_long_gap():
    """A straight cable of 16 whose gaps 6 and 7 are 18 % short and long (hand-placed
    markers): the chain that reads the two as one step over a hidden slot, and leaves the
    marker between them out, is ahead at every depth until the true chain's last step
    (one occlusion against a short and a long chord). Beam pruning that weighs what the
    slots left can still gain keeps the true chain; every marker is labelled at once."""
    n = 16
    spec = DLOSpec(n, 1.0 / (n - 1))
    gaps = np.ones(n - 1)
    gaps[6], gaps[7] = 0.82, 1.18
    s = np.concatenate([[0.0], np.cumsum(gaps)]) / (n - 1)
    rng = np.random.default_rng(11)
    perm = rng.permutation(n)
    pts = np.stack([s, 0 * s, 0 * s], 1)[perm] + rng.normal(0, 2.5e-4, (n, 3))
    for kw in (dict(beam=8, wide_beam=0), dict(beam=4, wide_beam=0), {}):
        r = label(pts, spec, anchor=np.zeros(3), options=LabelOptions(**kw))
        np.testing.assert_array_equal(r.labels[0], perm, err_msg=str(kw))
        assert int(r.status[0]) == FrameStatus.OK


def test_input_validation():
    with pytest.raises(ValueError, match="shape"):
        label(np.zeros((4, 2)), SPEC)
    with pytest.raises(ValueError, match="shape"):
        label(np.zeros((2, 3, 4, 3)), SPEC)
    with pytest.raises(ValueError, match="anchor"):
        label(np.zeros((2, 4, 3)), SPEC, anchor=np.zeros((3, 3)))
    with pytest.raises(ValueError, match="DLOSpec"):
        label(np.zeros((4, 3)), 8)
    with pytest.raises(ValueError, match="float"):
        label(np.zeros((4, 3), bool), SPEC)
    with pytest.raises(ValueError, match="tangent"):
        label(np.zeros((4, 3)), SPEC, options=LabelOptions(tangent="spline"))
    with pytest.raises(ValueError, match="beam"):
        label(np.zeros((4, 3)), SPEC, options=LabelOptions(beam=0))
    with pytest.raises(ValueError, match="max_skip"):
        label(np.zeros((4, 3)), SPEC, options=LabelOptions(max_skip=0))


def test_a_burst_longer_than_any_fixed_skip_is_bridged():
    """Nine markers hidden in a row (slots 6-14 of 20): the default walk takes the step
    over them, on a planar arc and a helix, as the numpy reference does; a walk limited
    to steps of 8 slots cannot, and labels the far part wrong or not at all."""
    from dlojax.testing.reference import label_reference

    n, m = 20, 22
    spec = DLOSpec(n, 1.0 / (n - 1))
    rng = np.random.default_rng(11)
    hide = tuple(range(6, 15))
    cables = (S.arc(n, spec.spacing, 2.5), S.helix(n, spec.spacing, 0.2, 0.4))
    frames = [S.observe(rng, mk, m_rows=m, hide=hide) for mk in cables]
    pts = np.stack([f[0] for f in frames])
    truth = np.stack([f[1] for f in frames])
    anchors = np.stack([mk[0] for mk in cables])
    res = label(pts, spec, anchor=anchors)
    np.testing.assert_array_equal(np.asarray(res.labels), truth)
    ref = label_reference(pts, spec, anchor=anchors)
    np.testing.assert_array_equal(ref.labels, truth)
    short = label(pts, spec, anchor=anchors, options=LabelOptions(max_skip=8))
    assert not np.any(np.all(np.asarray(short.labels) == truth, axis=1))


def test_the_last_skip_is_judged_over_the_free_slots_after_the_chain():
    """A hanging cable with slots 2-4 of 8 hidden (a frame of the accuracy table's
    hidden-marker scenario, rounded to 0.1 mm). The walk's step over the burst, from the
    slot-1 side, rounds to 3 slots and puts the last three markers at slots 4-6. With slot
    7 free, the skip is judged again at 3 and 4 slots (the field's covariance grows with
    the arcs), 4 wins, and the markers go to slots 5-7, as the numpy reference puts them.
    A chain with no free slot after it or with a merge on it is kept as it is, and no
    step grows past max_skip."""
    from dlojax.field import default_params
    from dlojax.cli.fit import order_from_labels
    from dlojax.labeling import last_skip
    from dlojax.testing.reference import label_reference

    seen = 1e-3 * np.array([[-0.3, -0.1, -0.2], [-33.8, 42.6, -127.3],
                            [-45.9, 227.5, 193.3], [-35.6, 116.4, 281.7],
                            [-33.8, -19.7, 315.4]])  # slots 0, 1, 5, 6, 7
    rows = np.array([6, 2, 9, 0, 4])
    pts = np.full((M, 3), np.nan)
    pts[rows] = seen
    truth = np.full(M, -1)
    truth[rows] = [0, 1, 5, 6, 7]
    anchor = np.zeros(3)
    res = label(pts, SPEC, anchor=anchor)
    np.testing.assert_array_equal(np.asarray(res.labels)[0], truth)
    np.testing.assert_array_equal(label_reference(pts, SPEC, anchor=anchor).labels[0], truth)
    # the skip of 4 is not allowed
    short = label(pts, SPEC, anchor=anchor, options=LabelOptions(max_skip=3))
    np.testing.assert_array_equal(np.asarray(short.labels)[0][rows], [0, 1, 4, 5, 6])
    np.testing.assert_array_equal(
        label_reference(pts, SPEC, anchor=anchor,
                        options=LabelOptions(max_skip=3)).labels[0][rows], [0, 1, 4, 5, 6])

    params = default_params(SPEC)
    clean = jnp.asarray(np.where(np.isfinite(pts), pts, 0.0))
    walked = np.full(N, -1)
    walked[[0, 1, 4, 5, 6]] = rows  # the walk's reading
    order, gain = last_skip(clean, jnp.asarray(walked), 5, SPEC.arclengths, params,
                            "circle", N - 1)
    np.testing.assert_array_equal(np.asarray(order), order_from_labels(truth[None], N)[0])
    assert float(gain) > 0.0
    # a merge on the chain (6 points walked, 5 seen): kept
    order, gain = last_skip(clean, jnp.asarray(walked), 6, SPEC.arclengths, params,
                            "circle", N - 1)
    np.testing.assert_array_equal(np.asarray(order), walked)
    assert float(gain) == 0.0
    # a step may not grow past max_skip (the walk's 3 slots here): kept
    order, gain = last_skip(clean, jnp.asarray(walked), 5, SPEC.arclengths, params,
                            "circle", 3)
    np.testing.assert_array_equal(np.asarray(order), walked)
    # no free slot after the chain: kept
    full = order_from_labels(truth[None], N)[0]
    order, gain = last_skip(clean, jnp.asarray(full), 5, SPEC.arclengths, params,
                            "circle", N - 1)
    np.testing.assert_array_equal(np.asarray(order), full)
    assert float(gain) == 0.0


def test_baselines_same_api(batch):
    names, pts, labels, anchors, _ = batch
    i = names.index("line")
    r = label_naive(pts, SPEC, anchor=anchors)
    assert r.labels.shape == (len(names), M) and r.order.shape == (len(names), N)
    np.testing.assert_array_equal(r.labels[i], labels[i])
    # naive labelling has no skips: a hidden interior pair breaks it
    j = names.index("hidden_pair")
    assert not np.array_equal(np.asarray(r.labels[j]), labels[j])
    r0 = label_none(pts, SPEC)
    rows = np.where(np.isfinite(pts[0, :, 0]))[0][:N]
    np.testing.assert_array_equal(np.asarray(r0.order[0])[: len(rows)], rows)


def test_fast_arccos_matches_numpy():
    from dlojax.labeling import fast_arccos

    x = np.linspace(-1.0, 1.0, 20001).astype(np.float32)  # compared at the same inputs
    got = np.asarray(fast_arccos(jnp.asarray(x)), np.float64)
    np.testing.assert_allclose(got, np.arccos(x.astype(np.float64)), atol=1e-6)


def test_uneven_spacing_and_spacing_given_per_gap():
    # Markers at uneven arc lengths on a circle arc (curvature 3 /m), a skip inside.
    rng = np.random.default_rng(9)
    gaps = np.array([0.10, 0.16, 0.12, 0.20, 0.14, 0.11, 0.17])
    s = np.concatenate([[0.0], np.cumsum(gaps)])
    mk = np.stack([np.sin(3.0 * s) / 3.0, (1.0 - np.cos(3.0 * s)) / 3.0, 0 * s], -1)
    pts, lab, _ = S.observe(rng, mk, m_rows=M, hide=(3,))
    uneven = label(pts, DLOSpec(N, gaps), anchor=mk[0])
    np.testing.assert_array_equal(uneven.labels[0], lab)
    # An even spacing given per gap takes the table path of the walk; the scalar one
    # computes k spacings directly: the same labeling and score.
    pts, lab, _ = S.observe(rng, S.arc(N, SPACING, 3.0), m_rows=M, hide=(2, 3))
    a = label(pts, SPEC, anchor=np.zeros(3))
    b = label(pts, DLOSpec(N, np.full(N - 1, SPACING)), anchor=np.zeros(3))
    np.testing.assert_array_equal(a.labels, b.labels)
    np.testing.assert_array_equal(a.labels[0], lab)
    np.testing.assert_allclose(a.score, b.score, rtol=1e-5)


def test_end_scores_find_the_ends_and_match_every_pair():
    from dlojax.labeling import END_NEIGHBOURS, end_scores
    from dlojax.labeling.starts import ISOLATED

    line = np.stack([np.arange(20.0), np.zeros(20), np.zeros(20)], -1)
    es = np.asarray(end_scores(jnp.asarray(line), jnp.ones(20, bool), 1.0))
    np.testing.assert_allclose(es[[0, -1]], 1.0)  # no opposite pair at an end
    np.testing.assert_allclose(es[1:-1], -1.0, atol=1e-6)
    # a detection with no other in its ring ranks below the ends, above the interior
    far = np.concatenate([line, [[5.0, 7.0, 0.0]]])
    es = np.asarray(end_scores(jnp.asarray(far), jnp.ones(21, bool), 1.0))
    assert es[-1] == ISOLATED and -1.0 < ISOLATED < 1.0
    # a cloud whose rings (0.3-1.3 spacings) hold at most END_NEIGHBOURS detections:
    # pairing the nearest of each ring is pairing all of it
    pts = np.random.default_rng(5).uniform(0.0, 2.5, size=(16, 3))
    valid = np.ones(16, bool)
    valid[3] = False
    d = pts[None] - pts[:, None]
    rho = np.linalg.norm(d, axis=-1)
    ring = valid[None] & valid[:, None] & (rho > 0.3) & (rho < 1.3)
    assert ring.sum(1).max() <= END_NEIGHBOURS < 15
    u = d / np.where(rho > 0, rho, 1.0)[..., None]
    want = np.array([min([u[i, j] @ u[i, k] for j in np.flatnonzero(ring[i])
                          for k in np.flatnonzero(ring[i])], default=ISOLATED)
                     for i in range(16)])
    got = np.asarray(end_scores(jnp.asarray(pts, jnp.float32), jnp.asarray(valid), 1.0))
    np.testing.assert_allclose(got[valid], want[valid], atol=1e-5)
    assert np.isneginf(got[3])


def test_tied_ends_start_the_same_walks_whatever_the_rows_order():
    """Markers in pairs, a hidden one between (slots 2, 5, 8, ... hidden): each of the
    12 detections has one neighbour in its ring, so all 12 score exactly 1, more than
    the 8 starts. The starts are the farthest from the detections' centroid (the cable's
    two ends among them), the same detections in any order of the rows, and after a
    rigid motion; a frame's empty rows start nothing."""
    from dlojax.labeling import DEFAULT_STARTS, end_scores
    from dlojax.labeling.starts import ranked_starts

    n = 17
    slots = np.array([s for s in range(n) if s % 3 != 2])
    line = np.stack([0.1 * slots, 0.02 * np.sin(slots), np.zeros(slots.size)], -1)
    valid = np.ones(slots.size, bool)

    def started(pts):
        es = end_scores(jnp.asarray(pts, jnp.float32), jnp.asarray(valid), 0.1)
        assert np.sum(np.asarray(es) == 1.0) > DEFAULT_STARTS  # the tie this is about
        rows = ranked_starts(es, jnp.asarray(pts, jnp.float32), jnp.asarray(valid),
                             DEFAULT_STARTS)
        return np.asarray(rows)

    base = set(slots[started(line)])
    assert {0, n - 1} <= base  # the cable's ends, farthest from the centroid
    rng = np.random.default_rng(3)
    for _ in range(3):
        perm = rng.permutation(slots.size)  # new row j holds old row perm[j]
        assert set(slots[perm][started(line[perm])]) == base
    q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    assert set(slots[started(line @ q.T + np.array([0.3, -1.0, 2.0]))]) == base
    # empty rows (sanitized to the origin, not valid) rank last
    padded = np.concatenate([line, np.zeros((4, 3))])
    v2 = np.concatenate([valid, np.zeros(4, bool)])
    es = end_scores(jnp.asarray(padded, jnp.float32), jnp.asarray(v2), 0.1)
    rows = np.asarray(ranked_starts(es, jnp.asarray(padded, jnp.float32), jnp.asarray(v2),
                                    slots.size + 2))
    assert set(rows[-2:]) <= set(range(slots.size, slots.size + 4))


def test_walk_state_unpacks_what_was_packed_and_written():
    from dlojax.labeling.carry import WalkState, pack, unpack, write

    k, m, n = 3, 7, 5
    rng = np.random.default_rng(0)
    shapes = {"tan": (k, 3), "point": (k, 3), "chord_dir": (k, 3), "head": (k, 4),
              "visited": (k, m), "order": (k, n)}
    ints = ("cur", "prev", "prev2", "npts", "slot", "head", "order")
    bools = ("alive", "skipped", "visited")
    state = WalkState(**{
        f: (jnp.asarray(rng.integers(-1, m, shapes.get(f, (k,))), jnp.int32) if f in ints
            else jnp.asarray(rng.random(shapes.get(f, (k,))) < 0.5) if f in bools
            else jnp.asarray(rng.normal(size=shapes.get(f, (k,))), jnp.float32))
        for f in WalkState._fields})
    back = unpack(pack(state), n)
    for f in WalkState._fields:
        assert getattr(back, f).dtype == getattr(state, f).dtype, f
        np.testing.assert_array_equal(getattr(back, f), getattr(state, f), err_msg=f)
    # a write changes the columns it names, where it hits, and no others
    hit = jnp.array([True, False, True])
    new = unpack(write(pack(state), {"tan": (jnp.ones((k, 3)), hit)},
                       {"slot": (jnp.full((k,), 4), None)},
                       (("order", jnp.array([0, 1, 4]), 9, hit, n),), n), n)
    np.testing.assert_array_equal(new.tan, np.where(hit[:, None], 1.0, state.tan))
    np.testing.assert_array_equal(new.slot, 4)
    order = np.array(state.order)
    order[0, 0], order[2, 4] = 9, 9
    np.testing.assert_array_equal(new.order, order)
    for f in set(WalkState._fields) - {"tan", "slot", "order"}:
        np.testing.assert_array_equal(getattr(new, f), getattr(state, f), err_msg=f)


def test_a_new_tie_margin_compiles_nothing_and_a_traced_one_agrees(batch):
    _, pts, _, anchors, _ = batch
    label(pts, SPEC, anchor=anchors, tie_margin=0.0)
    n0 = trace_count()
    loose = label(pts, SPEC, anchor=anchors, tie_margin=1e3)
    assert trace_count() == n0
    strict = label(pts, SPEC, anchor=anchors, tie_margin=0.0)
    # with every chain within the margin the least bending wins, not the likeliest
    assert np.any(np.asarray(loose.score) < np.asarray(strict.score) - 1e-3)
    f = jax.jit(lambda t: label(pts, SPEC, anchor=anchors, tie_margin=t).labels)
    for t, want in ((0.0, strict), (1e3, loose)):
        np.testing.assert_array_equal(np.asarray(f(jnp.float32(t))), np.asarray(want.labels))
    for bad in (-1.0, float("nan"), "one", [1.0, 2.0], True):
        with pytest.raises(ValueError, match="tie_margin"):
            label(pts, SPEC, tie_margin=bad)
