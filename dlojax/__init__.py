"""dlojax: shape estimation of deformable linear objects from unordered tracker markers.

The pipeline (see ``DESIGN.md`` of the project and the PCLG paper):

    points (B, M, 3) --label--> order (B, N) --reconstruct/refine--> markers, curve

Public names are re-exported here; each lives in a module named for its idea.
"""

from dlojax.spec import DLOSpec, Estimate, FrameStatus, Labeling, status_summary

__version__ = "0.1.0"

__all__ = [
    "DLOSpec",
    "Estimate",
    "FrameStatus",
    "Labeling",
    "status_summary",
]
