"""C2 cubic splines through markers in known arc length, batched, with hidden knots.

The cable is parametrised by the arc length ``s`` at which each marker sits
(``spec.arclengths``), not by the chord length between detections: the spacing is known,
and a spline in true arc length has ``|dy/ds| ~ 1``, so its own length is a check on the
fit.

Hidden markers are not knots. A frame's observed knots are packed to the front of
fixed-size arrays (stable order, so they stay sorted) and the slots past ``count`` are
padding whose rows of the linear system are the identity: one shape for every frame, no
Python branching on the mask. The spline is evaluated over the whole parameter range
``[s_0, s_{N-1}]``. Past the first or last *observed* knot (a hidden end) there is no data,
only a prior, and two are offered (``extrapolate=``), both at unit speed so that the
extrapolated piece has arc length equal to its parameter length: ``"line"`` (the default
here), straight along the end tangent, the least-bending guess; ``"arc"``, the circle
through the three outermost observed knots, the piecewise-constant-curvature guess of the
paper's model. On simulated smooth random and hanging cables the arc was measured closer
to the truth, so :func:`dlojax.reconstruction.reconstruct` uses it.

Boundary conditions: ``"natural"`` (zero second derivative at both end knots, the default:
a free cable end carries no moment) or ``"clamped"`` (given first derivatives ``d0``, ``d1``
at the first and last observed knot). A natural spline reproduces a straight line
exactly; a clamped one reproduces any cubic polynomial in ``s`` exactly.

The system for the knots' second derivatives is tridiagonal and strictly diagonally
dominant, so it is solved without pivoting by the Thomas algorithm (a forward and a
backward ``lax.scan`` over the knots).

Arc lengths are Gauss-Legendre quadratures of the speed ``|dy/ds|`` (a square root of a
quartic on each span); with the default 8 nodes per span they agree with a fine polyline
of the same spline to 1e-7 relative on a circle and a helix turning 0.3-0.6 rad per span
(float64, tests), far below the spline's own O(h^4) interpolation error.

Resampling in arc length inverts the cumulative length by a table (4 sub-intervals per
gap) plus two Newton steps with exact partial quadratures: the samples are even in arc
length to 1e-8 m in float64 and ~1e-6 m in float32 on a 1.4 m curve (tests).

Kernels are written for one frame (``*_frame``); the public functions take a leading
batch axis B and ``vmap`` those.
"""

from __future__ import annotations

from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from dlojax.geometry import safe_div, safe_norm, sinc_arc

__all__ = [
    "Spline",
    "fit",
    "fit_frame",
    "evaluate",
    "evaluate_frame",
    "span_lengths",
    "span_lengths_frame",
    "resample",
    "resample_frame",
    "gauss_legendre",
]


class Spline(NamedTuple):
    """A cubic spline through ``count`` knots (a pytree; one frame or batched with B).

    Attributes:
        knots: float (..., N): knot parameters (arc length, metres), observed knots first
            and increasing; entries past ``count`` are padding, continuing the last knot.
        values: float (..., N, 3): positions at the knots, metres.
        m: float (..., N, 3): second derivatives at the knots, 1/metre.
        count: int32 (...,): number of valid knots.
        start: float (...,): start of the parameter range the spline is used on.
        end: float (...,): end of that range (extrapolated past the last valid knot).
    """

    knots: jax.Array
    values: jax.Array
    m: jax.Array
    count: jax.Array
    start: jax.Array
    end: jax.Array


def gauss_legendre(n: int):
    """Nodes in [-1, 1] and weights of the ``n``-point Gauss-Legendre rule (numpy)."""
    x, w = np.polynomial.legendre.leggauss(int(n))
    return x, w


def _thomas(a, b, c, d):
    """Solve a tridiagonal system: a (N,) sub-, b (N,) main-, c (N,) super-diagonal, d (N, K)."""

    def forward(carry, row):
        cp_prev, dp_prev = carry
        ai, bi, ci, di = row
        denom = bi - ai * cp_prev
        cp = ci / denom
        dp = (di - ai * dp_prev) / denom
        return (cp, dp), (cp, dp)

    init = (jnp.zeros((), b.dtype), jnp.zeros(d.shape[1:], d.dtype))
    _, (cp, dp) = jax.lax.scan(forward, init, (a, b, c, d))

    def backward(x_next, row):
        cpi, dpi = row
        x = dpi - cpi * x_next
        return x, x

    _, x = jax.lax.scan(backward, jnp.zeros(d.shape[1:], d.dtype), (cp, dp), reverse=True)
    return x


