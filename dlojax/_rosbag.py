"""ROS bags in and out through the optional pure-Python ``rosbags`` library (``dlojax[ros]``).

No ROS installation is needed: ``rosbags`` reads and writes ROS 1 bags (``.bag``) and
ROS 2 bags (a bag folder holding ``metadata.yaml``, or one ``.db3`` / ``.mcap`` storage
file) with the message definitions they carry.

Recordings: one message of a topic is one frame; its detections fill the frame's rows in
message order and frames are padded with NaN rows to the most detections a frame has.
Read are ``geometry_msgs/msg/PoseArray`` (each pose's position),
``visualization_msgs/msg/MarkerArray`` (each added marker's position; the points of a
POINTS, SPHERE_LIST or CUBE_LIST marker, placed by its pose) and
``sensor_msgs/msg/PointCloud2`` (its float ``x``, ``y``, ``z`` fields; points whose three
coordinates are NaN, as unorganised clouds mark invalid points, are no detections). ROS
positions are metres (REP 103). A frame's stamp is its message's header stamp (a
MarkerArray's first marker's) where every message of the topic has a nonzero one, else the
bag's receive times.

Estimates: per frame a ``nav_msgs/msg/Path`` of the centerline on :data:`CURVE_TOPIC` (each
pose turned to point its x axis along the curve) and a ``geometry_msgs/msg/PoseArray`` of
the N markers on :data:`MARKERS_TOPIC`, stamped with the input's stamps, in a frame_id of
the caller's; a frame not labelled gets empty messages, so that every frame has its pair.
"""

from __future__ import annotations

import os
import shutil
from pathlib import Path
from types import SimpleNamespace
from typing import NamedTuple

import numpy as np

from dlojax._ondisk import looks_like

HINT = 'ROS bags need the optional reader: pip install "dlojax[ros]"'
FORMATS = (".bag", ".db3", ".mcap")
"""File extensions of ROS bags: ROS 1 ``.bag``; ROS 2 storage files ``.db3`` (SQLite) and
``.mcap``. A folder holding ``metadata.yaml`` is a ROS 2 bag too."""

POSE_ARRAY = "geometry_msgs/msg/PoseArray"
MARKER_ARRAY = "visualization_msgs/msg/MarkerArray"
POINT_CLOUD = "sensor_msgs/msg/PointCloud2"
POINT_TYPES = (POSE_ARRAY, MARKER_ARRAY, POINT_CLOUD)
"""Message types read as a frame of detections."""

CURVE_TOPIC = "/dlojax/curve"
MARKERS_TOPIC = "/dlojax/markers"

_MAGIC = {".bag": (b"#ROSBAG V2.0\n", "a ROS 1 bag"), ".mcap": (b"\x89MCAP0\r\n", "an MCAP file"),
          ".db3": (b"SQLite format 3\x00", "an SQLite (.db3) file")}
_LIST_MARKERS = (6, 7, 8)  # Marker.CUBE_LIST, SPHERE_LIST, POINTS: positions in .points
_CLOUD_FLOATS = {7: "f4", 8: "f8"}  # PointField.FLOAT32, FLOAT64


def require():
    """The ``rosbags`` modules used here (a namespace), or a ValueError saying how to get
    them."""
    try:
        from rosbags import rosbag1, rosbag2
        from rosbags.highlevel import AnyReader
        from rosbags.typesys import Stores, get_typestore
    except ImportError:
        raise ValueError(HINT) from None

    return SimpleNamespace(AnyReader=AnyReader, rosbag1=rosbag1, rosbag2=rosbag2,
                           Stores=Stores, get_typestore=get_typestore)


def is_bag(path) -> bool:
    """Whether ``path`` names a ROS bag: a ``.bag``, ``.db3`` or ``.mcap`` file name, or a
    folder (a ROS 2 bag's)."""
    return Path(path).suffix.lower() in FORMATS or Path(path).is_dir()


class TopicError(ValueError):
    """A topic missing, or not given among several; ``details`` holds one line per topic
    of the bag (name, type, messages), which ``str`` shows below the first line."""

    def __init__(self, message: str, details=()):
        self.details = tuple(details)
        super().__init__("\n".join([message, *(f"  {d}" for d in self.details)]))


