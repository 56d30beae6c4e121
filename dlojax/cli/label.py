"""``dlojax label``: every frame of one recording or many labelled, their cables
reconstructed, each into its own output (:mod:`dlojax.cli.run` does one), with the checks
before, one progress bar over all the frames, and a summary after."""

from __future__ import annotations

import json
import math
import os
import sys
import time
from pathlib import Path

from dlojax import io
from dlojax.cli.checks import parse_columns
from dlojax.cli.common import (CHUNK, DEFAULT_TANGENT, EXIT_CHECK, PROG, TANGENTS, CLIError,
                               check_output, expand, fmt, name_for, positive,
                               progress_options, show_progress, warn)
from dlojax.cli.run import Job, label_recording, prepare, read, report, run_key

DONE = ".dlojax-label.json"
"""The file in an ``--out-dir`` that names the outputs finished, with their runs' keys:
``--resume`` skips those."""


def _check_options(args) -> None:
    positive("--markers", args.markers, minimum=2)
    for d in args.spacing:
        positive("--spacing", d)
    if len(args.spacing) not in (1, args.markers - 1):
        raise CLIError(
            f"--spacing takes one arc length or one per gap ({args.markers - 1} for "
            f"{args.markers} markers), got {len(args.spacing)}"
        )
    positive("--samples", args.samples, minimum=2)
    positive("--chunk", args.chunk, minimum=1)
    if args.rate is not None:
        positive("--rate", args.rate)
    if args.density is not None:
        positive("--density", args.density)
    if not all(math.isfinite(g) for g in args.gravity):
        raise CLIError("--gravity must be three finite numbers (m/s^2)")
    if args.out is not None:
        check_output(args.out, io.ESTIMATE_FORMATS)
    elif _out_suffix(args) not in io.ESTIMATE_FORMATS:
        raise CLIError(f"--format takes one of {', '.join(io.ESTIMATE_FORMATS)}, "
                       f"got {args.format!r}")
    args.columns = parse_columns(args.columns)
    if not args.frame_id.strip():
        raise CLIError("--frame-id must name a frame (e.g. world)")


def _out_suffix(args) -> str:
    """The suffix of the outputs ``--out-dir`` writes (``--format``)."""
    return "." + args.format.lstrip(".").lower()


def _track_of(template: str | None, path: str, several: bool) -> str | None:
    if template is None or "{" not in template:
        if template is not None and several:
            raise CLIError("one --anchor-track for several recordings: name each one's with "
                           "{stem} and {dir}, e.g. --anchor-track '{dir}/{stem}_anchor.npy'")
        return template
    return name_for(template, path, "--anchor-track")


def _jobs(args) -> list[Job]:
    """Each recording with its output and anchor track; outputs of one name refused."""
    inputs = expand(args.inputs, "recording")
    if args.out is not None:
        if len(inputs) > 1:
            raise CLIError(f"{len(inputs)} recordings and one --out: give --out-dir DIR "
                           "(one output a recording)")
        return [Job(inputs[0], args.out, _track_of(args.anchor_track, inputs[0], False))]
    out_dir = Path(args.out_dir)
    if out_dir.exists() and not out_dir.is_dir():
        raise CLIError(f"--out-dir '{out_dir}' is a file, not a folder")
    ext = _out_suffix(args)
    jobs, seen = [], {}
    for path in inputs:
        out = str(out_dir / (Path(path.rstrip("/")).stem + ext))
        if out in seen:
            raise CLIError(f"'{seen[out]}' and '{path}' would both be written to '{out}': "
                           "give recordings of different names, or label them apart")
        seen[out] = path
        jobs.append(Job(path, out, _track_of(args.anchor_track, path, len(inputs) > 1)))
    return jobs


def _finished(args, jobs) -> set:
    """The outputs of an earlier run in ``--out-dir`` that ``--resume`` need not redo."""
    if args.out_dir is None or not args.resume:
        return set()
    try:
        done = json.loads((Path(args.out_dir) / DONE).read_text())
    except (OSError, ValueError):
        return set()
    return {j.out for j in jobs
            if Path(j.out).exists() and done.get(Path(j.out).name) == run_key(args, j)}


