"""The paper's measures of an estimate against its ground truth, as a table.

The measures themselves live in :mod:`dlojax.metrics`; this module lines up an estimate
(in memory or from a file written by ``dlojax label``) with a truth (from
``dlojax simulate``) and formats the numbers.
"""

from __future__ import annotations

import numpy as np

__all__ = ["measures", "evaluate_files", "markdown_table"]


def _field(result, name):
    return result[name] if isinstance(result, dict) else getattr(result, name)


def _first(result):
    """The per-frame array of a metric that may also return extras (e.g. a max)."""
    if isinstance(result, tuple) and not hasattr(result, "shape"):
        return result[0]
    return result


def _pm(x, scale=1.0, digits=2) -> str:
    x = np.asarray(x, dtype=np.float64) * scale
    if x.size == 0:
        return "-"
    return f"{np.mean(x):.{digits}f} ± {np.std(x):.{digits}f}"


def measures(truth: dict, labels=None, markers=None, curve=None, ok=None) -> dict[str, str]:
    """The paper's measures (Section IV) of one estimate, formatted for a table.

    Args:
        truth: the ground truth (``SyntheticRecording.truth()`` or a saved truth file):
            ``labels`` (T, M), ``markers`` (T, N, 3), ``visible`` (T, N), ``curve``
            (T, P, 3), ``length``; metres.
        labels: int (T, M) estimated slot of each row, or None to skip label accuracy.
        markers: (T, N, 3) estimated markers, metres (NaN where the frame failed).
        curve: (T, S, 3) estimated centerline, metres, or None to skip shape measures.
        ok: bool (T,) frames the estimator labelled; default: where markers are finite.

    Returns:
        Column name -> formatted value: coverage, exact frames, markers labelled right,
        match score M (2 mm), total length error (%) and cross-section error (mm) over the
        labelled frames (mean ± std).
    """
    from dlojax import metrics

    t = truth["markers"].shape[0]
    out: dict[str, str] = {"frames": str(t)}
    if markers is not None and np.shape(markers)[0] != t:
        raise ValueError(f"the estimate has {np.shape(markers)[0]} frames, the truth {t}")
    if ok is None and markers is not None:
        ok = np.all(np.isfinite(markers), axis=(1, 2))
    if ok is not None:
        out["labelled %"] = f"{100 * np.mean(ok):.1f}"
    if labels is not None and np.shape(labels) == np.shape(truth["labels"]):
        acc = metrics.label_accuracy(labels, truth["labels"])
        out["frames exact %"] = f"{100 * np.mean(_field(acc, 'frame_exact')):.1f}"
        out["markers right %"] = f"{100 * np.mean(_field(acc, 'frame_marker_fraction')):.1f}"
    if markers is not None:
        m = metrics.match_score(markers, truth["markers"], truth["visible"], tol=2e-3)
        out["match M"] = f"{float(np.mean(_first(m))):.3f}"
    if curve is not None:
        good = np.asarray(ok, bool) & np.all(np.isfinite(curve), axis=(1, 2))
        if good.any():
            le = np.abs(np.asarray(_first(metrics.length_error(curve[good], truth["length"]))))
            cs = np.asarray(_first(metrics.cross_section_error(curve[good], truth["curve"][good])))
            out["length error %"] = _pm(le)
            out["cross-section mm"] = _pm(cs, 1e3)
        else:
            out["length error %"] = out["cross-section mm"] = "-"
    return out


def evaluate_files(pred_path, truth_path, units: str | None = None) -> dict[str, str]:
    """:func:`measures` of an estimate file (``.npz``, ``.csv``, ``.c3d``) against a truth
    ``.npz``, each in the unit it declares.

    Args:
        units: the unit of an estimate that declares none (an older CSV); None: metres,
            and an estimate whose markers lie at another scale than the truth's is refused
            rather than compared.

    Returns:
        As :func:`measures`, plus ``"notes"``: a list of lines on the measures the
        estimate's format cannot give (a CSV or C3D holds no centerline; a C3D no labels).

    Raises:
        ValueError: files that do not match, or an estimate at another scale.
    """
    from dlojax import io

    pred = io.read_estimate(pred_path, units=units)
    truth = io.read_estimate(truth_path)
    missing = [k for k in ("markers", "visible", "labels", "curve", "length") if k not in truth]
    if missing:
        raise ValueError(f"'{truth_path}' is not a ground truth (lacks {', '.join(missing)})")
    if "markers" not in pred:
        raise ValueError(f"'{pred_path}' is not an estimate (it has no 'markers')")
    if pred["markers"].shape[:2] != truth["markers"].shape[:2]:
        raise ValueError(
            f"estimate '{pred_path}' and truth '{truth_path}' do not match: markers "
            f"{pred['markers'].shape[:2]} "
            f"vs {truth['markers'].shape[:2]} (frames, slots)"
        )
    ratio = _scale_ratio(pred["markers"], truth["markers"])
    if "units" not in pred and ratio is not None and not 0.5 <= ratio <= 2.0:
        said = "m" if units is None else units
        fix = min(io.UNITS, key=lambda u: abs(np.log(ratio * io.UNITS[u] / io.UNITS[said])))
        raise ValueError(
            f"'{pred_path}' declares no unit, and read in {said} its markers lie "
            f"{ratio:.3g} times as far apart as the truth's: give --units {fix}"
        )
    labels = pred.get("labels")
    m = truth["labels"].shape[1]
    if labels is not None and labels.shape[1] < m:  # rows never seen are not in a CSV
        labels = np.concatenate(
            [labels, np.full((labels.shape[0], m - labels.shape[1]), -1, labels.dtype)], 1)
    out = measures(truth, labels=labels, markers=pred["markers"], curve=pred.get("curve"),
                   ok=pred.get("ok"))
    notes = []
    if labels is None:
        notes.append("frames exact and markers right need the labels, which a .npz or .csv "
                     "estimate holds and a .c3d does not")
    if pred.get("curve") is None:
        notes.append("length and cross-section errors need the centerline, which only a "
                     ".npz estimate holds (dlojax label --out est.npz)")
    out["notes"] = notes
    return out


def _scale_ratio(pred, truth) -> float | None:
    """Median neighbour chord of the estimate's markers over the truth's, or None."""
    def chord(x):
        c = np.linalg.norm(np.diff(np.asarray(x, float), axis=1), axis=-1)
        c = c[np.isfinite(c) & (c > 0)]
        return float(np.median(c)) if c.size else None

    a, b = chord(pred), chord(truth)
    return None if a is None or b is None else a / b


def markdown_table(rows: list[dict[str, str]]) -> str:
    """A markdown table of rows (dicts); columns in order of first appearance."""
    cols: list[str] = []
    for r in rows:
        cols += [c for c in r if c not in cols]
    lines = ["| " + " | ".join(cols) + " |", "|" + "|".join("---" for _ in cols) + "|"]
    lines += ["| " + " | ".join(str(r.get(c, "")) for c in cols) + " |" for r in rows]
    return "\n".join(lines)
