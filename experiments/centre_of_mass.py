"""Centre of mass of the estimated cable against the simulator's, per marker count N.

    python3 -m experiments.centre_of_mass [--episodes 8] [--frames 25] [--seed 0]

The paper's cable (1 m, 128 segments, 0.1 kg/m) is simulated by :mod:`dlojax.sim` while
its base sways and its free end is flicked; N markers evenly spaced over the whole cable
are seen by the tracker model (0.25 mm noise, shuffled rows), with no marker hidden or
with 10 % hidden in bursts (end markers included), then labelled and reconstructed by
:func:`dlojax.estimate` (the anchor: the clamped end). The truth is the simulator's own
centre of mass: its nodes weighted by their lumped masses (half a segment at each end).

Columns: the error of :func:`dlojax.load.centre_of_mass` on the estimated centerline
(median, mean and 95th percentile over the frames the estimator calls ok, mm); beside it,
on the polyline through the estimated markers alone (what the spline adds), and on the
polyline through the true markers (what N straight chords can give at best, no estimator
involved). A frame in doubt or not labelled is counted in 'not ok' and left out; the
frames labelled wrong among the ok ones are counted too. Writes
experiments/results/centre_of_mass.md.
"""

from __future__ import annotations

import argparse
import time

import jax
import numpy as np

import dlojax
from dlojax import sim
from dlojax.load import centre_of_mass
from dlojax.sensor import TrackerModel
from dlojax.spec import DLOSpec
from experiments import _common as C

NS = (8, 16, 32)
HIDDEN = (0.0, 0.1)


def true_centre(nodes, model):
    """The simulator's centre of mass: nodes (B, P, 3) weighted by their lumped masses."""
    w = np.full(model.n_nodes, model.segment_length)
    w[[0, -1]] *= 0.5
    return np.einsum("p,bpk->bk", w, nodes) / w.sum()


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--episodes", type=int, default=8)
    ap.add_argument("--frames", type=int, default=25)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    t0 = time.perf_counter()
    res = C.recordings(jax.random.PRNGKey(args.seed), args.episodes, args.frames, dt=0.05,
                       substeps=25, settle=0.5)
    nodes = np.asarray(C.flat(res.positions), np.float64)
    truth = true_centre(nodes, C.MODEL)
    # the trapezoid on the simulator's own nodes: what the integration alone costs
    own = np.linalg.norm(np.asarray(centre_of_mass(nodes)) - truth, axis=-1) * 1e3
    anchor = C.flat(res.base_position)
    t_sim = time.perf_counter() - t0
    rows, tails = [], []

    def error(points):  # (F, K, 3) -> (F,) mm: each frame's centre of mass against truth
        com = np.asarray(centre_of_mass(points), np.float64)
        return np.linalg.norm(com - truth, axis=-1) * 1e3

    for n in NS:
        spec = DLOSpec(n, C.MODEL.length / (n - 1))
        for hide in HIDDEN:
            tracker = TrackerModel(noise_std=0.25e-3, hide_fraction=hide)
            key = jax.random.PRNGKey(1000 * args.seed + 10 * n + int(hide * 10))
            obs, true_markers = sim.observe(key, res, spec, C.MODEL, tracker)
            t1 = time.perf_counter()
            est = dlojax.estimate(C.flat(obs.points), spec, anchor=anchor)
            ok = np.asarray(est.ok)
            wrong = ok & ~np.all(np.asarray(est.order) == np.asarray(C.flat(obs.order)), 1)

            chords = error(np.asarray(C.flat(true_markers), np.float64))
            visible = np.asarray(C.flat(obs.visible))
            hidden = 1.0 - float(np.mean(visible))
            curve = error(est.curve)
            if hide:  # the free end hidden: the spline reaches past the last seen marker
                end = ok & ~visible[:, -1]
                worst = ok & (curve >= np.percentile(curve[ok], 95))
                tails.append((n, int(end.sum()), np.median(curve[end]), np.mean(curve[end]),
                              np.median(curve[ok & ~end]), np.mean(curve[ok & ~end]),
                              int((worst & end).sum()), int(worst.sum())))
            rows.append((n, hidden, curve[ok], error(est.markers)[ok], chords,
                         int((~ok).sum()), int(wrong.sum()), time.perf_counter() - t1))

    def spread(mm):
        return f"{np.median(mm):.2f} / {np.mean(mm):.2f} / {np.percentile(mm, 95):.2f}"

    lines = ["| N | hidden | centerline (mm) | estimated markers' polyline (mm) | true "
             "markers' polyline (mm) | frames ok | not ok | ok, labelled wrong |",
             "|" + "---|" * 8]
    for n, hidden, cs, ps, ts, bad, wrong, _ in rows:
        lines.append(f"| {n} | {100 * hidden:.1f} % | {spread(cs)} | {spread(ps)} | "
                     f"{spread(ts)} | {len(cs)} | {bad} | {wrong} |")
    notes = ("Each error column: median / mean / 95th percentile over the frames, of the "
             "distance between a frame's centre of mass and the simulator's. "
             f"{args.episodes} simulated episodes x {args.frames} frames a cell (moving base, "
             f"flicks of the free end; {len(truth)} frames), tracker noise 0.25 mm, hidden "
             "markers in bursts where the column says; seed "
             f"{args.seed}. The centerline is the estimate's 128 samples; the error of the "
             "same trapezoid on the simulator's own 129 nodes is "
             f"{np.max(own) * 1e3:.2f} µm at most. With markers hidden, the frames whose "
             "free-end marker is hidden (the spline reaching past the last seen marker) "
             "against the others, median / mean: "
             + ", ".join(f"N = {n}: {a:.2f} / {b:.2f} mm ({k} frames, {we} of the {w} "
                         f"worst 5 %) against {c:.2f} / {d:.2f} mm"
                         for n, k, a, b, c, d, we, w in tails)
             + f". Simulation {t_sim:.0f} s; estimation "
             + ", ".join(f"N={r[0]}{' hidden' if r[1] else ''}: {r[-1]:.0f} s" for r in rows)
             + f" (incl. compilation). `{C.command_line('centre_of_mass', argv)}`")
    C.write("centre_of_mass", "Centre of mass against the simulator's (1 m cable)",
            "\n".join(lines), notes)


if __name__ == "__main__":
    main()
