"""``dlojax fit``: learn the field's parameters from a recording.

    dlojax fit IN --markers N --spacing D [--truth GT.npz] [--supervised | --unsupervised]
               [--method newton|adam] [--steps K] [--tol 1e-6] [--prior-weight 1]
               [--rounds 8] [--refit spans|ok|consistent] [--no-calibrate] [--fixed-spacing]
               [--hold tail,penalties,kink,turn|none]
               [--anchor X Y Z | --anchor-track A.npy] [--units m|mm] --out PARAMS.npz

``IN`` is a recording as every command reads it (:func:`dlojax.io.read_points`: ``.npz``
with ``points`` (T, M, 3), NaN rows for nothing there, ``.npy``, CSV, C3D or a ROS bag,
``--topic`` naming its topic where it has several), in ``--units`` (as are ``--spacing``,
``--noise`` and the anchor; C3D and ROS bags declare their own). A
supervised fit needs the ground truth as ``order`` (T, N) (row of each slot, -1 hidden)
or ``labels`` (T, M) (slot of each row, -1 for none): in an input ``.npz`` itself or in
``--truth`` (e.g. the truth file of ``dlojax simulate``). Without ground truth (or with
``--unsupervised``) the fit is hard EM. Either way the arc length of every gap is read
from the recording (:mod:`dlojax.calibrate`; ``--fixed-spacing`` keeps the spacing given)
and saved with the parameters, so that ``dlojax label --params`` labels a cable whose
markers were taped off the spacing with its own gaps. The default fit is full-batch Newton to
convergence with the weak prior of :func:`dlojax.learn.default_prior` (``--method adam``
for minibatch Adam on recordings too large for memory). ``PARAMS.npz`` is read back by
:func:`dlojax.learn.load_params` (``dlojax label --params PARAMS.npz``).

:func:`fit_main` runs on the parsed arguments and returns an exit code; bad input raises
``ValueError`` or ``OSError``, which :func:`dlojax.cli.main` prints as one line, exit
status 1, as for every command.
"""

from __future__ import annotations

import argparse
import os
import zipfile

import numpy as np

from dlojax import io

__all__ = ["add_parser", "add_fit_arguments", "fit_main", "order_from_labels"]


# dlojax.learn's HOLD_GROUPS and EM_HOLD, named here so that --help needs no JAX (a test
# checks they agree)
HOLD_NAMES = ("sigma", "penalties", "bend", "tail", "kink", "turn")
EM_HOLD_NAMES = ("tail", "penalties", "kink", "turn")


def _hold(text, default):
    """The groups ``--hold`` names (``default`` where it is not given)."""
    if text is None:
        return tuple(default)
    if text.strip().lower() == "none":
        return ()
    names = tuple(t.strip() for t in text.split(",") if t.strip())
    bad = [t for t in names if t not in HOLD_NAMES]
    if bad or not names:
        raise ValueError(f"--hold takes {', '.join(HOLD_NAMES)} or 'none', got {text!r}")
    return names


