"""Whether a chain is in doubt: its confidence, the checks of a chain that fits badly,
and the status that says so (labels kept)."""

import _synth as S
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dlojax import field as F
from dlojax.labeling import (
    CONFIDENT,
    LabelOptions,
    chain_checks,
    chain_doubt,
    chain_confidence,
    judged,
    label,
    sanitize,
)
from dlojax.spec import DLOSpec, FrameStatus, Labeling, labels_from_order, status_summary

N = 8
M = 11
SPACING = 1.0 / (N - 1)
SPEC = DLOSpec(N, SPACING)
PARAMS = F.default_params(SPEC)


def _confidence_np(score, order, pick):
    best = {}
    for s, o in zip(score, map(tuple, order), strict=True):
        if np.isfinite(s):
            best[o] = max(best.get(o, -np.inf), s)
    total = np.log(np.sum(np.exp(list(best.values()))))
    return float(np.exp(best[tuple(order[pick])] - total))


def test_confidence_counts_each_distinct_chain_once_at_its_best():
    rng = np.random.default_rng(0)
    base = rng.integers(0, 5, size=(3, N))
    for _ in range(20):
        which = rng.integers(0, 3, size=7)
        order = base[which]
        score = rng.normal(size=7) * 2
        score[rng.random(7) < 0.2] = -np.inf
        score[0] = max(score[0], 0.0)  # one chain walked at least
        pick = int(np.argmax(score))
        got = float(chain_confidence(jnp.asarray(score, jnp.float32), jnp.asarray(order),
                                     pick))
        assert abs(got - _confidence_np(score, order, pick)) < 1e-5
    # every walk found the same chain: sure; two chains alike: a half
    same = np.tile(base[:1], (4, 1))
    assert float(chain_confidence(jnp.array([1.0, 3.0, 2.0, 3.0]), jnp.asarray(same), 1)) == 1.0
    two = base[[0, 1]]
    assert abs(float(chain_confidence(jnp.array([2.0, 2.0]), jnp.asarray(two), 0)) - 0.5) < 1e-6


def _check(points, order):
    pts, valid, _ = sanitize(jnp.asarray(points))
    order = jnp.asarray(order, jnp.int32)
    return chain_checks(pts, valid, order, labels_from_order(order, points.shape[0]), SPEC,
                        PARAMS)


def _labeling(points, order, confidence=1.0):
    order = jnp.asarray(order, jnp.int32)
    return Labeling(order, labels_from_order(order, points.shape[0]), jnp.asarray(0.0),
                    jnp.asarray(True), jnp.asarray(FrameStatus.OK, jnp.int32),
                    jnp.asarray(confidence, jnp.float32))


def test_a_chain_that_fits_badly_is_in_doubt_and_keeps_its_labels():
    """On a smooth cable, every marker seen: the true chain passes every check; the chain
    that hides slot 3 and leaves its marker out has a fillable gap; the one that skips
    slot 3 and shifts the rest (the last marker left out) leaves a marker out near the
    chain; two swapped far apart span too long. Each of these is in doubt, with its
    labels; so is the true chain when another is as likely."""
    rng = np.random.default_rng(1)
    points, _, true = S.observe(rng, S.arc(N, SPACING, 2.0), m_rows=M)
    c = _check(points, true)
    assert not any(bool(x) for x in (c.fillable, c.too_long, c.gap_fillable, c.left_near))
    gap = true.copy()
    gap[3] = -1
    assert bool(_check(points, gap).gap_fillable)
    shifted = np.concatenate([true[:3], [-1], true[3:-1]])
    assert bool(_check(points, shifted).left_near)
    swapped = true.copy()
    swapped[[1, 6]] = swapped[[6, 1]]
    assert bool(_check(points, swapped).too_long)
    for order, conf in ((gap, 1.0), (shifted, 1.0), (swapped, 1.0), (true, 0.5 * CONFIDENT)):
        got = judged(jnp.asarray(points), _labeling(points, order, conf), SPEC, PARAMS)
        assert int(got.status) == FrameStatus.IN_DOUBT and not bool(got.ok)
        np.testing.assert_array_equal(np.asarray(got.order), order)
    ok = judged(jnp.asarray(points), _labeling(points, true), SPEC, PARAMS)
    assert int(ok.status) == FrameStatus.OK and bool(ok.ok)
    # every chain judged in doubt is also one the greedy walk has searched wide, as the
    # numpy reference decides it
    from types import SimpleNamespace

    from dlojax.testing.reference import field_values, in_doubt

    pts, valid, _ = sanitize(jnp.asarray(points))
    arcl = np.asarray(SPEC.arclengths, float)
    for order in (gap, shifted, swapped, true):
        o = jnp.asarray(order, jnp.int32)
        labels = labels_from_order(o, M)
        doubt = chain_doubt(pts, valid, o, labels, jnp.asarray(True), SPEC, PARAMS)
        assert bool(doubt) == (order is not true)
        lab = SimpleNamespace(ok=True, order=order, labels=np.asarray(labels))
        assert in_doubt(np.asarray(points, float), lab, arcl, field_values(PARAMS)) == bool(doubt)


def test_a_merge_and_hidden_ends_are_not_doubted():
    """A merge reading (two slots in a row hidden, their detection left out) and markers
    hidden at the chain's end beside a ghost are what the tracker reported, not a bad fit."""
    rng = np.random.default_rng(2)
    mk = S.smooth(rng, N)
    ghost = mk[2] + np.array([0.0, 0.0, 0.04])
    points, _, order = S.observe(rng, mk, m_rows=M, hide=(7,), ghosts=[ghost])
    c = _check(points, order)
    assert not bool(c.gap_fillable) and not bool(c.left_near)
    merged = points.copy()
    i, j = order[3], order[4]
    merged[i] = 0.5 * (points[i] + points[j])
    merged[j] = np.nan
    morder = order.copy()
    morder[[3, 4]] = -1
    c = _check(merged, morder)
    assert bool(c.fillable)  # the wide search's looser check takes a look
    assert not bool(c.gap_fillable) and not bool(c.left_near)


