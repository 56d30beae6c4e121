"""The checks ``dlojax label`` runs before labelling: the spacing and the anchor against
the detections' scale, in the units given, and the options that name columns or units."""

from __future__ import annotations

import math

import numpy as np

from dlojax import io
from dlojax.cli.common import CLIError, fmt

def sampled_frames(rec: io.Recording, max_frames: int = 200) -> list:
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


def median_neighbour_distance(frames) -> float:
    """Median distance from each detection to its nearest other detection, metres, over
    the :func:`sampled_frames`; NaN if none."""
    d_all = []
    for _, p in frames:
        if len(p) < 2:
            continue
        d = np.linalg.norm(p[:, None] - p[None], axis=-1)
        np.fill_diagonal(d, np.inf)
        d_all.append(d.min(axis=1))
    return float(np.median(np.concatenate(d_all))) if d_all else float("nan")


def scale_fix(ratio: float, rec, units: str, spacing) -> str:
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
                    f"(--spacing {fmt([v * k for v in spacing])})")
    u = min(io.UNITS, key=lambda u: off(u, lambda v: io.UNITS[v] / io.UNITS[units]))
    if u != units and off(u, lambda v: io.UNITS[v] / io.UNITS[units]) < math.log(4):
        return f"if the numbers given are in {u}, give --units {u}"
    return "check --spacing and --units"


def check_scale(rec, frames, spacing_m: float, units: str,
                 spacing) -> tuple[str | None, str | None]:
    """(problem, warning) from the spacing against the detections' neighbour distances
    in the :func:`sampled_frames` of ``rec``."""
    nn = median_neighbour_distance(frames)
    if not math.isfinite(nn) or nn <= 0:
        return None, None
    ratio = spacing_m / nn
    # Neighbouring markers sit about one spacing apart (less on a bent cable, a multiple
    # across hidden ones): a factor of 4 is suspicious, of 8 (a cm read as mm) wrong.
    if 0.25 <= ratio <= 4:
        return None, None
    text = (f"--spacing is {ratio:.3g} times the median distance between neighbouring "
            f"detections ({nn / io.UNITS[units]:.4g} {units}): "
            f"{scale_fix(ratio, rec, units, spacing)}")
    return (text, None) if not 1 / 8 <= ratio <= 8 else (None, text)


def check_anchor(frames, anchor, length_m: float, spacing_m: float,
                  units: str) -> str | None:
    """A problem where the anchor's numbers look like another unit than the one they are
    read in (the clamp, next to slot 0, lies much nearer the detections read so), or lie
    farther from every detection than the cable is long (in most of the
    :func:`sampled_frames`)."""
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


def parse_columns(text):
    if text is None:
        return None
    names = [c.strip() for c in text.split(",")]
    if len(names) != 4 or not all(names):
        raise CLIError(f"--columns takes four names, FRAME,X,Y,Z, got {text!r}")
    return names


def numbers_unit(args, rec) -> tuple[str, bool]:
    """The unit of the numbers given (spacing, anchor, outputs) and whether it was said:
    --units, else the unit the file declares, else metres (not said)."""
    if args.units is not None:
        return args.units, True
    if rec.declared_units is not None:
        return rec.declared_units, True
    return "m", False


def failure_fix(said: list[str]) -> str:
    """The likeliest fix for a run whose frames mostly failed, from what the checks said."""
    for line in said:
        if "--units" in line or "--markers" in line or "--spacing" in line:
            return line[line.rfind(":") + 1:].strip() if ":" in line else line
    return ("check --markers, --spacing and --units against the recording (`dlojax fit` "
            "reads the spacing off it)")
