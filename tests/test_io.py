"""File formats, validation, chunked writing, progress bar and the chunk loop (no estimator)."""

import io as pyio
import zipfile

import jax.numpy as jnp
import numpy as np
import pytest

from dlojax import io
from dlojax.chunked import estimate_chunks
from dlojax.progress import Progress, format_duration
from dlojax.spec import DLOSpec, Estimate, FrameStatus


def _recording(rng, t=6, m=5, empty_rows=2):
    """Detections with NaN rows at the end of each frame (CSV keeps no empty rows, so a
    round trip through CSV gives back exactly this layout) and one all-NaN frame."""
    p = rng.normal(size=(t, m, 3))
    p[:, m - empty_rows :] = np.nan
    p[2] = np.nan
    return p


def _fake_estimate(rng, t, n=4, m=6, s=9):
    order = rng.integers(-1, m, size=(t, n)).astype(np.int32)
    ok = rng.random(t) > 0.3
    status = np.where(ok, FrameStatus.OK, FrameStatus.TOO_FEW).astype(np.int32)
    markers = rng.normal(size=(t, n, 3)).astype(np.float32)
    markers[~ok] = np.nan
    return Estimate(
        order=order,
        labels=rng.integers(-1, n, size=(t, m)).astype(np.int32),
        markers=markers,
        curve=rng.normal(size=(t, s, 3)).astype(np.float32),
        score=rng.normal(size=t).astype(np.float32),
        ok=ok,
        status=status,
        confidence=rng.random(t).astype(np.float32),
    )


# --------------------------------------------------------------------------- recordings


@pytest.mark.parametrize("ext", [".npz", ".npy", ".csv", ".c3d"])
def test_points_round_trip(tmp_path, rng, ext):
    p = _recording(rng)
    path = tmp_path / f"rec{ext}"
    io.write_points(path, p, frames=np.arange(6) + 5, rate=250.0)
    rec = io.read_points(path)
    q = rec.chunk(0, rec.n_frames)
    if ext == ".csv":
        p = p[:, :3]  # CSV holds detections only: padded to the most a frame has
    assert q.shape == p.shape and rec.n_frames == 6
    # npy holds the points only; CSV and C3D keep the numbering and (C3D) the rate.
    np.testing.assert_array_equal(rec.frames, np.arange(6) + (0 if ext == ".npy" else 5))
    assert rec.rate == (250.0 if ext in (".npz", ".c3d") else None)
    # C3D stores float32 millimetres.
    tol = 1e-6 if ext == ".c3d" else 0
    np.testing.assert_allclose(q, p, atol=tol, rtol=0)
    # Chunks read from disk agree with the whole.
    np.testing.assert_array_equal(rec.chunk(1, 4), q[1:4])


def test_npz_and_npy_are_read_from_disk_in_slices(tmp_path, rng):
    p = rng.normal(size=(20, 3, 3)).astype(np.float32)
    np.savez(tmp_path / "a.npz", points=p)
    np.save(tmp_path / "a.npy", p)
    for name in ("a.npz", "a.npy"):
        rec = io.read_points(tmp_path / name)
        assert isinstance(rec.points, io.OnDiskArray)
        np.testing.assert_array_equal(rec.chunk(7, 13), p[7:13])
        assert rec.chunk(0, 1).dtype == np.float32
    # A compressed npz cannot be sliced on disk: it is loaded instead, same values.
    np.savez_compressed(tmp_path / "c.npz", points=p)
    np.testing.assert_array_equal(io.read_points(tmp_path / "c.npz").chunk(0, 20), p)


def test_units_mm_converts_to_metres(tmp_path, rng):
    p = rng.normal(size=(3, 4, 3))
    np.save(tmp_path / "mm.npy", p * 1000.0)
    rec = io.read_points(tmp_path / "mm.npy", units="mm")
    np.testing.assert_allclose(rec.chunk(0, 3), p, rtol=1e-12)
    # C3D declares its unit: written in mm, read back in metres whatever the caller says.
    io.write_points(tmp_path / "a.c3d", p)
    np.testing.assert_allclose(io.read_points(tmp_path / "a.c3d").chunk(0, 3), p, atol=1e-6)
    with pytest.raises(ValueError, match="unknown units"):
        io.read_points(tmp_path / "mm.npy", units="inch")


