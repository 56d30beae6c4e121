"""Tracking over time (dlojax.tracking, dlojax.association): against truth on moving
cables, invariances, a wrong start corrected, chunks, gradients, a brute-force lattice."""

import itertools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dlojax import association as A
from dlojax import field as F
from dlojax import shapes
from dlojax.spec import DLOSpec
from dlojax.tracking import (TrackOptions, initial_state, start_state, track,
                             track_log_likelihood)

N, SPACING, T, M = 6, 0.1, 24, 8
SPEC = DLOSpec(N, SPACING)


def _moving(seed, t=T, hide=()):
    """A planar arc turning and sliding slowly (a few mm a frame), rows shuffled each
    frame, two empty rows; ``hide``: (frame, slot) pairs hidden. Returns points (T, M, 3),
    true labels (T, M), anchor (T, 3)."""
    rng = np.random.default_rng(seed)
    base = np.asarray(shapes.markers_on(shapes.arc(2.0, length=0.5), SPEC.arclengths))[0]
    pts = np.full((t, M, 3), np.nan, np.float32)
    lab = np.full((t, M), -1, np.int32)
    anchor = np.zeros((t, 3), np.float32)
    for f in range(t):
        a = 0.01 * f
        rot = np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])
        x = base @ rot.T + np.array([0.003 * f, 0.001 * f, 0.0])
        anchor[f] = x[0]
        x = x + rng.normal(0, 2e-4, x.shape)
        rows = rng.permutation(M)[:N]
        for k in range(N):
            if (f, k) not in hide:
                pts[f, rows[k]] = x[k]
                lab[f, rows[k]] = k
    return pts, lab, anchor


@pytest.fixture(scope="module")
def clean():
    return _moving(0)


def test_a_moving_cable_is_tracked_exactly(clean):
    pts, lab, anchor = clean
    tr = track(pts, SPEC, anchor=anchor)
    np.testing.assert_array_equal(np.asarray(tr.labeling.labels), lab)
    assert np.all(np.asarray(tr.labeling.ok))
    fresh = np.asarray(tr.fresh)
    assert fresh[0] and fresh[1:].sum() <= T // 4  # carried, not relabelled
    assert tr.labeling.order.shape == (T, N) and tr.positions.shape == (T, N, 3)


def test_hidden_markers_are_tracked_and_found_again():
    hide = {(f, 3) for f in range(5, 12)} | {(f, 5) for f in range(8, 10)}
    pts, lab, anchor = _moving(1, hide=hide)
    tr = track(pts, SPEC, anchor=anchor)
    np.testing.assert_array_equal(np.asarray(tr.labeling.labels), lab)
    # a hidden slot's position is carried along with its neighbours
    truth = np.asarray(shapes.markers_on(shapes.arc(2.0, length=0.5), SPEC.arclengths))[0]
    a = 0.01 * 8
    rot = np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])
    want = truth[3] @ rot.T + np.array([0.003 * 8, 0.001 * 8, 0.0])
    assert np.linalg.norm(np.asarray(tr.positions)[8, 3] - want) < 0.01


def test_row_order_does_not_matter(clean):
    pts, lab, anchor = clean
    rng = np.random.default_rng(3)
    perm = np.stack([rng.permutation(M) for _ in range(T)])
    a = track(pts, SPEC, anchor=anchor).labeling.labels
    b = track(np.take_along_axis(pts, perm[..., None], 1), SPEC, anchor=anchor).labeling.labels
    np.testing.assert_array_equal(np.take_along_axis(np.asarray(a), perm, 1), np.asarray(b))


def test_a_wrong_start_is_corrected(clean):
    pts, lab, anchor = clean
    true_order = np.argmax(lab[0][None, :] == np.arange(N)[:, None], 1)
    # shifted by a slot, the first marker left out and the last slot hidden: a chain
    # that passes every check
    wrong = np.concatenate([true_order[1:], [-1]])
    st = start_state(pts[0], wrong, SPEC)
    opts = TrackOptions(refresh=8)
    tr = track(pts[1:], SPEC, state=st, options=opts)  # no anchor: nothing else to go by
    exact = np.all(np.asarray(tr.labeling.labels) == lab[1:], -1)
    # corrected within two keyframes at most (here the first frame's check already finds
    # the marker its chain leaves out)
    assert np.all(exact[2 * 8 - 1:]), exact


