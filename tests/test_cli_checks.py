"""The command's checks of plausible input that would give a wrong answer: units, the
anchor's scale, the marker count, a missing anchor, most frames failing; and what a user
audits afterwards (the labelled CSV read back, the C3D's rate and flags, the progress).

One simulated cable (8 markers 80 mm apart, 20 % hidden, one stray a frame) in mm, as a
mocap export would give it; every run shares one chunk shape, so the suite compiles the
estimator once for all of them.
"""

import numpy as np
import pytest

from dlojax import io
from dlojax.cli import EXIT_CHECK, main
from dlojax.diagnose import MarkerCountCheck, SlotJumpCheck
from dlojax.spec import FrameStatus
from dlojax.synthetic import make_recording

N, SPACING_MM, T = 8, 80.0, 48
RUN = ["--chunk", "48", "--no-refine", "--no-progress"]


@pytest.fixture(scope="module")
def rec(tmp_path_factory):
    """The recording in mm: a long-form CSV that declares no unit (frame,x,y,z) and its
    anchor track in mm and in metres; the truth in metres."""
    d = tmp_path_factory.mktemp("checks")
    r = make_recording(seed=3, n_frames=T, n_markers=N, length=SPACING_MM * (N - 1) * 1e-3,
                       hide_fraction=0.2, n_outliers=1)
    # away from the tracker's origin, as a cable in a tracked volume is
    offset = np.array([0.9, -0.4, 1.3])
    r = r._replace(points=r.points + offset, anchor=r.anchor + offset,
                   markers=r.markers + offset, curve=r.curve + offset)
    pts = np.asarray(r.points) * 1e3
    fi, ri = np.nonzero(~np.all(np.isnan(pts), axis=-1))
    with open(d / "rec.csv", "w") as f:
        f.write("frame,x,y,z\n")
        np.savetxt(f, np.column_stack([fi, pts[fi, ri]]), fmt=["%d"] + ["%.6f"] * 3,
                   delimiter=",")
    np.save(d / "anchor_mm.npy", np.asarray(r.anchor) * 1e3)
    np.save(d / "anchor_m.npy", np.asarray(r.anchor))
    # the same with the clamp 16 cm from the tracker's origin: an anchor in m read as mm
    # lies at the origin, within a cable length of the detections but two spacings from
    # the end it holds
    near = offset - [0.15, 0.05, 0.0]
    with open(d / "origin.csv", "w") as f:
        f.write("frame,x,y,z\n")
        np.savetxt(f, np.column_stack([fi, pts[fi, ri] - near * 1e3]),
                   fmt=["%d"] + ["%.6f"] * 3, delimiter=",")
    np.save(d / "origin_anchor_m.npy", np.asarray(r.anchor) - near)
    return d, r


def _label(d, *args, out="est.npz"):
    return main(["label", str(d / "rec.csv"), *map(str, args), *RUN, "--out", str(d / out)])


def test_the_right_call_labels_and_exits_0(rec, capsys):
    d, r = rec
    assert _label(d, "--markers", N, "--spacing", SPACING_MM, "--units", "mm",
                  "--anchor-track", d / "anchor_mm.npy") == 0
    e = io.read_estimate(d / "est.npz")
    assert str(e["units"]) == "mm"  # the output stamped with the unit of the numbers
    truth = r.truth()
    mine = np.all(np.isfinite(e["markers"]), axis=(1, 2))
    err = np.linalg.norm(e["markers"] - truth["markers"], axis=-1)[mine]
    assert np.median(err) < 2e-3  # metres: read back in metres, the unit converted


def test_spacing_in_metres_on_millimetre_data_names_the_fix(rec, capsys):
    d, _ = rec
    rc = _label(d, "--markers", N, "--spacing", 0.08, "--anchor-track", d / "anchor_m.npy")
    err = capsys.readouterr().err
    assert rc == 1 and not (d / "est_bad.npz").exists()
    line = err.strip().splitlines()
    assert len(line) == 1 and "--units mm" in line[0] and "--spacing 80" in line[0]


