"""Pictures of an estimate: one frame as a 3D figure, a whole take as an animation.

Each frame shows the centerline, the markers (observed ones filled, hidden ones filled in
by the estimate drawn hollow), the detections no slot took (strays, as crosses), the
centre of mass where the estimate carries one, and the true centerline beside it where
a truth is given; its title gives the frame number and status. An animation keeps the
axes of the whole take, so that the cable moves and the view does not.

Needs matplotlib (``pip install "dlojax[plot]"``); figures are drawn without pyplot, so
they neither need nor change a display backend. Inputs are the arrays of
:func:`dlojax.io.read_estimate` (a dict, positions in metres) or an
:class:`dlojax.spec.Estimate`; plain numpy, no JAX.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

try:
    from matplotlib.figure import Figure
except ImportError:  # pragma: no cover - exercised by hiding matplotlib
    raise ImportError('drawing needs matplotlib, which is not installed: '
                      'pip install "dlojax[plot]"') from None

from dlojax.status import FrameStatus

__all__ = ["Scene", "plot_frame", "animate", "ANIMATION_FORMATS", "FIGURE_FORMATS"]

FIGURE_FORMATS = (".png", ".pdf", ".svg")
ANIMATION_FORMATS = (".gif", ".mp4")


def _arrays(est) -> dict:
    """The estimate's arrays as numpy, from a dict or an Estimate-like object."""
    if hasattr(est, "_asdict"):
        est = est._asdict()
    return {k: np.asarray(v) for k, v in dict(est).items()}


def _nan(shape) -> np.ndarray:
    return np.full(shape, np.nan)


class Scene:
    """One 3D axes with an artist for each thing drawn, updated frame by frame.

    Args:
        est: the estimate: ``markers`` (T, N, 3) metres, and where it has them ``curve``
            (T, S, 3), ``order`` (T, N) (-1 hidden), ``labels`` (T, M), ``status``,
            ``ok`` (T,), ``frame`` (T,) numbers, ``centre_of_mass`` (T, 3).
        truth: None, or a truth in the same layout (its ``curve`` (T, P, 3) and
            ``markers``, metres).
        points: None, or the detections (T, M, 3) metres, NaN rows empty (else the
            estimate's own ``points``, as a labelled CSV holds them); rows whose label is
            -1 are drawn as strays.
        units: the unit the axes show (``"m"``, ``"cm"``, ``"mm"``).
        frames: indices of the frames the axes must hold (default all).
        figsize, dpi: of the figure, inches and dots per inch.
    """

    def __init__(self, est, truth=None, points=None, units="m", frames=None,
                 figsize=(5.0, 5.0), dpi=100):
        from dlojax.io import UNITS

        e = _arrays(est)
        if "markers" not in e or e["markers"].ndim != 3 or e["markers"].shape[-1] != 3:
            raise ValueError("the estimate must have markers of shape (T, N, 3)")
        self.t = e["markers"].shape[0]
        self.scale = 1.0 / UNITS[units]
        self.units = units
        self.e = e
        self.truth = None if truth is None else _arrays(truth)
        if self.truth is not None and len(self.truth.get("markers", ())) != self.t:
            raise ValueError(f"the truth has {len(self.truth.get('markers', ()))} frames, "
                             f"the estimate {self.t}")
        pts = e.get("points") if points is None else np.asarray(points, float)
        if pts is not None and (pts.ndim != 3 or pts.shape[0] != self.t):
            raise ValueError(f"the detections must have shape ({self.t}, M, 3), got "
                             f"{pts.shape}")
        self.points = pts
        self.numbers = e.get("frame", np.arange(self.t))
        self.fig = Figure(figsize=figsize, dpi=dpi)
        ax = self.ax = self.fig.add_subplot(projection="3d")
        self._lines = {}

        def line(name, **kw):
            (self._lines[name],) = ax.plot([], [], [], **kw)

        if self.truth is not None:
            line("truth", color="0.6", lw=4, alpha=0.6, label="true cable")
        line("curve", color="C0", lw=1.5, label="estimate")
        line("observed", ls="", marker="o", ms=5, color="C0", label="markers")
        line("filled", ls="", marker="o", ms=6, mfc="none", mec="C1", mew=1.5,
             label="hidden, filled in")
        if self.points is not None:
            line("strays", ls="", marker="x", ms=6, color="C3", label="strays")
        if "centre_of_mass" in e:
            line("com", ls="", marker="*", ms=10, color="k", label="centre of mass")
        ax.set_xlabel(f"x ({units})")
        ax.set_ylabel(f"y ({units})")
        ax.set_zlabel(f"z ({units})")
        ax.legend(loc="upper left", fontsize=7)
        self._fix_axes(np.arange(self.t) if frames is None else np.asarray(frames))

    def _strays(self, i) -> np.ndarray:
        p = self.points[i]
        seen = np.all(np.isfinite(p), axis=-1)
        labels = self.e.get("labels")
        if labels is not None and labels.shape[-1] >= p.shape[0]:
            seen &= labels[i, : p.shape[0]] < 0
        return p[seen]

    def _parts(self, i) -> dict:
        """What frame ``i`` draws: name -> (K, 3) metres."""
        e = self.e
        m = e["markers"][i]
        order = e.get("order")
        hidden = np.zeros(len(m), bool) if order is None else order[i] < 0
        curve = e["curve"][i] if "curve" in e else m  # a CSV or C3D: the markers joined
        parts = {"curve": curve, "observed": m[~hidden], "filled": m[hidden]}
        if self.truth is not None:
            parts["truth"] = self.truth.get("curve", self.truth["markers"])[i]
        if self.points is not None:
            parts["strays"] = self._strays(i)
        if "centre_of_mass" in e:
            parts["com"] = e["centre_of_mass"][i][None]
        return parts

    def _fix_axes(self, frames) -> None:
        """Limits that hold every frame of ``frames``, one scale on the three axes."""
        lo, hi = np.full(3, np.inf), np.full(3, -np.inf)
        for i in frames:
            for p in self._parts(int(i)).values():
                p = p[np.all(np.isfinite(p), axis=-1)] * self.scale
                if len(p):
                    lo, hi = np.minimum(lo, p.min(0)), np.maximum(hi, p.max(0))
        if not np.all(np.isfinite(lo)):  # nothing to draw in any frame
            lo, hi = np.zeros(3), np.ones(3)
        mid, half = (lo + hi) / 2, max(float(np.max(hi - lo)) / 2, 1e-9) * 1.05
        for axis, c in zip("xyz", mid, strict=True):
            getattr(self.ax, f"set_{axis}lim")(c - half, c + half)
        self.ax.set_box_aspect((1, 1, 1))

    def title(self, i) -> str:
        """``frame 12: ok`` (or the status, and the confidence where there is one)."""
        e = self.e
        code = int(e["status"][i]) if "status" in e else None
        if code is None:
            state = "ok" if bool(e.get("ok", np.ones(self.t, bool))[i]) else "not ok"
        else:
            state = FrameStatus.NAMES.get(code, f"code {code}")
        conf = e.get("confidence")
        extra = f", confidence {float(conf[i]):.2f}" if conf is not None and np.isfinite(
            conf[i]) else ""
        return f"frame {int(self.numbers[i])}: {state}{extra}"

    def draw(self, i: int) -> None:
        """Shows frame ``i`` (an index, 0..T-1)."""
        if not 0 <= i < self.t:
            raise ValueError(f"frame index {i} out of range 0..{self.t - 1}")
        for name, p in self._parts(i).items():
            p = np.asarray(p, float).reshape(-1, 3) * self.scale
            self._lines[name].set_data_3d(p[:, 0], p[:, 1], p[:, 2])
        self.ax.set_title(self.title(i), fontsize=10)


