"""Every reader fuzzed with the files users hand dlojax.

Damage: truncated (cut at offsets inside the header and inside the data; npz with stored
and compressed members, and a member cut short inside an intact zip), corrupted (seeded
random bytes overwritten in the header and in the data), empty, another format under the
extension, wrong keys, dtypes, shapes and frame numbers, text in numeric CSV columns, bad
anchor tracks and parameter files, bad estimates and truths.

Through the library each reader raises ValueError (FileNotFoundError for a missing file)
whose one-line message names the file and never mentions pickle; through the command line
(in-process) each command exits 1 with one line on stderr, ``dlojax <command>: error:``
naming the file, no traceback, and nothing left in the output folder.

ROS bags (``.bag``, ``.mcap``, ``.db3``, written by rosbags where it is installed) take
the same damage: cut, corrupted, empty, another format under the extension.

Inf and huge coordinates are values, not file errors: a recording 1e30 times off (a unit
mistake) is refused by the spacing check before any work; single inf or 1e30 coordinates
are flagged frame by frame (one labeling run, the test's only compile).
"""

import importlib.util
import io as pyio
import shutil
import struct
import tempfile
import warnings
import zipfile
from pathlib import Path

import numpy as np
import pytest

from dlojax import cli, io, learn
from dlojax.spec import Estimate, FrameStatus

T, M = 6, 5
LABEL = ["--markers", "4", "--spacing", "0.1", "--no-refine", "--chunk", "8"]
BAGS = (".bag", ".mcap", ".db3") if importlib.util.find_spec("rosbags") else ()


def _points():
    """The valid recording every damaged file starts from: (T, M, 3) metres, a row never
    seen and one detection hidden."""
    p = np.random.default_rng(3).normal(scale=0.2, size=(T, M, 3))
    p[:, -1] = np.nan
    p[2, 1] = np.nan
    return p


def _npy_bytes(a) -> bytes:
    buf = pyio.BytesIO()
    np.save(buf, a)
    return buf.getvalue()


def _put(path, data):
    """``path`` holding ``data`` (bytes or text)."""
    path.write_bytes(data) if isinstance(data, bytes) else path.write_text(data)
    return path


def _zip(path, members: dict, compress=False):
    """An .npz written member by member (bytes as they are, arrays through np.save)."""
    with zipfile.ZipFile(path, "w", zipfile.ZIP_DEFLATED if compress else zipfile.ZIP_STORED) as z:
        for k, v in members.items():
            z.writestr(k + ".npy", v if isinstance(v, bytes) else _npy_bytes(np.asarray(v)))
    return path


def _valid(folder, ext, name="rec"):
    """A valid recording file and its bytes."""
    path = folder / f"{name}{ext}"
    if ext == ".npzc":  # the same, its members compressed
        path = folder / f"{name}.npz"
        np.savez_compressed(path, points=_points(), frame=np.arange(T), units=np.array("m"))
    elif ext in BAGS:
        _bag(path, _points())
    else:
        io.write_points(path, _points())
    return path, path.read_bytes()


def _bag(path, points):
    """A ROS bag (ROS 1 ``.bag``, or one ROS 2 storage file) of a PoseArray a frame."""
    from test_rosbag import pose_bag  # rosbags is there: BAGS is empty without it

    stamps = 10**9 + np.arange(len(points))
    if path.suffix == ".bag":
        return pose_bag(path, list(points), stamps=stamps)
    storage = "mcap" if path.suffix == ".mcap" else "sqlite3"
    folder = pose_bag(path.with_name(path.stem + "_folder"), list(points), storage, stamps)
    (folder / f"{folder.name}{path.suffix}").rename(path)
    shutil.rmtree(folder)
    return path


def _regions(ext, data: bytes):
    """(header, data) byte ranges of a valid file from :func:`_valid`."""
    if ext in BAGS:  # the span of the frames' coordinates (SQLite fills pages backwards)
        p = _points()
        start = min(data.find(f[0].tobytes()) for f in p)
        end = max(data.find(f[-2].tobytes()) for f in p) + 24
        assert 0 < start < end
        return (0, start), (start, end)
    if ext in (".npy", ".npz"):
        start = data.find(_points().tobytes())
        assert start > 0
        return (0, start), (start, start + _points().nbytes)
    if ext == ".npzc":
        info = zipfile.ZipFile(pyio.BytesIO(data)).getinfo("points.npy")
        name_len, extra_len = struct.unpack("<HH", data[info.header_offset + 26:][:4])
        start = info.header_offset + 30 + name_len + extra_len
        return (0, start + 16), (start + 16, start + info.compress_size)
    if ext == ".csv":
        nl = data.index(b"\n") + 1
        return (0, nl), (nl, len(data))
    start = (struct.unpack("<H", data[16:18])[0] - 1) * 512  # C3D: header word 9
    return (0, start), (start, start + T * M * 16)


