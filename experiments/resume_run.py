"""A long run killed midway and resumed gives the output of an uninterrupted one.

A simulated recording (moving cable, hidden markers, strays) is labelled by the command
twice: once uninterrupted, once killed with SIGKILL (no chance to clean up) after a
share of its chunks and then run again with ``--resume``. Every array of the two outputs
is compared; the table says how far the killed run had got, what it left behind, and how
long each part took.

    python3 -m experiments.resume_run [--frames 200000] [--kill-at 0.5] [--track]
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from dlojax.report import markdown_table
from experiments import _common


def _label(args, env, out, extra=()):
    return [sys.executable, "-m", "dlojax", "label", str(args.rec), "--markers",
            str(args.markers), "--spacing", str(1.0 / (args.markers - 1)), "--anchor-track",
            str(args.anchor), "--no-refine", "--no-progress", "--chunk", str(args.chunk),
            *(["--track"] if args.track else []), "--out", str(out), *extra]


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--frames", type=int, default=200_000)
    p.add_argument("--markers", type=int, default=16)
    p.add_argument("--chunk", type=int, default=4096)
    p.add_argument("--kill-at", type=float, default=0.5,
                   help="share of the frames finished when the run is killed")
    p.add_argument("--track", action="store_true")
    args = p.parse_args(argv)
    env = dict(os.environ)
    rows = []
    with tempfile.TemporaryDirectory() as d:
        d = Path(d)
        args.rec, args.anchor = d / "rec.npz", d / "rec_anchor.npy"
        subprocess.run([sys.executable, "-m", "dlojax", "simulate", "--frames",
                        str(args.frames), "--markers", str(args.markers), "--out",
                        str(args.rec)], check=True, env=env, stdout=subprocess.DEVNULL)
        t0 = time.monotonic()
        subprocess.run(_label(args, env, d / "whole.npz"), check=True, env=env,
                       stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        t_whole = time.monotonic() - t0
        # the same run, killed once the given share is finished
        t0 = time.monotonic()
        proc = subprocess.Popen(_label(args, env, d / "est.npz"), env=env,
                                stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        progress = d / ".est.npz.partial" / "progress.json"
        done = 0
        while proc.poll() is None:
            try:
                done = json.loads(progress.read_text())["frames"]
            except (OSError, ValueError, KeyError):
                done = 0
            if done >= args.kill_at * args.frames:
                proc.send_signal(signal.SIGKILL)
                break
            time.sleep(0.2)
        proc.wait()
        t_killed = time.monotonic() - t0
        left = sorted(f.name for f in d.iterdir() if "est" in f.name)
        t0 = time.monotonic()
        subprocess.run(_label(args, env, d / "est.npz", ["--resume"]), check=True, env=env,
                       stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        t_resumed = time.monotonic() - t0
        with np.load(d / "whole.npz") as a, np.load(d / "est.npz") as b:
            same = sorted(a.files) == sorted(b.files) and all(
                np.array_equal(a[k], b[k], equal_nan=a[k].dtype.kind == "f") for k in a.files)
            arrays = len(a.files)
        after = sorted(f.name for f in d.iterdir() if "est" in f.name)
    rows.append({"frames": f"{args.frames:,}", "mode": "track" if args.track else "label",
                 "uninterrupted s": f"{t_whole:.0f}",
                 "killed after (frames finished)": f"{done:,}",
                 "left when killed": ", ".join(left), "killed run s": f"{t_killed:.0f}",
                 "resumed run s": f"{t_resumed:.0f}", "left after": ", ".join(after),
                 "arrays identical": f"{arrays} of {arrays}" if same else "NO"})
    notes = (f"`{_common.command_line('resume_run', argv)}`: `dlojax label rec.npz --markers "
             f"{args.markers} ... --no-refine --chunk {args.chunk} --out est.npz`, killed with "
             "SIGKILL, then the same command with `--resume`; every array of est.npz "
             "compared with an uninterrupted run's (NaN equal to NaN).")
    name = "resume_run" + ("_track" if args.track else "")
    _common.write(name, "A killed run resumed", markdown_table(rows), notes)
    if not same:
        sys.exit(1)


if __name__ == "__main__":
    main()
