"""CSV recordings as users have them: long or wide layout, any of four delimiters.

Layouts (the header is the first line that is neither blank nor starts with ``#``):

- **Long form**: one detection a row; a frame column (``frame``, ``frames``,
  ``frame_number`` or ``frame number``) and one column each named ``x``, ``y``, ``z`` (any
  order, case-insensitive, other columns ignored). Rows of a frame may be anywhere in
  the file; within a frame they keep the file's order. An empty field is an error;
  ``nan`` gives a NaN row.
- **Wide form** (motion-capture exports): one row per frame and one triplet of columns
  per unlabelled marker, e.g. ``Frame,X1,Y1,Z1,X2,Y2,Z2``, ``Marker1:X``, ``marker1_x``,
  ``x_1`` or a repeated ``X,Y,Z``. Columns are grouped by what is left of their name once
  the axis letter is taken out; a group without all three axes is not a marker and is
  ignored. An empty field, ``nan``, or a triplet of three zeros (how many exports write
  a marker they lost) means the marker was not seen in that frame. Seen markers fill a
  frame's rows in column order, so the triplet a detection came from is not kept.

A position column may declare its unit: ``x_mm``, ``x [mm]``, ``x (mm)``, ``X(m)``; the
same on all position columns. The delimiter (``,`` ``;`` tab ``|``) is guessed from the
header. Every error is a ValueError that starts with the file's name and points at the
1-based line of the file and the column by name.
"""

from __future__ import annotations

import csv
import re
from collections.abc import Sequence
from typing import NamedTuple

import numpy as np

from dlojax._ondisk import looks_like

MAX_BYTES = 8 * 2**30
"""Largest (T, M) recording read, counting points (24 bytes a row) and lines (8)."""

_DELIMITERS = ",;\t|"
_FRAME_NAMES = ("frame", "frames", "frame number")  # as tokens joined by one space
_AXES = "xyz"
_KNOWN_UNITS = ("m", "cm", "mm")  # recognised as a bare suffix: x_mm, x m
_TOKEN = re.compile(r"[^\W\d_]+|\d+")  # runs of letters or of digits: "Marker1:X" -> 3
_BRACKET = re.compile(r"^(.*?)\s*[\[(]\s*([^\[\]()]*?)\s*[\])]\s*$")  # "x [mm]", "X(m)"
_HINT = (
    "needs a frame column and x,y,z, or triplets X1,Y1,Z1,...; found {found}; "
    "--columns maps other names"
)


class CsvPoints(NamedTuple):
    """A CSV recording as read.

    Attributes:
        points: float64 (T, M, 3) in the file's numbers (no unit conversion), NaN rows
            where nothing was seen; T = last frame - first frame + 1, M the most
            detections a frame has.
        frames: int64 (T,) consecutive frame numbers, first..last.
        lines: int64 (T, M) 1-based line of the file each detection was read from, -1
            where there is none (wide form: every detection of a frame has its row's line).
        units: the unit the header declares on the position columns, lower case
            (``"m"``, ``"mm"``, ``"cm"``, or as written inside brackets), or None.
    """

    points: np.ndarray
    frames: np.ndarray
    lines: np.ndarray
    units: str | None


class _Name(NamedTuple):
    axis: str | None  # "x", "y", "z" for a position column
    key: tuple  # what is left of the name without axis and unit: a marker's name
    unit: str | None


def _parse_name(name: str, position: bool = False) -> _Name:
    """Splits a column name into axis, marker key and unit.

    A bracketed suffix is always a unit; a bare trailing ``m``/``cm``/``mm`` token is one
    when an axis letter is left beside it (``x_mm``; ``m_x`` is marker "m"), or when the
    caller says the column is a position (``position``, for names the caller mapped).
    """
    s = name.strip().lower()
    unit = None
    bracket = _BRACKET.match(s)
    if bracket:
        s, unit = bracket.group(1), (bracket.group(2) or None)
    tokens = _TOKEN.findall(s)
    if unit is None and len(tokens) >= 2 and tokens[-1] in _KNOWN_UNITS:
        if position or any(t in _AXES for t in tokens[:-1]):
            unit, tokens = tokens[-1], tokens[:-1]
    axes = [i for i, t in enumerate(tokens) if t in _AXES]
    if len(axes) != 1:  # none, or ambiguous like "x_y": not a position column
        return _Name(None, tuple(tokens), unit)
    i = axes[0]
    return _Name(tokens[i], tuple(tokens[:i] + tokens[i + 1 :]), unit)


