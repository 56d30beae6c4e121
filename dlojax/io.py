"""Reading recordings and writing estimates: ``.npz``/``.npy``, CSV and C3D.

Formats (the data contract of the project's design notes):

- Recording in: ``.npz`` with ``points`` float (T, M, 3), NaN rows where nothing was seen
  (optionally ``frame`` (T,) int frame numbers and ``rate`` in Hz); ``.npy`` of the same
  (T, M, 3) array; CSV (delimiter ``,`` ``;`` tab or ``|``, ``#`` lines before the
  header skipped) in long form, one detection a row under a header naming a frame column
  and ``x,y,z`` (any order, other columns ignored, any number of rows a frame), or in wide
  form, one row a frame with a triplet of columns a marker (``Frame,X1,Y1,Z1,X2,...`` or
  ``Marker1:X,...``; an empty field or (0, 0, 0) is a marker not seen); other column names
  are mapped with ``columns=(frame, x, y, z)``, and a unit suffix such as ``x_mm`` or
  ``x [mm]`` is reported as the file's declared unit; C3D (the unlabelled points of a
  motion-capture file; needs the optional ``ezc3d``); a ROS bag (``.bag``, ``.db3``,
  ``.mcap`` or a ROS 2 bag folder: one topic of PoseArray, MarkerArray or PointCloud2
  messages, one message a frame, each frame's stamp kept; needs the optional ``rosbags``).
- Estimate out: ``.npz`` with ``order`` (T, N), ``labels`` (T, M), ``markers`` (T, N, 3),
  ``curve`` (T, S, 3), ``score`` (T,), ``ok`` (T,), ``status`` (T,), ``frame`` (T,) and
  ``units``; CSV with one row per frame and slot, ``frame,slot,x,y,z,observed``; C3D with
  the markers as points named ``slot_00``, ``slot_01``, ... in millimetres; a ROS bag
  (``.bag`` ROS 1, ``.db3``/``.mcap`` ROS 2) with a Path of the centerline and a
  PoseArray of the markers a frame, in metres (:mod:`dlojax._rosbag`).

Units: positions inside dlojax are metres. Plain files (npz, npy, CSV) carry no unit, so
the caller names it (``units="m"`` or ``"mm"``); C3D files declare theirs
(``POINT:UNITS``) and are converted from it. Writers take metres and write plain files in
the unit asked for, C3D always in millimetres (declared in the file).

Long recordings: ``.npz`` (stored uncompressed, as ``numpy.savez`` does) and ``.npy``
inputs are read chunk by chunk from disk, and :func:`open_estimate_writer` appends an
estimate chunk by chunk, so memory stays bounded by the chunk, not the recording. CSV
input and C3D in/out are held in memory (their readers need the whole file).
"""

from __future__ import annotations

import os
import shutil
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np

from dlojax import _c3d, _csvfile, _rosbag
from dlojax._ondisk import (ZIP_ERRORS, NpzStreamWriter, OnDiskArray, load_npz, looks_like,
                            npz_member, open_npy)
from dlojax.status import FrameStatus

__all__ = [
    "UNITS",
    "Recording",
    "read_points",
    "write_points",
    "open_estimate_writer",
    "write_estimate",
    "read_estimate",
    "read_anchor_track",
    "POINT_FORMATS",
    "ESTIMATE_FORMATS",
    "BAG_FORMATS",
    "OnDiskArray",
]

UNITS = {"m": 1.0, "cm": 1e-2, "mm": 1e-3}
"""Metres per unit of each unit name that plain files may be written in."""

POINT_FORMATS = (".npz", ".npy", ".csv", ".c3d")
BAG_FORMATS = _rosbag.FORMATS
"""ROS bag files (a ROS 2 bag folder is read too), in and out."""
ESTIMATE_FORMATS = (".npz", ".csv", ".c3d", *BAG_FORMATS)
_ESTIMATE_KEYS = ("order", "labels", "markers", "curve", "score", "ok", "status",
                  "confidence")
WEIGHT_KEYS = ("centre_of_mass", "force", "moment")
"""Per-frame (T, 3) vectors an estimate may carry (:mod:`dlojax.load`): the centre of mass
(a position, in the file's unit), the weight's force on the clamp (N) and its moment
about the clamp (N m)."""
_WEIGHT_CSV = {"centre_of_mass": ("com", None), "force": ("force", "N"),
               "moment": ("moment", "Nm")}  # CSV column stem, unit (None: the file's)
# Arrays of a saved estimate or truth that are lengths, converted by the file's unit.
_LENGTH_KEYS = ("markers", "curve", "points", "anchor", "spacing", "length",
                "centre_of_mass")
_STAMP_CSV = "stamp_ns"  # the labelled CSV's column of each frame's stamp, where it has one
_CSV_MAX_BYTES = 8 * 2**30  # a CSV recording is held in memory as float64 (T, M, 3)


def _metres_per(units: str) -> float:
    if units not in UNITS:
        raise ValueError(f"unknown units {units!r}; use one of {', '.join(UNITS)}")
    return UNITS[units]


def _suffix(path, allowed, what) -> str:
    ext = Path(path).suffix.lower()
    if ext not in allowed:
        shown = ext or "(none)"
        raise ValueError(
            f"unsupported {what} format {shown!r} for '{path}'; use one of {', '.join(allowed)}"
        )
    return ext


# --------------------------------------------------------------------------- on disk


# --------------------------------------------------------------------------- recordings


