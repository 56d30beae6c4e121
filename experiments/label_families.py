"""Label accuracy on the scenario families of issue 24 (:mod:`dlojax.families`), beside
naive sorting, on the ranges developed on and on wider ones.

1 m cables (nominal), 0.25 mm tracker noise, every marker seen unless a family says so;
the labeler is given N and the nominal spacing 1 m / (N - 1). A frame counts when every
detection row has its true label (-1 for tool strays, merged and empty rows). PCLG is
``dlojax.labeling.label`` with its defaults (or the options given): with the anchor (the
true position of slot 0's marker, as a clamp) and without it, where a frame also counts
when its whole chain is reversed (slot k for N-1-k), since nothing else tells the ends
apart; naive sorting is ``dlojax.baselines.label_naive`` from the anchor. The bar is issue
24's, for the anchored column ("aim" where the issue only asks for a report).

    python3 -m experiments.label_families [--frames 1000] [--families hand,stiff,...]
        [--n 16,32] [--ranges develop|wide|both] [--out FILE] [--seed 0]
        [--tangent either] [--beam K] [--n-starts K|all] [--max-skip K] [--no-merges]
        [--kw NAME=VALUE ...]

Writes markdown to experiments/results/label_families.md (the develop ranges) and
label_families_wide.md (the wide ones; ``--out`` names the first, the second gets
``_wide``). Every cell of a size has the same rows M = N + 7, so ``label`` compiles once
per N and anchor setting, and runs once per cell.
"""

from __future__ import annotations

import argparse
import ast
import math
import os
import time
from typing import NamedTuple

import jax
import numpy as np

from dlojax import families as F
from dlojax import sensor, shapes
from dlojax.baselines import label_naive
from dlojax.labeling import LabelOptions, label
from dlojax.metrics import label_accuracy
from dlojax.spec import DLOSpec
from experiments._common import command_line

CHUNK = 250  # frames generated at once (the loops' ride-over holds B P^2 values)
TOOL_ROWS = max(F.STRAYS_DEVELOP.markers[1], F.STRAYS_WIDE.markers[1])


class Family(NamedTuple):
    title: str
    what: str
    ns: tuple
    bars: dict  # N -> (percent, "bar" | "aim")
    ranges: tuple  # (develop, wide)
    make: object  # (key, batch, n, ranges) -> Scene
    tracker: sensor.TrackerModel = sensor.TrackerModel()
    strays: bool = False


def _cable(key, batch, n, ranges):
    return F.hand_placed(key, batch, n, ranges)


BAR99 = {16: (99.0, "bar"), 32: (99.0, "bar")}
FAMILIES = {
    "hand": Family(
        "hand-placed markers", "smooth or hanging cables (half each), every gap off the "
        "nominal spacing by a uniform fraction up to +-15 % (wide: 20 %), drawn per frame",
        (8, 16, 32), BAR99, (F.HAND_DEVELOP, F.HAND_WIDE), _cable),
    "stiff": Family(
        "stiff cables", "straight runs in 3D, 2-5 bends of 20-90 deg over 1-3 cm each "
        "(wide: 1-6, 10-120 deg, 0.5-4 cm)", (8, 16, 32), BAR99,
        (F.STIFF_DEVELOP, F.STIFF_WIDE), F.stiff),
    "loops": Family(
        "overlapping loops", "prolate trochoids on a table, loop radius 4-9 cm, advance "
        "2.5-6 cm a radian (wide: 3-11, 2-7), crossings raised a cable diameter, at least "
        "5 markers a loop", (16, 32), BAR99, (F.LOOPS_DEVELOP, F.LOOPS_WIDE), F.loops),
    "tight-loops": Family(
        "tighter loops", "the same loops with fewer than 5 markers a loop", (8, 16),
        {8: (90.0, "aim"), 16: (90.0, "aim")}, (F.TIGHT_LOOPS_DEVELOP, F.TIGHT_LOOPS_WIDE),
        F.loops),
    "loops-hidden": Family(
        "loops, 10 % hidden", "the loops of at least 5 markers a loop, ~10 % of the "
        "markers hidden in bursts (mean run 2 slots)", (16, 32),
        {16: (90.0, "bar"), 32: (90.0, "bar")}, (F.LOOPS_DEVELOP, F.LOOPS_WIDE), F.loops,
        sensor.TrackerModel(hide_fraction=0.1, burst_length=2.0)),
    "serpentine": Family(
        "serpentines", "straight runs of 10-20 cm on a table joined by U-turns of radius "
        "0.8-1.6 cm (wide: 8-25 cm, 0.6-2 cm), neighbouring runs 2 radii apart",
        (8, 16, 32), {n: (90.0, "aim") for n in (8, 16, 32)},
        (F.SERPENTINE_DEVELOP, F.SERPENTINE_WIDE), F.serpentine),
    "strays": Family(
        "tool strays", "smooth or hanging cables at the exact spacing, and a rigid tool of "
        "3-4 markers (wide: 3-5) whose nearest marker lies 2-30 cm (wide: 1.5-35 cm) from "
        "the cable", (8, 16, 32), BAR99, (F.CABLE_DEVELOP, F.CABLE_WIDE), _cable,
        strays=True),
    "merges": Family(
        "line-of-sight merges", "smooth or hanging cables at the exact spacing, in every "
        "frame the two markers closest in angle from the camera seen as one detection",
        (32,), {32: (97.0, "bar")}, (F.CABLE_DEVELOP, F.CABLE_WIDE), _cable,
        sensor.TrackerModel(merge_fraction=1.0)),
}


