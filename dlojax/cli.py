"""The ``dlojax`` command: label recordings, simulate them, evaluate estimates, run a demo.

Every command reports bad input as one line on stderr and exits non-zero; set the
environment variable ``DLOJAX_DEBUG=1`` to see the traceback of an unexpected error.

Compiled code is kept between runs in JAX's persistent compilation cache, so that a
command run again on recordings of the same shape skips most of its compiling (see
:func:`compile_cache_dir` for where, and how to turn it off).
"""

from __future__ import annotations

import argparse
import functools
import math
import os
import sys
from pathlib import Path

import numpy as np

from dlojax import fit_cli, io

__all__ = ["main", "build_parser", "CLIError", "compile_cache_dir"]

PROG = "dlojax"


CACHE_ENV = "DLOJAX_COMPILE_CACHE"
"""Environment variable: a directory for the command's compilation cache, or ``off``."""


def compile_cache_dir(environ=None) -> Path | None:
    """Where the command keeps compiled code between runs, or None for no cache of its own.

    ``DLOJAX_COMPILE_CACHE``: a directory, or ``off`` (also ``0``, ``no``, ``false`` or
    empty); unset, ``$XDG_CACHE_HOME/dlojax/jit`` (``~/.cache/dlojax/jit`` without
    XDG_CACHE_HOME). Where ``JAX_COMPILATION_CACHE_DIR`` is set, JAX uses that cache and
    the command adds none. ``environ``: a mapping in place of ``os.environ``.

    The cache holds the larger compiles (a second or more: JAX's default), some megabytes
    for each shape of recording seen; it may be deleted at any time.
    """
    env = os.environ if environ is None else environ
    if env.get("JAX_COMPILATION_CACHE_DIR"):
        return None
    own = env.get(CACHE_ENV)
    if own is not None:
        if own.strip().lower() in ("", "0", "off", "no", "false"):
            return None
        return Path(own).expanduser()
    base = env.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "dlojax" / "jit"


def _use_compile_cache():
    """Points JAX's persistent compilation cache at :func:`compile_cache_dir`. A directory
    that cannot be made or written to means no cache (every run compiles afresh), not an
    error."""
    where = compile_cache_dir()
    if where is None:
        return
    import jax

    if jax.config.jax_compilation_cache_dir:  # set by the caller's own code
        return
    try:
        where.mkdir(parents=True, exist_ok=True)
    except OSError:
        return
    if os.access(where, os.W_OK):
        jax.config.update("jax_compilation_cache_dir", str(where))


class CLIError(Exception):
    """A user-facing error: printed as one line, exit status 1."""


