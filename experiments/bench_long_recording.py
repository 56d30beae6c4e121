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


FAULTS = {"nan burst": 0.02, "empty": 0.01, "strays": 0.05, "duplicated rows": 0.01,
          "full (3N detections)": 0.005, "inf": 0.005}
"""Tracker faults a --faults recording injects, and the share of frames each hits: NaN
rows in bursts of frames, frames with no detection, 1-3 strays, a detection repeated
exactly, frames whose every one of the 3N rows holds a detection, an inf coordinate."""


def inject_faults(points: np.ndarray, frames: np.ndarray, n_markers: int,
                  counts: dict) -> np.ndarray:
    """``points`` (K, M, 3) with the :data:`FAULTS` injected into a copy with 3N rows,
    drawn from each frame's number (the same faults wherever a chunk starts); counts the
    frames each fault hit into ``counts``."""
    k = points.shape[0]
    out = np.full((k, 3 * n_markers, 3), np.nan, np.float32)
    out[:, : points.shape[1]] = points[:, : 3 * n_markers]
    for i, f in enumerate(frames):
        rng = np.random.default_rng(int(f) * 7919 + 1)
        u = rng.random(len(FAULTS))
        seen = np.flatnonzero(np.isfinite(out[i]).all(-1))
        centre = out[i][seen].mean(0) if seen.size else np.zeros(3, np.float32)
        free = np.flatnonzero(~np.isfinite(out[i]).all(-1))
        hit = dict(zip(FAULTS, u < np.array(list(FAULTS.values())), strict=True))
        hit["nan burst"] = (int(f) // 25) % 50 == 0  # 25 frames in a row, every 1250
        if hit["nan burst"] and seen.size:
            out[i, rng.choice(seen, size=max(1, seen.size // 3), replace=False)] = np.nan
        if hit["strays"] and free.size:
            n = min(free.size, int(rng.integers(1, 4)))
            out[i, free[:n]] = centre + rng.normal(scale=0.5, size=(n, 3))
            free = free[n:]
        if hit["duplicated rows"] and seen.size and free.size:
            out[i, free[0]] = out[i, rng.choice(seen)]
        if hit["full (3N detections)"]:
            gone = ~np.isfinite(out[i]).all(-1)
            out[i, gone] = centre + rng.normal(scale=0.5, size=(int(gone.sum()), 3))
        if hit["inf"] and seen.size:
            out[i, rng.choice(seen), int(rng.integers(3))] = np.inf
        if hit["empty"]:
            out[i] = np.nan
        for name, h in hit.items():
            counts[name] = counts.get(name, 0) + int(h)
    return out


def write_recording(path: Path, n_frames: int, base: np.ndarray, chunk: int = 65536,
                    faults_for: int | None = None, counts: dict | None = None):
    """Writes ``n_frames`` frames cycling through ``base`` (see :func:`cycle`), a chunk at
    a time; with ``faults_for`` = N, the :data:`FAULTS` injected (counted in ``counts``)."""
    m = base.shape[1] if faults_for is None else 3 * faults_for
    w = NpzStreamWriter(path, {"points": ((n_frames, m, 3), np.float32),
                               "frame": ((n_frames,), np.int64)})
    for a in range(0, n_frames, chunk):
        b = min(a + chunk, n_frames)
        pts = base[cycle(np.arange(a, b), base.shape[0])]
        if faults_for is not None:
            pts = inject_faults(pts, np.arange(a, b), faults_for, counts)
        w.write({"points": pts, "frame": np.arange(a, b)})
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
           "--no-strict", *extra]  # a benchmark: no anchor, and the checks say so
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
    ap.add_argument("--faults", action="store_true",
                    help="a soak: tracker faults injected (NaN bursts, empty and full "
                    "frames, strays, duplicated rows, inf), every frame checked out in order")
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
        injected: dict = {}
        for label, t in (("floor (2 chunks)", 2 * args.chunk), ("long recording", args.frames)):
            rec = tmp / f"rec_{t}.npz"
            injected.clear()
            write_recording(rec, t, base, faults_for=args.markers if args.faults else None,
                            counts=injected)
            in_mb = rec.stat().st_size / 2**20
            seconds, rss, summary = run_label(rec, tmp / f"est_{t}.npz", args.markers, spacing,
                                              args.chunk, extra)
            out = tmp / f"est_{t}.npz"
            ok, _ = npz_member(out, "ok")
            curve, _ = npz_member(out, "curve")
            assert ok.shape == (t,) and curve.shape[0] == t, "output lost frames"
            frame, _ = npz_member(out, "frame")
            in_order = bool(np.array_equal(np.asarray(frame[:]), np.arange(t)))
            assert in_order, "output frames out of order"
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
    if args.faults:
        lines += ["", f"Faults injected into the long recording (frames hit; a frame may have "
                  f"several): " + ", ".join(f"{k} {v:,}" for k, v in injected.items())
                  + ". Every frame came out, in order (the output's `frame` is 0..T-1); the "
                  "command's summary of the frames by reason: " + hi["summary"]]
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
            f"{'_swung' if args.data == 'swung' else ''}{'_faults' if args.faults else ''}"
            f"{small}.md")
    (results / name).write_text(table + "\n")


if __name__ == "__main__":
    main()