def _mark_finished(args, job) -> None:
    if args.out_dir is None:
        return
    path = Path(args.out_dir) / DONE
    try:
        done = json.loads(path.read_text())
    except (OSError, ValueError):
        done = {}
    done[Path(job.out).name] = run_key(args, job)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(done, indent=1))
    os.replace(tmp, path)


def _processes():
    """(this process's index, a function making every process take process 0's value)."""
    import jax

    if jax.process_count() == 1:
        return 0, int
    import numpy as np
    from jax.experimental import multihost_utils

    def agree(value: int) -> int:
        return int(multihost_utils.broadcast_one_to_all(np.int64(value)))

    return jax.process_index(), agree


def _silent(*args, **kwargs) -> None:
    """What a process other than the first says: nothing (process 0 says it)."""


def _teller(job, several: bool, primary: bool, emit):
    """The warner of ``job``'s lines: ``emit`` on process 0, each line naming its
    recording where there are several."""
    if not primary:
        return _silent
    return (lambda line: emit(f"{job.input}: {line}")) if several else emit


def cmd_label(args) -> int:
    _check_options(args)
    jobs = _jobs(args)
    index, agree = _processes()
    primary = index == 0
    several = len(jobs) > 1
    skip = _finished(args, jobs)
    show = show_progress(args) and primary
    # every recording read and checked before any is labelled: a bad one stops the run
    # before anything is written
    prepared = []
    for job in jobs:
        try:
            prep = prepare(args, job, quiet=not primary or bool(prepared),
                           tell=_teller(job, several, primary, warn))
        except CLIError as e:
            raise CLIError(f"{job.input}: {e}" if several else str(e)) from None
        prepared.append(prep._replace(rec=None) if several else prep)
    if args.out_dir is not None and primary:
        Path(args.out_dir).mkdir(parents=True, exist_ok=True)
    if show:
        _say_plan(args, jobs, prepared, skip)
    return _label_all(args, jobs, prepared, skip, show, primary, agree)


def _say_plan(args, jobs, prepared, skip) -> None:
    where = "" if args.anchor is None and args.anchor_track is None else ", anchored"
    units = prepared[0].units
    if len(jobs) == 1:
        rec, job = prepared[0].rec, jobs[0]
        topic = "" if rec.topic is None else f" ({rec.topic})"
        what = f"{job.input}{topic}: {rec.n_frames} frames, up to {rec.n_rows} detections a frame"
    else:
        kept = f" ({len(skip)} finished earlier, kept)" if skip else ""
        what = (f"{len(jobs)} recordings{kept}, {sum(p.n_frames for p in prepared):,} "
                f"frames, into '{args.out_dir}'")
    print(f"{PROG} label: {what}; {args.markers} markers {fmt(args.spacing)} {units} "
          f"apart{where}", file=sys.stderr, flush=True)


def _label_all(args, jobs, prepared, skip, show, primary, agree) -> int:
    from dlojax.chunked import bucket_rows
    from dlojax.compile_cache import compile_cache_dir
    from dlojax.progress import Progress

    several = len(jobs) > 1
    total = sum(p.n_frames for p in prepared)
    rows = max(p.rec.n_rows if p.rec is not None else 0 for p in prepared)
    shape = f"{bucket_rows(rows)} rows x " if rows else ""
    waiting = (f"compiling for {shape}{args.chunk} frames (once per shape"
               f"{'; kept for later runs' if compile_cache_dir() else ''})")
    status, table, start = 0, [], time.perf_counter()
    with Progress(total, "label", enabled=show, waiting=waiting) as bar:
        say = bar.say if primary else _silent

        def warn_above(line):  # a warning printed above the bar
            bar.say(f"{PROG}: warning: {line}", file=sys.stderr)

        for job, prep in zip(jobs, prepared):
            if job.out in skip:
                bar.skip(prep.n_frames)
                continue
            if prep.rec is None:
                prep = prep._replace(rec=read(args, job.input))
            counts, findings = label_recording(args, job, prep, bar, primary, agree)
            if primary:
                _mark_finished(args, job)
            tell = _teller(job, several, primary, warn_above)
            status = max(status, report(args, job, prep, counts, findings, say=say, tell=tell,
                                        doubts=not several))
            table.append((job, prep.n_frames, counts, findings))
    if several and primary:
        _summary_table(table, skip, time.perf_counter() - start)
    return status


