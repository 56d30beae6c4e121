"""Speed of batched PCLG labeling beside the numpy per-frame reference.

Frames per second of :func:`dlojax.labeling.label` at B = 1, 1 000 and 10 000 for
N = 8, 16, 32 with M = N + 2 rows (smooth 1 m cables, 0.25 mm noise), beside the numpy
reference (:mod:`dlojax.testing.reference`, same algorithm, timed on a few frames) and the ratio,
and without the line-of-sight merge reading (``merges=False``, timed alternately with the
default); the latency of one jitted frame (median, 99th percentile), the compile time and
the kernels XLA runs for it (a walk step's, and the rest of a frame that its first group
of walks settles, counted in the compiled program); where
the time goes (beam width K, number of starts, one core or all, the early exit, the walks
of many frames vmapped together or one frame's at a time); and the rate on frames that
may leave the early exit in doubt (hidden markers, ghosts, loops), with and without it.

    PYTHONPATH=. python experiments/bench_label.py [--beam 4] [--sizes 1,1000,10000]

Timings on a shared machine are provisional; compare the ratios measured in one run.
Prints markdown and writes experiments/results/bench_label.md.
"""

from __future__ import annotations

import argparse
import contextlib
import functools
import os
import re
import time

import jax
import numpy as np

from dlojax import sensor, shapes, xla
from dlojax.labeling import DEFAULT_STARTS, EARLY_STARTS, LabelOptions, label, label_batch
from dlojax.labeling import batch as labeling_batch
from dlojax.parallel import workers
from dlojax.spec import DLOSpec
from dlojax.testing.reference import label_reference
from experiments._machine import cpu
from experiments.label_accuracy import frames

# scenarios of experiments/label_accuracy.py whose frames often leave the early exit in doubt
HARD = ("hidden 10% (bursts)", "2 ghosts within 5 cm", "loops on a table")


# frames/s of the paper's published C++ on one core of this kind of machine (issue text)
CPP = {8: 52_000, 16: 24_000, 32: 9_200}

LATENCY_FRAMES = 1000


@contextlib.contextmanager
def _threads(value):
    """DLOJAX_THREADS set to ``value`` (None: unset) inside the block."""
    old = os.environ.get("DLOJAX_THREADS")
    if value is None:
        os.environ.pop("DLOJAX_THREADS", None)
    else:
        os.environ["DLOJAX_THREADS"] = value
    try:
        yield
    finally:
        if old is None:
            os.environ.pop("DLOJAX_THREADS", None)
        else:
            os.environ["DLOJAX_THREADS"] = old


def data(n, b, seed=0):
    spec = DLOSpec(n, 1.0 / (n - 1))
    curve = shapes.smooth(jax.random.PRNGKey(seed), b)
    mk = shapes.markers_on(curve, spec.arclengths)
    obs = sensor.observe(jax.random.PRNGKey(seed + 1), mk, sensor.TrackerModel(n_rows=n + 2))
    return spec, np.asarray(obs.points), np.asarray(mk[:, 0])


def timed(f, repeat=2):
    """Best of ``repeat`` timed calls after a warm-up (the machine is shared: the best is
    the least disturbed)."""
    f()  # compile / warm up
    best = np.inf
    for _ in range(repeat):
        t = time.perf_counter()
        f()
        best = min(best, time.perf_counter() - t)
    return best


def _unchunked(f):
    """Time of ``f`` with the batched core walking one (frame, group of starts) at a time."""
    old = labeling_batch.CHUNK_ENTRIES
    labeling_batch.CHUNK_ENTRIES = 0  # read when the core is traced: retrace around the call
    jax.clear_caches()
    try:
        return timed(f)
    finally:
        labeling_batch.CHUNK_ENTRIES = old
        jax.clear_caches()


_FREE = {"parameter", "get-tuple-element", "tuple", "constant", "bitcast"}


def compiled_program(spec, pts, anc, beam=1):
    """The text of the program :func:`label` compiles for ``pts`` (B, M, 3) with anchors
    ``anc`` (B, 3) and the default options: the same function, static arguments and
    compiler options, so its kernels carry the names the running program's do."""
    core = functools.partial(
        label_batch, spec=spec, params=None, has_anchor=True, tie_margin=1.0,
        options=LabelOptions(beam=beam, tangent="circle", wide_beam=4))
    return jax.jit(core, compiler_options=xla.compiler_options()).lower(
        pts, anc).compile().as_text()


