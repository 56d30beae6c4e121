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
from dlojax.compile_cache import CACHE_ENV, compile_cache_dir, use_compile_cache

__all__ = ["main", "build_parser", "CLIError", "compile_cache_dir"]

PROG = "dlojax"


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

    params, fitted_for, meta = learn.load_fit(path)  # its errors name the file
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


def _sampled_frames(rec: io.Recording, max_frames: int = 200) -> list:
    """Up to ``max_frames`` frames spread through the recording, each as (frame index,
    its finite detections (K, 3) in metres): what the checks before labelling look at,
    read once."""
    t = rec.n_frames
    idx = np.unique(np.linspace(0, t - 1, min(t, max_frames)).astype(int))
    out = []
    for i in idx:
        p = rec.chunk(int(i), int(i) + 1)[0]
        out.append((int(i), p[np.all(np.isfinite(p), axis=-1)].astype(np.float64)))
    return out


def _median_neighbour_distance(frames) -> float:
    """Median distance from each detection to its nearest other detection, metres, over
    the :func:`_sampled_frames`; NaN if none."""
    d_all = []
    for _, p in frames:
        if len(p) < 2:
            continue
        d = np.linalg.norm(p[:, None] - p[None], axis=-1)
        np.fill_diagonal(d, np.inf)
        d_all.append(d.min(axis=1))
    return float(np.median(np.concatenate(d_all))) if d_all else float("nan")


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


EXIT_CHECK = 3
"""Exit status of a run whose output is written but whose checks say it is likely wrong
(most frames not labelled, a marker count or a clamped end the arguments contradict);
``--no-strict`` exits 0 all the same, ``--strict`` also on any warning."""

CHUNK = 512  # dlojax.chunked.DEFAULT_CHUNK, here so that --help does not import JAX


def _scale_fix(ratio: float, rec, units: str, spacing) -> str:
    """What would bring the spacing (``ratio`` times the detections' neighbour distance)
    and the recording to one scale: the recording's unit where it declares none, else
    the unit of the numbers given."""
    def off(u, k):
        return abs(math.log(ratio * k(u)))

    if rec.declared_units is None:  # the file's numbers read in the wrong unit?
        u = min(io.UNITS, key=lambda u: off(u, lambda v: rec.to_metres / io.UNITS[v]))
        if u != units and off(u, lambda v: rec.to_metres / io.UNITS[v]) < math.log(4):
            k = io.UNITS[units] / io.UNITS[u]
            return (f"if the recording is in {u}, give --units {u} and every number in {u} "
                    f"(--spacing {_fmt([v * k for v in spacing])})")
    u = min(io.UNITS, key=lambda u: off(u, lambda v: io.UNITS[v] / io.UNITS[units]))
    if u != units and off(u, lambda v: io.UNITS[v] / io.UNITS[units]) < math.log(4):
        return f"if the numbers given are in {u}, give --units {u}"
    return "check --spacing and --units"


def _check_scale(rec, frames, spacing_m: float, units: str,
                 spacing) -> tuple[str | None, str | None]:
    """(problem, warning) from the spacing against the detections' neighbour distances
    in the :func:`_sampled_frames` of ``rec``."""
    nn = _median_neighbour_distance(frames)
    if not math.isfinite(nn) or nn <= 0:
        return None, None
    ratio = spacing_m / nn
    # Neighbouring markers sit about one spacing apart (less on a bent cable, a multiple
    # across hidden ones): a factor of 4 is suspicious, of 8 (a cm read as mm) wrong.
    if 0.25 <= ratio <= 4:
        return None, None
    text = (f"--spacing is {ratio:.3g} times the median distance between neighbouring "
            f"detections ({nn / io.UNITS[units]:.4g} {units}): "
            f"{_scale_fix(ratio, rec, units, spacing)}")
    return (text, None) if not 1 / 8 <= ratio <= 8 else (None, text)


