"""Throughput of the cable simulator: episodes/s and frames/s on this machine.

    PYTHONPATH=. python -m experiments.sim_speed [--episodes 1000] [--frames 200]

The full cable (1 m, 128 segments), each episode with its own swaying base (three
sinusoids faded in, a minimum-jerk move) and two random flicks of the free end, recorded
at 100 Hz with 10 substeps per frame (1 ms steps). Episodes run in chunks: the first
chunk pays for compilation, the rest measure the steady rate. Writes
experiments/results/sim_speed.md.
"""

from __future__ import annotations

import argparse
import os
import platform
import time

import jax
import numpy as np

from dlojax import sim


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--episodes", type=int, default=1000)
    ap.add_argument("--frames", type=int, default=200)
    ap.add_argument("--chunk", type=int, default=250)
    ap.add_argument("--substeps", type=int, nargs="+", default=[10, 5])
    args = ap.parse_args()
    model = sim.CableModel()
    dt = 0.01
    n_chunks = max(1, args.episodes // args.chunk)
    rows = []
    for substeps in args.substeps:
        warm_time, warm_eps, first, worst = 0.0, 0, None, 0.0
        for c in range(n_chunks):
            key = jax.random.PRNGKey(c)
            kb, ki = jax.random.split(key)
            duration = args.frames * dt
            base = sim.random_base(kb, args.chunk, moves=1, duration=duration)
            imp = sim.random_impulses(ki, args.chunk, duration=duration)
            t0 = time.perf_counter()
            res = sim.simulate(model, sim.straight(model, base), n_frames=args.frames, dt=dt,
                               substeps=substeps, base=base, impulses=imp)
            res.positions.block_until_ready()
            elapsed = time.perf_counter() - t0
            if c == 0:
                first = elapsed
            else:
                warm_time += elapsed
                warm_eps += args.chunk
            length = np.asarray(sim.segment_lengths(res.positions)).sum(-1)
            worst = max(worst, float(np.abs(length / model.length - 1).max()))
        if warm_eps == 0:  # a single chunk: its time includes compilation
            warm_time, warm_eps = first, args.chunk
        eps = warm_eps / warm_time
        rows.append((substeps, n_chunks * args.chunk, args.frames, first, eps,
                     eps * args.frames, 100 * worst))
    head = ("| substeps/frame (step) | episodes | frames/episode | first chunk incl. compile (s)"
            " | episodes/s | frames/s | max length error (%) |")
    lines = [head, "|" + "---|" * 7]
    for s, e, f, first, eps, fps, err in rows:
        lines.append(f"| {s} ({dt / s * 1e3:.0f} ms) | {e} | {f} | {first:.1f} | {eps:.1f} "
                     f"| {fps:.0f} | {err:.3f} |")
    table = "\n".join(lines)
    info = (f"{platform.processor() or platform.machine()}, {os.cpu_count()} CPU cores, "
            f"jax {jax.__version__}, chunks of {args.chunk} episodes, 129 nodes, 100 Hz frames")
    print(table)
    print(info)
    os.makedirs("experiments/results", exist_ok=True)
    with open("experiments/results/sim_speed.md", "w") as f:
        f.write("# Simulator throughput\n\n" + table + "\n\n" + info + "\n")


if __name__ == "__main__":
    main()