def test_csv_long_form_gaps_counts_and_column_order(tmp_path):
    text = (
        "y,frame,x,quality,z\n"
        "2,10,1,9,3\n"
        "5,10,4,9,6\n"
        "8,10,7,9,9\n"
        "0.5,13,0.25,9,0.75\n"  # frames 11 and 12 have no rows
        "2.5,10,1.5,9,3.5\n"  # a late row of frame 10, kept after its others
    )
    (tmp_path / "d.csv").write_text(text)
    rec = io.read_points(tmp_path / "d.csv")
    np.testing.assert_array_equal(rec.frames, [10, 11, 12, 13])
    p = rec.chunk(0, 4)
    assert p.shape == (4, 4, 3)
    np.testing.assert_array_equal(p[0], [[1, 2, 3], [4, 5, 6], [7, 8, 9], [1.5, 2.5, 3.5]])
    assert np.all(np.isnan(p[1:3]))
    np.testing.assert_array_equal(p[3, 0], [0.25, 0.5, 0.75])
    assert np.all(np.isnan(p[3, 1:]))


@pytest.mark.parametrize(
    "text, match",
    [
        ("frame,x,y\n0,1,2\n", "lacks column"),
        ("", "lacks column"),
        ("frame,x,y,z\n0,1,2,abc\n", "not a number"),
        ("frame,x,y,z\n0,1,2\n", "not a number"),
        ("frame,x,y,z\n", "empty recording"),
        ("frame,x,y,z\n0.5,1,2,3\n", "whole numbers"),
        ("frame,x,y,z\n0,1,2,3\n999999999999,1,2,3\n", "GiB; check the frame column"),
    ],
)
def test_csv_rejects_bad_content(tmp_path, text, match):
    (tmp_path / "bad.csv").write_text(text)
    with pytest.raises(ValueError, match=match) as e:
        io.read_points(tmp_path / "bad.csv")
    assert "\n" not in str(e.value)


def test_points_validation(tmp_path):
    with pytest.raises(FileNotFoundError, match="does not exist"):
        io.read_points(tmp_path / "missing.npz")
    with pytest.raises(ValueError, match="unsupported input format '.txt'"):
        io.read_points(tmp_path / "a.txt")
    np.savez(tmp_path / "k.npz", pts=np.zeros((2, 3, 3)))
    with pytest.raises(ValueError, match="no array 'points'.*pts"):
        io.read_points(tmp_path / "k.npz")
    for shape in [(4, 3), (2, 3, 2), (2, 3, 3, 1)]:
        np.savez(tmp_path / "s.npz", points=np.zeros(shape))
        with pytest.raises(ValueError, match=r"shape \(T, M, 3\)"):
            io.read_points(tmp_path / "s.npz")
    for shape in [(0, 3, 3), (5, 0, 3)]:
        np.savez(tmp_path / "e.npz", points=np.zeros(shape))
        with pytest.raises(ValueError, match="empty recording"):
            io.read_points(tmp_path / "e.npz")
    np.savez(tmp_path / "str.npz", points=np.full((2, 2, 3), "a"))
    with pytest.raises(ValueError, match="numbers"):
        io.read_points(tmp_path / "str.npz")
    (tmp_path / "junk.npz").write_bytes(b"not a zip")
    with pytest.raises(ValueError, match="not a readable"):
        io.read_points(tmp_path / "junk.npz")
    (tmp_path / "junk.c3d").write_bytes(b"not a c3d file at all")
    with pytest.raises(ValueError, match="not a readable C3D"):
        io.read_points(tmp_path / "junk.c3d")


