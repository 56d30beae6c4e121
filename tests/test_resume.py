"""Interrupted runs of ``dlojax label``: nothing corrupt is left under the output's name,
and ``--resume`` goes on from the last finished chunk to the output of a run that was
never interrupted (npz and CSV; labelling per frame and tracking)."""

import numpy as np
import pytest

from dlojax import io
from dlojax.cli import main
from dlojax.synthetic import make_recording

N, T = 8, 40


@pytest.fixture(scope="module")
def rec(tmp_path_factory):
    d = tmp_path_factory.mktemp("resume")
    r = make_recording(seed=4, n_frames=T, n_markers=N, length=0.56, hide_fraction=0.1)
    io.write_points(d / "rec.npz", np.asarray(r.points))
    np.save(d / "anchor.npy", np.asarray(r.anchor))
    return d


def _args(d, out, *extra):
    return ["label", str(d / "rec.npz"), "--markers", str(N), "--spacing", "0.08",
            "--anchor-track", str(d / "anchor.npy"), "--no-refine", "--no-progress",
            "--chunk", "16", *extra, "--out", str(d / out)]


def _interrupt_after(monkeypatch, commits):
    """Makes the run stop (as Ctrl-C would) right after its ``commits``-th chunk."""
    real = io.EstimateWriter.commit
    seen = []

    def commit(self, state=None):
        real(self, state)
        seen.append(self.pos)
        if len(seen) == commits:
            raise KeyboardInterrupt

    monkeypatch.setattr(io.EstimateWriter, "commit", commit)
    return seen


def _small_windows(monkeypatch):
    """Tracking windows of 16 frames, whatever else the command's options say."""
    from dlojax import chunked
    from dlojax.tracking import TrackOptions

    real = chunked.track_chunks

    def track_chunks(*args, options=None, **kw):
        options = (TrackOptions() if options is None else options)._replace(window=16)
        return real(*args, options=options, **kw)

    monkeypatch.setattr(chunked, "track_chunks", track_chunks)


def _same(a, b):
    assert sorted(a) == sorted(b)
    for k in a:
        np.testing.assert_array_equal(a[k], b[k], err_msg=k)  # NaN equal to NaN


@pytest.mark.parametrize("out, extra", [("e.npz", ()), ("e.csv", ("--density", "0.1")),
                                        ("t.npz", ("--track",))])
def test_an_interrupted_run_resumes_to_the_uninterrupted_output(rec, monkeypatch, capsys, out,
                                                                 extra):
    d = rec
    whole = "whole_" + out
    assert main(_args(d, whole, *extra)) == 0
    # --track rounds chunks up to whole tracking windows (1024 frames): windows of 16
    # here, so that the tracked run too has chunks to stop between
    tracked = "--track" in extra
    if tracked:
        _small_windows(monkeypatch)
    seen = _interrupt_after(monkeypatch, 1)
    assert main(_args(d, out, *extra)) == 130
    assert "--resume" in capsys.readouterr().err
    assert not (d / out).exists()  # nothing under the output's name until it is whole
    assert (d / f".{out}.partial").is_dir() and seen == [16]
    monkeypatch.undo()
    if tracked:
        _small_windows(monkeypatch)
    calls = _interrupt_after(monkeypatch, 99)
    assert main(_args(d, out, *extra, "--resume")) == 0
    assert calls == [32, 40]  # from the chunk after the last finished one
    assert "resuming" not in capsys.readouterr().err  # --no-progress: quiet
    assert not (d / f".{out}.partial").exists()
    if tracked:  # compare with a whole run in the same windows
        assert main(_args(d, whole, *extra)) == 0
        monkeypatch.undo()
    resumed = io.read_estimate(d / out)
    _same(io.read_estimate(d / whole), resumed)
    # the centre of mass always, the weight's force and moment where --density is given
    assert "centre_of_mass" in resumed
    assert ({"force", "moment"} <= set(resumed)) == ("--density" in extra)


def test_without_resume_a_run_starts_over(rec, monkeypatch):
    d = rec
    _interrupt_after(monkeypatch, 1)
    assert main(_args(d, "s.npz")) == 130
    monkeypatch.undo()
    calls = _interrupt_after(monkeypatch, 99)
    assert main(_args(d, "s.npz")) == 0
    assert calls == [16, 32, 40]  # every chunk labelled again


def test_resume_refuses_another_run(rec, monkeypatch):
    d = rec
    _interrupt_after(monkeypatch, 1)
    assert main(_args(d, "o.npz")) == 130
    monkeypatch.undo()
    calls = _interrupt_after(monkeypatch, 99)
    # another spacing: not the run that was interrupted, so it starts from frame 0
    args = _args(d, "o.npz", "--resume")
    args[args.index("0.08")] = "0.081"
    assert main(args) == 0
    assert calls == [16, 32, 40]