def _cuts(ext, data: bytes):
    """Byte offsets to cut a valid file at: inside its header, inside its data."""
    (_, h), (a, b) = _regions(ext, data)
    inside = [1, 7, h // 2, h - 1]
    if ext == ".c3d":
        inside = [1, 100, 511, 700, h - 1]  # header block, parameter blocks
    end = [] if ext == ".c3d" else [len(data) - 1]  # a C3D ends in padding to 512 bytes
    return sorted(set(inside + [a + 8, (a + b) // 2, b - 4] + end))


def _corrupt(data: bytes, lo: int, hi: int, seed: int, n: int = 8) -> bytes:
    """``data`` with ``n`` seeded random bytes in [lo, hi) changed to other values."""
    r = np.random.default_rng(seed)
    out = bytearray(data)
    for i in r.integers(lo, hi, n):
        out[i] = (out[i] + int(r.integers(1, 256))) % 256
    return bytes(out)


# --------------------------------------------------------------------------- cases

# Each case writes one bad file into a folder and returns its path. RECORDINGS must all be
# refused by read_points (and so by `label` and `fit`).

def _cut_case(ext, k):
    def make(d):
        src, data = _valid(d, ext, "src")
        path = src.with_name(f"cut{src.suffix}")
        path.write_bytes(data[:k])
        return path
    return make


def _bytes_case(name, data_of):
    def make(d):
        path = d / name
        path.write_bytes(data_of(d))
        return path
    return make


def _arrays_case(name, **arrays):
    def make(d):
        path = d / name
        if name.endswith(".npy"):
            np.save(path, arrays["points"])
        else:
            np.savez(path, **arrays)
        return path
    return make


def _text_case(name, text):
    def make(d):
        path = d / name
        path.write_text(text)
        return path
    return make


def _other_format(src_ext, ext):
    def make(d):
        src, data = _valid(d, src_ext, "src")
        path = d / f"rec{ext}"
        path.write_bytes(data)
        src.unlink()
        return path
    return make


def _member_cut(k, compress):
    """An .npz whose zip is intact but whose 'points' member is cut at byte k of its .npy
    (a writer that died inside the member, a zip 'repaired' after a cut)."""
    def make(d):
        raw = _npy_bytes(_points())
        return _zip(d / "rec.npz", {"points": raw[:k], "frame": np.arange(T)}, compress)
    return make


def _recording_cases():
    cases = {}
    d_probe = _probe_dir()
    for ext in (".npz", ".npzc", ".npy", ".csv", ".c3d", *BAGS):
        _, data = _valid(d_probe, ext)
        for k in _cuts(ext, data):
            header = k < _regions(ext, data)[0][1]
            if ext == ".csv" and not header:
                continue  # a CSV cut between rows is a shorter recording: see below
            cases[f"{ext[1:]}-cut-at-{k}-in-{'header' if header else 'data'}"] = \
                _cut_case(ext, k)
    npy_header = len(_npy_bytes(_points())) - _points().nbytes
    for k in (3, npy_header - 1, npy_header + 8, npy_header + 300):
        for compress in (False, True):
            cases[f"npz-member-cut-at-{k}-{'deflated' if compress else 'stored'}"] = \
                _member_cut(k, compress)
    for ext in (".npz", ".npy", ".csv", ".c3d", *BAGS):
        cases[f"{ext[1:]}-empty"] = _bytes_case(f"rec{ext}", lambda d: b"")
        for src in (".npz", ".npy", ".csv", ".c3d", *BAGS):
            if src != ext:
                cases[f"{src[1:]}-named-{ext[1:]}"] = _other_format(src, ext)
    cases["random-bytes-named-csv"] = _bytes_case(
        "rec.csv", lambda d: np.random.default_rng(0).bytes(300))
    cases["utf16-csv"] = _bytes_case(
        "rec.csv", lambda d: "frame,x,y,z\n0,1,2,3\n".encode("utf-16"))
    p = _points()
    cases["npz-without-points"] = _arrays_case("rec.npz", pts=p)
    cases["npz-without-arrays"] = _arrays_case("rec.npz")
    cases["zip-of-text"] = _bytes_case("rec.npz", lambda d: _zip_text(d))
    bad_points = {
        "strings": np.full((T, M, 3), "1.5"), "objects": p.astype(object),
        "complex": p.astype(complex), "bool": np.isfinite(p),
        "void": np.zeros((T, M, 3), "V8"),
        "shape-TM": p[..., 0], "shape-TM2": p[..., :2], "shape-TM4": np.concatenate(
            [p, p[..., :1]], -1), "0-d": np.float64(1.0), "shape-TM31": p[..., None],
        "shape-0M3": p[:0], "shape-T03": p[:, :0], "shape-T": p[:, 0, 0],
    }
    for what, a in bad_points.items():
        for ext in (".npz", ".npy"):
            cases[f"{ext[1:]}-points-{what}"] = _arrays_case(f"rec{ext}", points=a)
    bad_frames = {
        "strings": np.array(["a"] * T), "objects": np.arange(T).astype(object),
        "complex": np.arange(T) + 1j, "bool": np.ones(T, bool),
        "not-whole": np.arange(T) + 0.5, "nan": np.r_[0.0, np.nan, 2, 3, 4, 5],
        "huge": np.arange(T) * 1e300, "backwards": np.arange(T)[::-1],
        "repeated": np.array([0, 1, 1, 2, 3, 4]), "too-short": np.arange(T - 1),
        "shape-T2": np.zeros((T, 2)), "uint64-huge": np.arange(T, dtype=np.uint64) + 2**63,
    }
    for what, f in bad_frames.items():
        cases[f"npz-frame-{what}"] = _arrays_case("rec.npz", points=p, frame=f)
    for what, r in {"string": np.array("fast"), "array": np.ones(2), "negative": -1.0,
                    "nan": np.nan, "objects": np.array([1], object)}.items():
        cases[f"npz-rate-{what}"] = _arrays_case("rec.npz", points=p, rate=r)
    for what, u in {"unknown": np.array("furlong"), "number": np.array(3.0)}.items():
        cases[f"npz-units-{what}"] = _arrays_case("rec.npz", points=p, units=u)
    csv_cases = {
        "text-in-x": "frame,x,y,z\n0,1,2,3\n0,abc,2,3\n",
        "empty-field": "frame,x,y,z\n0,1,,3\n",
        "text-in-frame": "frame,x,y,z\n0,1,2,3\none,1,2,3\n",
        "frame-not-whole": "frame,x,y,z\n0,1,2,3\n1.5,1,2,3\n",
        "frame-huge": "frame,x,y,z\n0,1,2,3\n1e300,1,2,3\n",
        "frames-far-apart": "frame,x,y,z\n0,1,2,3\n1000000000000,1,2,3\n",
        "decimal-comma": "frame;x;y;z\n0;0,5;1;2\n",
        "short-row": "frame,x,y,z\n0,1,2,3\n1,1,2\n",
        "no-frame-column": "x,y,z\n1,2,3\n",
        "header-only": "frame,x,y,z\n",
        "wide-text": "Frame,X1,Y1,Z1,X2,Y2,Z2\n0,1,2,3,4,5,6\n1,1,2,3,4,n/a,6\n",
        "wide-frame-repeated": "Frame,X1,Y1,Z1\n0,1,2,3\n1,1,2,3\n1,4,5,6\n",
        "wide-nothing-seen": "Frame,X1,Y1,Z1\n0,0,0,0\n1,,,\n",
    }
    for what, text in csv_cases.items():
        cases[f"csv-{what}"] = _text_case("rec.csv", text)
    cases["c3d-with-no-points"] = _c3d_no_points
    shutil.rmtree(d_probe)
    return cases


def _probe_dir():
    """A scratch folder for the valid files the cases are cut from (at collection)."""
    return Path(tempfile.mkdtemp(prefix="dlojax-fuzz-"))


def _zip_text(d):
    with zipfile.ZipFile(d / "t.zip", "w") as z:
        z.writestr("points.txt", "1 2 3")
    return (d / "t.zip").read_bytes()


def _c3d_no_points(d):
    path = d / "rec.c3d"
    io.write_points(path, _points()[:, :0])
    return path


RECORDINGS = _recording_cases()


# Damage a reader may not see: it reads numbers of the right layout, or refuses clearly.
def _maybe_cases():
    cases = {}
    d_probe = _probe_dir()
    for ext in (".npz", ".npzc", ".npy", ".csv", ".c3d", *BAGS):
        _, data = _valid(d_probe, ext)
        for region, (lo, hi) in zip(("header", "data"), _regions(ext, data)):
            for seed in range(4):
                cases[f"{ext[1:]}-corrupt-{region}-seed{seed}"] = (ext, lo, hi, seed)
        if ext == ".csv":
            (_, h), (a, b) = _regions(ext, data)
            for k in (a + 5, (a + b) // 2, b - 3, b - 1):
                cases[f"csv-cut-at-{k}-in-data"] = (ext, k, None, None)
    shutil.rmtree(d_probe)
    return cases


MAYBE = _maybe_cases()


# --------------------------------------------------------------------------- checks


def _clear_error(call, path, kind=ValueError) -> str:
    """Runs ``call()``; it must raise exactly ``kind`` with one line naming ``path``."""
    with warnings.catch_warnings(record=True) as seen:
        warnings.simplefilter("always")
        with pytest.raises(Exception) as info:
            call()
    e = info.value
    msg = str(e)
    assert type(e) is kind, f"{type(e).__name__}: {msg}"
    assert str(path) in msg, msg
    assert "pickle" not in msg.lower() and "\n" not in msg, msg
    assert not seen, [str(w.message) for w in seen]
    return msg


def _read_all(path):
    """read_points and every frame of it (npy/npz are read lazily), frames included."""
    rec = io.read_points(path)
    q = rec.chunk(0, rec.n_frames)
    assert q.shape == (rec.n_frames, rec.n_rows, 3) and q.dtype.kind == "f"
    assert rec.frames.shape == (rec.n_frames,) and rec.frames.dtype == np.int64
    return rec, q


def _cli_error(capsys, argv, path, command, out_dir) -> str:
    """``dlojax ARGV`` in-process: exit 1, one line ``dlojax COMMAND: error: ...`` naming
    ``path`` on stderr, nothing on stdout, nothing left in ``out_dir``."""
    capsys.readouterr()
    with warnings.catch_warnings(record=True) as seen:
        warnings.simplefilter("always")
        rc = cli.main([str(a) for a in argv])
    out, err = capsys.readouterr()
    assert rc == 1, err
    assert err.endswith("\n") and err.count("\n") == 1, err
    assert err.startswith(f"dlojax {command}: error: "), err
    assert str(path) in err, err
    for word in ("Traceback", "unexpected", "pickle", "DLOJAX_DEBUG"):
        assert word not in err, err
    assert out == "", out
    assert sorted(p.name for p in out_dir.iterdir()) == [], "left in the output folder"
    assert not [w for w in seen if "dlojax" in str(w.filename) or "numpy" in str(w.filename)]
    return err


@pytest.fixture
def dirs(tmp_path):
    """(input folder, output folder): the command's output must leave the latter empty."""
    (tmp_path / "in").mkdir()
    (tmp_path / "out").mkdir()
    return tmp_path / "in", tmp_path / "out"


# --------------------------------------------------------------------------- recordings


@pytest.mark.parametrize("case", list(RECORDINGS))
def test_read_points_refuses(dirs, case):
    path = RECORDINGS[case](dirs[0])
    _clear_error(lambda: _read_all(path), path)


@pytest.mark.parametrize("case", list(MAYBE))
def test_read_points_reads_numbers_or_refuses(dirs, case):
    """Damage a format cannot show (npy, CSV and C3D keep no checksum) gives numbers in
    the (T, M, 3) layout; an npz's members carry a CRC-32, so a damaged npz is refused or
    read exactly."""
    ext, lo, hi, seed = MAYBE[case]
    src, data = _valid(dirs[0], ext, "src")
    path = src.with_name("rec" + src.suffix)
    path.write_bytes(data[:lo] if seed is None else _corrupt(data, lo, hi, seed))
    try:
        rec, q = _read_all(path)
    except Exception:
        _clear_error(lambda: _read_all(path), path)
        return
    if ext.startswith(".npz"):
        np.testing.assert_array_equal(q, _points())
    elif ext in BAGS:  # a message's lengths damaged may move poses between frames
        assert rec.n_frames <= T and rec.stamps.shape == (rec.n_frames,)
    elif ext != ".csv":
        assert q.shape == _points().shape
    else:
        assert rec.n_frames <= T


def test_npz_member_damaged_in_an_intact_zip_is_refused_not_read(dirs):
    # before: a stored member's data were read through without the CRC, and a header
    # announcing more frames read the next member's bytes as coordinates
    path = _zip(dirs[0] / "rec.npz", {"points": _points(), "frame": np.arange(T)})
    data = bytearray(path.read_bytes())
    data[data.find(_points().tobytes()) + 100] ^= 0xFF  # a bit of frame 0 flipped on disk
    path.write_bytes(bytes(data))
    assert "CRC" in _clear_error(lambda: _read_all(path), path)
    long = _npy_bytes(_points()).replace(b"(6, 5, 3)", b"(9, 5, 3)")
    path = _zip(dirs[0] / "long.npz", {"points": long, "frame": np.arange(T)})
    assert "truncated" in _clear_error(lambda: _read_all(path), path)


def test_wrong_format_says_what_the_file_looks_like(dirs):
    path = _other_format(".csv", ".npz")(dirs[0])
    assert "looks like a text (CSV) file" in _clear_error(lambda: _read_all(path), path)
    path = _other_format(".npz", ".c3d")(dirs[0])
    assert "looks like an .npz" in _clear_error(lambda: _read_all(path), path)
    path = _other_format(".c3d", ".csv")(dirs[0])
    assert "looks like a C3D file" in _clear_error(lambda: _read_all(path), path)


def test_a_missing_file_is_file_not_found(dirs):
    for name in ("rec.npz", "rec.npy", "rec.csv", "rec.c3d"):
        _clear_error(lambda: io.read_points(dirs[0] / name), dirs[0] / name, FileNotFoundError)
    _clear_error(lambda: io.read_estimate(dirs[0] / "e.npz"), dirs[0] / "e.npz",
                 FileNotFoundError)
    _clear_error(lambda: io.read_anchor_track(dirs[0] / "a.npy", T), dirs[0] / "a.npy",
                 FileNotFoundError)
    _clear_error(lambda: learn.load_fit(dirs[0] / "p.npz"), dirs[0] / "p.npz",
                 FileNotFoundError)


def test_csv_frames_backwards_are_sorted_and_rows_of_a_frame_kept(dirs):
    """Long form: rows of a frame may be anywhere (a frame column going backwards is
    fine); wide form the same, one row a frame."""
    fwd = _text_case("f.csv", "frame,x,y,z\n0,1,2,3\n1,4,5,6\n1,7,8,9\n2,1,1,1\n")(dirs[0])
    back = _text_case("b.csv", "frame,x,y,z\n2,1,1,1\n1,4,5,6\n0,1,2,3\n1,7,8,9\n")(dirs[0])
    a, b = _read_all(fwd), _read_all(back)
    np.testing.assert_array_equal(a[0].frames, b[0].frames)
    np.testing.assert_array_equal(a[1], b[1])
    wide = _text_case("w.csv", "Frame,X1,Y1,Z1\n3,1,2,3\n1,4,5,6\n")(dirs[0])
    rec, q = _read_all(wide)
    assert rec.frames.tolist() == [1, 2, 3] and q[0, 0].tolist() == [4, 5, 6]


def test_chunks_are_floats_in_the_machines_byte_order(dirs):
    # before: a big-endian .npy passed the reader and failed inside JAX ("unexpected
    # TypeError") once labeling had started; float16 was labelled in float16
    p = np.nan_to_num(_points())
    for name, a, want in [("be.npy", p.astype(">f8"), np.float64),
                          ("be.npz", p.astype(">f4"), np.float32),
                          ("half.npy", p.astype(np.float16), np.float32),
                          ("int.npy", (p * 1000).astype(">i4"), np.float64)]:
        path = dirs[0] / name
        np.save(path, a) if name.endswith(".npy") else np.savez(path, points=a)
        q = _read_all(path)[1]
        assert q.dtype == want and q.dtype.isnative, (name, q.dtype)
        np.testing.assert_array_equal(q, a.astype(want))


def test_npz_frame_numbers_whole_floats_are_read(dirs):
    path = _arrays_case("rec.npz", points=_points(), frame=np.arange(T) * 2.0 + 10)(dirs[0])
    assert _read_all(path)[0].frames.tolist() == list(range(10, 22, 2))


# --------------------------------------------------------------------------- inf, huge


def test_inf_and_huge_coordinates_are_read_as_they_are(dirs):
    p = _points()
    p[1, 0, 2] = np.inf
    p[3, 2] = 1e30
    for ext in (".npz", ".npy", ".csv"):
        path = dirs[0] / f"big{ext}"
        io.write_points(path, p)
        q = _read_all(path)[1]
        assert np.isinf(q[1, 0, 2]) and np.all(q[3, 2] == 1e30)


def _line(n=4, spacing=0.1):
    """A straight static cable of n markers (and a NaN row), the anchor on marker 0."""
    p = np.full((T, n + 1, 3), np.nan)
    p[:, :n] = np.stack([np.arange(n) * spacing, np.zeros(n), np.full(n, 0.5)], -1)
    return p


def test_a_recording_at_another_scale_is_refused_before_any_work(dirs, capsys):
    """1e30 everywhere (a unit mistake) is no file error: the spacing check refuses it
    with the fix, before JAX is asked for anything."""
    path = dirs[0] / "huge.npz"
    io.write_points(path, _line() * 1e30)
    capsys.readouterr()
    rc = cli.main(["label", str(path), *LABEL, "--out", str(dirs[1] / "e.npz")])
    err = capsys.readouterr().err
    assert rc == 1 and err.count("\n") == 1, err
    assert err.startswith("dlojax label: error: --spacing is 1e-30 times the median "
                          "distance between neighbouring detections"), err
    assert "--no-strict" in err and not list(dirs[1].iterdir())


def test_non_finite_and_huge_coordinates_are_flagged_frame_by_frame(dirs, capsys):
    """The one labeling run here (~20 s of compiling). A frame with an inf is flagged
    'non-finite coordinates'; a finite 1e30 detection is a detection 1e30 m away: a stray
    left out, or a marker seen there taken for a stray and its slot filled in. Every other
    frame is labelled, the file is written, exit 0: per-frame flags are no file error. A
    recording of nothing but non-finite rows exits 3 (written, and the checks say so)."""
    p = _line()
    p[2, 1, 0] = np.inf
    p[3, 4] = (1e30, 0.0, 0.5)  # a stray at 1e30
    p[4, 2] = 1e30  # a marker at 1e30
    path, out = dirs[0] / "rec.npz", dirs[1] / "e.npz"
    io.write_points(path, p)
    argv = ["label", str(path), *LABEL, "--anchor", "0", "0", "0.5"]
    assert cli.main([*argv, "--out", str(out)]) == 0, capsys.readouterr().err
    e = io.read_estimate(out)
    assert e["status"][2] == FrameStatus.NON_FINITE and not e["ok"][2]
    assert e["ok"][[0, 1, 3, 4, 5]].all()
    np.testing.assert_array_equal(e["order"][[0, 1, 3, 5]], np.tile(np.arange(4), (4, 1)))
    np.testing.assert_array_equal(e["order"][4], [0, 1, -1, 3])  # 1e30: not this marker
    np.testing.assert_allclose(e["markers"][4, 2], p[0, 2], atol=1e-3)  # filled in
    bad = np.full_like(p, np.inf)
    io.write_points(path, bad)
    capsys.readouterr()
    assert cli.main([*argv, "--out", str(dirs[1] / "all.npz")]) == cli.EXIT_CHECK
    assert "could not be labelled" in capsys.readouterr().err
    assert (io.read_estimate(dirs[1] / "all.npz")["status"] == FrameStatus.NON_FINITE).all()


# --------------------------------------------------------------------------- the CLI


@pytest.mark.parametrize("case", list(RECORDINGS))
def test_label_refuses_a_bad_recording(dirs, capsys, case):
    path = RECORDINGS[case](dirs[0])
    _cli_error(capsys, ["label", path, *LABEL, "--out", dirs[1] / "est.npz"], path, "label",
               dirs[1])


def _first(prefix, suffix=""):
    return next(c for c in RECORDINGS if c.startswith(prefix) and c.endswith(suffix))


# one of each kind: fit reads what label reads
FIT_SAMPLE = [_first("npz-cut", "data"), _first("npzc-cut", "header"), _first("npy-cut", "data"),
              _first("c3d-cut", "data"), _first("npz-member-cut", "stored"), "c3d-empty",
              "csv-named-npz", "npz-points-objects", "npz-points-shape-TM2",
              "npz-frame-backwards", "csv-text-in-x", "csv-wide-frame-repeated"]


@pytest.mark.parametrize("case", FIT_SAMPLE)
def test_fit_refuses_a_bad_recording(dirs, capsys, case):
    path = RECORDINGS[case](dirs[0])
    _cli_error(capsys, ["fit", path, "--markers", "4", "--spacing", "0.1", "--out",
                        dirs[1] / "p.npz"], path, "fit", dirs[1])


def test_label_refuses_a_missing_input(dirs, capsys):
    path = dirs[0] / "nothing.npz"
    _cli_error(capsys, ["label", path, *LABEL, "--out", dirs[1] / "e.csv"], path, "label",
               dirs[1])


# --------------------------------------------------------------------------- anchor track


ANCHORS = {
    "too-short": lambda d: np.save(d / "a.npy", np.zeros((T - 1, 3))),
    "too-long": lambda d: np.save(d / "a.npy", np.zeros((T + 1, 3))),
    "shape-T2": lambda d: np.save(d / "a.npy", np.zeros((T, 2))),
    "shape-T31": lambda d: np.save(d / "a.npy", np.zeros((T, 3, 1))),
    "0-d": lambda d: np.save(d / "a.npy", np.float64(0)),
    "strings": lambda d: np.save(d / "a.npy", np.full((T, 3), "0")),
    "objects": lambda d: np.save(d / "a.npy", np.zeros((T, 3)).astype(object)),
    "complex": lambda d: np.save(d / "a.npy", np.zeros((T, 3), complex)),
    "bool": lambda d: np.save(d / "a.npy", np.zeros((T, 3), bool)),
    "truncated-data": lambda d: _put(d / "a.npy", _npy_bytes(np.zeros((T, 3)))[:-20]),
    "truncated-header": lambda d: _put(d / "a.npy", _npy_bytes(np.zeros((T, 3)))[:30]),
    "empty": lambda d: _put(d / "a.npy", b""),
    "csv-named-npy": lambda d: _put(d / "a.npy", "x,y,z\n0,0,0\n"),
    "npz-named-npy": lambda d: _put(d / "a.npy", _valid(d, ".npz", "n")[1]),
}


def _anchor(d, what):
    ANCHORS[what](d)
    return d / "a.npy"


@pytest.mark.parametrize("what", list(ANCHORS))
def test_read_anchor_track_refuses(dirs, what):
    path = _anchor(dirs[0], what)
    _clear_error(lambda: np.asarray(io.read_anchor_track(path, T)[0:T], float), path)


@pytest.mark.parametrize("what", list(ANCHORS))
def test_label_and_fit_refuse_a_bad_anchor_track(dirs, capsys, what):
    rec, _ = _valid(dirs[0], ".npz")
    path = _anchor(dirs[0], what)
    _cli_error(capsys, ["label", rec, *LABEL, "--anchor-track", path, "--out",
                        dirs[1] / "e.npz"], path, "label", dirs[1])
    _cli_error(capsys, ["fit", rec, "--markers", "4", "--spacing", "0.1", "--anchor-track",
                        path, "--out", dirs[1] / "p.npz"], path, "fit", dirs[1])


def test_anchor_track_of_another_format(dirs):
    path = dirs[0] / "a.csv"
    path.write_text("x,y,z\n")
    assert "unsupported anchor track format '.csv'" in _clear_error(
        lambda: io.read_anchor_track(path, T), path)


# --------------------------------------------------------------------------- --params


def _params_file(path, **change):
    """A valid parameter file, with members replaced (None: removed)."""
    from dlojax import field as F
    from dlojax.spec import DLOSpec

    learn.save_params(path, F.default_params(), DLOSpec(4, 0.1), {"mode": "test"})
    with np.load(path) as z:
        members = {k: z[k] for k in z.files}
    for k, v in change.items():
        if v is None:
            members.pop(k)
        else:
            members[k] = v
    np.savez(path, **members)
    return path


def _cut_params(k):
    def make(p):
        _params_file(p)
        p.write_bytes(p.read_bytes()[:k])
        return p
    return make


PARAMS = {
    "a-recording": lambda p: _put(p, _valid(p.parent, ".npz", "r")[1]),
    "csv-named-npz": lambda p: _put(p, "frame,x,y,z\n0,1,2,3\n"),
    "npy-named-npz": lambda p: _put(p, _npy_bytes(np.zeros(3))),
    "empty": lambda p: _put(p, b""),
    "cut-at-30": _cut_params(30),
    "cut-at-half": _cut_params(1500),
    "cut-before-end": _cut_params(-10),
    "format-other": lambda p: _params_file(p, format=np.array("something.else")),
    "format-objects": lambda p: _params_file(p, format=np.array(["x"], object)),
    "format-number": lambda p: _params_file(p, format=np.array(3)),
    "no-version": lambda p: _params_file(p, version=None),
    "version-string": lambda p: _params_file(p, version=np.array("three")),
    "version-newer": lambda p: _params_file(p, version=np.array(99)),
    "leaf-missing": lambda p: _params_file(p, param_sigma_chol=None),
    "leaf-shape": lambda p: _params_file(p, param_sigma_chol=np.zeros(7)),
    "leaf-strings": lambda p: _params_file(p, param_sigma_chol=np.array(["a", "b", "c"])),
    "leaf-nan": lambda p: _params_file(p, param_sigma_chol=np.full(3, np.nan)),
    "leaf-objects": lambda p: _params_file(p, param_sigma_chol=np.zeros(3).astype(object)),
    "n-markers-1": lambda p: _params_file(p, n_markers=np.array(1)),
    "spacing-strings": lambda p: _params_file(p, spacing=np.array("0.1")),
    "meta-not-json": lambda p: _params_file(p, meta=np.array("{mode: fit")),
    "meta-a-list": lambda p: _params_file(p, meta=np.array("[1, 2]")),
}


@pytest.mark.parametrize("what", list(PARAMS))
def test_load_fit_refuses(dirs, what):
    path = PARAMS[what](dirs[0] / "p.npz")
    _clear_error(lambda: learn.load_fit(path), path)


@pytest.mark.parametrize("what", list(PARAMS))
def test_label_and_fit_refuse_bad_params(dirs, capsys, what):
    rec, _ = _valid(dirs[0], ".npz")
    path = PARAMS[what](dirs[0] / "p.npz")
    _cli_error(capsys, ["label", rec, *LABEL, "--params", path, "--out", dirs[1] / "e.npz"],
               path, "label", dirs[1])
    _cli_error(capsys, ["fit", rec, "--markers", "4", "--spacing", "0.1", "--init", path,
                        "--out", dirs[1] / "p.npz"], path, "fit", dirs[1])


def test_a_valid_params_file_still_loads(dirs):
    params, spec, meta = learn.load_fit(_params_file(dirs[0] / "p.npz"))
    assert spec.n_markers == 4 and meta == {"mode": "test"}


# --------------------------------------------------------------------------- estimates


def _estimate(t=T, n=4, m=M, s=9):
    rng = np.random.default_rng(1)
    ok = np.ones(t, bool)
    return Estimate(order=np.tile(np.arange(n, dtype=np.int32), (t, 1)),
                    labels=np.tile(np.r_[np.arange(n), -np.ones(m - n)].astype(np.int32), (t, 1)),
                    markers=rng.normal(size=(t, n, 3)).astype(np.float32),
                    curve=rng.normal(size=(t, s, 3)).astype(np.float32),
                    score=np.zeros(t, np.float32), ok=ok,
                    status=np.zeros(t, np.int32), confidence=np.ones(t, np.float32))


def _truth(path, **change):
    e = _estimate()
    d = {"markers": e.markers, "curve": e.curve, "order": e.order, "labels": e.labels,
         "visible": np.ones((T, 4), bool), "length": np.float64(0.3), "ok": e.ok,
         "units": np.array("m")}
    d.update(change)
    np.savez(path, **{k: v for k, v in d.items() if v is not None})
    return path


def _estimate_file(ext):
    def make(d):
        path = d / f"est{ext}"
        io.write_estimate(path, _estimate())
        return path
    return make


def _cut_estimate(ext, frac):
    def make(d):
        path = _estimate_file(ext)(d)
        data = path.read_bytes()
        path.write_bytes(data[: int(len(data) * frac)])
        return path
    return make


def _estimate_csv(edit):
    def make(d):
        path = _estimate_file(".csv")(d)
        lines = path.read_text().splitlines()
        path.write_text("\n".join(edit(lines)) + "\n")
        return path
    return make


def _field(lines, column, value, row=1):
    head = lines[0].split(",")
    cells = lines[row].split(",")
    cells[head.index(column)] = value
    return [*lines[:row], ",".join(cells), *lines[row + 1:]]


ESTIMATES = {
    "npz-cut-header": _cut_estimate(".npz", 0.02),
    "npz-cut-data": _cut_estimate(".npz", 0.5),
    "csv-named-npz": lambda d: _text_case("est.npz", "frame,x\n")(d),
    "npz-empty": _bytes_case("est.npz", lambda d: b""),
    "npz-a-recording": lambda d: _valid(d, ".npz", "est")[0],
    "npz-markers-strings": lambda d: _truth(d / "est.npz", markers=np.full((T, 4, 3), "a")),
    "npz-markers-objects": lambda d: _truth(d / "est.npz",
                                            markers=np.zeros((T, 4, 3)).astype(object)),
    "npz-markers-shape-TN": lambda d: _truth(d / "est.npz", markers=np.zeros((T, 4))),
    "npz-labels-complex": lambda d: _truth(d / "est.npz", labels=np.zeros((T, M), complex)),
    "npz-frames-disagree": lambda d: _truth(d / "est.npz", ok=np.ones(T + 3, bool)),
    "npz-units-unknown": lambda d: _truth(d / "est.npz", units=np.array("furlong")),
    "npz-length-strings": lambda d: _truth(d / "est.npz", length=np.array("long")),
    "csv-empty": _bytes_case("est.csv", lambda d: b""),
    "npz-named-csv": lambda d: _put(d / "est.csv", _truth(d / "t.npz").read_bytes()),
    "csv-a-recording": lambda d: _valid(d, ".csv", "est")[0],
    "csv-text-in-x": _estimate_csv(lambda ls: _field(ls, "x_m", "abc")),
    "csv-frame-not-whole": _estimate_csv(lambda ls: _field(ls, "frame", "1.5")),
    "csv-slot-huge": _estimate_csv(lambda ls: _field(ls, "slot", "1000000000")),
    "csv-row-huge": _estimate_csv(lambda ls: _field(ls, "row", "1000000000000")),
    "csv-short-row": _estimate_csv(lambda ls: [*ls[:2], "0,1", *ls[2:]]),
    "csv-unknown-unit": _estimate_csv(lambda ls: [ls[0].replace("_m", "_in"), *ls[1:]]),
    "csv-old-layout-text": _text_case("est.csv", "frame,slot,x,y,z,observed\n0,0,1,2,x,1\n"),
    "csv-old-layout-short": _text_case("est.csv", "frame,slot,x,y,z,observed\n0,0,1\n"),
    "c3d-cut": _cut_estimate(".c3d", 0.9),
    "c3d-empty": _bytes_case("est.c3d", lambda d: b""),
    "c3d-a-recording": lambda d: _valid(d, ".c3d", "est")[0],
    "npz-named-c3d": lambda d: _put(d / "est.c3d", _truth(d / "t.npz").read_bytes()),
}


@pytest.mark.parametrize("what", list(ESTIMATES))
def test_read_estimate_refuses(dirs, what):
    path = ESTIMATES[what](dirs[0])
    _clear_error(lambda: io.read_estimate(path), path)


@pytest.mark.parametrize("what", list(ESTIMATES))
def test_evaluate_refuses_a_bad_estimate(dirs, capsys, what):
    path = ESTIMATES[what](dirs[0])
    truth = _truth(dirs[0] / "truth.npz")
    _cli_error(capsys, ["evaluate", path, truth], path, "evaluate", dirs[1])


TRUTHS = [w for w in ESTIMATES if w.startswith("npz") and "named" not in w]  # .npz files


@pytest.mark.parametrize("what", TRUTHS)
def test_evaluate_and_fit_refuse_a_bad_truth(dirs, capsys, what):
    (dirs[0] / "bad").mkdir()
    path = ESTIMATES[what](dirs[0] / "bad").rename(dirs[0] / "truth.npz")
    est = _estimate_file(".npz")(dirs[0])
    _cli_error(capsys, ["evaluate", est, path], path, "evaluate", dirs[1])
    rec, _ = _valid(dirs[0], ".npz")
    _cli_error(capsys, ["fit", rec, "--markers", "4", "--spacing", "0.1", "--truth", path,
                        "--out", dirs[1] / "p.npz"], path, "fit", dirs[1])


def test_valid_estimates_and_truth_still_evaluate(dirs, capsys):
    truth = _truth(dirs[0] / "truth.npz")
    for ext in (".npz", ".csv", ".c3d"):
        est = _estimate_file(ext)(dirs[0])
        assert cli.main(["evaluate", str(est), str(truth)]) == 0, capsys.readouterr().err
        assert "match M" in capsys.readouterr().out
