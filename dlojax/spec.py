"""The known geometry of a cable, and the pytrees that the pipeline hands on.

Every other module speaks these types. Shapes follow one convention throughout:

- ``B``: frames in a batch (a leading axis; a single frame may omit it at the public edge),
- ``M``: detection rows per frame (padded with NaN rows where nothing was seen),
- ``N``: markers on the cable (slots ``0 .. N-1``, slot 0 at the anchored end),
- ``S``: samples of the reconstructed centerline.

Positions are in metres, angles in radians.
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from dlojax.status import FrameStatus, status_summary

__all__ = [
    "DLOSpec",
    "FrameStatus",
    "Labeling",
    "Estimate",
    "status_summary",
    "labels_from_order",
    "slot_points",
]


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class DLOSpec:
    """What is known about the cable before any frame is seen.

    Attributes:
        n_markers: N, the number of markers on the cable (static: it fixes shapes).
        spacing: arc length between neighbouring markers, metres; a scalar (the paper's
            even spacing) or an array of shape (N-1,) with one arc length per gap. A pytree
            leaf, so it can be traced and differentiated.

    Markers sit at arc lengths ``s_k = sum(spacing[:k])``: slot 0 at arc length 0.

    Example:
        >>> spec = DLOSpec(n_markers=16, spacing=1.0 / 15)
        >>> float(spec.length)
        1.0
    """

    n_markers: int = dataclasses.field(metadata=dict(static=True))
    spacing: jax.Array | float

    def __post_init__(self):
        # Validation runs only on concrete Python/numpy values: under jit the spacing
        # is a tracer and was checked when the spec was first built.
        if not isinstance(self.n_markers, (int, np.integer)) or isinstance(self.n_markers, bool):
            raise ValueError(f"n_markers must be an integer, got {self.n_markers!r}")
        if self.n_markers < 2:
            raise ValueError(f"n_markers must be at least 2, got {self.n_markers}")
        if isinstance(self.spacing, (int, float, np.ndarray, np.number, list, tuple)):
            s = np.asarray(self.spacing, dtype=float)
            if s.ndim not in (0, 1) or (s.ndim == 1 and s.shape[0] != self.n_markers - 1):
                raise ValueError(
                    f"spacing must be a scalar or have shape ({self.n_markers - 1},), "
                    f"got shape {s.shape}"
                )
            if not np.all(np.isfinite(s)) or np.any(s <= 0):
                raise ValueError(f"spacing must be positive and finite, got {self.spacing!r}")

    @property
    def gaps(self) -> jax.Array:
        """Arc length of each gap, shape (N-1,), metres."""
        return jnp.broadcast_to(jnp.asarray(self.spacing, dtype=float), (self.n_markers - 1,))

    @property
    def arclengths(self) -> jax.Array:
        """Arc length s_k of each slot from slot 0, shape (N,), metres."""
        return jnp.concatenate([jnp.zeros((1,), self.gaps.dtype), jnp.cumsum(self.gaps)])

    @property
    def length(self) -> jax.Array:
        """Arc length from slot 0 to slot N-1, metres."""
        return jnp.sum(self.gaps)

    @property
    def mean_spacing(self) -> jax.Array:
        """The mean gap, metres: the scale that dimensionless parameters are relative to."""
        return self.length / (self.n_markers - 1)


def labels_from_order(order, n_rows: int):
    """Slot of each detection row from the row of each slot (the contract's two views).

    Args:
        order: int (..., N): row index of the detection at each slot, -1 where hidden.
        n_rows: M, detection rows per frame.

    Returns:
        int32 (..., M): slot of each row, -1 for rows no slot points at.
    """
    order = jnp.asarray(order)
    hit = order[..., None, :] == jnp.arange(n_rows)[:, None]  # (..., M, N)
    return jnp.where(jnp.any(hit, -1), jnp.argmax(hit, -1), -1).astype(jnp.int32)


def slot_points(points, order):
    """Detections at each slot: ``points`` (..., M, 3), ``order`` int (..., N) ->
    (..., N, 3), NaN where the order says -1."""
    points, order = jnp.asarray(points), jnp.asarray(order)
    picked = jnp.take_along_axis(points, jnp.clip(order, 0, None)[..., None], axis=-2)
    return jnp.where((order >= 0)[..., None], picked, jnp.nan)


class Labeling(NamedTuple):
    """Result of :func:`dlojax.label` (a pytree; batched with a leading B axis).

    Attributes:
        order: int32 (B, N): row index of the detection at each slot, -1 where hidden.
        labels: int32 (B, M): slot of each detection row, -1 for outliers and empty rows.
        score: float (B,): log-likelihood of the chosen chain (higher is better).
        ok: bool (B,): the frame was labelled, and its chain is not in doubt.
        status: int32 (B,): a ``FrameStatus`` code, ``OK`` exactly where ``ok``; a frame
            ``IN_DOUBT`` keeps its order and labels.
        confidence: float (B,): the chain's posterior among the distinct chains the
            labeler walked, in [0, 1] (0 where no chain was found).
    """

    order: jax.Array
    labels: jax.Array
    score: jax.Array
    ok: jax.Array
    status: jax.Array
    confidence: jax.Array

    @property
    def labelled(self) -> jax.Array:
        """bool (B,): the frame has a chain, ``ok`` or ``IN_DOUBT``."""
        return self.ok | (self.status == FrameStatus.IN_DOUBT)


class Estimate(NamedTuple):
    """Result of :func:`dlojax.estimate` (a pytree; batched with a leading B axis).

    Attributes:
        order: int32 (B, N), as in :class:`Labeling`.
        labels: int32 (B, M), as in :class:`Labeling`.
        markers: float (B, N, 3), metres: every marker, hidden ones filled in.
        curve: float (B, S, 3), metres: the centerline from slot 0 to slot N-1 at S points
            evenly spaced in arc length.
        score: float (B,), as in :class:`Labeling`.
        ok: bool (B,), as in :class:`Labeling`.
        status: int32 (B,), as in :class:`Labeling`.
        confidence: float (B,), as in :class:`Labeling`.
    """

    order: jax.Array
    labels: jax.Array
    markers: jax.Array
    curve: jax.Array
    score: jax.Array
    ok: jax.Array
    status: jax.Array
    confidence: jax.Array
