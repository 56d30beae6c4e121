"""A taped cable the user describes by its nominal spacing alone, labelled without an anchor.

The case of a real tracker recording: a few markers (N = 10) taped on a cable by hand,
each gap's arc steady over the recording but off the nominal spacing (a cable of 200 mm
nominal whose chords run from 173 to 210 mm), no clamp track, markers hidden in bursts,
spurious reflections and the markers of another tool nearby. Each recording is one cable
(one set of gaps, :func:`dlojax.families.hand_placed` with ``shared=True``) in frames of
new shapes; the labeler is given N and the nominal spacing only.

Methods: :func:`dlojax.label` with its defaults, the greedy walk alone (no wide search,
``wide_beam=0``), a beam of 4, naive sorting (:func:`dlojax.baselines.label_naive`), and
the defaults after :func:`dlojax.learn.fit_em` on the recording itself (no truth: the
field and each gap's arc learnt, then labelled with the fitted spec, as ``dlojax fit``
then ``dlojax label --params`` do). Exact: every row's slot right, either end read as
slot 0 (without an anchor the labeling cannot tell the ends apart).

    python3 -m experiments.label_taped [--recordings 6] [--frames 150] [--ranges develop]
"""

from __future__ import annotations

import argparse
import time

import jax
import numpy as np

from dlojax import families as F
from dlojax import sensor
from dlojax.baselines import label_naive
from dlojax.labeling import LabelOptions, label
from dlojax.learn import fit_em
from dlojax.spec import DLOSpec
from experiments._common import command_line, write
from experiments.label_families import exact_either_end, percent_and_error

N = 10
SPACING = 0.2  # metres, nominal
RANGES = {
    # the recording's own chords, 173-210 mm for 200 mm: -13.5 % to +5 %
    "develop": (-0.135, 0.05),
    # wider than any we tuned on, both ways
    "wide": (-0.2, 0.2),
}
CELLS = {
    "clean": sensor.TrackerModel(),
    "hidden 8 % (bursts)": sensor.TrackerModel(hide_fraction=0.08, burst_length=1.5),
    "hidden 8 %, 2 reflections within 30 cm": sensor.TrackerModel(
        hide_fraction=0.08, burst_length=1.5, n_ghosts=2, ghost_radius=0.3),
    "hidden 8 %, a tool's markers nearby": sensor.TrackerModel(
        hide_fraction=0.08, burst_length=1.5),
}
TOOL_CELL = "hidden 8 %, a tool's markers nearby"
METHODS = ("defaults", "greedy walk (wide_beam=0)", "beam 4", "naive sorting",
           "defaults after fit_em")


def recording(key, frames, gap_error, model, tool):
    """One taped cable in ``frames`` frames: points (T, M, 3) and true labels (T, M)."""
    kc, ko, kt = jax.random.split(key, 3)
    ranges = F.HAND_DEVELOP._replace(gap_error=gap_error)
    scene = F.hand_placed(kc, frames, N, ranges, shared=True, length=SPACING * (N - 1))
    strays = F.STRAYS_DEVELOP
    # (the tool's rows are added to these)
    obs = sensor.observe(ko, scene.markers, model._replace(n_rows=N + model.n_ghosts + 2),
                         curve=scene.curve)
    if tool:
        obs = F.add_tool_strays(kt, obs, scene.curve, strays)
    return np.asarray(obs.points), np.asarray(obs.labels), np.asarray(scene.arclengths[0])


def methods(points, spec):
    """Labels (T, M) of each of :data:`METHODS`."""
    out = {"defaults": label(points, spec).labels,
           "greedy walk (wide_beam=0)": label(points, spec,
                                              options=LabelOptions(wide_beam=0)).labels,
           "beam 4": label(points, spec, options=LabelOptions(beam=4)).labels,
           "naive sorting": label_naive(points, spec).labels}
    em = fit_em(points, spec)
    out["defaults after fit_em"] = label(points, em.spec or spec, em.params).labels
    return {k: np.asarray(v) for k, v in out.items()}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--recordings", type=int, default=6, help="cables a cell (default 6)")
    ap.add_argument("--frames", type=int, default=150, help="frames a recording")
    ap.add_argument("--ranges", choices=tuple(RANGES), default="develop",
                    help="gap errors: develop (the recording's) or wide")
    args = ap.parse_args(argv)
    lo, hi = RANGES[args.ranges]
    spec = DLOSpec(N, SPACING)
    rows, t0 = [], time.perf_counter()
    for ci, (cell, model) in enumerate(CELLS.items()):
        hits = {m: [] for m in METHODS}
        chords = []
        for r in range(args.recordings):
            key = jax.random.fold_in(jax.random.PRNGKey(ci), r)
            pts, true, arcl = recording(key, args.frames, (lo, hi), model, cell == TOOL_CELL)
            chords.append(np.diff(arcl))
            for m, labels in methods(pts, spec).items():
                hits[m].append(exact_either_end(labels, true, N))
        cells = []
        for m in METHODS:
            p, se = percent_and_error(np.concatenate(hits[m]))
            cells.append(f"{p:.1f} ± {se:.1f} %")
        rows.append(f"| {cell} | {' | '.join(cells)} |")
        print(rows[-1], flush=True)
    g = np.concatenate(chords) * 1e3
    table = "\n".join([f"| cell | {' | '.join(METHODS)} |",
                       "|---|" + "---|" * len(METHODS)] + rows)
    notes = (f"N = {N}, nominal spacing {SPACING * 1e3:.0f} mm, each gap's arc off it by "
             f"{100 * lo:+.1f} % to {100 * hi:+.1f} % ({g.min():.0f}-{g.max():.0f} mm in "
             f"these cables), one set of gaps a recording; {args.recordings} recordings "
             f"of {args.frames} frames a cell, 0.25 mm noise, no anchor; ± one standard "
             f"error over frames (the frames of one cable share its gaps, so the spread "
             f"between cables is wider). Exact: every row's slot right, either end as slot 0. Wall "
             f"{time.perf_counter() - t0:.0f} s.\n\n"
             f"Command: `{command_line('label_taped', argv)}`")
    suffix = "" if args.ranges == "develop" else "_" + args.ranges
    write("label_taped" + suffix, "A taped cable given its nominal spacing alone",
          table, notes)


if __name__ == "__main__":
    main()