def test_c3d_invalid_point_conventions(tmp_path):
    """Negative residuals and zeroed coordinates mean 'no point', in any unit."""
    ezc3d = pytest.importorskip("ezc3d")
    c = ezc3d.c3d()
    c["parameters"]["POINT"]["RATE"]["value"] = [250.0]
    c["parameters"]["POINT"]["LABELS"]["value"] = ("a", "b", "c")
    c["parameters"]["POINT"]["UNITS"]["value"] = ["cm"]
    data = np.ones((4, 3, 2))
    data[:3, 0, 0] = [10.0, 20.0, 30.0]
    data[:3, 1, 1] = 0.0  # zeroed: missing
    res = np.zeros((1, 3, 2))
    res[0, 2, 0] = -1.0  # negative residual: missing
    c["data"]["points"] = data
    c["data"]["meta_points"] = {"residuals": res, "camera_masks": np.zeros((7, 3, 2), bool)}
    c["header"]["points"]["first_frame"] = 0
    c.write(str(tmp_path / "x.c3d"))
    rec = io.read_points(tmp_path / "x.c3d")
    assert rec.rate == 250.0
    p = rec.chunk(0, 2)
    np.testing.assert_allclose(p[0, 0], [0.1, 0.2, 0.3], rtol=1e-6)
    assert np.all(np.isnan(p[0, 2])) and np.all(np.isnan(p[1, 1]))
    assert np.all(np.isfinite(p[0, 1])) and np.all(np.isfinite(p[1, 0]))


# --------------------------------------------------------------------------- estimates


def _write_in_chunks(path, est, frames, units, bounds):
    t, n = est.order.shape
    w = io.open_estimate_writer(
        path, t, n, est.labels.shape[1], est.curve.shape[1], frames, units=units, rate=50.0
    )
    for a, b in bounds:
        w.write(Estimate(*(np.asarray(f)[a:b] for f in est)))
    w.close()


def test_npz_estimate_written_in_chunks_equals_the_whole(tmp_path, rng):
    est = _fake_estimate(rng, t=11)
    frames = np.arange(100, 111)
    _write_in_chunks(tmp_path / "e.npz", est, frames, "mm", [(0, 4), (4, 5), (5, 11)])
    with np.load(tmp_path / "e.npz") as z:
        assert set(z.files) >= {"order", "labels", "markers", "curve", "score", "ok", "status"}
        for k in ("order", "labels", "score", "ok", "status"):
            np.testing.assert_array_equal(z[k], getattr(est, k))
            assert z[k].dtype == np.asarray(getattr(est, k)).dtype
        np.testing.assert_allclose(z["markers"], est.markers * 1000, rtol=1e-6)
        np.testing.assert_array_equal(z["frame"], frames)
        assert str(z["units"]) == "mm"
    back = io.read_estimate(tmp_path / "e.npz")  # converted back to metres
    np.testing.assert_allclose(back["curve"], est.curve, rtol=1e-6)
    # The output is stored uncompressed, so it too can be read a slice at a time.
    with zipfile.ZipFile(tmp_path / "e.npz") as zf:
        assert all(i.compress_type == zipfile.ZIP_STORED for i in zf.infolist())
    assert list(tmp_path.iterdir()) == [tmp_path / "e.npz"]  # no temporary files left


@pytest.mark.parametrize("ext", [".csv", ".c3d"])
def test_csv_and_c3d_estimates_round_trip(tmp_path, rng, ext):
    est = _fake_estimate(rng, t=7)
    frames = np.arange(3, 10)
    _write_in_chunks(tmp_path / f"e{ext}", est, frames, "m", [(0, 2), (2, 7)])
    back = io.read_estimate(tmp_path / f"e{ext}")
    np.testing.assert_array_equal(back["frame"], frames)
    np.testing.assert_allclose(back["markers"], est.markers, atol=1e-6)  # NaN where not ok
    observed = (est.order >= 0) & est.ok[:, None]
    np.testing.assert_array_equal(back["observed"], observed)
    np.testing.assert_array_equal(back["ok"], est.ok)


def test_c3d_estimate_has_slot_labels_for_motion_capture_tools(tmp_path, rng):
    ezc3d = pytest.importorskip("ezc3d")
    est = _fake_estimate(rng, t=5, n=12)
    io.write_estimate(tmp_path / "e.c3d", est, frames=np.arange(1, 6), rate=120.0)
    c = ezc3d.c3d(str(tmp_path / "e.c3d"))  # read with the library itself
    assert list(c["parameters"]["POINT"]["LABELS"]["value"]) == [f"slot_{i:02d}" for i in range(12)]
    assert c["parameters"]["POINT"]["UNITS"]["value"][0] == "mm"
    assert c["header"]["points"]["frame_rate"] == 120.0
    pts = np.asarray(c["data"]["points"])[:3]  # (3, N, T) mm
    k = int(np.flatnonzero(est.ok)[0])
    np.testing.assert_allclose(pts[:, :, k].T, est.markers[k] * 1000, atol=1e-3)
    res = np.asarray(c["data"]["meta_points"]["residuals"])[0].T  # (T, N)
    np.testing.assert_array_equal(res[~est.ok], -1)
    np.testing.assert_array_equal(res[est.ok] > 0, est.order[est.ok] >= 0)


