"""The optical tracker: what a camera system reports of the markers on a cable.

:func:`observe` turns true marker positions (B, N, 3) into the unordered, padded detection
rows that the estimator sees, with the ground truth beside them. Per frame, in this order:

1. noise: every marker moves by i.i.d. Gaussian noise, ``noise_std`` per coordinate;
2. occlusion: slots are hidden in bursts of consecutive slots (end markers included);
3. line-of-sight merge: with probability ``merge_fraction`` the two visible markers whose
   rays from ``camera`` are closest in angle become ONE detection at the mean of their
   (noisy) positions; both markers count as hidden, the detection's label is -1;
4. ghosts: spurious reflections within ``ghost_radius`` of the cable;
5. shuffle and NaN padding to ``n_rows`` rows.

Conventions of the result (:class:`Observation`): ``labels[b, m]`` is the slot of row m,
-1 for a ghost, a merged detection or an empty (NaN) row; ``order[b, k]`` is the row of
slot k's detection, -1 where slot k is hidden or merged; ``visible[b, k] == (order[b, k]
>= 0)``; ``labels[b, order[b, k]] == k`` for every visible k.
"""

from __future__ import annotations

from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp

from dlojax.geometry import safe_normalize

__all__ = ["TrackerModel", "Observation", "observe", "n_rows_of"]


class TrackerModel(NamedTuple):
    """The tracker's imperfections, as plain Python values (validated by :func:`observe`).

    Attributes:
        noise_std: Gaussian noise per coordinate, metres (Polaris-class: 0.25 mm).
        hide_fraction: expected fraction h of slots hidden. Hiding is a stationary two-state
            Markov chain along the slots 0..N-1: a hidden run continues with probability
            ``1 - 1/burst_length`` and starts with probability
            ``h / (burst_length (1 - h))``, so runs are geometric with mean
            ``burst_length`` and every slot (ends included) is hidden with probability h.
            Requires ``h <= burst_length / (burst_length + 1)``.
        burst_length: mean length of a hidden run, slots (>= 1; 1 means isolated hides).
        n_ghosts: G, most spurious reflections per frame (static: it sets the row count).
        exact_ghosts: if true every frame has exactly G ghosts, else a count uniform in
            0..G.
        ghost_radius: ghosts lie uniformly in a ball of this radius, metres, around a
            point uniform in arc length on the cable (the ``curve`` given to
            :func:`observe`, else the polyline through the true markers), so they are
            within this distance of the cable.
        merge_fraction: probability per frame of a line-of-sight merge (needs >= 2
            visible markers; else nothing merges).
        merge_max_angle: a merge happens only if the closest pair of rays is within this
            angle, radians (default pi: always, when the coin says so).
        camera: camera position (x, y, z), metres, in the markers' frame.
        n_rows: M, rows per frame; default ``N + n_ghosts + 2``; must be
            ``>= N + n_ghosts`` (the most detections a frame can have).
        pad_last: if true the detections fill the first rows in random order and the NaN
            rows follow; else (default) all M rows are shuffled, NaN rows anywhere.
    """

    noise_std: float = 0.25e-3
    hide_fraction: float = 0.0
    burst_length: float = 2.0
    n_ghosts: int = 0
    exact_ghosts: bool = False
    ghost_radius: float = 0.05
    merge_fraction: float = 0.0
    merge_max_angle: float = 3.141592653589793
    camera: tuple = (0.0, 0.0, 2.0)
    n_rows: int | None = None
    pad_last: bool = False


class Observation(NamedTuple):
    """What :func:`observe` returns (batched with a leading B axis).

    Attributes:
        points: float (B, M, 3), metres: detections in random rows, NaN rows for nothing.
        labels: int32 (B, M): true slot of each row; -1 for ghosts, merged detections and
            empty rows.
        order: int32 (B, N): row index of each slot's detection; -1 where hidden or merged.
        visible: bool (B, N): the slot has its own detection (``order >= 0``).
    """

    points: jax.Array
    labels: jax.Array
    order: jax.Array
    visible: jax.Array


def n_rows_of(model: TrackerModel, n_markers: int) -> int:
    """M for this model and N markers."""
    return n_markers + model.n_ghosts + 2 if model.n_rows is None else int(model.n_rows)