def _check_anchor(frames, anchor, length_m: float, spacing_m: float,
                  units: str) -> str | None:
    """A problem where the anchor's numbers look like another unit than the one they are
    read in (the clamp, next to slot 0, lies much nearer the detections read so), or lie
    farther from every detection than the cable is long (in most of the
    :func:`_sampled_frames`)."""
    seen = []
    for i, p in frames:
        a = np.asarray(anchor(i, i + 1)[0] if callable(anchor) else anchor, float)
        if len(p) and np.all(np.isfinite(a)):
            seen.append((a, p))
    if not seen:
        return None

    def nearest(k):
        """Median over the frames of the anchor's distance, its numbers scaled by k, to
        the nearest detection."""
        return float(np.median([np.linalg.norm(p - a * k, axis=-1).min() for a, p in seen]))

    d = nearest(1.0)
    shown = f"the anchor is {d / io.UNITS[units]:.4g} {units} from the nearest detection"
    for u in io.UNITS:
        k = io.UNITS[u] / io.UNITS[units]  # the anchor's numbers read in u instead
        # slot 0 is within a spacing or so of the clamp: read in u, the anchor would be
        # there, and it is not as given
        if u != units and d > 0.5 * spacing_m and nearest(k) < min(d / 4, spacing_m):
            return (f"{shown} in most frames, {nearest(k) / io.UNITS[units]:.3g} {units} if its "
                    f"numbers are in {u}: every number given is read in {units} (--units), "
                    f"so give the anchor in {units}")
    if d <= max(length_m, 1e-9):
        return None
    return (f"{shown} in most frames, farther than the cable is long "
            f"({length_m / io.UNITS[units]:.4g} {units}): is it in the unit and frame of "
            "the recording?")


def _columns(text):
    if text is None:
        return None
    names = [c.strip() for c in text.split(",")]
    if len(names) != 4 or not all(names):
        raise CLIError(f"--columns takes four names, FRAME,X,Y,Z, got {text!r}")
    return names


def _numbers_unit(args, rec) -> tuple[str, bool]:
    """The unit of the numbers given (spacing, anchor, outputs) and whether it was said:
    --units, else the unit the file declares, else metres (not said)."""
    if args.units is not None:
        return args.units, True
    if rec.declared_units is not None:
        return rec.declared_units, True
    return "m", False