def fit_frame(s, y, mask=None, bc: str = "natural", d0=None, d1=None) -> Spline:
    """Fit one frame's spline through its observed knots.

    Args:
        s: float (N,): arc length of each slot, metres, strictly increasing.
        y: float (N, 3): marker positions, metres (values at hidden slots are ignored and
            may be NaN).
        mask: bool (N,): slot observed; ``None`` means all observed.
        bc: ``"natural"`` or ``"clamped"`` (static).
        d0, d1: float (3,): first derivatives at the first and last observed knot
            (``"clamped"`` only; unit tangents for a curve in arc length).

    Returns:
        A :class:`Spline` of one frame. With fewer than two observed knots it is constant
        (one knot) or zero (none); the caller reports such frames by status code.
    """
    if bc not in ("natural", "clamped"):
        raise ValueError(f"bc must be 'natural' or 'clamped', got {bc!r}")
    if bc == "clamped" and (d0 is None or d1 is None):
        raise ValueError("clamped boundary conditions need d0 and d1")
    s = jnp.asarray(s)
    y = jnp.asarray(y)
    n = s.shape[-1]
    dtype = jnp.result_type(s.dtype, y.dtype, jnp.float32)
    s = s.astype(dtype)
    y = y.astype(dtype)
    if mask is None:
        mask = jnp.ones((n,), bool)
    mask = jnp.asarray(mask, bool)
    count = jnp.sum(mask).astype(jnp.int32)

    # Pack the observed knots to the front, in slot order.
    perm = jnp.argsort(~mask, stable=True)
    idx = jnp.arange(n)
    valid = idx < count
    t_obs = s[perm]
    y_obs = jnp.where(valid[:, None], y[perm], 0.0)
    last = jnp.maximum(count - 1, 0)
    t_last = t_obs[last]
    y_last = y_obs[last]
    # Padding continues past the last knot at the mean gap: positive widths, finite rows.
    h_pad = (s[-1] - s[0]) / (n - 1)
    t = jnp.where(valid, t_obs, t_last + (idx - last).astype(dtype) * h_pad)
    yv = jnp.where(valid[:, None], y_obs, y_last)

    h = jnp.diff(t)  # (N-1,)
    h_prev = jnp.concatenate([h[:1], h])  # h_{j-1} at row j
    h_next = jnp.concatenate([h, h[-1:]])  # h_j at row j
    slope = jnp.diff(yv, axis=0) / h[:, None]  # (N-1, 3)
    slope_prev = jnp.concatenate([slope[:1], slope])
    slope_next = jnp.concatenate([slope, slope[-1:]])

    interior = (idx >= 1) & (idx <= count - 2)
    a = jnp.where(interior, h_prev, 0.0)
    b = jnp.where(interior, 2.0 * (h_prev + h_next), 1.0)
    c = jnp.where(interior, h_next, 0.0)
    d = jnp.where(interior[:, None], 6.0 * (slope_next - slope_prev), 0.0)
    if bc == "clamped":
        d0 = jnp.asarray(d0, dtype)
        d1 = jnp.asarray(d1, dtype)
        two = count >= 2
        first = (idx == 0) & two
        lastrow = (idx == last) & two
        # Row 0: 2 h0 M0 + h0 M1 = 6 (slope0 - d0); row n-1: h M_{n-2} + 2h M_{n-1} = 6 (d1 - slope).
        h_end = h_prev  # at row `last`, h_prev is h_{last-1}
        slope_end = slope_prev
        b = jnp.where(first, 2.0 * h_next, b)
        c = jnp.where(first, h_next, c)
        d = jnp.where(first[:, None], 6.0 * (slope_next - d0), d)
        a = jnp.where(lastrow, h_end, a)
        b = jnp.where(lastrow, 2.0 * h_end, b)
        c = jnp.where(lastrow, 0.0, c)
        d = jnp.where(lastrow[:, None], 6.0 * (d1 - slope_end), d)
    m = _thomas(a, b, c, d)
    m = jnp.where(valid[:, None], m, 0.0)
    return Spline(knots=t, values=yv, m=m, count=count, start=s[0], end=s[-1])