class BagPoints(NamedTuple):
    """A topic of a bag read as a recording.

    Attributes:
        points: float64 (T, M, 3) metres, NaN rows where a frame has fewer detections.
        stamps: int64 (T,) each frame's stamp, nanoseconds since the epoch.
        rate: frames per second from the median interval between stamps, or None.
        topic, msgtype: what was read.
    """

    points: np.ndarray
    stamps: np.ndarray
    rate: float | None
    topic: str
    msgtype: str


# --------------------------------------------------------------------------- opening


def _check_file(path) -> None:
    """A ValueError where ``path`` (a bag file) does not start as its extension says."""
    want, what = _MAGIC[Path(path).suffix.lower()]
    with open(path, "rb") as f:
        head = f.read(16)
    if head.startswith(want):
        if Path(path).suffix.lower() == ".db3":
            _check_sqlite_size(path)
        return
    other = next((name for m, name in _MAGIC.values() if head.startswith(m)), None)
    if other is not None:
        why = f"it looks like {other}"
    elif head.startswith(b"#ROSBAG V"):
        why = f"it is a ROS 1 bag of format {head[9:12].decode('latin-1')!r}; rosbags reads 2.0"
    elif not head:
        why = "it is empty"
    elif looks_like(path) is not None:
        why = f"it looks like {looks_like(path)}"
    else:
        why = f"it does not start as {what} does"
    raise ValueError(f"'{path}' is not a readable ROS bag ({why})")


def _check_sqlite_size(path) -> None:
    """A ValueError where an SQLite file is shorter than the pages its header announces
    (SQLite reads such a file cut short without a word). Header: the page size at bytes
    16-17 (1 for 65536), the page count at 28-31, valid where the change counter (24-27)
    equals the version-valid-for number (92-95)."""
    with open(path, "rb") as f:
        head = f.read(100)
    if len(head) < 100:
        raise ValueError(f"'{path}' is not a readable ROS bag (its SQLite header is cut short)")
    size = int.from_bytes(head[16:18], "big")
    size = 65536 if size == 1 else size
    pages = int.from_bytes(head[28:32], "big")
    if head[24:28] == head[92:96] and pages and os.path.getsize(path) < pages * size:
        raise ValueError(f"'{path}' is not a readable ROS bag (it is truncated: its SQLite "
                         f"header announces {pages} pages of {size} bytes, it holds "
                         f"{os.path.getsize(path)} bytes)")


def _open(path, ros):
    """An opened ``AnyReader`` on the bag at ``path``; ValueErrors name the file."""
    p = Path(path)
    if p.is_dir():
        if not (p / "metadata.yaml").is_file():
            raise ValueError(f"'{path}' is a folder without metadata.yaml, not a ROS 2 bag")
    elif not p.is_file():
        raise FileNotFoundError(f"input file '{path}' does not exist")
    else:
        _check_file(p)
    # a ROS 2 bag that carries no message definitions (Humble's .db3) is read with Humble's
    reader = ros.AnyReader([p], default_typestore=ros.get_typestore(ros.Stores.ROS2_HUMBLE))
    try:
        reader.open()
    except Exception as e:  # rosbags and its storage libraries raise many kinds
        raise ValueError(f"'{path}' is not a readable ROS bag ({_why(e)})") from None
    return reader


def _why(e: BaseException) -> str:
    # rosbags re-raises with the args of the error it caught: their text, not their tuple
    text = " ".join(" ".join(str(a) for a in e.args).split()) or type(e).__name__
    return text if len(text) <= 160 else text[:157] + "..."


def _topic_lines(topics) -> list[str]:
    return [f"{name}  {info.msgtype}  {info.msgcount} message{'s' * (info.msgcount != 1)}"
            for name, info in sorted(topics.items())]


