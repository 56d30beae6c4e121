"""Recordings over time for evaluating tracking: cables moving, seen by a tracker whose
faults last (markers hidden for a while, a tool passing by).

- :func:`dragged`: a cable on a table (the loops or serpentines of :mod:`dlojax.families`)
  pulled by its clamp end along its own path at a constant speed, so that every marker
  travels along the laid-out curve and passes through its crossings;
- :func:`swung`: a hanging cable from :mod:`dlojax.sim`, its base swaying and moving like
  a robot flange and its free end flicked;
- :func:`observe`: tracker detections of a recording's markers, with occlusions that
  last (bursts of consecutive slots hidden for up to a second, or one marker hidden for
  seconds), a rigid tool's markers passing close, line-of-sight merges that come and go.

Shapes: ``R`` recordings, ``T`` frames, ``N`` markers, ``M`` rows. Metres, seconds.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from dlojax import families, sensor, shapes, sim

__all__ = ["Recording", "dragged", "swung", "Faults", "observe"]


class Recording(NamedTuple):
    """True motion of R cables over T frames.

    Attributes:
        markers: (R, T, N, 3) metres, slot order.
        anchor: (R, T, 3) metres: where slot 0 sits (the clamp) in each frame.
        rate: frames a second.
        spacing: the nominal spacing, metres (what a user tells the labeler).
    """

    markers: np.ndarray
    anchor: np.ndarray
    rate: float
    spacing: float


def dragged(key, n_recordings: int, n_frames: int, n_markers: int, family: str = "loops",
            *, rate: float = 60.0, speed=(0.05, 0.20), length: float = 1.0) -> Recording:
    """Cables on a table pulled by slot 0 along their own path.

    Each recording lays out a ``family`` curve (``"loops"``, ``"tight-loops"`` or
    ``"serpentine"``, with the develop ranges of :mod:`dlojax.families`) long enough for
    the whole pull, and moves the cable along it at a speed uniform in ``speed`` m/s: the
    marker at arc s sits at path arc ``s + pull - v t``, where ``pull = v T / rate``.

    Returns:
        :class:`Recording` (markers (R, T, N, 3)); the anchor is slot 0's true position.
    """
    k_shape, k_speed = jax.random.split(key)
    v = np.asarray(jax.random.uniform(k_speed, (n_recordings,), minval=speed[0],
                                      maxval=speed[1]))
    dur = n_frames / float(rate)
    pull = float(np.max(v) * dur)
    total = length + pull
    n_total = int(np.ceil((n_markers - 1) * total / length)) + 1
    ranges = {"loops": families.LOOPS_DEVELOP, "tight-loops": families.TIGHT_LOOPS_DEVELOP}
    if family in ranges:
        # as many markers on the whole path as at the cable's spacing: the loops' filter
        # of markers a loop is judged at that spacing
        sc = families.loops(k_shape, n_recordings, n_total, ranges[family], length=total,
                            n_points=1025)
    elif family == "serpentine":
        sc = families.serpentine(k_shape, n_recordings, n_total, length=total, n_points=1025)
    else:
        raise ValueError(f"family must be loops, tight-loops or serpentine, got {family!r}")
    t = np.arange(n_frames) / float(rate)
    s = np.linspace(0.0, length, n_markers)
    lead = pull - v[:, None] * t[None, :]  # (R, T) path arc of slot 0
    arcs = lead[:, :, None] + s[None, None, :]  # (R, T, N)
    curve = jnp.asarray(sc.curve)
    mk = jax.vmap(lambda c, a: shapes.markers_on(jnp.broadcast_to(c, (a.shape[0],) + c.shape),
                                                 a))(curve, jnp.asarray(arcs, curve.dtype))
    mk = np.asarray(mk)
    return Recording(mk, mk[:, :, 0].copy(), float(rate), length / (n_markers - 1))


def swung(key, n_recordings: int, n_frames: int, n_markers: int, *, rate: float = 60.0,
          length: float = 1.0, whip: float = 0.03, sway: float = 0.1) -> Recording:
    """Hanging cables simulated by :mod:`dlojax.sim`: the base sways (amplitude up to
    ``sway`` m a wave) and makes two robot-like moves; the free end gets three impulses
    up to ``whip`` N s (a flick of the hand)."""
    kb, ki = jax.random.split(key)
    model = sim.CableModel(length=length)
    dur = n_frames / float(rate)
    base = sim.random_base(kb, n_recordings, moves=2, duration=dur, amplitude=sway,
                           rot_amplitude=0.5, frequency=(0.3, 1.2))
    imp = sim.random_impulses(ki, n_recordings, n_impulses=3, duration=dur, max_impulse=whip)
    res = sim.simulate(model, sim.straight(model, base), n_frames=n_frames, dt=1.0 / rate,
                       substeps=max(2, int(round(1200 / rate))), base=base, impulses=imp)
    s = np.linspace(0.0, length, n_markers)
    mk = np.asarray(sim.markers_at(res.positions, s, model))
    return Recording(mk, np.asarray(res.base_position), float(rate), length / (n_markers - 1))


class Faults(NamedTuple):
    """What goes wrong at the tracker, over time.

    Attributes:
        noise_std: per coordinate, metres.
        hidden: expected fraction of marker-frames hidden, by bursts: each burst hides
            1 to ``burst_slots`` consecutive slots for a duration uniform up to
            ``burst_seconds``.
        burst_slots, burst_seconds: as above.
        long_hidden: seconds one marker (a random interior slot) is hidden, starting a
            quarter into the recording; 0 for none.
        tool_markers: markers of a rigid tool passing the cable (0 for none): it moves
            in a straight line at 0.2 m/s passing within 2-10 cm of the cable's middle.
        merge_fraction: probability per frame of a line-of-sight merge (as
            :class:`dlojax.sensor.TrackerModel`).
    """

    noise_std: float = 0.25e-3
    hidden: float = 0.0
    burst_slots: int = 3
    burst_seconds: float = 1.0
    long_hidden: float = 0.0
    tool_markers: int = 0
    merge_fraction: float = 0.0


def _occlusions(rng, r, t, n, rate, f: Faults):
    hid = np.zeros((r, t, n), bool)
    if f.hidden > 0:
        mean_slots = (1 + f.burst_slots) / 2
        mean_frames = max(f.burst_seconds * rate / 2, 1.0)
        per_frame = f.hidden * n / (mean_slots * mean_frames)
        for i in range(r):
            for start in np.flatnonzero(rng.random(t) < per_frame):
                k = rng.integers(1, f.burst_slots + 1)
                s0 = rng.integers(0, n - k + 1)
                d = max(1, int(rng.random() * f.burst_seconds * rate))
                hid[i, start:start + d, s0:s0 + k] = True
    if f.long_hidden > 0:
        d = int(f.long_hidden * rate)
        for i in range(r):
            k = rng.integers(1, n - 1)
            hid[i, t // 4:t // 4 + d, k] = True
    return hid


def _tool(rng, markers, rate, k):
    """Tool markers (R, T, k, 3): a rigid cluster moving past the cable's middle."""
    r, t, n = markers.shape[:3]
    mid = markers[:, t // 2, n // 2]
    offs = rng.normal(0, 0.02, (r, 1, k, 3))
    side = rng.normal(0, 1, (r, 3))
    side /= np.linalg.norm(side, axis=-1, keepdims=True)
    dist = rng.uniform(0.02, 0.10, (r, 1))
    direction = rng.normal(0, 1, (r, 3))
    direction -= np.sum(direction * side, -1, keepdims=True) * side
    direction /= np.linalg.norm(direction, axis=-1, keepdims=True)
    tt = (np.arange(t) - t / 2) / rate
    centre = (mid + dist * side)[:, None, :] + 0.2 * tt[None, :, None] * direction[:, None, :]
    return centre[:, :, None, :] + offs


def observe(key, rec: Recording, faults: Faults = Faults()):
    """Tracker detections of a recording: ``(points (R, T, M, 3), labels (R, T, M),
    order (R, T, N))`` with the conventions of :class:`dlojax.sensor.Observation`
    (rows shuffled in every frame, NaN rows empty; the tool's rows and merged detections
    labelled -1)."""
    mk = np.asarray(rec.markers)
    r, t, n = mk.shape[:3]
    seed = int(jax.random.randint(key, (), 0, 2**31 - 1))
    rng = np.random.default_rng(seed)
    obs = sensor.observe(key, jnp.asarray(mk.reshape(-1, n, 3), jnp.float32),
                         sensor.TrackerModel(noise_std=float(faults.noise_std),
                                             merge_fraction=faults.merge_fraction,
                                             pad_last=True, n_rows=n))
    pts = np.asarray(obs.points).reshape(r, t, n, 3)
    lab = np.asarray(obs.labels).reshape(r, t, n)
    hid = _occlusions(rng, r, t, n, rec.rate, faults)
    gone = np.take_along_axis(hid, np.clip(lab, 0, None), 2) & (lab >= 0)
    pts = np.where(gone[..., None], np.nan, pts)
    lab = np.where(gone, -1, lab)
    if faults.tool_markers:
        tool = _tool(rng, mk, rec.rate, faults.tool_markers)
        tool = tool + rng.normal(0, faults.noise_std, tool.shape)
        pts = np.concatenate([pts, tool], 2)
        lab = np.concatenate([lab, np.full(tool.shape[:3], -1, lab.dtype)], 2)
    m = pts.shape[2] + 2
    pts = np.concatenate([pts, np.full((r, t, 2, 3), np.nan)], 2)
    lab = np.concatenate([lab, np.full((r, t, 2), -1, lab.dtype)], 2)
    perm = np.argsort(rng.random((r, t, m)), -1)
    pts = np.take_along_axis(pts, perm[..., None], 2).astype(np.float32)
    lab = np.take_along_axis(lab, perm, 2).astype(np.int32)
    hit = lab[..., None, :] == np.arange(n)[:, None]  # (R, T, N, M)
    order = np.where(hit.any(-1), hit.argmax(-1), -1).astype(np.int32)
    return pts, lab, order

