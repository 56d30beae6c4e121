"""Label accuracy of PCLG beside the naive nearest-neighbour chain (Ge et al.).

1 m cables, 0.25 mm tracker noise, N in {8, 16, 32}; the scenarios of issue 2:

- clean: random smooth curves and hanging cables, every marker seen;
- hidden: ~10 % of the markers hidden in bursts (mean run 2 slots, ends included);
- ghosts: exactly 2 spurious reflections within 5 cm of the cable;
- merges: in every frame two markers on nearly the same camera ray seen as one
  detection at their mean (it must get -1, both markers count as hidden);
- loops: cables lying on a table, half in spirals whose turns run 0.2-0.6 spacings
  apart, half in one to three loops that cross over themselves (6-12 markers a loop),
  where markers of the two passes come within 0.2-0.5 spacings. Serpentine folds are
  measured apart, in label_loops.

A frame counts when every detection row has its true label (-1 for ghosts, merged and
empty rows). With no options it also prints accuracy and time against the beam width K at N = 16.

    PYTHONPATH=. python experiments/label_accuracy.py [--frames 2000] [--beam 1] [--starts 8|all]
        [--tangent circle|either|chord|reflect] [--no-merges] [--max-skip K] [--no-sweep]
        [--out FILE]

Prints markdown and writes experiments/results/label_accuracy.md.
"""

from __future__ import annotations

import argparse
import os
import time

import jax
import jax.numpy as jnp
import numpy as np

from dlojax import sensor, shapes
from dlojax.baselines import label_naive
from dlojax.labeling import DEFAULT_STARTS, DEFAULT_TANGENT, TANGENTS, LabelOptions, label
from dlojax.metrics import label_accuracy
from dlojax.spec import DLOSpec

SCENARIOS = {
    "clean": sensor.TrackerModel(),
    "hidden 10% (bursts)": sensor.TrackerModel(hide_fraction=0.1, burst_length=2.0),
    "2 ghosts within 5 cm": sensor.TrackerModel(n_ghosts=2, exact_ghosts=True,
                                                ghost_radius=0.05),
    "line-of-sight merge": sensor.TrackerModel(merge_fraction=1.0),
    "loops on a table": sensor.TrackerModel(),
}
BARS = {"clean": 99.5, "hidden 10% (bursts)": 99.0, "2 ghosts within 5 cm": 99.0,
        "line-of-sight merge": 95.0, "loops on a table": 90.0}


