"""A long recording through ``dlojax label`` in bounded memory: frames/s and peak memory.

Writes a recording of ``--frames`` frames (default 1 000 000, N = 16 markers), runs the
command line on it in chunks with the progress bar, and measures the command's wall time
and peak resident memory (``ru_maxrss`` of the child process). A second run on a short
recording (two chunks) gives the memory floor (Python, JAX, the compiled estimator): if
memory is bounded, the long run's peak stays near it instead of growing with the frames.

    PYTHONPATH=. python experiments/bench_long_recording.py              # the full run
    PYTHONPATH=. python experiments/bench_long_recording.py --frames 20000   # quick

Prints a markdown table and writes it to ``experiments/results/bench_long_recording.md``.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from dlojax._ondisk import NpzStreamWriter, npz_member  # noqa: E402
from experiments._machine import cpu  # noqa: E402


def base_frames(n_markers: int, n_base: int, seed: int):
    """A short simulated moving-cable recording, repeated to make the long one."""
    try:
        from dlojax.synthetic import make_recording

        rec = make_recording(seed=seed, n_frames=n_base, n_markers=n_markers, motion="moving",
                             hide_fraction=0.1, n_outliers=1)
        return rec.points.astype(np.float32), rec.spacing, "simulated moving cable"
    except ImportError:
        # Without the simulator: shuffled noisy arcs, enough for a throughput measurement.
        rng = np.random.default_rng(seed)
        spacing = 1.0 / (n_markers - 1)
        s = np.arange(n_markers) * spacing
        k = 0.5 + 2.5 * rng.random((n_base, 1))
        p = np.stack([np.sin(k * s) / k, (1 - np.cos(k * s)) / k, 0 * s + 0 * k], -1)
        p += rng.normal(scale=2.5e-4, size=p.shape)
        p = np.concatenate([p, np.full((n_base, 2, 3), np.nan)], axis=1)
        p = np.take_along_axis(p, rng.permuted(np.tile(np.arange(n_markers + 2), (n_base, 1)),
                                               axis=1)[..., None], axis=1)
        return p.astype(np.float32), spacing, "noisy arcs (simulator not installed)"


def write_recording(path: Path, n_frames: int, base: np.ndarray, chunk: int = 65536):
    """Writes ``n_frames`` frames cycling through ``base``, a chunk at a time."""
    m = base.shape[1]
    w = NpzStreamWriter(path, {"points": ((n_frames, m, 3), np.float32),
                               "frame": ((n_frames,), np.int64)})
    for a in range(0, n_frames, chunk):
        b = min(a + chunk, n_frames)
        idx = np.arange(a, b) % base.shape[0]
        w.write({"points": base[idx], "frame": np.arange(a, b)})
    w.close()


def run_label(rec: Path, out: Path, n_markers: int, spacing: float, chunk: int, extra=()):
    """Runs ``dlojax label``; returns (seconds, peak RSS in MiB, stdout)."""
    # No compilation cache: both runs compile alike, so that their difference is the
    # labelling alone (with one, the second run would read what the first compiled).
    env = dict(os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""),
               DLOJAX_COMPILE_CACHE="off", JAX_COMPILATION_CACHE_DIR="")
    cmd = [sys.executable, "-m", "dlojax", "label", str(rec), "--markers", str(n_markers),
           "--spacing", f"{spacing:.9g}", "--chunk", str(chunk), "--progress", "--out", str(out),
           *extra]
    start = time.perf_counter()
    proc = subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, text=True)
    stdout = proc.stdout.read()
    _, status, usage = os.wait4(proc.pid, 0)
    seconds = time.perf_counter() - start
    proc.returncode = os.waitstatus_to_exitcode(status)
    if proc.returncode != 0:
        raise SystemExit(f"dlojax label failed with status {proc.returncode}")
    return seconds, usage.ru_maxrss / 1024.0, stdout.strip()


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=1_000_000)
    ap.add_argument("--markers", type=int, default=16)
    ap.add_argument("--chunk", type=int, default=4096)
    ap.add_argument("--base", type=int, default=2000, help="distinct simulated frames")
    ap.add_argument("--no-refine", action="store_true")
    ap.add_argument("--workdir", help="where the recording and estimate go (default: a "
                    "temporary folder, removed after)")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)

    base, spacing, source = base_frames(args.markers, args.base, args.seed)
    extra = ["--no-refine"] if args.no_refine else []
    with tempfile.TemporaryDirectory(dir=args.workdir) as tmp:
        tmp = Path(tmp)
        rows = []
        for label, t in (("floor (2 chunks)", 2 * args.chunk), ("long recording", args.frames)):
            rec = tmp / f"rec_{t}.npz"
            write_recording(rec, t, base)
            in_mb = rec.stat().st_size / 2**20
            seconds, rss, summary = run_label(rec, tmp / f"est_{t}.npz", args.markers, spacing,
                                              args.chunk, extra)
            out = tmp / f"est_{t}.npz"
            ok, _ = npz_member(out, "ok")
            curve, _ = npz_member(out, "curve")
            assert ok.shape == (t,) and curve.shape[0] == t, "output lost frames"
            rows.append({"run": label, "frames": t, "input MiB": in_mb,
                         "output MiB": out.stat().st_size / 2**20, "seconds": seconds,
                         "frames/s": t / seconds, "peak RSS MiB": rss,
                         "ok %": 100.0 * np.asarray(ok[:]).mean(), "summary": summary})
            print(summary, file=sys.stderr)
            out.unlink()
            rec.unlink()

    head = ("| run | frames | input MiB | output MiB | wall s | frames/s (incl. start-up) "
            "| peak RSS MiB | ok % |")
    lines = [
        f"Long recording through `dlojax label` (N = {args.markers}, chunk {args.chunk}, "
        f"refine {'off' if args.no_refine else 'on'}, data: {source}; "
        f"CPU: {cpu()}).",
        "",
        head,
        "|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        lines.append(
            f"| {r['run']} | {r['frames']:,} | {r['input MiB']:.0f} | {r['output MiB']:.0f} | "
            f"{r['seconds']:.1f} | {r['frames/s']:,.0f} | {r['peak RSS MiB']:.0f} | "
            f"{r['ok %']:.1f} |"
        )
    lo, hi = rows
    rate = (hi["frames"] - lo["frames"]) / max(hi["seconds"] - lo["seconds"], 1e-9)
    lines += [
        "",
        f"Steady throughput (difference of the two runs, start-up and compilation removed): "
        f"{rate:,.0f} frames/s. Peak memory of the long run is "
        f"{hi['peak RSS MiB'] - lo['peak RSS MiB']:+.0f} MiB from the floor; holding its "
        f"output in memory would take {hi['output MiB']:.0f} MiB.",
    ]
    table = "\n".join(lines)
    print(table)
    results = ROOT / "experiments" / "results"
    results.mkdir(parents=True, exist_ok=True)
    small = "" if args.frames >= 1_000_000 else "_small"
    name = f"bench_long_recording{small}.md"
    (results / name).write_text(table + "\n")


if __name__ == "__main__":
    main()