def _summary_table(table, skip, seconds) -> None:
    from dlojax.spec import FrameStatus

    doubt = FrameStatus.NAMES[FrameStatus.IN_DOUBT]
    print("\n| recording | frames | ok % | in doubt % | not labelled % | findings |")
    print("|---|---|---|---|---|---|")
    done = 0
    for job, t, counts, findings in table:
        ok, d = counts.get("ok", 0), counts.get(doubt, 0)
        pct = (lambda n: f"{100 * n / max(t, 1):.1f}")
        print(f"| {job.input} | {t} | {pct(ok)} | {pct(d)} | {pct(t - ok - d)} | "
              f"{len(findings)} |")
        done += t
    kept = f", {len(skip)} kept from an earlier run" if skip else ""
    print(f"\n{len(table)} recordings labelled{kept}: {done:,} frames in {seconds:.1f} s "
          f"({done / max(seconds, 1e-9):,.0f} frames/s)")


_LABEL_EXAMPLE = f"""\
examples:
  {PROG} label recording.npz --markers 16 --spacing 0.0667 --out estimate.npz
  {PROG} label take1.c3d --markers 8 --spacing 142.9 --units mm --anchor 0 0 1000 \\
      --out take1_labelled.c3d
  {PROG} label detections.csv --markers 16 --spacing 0.0667 --chunk 2048 --out shape.csv
  {PROG} label 'study/*.c3d' --markers 8 --spacing 142.9 --units mm --out-dir labelled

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


def add_parser(sub, **kw) -> None:
    lab = sub.add_parser(
        "label", help="label markers and reconstruct the cable in every frame of a recording",
        description="Labels the markers of every frame, fills in hidden ones and samples the "
        "centerline.", epilog=_LABEL_EXAMPLE, **kw,
    )
    lab.add_argument("inputs", nargs="+", metavar="RECORDING",
                     help="recording: .npz, .npy, .csv, .c3d or a ROS bag (.bag, .db3, .mcap, "
                     "a ROS 2 bag folder); several, or a pattern such as 'takes/*.c3d', with "
                     "--out-dir")
    lab.add_argument("--markers", type=int, required=True, metavar="N",
                     help="markers on the cable")
    lab.add_argument("--spacing", type=float, nargs="+", required=True, metavar="D",
                     help="arc length between neighbouring markers (in --units); one value, "
                     "or one per gap (N-1 values) for uneven spacing")
    anc = lab.add_mutually_exclusive_group()
    anc.add_argument("--anchor", type=float, nargs=3, metavar=("X", "Y", "Z"),
                     help="fixed end of the cable (slot 0 is the end nearest it)")
    anc.add_argument("--anchor-track", metavar="A.npy",
                     help=".npy of shape (T, 3): the anchor in every frame; for several "
                     "recordings a name with {stem}, {name} and {dir} of each, e.g. "
                     "'{dir}/{stem}_anchor.npy'")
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
    out = lab.add_mutually_exclusive_group(required=True)
    out.add_argument("--out", help="output: .npz, .csv, .c3d or a ROS bag (.bag, .db3, .mcap)")
    out.add_argument("--out-dir", metavar="DIR",
                     help="one output a recording, named as it is, in DIR (made if missing)")
    lab.add_argument("--format", default="npz", metavar="EXT",
                     help="with --out-dir: the outputs' format (npz, csv, c3d, bag, db3, "
                     "mcap; npz)")
    lab.add_argument("--resume", action="store_true",
                     help="go on from the last finished chunk of an interrupted run of the "
                     "same command (npz or CSV output): the output is the same as an "
                     "uninterrupted run's")
    progress_options(lab)
    _job_options(lab)
    lab.set_defaults(func=cmd_label)


def _job_options(lab) -> None:
    job = lab.add_argument_group(
        "several processes", "one job over the devices of several processes or machines "
        "(jax.distributed): start the same command in each, every process reading the same "
        "inputs; process 0 writes the outputs. Default: the environment variables "
        "JAX_COORDINATOR_ADDRESS, JAX_NUM_PROCESSES and JAX_PROCESS_ID")
    job.add_argument("--coordinator", metavar="HOST:PORT", help="process 0's address")
    job.add_argument("--num-processes", type=int, metavar="P", help="processes in the job")
    job.add_argument("--process-id", type=int, metavar="I", help="this one's index, 0 to P-1")
