"""Tracking over time: labels carried from frame to frame under ``jax.lax.scan``.

A tracker reports tens to thousands of frames a second, so between two frames a marker
moves a few millimetres while its neighbours are centimetres apart: once a recording's
labels are right, carrying them forward is more reliable and far cheaper than labeling
every frame from nothing. :func:`track` does that. Its carry (:class:`TrackState`) holds
each slot's last position, velocity and how long it has been hidden; each step

1. predicts every slot at constant velocity (the anchor is used by the fresh labelings
   and to judge them, not to predict: a user's anchor may be off by some centimetres),
2. associates the detections to the slots by the chain lattice of
   :mod:`dlojax.association` (motion, chord and occlusion terms; its best path with no
   detection given to two slots, :func:`dlojax.association.exclusive_path`), and
3. checks the result: a span longer than its arc (:func:`dlojax.labeling.chain_checks`),
   a detection the best path gave two slots, a slot's detection in the motion's tail
   rather than its core, a slot just hidden with a detection left out within reach of
   its seen neighbours, the path's posterior under :data:`CONFIDENT`.

Labels are not locked in: frames are labelled afresh by :func:`dlojax.label` where the
check fails, where a slot is seen again or newly hidden, where the motion between frames
is fast against the spacing (:data:`REVIEW_CORE`) and the association not near certain,
and at every ``refresh``-th frame (a keyframe). A fresh labeling replaces the tracked one where the tracked failed
its check and the fresh chain is the likelier under the field, or where the tracked
passed and the fresh chain is ``ok`` and the likelier
(:func:`chain_log_likelihood`) by ``margin`` nats; the scan then continues from it.
Since a replacement changes every later frame, the scan runs again until no frame
changes (a few passes; at most ``max_passes``); every frame is labelled afresh at most
once, and all of that work goes as batches outside the scan. A pass decides the frames
of a recording only up to a window past its first failed check not yet decided
(:data:`FRONTIER` frames, doubled every pass): what follows an undecided failure is
tracked from a state that may be wrong, and labelling it afresh would be wasted work.
A wrong first frame is so corrected at the first keyframe whose fresh chain is
clearly better. The passes run over windows of ``window`` frames, one after the other,
the state carried: a long recording costs a few scans a window, and its labels do not
depend on how it is cut into calls.

Shapes: ``R`` recordings, ``T`` frames, ``M`` rows, ``N`` slots. Metres; velocities in
metres per frame.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from dlojax import association as A
from dlojax import field as F
from dlojax import labeling as L
from dlojax.learn import frame_loss_terms
from dlojax.spec import DLOSpec, FrameStatus, Labeling, labels_from_order

__all__ = ["TrackOptions", "TrackState", "Track", "track", "initial_state", "start_state",
           "chain_log_likelihood", "track_log_likelihood", "CONFIDENT"]

CONFIDENT = 0.5
"""A tracked frame whose association path has a posterior under this is labelled afresh."""


class TrackOptions(NamedTuple):
    """How :func:`track` works (static: hashable Python values).

    Attributes:
        n_candidates: C, the nearest detections each slot considers.
        gate: the least radius around its prediction within which a slot takes a
            candidate, in mean spacings (5 motion cores where that is wider, at most 1.5).
        refresh: every this many frames (counted from the recording's first) is a
            keyframe, labelled afresh and compared; 0 never (only failed frames).
        margin: nats by which a fresh chain must beat the tracked one at a keyframe.
        max_passes: most scans over a window.
        window: frames tracked at a time (the state carried from window to window): the
            passes that undo a wrong decision run within a window, so a recording's labels
            do not depend on how it is cut into calls (:func:`track` with ``state``) as
            long as the cuts fall at multiples of ``window`` from its first frame.
        velocity_gain: weight of the newest frame in the velocity's running estimate.
        labeling: the :class:`dlojax.labeling.LabelOptions` of the fresh labelings
            (default: :func:`dlojax.label`'s own).
    """

    n_candidates: int = 4
    gate: float = 0.3
    refresh: int = 16
    margin: float = 1.0
    max_passes: int = 12
    window: int = 1024
    velocity_gain: float = 0.8
    labeling: L.LabelOptions = L.DEFAULT_OPTIONS


class TrackState(NamedTuple):
    """The tracker's carry, one recording (add a leading R axis for many).

    Attributes:
        position: (N, 3) each slot's last position, metres (hidden ones filled in).
        velocity: (N, 3) metres per frame.
        hidden_for: int32 (N,) frames since each slot was last seen.
        spread: (N,) running mean of each slot's squared offset from its prediction,
            relative to the mean spacing squared (how fast it moves unforeseen).
        valid: bool (): the state holds a chain (False before the first labelled frame).
        frame: int32 (): frames seen so far (keyframes count from it).
    """

    position: jax.Array
    velocity: jax.Array
    hidden_for: jax.Array
    spread: jax.Array
    valid: jax.Array
    frame: jax.Array


class Track(NamedTuple):
    """Result of :func:`track`.

    Attributes:
        labeling: :class:`dlojax.spec.Labeling` with leading axes (T,) or (R, T). A tracked
            frame's ``score`` is its association path's score and ``confidence`` that
            path's posterior; a fresh frame's are :func:`dlojax.label`'s.
        fresh: bool (T,) or (R, T): the frame's labels came from a fresh labeling.
        positions: (T, N, 3) or (R, T, N, 3): each slot's tracked position, metres (hidden
            slots predicted).
        state: :class:`TrackState` after the last frame: pass it to the next chunk.
        passes: how many scans it took.
    """

    labeling: Labeling
    fresh: jax.Array
    positions: jax.Array
    state: TrackState
    passes: int


def initial_state(n_markers: int, dtype=jnp.float32) -> TrackState:
    """An empty state: the first frame is labelled afresh."""
    return TrackState(jnp.zeros((n_markers, 3), dtype), jnp.zeros((n_markers, 3), dtype),
                      jnp.zeros((n_markers,), jnp.int32), jnp.zeros((n_markers,), dtype),
                      jnp.zeros((), bool),
                      jnp.zeros((), jnp.int32))


def start_state(points, order, spec: DLOSpec) -> TrackState:
    """The state after one frame whose chain is known: ``points`` (M, 3) metres, NaN
    rows empty, ``order`` (N,) the row of each slot (-1 hidden). For a recording whose
    first labels come from elsewhere (or, in a test, a deliberately wrong start)."""
    pts, _, _ = L.sanitize(jnp.asarray(points))
    st = initial_state(spec.n_markers, pts.dtype)
    return _update(st, pts, jnp.asarray(order, jnp.int32), spec.arclengths.astype(pts.dtype),
                   1.0, spec.mean_spacing.astype(pts.dtype), jnp.ones((spec.n_markers,), pts.dtype))


def _interpolate(values, seen, arcl):
    """``values`` (N, 3) at the seen slots, filled in linearly in arc length between the
    nearest seen slots (held constant past the ends; zero where none is seen)."""
    n = values.shape[0]
    idx = jnp.arange(n)
    before = jax.lax.cummax(jnp.where(seen, idx, -1))
    after = jax.lax.cummin(jnp.where(seen, idx, n)[::-1])[::-1]
    hb, ha = before >= 0, after < n
    b, a = jnp.clip(before, 0, n - 1), jnp.clip(after, 0, n - 1)
    span = arcl[a] - arcl[b]
    w = jnp.where(span > 0, (arcl - arcl[b]) / jnp.where(span > 0, span, 1.0), 0.0)
    w = jnp.where(ha & hb, w, jnp.where(ha, 1.0, 0.0))
    out = (1.0 - w)[:, None] * values[b] + w[:, None] * values[a]
    return jnp.where((ha | hb)[:, None], out, 0.0)


SPREAD_GAIN = 0.1
"""Weight of the newest frame in each slot's running mean squared offset."""

FIRST_SPREAD = 0.1**2
"""The spread a chain starts with (its velocity unknown: a tenth of a spacing a frame)."""


JUMP = 5.0
"""Motion cores beyond which a seen slot's offset from its prediction is a jump (a slot
seen again, a chain relabelled afresh), not motion: it neither sets the slot's velocity
nor widens its spread."""


def _update(state: TrackState, pts, order, arcl, gain, spacing, core, given=True):
    """The state after a frame whose chain is ``order`` (N,); ``core`` (N,) the slots'
    motion cores (relative to the spacing) the frame was associated with; ``given``: the
    chain came from elsewhere (a fresh labeling), not from this state's association (whose
    slots took detections within their gates: motion, however fast, not jumps)."""
    seen = order >= 0
    x = pts[jnp.clip(order, 0)]
    pred = state.position + state.velocity
    moved = jnp.where(seen[:, None], x - pred, 0.0)
    u2 = jnp.sum(moved**2, -1) / spacing**2
    steady = (state.valid & seen & (state.hidden_for == 0)
              & (~jnp.asarray(given) | (u2 <= (JUMP * core) ** 2)))
    jumped = seen & ~steady
    fill = _interpolate(jnp.where(seen[:, None], x, 0.0), seen, arcl)
    carried = pred + _interpolate(jnp.where(steady[:, None], moved, 0.0), steady, arcl)
    # a hidden slot moves with its steady neighbours; with none, it lies between its
    # seen ones
    pos = jnp.where(seen[:, None], x, jnp.where(jnp.any(steady), carried, fill))
    vel = gain * (pos - state.position) + (1.0 - gain) * state.velocity
    # a slot that jumped takes its steady neighbours' velocity, not the jump's
    vel = jnp.where(jumped[:, None],
                    jnp.where(jnp.any(steady),
                              _interpolate(jnp.where(steady[:, None], vel, 0.0), steady, arcl),
                              0.0), vel)
    spread = jnp.where(steady, (1.0 - SPREAD_GAIN) * state.spread + SPREAD_GAIN * u2,
                       jnp.where(jumped, jnp.maximum(state.spread, FIRST_SPREAD),
                                 state.spread))
    any_seen = jnp.any(seen)
    keep = state.valid & ~any_seen
    return TrackState(
        position=jnp.where(keep, state.position + state.velocity, pos),
        velocity=jnp.where(keep, state.velocity, jnp.where(state.valid, vel, 0.0)),
        hidden_for=jnp.where(seen, 0, state.hidden_for + 1).astype(jnp.int32),
        spread=jnp.where(state.valid, spread, FIRST_SPREAD),
        valid=state.valid | any_seen,
        frame=state.frame + 1,
    )


def _lost(pts, left, order, arcl, slack):
    """Whether a hidden slot has a detection left out within reach of its nearest seen
    slots (by their arc, as the labeling's checks): a marker that moved beyond its gate (a
    whip, a marker seen again far from where it was carried) or was taken for a stray."""
    n = order.shape[0]
    idx = jnp.arange(n)
    seen = order >= 0
    x = pts[jnp.clip(order, 0)]
    before = jax.lax.cummax(jnp.where(seen, idx, -1))
    after = jax.lax.cummin(jnp.where(seen, idx, n)[::-1])[::-1]

    def within(nb):
        has = (nb >= 0) & (nb < n)
        k = jnp.clip(nb, 0, n - 1)
        d = jnp.linalg.norm(pts[None, :, :] - x[k][:, None, :], axis=-1)  # (N, M)
        arc = jnp.abs(arcl - arcl[k])[:, None]
        return jnp.where(has[:, None], d <= arc * (1.0 + slack), True), has

    wb, hb = within(before)
    wa, ha = within(after)
    gone = ~seen & (hb | ha)
    return jnp.any(gone[:, None] & wb & wa & left[None, :])


REVIEW_CORE = 0.1
"""A motion core (relative to the spacing) beyond which a frame whose association is
not near certain (:data:`REVIEW_CONFIDENT`) is compared with a fresh labeling: 5 cores
then reach half-way to the neighbours."""

REVIEW_CONFIDENT = 0.99
"""The association's posterior above which fast motion alone sends no frame to a fresh
labeling (a swung cable at 60 Hz moves fast and unambiguously in most frames)."""


class _StepOut(NamedTuple):
    order: jax.Array  # (N,) the chain the frame takes (the given one where one is given)
    own: jax.Array  # (N,) the tracked chain
    score: jax.Array
    confidence: jax.Array
    passed: jax.Array  # the tracked chain passed its check
    review: jax.Array  # a slot seen again or newly hidden, or fast motion: compare afresh
    had_state: jax.Array  # there was a state to track from
    position: jax.Array  # (N, 3)


def _step(state: TrackState, frame, spec, params, tparams, opts: TrackOptions):
    # (no anchor: it judges fresh chains, it does not predict; see the module docstring)
    pts_raw, given, use_given = frame
    pts, valid, _ = L.sanitize(pts_raw)
    arcl = spec.arclengths.astype(pts.dtype)
    pred = state.position + state.velocity
    spacing = spec.mean_spacing.astype(pts.dtype)
    core = A.motion_core(state.spread, state.hidden_for, tparams)
    lat = A.lattice(pts, valid, pred, core, spec.gaps.astype(pts.dtype), spacing, params,
                    tparams, opts.n_candidates, opts.gate)
    states, best, denied, shared = A.exclusive_path(lat)
    conf = jnp.exp(best - A.log_partition(denied))
    order = jnp.take_along_axis(lat.rows, states[:, None], 1)[:, 0]
    labels = labels_from_order(order, pts.shape[0])
    c = L.chain_checks(pts, valid, order, labels, spec, params)
    in_core = jnp.all(jnp.take_along_axis(lat.within, states[:, None], 1))
    lost = _lost(pts, valid & (labels < 0), order, arcl, F.slack(params))
    # (a detection the best path gave two slots is a frame in question, however its
    # conflict was resolved: this also covers a conflict the rounds left unresolved)
    passed = (state.valid & jnp.any(order >= 0) & ~shared & ~c.too_long & in_core & ~lost
              & (conf >= CONFIDENT))
    chosen = jnp.where(use_given, given, order)
    new = _update(state, pts, chosen, arcl, opts.velocity_gain, spacing, core, use_given)
    # a slot seen again or newly hidden, or motion so fast between frames that a seen
    # slot's gate reaches half-way to its neighbours (a low frame rate, a whip; a hidden
    # slot's gate widens with its age, which is no motion seen) where the association is
    # not near certain all the same
    review = (jnp.any((order >= 0) != (state.hidden_for == 0))
              | (jnp.any((state.hidden_for == 0) & (core > REVIEW_CORE))
                 & (conf < REVIEW_CONFIDENT)))
    return new, _StepOut(chosen, order, best, conf, passed, review, state.valid, new.position)


def _scan(state, points, given, use_given, spec, params, tparams, opts):
    """One recording: (T, M, 3) through the scan."""
    return jax.lax.scan(lambda s, f: _step(s, f, spec, params, tparams, opts), state,
                        (points, given, use_given))


_scan_batch = jax.jit(jax.vmap(_scan, (0, 0, 0, 0, None, None, None, None)),
                      static_argnames=("opts",))


def _stretch(points, order, spec, params):
    """The field's term of every chord between consecutive seen slots against the arc the
    chain says it spans (the walk's selection terms take each step at its likeliest skip,
    so a chain shifted by a slot at a hidden marker would cost them nothing)."""
    n = order.shape[0]
    seen = order >= 0
    idx = jnp.arange(n)
    after = jax.lax.cummin(jnp.where(seen, idx, n)[::-1])[::-1]
    nxt = jnp.concatenate([after[1:], jnp.full((1,), n, after.dtype)])
    pair = seen & (nxt < n)
    pts = jnp.where(jnp.isfinite(points), points, 0.0)
    x = pts[jnp.clip(order, 0)]
    nx = jnp.clip(nxt, 0, n - 1)
    arcl = spec.arclengths.astype(pts.dtype)
    arc = jnp.where(pair, arcl[nx] - arcl, 1.0)
    r = jnp.linalg.norm(x[nx] - x, axis=-1) / arc
    k = jnp.where(pair, nx - idx, 1)
    term = (F.free_angle_log_likelihood(r, params, k)
            - F.free_angle_log_likelihood(jnp.zeros((), pts.dtype), params, k))
    return jnp.sum(jnp.where(pair, term, 0.0))


def chain_log_likelihood(points, order, spec: DLOSpec, params: F.FieldParams, anchor=None):
    """Log-likelihood of a given chain under the labeling's walk, one frame, nats.

    The sum over the chain's steps of the log-probability that the walk picks the chain's
    next detection among all (the selection terms of :func:`dlojax.learn.frame_loss_terms`),
    less the occlusion penalty per hidden slot and the outlier penalty per detection left
    out, with the field's term of each chord longer than the arc the chain gives it, and,
    with an ``anchor`` (3,), the field's term of the first seen marker's distance
    from it over its arc. Comparable between chains of one frame (the tracker's keyframe
    choice), not between frames.
    """
    sel, _, _, _ = frame_loss_terms(points, order, spec, params)
    valid = jnp.all(jnp.isfinite(points), -1)
    used = jnp.any(order[:, None] == jnp.arange(points.shape[0])[None, :], 0)
    # the walk's terms judge the steps a chain takes; what it leaves out is charged as in
    # the labeling's score (a chain of fewer steps is not the likelier for it)
    score = (-jnp.sum(sel) - F.occlusion_penalty(params) * jnp.sum(order < 0)
             - F.outlier_penalty(params) * jnp.sum(valid & ~used)
             + _stretch(points, order, spec, params))
    if anchor is not None:
        seen = order >= 0
        k = jnp.argmax(seen)
        pts = jnp.where(jnp.isfinite(points), points, 0.0)
        d = jnp.linalg.norm(pts[jnp.clip(order[k], 0)] - anchor)
        # within its arc and a spacing of it (an anchor is where slot 0 is held, give or
        # take: a clamp's track, a point the user measured)
        r = d / (spec.arclengths.astype(pts.dtype)[k] + spec.mean_spacing)
        score = score + jnp.where(jnp.any(seen), F.free_angle_log_likelihood(r, params)
                                  - F.free_angle_log_likelihood(jnp.zeros(()), params), 0.0)
    return score


_chain_scores = jax.jit(jax.vmap(chain_log_likelihood, (0, 0, None, None, 0)))
_chain_scores_free = jax.jit(jax.vmap(chain_log_likelihood, (0, 0, None, None)))


FRESH_BATCH = 128
"""Most frames labelled afresh (or scored) in one call."""

FRESH_MIN = 16
"""Fewest: a call's frames are padded to a power of two from this to
:data:`FRESH_BATCH`, so that passes with few or many new frames share a few compiled
programs and a pass with a handful of new frames does not label a full batch."""


def _pieces(idx):
    """``idx`` in pieces of :data:`FRESH_BATCH`, each padded with its final index to a
    power of two (at least :data:`FRESH_MIN`)."""
    for lo in range(0, idx.size, FRESH_BATCH):
        part = idx[lo:lo + FRESH_BATCH]
        size = max(FRESH_MIN, 1 << int(part.size - 1).bit_length())
        yield part, np.concatenate([part, np.full(size - part.size, part[-1])])


def _as_recordings(points, anchor):
    pts = np.asarray(points)
    if not np.issubdtype(pts.dtype, np.floating):
        pts = pts.astype(np.float32)
    if pts.dtype == np.float64 and not jax.config.jax_enable_x64:
        pts = pts.astype(np.float32)
    if pts.ndim not in (3, 4) or pts.shape[-1] != 3:
        raise ValueError(f"points must have shape (T, M, 3) or (R, T, M, 3), got {pts.shape}")
    single = pts.ndim == 3
    if single:
        pts = pts[None]
    r, t = pts.shape[:2]
    if t < 1 or pts.shape[2] < 1:
        raise ValueError(f"points need at least one frame and one row, got {pts.shape}")
    if anchor is None:
        return pts, None, single
    a = np.asarray(anchor, pts.dtype)
    if a.shape == (3,):
        a = np.broadcast_to(a, (r, t, 3))
    elif a.shape == (t, 3) and single:
        a = a[None]
    elif a.shape != (r, t, 3):
        raise ValueError(f"anchor must have shape (3,), (T, 3) for one recording, or "
                         f"(R, T, 3), got {a.shape} for points {np.shape(points)}")
    if not np.all(np.isfinite(a)):
        raise ValueError("anchor has non-finite values")
    return pts, np.ascontiguousarray(a), single


def _fresh(pts, anc, idx, spec, params, opts, cache):
    """Fresh labelings of the flat frames ``idx`` not yet in ``cache`` (dict by index)."""
    todo = np.array([i for i in idx if i not in cache], dtype=np.int64)
    flat = pts.reshape((-1,) + pts.shape[2:])
    for part, sel in _pieces(todo):
        a = None if anc is None else anc.reshape(-1, 3)[sel]
        lab = L.label(flat[sel], spec, params, anchor=a, options=opts.labeling)
        lab = jax.tree_util.tree_map(np.asarray, lab)
        for j, i in enumerate(part):
            cache[int(i)] = jax.tree_util.tree_map(lambda x: x[j], lab)


def _scores(pts, anc, idx, orders, spec, params, known=None):
    """chain_log_likelihood of ``orders`` (k, N) at flat frames ``idx`` (k,). ``known``: a
    dict by (frame, order) of scores computed before, read and filled (a window's passes
    ask again for the chains they asked for)."""
    known = {} if known is None else known
    keys = [(int(i), o.tobytes()) for i, o in zip(idx, np.asarray(orders, np.int32))]
    todo = np.array([j for j, k in enumerate(keys) if k not in known], np.int64)
    flat = pts.reshape((-1,) + pts.shape[2:])
    for part, sel in _pieces(todo):  # positions in ``idx``, padded as fresh batches are
        frames = np.asarray(idx)[sel]
        o = jnp.asarray(np.asarray(orders)[sel])
        if anc is None:
            got = _chain_scores_free(jnp.asarray(flat[frames]), o, spec, params)
        else:
            got = _chain_scores(jnp.asarray(flat[frames]), o, spec, params,
                                jnp.asarray(anc.reshape(-1, 3)[frames]))
        for j, v in zip(part, np.asarray(got)[:len(part)]):
            known[keys[j]] = float(v)
    return np.array([known[k] for k in keys])


def _aligned(points, orders, reference):
    """Each order (k, N) read from its other end where that puts its seen slots nearer
    the reference positions (k, N, 3): without an anchor a chain has no preferred end, and
    a fresh labeling must keep the tracked slots' identities."""
    def cost(o):
        x = np.take_along_axis(points, np.clip(o, 0, None)[..., None], 1)
        d = np.linalg.norm(x - reference, axis=-1)
        seen = o >= 0
        return np.where(seen, d, 0.0).sum(-1) / np.maximum(seen.sum(-1), 1)

    rev = orders[:, ::-1]
    return np.where((cost(rev) < cost(orders))[:, None], rev, orders)


def track(points, spec: DLOSpec, params: F.FieldParams | None = None, anchor=None, *,
          options: TrackOptions = TrackOptions(), track_params: A.TrackParams | None = None,
          state: TrackState | None = None) -> Track:
    """Label a recording by tracking its markers from frame to frame (see the module).

    Args:
        points: (T, M, 3) one recording or (R, T, M, 3) many, metres, NaN rows empty.
        spec: the cable's :class:`dlojax.spec.DLOSpec`.
        params: :class:`dlojax.field.FieldParams` (default ``default_params(spec)``).
        anchor: None, (3,), (T, 3) for one recording (a moving clamp) or (R, T, 3):
            where slot 0 sits, metres.
        options: a :class:`TrackOptions`.
        track_params: :class:`dlojax.association.TrackParams` of the motion model.
        state: a :class:`TrackState` (leading R axis for many recordings) to continue
            from: the ``state`` of the previous chunk's result. Default: the first frame
            is labelled afresh.

    Returns:
        :class:`Track`; its labeling has leading axes (T,) or (R, T) like ``points``.

    The recording is tracked :attr:`TrackOptions.window` frames at a time, the state
    carried from window to window: a call on a recording, and calls on its pieces cut at
    multiples of the window with the state passed on, give the same labels.
    """
    if not isinstance(spec, DLOSpec):
        raise ValueError(f"spec must be a DLOSpec, got {type(spec).__name__}")
    if not isinstance(options, TrackOptions):
        raise ValueError(f"options must be a TrackOptions, got {type(options).__name__}")
    if (options.n_candidates < 1 or options.refresh < 0 or options.max_passes < 1
            or options.window < 1):
        raise ValueError(f"bad options {options}")
    if not isinstance(options.labeling, L.LabelOptions):
        raise ValueError("options.labeling must be a dlojax.labeling.LabelOptions, got "
                         f"{type(options.labeling).__name__}")
    pts, anc, single = _as_recordings(points, anchor)
    params = F.default_params(spec) if params is None else params
    tparams = A.default_track_params() if track_params is None else track_params
    r, t = pts.shape[:2]
    if state is None:
        state = jax.vmap(lambda _: initial_state(spec.n_markers, pts.dtype))(jnp.arange(r))
    elif single:
        state = jax.tree_util.tree_map(lambda x: jnp.asarray(x)[None], state)
    parts = []
    for w0 in range(0, t, options.window):
        w1 = min(w0 + options.window, t)
        part = _track_window(pts[:, w0:w1], None if anc is None else anc[:, w0:w1], state,
                             spec, params, tparams, options)
        state = part.state
        parts.append(part)
    res = _joined(parts)
    if single:
        res = res._replace(labeling=jax.tree_util.tree_map(lambda x: x[0], res.labeling),
                           fresh=res.fresh[0], positions=res.positions[0],
                           state=jax.tree_util.tree_map(lambda x: x[0], res.state))
    return res


def _joined(parts):
    """One :class:`Track` of windows tracked one after the other (leading axes R, T)."""
    if len(parts) == 1:
        return parts[0]
    cat = lambda *xs: jnp.concatenate(xs, axis=1)  # noqa: E731
    return Track(jax.tree_util.tree_map(cat, *[p.labeling for p in parts]),
                 cat(*[p.fresh for p in parts]), cat(*[p.positions for p in parts]),
                 parts[-1].state, sum(p.passes for p in parts))


def _track_window(pts, anc, state, spec, params, tparams, options) -> Track:
    """:func:`track` of one window: points (R, W, M, 3), anchor (R, W, 3) or None, state
    with a leading R axis."""
    r, t, m = pts.shape[:3]
    n = spec.n_markers
    has_anchor = anc is not None
    start = np.asarray(state.frame).reshape(r)
    valid0 = np.asarray(state.valid).reshape(r)
    frame_no = start[:, None] + np.arange(t)[None, :]
    key = np.zeros((r, t), bool) if options.refresh == 0 else frame_no % options.refresh == 0
    given = np.full((r, t, n), -1, np.int32)
    use = np.zeros((r, t), bool)
    cache: dict[int, Labeling] = {}
    known: dict = {}  # chain scores by (frame, order)
    # a recording without a state starts from a fresh labeling of its first frame
    first = np.flatnonzero(~valid0) * t
    _fresh(pts, anc, first, spec, params, options, cache)
    for i in first:
        if cache[int(i)].labelled:
            use.flat[i] = True
            given.reshape(-1, n)[i] = cache[int(i)].order
    jpts = jnp.asarray(pts)
    passes = 0
    # how far into each recording frames are decided: up to a window past the first
    # failed check not yet decided (what follows an undecided failure tracks from a state
    # that may be wrong, and labelling it afresh would be wasted), the window doubling
    # every pass so that the passes stay few on long recordings
    frontier = np.zeros(r, np.int64)
    while True:
        passes += 1
        end, out = _scan_batch(state, jpts, jnp.asarray(given), jnp.asarray(use), spec, params,
                               tparams, options)
        if passes >= options.max_passes:
            break
        # every frame in question is decided again from this scan's tracked chains (a
        # decision changes the frames after it, and an earlier decision may no longer
        # hold): the frames whose tracked chain failed its check, keyframes, and frames
        # where a slot was seen again or lost
        own = np.asarray(out.own)
        passed = np.asarray(out.passed)
        had = np.asarray(out.had_state)
        asked = ~passed | key | np.asarray(out.review)
        if passes + 1 >= options.max_passes:
            frontier[:] = t
        else:
            failed = ~passed & (np.arange(t)[None, :] >= frontier[:, None])
            first = np.where(failed.any(1), failed.argmax(1), t)
            frontier = np.minimum(np.maximum(frontier, first + FRONTIER * 2 ** (passes - 1)), t)
        asked &= np.arange(t)[None, :] < frontier[:, None]
        idx = np.flatnonzero(asked)
        _fresh(pts, anc, idx, spec, params, options, cache)
        new_use = np.zeros_like(use)
        new_given = np.full_like(given, -1)
        if idx.size:
            take, fresh_order = _decide(pts, anc, idx, own, passed, had, out, cache, spec,
                                        params, options, has_anchor, known)
            new_use.flat[idx[take]] = True
            new_given.reshape(-1, n)[idx[take]] = fresh_order[take]
        if (np.all(frontier >= t) and np.array_equal(new_use, use)
                and np.array_equal(new_given[use], given[use])):
            break
        use, given = new_use, new_given
    order = np.asarray(out.order)
    return _assemble(pts, order, out, use, cache, end, passes, m, has_anchor)


FRONTIER = 16
"""Frames past a recording's first undecided failed check that the first pass decides
(doubled every pass)."""


def _decide(pts, anc, idx, own, passed, had, out, cache, spec, params, opts, has_anchor,
            known):
    """Which of the flat frames ``idx`` take their fresh chain instead of the tracked one:
    with no state to track from, a labelled fresh chain; where the tracked chain failed
    its check, a likelier one; elsewhere a fresh chain ``ok`` and likelier by ``margin``.
    Returns ``(take (k,), fresh orders (k, N))``."""
    n, m = own.shape[-1], pts.shape[2]
    fresh_order = np.stack([cache[int(i)].order for i in idx])
    f_ok = np.array([bool(cache[int(i)].ok) for i in idx])
    f_lab = np.array([bool(cache[int(i)].labelled) for i in idx])
    tr_order = own.reshape(-1, n)[idx]
    if not has_anchor:
        flat = np.where(np.isfinite(pts), pts, np.nan).reshape(-1, m, 3)[idx]
        fresh_order = _aligned(flat, fresh_order, np.asarray(out.position).reshape(-1, n, 3)[idx])
    differs = np.any(fresh_order != tr_order, -1)
    s_f = _scores(pts, anc, idx, fresh_order, spec, params, known)
    s_t = _scores(pts, anc, idx, tr_order, spec, params, known)
    had_i, passed_i = had.flat[idx], passed.flat[idx]
    take = differs & np.where(~had_i, f_lab, np.where(
        ~passed_i, f_lab & (s_f > s_t), f_ok & (s_f > s_t + opts.margin)))
    return take, fresh_order


def _assemble(pts, order, out, use, cache, end, passes, m, has_anchor):
    score = np.asarray(out.score).copy()
    conf = np.asarray(out.confidence).copy()
    passed = np.asarray(out.passed)
    had = np.asarray(out.had_state)
    ok = passed & had & ~use
    status = np.where(ok, FrameStatus.OK, np.where(had, FrameStatus.IN_DOUBT,
                                                   FrameStatus.NO_CHAIN)).astype(np.int32)
    for i in np.flatnonzero(use):
        f = cache[int(i)]
        score.flat[i], conf.flat[i] = f.score, f.confidence
        ok.flat[i], status.flat[i] = f.ok, f.status
    # a tracked chain in doubt that the fresh labeling, ok, found as well
    for i, f in cache.items():
        if not use.flat[i] and f.ok and not ok.flat[i] and np.array_equal(
                f.order, order.reshape(-1, order.shape[-1])[i]):
            ok.flat[i], status.flat[i] = True, FrameStatus.OK
    # as label flags them: a row neither all finite nor all NaN makes the frame
    # non-finite, and a frame flagged too few or non-finite names no detection
    finite = np.all(np.isfinite(pts), -1)
    bad = np.any(~finite & ~np.all(np.isnan(pts), -1), -1)
    few = np.sum(finite, -1) < (1 if has_anchor else 2)
    status = np.where(few & ~use, FrameStatus.TOO_FEW, status)
    status = np.where(bad, FrameStatus.NON_FINITE, status).astype(np.int32)
    ok = ok & ~few & ~bad
    flagged = (status == FrameStatus.TOO_FEW) | (status == FrameStatus.NON_FINITE)
    order = np.where(flagged[..., None], -1, order).astype(np.int32)
    # A detection is one marker: where a chain in doubt still gives a row two slots (the
    # association resolves a bounded number of clashes), the first slot keeps it, as the
    # labels read it, and the others are hidden; the frame stays not ok.
    n = order.shape[-1]
    earlier = np.tril(np.ones((n, n), bool), -1)  # [j, i]: slot i comes before slot j
    twice = np.any((order[..., :, None] == order[..., None, :]) & earlier, -1) & (order >= 0)
    order = np.where(twice, -1, order).astype(np.int32)
    clashed = np.any(twice, -1)
    status = np.where(clashed & ok, FrameStatus.IN_DOUBT, status).astype(np.int32)
    ok = ok & ~clashed
    labels = np.asarray(labels_from_order(order, m))
    lab = Labeling(jnp.asarray(order), jnp.asarray(labels), jnp.asarray(score),
                   jnp.asarray(ok), jnp.asarray(status), jnp.asarray(conf))
    return Track(lab, jnp.asarray(use), out.position, end, passes)


def track_log_likelihood(points, order, spec: DLOSpec, params: F.FieldParams,
                         track_params: A.TrackParams | None = None, *, n_candidates=None,
                         gate: float = 2.0):
    """Log-likelihood of a recording's known association, frame after frame (the
    association's soft form: differentiable in ``params`` and ``track_params``).

    Each frame's prediction comes from the given chain of the frames before it (teacher
    forcing); the term of frame t is the log-posterior of its given chain in the lattice
    over all M detections (``n_candidates`` None) or the nearest C. The first frame has no
    prediction and adds nothing.

    Args:
        points: (T, M, 3) metres; order: int (T, N), the row of each slot, -1 hidden.

    Returns:
        Scalar, nats (a sum over frames 1 .. T-1).
    """
    tparams = A.default_track_params() if track_params is None else track_params
    points, order = jnp.asarray(points), jnp.asarray(order)
    m = points.shape[1]
    c = m if n_candidates is None else int(n_candidates)
    arcl = spec.arclengths.astype(points.dtype)

    def step(st, f):
        pts_raw, o = f
        pts, valid, _ = L.sanitize(pts_raw)
        pred = st.position + st.velocity
        spacing = spec.mean_spacing.astype(pts.dtype)
        core = A.motion_core(st.spread, st.hidden_for, tparams)
        lat = A.lattice(pts, valid, pred, core, spec.gaps.astype(pts.dtype), spacing, params,
                        tparams, c, gate)
        hit = lat.rows == o[:, None]
        states = jnp.where(o >= 0, jnp.argmax(hit & (lat.rows >= 0), 1), lat.rows.shape[1] - 1)
        term = A.path_score(lat, states) - A.log_partition(lat)
        new = _update(st, pts, o, arcl, TrackOptions().velocity_gain, spacing, core)
        return new, jnp.where(st.valid, term, 0.0)

    st0 = initial_state(spec.n_markers, points.dtype)
    _, terms = jax.lax.scan(step, st0, (points, order))
    return jnp.sum(terms)
