"""``dlojax demo``: the whole job on built-in synthetic data.

A moving cable with 16 markers (the physical simulator: its base sways like a robot
flange, its free end is flicked) is seen by a noisy tracker (0.25 mm) that hides about a
tenth of the markers and reports a spurious reflection; dlojax labels the markers and
reconstructs the shape in every frame. The paper's measures are printed beside naive
nearest-neighbour sorting (Ge et al.), and a PNG shows one frame and the match score
over time (if matplotlib is installed: ``pip install "dlojax[plot]"``).
"""

from __future__ import annotations

import time

import numpy as np

__all__ = ["run"]

N_MARKERS = 16


def _naive(points, spec, anchor):
    """Naive sorting's labels and markers (its markers are the detections it picked)."""
    from dlojax.baselines import label_naive
    from dlojax.spec import slot_points

    lab = label_naive(points, spec, anchor=anchor)
    markers = np.asarray(slot_points(points, lab.order))
    return np.asarray(lab.labels), markers, np.asarray(lab.ok)


def _plot(path, rec, est, naive_markers, frame):
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        print('no PNG written: matplotlib is missing (pip install "dlojax[plot]")')
        return
    fig = plt.figure(figsize=(11, 4.5))
    ax = fig.add_subplot(1, 2, 1, projection="3d")
    p = rec.points[frame]
    ax.plot(*rec.curve[frame].T, color="0.6", lw=4, alpha=0.6, label="true cable")
    ax.plot(*np.asarray(est.curve[frame]).T, color="C0", lw=1.5, label="dlojax estimate")
    ax.scatter(*p[np.isfinite(p[:, 0])].T, color="k", s=12, label="detections")
    ax.scatter(*np.asarray(est.markers[frame]).T, color="C0", s=18, marker="x",
               label="markers (hidden ones filled in)")
    nv = naive_markers[frame] if naive_markers is not None else None
    if nv is not None:
        ax.plot(*nv[np.isfinite(nv[:, 0])].T, color="C3", lw=0.8, ls="--", label="naive order")
    span = np.ptp(rec.curve[frame], axis=0)
    ax.set_box_aspect(np.maximum(span, 0.25 * span.max()))  # near-equal scale on the axes
    ax.locator_params(nbins=3)
    ax.tick_params(labelsize=7)
    ax.set_title(f"frame {frame}: {int(rec.visible[frame].sum())} of {N_MARKERS} markers seen")
    ax.legend(loc="upper left", fontsize=7)
    ax2 = fig.add_subplot(1, 2, 2)
    tol = 2e-3
    err = np.linalg.norm(np.asarray(est.markers) - rec.markers, axis=-1)
    vis = rec.visible
    ax2.plot(np.sum((err < tol) & vis, 1) / np.maximum(vis.sum(1), 1), color="C0", label="dlojax")
    if naive_markers is not None:
        e2 = np.linalg.norm(naive_markers - rec.markers, axis=-1)
        ax2.plot(np.sum((e2 < tol) & vis, 1) / np.maximum(vis.sum(1), 1), color="C3",
                 label="naive sorting")
    ax2.set_xlabel("frame")
    ax2.set_ylabel("seen markers within 2 mm")
    ax2.set_ylim(-0.05, 1.05)
    ax2.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    print(f"wrote {path}")


def run(out: str | None = "dlojax_demo.png", frames: int = 200, seed: int = 0) -> int:
    """Simulates, estimates, prints the table, writes the PNG (``out=None``: no PNG).

    Returns 0 (the exit status of ``dlojax demo``).
    """
    from dlojax.chunked import estimate_chunks
    from dlojax.estimator import estimate
    from dlojax.report import markdown_table, measures
    from dlojax.spec import DLOSpec, Estimate, status_summary
    from dlojax.synthetic import make_recording

    rec = make_recording(seed=seed, n_frames=frames, n_markers=N_MARKERS, motion="dynamic",
                         hide_fraction=0.1, n_outliers=1)
    spec = DLOSpec(N_MARKERS, rec.spacing)
    t, m = rec.points.shape[:2]
    print(f"simulated {t} frames of a moving {rec.length:g} m cable: {N_MARKERS} markers, "
          f"0.25 mm noise, {100 * (1 - rec.visible.mean()):.0f} % hidden, "
          f"up to 1 outlier a frame ({m} rows)")
    parts = []
    start = time.perf_counter()
    for _, _, e in estimate_chunks(estimate, lambda a, b: rec.points[a:b], t, spec, chunk=t,
                                   anchor=lambda a, b: rec.anchor[a:b]):
        parts.append(e)
    seconds = time.perf_counter() - start
    est = Estimate(**{k: np.concatenate([p[k] for p in parts]) for k in parts[0]})
    print(f"estimated in {seconds:.1f} s including compilation; "
          + ", ".join(f"{n} {k}" for k, n in status_summary(est.status).items()))
    truth = rec.truth()
    rows = []
    nl, naive_markers, nok = _naive(rec.points, spec, rec.anchor)
    rows.append({"method": "naive sorting", **measures(truth, labels=nl,
                                                       markers=naive_markers, ok=nok)})
    rows.append({"method": "dlojax (PCLG)", **measures(
        truth, labels=est.labels, markers=est.markers, curve=est.curve, ok=est.ok)})
    print()
    print(markdown_table(rows))
    print()
    if out:
        # A typical frame that hides something: as many markers seen as usual, one missing.
        seen = rec.visible.sum(1)
        pick = np.flatnonzero(seen == min(int(np.median(seen)), N_MARKERS - 1))
        _plot(out, rec, est, naive_markers, frame=int(pick[len(pick) // 2]) if len(pick) else 0)
    return 0
