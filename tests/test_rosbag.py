"""ROS bags in and out (``dlojax[ros]``), every bag here written by rosbags itself.

A recording's topic (PoseArray, MarkerArray, PointCloud2) reads to the points, frame
numbers, stamps and rate of the data contract; labelled through the command line it gives
exactly the output of the same frames in an npz; an estimate written to a ROS 1 or ROS 2
bag reads back (frames, stamps, frame_id, positions); bad bags and topics are refused as
one ``error:`` line (a topic list below it where one must be chosen), exit 1, nothing
written. One shape is labelled (N = 6, 8 rows, chunks of 8): one compile for the file.
"""

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("rosbags")
from rosbags.highlevel import AnyReader  # noqa: E402
from rosbags.rosbag1 import Writer as Writer1  # noqa: E402
from rosbags.rosbag2 import StoragePlugin  # noqa: E402
from rosbags.rosbag2 import Writer as Writer2  # noqa: E402
from rosbags.typesys import Stores, get_typestore  # noqa: E402

from dlojax import _rosbag, cli, io  # noqa: E402
from dlojax.spec import Estimate, FrameStatus  # noqa: E402

N = 6
TOPIC = "/NDI/measured_cp_array"
LABEL = ["--markers", str(N), "--spacing", "0.05", "--anchor", "0", "0", "0.5", "--no-refine",
         "--chunk", "8", "--no-progress"]
T0, STEP = 1_700_000_000 * 10**9 + 123, 10**7  # stamps (ns): 100 Hz
ROS1, ROS2 = get_typestore(Stores.ROS1_NOETIC), get_typestore(Stores.LATEST)


def _frames():
    """Five frames of a 6-marker cable (metres, 5 cm apart): whole; a marker hidden; a
    stray; rows reversed; two hidden and the rest shuffled. (K, 3) each, K = 4..7."""
    s = np.arange(N) * 0.05
    arc = np.stack([s, 0.01 * np.sin(6 * s), np.full(N, 0.5)], -1)
    return [arc, arc[[0, 1, 3, 4, 5]], np.r_[arc, [[0.12, 0.2, 0.5]]], arc[::-1],
            arc[[5, 0, 3, 1]] + 0.001]


ORDER = [[0, 1, 2, 3, 4, 5], [0, 1, -1, 2, 3, 4], [0, 1, 2, 3, 4, 5], [5, 4, 3, 2, 1, 0],
         [1, 3, -1, 2, -1, 0]]
"""The row of each slot in :func:`_frames` (-1 hidden)."""


def _padded(frames):
    out = np.full((len(frames), max(map(len, frames)), 3), np.nan)
    for i, f in enumerate(frames):
        out[i, :len(f)] = f
    return out


def _stamps(t):
    return T0 + STEP * np.arange(t, dtype=np.int64)


# --------------------------------------------------------------------------- messages


def _header(ts, stamp, frame_id="ndi"):
    ty = ts.types
    extra = {"seq": 7} if "seq" in ty["std_msgs/msg/Header"].__dataclass_fields__ else {}
    return ty["std_msgs/msg/Header"](
        stamp=ty["builtin_interfaces/msg/Time"](sec=int(stamp) // 10**9,
                                                nanosec=int(stamp) % 10**9),
        frame_id=frame_id, **extra)


def _point(ts, p):
    return ts.types["geometry_msgs/msg/Point"](x=float(p[0]), y=float(p[1]), z=float(p[2]))


def _quat(ts, q=(0.0, 0.0, 0.0, 1.0)):
    return ts.types["geometry_msgs/msg/Quaternion"](x=q[0], y=q[1], z=q[2], w=q[3])


def _pose(ts, p, q=(0.0, 0.0, 0.0, 1.0)):
    return ts.types["geometry_msgs/msg/Pose"](position=_point(ts, p), orientation=_quat(ts, q))


