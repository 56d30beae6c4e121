"""C3D motion-capture files through the optional ``ezc3d`` reader (``dlojax[c3d]``).

C3D conventions handled here: the unit of positions is declared in ``POINT:UNITS``
(usually mm); a point's residual is negative where the point is missing, 0 where it was
computed (e.g. gap-filled) and positive where it was measured; many writers also zero the
coordinates of a missing point.
"""

from __future__ import annotations

import re
import struct

import numpy as np

from dlojax._ondisk import looks_like

HINT = 'C3D files need the optional reader: pip install "dlojax[c3d]"'
UNITS = {"m": 1.0, "cm": 1e-2, "mm": 1e-3}


def require():
    """The ``ezc3d`` module, or a ValueError that says how to install it."""
    try:
        import ezc3d
    except ImportError:
        raise ValueError(HINT) from None
    return ezc3d


def _open(path):
    ezc3d = require()
    seen = looks_like(path)
    if seen not in (None, "a C3D file"):
        why = "it is empty" if seen == "empty" else f"it looks like {seen}"
        raise ValueError(f"'{path}' is not a readable C3D file ({why})")
    damage = _damage(path)
    if damage:
        raise ValueError(f"'{path}' is not a readable C3D file ({damage})")
    try:
        return ezc3d.c3d(str(path))
    except Exception as e:  # ezc3d raises bare RuntimeErrors on malformed files
        # its messages end in advice to its own callers ("set ignoreBadFormatting")
        why = " ".join(str(e).split(". If you want")[0].replace(": iostream error", "").split())
        raise ValueError(f"'{path}' is not a readable C3D file ({why or type(e).__name__})"
                         ) from None


# Parameters ezc3d reads as numbers: given as characters, they crash it.
_NUMERIC = {"POINT": ("USED", "SCALE", "RATE", "DATA_START", "FRAMES"),
            "ANALOG": ("USED", "GEN_SCALE", "RATE", "BITS"),
            "FORCE_PLATFORM": ("USED", "TYPE", "ZERO"),
            "ROTATION": ("USED", "DATA_START", "RATE", "RATIO")}


def _damage(path) -> str | None:
    """What is wrong with the structure of a C3D file's header and parameter section, or
    None: checked before ezc3d reads it, since ezc3d trusts the sizes and types a file
    gives and crashes the process (a segmentation fault) on some damaged ones.

    The parameter section (C3D: ``(block - 1) * 512``, block in the header's first byte)
    starts with 4 bytes (its block count in the third, the processor type, 84-86, in the
    fourth), then entries: a name length (int8, < 0 locked, 0 ends), a group id (int8,
    < 0 a group, > 0 a parameter of that group), the name, an int16 offset from itself to
    the next entry (0: the last); a group then has a description (a length byte and the
    text), a parameter a type (-1 char, 1 byte, 2 int16, 4 float), a dimension count (at
    most 7), the dimensions (bytes), its data and a description.
    """
    try:
        with open(path, "rb") as f:
            head = f.read(512)
            if len(head) < 512 or head[1] != 0x50 or head[0] < 2:
                return "its header block is cut short or not a C3D header"
            f.seek((head[0] - 1) * 512)
            start = f.read(4)
            if len(start) < 4 or start[3] not in (84, 85, 86):
                return "its parameter section is cut short or damaged (no processor type)"
            params = start + f.read(max(start[2], 1) * 512 - 4)
    except OSError as e:
        return str(e)
    if len(params) < max(start[2], 1) * 512:
        return "it is truncated inside its parameter section"
    int16 = ">h" if start[3] == 86 else "<h"
    groups, kinds = {}, []
    p, n = 4, len(params)
    while p + 2 <= n:
        name_len, group = struct.unpack("bb", params[p:p + 2])
        if name_len == 0:
            break
        q = p + 2 + abs(name_len)
        if q + 2 > n:
            return _damaged_at(head, p)
        name = params[p + 2:q].decode("latin-1").upper()
        step = struct.unpack(int16, params[q:q + 2])[0]
        end = q + step if step else n
        if step < 0 or end > n:
            return _damaged_at(head, p)
        r = q + 2
        if group < 0:  # a group: its description inside its entry
            if r + 1 > end or r + 1 + params[r] > end:
                return _damaged_at(head, p)
            groups[-group] = name
        elif group > 0:  # a parameter: its data and description inside its entry
            if r + 2 > end:
                return _damaged_at(head, p)
            kind, dims = struct.unpack("bB", params[r:r + 2])
            if kind not in (-1, 1, 2, 4) or dims > 7 or r + 2 + dims > end:
                return _damaged_at(head, p)
            size = abs(kind) * int(np.prod(list(params[r + 2:r + 2 + dims]), dtype=np.int64))
            at = r + 2 + dims + size
            if at + 1 > end or at + 1 + params[at] > end:
                return _damaged_at(head, p)
            kinds.append((group, name, kind, p, params[at - size:at]))
        if not step:
            break
        p = end
    named = {}
    for group, name, kind, at, data in kinds:
        if kind == -1 and name in _NUMERIC.get(groups.get(group), ()):
            return (f"its parameter {groups[group]}:{name} is characters, not a number "
                    f"(damaged at byte {(head[0] - 1) * 512 + at})")
        named[(groups.get(group), name)] = (kind, data)
    kind, data = named.get(("ANALOG", "USED"), (0, b""))
    analogs = struct.unpack(int16, data[:2])[0] if kind == 2 and len(data) >= 2 else 0
    lacks = [k for k in ("SCALE", "OFFSET") if ("ANALOG", k) not in named]
    if analogs > 0 and lacks:  # ezc3d scales every analog channel by them
        return (f"it has {analogs} analog channels but no parameter "
                f"{' or '.join('ANALOG:' + k for k in lacks)}")
    return None


