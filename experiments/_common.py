"""Shared pieces of the paper's experiments: simulated recordings, the labelers compared,
and writing results.

Everything here runs on the dynamic simulator (:mod:`dlojax.sim`) and the tracker model
(:mod:`dlojax.sensor`); PCLG is :func:`dlojax.labeling.label` followed by
:func:`dlojax.reconstruction.reconstruct`.
"""

from __future__ import annotations

import os
import shlex
import sys

import jax
import jax.numpy as jnp
import numpy as np

from dlojax import sim
from dlojax.spec import labels_from_order, slot_points

RESULTS = os.path.join("experiments", "results")
MODEL = sim.CableModel()  # the paper's cable: 1 m, r = 5 mm, 128 segments


def recordings(key, n_episodes, n_frames, *, moving=True, dt=0.02, substeps=20, settle=0.0):
    """Simulated recordings of the full cable, (E, T, P, 3) in a SimResult.

    moving: the base sways and moves like a robot flange and the free end is flicked
    (the paper's "moving" case, and Table II's "moved under impulses on the end"); else
    the base is fixed, its clamp pointing the cable in a random direction up to 0.6 pi
    from straight down, and the cable is recorded after ``settle`` seconds as it comes to
    rest (the "static" case).
    """
    kb, ki, kd = jax.random.split(key, 3)
    duration = n_frames * dt + settle
    if moving:
        base = sim.random_base(kb, n_episodes, moves=2, duration=duration, amplitude=0.1,
                               rot_amplitude=0.5, frequency=(0.3, 1.2))
        imp = sim.random_impulses(ki, n_episodes, n_impulses=3, duration=duration,
                                  max_impulse=0.03)
    else:
        angle = jax.random.uniform(kd, (n_episodes,), maxval=0.6 * jnp.pi)
        phi = jax.random.uniform(ki, (n_episodes,), maxval=2 * jnp.pi)
        d = jnp.stack([jnp.sin(angle) * jnp.cos(phi), jnp.sin(angle) * jnp.sin(phi),
                       -jnp.cos(angle)], -1)
        base = sim.BaseTrajectory.fixed(jnp.broadcast_to(jnp.array([0.0, 0.0, 1.2]),
                                                         (n_episodes, 3)), d)
        imp = None
    skip = int(round(settle / dt))
    res = sim.simulate(MODEL, sim.straight(MODEL, base), n_frames=n_frames + skip, dt=dt,
                       substeps=substeps, base=base, impulses=imp)
    if skip:
        res = res._replace(positions=res.positions[:, skip:], times=res.times[skip:],
                           base_position=res.base_position[:, skip:],
                           base_rotation=res.base_rotation[:, skip:],
                           kinetic_energy=res.kinetic_energy[:, skip:])
    return res


def flat(a):
    """(E, T, ...) -> (E*T, ...)."""
    a = jnp.asarray(a)
    return a.reshape((-1,) + a.shape[2:])


def gather(points, order):
    """Detections at each slot, (B, N, 3), NaN where the order says -1."""
    return np.asarray(slot_points(points, order))


def labels_of(order, n_rows):
    """Row labels (B, M) from an order (B, N): slot of each row, -1 elsewhere."""
    return np.asarray(labels_from_order(order, n_rows))


def no_labeling(points, spec):
    """"No labeling": the first N detections in the order the tracker reports them."""
    from dlojax.baselines import label_none

    return np.asarray(label_none(points, spec).order)


def naive_labeling(points, spec, anchor):
    """Naive sorting (Ge et al.), :func:`dlojax.baselines.label_naive`: from the detection
    nearest the anchor, repeatedly the nearest unused detection within 1.25 spacings;
    slots are consecutive, so a hidden marker shifts every later slot and a ghost within
    reach is taken for a marker."""
    from dlojax.baselines import label_naive

    return np.asarray(label_naive(points, spec, anchor=anchor).order)


def pclg(points, spec, anchor, samples=128, options=None):
    """PCLG labeling (``options``: a LabelOptions, None for the defaults) and
    reconstruction. Returns (order, markers, curve, ok)."""
    from dlojax.labeling import DEFAULT_OPTIONS, label
    from dlojax.reconstruction import reconstruct

    lab = label(points, spec, anchor=anchor, options=options or DEFAULT_OPTIONS)
    markers, curve, diag = reconstruct(points, lab.order, spec, samples=samples)
    return np.asarray(lab.order), markers, curve, np.asarray(lab.ok) & np.asarray(diag.ok)


def plain_spline(points, order, s, samples=257):
    """The oracle's curve: scipy's natural ``CubicSpline`` in arc length through each
    frame's observed slots, evaluated at ``samples`` parameters from ``s[0]`` to ``s[-1]``
    (past a hidden end, the spline's own end cubic continues), frame by frame in Python.

    points (B, M, 3), order int (B, N) (-1 hidden), s (N,) -> (B, samples, 3), NaN for
    frames with fewer than two observed slots.
    """
    from scipy.interpolate import CubicSpline

    pts, order, s = np.asarray(points), np.asarray(order), np.asarray(s)
    q = np.linspace(s[0], s[-1], samples)
    out = np.full((len(pts), samples, 3), np.nan)
    for i, o in enumerate(order):
        keep = o >= 0
        if keep.sum() >= 2:
            out[i] = CubicSpline(s[keep], pts[i, o[keep]], bc_type="natural")(q)
    return out


def pm(s, scale=1.0, digits=2):
    """'mean ± std' of a metrics.summarize dict."""
    return f"{s['mean'] * scale:.{digits}f} ± {s['std'] * scale:.{digits}f}"


def write(name, title, table, notes=""):
    """Print the markdown table and write it to experiments/results/NAME.md."""
    os.makedirs(RESULTS, exist_ok=True)
    text = f"# {title}\n\n{table}\n" + (f"\n{notes}\n" if notes else "")
    with open(os.path.join(RESULTS, name + ".md"), "w") as f:
        f.write(text)
    print(text)


def plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as pyplot

    return pyplot


def command_line(module, argv=None):
    """How the experiment ``module`` was run, for its table's header: ``python3 -m
    experiments.<module>`` and its arguments (``argv``, default the process's)."""
    args = sys.argv[1:] if argv is None else list(argv)
    return f"python3 -m experiments.{module}" + (" " + shlex.join(args) if args else "")