def pose_array(ts, pts, stamp):
    return ts.types[_rosbag.POSE_ARRAY](header=_header(ts, stamp),
                                        poses=[_pose(ts, p) for p in pts])


def _marker(ts, stamp, kind, action=0, pose=(0, 0, 0), q=(0.0, 0.0, 0.0, 1.0), points=()):
    ty = ts.types
    fields = ty["visualization_msgs/msg/Marker"].__dataclass_fields__
    color = ty["std_msgs/msg/ColorRGBA"](r=1.0, g=0.0, b=0.0, a=1.0)
    duration = ty["builtin_interfaces/msg/Duration"]
    kw = dict(header=_header(ts, stamp), ns="ndi", id=0, type=kind, action=action,
              pose=_pose(ts, pose, q), scale=ty["geometry_msgs/msg/Vector3"](x=0.01, y=0.01,
                                                                            z=0.01),
              color=color, lifetime=duration(sec=0, nanosec=0), frame_locked=False,
              points=[_point(ts, p) for p in points], colors=[], text="", mesh_resource="",
              mesh_use_embedded_materials=False)
    if "texture_resource" in fields:  # ROS 2 Humble on
        kw.update(texture_resource="", uv_coordinates=[], mesh_file=ty[
            "visualization_msgs/msg/MeshFile"](filename="", data=np.zeros(0, np.uint8)),
            texture=ty["sensor_msgs/msg/CompressedImage"](header=_header(ts, stamp),
                                                          format="", data=np.zeros(0, np.uint8)))
    return ty["visualization_msgs/msg/Marker"](**kw)


def marker_array(ts, pts, stamp, list_from=None):
    """A DELETEALL marker, then one SPHERE a detection; from row ``list_from`` on the rest
    as one SPHERE_LIST placed by a turned, shifted pose."""
    markers = [_marker(ts, stamp, 2, action=3)]
    head = pts if list_from is None else pts[:list_from]
    markers += [_marker(ts, stamp, 2, pose=p) for p in head]
    if list_from is not None:
        at, q = np.array([0.1, -0.2, 0.3]), (0.0, 0.0, np.sin(0.3), np.cos(0.3))  # 0.6 rad
        c, s = np.cos(0.6), np.sin(0.6)
        local = (pts[list_from:] - at) @ np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])
        markers.append(_marker(ts, stamp, 7, pose=at, q=q, points=local))
    return ts.types[_rosbag.MARKER_ARRAY](markers=markers)


def point_cloud(ts, pts, stamp, dtype="<f8", fields="xyz", junk=()):
    """An unorganised cloud: x, y, z of ``dtype`` after a float32 intensity, 4 bytes of
    padding a point, and an invalid (NaN) point at the end."""
    ty = ts.types
    f = np.dtype(dtype)
    rows = np.r_[pts, np.full((1, 3), np.nan if f.kind == "f" else 0)]
    rec = np.zeros(len(rows), np.dtype({"names": ["i", "x", "y", "z"],
                                        "formats": ["<f4", f, f, f],
                                        "offsets": [0, 8, 8 + f.itemsize, 8 + 2 * f.itemsize],
                                        "itemsize": 12 + 3 * f.itemsize}))
    for k, a in enumerate("xyz"):
        rec[a] = rows[:, k]
    kind = {"f4": 7, "f8": 8, "i4": 5}[f.str[1:]]
    names = list(fields)
    fs = [ty["sensor_msgs/msg/PointField"](name="intensity", offset=0, datatype=7, count=1)]
    fs += [ty["sensor_msgs/msg/PointField"](name=n, offset=8 + k * f.itemsize, datatype=kind,
                                            count=1) for k, n in enumerate(names)]
    data = np.frombuffer(rec.tobytes(), np.uint8)
    data = data[:len(data) - junk[0]] if junk else data
    return ty[_rosbag.POINT_CLOUD](header=_header(ts, stamp), height=1, width=len(rows),
                                   fields=fs, is_bigendian=False, point_step=rec.itemsize,
                                   row_step=rec.itemsize * len(rows), data=data.copy(),
                                   is_dense=False)


