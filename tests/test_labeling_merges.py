"""Line-of-sight merges: two neighbouring markers reported as one detection at their mean.

The merged detection stands for no single marker: it gets label -1 and both slots are
hidden. On a helix and on tight arcs the mean of two markers sits where a marker after a
hidden one could be, and the walk without a merge reading takes it for one. And a clean
cable with a sharp hook at its free end, where the marker at the hook fits a merge
reading better than a marker's: a walk reading merges takes it for one and leaves the
last marker without a slot, so the plain walks' chain must win.
"""

import _synth as S
import numpy as np
import pytest

import dlojax.field as F
from dlojax.labeling import LabelOptions, label
from dlojax.spec import DLOSpec
from dlojax.testing.reference import label_reference

N, M = 8, 11
SPACING = 1.0 / (N - 1)
SPEC = DLOSpec(N, SPACING)
PAIRS = ((1, 2), (3, 4), (5, 6), (6, 7))
HOOKS = (1.2,)  # turn per gap (rad) after marker 5


def hook(turn, at=5):
    """Markers of a straight cable whose gaps after marker ``at`` turn by ``turn`` each."""
    ang = np.where(np.arange(1, N) > at, turn * (np.arange(1, N) - at), 0.0)
    steps = SPACING * np.stack([np.cos(ang), np.sin(ang), np.zeros_like(ang)], -1)
    return np.concatenate([np.zeros((1, 3)), np.cumsum(steps, 0)])


@pytest.fixture(scope="module")
def frames():
    cases = [(mk, pair, [(mk[pair[0]] + mk[pair[1]]) / 2])
             for mk in (S.helix(N, SPACING, 0.1, 0.3), S.arc(N, SPACING, 9.0))
             for pair in PAIRS]
    cases += [(hook(turn), (), []) for turn in HOOKS]
    return S.observe_all(np.random.default_rng(5), cases, M)


def test_merged_detection_left_out_and_both_slots_hidden(frames):
    # The arcs here turn 1.3 rad a gap: a merged detection there is as well explained by a
    # marker some 20 % off the spacing, which the default field's tail allows for. With a
    # field that trusts the spacing (no tail) only the merge reading explains it. The
    # greedy walk's reading (wide_beam=0): on the arc's overlapping turns the wide search
    # finds a chain across the turns that this field scores higher (frame 4).
    # The tangent rule is the circle's: with "either" the curvature may change at the
    # marker before the merge, and at a bend of 1.3 rad a gap that explains the merged
    # detection as a marker as well (the merges cell of experiments/label_accuracy.py).
    pts, labels, anchors = frames
    params = F.default_params(SPEC)._replace(tail_logit=np.float32(-40.0))
    res = label(pts, SPEC, params, anchor=anchors,
                options=LabelOptions(wide_beam=0, tangent="circle"))
    assert np.all(np.asarray(res.labelled))  # a chain each (a frame may be in doubt)
    np.testing.assert_array_equal(np.asarray(res.labels), labels)
    order = np.asarray(res.order)
    for i, pair in enumerate(PAIRS * 2):
        assert np.all(order[i, list(pair)] == -1)
    # without the merge reading the walk takes the mean for a marker in some of them
    plain = label(pts, SPEC, params, anchor=anchors,
                  options=LabelOptions(merges=False, wide_beam=0, tangent="circle"))
    wrong = ~np.all(np.asarray(plain.labels) == labels, axis=1)
    assert wrong.sum() >= 2


@pytest.mark.parametrize("kw", [dict(), dict(anchor=False), dict(beam=2)])
def test_merges_agree_with_reference(frames, kw):
    pts, _, anchors = frames
    kw = dict(kw)
    a = None if kw.pop("anchor", True) is False else anchors
    o = LabelOptions(**kw)
    S.assert_same_labeling(label(pts, SPEC, anchor=a, options=o),
                           label_reference(pts, SPEC, anchor=a, options=o))


def test_empty_rows_change_no_chain_of_the_wide_search(frames):
    # The wide search's beam (32 chains where an anchor is given) was capped at M + 1
    # entries, so that empty rows appended to frames of 11 widened it and it found
    # another chain (a likelier one, in one of these frames).
    pts, _, anchors = frames
    pad = np.concatenate([pts, np.full((pts.shape[0], 5, 3), np.nan, pts.dtype)], 1)
    few, more = label(pts, SPEC, anchor=anchors), label(pad, SPEC, anchor=anchors)
    np.testing.assert_array_equal(np.asarray(few.order), np.asarray(more.order))
    np.testing.assert_array_equal(np.asarray(few.labels), np.asarray(more.labels)[:, :M])
    np.testing.assert_allclose(np.asarray(few.score), np.asarray(more.score), atol=1e-4)


def test_merge_reading_of_one_candidate():
    """On a straight line, a detection 1.5 spacings ahead is the mean of the next two
    markers: the field at an arc of 1.5 spacings, two markers hidden, the detection
    explained. One at 1 spacing stays a marker."""
    params = F.default_params(SPEC)
    rho = np.array([1.5, 1.0, 2.0], np.float32) * SPACING
    zero, one, yes = np.zeros(3, np.float32), np.ones(3, np.float32), np.ones(3, bool)
    g, k, merged = F.fast_gain(rho, one, zero, zero, yes, None, SPACING, 4, params, back=0.0,
                               merge=yes)
    np.testing.assert_array_equal(np.asarray(merged), [True, False, False])
    np.testing.assert_array_equal(np.asarray(k), [1, 1, 2])
    occ, out = F.occlusion_penalty(params), F.outlier_penalty(params)
    want = [F.log_likelihood(1.0, 0.0, params, 1.5) - F.MERGE_OCCLUSIONS * occ + out,
            F.log_likelihood(1.0, 0.0, params, 1) + out,
            F.log_likelihood(1.0, 0.0, params, 2) - occ + out]
    np.testing.assert_allclose(np.asarray(g), np.asarray(want), rtol=1e-5)
    # from a merged point (half a spacing short of its slot) the next marker is 1.5 away
    g2, k2 = F.fast_gain(rho[:1], one[:1], zero[:1], zero[:1], yes[:1], None, SPACING, 4,
                         params, back=0.5 * SPACING)
    np.testing.assert_array_equal(np.asarray(k2), [1])
    np.testing.assert_allclose(np.asarray(g2), np.asarray(want[0] + F.MERGE_OCCLUSIONS * occ),
                               rtol=1e-5)
