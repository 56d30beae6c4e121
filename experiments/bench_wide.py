"""What the wide search costs: labeling with and without it, side by side.

For each scenario of experiments/label_accuracy.py (and the hand-placed markers of
:mod:`dlojax.families`) at B frames: the share of frames whose greedy chain is in doubt
(:func:`dlojax.labeling.chain_doubt`, the frames the wide search labels again), frames
exact with and without it, and frames per second of ``label`` with the default
``wide_beam`` and with ``wide_beam=0``, timed alternately (best of ``--repeats``), and
their ratio. Timings on a shared machine are provisional; the ratio is measured in one run.

    python3 -m experiments.bench_wide [--n 16] [--frames 10000] [--repeats 3]

Prints markdown and writes experiments/results/bench_wide.md.
"""

from __future__ import annotations

import argparse
import os
import time

import jax
import numpy as np

from dlojax import families, labeling, sensor
from dlojax.labeling import LabelOptions
from dlojax.field import default_params
from dlojax.metrics import label_accuracy
from dlojax.spec import DLOSpec
from experiments.label_accuracy import SCENARIOS, frames

HAND = "hand-placed +-15 %"


def scene(key, n, name, batch):
    """(spec, points, true labels, anchors) of a scenario."""
    if name != HAND:
        spec, obs, anchor = frames(key, n, name, batch)
        return spec, obs.points, obs.labels, anchor
    k1, k2 = jax.random.split(key)
    sc = families.hand_placed(k1, batch, n)
    obs = sensor.observe(k2, sc.markers, sensor.TrackerModel(), curve=sc.curve)
    return DLOSpec(n, sc.spacing), obs.points, obs.labels, sc.markers[:, 0]


def in_doubt(points, lab, spec):
    params = default_params(spec)
    return np.asarray(jax.jit(jax.vmap(
        lambda p, lb: labeling.frame_in_doubt(p, lb, spec, params)))(points, lab))


def seconds(fn):
    t = time.perf_counter()
    fn().labels.block_until_ready()
    return time.perf_counter() - t


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--n", type=int, default=16)
    ap.add_argument("--frames", type=int, default=10000)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--out", default=os.path.join(os.path.dirname(__file__), "results",
                                                  "bench_wide.md"))
    args = ap.parse_args(argv)
    n, b = args.n, args.frames
    lines = [f"## The wide search: N = {n}, B = {b} frames a scenario, with the anchor", "",
             f"Made by `python3 -m experiments.bench_wide --n {n} --frames {b} --repeats "
             f"{args.repeats}`. Frames/s best of {args.repeats}, the two settings timed "
             "alternately in one process.", "",
             f"The default wide search with the anchor: {labeling.WIDE_BEAM_ANCHORED} chains "
             f"from {labeling.WIDE_STARTS_ANCHORED} starts.", "",
             "| scenario | in doubt (%) | exact, wide (%) | exact, wide_beam=0 (%) | "
             "frames/s, wide | frames/s, wide_beam=0 | ratio |",
             "|---|---|---|---|---|---|---|"]
    print("\n".join(lines), flush=True)
    for si, name in enumerate([*SCENARIOS, HAND]):
        spec, pts, true, anchor = scene(jax.random.PRNGKey(500 + 10 * si + n), n, name, b)
        runs = {}
        for wb in (None, 0):
            runs[wb] = labeling.label(pts, spec, anchor=anchor, options=LabelOptions(wide_beam=wb))
        t = {wb: np.inf for wb in runs}
        for _ in range(args.repeats):
            for wb in runs:
                t[wb] = min(t[wb], seconds(lambda wb=wb, p=pts, s=spec, a=anchor: labeling.label(
                    p, s, anchor=a, options=LabelOptions(wide_beam=wb))))
        ex = {wb: 100 * float(np.mean(np.asarray(label_accuracy(r.labels, true).frame_exact)))
              for wb, r in runs.items()}
        doubt = 100 * float(np.mean(in_doubt(pts, runs[0], spec)))
        wb = None
        row = (f"| {name} | {doubt:.1f} | {ex[wb]:.2f} | {ex[0]:.2f} | {b / t[wb]:,.0f} | "
               f"{b / t[0]:,.0f} | {t[0] / t[wb]:.2f} |")
        lines.append(row)
        print(row, flush=True)
    os.makedirs(os.path.dirname(args.out), exist_ok=True)
    with open(args.out, "w") as f:
        f.write("\n".join(lines) + "\n")


if __name__ == "__main__":
    main()