def test_estimate_writer_checks(tmp_path, rng):
    with pytest.raises(ValueError, match="unsupported output format"):
        io.open_estimate_writer(tmp_path / "o.txt", 3, 4, 6, 9)
    with pytest.raises(FileNotFoundError, match="does not exist"):
        io.open_estimate_writer(tmp_path / "no" / "o.npz", 3, 4, 6, 9)
    est = _fake_estimate(rng, t=3)
    w = io.open_estimate_writer(tmp_path / "o.npz", 4, 4, 6, 9)
    w.write(est)
    with pytest.raises(ValueError, match="wrote 3 of 4"):
        w.close()
    assert list(tmp_path.iterdir()) == []  # aborted: nothing half-written left behind


# --------------------------------------------------------------------------- parameters


# --------------------------------------------------------------------------- progress


class _Tty(pyio.StringIO):
    def isatty(self):
        return True


def test_progress_bar_rate_and_eta():
    now = [0.0]
    out = pyio.StringIO()
    bar = Progress(1000, "label", stream=out, enabled=True, min_interval=0, clock=lambda: now[0])
    now[0] = 2.0
    bar.update(250)  # the first update: start-up time, the rate is the overall one
    line = out.getvalue()
    assert "25%" in line and "250/1000" in line and "125 frames/s" in line
    assert "ETA 0:06" in line  # 750 frames left at 125 frames/s
    now[0] = 3.0
    bar.update(250)  # from now on the rate leaves the start-up out: 250 frames in 1 s
    assert out.getvalue().endswith("500/1000 250 frames/s ETA 0:02\x1b[K")
    now[0] = 5.0
    bar.update(600)
    bar.close()
    assert out.getvalue().endswith("1000/1000 250 frames/s in 0:05\x1b[K\n")
    assert format_duration(3725) == "1:02:05"


def test_progress_bar_says_a_line_above_itself_and_skips_untimed():
    now = [0.0]
    out, said = pyio.StringIO(), pyio.StringIO()
    bar = Progress(1000, "label", stream=out, enabled=True, min_interval=0, clock=lambda: now[0])
    now[0] = 1.0
    bar.update(100)
    bar.say("take1.npz: 100 frames", file=said)
    assert out.getvalue().endswith("\r\x1b[K") and said.getvalue() == "take1.npz: 100 frames\n"
    bar.skip(400)  # a resumed recording's frames: done, but not in the rate
    now[0] = 2.0
    bar.update(100)
    assert out.getvalue().endswith("600/1000 100 frames/s ETA 0:04\x1b[K")


def test_progress_bar_silent_off_a_terminal_unless_forced():
    quiet = pyio.StringIO()
    with Progress(10, stream=quiet) as bar:
        bar.update(10)
    assert quiet.getvalue() == ""
    tty = _Tty()
    with Progress(10, stream=tty, min_interval=0) as bar:
        bar.update(10)
    assert "10/10" in tty.getvalue()


# --------------------------------------------------------------------------- chunk loop


def _per_frame_stand_in(points, spec, params=None, anchor=None, samples=128, refine=True):
    """Not an estimator: a per-frame function of the inputs with the Estimate's shapes,
    enough to check that the chunk loop keeps every frame, in order, with its anchor."""
    b, m, _ = points.shape
    n = spec.n_markers
    finite = jnp.all(jnp.isfinite(points), axis=-1)
    count = finite.sum(axis=1)
    centre = jnp.nanmean(points, axis=1)  # (B, 3)
    if anchor is not None:
        centre = centre - jnp.broadcast_to(anchor, centre.shape)
    markers = centre[:, None, :] + spec.arclengths[None, :, None]
    status = jnp.where(count >= 2, FrameStatus.OK, FrameStatus.TOO_FEW).astype(jnp.int32)
    return Estimate(
        order=jnp.broadcast_to(jnp.arange(n, dtype=jnp.int32), (b, n)),
        labels=jnp.where(finite, 0, -1).astype(jnp.int32),
        markers=markers,
        curve=jnp.repeat(markers[:, :1], samples, axis=1),
        score=count.astype(jnp.float32),
        ok=status == FrameStatus.OK,
        status=status,
        confidence=jnp.ones((b,), jnp.float32),
    )