def test_millimetre_spacing_and_data_without_units_is_refused(rec, capsys):
    d, _ = rec
    rc = _label(d, "--markers", N, "--spacing", SPACING_MM, "--anchor-track",
                d / "anchor_mm.npy", out="x.npz")
    err = capsys.readouterr().err
    assert rc == 1 and "--units mm" in err and not (d / "x.npz").exists()


def test_an_anchor_in_metres_with_units_mm_is_refused(rec, capsys):
    d, _ = rec
    rc = _label(d, "--markers", N, "--spacing", SPACING_MM, "--units", "mm",
                "--anchor-track", d / "anchor_m.npy", out="x.npz")
    err = capsys.readouterr().err
    assert rc == 1 and "anchor" in err and "give the anchor in mm" in err
    rc = _label(d, "--markers", N, "--spacing", SPACING_MM, "--units", "mm", "--anchor",
                0.1, 0.2, 0.3, out="x.npz")
    assert rc == 1 and "anchor" in capsys.readouterr().err
    rc = main(["label", str(d / "origin.csv"), "--markers", str(N), "--spacing",
               str(SPACING_MM), "--units", "mm", "--anchor-track",
               str(d / "origin_anchor_m.npy"), *RUN, "--out", str(d / "x.npz")])
    assert rc == 1 and "if its numbers are in m" in capsys.readouterr().err


def test_one_marker_too_few_exits_3_naming_markers(rec, capsys):
    d, _ = rec
    rc = _label(d, "--markers", N - 1, "--spacing", SPACING_MM, "--units", "mm",
                "--anchor-track", d / "anchor_mm.npy", out="few.npz")
    err = capsys.readouterr().err
    assert rc == EXIT_CHECK and "--markers" in err
    assert (d / "few.npz").exists()  # written all the same: nothing lost
    assert _label(d, "--markers", N - 1, "--spacing", SPACING_MM, "--units", "mm",
                  "--anchor-track", d / "anchor_mm.npy", "--no-strict", out="few.npz") == 0


def test_no_anchor_exits_3_naming_the_anchor(rec, capsys):
    d, _ = rec
    rc = _label(d, "--markers", N, "--spacing", SPACING_MM, "--units", "mm", out="free.npz")
    err = capsys.readouterr().err
    assert rc == EXIT_CHECK and "--anchor" in err


def test_most_frames_failing_exits_3_with_a_fix(rec, capsys):
    d, _ = rec
    # the tracker lost the cable: one detection a frame from frame 8 on, no anchor
    lines = (d / "rec.csv").read_text().splitlines()
    kept, seen = [lines[0]], set()
    for line in lines[1:]:
        f = int(line.split(",")[0])
        if f < 8 or f not in seen:
            kept.append(line)
            seen.add(f)
    (d / "lost.csv").write_text("\n".join(kept) + "\n")
    rc = main(["label", str(d / "lost.csv"), "--markers", str(N), "--spacing", str(SPACING_MM),
               "--units", "mm", *RUN, "--out", str(d / "lost.npz")])
    err = capsys.readouterr().err
    assert rc == EXIT_CHECK
    assert f"{T - 8} of {T} frames could not be labelled" in err and "--markers" in err
    e = io.read_estimate(d / "lost.npz")
    assert np.sum(e["status"] == FrameStatus.TOO_FEW) == T - 8  # every frame kept, flagged


def test_strict_fails_on_a_warning(rec, capsys):
    d, _ = rec
    # a spacing five times the cable's: warned about (not refused), labelled
    args = ["--markers", N, "--spacing", 5 * SPACING_MM, "--units", "mm",
            "--anchor-track", d / "anchor_mm.npy"]
    assert _label(d, *args, out="long.npz") == 0
    assert "warning: --spacing is" in capsys.readouterr().err
    assert _label(d, *args, "--strict", out="long.npz") == EXIT_CHECK


