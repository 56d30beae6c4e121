"""The ``dlojax`` command on files it writes: formats in and out, chunking, bad input.

Subprocesses pay the JAX import and compilation each time, so there are few of them;
the rest goes through ``main(argv)`` in this process.
"""

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from dlojax import io
from dlojax.cli import compile_cache_dir, main
from dlojax.spec import FrameStatus

ROOT = Path(__file__).resolve().parents[1]
N, T, M = 8, 12, 11  # M as the sensor model pads N = 8 with one ghost
SPACING = 0.1


def _start(*args, env=None):
    env = dict(os.environ, **(env or {}),
               PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    return subprocess.Popen([sys.executable, "-m", "dlojax", *map(str, args)], env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def _finish(proc, check=True):
    out, err = proc.communicate(timeout=600)
    r = subprocess.CompletedProcess(proc.args, proc.returncode, out, err)
    if check:
        assert r.returncode == 0, r.stderr
    return r


def _cli(*args, check=True):
    return _finish(_start(*args), check)


def _arc_recording(seed=0):
    """A bending arc of N markers, 0.25 mm noise, one marker hidden now and then, one
    outlier (three in frame 10, so that one frame fills all M rows and a CSV of it has as
    many), shuffled rows with NaN padding; frame 3 empty, frame 5 with an inf, frame 7
    with a single detection."""
    rng = np.random.default_rng(seed)
    s = np.arange(N) * SPACING
    pts = np.full((T, M, 3), np.nan)
    for f in range(T):
        k = 1.0 + 0.1 * f  # curvature, 1/m
        p = np.stack([np.sin(k * s) / k, (1 - np.cos(k * s)) / k, 0.01 * f + 0 * s], -1)
        p += rng.normal(scale=0.25e-3, size=p.shape)
        rows = [p[i] for i in range(N) if not (f % 4 == 1 and i == 4)]
        rows.append(p[2] + [0.0, 0.0, 0.05])
        if f == 10:
            rows += [p[5] + [0.0, 0.0, -0.05], p[6] + [0.0, 0.04, 0.0]]
        pts[f, rng.permutation(M)[: len(rows)]] = rows
    pts[3] = np.nan
    pts[5, np.flatnonzero(np.isfinite(pts[5, :, 0]))[0], 1] = np.inf
    pts[7] = np.nan
    pts[7, 0] = [0.0, 0.0, 0.0]
    return pts


# --------------------------------------------------------------------------- bad input


@pytest.fixture(scope="module")
def bad_files(tmp_path_factory):
    d = tmp_path_factory.mktemp("bad")
    np.savez(d / "good.npz", points=_arc_recording())
    np.savez(d / "shape.npz", points=np.zeros((4, 5, 2)))
    np.savez(d / "empty.npz", points=np.zeros((0, 5, 3)))
    (d / "nocol.csv").write_text("frame,x,y\n0,1,2\n")
    (d / "text.csv").write_text("frame,x,y,z\n0,1,2,3\n0,1,two,3\n")
    (d / "header.csv").write_text("frame,x,y,z\n")
    (d / "rec.txt").write_text("1 2 3\n")
    np.save(d / "track.npy", np.zeros((T + 1, 3)))
    return d


BAD = [
    (["label", "{d}/missing.npz"], "does not exist"),
    (["label", "{d}/shape.npz"], "shape (T, M, 3)"),
    (["label", "{d}/empty.npz"], "empty recording"),
    (["label", "{d}/nocol.csv"], "lacks column(s) z"),
    (["label", "{d}/text.csv"], "not a number"),
    (["label", "{d}/header.csv"], "empty recording"),
    (["label", "{d}/rec.txt"], "unsupported input format"),
    (["label", "{d}/good.npz", "--spacing", "0"], "--spacing must be positive"),
    (["label", "{d}/good.npz", "--spacing=-0.1"], "--spacing must be positive"),
    (["label", "{d}/good.npz", "--markers", "1"], "--markers must be at least 2"),
    (["label", "{d}/good.npz", "--spacing", "0.1", "0.2"], "one per gap (7 for 8 markers)"),
    (["label", "{d}/good.npz", "--out", "{d}/est.txt"], "unsupported output format"),
    (["label", "{d}/good.npz", "--out", "{d}/no/est.npz"], "does not exist"),
    (["label", "{d}/good.npz", "--anchor-track", "{d}/track.npy"], "must have shape (12, 3)"),
    (["label", "{d}/good.npz", "--spacing", "abc"], "invalid float value"),
    (["label", "{d}/good.npz", "--params", "{d}/none.npz"], "parameter file"),
    (["evaluate", "{d}/missing.npz", "{d}/good.npz"], "does not exist"),
    (["simulate", "--out", "{d}/sim.npz", "--markers", "1"], "--markers must be at least 2"),
]


@pytest.mark.parametrize("argv, message", BAD, ids=[m for _, m in BAD])
def test_bad_input_is_one_line_and_nonzero(bad_files, capsys, argv, message):
    argv = [a.format(d=bad_files) for a in argv]
    if argv[0] == "label":
        base = {"--markers": str(N), "--spacing": str(SPACING), "--out": f"{bad_files}/e.npz"}
        for k, v in base.items():
            if not any(a == k or a.startswith(k + "=") for a in argv):
                argv += [k, v]
    try:
        rc = main(argv)
    except SystemExit as e:  # argparse's own usage errors
        rc = e.code
    err = capsys.readouterr().err
    assert rc != 0
    assert message in err
    assert "Traceback" not in err
    lines = [ln for ln in err.splitlines() if not ln.startswith("dlojax: warning")]
    assert len(lines) == 1, err
    assert not (bad_files / "e.npz").exists()


@pytest.mark.parametrize("command", ["label", "simulate", "evaluate", "demo", None])
def test_help_with_an_example(capsys, command):
    with pytest.raises(SystemExit) as e:
        main(([command] if command else []) + ["--help"])
    assert e.value.code == 0
    out = capsys.readouterr().out
    assert "example" in out and "dlojax " in out


def test_missing_file_in_a_subprocess_has_no_traceback(tmp_path):
    r = _cli("label", tmp_path / "none.csv", "--markers", 8, "--spacing", 0.1, "--out",
             tmp_path / "e.npz", check=False)
    assert r.returncode == 1
    missing = tmp_path / "none.csv"
    assert r.stderr.strip() == f"dlojax label: error: input file '{missing}' does not exist"
    assert r.stdout == ""


# --------------------------------------------------------------------------- label runs


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    """One recording in each input format, labelled by subprocesses (one per format, each
    to a different output format): npz whole, CSV and C3D in chunks of 5 frames."""
    d = tmp_path_factory.mktemp("runs")
    pts = _arc_recording()
    io.write_points(d / "rec.npz", pts)
    io.write_points(d / "rec.csv", pts)
    io.write_points(d / "rec.c3d", pts)
    args = ["--markers", N, "--chunk", 5, "--anchor", 0, 0, 0]
    # Each subprocess pays its own import and compilation; the C3D run, whose chunk shape is
    # the CSV run's, comes after it and finds the compiled code in the command's own
    # compilation cache (where JAX has none: the suite's is unset for these runs).
    cache = {"JAX_COMPILATION_CACHE_DIR": "", "XDG_CACHE_HOME": str(d / "xdg")}
    whole = _start("label", d / "rec.npz", "--spacing", SPACING, *args, "--chunk", 1000,
                   "--out", d / "whole.npz", env=dict(cache, XDG_CACHE_HOME=str(d / "xdg_off"),
                                                      DLOJAX_COMPILE_CACHE="off"))
    out = {"csv": _finish(_start("label", d / "rec.csv", "--spacing", SPACING, *args,
                                 "--out", d / "b.csv", env=cache))}
    out["c3d"] = _finish(_start("label", d / "rec.c3d", "--spacing", SPACING * 1000, "--units",
                                "mm", *args, "--out", d / "c.c3d", env=cache))
    out["npz"] = _finish(whole)
    return d, pts, out


@pytest.fixture(scope="module")
def chunked(runs):
    """The npz recording labelled in this process in chunks of 5 (4 + the padded last)."""
    d = runs[0]
    assert main(["label", str(d / "rec.npz"), "--markers", str(N), "--spacing", str(SPACING),
                 "--chunk", "5", "--anchor", "0", "0", "0", "--out", str(d / "a.npz")]) == 0
    return io.read_estimate(d / "a.npz")


def test_the_command_keeps_compiled_code_between_runs(runs):
    d = runs[0]
    kept = [f for f in (d / "xdg" / "dlojax" / "jit").rglob("*") if f.is_file()]
    assert kept, "no compilation cache written under XDG_CACHE_HOME/dlojax/jit"
    assert not (d / "xdg_off").exists()  # DLOJAX_COMPILE_CACHE=off: none


@pytest.mark.parametrize("env, where", [
    ({}, Path("~/.cache/dlojax/jit").expanduser()),
    ({"XDG_CACHE_HOME": "/x"}, Path("/x/dlojax/jit")),
    ({"XDG_CACHE_HOME": "/x", "DLOJAX_COMPILE_CACHE": "/y/c"}, Path("/y/c")),
    ({"DLOJAX_COMPILE_CACHE": "off"}, None),
    ({"DLOJAX_COMPILE_CACHE": " 0 "}, None),
    ({"DLOJAX_COMPILE_CACHE": ""}, None),
    ({"JAX_COMPILATION_CACHE_DIR": "/z", "DLOJAX_COMPILE_CACHE": "/y"}, None),
    ({"JAX_COMPILATION_CACHE_DIR": "", "XDG_CACHE_HOME": "/x"}, Path("/x/dlojax/jit")),
])
def test_compile_cache_dir_follows_the_environment(env, where):
    assert compile_cache_dir(env) == where


def test_label_npz_output_follows_the_contract(runs):
    d, pts, out = runs
    e = io.read_estimate(d / "whole.npz")
    assert e["order"].shape == (T, N) and e["labels"].shape == (T, M)
    assert e["markers"].shape == (T, N, 3) and e["curve"].shape == (T, 128, 3)
    assert e["score"].shape == e["ok"].shape == e["status"].shape == (T,)
    assert e["ok"].dtype == bool
    # Bad frames are flagged and kept, in place, with a reason.
    assert not e["ok"][[3, 5, 7]].any()
    assert e["status"][5] == FrameStatus.NON_FINITE
    assert e["status"][3] == e["status"][7] == FrameStatus.TOO_FEW
    np.testing.assert_array_equal(e["ok"], e["status"] == FrameStatus.OK)
    # each frame's centre of mass, from its curve; no load figures without --density
    from dlojax.load import centre_of_mass

    assert e["centre_of_mass"].shape == (T, 3) and "force" not in e and "moment" not in e
    np.testing.assert_allclose(e["centre_of_mass"], centre_of_mass(e["curve"]), atol=1e-6)
    assert np.isnan(e["centre_of_mass"][[3, 7]]).all()  # frames not reconstructed
    assert np.isfinite(e["centre_of_mass"][0]).all()
    stdout = out["npz"].stdout
    assert "non-finite coordinates" in stdout and "too few detections" in stdout
    assert f"{T} frames" in stdout


def test_chunked_and_unchunked_runs_agree(runs, chunked):
    w = io.read_estimate(runs[0] / "whole.npz")
    for k in ("order", "labels", "ok", "status"):
        np.testing.assert_array_equal(chunked[k], w[k])
    for k in ("markers", "curve", "score"):
        np.testing.assert_allclose(chunked[k], w[k], rtol=1e-5, atol=1e-7)


def test_tangent_rule_reaches_the_labeling(runs, chunked):
    from dlojax import cli
    from dlojax.labeling import DEFAULT_TANGENT, TANGENTS

    from dlojax.chunked import DEFAULT_CHUNK

    assert cli.TANGENTS == TANGENTS and cli.DEFAULT_TANGENT == DEFAULT_TANGENT
    assert cli.CHUNK == DEFAULT_CHUNK  # the parser's copy, kept free of JAX
    d = runs[0]
    assert main(["label", str(d / "rec.npz"), "--markers", str(N), "--spacing", str(SPACING),
                 "--chunk", "5", "--anchor", "0", "0", "0", "--tangent", "circle",
                 "--no-refine", "--out", str(d / "circle.npz")]) == 0
    e = io.read_estimate(d / "circle.npz")
    # a circle arc: both hypotheses of the tangent agree on it
    np.testing.assert_array_equal(e["order"], chunked["order"])


def test_tangent_rule_reaches_the_fresh_labelings_of_tracking(runs, monkeypatch):
    """``--track --tangent circle``: the tracker labels its fresh frames with that rule."""
    from dlojax import tracking

    real, seen = tracking.track, []

    def track(*args, options, **kw):
        seen.append(options.labeling.tangent)
        return real(*args, options=options, **kw)

    monkeypatch.setattr(tracking, "track", track)
    d = runs[0]
    assert main(["label", str(d / "rec.npz"), "--markers", str(N), "--spacing", str(SPACING),
                 "--anchor", "0", "0", "0", "--track", "--tangent", "circle", "--no-refine",
                 "--no-progress", "--out", str(d / "track_circle.npz")]) == 0
    assert seen and set(seen) == {"circle"}


def test_track_refuses_labeling_options_of_another_type():
    from dlojax.spec import DLOSpec
    from dlojax.tracking import TrackOptions, track

    with pytest.raises(ValueError, match="LabelOptions"):
        track(np.zeros((2, 3, 3)), DLOSpec(3, 0.1),
              options=TrackOptions(labeling=dict(tangent="circle")))


def test_each_output_format_holds_the_same_estimate(runs, chunked):
    d = runs[0]
    base = ["label", str(d / "rec.npz"), "--markers", str(N), "--spacing", str(SPACING),
            "--chunk", "5", "--anchor", "0", "0", "0", "--out"]
    a = chunked
    # CSV and C3D hold a frame in doubt's positions (its chain kept) and each frame's
    # judgement: ok, status and confidence
    labelled = a["ok"] | (a["status"] == FrameStatus.IN_DOUBT)
    observed = (a["order"] >= 0) & labelled[:, None]
    for ext, tol in ((".csv", 1e-7), (".c3d", 1e-6)):
        assert main(base + [str(d / f"a{ext}")]) == 0
        r = io.read_estimate(d / f"a{ext}")
        np.testing.assert_array_equal(r["frame"], np.arange(T))
        np.testing.assert_allclose(r["markers"][labelled], a["markers"][labelled], atol=tol)
        np.testing.assert_array_equal(r["observed"], observed)
        np.testing.assert_array_equal(r["ok"], a["ok"])
        np.testing.assert_array_equal(r["status"], a["status"])
        np.testing.assert_allclose(r["confidence"], a["confidence"], atol=1e-6)
    r = io.read_estimate(d / "a.csv")  # the CSV's labels too, and the raw detections
    np.testing.assert_allclose(r["centre_of_mass"], a["centre_of_mass"], atol=1e-7)
    np.testing.assert_array_equal(r["order"][labelled], a["order"][labelled])
    pts = io.read_points(d / "rec.npz").chunk(0, T)
    got = r["points"]
    both = np.isfinite(got).all(-1)
    assert both.sum() == np.isfinite(pts).all(-1).sum()  # every finite detection is there
    np.testing.assert_allclose(got[both], pts[:, : got.shape[1]][both], atol=1e-7)


def test_each_input_format_gives_the_same_estimate(runs):
    d, _, _ = runs
    a = io.read_estimate(d / "whole.npz")
    b = io.read_estimate(d / "b.csv")  # CSV input, CSV output
    c = io.read_estimate(d / "c.c3d")  # C3D input in mm, C3D output
    # CSV cannot hold the inf of frame 5 as a detection and C3D drops it as invalid:
    # compare the frames that every format could express.
    same = np.ones(T, bool)
    same[5] = False
    labelled = a["ok"] | (a["status"] == FrameStatus.IN_DOUBT)  # as above
    for r, tol in ((b, 1e-5), (c, 1e-5)):  # 0.01 mm
        np.testing.assert_array_equal(r["ok"][same], a["ok"][same])
        good = same & labelled
        np.testing.assert_allclose(r["markers"][good], a["markers"][good], atol=tol)
        np.testing.assert_array_equal(r["observed"][good],
                                      ((a["order"] >= 0) & labelled[:, None])[good])
    assert list(c["slot_names"]) == [f"slot_{i:02d}" for i in range(N)]


def test_unit_mistake_is_refused_with_the_fix(runs, chunked, capsys):
    d, pts, _ = runs
    np.save(d / "plain.npy", pts)  # a .npy declares no unit: --units applies to it
    args = ["label", str(d / "plain.npy"), "--markers", str(N), "--spacing", "100",
            "--units", "mm", "--chunk", "5", "--anchor", "0", "0", "0",
            "--out", str(d / "mm.npz")]
    rc = main(args)
    err = capsys.readouterr().err
    assert rc == 1 and not (d / "mm.npz").exists()
    assert "--units m" in err and "--spacing 0.1" in err and len(err.strip().splitlines()) == 1
    # the same spec in metres, chunk shape and anchor kind as the runs before: no compiling
    assert main(args + ["--no-strict"]) == 0
    e = io.read_estimate(d / "mm.npz")
    assert e["markers"].shape == (T, N, 3)  # still labelled, every frame kept
    # an npz that declares its unit (metres) with the numbers given in mm: right as it is
    assert main(args[:1] + [str(d / "rec.npz")] + args[2:]) == 0
    np.testing.assert_array_equal(io.read_estimate(d / "mm.npz")["order"], chunked["order"])


# --------------------------------------------------------------------------- simulate, evaluate


@pytest.fixture(scope="module")
def simulated(tmp_path_factory):
    d = tmp_path_factory.mktemp("sim")
    # 700 mm over 8 markers: the spacing of the runs above, whose compiled code is reused.
    assert main(["simulate", "--frames", "20", "--markers", str(N), "--length", "700",
                 "--outliers", "1", "--units", "mm", "--out", str(d / "sim.npz")]) == 0
    return d


def test_simulate_writes_a_recording_and_its_truth(simulated):
    pts = io.read_points(simulated / "sim.npz", units="mm")
    truth = io.read_estimate(simulated / "sim_truth.npz")  # converted from mm to metres
    assert pts.n_frames == 20 and truth["markers"].shape == (20, N, 3)
    assert truth["labels"].shape == (20, pts.n_rows) and pts.n_rows == M
    np.testing.assert_allclose(truth["length"], 0.7)
    np.testing.assert_allclose(truth["spacing"], 0.1)
    # Every seen marker is among the detections, within the tracker noise.
    p = pts.chunk(0, 20)
    seen = truth["order"] >= 0
    rows = np.take_along_axis(p, np.clip(truth["order"], 0, None)[..., None], axis=1)
    err = np.linalg.norm(rows - truth["markers"], axis=-1)[seen]
    assert err.max() < 5e-3 and 1e-4 < np.median(err) < 1e-3


def test_simulate_label_evaluate_end_to_end(simulated, chunked, capsys):
    d = simulated
    assert main(["label", str(d / "sim.npz"), "--markers", str(N), "--spacing", "100",
                 "--units", "mm", "--chunk", "5", "--anchor", "0", "0", "0",
                 "--out", str(d / "est.npz")]) == 0
    capsys.readouterr()
    assert main(["evaluate", str(d / "est.npz"), str(d / "sim_truth.npz")]) == 0
    table = capsys.readouterr().out
    for col in ("markers right %", "match M", "length error %", "cross-section mm"):
        assert col in table


def test_evaluate_scores_the_truth_itself_perfectly(simulated, capsys):
    from dlojax.spec import Estimate

    truth = io.read_estimate(simulated / "sim_truth.npz")
    perfect = Estimate(order=truth["order"], labels=truth["labels"], markers=truth["markers"],
                       curve=truth["curve"], score=np.zeros(20), ok=np.ones(20, bool),
                       status=np.zeros(20, np.int32), confidence=np.ones(20))
    io.write_estimate(simulated / "perfect.npz", perfect)
    assert main(["evaluate", str(simulated / "perfect.npz"), str(simulated / "sim_truth.npz")]) == 0
    row = capsys.readouterr().out.strip().splitlines()[-1]
    assert row.split("|")[2:-1] == [" 20 ", " 100.0 ", " 100.0 ", " 100.0 ", " 1.000 ",
                                    " 0.00 ± 0.00 ", " 0.00 ± 0.00 "]


def test_demo_prints_both_methods_and_writes_a_png(tmp_path, capsys):
    from dlojax import demo

    assert demo.run(out=str(tmp_path / "demo.png"), frames=20) == 0
    out = capsys.readouterr().out
    assert "naive sorting" in out and "dlojax (PCLG)" in out
    assert (tmp_path / "demo.png").stat().st_size > 0  # matplotlib is in the test extra


def _taped_recording(err, t=40, seed=2):
    """Bending arcs whose gaps are ``SPACING (1 + err)``, every marker seen, M rows."""
    rng = np.random.default_rng(seed)
    s = np.concatenate([[0.0], np.cumsum(SPACING * (1.0 + np.asarray(err)))])
    pts = np.full((t, M, 3), np.nan)
    for f in range(t):
        k = 1.0 + 0.05 * f
        p = np.stack([np.sin(k * s) / k, (1 - np.cos(k * s)) / k, 0 * s], -1)
        pts[f, rng.permutation(M)[:N]] = p + rng.normal(scale=0.25e-3, size=p.shape)
    return pts


def test_summary_names_the_gaps_off_the_spacing(runs, capsys):
    """Markers taped by hand: two gaps off the spacing in every frame. The run says which;
    the same cable taped at the spacing draws no such line."""
    d = runs[0]
    err = np.zeros(N - 1)
    err[2], err[5] = -0.13, 0.10
    io.write_points(d / "taped.npz", _taped_recording(err))
    io.write_points(d / "even.npz", _taped_recording(np.zeros(N - 1)))
    # the chunk shape and anchor of the runs before: no compiling
    args = ["--markers", str(N), "--spacing", str(SPACING), "--chunk", "5",
            "--anchor", "0", "0", "0"]
    assert main(["label", str(d / "taped.npz"), *args, "--out", str(d / "taped_est.npz")]) == 0
    err_lines = [x for x in capsys.readouterr().err.splitlines() if "spacing" in x]
    assert any("gap 2 (slots 2-3)" in x and "short of" in x for x in err_lines), err_lines
    assert any("gap 5 (slots 5-6)" in x and "longer than" in x for x in err_lines), err_lines
    assert len(err_lines) == 3, err_lines  # the two gaps and the remedy
    assert main(["label", str(d / "even.npz"), *args, "--out", str(d / "even_est.npz")]) == 0
    assert "does not fit" not in capsys.readouterr().err


def test_tracked_labels_are_the_same_in_chunks(runs, chunked):
    d = runs[0]
    common = ["label", str(d / "rec.npz"), "--markers", str(N), "--spacing", str(SPACING),
              "--anchor", "0", "0", "0", "--track"]
    assert main(common + ["--chunk", "5", "--out", str(d / "t5.npz")]) == 0
    assert main(common + ["--chunk", "1000", "--out", str(d / "t.npz")]) == 0
    a, b = io.read_estimate(d / "t5.npz"), io.read_estimate(d / "t.npz")
    for k in ("order", "labels", "ok", "status"):
        np.testing.assert_array_equal(a[k], b[k])
    # the bad frames are flagged as the per-frame labeling flags them, and the good ones
    # get the same labels on this easy recording
    np.testing.assert_array_equal(b["status"][[3, 5, 7]], chunked["status"][[3, 5, 7]])
    good = chunked["ok"]
    np.testing.assert_array_equal(b["labels"][good], chunked["labels"][good])


@pytest.mark.parametrize("argv", [["--help"], ["label", "--help"], ["fit", "--help"]])
def test_help_does_not_import_jax(argv):
    # JAX takes seconds to import: asking the command how to call it should not wait on it
    code = ("import sys\nfrom dlojax.cli import main\ntry:\n    main(sys.argv[1:])\n"
            "except SystemExit:\n    pass\nassert 'jax' not in sys.modules, 'jax imported'\n"
            "assert 'rosbags' not in sys.modules, 'rosbags imported'\n")
    done = subprocess.run([sys.executable, "-c", code, *argv], capture_output=True, text=True)
    assert done.returncode == 0, done.stderr
    assert "usage: dlojax" in done.stdout
