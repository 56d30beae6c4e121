"""Table I of the paper: the camera-tracker calibration and the estimate's error in pixels.

    python3 -m experiments.table1_pixel [--episodes 10] [--frames 20] [--trials 50]

The paper projects its tracked and estimated points into a RealSense colour image through
the calibrated tracker-to-camera transform and measures pixel differences of the key
points (Table I: the calibration's error, the projection's, the projection's when a key
point is blocked; Fig. 6 the overlay). Here the view is simulated:

- camera: 1280 x 720 pixels, fx = fy = 910 px, principal point at the centre, and lens
  distortion of the small size a RealSense colour camera reports (k1 = 0.10, k2 = -0.20,
  p1 = 0.001, p2 = -0.0005, k3 = 0.08: illustrative values, not one unit's calibration),
  about 1.5 m from the hanging cable, looking at it from the side and a little above;
- calibration: a tracked probe at K points spread through the cable's volume, their
  pixels seen with Gaussian noise (``--pixel-noise`` px per coordinate) and their
  positions with the tracker's (``--point-noise`` m per coordinate); the transform is
  fitted by :func:`dlojax.camera.calibrate` over ``--trials`` independent sets, and
  compared with what the noise allows (:func:`dlojax.camera.calibration_covariance`).
  The same again with ``--outliers`` of the K pixels wrong by 20-60 px, by plain least
  squares and with a Huber loss of 2 px;
- projection: the paper's cable (1 m, r = 5 mm) simulated by :mod:`dlojax.sim` while its
  base sways and moves, N = 8 / 16 / 32 markers seen by the tracker model (0.25 mm noise),
  once with none hidden and once with 10 % hidden in bursts; :func:`dlojax.estimate`
  labels and reconstructs them; the estimated markers are projected through the
  calibrated camera of the first trial (as the paper's measurement, calibration error
  included) and through the true camera (the estimate's own error), against the true
  markers through the true camera. The curve distance is the symmetric mean distance
  between the projected estimated and true centrelines. Pixel errors are given as mean ±
  std and as median / 95th percentile over the markers; for the hidden ones the notes say
  how much of the error a few frames carry, whether those frames were labelled right, and
  the free end's marker apart from the others.

Each calibration's error (rotation, translation) is also put in its own first-order
covariance (d², a chi-square of 6 degrees of freedom when the fit is as good as the noise
allows); the least-squares fit with wrong pixels is repeated from the true pose to tell its
optimum's pull from a fit that stopped short.

Writes experiments/results/table1_pixel.md and table1_pixel.png (one frame's overlay).
"""

from __future__ import annotations

import argparse
import os
import time

import jax
import jax.numpy as jnp
import numpy as np
from scipy.stats import chi2

from dlojax import camera, metrics, sim
from dlojax.estimator import estimate
from dlojax.sensor import TrackerModel
from dlojax.spec import DLOSpec
from experiments import _common as C

SIZE = (1280, 720)
INTRINSICS = camera.Intrinsics(fx=910.0, fy=910.0, cx=639.5, cy=359.5, k1=0.10, k2=-0.20,
                               p1=0.001, p2=-0.0005, k3=0.08)
EYE, TARGET = (0.45, -1.45, 1.05), (0.0, 0.0, 0.75)
VOLUME = ((-0.4, -0.4, 0.15), (0.4, 0.4, 1.25))  # where the probe goes, m
# Table I of the paper (its own real set-up; mean ± std as printed there)
PAPER = {"calibration_mm": "2.95 ± 0.41", "calibration_px": "3.33 ± 1.08",
         "projection_px": "4.02 ± 1.49", "blocked_px": "9.65 ± 3.50"}


def correspondences(key, pose, k, pixel_noise, point_noise, outliers):
    """K probe points (true, as tracked) and their noisy pixels; the first ``outliers``
    pixels wrong by 20-60 px in a random direction."""
    k1, k2, k3, k4, k5 = jax.random.split(key, 5)
    lo, hi = (jnp.asarray(v) for v in VOLUME)
    pts = jax.random.uniform(k1, (k, 3), minval=lo, maxval=hi)
    px = camera.project(pts, camera.Camera(INTRINSICS, pose))
    px = px + pixel_noise * jax.random.normal(k2, (k, 2))
    ang = jax.random.uniform(k3, (k,), maxval=2 * jnp.pi)
    size = jax.random.uniform(k4, (k,), minval=20.0, maxval=60.0)
    bad = (jnp.arange(k) < outliers)[:, None]
    px = px + jnp.where(bad, size[:, None] * jnp.stack([jnp.cos(ang), jnp.sin(ang)], -1), 0.0)
    return pts + point_noise * jax.random.normal(k5, (k, 3)), px


