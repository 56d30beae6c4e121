"""``dlojax simulate``: a synthetic recording, its ground truth and anchor track."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from dlojax import io
from dlojax.cli.common import PROG, CLIError, check_output, positive

def cmd_simulate(args) -> int:
    from dlojax.synthetic import make_recording

    positive("--frames", args.frames, minimum=1)
    positive("--markers", args.markers, minimum=2)
    positive("--length", args.length)
    if not 0 <= args.hidden < 1:
        raise CLIError(f"--hidden must be a fraction in [0, 1), got {args.hidden:g}")
    if args.outliers < 0 or args.noise_mm < 0:
        raise CLIError("--outliers and --noise-mm must not be negative")
    check_output(args.out, io.POINT_FORMATS)
    truth_path = args.truth or str(Path(args.out).with_suffix("")) + "_truth.npz"
    check_output(truth_path, (".npz",))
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


_SIM_EXAMPLE = f"""\
example:
  {PROG} simulate --frames 500 --markers 16 --hidden 0.1 --outliers 1 --out recording.npz
  # writes recording.npz (points) and recording_truth.npz (markers, curve, labels, ...)"""


def add_parser(sub, **kw) -> None:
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
