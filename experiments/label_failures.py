"""Why frames are labelled wrong: the search missed a likelier chain, or the score prefers
a wrong one (issue 24, item 2).

For each scenario family of experiments/label_families.py (develop ranges, 1 m nominal
cables, the labeler given N and the nominal spacing, the anchor given), ``--frames``
frames are labelled by :func:`dlojax.labeling.label` with its defaults, and every frame
it labels wrong is scored twice by the labeler's own score
(:func:`dlojax.testing.reference.chain_score`: the walk restricted to one given chain, from
either end): the chain it chose, and the true chain. A wrong frame is then

- a search failure where the true chain scores higher: a wider or other search could
  find it, the score needs no change;
- a score failure where the chosen chain scores at least as high: no search helps;
- read otherwise where the walk, following the true chain's detections, places them in
  other slots than the truth (a step of one gap read as two, or a chain the walk stops
  before its end): the walk's step rule cannot express the true chain; counted apart
  where that reading has more runs of hidden slots than the truth (a burst of hidden
  markers read short, its other slots hidden at an end);
- not followed where the walk cannot follow the chosen chain (a chain with a merge,
  whose detection no single slot holds).

    python3 -m experiments.label_failures [--frames 150] [--families loops,...]
        [--n 16,32] [--seed 1] [--out FILE]

Writes markdown to experiments/results/label_failures.md.
"""

from __future__ import annotations

import argparse
import os
import time

import jax
import numpy as np

from dlojax import field
from dlojax.labeling import label
from dlojax.spec import DLOSpec
from dlojax.testing.reference import chain_score
from experiments._common import command_line
from experiments.label_families import FAMILIES, cell_frames, cells, chosen_cells, exact

KINDS = ("search", "score", "read otherwise", "not followed")


def order_of(labels, n):
    """(N,) row of each slot from (M,) labels, -1 where no row has the slot."""
    order = -np.ones(n, int)
    for row, slot in enumerate(np.asarray(labels)):
        if slot >= 0:
            order[slot] = row
    return order


def hidden_runs(order):
    """How many runs of consecutive hidden slots (-1) an order (N,) has."""
    hidden = np.asarray(order) < 0
    return int(np.sum(hidden & ~np.concatenate([[False], hidden[:-1]])))


def classify(points, chosen, true, spec, params, anchor):
    """The kind of one wrong frame (see the module docstring), the score margin of the
    true chain over the chosen one, nats (NaN where either cannot be followed), and
    whether the walk's reading of the true chain has more runs of hidden slots than the
    truth (a burst read short and its other slots hidden elsewhere)."""
    s_true, placed = chain_score(points, true, spec, params, anchor)
    s_chosen, _ = chain_score(points, chosen, spec, params, anchor)
    if not np.array_equal(placed, true):
        return "read otherwise", s_true - s_chosen, hidden_runs(placed) > hidden_runs(true)
    if not np.isfinite(s_chosen):
        return "not followed", np.nan, False
    return ("search" if s_true > s_chosen else "score"), s_true - s_chosen, False


def run_cell(fam, n, frames, key):
    points, true, anchor, _ = cell_frames(fam, n, frames, False, key)
    spec = DLOSpec(n, 1.0 / (n - 1))
    params = field.default_params(spec)
    lab = label(points, spec, params, anchor=anchor)
    right = exact(lab.labels, true)
    counts = dict.fromkeys(KINDS, 0)
    margins, more_runs = [], 0
    for f in np.flatnonzero(~right):
        kind, margin, more = classify(points[f], order_of(lab.labels[f], n),
                                      order_of(true[f], n), spec, params, anchor[f])
        counts[kind] += 1
        more_runs += more
        if kind in ("search", "score"):
            margins.append(margin)
    return right, counts, np.asarray(margins), more_runs


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--frames", type=int, default=150, help="frames a cell")
    ap.add_argument("--families", default="loops,loops-hidden,tight-loops,serpentine")
    ap.add_argument("--n", default="16,32")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--out", default=os.path.join(os.path.dirname(__file__), "results",
                                                  "label_failures.md"))
    args = ap.parse_args(argv)
    names, ns = chosen_cells(ap, args)
    command = command_line("label_failures", argv)
    lines = ["# Why frames are labelled wrong: search or score", "",
             f"Made by `{command}`: {args.frames} frames a cell of the develop ranges, "
             "`label` with its defaults and the anchor. Each wrong frame's chosen chain and "
             "true chain are scored by the labeler's own score "
             "(`dlojax.testing.reference.chain_score`). Search: the true chain scores higher. "
             "Score: the chosen one scores at least as high. Read otherwise: following the "
             "true chain's detections, the walk puts them in other slots (a gap read as "
             "two, or a stop before the end); more runs: of those, the frames where that "
             "reading has more runs of hidden slots than the truth (a burst read short, "
             "its other slots hidden elsewhere). Not followed: the chosen chain has a merge. "
             "Margin: true minus chosen score, nats, median over the search and score "
             "frames.", "",
             "| family | N | exact | wrong | search | score | read otherwise | more runs | "
             "not followed | margin |", "|---|---|---|---|---|---|---|---|---|---|"]
    print("\n".join(lines), flush=True)
    for fi, name, n in cells(names, ns):
        fam = FAMILIES[name]
        key = jax.random.PRNGKey(100_000 * args.seed + 1000 * fi + n + 13)
        t = time.perf_counter()
        right, counts, margins, more_runs = run_cell(fam, n, args.frames, key)
        med = f"{np.median(margins):+.1f}" if margins.size else "-"
        kinds = [str(counts[k]) for k in KINDS]
        kinds.insert(3, str(more_runs))
        lines.append(f"| {fam.title} (`{name}`) | {n} | {100 * right.mean():.1f} % | "
                     f"{int((~right).sum())} | " + " | ".join(kinds) + f" | {med} |")
        print(lines[-1], f"  ({time.perf_counter() - t:.0f} s)", flush=True)
    os.makedirs(os.path.dirname(args.out) or ".", exist_ok=True)
    with open(args.out, "w") as f:
        f.write("\n".join(lines) + "\n")


if __name__ == "__main__":
    main()