def write_bag(path, topics, storage=None):
    """A bag holding ``topics`` {name: (msgtype, [(stamp, message), ...])}: ROS 1 where
    ``path`` ends in .bag, else a ROS 2 bag folder (``storage`` "mcap" or "sqlite3")."""
    path = Path(path)
    if path.suffix == ".bag":
        ts, writer = ROS1, Writer1(path)
    else:
        ts = ROS2
        writer = Writer2(path, version=9, storage_plugin=StoragePlugin[storage.upper()])
    serialize = ts.serialize_ros1 if path.suffix == ".bag" else ts.serialize_cdr
    with writer:
        for name, (msgtype, msgs) in topics.items():
            conn = writer.add_connection(name, msgtype, typestore=ts)
            for stamp, msg in msgs:
                writer.write(conn, int(stamp), serialize(msg, msgtype))
    return path


def pose_bag(path, frames=None, storage="mcap", stamps=None):
    frames = _frames() if frames is None else frames
    ts = ROS1 if Path(path).suffix == ".bag" else ROS2
    stamps = _stamps(len(frames)) if stamps is None else stamps
    return write_bag(path, {TOPIC: (_rosbag.POSE_ARRAY, [
        (t, pose_array(ts, f, t)) for t, f in zip(stamps, frames, strict=True)])}, storage)


# --------------------------------------------------------------------------- reading


def _bag_paths(tmp_path, kind):
    """A PoseArray bag of :func:`_frames` of one kind, and the path to read."""
    if kind == "ros1":
        p = pose_bag(tmp_path / "rec.bag")
        return p
    folder = pose_bag(tmp_path / "rec2", storage="sqlite3" if "db3" in kind else "mcap")
    if kind.endswith("-folder"):
        return folder
    return folder / f"rec2.{'db3' if 'db3' in kind else 'mcap'}"


@pytest.mark.parametrize("kind", ["ros1", "ros2-mcap-folder", "ros2-mcap", "ros2-db3",
                                  "ros2-db3-folder"])
def test_a_pose_array_topic_is_read_as_a_recording(tmp_path, kind):
    rec = io.read_points(_bag_paths(tmp_path, kind))
    want = _padded(_frames())
    assert rec.points.shape == want.shape == (5, 7, 3)
    np.testing.assert_array_equal(rec.points, want)  # NaN rows where a frame has fewer
    np.testing.assert_array_equal(rec.chunk(1, 3), want[1:3])
    assert rec.chunk(0, 5).dtype == np.float64
    assert rec.frames.dtype == np.int64 and rec.frames.tolist() == list(range(5))
    assert rec.stamps.dtype == np.int64
    np.testing.assert_array_equal(rec.stamps, _stamps(5))
    assert rec.rate == 100.0 and rec.to_metres == 1.0 and rec.declared_units == "m"
    assert rec.lines is None


@pytest.mark.parametrize("ros", ["ros1", "ros2"])
def test_marker_array_and_point_cloud_read_to_the_same_points(tmp_path, ros):
    ts = ROS1 if ros == "ros1" else ROS2
    frames, stamps = _frames(), _stamps(5)
    topics = {
        "/poses": (_rosbag.POSE_ARRAY, [(t, pose_array(ts, f, t))
                                        for t, f in zip(stamps, frames, strict=True)]),
        "/markers": (_rosbag.MARKER_ARRAY, [(t, marker_array(ts, f, t))
                                            for t, f in zip(stamps, frames, strict=True)]),
        "/listed": (_rosbag.MARKER_ARRAY, [(t, marker_array(ts, f, t, list_from=2))
                                           for t, f in zip(stamps, frames, strict=True)]),
        "/cloud": (_rosbag.POINT_CLOUD, [(t, point_cloud(ts, f, t))
                                         for t, f in zip(stamps, frames, strict=True)]),
        "/cloud32": (_rosbag.POINT_CLOUD, [(t, point_cloud(ts, f, t, "<f4"))
                                           for t, f in zip(stamps, frames, strict=True)]),
    }
    path = write_bag(tmp_path / ("rec.bag" if ros == "ros1" else "rec2"), topics, "mcap")
    want = io.read_points(path, topic="/poses")
    np.testing.assert_array_equal(want.points, _padded(frames))
    for topic in ("/markers", "/cloud"):
        got = io.read_points(path, topic=topic)
        np.testing.assert_array_equal(got.points, want.points)
        np.testing.assert_array_equal(got.stamps, want.stamps)
    # turned and shifted back by the marker's pose; float32 to its rounding
    np.testing.assert_allclose(io.read_points(path, topic="/listed").points, want.points,
                               atol=1e-12)
    np.testing.assert_allclose(io.read_points(path, topic="/cloud32").points, want.points,
                               atol=1e-7)