def _sniff_delimiter(header: str) -> str:
    """The delimiter of a header line among ``, ; tab |``.

    ``csv.Sniffer`` first (it understands quoting); where it fails, or picks one that
    splits the header into fewer fields than another would, the one giving most fields
    (ties in the order above, so a one-column header reads as comma separated).
    """
    counts = {d: len(next(csv.reader([header], delimiter=d))) for d in _DELIMITERS}
    best = max(_DELIMITERS, key=lambda d: counts[d])  # max keeps the first of ties
    try:
        sniffed = csv.Sniffer().sniff(header, delimiters=_DELIMITERS).delimiter
    except csv.Error:
        return best
    return sniffed if counts.get(sniffed, 0) == counts[best] else best


def _columns_arg(path, columns) -> list[str]:
    names = columns.split(",") if isinstance(columns, str) else columns
    if not isinstance(names, Sequence) or len(names) != 4 or not all(
        isinstance(c, str) and c.strip() for c in names
    ):
        raise ValueError(
            f"'{path}': columns must name 4 columns (frame, x, y, z), got {columns!r}"
        )
    return [c.strip() for c in names]


def _lacks(path, missing, header) -> ValueError:
    found = ",".join(header) if any(header) else "nothing"
    return ValueError(
        f"'{path}': CSV header lacks column(s) {','.join(missing)} "
        f"({_HINT.format(found=found)})"
    )


def _one_unit(path, header, used) -> str | None:
    """The unit declared on the position columns ``used`` (indices), the same on all."""
    units = {_parse_name(header[j], position=True).unit for j in used}
    if len(units) > 1:
        shown = ", ".join(f"{header[j]} ({_parse_name(header[j], True).unit or 'none'})"
                          for j in used)
        raise ValueError(
            f"'{path}': the position columns declare different units: {shown}; "
            "declare the same unit on all (or none)"
        )
    return units.pop()


def _layout(path, header, columns):
    """Which columns hold what.

    Returns ``(frame, triplets, wide)``: the frame column's index, a list of (x, y, z)
    column indices (one for the long form, one a marker for the wide form) and whether
    the layout is wide.
    """
    low = [h.strip().lower() for h in header]
    if columns is not None:
        want = _columns_arg(path, columns)
        missing = [c for c in want if c.lower() not in low]
        if missing:
            found = ",".join(header) if any(header) else "nothing"
            raise ValueError(f"'{path}': CSV header lacks column(s) {','.join(missing)} "
                             f"named by columns (its columns: {found})")
        idx = [low.index(c.lower()) for c in want]
        return idx[0], [tuple(idx[1:])], False

    names = [_parse_name(h) for h in header]
    frame = next((j for j, n in enumerate(names)
                  if n.axis is None and " ".join(n.key) in _FRAME_NAMES), None)
    plain = {a: [j for j, n in enumerate(names) if n.axis == a and not n.key] for a in _AXES}
    counts = {a: len(plain[a]) for a in _AXES}
    groups: dict[tuple, dict[str, list[int]]] = {}
    if any(counts.values()):  # plain x, y, z: long form, or a repeated X,Y,Z
        missing = [a for a in _AXES if counts[a] == 0]
        if missing:
            raise _lacks(path, (["frame"] if frame is None else []) + missing, header)
        if len(set(counts.values())) > 1:
            shown = ", ".join(f"{a} {counts[a]} times" for a in _AXES)
            raise ValueError(f"'{path}': CSV header names the plain columns {shown}; "
                             "a repeated X,Y,Z must repeat all three")
        wide = counts["x"] > 1  # "Frame,X,Y,Z,X,Y,Z": the k-th of each is marker k
        for a in _AXES:
            for k, j in enumerate(plain[a]):
                groups.setdefault(("#", k), {}).setdefault(a, []).append(j)
    else:
        wide = True
        for j, n in enumerate(names):
            if n.axis is not None:
                groups.setdefault(n.key, {}).setdefault(n.axis, []).append(j)
    triplets = []
    for g in groups.values():
        if len(g) < 3:
            continue  # e.g. a lone "Residual X": not a marker
        twice = [header[j] for a in _AXES if len(g[a]) > 1 for j in g[a]]
        if twice:
            raise ValueError(f"'{path}': CSV header names one axis of a marker twice: "
                             f"{', '.join(twice)}")
        triplets.append(tuple(g[a][0] for a in _AXES))
    if frame is None or not triplets:
        missing = (["frame"] if frame is None else []) + ([] if triplets else list(_AXES))
        raise _lacks(path, missing, header)
    triplets.sort(key=min)  # markers in the header's order
    return frame, triplets, wide


