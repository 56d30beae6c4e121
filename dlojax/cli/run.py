"""One recording through ``dlojax label``: read and checked (:func:`prepare`), labelled
chunk by chunk into its output (:func:`label_recording`), its summary said
(:func:`report`)."""

from __future__ import annotations

import functools
import sys
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np

from dlojax import io
from dlojax.cli.checks import check_anchor, check_scale, failure_fix, numbers_unit, sampled_frames
from dlojax.cli.common import (EXIT_CHECK, PROG, CLIError, estimator, fmt, format_summary,
                               load_params, warn)


class Job(NamedTuple):
    """One recording to label: its path, its output's and its anchor track's (or None)."""

    input: str
    out: str
    anchor_track: str | None


class Prepared(NamedTuple):
    """A recording read and checked: what labelling it needs, and what the checks said."""

    rec: Any  # io.Recording, or None where it is read again when its turn comes
    n_frames: int
    units: str
    spec: Any
    params: Any
    anchor: Any  # None, (3,) metres, or a function (a, b) -> (b - a, 3)
    rate: float | None
    problems: list
    warnings: list


def read(args, path: str) -> io.Recording:
    return io.read_points(path, units=args.units, columns=args.columns, topic=args.topic)


def prepare(args, job: Job, quiet: bool = False, tell=warn) -> Prepared:
    """Reads ``job``'s recording and checks the arguments against it (scale, anchor, rate);
    raises :class:`CLIError` on a problem unless ``--no-strict``, else ``tell`` s it."""
    rec = read(args, job.input)
    units, said = numbers_unit(args, rec)
    to_m = io.UNITS[units]
    t = rec.n_frames
    gaps = np.asarray(args.spacing, dtype=np.float64) * to_m
    problems, warnings = [], []
    if not said and float(gaps.max()) > 2.0:
        problems.append(f"--spacing {fmt(args.spacing)} read in metres puts the markers "
                        "over 2 m apart: give --units mm if the numbers are in millimetres "
                        "(or --units m to keep metres)")
    anchor = None
    if args.anchor is not None:
        anchor = np.asarray(args.anchor, dtype=np.float64) * to_m
        if not np.all(np.isfinite(anchor)):
            raise CLIError("--anchor must be three finite numbers")
    elif job.anchor_track is not None:
        track = io.read_anchor_track(job.anchor_track, t)

        def anchor(a, b):
            return np.asarray(track[a:b], dtype=np.float64) * to_m

    from dlojax.spec import DLOSpec

    spec = DLOSpec(n_markers=args.markers, spacing=float(gaps[0]) if gaps.size == 1 else gaps)
    params = None
    if args.params is not None:
        params, spec = load_params(args.params, spec, quiet=quiet)
        gaps = np.asarray(spec.gaps, np.float64)
    frames = sampled_frames(rec)
    problem, warning = check_scale(rec, frames, float(gaps.mean()), units, args.spacing)
    problems += [problem] if problem else []
    warnings += [warning] if warning else []
    if anchor is not None:
        length = float(np.broadcast_to(gaps, (spec.n_markers - 1,)).sum())
        problem = check_anchor(frames, anchor, length, float(gaps.mean()), units)
        problems += [problem] if problem else []
    if problems and args.strict is not False:
        raise CLIError(problems[0] + " (--no-strict to label all the same)")
    rate = args.rate if args.rate is not None else rec.rate
    if rate is None and Path(job.out).suffix.lower() == ".c3d":
        warnings.append("the input has no frame rate: the C3D file says 100 Hz (give --rate)")
    if rate is None and rec.stamps is None and Path(job.out).suffix.lower() in io.BAG_FORMATS:
        warnings.append("the input has no stamps or frame rate: the bag stamps its frames "
                        "from 0 s at 100 Hz (give --rate)")
    for line in problems + warnings:
        tell(line)
    return Prepared(rec, t, units, spec, params, anchor, rate, problems, warnings)


def run_key(args, job: Job) -> str:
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
            if k not in ("func", "progress", "resume", "strict", "out", "out_dir", "inputs",
                         "anchor_track", "coordinator", "num_processes", "process_id")}
    what["files"] = [stat(job.input), stat(job.anchor_track), stat(args.params)]
    return hashlib.sha256(json.dumps(what, default=str).encode()).hexdigest()[:32]


def _weigh(curve, clamp, density, gravity, keys) -> dict:
    """``keys`` of :class:`dlojax.load.Weight` for a chunk's curves (K, S, 3) metres: the
    centre of mass, and with a density (kg/m) the weight's force and its moment about
    the clamp (the anchor (3,) or (K, 3) where given, else each curve's slot-0 end)."""
    from dlojax.load import weight

    w = weight(curve, 1.0 if density is None else density, gravity=gravity, clamp=clamp)
    return {k: np.asarray(getattr(w, k)) for k in keys}


class NoOutput:
    """The writer of a process other than the first in a job of several: the first
    writes the output, the others compute their share of it."""

    run_key = None

    def __init__(self, pos: int = 0):
        self.pos = pos

    def write(self, *args, **kwargs) -> None:
        pass

    commit = keep = abort = close = write

    def resumed_state(self):
        return None


@functools.lru_cache(maxsize=8)
def _estimate(options):
    """The estimator under ``options``, one object for all the recordings of a run: its
    compiled programs are kept by identity (:func:`dlojax.chunked.estimate_chunks`)."""
    return functools.partial(estimator(), options=options)


