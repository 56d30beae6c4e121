"""Cables lying on a table, by family, PCLG (default tangent, and ``tangent="either"``)
beside naive:

- spirals whose turns run 0.2-0.6 spacings apart (the hard case of issue 2) and 1.0-1.5;
- loops that cross over themselves, with 6-12 markers on a loop (the loops of the
  label_accuracy scenario) and with 4-6 (loops that are small for the marker spacing);
- serpentine folds whose legs run 0.2-0.6 spacings apart (U-turns of radius 0.1-0.3
  spacings, so that a whole half-turn falls between two markers) and 1.0-1.5.

Each row also gives how close markers of non-neighbouring parts come: the closest pair
at least 1.5 slots apart, in spacings (10th-90th percentile over the frames).

    PYTHONPATH=. python experiments/label_loops.py [--frames 200] [--beam 1]

Prints markdown and writes experiments/results/label_loops.md.
"""

from __future__ import annotations

import argparse
import os

import jax
import numpy as np

from dlojax import sensor, shapes
from dlojax.baselines import label_naive
from dlojax.labeling import LabelOptions, label
from dlojax.metrics import label_accuracy
from dlojax.spec import DLOSpec

FAMILIES = (
    ("spiral", "turns 0.2-0.6 spacings apart", lambda k, b, sp: shapes.loops(
        k, b, spacing=sp, spiral=1.0, gap=(0.2, 0.6))),
    ("spiral", "turns 1.0-1.5 spacings apart", lambda k, b, sp: shapes.loops(
        k, b, spacing=sp, spiral=1.0, gap=(1.0, 1.5))),
    ("crossing loops", "6-12 markers a loop", lambda k, b, sp: shapes.crossing_loops(
        k, b, spacing=sp, per_loop=(6.0, 12.0))),
    ("crossing loops", "4-6 markers a loop", lambda k, b, sp: shapes.crossing_loops(
        k, b, spacing=sp, per_loop=(4.0, 6.0))),
    ("serpentine", "legs 0.2-0.6 spacings apart", lambda k, b, sp: shapes.loops(
        k, b, spacing=sp, spiral=0.0, gap=(0.2, 0.6))),
    ("serpentine", "legs 1.0-1.5 spacings apart", lambda k, b, sp: shapes.loops(
        k, b, spacing=sp, spiral=0.0, gap=(1.0, 1.5))),
)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--frames", type=int, default=200)
    ap.add_argument("--beam", type=int, default=1)
    ap.add_argument("--out", default=os.path.join(os.path.dirname(__file__), "results",
                                                  "label_loops.md"))
    args = ap.parse_args()
    lines = [f"## Cables on a table by family: frames with every detection right (%), "
             f"{args.frames} frames per cell, K = {args.beam}", "",
             "| N | family | shape | closest non-neighbours (spacings) | PCLG | "
             "PCLG, tangent='either' | naive |",
             "|---|---|---|---|---|---|---|"]
    print("\n".join(lines), flush=True)
    for n in (8, 16, 32):
        spacing = 1.0 / (n - 1)
        spec = DLOSpec(n, spacing)
        for fam, shape, make in FAMILIES:
            c = make(jax.random.PRNGKey(5), args.frames, spacing)
            mk = shapes.markers_on(c, spec.arclengths)
            close = np.asarray(shapes.nonlocal_min_distance(mk, 1.5 * spacing)) / spacing
            lo, hi = np.percentile(close, [10, 90])
            ob = sensor.observe(jax.random.PRNGKey(6), mk, sensor.TrackerModel())
            acc = [100 * float(np.mean(np.asarray(
                label_accuracy(f(ob.points, spec, anchor=mk[:, 0]).labels,
                               ob.labels).frame_exact)))
                   for f in (lambda *a, **k: label(*a, options=LabelOptions(beam=args.beam),
                                                   **k),
                             lambda *a, **k: label(*a, options=LabelOptions(
                                 beam=args.beam, tangent="either"), **k),
                             label_naive)]
            lines.append(f"| {n} | {fam} | {shape} | {lo:.2f}-{hi:.2f} | {acc[0]:.1f} | "
                         f"{acc[1]:.1f} | {acc[2]:.1f} |")
            print(lines[-1], flush=True)
    os.makedirs(os.path.dirname(args.out), exist_ok=True)
    with open(args.out, "w") as f:
        f.write("\n".join(lines) + "\n")


if __name__ == "__main__":
    main()