def calibration_errors(cal, pose, markers, cov):
    """Per trial: rotation error (rad), translation error (m), the error's squared
    Mahalanobis distance under the trial's first-order covariance ``cov`` (T, 6, 6) (a
    chi-square of 6 degrees of freedom where the fit is as good as the noise allows), and
    at the cable's true markers (F, N, 3): the mean 3D displacement (m, the Cartesian
    error) and pixel error (px) of the fitted transform against the true one."""
    omega = np.asarray(camera.rotvec_from_matrix(cal.pose.matrix() @ pose.matrix().T))
    delta = np.asarray(cal.pose.translation - pose.translation)
    rot, dt = np.linalg.norm(omega, axis=-1), np.linalg.norm(delta, axis=-1)
    err = np.concatenate([omega, delta], -1)
    d2 = np.einsum("ti,tij,tj->t", err, np.linalg.inv(cov), err)
    true_q = pose.apply(markers)
    true_px = camera.project(markers, camera.Camera(INTRINSICS, pose))
    ec, ep = [], []
    for i in range(len(rot)):
        p = jax.tree.map(lambda a, i=i: a[i], cal.pose)
        ec.append(float(jnp.mean(jnp.linalg.norm(p.apply(markers) - true_q, axis=-1))))
        ep.append(camera.pixel_error(camera.project(markers, camera.Camera(INTRINSICS, p)),
                                     true_px).mean)
    return rot, dt, d2, np.array(ec), np.array(ep)


def spread(values):
    """'median / 95th percentile' of the finite values."""
    v = np.asarray(values, float)
    v = v[np.isfinite(v)]
    return f"{np.median(v):.2f} / {np.percentile(v, 95):.2f}" if v.size else "-"


def where_large(per_point, use, right, big=10.0):
    """Where the counted markers' pixel errors lie. per_point (F, N) px, use (F, N) bool,
    right (F,) bool: the frame's labels are all right.

    Returns: markers counted, frames with one, markers off by more than ``big`` px, the
    frames they are in, their share of the summed error, how many of those frames are
    labelled wrong, and (median, mean, count) of the free end's marker (slot N-1), of the
    others', and of every counted marker in frames labelled right.
    """
    frame, slot = np.nonzero(use)
    e = per_point[frame, slot]
    large = e > big
    end = slot == per_point.shape[1] - 1
    wrong_large = len(np.unique(frame[large & ~right[frame]]))

    def part(m):
        return (float(np.median(e[m])), float(np.mean(e[m])), int(m.sum())) if m.any() else (
            float("nan"), float("nan"), 0)

    return (e.size, len(np.unique(frame)), int(large.sum()), len(np.unique(frame[large])),
            float(e[large].sum() / max(e.sum(), 1e-30)), wrong_large, part(end), part(~end),
            part(right[frame]))


def stats(x, scale=1.0, digits=2):
    x = np.asarray(x) * scale
    return f"{x.mean():.{digits}f} ± {x.std():.{digits}f}"


def rms(x, scale=1.0, digits=2):
    return f"{np.sqrt(np.mean(np.asarray(x) ** 2)) * scale:.{digits}f}"


