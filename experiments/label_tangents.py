"""Tangent rules compared on long chains (N = 32): the paper's reflection rule carried
along the chain, the circle through the last three chain points, and the cone of the
last chord; at beam widths K = 1 (the paper's greedy walk) and K = 4.

    PYTHONPATH=. python experiments/label_tangents.py [--frames 300]

Prints markdown and writes experiments/results/label_tangents.md.
"""

from __future__ import annotations

import argparse
import os

import jax

from dlojax.labeling import LabelOptions, label

try:
    from experiments.label_accuracy import exact, frames
except ImportError:  # run as a script from experiments/
    from label_accuracy import exact, frames

SCEN = ("clean", "hidden 10% (bursts)", "2 ghosts within 5 cm", "loops on a table")


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--frames", type=int, default=300)
    ap.add_argument("--n", type=int, default=32)
    ap.add_argument("--out", default=os.path.join(os.path.dirname(__file__), "results",
                                                  "label_tangents.md"))
    args = ap.parse_args()
    lines = [f"## Tangent rule, N = {args.n}: frames with every detection right (%), "
             f"{args.frames} frames per cell", "",
             "| tangent | K | " + " | ".join(SCEN) + " |", "|---|---|" + "---|" * len(SCEN)]
    print("\n".join(lines), flush=True)
    data = [frames(jax.random.PRNGKey(77 + i), args.n, s, args.frames)
            for i, s in enumerate(SCEN)]
    for tan in ("reflect", "circle", "chord"):
        for k in (1, 4):
            opts = LabelOptions(beam=k, tangent=tan)
            accs = [exact(label(o.points, spec, anchor=a, options=opts), o)
                    for spec, o, a in data]
            lines.append(f"| {tan} | {k} | " + " | ".join(f"{x:.1f}" for x in accs) + " |")
            print(lines[-1], flush=True)
    os.makedirs(os.path.dirname(args.out), exist_ok=True)
    with open(args.out, "w") as f:
        f.write("\n".join(lines) + "\n")


if __name__ == "__main__":
    main()