def test_stamps_are_the_receive_times_where_headers_lack_them(tmp_path):
    frames = _frames()[:3]
    received = _stamps(3) + 5 * 10**6
    msgs = [(r, pose_array(ROS1, f, h)) for r, f, h in zip(received, frames, [T0, 0, T0 + 20],
                                                           strict=True)]
    path = write_bag(tmp_path / "rec.bag", {TOPIC: (_rosbag.POSE_ARRAY, msgs)})
    rec = io.read_points(path)
    np.testing.assert_array_equal(rec.stamps, received)
    assert rec.rate == 100.0


# --------------------------------------------------------------------------- labelling


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    """The recording as a ROS 1 bag and as an npz, labelled through the command line to
    npz and CSV from both and to a ROS 1 and a ROS 2 bag (one compile for every run)."""
    d = tmp_path_factory.mktemp("runs")
    (d / "out").mkdir()
    pose_bag(d / "rec.bag")
    io.write_points(d / "rec.npz", _padded(_frames()), rate=100.0)
    rc = {}
    for src, out, extra in [("rec.bag", "from_bag.npz", []), ("rec.npz", "from_npz.npz", []),
                            ("rec.bag", "from_bag.csv", []), ("rec.npz", "from_npz.csv", []),
                            ("rec.bag", "out/est.bag", ["--frame-id", "ndi_base"]),
                            ("rec.bag", "out/est.mcap", []), ("rec.npz", "npz.db3", [])]:
        rc[out] = cli.main(["label", str(d / src), *LABEL, *extra, "--out", str(d / out)])
    return d, rc


@pytest.mark.parametrize("ext", [".npz", ".csv"])
def test_a_bag_labels_to_the_output_of_the_same_frames_in_npz(runs, ext):
    """Frames of 4 to 7 poses in the bag, NaN-padded to 7 rows in the npz: the same
    labels, positions and flags, and the bag's stamps kept beside them."""
    d, rc = runs
    assert rc[f"from_bag{ext}"] == rc[f"from_npz{ext}"] == 0
    a = io.read_estimate(d / f"from_bag{ext}")
    b = io.read_estimate(d / f"from_npz{ext}")
    np.testing.assert_array_equal(a.pop("stamp"), _stamps(5))
    assert "stamp" not in b and sorted(a) == sorted(b)
    for k in a:
        np.testing.assert_array_equal(a[k], b[k], err_msg=k)
    assert a["ok"].all() and a["frame"].tolist() == list(range(5))
    np.testing.assert_array_equal(a["order"], ORDER)  # the right rows, not only the same
    if ext == ".npz":
        assert float(a["rate"]) == 100.0
        assert a["labels"].shape == (5, 7)
    else:  # the last column, every row of a frame
        header, *rows = (d / "from_bag.csv").read_text().splitlines()
        assert header.split(",")[-1] == "stamp_ns"
        frame = {int(r.split(",")[0]): int(r.split(",")[-1]) for r in rows}
        assert [frame[k] for k in range(5)] == _stamps(5).tolist()


