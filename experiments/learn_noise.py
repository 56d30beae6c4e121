"""Learning the field's parameters from simulated frames of known noise.

Prints markdown tables and writes ``experiments/results/learn_noise.md`` and
``experiments/results/learn_noise.png``. Run from the repository root:

    PYTHONPATH=. python -m experiments.learn_noise

1. Noise recovery: frames of circular arcs (random curvature and pose, so the PCC model
   holds exactly and the residuals from the locus are sensor noise only) with 10 % of
   markers hidden in bursts and up to one ghost; the full chain NLL (selection + density)
   is fitted from parameters 5x off (full-batch Newton, the weak prior centred on the
   nominal 0.25 mm tracker whatever the true noise); the noise is read off the fitted
   Sigma by the chord relation ``sigma = delta sqrt(v / 2)`` (v: the field's variance of
   the residual, at theta = 0 = Sigma_rr, and averaged over the steps of the frames).
   The same fit on random smooth cables shows how much model error enters Sigma there.
2. Is the fit well posed: the selection NLL fitted from 5x off in both directions (x5: a
   field too wide, penalties too high; x0.2: too narrow, too low) by minibatch Adam (the
   old fit), by full-batch Newton without the prior and with it; the parameters each
   reaches.
3. Labeling accuracy on held-out frames (clean, occluded, looped cables), side by side on
   the same frames: hand-set defaults, the starts, the supervised fits, hard EM on the
   same training frames without their labels (refitting the labelings whose spans match
   the spacing, the default, and every labelled frame); differences to the defaults with
   their paired standard error.
4. Time per optimisation step on 10 000 frames.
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
N_TEST = {"clean": 500, "occluded": 500, "looped": 1500}
ADAM_STEPS = 300
BATCH = 256
LR = 0.05
EM_ROUNDS = 8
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
        res = L.fit_supervised(obs.points, obs.order, SPEC, start, density_weight=1.0)
        dt = time.perf_counter() - t0
        s_rr = L.noise_from_params(res.params, SPEC)
        s_mean = L.fitted_noise(res.params, obs.points, obs.order, SPEC)
        s_start = L.noise_from_params(start, SPEC)
        rows.append((kind, sig * 1e3, off, s_start * 1e3, s_rr * 1e3, s_rr / sig,
                     s_mean * 1e3, s_mean / sig, res.final_loss, res.iterations,
                     res.stopped, dt))
        curves[f"{kind}, {sig * 1e3:.2f} mm, full NLL, start x{off:g}"] = res.loss
    return rows, curves


def exact(params, sets):
    """Per-frame exactness (bool arrays) on each held-out set."""
    out = {}
    for name, (obs, anchor) in sets.items():
        lab = label(obs.points, SPEC, params, anchor=anchor)
        out[name] = np.asarray(metrics.label_accuracy(lab.labels, obs.labels).frame_exact,
                               bool)
    return out


def paired(a, b):
    """Mean of a - b over the same frames and its standard error (paired, binomial)."""
    d = a.astype(float) - b.astype(float)
    return d.mean(), d.std(ddof=1) / np.sqrt(len(d))


def datasets(key):
    kinds = {"clean": ("clean", sensor.TrackerModel()),
             "occluded": ("clean", sensor.TrackerModel(hide_fraction=0.1)),
             "looped": ("loops", sensor.TrackerModel())}
    train, test = {}, {}
    for i, (name, (kind, model)) in enumerate(kinds.items()):
        train[name] = frames(jax.random.fold_in(key, 10 + i), kind, N_TRAIN // 3 + 1, model)
        test[name] = frames(jax.random.fold_in(key, 20 + i), kind, N_TEST[name], model)

    def cat(field):
        return jnp.concatenate([getattr(train[k][0], field) for k in train])[:N_TRAIN]

    anchors = jnp.concatenate([train[k][1] for k in train])[:N_TRAIN]
    return cat("points"), cat("order"), anchors, test


def well_posed(points, order):
    """The selection NLL from both starts: Adam, Newton without and with the prior."""
    default = F.default_params(SPEC)
    rows, curves, fits = [], {}, {}
    for factor in (5.0, 0.2):
        off = L.scale_params(default, factor)
        for name, kw in (("Adam, 300 steps of 256 frames", dict(method="adam")),
                         ("Newton, no prior", dict(prior_weight=0.0)),
                         ("Newton, weak prior", {})):
            t0 = time.perf_counter()
            res = L.fit_supervised(points, order, SPEC, off, **kw)
            dt = time.perf_counter() - t0
            obj = float(L.chain_loss(res.params, points, order, SPEC, density_weight=0.0,
                                     same_skip=True))
            rows.append((f"x{factor:g}", name, res.iterations, res.stopped, obj, dt,
                         fmt_params(res.params)))
            fits[(factor, name)] = res
            if name == "Adam, 300 steps of 256 frames":
                curves[f"x{factor:g}"] = res.loss
            if name == "Newton, weak prior":
                curves[f"selection NLL, 3 kinds, start x{factor:g}"] = res.loss
    return rows, curves, fits


def step_time(key, b=10_000):
    obs, _ = frames(key, "clean", b, sensor.TrackerModel(hide_fraction=0.1, n_ghosts=1))
    p = F.default_params(SPEC)
    pr = L.default_prior(SPEC)
    vec = L._to_vec(p)
    w = jnp.asarray([1.0, 0.0], jnp.float32)
    n = jnp.float32(jnp.sum(obs.order >= 0))
    args = (vec, p.log_slack, obs.points, obs.order, SPEC, w, pr.center, pr.scale, n)

    def newton():
        return L._newton_parts(*args, max_skip=None, same_skip=True)

    idx = jnp.arange(b, dtype=jnp.int32)[None].repeat(2, 0)
    a_args = (p, obs.points, obs.order, idx, jnp.float32(LR), w, SPEC)

    def adam():
        return L._fit_scan(*a_args, max_skip=None, fixed_slack=False, same_skip=True)

    out = {}
    for name, fn, per in (("newton", newton, 1), ("adam", adam, 2)):
        jax.block_until_ready(fn())
        t0 = time.perf_counter()
        jax.block_until_ready(fn())
        out[name] = (time.perf_counter() - t0) / per
    return out


def plot(curves, adam, em, path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(1, 3, figsize=(16, 4.2))
    for name, loss in curves.items():
        loss = np.asarray(loss, float)
        ax[0].semilogy(loss - loss.min() + 1e-6, "o-", ms=3, label=name, lw=1)
    ax[0].set_xlabel("Newton iteration (full batch)")
    ax[0].set_ylabel("objective - final, nats per step")
    ax[0].set_title("supervised fits from parameters 5x off (x5 or x0.2)")
    ax[0].legend(fontsize=6)
    for name, loss in adam.items():
        ax[1].plot(loss, label=f"Adam from {name}", lw=1)
    ax[1].set_xlabel(f"Adam step (minibatch of {BATCH} frames)")
    ax[1].set_ylabel("selection NLL, nats per step")
    ax[1].set_title("minibatch Adam: similar losses, other parameters (see the table)")
    ax[1].legend(fontsize=7)
    for factor, res in em.items():
        h = res.history[1:]  # round 0 fits the full NLL (calibration), another scale
        ax[2].plot([x["round"] for x in h], [x["loss"] for x in h], "o-",
                   label=f"from x{factor:g}: selection objective ({res.stopped})")
        ax[2].plot([x["round"] for x in res.history], [x["changed"] for x in res.history],
                   "x--", lw=0.8,
                   label=f"from x{factor:g}: fraction of orders changed")
    ax[2].set_xlabel("hard EM round")
    ax[2].set_ylabel("objective after the M-step (nats/step) / fraction")
    ax[2].set_title("unsupervised hard EM")
    ax[2].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=120)


def main():
    key = jax.random.PRNGKey(2026)
    lines = [f"# Learning the field's parameters (N = {N}, 1 m cable)", ""]
    rows, curves = noise_recovery(jax.random.fold_in(key, 1))
    lines += [
        f"## Noise recovery from {N_TRAIN} frames (10 % hidden in bursts, up to 1 ghost; "
        "full NLL, full-batch Newton, weak prior centred on the nominal 0.25 mm)", "",
        "sigma_rr: `delta sqrt(Sigma_rr / 2)` (the field's residual variance at theta = 0); "
        "sigma_mean: `delta sqrt(mean v / 2)`, v the field's residual variance "
        "`n^T Sigma n` averaged over the frames' steps. On arcs the PCC model is exact, so "
        "the residual is sensor noise only; on random smooth cables it also holds the "
        "model's error. Every row has its own frames.", "",
        "| cable | true noise (mm) | start | start sigma_rr (mm) | sigma_rr (mm) | ratio | "
        "sigma_mean (mm) | ratio | final loss | iterations | stopped | fit time (s) |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r[0]} | {r[1]:.2f} | x{r[2]:g} | {r[3]:.3f} | {r[4]:.3f} | "
                     f"{r[5]:.3f} | {r[6]:.3f} | {r[7]:.3f} | {r[8]:.3f} | {r[9]} | "
                     f"{r[10]} | {r[11]:.1f} |")
    points, order, anchors, test = datasets(jax.random.fold_in(key, 2))
    wp_rows, wp_curves, fits = well_posed(points, order)
    curves.update({k: v for k, v in wp_curves.items() if k.startswith("selection")})
    adam_curves = {k: v for k, v in wp_curves.items() if not k.startswith("selection")}
    lines += ["", f"## Is the fit well posed? Selection NLL on {N_TRAIN} training frames "
              "(clean, occluded, looped), from both starts", "",
              "The selection NLL is evaluated at each fit's own slack: Adam resets the "
              "slack from its fitted Sigma_rr (4 standard deviations) after every step, and a "
              "narrower reach both removes competitors and drops the true steps it cannot "
              "reach from the loss, which is why its NLL is lower; the Newton fits hold the "
              "slack at its derived value. Without the prior Newton reaches the same NLL from "
              "both starts but not the same occlusion and outlier penalties: the data do not "
              "determine them.", "",
              "| start | method | iterations | stopped | selection NLL (no prior) | "
              "time (s) | parameters |", "|---|---|---|---|---|---|---|"]
    for r in wp_rows:
        lines.append(f"| {r[0]} | {r[1]} | {r[2]} | {r[3]} | {r[4]:.5f} | {r[5]:.1f} | "
                     f"{r[6]} |")
    default = F.default_params(SPEC)
    cand = {"hand-set defaults": default}
    em, em_ok = {}, {}
    em_time = {}
    for factor in (5.0, 0.2):
        off = L.scale_params(default, factor)
        cand[f"x{factor:g} off (start)"] = off
        cand[f"x{factor:g} -> supervised, selection NLL"] = fits[
            (factor, "Newton, weak prior")].params
        if factor == 5.0:
            cand["x5 -> supervised, full NLL"] = L.fit_supervised(
                points, order, SPEC, off, density_weight=1.0).params
        t0 = time.perf_counter()
        # every parameter fitted (hold=()): the start is off in all of them
        em[factor] = L.fit_em(points, SPEC, off, rounds=EM_ROUNDS, hold=(),
                              label_kwargs=dict(anchor=anchors))
        em_time[factor] = time.perf_counter() - t0
        cand[f"x{factor:g} -> unsupervised hard EM"] = em[factor].params
        em_ok[factor] = L.fit_em(points, SPEC, off, rounds=EM_ROUNDS, refit="ok", hold=(),
                                 label_kwargs=dict(anchor=anchors))
        cand[f"x{factor:g} -> hard EM, every labelled frame refitted"] = em_ok[factor].params
    ex = {name: exact(p, test) for name, p in cand.items()}
    kinds = list(test)
    ns = ", ".join(f"{N_TEST[k]} {k}" for k in kinds)
    lines += ["", f"## Labeling accuracy, frames exactly right, held-out frames ({ns}); "
              f"fits on {N_TRAIN} training frames of the three kinds, anchor at slot 0, "
              "the labeling's defaults", "",
              "In brackets: the difference to the hand-set defaults on the same frames "
              "and its paired standard error.", "",
              "| parameters | " + " | ".join(kinds) + " | mean |",
              "|---" * (len(kinds) + 2) + "|"]
    means = {}
    for name, e in ex.items():
        cells = []
        for k in kinds:
            d, se = paired(e[k], ex["hand-set defaults"][k])
            cells.append(f"{e[k].mean():.3f} ({d:+.3f} +- {se:.3f})")
        means[name] = float(np.mean([e[k].mean() for k in kinds]))
        lines.append(f"| {name} | " + " | ".join(cells) + f" | {means[name]:.3f} |")
    for factor in (5.0, 0.2):
        base = means[f"x{factor:g} off (start)"]
        g_sup = means[f"x{factor:g} -> supervised, selection NLL"] - base
        g_em = means[f"x{factor:g} -> unsupervised hard EM"] - base
        g_ok = means[f"x{factor:g} -> hard EM, every labelled frame refitted"] - base
        ratio = g_em / g_sup if abs(g_sup) > 1e-12 else float("nan")
        r_ok = g_ok / g_sup if abs(g_sup) > 1e-12 else float("nan")
        r = em[factor]
        lines += ["", f"From x{factor:g}: accuracy gain over the start (mean of the three "
                  f"kinds): supervised {g_sup:+.3f}, unsupervised {g_em:+.3f}, ratio "
                  f"{ratio:.2f} (refitting every labelled frame: {g_ok:+.3f}, ratio "
                  f"{r_ok:.2f}). Hard EM {len(r.history)} rounds, stopped by "
                  f"'{r.stopped}', {em_time[factor]:.1f} s; per round (objective / "
                  "fraction of orders changed / fraction refitted / sqrt(Sigma_rr) after "
                  "the round; round 0 fits the full NLL to calibrate Sigma, its objective "
                  "is on another scale): " + ", ".join(
                      f"{h['loss']:.4f} / {h['changed']:.3f} / {h['used']:.3f} / "
                      + (f"{float(jnp.sqrt(F.covariance(h['params'])[0, 0])):.4f}"
                         if "params" in h else "-")
                      for h in r.history) + ".", "",
                  f"Fitted from x{factor:g}, hard EM: " + fmt_params(r.params), "",
                  f"Fitted from x{factor:g}, hard EM refitting every labelled frame: "
                  + fmt_params(em_ok[factor].params)]
    lines += ["", "Hand-set defaults: " + fmt_params(default)]
    ts = step_time(jax.random.fold_in(key, 3))
    lines += ["", "## Speed: one optimisation step on 10 000 frames, N = "
              f"{N}, M = {N + 3}, on this CPU", "",
              f"- Newton iteration (objective, gradient and 6 x 6 Hessian, full batch): "
              f"{ts['newton']:.2f} s ({10_000 / ts['newton']:.0f} frames/s)",
              f"- Adam step (loss, gradient, update): {ts['adam']:.2f} s "
              f"({10_000 / ts['adam']:.0f} frames/s)"]
    os.makedirs(OUT, exist_ok=True)
    plot(curves, adam_curves, em, os.path.join(OUT, "learn_noise.png"))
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