def cmd_label(args) -> int:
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
    if args.rate is not None:
        _positive("--rate", args.rate)
    if args.density is not None:
        _positive("--density", args.density)
    if not all(math.isfinite(g) for g in args.gravity):
        raise CLIError("--gravity must be three finite numbers (m/s^2)")
    _check_output(args.out, io.ESTIMATE_FORMATS)
    columns = _columns(args.columns)
    if not args.frame_id.strip():
        raise CLIError("--frame-id must name a frame (e.g. world)")

    rec = io.read_points(args.input, units=args.units, columns=columns, topic=args.topic)
    units, said = _numbers_unit(args, rec)
    to_m = io.UNITS[units]
    t = rec.n_frames
    gaps = np.asarray(args.spacing, dtype=np.float64) * to_m
    show = _show_progress(args)
    if show:  # the first line on a terminal, before JAX is imported
        where = "" if args.anchor is None and args.anchor_track is None else ", anchored"
        topic = "" if rec.topic is None else f" ({rec.topic})"
        print(f"{PROG} label: {args.input}{topic}: {t} frames, up to {rec.n_rows} detections a "
              f"frame; {args.markers} markers {_fmt(args.spacing)} {units} apart{where}",
              file=sys.stderr, flush=True)

    problems, warnings = [], []
    if not said and float(gaps.max()) > 2.0:
        problems.append(f"--spacing {_fmt(args.spacing)} read in metres puts the markers "
                        "over 2 m apart: give --units mm if the numbers are in millimetres "
                        "(or --units m to keep metres)")

    anchor = None
    if args.anchor is not None:
        anchor = np.asarray(args.anchor, dtype=np.float64) * to_m
        if not np.all(np.isfinite(anchor)):
            raise CLIError("--anchor must be three finite numbers")
    elif args.anchor_track is not None:
        track = io.read_anchor_track(args.anchor_track, t)

        def anchor(a, b):
            return np.asarray(track[a:b], dtype=np.float64) * to_m

    from dlojax.spec import DLOSpec

    spec = DLOSpec(n_markers=args.markers, spacing=float(gaps[0]) if gaps.size == 1 else gaps)
    params = None
    if args.params is not None:
        params, spec = _load_params(args.params, spec)
        gaps = np.asarray(spec.gaps, np.float64)

    frames = _sampled_frames(rec)
    problem, warning = _check_scale(rec, frames, float(gaps.mean()), units, args.spacing)
    problems += [problem] if problem else []
    warnings += [warning] if warning else []
    if anchor is not None:
        length = float(np.broadcast_to(gaps, (spec.n_markers - 1,)).sum())
        problem = _check_anchor(frames, anchor, length, float(gaps.mean()), units)
        problems += [problem] if problem else []
    if problems and args.strict is not False:
        raise CLIError(problems[0] + " (--no-strict to label all the same)")
    for line in problems + warnings:
        _warn(line)

    rate = args.rate if args.rate is not None else rec.rate
    if rate is None and Path(args.out).suffix.lower() == ".c3d":
        warnings.append("the input has no frame rate: the C3D file says 100 Hz (give --rate)")
        _warn(warnings[-1])
    if rate is None and rec.stamps is None and Path(args.out).suffix.lower() in io.BAG_FORMATS:
        warnings.append("the input has no stamps or frame rate: the bag stamps its frames "
                        "from 0 s at 100 Hz (give --rate)")
        _warn(warnings[-1])
    counts, findings = _label_run(args, rec, spec, params, anchor, units, rate, show)
    print(f"{args.out}: {_format_summary(counts, t)}")

    from dlojax.spec import FrameStatus

    failed = t - counts.get("ok", 0) - counts.get(FrameStatus.NAMES[FrameStatus.IN_DOUBT], 0)
    serious = [f for f, grave in findings if grave]
    if failed > t / 2:
        serious.insert(0, f"{failed} of {t} frames could not be labelled: "
                       + _failure_fix(problems + warnings + serious))
    doubt = counts.get(FrameStatus.NAMES[FrameStatus.IN_DOUBT], 0)
    if doubt:
        _warn(f"{doubt} of {t} frames ({100 * doubt / max(t, 1):.1f} %) are in doubt (ok "
              "false, labels kept): a detection near the chain left out, a span longer than "
              "its arc, or another chain nearly as likely; their 'confidence' in the output "
              "says how sure each chain is")
    mild = [f for f, grave in findings if not grave]
    for line in mild:
        _warn(line)
    for line in serious:
        print(f"{PROG} label: {line}", file=sys.stderr)
    if args.strict is False:
        return 0
    if serious or (args.strict and (problems or warnings or mild)):
        return EXIT_CHECK
    return 0


def _fmt(values) -> str:
    return " ".join(f"{v:g}" for v in values) if len(values) < 4 else f"{values[0]:g}..."


def _failure_fix(said: list[str]) -> str:
    """The likeliest fix for a run whose frames mostly failed, from what the checks said."""
    for line in said:
        if "--units" in line or "--markers" in line or "--spacing" in line:
            return line[line.rfind(":") + 1:].strip() if ":" in line else line
    return ("check --markers, --spacing and --units against the recording (`dlojax fit` "
            "reads the spacing off it)")


def _show_progress(args) -> bool:
    if args.progress is not None:
        return bool(args.progress)
    return sys.stderr.isatty()


def _run_key(args) -> str:
    """What a run is: its input and every option that changes the output, with the
    files' sizes and times, so that --resume never continues a different run."""
    import hashlib
    import json

    def stat(path):
        if path is None:
            return None
        st = Path(path).stat()
        return [str(Path(path).resolve()), st.st_size, st.st_mtime_ns]

    what = {k: v for k, v in sorted(vars(args).items())
            if k not in ("func", "progress", "resume", "strict", "out")}
    what["files"] = [stat(args.input), stat(args.anchor_track), stat(args.params)]
    return hashlib.sha256(json.dumps(what, default=str).encode()).hexdigest()[:32]


def _weigh(curve, clamp, density, gravity, keys) -> dict:
    """``keys`` of :class:`dlojax.load.Weight` for a chunk's curves (K, S, 3) metres: the
    centre of mass, and with a density (kg/m) the weight's force and its moment about
    the clamp (the anchor (3,) or (K, 3) where given, else each curve's slot-0 end)."""
    from dlojax.load import weight

    w = weight(curve, 1.0 if density is None else density, gravity=gravity, clamp=clamp)
    return {k: np.asarray(getattr(w, k)) for k in keys}