def test_chunks_give_the_labels_of_one_call(clean):
    pts, _, anchor = clean
    whole = track(pts, SPEC, anchor=anchor)
    first = track(pts[:10], SPEC, anchor=anchor[:10])
    second = track(pts[10:], SPEC, anchor=anchor[10:], state=first.state)
    got = np.concatenate([np.asarray(first.labeling.labels),
                          np.asarray(second.labeling.labels)])
    np.testing.assert_array_equal(got, np.asarray(whole.labeling.labels))


def test_many_recordings_are_each_one_recording():
    recs = [_moving(s) for s in (4, 5)]
    pts = np.stack([r[0] for r in recs])
    anchor = np.stack([r[2] for r in recs])
    both = track(pts, SPEC, anchor=anchor)
    assert both.labeling.labels.shape == (2, T, M)
    for i, (p, lab, a) in enumerate(recs):
        one = track(p, SPEC, anchor=a)
        np.testing.assert_array_equal(np.asarray(both.labeling.labels)[i],
                                      np.asarray(one.labeling.labels))
        np.testing.assert_array_equal(np.asarray(one.labeling.labels), lab)


def test_bad_input_is_refused(clean):
    pts, _, anchor = clean
    with pytest.raises(ValueError, match="points must have shape"):
        track(pts[0], SPEC)
    with pytest.raises(ValueError, match="anchor must have shape"):
        track(pts, SPEC, anchor=anchor[:5])
    with pytest.raises(ValueError, match="spec must be a DLOSpec"):
        track(pts, 6)
    with pytest.raises(ValueError, match="options"):
        track(pts, SPEC, options=TrackOptions(n_candidates=0))


def test_the_soft_association_has_gradients_that_agree_with_differences(clean):
    pts, lab, _ = clean
    # a centimetre of jitter: the association is uncertain, so the terms matter
    pts = pts + np.random.default_rng(1).normal(0, 0.012, pts.shape).astype(np.float32)
    order = np.argmax(lab[:, None, :] == np.arange(N)[None, :, None], -1)
    params, tp = F.default_params(SPEC), A.default_track_params()
    loss = jax.jit(lambda p, q: track_log_likelihood(pts, order, SPEC, p, q))
    val = loss(params, tp)
    gp, gt = jax.grad(loss, argnums=(0, 1))(params, tp)
    assert np.isfinite(val) and val < 0
    assert all(np.all(np.isfinite(x)) for x in jax.tree_util.tree_leaves((gp, gt)))
    eps = 0.05
    for grad, shifted in (
            (gt.log_tail_ratio, lambda e: (params, tp._replace(log_tail_ratio=tp.log_tail_ratio + e))),
            (gt.motion_tail_logit,
             lambda e: (params, tp._replace(motion_tail_logit=tp.motion_tail_logit + e))),
            (gp.log_occlusion,
             lambda e: (params._replace(log_occlusion=params.log_occlusion + e), tp))):
        diff = (loss(*shifted(eps)) - loss(*shifted(-eps))) / (2 * eps)
        assert abs(float(grad)) > 0.1
        np.testing.assert_allclose(float(grad), float(diff), rtol=0.02)


def _brute(lat):
    n, s = lat.unary.shape
    scores = {}
    for path in itertools.product(range(s), repeat=n):
        scores[path] = float(A.path_score(lat, jnp.array(path)))
    return scores


def test_the_lattice_matches_brute_force():
    rng = np.random.default_rng(7)
    n, s = 4, 3
    lat = A.Lattice(jnp.zeros((n, s), jnp.int32), jnp.asarray(rng.normal(size=(n, s))),
                    jnp.asarray(rng.normal(size=(n - 1, s, s))), jnp.ones((n, s), bool))
    scores = _brute(lat)
    best = max(scores, key=scores.get)
    states, value = A.best_path(lat)
    assert tuple(np.asarray(states)) == best
    np.testing.assert_allclose(float(value), scores[best], rtol=1e-5)
    logz = np.log(np.sum(np.exp(list(scores.values()))))
    np.testing.assert_allclose(float(A.log_partition(lat)), logz, rtol=1e-5)
    marg = np.asarray(A.marginals(lat))
    want = np.zeros((n, s))
    for path, v in scores.items():
        for k, st in enumerate(path):
            want[k, st] += np.exp(v - logz)
    np.testing.assert_allclose(marg, want, atol=1e-5)