def frames(key, n, scenario, batch):
    spec = DLOSpec(n, 1.0 / (n - 1))
    k1, k2, k3 = jax.random.split(key, 3)
    if scenario == "loops on a table":
        half = batch // 2
        curve = jnp.concatenate([
            shapes.loops(k1, half, spacing=1.0 / (n - 1), spiral=1.0),
            shapes.crossing_loops(k3, batch - half, spacing=1.0 / (n - 1))])
    else:
        curve = jnp.concatenate([shapes.smooth(k1, batch // 2),
                                 shapes.hanging(k3, batch - batch // 2)])
    markers = shapes.markers_on(curve, spec.arclengths)
    obs = sensor.observe(k2, markers, SCENARIOS[scenario], curve=curve)
    return spec, obs, markers[:, 0]


def frame_exact(res, obs):
    return np.asarray(label_accuracy(res.labels, obs.labels).frame_exact)


def exact(res, obs):
    return 100.0 * float(np.mean(frame_exact(res, obs)))


# Share of a frame's markers hidden: bins (lo, hi], the first one exactly 0.
HIDDEN_BINS = ((-1.0, 0.0), (0.0, 0.15), (0.15, 0.25), (0.25, 0.4), (0.4, 1.0))


def by_hidden_share(rows):
    """Markdown rows: frames and % exact per bin of the hidden share, per N.

    rows: list of (N, hidden share (B,), PCLG exact bool (B,), naive exact bool (B,)).
    """
    out = []
    for n, share, p, q in rows:
        for lo, hi in HIDDEN_BINS:
            m = (share > lo) & (share <= hi)
            what = ("none" if hi == 0 else f"up to {100 * hi:.0f} %" if lo == 0 else
                    f"over {100 * lo:.0f} %" if hi == 1 else f"{100 * lo:.0f}-{100 * hi:.0f} %")
            if m.any():
                out.append(f"| {n} | {what} | {int(m.sum())} | {100 * p[m].mean():.1f} | "
                           f"{100 * q[m].mean():.1f} |")
    return out


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--frames", type=int, default=2000)
    ap.add_argument("--beam", type=int, default=1)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--starts", default=str(DEFAULT_STARTS),
                    help=f"n_starts, or 'all' (default: the library's, {DEFAULT_STARTS})")
    ap.add_argument("--tangent", default=DEFAULT_TANGENT, choices=TANGENTS,
                    help=f"the walk's tangent rule (default: the library's, {DEFAULT_TANGENT})")
    ap.add_argument("--no-merges", action="store_true",
                    help="label without the line-of-sight merge reading (merges=False)")
    ap.add_argument("--max-skip", type=int, default=None,
                    help="longest step in slots (default: the library's, any)")
    ap.add_argument("--out", default=os.path.join(os.path.dirname(__file__), "results",
                                                  "label_accuracy.md"))
    ap.add_argument("--no-sweep", action="store_true",
                    help="skip the sweep over the beam width K at N = 16")
    args = ap.parse_args()
    args.starts = None if args.starts == "all" else int(args.starts)
    starts = "every detection" if args.starts is None else f"{args.starts} starts"
    lines = [f"## Label accuracy: frames with every detection right (%), {args.frames} "
             f"frames per cell, PCLG beam K = {args.beam}, {starts}"
             + ("" if args.tangent == DEFAULT_TANGENT else f", tangent '{args.tangent}'")
             + (", merges=False" if args.no_merges else "")
             + ("" if args.max_skip is None else f", max_skip={args.max_skip}"), "",
             "| scenario | N | PCLG | naive | PCLG - naive | bar |",
             "|---|---|---|---|---|---|"]
    print("\n".join(lines), flush=True)
    hidden_rows = []
    for si, scen in enumerate(SCENARIOS):
        for n in (8, 16, 32):
            key = jax.random.PRNGKey(1000 * args.seed + 10 * si + n)
            spec, obs, anchor = frames(key, n, scen, args.frames)
            opts = LabelOptions(beam=args.beam, n_starts=args.starts, tangent=args.tangent,
                                merges=not args.no_merges, max_skip=args.max_skip)
            pe = frame_exact(label(obs.points, spec, anchor=anchor, options=opts), obs)
            qe = frame_exact(label_naive(obs.points, spec, anchor=anchor), obs)
            p, q = 100.0 * float(np.mean(pe)), 100.0 * float(np.mean(qe))
            if scen.startswith("hidden"):
                share = 1.0 - np.asarray(obs.visible).mean(-1)
                hidden_rows.append((n, share, pe, qe))
            row = (f"| {scen} | {n} | {p:.2f} | {q:.2f} | {p - q:+.2f} | "
                   f"{'>=' if p >= BARS[scen] else '<'} {BARS[scen]} |")
            lines.append(row)
            print(row, flush=True)
    split = ["", "## Hidden scenario by the share of each frame's markers hidden", "",
             "The tracker hides each slot with probability 0.1 in runs of mean length 2, so "
             "the share hidden varies from frame to frame: frames with most markers gone "
             "are in the scenario's mean too.", "",
             "| N | hidden in the frame | frames | PCLG | naive |", "|---|---|---|---|---|"]
    split += by_hidden_share(hidden_rows)
    print("\n".join(split), flush=True)
    lines += split
    # The sweep is of the library's defaults, whatever the options: the default run
    # prints it, a run with options skips it.
    if (args.beam, args.starts, args.tangent, args.no_merges, args.max_skip) == \
            (1, DEFAULT_STARTS, DEFAULT_TANGENT, False, None) and not args.no_sweep:
        lines += k_sweep(args)
    os.makedirs(os.path.dirname(args.out), exist_ok=True)
    with open(args.out, "w") as f:
        f.write("\n".join(lines) + "\n")


def k_sweep(args):
    """Markdown rows of accuracy and time against K at N = 16, the defaults otherwise."""
    sweep = ["", "## Against the beam width K (N = 16; time per frame at this batch, "
             "after compiling, shared 2-core CPU: provisional)", "",
             "| K | " + " | ".join(SCENARIOS) + " | ms/frame |",
             "|---|" + "---|" * (len(SCENARIOS) + 1)]
    print("\n".join(sweep), flush=True)
    data = [frames(jax.random.PRNGKey(1000 * args.seed + 10 * si + 16), 16, s, args.frames)
            for si, s in enumerate(SCENARIOS)]
    for k in (1, 2, 4, 8):
        accs, ts = [], []
        for spec, obs, anchor in data:
            opts = LabelOptions(beam=k)
            label(obs.points, spec, anchor=anchor, options=opts).labels.block_until_ready()
            t = time.perf_counter()
            res = label(obs.points, spec, anchor=anchor, options=opts)
            res.labels.block_until_ready()
            ts.append((time.perf_counter() - t) / args.frames)
            accs.append(exact(res, obs))
        row = f"| {k} | " + " | ".join(f"{a:.1f}" for a in accs) + \
            f" | {1e3 * np.mean(ts):.2f} |"
        sweep.append(row)
        print(row, flush=True)
    return sweep


if __name__ == "__main__":
    main()