def _end_circle(a, b, c):
    """Curvature vector (3,) at c and unit tangent (3,) leaving c, of the circle a-b-c.

    ``kappa * (centre - c) / |centre - c|``, written so that it goes to zero (not to
    inf / NaN) as the points become collinear.
    """
    ea, eb = a - c, b - c
    axb = jnp.cross(ea, eb)
    mvec = jnp.cross(jnp.sum(ea * ea) * eb - jnp.sum(eb * eb) * ea, axb)
    m2 = jnp.sum(mvec * mvec)
    kv = 2.0 * jnp.sum(axb * axb) * jnp.where(m2 > 0, mvec / jnp.where(m2 > 0, m2, 1.0), 0.0)
    chord = c - b
    khat = kv / jnp.maximum(safe_norm(kv), 1e-12)
    u = chord - jnp.sum(chord * khat) * khat
    u = u / jnp.maximum(safe_norm(u), 1e-12)
    return kv, u


def _arc_point(c, u, kv, d):
    """Points at arc length d (Q,) >= 0 along the circle leaving c with tangent u, curvature kv.

    Returns position, unit tangent and curvature vector (each (Q, 3)).
    """
    kappa = safe_norm(kv, keepdims=True)  # (Q, 1)
    khat = kv / jnp.maximum(kappa, 1e-12)
    phi = kappa[:, 0] * d
    s1 = sinc_arc(phi)
    half = sinc_arc(0.5 * phi)
    pos = c + u * (d * s1)[:, None] + kv * (0.5 * d * d * half * half)[:, None]
    cp, sphi = jnp.cos(phi)[:, None], jnp.sin(phi)[:, None]
    vel = u * cp + khat * sphi
    acc = kappa * (khat * cp - u * sphi)
    return pos, vel, acc


def evaluate_frame(spline: Spline, q, derivs: int = 0, extrapolate: str = "line"):
    """Position (and derivatives) of one frame's spline at parameters ``q``.

    Args:
        spline: a one-frame :class:`Spline`.
        q: float (Q,): arc-length parameters, metres.
        derivs: 0, 1 or 2 (static): how many derivatives to return besides the position.
        extrapolate: past the first/last valid knot, ``"line"`` (straight along the end
            tangent, unit speed) or ``"arc"`` (the circle through the three outermost
            valid knots, the constant-curvature guess; a line with fewer than three).

    Returns:
        ``y`` (Q, 3) if ``derivs == 0``, else the tuple ``(y, dy/ds, d2y/ds2)`` up to
        ``derivs``. Past the first/last valid knot: a straight unit-speed continuation.
    """
    t, yv, count = spline.knots, spline.values, spline.count
    q = jnp.asarray(q, t.dtype)
    last = jnp.maximum(count - 1, 0)

    t_first, t_lastk = t[0], t[last]
    ends = jnp.stack([t_first, t_lastk])
    _, v_ends, _ = _cubic_at(spline, ends)
    u_ends = v_ends / jnp.maximum(safe_norm(v_ends, keepdims=True), 1e-12)
    before = q < t_first
    after = q > t_lastk
    qc = jnp.clip(q, t_first, t_lastk)
    pos, vel, acc = _cubic_at(spline, qc)
    outside = (before | after)[:, None]
    if extrapolate == "arc":
        # Circle through the three outermost valid knots at each end (needs three).
        i_end = jnp.stack([jnp.array([2, 1, 0]), jnp.stack([last - 2, last - 1, last])])
        i_end = jnp.clip(i_end, 0, None)
        tri = yv[i_end]  # (2, 3, 3): [end][A, B, C], C the end knot
        kv, u_arc = jax.vmap(_end_circle)(tri[:, 0], tri[:, 1], tri[:, 2])
        three = count >= 3
        kv = jnp.where(three, kv, 0.0)
        u_arc = jnp.where(three, u_arc, u_ends * jnp.array([[-1.0], [1.0]]))
        # Forward direction of travel away from each end: -tangent at the start.
        side = jnp.where(before, 0, 1)
        dist = jnp.where(before, t_first - q, q - t_lastk)
        c = jnp.where(before[:, None], yv[0], yv[last])
        pe, ve, ae = _arc_point(c, u_arc[side], kv[side], dist)
        # Back to the parameter direction: at the start we travel against s.
        sign = jnp.where(before, -1.0, 1.0)[:, None]
        pos = jnp.where(outside, pe, pos)
        vel = jnp.where(outside, sign * ve, vel)
        acc = jnp.where(outside, ae, acc)
    else:
        ext = jnp.where(before, q - t_first, jnp.where(after, q - t_lastk, 0.0))[:, None]
        u = jnp.where(before[:, None], u_ends[0], u_ends[1])
        pos = pos + jnp.where(outside, ext * u, 0.0)
        vel = jnp.where(outside, u, vel)
        acc = jnp.where(outside, 0.0, acc)
    # One knot: a constant; no knots: zeros (the caller flags the frame).
    few = count < 2
    pos = jnp.where(few, yv[0], pos)
    vel = jnp.where(few, 0.0, vel)
    acc = jnp.where(few, 0.0, acc)
    if derivs == 0:
        return pos
    return (pos, vel, acc)[: derivs + 1]


