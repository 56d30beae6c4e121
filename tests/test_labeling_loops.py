"""Cables lying on a table in loops (fixed seeds).

Spirals whose turns run 0.2-0.6 spacings apart: the first step of a walk has no tangent,
so from the spiral's end the nearest detection on the locus may be a marker of the
neighbouring turn; the greedy walk keeps two first steps per start. With one, frames 4,
5, 12 and 16 of this set went wrong.

Loops that cross over themselves: at the crossing, markers of the two passes come within
a fraction of a spacing, in plan and a cable diameter apart in height; the nearest
neighbour chain jumps between the passes.

Serpentines whose legs run 1.0-1.5 spacings apart: straight legs and half-turns of about
two gaps, so the curvature changes at markers and the circle through the last three
points points the wrong way there; ``tangent="either"`` also tries the cone of the last
chord (with ``"circle"``, frames 7 and 17 of this set went wrong).
"""

import jax
import numpy as np
import pytest

from dlojax import field as F
from dlojax import sensor, shapes
from dlojax.baselines import label_naive
from dlojax.families import loops
from dlojax.labeling import LabelOptions, label
from dlojax.spec import DLOSpec
from dlojax.testing.reference import label_reference

N = 16
SPEC = DLOSpec(N, 1.0 / (N - 1))


def _on_table(seed, spiral=None, gap=None):
    """24 cables on a table, seen by the default tracker: points, true labels, anchors.
    Spirals or serpentines (``spiral`` their probability), or without ``spiral`` loops
    that cross over themselves."""
    key = jax.random.PRNGKey(seed)
    c = (shapes.crossing_loops(key, 24, spacing=1.0 / (N - 1)) if spiral is None else
         shapes.loops(key, 24, spacing=1.0 / (N - 1), spiral=spiral, gap=gap))
    mk = shapes.markers_on(c, SPEC.arclengths)
    ob = sensor.observe(jax.random.PRNGKey(seed + 1), mk, sensor.TrackerModel())
    return np.asarray(ob.points), np.asarray(ob.labels), np.asarray(mk[:, 0])


@pytest.fixture(scope="module")
def spirals():
    return _on_table(5, 1.0, (0.2, 0.6))


def test_tight_spirals(spirals):
    pts, labels, anchors = spirals
    res = label(pts, SPEC, anchor=anchors)
    exact = np.all(np.asarray(res.labels) == labels, axis=1)
    assert exact[[4, 5, 12, 16]].all()
    assert exact.sum() >= 22


def test_tight_spirals_agree_with_reference(spirals):
    pts, _, anchors = spirals
    sel = [4, 5, 12, 16]
    got = label(pts[sel], SPEC, anchor=anchors[sel])
    ref = label_reference(pts[sel], SPEC, anchor=anchors[sel])
    np.testing.assert_array_equal(np.asarray(got.order), ref.order)


@pytest.fixture(scope="module")
def serpentines():
    return _on_table(7, 0.0, (1.0, 1.5))


def test_serpentines_either_tangent(serpentines):
    pts, labels, anchors = serpentines
    res = label(pts, SPEC, anchor=anchors, options=LabelOptions(tangent="either"))
    assert np.all(np.asarray(res.labels) == labels)
    sel = [7, 17]
    ref = label_reference(pts[sel], SPEC, anchor=anchors[sel],
                          options=LabelOptions(tangent="either"))
    np.testing.assert_array_equal(np.asarray(res.order)[sel], ref.order)


def test_a_kink_reads_the_apex_of_a_loop():
    """Overlapping loops on a table (prolate trochoids): at a loop's apex the chord turns
    by nearly pi within one gap, which neither smooth tangent reading allows (they read
    the step as two gaps, and the chain shifts by a slot). The kink reading labels these
    frames; with its penalty out of reach (1e4 nats) the same walk loses them, and the
    numpy reference reads them as the walk does."""
    sc = loops(jax.random.PRNGKey(4), 24, N)
    ob = sensor.observe(jax.random.PRNGKey(5), sc.markers, sensor.TrackerModel(),
                        curve=sc.curve)
    pts, labels, anchors = np.asarray(ob.points), np.asarray(ob.labels), np.asarray(
        sc.markers[:, 0])
    res = label(pts, SPEC, anchor=anchors)
    exact = np.all(np.asarray(res.labels) == labels, axis=1)
    smooth = label(pts, SPEC, F.default_params(SPEC, kink=1e4), anchor=anchors)
    exact_smooth = np.all(np.asarray(smooth.labels) == labels, axis=1)
    assert exact.sum() >= 22 and exact_smooth.sum() <= exact.sum() - 4, (exact, exact_smooth)
    sel = np.flatnonzero(exact & ~exact_smooth)[:3]
    ref = label_reference(pts[sel], SPEC, anchor=anchors[sel])
    np.testing.assert_array_equal(np.asarray(res.order)[sel], ref.order)


@pytest.fixture(scope="module")
def crossings():
    return _on_table(9)


def test_loops_that_cross_over_themselves(crossings):
    pts, labels, anchors = crossings
    exact = np.all(np.asarray(label(pts, SPEC, anchor=anchors).labels) == labels, axis=1)
    naive = np.all(np.asarray(label_naive(pts, SPEC, anchor=anchors).labels) == labels,
                   axis=1)
    assert exact.sum() >= 22 and naive.sum() <= 4, (exact, naive)
