"""Speed of batched PCLG labeling beside the numpy per-frame reference.

Frames per second of :func:`dlojax.labeling.label` at B = 1, 1 000 and 10 000 for
N = 8, 16, 32 with M = N + 2 rows (smooth 1 m cables, 0.25 mm noise), beside the numpy
reference (:mod:`dlojax.reference`, same algorithm, timed on a few frames) and the ratio;
the latency of one jitted frame (median, 99th percentile); the compile time; and where
the time goes (beam width K, number of starts).

    PYTHONPATH=. python experiments/bench_label.py [--beam 4] [--sizes 1,1000,10000]

Timings on a shared machine are provisional; compare the ratios measured in one run.
Prints markdown and writes experiments/results/bench_label.md.
"""

from __future__ import annotations

import argparse
import os
import time

import jax
import numpy as np

from dlojax import sensor, shapes
from dlojax.labeling import label
from dlojax.reference import label_reference
from dlojax.spec import DLOSpec


def data(n, b, seed=0):
    spec = DLOSpec(n, 1.0 / (n - 1))
    curve = shapes.smooth(jax.random.PRNGKey(seed), b)
    mk = shapes.markers_on(curve, spec.arclengths)
    obs = sensor.observe(jax.random.PRNGKey(seed + 1), mk, sensor.TrackerModel(n_rows=n + 2))
    return spec, np.asarray(obs.points), np.asarray(mk[:, 0])


def timed(f, repeat=1):
    f()  # compile / warm up
    best = np.inf
    for _ in range(repeat):
        t = time.perf_counter()
        f()
        best = min(best, time.perf_counter() - t)
    return best


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--beam", type=int, default=2)
    ap.add_argument("--sizes", default="1,1000,10000")
    ap.add_argument("--ref-frames", type=int, default=4)
    ap.add_argument("--out", default=os.path.join(os.path.dirname(__file__), "results",
                                                  "bench_label.md"))
    args = ap.parse_args()
    sizes = [int(s) for s in args.sizes.split(",")]
    k = args.beam
    out = [f"## label: frames/s (beam K = {k}, all starts, M = N + 2), "
           f"{jax.devices()[0].platform} x{os.cpu_count()} cores, shared: provisional", "",
           "| N | B | label frames/s | numpy reference frames/s | ratio |",
           "|---|---|---|---|---|"]
    print("\n".join(out), flush=True)
    lat = ["", "## One jitted frame (B = 1): latency and compile time", "",
           "| N | median ms | p99 ms | compile s |", "|---|---|---|---|"]
    where = ["", "## Where the time goes (B = 1000, frames/s)", "",
             "| N | K=1 all starts | K=4 all starts | K=1, 4 starts | K=4, 4 starts |",
             "|---|---|---|---|---|"]
    for n in (8, 16, 32):
        spec, pts, anc = data(n, max(sizes))
        nref = args.ref_frames
        t_ref = timed(lambda: label_reference(pts[:nref], spec, anchor=anc[:nref], beam=k))
        ref_fps = nref / t_ref
        for b in sizes:
            def run(b=b):
                label(pts[:b], spec, anchor=anc[:b], beam=k).labels.block_until_ready()
            t = timed(run, repeat=2 if b <= 1000 else 1)
            row = f"| {n} | {b} | {b / t:,.0f} | {ref_fps:.2f} | {b / t / ref_fps:,.0f}x |"
            out.append(row)
            print(row, flush=True)
        t0 = time.perf_counter()
        label(pts[:1], spec, anchor=anc[0], beam=k).labels.block_until_ready()
        comp = time.perf_counter() - t0  # cached from above: ~ one call
        jax.clear_caches()
        t0 = time.perf_counter()
        label(pts[:1], spec, anchor=anc[0], beam=k).labels.block_until_ready()
        comp = time.perf_counter() - t0
        ts = []
        for i in range(200):
            t0 = time.perf_counter()
            label(pts[i:i + 1], spec, anchor=anc[i], beam=k).labels.block_until_ready()
            ts.append(time.perf_counter() - t0)
        ts = 1e3 * np.array(ts)
        lat.append(f"| {n} | {np.median(ts):.2f} | {np.percentile(ts, 99):.2f} | {comp:.1f} |")
        print(lat[-1], flush=True)
        cells = []
        bb = min(1000, max(sizes))
        for kk, ns in ((1, None), (4, None), (1, 4), (4, 4)):
            def run2(kk=kk, ns=ns):
                label(pts[:bb], spec, anchor=anc[:bb], beam=kk,
                      n_starts=ns).labels.block_until_ready()
            cells.append(f"{bb / timed(run2):,.0f}")
        where.append(f"| {n} | " + " | ".join(cells) + " |")
        print(where[-1], flush=True)
    text = "\n".join(out + lat + where) + "\n"
    print("\n".join(lat + where))
    os.makedirs(os.path.dirname(args.out), exist_ok=True)
    with open(args.out, "w") as f:
        f.write(text)


if __name__ == "__main__":
    main()
