"""What every command shares: the program's name, its one-line errors and warnings, the
checks of number options and output paths, the progress options."""

from __future__ import annotations

import argparse
import glob
import math
import sys
from pathlib import Path

import numpy as np


PROG = "dlojax"

class CLIError(Exception):
    """A user-facing error: printed as one line, exit status 1."""


class Parser(argparse.ArgumentParser):
    """argparse with one-line usage errors (its default prints the usage block too)."""

    def error(self, message):
        self.exit(2, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


def one_line(e: BaseException) -> str:
    text = str(e).strip() or type(e).__name__
    return " ".join(text.splitlines()[0].split()) if "\n" in text else text


def warn(msg: str) -> None:
    print(f"{PROG}: warning: {msg}", file=sys.stderr)

# dlojax.labeling.TANGENTS and DEFAULT_TANGENT, here so that --help does not import JAX (a
# test checks both).
TANGENTS = ("circle", "chord", "reflect", "either")
DEFAULT_TANGENT = "either"


def estimator():
    """The package's ``estimate``, imported only when a command needs it (JAX is slow to
    import, and ``--help`` or a bad argument should answer at once)."""
    from dlojax.estimator import estimate

    return estimate


def load_params(path, spec, quiet: bool = False):
    """Field parameters from a file written by ``dlojax fit``, and the spec to label with:
    the file's gaps where it read them from a recording of this cable (fitted from the
    spacing given now), else ``spec``; warns (unless ``quiet``) where the file was fitted
    for another cable than the one being labelled."""
    from dlojax import learn

    params, fitted_for, meta = learn.load_fit(path)  # its errors name the file
    if fitted_for is None:
        return params, spec
    nominal = np.asarray(meta.get("nominal_spacing", fitted_for.gaps), float)
    same = fitted_for.n_markers == spec.n_markers and np.allclose(
        np.broadcast_to(nominal, (spec.n_markers - 1,)), np.asarray(spec.gaps), rtol=1e-3)
    if not same:
        if not quiet:
            print(f"warning: '{path}' was fitted for {fitted_for.n_markers} markers at spacing "
                  f"{float(np.mean(nominal)):g} m; labelling {spec.n_markers} markers at "
                  f"{float(spec.mean_spacing):g} m", file=sys.stderr)
        return params, spec
    if not quiet and not np.allclose(np.asarray(fitted_for.gaps), np.asarray(spec.gaps),
                                     rtol=1e-3):
        print(f"labelling with the {spec.n_markers - 1} gap arc lengths fitted in '{path}'",
              file=sys.stderr)
    return params, fitted_for

def positive(name, value, minimum=None):
    """Checks a number option: ``>= minimum`` where given, else positive and finite."""
    ok = value >= minimum if minimum is not None else (math.isfinite(value) and value > 0)
    if not ok:
        need = f"at least {minimum}" if minimum is not None else "positive"
        raise CLIError(f"{name} must be {need}, got {value:g}")


def check_output(path: str, allowed) -> None:
    ext = Path(path).suffix.lower()
    if ext not in allowed:
        raise CLIError(
            f"unsupported output format {ext or '(none)'!r} for '{path}'; "
            f"use one of {', '.join(allowed)}"
        )
    parent = Path(path).parent
    if not parent.is_dir():
        raise CLIError(f"output folder '{parent}' does not exist")


def format_summary(counts: dict[str, int], total: int) -> str:
    parts = [f"{n} {name}" for name, n in sorted(counts.items(), key=lambda kv: -kv[1])]
    return f"{total} frames: " + ", ".join(parts)

EXIT_CHECK = 3
"""Exit status of a run whose output is written but whose checks say it is likely wrong
(most frames not labelled, a marker count or a clamped end the arguments contradict);
``--no-strict`` exits 0 all the same, ``--strict`` also on any warning."""

CHUNK = 512  # dlojax.chunked.DEFAULT_CHUNK, here so that --help does not import JAX


def fmt(values) -> str:
    return " ".join(f"{v:g}" for v in values) if len(values) < 4 else f"{values[0]:g}..."


def show_progress(args) -> bool:
    if args.progress is not None:
        return bool(args.progress)
    return sys.stderr.isatty()


def progress_options(parser) -> None:
    prog = parser.add_mutually_exclusive_group()
    prog.add_argument("--progress", dest="progress", action="store_true", default=None,
                      help="always show the progress bar (default: only on a terminal)")
    prog.add_argument("--no-progress", dest="progress", action="store_false",
                      help="never show it")


def name_for(template: str, path: str, option: str) -> str:
    """``template`` with ``{stem}``, ``{name}`` and ``{dir}`` of the recording ``path``:
    the file of ``option`` that goes with that recording."""
    p = Path(path.rstrip("/"))
    try:
        return template.format(stem=p.stem, name=p.name, dir=str(p.parent))
    except (KeyError, IndexError, ValueError):
        raise CLIError(f"{option} {template!r} may name {{stem}}, {{name}} and {{dir}} of "
                       "each file, nothing else") from None


def expand(patterns, what: str) -> list[str]:
    """The files named: each path as given, or a pattern's matches in sorted order (for
    shells that do not expand ``*``); a pattern that matches nothing is an error naming
    ``what`` it should have matched."""
    out = []
    for pattern in patterns:
        if Path(pattern).exists() or not glob.has_magic(pattern):
            out.append(pattern)
            continue
        found = sorted(glob.glob(pattern))
        if not found:
            raise CLIError(f"no {what} matches '{pattern}'")
        out += found
    return out
