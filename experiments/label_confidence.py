"""Whether ``ok`` means something: the frames the labeler calls in doubt against the
frames it labels wrong (issue 24, item 6).

``label`` (defaults, the anchor given) judges every chain it chooses
(:func:`dlojax.labeling.judged`): a frame is ``IN_DOUBT`` (``ok`` False, its labels kept)
where a detection left out could fill a hidden slot, two seen neighbours lie further
apart than their arc allows, or another chain it walked is nearly as likely
(``confidence`` under :data:`dlojax.labeling.CONFIDENT`). On the scenarios of
experiments/label_accuracy.py and the families of experiments/label_families.py (develop
and wide ranges) this counts, per cell, the frames labelled wrong (not every detection's
true label) and how many of them are flagged (not ``ok``), and the share of the frames
labelled right that are flagged; first of all on the recording ``dlojax simulate`` writes
(a moving cable, markers hidden in bursts, a spurious detection near it): what a new
user labels first.

    python3 -m experiments.label_confidence [--frames 300] [--n 16,32]
        [--ranges develop|wide|both] [--out FILE]

Writes markdown to experiments/results/label_confidence.md.
"""

from __future__ import annotations

import argparse
import os

import jax
import numpy as np

from dlojax.labeling import CONFIDENT, label
from dlojax.spec import DLOSpec, FrameStatus
from experiments import label_accuracy as A
from experiments import label_families as LF
from experiments._common import command_line


def cells(frames, ns, ranges=(False, True)):
    """(name, N, points, true labels, anchors) of every cell (``ranges``: the families'
    develop ranges, False, and the wide ones, True)."""
    from dlojax.synthetic import make_recording

    for n in ns:  # dlojax simulate's recording, as the command writes it
        rec = make_recording(seed=n, n_frames=frames, n_markers=n)
        yield "`dlojax simulate` (moving, 10 % hidden, a stray)", n, rec.points, rec.labels, \
            rec.anchor
    for si, name in enumerate(A.SCENARIOS):
        for n in ns:
            spec, obs, anchor = A.frames(jax.random.PRNGKey(7_000 + 100 * si + n), n, name,
                                         frames)
            yield name, n, obs.points, obs.labels, anchor
    for wide in ranges:
        for fi, (key, fam) in enumerate(LF.FAMILIES.items()):
            for n in (m for m in fam.ns if m in ns):
                k = jax.random.PRNGKey(9_000 + 1000 * fi + n + (500 if wide else 0))
                points, true, anchor, _ = LF.cell_frames(fam, n, frames, wide, k)
                yield (f"{fam.title} (`{key}`){', wide' if wide else ''}", n, points, true,
                       anchor)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--frames", type=int, default=300, help="frames a cell")
    ap.add_argument("--n", default="16,32")
    ap.add_argument("--ranges", default="both", choices=("develop", "wide", "both"),
                    help="the families' ranges")
    ap.add_argument("--out", default=os.path.join(os.path.dirname(__file__), "results",
                                                  "label_confidence.md"))
    args = ap.parse_args(argv)
    ns = tuple(int(s) for s in args.n.split(","))
    command = command_line("label_confidence", argv)
    lines = ["# Frames in doubt against frames labelled wrong", "",
             f"Made by `{command}`: {args.frames} frames a cell, `label` with its defaults "
             f"and the anchor (confidence threshold {CONFIDENT:g}). Wrong: a frame with any "
             "detection's label not its true one. Flagged: not `ok` (in doubt, or no "
             "chain). Caught: flagged wrong frames over wrong frames; false alarms: flagged "
             "right frames over right frames. Median confidence of the right and the wrong "
             "frames.", "",
             "| cell | N | wrong | caught | false alarms | in doubt | confidence, right / "
             "wrong |", "|---|---|---|---|---|---|---|"]
    print("\n".join(lines), flush=True)
    tot = np.zeros(4, int)  # wrong, caught, right, false alarms
    ranges = {"develop": (False,), "wide": (True,), "both": (False, True)}[args.ranges]
    for name, n, points, true, anchor in cells(args.frames, ns, ranges):
        spec = DLOSpec(n, 1.0 / (n - 1))
        lab = label(points, spec, anchor=anchor)
        right = LF.exact(lab.labels, true)
        flagged = ~np.asarray(lab.ok)
        doubt = np.asarray(lab.status) == FrameStatus.IN_DOUBT
        conf = np.asarray(lab.confidence)
        w, c = int((~right).sum()), int((flagged & ~right).sum())
        r, f = int(right.sum()), int((flagged & right).sum())
        tot += (w, c, r, f)
        med = [f"{np.median(conf[m]):.2f}" if m.any() else "—" for m in (right, ~right)]
        lines.append(f"| {name} | {n} | {w} | {c} ({100 * c / max(w, 1):.0f} %) | {f} "
                     f"({100 * f / max(r, 1):.1f} %) | {int(doubt.sum())} | "
                     f"{med[0]} / {med[1]} |")
        print(lines[-1], flush=True)
    w, c, r, f = tot
    lines += ["", f"All cells: {w} frames wrong, {c} of them flagged ({100 * c / max(w, 1):.1f}"
              f" %); {r} right, {f} of them flagged ({100 * f / max(r, 1):.2f} %)."]
    print(lines[-1])
    os.makedirs(os.path.dirname(args.out) or ".", exist_ok=True)
    with open(args.out, "w") as fh:
        fh.write("\n".join(lines) + "\n")


if __name__ == "__main__":
    main()