def test_labelled_csv_round_trips_labels_raw_points_and_flags(rec):
    d, _ = rec
    args = ["--markers", N, "--spacing", SPACING_MM, "--units", "mm",
            "--anchor-track", d / "anchor_mm.npy"]
    assert _label(d, *args, out="lab.npz") == 0
    assert _label(d, *args, out="lab.csv") == 0
    a, c = io.read_estimate(d / "lab.npz"), io.read_estimate(d / "lab.csv")
    assert str(c["units"]) == "mm"
    kept = a["ok"] | (a["status"] == FrameStatus.IN_DOUBT)
    np.testing.assert_array_equal(c["order"][kept], a["order"][kept])
    m = c["labels"].shape[1]
    np.testing.assert_array_equal(c["labels"][kept], a["labels"][kept][:, :m])
    for k in ("ok", "status"):
        np.testing.assert_array_equal(c[k], a[k])
    np.testing.assert_allclose(c["confidence"], a["confidence"], atol=1e-6)
    np.testing.assert_allclose(c["score"], a["score"], rtol=1e-6)  # -inf: written empty
    np.testing.assert_allclose(c["markers"][kept], a["markers"][kept], atol=1e-8)
    # every detection is in the CSV, on the line of the input it came from
    pts = io.read_points(d / "rec.csv", units="mm")
    raw = pts.chunk(0, T)
    np.testing.assert_allclose(c["points"], raw[:, :m], atol=1e-9)
    lines = (d / "rec.csv").read_text().splitlines()
    f, r = np.nonzero(c["line"] > 0)
    for fi, ri in list(zip(f, r))[:40]:
        fields = lines[c["line"][fi, ri] - 1].split(",")
        assert int(fields[0]) == c["frame"][fi]
        np.testing.assert_allclose([float(v) * 1e-3 for v in fields[1:]], c["points"][fi, ri])
    seen = np.all(np.isfinite(raw), axis=-1)
    assert np.array_equal(c["line"] > 0, seen[:, :m])


def test_c3d_output_keeps_the_rate_and_the_flags(rec, capsys):
    pytest.importorskip("ezc3d")
    d, _ = rec
    args = ["--markers", N, "--spacing", SPACING_MM, "--units", "mm",
            "--anchor-track", d / "anchor_mm.npy"]
    assert _label(d, *args, out="lab.npz") == 0
    assert _label(d, *args, out="lab.c3d") == 0
    assert "--rate" in capsys.readouterr().err  # a CSV has no rate: said, not silent
    assert _label(d, *args, "--rate", 240, out="lab.c3d") == 0
    a, c = io.read_estimate(d / "lab.npz"), io.read_estimate(d / "lab.c3d")
    assert float(c["rate"]) == 240
    np.testing.assert_array_equal(c["status"], a["status"])
    np.testing.assert_array_equal(c["ok"], a["ok"])
    np.testing.assert_allclose(c["score"], a["score"], rtol=1e-6)


def test_semicolons_and_other_column_names_read_alike(rec):
    d, _ = rec
    text = (d / "rec.csv").read_text().replace(",", ";").replace("frame;x;y;z", "time;a;b;c")
    (d / "semi.csv").write_text(text)
    args = ["--markers", N, "--spacing", SPACING_MM, "--units", "mm", "--anchor-track",
            d / "anchor_mm.npy", *RUN]
    assert main(["label", str(d / "semi.csv"), *map(str, args), "--columns", "time,a,b,c",
                 "--out", str(d / "semi.npz")]) == 0
    assert _label(d, *args[:-len(RUN)], out="lab.npz") == 0
    np.testing.assert_array_equal(io.read_estimate(d / "semi.npz")["order"],
                                  io.read_estimate(d / "lab.npz")["order"])


def test_first_line_and_compiling_note_on_a_terminal(rec, capsys):
    d, _ = rec
    assert main(["label", str(d / "rec.csv"), "--markers", str(N), "--spacing",
                 str(SPACING_MM), "--units", "mm", "--anchor-track", str(d / "anchor_mm.npy"),
                 "--chunk", "48", "--no-refine", "--progress", "--out",
                 str(d / "p.npz")]) == 0
    err = capsys.readouterr().err
    first = err.split("\n")[0]
    assert first.startswith(f"dlojax label: {d / 'rec.csv'}: {T} frames")
    assert "compiling for 16 rows x 48 frames" in err  # rows padded to a multiple of 8


# --------------------------------------------------------------------------- the checks