class Recording(NamedTuple):
    """A recording as read from a file.

    Attributes:
        points: (T, M, 3) detections in the file's unit, NaN rows where nothing was seen;
            an ndarray or an :class:`OnDiskArray` (read a slice at a time).
        frames: int64 (T,) frame numbers (consecutive; the file's own numbering).
        to_metres: metres per unit of ``points``.
        rate: frames per second where the file says, else None.
        lines: int64 (T, M) 1-based line of the input file each detection was read from,
            -1 where there is none (CSV only, else None).
        declared_units: the unit the file itself declares (CSV: a header suffix such as
            ``x_mm``), else None.
        stamps: int64 (T,) each frame's time stamp, nanoseconds since the epoch (ROS
            bags only, else None).
        topic: the topic read (ROS bags only, else None).
    """

    points: Any
    frames: np.ndarray
    to_metres: float
    rate: float | None = None
    lines: Any = None
    declared_units: str | None = None
    stamps: Any = None
    topic: str | None = None

    @property
    def n_frames(self) -> int:
        return int(self.points.shape[0])

    @property
    def n_rows(self) -> int:
        return int(self.points.shape[1])

    def chunk(self, start: int, stop: int) -> np.ndarray:
        """Frames ``start:stop`` as a float (K, M, 3) array in metres."""
        p = np.asarray(self.points[start:stop])
        # float32 or float64 in the machine's byte order (JAX takes no other; a file may be
        # big-endian, or hold float16 or integers)
        kind = p.dtype if p.dtype.kind == "f" and p.dtype.itemsize >= 4 else (
            np.float32 if p.dtype.kind == "f" else np.float64)
        p = p.astype(np.dtype(kind).newbyteorder("="), copy=False)
        return p if self.to_metres == 1.0 else p * p.dtype.type(self.to_metres)


def _check_points(points, path) -> None:
    shape = tuple(points.shape)
    if len(shape) != 3 or shape[2] != 3:
        raise ValueError(f"'{path}': points must have shape (T, M, 3), got {shape}")
    if np.dtype(points.dtype).kind not in "fiu":
        raise ValueError(f"'{path}': points must be numbers, got dtype {points.dtype}")
    if shape[0] == 0 or shape[1] == 0:
        raise ValueError(f"'{path}': empty recording (points of shape {shape})")


def read_points(path, units: str | None = "m", *, columns=None,
                topic=None) -> Recording:
    """Reads a recording of unlabelled detections.

    Args:
        path: ``.npz``, ``.npy``, ``.csv`` or ``.c3d`` file, or a ROS bag (``.bag``,
            ``.db3``, ``.mcap`` or a ROS 2 bag folder; needs ``dlojax[ros]``).
        units: unit of the numbers of a file that declares none (``"m"``, ``"cm"`` or
            ``"mm"``; None: metres). A file's own declaration wins: C3D's
            ``POINT:UNITS``, an npz's ``units`` array, a CSV's column names (``x_mm``);
            :attr:`Recording.declared_units` says which it was.
        columns: CSV only: None, or the header names of the (frame, x, y, z) columns, four
            names or one string ``"time,px,py,pz"``.
        topic: ROS bags only: the topic to read (None: the bag's one topic of
            PoseArray, MarkerArray or PointCloud2 messages). ROS positions are metres.

    Returns:
        A :class:`Recording`; ``recording.chunk(a, b)`` gives frames a..b-1 in metres.

    Raises:
        FileNotFoundError: no such file. ValueError: anything wrong with its content (a
        bag's topic missing, or not given among several: a ValueError whose ``details``
        list the bag's topics).
    """
    if _rosbag.is_bag(path):
        _metres_per("m" if units is None else units)
        bag = _rosbag.read_points(path, topic)
        _check_points(bag.points, path)
        t = bag.points.shape[0]
        return Recording(bag.points, np.arange(t, dtype=np.int64), 1.0, rate=bag.rate,
                         declared_units="m", stamps=bag.stamps, topic=bag.topic)
    ext = _suffix(path, POINT_FORMATS, "input")
    to_m = _metres_per("m" if units is None else units)
    if not Path(path).is_file():
        raise FileNotFoundError(f"input file '{path}' does not exist")
    rate = lines = declared = None
    if ext == ".npz":
        try:
            points, names = npz_member(path, "points")
            frames, _ = npz_member(path, "frame")
            rate_arr, _ = npz_member(path, "rate")
            unit_arr, _ = npz_member(path, "units")
            if frames is not None:
                frames = np.asarray(frames)
        except (OSError, ValueError, *ZIP_ERRORS) as e:
            raise ValueError(f"'{path}' is not a readable .npz file: {_no_pickle(e)}") from None
        if points is None:
            raise ValueError(f"'{path}' has no array 'points' (it has: "
                             f"{', '.join(names) or 'no arrays'})")
        if rate_arr is not None:
            rate = _rate(rate_arr, path)
        if unit_arr is not None:
            declared = _declared(np.asarray(unit_arr), path)
    elif ext == ".npy":
        try:
            points = open_npy(path)
        except (OSError, ValueError) as e:
            raise ValueError(f"'{path}' is not a readable .npy file: {_no_pickle(e)}") from None
        frames = None
    elif ext == ".csv":
        points, frames, lines, declared = _read_points_csv(path, columns)
        if declared is not None:
            declared = _declared(declared, path)
    else:
        points, frames, to_m, rate = _c3d.read_points(path)
        declared = min(UNITS, key=lambda u: abs(np.log(UNITS[u] / to_m)))
    if declared is not None:
        to_m = UNITS[declared]
    _check_points(points, path)
    t = points.shape[0]
    frames = np.arange(t, dtype=np.int64) if frames is None else _frame_numbers(frames, t, path)
    return Recording(points, frames, to_m, rate, lines, declared)


