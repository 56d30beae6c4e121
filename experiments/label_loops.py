"""Loops on a table, by family: spirals and serpentines, at side-by-side gaps of
0.2-0.6 spacings (the hard case of issue 2) and 1.0-1.5 spacings, PCLG (default tangent,
and ``tangent="either"``) beside naive.

    PYTHONPATH=. python experiments/label_loops.py [--frames 200]

Prints markdown and writes experiments/results/label_loops.md.
"""

from __future__ import annotations

import argparse
import os

import jax
import numpy as np

from dlojax import sensor, shapes
from dlojax.baselines import label_naive
from dlojax.labeling import label
from dlojax.metrics import label_accuracy
from dlojax.spec import DLOSpec


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--frames", type=int, default=200)
    ap.add_argument("--beam", type=int, default=1)
    ap.add_argument("--out", default=os.path.join(os.path.dirname(__file__), "results",
                                                  "label_loops.md"))
    args = ap.parse_args()
    lines = [f"## Loops on a table by family: frames with every detection right (%), "
             f"{args.frames} frames per cell, K = {args.beam}", "",
             "| N | family | gap (spacings) | PCLG | PCLG, tangent='either' | naive |",
             "|---|---|---|---|---|---|"]
    print("\n".join(lines), flush=True)
    for n in (8, 16, 32):
        spec = DLOSpec(n, 1.0 / (n - 1))
        for fam, sp in (("spiral", 1.0), ("serpentine", 0.0)):
            for gap in ((0.2, 0.6), (1.0, 1.5)):
                c = shapes.loops(jax.random.PRNGKey(5), args.frames, spacing=1.0 / (n - 1),
                                 spiral=sp, gap=gap)
                mk = shapes.markers_on(c, spec.arclengths)
                ob = sensor.observe(jax.random.PRNGKey(6), mk, sensor.TrackerModel())
                acc = [100 * float(np.mean(np.asarray(
                    label_accuracy(f(ob.points, spec, anchor=mk[:, 0]).labels,
                                   ob.labels).frame_exact)))
                       for f in (lambda *a, **k: label(*a, beam=args.beam, **k),
                                 lambda *a, **k: label(*a, beam=args.beam, tangent="either",
                                                       **k),
                                 label_naive)]
                lines.append(f"| {n} | {fam} | {gap[0]}-{gap[1]} | {acc[0]:.1f} | "
                             f"{acc[1]:.1f} | {acc[2]:.1f} |")
                print(lines[-1], flush=True)
    os.makedirs(os.path.dirname(args.out), exist_ok=True)
    with open(args.out, "w") as f:
        f.write("\n".join(lines) + "\n")


if __name__ == "__main__":
    main()