def _validate(model, n):
    if not isinstance(model, TrackerModel):
        raise ValueError(f"model must be a TrackerModel, got {type(model).__name__}")
    if model.noise_std < 0:
        raise ValueError(f"noise_std must be >= 0, got {model.noise_std}")
    if model.burst_length < 1:
        raise ValueError(f"burst_length must be >= 1, got {model.burst_length}")
    hmax = model.burst_length / (model.burst_length + 1.0)
    if not 0 <= model.hide_fraction <= hmax:
        raise ValueError(
            f"hide_fraction must be in [0, {hmax:.3f}] for burst_length "
            f"{model.burst_length}, got {model.hide_fraction}")
    if not isinstance(model.n_ghosts, int) or model.n_ghosts < 0:
        raise ValueError(f"n_ghosts must be a non-negative integer, got {model.n_ghosts!r}")
    if model.ghost_radius < 0:
        raise ValueError(f"ghost_radius must be >= 0, got {model.ghost_radius}")
    if not 0 <= model.merge_fraction <= 1:
        raise ValueError(f"merge_fraction must be in [0, 1], got {model.merge_fraction}")
    if len(model.camera) != 3:
        raise ValueError(f"camera must be (x, y, z), got {model.camera!r}")
    m = n_rows_of(model, n)
    if m < n + model.n_ghosts:
        raise ValueError(f"n_rows must be >= N + n_ghosts = {n + model.n_ghosts}, got {m}")


def _hidden_bursts(key, n, h, burst):
    """Stationary two-state Markov chain along the slots: True where hidden, (N,)."""
    stay = 1.0 - 1.0 / burst
    start = h / (burst * (1.0 - h))
    u = jax.random.uniform(key, (n,))

    def step(prev, ui):
        cur = jnp.where(prev, ui < stay, ui < start)
        return cur, cur

    first = u[0] < h
    _, rest = jax.lax.scan(step, first, u[1:])
    return jnp.concatenate([first[None], rest])


def _points_on_cable(key, path, count):
    """``count`` points uniform in arc length on the polyline ``path`` (P, 3)."""
    seg = jnp.linalg.norm(jnp.diff(path, axis=0), axis=-1)
    cum = jnp.concatenate([jnp.zeros((1,), path.dtype), jnp.cumsum(seg)])
    s = jax.random.uniform(key, (count,)) * cum[-1]
    return jnp.stack([jnp.interp(s, cum, path[:, d]) for d in range(3)], -1)


def _observe_frame(key, markers, path, p, n_ghosts: int, m_rows: int):
    """One frame. ``p`` holds the model's values as arrays (traced: a new noise level or
    fraction does not recompile); only the ghost count and the row count fix shapes."""
    n = markers.shape[0]
    g = n_ghosts
    kn, kh, km, kgc, kgp, kgb, kgr, ks1, ks2 = jax.random.split(key, 9)

    noisy = markers + p["noise_std"] * jax.random.normal(kn, markers.shape, markers.dtype)
    seen = ~_hidden_bursts(kh, n, p["hide_fraction"], p["burst_length"])

    # Line-of-sight merge: the visible pair whose camera rays are closest in angle.
    # The chord between unit rays, 2 sin(angle / 2), keeps precision at small angles
    # where a cosine near 1 would not.
    rays = safe_normalize(noisy - p["camera"])
    chord2 = jnp.sum((rays[:, None] - rays[None]) ** 2, -1)
    pair_ok = seen[:, None] & seen[None, :] & ~jnp.eye(n, dtype=bool)
    flat = jnp.argmin(jnp.where(pair_ok, chord2, jnp.inf))
    i, j = flat // n, flat % n
    close = chord2[i, j] <= (2.0 * jnp.sin(0.5 * jnp.minimum(p["merge_max_angle"], jnp.pi))) ** 2
    do = (jax.random.uniform(km) < p["merge_fraction"]) & pair_ok[i, j] & close
    merged_pt = 0.5 * (noisy[i] + noisy[j])
    gone = (jnp.arange(n) == i) | (jnp.arange(n) == j)
    seen = seen & ~(do & gone)

    # Ghosts near the cable.
    if g > 0:
        count = jnp.where(p["exact_ghosts"], g, jax.random.randint(kgc, (), 0, g + 1))
        centre = _points_on_cable(kgp, path, g)
        direction = safe_normalize(jax.random.normal(kgb, (g, 3), noisy.dtype))
        radius = p["ghost_radius"] * jax.random.uniform(kgr, (g, 1)) ** (1.0 / 3.0)
        ghosts = centre + radius * direction
        ghost_ok = jnp.arange(g) < count
    else:
        ghosts = jnp.zeros((0, 3), noisy.dtype)
        ghost_ok = jnp.zeros((0,), bool)

    cand = jnp.concatenate([noisy, merged_pt[None], ghosts], 0)  # (K, 3)
    cand_ok = jnp.concatenate([seen, do[None], ghost_ok])
    cand_lab = jnp.concatenate([jnp.arange(n), jnp.array([-1]), -jnp.ones((g,), int)])
    k = cand.shape[0]
    if m_rows > k:
        pad = m_rows - k
        cand = jnp.concatenate([cand, jnp.zeros((pad, 3), cand.dtype)])
        cand_ok = jnp.concatenate([cand_ok, jnp.zeros((pad,), bool)])
        cand_lab = jnp.concatenate([cand_lab, -jnp.ones((pad,), int)])
    # Valid candidates first in random order; at most M of them exist, so keeping M rows
    # drops only empty ones. Unless pad_last, the M rows are then shuffled once more.
    key1 = jnp.where(cand_ok, jax.random.uniform(ks1, cand_ok.shape), 2.0)
    keep = jnp.argsort(key1)[:m_rows]
    keep = jnp.where(p["pad_last"], keep, keep[jax.random.permutation(ks2, m_rows)])
    ok = cand_ok[keep]
    points = jnp.where(ok[:, None], cand[keep], jnp.nan)
    labels = jnp.where(ok, cand_lab[keep], -1).astype(jnp.int32)
    rows = jnp.arange(m_rows, dtype=jnp.int32)
    order = jnp.full((n + 1,), -1, jnp.int32).at[jnp.where(labels >= 0, labels, n)].set(rows)
    order = order[:n]
    return Observation(points, labels, order, order >= 0)