def _read_rows(f):
    """The header and the data rows of an open file, with each row's 1-based line."""
    header, at, text = [], 0, ""
    for at, text in enumerate(f, 1):
        stripped = text.strip()
        if stripped and not stripped.startswith("#"):  # comments only before the header
            break
    else:
        return [], [], []
    delimiter = _sniff_delimiter(text.rstrip("\r\n"))
    header = next(csv.reader([text], delimiter=delimiter, skipinitialspace=True), [])
    header = [h.strip() for h in header]
    reader = csv.reader(f, delimiter=delimiter, skipinitialspace=True)
    rows, lines, prev = [], [], 0
    for row in reader:
        here, prev = at + prev + 1, reader.line_num  # a quoted newline spans lines
        if not row or not row[0]:  # cheap test first: most rows start with a value
            if not any(s.strip() for s in row):
                continue  # blank, or only delimiters (spreadsheets write ",,,," rows)
        elif len(row) == 1 and not row[0].strip():
            continue
        rows.append(row)
        lines.append(here)
    return header, rows, lines


def _check_widths(path, header, rows, lines, needed) -> None:
    """Every row has the header's number of fields (extra empty ones at the end are
    trimmed: some writers end data lines with a delimiter); else a ValueError.

    ``needed``: indices of the columns read, named when a short row lacks them.
    """
    h = len(header)
    widths = np.fromiter(map(len, rows), np.int64, len(rows))
    for i in np.flatnonzero(widths != h):
        row = rows[i]
        if len(row) > h and not any(s.strip() for s in row[h:]):
            rows[i] = row[:h]
            continue
        short = [repr(header[j]) for j in sorted(needed) if j >= len(row)]
        why = f" (no value, not a number, for column {', '.join(short)})" if short else ""
        raise ValueError(
            f"'{path}': line {lines[i]} has {len(row)} field{'s' * (len(row) != 1)}, "
            f"the header has {h}{why}"
        )


def _numbers(strings, empty_is_nan):
    """``(values, bad)``: float64 (R,) of ``strings`` and the index of the first one that
    is not a number (None if all are; empty ones are NaN where ``empty_is_nan``)."""
    try:
        return np.array(strings, dtype=np.float64), None
    except ValueError:
        pass
    if empty_is_nan:  # still vectorised: the wide form's gaps are common
        text = np.char.strip(np.array(strings, dtype=str))
        text[text == ""] = "nan"
        try:
            return text.astype(np.float64), None
        except ValueError:
            pass
    values = np.full(len(strings), np.nan)
    for i, s in enumerate(strings):  # slow path, only to find the field to report
        if empty_is_nan and not s.strip():
            continue
        try:
            values[i] = float(s)
        except ValueError:
            return values, i
    return values, None


def _columns_as_numbers(path, header, rows, lines, cols, empty_is_nan):
    """Columns ``cols`` (indices) of ``rows`` as float64 (R,) arrays; ``empty_is_nan``
    says for each whether an empty field is NaN (else an error). A ValueError names the
    file's earliest bad field (by line, then column order) if there is any."""
    out, bad = [], []
    for k, (j, nan_ok) in enumerate(zip(cols, empty_is_nan, strict=True)):
        strings = [r[j] for r in rows]
        values, i = _numbers(strings, nan_ok)
        out.append(values)
        if i is not None:
            bad.append((lines[i], k, j, strings[i].strip()))
    if bad:
        line, _, j, s = min(bad)
        what = " is empty" if not s else f": {s!r} is not a number"
        raise ValueError(f"'{path}': line {line}, column '{header[j]}'{what}")
    return out


def _frame_numbers(path, header, rows, lines, j, values) -> np.ndarray:
    """The frame column (index ``j``, float64 ``values``) as int64; whole numbers only,
    the first other one named with its line."""
    whole = np.isfinite(values) & (values == np.round(values)) & (np.abs(values) <= 2**53)
    if not np.all(whole):
        i = int(np.argmin(whole))
        raise ValueError(
            f"'{path}': line {lines[i]}, column '{header[j]}': {rows[i][j].strip()!r} is "
            "not a whole number (the frame column must hold whole numbers)"
        )
    return values.astype(np.int64)


def _check_once(path, name, row_frame, row_line) -> None:
    """One row a frame: a ValueError naming the first row whose frame came before (two
    rows of one frame would be read as one frame of twice the markers)."""
    _, first = np.unique(row_frame, return_index=True)
    if first.size == row_frame.size:
        return
    again = np.ones(row_frame.size, bool)
    again[first] = False
    i = int(np.argmax(again))
    j = int(np.flatnonzero(row_frame == row_frame[i])[0])
    raise ValueError(
        f"'{path}': line {row_line[i]}, column '{name}': frame {row_frame[i]} again (first "
        f"on line {row_line[j]}); a CSV of one row a frame names each frame once"
    )


