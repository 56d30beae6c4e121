"""A camera's view of the tracked cable: projection, calibration and errors in pixels.

The paper checks its reconstructions against an RGB camera (its Table I and Fig. 6): the
tracker's points are carried into the camera by the calibrated tracker-to-camera
transform, projected through the camera's intrinsics, and the pixel differences of the key
points are the error. This module is that measurement, in JAX:

- :class:`Intrinsics` (pinhole with OpenCV's radial and tangential lens distortion),
  :class:`Pose` (the tracker-to-camera rigid transform, its rotation an axis-angle
  vector), :class:`Camera` (the two);
- :func:`project`: tracker points (..., 3) metres -> pixels (..., 2);
- :func:`pixel_error` (key points) and :func:`curve_distance` (centreline to
  centreline), per frame and summarised;
- :func:`calibrate`: the transform from corresponding tracked points and pixels, by
  least squares with optax (an optional Huber loss for a few wrong correspondences), from
  a linear (DLT) start; :func:`calibration_covariance` says what the noise allows;
- :func:`overlay`: a figure of a curve, its markers and the truth on an image.

Conventions. Tracker coordinates are metres. The camera frame is OpenCV's: origin at the
optical centre, z along the optical axis (into the scene), x to the right of the image, y
down it. A tracker point ``p`` has camera coordinates ``q = R p + t``. With ``x = q_x /
q_z``, ``y = q_y / q_z``, ``r^2 = x^2 + y^2`` and ``radial = 1 + k1 r^2 + k2 r^4 + k3 r^6``
the pixel is (OpenCV's documented model, no skew)::

    x' = x radial + 2 p1 x y + p2 (r^2 + 2 x^2)
    y' = y radial + p1 (r^2 + 2 y^2) + 2 p2 x y
    u = fx x' + cx,   v = fy y' + cy

Pixels are (u, v): column then row, the centre of the top-left pixel at (0, 0). A point
with ``q_z <= 0`` (behind the camera or in its plane) has no image: its pixel is NaN, as is
the pixel of a NaN point (an empty detection row), so ``jnp.isfinite(px[..., 0])`` is the
mask of points seen. The polynomial model holds within the field of view it was
calibrated over; far outside it the radial term can fold back, as in OpenCV.

Example:
    >>> import jax.numpy as jnp
    >>> from dlojax import camera
    >>> cam = camera.Camera(camera.Intrinsics(fx=900.0, fy=900.0, cx=640.0, cy=360.0),
    ...                     camera.Pose.identity())
    >>> camera.project(jnp.array([[0.0, 0.0, 1.0], [0.1, 0.0, 1.0]]), cam).tolist()
    [[640.0, 360.0], [730.0, 360.0]]
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax

from dlojax.geometry import safe_div, safe_norm
from dlojax.metrics import summarize
from dlojax.sim import rotvec_to_matrix

__all__ = [
    "Intrinsics",
    "Pose",
    "Camera",
    "project",
    "undistort",
    "inside",
    "look_at",
    "rotvec_from_matrix",
    "rotation_angle",
    "PixelError",
    "pixel_error",
    "curve_distance",
    "Calibration",
    "calibrate",
    "calibration_covariance",
    "overlay",
]

_TINY = 1e-12


class Intrinsics(NamedTuple):
    """A pinhole camera with OpenCV's lens distortion (a pytree; every field a leaf).

    Attributes:
        fx, fy: focal lengths, pixels.
        cx, cy: principal point, pixels (column, row).
        k1, k2, k3: radial distortion coefficients (dimensionless, of ``r^2``, ``r^4``,
            ``r^6`` with ``r`` in normalised image coordinates).
        p1, p2: tangential distortion coefficients (dimensionless).

    Each field is a scalar: one camera. The fields are in OpenCV's order of its
    ``distCoeffs`` ``(k1, k2, p1, p2, k3)``; :meth:`from_opencv` reads its camera matrix
    and coefficients.
    """

    fx: jax.Array | float
    fy: jax.Array | float
    cx: jax.Array | float
    cy: jax.Array | float
    k1: jax.Array | float = 0.0
    k2: jax.Array | float = 0.0
    p1: jax.Array | float = 0.0
    p2: jax.Array | float = 0.0
    k3: jax.Array | float = 0.0

    @staticmethod
    def from_opencv(matrix, dist=None) -> Intrinsics:
        """From OpenCV's camera matrix ``K`` (3, 3) and ``distCoeffs`` of 4 or 5 entries
        (k1, k2, p1, p2[, k3]); None is no distortion. Skew must be zero."""
        k = np.asarray(matrix, dtype=float)
        if k.shape != (3, 3):
            raise ValueError(f"the camera matrix must have shape (3, 3), got {k.shape}")
        if k[0, 1] != 0 or np.any(k[2] != (0, 0, 1)) or k[1, 0] != 0:
            raise ValueError("the camera matrix must be [[fx, 0, cx], [0, fy, cy], [0, 0, 1]]")
        d = np.zeros(5) if dist is None else np.asarray(dist, dtype=float).reshape(-1)
        if d.size not in (4, 5):
            raise ValueError(f"distortion must have 4 or 5 coefficients (k1, k2, p1, p2[, "
                             f"k3]; the rational and thin-prism models are not supported), "
                             f"got {d.size}")
        d = np.concatenate([d, np.zeros(5 - d.size)])
        return Intrinsics(*(float(v) for v in (k[0, 0], k[1, 1], k[0, 2], k[1, 2])),
                          *(float(v) for v in d[[0, 1, 2, 3, 4]]))

    def matrix(self):
        """The camera matrix ``K`` (3, 3), pixels."""
        fx, fy, cx, cy = (jnp.asarray(v, jnp.result_type(float)) for v in self[:4])
        z = jnp.zeros_like(fx)
        return jnp.stack([jnp.stack([fx, z, cx]), jnp.stack([z, fy, cy]),
                          jnp.stack([z, z, z + 1.0])])


class Pose(NamedTuple):
    """The tracker-to-camera rigid transform ``q = R p + t`` (a pytree of two leaves).

    Attributes:
        rotvec: (3,) the rotation ``R`` as an axis-angle vector (axis times angle),
            radians: three free coordinates, smooth at zero rotation, good to optimise.
        translation: (3,) ``t``, metres: the tracker's origin in camera coordinates.
    """

    rotvec: jax.Array
    translation: jax.Array

    @staticmethod
    def identity(dtype=jnp.float32) -> Pose:
        return Pose(jnp.zeros(3, dtype), jnp.zeros(3, dtype))

    @staticmethod
    def from_matrix(rotation, translation) -> Pose:
        """From a rotation matrix (3, 3) and a translation (3,) metres."""
        return Pose(rotvec_from_matrix(jnp.asarray(rotation)), jnp.asarray(translation))

    def matrix(self):
        """The rotation matrix ``R`` (3, 3)."""
        return rotvec_to_matrix(self.rotvec)

    def apply(self, points):
        """Tracker points (..., 3) metres -> camera coordinates (..., 3) metres."""
        return points @ self.matrix().T + self.translation

    def inverse(self) -> Pose:
        """The camera-to-tracker transform."""
        r = self.matrix()
        return Pose(-self.rotvec, -(r.T @ self.translation))


class Camera(NamedTuple):
    """A camera placed relative to the tracker: :class:`Intrinsics` and :class:`Pose`."""

    intrinsics: Intrinsics
    pose: Pose


# ---------------------------------------------------------------------------------------
# Rotations


def rotvec_from_matrix(rotation):
    """Axis-angle vectors (..., 3), radians, of rotation matrices (..., 3, 3).

    Through the unit quaternion, its largest component first (Shepperd's rule), so it is
    accurate at every angle, zero and a half turn included; angles come out in [0, pi].
    """
    m = jnp.asarray(rotation)
    if m.shape[-2:] != (3, 3):
        raise ValueError(f"rotation must have shape (..., 3, 3), got {m.shape}")
    d0, d1, d2 = m[..., 0, 0], m[..., 1, 1], m[..., 2, 2]
    a = m[..., 2, 1] - m[..., 1, 2]
    b = m[..., 0, 2] - m[..., 2, 0]
    c = m[..., 1, 0] - m[..., 0, 1]
    e = m[..., 0, 1] + m[..., 1, 0]
    f = m[..., 0, 2] + m[..., 2, 0]
    g = m[..., 1, 2] + m[..., 2, 1]
    # Four times the quaternion (w, x, y, z) times one of its components, one per case.
    cases = jnp.stack([
        jnp.stack([1 + d0 + d1 + d2, a, b, c], -1),
        jnp.stack([a, 1 + d0 - d1 - d2, e, f], -1),
        jnp.stack([b, e, 1 - d0 + d1 - d2, g], -1),
        jnp.stack([c, f, g, 1 - d0 - d1 + d2], -1),
    ], -2)  # (..., 4, 4)
    pick = jnp.argmax(jnp.stack([d0 + d1 + d2, d0, d1, d2], -1), -1)
    q = jnp.take_along_axis(cases, pick[..., None, None], -2)[..., 0, :]
    q = q / safe_norm(q, keepdims=True)
    q = jnp.where(q[..., :1] < 0, -q, q)  # w >= 0: the angle in [0, pi]
    w, v = q[..., 0], q[..., 1:]
    s = safe_norm(v)
    big = s > 1e-8
    # 2 atan2(s, w) / s, which tends to 2 / w as s -> 0.
    scale = jnp.where(big, 2.0 * jnp.arctan2(s, w) / jnp.where(big, s, 1.0),
                      2.0 / jnp.where(big, 1.0, w))
    return v * scale[..., None]


def rotation_angle(a, b):
    """Angle between rotation matrices (..., 3, 3): that of ``a b^T``, radians in [0, pi]."""
    return safe_norm(rotvec_from_matrix(a @ jnp.swapaxes(b, -1, -2)))


def look_at(eye, target, up=(0.0, 0.0, 1.0)) -> Pose:
    """The pose of a camera at ``eye`` (3,) looking at ``target`` (3,), metres in tracker
    coordinates, with the image's up (-y) as near ``up`` (3,) as it can be."""
    eye, target, up = (jnp.asarray(v, jnp.float32) for v in (eye, target, up))
    z = target - eye
    z = z / jnp.linalg.norm(z)
    x = jnp.cross(z, up)
    if not float(jnp.linalg.norm(x)) > 1e-6:
        raise ValueError("look_at: the viewing direction is parallel to up")
    x = x / jnp.linalg.norm(x)
    y = jnp.cross(z, x)
    rot = jnp.stack([x, y, z])  # rows: the camera's axes in tracker coordinates
    return Pose.from_matrix(rot, -rot @ eye)


# ---------------------------------------------------------------------------------------
# Projection


def _check_camera(cam, dtype):
    if not isinstance(cam, Camera):
        raise ValueError(f"camera must be a dlojax.camera.Camera, got {type(cam).__name__}")
    for name, leaf in zip(Pose._fields, cam.pose, strict=True):
        if jnp.shape(leaf) != (3,):
            raise ValueError(f"camera.pose.{name} must have shape (3,) (one camera; vmap "
                             f"over several), got {jnp.shape(leaf)}")
    return Camera(_check_intrinsics(cam.intrinsics, dtype),
                  Pose(*(jnp.asarray(v, dtype) for v in cam.pose)))


def _check_intrinsics(intr, dtype):
    if not isinstance(intr, Intrinsics):
        raise ValueError(f"intrinsics must be a dlojax.camera.Intrinsics, got "
                         f"{type(intr).__name__}")
    for name, leaf in zip(Intrinsics._fields, intr, strict=True):
        if jnp.shape(leaf) != ():
            raise ValueError(f"intrinsics.{name} must be a scalar (one camera; vmap over "
                             f"several), got shape {jnp.shape(leaf)}")
    return Intrinsics(*(jnp.asarray(v, dtype) for v in intr))


def _as_float(x, name, last):
    x = jnp.asarray(x)
    if not (jnp.issubdtype(x.dtype, jnp.floating) or jnp.issubdtype(x.dtype, jnp.integer)):
        raise ValueError(f"{name} must be numbers, got dtype {x.dtype}")
    if x.ndim < 1 or x.shape[-1] != last:
        raise ValueError(f"{name} must have shape (..., {last}), got {x.shape}")
    return x if jnp.issubdtype(x.dtype, jnp.floating) else x.astype(jnp.float32)


def _distort(xy, intr: Intrinsics):
    """Normalised image coordinates (..., 2) -> distorted ones (..., 2)."""
    x, y = xy[..., 0], xy[..., 1]
    r2 = x * x + y * y
    radial = 1.0 + r2 * (intr.k1 + r2 * (intr.k2 + r2 * intr.k3))
    xd = x * radial + 2.0 * intr.p1 * x * y + intr.p2 * (r2 + 2.0 * x * x)
    yd = y * radial + intr.p1 * (r2 + 2.0 * y * y) + 2.0 * intr.p2 * x * y
    return jnp.stack([xd, yd], -1)


def _to_pixels(xy, intr: Intrinsics):
    d = _distort(xy, intr)
    return jnp.stack([intr.fx * d[..., 0] + intr.cx, intr.fy * d[..., 1] + intr.cy], -1)


def _project_camera_coords(q, intr: Intrinsics):
    """Camera coordinates (..., 3) -> pixels (..., 2), NaN where ``q_z <= 0``."""
    z = q[..., 2:]
    front = z > 0
    xy = q[..., :2] / jnp.where(front, z, 1.0)  # the double where: no 1/0 in the gradient
    return jnp.where(front, _to_pixels(xy, intr), jnp.nan)


def project(points, camera: Camera):
    """Pixels of tracker points.

    Args:
        points: float (..., 3), metres in tracker coordinates; any leading axes.
        camera: a :class:`Camera` (scalar intrinsics, pose of shape (3,) twice).

    Returns:
        float (..., 2) pixels (u, v), in the points' dtype; NaN where a point is behind
        the camera (``q_z <= 0``) or NaN itself. Differentiable in the points and every
        camera leaf (zero rotation included); jit and vmap as any elementwise function.
    """
    points = _as_float(points, "points", 3)
    return _project(points, _check_camera(camera, points.dtype))


@jax.jit
def _project(points, cam: Camera):
    return _project_camera_coords(cam.pose.apply(points), cam.intrinsics)


def undistort(pixels, intrinsics: Intrinsics, iterations: int = 10):
    """Normalised image coordinates (..., 2) of pixels (..., 2): the point ``(x, y, 1)``
    in camera coordinates whose projection they are.

    The inverse of the distortion by Newton's method from the distorted coordinates
    (``iterations`` steps, static; the 2x2 Jacobian exact by forward differentiation),
    converged to float precision in a few steps for lens distortion of the usual size.
    """
    pixels = _as_float(pixels, "pixels", 2)
    return _undistort(pixels, _check_intrinsics(intrinsics, pixels.dtype), iterations)


@functools.partial(jax.jit, static_argnames="iterations")
def _undistort(pixels, intr, iterations):
    target = jnp.stack([(pixels[..., 0] - intr.cx) / intr.fx,
                        (pixels[..., 1] - intr.cy) / intr.fy], -1)
    dist = functools.partial(_distort, intr=intr)
    ex, ey = jnp.zeros_like(target).at[..., 0].set(1.0), jnp.zeros_like(target).at[..., 1].set(1.0)

    def step(_, xy):
        d, jx = jax.jvp(dist, (xy,), (ex,))
        _, jy = jax.jvp(dist, (xy,), (ey,))
        r = target - d
        det = jx[..., 0] * jy[..., 1] - jy[..., 0] * jx[..., 1]
        dx = safe_div(r[..., 0] * jy[..., 1] - jy[..., 0] * r[..., 1], det)
        dy = safe_div(jx[..., 0] * r[..., 1] - r[..., 0] * jx[..., 1], det)
        return xy + jnp.stack([dx, dy], -1)

    return jax.lax.fori_loop(0, iterations, step, target)


def inside(pixels, size):
    """Bool (...,): pixels (..., 2) within an image of ``size = (width, height)`` pixels
    (``-0.5 <= u < width - 0.5``, likewise v); False for NaN pixels."""
    pixels = _as_float(pixels, "pixels", 2)
    w, h = size
    u, v = pixels[..., 0], pixels[..., 1]
    return (u >= -0.5) & (u < w - 0.5) & (v >= -0.5) & (v < h - 0.5)


# ---------------------------------------------------------------------------------------
# Errors in pixels


class PixelError(NamedTuple):
    """Distances between estimated and true pixels of the key points (a pytree).

    Attributes:
        per_point: float (..., N), pixels; NaN where a point is not counted (masked out,
            or either pixel NaN: behind the camera, or an empty row).
        per_frame: float (...,), pixels: the mean over a frame's counted points, NaN where
            it has none.

    :attr:`mean`, :attr:`std` and :attr:`max` (outside ``jit``) pool every counted point
    of every frame, as the paper's "pixel differences of the key points"; :meth:`summary`
    gives :func:`dlojax.metrics.summarize`'s dict over the points.
    """

    per_point: jax.Array
    per_frame: jax.Array

    def summary(self, mask=None) -> dict[str, float]:
        """Mean, std, min, max and count over the counted points (``mask`` (..., N) picks
        some of them)."""
        return summarize(self.per_point, mask)

    @property
    def mean(self) -> float:
        return self.summary()["mean"]

    @property
    def std(self) -> float:
        return self.summary()["std"]

    @property
    def max(self) -> float:
        return self.summary()["max"]


def _same_shape(a, b, what):
    if a.shape != b.shape:
        raise ValueError(f"{what} must have the same shape, got {a.shape} and {b.shape}")


def pixel_error(estimate_px, truth_px, mask=None) -> PixelError:
    """Pixel error of key points: estimate against truth, point by point.

    Args:
        estimate_px: float (..., N, 2), pixels: e.g. :func:`project` of estimated markers.
        truth_px: float (..., N, 2), pixels: projected true markers, or pixels annotated
            in an image (NaN where a marker was not annotated).
        mask: optional bool (..., N): the points to count (e.g. the hidden markers alone).

    Returns:
        :class:`PixelError`.
    """
    est = _as_float(estimate_px, "estimate_px", 2)
    true = _as_float(truth_px, "truth_px", 2)
    _same_shape(est, true, "estimate_px and truth_px")
    if est.ndim < 2:
        raise ValueError(f"pixels must have shape (..., N, 2), got {est.shape}")
    if mask is not None:
        mask = jnp.asarray(mask, bool)
        _same_shape(mask, est[..., 0], "mask and the pixels' (..., N)")
    return _pixel_error(est, true, mask)


@jax.jit
def _pixel_error(est, true, mask):
    keep = jnp.all(jnp.isfinite(est) & jnp.isfinite(true), -1)
    if mask is not None:
        keep = keep & mask
    d = safe_norm(jnp.where(keep[..., None], est - true, 0.0))
    n = jnp.sum(keep, -1)
    per_frame = jnp.where(n > 0, jnp.sum(jnp.where(keep, d, 0.0), -1) / jnp.maximum(n, 1),
                          jnp.nan)
    return PixelError(jnp.where(keep, d, jnp.nan), per_frame)


def _to_polyline(p, line):
    """Distance of each point p (S, 2) to the polyline ``line`` (Q, 2), NaN vertices cut
    it; (S,), +inf where no segment of it is whole."""
    a, b = line[:-1], line[1:]
    seg_ok = jnp.all(jnp.isfinite(a) & jnp.isfinite(b), -1)
    a, b = jnp.where(seg_ok[:, None], a, 0.0), jnp.where(seg_ok[:, None], b, 0.0)
    ab = b - a
    ap = p[:, None, :] - a[None]
    t = jnp.clip(safe_div(jnp.sum(ap * ab, -1), jnp.sum(ab * ab, -1)), 0.0, 1.0)
    d = safe_norm(ap - t[..., None] * ab)
    return jnp.min(jnp.where(seg_ok[None], d, jnp.inf), -1)


def _directed(p, line):
    ok = jnp.all(jnp.isfinite(p), -1)
    d = _to_polyline(jnp.where(ok[:, None], p, 0.0), line)
    ok = ok & jnp.isfinite(d)
    n = jnp.sum(ok)
    return jnp.where(n > 0, jnp.sum(jnp.where(ok, d, 0.0)) / jnp.maximum(n, 1), jnp.nan)


def curve_distance(curve_px, truth_curve_px):
    """Image distance between two curves, pixels, per frame (...,).

    The symmetric mean point-to-polyline distance: the mean over the first curve's
    points of their distance to the second curve's polyline, and the other way round,
    averaged. Unlike the key points' :func:`pixel_error` it needs no correspondence, so
    it also compares a centreline with one traced in an image.

    Args:
        curve_px: float (..., S, 2), pixels, points in order along a curve (NaN points
            dropped, and the polyline cut there).
        truth_curve_px: float (..., Q, 2), the same leading axes.

    Returns:
        float (...,), NaN where either curve has no finite point or segment.
    """
    a = _as_float(curve_px, "curve_px", 2)
    b = _as_float(truth_curve_px, "truth_curve_px", 2)
    if a.ndim < 2 or b.ndim < 2 or a.shape[:-2] != b.shape[:-2]:
        raise ValueError(f"curves must be (..., S, 2) and (..., Q, 2) with the same "
                         f"leading axes, got {a.shape} and {b.shape}")
    if a.shape[-2] < 2 or b.shape[-2] < 2:
        raise ValueError(f"each curve needs at least 2 points, got {a.shape} and {b.shape}")
    lead = a.shape[:-2]
    fa, fb = a.reshape((-1,) + a.shape[-2:]), b.reshape((-1,) + b.shape[-2:])
    return _curve_distance(fa, fb).reshape(lead)


@jax.jit
@jax.vmap
def _curve_distance(a, b):
    return 0.5 * (_directed(a, b) + _directed(b, a))


# ---------------------------------------------------------------------------------------
# Calibration of the tracker-to-camera transform


class Calibration(NamedTuple):
    """Result of :func:`calibrate` (a pytree).

    Attributes:
        pose: the fitted :class:`Pose`.
        start: the linear (DLT) start the fit began from (or the ``init`` given).
        residual_px: float (K,), pixels: each correspondence's reprojection error under
            ``pose``, NaN where it was not used (masked, non-finite, behind the camera).
        rms_px: float (): root mean square of ``residual_px`` over the correspondences
            used, NaN where none has an image.
        loss: float (steps,): the objective (pixels^2 per correspondence) before each step;
            +inf at a pose that puts a used point behind the camera.
        ok: bool (): every used correspondence is in front of the camera under ``pose``
            (False for a start that put one behind, which the fit cannot leave, or for no
            correspondence used).
    """

    pose: Pose
    start: Pose
    residual_px: jax.Array
    rms_px: jax.Array
    loss: jax.Array
    ok: jax.Array


def _dlt(points, xy, weight):
    """A linear start: ``[R | t]`` up to scale from ``x ~ R p + t`` by the direct linear
    transform in normalised image coordinates, then the nearest rotation.

    points (K, 3), xy (K, 2) normalised coordinates, weight (K,) 0/1. Needs six
    correspondences not on one plane (else the linear system has more than one solution).
    """
    n = jnp.maximum(jnp.sum(weight), 1.0)
    c = jnp.sum(weight[:, None] * points, 0) / n
    s = jnp.sqrt(jnp.sum(weight * jnp.sum((points - c) ** 2, -1)) / (3.0 * n))
    s = jnp.where(s > 0, s, 1.0)
    ph = jnp.concatenate([(points - c) / s, jnp.ones_like(points[:, :1])], -1)  # (K, 4)
    zero = jnp.zeros_like(ph)
    rows_u = jnp.concatenate([ph, zero, -xy[:, :1] * ph], -1)
    rows_v = jnp.concatenate([zero, ph, -xy[:, 1:] * ph], -1)
    a = jnp.concatenate([rows_u, rows_v], 0) * jnp.concatenate([weight, weight])[:, None]
    m = jnp.linalg.svd(a, full_matrices=False)[2][-1].reshape(3, 4)
    # undo the points' normalisation: m acts on (p - c) / s
    m = jnp.concatenate([m[:, :3] / s, m[:, 3:] - m[:, :3] @ c[:, None] / s], -1)
    depth = points @ m[2, :3] + m[2, 3]
    m = m * jnp.where(jnp.sum(weight * depth) < 0, -1.0, 1.0)  # points in front
    u, sv, vt = jnp.linalg.svd(m[:, :3])
    flip = jnp.where(jnp.linalg.det(u @ vt) < 0, -1.0, 1.0)
    rot = u @ jnp.diag(jnp.array([1.0, 1.0, 1.0], m.dtype).at[2].set(flip)) @ vt
    return Pose.from_matrix(rot, m[:, 3] / jnp.mean(sv))


def _robust(sq, huber_px):
    """Huber's loss of residual norms from their squares (pixels^2): quadratic within
    ``huber_px``, linear beyond; plain squares where ``huber_px`` is None."""
    if huber_px is None:
        return sq
    inner = sq <= huber_px**2
    return jnp.where(inner, sq, 2.0 * huber_px * jnp.sqrt(jnp.where(inner, 1.0, sq)) - huber_px**2)


def _reprojection_sq(pose, points, pixels, intr):
    """Squared reprojection errors (K,) pixels^2 and the points in front (K,) bool.

    A point with ``q_z <= 0`` has no image: its error is 0 with a zero gradient (it is
    projected from a placeholder in front, the double where), and ``front`` says so.
    """
    q = pose.apply(points)
    front = q[:, 2] > 0
    q = jnp.where(front[:, None], q, jnp.ones_like(q))
    sq = jnp.sum((_project_camera_coords(q, intr) - pixels) ** 2, -1)
    return jnp.where(front, sq, 0.0), front


def _lbfgs_best(loss, start, steps):
    """``steps`` steps of optax's L-BFGS on ``loss`` from ``start`` under ``lax.scan``.

    Returns the pose of the lowest loss met (the last one is not always that: near the
    optimum a float32 loss is flat to its rounding, and L-BFGS's curvature pairs there are
    noise) and the loss before each step (steps,).
    """
    opt = optax.lbfgs()  # static: built here, under the jit, from constants
    value_and_grad = optax.value_and_grad_from_state(loss)

    def step(carry, _):
        pose, state, best, best_value = carry
        value, grad = value_and_grad(pose, state=state)
        better = value < best_value
        best = jax.tree.map(lambda a, b: jnp.where(better, a, b), pose, best)
        best_value = jnp.where(better, value, best_value)
        upd, state = opt.update(grad, state, pose, value=value, grad=grad, value_fn=loss)
        return (optax.apply_updates(pose, upd), state, best, best_value), value

    inf = jnp.asarray(jnp.inf, start.translation.dtype)
    (pose, _, best, best_value), history = jax.lax.scan(
        step, (start, opt.init(start), start, inf), None, length=steps)
    better = loss(pose) < best_value
    return jax.tree.map(lambda a, b: jnp.where(better, a, b), pose, best), history


@functools.partial(jax.jit, static_argnames=("steps", "huber_px", "use_init"))
def _calibrate(points, pixels, weight, intr, init, *, steps, huber_px, use_init):
    start = init if use_init else _dlt(points, undistort(pixels, intr), weight)
    n = jnp.maximum(jnp.sum(weight), 1.0)
    used = weight > 0

    def loss(pose):  # pure: mean robust squared reprojection error, pixels^2
        # Defined where every used point is in front of the camera, +inf elsewhere (the
        # zoom line search shortens a step that leaves the domain). Were a point without
        # an image dropped from the mean, a pose with every point behind the camera would
        # cost nothing, and one wild step near the optimum could end there.
        sq, front = _reprojection_sq(pose, points, pixels, intr)
        cost = jnp.sum(jnp.where(used, weight * _robust(sq, huber_px), 0.0)) / n
        return jnp.where(jnp.all(front | ~used), cost, jnp.inf)

    pose, history = _lbfgs_best(loss, start, steps)
    sq, front = _reprojection_sq(pose, points, pixels, intr)
    seen = used & front & jnp.isfinite(sq)
    residual = jnp.where(seen, jnp.sqrt(jnp.where(seen, sq, 0.0)), jnp.nan)
    count = jnp.sum(seen)
    rms = jnp.where(count > 0, jnp.sqrt(jnp.sum(jnp.where(seen, sq, 0.0)) /
                                        jnp.maximum(count, 1)), jnp.nan)
    ok = jnp.all(seen | ~used) & jnp.any(used)
    return Calibration(pose, start, residual, rms, history, ok)


def calibrate(points, pixels, intrinsics: Intrinsics, mask=None, init: Pose | None = None,
              huber_px: float | None = None, steps: int = 40) -> Calibration:
    """The tracker-to-camera transform from corresponding tracked points and pixels.

    Minimises the mean squared reprojection error (or Huber's loss of it) over the poses
    that keep every used point in front of the camera, the intrinsics held, with optax's
    L-BFGS (a fixed number of steps under ``lax.scan``, jitted once per shape), and returns
    the pose of the lowest loss met. The start, unless ``init`` is given, is linear: the pixels
    are undistorted (:func:`undistort`), ``[R | t]`` is solved up to scale by the direct
    linear transform (DLT) and its rotation part replaced by the nearest rotation; with
    noise of a pixel or so it lies within a few pixels of the optimum.

    Args:
        points: float (K, 3), metres, tracked positions (e.g. a probe's tip, a tag's
            centre); K >= 6, not all on one plane (for the linear start).
        pixels: float (K, 2), the same points' pixels in the image.
        intrinsics: the camera's :class:`Intrinsics` (known, e.g. from the maker or a
            checkerboard calibration).
        mask: optional bool (K,): correspondences to use (NaN ones are dropped anyway).
        init: a :class:`Pose` to start from instead of the linear start; it must put
            every used point in front of the camera (else ``ok`` is False).
        huber_px: None for least squares; a scale in pixels for Huber's loss, which
            limits what a few wrong correspondences pull (about 2-3 times the pixel noise;
            static).
        steps: L-BFGS steps (static).

    Returns:
        :class:`Calibration`. vmap it over sets of correspondences of one shape.
    """
    points = _as_float(points, "points", 3)
    pixels = _as_float(pixels, "pixels", 2).astype(points.dtype)
    if points.ndim != 2 or pixels.shape != points.shape[:1] + (2,):
        raise ValueError(f"points must be (K, 3) and pixels (K, 2), got {points.shape} and "
                         f"{pixels.shape}")
    if init is None and points.shape[0] < 6:
        raise ValueError(f"the linear start needs at least 6 correspondences, got "
                         f"{points.shape[0]}; give more or an init pose")
    if not (isinstance(steps, int) and steps >= 1):
        raise ValueError(f"steps must be a positive integer, got {steps!r}")
    if huber_px is not None and not float(huber_px) > 0:
        raise ValueError(f"huber_px must be positive or None, got {huber_px!r}")
    intr = _check_intrinsics(intrinsics, points.dtype)
    ok = jnp.all(jnp.isfinite(points), -1) & jnp.all(jnp.isfinite(pixels), -1)
    if mask is not None:
        mask = jnp.asarray(mask, bool)
        _same_shape(mask, ok, "mask and the correspondences (K,)")
        ok = ok & mask
    points = jnp.where(ok[:, None], points, 0.0)
    pixels = jnp.where(ok[:, None], pixels, 0.0)
    start = Pose.identity(points.dtype) if init is None else Pose(
        *(jnp.asarray(v, points.dtype) for v in init))
    return _calibrate(points, pixels, ok.astype(points.dtype), intr, start, steps=steps,
                      huber_px=None if huber_px is None else float(huber_px),
                      use_init=init is not None)


def calibration_covariance(points, intrinsics: Intrinsics, pose: Pose, pixel_std: float,
                           point_std: float = 0.0, mask=None):
    """What the noise allows: the first-order covariance (6, 6) of :func:`calibrate`'s
    least-squares pose.

    The pose error is ``(omega, dt)``: ``R_est = exp(omega) R`` (so ``|omega|`` is the
    rotation error, radians) and ``t_est = t + dt`` (metres). Each correspondence's pixel
    carries i.i.d. noise ``pixel_std`` per coordinate and its tracked point ``point_std``
    metres per coordinate, carried into the image by the projection's Jacobian; the
    covariance is the least-squares sandwich ``(J^T J)^-1 J^T S J (J^T J)^-1``.

    Args:
        points: float (K, 3) metres, the correspondences' tracked points.
        intrinsics, pose: the camera (the true one, or the fitted one).
        pixel_std: pixels; point_std: metres.
        mask: optional bool (K,), as in :func:`calibrate`.

    Returns:
        float (6, 6): rows and columns (omega_x, omega_y, omega_z, dt_x, dt_y, dt_z).
        ``sqrt(trace)`` of a 3x3 block is the expected RMS error of its part.
    """
    points = _as_float(points, "points", 3)
    if points.ndim != 2:
        raise ValueError(f"points must be (K, 3), got {points.shape}")
    keep = jnp.ones(points.shape[:1], bool) if mask is None else jnp.asarray(mask, bool)
    _same_shape(keep, points[:, 0], "mask and the points (K,)")
    return _covariance(points, _check_camera(Camera(intrinsics, pose), points.dtype), keep,
                       pixel_std, point_std)


@jax.jit
def _covariance(points, cam, keep, pixel_std, point_std):
    dtype = points.dtype
    rot = cam.pose.matrix()

    def pixels_of(delta, p):  # delta = (omega, dt) (6,), p (3,)
        r = rotvec_to_matrix(delta[:3]) @ rot
        return _project_camera_coords(r @ p + cam.pose.translation + delta[3:],
                                      cam.intrinsics)

    zero = jnp.zeros(6, dtype)
    j_pose = jax.vmap(jax.jacfwd(pixels_of), (None, 0))(zero, points)  # (K, 2, 6)
    j_point = jax.vmap(jax.jacfwd(pixels_of, 1), (None, 0))(zero, points)  # (K, 2, 3)
    keep = keep & jnp.all(jnp.isfinite(j_pose), (1, 2))
    j_pose = jnp.where(keep[:, None, None], j_pose, 0.0)
    j_point = jnp.where(keep[:, None, None], j_point, 0.0)
    s = pixel_std**2 * jnp.eye(2, dtype=dtype) + point_std**2 * j_point @ jnp.swapaxes(
        j_point, 1, 2)  # (K, 2, 2)
    jtj = jnp.einsum("kai,kaj->ij", j_pose, j_pose)
    middle = jnp.einsum("kai,kab,kbj->ij", j_pose, s, j_pose)
    inv = jnp.linalg.inv(jtj)
    return inv @ middle @ inv


# ---------------------------------------------------------------------------------------
# Overlay


def overlay(image, curve_px, markers_px=None, truth_px=None, *, size=None, path=None,
            ax=None, title=None):
    """A figure of an estimate drawn over an image, as the paper's Fig. 6(d).

    Args:
        image: (H, W) or (H, W, 3|4) array (floats in [0, 1] or uint8), or None for a
            blank canvas of ``size``.
        curve_px: (S, 2) pixels, the estimated centreline: red dots.
        markers_px: optional (N, 2) pixels, the estimated markers: open circles.
        truth_px: optional (N, 2) pixels, the true (or annotated) markers: crosses, with
            a line from each to its estimate where both are given.
        size: (width, height) pixels, for ``image=None``.
        path: where to save the figure (PNG, PDF, ... by its suffix), if given.
        ax: a matplotlib Axes to draw in (default a new figure).
        title: the axes' title.

    Returns:
        The matplotlib Figure (close it when done). NaN points are not drawn. Needs
        matplotlib (``pip install dlojax[plot]``).
    """
    curve = np.asarray(curve_px, float)
    if curve.ndim != 2 or curve.shape[-1] != 2:
        raise ValueError(f"curve_px must have shape (S, 2), got {curve.shape}")
    pts = {}
    for name, v in (("markers_px", markers_px), ("truth_px", truth_px)):
        if v is not None:
            pts[name] = np.asarray(v, float)
            if pts[name].ndim != 2 or pts[name].shape[-1] != 2:
                raise ValueError(f"{name} must have shape (N, 2), got {pts[name].shape}")
    if image is None:
        if size is None:
            raise ValueError("overlay needs an image or a size=(width, height)")
        w, h = size
    else:
        image = np.asarray(image)
        if image.ndim not in (2, 3):
            raise ValueError(f"image must be (H, W) or (H, W, C), got {image.shape}")
        h, w = image.shape[:2]
    import matplotlib.pyplot as plt

    if ax is None:
        fig, ax = plt.subplots(figsize=(8, 8 * h / w))
    else:
        fig = ax.figure
    if image is not None:
        ax.imshow(image, cmap="gray" if image.ndim == 2 else None, interpolation="nearest")
    ax.set_xlim(-0.5, w - 0.5)
    ax.set_ylim(h - 0.5, -0.5)  # rows down, as in the image
    ax.set_aspect("equal")
    ax.scatter(*curve.T, s=4, color="red", label="estimate (centreline)", zorder=3)
    est, true = pts.get("markers_px"), pts.get("truth_px")
    if est is not None:
        ax.scatter(*est.T, s=40, facecolors="none", edgecolors="yellow", linewidths=1.2,
                   label="estimated markers", zorder=4)
    if true is not None:
        ax.scatter(*true.T, s=40, marker="x", color="cyan", linewidths=1.2,
                   label="true markers", zorder=5)
    if est is not None and true is not None and est.shape == true.shape:
        from matplotlib.collections import LineCollection

        ax.add_collection(LineCollection(np.stack([est, true], 1), colors="white",
                                         linewidths=0.8, zorder=4))
    ax.legend(loc="upper right", fontsize=8)
    if title:
        ax.set_title(title)
    if path is not None:
        fig.savefig(path, dpi=120, bbox_inches="tight")
    return fig