@pytest.mark.parametrize("anchor_kind", ["none", "point", "track"])
def test_chunked_equals_unchunked(rng, anchor_kind):
    t, m = 11, 5
    pts = rng.normal(size=(t, m, 3)).astype(np.float32)
    pts[4] = np.nan
    track = rng.normal(size=(t, 3)).astype(np.float32)
    anchor = {"none": None, "point": track[0], "track": lambda a, b: track[a:b]}[anchor_kind]
    spec = DLOSpec(4, 0.1)

    def run(chunk):
        parts = list(
            estimate_chunks(_per_frame_stand_in, lambda a, b: pts[a:b], t, spec, chunk=chunk,
                            anchor=anchor, samples=6)
        )
        assert [(a, b) for a, b, _ in parts][0][0] == 0 and parts[-1][1] == t
        return {k: np.concatenate([p[2][k] for p in parts]) for k in parts[0][2]}

    whole, chunked = run(1000), run(4)  # 4 + 4 + 3, the last padded to 4
    for k in whole:
        assert chunked[k].shape[0] == t
        np.testing.assert_array_equal(chunked[k], whole[k])
    assert not whole["ok"][4] and whole["ok"].sum() == t - 1
    shift = {"none": 0.0, "point": track[0], "track": track}[anchor_kind]
    good = np.arange(t) != 4
    expect = pts[good].mean(axis=1) - (shift[good] if anchor_kind == "track" else shift)
    np.testing.assert_allclose(whole["markers"][good, 0], expect, rtol=1e-5, atol=1e-6)


def test_chunk_loop_compiles_once_for_all_chunks(rng):
    traces = []

    def counting(points, spec, **kw):
        traces.append(points.shape)
        return _per_frame_stand_in(points, spec, **kw)

    pts = rng.normal(size=(10, 3, 3)).astype(np.float32)
    out = list(estimate_chunks(counting, lambda a, b: pts[a:b], 10, DLOSpec(3, 0.1), chunk=3))
    # rows padded to a multiple of ROW_BUCKET, and sliced off again
    assert traces == [(3, 8, 3)]
    assert [e["labels"].shape for _, _, e in out] == [(3, 3)] * 3 + [(1, 3)]
    # a shorter recording with more rows: the same compiled shape
    other = rng.normal(size=(2, 5, 3)).astype(np.float32)
    out = list(estimate_chunks(counting, lambda a, b: other[a:b], 2, DLOSpec(3, 0.1), chunk=3))
    assert traces == [(3, 8, 3)]  # compiled once for both
    assert [e["labels"].shape for _, _, e in out] == [(2, 5)]
    with pytest.raises(ValueError, match="at least 1"):
        list(estimate_chunks(counting, lambda a, b: pts[a:b], 10, DLOSpec(3, 0.1), chunk=0))


def test_c3d_without_its_reader_says_how_to_install_it(tmp_path, rng, monkeypatch):
    import sys

    monkeypatch.setitem(sys.modules, "ezc3d", None)  # makes `import ezc3d` fail
    with pytest.raises(ValueError, match=r'pip install "dlojax\[c3d\]"'):
        io.write_points(tmp_path / "a.c3d", rng.normal(size=(2, 3, 3)))
    (tmp_path / "b.c3d").write_bytes(b"x")
    with pytest.raises(ValueError, match=r'pip install "dlojax\[c3d\]"'):
        io.read_points(tmp_path / "b.c3d")
    with pytest.raises(ValueError, match=r'pip install "dlojax\[c3d\]"'):
        io.open_estimate_writer(tmp_path / "e.c3d", 2, 3, 4, 5)
