"""Shape accuracy of the reconstruction beside the paper's Table II.

1 m cables (r = 5 mm), 0.25 mm tracker noise, N = 8, 16, 32 markers. Rows:

- paper: Table II of the PCLG paper (its own simulation, not comparable noise);
- oracle: true labels, a plain natural cubic spline in arc length through the observed
  markers (scipy's ``CubicSpline``; past a hidden end its end cubic continues), no
  refinement;
- refinement off: true labels, ``reconstruct(..., refine=False)``: the same natural spline
  inside the observed span, and past a hidden end the circle through the three outermost
  observed markers;
- refined: true labels, ``reconstruct``: that start refined under known span lengths and
  least bending, hidden ends predicted again from the refined section;
- PCLG + ...: the same with labels from ``dlojax.labeling.label`` (when it exists).

Scenarios: clean (smooth random and hanging cables, every marker seen), hidden (the
tracker hides ~10 % of markers in bursts, end markers included), loops (cables lying in
spirals and serpentines with tight turns, every marker seen).

The bar of the hidden scenario compares refined with the oracle; beside it, refined against
refinement off measures what refinement alone adds, on all hidden frames and on the
frames whose gaps are inside (interpolation) or at an end (extrapolation).

Run: ``PYTHONPATH=. python experiments/reconstruction_accuracy.py [--frames 512]``.
Writes ``experiments/results/reconstruction_accuracy.md``.
"""

from __future__ import annotations

import argparse
import os
import time

import jax
import jax.numpy as jnp
import numpy as np

from dlojax import metrics, shapes
from dlojax.reconstruction import reconstruct
from dlojax.sensor import TrackerModel, observe
from dlojax.spec import DLOSpec
from experiments._common import plain_spline

try:  # labeling lands on its own branch
    from dlojax.labeling import label as _label
except ImportError:  # pragma: no cover
    _label = None

PAPER = {8: (1.30, 2.19), 16: (0.99, 2.01), 32: (0.92, 2.13)}
SIGMA = 0.25e-3


def make_scene(key, scenario, n, frames):
    spec = DLOSpec(n_markers=n, spacing=1.0 / (n - 1))
    k1, k2, k3 = jax.random.split(key, 3)
    if scenario == "loops":
        curve = shapes.loops(k1, frames, spacing=float(spec.mean_spacing))
    else:
        half = frames // 2
        curve = jnp.concatenate([shapes.smooth(k1, half), shapes.hanging(k3, frames - half)])
    markers = shapes.markers_on(curve, spec.arclengths)
    hide = 0.1 if scenario == "hidden" else 0.0
    obs = observe(k2, markers, TrackerModel(noise_std=SIGMA, hide_fraction=hide))
    return spec, curve, obs


def score(curve_est, curve_true, ok, subset=None):
    le = np.asarray(metrics.length_error(curve_est, 1.0))
    cs = np.asarray(metrics.cross_section_error(curve_est, curve_true).per_frame) * 1e3
    ok = np.asarray(ok) & np.isfinite(le) & np.isfinite(cs)
    if subset is not None:
        ok = ok & subset
    return le[ok], cs[ok]


