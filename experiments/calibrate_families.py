"""Label accuracy after an unsupervised fit on a family's own frames (issue 24, item 3).

For each scenario family of experiments/label_families.py (develop ranges, 1 m nominal
cables, the labeler given N and the nominal spacing), ``--frames`` frames of one
recording are fitted by hard EM (:func:`dlojax.learn.fit_em`, its defaults: Sigma, the
bending weight and every gap's arc length read from the frames, the tail and penalties
held, no truth, the anchor given)
and ``--frames`` other frames of the same recording are labelled with the defaults and
with the fit. In the hand-placed family the recording is one taped cable (its gaps off
the nominal spacing by up to +-15 %, the same in every frame, ``hand_placed(...,
shared=True)``); in the others the cables sit at the nominal spacing, so the fit must
keep it. A frame counts when every detection row has its true label.

    python3 -m experiments.calibrate_families [--frames 200] [--families hand,stiff,...]
        [--n 16,32] [--seed 0] [--out FILE]

Writes markdown to experiments/results/calibrate_families.md.
"""

from __future__ import annotations

import argparse
import os
import time

import jax
import numpy as np

from dlojax import families as F
from dlojax import learn
from dlojax.labeling import label
from dlojax.spec import DLOSpec
from experiments._common import command_line
from experiments.label_families import (
    FAMILIES,
    Family,
    percent_and_error,
    cell_frames,
    cells,
    chosen_cells,
    exact,
)


def taped(key, batch, n, ranges):
    return F.hand_placed(key, batch, n, ranges, shared=True)


def family(name) -> Family:
    fam = FAMILIES[name]
    if name == "hand":
        fam = fam._replace(what="one taped cable: smooth or hanging, every gap off the "
                           "nominal spacing by a uniform fraction up to +-15 %, the same in "
                           "every frame", make=taped)
    return fam


def run_cell(fam, n, frames, key):
    # one draw for the fit's frames and the test's (one recording: one taped cable)
    points, true, anchor, _ = cell_frames(fam, n, 2 * frames, False, key, chunk=2 * frames)
    fit, test = slice(0, frames), slice(frames, 2 * frames)
    spec = DLOSpec(n, 1.0 / (n - 1))
    before = exact(label(points[test], spec, anchor=anchor[test]).labels, true[test])
    t = time.perf_counter()
    em = learn.fit_em(points[fit], spec, label_kwargs=dict(anchor=anchor[fit]))
    took = time.perf_counter() - t
    after = exact(label(points[test], em.spec, em.params, anchor=anchor[test]).labels,
                  true[test])
    gaps = np.asarray(em.spec.gaps) / np.asarray(spec.gaps) - 1.0
    return before, after, gaps, len(em.history), took


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--frames", type=int, default=200, help="frames fitted, and tested")
    ap.add_argument("--families", default="hand,stiff,loops,loops-hidden,strays,merges")
    ap.add_argument("--n", default="16,32")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default=os.path.join(os.path.dirname(__file__), "results",
                                                  "calibrate_families.md"))
    args = ap.parse_args(argv)
    names, ns = chosen_cells(ap, args)
    command = command_line("calibrate_families", argv)
    lines = ["# Label accuracy after an unsupervised fit on the family's own frames", "",
             f"Made by `{command}`: {args.frames} frames fitted by `dlojax.learn.fit_em` "
             "(its defaults, the anchor given, no truth), and as many other frames of the "
             "same recording labelled with `label`'s defaults and with the fit. Develop "
             "ranges of `dlojax.families`.", "", "Families:", ""]
    lines += [f"- {family(k).title} (`{k}`): {family(k).what}." for k in names]
    lines += ["", "Frames with every detection right (%, ± one standard error), with the "
              "anchor. Gaps fitted: the fitted arc lengths against the nominal spacing, "
              "smallest and largest.", "",
              "| family | N | defaults | after the fit | change | gaps fitted | EM rounds "
              "| fit time |", "|---|---|---|---|---|---|---|---|"]
    print("\n".join(lines), flush=True)
    for fi, name, n in cells(names, ns):
        fam = family(name)
        key = jax.random.PRNGKey(100_000 * args.seed + 1000 * fi + n + 7)
        before, after, gaps, rounds, took = run_cell(fam, n, args.frames, key)
        (p, se), (q, sq) = percent_and_error(before), percent_and_error(after)
        lines.append(f"| {fam.title} (`{name}`) | {n} | {p:.1f} ± {se:.1f} | "
                     f"{q:.1f} ± {sq:.1f} | {q - p:+.1f} | {gaps.min() * 100:+.1f} to "
                     f"{gaps.max() * 100:+.1f} % | {rounds} | {took:.0f} s |")
        print(lines[-1], flush=True)
    os.makedirs(os.path.dirname(args.out) or ".", exist_ok=True)
    with open(args.out, "w") as f:
        f.write("\n".join(lines) + "\n")


if __name__ == "__main__":
    main()
