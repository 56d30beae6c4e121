"""Robustness: labeling accuracy and shape error against hidden markers and outliers.

    PYTHONPATH=. python -m experiments.robustness [--episodes 25] [--frames 20]

Simulated moving cable (1 m, 128 segments, swaying base, flicks of the free end), N = 16
markers, tracker noise 0.25 mm. One sweep hides a growing fraction of the markers (in
bursts of mean length 2, end markers included) with no outliers; the other adds exactly
G spurious reflections within 5 cm of the cable with nothing hidden. For PCLG and naive
sorting: frames whose every row is labelled right, the per-marker label accuracy over
seen markers, the match score M (2 mm), and for PCLG the cross-section error of the
reconstruction. Writes experiments/results/robustness.md and robustness.png.
"""

from __future__ import annotations

import argparse
import os

import jax
import numpy as np

from dlojax import metrics, sim
from dlojax.sensor import TrackerModel
from dlojax.spec import DLOSpec
from experiments import _common as C

N = 16
HIDE = (0.0, 0.1, 0.2, 0.3)
GHOSTS = (0, 2, 4, 8)


def evaluate(res, spec, tracker, key):
    obs, truth = sim.observe(key, res, spec, C.MODEL, tracker)
    points = np.asarray(C.flat(obs.points))
    anchor = np.asarray(C.flat(res.base_position))
    truth = np.asarray(C.flat(truth))
    vis = np.asarray(C.flat(obs.visible))
    true_labels = np.asarray(C.flat(obs.labels))
    nodes = np.asarray(C.flat(res.positions))
    order, _, curve, ok = C.pclg(points, spec, anchor)
    out = {}
    for name, o in (("PCLG", order), ("naive", C.naive_labeling(points, spec, anchor))):
        acc = metrics.label_accuracy(C.labels_of(o, points.shape[1]), true_labels)
        m = metrics.match_score(C.gather(points, o), truth, vis)
        out[name] = dict(exact=float(np.mean(acc.frame_exact)),
                         marker=float(np.mean(acc.frame_marker_fraction)), M=float(np.mean(m)))
    cs = metrics.cross_section_error(curve, nodes)
    out["PCLG"]["cs_mm"] = metrics.summarize(cs.per_frame, ok)["mean"] * 1e3
    out["PCLG"]["ok"] = float(np.mean(ok))
    return out


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--episodes", type=int, default=25)
    ap.add_argument("--frames", type=int, default=20)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    spec = DLOSpec(N, C.MODEL.length / (N - 1))
    key = jax.random.PRNGKey(args.seed)
    res = C.recordings(key, args.episodes, args.frames, dt=0.05, substeps=25, settle=0.5)
    sweeps = {
        "hidden": [(h, TrackerModel(hide_fraction=h)) for h in HIDE],
        "outliers": [(g, TrackerModel(n_ghosts=g, exact_ghosts=True)) for g in GHOSTS],
    }
    results = {k: [(x, evaluate(res, spec, t, jax.random.fold_in(key, 100 + i)))
                   for i, (x, t) in enumerate(v)] for k, v in sweeps.items()}
    head = ("| {} | PCLG frames exact | PCLG per marker | PCLG M | PCLG ε_d (mm) | naive frames "
            "exact | naive per marker | naive M |")
    tables = []
    for sweep, label in (("hidden", "fraction hidden"), ("outliers", "outliers per frame")):
        lines = [head.format(label), "|" + "---|" * 8]
        for x, r in results[sweep]:
            p, n = r["PCLG"], r["naive"]
            lines.append(f"| {x:g} | {p['exact']:.3f} | {p['marker']:.3f} | {p['M']:.3f} | "
                         f"{p['cs_mm']:.2f} | {n['exact']:.3f} | {n['marker']:.3f} | "
                         f"{n['M']:.3f} |")
        tables.append("\n".join(lines))
    notes = (f"N = {N}, {args.episodes} episodes x {args.frames} frames of the simulated "
             f"moving cable, tracker noise 0.25 mm, seed {args.seed}. Hidden markers come "
             "in bursts of mean length 2; outliers lie within 5 cm of the cable.")
    C.write("robustness", "Robustness to hidden markers and outliers",
            "\n\n".join(tables), notes)
    _plot(results)


def _plot(results):
    plt = C.plt()
    fig, axes = plt.subplots(1, 2, figsize=(10, 4), sharey=True)
    for ax, (sweep, xlabel) in zip(axes, (("hidden", "fraction of markers hidden"),
                                          ("outliers", "outliers per frame"))):
        xs = [x for x, _ in results[sweep]]
        for name, col in (("PCLG", "C0"), ("naive", "C3")):
            ax.plot(xs, [r[name]["exact"] for _, r in results[sweep]], "o-", color=col,
                    label=f"{name}: frames exactly labelled")
            ax.plot(xs, [r[name]["M"] for _, r in results[sweep]], "s--", color=col,
                    label=f"{name}: match score M")
        ax.set_xlabel(xlabel)
        ax.set_ylim(-0.02, 1.02)
    axes[0].set_ylabel("accuracy")
    axes[0].legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(os.path.join(C.RESULTS, "robustness.png"), dpi=120)


if __name__ == "__main__":
    main()