def test_the_exclusive_path_gives_no_detection_twice():
    """Where the best path gives one detection to two slots apart, the exclusive path is
    the best of the paths that do not (brute force), on lattices with one such conflict;
    with none it is the best path."""
    rng = np.random.default_rng(3)
    n, s = 5, 3
    found = 0
    for _ in range(40):
        # each slot's candidates: two of detections 0-3, then hidden (-1)
        rows = np.stack([rng.choice(4, 2, replace=False) for _ in range(n)])
        rows = np.concatenate([rows, -np.ones((n, 1), int)], 1)
        lat = A.Lattice(jnp.asarray(rows, jnp.int32), jnp.asarray(rng.normal(size=(n, s))),
                        jnp.asarray(rng.normal(size=(n - 1, s, s))), jnp.ones((n, s), bool))
        scores = _brute(lat)

        def twice(p):
            used = [rows[k, st] for k, st in enumerate(p) if rows[k, st] >= 0]
            return len(used) != len(set(used))

        best = max(scores, key=scores.get)
        clean = {p: v for p, v in scores.items() if not twice(p)}
        conflicts = sum(1 for k in range(n) for j in range(k + 1, n)
                        if rows[k, best[k]] >= 0 and rows[k, best[k]] == rows[j, best[j]])
        states, value, _, needed = A.exclusive_path(lat)
        path = tuple(int(x) for x in np.asarray(states))
        assert bool(needed) == twice(best)
        if not twice(best):
            assert path == best
        elif conflicts == 1:
            a, b = [k for k in range(n) if any(
                rows[k, best[k]] == rows[j, best[j]] >= 0 for j in range(n) if j != k)]
            d = rows[a, best[a]]
            denials = [max((p for p in scores if rows[k, p[k]] != d), key=scores.get)
                       for k in (a, b)]
            if any(twice(p) for p in denials):
                continue  # a denial makes a new conflict: the next round's work
            found += 1
            want = max(clean, key=clean.get)
            np.testing.assert_allclose(float(value), clean[want], rtol=1e-5)
            assert not twice(path)
    assert found >= 3


def test_an_empty_state_starts_fresh():
    st = initial_state(N)
    assert not bool(st.valid) and st.position.shape == (N, 3)


def test_labels_do_not_depend_on_where_a_recording_is_cut():
    # hidden markers and a wrong start, so that the passes within a window decide
    # something; with windows of 8 frames, calls cut at multiples of 8 carry the state
    pts, lab, anchor = _moving(3, hide={(5, 2), (6, 2), (11, 4), (17, 0), (18, 5)})
    opts = TrackOptions(window=8)
    wrong = start_state(pts[0], np.roll(np.argmax(lab[0][None, :] == np.arange(N)[:, None],
                                                  -1), 1), SPEC)
    whole = track(pts, SPEC, anchor=anchor, options=opts, state=wrong)
    for cuts in ((8, 16), (16,)):
        state, labels, fresh = wrong, [], []
        for a, b in zip((0, *cuts), (*cuts, T)):
            part = track(pts[a:b], SPEC, anchor=anchor[a:b], options=opts, state=state)
            state = part.state
            labels.append(np.asarray(part.labeling.labels))
            fresh.append(np.asarray(part.fresh))
        np.testing.assert_array_equal(np.concatenate(labels), whole.labeling.labels)
        np.testing.assert_array_equal(np.concatenate(fresh), whole.fresh)
    # the wrong start is undone within the recording
    assert np.array_equal(np.asarray(whole.labeling.labels)[-1], lab[-1])
    with pytest.raises(ValueError, match="options"):
        track(pts, SPEC, options=TrackOptions(window=0))


def test_chunks_are_whole_windows_and_give_the_labels_of_one_call():
    from dlojax.chunked import track_chunks

    pts, _, anchor = _moving(4, hide={(3, 1), (9, 3), (10, 3), (20, 2)})
    opts = TrackOptions(window=8)
    whole = track(pts, SPEC, anchor=anchor, options=opts)
    got = list(track_chunks(lambda a, b: pts[a:b], T, SPEC, chunk=5,
                            anchor=lambda a, b: anchor[a:b], samples=16, refine=False,
                            options=opts))
    assert [(a, b) for a, b, _ in got] == [(0, 8), (8, 16), (16, 24)]  # 5 rounded up to 8
    np.testing.assert_array_equal(np.concatenate([e["labels"] for *_, e in got]),
                                  whole.labeling.labels)