def cell_frames(fam: Family, n, frames, wide, key, chunk=CHUNK):
    """Detections of ``frames`` frames: points (B, M, 3), true labels (B, M), anchors (B, 3)
    and each frame's closest non-neighbouring markers (B,), in nominal spacings. The
    cables are drawn ``chunk`` frames at a time."""
    ranges = fam.ranges[1 if wide else 0]
    strays = F.STRAYS_WIDE if wide else F.STRAYS_DEVELOP
    rows = n + 2 + TOOL_ROWS - (strays.markers[1] if fam.strays else 0)
    chunk = min(frames, chunk)
    out = []
    for i in range(math.ceil(frames / chunk)):
        kc, ko, ks = jax.random.split(jax.random.fold_in(key, i), 3)
        sc = fam.make(kc, chunk, n, ranges)
        model = fam.tracker._replace(n_rows=rows)
        obs = sensor.observe(ko, sc.markers, model, curve=sc.curve)
        if fam.strays:  # a new tool every chunk, its rows shuffled in with the others
            obs = F.add_tool_strays(ks, obs, sc.curve, strays)
        close = shapes.nonlocal_min_distance(sc.markers, 1.5 * sc.spacing) / sc.spacing
        out.append((obs.points, obs.labels, sc.markers[:, 0], close))
    return [np.concatenate([np.asarray(o[j]) for o in out])[:frames] for j in range(4)]


def chosen_cells(ap, args):
    """The families (``--families``) and sizes (``--n``) a command was given; an unknown
    family is a usage error."""
    names = [s.strip() for s in args.families.split(",") if s.strip()]
    bad = [s for s in names if s not in FAMILIES]
    if bad:
        ap.error(f"unknown families {bad}; choose from {list(FAMILIES)}")
    return names, tuple(int(s) for s in args.n.split(","))


def cells(names, ns):
    """(index, family, N) of every cell of the families ``names`` at the sizes ``ns`` each
    has, in the order of :data:`FAMILIES` (the index seeds a cell's key)."""
    for fi, name in enumerate(FAMILIES):
        if name in names:
            for n in (m for m in FAMILIES[name].ns if m in ns):
                yield fi, name, n


def exact(labels, true):
    return np.asarray(label_accuracy(labels, true).frame_exact)


def exact_either_end(labels, true, n):
    """Exact, or exact with every slot k read as N-1-k."""
    rev = np.where(true >= 0, n - 1 - true, true)
    return exact(labels, true) | exact(labels, rev)


def run_cell(fam, n, frames, wide, key, label_kw):
    points, true, anchor, close = cell_frames(fam, n, frames, wide, key)
    spec = DLOSpec(n, 1.0 / (n - 1))
    kw = dict(label_kw)
    tie = dict(tie_margin=kw.pop("tie_margin")) if "tie_margin" in kw else {}
    opts = LabelOptions(**kw)
    with_anchor = exact(label(points, spec, anchor=anchor, options=opts, **tie).labels, true)
    without = exact_either_end(label(points, spec, options=opts, **tie).labels, true, n)
    naive = exact(label_naive(points, spec, anchor=anchor).labels, true)
    return with_anchor, without, naive, close


def percent_and_error(x):
    """Percent of true values in ``x`` and its standard error (binomial), percent."""
    p = 100.0 * float(np.mean(x))
    return p, 100.0 * math.sqrt(max(p / 100 * (1 - p / 100), 0.0) / len(x))


