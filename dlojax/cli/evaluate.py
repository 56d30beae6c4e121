"""``dlojax evaluate``: the paper's measures of estimates against their ground truth, one
row an estimate."""

from __future__ import annotations

from pathlib import Path

from dlojax import io
from dlojax.cli.common import PROG, CLIError, expand, name_for


def _pairs(args) -> list[tuple[str, str]]:
    """(estimate, truth) pairs: the two files given, or every estimate (patterns expanded)
    with the truth ``--truth`` names for it."""
    if args.truth is None:
        if len(args.files) != 2:
            raise CLIError(f"give an estimate and its truth, or estimates and --truth naming "
                           f"each one's truth (e.g. --truth 'sims/{{stem}}_truth.npz'); got "
                           f"{len(args.files)} files")
        return [tuple(args.files)]
    preds = expand(args.files, "estimate")
    if len(preds) > 1 and "{" not in args.truth:
        raise CLIError("one --truth for several estimates: name each one's with {stem}, "
                       "e.g. --truth 'sims/{stem}_truth.npz'")
    return [(p, name_for(args.truth, p, "--truth")) for p in preds]


def cmd_evaluate(args) -> int:
    from dlojax.report import evaluate_files, markdown_table

    rows, notes = [], []
    for pred, truth in _pairs(args):
        row = evaluate_files(pred, truth, units=args.units)
        notes += [f"{Path(pred).name}: {line}" if args.truth else line
                  for line in row.pop("notes")]
        rows.append({"estimate": Path(pred).name, **row})
    print(markdown_table(rows))
    for line in notes:
        print(f"note: {line}")
    return 0


_EVAL_EXAMPLE = f"""\
examples:
  {PROG} simulate --out rec.npz && {PROG} label rec.npz --markers 16 --spacing 0.0667 \\
      --out est.npz && {PROG} evaluate est.npz rec_truth.npz
  {PROG} evaluate 'labelled/*.npz' --truth 'sims/{{stem}}_truth.npz'   # a row each"""


def add_parser(sub, **kw) -> None:
    ev = sub.add_parser(
        "evaluate", help="the paper's measures of estimates against the ground truth",
        description="Prints label accuracy, the match score M (2 mm), total length error and "
        "cross-section error, one row an estimate.", epilog=_EVAL_EXAMPLE, **kw,
    )
    ev.add_argument("files", nargs="+", metavar="FILE",
                    help="an estimate written by dlojax label (.npz, .csv or .c3d) and its "
                    "ground truth written by dlojax simulate (.npz); or, with --truth, "
                    "estimates (patterns such as 'out/*.npz' too)")
    ev.add_argument("--truth", metavar="TEMPLATE",
                    help="each estimate's truth, named with {stem}, {name} and {dir} of the "
                    "estimate, e.g. 'sims/{stem}_truth.npz'")
    ev.add_argument("--units", choices=sorted(io.UNITS), default=None,
                    help="unit of an estimate that declares none (an older CSV); files "
                    "written by dlojax declare theirs")
    ev.set_defaults(func=cmd_evaluate)