def add_fit_arguments(p: argparse.ArgumentParser) -> argparse.ArgumentParser:
    """Add the arguments of ``dlojax fit`` to ``p`` (a parser or a subparser)."""
    p.add_argument("input", help="recording: .npz, .npy, .csv, .c3d or a ROS bag (.bag, "
                   ".db3, .mcap, a ROS 2 bag folder); an .npz may also "
                   "hold 'order' (T, N) or 'labels' (T, M) ground truth")
    p.add_argument("--topic", default=None,
                   help="ROS bag input: the topic of detections (PoseArray, MarkerArray or "
                   "PointCloud2); needed where the bag has more than one")
    p.add_argument("--truth", default=None,
                   help="ground truth .npz with 'order' or 'labels' (e.g. from dlojax "
                   "simulate), if not in the input itself")
    p.add_argument("--markers", type=int, required=True, help="N, markers on the cable")
    p.add_argument("--spacing", type=float, required=True,
                   help="arc length between neighbouring markers (in --units)")
    mode = p.add_mutually_exclusive_group()
    mode.add_argument("--supervised", action="store_true",
                      help="require ground truth in the input (default: use it if present)")
    mode.add_argument("--unsupervised", action="store_true",
                      help="ignore any ground truth: hard EM on the points alone")
    p.add_argument("--method", choices=("newton", "adam"), default="newton",
                   help="full-batch Newton to convergence (default) or minibatch Adam")
    p.add_argument("--steps", type=int, default=None,
                   help="most Newton iterations (default 50) or Adam steps (default 300), "
                   "per EM round")
    p.add_argument("--tol", type=float, default=1e-6,
                   help="Newton stops when the predicted decrease is under this, nats/step")
    p.add_argument("--prior-weight", type=float, default=1.0,
                   help="weight of the weak prior at the derived parameters (0: none)")
    p.add_argument("--batch", type=int, default=256, help="frames per Adam minibatch")
    p.add_argument("--lr", type=float, default=0.05, help="Adam step size (log-parameters)")
    p.add_argument("--rounds", type=int, default=8, help="most hard-EM rounds")
    p.add_argument("--refit", choices=("spans", "ok", "consistent"),
                   default="spans", help="which labelings hard EM refits to (spans: those "
                   "whose spline spans match the spacing)")
    p.add_argument("--no-calibrate", action="store_true",
                   help="hard EM: do not fit the first round to the full NLL")
    p.add_argument("--fixed-spacing", action="store_true",
                   help="keep the spacing given (default: read every gap's arc length "
                   "from the recording, starting from the spacing)")
    p.add_argument("--hold", default=None, metavar="GROUPS",
                   help="comma-separated parameter groups kept where they start "
                   f"({', '.join(HOLD_NAMES)}), or 'none' to fit them all; default: "
                   f"hard EM holds {','.join(EM_HOLD_NAMES)} (its own labels cannot show them), "
                   "a supervised fit none")
    p.add_argument("--rtol", type=float, default=1e-3,
                   help="hard EM stops when the loss changes by less than this, relative")
    p.add_argument("--density-weight", type=float, default=0.0,
                   help="weight of the density term (1: the full likelihood, which fits "
                   "Sigma to the residuals' variance; 0: the labeling's selection term)")
    p.add_argument("--noise", type=float, default=None,
                   help="tracker noise (in --units) for the starting parameters "
                   "(default 0.25 mm)")
    p.add_argument("--init", default=None, help="start from this parameter file")
    anc = p.add_mutually_exclusive_group()
    anc.add_argument("--anchor", type=float, nargs=3, metavar=("X", "Y", "Z"),
                     help="where slot 0 sits (unsupervised labeling; in --units)")
    anc.add_argument("--anchor-track", help=".npy (T, 3): the anchor in every frame "
                     "(in --units)")
    p.add_argument("--units", choices=sorted(io.UNITS), default="m",
                   help="unit of the spacing, the noise, the anchor and npz/npy/CSV input "
                   "(m); C3D files declare their own unit")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", required=True, help="parameter file to write (.npz)")
    return p


def order_from_labels(labels, n_markers: int) -> np.ndarray:
    """(T, N) row of each slot from (T, M) slot of each row (-1: none); -1 where absent."""
    labels = np.asarray(labels)
    t, m = labels.shape
    order = np.full((t, n_markers + 1), -1, np.int64)
    rows = np.broadcast_to(np.arange(m), (t, m))
    slot = np.where((labels >= 0) & (labels < n_markers), labels, n_markers)
    order[np.arange(t)[:, None], slot] = rows
    return order[:, :n_markers].astype(np.int32)


def _header_dtype(f) -> np.dtype:
    """The dtype in the header of the ``.npy`` stream ``f``, nothing of its data read."""
    version = np.lib.format.read_magic(f)
    read = (np.lib.format.read_array_header_1_0 if version == (1, 0)
            else np.lib.format.read_array_header_2_0)
    return read(f)[2]


def _check_plain(path, what: str, keys=None) -> None:
    """Raise a ValueError naming ``path`` where its arrays hold Python objects.

    numpy refuses such arrays (pickles: dlojax never unpickles a file) with a message
    about ``allow_pickle`` that names neither the file nor the array, so they are found
    first from the headers. ``keys``: the ``.npz`` members to check (default all). A file
    that is missing or unreadable passes: its reader says what is wrong.
    """
    ext = os.path.splitext(str(path))[1].lower()
    found = []
    try:
        if ext == ".npy":
            with open(path, "rb") as f:
                if _header_dtype(f).hasobject:
                    found.append("")
        elif ext == ".npz":
            with zipfile.ZipFile(path) as zf:
                for name in zf.namelist():
                    key = name[:-4]
                    if name.endswith(".npy") and (keys is None or key in keys):
                        with zf.open(name) as f:
                            if _header_dtype(f).hasobject:
                                found.append(f"'{key}'")
    except (OSError, zipfile.BadZipFile, ValueError, EOFError):
        return
    if found:
        where = f" (array {', '.join(found)})" if any(found) else ""
        raise ValueError(f"{what} '{path}' holds Python objects, not numbers{where}: "
                         "dlojax reads plain numeric arrays only")


