"""dlojax: shape estimation of deformable linear objects from unordered tracker markers.

The pipeline (PCLG labeling, then a C2 spline in arc length refined under known length
and least bending)::

    points (B, M, 3) --label--> order (B, N) --reconstruct--> markers (B, N, 3), curve (B, S, 3)

``estimate`` runs all of it. Public names are re-exported here; each lives in a module
named for its idea (``field``, ``labeling``, ``spline``, ``refine``, ``sim``, ...).
"""

from dlojax import metrics, sensor, shapes, sim
from dlojax.baselines import label_naive, label_none
from dlojax.estimate import estimate
from dlojax.field import FieldParams, default_params, null_logit, step_logits
from dlojax.io import read_estimate, read_points, write_estimate, write_points
from dlojax.labeling import label
from dlojax.learn import (Prior, consistent_frames, default_prior, fit_em, fit_supervised,
                          load_fit, load_params, log_prior, save_params, span_consistent)
from dlojax.reconstruct import Reconstruction, reconstruct
from dlojax.reference import label_reference
from dlojax.refine import RefineParams, RefineResult
from dlojax.sensor import Observation, TrackerModel, observe
from dlojax.spec import DLOSpec, Estimate, FrameStatus, Labeling, status_summary
from dlojax.spline import Spline
from dlojax.tracking import Track, TrackOptions, TrackState, track

__version__ = "0.1.0"

__all__ = [
    "DLOSpec",
    "Estimate",
    "FieldParams",
    "FrameStatus",
    "Labeling",
    "Observation",
    "Prior",
    "Reconstruction",
    "RefineParams",
    "RefineResult",
    "Spline",
    "Track",
    "TrackOptions",
    "TrackState",
    "TrackerModel",
    "consistent_frames",
    "default_params",
    "default_prior",
    "estimate",
    "fit_em",
    "fit_supervised",
    "label",
    "label_naive",
    "label_none",
    "label_reference",
    "load_fit",
    "load_params",
    "log_prior",
    "metrics",
    "null_logit",
    "observe",
    "read_estimate",
    "read_points",
    "reconstruct",
    "save_params",
    "sensor",
    "shapes",
    "sim",
    "span_consistent",
    "status_summary",
    "step_logits",
    "track",
    "write_estimate",
    "write_points",
]
