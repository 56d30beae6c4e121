"""Tests of dlojax.calibrate: every gap's arc length read from labelled frames."""

import jax
import numpy as np
import pytest

from dlojax import calibrate as C
from dlojax import families, shapes
from dlojax.spec import DLOSpec


def _on_circle(radius, arcs, b=1):
    """(b, N, 3) points at arc lengths ``arcs`` (N,) on a circle in a random plane."""
    rng = np.random.default_rng(0)
    t = np.asarray(arcs) / radius
    pts = np.stack([radius * np.cos(t), radius * np.sin(t), np.zeros_like(t)], -1)
    out = []
    for _ in range(b):
        q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
        out.append(pts @ q.T + rng.normal(size=3))
    return np.stack(out)


def test_gap_arcs_are_exact_on_a_circle_and_a_line():
    """Three points of a circle fix it: every gap's arc, uneven gaps or not, is exact; a
    straight cable's arc is its chord."""
    gaps = np.array([0.05, 0.08, 0.06, 0.07, 0.05])
    s = np.concatenate([[0.0], np.cumsum(gaps)])
    pts = _on_circle(0.2, s, b=3)
    order = np.tile(np.arange(6), (3, 1))
    np.testing.assert_allclose(C.gap_arcs(pts, order), np.tile(gaps, (3, 1)), rtol=1e-9)
    line = np.zeros((1, 6, 3))
    line[0, :, 0] = s
    np.testing.assert_allclose(C.gap_arcs(line, order[:1]), gaps[None], rtol=1e-12)


def test_gap_arcs_follow_the_order_and_skip_what_is_not_there():
    """Rows in any order (the order says where each slot is); a hidden marker leaves its
    gaps without an estimate, and its neighbours' gaps with the other circle's alone."""
    gaps = np.full(5, 0.06)
    pts = _on_circle(0.15, np.concatenate([[0.0], np.cumsum(gaps)]))
    perm = np.random.default_rng(1).permutation(6)
    rows = np.concatenate([pts[:, perm], np.full((1, 2, 3), np.nan)], 1)
    order = np.argsort(perm)[None]
    np.testing.assert_allclose(C.gap_arcs(rows, order), gaps[None], rtol=1e-9)
    hidden = order.copy()
    hidden[0, 2] = -1
    got = C.gap_arcs(rows, hidden)[0]
    # gaps 1, 2 lose a marker; gap 0's only third point (slot 2) is hidden
    assert np.all(np.isnan(got[:3]))
    np.testing.assert_allclose(got[3:], 0.06, rtol=1e-9)
    # a lone gap (no third point on either side) has no estimate
    lone = np.full((1, 6), -1)
    lone[0, :2] = order[0, :2]
    assert np.all(np.isnan(C.gap_arcs(rows, lone)))


def test_a_taped_cable_gets_its_gaps_and_a_right_spec_stays():
    """Hand-placed markers (one taped cable, gaps up to 15 % off) on smooth and hanging
    cables under tracker noise: the calibrated gaps are within 1 % of the true ones; a
    cable at the nominal spacing keeps it to within 1 %."""
    n, b = 12, 120
    spec = DLOSpec(n, 1.0 / (n - 1))
    rng = np.random.default_rng(2)
    for shared_err in (True, False):
        ranges = families.HAND_DEVELOP if shared_err else families.CABLE_DEVELOP
        sc = families.hand_placed(jax.random.PRNGKey(3), b, n, ranges, shared=True)
        pts = np.asarray(sc.markers) + rng.normal(size=sc.markers.shape) * 2.5e-4
        order = np.tile(np.arange(n), (b, 1))
        true = np.diff(np.asarray(sc.arclengths)[0])
        got = np.asarray(C.calibrated_spec(pts, order, spec).gaps)
        np.testing.assert_allclose(got, true, rtol=0.01)
        if shared_err:
            assert np.max(np.abs(true / np.asarray(spec.gaps) - 1)) > 0.05  # a real test


def test_gaps_whose_estimates_disagree_keep_their_arc():
    """A gap whose estimate changes from frame to frame (the cable turning between its
    markers more than a circle holds) keeps the spec's arc; too few frames too."""
    n, b = 8, 60
    spec = DLOSpec(n, 0.05)
    rng = np.random.default_rng(4)
    arcs = np.full((b, n - 1), 0.05)
    arcs[:, 2] *= rng.uniform(0.6, 1.0, b)  # frame to frame
    arcs[:, 4] = 0.055  # steady: taped long
    pts = np.stack([np.stack([np.concatenate([[0.0], np.cumsum(a)]), np.zeros(n),
                              np.zeros(n)], -1) for a in arcs])
    order = np.tile(np.arange(n), (b, 1))
    got = np.asarray(C.calibrated_spec(pts, order, spec).gaps)
    np.testing.assert_allclose(got[[0, 1, 3, 5, 6]], 0.05, rtol=1e-6)
    assert got[2] == pytest.approx(0.05)
    assert got[4] == pytest.approx(0.055)
    few = np.asarray(C.calibrated_spec(pts[:10], order[:10], spec).gaps)
    np.testing.assert_allclose(few, spec.gaps)
    # frames the labeler could not label (all -1) count for nothing
    none = np.asarray(C.calibrated_spec(pts, np.full_like(order, -1), spec).gaps)
    np.testing.assert_allclose(none, spec.gaps)


def test_loops_keep_their_spacing():
    """Loops on a table bend every gap in every frame: the median chord of every gap is
    short of the spacing; the circles keep the spacing to 0.3 %."""
    n, b = 16, 60
    spec = DLOSpec(n, 1.0 / (n - 1))
    sc = families.loops(jax.random.PRNGKey(5), b, n)
    chord = np.linalg.norm(np.diff(np.asarray(sc.markers), axis=1), axis=-1)
    assert np.all(np.median(chord, 0) < 0.99 * spec.spacing)  # every gap's chords short
    got = np.asarray(C.calibrated_spec(sc.markers, np.tile(np.arange(n), (b, 1)), spec).gaps)
    np.testing.assert_allclose(got, spec.gaps, rtol=0.003)


def test_bad_input():
    spec = DLOSpec(4, 0.1)
    with pytest.raises(ValueError):
        C.gap_arcs(np.zeros((2, 4)), np.zeros((2, 4), int))
    with pytest.raises(ValueError):
        C.calibrated_spec(np.zeros((2, 5, 3)), np.zeros((2, 6), int), spec)


def test_straight_runs_under_rigid_motion():
    """The estimates are a property of the geometry: a rigid motion of the frames leaves
    them as they are."""
    curve = shapes.arc(np.array([3.0, -2.0, 5.0]))
    s = np.linspace(0.0, 0.5, 6)
    pts = np.asarray(shapes.markers_on(curve, s))
    rot, shift = shapes.random_rigid(jax.random.PRNGKey(6), 3)
    moved = np.asarray(shapes.apply_rigid(rot, shift, pts))
    order = np.tile(np.arange(6), (3, 1))
    np.testing.assert_allclose(C.gap_arcs(moved, order), C.gap_arcs(pts, order), rtol=1e-5)