def plot_frame(est, index=0, truth=None, points=None, units="m", figsize=(5.0, 5.0),
               dpi=100) -> Figure:
    """A figure of frame ``index`` (0..T-1) of an estimate; see :class:`Scene` for the
    arguments. ``fig.savefig("frame.png")`` writes it; in a notebook it shows itself."""
    scene = Scene(est, truth, points, units, frames=[index], figsize=figsize, dpi=dpi)
    scene.draw(index)
    return scene.fig


def animate(est, path, truth=None, points=None, units="m", every=1, fps=10.0,
            figsize=(4.5, 4.5), dpi=80, progress=None) -> int:
    """Writes every ``every``-th frame of an estimate as an animation.

    Args:
        est, truth, points, units: as for :class:`Scene`.
        path: ``.gif`` (Pillow) or ``.mp4`` (needs ffmpeg on the PATH).
        every: take every this many frames (>= 1).
        fps: frames per second of the animation.
        figsize, dpi: of each frame.
        progress: None, or a callable given the number of frames written so far.

    Returns:
        The number of frames written (``ceil(T / every)``).

    Raises:
        ValueError: an unknown suffix, ``every`` < 1, ``fps`` not positive, no ffmpeg
        for an mp4.
    """
    from matplotlib import animation

    ext = Path(path).suffix.lower()
    if ext not in ANIMATION_FORMATS:
        raise ValueError(f"unsupported animation format {ext or '(none)'!r} for '{path}'; "
                         f"use one of {', '.join(ANIMATION_FORMATS)}")
    if int(every) != every or every < 1:
        raise ValueError(f"every must be a whole number >= 1, got {every!r}")
    if not (np.isfinite(fps) and fps > 0):
        raise ValueError(f"fps must be positive, got {fps!r}")
    if ext == ".mp4":
        if not animation.writers.is_available("ffmpeg"):
            raise ValueError(f"'{path}': an mp4 needs ffmpeg, which is not on the PATH; "
                             "install it or write a .gif")
        writer = animation.FFMpegWriter(fps=fps)
    else:
        writer = animation.PillowWriter(fps=fps)
    t = len(_arrays(est)["markers"])
    frames = np.arange(0, t, int(every))
    scene = Scene(est, truth, points, units, frames=frames, figsize=figsize, dpi=dpi)
    with writer.saving(scene.fig, str(path), dpi):
        for n, i in enumerate(frames, 1):
            scene.draw(int(i))
            writer.grab_frame()
            if progress is not None:
                progress(n)
    return len(frames)