def _frame_numbers(frames, t: int, path) -> np.ndarray:
    """An npz's ``frame`` array checked: int64 (T,), whole numbers, increasing."""
    frames = np.asarray(frames)
    if frames.shape != (t,):
        raise ValueError(f"'{path}': 'frame' must have shape ({t},) (one number a frame), "
                         f"got {frames.shape}")
    if frames.dtype.kind not in "iuf":
        raise ValueError(f"'{path}': 'frame' must hold whole numbers, got dtype {frames.dtype}")
    if frames.dtype.kind == "f":
        whole = np.isfinite(frames) & (frames == np.round(frames)) & (np.abs(frames) <= 2**53)
        if not np.all(whole):
            i = int(np.argmin(whole))
            raise ValueError(f"'{path}': 'frame' must hold whole numbers, got "
                             f"{float(frames[i])!r} at index {i}")
    elif frames.dtype.kind == "u" and t and int(frames.max()) >= 2**63:
        raise ValueError(f"'{path}': 'frame' holds numbers too large ({int(frames.max())})")
    frames = frames.astype(np.int64)
    back = np.flatnonzero(np.diff(frames) <= 0)
    if back.size:
        i = int(back[0]) + 1
        raise ValueError(f"'{path}': 'frame' must increase from frame to frame, but frame "
                         f"{i} is numbered {frames[i]} after {frames[i - 1]}")
    return frames


def _rate(value, path) -> float:
    """An npz's ``rate``: one positive, finite number (frames per second)."""
    a = np.asarray(value)
    if a.size != 1 or a.dtype.kind not in "iuf" or not (np.isfinite(a).all() and a.item() > 0):
        shown = a.item() if a.size == 1 else f"an array of shape {a.shape}"
        raise ValueError(f"'{path}': 'rate' must be one positive number (frames per second), "
                         f"got {shown!r}")
    return float(a.item())


def _declared(name, path) -> str:
    """A unit name a file declares, checked."""
    name = str(name).strip().lower()
    if name not in UNITS:
        raise ValueError(f"'{path}' declares units {name!r}; dlojax reads {', '.join(UNITS)}")
    return name


def _no_pickle(e: BaseException) -> str:
    """numpy's message for an object array, said without its invitation to unpickle."""
    text = str(e)
    if "allow_pickle" in text or "pickle" in text:
        return "it holds Python objects, not arrays of numbers"
    return text


def _read_points_csv(path, columns=None) -> _csvfile.CsvPoints:
    """A CSV recording through :func:`dlojax._csvfile.read_points` (long or wide layout)."""
    return _csvfile.read_points(path, columns, max_bytes=_CSV_MAX_BYTES)


def write_points(path, points, frames=None, units: str = "m", rate: float | None = None):
    """Writes a recording of detections (e.g. a simulated one).

    Args:
        path: ``.npz``, ``.npy``, ``.csv`` or ``.c3d``.
        points: float (T, M, 3), metres, NaN rows where nothing was seen.
        frames: int (T,) frame numbers; default 0..T-1 (C3D keeps only the first).
        units: unit of npz/npy/CSV numbers; C3D is written in millimetres.
        rate: frames per second (stored in npz and C3D).
    """
    ext = _suffix(path, POINT_FORMATS, "output")
    points = np.asarray(points, dtype=np.float64)
    if points.ndim != 3 or points.shape[2] != 3:
        raise ValueError(f"points must have shape (T, M, 3), got {points.shape}")
    t = points.shape[0]
    frames = np.arange(t, dtype=np.int64) if frames is None else np.asarray(frames, np.int64)
    scale = 1.0 / _metres_per(units)
    if ext == ".npz":
        extra = {} if rate is None else {"rate": np.float64(rate)}
        np.savez(path, points=points * scale, frame=frames, units=np.array(units), **extra)
    elif ext == ".npy":
        np.save(path, points * scale)
    elif ext == ".csv":
        keep = ~np.all(np.isnan(points), axis=-1)  # all-NaN rows are "nothing there"
        fi, ri = np.nonzero(keep)
        rows = np.column_stack([frames[fi], points[fi, ri] * scale])
        with open(path, "w", newline="") as f:
            f.write(f"frame,x_{units},y_{units},z_{units}\n")
            np.savetxt(f, rows, fmt=["%d", "%.17g", "%.17g", "%.17g"], delimiter=",")
    else:
        valid = np.all(np.isfinite(points), axis=-1)
        labels = [f"point_{i:02d}" for i in range(points.shape[1])]
        _c3d.write(path, points, np.where(valid, 1.0, -1.0), labels, frames, rate)


# --------------------------------------------------------------------------- estimates


CSV_COLUMNS = ("frame", "slot", "state", "row", "line", "raw_x", "raw_y", "raw_z", "x", "y",
               "z", "ok", "confidence", "score", "status")
"""Columns of a labelled CSV; the six positions carry the unit in their names
(``raw_x_mm``, ``x_mm``, ...)."""

CSV_STATES = ("observed", "filled", "rejected", "none")
"""What a labelled CSV row is: a slot with its detection (``observed``), a hidden slot
whose position was filled in (``filled``), a detection the chain left out (``rejected``,
slot -1), a slot without a position (``none``: the frame could not be labelled)."""

_POSITION_COLUMNS = ("raw_x", "raw_y", "raw_z", "x", "y", "z")


def _csv_header(units: str, vectors=(), stamped=False) -> str:
    names = [f"{c}_{units}" if c in _POSITION_COLUMNS else c for c in CSV_COLUMNS]
    for key in vectors:
        stem, unit = _WEIGHT_CSV[key]
        names += [f"{stem}_{a}_{unit or units}" for a in "xyz"]
    return ",".join(names + [_STAMP_CSV] * stamped)