class _Parser(argparse.ArgumentParser):
    """argparse with one-line usage errors (its default prints the usage block too)."""

    def error(self, message):
        self.exit(2, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


def _one_line(e: BaseException) -> str:
    text = str(e).strip() or type(e).__name__
    return " ".join(text.splitlines()[0].split()) if "\n" in text else text


def _warn(msg: str) -> None:
    print(f"{PROG}: warning: {msg}", file=sys.stderr)


# --------------------------------------------------------------------------- helpers


# dlojax.labeling.TANGENTS and DEFAULT_TANGENT, here so that --help does not import JAX (a
# test checks both).
TANGENTS = ("circle", "chord", "reflect", "either")
DEFAULT_TANGENT = "either"


def _estimator():
    """The package's ``estimate``, imported only when a command needs it (JAX is slow to
    import, and ``--help`` or a bad argument should answer at once)."""
    from dlojax.estimator import estimate

    return estimate


def _load_params(path, spec):
    """Field parameters from a file written by ``dlojax fit``, and the spec to label with:
    the file's gaps where it read them from a recording of this cable (fitted from the
    spacing given now), else ``spec``; warns where the file was fitted for another cable
    than the one being labelled."""
    from dlojax import learn

    if not Path(path).is_file():
        raise CLIError(f"parameter file '{path}' does not exist")
    params, fitted_for, meta = learn.load_fit(path)
    if fitted_for is None:
        return params, spec
    nominal = np.asarray(meta.get("nominal_spacing", fitted_for.gaps), float)
    same = fitted_for.n_markers == spec.n_markers and np.allclose(
        np.broadcast_to(nominal, (spec.n_markers - 1,)), np.asarray(spec.gaps), rtol=1e-3)
    if not same:
        print(f"warning: '{path}' was fitted for {fitted_for.n_markers} markers at spacing "
              f"{float(np.mean(nominal)):g} m; labelling {spec.n_markers} markers at "
              f"{float(spec.mean_spacing):g} m", file=sys.stderr)
        return params, spec
    if not np.allclose(np.asarray(fitted_for.gaps), np.asarray(spec.gaps), rtol=1e-3):
        print(f"labelling with the {spec.n_markers - 1} gap arc lengths fitted in '{path}'",
              file=sys.stderr)
    return params, fitted_for


def _median_neighbour_distance(rec: io.Recording, max_frames: int = 200) -> float:
    """Median distance from each detection to its nearest other detection, metres,
    over up to ``max_frames`` frames spread through the recording; NaN if none."""
    t = rec.n_frames
    idx = np.unique(np.linspace(0, t - 1, min(t, max_frames)).astype(int))
    d_all = []
    for i in idx:
        p = rec.chunk(int(i), int(i) + 1)[0]
        p = p[np.all(np.isfinite(p), axis=-1)].astype(np.float64)
        if len(p) < 2:
            continue
        d = np.linalg.norm(p[:, None] - p[None], axis=-1)
        np.fill_diagonal(d, np.inf)
        d_all.append(d.min(axis=1))
    return float(np.median(np.concatenate(d_all))) if d_all else float("nan")


def _check_scale(rec: io.Recording, spacing_m: float, units: str) -> None:
    nn = _median_neighbour_distance(rec)
    if not math.isfinite(nn) or nn <= 0:
        return
    ratio = spacing_m / nn
    # Neighbouring markers sit about one spacing apart (less on a bent cable, a multiple
    # across hidden ones): a factor of 5 either way is no longer the same scale.
    if ratio > 5 or ratio < 0.2:
        nn_u = nn / io.UNITS[units]
        hint = "--units mm for files in millimetres" if units == "m" else "--units m?"
        _warn(
            f"--spacing is {ratio:.3g} times the median distance between neighbouring "
            f"detections ({nn_u:.4g} {units}): are the units right? ({hint})"
        )


def _positive(name, value, minimum=None):
    """Checks a number option: ``>= minimum`` where given, else positive and finite."""
    ok = value >= minimum if minimum is not None else (math.isfinite(value) and value > 0)
    if not ok:
        need = f"at least {minimum}" if minimum is not None else "positive"
        raise CLIError(f"{name} must be {need}, got {value:g}")


def _check_output(path: str, allowed) -> None:
    ext = Path(path).suffix.lower()
    if ext not in allowed:
        raise CLIError(
            f"unsupported output format {ext or '(none)'!r} for '{path}'; "
            f"use one of {', '.join(allowed)}"
        )
    parent = Path(path).parent
    if not parent.is_dir():
        raise CLIError(f"output folder '{parent}' does not exist")


def _format_summary(counts: dict[str, int], total: int) -> str:
    parts = [f"{n} {name}" for name, n in sorted(counts.items(), key=lambda kv: -kv[1])]
    return f"{total} frames: " + ", ".join(parts)


# --------------------------------------------------------------------------- label


def cmd_label(args) -> int:
    from dlojax.chunked import estimate_chunks, track_chunks
    from dlojax.spec import DLOSpec, FrameStatus, status_summary

    _positive("--markers", args.markers, minimum=2)
    for d in args.spacing:
        _positive("--spacing", d)
    if len(args.spacing) not in (1, args.markers - 1):
        raise CLIError(
            f"--spacing takes one arc length or one per gap ({args.markers - 1} for "
            f"{args.markers} markers), got {len(args.spacing)}"
        )
    _positive("--samples", args.samples, minimum=2)
    _positive("--chunk", args.chunk, minimum=1)
    _check_output(args.out, io.ESTIMATE_FORMATS)
    to_m = io.UNITS[args.units]

    rec = io.read_points(args.input, units=args.units)
    t = rec.n_frames
    gaps = np.asarray(args.spacing, dtype=np.float64) * to_m
    spec = DLOSpec(n_markers=args.markers, spacing=float(gaps[0]) if gaps.size == 1 else gaps)

    anchor = None
    if args.anchor is not None:
        anchor = np.asarray(args.anchor, dtype=np.float64) * to_m
        if not np.all(np.isfinite(anchor)):
            raise CLIError("--anchor must be three finite numbers")
    elif args.anchor_track is not None:
        track = io.read_anchor_track(args.anchor_track, t)

        def anchor(a, b):
            return np.asarray(track[a:b], dtype=np.float64) * to_m

    params = None
    if args.params is not None:
        params, spec = _load_params(args.params, spec)
        gaps = np.asarray(spec.gaps, np.float64)

    _check_scale(rec, float(gaps.mean()), args.units)
    estimate = _estimator()
    if args.tangent != DEFAULT_TANGENT:
        estimate = functools.partial(estimate, tangent=args.tangent)
    writer = io.open_estimate_writer(
        args.out, t, spec.n_markers, rec.n_rows, args.samples, rec.frames, args.units, rec.rate
    )
    from dlojax.diagnose import SpacingCheck
    from dlojax.progress import Progress

    counts: dict[str, int] = {}
    check = SpacingCheck(spec.n_markers, gaps)
    try:
        with Progress(t, "label", enabled=args.progress) as bar:
            if args.track:
                chunks = track_chunks(rec.chunk, t, spec, chunk=args.chunk, anchor=anchor,
                                      params=params, samples=args.samples,
                                      refine=not args.no_refine)
            else:
                chunks = estimate_chunks(
                    estimate, rec.chunk, t, spec, chunk=args.chunk, anchor=anchor,
                    params=params, samples=args.samples, refine=not args.no_refine,
                )
            for a, b, est in chunks:
                writer.write(est)
                # frames in doubt keep their chains: the gaps are judged on them too
                check.add(rec.chunk(a, b), est["order"],
                          est["ok"] | (est["status"] == FrameStatus.IN_DOUBT))
                for name, n in status_summary(est["status"]).items():
                    counts[name] = counts.get(name, 0) + n
                bar.update(b - a)
    except BaseException:
        writer.abort()
        raise
    writer.close()
    print(f"{args.out}: {_format_summary(counts, t)}")
    doubt = counts.get(FrameStatus.NAMES[FrameStatus.IN_DOUBT], 0)
    if doubt:
        _warn(f"{doubt} of {t} frames ({100 * doubt / max(t, 1):.1f} %) are in doubt (ok "
              "false, labels kept): a detection near the chain left out, a span longer than "
              "its arc, or another chain nearly as likely; their 'confidence' in the output "
              "says how sure each chain is")
    for line in check.messages():
        _warn(line)
    return 0


# --------------------------------------------------------------------------- simulate


def cmd_simulate(args) -> int:
    from dlojax.synthetic import make_recording

    _positive("--frames", args.frames, minimum=1)
    _positive("--markers", args.markers, minimum=2)
    _positive("--length", args.length)
    if not 0 <= args.hidden < 1:
        raise CLIError(f"--hidden must be a fraction in [0, 1), got {args.hidden:g}")
    if args.outliers < 0 or args.noise_mm < 0:
        raise CLIError("--outliers and --noise-mm must not be negative")
    _check_output(args.out, io.POINT_FORMATS)
    truth_path = args.truth or str(Path(args.out).with_suffix("")) + "_truth.npz"
    _check_output(truth_path, (".npz",))
    to_m = io.UNITS[args.units]
    rec = make_recording(
        seed=args.seed, n_frames=args.frames, n_markers=args.markers, length=args.length * to_m,
        motion=args.motion, noise_std=args.noise_mm * 1e-3, hide_fraction=args.hidden,
        n_outliers=args.outliers,
    )
    io.write_points(args.out, rec.points, units=args.units, rate=args.rate)
    rec.save_truth(truth_path, units=args.units)
    # The robot flange that holds the cable is known in every frame: hand it on, since
    # it is what tells slot 0 from slot N-1.
    anchor_path = str(Path(args.out).with_suffix("")) + "_anchor.npy"
    np.save(anchor_path, np.asarray(rec.anchor) / to_m)
    spacing = args.length / (args.markers - 1)
    print(
        f"wrote {args.out} ({args.frames} frames, up to {rec.points.shape[1]} detections each), "
        f"its ground truth {truth_path} and the anchor track {anchor_path}\n"
        f"label it with: {PROG} label {args.out} --markers {args.markers} "
        f"--spacing {spacing:.6g}" + (" --units mm" if args.units == "mm" else "")
        + f" --anchor-track {anchor_path} --out estimate.npz"
    )
    return 0


# --------------------------------------------------------------------------- evaluate


def cmd_evaluate(args) -> int:
    from dlojax.report import evaluate_files, markdown_table

    rows = evaluate_files(args.pred, args.truth, units=args.units)
    print(markdown_table([{"estimate": Path(args.pred).name, **rows}]))
    return 0


# --------------------------------------------------------------------------- demo


def cmd_demo(args) -> int:
    from dlojax import demo

    return int(demo.run(out=args.out, frames=args.frames, seed=args.seed) or 0)


# --------------------------------------------------------------------------- parser


_LABEL_EXAMPLE = f"""\
examples:
  {PROG} label recording.npz --markers 16 --spacing 0.0667 --out estimate.npz
  {PROG} label take1.c3d --markers 8 --spacing 142.9 --units mm --anchor 0 0 1000 \\
      --out take1_labelled.c3d
  {PROG} label detections.csv --markers 16 --spacing 0.0667 --chunk 2048 --out shape.csv

input: .npz with points (T, M, 3) (NaN rows where nothing was seen), .npy of the same,
CSV with a header and one detection a row (columns frame,x,y,z), or C3D.
output: .npz (order, labels, markers, curve, score, ok, status, frame, units),
CSV (frame,slot,x,y,z,observed) or C3D (points slot_00, slot_01, ... in mm).
Frames that cannot be labelled are kept, flagged ok=False, and counted at the end."""

_SIM_EXAMPLE = f"""\
example:
  {PROG} simulate --frames 500 --markers 16 --hidden 0.1 --outliers 1 --out recording.npz
  # writes recording.npz (points) and recording_truth.npz (markers, curve, labels, ...)"""

_EVAL_EXAMPLE = f"""\
example:
  {PROG} simulate --out rec.npz && {PROG} label rec.npz --markers 16 --spacing 0.0667 \\
      --out est.npz && {PROG} evaluate est.npz rec_truth.npz"""

_FIT_EXAMPLE = """example:
  dlojax simulate --frames 2000 --markers 16 --out rec.npz   # also writes rec_truth.npz
  dlojax fit rec.npz --truth rec_truth.npz --markers 16 --spacing 0.0667 --out params.npz
  dlojax label rec.npz --markers 16 --spacing 0.0667 --params params.npz --out est.npz
"""

_DEMO_EXAMPLE = f"""\
example:
  {PROG} demo                 # prints a table, writes dlojax_demo.png if matplotlib is there
  {PROG} demo --out demo.png --frames 100"""


def build_parser() -> argparse.ArgumentParser:
    kw = dict(formatter_class=argparse.RawDescriptionHelpFormatter)
    p = _Parser(
        prog=PROG,
        description="Shape of a cable from unordered optical-tracker markers (PCLG).",
        epilog=f"example:\n  {PROG} demo\n  {PROG} label --help\n\n"
        "Compiled code is kept between runs in $XDG_CACHE_HOME/dlojax/jit (~/.cache/dlojax/jit);\n"
        f"{CACHE_ENV}=DIR puts it elsewhere, {CACHE_ENV}=off turns it off.",
        **kw,
    )
    sub = p.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)
    sub.required = True

    lab = sub.add_parser(
        "label", help="label markers and reconstruct the cable in every frame of a recording",
        description="Labels the markers of every frame, fills in hidden ones and samples the "
        "centerline.", epilog=_LABEL_EXAMPLE, **kw,
    )
    lab.add_argument("input", help="recording: .npz, .npy, .csv or .c3d")
    lab.add_argument("--markers", type=int, required=True, metavar="N",
                     help="markers on the cable")
    lab.add_argument("--spacing", type=float, nargs="+", required=True, metavar="D",
                     help="arc length between neighbouring markers (in --units); one value, "
                     "or one per gap (N-1 values) for uneven spacing")
    anc = lab.add_mutually_exclusive_group()
    anc.add_argument("--anchor", type=float, nargs=3, metavar=("X", "Y", "Z"),
                     help="fixed end of the cable (slot 0 is the end nearest it)")
    anc.add_argument("--anchor-track", metavar="A.npy",
                     help=".npy of shape (T, 3): the anchor in every frame")
    lab.add_argument("--samples", type=int, default=128, metavar="S",
                     help="centerline samples (128)")
    lab.add_argument("--no-refine", action="store_true",
                     help="skip the refinement under length and bending (faster)")
    lab.add_argument("--tangent", choices=TANGENTS, default=DEFAULT_TANGENT,
                     help=f"tangent rule of the labeling walk ({DEFAULT_TANGENT}: the "
                     "curvature continues or changes at each marker, whichever fits; "
                     "'circle' only the first, at about half the labeling time, for smooth "
                     "cables)")
    lab.add_argument("--track", action="store_true",
                     help="label by tracking the markers from frame to frame (frames "
                     "labelled afresh where tracking doubts), the state carried from chunk "
                     "to chunk")
    lab.add_argument("--chunk", type=int, default=4096, metavar="K",
                     help="frames processed at a time; bounds the memory (4096)")
    lab.add_argument("--units", choices=sorted(io.UNITS), default="m",
                     help="unit of the spacing, the anchor, npz/npy/CSV input and the npz/CSV "
                     "output (m); C3D files declare their own unit")
    lab.add_argument("--params", metavar="P.npz", help="estimator parameters from a fit")
    lab.add_argument("--out", required=True, help="output: .npz, .csv or .c3d")
    prog = lab.add_mutually_exclusive_group()
    prog.add_argument("--progress", dest="progress", action="store_true", default=None,
                      help="always show the progress bar (default: only on a terminal)")
    prog.add_argument("--no-progress", dest="progress", action="store_false",
                      help="never show it")
    lab.set_defaults(func=cmd_label)

    sim = sub.add_parser(
        "simulate", help="write a synthetic recording and its ground truth",
        description="Simulates a cable seen by a noisy optical tracker (hidden markers, "
        "spurious reflections, shuffled rows) and writes the detections and the truth.",
        epilog=_SIM_EXAMPLE, **kw,
    )
    sim.add_argument("--out", required=True, help="recording: .npz, .npy, .csv or .c3d")
    sim.add_argument("--truth", help="ground truth .npz (default: OUT's name + _truth.npz)")
    sim.add_argument("--frames", type=int, default=200, help="T (200)")
    sim.add_argument("--markers", type=int, default=16, help="N (16)")
    sim.add_argument("--length", type=float, default=1.0, help="cable length in --units (1 m)")
    sim.add_argument("--motion", choices=("moving", "dynamic", "static"), default="moving",
                     help="moving: a bending arc carried by a smooth motion; dynamic: the "
                     "physical simulator (base sways, end flicked); static: one shape")
    sim.add_argument("--noise-mm", type=float, default=0.25, help="tracker noise, mm (0.25)")
    sim.add_argument("--hidden", type=float, default=0.1, help="fraction hidden (0.1)")
    sim.add_argument("--outliers", type=int, default=1, help="spurious detections (1)")
    sim.add_argument("--rate", type=float, default=100.0, help="frames per second (100)")
    sim.add_argument("--units", choices=sorted(io.UNITS), default="m")
    sim.add_argument("--seed", type=int, default=0)
    sim.set_defaults(func=cmd_simulate)

    ev = sub.add_parser(
        "evaluate", help="the paper's measures of an estimate against the ground truth",
        description="Prints label accuracy, the match score M (2 mm), total length error and "
        "cross-section error.", epilog=_EVAL_EXAMPLE, **kw,
    )
    ev.add_argument("pred", help="estimate written by dlojax label (.npz, .csv or .c3d)")
    ev.add_argument("truth", help="ground truth written by dlojax simulate (.npz)")
    ev.add_argument("--units", choices=sorted(io.UNITS), default="m",
                    help="unit of a CSV estimate (m)")
    ev.set_defaults(func=cmd_evaluate)

    fit = sub.add_parser(
        "fit", help="learn the labeling field's parameters from a recording",
        description="Fits the field's noise covariance and penalties by gradient descent: "
        "supervised where the recording carries its true order or labels, else hard EM.",
        epilog=_FIT_EXAMPLE, **kw,
    )
    fit_cli.add_fit_arguments(fit)
    fit.set_defaults(func=fit_cli.fit_main)

    de = sub.add_parser(
        "demo", help="the whole job on built-in synthetic data, beside the naive baseline",
        description="Simulates a moving cable with hidden markers and an outlier, estimates "
        "its shape and prints the paper's measures beside naive nearest-neighbour sorting.",
        epilog=_DEMO_EXAMPLE, **kw,
    )
    de.add_argument("--out", default="dlojax_demo.png", help="PNG to write (dlojax_demo.png)")
    de.add_argument("--frames", type=int, default=200, help="frames to simulate (200)")
    de.add_argument("--seed", type=int, default=0)
    de.set_defaults(func=cmd_demo)
    return p


def main(argv=None) -> int:
    """Runs the command line; returns the exit status (0 on success). Uses a compilation
    cache of its own where JAX has none (:func:`compile_cache_dir`)."""
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        _use_compile_cache()
        return args.func(args)
    except (CLIError, ValueError, OSError) as e:
        if os.environ.get("DLOJAX_DEBUG"):
            raise
        print(f"{PROG} {args.command}: error: {_one_line(e)}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print(f"\n{PROG}: interrupted", file=sys.stderr)
        return 130
    except Exception as e:
        if os.environ.get("DLOJAX_DEBUG"):
            raise
        print(
            f"{PROG} {args.command}: error: unexpected {type(e).__name__}: {_one_line(e)} "
            f"(set DLOJAX_DEBUG=1 for the traceback)",
            file=sys.stderr,
        )
        return 1


if __name__ == "__main__":
    sys.exit(main())