def _bag_messages(path):
    """{topic: [(receive time, message), ...]} read with rosbags itself."""
    out = {}
    with AnyReader([Path(path)]) as r:
        types = {name: info.msgtype for name, info in r.topics.items()}
        for conn, t, raw in r.messages():
            out.setdefault(conn.topic, []).append((t, r.deserialize(raw, conn.msgtype)))
    return types, out


@pytest.mark.parametrize("name", ["est.bag", "est.mcap"])
def test_an_estimate_bag_holds_a_path_and_the_markers_a_frame(runs, name):
    d, rc = runs
    assert rc[f"out/{name}"] == 0
    assert sorted(p.name for p in (d / "out").iterdir()) == ["est.bag", "est.mcap"]  # no partial
    est = io.read_estimate(d / "from_bag.npz")
    types, msgs = _bag_messages(d / "out" / name)
    assert types == {"/dlojax/curve": "nav_msgs/msg/Path",
                     "/dlojax/markers": "geometry_msgs/msg/PoseArray"}
    frame_id = "ndi_base" if name == "est.bag" else "world"
    for topic, key in (("/dlojax/markers", "markers"), ("/dlojax/curve", "curve")):
        assert len(msgs[topic]) == 5
        for i, (t, m) in enumerate(msgs[topic]):
            assert t == _rosbag._stamp(m.header) == _stamps(5)[i]
            assert m.header.frame_id == frame_id
            poses = [getattr(p, "pose", p) for p in m.poses]
            xyz = np.array([[p.position.x, p.position.y, p.position.z] for p in poses])
            np.testing.assert_array_equal(xyz, est[key][i].astype(np.float64))
            q = np.array([[p.orientation.x, p.orientation.y, p.orientation.z,
                           p.orientation.w] for p in poses])
            np.testing.assert_allclose(np.linalg.norm(q, axis=1), 1.0, rtol=1e-12)
    back = io.read_estimate(d / "out" / name)
    np.testing.assert_array_equal(back["stamp"], _stamps(5))
    np.testing.assert_array_equal(back["frame"], np.arange(5))
    np.testing.assert_array_equal(back["markers"], est["markers"].astype(np.float64))
    np.testing.assert_array_equal(back["curve"], est["curve"].astype(np.float64))
    assert back["ok"].all() and str(back["frame_id"]) == frame_id


def test_frames_without_stamps_are_stamped_at_the_rate(runs):
    d, rc = runs
    assert rc["npz.db3"] == 0
    back = io.read_estimate(d / "npz.db3")
    np.testing.assert_array_equal(back["stamp"], np.arange(5) * STEP)  # frame / 100 Hz


# --------------------------------------------------------------------------- the writer


def _estimate(t=4, s=5):
    """An estimate of t frames: markers along +y, frame 1 not labelled, frame 2 in doubt."""
    markers = np.tile(np.stack([np.zeros(N), np.arange(N) * 0.05, np.ones(N)], -1), (t, 1, 1))
    curve = np.tile(np.stack([np.zeros(s), np.linspace(0, 0.25, s), np.ones(s)], -1),
                    (t, 1, 1))
    ok = np.array([True, False, False, True])[:t]
    status = np.array([0, FrameStatus.TOO_FEW, FrameStatus.IN_DOUBT, 0], np.int32)[:t]
    return Estimate(order=np.tile(np.arange(N, dtype=np.int32), (t, 1)),
                    labels=np.tile(np.arange(N, dtype=np.int32), (t, 1)),
                    markers=(markers + np.arange(t)[:, None, None]).astype(np.float32),
                    curve=curve.astype(np.float32), score=np.zeros(t, np.float32), ok=ok,
                    status=status, confidence=np.ones(t, np.float32))


