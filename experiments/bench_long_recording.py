"""A long recording through ``dlojax label`` in bounded memory: frames/s and peak memory.

Writes a recording of ``--frames`` frames (default 1 000 000, N = 16 markers), runs the
command line on it in chunks with the progress bar, and measures the command's wall time
and peak resident memory (``ru_maxrss`` of the child process). A second run on a short
recording (two chunks) gives the memory floor (Python, JAX, the compiled estimator): if
memory is bounded, the long run's peak stays near it instead of growing with the frames.

    python3 -m experiments.bench_long_recording              # the full run
    python3 -m experiments.bench_long_recording --frames 20000   # quick
    python3 -m experiments.bench_long_recording --track      # labels by tracking

The recording plays a simulated moving cable forwards and backwards, so that it moves
continuously however long it is. With ``--track`` the command labels by tracking, its
state carried from chunk to chunk; the labels of the recording's first ``--prefix``
frames are then compared with those of one :func:`dlojax.track` call on those frames.

Prints a markdown table and writes it to ``experiments/results/bench_long_recording.md``
(``_track`` with ``--track``, ``_small`` under a million frames).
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


def swung_frames(n_markers: int, n_base: int, seed: int):
    """A hanging cable swung and flicked, seen at 60 Hz with 10 % of its markers hidden in
    bursts lasting up to a second (:mod:`dlojax.sequences`): a recording to track."""
    import jax

    from dlojax import sequences

    rec = sequences.swung(jax.random.PRNGKey(seed), 1, n_base, n_markers)
    pts, _, _ = sequences.observe(jax.random.PRNGKey(seed + 1), rec,
                                  sequences.Faults(hidden=0.1))
    return (np.asarray(pts[0], np.float32), 1.0 / (n_markers - 1),
            "a hanging cable swung at 60 Hz, 10 % hidden in bursts")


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


def cycle(frames: np.ndarray, n_base: int) -> np.ndarray:
    """Indices into a base recording of ``n_base`` frames played forwards, then backwards,
    and again: the cable never jumps from the last frame to the first."""
    period = max(2 * n_base - 2, 1)
    phase = np.asarray(frames) % period
    return np.where(phase < n_base, phase, period - phase)


def write_recording(path: Path, n_frames: int, base: np.ndarray, chunk: int = 65536):
    """Writes ``n_frames`` frames cycling through ``base`` (see :func:`cycle`), a chunk at
    a time."""
    m = base.shape[1]
    w = NpzStreamWriter(path, {"points": ((n_frames, m, 3), np.float32),
                               "frame": ((n_frames,), np.int64)})
    for a in range(0, n_frames, chunk):
        b = min(a + chunk, n_frames)
        w.write({"points": base[cycle(np.arange(a, b), base.shape[0])],
                 "frame": np.arange(a, b)})
    w.close()


def prefix_agrees(out: Path, base: np.ndarray, n_markers: int, spacing: float,
                  prefix: int) -> tuple[int, int]:
    """Frames of the first ``prefix`` whose labels in the command's output equal those of
    one :func:`dlojax.track` call on those frames, and ``prefix``."""
    from dlojax import DLOSpec, track

    points = base[cycle(np.arange(prefix), base.shape[0])]
    one = np.asarray(track(points, DLOSpec(n_markers, spacing)).labeling.labels)
    labels, _ = npz_member(out, "labels")
    same = np.all(np.asarray(labels[:prefix]) == one, -1)
    return int(same.sum()), prefix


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
    ap.add_argument("--track", action="store_true", help="dlojax label --track")
    ap.add_argument("--prefix", type=int, default=3 * 4096,
                    help="with --track, frames compared with one track call (3 chunks)")
    ap.add_argument("--workdir", help="where the recording and estimate go (default: a "
                    "temporary folder, removed after)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--data", choices=("moving", "swung"), default="moving",
                    help="the base recording: the simulated moving cable (fast: most of its "
                    "frames are labelled afresh when tracking), or a hanging cable swung at "
                    "60 Hz")
    args = ap.parse_args(argv)

    frames_of = swung_frames if args.data == "swung" else base_frames
    base, spacing, source = frames_of(args.markers, args.base, args.seed)
    extra = (["--no-refine"] if args.no_refine else []) + (["--track"] if args.track else [])
    agree = None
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
            if args.track and t == args.frames:
                agree = prefix_agrees(out, base, args.markers, spacing, min(args.prefix, t))
            out.unlink()
            rec.unlink()

    head = ("| run | frames | input MiB | output MiB | wall s | frames/s (incl. start-up) "
            "| peak RSS MiB | ok % |")
    lines = [
        f"Long recording through `dlojax label{' --track' if args.track else ''}` "
        f"(N = {args.markers}, chunk {args.chunk}, "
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
    if agree is not None:
        lines += ["", f"Labels of the first {agree[1]:,} frames: {agree[0]:,} the same as one "
                  f"`dlojax.track` call on those frames."]
    lines += ["", "Command: `python3 -m experiments.bench_long_recording"
              + "".join(f" {a}" for a in (argv if argv is not None else sys.argv[1:])) + "`"]
    table = "\n".join(lines)
    print(table)
    results = ROOT / "experiments" / "results"
    results.mkdir(parents=True, exist_ok=True)
    small = "" if args.frames >= 1_000_000 else "_small"
    name = (f"bench_long_recording{'_track' if args.track else ''}"
            f"{'_swung' if args.data == 'swung' else ''}{small}.md")
    (results / name).write_text(table + "\n")


if __name__ == "__main__":
    main()
