"""``dlojax plot`` and ``dlojax animate`` (dlojax.plotting) on a small hand-made estimate:
the files are made and open, what each frame draws, and bad input is one line, exit 1.
No JAX: the estimate is written by the writer from numpy arrays."""

import subprocess
import sys

import numpy as np
import pytest

from dlojax import io
from dlojax.cli import main
from dlojax.status import FrameStatus

T, N, M, S = 7, 5, 7, 16
FAILED, HIDDEN = 4, (1, 2)  # frame 4 not labelled; slot 2 of frame 1 hidden


def _estimate():
    """T frames of a bending arc: N markers in rows 0..N-1 shuffled, one stray a frame."""
    rng = np.random.default_rng(1)
    s = np.linspace(0.0, 0.4, S)
    e = {k: [] for k in ("order", "labels", "markers", "curve", "points")}
    for f in range(T):
        k = 1.0 + 0.5 * f
        arc = np.stack([np.sin(k * s) / k, (1 - np.cos(k * s)) / k, 0.02 * f + 0 * s], -1)
        markers = arc[:: (S - 1) // (N - 1)][:N]
        rows = rng.permutation(M)
        order = rows[:N].copy()
        points = np.full((M, 3), np.nan)
        points[order] = markers + 1e-4
        points[rows[N]] = markers[2] + [0.0, 0.0, 0.05]  # a stray
        if (f, 2) == HIDDEN:
            points[order[2]] = np.nan
            order[2] = -1
        labels = np.full(M, -1)
        labels[order[order >= 0]] = np.flatnonzero(order >= 0)
        for key, v in zip(("order", "labels", "markers", "curve", "points"),
                          (order, labels, markers, arc, points), strict=True):
            e[key].append(v)
    e = {k: np.array(v) for k, v in e.items()}
    e["ok"] = np.ones(T, bool)
    e["status"] = np.zeros(T, np.int32)
    e["ok"][FAILED], e["status"][FAILED] = False, FrameStatus.TOO_FEW
    e["markers"][FAILED] = e["curve"][FAILED] = np.nan
    e["labels"][FAILED], e["order"][FAILED] = -1, -1
    e["score"], e["confidence"] = np.zeros(T), np.ones(T)
    e["centre_of_mass"] = e["curve"].mean(axis=1)  # NaN where the frame failed
    return e


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    d = tmp_path_factory.mktemp("plots")
    e = _estimate()
    for ext in (".npz", ".csv"):
        w = io.open_estimate_writer(d / f"est{ext}", T, N, M, S, frames=np.arange(T) + 100,
                                    vectors=("centre_of_mass",))
        w.write(e, points=e["points"])
        w.close()
    np.savez(d / "truth.npz", curve=e["curve"], markers=e["markers"], units=np.array("m"))
    io.write_points(d / "rec.npz", e["points"])
    return d, e


def _run(capsys, *argv):
    rc = main([str(a) for a in argv])
    return rc, capsys.readouterr()


def test_plot_writes_a_png_of_the_frame_asked(files, capsys):
    from PIL import Image

    d, _ = files
    rc, out = _run(capsys, "plot", d / "est.npz", "--frame", 101, "--truth", d / "truth.npz",
                   "--points", d / "rec.npz", "--out", d / "f.png")
    assert rc == 0, out.err
    assert "frame 101" in out.out
    with Image.open(d / "f.png") as im:
        assert im.format == "PNG" and im.size == (500, 500)  # 5 x 5 inches at 100 dpi
        assert len(np.unique(np.asarray(im.convert("L")))) > 10  # something was drawn


def test_animate_writes_one_gif_frame_per_frame_asked(files, capsys):
    from PIL import Image

    d, _ = files
    rc, out = _run(capsys, "animate", d / "est.npz", "--every", 3, "--fps", 5,
                   "--truth", d / "truth.npz", "--out", d / "take.gif", "--no-progress")
    assert rc == 0, out.err
    with Image.open(d / "take.gif") as im:
        assert im.format == "GIF" and im.n_frames == 3  # frames 0, 3, 6 of 7
        assert im.info["duration"] == 200  # 5 fps


def test_each_frame_draws_its_markers_hidden_ones_and_strays(files):
    from dlojax.plotting import Scene

    d, e = files
    for source, points in ((io.read_estimate(d / "est.npz"), e["points"]),
                           (io.read_estimate(d / "est.csv"), None)):  # a CSV holds its own
        scene = Scene(source, points=points)
        for i in range(T):
            scene.draw(i)
            drawn = {k: len(line.get_data_3d()[0]) for k, line in scene._lines.items()}
            hidden = 1 if i == HIDDEN[0] else N if i == FAILED else 0  # a failed frame: all
            assert drawn["filled"] == hidden and drawn["observed"] == N - hidden
            # the stray, and in the failed frame every detection (none took a slot)
            assert drawn["strays"] == (1 if i != FAILED else N + 1)
        assert scene.title(FAILED) == "frame 104: too few detections, confidence 1.00"
    # the axes hold every frame: the highest stray is inside the z limits
    top = np.nanmax(e["points"][..., 2])
    assert scene.ax.get_zlim()[1] >= top


@pytest.mark.parametrize("argv, message", [
    (["plot", "{d}/est.npz", "--frame", "7", "--out", "{d}/x.png"], "--frame 7 is not in"),
    (["plot", "{d}/est.npz", "--out", "{d}/x.jpg"], "unsupported output format '.jpg'"),
    (["animate", "{d}/est.npz", "--out", "{d}/x.avi"], "unsupported output format '.avi'"),
    (["animate", "{d}/est.npz", "--every", "0", "--out", "{d}/x.gif"], "--every must be"),
    (["plot", "{d}/missing.npz", "--out", "{d}/x.png"], "does not exist"),
    (["plot", "{d}/est.npz", "--points", "{d}/truth.npz", "--out", "{d}/x.png"], "points"),
])
def test_bad_input_is_one_line_and_exit_1(files, capsys, argv, message):
    d, _ = files
    rc, out = _run(capsys, *[a.format(d=d) for a in argv])
    assert rc == 1 and message in out.err and len(out.err.strip().splitlines()) == 1, out.err
    assert not list(d.glob("x.*"))


def test_an_mp4_without_ffmpeg_is_refused_with_the_way_out(files, capsys, monkeypatch):
    from matplotlib import animation

    d, _ = files
    monkeypatch.setattr(animation.writers, "is_available", lambda name: False)
    rc, out = _run(capsys, "animate", d / "est.npz", "--out", d / "x.mp4")
    assert rc == 1 and "ffmpeg" in out.err and ".gif" in out.err
    assert len(out.err.strip().splitlines()) == 1


def test_without_matplotlib_the_command_names_the_extra(files, capsys, monkeypatch):
    import dlojax

    d, _ = files
    monkeypatch.setitem(sys.modules, "matplotlib.figure", None)  # import fails
    monkeypatch.delitem(sys.modules, "dlojax.plotting", raising=False)
    monkeypatch.delattr(dlojax, "plotting", raising=False)
    rc, out = _run(capsys, "plot", d / "est.npz", "--out", d / "x.png")
    assert rc == 1 and 'pip install "dlojax[plot]"' in out.err, out.err


def test_help_imports_neither_jax_nor_matplotlib():
    code = ("import sys\nfrom dlojax.cli import main\n"
            "for argv in (['--help'], ['plot', '--help'], ['animate', '--help']):\n"
            "    try:\n        main(argv)\n    except SystemExit:\n        pass\n"
            "bad = [m for m in ('jax', 'matplotlib') if m in sys.modules]\n"
            "assert not bad, bad\n")
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert done.returncode == 0, done.stderr
    assert "dlojax plot" in done.stdout and "pip install" in done.stdout