def _checks(spec, anchor):
    from dlojax.diagnose import FixedEndCheck, MarkerCountCheck, SlotJumpCheck, SpacingCheck

    gaps = np.asarray(spec.gaps, np.float64)
    return (SpacingCheck(spec.n_markers, gaps), MarkerCountCheck(gaps),
            FixedEndCheck(gaps) if anchor is None else None,
            SlotJumpCheck() if anchor is None else None)


def label_recording(args, job: Job, prep: Prepared, bar, primary: bool = True, agree=int):
    """Labels ``prep``'s recording chunk by chunk into ``job.out`` (``primary``: this
    process writes it), counting the frames on ``bar``; returns the status counts and the
    checks' findings as (line, grave) pairs. ``agree`` makes every process of a job take
    the first's value (where it resumes)."""
    from dlojax.chunked import estimate_chunks, track_chunks
    from dlojax.labeling import LabelOptions
    from dlojax.spec import FrameStatus, status_summary
    from dlojax.tracking import TrackOptions

    rec, spec, anchor, t = prep.rec, prep.spec, prep.anchor, prep.n_frames
    label_options = LabelOptions(tangent=args.tangent)
    vectors = io.WEIGHT_KEYS if args.density is not None else ("centre_of_mass",)
    if primary:
        writer = io.open_estimate_writer(
            job.out, t, spec.n_markers, rec.n_rows, args.samples, rec.frames, prep.units,
            prep.rate, stamps=rec.stamps, frame_id=args.frame_id, resume=args.resume,
            run_key=None if Path(job.out).suffix.lower() == ".c3d" else run_key(args, job),
            vectors=vectors)
    start = int(agree(writer.pos if primary else 0))
    writer = writer if primary else NoOutput(start)
    counts: dict[str, int] = {}
    spacing, count, fixed, swaps = _checks(spec, anchor)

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

    if start and primary:  # what the interrupted run finished: judged, not labelled again
        if bar.enabled:  # (a terminal's line)
            bar.say(f"{PROG} label: resuming '{job.out}' after frame {start} of {t}",
                    file=sys.stderr)
        for a in range(0, start, args.chunk):
            judge(a, min(a + args.chunk, start), writer.read_back(a, min(a + args.chunk, start)))
    bar.skip(start)  # counted done, not timed: the rate is of this run's frames
    common = dict(chunk=args.chunk, anchor=anchor, params=prep.params, samples=args.samples,
                  refine=not args.no_refine, start=start)
    try:
        if args.track:
            saved = writer.resumed_state()
            from dlojax.tracking import TrackState

            chunks = track_chunks(rec.chunk, t, spec, **common,
                                  state=None if saved is None else TrackState(**saved),
                                  options=TrackOptions(labeling=label_options))
        else:
            chunks = estimate_chunks(_estimate(label_options), rec.chunk, t, spec, **common)
        for a, b, est in chunks:
            pts = judge(a, b, est)
            est.update(_weigh(est["curve"], anchor(a, b) if callable(anchor) else anchor,
                              args.density, args.gravity, vectors))
            writer.write(est, points=pts, lines=None if rec.lines is None else rec.lines[a:b])
            tracked = est.get("track_state")
            writer.commit(None if tracked is None else tracked._asdict())
            bar.update(b - a)
    except KeyboardInterrupt:
        writer.keep()
        if writer.run_key is not None and writer.pos:
            bar.say(f"{PROG} label: interrupted after {writer.pos} of {t} frames of "
                    f"'{job.input}'; run the same command with --resume to go on from there",
                    file=sys.stderr)
        raise
    except BaseException:
        writer.abort()
        raise
    writer.close()
    return counts, _findings(args, prep, spacing, count, fixed, swaps)


def _findings(args, prep: Prepared, spacing, count, fixed, swaps) -> list:
    """What the checks found, as (line, grave) pairs."""
    findings = [(line, False) for line in spacing.messages()]
    line = count.message(prep.spec.n_markers)
    if line:
        findings.append((line, True))
    if fixed is not None:
        line = fixed.message(io.UNITS[prep.units], prep.units) or swaps.message(args.track)
        if line:
            findings.append((line, True))
    return findings


def report(args, job: Job, prep: Prepared, counts, findings, say=print, tell=warn,
           doubts: bool = True) -> int:
    """Says the summary of one labelled recording (``say`` to stdout, ``tell`` the
    warnings; ``doubts``: the frames in doubt too); returns its exit status."""
    from dlojax.spec import FrameStatus

    t = prep.n_frames
    say(f"{job.out}: {format_summary(counts, t)}")
    failed = t - counts.get("ok", 0) - counts.get(FrameStatus.NAMES[FrameStatus.IN_DOUBT], 0)
    serious = [f for f, grave in findings if grave]
    if failed > t / 2:
        serious.insert(0, f"{failed} of {t} frames could not be labelled: "
                       + failure_fix(prep.problems + prep.warnings + serious))
    doubt = counts.get(FrameStatus.NAMES[FrameStatus.IN_DOUBT], 0)
    if doubt and doubts:
        tell(f"{doubt} of {t} frames ({100 * doubt / max(t, 1):.1f} %) are in doubt (ok "
             "false, labels kept): a detection left out beside an end, a span longer than "
             "its arc, or another chain nearly as likely; their 'confidence' in the output "
             "says how sure each chain is")
    mild = [f for f, grave in findings if not grave]
    for line in mild:
        tell(line)
    for line in serious:
        say(f"{PROG} label: {line}", file=sys.stderr)
    if args.strict is False:
        return 0
    if serious or (args.strict and (prep.problems or prep.warnings or mild)):
        return EXIT_CHECK
    return 0
