"""The whole estimator: label the detections, then reconstruct and refine the cable.

``estimate`` = :func:`dlojax.labeling.label` + :func:`dlojax.reconstruction.reconstruct`,
returning the :class:`dlojax.spec.Estimate` pytree that the CLI writes.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from dlojax.reconstruction import reconstruct
from dlojax.refine import RefineParams
from dlojax.sharding import map_frames
from dlojax.spec import DLOSpec, Estimate, FrameStatus, Labeling

__all__ = ["estimate"]


def estimate(points, spec: DLOSpec, params=None, anchor=None, samples: int = 128,
             refine: bool = True, refine_params: RefineParams | None = None,
             labeling: Labeling | None = None, options=None, tie_margin=1.0) -> Estimate:
    """Shape of the cable in every frame from its unordered detections.

    Args:
        points: float (B, M, 3) or (M, 3) detections, metres; NaN rows are empty.
        spec: the cable's :class:`~dlojax.spec.DLOSpec`.
        params: labeling field parameters (``dlojax.field.FieldParams``; default from
            the spec).
        anchor: None, (3,) or (B, 3) metres: where slot 0 sits.
        samples: S, points on each returned centerline (static).
        refine: refine under known length and least bending (static).
        refine_params: :class:`~dlojax.refine.RefineParams` (defaults if ``None``).
        labeling: a :class:`~dlojax.spec.Labeling` of these frames (e.g. from
            :func:`dlojax.tracking.track`) to reconstruct instead of labeling them.
        options: a :class:`dlojax.labeling.LabelOptions` for :func:`dlojax.labeling.label`
            (None: its defaults).
        tie_margin: nats, as :func:`dlojax.labeling.label`'s.

    Returns:
        :class:`~dlojax.spec.Estimate`: order (B, N), labels (B, M), markers (B, N, 3),
        curve (B, S, 3), score (B,), ok (B,), status (B,) (the labeling's reason where it
        failed or is in doubt, else the reconstruction's), confidence (B,). Without a
        batch axis for (M, 3) input.
    """
    # labeling's own module; imported late to keep this light
    from dlojax.labeling import DEFAULT_OPTIONS, check_inputs, label

    options = DEFAULT_OPTIONS if options is None else options

    # the labeling's boundary checks, once: (B, M, 3) float points and (B, 3) anchors
    points, a, has_anchor, single = check_inputs(points, spec, anchor)
    anchor = a if has_anchor else None

    if labeling is not None:
        labeling = jax.tree_util.tree_map(jnp.asarray, labeling)
        if single:
            labeling = jax.tree_util.tree_map(lambda x: x[None], labeling)
        if labeling.order.shape != (points.shape[0], spec.n_markers):
            raise ValueError(f"labeling.order must have shape ({points.shape[0]}, "
                             f"{spec.n_markers}), got {labeling.order.shape}")

    if labeling is None:
        labeling = label(points, spec, params, anchor, options=options, tie_margin=tie_margin)
    # reconstruct runs a batch as one loop on one device: the batch is sharded here
    est = map_frames(_reconstruct, (points, *labeling), (spec, refine_params),
                     dict(samples=samples, refine=refine))
    if single:
        est = jax.tree_util.tree_map(lambda a: a[0], est)
    return est


def _reconstruct(points, *rest, samples, refine):
    """The :class:`Estimate` of labelled frames: ``points`` (B, M, 3), the six fields of a
    :class:`Labeling` (B, ...), then the spec and the refinement's parameters."""
    lab, (spec, refine_params) = Labeling(*rest[:6]), rest[6:]
    markers, curve, recon = reconstruct(points, lab.order, spec, samples=samples,
                                        refine=refine, refine_params=refine_params)
    ok = lab.ok & recon.ok
    status = jnp.where(lab.status != FrameStatus.OK, lab.status, recon.status)
    return Estimate(order=lab.order, labels=lab.labels, markers=markers, curve=curve,
                    score=lab.score, ok=ok, status=status.astype(jnp.int32),
                    confidence=lab.confidence)