def _damaged_at(head, p) -> str:
    return f"its parameter section is damaged at byte {(head[0] - 1) * 512 + p}"


def _declared_frames(path) -> int | None:
    """The number of frames the file's own header announces (its first and last frame,
    16-bit words 4 and 5 of the header block, in the byte order its parameter block names);
    None where it cannot say (more than 65535 frames are counted elsewhere)."""
    try:
        with open(path, "rb") as f:
            head = f.read(512)
            f.seek(max(head[0] - 1, 0) * 512)
            processor = f.read(4)[3] - 83  # 1 Intel, 2 DEC (both little-endian), 3 MIPS
    except (OSError, IndexError):
        return None
    first, last = struct.unpack(">HH" if processor == 3 else "<HH", head[6:10])
    return last - first + 1 if 0 < first <= last < 65535 else None


def _check_frames(c, path, t: int) -> None:
    """A ValueError where ezc3d read fewer frames than the header announces (it reads a
    file cut short without a word, as a shorter recording)."""
    declared = _declared_frames(path)
    if declared is not None and t < declared:
        raise ValueError(f"'{path}' holds {t} frames, but its header announces {declared}: "
                         "the file is truncated, or its header damaged")


def _unit(c, path) -> float:
    val = c["parameters"]["POINT"].get("UNITS", {}).get("value", [])
    name = str(val[0] if len(val) else "mm").strip().lower()
    if name not in UNITS:
        raise ValueError(f"'{path}': unknown C3D POINT:UNITS {name!r}")
    return UNITS[name]


def _frames(c, t):
    first = int(c["header"]["points"]["first_frame"])
    return np.arange(first, first + t, dtype=np.int64)


def read_points(path):
    """All point channels as unlabelled detections.

    Returns:
        ``(xyz, frames, to_metres, rate)``: float (T, M, 3) in the file's unit with NaN
        rows for missing points, int64 (T,) frame numbers, metres per file unit, and the
        frame rate in Hz (None if the file says 0).
    """
    c = _open(path)
    pts = np.asarray(c["data"]["points"], dtype=np.float64)  # (4, M, T)
    _check_frames(c, path, pts.shape[-1])
    xyz = np.transpose(pts[:3], (2, 1, 0)).copy()  # (T, M, 3)
    res = np.asarray(c["data"]["meta_points"]["residuals"])[0].T  # (T, M)
    xyz[(res < 0) | np.all(xyz == 0.0, axis=-1)] = np.nan
    rate = float(c["header"]["points"]["frame_rate"]) or None
    return xyz, _frames(c, xyz.shape[0]), _unit(c, path), rate


FLAG_CHANNELS = ("status", "ok", "confidence", "score")
"""Analog channels of a labelled C3D file, one sample a frame: the frame's status code
(its names in the parameter ``DLOJAX:STATUS_NAMES``, code k the k-th), 1 where the frame
was labelled, the chain's confidence and its score (nats; NaN where no chain)."""