def kernels(spec, pts, anc, beam):
    """Kernels XLA on CPU runs for one frame (B = 1, as :func:`label` compiles it): those
    of one walk step (the walk's loop pass runs two), and those outside the walk's loop
    for a frame that its first group of walks settles (the group's pass and the rest).
    Counted in the compiled program: every instruction but parameters, tuples, constants
    and bitcasts is a kernel (a fusion mostly)."""
    text = compiled_program(spec, pts[:1], anc[:1], beam)
    comps, name, entry = {}, None, None
    for line in text.splitlines():
        if line.endswith("{") and not line.startswith(" "):
            name = line.split()[1 if line.startswith("ENTRY") else 0].lstrip("%")
            entry = name if line.startswith("ENTRY") else entry
            comps[name] = []
        elif name and line.startswith("  "):
            comps[name].append(line)

    def ops(c):
        return [m.group(1) for m in (re.search(r"= \S+ ([\w-]+)\(", ln) for ln in comps[c])
                if m and m.group(1) not in _FREE]

    def bodies(c):
        return [re.search(r"body=%?([\w.\-]+)", ln).group(1) for ln in comps[c]
                if " while(" in ln]

    # the walk's scan inside the loop over groups of starts; a frame walked in one group
    # (beam > 1: no early exit) has no loop over groups
    outer = bodies(entry)[0]
    inner = bodies(outer)
    walk, group = (inner[0], outer) if inner else (outer, None)
    return len(ops(walk)) / 2, len(ops(entry)) + (len(ops(group)) if group else 0)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--beam", type=int, default=1)
    ap.add_argument("--sizes", default="1,1000,10000")
    ap.add_argument("--ref-frames", type=int, default=4)
    ap.add_argument("--out", default=os.path.join(os.path.dirname(__file__), "results",
                                                  "bench_label.md"))
    args = ap.parse_args()
    sizes = [int(s) for s in args.sizes.split(",")]
    k = args.beam
    out = [f"## label: frames/s (beam K = {k}, {DEFAULT_STARTS} starts, M = N + 2, the batch "
           f"cut over {workers()} cores), {jax.devices()[0].platform} ({cpu()}): "
           "provisional", "",
           "| N | B | label frames/s | numpy reference frames/s | ratio | paper's C++ (one "
           "core, greedy, fixed start) | label, merges=False | merges=False : default |",
           "|---|---|---|---|---|---|---|---|"]
    print("\n".join(out), flush=True)
    lat = ["", f"## One jitted frame (B = 1): latency over {LATENCY_FRAMES:,} calls and "
           "compile time", "",
           "| N | median ms | p99 ms | compile s | kernels a walk step | kernels outside the "
           "walk's loop |", "|---|---|---|---|---|---|"]
    where = ["", "## Where the time goes (B = 1000, frames/s)", "",
             f"| N | default: K=1, {DEFAULT_STARTS} starts, {workers()} cores | "
             f"K=1, {DEFAULT_STARTS} starts, 1 core | K=1, all starts, 1 core | "
             f"K=4, {DEFAULT_STARTS} starts, {workers()} cores | "
             f"K=1, {DEFAULT_STARTS} starts, tangent='either', {workers()} cores | "
             f"K=1, {DEFAULT_STARTS} starts, no early exit, {workers()} cores | "
             f"default, one frame's walks at a time (no vmapped chunks) |",
             "|---|---|---|---|---|---|---|---|"]
    hard = ["", "## Frames with hidden markers, ghosts, loops (B = 1000, frames/s, "
            f"{workers()} cores): the early exit where both ends agree on a chain with no "
            "marker hidden (the two most end-like starts, or the first and the walk back "
            f"from its far end), else every start, {EARLY_STARTS} walks a loop pass", "",
            "| N | frames | default (early exit) | no early exit | ratio |",
            "|---|---|---|---|---|"]
    for n in (8, 16, 32):
        spec, pts, anc = data(n, max(sizes))
        nref = args.ref_frames
        opts = LabelOptions(beam=k)
        t_ref = timed(lambda: label_reference(pts[:nref], spec, anchor=anc[:nref], options=opts))
        ref_fps = nref / t_ref
        for b in sizes:
            def run(b=b, merges=True):
                label(pts[:b], spec, anchor=anc[:b], options=opts.replace(merges=merges)
                      ).labels.block_until_ready()
            # side by side, alternating, so that a change of load hits both alike
            t, t_plain = np.inf, np.inf
            for _ in range(2):
                t = min(t, timed(run, repeat=2))
                t_plain = min(t_plain, timed(lambda b=b: run(b, merges=False), repeat=2))
            row = (f"| {n} | {b} | {b / t:,.0f} | {ref_fps:.2f} | {b / t / ref_fps:,.0f}x | "
                   f"{CPP[n]:,} | {b / t_plain:,.0f} | {t / t_plain:.2f} |")
            out.append(row)
            print(row, flush=True)
        t0 = time.perf_counter()
        label(pts[:1], spec, anchor=anc[0], options=opts).labels.block_until_ready()
        comp = time.perf_counter() - t0  # cached from above: ~ one call
        jax.clear_caches()
        t0 = time.perf_counter()
        label(pts[:1], spec, anchor=anc[0], options=opts).labels.block_until_ready()
        comp = time.perf_counter() - t0
        # a second of a 1 kHz tracker: 1 000 frames, each its own call, so that the 99th
        # percentile is the 10th slowest (of 200 it was the 2nd, one hiccup of the machine)
        ts = []
        for i in range(LATENCY_FRAMES):
            t0 = time.perf_counter()
            label(pts[i:i + 1], spec, anchor=anc[i], options=opts).labels.block_until_ready()
            ts.append(time.perf_counter() - t0)
        ts = 1e3 * np.array(ts)
        per_step, outside = kernels(spec, pts, anc, k)
        lat.append(f"| {n} | {np.median(ts):.2f} | {np.percentile(ts, 99):.2f} | {comp:.1f} | "
                   f"{per_step:g} | {outside} |")
        print(lat[-1], flush=True)
        cells = []
        bb = min(1000, max(sizes))
        cases = ((1, DEFAULT_STARTS, None, "circle", True),
                 (1, DEFAULT_STARTS, "1", "circle", True), (1, None, "1", "circle", True),
                 (4, DEFAULT_STARTS, None, "circle", True),
                 (1, DEFAULT_STARTS, None, "either", True),
                 (1, DEFAULT_STARTS, None, "circle", False))
        for kk, ns, threads, tan, ee in cases:
            def run2(kk=kk, ns=ns, tan=tan, ee=ee):
                label(pts[:bb], spec, anchor=anc[:bb], options=LabelOptions(
                    beam=kk, n_starts=ns, tangent=tan, early_exit=ee)).labels.block_until_ready()
            with _threads(threads):
                cells.append(f"{bb / timed(run2):,.0f}")
        t = _unchunked(lambda: label(pts[:bb], spec, anchor=anc[:bb]).labels.block_until_ready())
        cells.append(f"{bb / t:,.0f}")
        where.append(f"| {n} | " + " | ".join(cells) + " |")
        print(where[-1], flush=True)
        for scen in HARD:
            _, obs, anchor = frames(jax.random.PRNGKey(n), n, scen, bb)
            hp, ha = np.asarray(obs.points), np.asarray(anchor)
            fps = [bb / timed(lambda ee=ee: label(hp, spec, anchor=ha,
                                                  options=LabelOptions(early_exit=ee))
                              .labels.block_until_ready()) for ee in (True, False)]
            hard.append(f"| {n} | {scen} | {fps[0]:,.0f} | {fps[1]:,.0f} | "
                        f"{fps[0] / fps[1]:.2f} |")
            print(hard[-1], flush=True)
    text = "\n".join(out + lat + where + hard) + "\n"
    print("\n".join(lat + where + hard))
    os.makedirs(os.path.dirname(args.out), exist_ok=True)
    with open(args.out, "w") as f:
        f.write(text)


if __name__ == "__main__":
    main()
