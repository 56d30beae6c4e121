"""Learning the field's parameters from simulated frames of known noise.

Prints markdown tables and writes ``experiments/results/learn_noise.md`` and
``experiments/results/learn_noise.png``. Run from the repository root:

    PYTHONPATH=. python experiments/learn_noise.py

1. Noise recovery: frames of circular arcs (random curvature and pose, so the PCC model
   holds exactly and the residuals from the locus are sensor noise only) with 10 % of
   markers hidden in bursts and up to one ghost; the full chain NLL (selection + density)
   is fitted from parameters 5x off; the noise is read off the fitted Sigma by the chord
   relation ``sigma = delta sqrt(v / 2)`` (v: the field's variance of the residual, at
   theta = 0 = Sigma_rr, and averaged over the steps of the frames). The same fit on
   random smooth cables shows how much model error enters Sigma there.
2. Labeling accuracy on held-out frames (clean, occluded, looped cables), side by side:
   hand-set defaults, parameters 5x off, the supervised fit from 5x off (the selection
   term: teacher-forced per-step softmax), the supervised fit of the full NLL, and hard EM
   on the same frames without their labels, each from 5x off in both directions (x5: a
   field too wide, penalties too high; x0.2: too narrow, penalties too low).
3. Time per optimisation step on 10 000 frames.
"""

from __future__ import annotations

import os
import time

import jax
import jax.numpy as jnp
import numpy as np

from dlojax import field as F
from dlojax import learn as L
from dlojax import metrics, sensor, shapes
from dlojax.labeling import label
from dlojax.spec import DLOSpec

N = 16
SPEC = DLOSpec(N, 1.0 / (N - 1))
N_TRAIN = 2000
N_TEST = 500
STEPS = 300
BATCH = 256
LR = 0.05
OUT = os.path.join(os.path.dirname(__file__), "results")


def arcs(key, b):
    k1, k2 = jax.random.split(key)
    curv = jax.random.uniform(k1, (b,), minval=-8.0, maxval=8.0)
    return shapes.apply_rigid(*shapes.random_rigid(k2, b), shapes.arc(curv))