def _pick_topic(path, topics, topic):
    """The (name, msgtype) to read: ``topic``, or the one topic of a type dlojax reads."""
    lines = _topic_lines(topics)
    if topic is not None:
        if topic not in topics:
            raise TopicError(f"'{path}' has no topic {topic!r}; its topics:" if topics else
                             f"'{path}' has no topic {topic!r}; it has no topics", lines)
        msgtype = topics[topic].msgtype
        if msgtype not in POINT_TYPES:
            raise ValueError(f"'{path}': topic {topic!r} holds {msgtype} messages; dlojax "
                             f"reads {', '.join(POINT_TYPES)}")
        return topic, msgtype
    fit = [name for name, info in topics.items() if info.msgtype in POINT_TYPES]
    if len(fit) == 1:
        return fit[0], topics[fit[0]].msgtype
    if not fit:
        raise TopicError(f"'{path}' has no topic of {', '.join(POINT_TYPES)} messages"
                         + ("; its topics:" if topics else " (it has no topics)"), lines)
    raise TopicError(f"'{path}' has {len(fit)} topics of detections; give one with "
                     "--topic:", _topic_lines({k: topics[k] for k in fit}))


# --------------------------------------------------------------------------- messages


def _stamp(header) -> int:
    return int(header.stamp.sec) * 1_000_000_000 + int(header.stamp.nanosec)


def _xyz(v) -> tuple[float, float, float]:
    return (float(v.x), float(v.y), float(v.z))


def _rotate(q, p: np.ndarray) -> np.ndarray:
    """Points ``p`` (K, 3) turned by the quaternion ``q`` (a zero one, ROS 1's default,
    as the identity)."""
    x, y, z, w = float(q.x), float(q.y), float(q.z), float(q.w)
    n = np.sqrt(x * x + y * y + z * z + w * w)
    if not n > 1e-12:
        return p
    x, y, z, w = x / n, y / n, z / n, w / n
    r = np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                  [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                  [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])
    return p @ r.T


def _pose_array(msg):
    pts = np.array([_xyz(p.position) for p in msg.poses], np.float64).reshape(-1, 3)
    return pts, _stamp(msg.header)


def _marker_array(msg):
    out, stamp = [], None
    for m in msg.markers:
        if int(m.action) != 0:  # ADD (= MODIFY); DELETE and DELETEALL carry no position
            continue
        stamp = _stamp(m.header) if stamp is None else stamp
        at = np.array([_xyz(m.pose.position)])
        if int(m.type) in _LIST_MARKERS:
            listed = np.array([_xyz(p) for p in m.points], np.float64).reshape(-1, 3)
            out.append(_rotate(m.pose.orientation, listed) + at)
        else:
            out.append(at)
    pts = np.concatenate(out) if out else np.zeros((0, 3))
    return pts, (0 if stamp is None else stamp)


def _point_cloud(msg):
    fields = {f.name: f for f in msg.fields}
    if not all(a in fields for a in "xyz"):
        raise ValueError(f"a PointCloud2 without x, y, z fields (its fields: "
                         f"{', '.join(fields) or 'none'})")
    kinds = {a: int(fields[a].datatype) for a in "xyz"}
    if any(k not in _CLOUD_FLOATS for k in kinds.values()):
        raise ValueError(f"PointCloud2 fields x, y, z of datatypes {sorted(set(kinds.values()))}; "
                         "dlojax reads float32 (7) and float64 (8)")
    step, width, height = int(msg.point_step), int(msg.width), int(msg.height)
    row_step, data = int(msg.row_step), np.asarray(msg.data, np.uint8)
    order = ">" if msg.is_bigendian else "<"
    offsets = [int(fields[a].offset) for a in "xyz"]
    sizes = [int(_CLOUD_FLOATS[kinds[a]][1]) for a in "xyz"]
    if width * height and (max(o + s for o, s in zip(offsets, sizes, strict=True)) > step
                           or width * step > row_step or data.size < height * row_step):
        raise ValueError(f"a PointCloud2 of {height} x {width} points ({step} bytes a point, "
                         f"{row_step} a row) in {data.size} bytes of data")
    dtype = np.dtype({"names": list("xyz"), "itemsize": max(step, 1),
                      "formats": [order + _CLOUD_FLOATS[kinds[a]] for a in "xyz"],
                      "offsets": offsets})
    rows = [np.frombuffer(data[r * row_step:r * row_step + width * step].tobytes(), dtype)
            for r in range(height if width else 0)]
    cloud = np.concatenate(rows) if rows else np.zeros(0, dtype)
    pts = np.stack([cloud[a].astype(np.float64) for a in "xyz"], -1).reshape(-1, 3)
    return pts[~np.all(np.isnan(pts), axis=-1)], _stamp(msg.header)