@pytest.mark.parametrize("ext", [".bag", ".mcap", ".db3"])
def test_write_estimate_to_a_bag_reads_back(tmp_path, ext):
    est = _estimate()
    path = tmp_path / f"est{ext}"
    io.write_estimate(path, est, frames=np.arange(10, 14), rate=50.0)
    assert sorted(p.name for p in tmp_path.iterdir()) == [path.name]
    back = io.read_estimate(path)
    np.testing.assert_array_equal(back["stamp"], np.arange(4) * 2 * 10**7)  # from frame 10
    assert back["ok"].tolist() == [True, False, True, True]  # in doubt: its chain kept
    np.testing.assert_array_equal(back["markers"][[0, 2, 3]], est.markers[[0, 2, 3]])
    assert np.isnan(back["markers"][1]).all() and np.isnan(back["curve"][1]).all()
    np.testing.assert_array_equal(back["curve"][0], est.curve[0])
    _, msgs = _bag_messages(path)
    o = msgs["/dlojax/curve"][0][1].poses[2].pose.orientation  # x turned onto +y
    np.testing.assert_allclose([o.x, o.y, o.z, o.w], [0, 0, np.sqrt(0.5), np.sqrt(0.5)],
                               atol=1e-12)


@pytest.mark.parametrize("ext", [".npz", ".csv"])
def test_stamps_are_kept_in_npz_and_csv_estimates(tmp_path, ext):
    est, path = _estimate(), tmp_path / f"est{ext}"
    io.write_estimate(path, est, stamps=_stamps(4))  # past 2**53 ns: exact, not floats
    np.testing.assert_array_equal(io.read_estimate(path)["stamp"], _stamps(4))
    assert io.read_estimate(path)["stamp"].dtype == np.int64
    io.write_estimate(path, est)
    assert "stamp" not in io.read_estimate(path)
    for bad in (_stamps(4) * 1.0, _stamps(3)):
        with pytest.raises(ValueError, match=r"stamps must have shape \(4,\) of integer"):
            io.write_estimate(tmp_path / f"bad{ext}", est, stamps=bad)
    assert sorted(p.name for p in tmp_path.iterdir()) == [path.name]
    if ext == ".csv":
        io.write_estimate(path, est, stamps=_stamps(4))
        text = path.read_text().splitlines()
        text[2] = text[2].rsplit(",", 1)[0] + ",1.5e18"
        path.write_text("\n".join(text) + "\n")
        with pytest.raises(ValueError, match=r"line 3, column 'stamp_ns': '1.5e18' is not a"):
            io.read_estimate(path)


def test_a_bag_output_is_whole_or_absent(tmp_path):
    path = tmp_path / "est.bag"
    path.write_text("an older output")
    est = _estimate()
    w = io.open_estimate_writer(path, 4, N, N, 5, stamps=_stamps(4))
    w.write(est._replace(**{k: v[:2] for k, v in est._asdict().items()}))
    assert path.read_text() == "an older output"  # not touched until whole
    with pytest.raises(ValueError, match="wrote 2 of 4 frames"):
        w.close()
    assert [p.name for p in tmp_path.iterdir()] == ["est.bag"]
    assert path.read_text() == "an older output"
    for leave in ("abort", "keep"):
        w = io.open_estimate_writer(path, 4, N, N, 5)
        w.write(est)
        getattr(w, leave)()
        assert [p.name for p in tmp_path.iterdir()] == ["est.bag"]
    with pytest.raises(ValueError, match="cannot be resumed"):
        io.open_estimate_writer(tmp_path / "r.mcap", 4, N, N, 5, resume=True)
    with pytest.raises(ValueError, match="stamps must have shape"):
        io.open_estimate_writer(tmp_path / "r.mcap", 4, N, N, 5, stamps=_stamps(3))
    assert [p.name for p in tmp_path.iterdir()] == ["est.bag"]


# --------------------------------------------------------------------------- refusals


def _cli(capsys, argv):
    capsys.readouterr()
    rc = cli.main([str(a) for a in argv])
    out, err = capsys.readouterr()
    assert "Traceback" not in err and "unexpected" not in err, err
    return rc, out, err