def frames(key, kind, b, model):
    kc, ko = jax.random.split(key)
    if kind == "arcs":
        curve = arcs(kc, b)
    elif kind == "smooth":
        curve = shapes.smooth(kc, b)
    elif kind == "clean":  # half random smooth, half hanging
        ka, kb = jax.random.split(kc)
        curve = jnp.concatenate([shapes.smooth(ka, b // 2), shapes.hanging(kb, b - b // 2)])
    elif kind == "loops":
        curve = shapes.loops(kc, b, spacing=float(SPEC.mean_spacing))
    else:
        raise ValueError(kind)
    mk = shapes.markers_on(curve, SPEC.arclengths)
    return sensor.observe(ko, mk, model, curve=curve), curve[:, 0]


def noise_recovery(key):
    rows, curves = [], {}
    cases = [("arcs", 0.25e-3, 5.0), ("arcs", 0.25e-3, 0.2), ("arcs", 0.5e-3, 5.0),
             ("arcs", 1.0e-3, 5.0), ("smooth", 0.25e-3, 5.0)]
    for i, (kind, sig, off) in enumerate(cases):
        model = sensor.TrackerModel(noise_std=sig, hide_fraction=0.1, n_ghosts=1)
        obs, _ = frames(jax.random.fold_in(key, i), kind, N_TRAIN, model)
        start = L.scale_params(F.default_params(SPEC, noise_std=sig), off)
        t0 = time.perf_counter()
        res = L.fit_supervised(obs.points, obs.order, SPEC, start, steps=STEPS,
                               batch_size=BATCH, learning_rate=LR, density_weight=1.0)
        dt = time.perf_counter() - t0
        s_rr = L.noise_from_params(res.params, SPEC)
        s_mean = L.fitted_noise(res.params, obs.points, obs.order, SPEC)
        s_start = L.noise_from_params(start, SPEC)
        rows.append((kind, sig * 1e3, off, s_start * 1e3, s_rr * 1e3, s_rr / sig,
                     s_mean * 1e3, s_mean / sig, res.final_loss, dt))
        curves[f"{kind}, {sig * 1e3:.2f} mm, start x{off:g}"] = res.loss
    return rows, curves


def accuracy(params, sets):
    out = {}
    for name, (obs, anchor) in sets.items():
        lab = label(obs.points, SPEC, params, anchor=anchor)
        out[name] = float(jnp.mean(metrics.label_accuracy(lab.labels, obs.labels).frame_exact))
    out["all"] = float(np.mean([out[k] for k in sets]))
    return out


def labeling(key):
    kinds = {"clean": ("clean", sensor.TrackerModel()),
             "occluded": ("clean", sensor.TrackerModel(hide_fraction=0.1)),
             "looped": ("loops", sensor.TrackerModel())}
    train, test = {}, {}
    for i, (name, (kind, model)) in enumerate(kinds.items()):
        train[name] = frames(jax.random.fold_in(key, 10 + i), kind, N_TRAIN // 3 + 1, model)
        test[name] = frames(jax.random.fold_in(key, 20 + i), kind, N_TEST, model)

    def cat(field):
        return jnp.concatenate([getattr(train[k][0], field) for k in train])[:N_TRAIN]

    points, order = cat("points"), cat("order")
    anchors = jnp.concatenate([train[k][1] for k in train])[:N_TRAIN]
    default = F.default_params(SPEC)
    table = {"hand-set defaults": accuracy(default, test)}
    fits = {}
    for factor in (5.0, 0.2):
        off = L.scale_params(default, factor)
        t0 = time.perf_counter()
        sup = L.fit_supervised(points, order, SPEC, off, steps=STEPS, batch_size=BATCH,
                               learning_rate=LR, density_weight=0.0)
        t_sup = time.perf_counter() - t0
        t0 = time.perf_counter()
        em = L.fit_em(points, SPEC, off, rounds=4, rtol=1e-3, steps=STEPS // 2,
                      batch_size=BATCH, learning_rate=LR, density_weight=0.0,
                      label_kwargs=dict(anchor=anchors))
        t_em = time.perf_counter() - t0
        table[f"x{factor:g} off (start)"] = accuracy(off, test)
        table[f"x{factor:g} -> supervised, selection NLL"] = accuracy(sup.params, test)
        if factor == 5.0:
            full = L.fit_supervised(points, order, SPEC, off, steps=STEPS, batch_size=BATCH,
                                    learning_rate=LR, density_weight=1.0)
            table[f"x{factor:g} -> supervised, full NLL"] = accuracy(full.params, test)
        table[f"x{factor:g} -> unsupervised hard EM"] = accuracy(em.params, test)
        fits[factor] = (sup, em, t_sup, t_em)
    return table, fits


def step_time(key, b=10_000):
    obs, _ = frames(key, "clean", b, sensor.TrackerModel(hide_fraction=0.1, n_ghosts=1))
    p = F.default_params(SPEC)
    idx = jnp.arange(b, dtype=jnp.int32)[None].repeat(2, 0)
    w = jnp.asarray([1.0, 1.0], jnp.float32)
    args = (p, obs.points, obs.order, idx, jnp.float32(LR), w, SPEC)
    out = L._fit_scan(*args, max_skip=8, fixed_slack=False)
    jax.block_until_ready(out)
    ts = []
    for _ in range(2):
        t0 = time.perf_counter()
        jax.block_until_ready(L._fit_scan(*args, max_skip=8, fixed_slack=False))
        ts.append((time.perf_counter() - t0) / 2)
    return min(ts)


def plot(curves, em, path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(1, 2, figsize=(11, 4))
    for name, loss in curves.items():
        ax[0].plot(loss, label=name, lw=1)
    ax[0].set_xlabel(f"Adam step (minibatch of {BATCH} frames)")
    ax[0].set_ylabel("chain NLL, nats per step")
    ax[0].set_title("supervised fit from parameters 5x off (x5 or x0.2)")
    ax[0].legend(fontsize=7)
    x0 = 0
    for h in em.history:
        if len(h["losses"]):
            ax[1].plot(np.arange(x0, x0 + len(h["losses"])), h["losses"], lw=1,
                       label=f"round {h['round']} (changed {h['changed']:.1%})")
            x0 += len(h["losses"])
    ax[1].set_xlabel("Adam step")
    ax[1].set_ylabel("selection NLL on the round's labels")
    ax[1].set_title(f"hard EM from x0.2 ({em.stopped})")
    ax[1].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=120)


def main():
    key = jax.random.PRNGKey(2026)
    lines = [f"# Learning the field's parameters (N = {N}, 1 m cable)", ""]
    rows, curves = noise_recovery(jax.random.fold_in(key, 1))
    lines += [
        f"## Noise recovery from {N_TRAIN} frames (10 % hidden in bursts, up to 1 ghost; "
        f"{STEPS} Adam steps of {BATCH} frames, full NLL)", "",
        "sigma_rr: `delta sqrt(Sigma_rr / 2)` (the field's residual variance at theta = 0); "
        "sigma_mean: `delta sqrt(mean v / 2)`, v the field's residual variance "
        "`n^T Sigma n` averaged over the frames' steps. On arcs the PCC model is exact, so "
        "the residual is sensor noise only; on random smooth cables it also holds the "
        "model's error.", "",
        "| cable | true noise (mm) | start | start sigma_rr (mm) | sigma_rr (mm) | ratio | "
        "sigma_mean (mm) | ratio | final loss | fit time (s) |",
        "|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r[0]} | {r[1]:.2f} | x{r[2]:g} | {r[3]:.3f} | {r[4]:.3f} | "
                     f"{r[5]:.3f} | {r[6]:.3f} | {r[7]:.3f} | {r[8]:.3f} | {r[9]:.1f} |")
    table, fits = labeling(jax.random.fold_in(key, 2))
    lines += ["", f"## Labeling accuracy, frames exactly right, {N_TEST} held-out frames each "
              f"(fits on {N_TRAIN} training frames of the three kinds, anchor at slot 0, "
              "the labeling's default beam)", "",
              "| parameters | clean | occluded (10 % hidden) | looped | mean |",
              "|---|---|---|---|---|"]
    for name, acc in table.items():
        lines.append(f"| {name} | {acc['clean']:.3f} | {acc['occluded']:.3f} | "
                     f"{acc['looped']:.3f} | {acc['all']:.3f} |")
    for factor, (sup, em, t_sup, t_em) in fits.items():
        base = table[f"x{factor:g} off (start)"]["all"]
        g_sup = table[f"x{factor:g} -> supervised, selection NLL"]["all"] - base
        g_em = table[f"x{factor:g} -> unsupervised hard EM"]["all"] - base
        ratio = g_em / g_sup if abs(g_sup) > 1e-12 else float("nan")
        lines += ["", f"From x{factor:g}: accuracy gain over the start (mean of the three "
                  f"kinds): supervised {g_sup:+.3f}, unsupervised {g_em:+.3f}, ratio "
                  f"{ratio:.2f}. Supervised fit {t_sup:.1f} s; hard EM {len(em.history)} "
                  f"rounds, stopped by '{em.stopped}', {t_em:.1f} s; per round (loss / "
                  "fraction of frames whose order changed): " + ", ".join(
                      f"{h['loss']:.4f} / {h['changed']:.3f}" for h in em.history) + ".", "",
                  f"Fitted from x{factor:g}, supervised: " + fmt_params(sup.params), "",
                  f"Fitted from x{factor:g}, hard EM: " + fmt_params(em.params)]
    lines += ["", "Hand-set defaults: " + fmt_params(F.default_params(SPEC))]
    ts = step_time(jax.random.fold_in(key, 3))
    lines += ["", f"## Speed: one optimisation step (loss, gradient, Adam) on 10 000 frames, "
              f"N = {N}, M = {N + 3}: {ts:.2f} s ({10_000 / ts:.0f} frames/s), on this CPU."]
    os.makedirs(OUT, exist_ok=True)
    plot(curves, fits[0.2][1], os.path.join(OUT, "learn_noise.png"))
    text = "\n".join(lines) + "\n\n![loss](learn_noise.png)\n"
    with open(os.path.join(OUT, "learn_noise.md"), "w") as f:
        f.write(text)
    print(text)


def fmt_params(p):
    c = F.covariance(p)
    return (f"sqrt(Sigma_rr) = {float(jnp.sqrt(c[0, 0])):.4f}, "
            f"sqrt(Sigma_tt) = {float(jnp.sqrt(c[1, 1])):.4f} rad, "
            f"corr = {float(c[0, 1] / jnp.sqrt(c[0, 0] * c[1, 1])):+.2f}, "
            f"slack = {float(F.slack(p)):.4f}, occlusion = {float(F.occlusion_penalty(p)):.2f}, "
            f"outlier = {float(F.outlier_penalty(p)):.2f}, bend = {float(F.bend_weight(p)):.2f}")


if __name__ == "__main__":
    main()
