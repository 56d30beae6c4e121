"""dlojax: shape estimation of deformable linear objects from unordered tracker markers.

The pipeline (PCLG labeling, then a C2 spline in arc length refined under known length
and least bending)::

    points (B, M, 3) --label--> order (B, N) --reconstruct--> markers (B, N, 3), curve (B, S, 3)

``estimate`` runs all of it. Public names are re-exported here; each lives in a module
named for its idea (``field``, ``labeling``, ``spline``, ``refine``, ``sim``, ...).
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING

__version__ = "0.1.0"

# Each public name and the module it lives in (None: the name is a module). They are
# imported on first use (PEP 562), so that `import dlojax` and `dlojax --help` do not
# import JAX.
_SOURCES = {
    "camera": None, "load": None, "metrics": None, "sensor": None, "shapes": None,
    "sim": None,
    "label_naive": "baselines", "label_none": "baselines",
    "estimate": "estimator",
    "use_compile_cache": "compile_cache",
    "FieldParams": "field", "default_params": "field", "null_logit": "field",
    "step_logits": "field",
    "read_estimate": "io", "read_points": "io", "write_estimate": "io",
    "write_points": "io",
    "label": "labeling",
    "Prior": "learn", "consistent_frames": "learn", "default_prior": "learn",
    "fit_em": "learn", "fit_supervised": "learn", "load_fit": "learn",
    "load_params": "learn", "log_prior": "learn", "save_params": "learn",
    "span_consistent": "learn",
    "centre_of_mass": "load",
    "Reconstruction": "reconstruction", "reconstruct": "reconstruction",
    "RefineParams": "refine", "RefineResult": "refine",
    "Observation": "sensor", "TrackerModel": "sensor", "observe": "sensor",
    "DLOSpec": "spec", "Estimate": "spec", "FrameStatus": "spec", "Labeling": "spec",
    "status_summary": "spec",
    "Spline": "spline",
    "Track": "tracking", "TrackOptions": "tracking", "TrackState": "tracking",
    "track": "tracking",
}

__all__ = sorted(_SOURCES, key=lambda name: (name[0].islower(), name))


def __getattr__(name: str):
    if name not in _SOURCES:
        raise AttributeError(f"module 'dlojax' has no attribute {name!r}")
    module = _SOURCES[name]
    value = (importlib.import_module(f"dlojax.{name}") if module is None
             else getattr(importlib.import_module(f"dlojax.{module}"), name))
    globals()[name] = value  # from now on a plain attribute
    return value


def __dir__():
    return sorted(set(globals()) | set(_SOURCES))


if TYPE_CHECKING:  # what a type checker and an editor see
    from dlojax import camera, load, metrics, sensor, shapes, sim
    from dlojax.baselines import label_naive, label_none
    from dlojax.compile_cache import use_compile_cache
    from dlojax.estimator import estimate
    from dlojax.field import FieldParams, default_params, null_logit, step_logits
    from dlojax.io import read_estimate, read_points, write_estimate, write_points
    from dlojax.labeling import label
    from dlojax.learn import (Prior, consistent_frames, default_prior, fit_em,
                              fit_supervised, load_fit, load_params, log_prior,
                              save_params, span_consistent)
    from dlojax.load import centre_of_mass
    from dlojax.reconstruction import Reconstruction, reconstruct
    from dlojax.refine import RefineParams, RefineResult
    from dlojax.sensor import Observation, TrackerModel, observe
    from dlojax.spec import DLOSpec, Estimate, FrameStatus, Labeling, status_summary
    from dlojax.spline import Spline
    from dlojax.tracking import Track, TrackOptions, TrackState, track
