"""Frames per second of the reconstruction (and of ``estimate`` once labeling exists).

Beside it, in the same run, scipy's ``CubicSpline`` (natural, in arc length) fitted and
sampled frame by frame: what a per-frame Python loop costs.

Run: ``PYTHONPATH=. python experiments/bench_estimate.py [--batches 1000 10000]``.
Writes ``experiments/results/bench_estimate.md``. Numbers are wall-clock on whatever
machine runs it (a shared 2-core CPU when first written): compare ratios in one run.
"""

from __future__ import annotations

import argparse
import os
import time

import jax
import jax.numpy as jnp
import numpy as np

from dlojax import shapes
from dlojax.reconstruction import reconstruct
from dlojax.sensor import TrackerModel, observe
from dlojax.spec import DLOSpec
from experiments._common import plain_spline
from experiments._machine import cpu

try:
    from dlojax.labeling import label as _label
except ImportError:  # pragma: no cover
    _label = None


def timed(fn, repeats=2):
    jax.block_until_ready(fn())  # compile
    best = np.inf
    for _ in range(repeats):
        t = time.perf_counter()
        jax.block_until_ready(fn())
        best = min(best, time.perf_counter() - t)
    return best


def scipy_frames(points, order, s, samples, limit=500):
    """Seconds per frame of scipy, frame by frame: gather, natural spline on the observed
    slots, evaluate at S parameters (:func:`experiments._common.plain_spline`)."""
    b = min(len(points), limit)
    pts, order = np.asarray(points)[:b], np.asarray(order)[:b]
    plain_spline(pts[:1], order[:1], s, samples)  # scipy's import is not per frame
    t = time.perf_counter()
    plain_spline(pts, order, s, samples)
    return (time.perf_counter() - t) / b


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--batches", type=int, nargs="+", default=[1000, 10000])
    ap.add_argument("--markers", type=int, nargs="+", default=[8, 16, 32])
    args = ap.parse_args()
    rows = []
    for n in args.markers:
        spec = DLOSpec(n_markers=n, spacing=1.0 / (n - 1))
        s = np.asarray(spec.arclengths)
        for bsz in args.batches:
            k1, k2 = jax.random.split(jax.random.PRNGKey(n * 7 + bsz))
            curve = shapes.smooth(k1, bsz)
            obs = observe(k2, shapes.markers_on(curve, spec.arclengths),
                          TrackerModel(hide_fraction=0.1))
            pts, order = obs.points, obs.order
            r = {}
            r["reconstruct, spline only"] = timed(
                lambda: reconstruct(pts, order, spec, refine=False))
            r["reconstruct, refined"] = timed(lambda: reconstruct(pts, order, spec))
            if _label is not None:
                r["estimate (label + refined)"] = timed(
                    lambda: reconstruct(pts, _label(pts, spec).order, spec))
            per = scipy_frames(pts, order, s, 128)
            for name, t in r.items():
                rows.append((n, bsz, name, f"{bsz / t:,.0f}"))
            rows.append((n, bsz, "scipy CubicSpline, per frame (no refinement)",
                         f"{1.0 / per:,.0f}"))
            print(rows[-len(r) - 1:], flush=True)
    table = "| N | B | what | frames/s |\n|---|---|---|---|\n" + "\n".join(
        "| " + " | ".join(str(c) for c in row) + " |" for row in rows)
    text = (f"# Reconstruction speed\n\nCPU: {cpu()}, jax {jax.__version__}, float32, S = 128 "
            "samples, ~10 % markers hidden. Best of 2 runs after compilation.\n\n"
            f"{table}\n\n(`PYTHONPATH=. python experiments/bench_estimate.py`)\n")
    print(text)
    os.makedirs(os.path.join(os.path.dirname(__file__), "results"), exist_ok=True)
    with open(os.path.join(os.path.dirname(__file__), "results", "bench_estimate.md"),
              "w") as f:
        f.write(text)


if __name__ == "__main__":
    main()