_DECODE = {POSE_ARRAY: _pose_array, MARKER_ARRAY: _marker_array, POINT_CLOUD: _point_cloud}


def _messages(path, reader, topic):
    """(message, receive time ns, index) of ``topic``, deserialized; ValueErrors name the
    file and the message."""
    conns = [c for c in reader.connections if c.topic == topic]
    k = 0
    try:
        for conn, t, raw in reader.messages(connections=conns):
            yield reader.deserialize(raw, conn.msgtype), int(t), k
            k += 1
    except Exception as e:
        raise ValueError(f"'{path}': message {k} of topic {topic!r} cannot be read "
                         f"({_why(e)})") from None


def frame_rate(stamps) -> float | None:
    """Frames per second from the median positive interval of ``stamps`` (ns), or None."""
    d = np.diff(np.asarray(stamps, np.int64))
    d = d[d > 0]
    return float(1e9 / np.median(d)) if d.size else None


def read_points(path, topic=None) -> BagPoints:
    """Reads one topic of a bag as a recording (see the module's description).

    Args:
        path: ``.bag``, ``.db3``, ``.mcap`` or a ROS 2 bag folder.
        topic: the topic to read; None: the bag's only topic of a type read
            (:data:`POINT_TYPES`).

    Raises:
        FileNotFoundError: no such file. ValueError (:class:`TopicError` for a topic
        missing or not given among several): anything wrong with the bag.
    """
    ros = require_for(path)
    reader = _open(path, ros)
    try:
        name, msgtype = _pick_topic(path, reader.topics, topic)
        decode = _DECODE[msgtype]
        frames, stamps, received = [], [], []
        for msg, t, k in _messages(path, reader, name):
            try:
                pts, stamp = decode(msg)
            except (ValueError, AttributeError, TypeError) as e:
                raise ValueError(f"'{path}': message {k} of topic {name!r}: {_why(e)}") from None
            frames.append(pts)
            stamps.append(stamp)
            received.append(t)
    finally:
        reader.close()
    if not frames:
        raise ValueError(f"'{path}': topic {name!r} holds no messages")
    m = max(len(p) for p in frames)
    if m == 0:
        raise ValueError(f"'{path}': topic {name!r} holds {len(frames)} messages and no "
                         "detection in any")
    stamps = np.asarray(stamps if all(stamps) else received, np.int64)
    return BagPoints(_padded(frames), stamps, frame_rate(stamps), name, msgtype)


def require_for(path):
    """:func:`require`, its message naming ``path``."""
    try:
        return require()
    except ValueError:
        raise ValueError(f"'{path}': {HINT}") from None


# --------------------------------------------------------------------------- estimates


def read_estimate(path) -> dict[str, np.ndarray]:
    """An estimate written by :class:`EstimateBagWriter`, back into arrays.

    Returns ``frame`` (T,) (the messages' order, 0..T-1), ``stamp`` int64 (T,) ns,
    ``markers`` (T, N, 3) and ``curve`` (T, S, 3) in metres (NaN in a frame written
    empty), ``ok`` (T,) (the frame has its markers), ``frame_id`` and ``units`` ("m").
    """
    ros = require_for(path)
    reader = _open(path, ros)
    try:
        topics = reader.topics
        if MARKERS_TOPIC not in topics or topics[MARKERS_TOPIC].msgtype != POSE_ARRAY:
            raise TopicError(f"'{path}' is not an estimate written by dlojax: it has no "
                             f"{POSE_ARRAY} topic {MARKERS_TOPIC}; its topics:",
                             _topic_lines(topics))
        markers, stamps, frame_id = [], [], ""
        for msg, _, _ in _messages(path, reader, MARKERS_TOPIC):
            markers.append(_pose_array(msg)[0])
            stamps.append(_stamp(msg.header))
            frame_id = frame_id or str(msg.header.frame_id)
        curve = []
        if topics.get(CURVE_TOPIC) is not None:
            curve = [np.array([_xyz(p.pose.position) for p in msg.poses]).reshape(-1, 3)
                     for msg, _, _ in _messages(path, reader, CURVE_TOPIC)]
    finally:
        reader.close()
    t = len(markers)
    out = {"frame": np.arange(t, dtype=np.int64), "stamp": np.asarray(stamps, np.int64),
           "markers": _padded(markers), "ok": np.array([len(p) > 0 for p in markers], bool),
           "frame_id": np.array(frame_id), "units": np.array("m")}
    if curve:
        if len(curve) != t:
            raise ValueError(f"'{path}': {len(curve)} messages on {CURVE_TOPIC}, {t} on "
                             f"{MARKERS_TOPIC}")
        out["curve"] = _padded(curve)
    return out


