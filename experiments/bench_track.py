"""Tracked frames a second beside per-frame labeling of the same frames, in one run.

R recordings of T frames (cables dragged in loops on a table at 60 Hz, or swung hanging,
10 % of marker-frames hidden in bursts) labelled by :func:`dlojax.tracking.track`, all
recordings in one call, and by :func:`dlojax.label` frame by frame; each timed after a
call that compiles, best of ``--repeat``.

    python3 -m experiments.bench_track --recordings 32 --frames 256
"""

from __future__ import annotations

import argparse
import time

import jax
import numpy as np

from dlojax import sequences as Q
from dlojax.labeling import label
from dlojax.spec import DLOSpec
from dlojax.tracking import track
from experiments._common import command_line, write
from experiments._machine import cpu


def best_of(fn, repeat):
    fn()  # compiles
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return min(times)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--recordings", type=int, default=32)
    ap.add_argument("--frames", type=int, default=256)
    ap.add_argument("--markers", type=int, default=16)
    ap.add_argument("--family", default="loops", help="loops, tight-loops, serpentine or swung")
    ap.add_argument("--repeat", type=int, default=3)
    args = ap.parse_args(argv)
    key = jax.random.PRNGKey(0)
    r, t, n = args.recordings, args.frames, args.markers
    if args.family == "swung":
        rec = Q.swung(key, r, t, n)
    else:
        rec = Q.dragged(key, r, t, n, args.family)
    pts, _, _ = Q.observe(jax.random.PRNGKey(1), rec, Q.Faults(hidden=0.1))
    spec = DLOSpec(n, rec.spacing)
    flat, anc = pts.reshape(-1, *pts.shape[2:]), rec.anchor.reshape(-1, 3)
    out = {}

    def tracked():
        out["track"] = track(pts, spec, anchor=rec.anchor)
        jax.block_until_ready(out["track"].labeling.labels)

    def framewise():
        jax.block_until_ready(label(flat, spec, anchor=anc).labels)

    t_track = best_of(tracked, args.repeat)
    t_label = best_of(framewise, args.repeat)
    frames = r * t
    tr = out["track"]
    rows = ["| frames (R x T) | track frames/s | label frames/s | track : label | fresh "
            "frames | scans |", "|---|---|---|---|---|---|",
            f"| {frames:,} ({r} x {t}) | {frames / t_track:,.0f} | {frames / t_label:,.0f} | "
            f"{t_label / t_track:.2f} | {100 * np.asarray(tr.fresh).mean():.1f} % | "
            f"{tr.passes} |"]
    notes = (f"{args.family}, N = {n}, 60 Hz, 10 % hidden in bursts, the clamp track as "
             f"anchor; cpu {cpu()}.\n\nCommand: `{command_line('bench_track', argv)}`")
    write("bench_track", "Tracking throughput beside per-frame labeling", "\n".join(rows), notes)


if __name__ == "__main__":
    main()
