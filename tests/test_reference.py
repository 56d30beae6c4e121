"""The jitted labeling agrees with the plain numpy reference, frame by frame."""

import _synth as S
import numpy as np
import pytest

from dlojax.labeling import label
from dlojax.reference import label_reference
from dlojax.spec import DLOSpec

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
    S.assert_same_labeling(label(pts, SPEC, anchor=a, **kw),
                           label_reference(pts, SPEC, anchor=a, **kw))


def test_early_exit_changes_no_label(frames):
    """The early exit (walks from two starts, when both find the same full chain) labels
    as walking from every start does: clean frames take it, the others walk on."""
    pts, anchors = frames
    for a in (anchors, None):
        quick = label(pts, SPEC, anchor=a)
        full = label(pts, SPEC, anchor=a, early_exit=False)
        np.testing.assert_array_equal(np.asarray(quick.labels), np.asarray(full.labels))
        np.testing.assert_allclose(np.asarray(quick.score), np.asarray(full.score), rtol=1e-6)
