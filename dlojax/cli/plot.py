"""``dlojax plot`` and ``dlojax animate``: one frame of an estimate drawn, or all of them."""

from __future__ import annotations

import numpy as np

from dlojax import io
from dlojax.cli.common import (PROG, CLIError, check_output, positive, progress_options,
                               show_progress)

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
    check_output(args.out, (".png", ".pdf", ".svg"))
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
    check_output(args.out, (".gif", ".mp4"))
    positive("--every", args.every, minimum=1)
    positive("--fps", args.fps)
    plotting, est, truth, points, units = _drawing(args)
    from dlojax.progress import Progress

    total = -(-len(est["markers"]) // args.every)
    with Progress(total, "animate", enabled=show_progress(args)) as bar:
        n = plotting.animate(est, args.out, truth, points, units, every=args.every,
                             fps=args.fps, progress=lambda done: bar.update(done - bar.done))
    print(f"wrote {args.out} ({n} frames at {args.fps:g} fps)")
    return 0




_PLOT_EXAMPLE = f"""\
examples:
  {PROG} plot est.npz --frame 40 --truth rec_truth.npz --points rec.npz --out frame40.png
  {PROG} animate est.npz --every 2 --fps 25 --out take.gif   # .mp4 where ffmpeg is there

Drawn: the centerline, markers (hidden ones, filled in by the estimate, hollow), the
detections no slot took (strays, crosses; from --points, or a labelled CSV's own), the
centre of mass, and the true cable from --truth. Needs matplotlib: pip install
"dlojax[plot]"."""


def add_parser(sub, **kw) -> None:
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
        progress_options(pl)
        pl.set_defaults(func=cmd_animate)
