"""Labeling and estimating a batch sharded over the devices beside the threaded path.

One process with one CPU device a core (:func:`dlojax.sharding.use_cpu_cores`, as the
command line starts): the same frames labelled (and estimated) on one core, cut over the
cores by threads on one device (``DLOJAX_DEVICES=1``, :mod:`dlojax.parallel`), and
sharded over the devices (:func:`dlojax.sharding.map_frames`), the three timed in turn,
``--repeats`` rounds, the median of each; and whether the sharded labels are the
threaded ones.

    python3 -m experiments.bench_sharding [--frames 4096] [--n 16] [--repeats 5]

Timings on a shared machine are provisional; compare the ratios measured in one run.
Prints markdown and writes experiments/results/bench_sharding.md.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import sys
import time

from dlojax.sharding import use_cpu_cores

DEVICES = use_cpu_cores()  # before anything starts JAX's backend

import jax  # noqa: E402
import numpy as np  # noqa: E402

from dlojax import estimate  # noqa: E402
from dlojax.labeling import label  # noqa: E402
from dlojax.parallel import workers  # noqa: E402
from experiments._machine import cpu  # noqa: E402
from experiments.label_accuracy import frames  # noqa: E402

# (devices to shard over, threads on one device), by the name of the path
PATHS = {"one core": ("1", "1"), "threads": ("1", None), "sharded": (None, None)}


@contextlib.contextmanager
def _path(name):
    devices, threads = PATHS[name]
    old = {k: os.environ.get(k) for k in ("DLOJAX_DEVICES", "DLOJAX_THREADS")}
    for k, v in zip(old, (devices, threads), strict=True):
        if v is None:
            os.environ.pop(k, None)
        else:
            os.environ[k] = v
    try:
        yield
    finally:
        for k, v in old.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


def _time(fn):
    t = time.perf_counter()
    jax.block_until_ready(fn())
    return time.perf_counter() - t


def bench(job, paths, repeats):
    """{path: (median seconds, result)} of ``job()`` on each path, rounds in turn
    after a first (compiling) call each."""
    out = {p: [None, []] for p in paths}
    for p in paths:
        with _path(p):
            out[p][0] = job()
    for _ in range(repeats):
        for p in paths:
            with _path(p):
                out[p][1].append(_time(job))
    return {p: (float(np.median(t)), r) for p, (r, t) in out.items()}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--frames", type=int, default=4096)
    ap.add_argument("--n", type=int, default=16)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--scenario", default="hidden 10% (bursts)")
    ap.add_argument("--out", default="experiments/results/bench_sharding.md")
    argv = sys.argv[1:] if argv is None else list(argv)
    args = ap.parse_args(argv)
    spec, obs, anchor = frames(jax.random.PRNGKey(0), args.n, args.scenario, args.frames)
    pts, anchor = np.asarray(obs.points), np.asarray(anchor)
    paths = list(PATHS)
    rows, same = [], {}
    t0 = time.perf_counter()
    for name, job in (("label", lambda: label(pts, spec, anchor=anchor)),
                      ("estimate", lambda: estimate(pts, spec, anchor=anchor, samples=64))):
        got = bench(job, paths, args.repeats)
        base = got["one core"][0]
        for p in paths:
            sec = got[p][0]
            rows.append(f"| {name} | {p} | {args.frames / sec:,.0f} | {base / sec:.2f} |")
        same[name] = bool(np.array_equal(np.asarray(got["sharded"][1].order),
                                         np.asarray(got["threads"][1].order)))
    lines = [
        "# Labeling sharded over the devices beside the threaded path",
        "",
        "| job | path | frames/s | vs one core |",
        "|---|---|---|---|",
        *rows,
        "",
        f"{args.frames} frames, N = {args.n}, M = N + 2, scenario '{args.scenario}' with the "
        f"clamp as anchor; {DEVICES} CPU devices, {workers()} cores for the threads; the "
        f"median of {args.repeats} rounds, the paths timed in turn. Sharded labels equal to "
        f"the threaded ones: label {'yes' if same['label'] else 'NO'}, estimate "
        f"{'yes' if same['estimate'] else 'NO'}. {cpu()}, JAX {jax.__version__}. Wall "
        f"{time.perf_counter() - t0:.0f} s.",
        "",
        "Command: `python3 -m experiments.bench_sharding"
        + "".join(" " + a for a in argv) + "`",
    ]
    text = "\n".join(lines) + "\n"
    print(text)
    os.makedirs(os.path.dirname(args.out) or ".", exist_ok=True)
    with open(args.out, "w") as f:
        f.write(text)


if __name__ == "__main__":
    main()
