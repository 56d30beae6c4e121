import jax
import numpy as np
import pytest

from dlojax import shapes
from dlojax.estimator import estimate
from dlojax.metrics import cross_section_error
from dlojax.sensor import TrackerModel, observe
from dlojax.spec import DLOSpec, Estimate, FrameStatus

N = 8
SPEC = DLOSpec(n_markers=N, spacing=1.0 / (N - 1))


@pytest.fixture(scope="module")
def scene():
    k1, k2 = jax.random.split(jax.random.PRNGKey(11))
    curve = shapes.smooth(k1, 6, bend=(0.0, 4.0))
    obs = observe(k2, shapes.markers_on(curve, SPEC.arclengths), TrackerModel())
    anchor = np.asarray(curve[:, 0])
    return curve, obs, anchor, estimate(obs.points, SPEC, anchor=anchor, samples=32)


def test_estimate_returns_the_contract(scene):
    curve, obs, _, est = scene
    assert isinstance(est, Estimate)
    assert est.order.shape == (6, N) and est.labels.shape == obs.labels.shape
    assert est.markers.shape == (6, N, 3) and est.curve.shape == (6, 32, 3)
    assert est.ok.dtype == bool and est.status.dtype == np.int32


def test_estimate_follows_easy_cables(scene):
    curve, obs, _, est = scene
    ok = np.asarray(est.ok)
    assert ok.mean() > 0.8
    right = np.all(np.asarray(est.order) == np.asarray(obs.order), axis=-1)
    cs = np.asarray(cross_section_error(est.curve, curve).per_frame)
    # Easy cables are labelled right (else the curve check below would judge no frame),
    # and where the labels are right the curve is the reconstruction's: about a millimetre.
    assert (ok & right).mean() > 0.8
    assert np.all(cs[ok & right] < 3e-3)


def test_estimate_single_frame_and_bad_frame(scene):
    curve, obs, anchor, est = scene
    one = estimate(obs.points[0], SPEC, anchor=anchor[0], samples=32)
    np.testing.assert_allclose(one.curve, est.curve[0], atol=1e-5)
    # the batch's own shape (no new compile): one frame empty, the others untouched
    pts = np.array(obs.points)
    pts[2] = np.nan
    bad = estimate(pts, SPEC, anchor=anchor, samples=32)
    assert not bad.ok[2] and bad.status[2] != FrameStatus.OK
    keep = np.arange(6) != 2
    np.testing.assert_array_equal(np.asarray(bad.order)[keep], np.asarray(est.order)[keep])
    np.testing.assert_allclose(np.asarray(bad.curve)[keep], np.asarray(est.curve)[keep],
                               atol=1e-6)