def row(name, fam, n, result):
    with_anchor, without, naive, close = result
    (p, se), (q, _), (r, _) = map(percent_and_error, (with_anchor, without, naive))
    lo, hi = np.percentile(close, [10, 90])
    bar = fam.bars.get(n)
    mark = "—" if bar is None else (f"{'>=' if p >= bar[0] else '<'} {bar[0]:g}"
                                    + (" (aim)" if bar[1] == "aim" else ""))
    # at 0 or 100 % the standard error says nothing: the 95 % bound (rule of three) instead
    err = (f"± {se:.1f}" if 0 < p < 100 else
           f"(>= {100 - 300 / len(with_anchor):.1f})" if p == 100 else
           f"(<= {300 / len(with_anchor):.1f})")
    return (f"| {fam.title} (`{name}`) | {n} | {lo:.2f}-{hi:.2f} | {p:.1f} {err} | "
            f"{q:.1f} | {r:.1f} | {mark} |")


def table(names, ns, frames, wide, seed, label_kw, command):
    kind = "wide" if wide else "develop"
    opts = ", ".join(f"{k}={v!r}" for k, v in label_kw.items()) or "its defaults"
    lines = [f"# Label accuracy on the scenario families of issue 24: {kind} ranges", "",
             f"Made by `{command}`: {frames} frames a cell, `label` with {opts}. "
             + ("Parameters drawn from `dlojax.families`' `*_WIDE` ranges, wider than the "
                "ones developed on; reported without tuning to them." if wide else
                "Parameters drawn from `dlojax.families`' `*_DEVELOP` ranges."), "",
             "Families (1 m nominal cables, 0.25 mm tracker noise):", ""]
    lines += [f"- {FAMILIES[k].title} (`{k}`): {FAMILIES[k].what}." for k in names]
    lines += ["", "Frames with every detection right (%): PCLG with the anchor (± one "
              "standard error; at 0 or 100 % the 95 % bound), without it (either end may be "
              "slot 0), naive sorting from the anchor. Closest non-neighbours: the closest "
              "pair of markers at least 1.5 slots apart, in spacings, 10th-90th percentile "
              "over the frames. The bar, issue 24's, is for the anchored column.", "",
              "| family | N | closest non-neighbours | PCLG, anchor | PCLG, no anchor | "
              "naive | bar |", "|---|---|---|---|---|---|---|"]
    print("\n".join(lines), flush=True)
    for fi, name, n in cells(names, ns):
        fam = FAMILIES[name]
        key = jax.random.PRNGKey(100_000 * seed + 1000 * fi + n + (500 if wide else 0))
        t = time.perf_counter()
        lines.append(row(name, fam, n, run_cell(fam, n, frames, wide, key, label_kw)))
        print(lines[-1], f"  ({time.perf_counter() - t:.0f} s)", flush=True)
    return lines


def _kw(pairs):
    out = {}
    for pair in pairs:
        k, _, v = pair.partition("=")
        try:
            out[k.strip().replace("-", "_")] = ast.literal_eval(v)
        except (ValueError, SyntaxError):
            out[k.strip().replace("-", "_")] = v
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--frames", type=int, default=1000, help="frames a cell")
    ap.add_argument("--families", default=",".join(FAMILIES),
                    help=f"comma-separated subset of {','.join(FAMILIES)}")
    ap.add_argument("--n", default="8,16,32", help="comma-separated subset of 8,16,32")
    ap.add_argument("--ranges", default="both", choices=("develop", "wide", "both"))
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default=os.path.join(os.path.dirname(__file__), "results",
                                                  "label_families.md"))
    ap.add_argument("--tangent", help="label's tangent rule (default: label's)")
    ap.add_argument("--beam", type=int, help="label's beam width K")
    ap.add_argument("--n-starts", help="label's n_starts, or 'all'")
    ap.add_argument("--max-skip", type=int, help="label's max_skip")
    ap.add_argument("--no-merges", action="store_true", help="label(..., merges=False)")
    ap.add_argument("--kw", action="append", default=[], metavar="NAME=VALUE",
                    help="any other keyword of label (a Python literal), repeatable")
    args = ap.parse_args(argv)
    names, ns = chosen_cells(ap, args)
    label_kw = {}
    for name in ("tangent", "beam", "max_skip"):
        if getattr(args, name) is not None:
            label_kw[name] = getattr(args, name)
    if args.n_starts is not None:
        label_kw["n_starts"] = None if args.n_starts == "all" else int(args.n_starts)
    if args.no_merges:
        label_kw["merges"] = False
    label_kw.update(_kw(args.kw))
    command = command_line("label_families", argv)
    root, ext = os.path.splitext(args.out)
    for wide in {"develop": (False,), "wide": (True,), "both": (False, True)}[args.ranges]:
        lines = table(names, ns, args.frames, wide, args.seed, label_kw, command)
        path = root + ("_wide" if wide else "") + ext
        os.makedirs(os.path.dirname(path) or ".", exist_ok=True)
        with open(path, "w") as f:
            f.write("\n".join(lines) + "\n")


if __name__ == "__main__":
    main()
