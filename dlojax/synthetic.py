"""Synthetic recordings with their ground truth, for ``dlojax simulate`` and the demo.

A recording is a cable shape per frame (from :mod:`dlojax.shapes`), its markers at the
spec's arc lengths, and what a tracker reports of them (:mod:`dlojax.sensor`: noise,
hidden markers, spurious detections, shuffled rows, NaN padding). The truth is saved in
the estimate's layout (``order``, ``labels``, ``markers``, ``curve``), so that an estimate
and its truth are compared field by field.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

__all__ = ["SyntheticRecording", "make_recording", "moving_centerlines", "dynamic_centerlines"]


class SyntheticRecording(NamedTuple):
    """A simulated recording and its truth (numpy arrays, metres).

    Attributes:
        points: (T, M, 3) detections as the tracker reports them, NaN rows where nothing.
        markers: (T, N, 3) true marker positions.
        curve: (T, P, 3) true centerline, P points evenly spaced in arc length from slot 0.
        order: int32 (T, N) row of each slot's detection, -1 where hidden.
        labels: int32 (T, M) true slot of each row, -1 for spurious and empty rows.
        visible: bool (T, N) the marker was seen.
        anchor: (T, 3) the fixed end (slot 0's end of the centerline).
        spacing: arc length between neighbouring markers.
        length: total arc length of the cable.
    """

    points: np.ndarray
    markers: np.ndarray
    curve: np.ndarray
    order: np.ndarray
    labels: np.ndarray
    visible: np.ndarray
    anchor: np.ndarray
    spacing: float
    length: float

    def truth(self) -> dict[str, np.ndarray]:
        """The ground truth as a dict in the estimate's layout (plus visible, spacing...)."""
        d = self._asdict()
        d.pop("points")
        d["ok"] = np.ones(self.points.shape[0], bool)
        return {k: np.asarray(v) for k, v in d.items()}

    def save_truth(self, path, units: str = "m") -> None:
        """Writes :meth:`truth` to ``.npz``, positions in ``units`` (``"m"`` or ``"mm"``)."""
        from dlojax.io import UNITS

        scale = 1.0 / UNITS[units]
        d = self.truth()
        for k in ("markers", "curve", "anchor", "spacing", "length"):
            d[k] = d[k] * scale
        np.savez(path, units=np.array(units), **d)


def _rotation(axis: np.ndarray, angle: np.ndarray) -> np.ndarray:
    """Rotations (T, 3, 3) about unit axes (T, 3) by angles (T,) (Rodrigues)."""
    k = axis / np.linalg.norm(axis, axis=-1, keepdims=True)
    kx = np.zeros(k.shape[:-1] + (3, 3))
    kx[..., 0, 1], kx[..., 0, 2], kx[..., 1, 2] = -k[..., 2], k[..., 1], -k[..., 0]
    kx = kx - np.swapaxes(kx, -1, -2)
    s, c = np.sin(angle)[..., None, None], np.cos(angle)[..., None, None]
    return np.eye(3) + s * kx + (1 - c) * kx @ kx


def moving_centerlines(n_frames: int, length: float = 1.0, n_points: int = 257, seed: int = 0,
                       period: float = 200.0) -> np.ndarray:
    """A cable bending and swinging smoothly over time, its base moving like a robot's flange.

    The shape is a circular arc of exact length whose curvature oscillates (from nearly
    straight to about a third of a turn), turned and carried by a slow rigid motion.

    Returns:
        (T, P, 3) centerlines, metres, point 0 at the base.
    """
    from dlojax import shapes

    rng = np.random.default_rng(seed)
    t = np.arange(n_frames, dtype=np.float64) / period
    phase = rng.uniform(0, 2 * np.pi, size=3)
    # Curvature in rad per metre of cable: total bend angle from 0.2 to 2.2 rad.
    bend = 1.2 + 1.0 * np.sin(2 * np.pi * t + phase[0])
    curve = np.asarray(shapes.arc(curvature=bend / length, length=length, n_points=n_points))
    if curve.shape[0] != n_frames:
        curve = np.broadcast_to(curve, (n_frames,) + curve.shape[1:])
    axis = np.stack([np.sin(0.7 * t + phase[1]), np.cos(0.7 * t + phase[1]), 0.5 + 0 * t], -1)
    rot = _rotation(axis, 0.6 * np.sin(2 * np.pi * 0.5 * t + phase[2]))
    base = 0.1 * length * np.stack([np.sin(2 * np.pi * 0.3 * t), np.cos(2 * np.pi * 0.2 * t) - 1,
                                    0.5 * np.sin(2 * np.pi * 0.4 * t)], -1)
    curve = curve - curve[:, :1]
    return np.einsum("tij,tpj->tpi", rot, curve) + base[:, None]


def dynamic_centerlines(n_frames: int, length: float = 1.0, seed: int = 0, dt: float = 0.01):
    """The cable simulated by :mod:`dlojax.sim`: hanging from a base that sways and moves
    like a robot's flange, its free end flicked now and then.

    Returns:
        (T, P, 3) node positions, metres, node 0 at the base (P = segments + 1).
    """
    import jax

    from dlojax import sim

    model = sim.CableModel(length=length)
    kb, ki = jax.random.split(jax.random.PRNGKey(seed + 1))
    duration = n_frames * dt
    base = sim.random_base(kb, 1, moves=2, duration=duration, amplitude=0.1,
                           rot_amplitude=0.5, frequency=(0.3, 1.2))
    imp = sim.random_impulses(ki, 1, n_impulses=3, duration=duration, max_impulse=0.03)
    res = sim.simulate(model, sim.straight(model, base), n_frames=n_frames, dt=dt,
                       substeps=10, base=base, impulses=imp)
    return np.asarray(res.positions, dtype=np.float64).reshape(n_frames, -1, 3)


def make_recording(
    seed: int = 0,
    n_frames: int = 200,
    n_markers: int = 16,
    length: float = 1.0,
    motion: str = "moving",
    noise_std: float = 0.25e-3,
    hide_fraction: float = 0.1,
    n_outliers: int = 1,
    n_points: int = 257,
) -> SyntheticRecording:
    """Simulates a cable seen by an optical tracker.

    Args:
        seed: random seed (shapes, noise, occlusion, outliers).
        n_frames: T.
        n_markers: N, evenly spaced in arc length, slot 0 at the base.
        length: cable length, metres.
        motion: ``"moving"`` (see :func:`moving_centerlines`), ``"dynamic"`` (the
            physical simulator, see :func:`dynamic_centerlines`; ``n_points`` is then the
            simulator's node count) or ``"static"`` (one random smooth shape, seen T times
            with fresh noise).
        noise_std: tracker noise per coordinate, metres (Polaris-class: 0.25 mm).
        hide_fraction: expected fraction of hidden markers (in bursts).
        n_outliers: spurious detections per frame at most.
        n_points: P, points of the true centerline.
    """
    import jax

    from dlojax import sensor, shapes
    from dlojax.spec import DLOSpec

    if motion not in ("moving", "dynamic", "static"):
        raise ValueError(f"motion must be 'moving', 'dynamic' or 'static', got {motion!r}")
    spec = DLOSpec(n_markers=int(n_markers), spacing=length / (n_markers - 1))
    key_shape, key_obs = jax.random.split(jax.random.PRNGKey(seed))
    if motion == "moving":
        curve = moving_centerlines(n_frames, length, n_points, seed)
    elif motion == "dynamic":
        curve = dynamic_centerlines(n_frames, length, seed)
    else:
        one = np.asarray(shapes.smooth(key_shape, 1, length=length, n_points=n_points))
        curve = np.repeat(one, n_frames, axis=0)
    markers = np.asarray(shapes.markers_on(curve, spec.arclengths))
    model = sensor.TrackerModel(noise_std=noise_std, hide_fraction=hide_fraction,
                                n_ghosts=int(n_outliers))
    obs = sensor.observe(key_obs, markers, model, curve=curve)
    return SyntheticRecording(
        points=np.asarray(obs.points, dtype=np.float64),
        markers=markers,
        curve=curve,
        order=np.asarray(obs.order, dtype=np.int32),
        labels=np.asarray(obs.labels, dtype=np.int32),
        visible=np.asarray(obs.visible, dtype=bool),
        anchor=curve[:, 0].copy(),
        spacing=float(length / (n_markers - 1)),
        length=float(length),
    )
