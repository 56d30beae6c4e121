"""The jitted labeling agrees with the plain numpy reference, frame by frame."""

import _synth as S
import numpy as np
import pytest

from dlojax.labeling import LabelOptions, label
from dlojax.spec import DLOSpec
from dlojax.testing.reference import label_reference

N, M = 8, 11
SPEC = DLOSpec(N, 1.0 / (N - 1))


@pytest.fixture(scope="module")
def frames():
    rng = np.random.default_rng(11)
    pts, anchors = [], []
    for i in range(8):
        mk = S.smooth(rng, N, max_curv=12.0)
        hide = tuple(rng.choice(N, size=i % 3, replace=False))
        ghosts = [mk[rng.integers(N)] + rng.normal(scale=0.03, size=3)] if i % 2 else []
        p, _, _ = S.observe(rng, mk, m_rows=M, hide=hide, ghosts=ghosts)
        pts.append(p)
        anchors.append(mk[0])
    pts = np.stack(pts)
    pts[3] = np.nan  # an empty frame
    return pts, np.stack(anchors)


@pytest.mark.parametrize("kw", [dict(beam=1), dict(beam=3), dict(beam=2, tangent="reflect"),
                                dict(beam=1, tangent="chord", anchor=False),
                                dict(beam=1, tangent="either"),
                                dict(beam=1, early_exit=False)])
def test_agrees_with_numpy_reference(frames, kw):
    pts, anchors = frames
    kw = dict(kw)
    a = None if kw.pop("anchor", True) is False else anchors
    o = LabelOptions(**kw)
    S.assert_same_labeling(label(pts, SPEC, anchor=a, options=o),
                           label_reference(pts, SPEC, anchor=a, options=o))


def test_early_exit_changes_no_label(frames):
    """The early exit (walks from two starts, when both find the same full chain) labels
    as walking from every start does: clean frames take it, the others walk on."""
    pts, anchors = frames
    for a in (anchors, None):
        quick = label(pts, SPEC, anchor=a)
        full = label(pts, SPEC, anchor=a, options=LabelOptions(early_exit=False))
        np.testing.assert_array_equal(np.asarray(quick.labels), np.asarray(full.labels))
        np.testing.assert_allclose(np.asarray(quick.score), np.asarray(full.score), rtol=1e-6)


@pytest.fixture(scope="module")
def bent_frames():
    """Clean frames of tightly bent cables: the second most end-like detection is often
    an interior marker at a sharp bend, so the first group of walks is in doubt."""
    rng = np.random.default_rng(5)
    mks = [S.smooth(rng, N, max_curv=12.0) for _ in range(24)]
    pts = np.stack([S.observe(rng, mk, m_rows=10)[0] for mk in mks])
    return pts, np.stack([mk[0] for mk in mks])


def test_walk_back_settles_as_the_full_walk(bent_frames):
    """Where the first group's choice labels every marker but its two starts disagree,
    the walk back from the chain's far end settles the frame when it finds the same
    chain: some of these frames are settled that way, none of the others, and the
    labels are those of walking every start, and the reference's."""
    import jax
    import jax.numpy as jnp

    from dlojax import labeling as L
    from dlojax.field import default_params
    from dlojax.labeling.search import walk_group
    from dlojax.labeling.starts import plan_walks, walk_starts

    pts, anchors = bent_frames
    plan = plan_walks(pts.shape[1], 1, L.DEFAULT_STARTS, True)
    kw = dict(spec=SPEC, params=default_params(SPEC), plan=plan, max_skip=8,
              tangent="circle", tie_margin=1.0, merges=False)

    def first_and_back(p):
        q, v, _ = L.sanitize(p)
        s = walk_starts(q, v, SPEC, None, plan)
        c = walk_group(q, v, s, jnp.int32(0), None, **kw)
        back = walk_group(q, v, s, jnp.int32(0), None, back_from=c.far, target=c.chosen,
                          **kw)
        return c.sure, c.far, back.sure

    sure, far, back = (np.asarray(x) for x in jax.jit(jax.vmap(first_and_back))(pts))
    settled_back = ~sure & (far >= 0) & back
    assert settled_back.sum() >= 2 and (~sure & (far >= 0) & ~back).any()
    quick = label(pts, SPEC)
    full = label(pts, SPEC, options=LabelOptions(early_exit=False))
    np.testing.assert_array_equal(np.asarray(quick.labels), np.asarray(full.labels))
    S.assert_same_labeling(quick, label_reference(pts, SPEC), score_atol=1e-2)


def test_chain_score_scores_the_chosen_chain_as_the_labeler_does(frames):
    """Given the chain the reference labeler chose, :func:`chain_score` walks it back to
    the same score and slots; the same chain with two neighbours' rows swapped scores
    lower; a chain of no row is an error."""
    from dlojax.testing.reference import chain_score

    pts, anchors = frames
    ref = label_reference(pts, SPEC, anchor=anchors,
                          options=LabelOptions(merges=False, wide_beam=0))
    checked = 0
    for f in np.flatnonzero(ref.ok):
        order = ref.order[f]
        score, placed = chain_score(pts[f], order, SPEC, anchor=anchors[f])
        np.testing.assert_array_equal(placed, order)
        np.testing.assert_allclose(score, ref.score[f], rtol=1e-9, atol=1e-9)
        seen = np.flatnonzero(order >= 0)
        swapped = order.copy()
        swapped[seen[2]], swapped[seen[3]] = order[seen[3]], order[seen[2]]
        assert chain_score(pts[f], swapped, SPEC, anchor=anchors[f])[0] < score
        checked += 1
    assert checked >= 5
    with pytest.raises(ValueError, match="chain_score"):
        chain_score(pts[0], -np.ones(N, int), SPEC)