def test_several_topics_of_detections_are_listed_one_a_line(tmp_path, capsys):
    f, s = _frames()[:2], _stamps(2)
    path = write_bag(tmp_path / "rec.bag", {
        "/b/markers": (_rosbag.MARKER_ARRAY, [(t, marker_array(ROS1, p, t))
                                              for t, p in zip(s, f, strict=True)]),
        TOPIC: (_rosbag.POSE_ARRAY, [(s[0], pose_array(ROS1, f[0], s[0]))]),
        "/chatter": ("std_msgs/msg/String", [(s[0], ROS1.types["std_msgs/msg/String"](
            data="hello"))]),
    })
    (tmp_path / "out").mkdir()
    rc, out, err = _cli(capsys, ["label", path, *LABEL, "--out", tmp_path / "out" / "e.npz"])
    assert rc == 1 and out == ""
    lines = err.splitlines()
    assert lines[0] == (f"dlojax label: error: '{path}' has 2 topics of detections; give one "
                        "with --topic:"), err
    assert lines[1:] == [f"  {TOPIC}  geometry_msgs/msg/PoseArray  1 message",
                         "  /b/markers  visualization_msgs/msg/MarkerArray  2 messages"] or \
        lines[1:] == ["  /b/markers  visualization_msgs/msg/MarkerArray  2 messages",
                      f"  {TOPIC}  geometry_msgs/msg/PoseArray  1 message"], err
    assert not list((tmp_path / "out").iterdir())
    with pytest.raises(_rosbag.TopicError) as info:
        io.read_points(path)
    assert len(info.value.details) == 2
    np.testing.assert_array_equal(io.read_points(path, topic="/b/markers").points, _padded(f))
    # unknown topics: every topic of the bag named, also through fit
    for command in (["label", path, *LABEL], ["fit", path, "--markers", "6", "--spacing",
                                              "0.05"]):
        rc, _, err = _cli(capsys, [*command, "--topic", "/nope", "--out",
                                   tmp_path / "out" / "e.npz"])
        assert rc == 1 and "has no topic '/nope'" in err.splitlines()[0], err
        assert all(name in err for name in (TOPIC, "/b/markers", "/chatter")), err
        assert not list((tmp_path / "out").iterdir())


def _bad_bags():
    """Bags refused: name -> (writes the input into folder d, argv extra, words said)."""
    f, s = _frames(), _stamps(5)

    def cut(frac):
        def make(d):
            data = pose_bag(d / "src.bag").read_bytes()
            (d / "rec.bag").write_bytes(data[:int(len(data) * frac)])
            return d / "rec.bag"
        return make

    def topics(**kw):
        def make(d):
            return write_bag(d / "rec.bag", {k.replace("_", "/"): v for k, v in kw.items()})
        return make

    def put(name, data):
        def make(d):
            (d / name).write_bytes(data)
            return d / name
        return make

    def folder(d):
        (d / "rec2").mkdir()
        return d / "rec2"

    def bad_yaml(d):
        path = pose_bag(d / "rec2")
        (path / "metadata.yaml").write_text("rosbag2_bagfile_information: [unclosed\n")
        return path

    def clouds(**kw):
        return topics(_c=(_rosbag.POINT_CLOUD, [(s[0], point_cloud(ROS1, f[0], s[0], **kw))]))

    chatter = ("std_msgs/msg/String", [(s[0], ROS1.types["std_msgs/msg/String"](data="x"))])
    return {
        "truncated-header": (cut(0.002), [], "not a readable ROS bag"),
        "truncated-data": (cut(0.6), [], "not a readable ROS bag"),
        "empty-file": (put("rec.bag", b""), [], "it is empty"),
        "text-named-bag": (put("rec.bag", b"frame,x,y,z\n0,1,2,3\n"), [], "text (CSV)"),
        "zip-named-mcap": (put("rec.mcap", b"PK\x03\x04" + bytes(60)), [], "npz (zip)"),
        "ros1-named-db3": (lambda d: pose_bag(d / "a.bag").rename(d / "rec.db3"), [],
                           "looks like a ROS 1 bag"),
        "old-ros1-format": (put("rec.bag", b"#ROSBAG V1.2\n" + bytes(100)), [], "'1.2'"),
        "folder-without-metadata": (folder, [], "without metadata.yaml"),
        "metadata-damaged": (bad_yaml, [], "not a readable ROS bag"),
        "wrong-type-on-topic": (topics(_chatter=chatter), ["--topic", "/chatter"],
                                "holds std_msgs/msg/String messages"),
        "no-topic-of-detections": (topics(_chatter=chatter), [], "no topic of"),
        "empty-topic": (topics(_p=(_rosbag.POSE_ARRAY, [])), [], "holds no messages"),
        "no-detection-in-any": (topics(_p=(_rosbag.POSE_ARRAY, [
            (t, pose_array(ROS1, f[0][:0], t)) for t in s])), [], "no detection in any"),
        "cloud-without-z": (clouds(fields="xyw"), [], "without x, y, z fields"),
        "cloud-of-integers": (clouds(dtype="<i4"), [], "dlojax reads float32"),
        "cloud-data-short": (clouds(junk=(16,)), [], "bytes of data"),
    }


