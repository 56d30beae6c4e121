"""Many recordings through one ``dlojax label ... --out-dir`` call, beside labelling them
one by one.

A few simulated recordings (moving cable, hidden markers, strays) are copied under the
names of ``--recordings`` takes; one command labels them all into a folder, then the
first ``--one-by-one`` are labelled by one command each, as a script over the files
would. Every output is checked: all its frames, in order, and the labels of the
one-by-one outputs. Each command's peak memory (resident set) is its own, read from
``wait4``.

    python3 -m experiments.bench_many_recordings [--recordings 100] [--frames 10000]
        [--one-by-one 10] [--markers 16] [--no-refine]
"""

from __future__ import annotations

import argparse
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from dlojax.report import markdown_table
from experiments import _common
from experiments._machine import cpu

SOURCES = 4  # distinct recordings, copied under the takes' names


def _run(argv) -> tuple[float, float]:
    """Runs ``dlojax`` with ``argv``; (wall seconds, peak resident set in MiB)."""
    t0 = time.monotonic()
    proc = subprocess.Popen([sys.executable, "-m", "dlojax", *map(str, argv)],
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    _, status, usage = os.wait4(proc.pid, 0)
    seconds = time.monotonic() - t0
    err = proc.stderr.read()
    proc.returncode = os.waitstatus_to_exitcode(status)
    if proc.returncode != 0:
        raise SystemExit(f"dlojax {' '.join(map(str, argv[:3]))} ... failed: {err}")
    return seconds, usage.ru_maxrss / 1024  # KiB on Linux


def _check(out: Path, frames: int, like: Path | None = None) -> int:
    """Checks every frame is in ``out``, in order; returns the frames whose labels differ
    from ``like``'s (0 where not given)."""
    with np.load(out) as z:
        if len(z["frame"]) != frames or not np.array_equal(z["frame"], np.arange(frames)):
            raise SystemExit(f"{out}: frames missing or out of order")
        if like is None:
            return 0
        with np.load(like) as y:
            return int(np.any(z["labels"] != y["labels"], axis=1).sum())


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--recordings", type=int, default=100)
    p.add_argument("--frames", type=int, default=10_000)
    p.add_argument("--one-by-one", type=int, default=10,
                   help="takes also labelled by one command each (their time scaled up)")
    p.add_argument("--markers", type=int, default=16)
    p.add_argument("--no-refine", action="store_true")
    args = p.parse_args(argv)
    k = min(args.one_by_one, args.recordings)
    with tempfile.TemporaryDirectory() as d:
        d = Path(d)
        (d / "takes").mkdir()
        for i in range(min(SOURCES, args.recordings)):
            subprocess.run([sys.executable, "-m", "dlojax", "simulate", "--frames",
                            str(args.frames), "--markers", str(args.markers), "--seed", str(i),
                            "--out", str(d / f"src{i}.npz")], check=True,
                           stdout=subprocess.DEVNULL)
        for i in range(args.recordings):
            src = i % SOURCES
            shutil.copy(d / f"src{src}.npz", d / "takes" / f"take{i:03d}.npz")
            shutil.copy(d / f"src{src}_anchor.npy", d / "takes" / f"take{i:03d}_anchor.npy")
        common = ["--markers", args.markers, "--spacing", 1.0 / (args.markers - 1),
                  "--no-progress", "--no-strict", *(["--no-refine"] if args.no_refine else [])]
        many_s, many_mib = _run(["label", d / "takes" / "take*.npz", *common, "--anchor-track",
                                 "{dir}/{stem}_anchor.npy", "--out-dir", d / "out"])
        one_s, one_mib = 0.0, 0.0
        for i in range(k):
            take = d / "takes" / f"take{i:03d}.npz"
            s, mib = _run(["label", take, *common, "--anchor-track",
                           d / "takes" / f"take{i:03d}_anchor.npy", "--out", d / f"one{i}.npz"])
            one_s, one_mib = one_s + s, max(one_mib, mib)
            _check(d / f"one{i}.npz", args.frames)
        differ = sum(_check(d / "out" / f"take{i:03d}.npz", args.frames,
                            d / f"one{i}.npz" if i < k else None)
                     for i in range(args.recordings))
    total = args.recordings * args.frames
    rows = [{"how": f"one `--out-dir` call, {args.recordings} recordings",
             "frames": f"{total:,}", "wall s": f"{many_s:.0f}",
             "frames/s": f"{total / many_s:,.0f}", "peak memory MiB": f"{many_mib:.0f}"},
            {"how": f"one call a recording, {k} of them", "frames": f"{k * args.frames:,}",
             "wall s": f"{one_s:.0f}", "frames/s": f"{k * args.frames / one_s:,.0f}",
             "peak memory MiB": f"{one_mib:.0f}"}]
    notes = (f"`{_common.command_line('bench_many_recordings', argv)}` on "
             f"{cpu()}: {args.recordings} recordings of {args.frames:,} "
             f"frames ({SOURCES} simulated ones copied), N = {args.markers}, "
             f"{'no refinement' if args.no_refine else 'refined'}; wall time of each "
             "command from its start (JAX's import, compiling with the command's compilation "
             "cache, reading, labelling, writing); peak memory the command's resident set. "
             f"Every output holds its {args.frames:,} frames in order; of the first {k} "
             f"outputs' {k * args.frames:,} frames, {differ} have labels other than the "
             "one-by-one runs'. Throughput ratio, one call over one by one: "
             f"{(total / many_s) / (k * args.frames / one_s):.2f}.")
    _common.write("bench_many_recordings", "Many recordings in one call",
                  markdown_table(rows), notes)


if __name__ == "__main__":
    main()
