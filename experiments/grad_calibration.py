"""Recovering a misspecified marker spacing by gradient descent through the reconstruction.

The markers were put on the cable at an unknown spacing; the user believes it is 10 %
shorter than it is. Frames are labelled once by PCLG with the believed spacing, the
labels are then held fixed (discrete), and the spacing is fitted by Adam on the mean
squared distance between the observed detections and the refined markers of
:func:`dlojax.reconstruction.reconstruct` (spline in arc length, then refinement under
known span lengths and least bending): a wrong spacing forces the length term to pull
the markers off their detections. The gradient flows through the spline and through the
unrolled optax refinement.

Prints a markdown table and writes ``experiments/results/grad_calibration.md`` and
``experiments/results/grad_calibration.png``. Run from the repository root:

    PYTHONPATH=. python experiments/grad_calibration.py
"""

from __future__ import annotations

import os
import time

import jax
import jax.numpy as jnp
import numpy as np
import optax

from dlojax import metrics, sensor, shapes
from dlojax.labeling import label
from dlojax.reconstruction import reconstruct
from dlojax.spec import DLOSpec

N = 16
TRUE_SPACING = 1.0 / (N - 1)
BELIEVED = 0.9 * TRUE_SPACING
B = 64
NOISE = 0.25e-3
STEPS = 40
OUT = os.path.join(os.path.dirname(__file__), "results")


def data(key):
    kc, ko = jax.random.split(key)
    spec = DLOSpec(N, TRUE_SPACING)
    curve = shapes.smooth(kc, B, bend=(0.0, 6.0))
    mk = shapes.markers_on(curve, spec.arclengths)
    obs = sensor.observe(ko, mk, sensor.TrackerModel(noise_std=NOISE, hide_fraction=0.1),
                         curve=curve)
    return obs, curve


def misfit(log_spacing, points, order):
    """Mean squared distance (mm^2) between detections and their refined markers."""
    spec = DLOSpec(N, jnp.exp(log_spacing))
    markers, _, rec = reconstruct(points, order, spec, samples=32)
    idx = jnp.clip(order, 0, points.shape[1] - 1)
    det = jnp.take_along_axis(points, idx[..., None], axis=1)
    seen = (order >= 0)[..., None]
    sq = jnp.where(seen & rec.ok[:, None, None], (markers - jnp.where(seen, det, 0.0)) ** 2, 0.0)
    return 1e6 * jnp.sum(sq) / jnp.maximum(jnp.sum(seen & rec.ok[:, None, None]), 1)


def main():
    obs, curve = data(jax.random.PRNGKey(7))
    points = jnp.nan_to_num(obs.points)  # labelled rows are finite; others are not used
    vg = jax.jit(jax.value_and_grad(misfit))
    x = jnp.log(jnp.float32(BELIEVED))
    hist, rounds = [], []
    t0 = time.perf_counter()
    # Label with the current spacing, hold the labels, descend; then relabel once with
    # the spacing found and descend again from there.
    for r, steps in enumerate((STEPS, STEPS // 2)):
        spacing = float(jnp.exp(x))
        lab = label(obs.points, DLOSpec(N, spacing), anchor=curve[:, 0])
        acc = metrics.label_accuracy(lab.labels, obs.labels)
        order = jnp.where(lab.ok[:, None], lab.order, -1)
        opt = optax.adam(optax.cosine_decay_schedule(0.02 if r == 0 else 0.005, steps,
                                                     alpha=0.05))
        state = opt.init(x)
        for _ in range(steps):
            v, g = vg(x, points, order)
            hist.append((len(hist), float(jnp.exp(x)), float(v), float(g)))
            upd, state = opt.update(g, state, x)
            x = optax.apply_updates(x, upd)
        rounds.append((spacing, float(jnp.mean(acc.frame_exact)),
                       float(jnp.mean(acc.frame_marker_fraction)), float(jnp.exp(x))))
    t_fit = time.perf_counter() - t0
    final = float(jnp.exp(x))
    grid = np.linspace(0.85, 1.1, 11) * TRUE_SPACING
    f = jax.jit(misfit)
    grid_loss = [float(f(jnp.log(jnp.float32(s)), points, order)) for s in grid]

    lines = [
        "# Recovering a misspecified marker spacing through the reconstruction", "",
        f"{B} random smooth 1 m cables, N = {N}, {NOISE * 1e3:.2f} mm noise, 10 % of markers "
        "hidden. Each round labels the frames by PCLG with the current spacing, holds the "
        "labels fixed and runs Adam (cosine-decayed step on log spacing) on the mean "
        "squared distance between each detection and its refined marker (mm^2), the "
        "gradient flowing through the spline and the unrolled refinement of "
        f"`dlojax.reconstruction.reconstruct`. {len(hist)} steps in all, {t_fit:.1f} s.", "",
        "| round | labelled with spacing (mm) | frames exactly labelled | markers labelled "
        "right | spacing after the round (mm) | error vs truth |",
        "|---|---|---|---|---|---|"]
    for r, (sp0, fe, pm, sp1) in enumerate(rounds):
        lines.append(f"| {r + 1} | {sp0 * 1e3:.3f} | {fe:.1%} | {pm:.1%} | {sp1 * 1e3:.3f} | "
                     f"{sp1 / TRUE_SPACING - 1:+.2%} |")
    lines += ["", f"True spacing {TRUE_SPACING * 1e3:.3f} mm; believed {BELIEVED * 1e3:.3f} mm "
              f"({BELIEVED / TRUE_SPACING - 1:+.1%}); recovered {final * 1e3:.3f} mm "
              f"({final / TRUE_SPACING - 1:+.2%}).", "",
        "| step | spacing (mm) | loss (mm^2) | d loss / d log spacing |",
        "|---|---|---|---|"]
    for i, s, v, g in hist[:: max(1, len(hist) // 10)] + [hist[-1]]:
        lines.append(f"| {i} | {s * 1e3:.3f} | {v:.4f} | {g:+.3f} |")
    lines += ["", "Loss over a grid of spacings (labels of the last round): " + ", ".join(
        f"{s * 1e3:.1f} mm: {v:.4f}" for s, v in zip(grid, grid_loss, strict=True)) + ".",
        "", "![spacing](grad_calibration.png)"]

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(1, 2, figsize=(10, 3.8))
    ax[0].plot(grid * 1e3, grid_loss, "k.-", label="loss over spacing")
    ax[0].plot([h[1] * 1e3 for h in hist], [h[2] for h in hist], "r.-", ms=3,
               label="Adam iterates")
    ax[0].axvline(TRUE_SPACING * 1e3, color="g", ls="--", label="true spacing")
    ax[0].set_xlabel("spacing (mm)")
    ax[0].set_ylabel("detection misfit (mm$^2$)")
    ax[0].set_yscale("log")
    ax[0].legend(fontsize=8)
    ax[1].plot([h[0] for h in hist], [h[1] * 1e3 for h in hist], "r.-")
    ax[1].axhline(TRUE_SPACING * 1e3, color="g", ls="--")
    ax[1].set_xlabel("Adam step")
    ax[1].set_ylabel("spacing (mm)")
    fig.tight_layout()
    os.makedirs(OUT, exist_ok=True)
    fig.savefig(os.path.join(OUT, "grad_calibration.png"), dpi=120)
    text = "\n".join(lines) + "\n"
    with open(os.path.join(OUT, "grad_calibration.md"), "w") as fh:
        fh.write(text)
    print(text)


if __name__ == "__main__":
    main()