def write(path, xyz_m, residual, labels, frames, rate, analogs=None, status_names=None):
    """Writes points (T, P, 3) given in metres as a C3D file in millimetres.

    Args:
        residual: (T, P) C3D residuals: < 0 missing, 0 computed, > 0 measured.
        labels: P point names.
        frames: frame numbers (the first one is kept); rate: Hz (default 100).
        analogs: None, or a dict of channel name -> (T,) values, written as analog
            channels at the point rate (one sample a frame).
        status_names: names of the status codes, kept in ``DLOJAX:STATUS_NAMES``.
    """
    ezc3d = require()
    t, p, _ = xyz_m.shape
    valid = np.asarray(residual) >= 0
    c = ezc3d.c3d()
    c["parameters"]["POINT"]["RATE"]["value"] = [float(rate or 100.0)]
    if analogs:
        c["parameters"]["ANALOG"]["RATE"]["value"] = [float(rate or 100.0)]
        c["parameters"]["ANALOG"]["LABELS"]["value"] = tuple(analogs)
        c["parameters"]["ANALOG"]["UNITS"]["value"] = ("",) * len(analogs)
        c["data"]["analogs"] = np.asarray(list(analogs.values()), np.float64)[None]
    if status_names:
        c.add_parameter("DLOJAX", "STATUS_NAMES", list(status_names))
    c["parameters"]["POINT"]["LABELS"]["value"] = tuple(labels)
    c["parameters"]["POINT"]["UNITS"]["value"] = ["mm"]
    data = np.zeros((4, p, t))
    data[:3] = np.transpose(np.where(valid[..., None], xyz_m * 1e3, 0.0), (2, 1, 0))
    data[3] = 1.0
    c["data"]["points"] = data
    c["data"]["meta_points"] = {
        "residuals": np.asarray(residual, dtype=np.float64).T[None],
        "camera_masks": np.zeros((7, p, t), dtype=bool),
    }
    if len(frames):
        c["header"]["points"]["first_frame"] = int(frames[0])
    try:
        c.write(str(path))
    except Exception as e:
        raise OSError(f"could not write C3D file '{path}' ({e})") from None


def read_labelled(path) -> dict[str, np.ndarray]:
    """The points named ``slot_XX`` of a labelled C3D file, in slot order, in metres.

    Returns a dict with ``frame`` (T,), ``markers`` (T, N, 3) (NaN where missing),
    ``observed`` (T, N) (residual > 0), ``ok`` (T,) (no slot missing), ``slot_names``.
    """
    c = _open(path)
    try:
        return _labelled(c, path)
    except (IndexError, KeyError, TypeError, AttributeError) as e:  # ezc3d's arrays, as read
        raise ValueError(f"'{path}': its points or analog channels do not match its "
                         f"parameters ({type(e).__name__})") from None


def _labelled(c, path) -> dict[str, np.ndarray]:
    labels = [str(lab) for lab in c["parameters"]["POINT"].get("LABELS", {}).get("value", [])]
    slots = [i for i, lab in enumerate(labels) if re.fullmatch(r"slot_\d+", lab.strip())]
    if not slots:
        shown = ", ".join(labels[:4]) + (", ..." if len(labels) > 4 else "")
        raise ValueError(f"'{path}' is not a labelled C3D file: it has no points named "
                         f"slot_00, slot_01, ... (its points: {shown or 'none'})")
    slots.sort(key=lambda i: int(labels[i].strip()[5:]))
    pts = np.asarray(c["data"]["points"], np.float64)
    _check_frames(c, path, pts.shape[-1])
    pts = pts[:3, slots]  # (3, N, T)
    res = np.asarray(c["data"]["meta_points"]["residuals"])[0, slots].T
    markers = np.transpose(pts, (2, 1, 0)) * _unit(c, path)
    markers[res < 0] = np.nan
    out = {"frame": _frames(c, markers.shape[0]), "markers": markers, "observed": res > 0,
           "ok": np.all(res >= 0, axis=1), "slot_names": np.array([labels[i] for i in slots]),
           "rate": np.float64(c["header"]["points"]["frame_rate"])}
    names = list(c["parameters"].get("ANALOG", {}).get("LABELS", {}).get("value", []))
    if all(ch in names for ch in FLAG_CHANNELS):  # written by dlojax: the frames' flags
        a = np.asarray(c["data"]["analogs"], np.float64)[0]
        per = a.shape[-1] // max(markers.shape[0], 1)  # samples a frame
        flag = {ch: a[names.index(ch), ::max(per, 1)][: markers.shape[0]] for ch in FLAG_CHANNELS}
        if any(f.shape != (markers.shape[0],) for f in flag.values()):
            raise ValueError(f"'{path}': its analog channels {', '.join(FLAG_CHANNELS)} hold "
                             f"{a.shape[-1]} samples for {markers.shape[0]} frames")
        out["status"] = flag["status"].round().astype(np.int32)
        out["ok"] = flag["ok"] > 0.5
        out["confidence"] = flag["confidence"]
        out["score"] = np.where(np.isnan(flag["score"]), -np.inf, flag["score"])
    return out