def _csv_rows(frames, est, points, lines, scale, vectors=(), stamps=None) -> list[str]:
    """The labelled CSV's lines of K frames: N slot rows a frame, then its rejected
    detections. ``points`` (K, M, 3) metres or None, ``lines`` (K, M) or None;
    ``vectors``: the :data:`WEIGHT_KEYS` of ``est`` to append to every row (in the
    file's units); ``stamps``: int (K,) ns, the last column, or None."""
    order, labels, markers = est["order"], est["labels"], est["markers"]
    k, n = order.shape
    labelled = est["ok"] | (est["status"] == FrameStatus.IN_DOUBT)

    def num(v):
        return "" if not np.isfinite(v) else f"{v:.9g}"

    out = []
    for i in range(k):
        head = f"{int(frames[i])}"
        code = int(est["status"][i])
        tail = (f"{int(bool(est['ok'][i]))},{num(float(est['confidence'][i]))},"
                f"{num(float(est['score'][i]))},{FrameStatus.NAMES.get(code, f'code {code}')}")
        tail += "".join("," + ",".join(num(float(v)) for v in est[key][i]) for key in vectors)
        tail += "" if stamps is None else f",{int(stamps[i])}"
        for s in range(n):
            r = int(order[i, s])
            pos = markers[i, s] * scale
            has = bool(labelled[i]) and np.all(np.isfinite(pos))
            state = ("observed" if r >= 0 else "filled") if has else "none"
            raw = (points[i, r] * scale if (points is not None and r >= 0 and labelled[i])
                   else (np.nan,) * 3)
            line = int(lines[i, r]) if (lines is not None and r >= 0 and labelled[i]) else -1
            xyz = pos if has else (np.nan,) * 3
            out.append(f"{head},{s},{state},{r if labelled[i] else -1},{line},"
                       + ",".join(num(float(v)) for v in (*raw, *xyz)) + f",{tail}")
        if points is None:
            continue
        seen = np.all(np.isfinite(points[i]), axis=-1)
        mine = labels[i] if labelled[i] else np.full(labels.shape[1], -1)
        for r in np.flatnonzero(seen & (mine < 0)):
            line = int(lines[i, r]) if lines is not None else -1
            raw = points[i, r] * scale
            out.append(f"{head},-1,rejected,{r},{line},"
                       + ",".join(num(float(v)) for v in raw) + f",,,,{tail}")
    return out