def _label_run(args, rec, spec, params, anchor, units, rate, show):
    """Labels the recording chunk by chunk into the output; returns the status counts and
    the checks' findings as (line, grave) pairs."""
    from dlojax.chunked import bucket_rows, estimate_chunks, track_chunks
    from dlojax.compile_cache import compile_cache_dir
    from dlojax.diagnose import SlotJumpCheck, FixedEndCheck, MarkerCountCheck, SpacingCheck
    from dlojax.labeling import LabelOptions
    from dlojax.progress import Progress
    from dlojax.spec import FrameStatus, status_summary
    from dlojax.tracking import TrackOptions

    label_options = LabelOptions(tangent=args.tangent)
    estimate = functools.partial(_estimator(), options=label_options)
    t = rec.n_frames
    vectors = io.WEIGHT_KEYS if args.density is not None else ("centre_of_mass",)
    writer = io.open_estimate_writer(
        args.out, t, spec.n_markers, rec.n_rows, args.samples, rec.frames, units, rate,
        run_key=None if Path(args.out).suffix.lower() == ".c3d" else _run_key(args),
        stamps=rec.stamps, frame_id=args.frame_id,
        resume=args.resume, vectors=vectors,
    )
    start = writer.pos
    gaps = np.asarray(spec.gaps, np.float64)
    counts: dict[str, int] = {}
    spacing = SpacingCheck(spec.n_markers, gaps)
    count = MarkerCountCheck(gaps)
    fixed = FixedEndCheck(gaps) if anchor is None else None
    swaps = SlotJumpCheck() if anchor is None else None

    def judge(a, b, est):
        """Folds frames a..b-1 into the counts and the checks."""
        pts = rec.chunk(a, b)
        # frames in doubt keep their chains: the gaps are judged on them too
        kept = est["ok"] | (est["status"] == FrameStatus.IN_DOUBT)
        spacing.add(pts, est["order"], kept)
        count.add(pts, est["order"], est["labels"], est["ok"])
        if fixed is not None:
            fixed.add(pts, est["order"], est["ok"])
            swaps.add(pts, est["order"], kept)
        for name, n in status_summary(est["status"]).items():
            counts[name] = counts.get(name, 0) + n
        return pts

    if start:  # what the interrupted run finished: judged again, not labelled again
        if show:
            print(f"{PROG} label: resuming '{args.out}' after frame {start} of {t}",
                  file=sys.stderr, flush=True)
        for a in range(0, start, args.chunk):
            b = min(a + args.chunk, start)
            judge(a, b, writer.read_back(a, b))
    cache = compile_cache_dir()
    waiting = (f"compiling for {bucket_rows(rec.n_rows)} rows x {args.chunk} frames "
               f"(once per shape{'; kept for later runs' if cache else ''})")
    try:
        with Progress(t, "label", enabled=show, waiting=waiting) as bar:
            bar.done = start  # counted done, not timed: the rate is of this run's frames
            if args.track:
                saved = writer.resumed_state()
                state = None
                if saved is not None:
                    from dlojax.tracking import TrackState

                    state = TrackState(**saved)
                chunks = track_chunks(rec.chunk, t, spec, chunk=args.chunk, anchor=anchor,
                                      params=params, samples=args.samples,
                                      refine=not args.no_refine, start=start, state=state,
                                      options=TrackOptions(labeling=label_options))
            else:
                chunks = estimate_chunks(
                    estimate, rec.chunk, t, spec, chunk=args.chunk, anchor=anchor,
                    params=params, samples=args.samples, refine=not args.no_refine,
                    start=start,
                )
            for a, b, est in chunks:
                pts = judge(a, b, est)
                est.update(_weigh(est["curve"], anchor(a, b) if callable(anchor) else anchor,
                                  args.density, args.gravity, vectors))
                writer.write(est, points=pts,
                             lines=None if rec.lines is None else rec.lines[a:b])
                tracked = est.get("track_state")
                writer.commit(None if tracked is None else tracked._asdict())
                bar.update(b - a)
    except KeyboardInterrupt:
        writer.keep()
        if writer.run_key is not None and writer.pos:
            print(f"\n{PROG} label: interrupted after {writer.pos} of {t} frames; run the "
                  "same command with --resume to go on from there", file=sys.stderr)
        raise
    except BaseException:
        writer.abort()
        raise
    writer.close()
    findings = [(line, False) for line in spacing.messages()]
    line = count.message(spec.n_markers)
    if line:
        findings.append((line, True))
    if fixed is not None:
        line = fixed.message(io.UNITS[units], units) or swaps.message(args.track)
        if line:
            findings.append((line, True))
    return counts, findings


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
    if Path(args.out).suffix.lower() == ".csv":
        _rows_as_in_csv(truth_path, np.asarray(rec.points))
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


