"""Fig. 5 of the paper: normalized match score M of no labeling, naive sorting and PCLG,
for a static and a moving cable.

    PYTHONPATH=. python -m experiments.fig5_match_score [--episodes 40] [--frames 25]

A slot matches in a frame when the detection a labeler puts there lies within 2 mm of
that marker's true position; M is the fraction of seen slots matched, averaged over the
frames of an episode (the table gives mean ± std over episodes). The cable is the
simulated 1 m cable with N = 16 markers; the tracker adds 0.25 mm noise, hides about 10 %
of the markers in bursts and adds up to 2 spurious reflections near the cable. Static:
the base is fixed and the cable hangs at rest from a clamp pointing it anywhere up to
0.6 pi from straight down; moving: the base sways and moves like a robot flange and the
free end is flicked. Naive sorting (Ge et al.) walks nearest neighbours from the
detection nearest the base. Writes experiments/results/fig5_match_score.md and .png.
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
PAPER = {("PCLG", "moving"): "0.947", ("naive", "static"): "0.825 ± 0.077",
         ("naive", "moving"): "≈ 0.56 (PCLG is 68.5 % higher)"}


def scores(res, spec, tracker, key):
    obs, truth = sim.observe(key, res, spec, C.MODEL, tracker)
    e, t = obs.points.shape[:2]
    points = np.asarray(C.flat(obs.points))
    anchor = np.asarray(C.flat(res.base_position))
    truth = np.asarray(C.flat(truth))
    vis = np.asarray(C.flat(obs.visible))
    orders = {
        "none": C.no_labeling(points, spec),
        "naive": C.naive_labeling(points, spec, anchor),
        "PCLG": C.pclg(points, spec, anchor)[0],
    }
    out = {}
    for name, order in orders.items():
        m = np.asarray(metrics.match_score(C.gather(points, order), truth, vis))
        out[name] = m.reshape(e, t)
    return out


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--episodes", type=int, default=40)
    ap.add_argument("--frames", type=int, default=25)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    spec = DLOSpec(N, C.MODEL.length / (N - 1))
    tracker = TrackerModel(hide_fraction=0.1, n_ghosts=2)
    key = jax.random.PRNGKey(args.seed)
    cases = {
        "static": C.recordings(key, args.episodes, args.frames, moving=False, dt=0.04,
                               substeps=20, settle=4.0),
        "moving": C.recordings(jax.random.fold_in(key, 1), args.episodes, args.frames,
                               dt=0.04, substeps=20, settle=0.5),
    }
    got = {c: scores(r, spec, tracker, jax.random.fold_in(key, 10 + i))
           for i, (c, r) in enumerate(cases.items())}
    lines = ["| labeling | M static (ours) | M moving (ours) | paper |", "|---|---|---|---|"]
    for name in ("none", "naive", "PCLG"):
        cells = []
        for c in ("static", "moving"):
            per_ep = got[c][name].mean(axis=1)
            cells.append(f"{per_ep.mean():.3f} ± {per_ep.std():.3f}")
        paper = "; ".join(f"{c}: {v}" for (m, c), v in PAPER.items() if m == name) or "–"
        lines.append(f"| {name} | {cells[0]} | {cells[1]} | {paper} |")
    notes = (f"N = {N}, {args.episodes} episodes x {args.frames} frames per case, seed "
             f"{args.seed}; tracker: 0.25 mm noise, hide fraction 0.1 (bursts of 2), up to "
             f"2 ghosts. Mean ± std over episodes of the per-episode M.")
    C.write("fig5_match_score", "Fig. 5: normalized match score M", "\n".join(lines), notes)
    _plot(got)


def _plot(got):
    plt = C.plt()
    fig, ax = plt.subplots(figsize=(6, 4))
    x = np.arange(2)
    for i, (name, col) in enumerate((("none", "0.6"), ("naive", "C3"), ("PCLG", "C0"))):
        m = [got[c][name].mean(axis=1) for c in ("static", "moving")]
        ax.bar(x + (i - 1) * 0.27, [v.mean() for v in m], 0.27, yerr=[v.std() for v in m],
               color=col, label=name)
    ax.set_xticks(x, ["static", "moving"])
    ax.set_ylim(0, 1.05)
    ax.set_ylabel("normalized match score M")
    ax.legend()
    fig.tight_layout()
    fig.savefig(os.path.join(C.RESULTS, "fig5_match_score.png"), dpi=120)


if __name__ == "__main__":
    main()