class EstimateWriter:
    """Writes an estimate frame chunk by frame chunk; see :func:`open_estimate_writer`."""

    def __init__(self, path, n_frames, n_markers, n_rows, samples, frames, units, rate,
                 float_dtype=np.float32, run_key=None, resume=False, vectors=(), stamps=None):
        self.path, self.ext = Path(path), _suffix(path, ESTIMATE_FORMATS, "output")
        unknown = [k for k in vectors if k not in WEIGHT_KEYS]
        if unknown:
            raise ValueError(f"unknown per-frame vectors {unknown}; use {', '.join(WEIGHT_KEYS)}")
        # C3D holds the markers only
        self.vectors = () if self.ext == ".c3d" else tuple(k for k in WEIGHT_KEYS if k in vectors)
        if not self.path.parent.is_dir():
            raise FileNotFoundError(f"output folder '{self.path.parent}' does not exist")
        self.t, self.n, self.frames = int(n_frames), int(n_markers), np.asarray(frames, np.int64)
        self.units, self.scale, self.rate = units, 1.0 / _metres_per(units), rate
        self.stamps = None if self.ext == ".c3d" else _checked_stamps(stamps, self.t)
        # written under a temporary name and renamed when complete: an interrupted run
        # leaves no half-written output under the name asked for, and (given a run_key)
        # what it finished, to go on from with resume=True
        self._partial = self.path.with_name(f".{self.path.stem}.partial{self.path.suffix}")
        self._work = self.path.with_name(f".{self.path.name}.partial")
        self.run_key = run_key
        self.pos = self._resumable_frames() if resume else 0
        if resume and self.ext == ".c3d":
            raise ValueError("a C3D output is written whole at the end and cannot be resumed: "
                             "write .npz (or .csv) to resume, and convert after")
        if self.pos == 0 and self._work.exists():  # an earlier run's leftovers
            shutil.rmtree(self._work, ignore_errors=True)
        if run_key is not None and self.ext != ".c3d":
            self._work.mkdir(exist_ok=True)
        if self.ext == ".npz":
            f = np.dtype(float_dtype)
            t, n = self.t, self.n
            fields = {"order": ((t, n), np.int32), "labels": ((t, int(n_rows)), np.int32),
                      "markers": ((t, n, 3), f), "curve": ((t, int(samples), 3), f),
                      "score": ((t,), f), "ok": ((t,), np.bool_), "status": ((t,), np.int32),
                      "confidence": ((t,), f), **{k: ((t, 3), f) for k in self.vectors}}
            extras = {"frame": self.frames, "units": np.array(units)}
            if rate is not None:
                extras["rate"] = np.float64(rate)
            if self.stamps is not None:
                extras["stamp"] = self.stamps
            self._npz = NpzStreamWriter(path, fields, extras=extras,
                                        workdir=self._work if run_key is not None else None,
                                        resume_from=self.pos)
        elif self.ext == ".csv":
            if self.pos:
                self._csv = open(self._partial, "r+", newline="")
                self._csv.truncate(self._progress()["bytes"])
                self._csv.seek(0, os.SEEK_END)
            else:
                self._csv = open(self._partial, "w", newline="")
                self._csv.write(_csv_header(units, self.vectors, self.stamps is not None)
                                + "\n")
        else:
            _c3d.require()  # fail before any work is done
            self._xyz = np.full((self.t, self.n, 3), np.nan, dtype=np.float32)
            self._res = np.full((self.t, self.n), -1.0, dtype=np.float32)
            self._flags = np.zeros((len(_c3d.FLAG_CHANNELS), self.t), np.float64)

    def write(self, est, points=None, lines=None) -> None:
        """Appends the next K frames.

        Args:
            est: the :class:`dlojax.spec.Estimate` fields (numpy or jax arrays with a
                leading K axis, positions in metres), and the writer's ``vectors``
                (e.g. ``centre_of_mass`` (K, 3) metres, ``force`` N, ``moment`` N m).
            points: (K, M, 3) the frames' detections, metres, for the CSV's raw and
                rejected rows (None: those columns empty, no rejected rows).
            lines: (K, M) int, the 1-based input line of each detection (-1 none), for
                the CSV's ``line`` column.
        """
        e = {k: np.asarray(getattr(est, k) if hasattr(est, k) else est[k])
             for k in _ESTIMATE_KEYS + self.vectors}
        if "centre_of_mass" in e:
            e["centre_of_mass"] = e["centre_of_mass"] * self.scale
        k = e["ok"].shape[0]
        # a frame in doubt keeps its chain: CSV and C3D hold its positions, and its status
        labelled = e["ok"] | (e["status"] == FrameStatus.IN_DOUBT)
        if self.pos + k > self.t:
            raise ValueError(f"more frames written than the {self.t} announced")
        sl = slice(self.pos, self.pos + k)
        if self.ext == ".npz":
            e["markers"] = e["markers"] * self.scale
            e["curve"] = e["curve"] * self.scale
            self._npz.write(e)
        elif self.ext == ".csv":
            pts = None if points is None else np.asarray(points, np.float64)
            lin = None if lines is None else np.asarray(lines)
            rows = _csv_rows(self.frames[sl], e, pts, lin, self.scale, self.vectors,
                             None if self.stamps is None else self.stamps[sl])
            self._csv.write("\n".join(rows) + ("\n" if rows else ""))
        else:
            good = labelled[:, None] & np.all(np.isfinite(e["markers"]), axis=-1)
            self._xyz[sl] = e["markers"]
            # C3D residual: > 0 measured, 0 computed (a hidden marker filled in), < 0 none.
            self._res[sl] = np.where(good, np.where(e["order"] >= 0, 1.0, 0.0), -1.0)
            # a frame without a chain scores -inf: NaN, which C3D tools read as no value
            score = np.where(np.isfinite(e["score"]), e["score"], np.nan)
            self._flags[:, sl] = [e["status"], e["ok"], e["confidence"], score]
        self.pos += k

    # ------------------------------------------------------------- resuming a run

    def _progress(self) -> dict:
        import json

        try:
            return json.loads((self._work / "progress.json").read_text())
        except (OSError, ValueError):
            return {}

    def _resumable_frames(self) -> int:
        """Frames an earlier run of the same key left finished, 0 if none."""
        done = self._progress()
        if self.run_key is None or done.get("key") != self.run_key:
            return 0
        if self.ext == ".csv" and not self._partial.exists():
            return 0
        return int(done.get("frames", 0))

    def commit(self, state=None) -> None:
        """Records the frames written so far as finished (and ``state``, a dict of arrays
        to resume with, e.g. a tracker's carry): a run killed after this resumes here."""
        if self.run_key is None or self.ext == ".c3d":
            return
        import json

        done = {"key": self.run_key, "frames": self.pos}
        if self.ext == ".npz":
            self._npz.flush()
        else:
            self._csv.flush()
            done["bytes"] = self._csv.tell()
        if state is not None:
            tmp = self._work / "state.tmp.npz"
            np.savez(tmp, **state)
            os.replace(tmp, self._work / "state.npz")
        tmp = self._work / "progress.tmp"
        tmp.write_text(json.dumps(done))
        os.replace(tmp, self._work / "progress.json")

    def resumed_state(self) -> dict | None:
        """The ``state`` of the last :meth:`commit` of the run resumed, or None."""
        where = self._work / "state.npz"
        if not self.pos or not where.exists():
            return None
        with np.load(where, allow_pickle=False) as z:
            return {k: z[k] for k in z.files}

    def read_back(self, start: int, stop: int) -> dict[str, np.ndarray]:
        """``order``, ``labels``, ``ok`` and ``status`` of frames already written."""
        if self.ext == ".npz":
            self._npz.flush()
            return {k: self._npz.read(k, start, stop) for k in ("order", "labels", "ok", "status")}
        if not hasattr(self, "_csv_back"):
            self._csv.flush()
            back = _read_estimate_csv(self._partial, 1.0)
            self._csv_back = {k: back[k] for k in ("order", "labels", "ok", "status")}
        return {k: v[start:stop] for k, v in self._csv_back.items()}

    def keep(self) -> None:
        """Closes the files and keeps what was finished (a run interrupted, to resume)."""
        if self.ext == ".npz":
            for f in self._npz.files.values():
                f.close()
        elif self.ext == ".csv":
            self._csv.close()

    def close(self) -> None:
        if self.pos != self.t:
            self.abort()
            raise ValueError(f"wrote {self.pos} of {self.t} frames")
        if self.ext == ".npz":
            self._npz.close()
            shutil.rmtree(self._work, ignore_errors=True)
            return
        if self.ext == ".csv":
            self._csv.close()
            shutil.rmtree(self._work, ignore_errors=True)
        else:
            labels = [f"slot_{i:02d}" for i in range(self.n)]
            _c3d.write(self._partial, self._xyz.astype(np.float64), self._res, labels,
                       self.frames, self.rate, analogs=dict(zip(_c3d.FLAG_CHANNELS, self._flags)),
                       status_names=[FrameStatus.NAMES[c] for c in sorted(FrameStatus.NAMES)])
        os.replace(self._partial, self.path)

    def abort(self) -> None:
        """Removes what was written, finished or not."""
        if self.ext == ".npz":
            self._npz.abort()
        elif self.ext == ".csv":
            self._csv.close()
        self._partial.unlink(missing_ok=True)
        shutil.rmtree(self._work, ignore_errors=True)