def _rows_as_in_csv(truth_path, points) -> None:
    """Renumbers the truth's rows as a CSV of ``points`` (T, M, 3) holds them: a CSV keeps
    no empty rows, so a frame's detections after one move up."""
    with np.load(truth_path, allow_pickle=False) as z:
        truth = {k: z[k] for k in z.files}
    seen = ~np.all(np.isnan(points), axis=-1)  # as io.write_points keeps them
    new = np.where(seen, np.cumsum(seen, axis=1) - 1, -1)  # (T, M): row -> CSV row
    t = np.arange(points.shape[0])[:, None]
    labels = np.full_like(truth["labels"], -1)
    labels[np.broadcast_to(t, seen.shape)[seen], new[seen]] = truth["labels"][seen]
    order = truth["order"]
    truth["labels"] = labels
    truth["order"] = np.where(order >= 0, np.take_along_axis(new, np.clip(order, 0, None), 1),
                              -1).astype(order.dtype)
    np.savez(truth_path, **truth)


# --------------------------------------------------------------------------- evaluate


def cmd_evaluate(args) -> int:
    from dlojax.report import evaluate_files, markdown_table

    rows = evaluate_files(args.pred, args.truth, units=args.units)
    notes = rows.pop("notes")
    print(markdown_table([{"estimate": Path(args.pred).name, **rows}]))
    for line in notes:
        print(f"note: {line}")
    return 0


# --------------------------------------------------------------------------- plot, animate


def _drawing(args):
    """The plotting module, the estimate, its truth and detections for ``plot`` and
    ``animate``: (plotting, estimate, truth, points, units)."""
    try:
        from dlojax import plotting
    except ImportError as e:
        raise CLIError(f"{e}") from None
    est = io.read_estimate(args.estimate)
    units = str(est.get("units", "m"))
    t = len(est.get("markers", ()))
    truth = None if args.truth is None else io.read_estimate(args.truth)
    if truth is not None and len(truth.get("markers", ())) != t:
        raise CLIError(f"'{args.truth}' has {len(truth.get('markers', ()))} frames, "
                       f"'{args.estimate}' {t}")
    points = None
    if args.points is not None:
        rec = io.read_points(args.points, units=units)
        if rec.n_frames != t:
            raise CLIError(f"'{args.points}' has {rec.n_frames} frames, '{args.estimate}' {t}")
        points = rec.chunk(0, t)
    return plotting, est, truth, points, units


def cmd_plot(args) -> int:
    _check_output(args.out, (".png", ".pdf", ".svg"))
    plotting, est, truth, points, units = _drawing(args)
    numbers = np.asarray(est.get("frame", np.arange(len(est["markers"]))))
    k = numbers[0] if args.frame is None else args.frame
    where = np.flatnonzero(numbers == k)
    if not where.size:
        raise CLIError(f"--frame {k} is not in '{args.estimate}' (frames {numbers[0]} to "
                       f"{numbers[-1]})")
    fig = plotting.plot_frame(est, int(where[0]), truth, points, units)
    fig.savefig(args.out)
    print(f"wrote {args.out} (frame {k})")
    return 0