def _truth_order(path, kind: str, arr, n_markers: int, t: int, m: int) -> np.ndarray:
    """(T, N) row of each slot from a truth's ``order`` (T, N) or ``labels`` (T, M)."""
    arr = np.asarray(arr)
    want = (t, n_markers) if kind == "order" else (t, m)
    if arr.shape != want:
        axes = "frames, markers" if kind == "order" else "frames, rows of the recording"
        raise ValueError(f"'{path}': '{kind}' must have shape {want} ({axes}), "
                         f"got {arr.shape}")
    if kind == "order":
        return arr.astype(np.int32)
    return order_from_labels(arr, n_markers)


def fit_main(args) -> int:
    """Run ``dlojax fit`` on parsed arguments; prints a summary, returns 0 on success.

    Raises:
        ValueError, OSError: bad input (the message names the file and what is wrong).
    """
    from dlojax import field as F
    from dlojax import learn as L
    from dlojax.calibrate import calibrated_spec
    from dlojax.spec import DLOSpec

    to_m = io.UNITS[args.units]
    spec = DLOSpec(int(args.markers), float(args.spacing) * to_m)
    truth_keys = ("order", "labels")
    _check_plain(args.input, "input", keys=("points", "frame", "rate") + truth_keys)
    rec = io.read_points(args.input, units=args.units, topic=args.topic)
    t, m = rec.n_frames, rec.n_rows
    points = np.asarray(rec.chunk(0, t), np.float32)  # (T, M, 3) metres
    order = None
    if args.truth:
        # read_estimate loads every array of the file, so every one must be plain
        _check_plain(args.truth, "truth")
        truth = io.read_estimate(args.truth, units=args.units)
        kind = next((k for k in truth_keys if k in truth), None)
        if kind is None:
            raise ValueError(f"'{args.truth}' is no ground truth: it has no 'order' or "
                             f"'labels' array (it has: {', '.join(sorted(truth)) or 'none'})")
        order = _truth_order(args.truth, kind, truth[kind], spec.n_markers, t, m)
    elif str(args.input).lower().endswith(".npz"):
        # an input .npz may carry its own truth (order and labels hold no lengths: no units)
        with np.load(args.input, allow_pickle=False) as z:
            kind = next((k for k in truth_keys if k in z.files), None)
            if kind is not None:
                order = _truth_order(args.input, kind, z[kind], spec.n_markers, t, m)
    if args.supervised and order is None:
        raise ValueError(f"'{args.input}': --supervised needs ground truth ('order' or "
                         "'labels' in the input .npz, or --truth)")
    noise = F.NOISE_STD if args.noise is None else float(args.noise) * to_m
    if args.init:
        _check_plain(args.init, "parameter file")
        start = L.load_params(args.init)
    else:
        start = F.default_params(spec, noise_std=noise)
    anchor = None
    if args.anchor is not None:
        anchor = np.asarray(args.anchor, np.float64) * to_m
        if not np.all(np.isfinite(anchor)):
            raise ValueError("--anchor must be three finite numbers")
        anchor = anchor.astype(np.float32)
    elif args.anchor_track:
        _check_plain(args.anchor_track, "anchor track")
        track = io.read_anchor_track(args.anchor_track, t)
        anchor = (np.asarray(track, np.float64) * to_m).astype(np.float32)
    prior = L.default_prior(spec, noise_std=noise)
    common = dict(method=args.method, steps=args.steps, tol=args.tol, prior=prior,
                  prior_weight=args.prior_weight, batch_size=args.batch,
                  learning_rate=args.lr, seed=args.seed,
                  density_weight=args.density_weight)
    nominal = spec
    supervised = order is not None and not args.unsupervised
    hold = _hold(args.hold, () if supervised else L.EM_HOLD)
    common["hold"] = hold
    if supervised:
        if not args.fixed_spacing:
            spec = calibrated_spec(points, order, spec)
        res = L.fit_supervised(points, order, spec, start, **common)
        params = res.params
        meta = dict(mode="supervised", frames=int(points.shape[0]),
                    method=args.method, iterations=res.iterations, stopped=res.stopped,
                    final_loss=res.final_loss, density_weight=args.density_weight,
                    prior_weight=args.prior_weight)
        print(f"supervised fit on {points.shape[0]} frames: loss {res.loss[0]:.4f} -> "
              f"{res.final_loss:.4f} nats/step, {res.iterations} iterations, "
              f"stopped: {res.stopped}")
    else:
        kw = {} if anchor is None else dict(anchor=anchor)
        res = L.fit_em(points, spec, start, rounds=args.rounds, rtol=args.rtol,
                       refit=args.refit, calibrate=not args.no_calibrate,
                       gaps=not args.fixed_spacing, label_kwargs=kw, **common)
        params, spec = res.params, res.spec
        meta = dict(mode="unsupervised", frames=int(points.shape[0]),
                    method=args.method, rounds=len(res.history), stopped=res.stopped,
                    final_loss=res.history[-1]["loss"], refit=args.refit,
                    density_weight=args.density_weight,
                    prior_weight=args.prior_weight,
                    history=[dict(loss=h["loss"], changed=h["changed"], ok=h["ok"],
                                  used=h["used"]) for h in res.history])
        for h in res.history:
            print(f"round {h['round']}: loss {h['loss']:.4f}, "
                  f"orders changed {h['changed']:.1%}, labelled {h['ok']:.1%}, "
                  f"refitted {h['used']:.1%}")
        print(f"hard EM stopped: {res.stopped}")
    meta["nominal_spacing"] = np.asarray(nominal.gaps, float).tolist()
    meta["hold"] = list(hold)
    L.save_params(args.out, params, spec, meta)
    c = np.asarray(F.covariance(params))
    print(f"Sigma: sqrt(rr) {np.sqrt(c[0, 0]):.4f}, sqrt(tt) {np.sqrt(c[1, 1]):.4f} rad; "
          f"slack {float(F.slack(params)):.4f}; occlusion {float(F.occlusion_penalty(params)):.3f}"
          f"; outlier {float(F.outlier_penalty(params)):.3f}; "
          f"bend {float(F.bend_weight(params)):.3f}")
    print(describe_gaps(nominal, spec))
    print(f"wrote {args.out}")
    return 0