def _assemble(path, row_frame, row_line, det_row, det_xyz, max_bytes):
    """Detections into the padded (T, M, 3) layout.

    Args:
        row_frame, row_line: int64 (R,) frame number and file line of each data row.
        det_row: int64 (D,) the row of each detection, in file order.
        det_xyz: float64 (D, 3) its position.
    """
    first, last = int(row_frame.min()), int(row_frame.max())
    t = last - first + 1
    if det_row.size == 0:
        raise ValueError(f"'{path}': empty recording (no marker seen in any of its "
                         f"{row_frame.size} rows)")
    f = row_frame[det_row] - first
    order = np.argsort(f, kind="stable")  # keeps the file's order within a frame
    fs = f[order]
    idx = np.arange(fs.size)
    starts = np.maximum.accumulate(np.where(np.r_[True, fs[1:] != fs[:-1]], idx, 0))
    slot = idx - starts  # place within its frame
    m = int(slot.max()) + 1
    if t * m * 32 > max_bytes:
        raise ValueError(
            f"'{path}': frames {first}..{last} with up to {m} detections each would take "
            f"{t * m * 32 / 2**30:.0f} GiB; check the frame column, or convert to .npz"
        )
    points = np.full((t, m, 3), np.nan, dtype=np.float64)
    points[fs, slot] = det_xyz[order]
    lines = np.full((t, m), -1, dtype=np.int64)
    lines[fs, slot] = row_line[det_row][order]
    return points, np.arange(first, last + 1, dtype=np.int64), lines


def read_points(path, columns=None, *, max_bytes: int = MAX_BYTES) -> CsvPoints:
    """Reads a CSV recording of unlabelled detections, long or wide (see the module).

    Args:
        path: the CSV file.
        columns: None, or the header names of the (frame, x, y, z) columns, a sequence of
            four or one string ``"time,px,py,pz"`` (case-insensitive); the layout is then
            long, and the frame column must hold whole numbers.
        max_bytes: refuse recordings whose (T, M) arrays would take more memory.

    Returns:
        :class:`CsvPoints` ``(points (T, M, 3), frames (T,), lines (T, M), units)``.

    Raises:
        ValueError: anything wrong with the file, naming its line and column.

    Example:
        >>> import pathlib, tempfile
        >>> p = pathlib.Path(tempfile.mkdtemp()) / "r.csv"
        >>> _ = p.write_text("Frame;X1;Y1;Z1;X2;Y2;Z2\\n3;1;2;3;;;\\n4;0;0;0;4;5;6\\n")
        >>> r = read_points(p)
        >>> r.frames.tolist(), r.points[1, 0].tolist(), r.lines.tolist()
        ([3, 4], [4.0, 5.0, 6.0], [[2], [3]])
    """
    seen = looks_like(path)
    if seen not in ("a text (CSV) file", "empty"):  # empty: "lacks columns", as a text
        why = ("it is UTF-16 text: save it as UTF-8" if seen == "UTF-16 text" else
               f"it looks like {seen}" if seen else "it holds binary data")
        raise ValueError(f"'{path}' is not a text CSV file ({why})")
    try:
        with open(path, newline="", encoding="utf-8-sig", errors="replace") as f:
            header, rows, lines = _read_rows(f)
    except csv.Error as e:  # e.g. a NUL byte, or a field beyond csv's size limit
        raise ValueError(f"'{path}': not a readable CSV file ({e})") from None
    frame, triplets, wide = _layout(path, header, columns)
    if not rows:
        raise ValueError(f"'{path}': empty recording (a header and no detections)")
    cols = [frame] + [j for tri in triplets for j in tri]
    units = _one_unit(path, header, cols[1:])
    _check_widths(path, header, rows, lines, cols)
    # the frame column must always be there; wide form: an empty position is "not seen"
    values = _columns_as_numbers(path, header, rows, lines, cols,
                                 [False] + [wide] * (len(cols) - 1))
    row_line = np.asarray(lines, dtype=np.int64)
    row_frame = _frame_numbers(path, header, rows, lines, frame, values[0])
    if wide:
        _check_once(path, header[frame], row_frame, row_line)
    xyz = np.stack(values[1:], axis=-1).reshape(len(rows), len(triplets), 3)  # (R, K, 3)
    if wide:
        # not seen: any axis empty/NaN, or the (0, 0, 0) exports write for a lost marker
        seen = ~(np.any(np.isnan(xyz), axis=-1) | np.all(xyz == 0.0, axis=-1))
        det_row, det_k = np.nonzero(seen)  # row by row, markers in column order
        det_xyz = xyz[det_row, det_k]
    else:
        det_row, det_xyz = np.arange(len(rows)), xyz[:, 0]
    points, frames, det_lines = _assemble(path, row_frame, row_line, det_row, det_xyz,
                                          max_bytes)
    return CsvPoints(points, frames, det_lines, units)
