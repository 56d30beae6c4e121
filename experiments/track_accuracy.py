"""Tracked labels against per-frame labels on the same recordings.

For each sequence family of :mod:`dlojax.sequences` (cables dragged along their path on
a table, in loops, tight loops and serpentines; hanging cables swung and flicked), at
the marker counts and frame rates asked for, with the faults asked for: the frames exact
(every row's slot right, with the clamp track as anchor) of :func:`dlojax.label` frame by
frame and of :func:`dlojax.tracking.track`, the share of tracked frames whose labels came
from a fresh labeling, the scans it took, and its wall time (compiles included).

    python3 -m experiments.track_accuracy --recordings 8 --frames 120
    python3 -m experiments.track_accuracy --cells swung:16:60:tool   # one cell
"""

from __future__ import annotations

import argparse
import time

import jax
import numpy as np

from dlojax import sequences as Q
from dlojax.labeling import label
from dlojax.metrics import label_accuracy
from dlojax.spec import DLOSpec
from dlojax.tracking import start_state, track
from experiments._common import command_line, write

RECOVERY_FRAMES = 30
"""A wrong start must be corrected within this many frames (at 60 Hz, half a second)."""

CELLS = (("loops", 16, 60.0, "bursts"), ("tight-loops", 16, 60.0, "bursts"),
         ("serpentine", 16, 60.0, "bursts"), ("swung", 16, 20.0, "bursts"),
         ("swung", 16, 60.0, "bursts"), ("swung", 16, 250.0, "bursts"),
         ("swung", 8, 60.0, "bursts"), ("swung", 16, 60.0, "long-hidden"),
         ("swung", 16, 60.0, "tool"), ("swung", 16, 60.0, "merges"))


def faults(name, hidden):
    """The tracker's faults of a cell: ``hidden`` of the marker-frames hidden in bursts,
    and with ``long-hidden`` one marker hidden for 1 s, ``tool`` a 4-marker tool passing
    within 2-10 cm, ``merges`` line-of-sight merges in 5 % of frames."""
    extra = {"bursts": {}, "long-hidden": dict(long_hidden=1.0), "tool": dict(tool_markers=4),
             "merges": dict(merge_fraction=0.05)}
    if name not in extra:
        raise SystemExit(f"faults must be one of {', '.join(extra)}, got {name!r}")
    return Q.Faults(hidden=hidden, **extra[name])


def run_cell(family, n, rate, fault_model, n_rec, n_frames, seed):
    key = jax.random.PRNGKey(seed)
    k_rec, k_obs = jax.random.split(key)
    if family == "swung":
        rec = Q.swung(k_rec, n_rec, n_frames, n, rate=rate)
    else:
        rec = Q.dragged(k_rec, n_rec, n_frames, n, family, rate=rate)
    pts, lab, order = Q.observe(k_obs, rec, fault_model)
    spec = DLOSpec(n, rec.spacing)
    m = pts.shape[2]
    t0 = time.perf_counter()
    tr = track(pts, spec, anchor=rec.anchor)
    wall = time.perf_counter() - t0
    tracked = np.asarray(label_accuracy(np.asarray(tr.labeling.labels).reshape(-1, m),
                                        lab.reshape(-1, m)).frame_exact)
    per = label(pts.reshape(-1, m, 3), spec, anchor=rec.anchor.reshape(-1, 3))
    framewise = np.asarray(label_accuracy(np.asarray(per.labels), lab.reshape(-1, m)).frame_exact)
    # a wrong start: frame 0's chain shifted by one slot (its first marker left out, its
    # last slot hidden), a chain that passes every check; frames until the labels are
    # right again
    true0 = order[:, 0]
    wrong = np.concatenate([true0[:, 1:], np.full((true0.shape[0], 1), -1)], 1)
    st = jax.vmap(lambda p, o: start_state(p, o, spec))(pts[:, 0], wrong)
    rt = track(pts[:, 1:], spec, anchor=rec.anchor[:, 1:], state=st)
    ok_after = np.asarray(label_accuracy(
        np.asarray(rt.labeling.labels).reshape(-1, m), lab[:, 1:].reshape(-1, m)).frame_exact
    ).reshape(n_rec, -1)
    first = np.where(ok_after.any(1), ok_after.argmax(1) + 1, n_frames)
    return dict(label=framewise.mean(), track=tracked.mean(),
                recovered=np.mean(first <= RECOVERY_FRAMES),
                fresh=np.asarray(tr.fresh).mean(), passes=tr.passes, wall=wall,
                flagged_wrong=np.mean(~np.asarray(tr.labeling.ok).reshape(-1)[~tracked])
                if np.any(~tracked) else float("nan"))


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--recordings", type=int, default=8)
    ap.add_argument("--frames", type=int, default=120)
    ap.add_argument("--hidden", type=float, default=0.1)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--cells", default=None,
                    help="family:N:rate[:faults],... (default: every cell of CELLS)")
    args = ap.parse_args(argv)
    cells = CELLS if args.cells is None else [
        (c[0], int(c[1]), float(c[2]), c[3] if len(c) > 3 else "bursts")
        for c in (c.split(":") for c in args.cells.split(","))]
    rows = ["| sequence | N | rate (Hz) | faults | per-frame label exact | tracked exact | "
            "fresh frames | scans | wrong frames flagged | wrong start right within 30 frames "
            "| wall s |",
            "|---|---|---|---|---|---|---|---|---|---|---|"]
    for family, n, rate, fault in cells:
        r = run_cell(family, n, rate, faults(fault, args.hidden), args.recordings,
                     args.frames, args.seed)
        rows.append(f"| {family} | {n} | {rate:g} | {fault} | {100 * r['label']:.1f} % | "
                    f"{100 * r['track']:.1f} % | {100 * r['fresh']:.1f} % | {r['passes']} | "
                    f"{100 * r['flagged_wrong']:.0f} % | {100 * r['recovered']:.0f} % | "
                    f"{r['wall']:.1f} |")
        print(rows[-1], flush=True)
    notes = (f"{args.recordings} recordings of {args.frames} frames a cell, "
             f"{100 * args.hidden:g} % of marker-frames hidden in bursts of 1-3 slots for up "
             "to 1 s (faults `bursts`; the others add to it: `long-hidden` one marker hidden "
             "for 1 s from a quarter in, `tool` a 4-marker tool passing within 2-10 cm, "
             "`merges` line-of-sight merges in 5 % of frames), 0.25 mm noise, the clamp track "
             "as anchor; fresh frames: frames whose "
             "labels came from a fresh labeling; wrong frames flagged: of the tracked frames not "
             "exact, the share not ok; wrong start: every recording started again from frame "
             "0's chain shifted by a slot, the share right again within 30 frames; wall time "
             "includes compiles.\n\n"
             f"Command: `{command_line('track_accuracy', argv)}`")
    write("track_accuracy", "Tracked against per-frame labels", "\n".join(rows), notes)


if __name__ == "__main__":
    main()