def _padded(rows: list) -> np.ndarray:
    """(K_i, 3) rows, one list item a frame, as (T, max K_i, 3), NaN rows after each."""
    out = np.full((len(rows), max((len(r) for r in rows), default=0), 3), np.nan)
    for i, r in enumerate(rows):
        out[i, :len(r)] = r
    return out


def _along(curve: np.ndarray) -> np.ndarray:
    """(S, 4) quaternions x, y, z, w turning the x axis onto the tangent of ``curve``
    (S, 3): the shortest rotation, a half turn about z where the tangent is -x."""
    t = np.gradient(curve, axis=0) if len(curve) > 1 else np.zeros_like(curve)
    n = np.linalg.norm(t, axis=-1, keepdims=True)
    t = np.where(n > 0, t / np.where(n > 0, n, 1.0), [1.0, 0.0, 0.0])
    q = np.stack([np.zeros(len(t)), -t[:, 2], t[:, 1], 1.0 + t[:, 0]], -1)
    q[q[:, 3] < 1e-9] = (0.0, 0.0, 1.0, 0.0)
    return q / np.linalg.norm(q, axis=-1, keepdims=True)


class EstimateBagWriter:
    """Writes an estimate into a ROS bag frame chunk by frame chunk, under a temporary
    name next to ``path`` that is renamed when whole (:meth:`close`); :meth:`abort`
    removes it. The interface of :class:`dlojax.io.EstimateWriter` (a bag is not resumed:
    :meth:`commit` records nothing, :meth:`keep` removes what was written).

    Args:
        path: ``.bag`` (ROS 1) or ``.db3`` / ``.mcap`` (ROS 2, one storage file).
        n_frames, n_markers: T and N.
        stamps: int64 (T,) each frame's stamp (ns, checked by
            :func:`dlojax.io.open_estimate_writer`), or None: the frames stamped from 0 s
            at ``rate`` (frame numbers ``frames`` relative to the first).
        rate: frames per second where ``stamps`` is None (None: 100).
        frame_id: the ``header.frame_id`` of every message.
    """

    run_key = None
    pos = 0

    def __init__(self, path, n_frames, n_markers, frames, stamps=None, rate=None,
                 frame_id="world", resume=False):
        self.path, self.ext = Path(path), Path(path).suffix.lower()
        if self.ext not in FORMATS:
            raise ValueError(f"'{path}' is no ROS bag name; use one of {', '.join(FORMATS)}")
        if resume:
            raise ValueError("a ROS bag output cannot be resumed: write .npz to resume, "
                             "and convert after")
        if not self.path.parent.is_dir():
            raise FileNotFoundError(f"output folder '{self.path.parent}' does not exist")
        if not isinstance(frame_id, str) or not frame_id.strip():
            raise ValueError(f"frame_id must be a non-empty string, got {frame_id!r}")
        self.ros = require_for(path)
        self.t, self.n, self.frame_id = int(n_frames), int(n_markers), frame_id
        frames = np.asarray(frames, np.int64)
        if stamps is None:
            step = 1e9 / float(rate or 100.0)
            stamps = np.round((frames - (frames[0] if frames.size else 0)) * step)
        self.stamps = np.asarray(stamps, np.int64)
        self._partial = self.path.with_name(f".{self.path.stem}.partial{self.path.suffix}")
        self._folder = self.path.with_name(f".{self.path.name}.partial.d")  # ROS 2's
        self.abort()  # an earlier run's leftovers
        ros = self.ros
        if self.ext == ".bag":
            self.ts = ros.get_typestore(ros.Stores.ROS1_NOETIC)
            self._w = ros.rosbag1.Writer(self._partial)
            self._serialize = self.ts.serialize_ros1
        else:
            self.ts = ros.get_typestore(ros.Stores.LATEST)
            plugin = (ros.rosbag2.StoragePlugin.MCAP if self.ext == ".mcap"
                      else ros.rosbag2.StoragePlugin.SQLITE3)
            self._w = ros.rosbag2.Writer(self._folder, version=9, storage_plugin=plugin)
            self._serialize = self.ts.serialize_cdr
        self._w.open()
        self._curve = self._w.add_connection(CURVE_TOPIC, "nav_msgs/msg/Path", typestore=self.ts)
        self._markers = self._w.add_connection(MARKERS_TOPIC, POSE_ARRAY, typestore=self.ts)

    def _header(self, k: int):
        types, stamp = self.ts.types, int(self.stamps[k])
        header = types["std_msgs/msg/Header"]
        seq = {"seq": k} if "seq" in header.__dataclass_fields__ else {}
        time = types["builtin_interfaces/msg/Time"](sec=stamp // 1_000_000_000,
                                                     nanosec=stamp % 1_000_000_000)
        return header(stamp=time, frame_id=self.frame_id, **seq)

    def _poses(self, xyz, quat=None):
        types = self.ts.types
        point, rot = types["geometry_msgs/msg/Point"], types["geometry_msgs/msg/Quaternion"]
        pose = types["geometry_msgs/msg/Pose"]
        quat = np.tile([0.0, 0.0, 0.0, 1.0], (len(xyz), 1)) if quat is None else quat
        return [pose(position=point(x=float(a), y=float(b), z=float(c)),
                     orientation=rot(x=float(q[0]), y=float(q[1]), z=float(q[2]), w=float(q[3])))
                for (a, b, c), q in zip(xyz, quat, strict=True)]

    def write(self, est, points=None, lines=None) -> None:
        """Appends the next K frames (``est``: the :class:`dlojax.spec.Estimate` fields,
        positions in metres; ``points`` and ``lines`` are not written to a bag)."""
        from dlojax.status import FrameStatus

        e = {k: np.asarray(getattr(est, k) if hasattr(est, k) else est[k])
             for k in ("markers", "curve", "ok", "status")}
        k = e["ok"].shape[0]
        if self.pos + k > self.t:
            raise ValueError(f"more frames written than the {self.t} announced")
        # a frame in doubt keeps its chain, as in the CSV and C3D outputs
        labelled = e["ok"] | (e["status"] == FrameStatus.IN_DOUBT)
        types = self.ts.types
        for i in range(k):
            f = self.pos + i
            header, stamp = self._header(f), int(self.stamps[f])
            markers, curve = e["markers"][i], e["curve"][i]
            show = bool(labelled[i]) and np.isfinite(markers).all() and np.isfinite(curve).all()
            poses = self._poses(markers) if show else []
            msg = types[POSE_ARRAY](header=header, poses=poses)
            self._w.write(self._markers, stamp, self._serialize(msg, POSE_ARRAY))
            stamped = types["geometry_msgs/msg/PoseStamped"]
            path = [stamped(header=header, pose=p)
                    for p in (self._poses(curve, _along(curve)) if show else [])]
            msg = types["nav_msgs/msg/Path"](header=header, poses=path)
            self._w.write(self._curve, stamp, self._serialize(msg, "nav_msgs/msg/Path"))
        self.pos += k

    def commit(self, state=None) -> None:
        """Nothing to record: a bag output is not resumed."""

    def resumed_state(self):
        return None

    def keep(self) -> None:
        """A bag cannot be resumed: what was written is removed."""
        self.abort()

    def close(self) -> None:
        if self.pos != self.t:
            self.abort()
            raise ValueError(f"wrote {self.pos} of {self.t} frames")
        try:
            self._w.close()
        except Exception as e:
            self.abort()
            raise OSError(f"could not write ROS bag '{self.path}' ({_why(e)})") from None
        if self.ext != ".bag":  # the storage file out of rosbags' bag folder
            os.replace(self._folder / f"{self._folder.name}{self.ext}", self._partial)
            shutil.rmtree(self._folder, ignore_errors=True)
        os.replace(self._partial, self.path)

    def abort(self) -> None:
        """Removes what was written, finished or not."""
        w = getattr(self, "_w", None)
        if w is not None:
            try:
                w.abort()
            except Exception:
                pass
        self._partial.unlink(missing_ok=True)
        shutil.rmtree(self._folder, ignore_errors=True)