BAD = _bad_bags()


@pytest.mark.parametrize("case", list(BAD))
def test_a_bad_bag_is_refused_and_nothing_written(tmp_path, capsys, case):
    make, extra, said = BAD[case]
    (tmp_path / "in").mkdir()
    (tmp_path / "out").mkdir()
    path = make(tmp_path / "in")
    rc, out, err = _cli(capsys, ["label", path, *LABEL, *extra, "--out",
                                 tmp_path / "out" / "e.bag"])
    first, *rest = err.splitlines()
    assert rc == 1 and out == "" and err.endswith("\n"), err
    assert first.startswith(f"dlojax label: error: '{path}'") and said in first, err
    # below the line only the bag's topics, where it names none to read
    assert rest == ([] if case != "no-topic-of-detections" else
                    ["  /chatter  std_msgs/msg/String  1 message"]), err
    assert not list((tmp_path / "out").iterdir())


def test_a_bag_output_is_not_resumed(tmp_path, capsys):
    path = pose_bag(tmp_path / "rec.bag")
    rc, _, err = _cli(capsys, ["label", path, *LABEL, "--resume", "--out", tmp_path / "e.bag"])
    assert rc == 1 and "cannot be resumed" in err and err.count("\n") == 1, err
    rc, _, err = _cli(capsys, ["label", path, *LABEL, "--frame-id", " ", "--out",
                               tmp_path / "e.bag"])
    assert rc == 1 and "--frame-id" in err, err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["rec.bag"]


# --------------------------------------------------------------------------- without rosbags


def test_without_rosbags_the_library_imports_and_a_bag_says_what_to_install(tmp_path,
                                                                             monkeypatch):
    code = ("import sys; sys.modules['rosbags'] = None\n"
            "import dlojax, dlojax.io, dlojax.cli\n"
            "try:\n"
            "    dlojax.io.read_points(sys.argv[1])\n"
            "except ValueError as e:\n"
            "    print(e)\n")
    path = pose_bag(tmp_path / "rec.bag")
    done = subprocess.run([sys.executable, "-c", code, str(path)], capture_output=True,
                          text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    assert done.stdout.strip() == f"'{path}': {_rosbag.HINT}"
    assert 'pip install "dlojax[ros]"' in _rosbag.HINT
    monkeypatch.setitem(sys.modules, "rosbags", None)
    with pytest.raises(ValueError, match=r"dlojax\[ros\]"):
        io.open_estimate_writer(tmp_path / "e.mcap", 4, N, N, 5)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["rec.bag"]
