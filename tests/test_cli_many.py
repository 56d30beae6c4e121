"""``dlojax label`` over many recordings (``--out-dir``, patterns, ``--resume``) and over
several processes (``--coordinator``): each output as one recording labelled alone gives,
nothing written where a recording is bad."""

import json
import os
import socket
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from dlojax import io
from dlojax.cli import main
from dlojax.synthetic import make_recording

ROOT = Path(__file__).resolve().parents[1]
N, T = 8, 12
SPACING = 1.0 / (N - 1)
ARGS = ["--markers", str(N), "--spacing", str(SPACING), "--no-refine", "--chunk", str(T),
        "--no-progress"]


def _same(a, b):
    x, y = io.read_estimate(a), io.read_estimate(b)
    for k in ("order", "labels", "markers", "curve", "score", "status", "confidence"):
        np.testing.assert_array_equal(np.asarray(x[k]), np.asarray(y[k]), err_msg=k)


@pytest.fixture(scope="module")
def takes(tmp_path_factory):
    """Three recordings of other shapes, rows and frame counts, each with its anchor
    track beside it, and each labelled alone."""
    d = tmp_path_factory.mktemp("takes")
    for i, t in enumerate((T, T - 3, T)):
        rec = make_recording(seed=i, n_frames=t, n_markers=N, hide_fraction=0.1,
                             n_outliers=i % 2)
        io.write_points(d / f"take{i}.npz", np.asarray(rec.points))
        np.save(d / f"take{i}_anchor.npy", np.asarray(rec.anchor))
        rec.save_truth(d / f"take{i}_truth.npz")
        assert main(["label", str(d / f"take{i}.npz"), *ARGS, "--anchor-track",
                     str(d / f"take{i}_anchor.npy"), "--out", str(d / f"alone{i}.npz")]) == 0
    return d


def test_many_recordings_each_as_alone_with_one_table(takes, capsys):
    out = takes / "out"
    capsys.readouterr()
    assert main(["label", str(takes / "take?.npz"), *ARGS, "--anchor-track",
                 "{dir}/{stem}_anchor.npy", "--out-dir", str(out)]) == 0
    said = capsys.readouterr().out
    for i in range(3):
        _same(out / f"take{i}.npz", takes / f"alone{i}.npz")
        assert f"| {takes / f'take{i}.npz'} | {(T, T - 3, T)[i]} |" in said
    assert "3 recordings labelled: 33 frames" in said
    assert json.loads((out / ".dlojax-label.json").read_text()).keys() == {
        "take0.npz", "take1.npz", "take2.npz"}


def test_evaluate_gives_a_row_an_estimate_as_alone(takes, capsys):
    capsys.readouterr()
    rows = []
    for i in range(3):
        assert main(["evaluate", str(takes / f"alone{i}.npz"),
                     str(takes / f"take{i}_truth.npz")]) == 0
        rows.append(capsys.readouterr().out.splitlines()[2].split("|")[2:])
    out = takes / "for_evaluate"
    assert main(["label", str(takes / "take?.npz"), *ARGS, "--anchor-track",
                 "{dir}/{stem}_anchor.npy", "--out-dir", str(out)]) == 0
    capsys.readouterr()
    assert main(["evaluate", str(out / "take*.npz"), "--truth",
                 str(takes / "{stem}_truth.npz")]) == 0
    table = capsys.readouterr().out.splitlines()
    assert [r.split("|")[1].strip() for r in table[2:5]] == ["take0.npz", "take1.npz",
                                                              "take2.npz"]
    assert [r.split("|")[2:] for r in table[2:5]] == rows
    assert main(["evaluate", str(out / "take0.npz")]) == 1
    assert "give an estimate and its truth" in capsys.readouterr().err


