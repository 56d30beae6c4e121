"""Table II of the paper: length and cross-section error with N = 8, 16, 32 markers.

    PYTHONPATH=. python -m experiments.table2 [--episodes 50] [--frames 20]

The paper's cable (1 m, r = 5 mm, 128 segments) is simulated by :mod:`dlojax.sim` while
its base sways and moves and its free end is flicked; N markers evenly spaced along the
whole cable are seen by the tracker model (0.25 mm noise, shuffled), labelled by PCLG and
reconstructed (spline + refinement). Length error: the estimated centerline's length
against the true cable's, in percent; cross-section error: mean distance between the
estimated and true centerline at the same fraction of arc length, per frame.
Writes experiments/results/table2.md and table2.png.
"""

from __future__ import annotations

import argparse
import os
import time

import jax
import numpy as np

from dlojax import metrics, sim
from dlojax.spec import DLOSpec
from experiments import _common as C

PAPER = {8: (1.30, 0.47, 2.45, 2.19, 1.08, 4.86), 16: (0.99, 0.34, 1.55, 2.01, 0.99, 3.73),
         32: (0.92, 0.35, 1.49, 2.13, 0.51, 3.44)}


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--episodes", type=int, default=50)
    ap.add_argument("--frames", type=int, default=20)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    t0 = time.perf_counter()
    res = C.recordings(jax.random.PRNGKey(args.seed), args.episodes, args.frames, dt=0.05,
                       substeps=25, settle=0.5)
    truth = np.asarray(C.flat(res.positions))
    true_len = np.asarray(metrics.curve_length(truth))
    anchor = C.flat(res.base_position)
    t_sim = time.perf_counter() - t0
    rows, examples = [], {}
    for n in (8, 16, 32):
        spec = DLOSpec(n, C.MODEL.length / (n - 1))
        obs, _ = sim.observe(jax.random.PRNGKey(100 + n), res, spec, C.MODEL)
        points = C.flat(obs.points)
        t1 = time.perf_counter()
        order, markers, curve, ok = C.pclg(points, spec, anchor)
        dt_est = time.perf_counter() - t1
        exact = np.asarray(metrics.order_accuracy(order, C.flat(obs.order)).frame_exact)
        le = metrics.summarize(metrics.length_error(curve, true_len), ok)
        cs = metrics.cross_section_error(curve, truth)
        cm = metrics.summarize(cs.per_frame, ok)
        cx = metrics.summarize(cs.per_frame_max, ok)
        rows.append((n, le, cm, cx, exact.mean(), ok.mean(), dt_est, len(ok)))
        examples[n] = np.asarray(curve)
    p = PAPER
    lines = ["| N | ε_l (%) ours | ε_l (%) paper | max ε_l ours / paper | ε_d (mm) ours "
             "| ε_d (mm) paper | max ε_d ours / paper | worst point (mm) | frames exactly "
             "labelled | frames |",
             "|" + "---|" * 10]
    for n, le, cm, cx, ex, okf, _, b in rows:
        q = p[n]
        lines.append(
            f"| {n} | {C.pm(le)} | {q[0]:.2f} ± {q[1]:.2f} | {le['max']:.2f} / {q[2]:.2f} "
            f"| {C.pm(cm, 1e3)} | {q[3]:.2f} ± {q[4]:.2f} | {cm['max'] * 1e3:.2f} / "
            f"{q[5]:.2f} | {cx['max'] * 1e3:.2f} | {ex:.3f} | {b} ({okf:.1%} ok) |")
    notes = (f"{args.episodes} simulated episodes x {args.frames} frames (moving base, "
             f"flicks of the free end), tracker noise 0.25 mm, no occlusion; seed "
             f"{args.seed}. ε_d per frame is the mean over the centerline; its max is over "
             f"frames; 'worst point' is the largest single-point distance. Simulation "
             f"{t_sim:.0f} s; PCLG + reconstruction " + ", ".join(
                 f"N={r[0]}: {r[6]:.0f} s" for r in rows) + " (incl. compilation).")
    C.write("table2", "Table II: length and cross-section error (simulated cable)",
            "\n".join(lines), notes)
    _plot(res, truth, examples, rows)


def _plot(res, truth, examples, rows):
    plt = C.plt()
    fig = plt.figure(figsize=(11, 4.5))
    ax = fig.add_subplot(1, 2, 1, projection="3d")
    k = int(np.argmax(np.ptp(truth[:, :, 0], axis=1)))  # a strongly bent frame
    ax.plot(*truth[k].T, color="0.6", lw=5, alpha=0.6, label="simulated cable")
    for n, c in zip((8, 16, 32), ("C3", "C1", "C0")):
        ax.plot(*examples[n][k].T, color=c, lw=1.2, label=f"estimate, N={n}")
    span = np.ptp(truth[k], axis=0)
    ax.set_box_aspect(np.maximum(span, 0.05 * span.max()))
    ax.legend(fontsize=7, loc="upper left")
    ax.set_title(f"frame {k}")
    ax2 = fig.add_subplot(1, 2, 2)
    x = np.arange(3)
    ours = [r[2]["mean"] * 1e3 for r in rows]
    ours_s = [r[2]["std"] * 1e3 for r in rows]
    ax2.bar(x - 0.2, ours, 0.4, yerr=ours_s, label="dlojax (simulated here)", color="C0")
    ax2.bar(x + 0.2, [PAPER[n][3] for n in (8, 16, 32)], 0.4,
            yerr=[PAPER[n][4] for n in (8, 16, 32)], label="paper (Unity)", color="0.6")
    ax2.set_xticks(x, ["N=8", "N=16", "N=32"])
    ax2.set_ylabel("cross-section error (mm)")
    ax2.legend()
    fig.tight_layout()
    fig.savefig(os.path.join(C.RESULTS, "table2.png"), dpi=120)


if __name__ == "__main__":
    main()
