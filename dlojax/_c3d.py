"""C3D motion-capture files through the optional ``ezc3d`` reader (``dlojax[c3d]``).

C3D conventions handled here: the unit of positions is declared in ``POINT:UNITS``
(usually mm); a point's residual is negative where the point is missing, 0 where it was
computed (e.g. gap-filled) and positive where it was measured; many writers also zero the
coordinates of a missing point.
"""

from __future__ import annotations

import numpy as np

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
    try:
        return ezc3d.c3d(str(path))
    except Exception as e:  # ezc3d raises bare RuntimeErrors on malformed files
        raise ValueError(f"'{path}' is not a readable C3D file ({e})") from None


def _unit(c, path) -> float:
    val = c["parameters"]["POINT"].get("UNITS", {}).get("value", [])
    name = (val[0] if len(val) else "mm").strip().lower()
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
    labels = list(c["parameters"]["POINT"]["LABELS"]["value"])
    slots = [i for i, lab in enumerate(labels) if lab.startswith("slot_")]
    slots.sort(key=lambda i: int(labels[i][5:]))
    pts = np.asarray(c["data"]["points"], np.float64)[:3, slots]  # (3, N, T)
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
        out["status"] = flag["status"].round().astype(np.int32)
        out["ok"] = flag["ok"] > 0.5
        out["confidence"] = flag["confidence"]
        out["score"] = np.where(np.isnan(flag["score"]), -np.inf, flag["score"])
    return out