def describe_gaps(nominal, spec) -> str:
    """A line on the gaps a fit read from the recording against the ``nominal`` spec."""
    old, new = np.asarray(nominal.gaps, float), np.asarray(spec.gaps, float)
    dev = new / old - 1.0
    moved = np.abs(dev) > 1e-3
    if not np.any(moved):
        return "gaps: the spacing given (no gap's arc read off it)"
    k = int(np.argmax(np.abs(dev)))
    return (f"gaps: {int(moved.sum())} of {old.size} read off the spacing given, "
            f"{dev.min() * 100:+.1f} % to {dev.max() * 100:+.1f} % (largest: gap {k}, "
            f"{new[k] * 1e3:.1f} mm for {old[k] * 1e3:.1f} mm); saved with the parameters")


_FIT_EXAMPLE = """example:
  dlojax simulate --frames 2000 --markers 16 --out rec.npz   # also writes rec_truth.npz
  dlojax fit rec.npz --truth rec_truth.npz --markers 16 --spacing 0.0667 --out params.npz
  dlojax fit take.csv --markers 12 --spacing 80 --units mm --out params.npz   # hard EM
  dlojax label rec.npz --markers 16 --spacing 0.0667 --params params.npz --out est.npz
"""


def add_parser(sub, **kw) -> None:
    fit = sub.add_parser(
        "fit", help="learn the labeling field's parameters from a recording",
        description="Fits the field's noise covariance and penalties by gradient descent: "
        "supervised where the recording carries its true order or labels, else hard EM.",
        epilog=_FIT_EXAMPLE, **kw,
    )
    add_fit_arguments(fit)
    fit.set_defaults(func=fit_main)