def fmt(x):
    return f"{np.mean(x):.3f} ± {np.std(x):.3f}"


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--frames", type=int, default=512)
    ap.add_argument("--seed", type=int, default=2026)
    ap.add_argument("--out", default="reconstruction_accuracy.md",
                    help="file name under experiments/results/")
    args = ap.parse_args()
    rows = []
    checks = []
    key = jax.random.PRNGKey(args.seed)
    t0 = time.time()
    for scenario in ("clean", "hidden", "loops"):
        for n in (8, 16, 32):
            key, sub = jax.random.split(key)
            spec, curve, obs = make_scene(sub, scenario, n, args.frames)
            hidden_frac = 1.0 - float(np.mean(np.asarray(obs.visible)))
            vis = np.asarray(obs.visible)
            end_hidden = ~vis[:, 0] | ~vis[:, -1]
            gap_only = (~vis).any(-1) & ~end_hidden
            subsets = {"": None}
            if scenario == "hidden":
                subsets = {"": None, " [interior gaps only]": gap_only,
                           " [an end hidden]": end_hidden}
            res = {}
            plain = jnp.asarray(plain_spline(obs.points, obs.order, spec.arclengths),
                                curve.dtype)
            for tag, sub_ in subsets.items():
                res["oracle" + tag] = score(plain, curve, np.isfinite(plain).all((1, 2)),
                                            sub_)
            for name, ref in (("refinement off", False), ("refined", True)):
                _, c, d = reconstruct(obs.points, obs.order, spec, refine=ref)
                for tag, sub_ in subsets.items():
                    res[name + tag] = score(c, curve, d.ok, sub_)
            if _label is not None:
                lab = _label(obs.points, spec, anchor=curve[:, 0])  # slot 0 at the true start
                for name, ref in (("PCLG + spline", False), ("PCLG + refined", True)):
                    _, c, d = reconstruct(obs.points, lab.order, spec, refine=ref)
                    res[name] = score(c, curve, d.ok & lab.ok)
            p = PAPER[n]
            rows.append((scenario, n, "paper (Table II)", f"{p[0]:.2f}", f"{p[1]:.2f}", "", ""))
            for name, (le, cs) in res.items():
                rows.append((scenario, n, name, fmt(le), fmt(cs), f"{np.max(cs):.2f}",
                             f"{len(le)}"))
            o_le, o_cs = np.mean(res["oracle"][0]), np.mean(res["oracle"][1])
            r_le, r_cs = np.mean(res["refined"][0]), np.mean(res["refined"][1])
            if scenario == "clean":
                ok = bool(r_le <= 1.1 * o_le and r_cs <= 1.1 * o_cs)
                checks.append((f"clean N={n}: refined within 10 % of oracle or below",
                               f"length {r_le:.3f} vs {o_le:.3f} %, cs {r_cs:.3f} vs "
                               f"{o_cs:.3f} mm", ok))
            if scenario == "hidden" and n in (8, 16):
                for tag in ("", " [interior gaps only]", " [an end hidden]"):
                    cs = {k: np.mean(res[k + tag][1])
                          for k in ("oracle", "refinement off", "refined")}
                    g = 1.0 - cs["refined"] / cs["oracle"]
                    g_off = 1.0 - cs["refined"] / cs["refinement off"]
                    frames_ = len(res["oracle" + tag][1])
                    where = f"hidden N={n} ({100 * hidden_frac:.1f} % hidden){tag}"
                    # The bar is on the whole scenario; its subsets are information.
                    checks.append((f"{where}: refined cs >= 30 % below oracle",
                                   f"{100 * g:.1f} % below ({frames_} frames)",
                                   bool(g >= 0.3) if tag == "" else None))
                    checks.append((f"{where}: refined cs below refinement off",
                                   f"{100 * g_off:.1f} % below ({frames_} frames)", None))
            if scenario == "loops":
                checks.append((f"loops N={n}: max cross-section error", f"oracle "
                               f"{np.max(res['oracle'][1]):.1f} mm, refined "
                               f"{np.max(res['refined'][1]):.1f} mm, mean {r_cs:.2f} mm", None))
    head = ("| scenario | N | method | length error % | cross-section mean mm | max mm | "
            "frames |\n|---|---|---|---|---|---|---|")
    lines = [head] + ["| " + " | ".join(str(c) for c in r) + " |" for r in rows]
    table = "\n".join(lines)
    chk = "\n".join(f"- {'info' if ok is None else ('PASS' if ok else 'FAIL')}: {a} — {b}"
                    for a, b, ok in checks)
    text = (f"# Reconstruction accuracy\n\n1 m cables, noise {SIGMA * 1e3:.2f} mm per "
            f"coordinate, {args.frames} frames per cell (half smooth random, half hanging; "
            "loops: spirals and serpentines on a table). Mean ± std over frames. Oracle: true "
            "labels, plain natural cubic spline (scipy); refinement off / refined: true labels, "
            "`reconstruct(refine=False / True)`; PCLG: labels from `label`.\n\n"
            f"{table}\n\n## Bars\n\n{chk}\n\n"
            f"({time.time() - t0:.0f} s; `PYTHONPATH=. python "
            f"experiments/reconstruction_accuracy.py --frames {args.frames} --seed {args.seed}`)\n")
    print(text)
    os.makedirs(os.path.join(os.path.dirname(__file__), "results"), exist_ok=True)
    with open(os.path.join(os.path.dirname(__file__), "results",
                           args.out), "w") as f:
        f.write(text)


if __name__ == "__main__":
    main()
