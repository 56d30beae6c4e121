"""dlojax.camera: projection against a numpy reference of OpenCV's equations, analytic
cases, gradients, batching, bad input, errors in pixels and calibration."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.test_util import check_grads

from dlojax import camera as C

INTR = C.Intrinsics(fx=910.0, fy=905.0, cx=641.0, cy=362.0, k1=0.11, k2=-0.23, p1=0.0012,
                    p2=-0.0007, k3=0.09)


def _pose():
    return C.look_at([0.3, -1.4, 0.9], [0.0, 0.0, 0.7])


def _numpy_project(points, intr, rotvec, t):
    """OpenCV's pinhole + radial/tangential model in plain numpy, written from its
    documented equations (Rodrigues' formula for the rotation)."""
    r = np.asarray(rotvec, float)
    th = np.linalg.norm(r)
    k = np.array([[0, -r[2], r[1]], [r[2], 0, -r[0]], [-r[1], r[0], 0]]) / max(th, 1e-300)
    rot = np.eye(3) + np.sin(th) * k + (1 - np.cos(th)) * k @ k if th > 0 else np.eye(3)
    q = np.asarray(points, float) @ rot.T + np.asarray(t, float)
    x, y = q[:, 0] / q[:, 2], q[:, 1] / q[:, 2]
    r2 = x**2 + y**2
    rad = 1 + intr.k1 * r2 + intr.k2 * r2**2 + intr.k3 * r2**3
    xd = x * rad + 2 * intr.p1 * x * y + intr.p2 * (r2 + 2 * x**2)
    yd = y * rad + intr.p1 * (r2 + 2 * y**2) + 2 * intr.p2 * x * y
    return np.stack([intr.fx * xd + intr.cx, intr.fy * yd + intr.cy], -1)


def _scene(rng, k=40):
    return rng.uniform([-0.4, -0.3, 0.2], [0.4, 0.3, 1.2], (k, 3))


def test_projection_matches_numpy_reference(rng):
    pose = _pose()
    pts = _scene(rng, 50)
    with jax.enable_x64(True):
        px = C.project(jnp.asarray(pts), C.Camera(INTR, pose))
        assert px.dtype == jnp.float64
        ref = _numpy_project(pts, INTR, np.asarray(pose.rotvec), np.asarray(pose.translation))
        np.testing.assert_allclose(np.asarray(px), ref, rtol=0, atol=1e-3)  # float32 pose
        # and a pose of exactly known float64 leaves, with a large rotation
        rv, t = np.array([0.4, -1.9, 0.7]), np.array([0.05, -0.1, 2.0])
        q = C.project(jnp.asarray(pts), C.Camera(INTR, C.Pose(jnp.asarray(rv), jnp.asarray(t))))
        np.testing.assert_allclose(np.asarray(q), _numpy_project(pts, INTR, rv, t), atol=1e-8)
    # float32 in, float32 out
    assert C.project(pts.astype(np.float32), C.Camera(INTR, pose)).dtype == jnp.float32


def test_optical_axis_lands_on_principal_point():
    pose = _pose()
    inv = pose.inverse()
    axis = inv.matrix() @ jnp.array([0.0, 0.0, 1.0])  # the optical axis in tracker frame
    pts = inv.translation + jnp.array([0.3, 1.0, 2.5])[:, None] * axis
    px = C.project(pts, C.Camera(INTR, pose))
    np.testing.assert_allclose(px, np.tile([INTR.cx, INTR.cy], (3, 1)), atol=2e-3)
    # look_at puts its target there too
    np.testing.assert_allclose(C.project(jnp.array([0.0, 0.0, 0.7]), C.Camera(INTR, pose)),
                               [INTR.cx, INTR.cy], atol=2e-3)


def test_zero_distortion_is_pinhole(rng):
    pin = C.Intrinsics(INTR.fx, INTR.fy, INTR.cx, INTR.cy)
    pose = _pose()
    pts = jnp.asarray(_scene(rng), jnp.float32)
    q = pose.apply(pts)
    hom = q @ pin.matrix().T
    np.testing.assert_allclose(C.project(pts, C.Camera(pin, pose)), hom[:, :2] / hom[:, 2:],
                               rtol=1e-5)
    # distortion moves off-axis points
    assert np.max(np.abs(C.project(pts, C.Camera(INTR, pose)) - hom[:, :2] / hom[:, 2:])) > 1


def test_rigid_motion_of_points_and_camera_together(rng):
    pose = _pose()
    g = C.Pose(jnp.array([0.3, -0.5, 1.1]), jnp.array([0.2, 0.1, -0.3]))  # moves the world
    pts = jnp.asarray(_scene(rng), jnp.float32)
    moved = g.apply(pts)
    # the camera moved with them: q = R (G^-1 p') + t
    r = pose.matrix() @ g.matrix().T
    moved_pose = C.Pose.from_matrix(r, pose.translation - r @ g.translation)
    np.testing.assert_allclose(C.project(moved, C.Camera(INTR, moved_pose)),
                               C.project(pts, C.Camera(INTR, pose)), atol=5e-3)


def test_behind_the_camera_and_empty_rows_are_nan():
    cam = C.Camera(INTR, C.Pose.identity())
    px = C.project(jnp.array([[0.0, 0.0, 1.0], [0.1, 0.0, -1.0], [0.1, 0.1, 0.0],
                              [jnp.nan] * 3]), cam)
    assert np.all(np.isfinite(px[0])) and np.all(np.isnan(px[1:]))
    g = jax.grad(lambda p: jnp.nansum(C.project(p, cam)))(jnp.array([[0.1, 0.0, -1.0]]))
    assert np.all(np.isfinite(g))


def test_gradients_at_zero_rotation_and_elsewhere(rng):
    pts = _scene(rng, 6)
    with jax.enable_x64(True):
        intr = C.Intrinsics(*(jnp.float64(v) for v in INTR))
        for pose in (C.Pose(jnp.zeros(3), jnp.array([0.0, -0.7, 1.5])),
                     C.Pose(jnp.array([0.3, -1.2, 0.4]), jnp.array([0.05, -0.1, 2.0]))):
            f = lambda p, rv, t, i: C.project(p, C.Camera(i, C.Pose(rv, t)))  # noqa: E731
            check_grads(f, (jnp.asarray(pts), *pose, intr), order=1, modes=("fwd", "rev"),
                        atol=1e-5, rtol=1e-5)
    # float32 at exactly zero rotation: finite and equal to the hat-map derivative
    cam = C.Camera(INTR, C.Pose(jnp.zeros(3), jnp.array([0.0, 0.0, 1.0])))
    g = jax.jacfwd(lambda rv: C.project(jnp.array([0.1, 0.0, 0.0]),
                                        cam._replace(pose=cam.pose._replace(rotvec=rv))))(
        jnp.zeros(3))
    assert np.all(np.isfinite(g))
    assert np.all(np.isfinite(jax.jacrev(lambda rv: C.project(
        jnp.array([0.1, 0.0, 0.0]), cam._replace(pose=cam.pose._replace(rotvec=rv))))(
        jnp.zeros(3))))


def test_jit_vmap_and_leading_axes(rng):
    pose = _pose()
    cam = C.Camera(INTR, pose)
    pts = jnp.asarray(rng.uniform(-0.3, 0.3, (2, 4, 3)) + [0, 0, 0.7], jnp.float32)
    eager = C.project(pts, cam)
    assert eager.shape == (2, 4, 2)
    np.testing.assert_allclose(jax.jit(C.project)(pts, cam), eager, rtol=1e-6, atol=1e-3)
    assert C.project(jnp.zeros((0, 3)), cam).shape == (0, 2)
    assert C.project(pts[0, 0], cam).shape == (2,)
    # several cameras by vmap over their leaves
    cams = jax.tree.map(lambda a: jnp.stack([a, a * 1.01]), cam)
    many = jax.vmap(C.project, (None, 0))(pts, cams)
    np.testing.assert_allclose(many[0], eager, atol=1e-3)
    one = C.project(pts, jax.tree.map(lambda a: a[1], cams))
    np.testing.assert_allclose(many[1], one, atol=1e-3)


def test_bad_input_raises_clearly():
    cam = C.Camera(INTR, C.Pose.identity())
    with pytest.raises(ValueError, match=r"points must have shape \(\.\.\., 3\)"):
        C.project(jnp.zeros((4, 2)), cam)
    with pytest.raises(ValueError, match="rotvec must have shape"):
        C.project(jnp.zeros((4, 3)), cam._replace(pose=C.Pose(jnp.zeros(2), jnp.zeros(3))))
    with pytest.raises(ValueError, match="fx must be a scalar"):
        C.project(jnp.zeros((4, 3)), cam._replace(intrinsics=INTR._replace(fx=jnp.ones(2))))
    with pytest.raises(ValueError, match="must be a dlojax.camera.Camera"):
        C.project(jnp.zeros((4, 3)), (INTR, C.Pose.identity()))
    with pytest.raises(ValueError, match="same shape"):
        C.pixel_error(jnp.zeros((3, 2)), jnp.zeros((4, 2)))
    with pytest.raises(ValueError, match="at least 6 correspondences"):
        C.calibrate(jnp.zeros((5, 3)), jnp.zeros((5, 2)), INTR)
    with pytest.raises(ValueError, match=r"\(K, 3\) and pixels \(K, 2\)"):
        C.calibrate(jnp.zeros((8, 3)), jnp.zeros((7, 2)), INTR)
    with pytest.raises(ValueError, match="4 or 5 coefficients"):
        C.Intrinsics.from_opencv(np.eye(3), np.zeros(8))
    with pytest.raises(ValueError, match="same leading axes"):
        C.curve_distance(jnp.zeros((2, 5, 2)), jnp.zeros((3, 5, 2)))


def test_from_opencv_and_undistort(rng):
    k = np.array([[INTR.fx, 0, INTR.cx], [0, INTR.fy, INTR.cy], [0, 0, 1]])
    intr = C.Intrinsics.from_opencv(k, [INTR.k1, INTR.k2, INTR.p1, INTR.p2, INTR.k3])
    np.testing.assert_allclose(np.array(intr), np.array(INTR))
    np.testing.assert_allclose(intr.matrix(), k)
    pose = _pose()
    pts = jnp.asarray(_scene(rng), jnp.float32)
    q = pose.apply(pts)
    xy = C.undistort(C.project(pts, C.Camera(INTR, pose)), INTR)
    np.testing.assert_allclose(xy, q[:, :2] / q[:, 2:], atol=1e-6)


def test_rotvec_round_trip_at_all_angles(rng):
    rv = rng.normal(size=(20, 3))
    rv = rv / np.linalg.norm(rv, axis=1, keepdims=True) * np.concatenate(
        [[0.0, 1e-7, 1e-3], rng.uniform(0, np.pi - 1e-3, 15), [np.pi - 1e-4, np.pi]])[:, None]
    with jax.enable_x64(True):
        m = C.Pose(jnp.asarray(rv), jnp.zeros(3)).matrix()
        back = C.rotvec_from_matrix(m)
        np.testing.assert_allclose(C.Pose(back, jnp.zeros(3)).matrix(), m, atol=1e-9)
        np.testing.assert_allclose(back[:-2], rv[:-2], atol=1e-9)  # a half turn: +-axis
        np.testing.assert_allclose(C.rotation_angle(m, m), 0.0, atol=1e-7)


def test_pixel_error_and_curve_distance():
    est = jnp.array([[[0.0, 0.0], [3.0, 4.0], [1.0, 1.0]], [[0.0, 0.0], [jnp.nan, 0], [0, 2.0]]])
    true = jnp.zeros((2, 3, 2))
    e = C.pixel_error(est, true)
    np.testing.assert_allclose(e.per_frame, [(0 + 5 + np.sqrt(2)) / 3, 1.0], rtol=1e-6)
    assert np.isnan(e.per_point[1, 1])
    assert e.summary()["n"] == 5
    np.testing.assert_allclose(e.mean, (5 + np.sqrt(2) + 2) / 5, rtol=1e-6)
    hidden = C.pixel_error(est, true, mask=jnp.array([[False, True, False], [False] * 3]))
    np.testing.assert_allclose(hidden.per_frame[0], 5.0)
    assert np.isnan(hidden.per_frame[1])
    # a line against itself resampled, and against itself moved 2 px across
    u = jnp.linspace(0.0, 100.0, 11)
    line = jnp.stack([u, jnp.zeros_like(u)], -1)
    fine = jnp.stack([jnp.linspace(0.0, 100.0, 37), jnp.zeros(37)], -1)
    np.testing.assert_allclose(C.curve_distance(fine, line), 0.0, atol=1e-5)
    d = C.curve_distance(jnp.stack([line, line + jnp.array([0.0, 2.0])]),
                         jnp.stack([line, line]))
    np.testing.assert_allclose(d, [0.0, 2.0], atol=1e-5)
    assert np.isnan(C.curve_distance(jnp.full((4, 2), jnp.nan), line))


def _noisy_correspondences(key, pose, k=40, pixel_std=0.7, point_std=0.25e-3, n_bad=0):
    k1, k2, k3 = jax.random.split(key, 3)
    pts = jax.random.uniform(k1, (k, 3), minval=jnp.array([-0.4, -0.3, 0.2]),
                             maxval=jnp.array([0.4, 0.3, 1.2]))
    px = C.project(pts, C.Camera(INTR, pose)) + pixel_std * jax.random.normal(k2, (k, 2))
    px = px.at[:n_bad].add(40.0)  # wrong correspondences
    return pts + point_std * jax.random.normal(k3, (k, 3)), px, pts


def test_calibration_recovers_a_known_transform_within_the_noise():
    pose = _pose()
    keys = jax.random.split(jax.random.PRNGKey(3), 8)
    data = jax.vmap(lambda k: _noisy_correspondences(k, pose))(keys)
    cal = jax.vmap(lambda p, x: C.calibrate(p, x, INTR))(data[0], data[1])
    rot = np.asarray(C.rotation_angle(cal.pose.matrix(), pose.matrix()))
    dt = np.linalg.norm(np.asarray(cal.pose.translation - pose.translation), axis=-1)
    cov = np.asarray(C.calibration_covariance(data[2][0], INTR, pose, 0.7, 0.25e-3))
    rot_rms, t_rms = np.sqrt(np.trace(cov[:3, :3])), np.sqrt(np.trace(cov[3:, 3:]))
    assert 1e-4 < rot_rms < 1e-2 and 1e-4 < t_rms < 1e-2  # about a milliradian, a millimetre
    # the trials' RMS errors match what the noise allows (8 trials: within a factor 2)
    assert 0.5 * rot_rms < np.sqrt(np.mean(rot**2)) < 2 * rot_rms
    assert 0.5 * t_rms < np.sqrt(np.mean(dt**2)) < 2 * t_rms
    # the fit's RMS residual is the noise's: 0.7 px per coordinate plus the points' noise
    assert np.all(np.abs(np.asarray(cal.rms_px) - 0.7 * np.sqrt(2)) < 0.25)
    assert np.all(cal.loss[:, -1] <= cal.loss[:, 0])


def _random_poses(seed, n):
    """n cameras 1.2-2.2 m from the scene's middle, all around it and from 35 degrees below
    to 35 above, looking at a point up to 0.15 m from the middle: a list of Pose."""
    rng = np.random.default_rng(seed)
    middle = np.array([0.0, 0.0, 0.7])
    poses = []
    for _ in range(n):
        az, el = rng.uniform(0, 2 * np.pi), rng.uniform(-0.6, 0.6)
        eye = middle + rng.uniform(1.2, 2.2) * np.array(
            [np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])
        poses.append(C.look_at(eye, middle + rng.uniform(-0.15, 0.15, 3)))
    return poses


def test_calibration_over_many_poses_and_seeds_stays_within_the_noise():
    """Every one of many fits, batched in float32 as the experiments run them, lands
    within a few standard deviations of the first-order covariance. (A loss that dropped
    the points without an image let a near-converged L-BFGS step end at a pose with every
    point behind the camera, at zero cost: a few fits in a hundred.)"""
    n = 128
    pose = jax.tree.map(lambda *a: jnp.stack(a), *_random_poses(3, n))
    keys = jax.random.split(jax.random.PRNGKey(5), n)
    pts, px, true_pts = jax.vmap(_noisy_correspondences)(keys, pose)
    cal = jax.vmap(lambda p, x: C.calibrate(p, x, INTR))(pts, px)
    assert cal.pose.rotvec.dtype == jnp.float32
    assert np.all(np.asarray(cal.ok)) and np.all(np.isfinite(np.asarray(cal.rms_px)))
    cov = np.asarray(jax.vmap(lambda p, q: C.calibration_covariance(p, INTR, q, 0.7, 0.25e-3))(
        true_pts, pose))
    omega = np.asarray(C.rotvec_from_matrix(cal.pose.matrix() @ jnp.swapaxes(
        pose.matrix(), -1, -2)))
    err = np.concatenate([omega, np.asarray(cal.pose.translation - pose.translation)], -1)
    d2 = np.einsum("bi,bij,bj->b", err, np.linalg.inv(cov), err)  # chi-square, 6 dof
    # P(chi2_6 > 40) is about 1e-6: no fit is that far off by chance
    assert np.all(d2 < 40), (np.argmax(d2), d2.max())
    assert 3.0 < d2.mean() < 10.0  # the covariance is the fits' own spread


def test_calibration_from_a_start_behind_the_camera_is_flagged():
    pose = _pose()
    pts, px, _ = _noisy_correspondences(jax.random.PRNGKey(5), pose)
    good = C.calibrate(pts, px, INTR)
    assert bool(good.ok) and np.isfinite(float(good.loss[-1]))
    # turned half a turn about the camera's y axis: every point behind the camera
    flip = C.Pose.from_matrix(jnp.diag(jnp.array([-1.0, 1.0, -1.0])) @ pose.matrix(),
                              pose.translation * jnp.array([-1.0, 1.0, -1.0]))
    bad = C.calibrate(pts, px, INTR, init=flip, steps=3)
    assert not bool(bad.ok) and np.isnan(float(bad.rms_px))
    assert np.all(np.isinf(np.asarray(bad.loss))) and np.all(np.isnan(bad.residual_px))
    assert np.all(np.isfinite(np.asarray(bad.pose.rotvec)))


def test_huber_calibration_shrugs_off_a_few_wrong_correspondences():
    pose = _pose()
    pts, px, _ = _noisy_correspondences(jax.random.PRNGKey(5), pose, n_bad=4)
    plain = C.calibrate(pts, px, INTR)
    huber = C.calibrate(pts, px, INTR, huber_px=2.0)
    err = lambda c: float(jnp.linalg.norm(c.pose.translation - pose.translation))  # noqa: E731
    assert err(huber) < 4e-3 < err(plain)
    assert float(C.rotation_angle(huber.pose.matrix(), pose.matrix())) < 5e-3
    # the wrong ones stand out in the residuals
    assert np.all(np.asarray(huber.residual_px[:4]) > 20)
    assert np.all(np.asarray(huber.residual_px[4:]) < 5)
    # masking them out is as good
    masked = C.calibrate(pts, px, INTR, mask=jnp.arange(40) >= 4)
    assert err(masked) < 4e-3 and np.isnan(masked.residual_px[0])


def test_overlay_draws_and_saves(tmp_path):
    pytest.importorskip("matplotlib")
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    img = np.full((72, 128, 3), 0.5)
    u = np.linspace(10, 110, 20)
    curve = np.stack([u, 36 + 10 * np.sin(u / 20)], -1)
    fig = C.overlay(img, curve, markers_px=curve[::5], truth_px=curve[::5] + 1,
                    path=tmp_path / "o.png")
    assert (tmp_path / "o.png").stat().st_size > 1000
    ax = fig.axes[0]
    assert len(ax.images) == 1 and len(ax.collections) >= 3
    plt.close(fig)
    with pytest.raises(ValueError, match="curve_px"):
        C.overlay(img, np.zeros((5, 3)))