def open_estimate_writer(path, n_frames, n_markers, n_rows, samples, frames=None,
                         units="m", rate=None, float_dtype=np.float32, run_key=None,
                         resume=False, vectors=(), stamps=None,
                         frame_id="world") -> EstimateWriter:
    """Opens ``path`` (``.npz``, ``.csv``, ``.c3d`` or a ROS bag: ``.bag``, ``.db3``,
    ``.mcap``) to receive an estimate in chunks.

    Args:
        path: output file; its extension picks the format.
        n_frames, n_markers, n_rows, samples: T, N, M and S of the whole estimate.
        frames: int (T,) frame numbers, default 0..T-1.
        units: unit of positions in npz/CSV ("m" or "mm"); C3D is written in mm.
        rate: frames per second for the C3D header (default 100), and of a bag's stamps
            where ``stamps`` is None.
        stamps: int (T,) each frame's stamp, ns since the epoch (a ROS bag input's), or
            None: npz keeps them as ``stamp``, CSV as a last column ``stamp_ns``, a ROS
            bag in its messages (None: from 0 s at ``rate``); C3D has none.
        frame_id: ROS bags: the frame every message is in.
        run_key: a string naming the run (its input and options): given, each
            ``commit()`` records the frames finished next to the output
            (``.NAME.partial``), so that a run killed midway can be resumed.
        resume: continue the run of this ``run_key`` that an earlier process left
            unfinished (``writer.pos`` frames done; 0 where there is none to continue).
        vectors: which of :data:`WEIGHT_KEYS` every chunk carries too (npz arrays
            (T, 3), CSV columns ``com_x_U``..., ``force_x_N``..., ``moment_x_Nm``...;
            not in C3D).

    Call ``write(est_chunk)`` with consecutive chunks (and ``commit()`` after each), then
    ``close()``; ``abort()`` removes what was written, ``keep()`` leaves it to resume.
    """
    frames = np.arange(n_frames, dtype=np.int64) if frames is None else frames
    if Path(path).suffix.lower() in BAG_FORMATS:  # not resumed: every run writes it whole
        return _rosbag.EstimateBagWriter(path, n_frames, n_markers, frames,
                                         _checked_stamps(stamps, n_frames), rate, frame_id,
                                         resume=resume)
    return EstimateWriter(path, n_frames, n_markers, n_rows, samples, frames, units, rate,
                          float_dtype, run_key=run_key, resume=resume, vectors=vectors,
                          stamps=stamps)


def _checked_stamps(stamps, t: int) -> np.ndarray | None:
    """``stamps`` as int64 (T,) nanoseconds, or None; a ValueError where they are not."""
    if stamps is None:
        return None
    s = np.asarray(stamps)
    if s.shape != (t,) or (s.size and s.dtype.kind not in "iu"):
        raise ValueError(f"stamps must have shape ({t},) of integer nanoseconds, got "
                         f"{s.dtype} {s.shape}")
    if s.size and s.min() < 0:
        raise ValueError("stamps must not be negative (nanoseconds since the epoch)")
    return s.astype(np.int64)


def write_estimate(path, est, frames=None, units="m", rate=None, weight=None,
                   stamps=None) -> None:
    """Writes a whole estimate (an :class:`dlojax.spec.Estimate`, positions in metres),
    and with ``weight`` (a :class:`dlojax.load.Weight` of its frames) their centre of
    mass, force and moment; ``stamps`` as :func:`open_estimate_writer` takes them."""
    t, n = np.shape(est.order)
    vectors = () if weight is None else WEIGHT_KEYS
    w = open_estimate_writer(path, t, n, np.shape(est.labels)[1], np.shape(est.curve)[1],
                             frames, units, rate, np.asarray(est.markers).dtype,
                             vectors=vectors, stamps=stamps)
    fields = est._asdict()
    if weight is not None:
        fields.update({k: getattr(weight, k) for k in WEIGHT_KEYS})
    w.write(fields)
    w.close()


def read_estimate(path, units: str | None = "m") -> dict[str, np.ndarray]:
    """Reads an estimate written by dlojax (or a ground truth in the same layout).

    Args:
        path: ``.npz``, ``.csv`` or ``.c3d``.
        units: unit of a file that declares none (an older CSV); npz files carry
            ``units``, CSV files their columns' suffix (``x_mm``), C3D ``POINT:UNITS``.

    Returns a dict of arrays with positions converted to metres (``units``: what the file
    declared, where it did): from ``.npz`` every array in the file; from a labelled CSV
    ``frame`` (T,), ``markers`` (T, N, 3), ``order`` (T, N), ``labels``, ``points`` (the
    raw detections) and ``line`` (T, M), ``observed`` (T, N), ``state`` (one a CSV row),
    ``ok``, ``confidence``, ``status`` (T,), ``stamp`` (T,) ns where it has them, and
    those of ``centre_of_mass`` (metres), ``force`` (N) and ``moment`` (N m) (T, 3); from
    C3D ``frame``, ``markers``, ``observed`` (residual > 0), ``ok``, ``status`` and
    ``confidence`` (where dlojax wrote them) and ``rate``; from a ROS bag written by
    dlojax ``frame``, ``stamp`` (T,) ns, ``markers``, ``curve``, ``ok`` and ``frame_id``.
    """
    if _rosbag.is_bag(path):
        return _rosbag.read_estimate(path)
    ext = _suffix(path, ESTIMATE_FORMATS, "estimate")
    if not Path(path).is_file():
        raise FileNotFoundError(f"file '{path}' does not exist")
    to_m = _metres_per("m" if units is None else units)
    if ext == ".npz":
        try:
            out = load_npz(path)
        except (OSError, ValueError) as e:
            raise ValueError(f"'{path}' is not a readable .npz file: {_no_pickle(e)}") from None
        _check_estimate(out, path)
        if "units" in out:
            to_m = UNITS[_declared(out["units"], path)]
        for k in _LENGTH_KEYS:
            if k in out:
                out[k] = out[k] * to_m
        return out
    if ext == ".csv":
        return _read_estimate_csv(path, to_m)
    return dict(_c3d.read_labelled(path), units=np.array("mm"))