def cmd_animate(args) -> int:
    _check_output(args.out, (".gif", ".mp4"))
    _positive("--every", args.every, minimum=1)
    _positive("--fps", args.fps)
    plotting, est, truth, points, units = _drawing(args)
    from dlojax.progress import Progress

    total = -(-len(est["markers"]) // args.every)
    with Progress(total, "animate", enabled=_show_progress(args)) as bar:
        n = plotting.animate(est, args.out, truth, points, units, every=args.every,
                             fps=args.fps, progress=lambda done: bar.update(done - bar.done))
    print(f"wrote {args.out} ({n} frames at {args.fps:g} fps)")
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
CSV (one detection a row: frame,x,y,z; or one row a frame: Frame,X1,Y1,Z1,X2,...;
delimiter sniffed; --columns for other names), C3D, or a ROS bag (.bag, .db3, .mcap or
a ROS 2 bag folder: PoseArray, MarkerArray or PointCloud2 messages, --topic to choose).
output: .npz (order, labels, markers, curve, score, ok, status, confidence,
centre_of_mass, frame, units, rate; force, moment with --density; stamp from a bag),
CSV (frame,slot,state,row,line,raw_x_U,raw_y_U,raw_z_U,x_U,y_U,z_U,ok,confidence,score,
status,com_x_U,com_y_U,com_z_U[,force_x_N,...,moment_x_Nm,...][,stamp_ns]: every
detection, labelled or rejected, beside the refined slots) or C3D (points slot_00, ...
in mm; analog channels status, ok, confidence, score).
ROS bag out (.bag ROS 1, .db3/.mcap ROS 2): a nav_msgs/Path of the centerline on
/dlojax/curve and a PoseArray of the markers on /dlojax/markers a frame (--frame-id).
Frames that cannot be labelled are kept, flagged ok=False, and counted at the end.

exit status: 0 done; 1 bad input (nothing written); 2 bad arguments; 3 written, but the
checks say the labels are likely wrong (most frames failed, more markers than --markers,
a clamped end and no --anchor): the line printed names the fix. --no-strict: 0 all the
same; --strict: 3 on any warning too."""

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
  dlojax fit take.csv --markers 12 --spacing 80 --units mm --out params.npz   # hard EM
  dlojax label rec.npz --markers 16 --spacing 0.0667 --params params.npz --out est.npz
"""

_PLOT_EXAMPLE = f"""\
examples:
  {PROG} plot est.npz --frame 40 --truth rec_truth.npz --points rec.npz --out frame40.png
  {PROG} animate est.npz --every 2 --fps 25 --out take.gif   # .mp4 where ffmpeg is there

Drawn: the centerline, markers (hidden ones, filled in by the estimate, hollow), the
detections no slot took (strays, crosses; from --points, or a labelled CSV's own), the
centre of mass, and the true cable from --truth. Needs matplotlib: pip install
"dlojax[plot]"."""

_DEMO_EXAMPLE = f"""\
example:
  {PROG} demo                 # prints a table, writes dlojax_demo.png if matplotlib is there
  {PROG} demo --out demo.png --frames 100"""


def _progress_options(parser) -> None:
    prog = parser.add_mutually_exclusive_group()
    prog.add_argument("--progress", dest="progress", action="store_true", default=None,
                      help="always show the progress bar (default: only on a terminal)")
    prog.add_argument("--no-progress", dest="progress", action="store_false",
                      help="never show it")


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
    lab.add_argument("input", help="recording: .npz, .npy, .csv, .c3d or a ROS bag (.bag, "
                     ".db3, .mcap, a ROS 2 bag folder)")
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
    lab.add_argument("--chunk", type=int, default=CHUNK, metavar="K",
                     help=f"frames processed at a time, the shape compiled for (every "
                     f"recording is padded to whole chunks, so that one compiled program "
                     f"serves them all); bounds the memory ({CHUNK})")
    lab.add_argument("--units", choices=sorted(io.UNITS), default=None,
                     help="unit of the numbers given (spacing, anchor, anchor track), of a "
                     "recording that declares none, and of the npz/CSV output; default: the "
                     "unit the recording declares (C3D, x_mm CSV columns, an npz's units), "
                     "else m")
    lab.add_argument("--columns", metavar="FRAME,X,Y,Z",
                     help="CSV input: the names of the frame and x, y, z columns where they "
                     "are named otherwise (e.g. time,px,py,pz)")
    lab.add_argument("--topic", metavar="TOPIC",
                     help="ROS bag input: the topic of detections (PoseArray, MarkerArray or "
                     "PointCloud2); needed where the bag has more than one")
    lab.add_argument("--frame-id", default="world", metavar="FRAME",
                     help="ROS bag output: the frame_id of its messages (world)")
    lab.add_argument("--rate", type=float, metavar="HZ",
                     help="frames per second for the output (default: the input's, where "
                     "it has one)")
    strict = lab.add_mutually_exclusive_group()
    strict.add_argument("--strict", dest="strict", action="store_true", default=None,
                        help=f"exit {EXIT_CHECK} on any warning too")
    strict.add_argument("--no-strict", dest="strict", action="store_false",
                        help="label and exit 0 whatever the checks say (they are still "
                        "printed)")
    lab.add_argument("--params", metavar="P.npz", help="estimator parameters from a fit")
    lab.add_argument("--density", type=float, metavar="KG/M",
                     help="the cable's mass per metre, kg/m whatever --units: the output "
                     "then carries the force (N) and moment (N m) of its weight about the "
                     "clamp (the anchor where given, else slot 0's end) beside the centre of "
                     "mass it always carries")
    lab.add_argument("--gravity", type=float, nargs=3, default=(0.0, 0.0, -9.81),
                     metavar=("GX", "GY", "GZ"),
                     help="gravity in the recording's axes, m/s^2 (0 0 -9.81: z up; "
                     "0 -9.81 0 for a y-up tracker)")
    lab.add_argument("--out", required=True,
                     help="output: .npz, .csv, .c3d or a ROS bag (.bag, .db3, .mcap)")
    lab.add_argument("--resume", action="store_true",
                     help="go on from the last finished chunk of an interrupted run of the "
                     "same command (npz or CSV output): the output is the same as an "
                     "uninterrupted run's")
    _progress_options(lab)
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
    ev.add_argument("--units", choices=sorted(io.UNITS), default=None,
                    help="unit of an estimate that declares none (an older CSV); files "
                    "written by dlojax declare theirs")
    ev.set_defaults(func=cmd_evaluate)

    fit = sub.add_parser(
        "fit", help="learn the labeling field's parameters from a recording",
        description="Fits the field's noise covariance and penalties by gradient descent: "
        "supervised where the recording carries its true order or labels, else hard EM.",
        epilog=_FIT_EXAMPLE, **kw,
    )
    fit_cli.add_fit_arguments(fit)
    fit.set_defaults(func=fit_cli.fit_main)

    for name, text in (("plot", "draw one frame of an estimate in 3D (PNG, PDF, SVG)"),
                       ("animate", "animate an estimate's frames (GIF, or mp4 with ffmpeg)")):
        pl = sub.add_parser(name, help=text, description=text[0].upper() + text[1:] + ".",
                            epilog=_PLOT_EXAMPLE, **kw)
        pl.add_argument("estimate", help="estimate written by dlojax label (.npz, .csv, .c3d)")
        pl.add_argument("--truth", metavar="TRUTH.npz",
                        help="ground truth (dlojax simulate's _truth.npz): its cable in grey")
        pl.add_argument("--points", metavar="REC",
                        help="the recording labelled: its detections, strays marked")
        if name == "plot":
            pl.add_argument("--frame", type=int, metavar="K",
                            help="the frame numbered K (default: the first)")
            pl.add_argument("--out", required=True, help="figure: .png, .pdf or .svg")
            pl.set_defaults(func=cmd_plot)
            continue
        pl.add_argument("--every", type=int, default=1, metavar="N",
                        help="every N-th frame (1)")
        pl.add_argument("--fps", type=float, default=10.0, metavar="F",
                        help="frames per second (10)")
        pl.add_argument("--out", required=True, help="animation: .gif or .mp4 (needs ffmpeg)")
        _progress_options(pl)
        pl.set_defaults(func=cmd_animate)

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
        if args.command not in ("plot", "animate"):  # drawing compiles nothing
            use_compile_cache()
            from dlojax.sharding import use_cpu_cores  # (imports JAX: not for --help)

            use_cpu_cores()  # one CPU device a core, the batches sharded over them
        return args.func(args)
    except (CLIError, ValueError, OSError) as e:
        if os.environ.get("DLOJAX_DEBUG"):
            raise
        print(f"{PROG} {args.command}: error: {_one_line(e)}", file=sys.stderr)
        for line in getattr(e, "details", ()):  # e.g. a bag's topics, one a line
            print(f"  {line}", file=sys.stderr)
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