def test_resume_keeps_the_finished_outputs_and_redoes_the_rest(takes, capsys):
    out = takes / "resumed"
    argv = ["label", *(str(takes / f"take{i}.npz") for i in range(3)), *ARGS,
            "--anchor-track", "{dir}/{stem}_anchor.npy", "--out-dir", str(out)]
    assert main(argv) == 0
    kept = (out / "take0.npz").stat().st_mtime_ns
    (out / "take2.npz").unlink()
    done = json.loads((out / ".dlojax-label.json").read_text())
    done["take1.npz"] = "another run"
    (out / ".dlojax-label.json").write_text(json.dumps(done))
    capsys.readouterr()
    assert main(argv + ["--resume"]) == 0
    said = capsys.readouterr().out
    assert (out / "take0.npz").stat().st_mtime_ns == kept
    assert "2 recordings labelled, 1 kept from an earlier run: 21 frames" in said
    for i in range(3):
        _same(out / f"take{i}.npz", takes / f"alone{i}.npz")


@pytest.mark.parametrize("argv, message", [
    (["{d}/take0.npz", "{d}/take1.npz", "--out", "{d}/x.npz"], "give --out-dir DIR"),
    (["{d}/nothing*.npz", "--out-dir", "{d}/o"], "no recording matches"),
    (["{d}/take0.npz", "{d}/take1.npz", "--anchor-track", "{d}/take0_anchor.npy",
      "--out-dir", "{d}/o"], "name each one's with {stem}"),
    (["{d}/take0.npz", "{d}/sub/take0.npz", "--out-dir", "{d}/o"], "would both be written"),
    (["{d}/take0.npz", "{d}/broken.npz", "--out-dir", "{d}/o"], "broken.npz"),
    (["{d}/take0.npz", "--out-dir", "{d}/o", "--format", "txt"], "--format takes"),
])
def test_a_bad_plan_or_recording_writes_nothing(takes, capsys, argv, message):
    (takes / "sub").mkdir(exist_ok=True)
    (takes / "sub" / "take0.npz").write_bytes((takes / "take0.npz").read_bytes())
    (takes / "broken.npz").write_bytes(b"not a zip")
    argv = [a.replace("{d}", str(takes)) if a.startswith("{d}") else a for a in argv]
    capsys.readouterr()
    assert main(["label", *argv, *ARGS]) == 1
    err = capsys.readouterr().err
    assert message in err and err.count("\n") == 1, err
    assert not (takes / "o").exists()


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _label_argv(rec, out, *extra):
    return ["label", str(rec), "--markers", str(N), "--spacing", str(SPACING), "--no-refine",
            "--chunk", "128", "--no-progress", "--anchor-track",
            str(Path(rec).with_name("anchor.npy")), "--out", str(out), *map(str, extra)]


def _start_process(rec, out, *extra):
    env = {k: v for k, v in os.environ.items() if k != "JAX_NUM_CPU_DEVICES"}
    env.update(DLOJAX_CPU_DEVICES="1",
               PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    return subprocess.Popen([sys.executable, "-m", "dlojax", *_label_argv(rec, out, *extra)],
                            env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def test_two_processes_give_the_output_of_one(tmp_path):
    # 130 frames in chunks of 128: both chunks sharded over two devices, in this process
    # (two CPU devices: conftest) or one device in each of two processes (jax.distributed
    # on 127.0.0.1)
    rec = make_recording(seed=5, n_frames=130, n_markers=N, hide_fraction=0.1, n_outliers=1)
    io.write_points(tmp_path / "rec.npz", np.asarray(rec.points))
    np.save(tmp_path / "anchor.npy", np.asarray(rec.anchor))
    port = _free_port()
    job = ["--coordinator", f"127.0.0.1:{port}", "--num-processes", 2]
    runs = [_start_process(tmp_path / "rec.npz", tmp_path / "two.npz", *job, "--process-id", i)
            for i in (0, 1)]
    assert main(_label_argv(tmp_path / "rec.npz", tmp_path / "one.npz")) == 0
    done = [p.communicate(timeout=600) for p in runs]
    for p, (out, err) in zip(runs, done):
        assert p.returncode == 0, err
    assert "130 frames" in done[0][0] and "frames" not in done[1][0]  # process 0 says, writes
    _same(tmp_path / "one.npz", tmp_path / "two.npz")


def test_a_job_of_processes_needs_all_three_numbers(tmp_path, capsys):
    assert main(["label", str(tmp_path / "x.npz"), *ARGS, "--out", str(tmp_path / "e.npz"),
                 "--num-processes", "2", "--process-id", "0"]) == 1
    assert "needs the coordinator address too" in capsys.readouterr().err