# The arrays of an estimate or truth .npz that dlojax reads: (trailing shape, dtype kinds);
# every one has a frame axis first.
_ESTIMATE_LAYOUT = {
    "markers": ((None, 3), "fiu"), "curve": ((None, 3), "fiu"), "points": ((None, 3), "fiu"),
    "order": ((None,), "iu"), "labels": ((None,), "iu"), "visible": ((None,), "biu"),
    "observed": ((None,), "biu"), "score": ((), "fiu"), "confidence": ((), "fiu"),
    "ok": ((), "biu"), "status": ((), "iu"), "frame": ((), "iu"), "stamp": ((), "iu"),
    **{k: ((3,), "fiu") for k in WEIGHT_KEYS},
}


def _check_estimate(out: dict, path) -> None:
    """A ValueError naming ``path`` where the arrays of an estimate or truth ``.npz`` are
    not what dlojax writes: none of ``markers``, ``order``, ``labels``, an array of the
    wrong rank or dtype, or arrays of different numbers of frames."""
    if not {"markers", "order", "labels"} & set(out):
        raise ValueError(f"'{path}' is not an estimate or ground truth: it has no array "
                         f"'markers', 'order' or 'labels' (it has: "
                         f"{', '.join(sorted(out)) or 'no arrays'})")
    t, first = None, None
    for k, (tail, kinds) in _ESTIMATE_LAYOUT.items():
        if k not in out:
            continue
        a = out[k]
        if a.dtype.kind not in kinds:
            raise ValueError(f"'{path}': array '{k}' must hold numbers, got dtype {a.dtype}")
        if a.ndim != 1 + len(tail) or any(n is not None and a.shape[1 + i] != n
                                           for i, n in enumerate(tail)):
            want = ", ".join(["T", *("K" if n is None else str(n) for n in tail)])
            raise ValueError(f"'{path}': array '{k}' must have shape ({want}), got {a.shape}")
        if t is None:
            t, first = a.shape[0], k
        elif a.shape[0] != t:
            raise ValueError(f"'{path}': array '{k}' has {a.shape[0]} frames, '{first}' {t}")
    for k in ("anchor", "spacing", "length"):
        if k in out and out[k].dtype.kind not in "fiu":
            raise ValueError(f"'{path}': array '{k}' must hold numbers, got dtype "
                             f"{out[k].dtype}")