@partial(jax.jit, static_argnames=("n_ghosts", "m_rows"))
def _observe(key, markers, path, p, n_ghosts, m_rows):
    keys = jax.random.split(key, markers.shape[0])
    return jax.vmap(lambda k, x, c: _observe_frame(k, x, c, p, n_ghosts, m_rows))(
        keys, markers, path)


def _values(model: TrackerModel, dtype):
    f = {name: jnp.asarray(getattr(model, name), dtype) for name in (
        "noise_std", "hide_fraction", "burst_length", "ghost_radius", "merge_fraction",
        "merge_max_angle")}
    f["camera"] = jnp.asarray(model.camera, dtype)
    f["exact_ghosts"] = jnp.asarray(bool(model.exact_ghosts))
    f["pad_last"] = jnp.asarray(bool(model.pad_last))
    return f


def observe(key, markers, model: TrackerModel = TrackerModel(), curve=None) -> Observation:
    """Simulate the tracker on a batch of frames.

    Args:
        key: a ``jax.random`` key (one per call; frames get independent sub-keys).
        markers: float (B, N, 3) true marker positions, metres, slot order.
        model: a :class:`TrackerModel`; its values are passed as arrays, so a new noise
            level or fraction does not recompile (``n_ghosts`` and ``n_rows`` do).
        curve: optional float (B, P, 3) true centerline that ghosts are placed around;
            default the polyline through the true markers.

    Returns:
        :class:`Observation` with points (B, M, 3), labels (B, M), order (B, N),
        visible (B, N); M = ``n_rows_of(model, N)``.

    Example:
        >>> from dlojax import shapes
        >>> x = shapes.markers_on(shapes.arc(2.0), jnp.linspace(0, 1, 8))
        >>> obs = observe(jax.random.PRNGKey(0), x, TrackerModel(n_ghosts=2))
        >>> obs.points.shape
        (1, 12, 3)
    """
    markers = jnp.asarray(markers)
    if markers.ndim != 3 or markers.shape[-1] != 3 or markers.shape[1] < 2:
        raise ValueError(f"markers must have shape (B, N>=2, 3), got {markers.shape}")
    if curve is not None:
        curve = jnp.asarray(curve, markers.dtype)
        if curve.ndim != 3 or curve.shape[0] != markers.shape[0] or curve.shape[-1] != 3:
            raise ValueError(f"curve must have shape (B, P, 3), got {curve.shape}")
    _validate(model, markers.shape[1])
    path = markers if curve is None else curve
    return _observe(key, markers, path, _values(model, markers.dtype), model.n_ghosts,
                    n_rows_of(model, markers.shape[1]))