def _cubic_at(spline: Spline, x):
    """The cubic pieces at parameters x inside the valid knot range (no extrapolation)."""
    t, yv, m, count = spline.knots, spline.values, spline.m, spline.count
    n = t.shape[-1]
    n_span = jnp.maximum(count - 1, 1)
    inner = (jnp.arange(1, n) < count - 1)[None, :] & (t[None, 1:] <= x[:, None])
    j = jnp.clip(jnp.sum(inner, axis=-1), 0, n_span - 1)
    t0, t1 = t[j], t[j + 1]
    y0, y1 = yv[j], yv[j + 1]
    m0, m1 = m[j], m[j + 1]
    hh = (t1 - t0)[:, None]
    a = t1[:, None] - x[:, None]
    b = x[:, None] - t0[:, None]
    pos = (m0 * a**3 + m1 * b**3) / (6.0 * hh) + (y0 / hh - m0 * hh / 6.0) * a + (
        y1 / hh - m1 * hh / 6.0
    ) * b
    vel = (-m0 * a**2 + m1 * b**2) / (2.0 * hh) + (y1 - y0) / hh - (m1 - m0) * hh / 6.0
    acc = (m0 * a + m1 * b) / hh
    return pos, vel, acc


def span_lengths_frame(spline: Spline, breaks, nodes: int = 8, extrapolate: str = "line"):
    """Arc length of the spline between consecutive ``breaks``, one frame.

    Args:
        spline: a one-frame :class:`Spline`.
        breaks: float (K+1,): increasing parameters (e.g. ``spec.arclengths``), metres.
        nodes: Gauss-Legendre nodes per piece (static).

    Returns:
        float (K,): arc lengths, metres.
    """
    breaks = jnp.asarray(breaks, spline.knots.dtype)
    x, w = gauss_legendre(nodes)
    lo, hi = breaks[:-1], breaks[1:]
    half = 0.5 * (hi - lo)
    q = (0.5 * (hi + lo))[:, None] + half[:, None] * jnp.asarray(x, breaks.dtype)[None, :]
    _, vel = evaluate_frame(spline, q.reshape(-1), derivs=1, extrapolate=extrapolate)
    speed = safe_norm(vel).reshape(q.shape)
    return half * jnp.sum(speed * jnp.asarray(w, breaks.dtype), axis=-1)


def resample_frame(spline: Spline, samples: int = 128, sub: int = 4, nodes: int = 4,
                   newton: int = 2, extrapolate: str = "line"):
    """``samples`` points evenly spaced in true arc length over ``[start, end]``, one frame.

    Method: a table of cumulative arc length at ``sub`` sub-intervals per knot gap
    (Gauss-Legendre, ``nodes`` points each), inverted by linear interpolation, then
    ``newton`` Newton steps on ``A(q) = target`` with the exact partial quadrature.
    On 1 m cables the arc-length positions of the samples are within about 1e-6 m
    (float32) of even spacing.

    Args:
        spline: a one-frame :class:`Spline`.
        samples: S (static), at least 2.

    Returns:
        ``(points (S, 3), params (S,), total_length ())``: positions in metres, their
        arc-length parameters, and the spline's arc length from ``start`` to ``end``.
    """
    if samples < 2:
        raise ValueError(f"samples must be at least 2, got {samples}")
    dtype = spline.knots.dtype
    n = spline.knots.shape[-1]
    grid = jnp.linspace(0.0, 1.0, (n - 1) * sub + 1, dtype=dtype)
    tau = spline.start + (spline.end - spline.start) * grid  # (T,)
    pieces = span_lengths_frame(spline, tau, nodes=nodes, extrapolate=extrapolate)
    cum = jnp.concatenate([jnp.zeros((1,), dtype), jnp.cumsum(pieces)])
    total = cum[-1]
    target = total * jnp.linspace(0.0, 1.0, samples, dtype=dtype)
    k = jnp.clip(jnp.sum(cum[None, 1:-1] <= target[:, None], axis=-1), 0, tau.shape[0] - 2)
    frac = safe_div(target - cum[k], cum[k + 1] - cum[k])
    q = tau[k] + frac * (tau[k + 1] - tau[k])
    x, w = gauss_legendre(nodes)
    x = jnp.asarray(x, dtype)
    w = jnp.asarray(w, dtype)

    def partial(qq):
        # Arc length from tau[k] to qq.
        half = 0.5 * (qq - tau[k])
        nodes_q = (0.5 * (qq + tau[k]))[:, None] + half[:, None] * x[None, :]
        _, v = evaluate_frame(spline, nodes_q.reshape(-1), derivs=1, extrapolate=extrapolate)
        sp = safe_norm(v).reshape(nodes_q.shape)
        return cum[k] + half * jnp.sum(sp * w, axis=-1)

    for _ in range(newton):
        _, v = evaluate_frame(spline, q, derivs=1, extrapolate=extrapolate)
        speed = safe_norm(v)
        q = q - safe_div(partial(q) - target, speed)
        q = jnp.clip(q, tau[k], tau[k + 1])
    # The ends are exact by construction.
    q = q.at[0].set(spline.start).at[-1].set(spline.end)
    return evaluate_frame(spline, q, extrapolate=extrapolate), q, total