def _straight(n=8, frames=40, spacing=0.08):
    """A straight cable of n markers sliding along x: (frames, n, 3), the true order."""
    x = np.arange(n) * spacing
    pts = np.stack([np.stack([x + 0.002 * t, 0 * x, 0 * x], -1) for t in range(frames)])
    return pts, np.broadcast_to(np.arange(n), (frames, n))


def test_marker_count_check_sees_the_marker_left_out():
    pts, order = _straight(9)
    told = order[:, :8]  # labelled as 8: the 9th marker left out beyond slot 7
    labels = np.where(np.arange(9) < 8, np.arange(9), -1)[None].repeat(len(pts), 0)
    check = MarkerCountCheck(0.08)
    check.add(pts, told, labels, np.ones(len(pts), bool))
    assert check.message(8) is not None and "--markers" in check.message(8)
    right = MarkerCountCheck(0.08)
    right.add(pts, order, np.broadcast_to(np.arange(9), (len(pts), 9)), np.ones(len(pts), bool))
    assert right.message(9) is None
    # a stray off to the side of the chain, not beyond an end: no finding
    side = np.concatenate([pts[:, :8], pts[:, 3:4] + [0, 0.06, 0]], axis=1)
    check = MarkerCountCheck(0.08)
    check.add(side, told, labels, np.ones(len(pts), bool))
    assert check.message(8) is None


def test_slot_jump_check_sees_reversed_and_shifted_frames():
    pts, order = _straight()
    still = SlotJumpCheck()
    still.add(pts, order, np.ones(len(pts), bool))
    assert still.jumps == 0 and still.message() is None
    jumpy = order.copy()
    jumpy[5::4] = jumpy[5::4, ::-1]  # reversed every fourth frame
    jumpy[7::8, 1:] = order[7::8, :-1]  # shifted by one slot
    jumpy[7::8, 0] = -1
    check = SlotJumpCheck()
    check.add(pts[:20], jumpy[:20], np.ones(20, bool))  # in two chunks: the cut counts too
    check.add(pts[20:], jumpy[20:], np.ones(len(pts) - 20, bool))
    assert check.jumps >= 10 and "--anchor" in check.message()


def test_evaluate_reads_each_file_in_its_unit_or_refuses(rec, capsys):
    d, r = rec
    from dlojax.cli.simulate import _rows_as_in_csv

    r.save_truth(d / "truth.npz", units="m")
    _rows_as_in_csv(d / "truth.npz", np.asarray(r.points))  # rows as the CSV holds them
    args = ["--markers", N, "--spacing", SPACING_MM, "--units", "mm",
            "--anchor-track", d / "anchor_mm.npy"]
    assert _label(d, *args, out="lab.npz") == 0
    assert _label(d, *args, out="lab.csv") == 0
    capsys.readouterr()
    tables = {}
    for name in ("lab.npz", "lab.csv"):
        assert main(["evaluate", str(d / name), str(d / "truth.npz")]) == 0
        out = capsys.readouterr().out
        head, _, row = out.splitlines()[:3]
        tables[name] = dict(zip(head.split("|")[2:-1], row.split("|")[2:-1]))
        # what a CSV cannot give is said, not left out without a word
        assert ("note: length and cross-section errors need the centerline" in out) == (
            name == "lab.csv")
    npz, csv = tables["lab.npz"], tables["lab.csv"]
    assert float(csv[" match M "]) > 0.5  # mm read as mm: not the 0.000 of m against mm
    for k in (" frames exact % ", " markers right % ", " match M "):
        assert csv[k] == npz[k]
    # an estimate CSV that declares no unit, in mm: refused without --units, read with it
    text = (d / "lab.csv").read_text().splitlines()
    text[0] = text[0].replace("_mm", "")
    (d / "old.csv").write_text("\n".join(text) + "\n")
    assert main(["evaluate", str(d / "old.csv"), str(d / "truth.npz")]) == 1
    assert "--units mm" in capsys.readouterr().err
    assert main(["evaluate", str(d / "old.csv"), str(d / "truth.npz"), "--units", "mm"]) == 0
    assert capsys.readouterr().out.splitlines()[2] == "|".join(
        ["| old.csv "] + [f"{v}" for v in list(csv.values())]) + "|"