def render(truth_px, markers_px, depth, rng):
    """A plain picture of the true cable (a dark stroke of the cable's width in pixels)
    and its markers (light disks) on a grey background: what the overlay is drawn on."""
    w, h = SIZE
    img = np.linspace(0.78, 0.62, h)[:, None, None] * np.ones((h, w, 3))
    img = np.clip(img + rng.normal(0, 0.01, img.shape), 0, 1)

    def stamp(points, radius, colour):
        yy, xx = np.mgrid[-radius:radius + 1, -radius:radius + 1]
        disk = xx**2 + yy**2 <= radius**2
        for u, v in np.round(points).astype(int):
            if radius <= u < w - radius and radius <= v < h - radius:
                patch = img[v - radius:v + radius + 1, u - radius:u + radius + 1]
                patch[disk] = colour

    t = np.linspace(0, 1, 4000)
    dense = np.stack([np.interp(t, np.linspace(0, 1, len(truth_px)), truth_px[:, i])
                      for i in range(2)], -1)
    f = INTRINSICS.fx
    stamp(dense, max(int(round(f * C.MODEL.radius / depth)), 1), (0.15, 0.15, 0.17))
    stamp(markers_px, max(int(round(f * 0.0065 / depth)), 2), (0.92, 0.92, 0.9))
    return img


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--episodes", type=int, default=10)
    ap.add_argument("--frames", type=int, default=20)
    ap.add_argument("--trials", type=int, default=50, help="calibration trials")
    ap.add_argument("--correspondences", type=int, default=40)
    ap.add_argument("--pixel-noise", type=float, default=0.7, help="px per coordinate")
    ap.add_argument("--point-noise", type=float, default=0.25e-3, help="m per coordinate")
    ap.add_argument("--outliers", type=int, default=4, help="wrong pixels of the K")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    t0 = time.perf_counter()
    pose = camera.look_at(EYE, TARGET)
    cam = camera.Camera(INTRINSICS, pose)

    res = C.recordings(jax.random.PRNGKey(args.seed), args.episodes, args.frames, dt=0.05,
                       substeps=25, settle=0.5)
    nodes = C.flat(res.positions)  # (F, P, 3) true centrelines
    anchor = C.flat(res.base_position)
    true_curve_px = camera.project(nodes, cam)
    seen = camera.inside(true_curve_px, SIZE)
    t_sim = time.perf_counter() - t0

    # --- calibration ------------------------------------------------------------------
    t1 = time.perf_counter()
    keys = jax.random.split(jax.random.PRNGKey(args.seed + 1), args.trials)
    cal_rows, first, ls_check = [], None, None
    check = C.flat(sim.markers_at(res.positions, DLOSpec(16, 1 / 15).arclengths, C.MODEL))
    for label, n_out, huber in (("clean", 0, None), (f"{args.outliers} wrong, least squares",
                                                     args.outliers, None),
                                (f"{args.outliers} wrong, Huber 2 px", args.outliers, 2.0)):
        pts, px = jax.vmap(lambda k, n=n_out: correspondences(
            k, pose, args.correspondences, args.pixel_noise, args.point_noise, n))(keys)
        cal = jax.vmap(lambda p, x, h=huber: camera.calibrate(p, x, INTRINSICS, huber_px=h))(
            pts, px)
        if first is None:
            first = jax.tree.map(lambda a: a[0], cal.pose)
            # what the noise allows: each trial's first-order covariance (the probe points
            # are the same in every row; only wrong pixels are added)
            covs = np.asarray(jax.vmap(lambda p: camera.calibration_covariance(
                p, INTRINSICS, pose, args.pixel_noise, args.point_noise))(pts))
        if n_out and huber is None:
            # is the pull of the wrong pixels the least-squares optimum's, or a fit that
            # stopped short? The same fit started at the true pose.
            again = jax.vmap(lambda p, x: camera.calibrate(p, x, INTRINSICS, init=pose))(
                pts, px)
            ls_check = (np.max(np.asarray(camera.rotation_angle(
                            cal.pose.matrix(), again.pose.matrix()))),
                        np.max(np.linalg.norm(np.asarray(
                            cal.pose.translation - again.pose.translation), axis=-1)),
                        np.max(np.asarray(cal.loss.min(1) / again.loss.min(1))) - 1)
        cal_rows.append((label, int(np.sum(np.asarray(cal.ok))),
                         *calibration_errors(cal, pose, check, covs)))
    cov = covs.mean(0)
    allowed_rot, allowed_t = np.sqrt(np.trace(cov[:3, :3])), np.sqrt(np.trace(cov[3:, 3:]))
    t_cal = time.perf_counter() - t1
    cal_cam = camera.Camera(INTRINSICS, first)

    # --- projection of the estimates -------------------------------------------------
    proj_rows, hidden_rows, example, timing = [], [], None, []
    for n in (8, 16, 32):
        spec = DLOSpec(n, C.MODEL.length / (n - 1))
        obs_clean, truth = sim.observe(jax.random.PRNGKey(100 + n), res, spec, C.MODEL)
        obs_hid, _ = sim.observe(jax.random.PRNGKey(200 + n), res, spec, C.MODEL,
                                 TrackerModel(hide_fraction=0.1, burst_length=2.0))
        truth = np.asarray(C.flat(truth))
        points = jnp.concatenate([C.flat(obs_clean.points), C.flat(obs_hid.points)])
        t2 = time.perf_counter()
        est = estimate(points, spec, anchor=jnp.concatenate([anchor, anchor]))
        jax.block_until_ready(est)
        timing.append((n, time.perf_counter() - t2))
        f = len(truth)
        ok = np.asarray(est.ok)
        hidden = np.concatenate([np.zeros((f, n), bool), ~np.asarray(C.flat(obs_hid.visible))])
        true_order = np.concatenate([C.flat(obs_clean.order), C.flat(obs_hid.order)])
        right = np.all(np.asarray(est.order) == true_order, 1)
        truth2 = np.concatenate([truth, truth])
        true_px = camera.project(truth2, cam)
        by_true = camera.project(est.markers, cam)
        by_cal = camera.project(est.markers, cal_cam)
        curve_d = np.asarray(camera.curve_distance(
            camera.project(est.curve, cam), jnp.concatenate([true_curve_px, true_curve_px])))
        clean = np.arange(2 * f) < f
        for cond, frames, mask, paper in (
                ("none hidden: all markers", clean, ~hidden, PAPER["projection_px"]),
                ("10 % hidden: seen markers", ~clean, ~hidden, ""),
                ("10 % hidden: hidden markers", ~clean, hidden, PAPER["blocked_px"])):
            use = mask & (frames & ok)[:, None]
            pe_true = camera.pixel_error(by_true, true_px, use)
            e_true = pe_true.summary()
            e_cal = camera.pixel_error(by_cal, true_px, use).summary()
            cd = metrics.summarize(curve_d, np.any(use, 1))
            per_point = np.asarray(pe_true.per_point)
            proj_rows.append((n, cond, e_cal, e_true, spread(per_point), cd, paper,
                              e_true["n"], (frames & ok).sum(), frames.sum()))
            if mask is hidden:
                hidden_rows.append((n, *where_large(per_point, use, right)))
        if n == 16:
            k = int(np.argmax(hidden[f:].sum(1))) + f  # the frame with most hidden
            example = dict(k=k, curve=np.asarray(camera.project(est.curve[k], cal_cam)),
                           markers=np.asarray(by_cal[k]), truth=np.asarray(true_px[k]),
                           hidden=hidden[k], true_curve=np.asarray(true_curve_px[k - f]),
                           depth=float(jnp.mean(pose.apply(nodes[k - f])[:, 2])))

    # --- the table ----------------------------------------------------------------------
    g = C.pm
    lines = ["| N | markers counted | ours, calibrated camera (px) | ours, true camera (px) "
             "| true camera: median / 95th pct. (px) | centreline distance, true camera "
             "(px) | paper (px) | points | frames ok |",
             "|" + "---|" * 9]
    for n, cond, ec, et, med, cd, paper, pts_n, okn, fn in proj_rows:
        lines.append(f"| {n} | {cond} | {g(ec)} | {g(et)} | {med} | {g(cd)} | "
                     f"{paper or '-'} | {pts_n} | {okn} / {fn} |")
    lines += ["", "| calibration | fits ok | rotation (mrad) mean ± std / RMS | translation "
              "(mm) mean ± std / RMS | d² median / max | ε_c at the cable (mm) | ε_p at the "
              "cable (px) |", "|" + "---|" * 7]
    for label, n_ok, rot, dt, d2, ec, ep in cal_rows:
        lines.append(f"| {label} | {n_ok} / {len(rot)} | {stats(rot, 1e3)} / "
                     f"{rms(rot, 1e3)} | {stats(dt, 1e3)} / {rms(dt, 1e3)} | "
                     f"{np.median(d2):.1f} / {np.max(d2):.1f} | {stats(ec, 1e3)} | "
                     f"{stats(ep)} |")
    lines.append(f"| what the noise allows (RMS, first order) | | {allowed_rot * 1e3:.2f} | "
                 f"{allowed_t * 1e3:.2f} | {chi2.ppf(0.5, 6):.1f} / {chi2.ppf(0.999, 6):.1f} (χ², "
                 f"6 dof: median / 99.9th pct.) | | |")
    lines.append(f"| paper, Table I (its real set-up) | | | | | {PAPER['calibration_mm']} | "
                 f"{PAPER['calibration_px']} |")
    first_ep = cal_rows[0][-1][0]
    clean_d2 = cal_rows[0][4]
    hidden_text = " ".join(
        f"N = {n}: of {k} hidden markers (in {fr} frames), {nb} in {fb} frames are off by "
        f"more than 10 px and carry {share:.0%} of the summed error ({wl} of those frames "
        f"labelled wrong); the free end's marker, hidden {ce} times, is off by {me:.2f} px "
        f"median and {ae:.2f} px mean, the others ({ci}) by {mi:.2f} px median and "
        f"{ai:.2f} px mean; in the frames labelled right ({cr} markers) {mr:.2f} px median "
        f"and {ar:.2f} px mean."
        for n, k, fr, nb, fb, share, wl, (me, ae, ce), (mi, ai, ci), (mr, ar, cr)
        in hidden_rows)
    notes = (
        f"Simulated views: {args.episodes} episodes x {args.frames} frames of the moving "
        f"1 m cable, seed {args.seed}; camera 1280 x 720, fx = fy = 910 px, RealSense-like "
        f"distortion, {np.linalg.norm(np.subtract(EYE, TARGET)):.2f} m from the cable's "
        f"middle; {seen.mean():.1%} of the true centreline points fall inside the image. "
        f"Pixel errors pool every counted marker of the frames estimated ok (mean ± std "
        f"over markers); the truth is the true marker through the true camera. The "
        f"centreline distance is over the row's frames with a marker counted. 'Calibrated "
        f"camera' is the first clean calibration trial (its own pixel error at the cable "
        f"{first_ep:.2f} px), as the paper's figures include its calibration's error.\n\n"
        f"Hidden markers: the mean is pulled by a few frames, so the median stands beside "
        f"it. {hidden_text} A hidden marker is filled in by the spline through the seen "
        f"ones; a hidden free end is extrapolated past the last seen marker, and the fewer "
        f"the markers the longer that reach (N = {hidden_rows[0][0]}: "
        f"{100 * C.MODEL.length / (hidden_rows[0][0] - 1):.0f} cm a gap).\n\n"
        f"Calibration: {args.trials} trials of K = {args.correspondences} probe points in "
        f"a {np.subtract(VOLUME[1], VOLUME[0]).tolist()} m box, pixel noise "
        f"{args.pixel_noise} px and point noise {args.point_noise * 1e3:.2f} mm per "
        f"coordinate; rotation error is the angle of R_est R^T, translation error |t_est - "
        f"t|; ε_c is the mean distance between a cable marker carried into the camera frame "
        f"by the fitted and by the true transform, ε_p the mean pixel error between them "
        f"(N = 16 markers of every frame). 'What the noise allows' is the first-order "
        f"covariance of the least-squares fit (dlojax.camera.calibration_covariance), "
        f"averaged over the clean trials; d² is each trial's error (ω, dt) in its own "
        f"covariance, e^T Σ^-1 e, a χ² of 6 degrees of freedom where a fit does as well "
        f"as the noise allows ({int(np.sum(clean_d2 > chi2.ppf(0.999, 6)))} of the "
        f"{len(clean_d2)} clean fits beyond its 99.9th percentile). 'Fits ok': every "
        f"probe point in front of the fitted camera. "
        f"Wrong correspondences are off by 20-60 px. Least squares with them is pulled by "
        f"its own optimum, not stopped short: started at the true pose it ends within "
        f"{ls_check[0] * 1e3:.3f} mrad and {ls_check[1] * 1e3:.3f} mm of the fit from the "
        f"linear start (losses {ls_check[2]:.1e} apart, relative).\n\n"
        f"The paper's figures are its own, from a real cable, an NDI Polaris and a "
        f"RealSense camera with an ArUco-tag calibration; they include annotation and "
        f"calibration errors of that set-up, which the simulation does not have, and the "
        f"paper does not split them by N (quoted beside each N) nor say which key points "
        f"its 'when blocked' row counts (put beside the hidden ones). Simulation "
        f"{t_sim:.0f} s, calibrations {t_cal:.0f} s, estimates " +
        ", ".join(f"N={n}: {s:.0f} s" for n, s in timing) + " (incl. compilation). "
        f"`{C.command_line('table1_pixel', argv)}`")
    C.write("table1_pixel", "Table I: calibration and projection errors in pixels "
            "(simulated camera)", "\n".join(lines), notes)
    if example is not None:
        _overlay(example, np.random.default_rng(args.seed))
    print(f"total {time.perf_counter() - t0:.0f} s")


def _overlay(ex, rng):
    C.plt()  # the Agg backend
    img = render(ex["true_curve"], ex["truth"][~ex["hidden"]], ex["depth"], rng)
    fig = camera.overlay(img, ex["curve"], markers_px=ex["markers"], truth_px=ex["truth"],
                         title=f"N = 16, frame {ex['k']}: {int(ex['hidden'].sum())} markers "
                               f"hidden (no light disk); estimate through the calibrated "
                               f"camera")
    fig.savefig(os.path.join(C.RESULTS, "table1_pixel.png"), dpi=100, bbox_inches="tight")


if __name__ == "__main__":
    main()
