"""Compile once, and say so: two recordings of one cable labelled one after the other in
fresh processes sharing the compilation cache, as a user runs the command.

For each run: the wall time, when the first line reached stderr, and JAX's own count of
compiled programs found in the persistent cache (hits) or compiled afresh (misses). The
second recording has another length and another fullest frame; with frames padded to
whole chunks and rows to a multiple of eight, it should compile nothing new.

    python3 -m experiments.compile_once [--frames 200 1000] [--markers 12]
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from dlojax.report import markdown_table
from experiments import _common

# Runs the command in a fresh process with a listener on JAX's compilation-cache events.
_RUNNER = """
import collections, sys
import jax.monitoring as mon
seen = collections.Counter()
mon.register_event_listener(lambda name, **kw: seen.update([name]))
from dlojax.cli import main
rc = main(sys.argv[1:])
hits = seen['/jax/compilation_cache/cache_hits']
misses = seen['/jax/compilation_cache/cache_misses']
print(f'@@ rc={rc} hits={hits} misses={misses}', file=sys.stderr)
sys.exit(rc)
"""


def _run(args, env):
    """(wall s, first stderr line s, rc, hits, misses) of one labelling process."""
    start = time.monotonic()
    proc = subprocess.Popen([sys.executable, "-c", _RUNNER, *map(str, args)], env=env,
                            stderr=subprocess.PIPE, stdout=subprocess.DEVNULL, text=True)
    first, tail = None, ""
    for line in iter(proc.stderr.readline, ""):
        if first is None:
            first = time.monotonic() - start
        tail += line
    proc.wait()
    wall = time.monotonic() - start
    stats = dict(kv.split("=") for kv in tail.rsplit("@@ ", 1)[1].split())
    return wall, first, int(stats["rc"]), int(stats["hits"]), int(stats["misses"])


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--frames", type=int, nargs="+", default=[200, 1000])
    p.add_argument("--markers", type=int, default=12)
    p.add_argument("--spacing-mm", type=float, default=80.0)
    args = p.parse_args(argv)
    rows = []
    with tempfile.TemporaryDirectory() as d:
        d = Path(d)
        env = dict(os.environ, XDG_CACHE_HOME=str(d / "cache"), JAX_COMPILATION_CACHE_DIR="")
        env.pop("DLOJAX_COMPILE_CACHE", None)
        length = args.spacing_mm * (args.markers - 1)
        for i, t in enumerate(args.frames):
            rec = d / f"rec{t}.csv"
            subprocess.run([sys.executable, "-m", "dlojax", "simulate", "--frames", str(t),
                            "--markers", str(args.markers), "--length", str(length),
                            "--units", "mm", "--hidden", "0.2", "--outliers", "2",
                            "--seed", str(i), "--out", str(rec)], check=True, env=env,
                           stdout=subprocess.DEVNULL)
            # --progress: what a terminal shows (the first line before any compiling)
            wall, first, rc, hits, misses = _run(
                ["label", rec, "--markers", args.markers, "--spacing", args.spacing_mm,
                 "--units", "mm", "--anchor-track", d / f"rec{t}_anchor.npy", "--progress",
                 "--out", d / f"est{t}.csv"], env)
            rows.append({"run": str(i + 1), "frames": str(t), "exit": str(rc),
                         "wall s": f"{wall:.1f}", "first line s": f"{first:.1f}",
                         "programs from the cache": str(hits),
                         "programs compiled": str(misses)})
    table = markdown_table(rows)
    notes = (f"`{_common.command_line('compile_once', argv)}`; each run a fresh process "
             "(`dlojax label REC.csv --units mm --anchor-track ... --progress`), one "
             "compilation cache for both, empty at the start. A simulated cable of "
             f"{args.markers} markers {args.spacing_mm:g} mm apart, 20 % hidden, 2 strays a "
             "frame; the recordings differ in length and in their fullest frame.")
    _common.write("compile_once", "Compile once: two recordings in fresh processes", table,
                  notes)


if __name__ == "__main__":
    main()