def test_a_stray_beside_the_middle_of_a_chain_with_a_hidden_slot_is_no_doubt():
    """A marker hidden in the middle and a stray beside the cable there, more than a
    spacing from both ends: what a tracker reports (the true chain is not in doubt, by
    the kernel or the numpy reference). The same stray beside an end marker, where a
    chain shifted by a skipped slot leaves its last marker, is."""
    from types import SimpleNamespace

    from dlojax.testing.reference import field_values, in_doubt

    rng = np.random.default_rng(4)
    mk = S.arc(N, SPACING, 2.0)
    arcl = np.asarray(SPEC.arclengths, float)
    for beside, doubted in ((4, False), (N - 1, True)):
        stray = mk[beside] + np.array([0.0, 0.0, 0.3 * SPACING])
        points, _, order = S.observe(rng, mk, m_rows=M, hide=(2,), ghosts=[stray])
        c = _check(points, order)
        assert bool(c.left_near) == doubted
        got = judged(jnp.asarray(points), _labeling(points, order), SPEC, PARAMS)
        assert (int(got.status) == FrameStatus.IN_DOUBT) == doubted
        labels = labels_from_order(jnp.asarray(order, jnp.int32), M)
        lab = SimpleNamespace(ok=True, order=order, labels=np.asarray(labels))
        assert in_doubt(np.asarray(points, float), lab, arcl, field_values(PARAMS)) == doubted


def test_label_reports_confidence_and_doubt():
    """Clean frames: ok and sure. A frame whose chain is in doubt keeps its labels and is
    counted as such; the labels are those of the same frames labelled under jit."""
    rng = np.random.default_rng(3)
    frames = [S.observe(rng, S.smooth(rng, N), m_rows=M) for _ in range(6)]
    pts = np.stack([f[0] for f in frames])
    lab = label(pts, SPEC)
    assert np.all(np.asarray(lab.ok)) and np.all(np.asarray(lab.confidence) > 0.9)
    assert status_summary(lab.status) == {"ok": 6}
    jitted = jax.jit(lambda p: label(p, SPEC))(pts)
    for a, b in zip(lab, jitted, strict=True):
        np.testing.assert_allclose(np.asarray(a, float), np.asarray(b, float), atol=1e-4)
    assert FrameStatus.NAMES[FrameStatus.IN_DOUBT] == "in doubt"
    assert bool(Labeling(*[jnp.asarray(x) for x in (0, 0, 0.0, False, FrameStatus.IN_DOUBT,
                                                    0.2)]).labelled)


def test_the_wide_search_is_wider_from_the_anchor():
    from dlojax.labeling import WIDE_BEAM, WIDE_BEAM_ANCHORED, WIDE_STARTS_ANCHORED, wide_search

    # with an anchor slot 0 is known: a wide beam from its end and the other most end-like
    # detection; without one, a narrow beam from every start
    assert wide_search(None, 8, True) == (WIDE_BEAM_ANCHORED, WIDE_STARTS_ANCHORED)
    assert wide_search(None, 8, False) == (WIDE_BEAM, 8)
    assert wide_search(None, None, True) == (WIDE_BEAM_ANCHORED, WIDE_STARTS_ANCHORED)
    assert wide_search(None, 1, True) == (WIDE_BEAM_ANCHORED, 1)  # never more starts
    assert wide_search(16, 8, True) == (16, 8)  # a K asked for: from each start
    assert wide_search(0, 8, True) == (0, 8)
    assert WIDE_BEAM_ANCHORED * WIDE_STARTS_ANCHORED > WIDE_BEAM
    with pytest.raises(ValueError, match="wide_beam"):
        label(np.zeros((3, 3)), DLOSpec(3, 0.1), options=LabelOptions(wide_beam=-1))


def test_without_an_anchor_a_hidden_end_leaves_the_slots_a_guess():
    """Equal gaps, no anchor, slot 0 hidden: the seven seen markers fit slots 0-6 as well
    as 1-7, so the frame is in doubt with confidence at most a half, its labels those
    of one of the two placements. With the anchor, or with every marker seen, it is ok;
    given gaps of their own, the placements differ and the rule does not apply."""
    rng = np.random.default_rng(4)
    mk = S.arc(N, SPACING, 2.0)
    points, _, order = S.observe(rng, mk, m_rows=M, hide=(0,))
    lab = label(points, SPEC)
    assert int(lab.status[0]) == FrameStatus.IN_DOUBT and float(lab.confidence[0]) <= 0.5
    rows = order[order >= 0]
    got = np.asarray(lab.order[0])
    assert sorted(got[got >= 0].tolist()) == sorted(rows.tolist())
    assert bool(label(points, SPEC, anchor=mk[0]).ok[0])
    full, _, _ = S.observe(rng, mk, m_rows=M)
    assert bool(label(full, SPEC).ok[0])
    uneven = DLOSpec(N, SPACING * np.linspace(0.9, 1.1, N - 1))
    doubted = judged(jnp.asarray(points), _labeling(points, order), uneven, PARAMS,
                     anchored=False)
    assert int(doubted.status) == FrameStatus.OK
    same = judged(jnp.asarray(points), _labeling(points, order), SPEC, PARAMS, anchored=False)
    assert int(same.status) == FrameStatus.IN_DOUBT and float(same.confidence) == 0.5