def _read_estimate_csv(path, to_m) -> dict[str, np.ndarray]:
    """A labelled CSV (:data:`CSV_COLUMNS`) back into arrays, positions in metres (the
    unit read off the column names; ``to_m`` where they carry none)."""
    import csv

    seen = looks_like(path)
    if seen not in ("a text (CSV) file", "empty"):
        raise ValueError(f"'{path}' is not a text CSV file (" + (
            f"it looks like {seen})" if seen else "it holds binary data)"))
    try:
        with open(path, newline="", encoding="utf-8-sig") as f:
            reader = csv.reader(f)
            rows, lines = [], []
            for r in reader:
                if r:
                    rows.append(r)
                    lines.append(reader.line_num)
    except UnicodeDecodeError as e:
        raise ValueError(f"'{path}' is not a text (CSV) file: byte {e.start} is not "
                         "UTF-8 text") from None
    except csv.Error as e:
        raise ValueError(f"'{path}' is not a readable CSV file ({e})") from None
    if not rows:
        raise ValueError(f"'{path}' is empty")
    header = [c.strip() for c in rows[0]]
    units = {c.rsplit("_", 1)[1] for c in header if c.startswith(("raw_x_", "x_"))}
    base = [c.rsplit("_", 1)[0] if c.rsplit("_", 1)[-1] in UNITS and "_" in c else c
            for c in header]
    if len(units) > 1:
        raise ValueError(f"'{path}': position columns in more than one unit ({sorted(units)})")
    declared = _declared(units.pop(), path) if units else None
    if declared:
        to_m = UNITS[declared]
    old = ("frame", "slot", "x", "y", "z", "observed")  # the layout before the audit columns
    layout = CSV_COLUMNS if set(CSV_COLUMNS) <= set(base) else old
    if not set(layout) <= set(base):
        found = ",".join(header)
        found = found if len(found) <= 120 else found[:117] + "..."
        raise ValueError(f"'{path}': not a labelled CSV (its header must name "
                         f"{','.join(CSV_COLUMNS)}; found {found or 'nothing'})")
    col = {c: base.index(c) for c in layout}
    carried = {}  # the WEIGHT_KEYS the file has columns for: key -> (names, in metres)
    for key, (stem, unit) in _WEIGHT_CSV.items():
        names = [f"{stem}_{a}" if unit is None else f"{stem}_{a}_{unit}" for a in "xyz"]
        if layout is CSV_COLUMNS and all(c in base for c in names):
            col.update({c: base.index(c) for c in names})
            carried[key] = (names, unit is None)
    if layout is CSV_COLUMNS and _STAMP_CSV in base:
        col[_STAMP_CSV] = base.index(_STAMP_CSV)
    body, lines = rows[1:], lines[1:]
    need = max(col.values()) + 1
    for r, line in zip(body, lines):
        if len(r) < need:
            raise ValueError(f"'{path}': line {line} has {len(r)} fields, the header "
                             f"{len(header)}")

    def column(name, whole=False):
        i = col[name]
        strings = [r[i].strip() for r in body]
        try:
            values = np.array([float(x) if x else np.nan for x in strings], float)
        except ValueError:
            k = next(k for k, x in enumerate(strings) if not _is_number(x))
            raise ValueError(f"'{path}': line {lines[k]}, column '{header[i]}': "
                             f"{strings[k][:40]!r} is not a number") from None
        if not whole:
            return values
        good = np.isfinite(values) & (values == np.round(values)) & (np.abs(values) < 2**53)
        if not good.all():
            k = int(np.argmin(good))
            raise ValueError(f"'{path}': line {lines[k]}, column '{header[i]}': "
                             f"{strings[k][:40]!r} is not a whole number")
        return values.astype(np.int64)

    def stamps():  # ns since the epoch pass 2**53: read as integers, not floats
        i, out = col[_STAMP_CSV], []
        for r, line in zip(body, lines, strict=True):
            x = r[i].strip()
            v = int(x) if x.isdigit() else -1
            if not 0 <= v < 2**63:
                raise ValueError(f"'{path}': line {line}, column '{header[i]}': {x[:40]!r} "
                                 "is not a stamp (whole nanoseconds)")
            out.append(v)
        return np.array(out, np.int64)

    def bounded(name, values, most):
        if values.size and values.max() >= most:
            k = int(np.argmax(values))
            raise ValueError(f"'{path}': line {lines[k]}, column '{header[col[name]]}': "
                             f"{values[k]} is out of range for a file of {len(body)} rows")
        return int(values.max()) + 1 if values.size and values.max() >= 0 else 0

    frame, slot = column("frame", whole=True), column("slot", whole=True)
    uf, fi = np.unique(frame, return_inverse=True)
    t = uf.size
    n = bounded("slot", slot, max(len(body), 1))  # every frame has a row for each slot
    slots = slot >= 0
    xyz = np.stack([column(c) for c in ("x", "y", "z")], -1) * to_m
    markers = np.full((t, n, 3), np.nan)
    markers[fi[slots], slot[slots]] = xyz[slots]
    if layout is old:
        observed = np.zeros((t, n), bool)
        observed[fi[slots], slot[slots]] = column("observed")[slots] > 0
        return {"frame": uf, "markers": markers, "observed": observed,
                "ok": np.all(np.isfinite(markers), axis=(1, 2))}
    row, line = column("row", whole=True), column("line", whole=True)
    # a frame's rows as read: the recording's padded rows, bounded as a CSV recording is
    m = bounded("row", row, max(_CSV_MAX_BYTES // (40 * max(t, 1)), 1))
    raw = np.stack([column(c) for c in ("raw_x", "raw_y", "raw_z")], -1) * to_m
    state = np.array([r[col["state"]].strip() for r in body])
    codes = {name: code for code, name in FrameStatus.NAMES.items()}
    status_of = np.array([codes.get(r[col["status"]].strip(), -1) for r in body], np.int32)
    order = np.full((t, n), -1, np.int32)
    labels = np.full((t, m), -1, np.int32)
    points = np.full((t, m, 3), np.nan)
    lines_of = np.full((t, m), -1, np.int64)
    has_row = row >= 0
    order[fi[slots & has_row], slot[slots & has_row]] = row[slots & has_row]
    labels[fi[slots & has_row], row[slots & has_row]] = slot[slots & has_row]
    points[fi[has_row], row[has_row]] = raw[has_row]
    lines_of[fi[has_row], row[has_row]] = line[has_row]
    per_frame = np.zeros(t, np.int64)
    per_frame[fi] = np.arange(fi.size)  # any row of the frame: its flags are repeated
    vectors = {}
    for key, (names, length) in carried.items():
        v = np.stack([column(c) for c in names], -1)[per_frame]
        vectors[key] = v * to_m if length else v
    if _STAMP_CSV in col:
        vectors["stamp"] = stamps()[per_frame]
    return {**vectors, "frame": uf, "markers": markers, "order": order, "labels": labels,
            "points": points, "line": lines_of,
            "observed": np.zeros((t, n), bool) | (order >= 0),
            "state": state, "ok": column("ok")[per_frame] > 0.5,
            **({} if declared is None else {"units": np.array(declared)}),
            "confidence": column("confidence")[per_frame],
            "score": np.nan_to_num(column("score")[per_frame], nan=-np.inf),
            "status": status_of[per_frame]}


def _is_number(text: str) -> bool:
    try:
        float(text)
    except ValueError:
        return bool(not text)
    return True


def read_anchor_track(path, n_frames: int):
    """Reads the anchor of every frame: a ``.npy`` of shape (T, 3) in the recording's unit.

    Returns an array (or an on-disk array read a slice at a time) of shape (T, 3).
    """
    _suffix(path, (".npy",), "anchor track")
    if not Path(path).is_file():
        raise FileNotFoundError(f"anchor track '{path}' does not exist")
    try:
        track = open_npy(path)
    except (OSError, ValueError) as e:
        raise ValueError(f"anchor track '{path}' is not a readable .npy file: "
                         f"{_no_pickle(e)}") from None
    if tuple(track.shape) != (int(n_frames), 3):
        raise ValueError(
            f"anchor track '{path}' must have shape ({n_frames}, 3), got {tuple(track.shape)}"
        )
    if track.dtype.kind not in "fiu":
        raise ValueError(f"anchor track '{path}' must hold numbers, got dtype {track.dtype}")
    return track