@partial(jax.jit, static_argnames=("bc",))
def fit(s, y, mask=None, bc: str = "natural", d0=None, d1=None) -> Spline:
    """Batched :func:`fit_frame`: ``s`` (N,) or (B, N), ``y`` (B, N, 3), ``mask`` (B, N).

    ``d0``, ``d1`` (B, 3) for ``bc="clamped"``. Returns a batched :class:`Spline`.
    """
    y = jnp.asarray(y)
    if y.ndim != 3 or y.shape[-1] != 3:
        raise ValueError(f"y must have shape (B, N, 3), got {y.shape}")
    bsz, n = y.shape[:2]
    s = jnp.broadcast_to(jnp.asarray(s), (bsz, n))
    if mask is None:
        mask = jnp.ones((bsz, n), bool)
    mask = jnp.broadcast_to(jnp.asarray(mask, bool), (bsz, n))
    if bc == "clamped":
        if d0 is None or d1 is None:
            raise ValueError("clamped boundary conditions need d0 and d1")
        d0 = jnp.broadcast_to(jnp.asarray(d0), (bsz, 3))
        d1 = jnp.broadcast_to(jnp.asarray(d1), (bsz, 3))
        return jax.vmap(lambda a, b_, c, e, f: fit_frame(a, b_, c, bc, e, f))(s, y, mask, d0, d1)
    return jax.vmap(lambda a, b_, c: fit_frame(a, b_, c, bc))(s, y, mask)


@partial(jax.jit, static_argnames=("derivs", "extrapolate"))
def evaluate(spline: Spline, q, derivs: int = 0, extrapolate: str = "line"):
    """Batched :func:`evaluate_frame`; ``q`` (Q,) shared or (B, Q)."""
    bsz = spline.knots.shape[0]
    q = jnp.broadcast_to(jnp.asarray(q), (bsz,) + jnp.shape(q)[-1:])
    return jax.vmap(lambda sp, qq: evaluate_frame(sp, qq, derivs, extrapolate))(spline, q)


@partial(jax.jit, static_argnames=("nodes", "extrapolate"))
def span_lengths(spline: Spline, breaks, nodes: int = 8, extrapolate: str = "line"):
    """Batched :func:`span_lengths_frame`; ``breaks`` (K+1,) shared or (B, K+1). -> (B, K)."""
    bsz = spline.knots.shape[0]
    breaks = jnp.broadcast_to(jnp.asarray(breaks), (bsz,) + jnp.shape(breaks)[-1:])
    return jax.vmap(lambda sp, b_: span_lengths_frame(sp, b_, nodes, extrapolate))(spline, breaks)


@partial(jax.jit, static_argnames=("samples", "sub", "nodes", "newton", "extrapolate"))
def resample(spline: Spline, samples: int = 128, sub: int = 4, nodes: int = 4, newton: int = 2,
             extrapolate: str = "line"):
    """Batched :func:`resample_frame` -> ``(points (B,S,3), params (B,S), total (B,))``."""
    return jax.vmap(lambda sp: resample_frame(sp, samples, sub, nodes, newton, extrapolate))(
        spline)
