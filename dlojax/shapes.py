"""Centerlines of exact arc length: analytic and random cable shapes, markers, rigid motions.

Every generator returns ``curve`` float (B, P, 3), metres: P points evenly spaced in arc
length along a centerline of total arc length ``length``, point 0 at the fixed/anchored end.
Each curve is built by integrating a unit tangent along arc length, segment by segment:
point ``i+1 = point i + ds * t_i`` with ``|t_i| = 1`` and ``ds = length / (P - 1)``. The
polyline is the curve; its arc length is ``length`` by construction (to rounding), and
the points are evenly spaced in arc length exactly. For the analytic shapes the tangent
of a segment is the exact tangent at the segment's mid arc length, so curvature and
torsion match the analytic values to O(ds^2).

Random generators take a ``jax.random`` key and a static ``batch``; parameter ranges are
``(low, high)`` tuples sampled uniformly per curve. All functions are jittable with the
shape-fixing arguments (``batch``, ``n_points``) static.
"""

from __future__ import annotations

from functools import partial

import jax
import jax.numpy as jnp

from dlojax.geometry import safe_norm, safe_normalize

__all__ = [
    "integrate_tangents",
    "line",
    "arc",
    "helix",
    "smooth",
    "hanging",
    "loops",
    "crossing_loops",
    "ride_over",
    "markers_on",
    "arclength",
    "random_rotation",
    "random_rigid",
    "apply_rigid",
    "nonlocal_min_distance",
]

CABLE_DIAMETER = 0.01  # m, the 1 m / r = 5 mm cable of the paper


def _check_points(n_points):
    if not isinstance(n_points, int) or n_points < 2:
        raise ValueError(f"n_points must be an integer >= 2, got {n_points!r}")


def _check_batch(batch):
    if not isinstance(batch, int) or batch < 0:
        raise ValueError(f"batch must be a non-negative integer, got {batch!r}")


def integrate_tangents(tangents, length, origin=None):
    """Polyline from one unit tangent per segment.

    Args:
        tangents: (..., P-1, 3) tangent of each segment (normalised here).
        length: total arc length, metres; scalar or (...,).
        origin: (..., 3) position of point 0, metres (default the origin).

    Returns:
        (..., P, 3) points evenly spaced by ``length / (P-1)`` in arc length.
    """
    tangents = safe_normalize(jnp.asarray(tangents))
    n_seg = tangents.shape[-2]
    ds = jnp.asarray(length, tangents.dtype)[..., None, None] / n_seg
    steps = jnp.cumsum(tangents * ds, axis=-2)
    zero = jnp.zeros(tangents.shape[:-2] + (1, 3), tangents.dtype)
    pts = jnp.concatenate([zero, steps], axis=-2)
    if origin is not None:
        pts = pts + jnp.asarray(origin, tangents.dtype)[..., None, :]
    return pts


def _mid_s(length, n_points):
    """Mid arc length of each segment, (..., P-1)."""
    length = jnp.asarray(length, float)
    u = (jnp.arange(n_points - 1) + 0.5) / (n_points - 1)
    return length[..., None] * u


@partial(jax.jit, static_argnames=("n", "n_points"))
def line(n=1, length=1.0, n_points=257):
    """Straight cables along +x from the origin, (n, P, 3)."""
    _check_points(n_points)
    t = jnp.zeros((n, n_points - 1, 3)).at[..., 0].set(1.0)
    return integrate_tangents(t, jnp.full((n,), length, float))


@partial(jax.jit, static_argnames=("n_points",))
def arc(curvature, length=1.0, n_points=257):
    """Planar circular arcs in the xy plane, starting at the origin along +x, turning to +y.

    Args:
        curvature: scalar or (B,), 1/m (0 gives a line; negative turns to -y).

    Returns:
        (B, P, 3), B = 1 for a scalar curvature.
    """
    _check_points(n_points)
    k = jnp.atleast_1d(jnp.asarray(curvature, float))
    length = jnp.broadcast_to(jnp.asarray(length, float), k.shape)
    phi = k[:, None] * _mid_s(length, n_points)
    t = jnp.stack([jnp.cos(phi), jnp.sin(phi), jnp.zeros_like(phi)], axis=-1)
    return integrate_tangents(t, length)


@partial(jax.jit, static_argnames=("n_points",))
def helix(radius, pitch, length=1.0, n_points=257):
    """Circular helices about the z axis, starting at the origin.

    Args:
        radius: scalar or (B,), metres (> 0).
        pitch: scalar or (B,), rise per turn, metres (may be 0 or negative).

    The curvature is ``r / (r^2 + h^2)`` and the torsion ``h / (r^2 + h^2)``,
    ``h = pitch / (2 pi)``.

    Returns:
        (B, P, 3).
    """
    _check_points(n_points)
    r, p = jnp.broadcast_arrays(jnp.atleast_1d(jnp.asarray(radius, float)),
                                jnp.atleast_1d(jnp.asarray(pitch, float)))
    length = jnp.broadcast_to(jnp.asarray(length, float), r.shape)
    h = p / (2 * jnp.pi)
    c = jnp.sqrt(r * r + h * h)
    a = _mid_s(length, n_points) / c[:, None]
    t = jnp.stack(
        [-(r / c)[:, None] * jnp.sin(a), (r / c)[:, None] * jnp.cos(a),
         jnp.broadcast_to((h / c)[:, None], a.shape)], axis=-1)
    return integrate_tangents(t, length)


# ---------------------------------------------------------------------------------------
# Random rotations and rigid motions


def _quat_to_matrix(q):
    q = safe_normalize(q)
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    return jnp.stack([
        jnp.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
        jnp.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
        jnp.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
    ], -2)


@partial(jax.jit, static_argnames=("batch",))
def random_rotation(key, batch):
    """Uniformly distributed rotation matrices (batch, 3, 3) (normalised Gaussian quaternions)."""
    _check_batch(batch)
    return _quat_to_matrix(jax.random.normal(key, (batch, 4)))


@partial(jax.jit, static_argnames=("batch",))
def random_rigid(key, batch, translation=0.5):
    """Random rigid motions: uniform rotations and translations uniform in a cube.

    Args:
        translation: half-width of the cube, metres.

    Returns:
        ``(R, t)``: rotations (batch, 3, 3) and translations (batch, 3).
    """
    kr, kt = jax.random.split(key)
    R = random_rotation(kr, batch)
    t = jax.random.uniform(kt, (batch, 3), minval=-translation, maxval=translation)
    return R, t


@jax.jit
def apply_rigid(R, t, x):
    """``R x + t`` on points x (B, ..., 3) with R (B, 3, 3), t (B, 3)."""
    x = jnp.asarray(x)
    extra = x.ndim - 2
    R = jnp.asarray(R).reshape(R.shape[:1] + (1,) * extra + (3, 3))
    t = jnp.asarray(t).reshape(t.shape[:1] + (1,) * extra + (3,))
    return jnp.einsum("...ij,...j->...i", R, x) + t


# ---------------------------------------------------------------------------------------
# Random smooth 3D curves


def _rodrigues(w):
    """Rotation matrix exp([w]_x) for rotation vectors w (..., 3)."""
    th = safe_norm(w)[..., None, None]
    k = safe_normalize(w)
    K = jnp.stack([
        jnp.stack([jnp.zeros_like(k[..., 0]), -k[..., 2], k[..., 1]], -1),
        jnp.stack([k[..., 2], jnp.zeros_like(k[..., 0]), -k[..., 0]], -1),
        jnp.stack([-k[..., 1], k[..., 0], jnp.zeros_like(k[..., 0])], -1),
    ], -2)
    eye = jnp.eye(3, dtype=w.dtype)
    return eye + jnp.sin(th) * K + (1 - jnp.cos(th)) * (K @ K)


def _frame_tangents(omega_ds, R0):
    """Tangents of a curve whose material frame turns by ``omega_ds`` (P-1, 3) per segment.

    ``omega_ds`` is the Darboux vector in the body frame times ds: components 0 and 1 bend
    (curvature), component 2 twists (torsion-like). The frame's third column is the
    tangent; a segment's tangent is taken at its middle (half a step turned).
    """

    def step(R, w):
        t_mid = (R @ _rodrigues(0.5 * w))[:, 2]
        return R @ _rodrigues(w), t_mid

    _, t = jax.lax.scan(step, R0, omega_ds)
    return t


def _random_profile(key, n_modes, s, scale):
    """Smooth random functions of arc-length fraction s (P-1,): a few Fourier modes with
    amplitudes decaying as 1/(1+m), normalised so that max |f| = scale. Returns (C, P-1)
    for scale of shape (C,)."""
    ka, kp = jax.random.split(key)
    m = jnp.arange(n_modes)
    amp = jax.random.normal(ka, (scale.shape[0], n_modes)) / (1.0 + m)
    ph = jax.random.uniform(kp, (scale.shape[0], n_modes), maxval=2 * jnp.pi)
    f = jnp.sum(amp[..., None] * jnp.cos(jnp.pi * m[None, :, None] * s + ph[..., None]), axis=1)
    f = f / jnp.maximum(jnp.max(jnp.abs(f), axis=-1, keepdims=True), 1e-9)
    return f * scale[:, None]


@partial(jax.jit, static_argnames=("batch", "n_points", "n_modes"))
def smooth(key, batch, length=1.0, n_points=257, bend=(0.0, 10.0), twist=(-10.0, 10.0),
           n_modes=5):
    """Random smooth 3D curves: the frame integrates random smooth bending and twist rates.

    Args:
        key: jax random key.
        batch: B, static.
        length: arc length, metres.
        n_points: P, static.
        bend: range of the largest curvature along each curve, 1/m.
        twist: range of the largest twist rate (which sets the torsion), rad/m.
        n_modes: Fourier modes of each profile (more: wigglier), static.

    Returns:
        (B, P, 3): point 0 at the origin, the initial frame uniformly random.
    """
    _check_batch(batch)
    _check_points(n_points)
    kb, kt, k1, k2, k3, kr = jax.random.split(key, 6)
    s = (jnp.arange(n_points - 1) + 0.5) / (n_points - 1)
    kmax = jax.random.uniform(kb, (batch,), minval=bend[0], maxval=bend[1])
    tmax = jax.random.uniform(kt, (batch,), minval=twist[0], maxval=twist[1])
    # Two bending components share the largest curvature; the twist is a separate profile.
    u1 = _random_profile(k1, n_modes, s, kmax)
    u2 = _random_profile(k2, n_modes, s, kmax)
    norm = jnp.maximum(jnp.max(jnp.sqrt(u1 * u1 + u2 * u2), -1, keepdims=True), 1e-9)
    u1, u2 = u1 / norm * kmax[:, None], u2 / norm * kmax[:, None]
    u3 = _random_profile(k3, n_modes, s, tmax)
    ds = length / (n_points - 1)
    omega = jnp.stack([u1, u2, u3], -1) * ds
    R0 = random_rotation(kr, batch)
    t = jax.vmap(_frame_tangents)(omega, R0)
    return integrate_tangents(t, jnp.full((batch,), length, float))


# ---------------------------------------------------------------------------------------
# Hanging cables


@partial(jax.jit, static_argnames=("batch", "n_points"))
def hanging(key, batch, length=1.0, n_points=257, relax=(0.05, 1.5), catenary=0.35,
            sag=(0.05, 0.6), twist=(-1.5, 1.5), wiggle=0.15, base_box=0.3, base_height=1.0):
    """Cables hanging under gravity (-z) from a randomly placed and oriented fixed end.

    Two quick static families (not dynamics), mixed per curve:

    - clamped (probability ``1 - catenary``): the clamp points the cable in a random
      direction at angle theta0 in [0, 0.9 pi] from straight down; the tangent's angle from
      the downward vertical relaxes as ``theta0 * exp(-s / l)``, the boundary layer of a
      heavy elastic cable, with the bending length l = ``relax`` x length (small: limp,
      large: stiff).
    - catenary (probability ``catenary``): both ends held, the tangent angle from the
      horizontal is ``atan((s - s_low) / a)``, exact for a catenary in arc length, with the
      lowest point s_low in [0.15, 0.85] x length and a = ``sag`` x length.

    The vertical plane of the cable turns by ``twist`` (rad over the whole length) plus a
    smooth random wiggle of amplitude ``wiggle`` rad.

    Returns:
        (B, P, 3): point 0 (the fixed end) uniformly in a box of half-width ``base_box``
        around (0, 0, ``base_height``).
    """
    _check_batch(batch)
    _check_points(n_points)
    ks = jax.random.split(key, 9)
    s = _mid_s(jnp.full((batch,), length, float), n_points)  # (B, P-1)
    th0 = jax.random.uniform(ks[0], (batch, 1), maxval=0.9 * jnp.pi)
    ell = jax.random.uniform(ks[1], (batch, 1), minval=relax[0], maxval=relax[1]) * length
    theta_clamp = th0 * jnp.exp(-s / ell)  # from the downward vertical
    s_low = jax.random.uniform(ks[2], (batch, 1), minval=0.15, maxval=0.85) * length
    a = jax.random.uniform(ks[3], (batch, 1), minval=sag[0], maxval=sag[1]) * length
    psi = jnp.arctan((s - s_low) / a)  # from the horizontal, negative going down
    theta_cat = 0.5 * jnp.pi + psi
    use_cat = jax.random.uniform(ks[4], (batch, 1)) < catenary
    theta = jnp.where(use_cat, theta_cat, theta_clamp)
    az0 = jax.random.uniform(ks[5], (batch, 1), maxval=2 * jnp.pi)
    tw = jax.random.uniform(ks[6], (batch, 1), minval=twist[0], maxval=twist[1])
    u = (jnp.arange(n_points - 1) + 0.5) / (n_points - 1)
    wig = _random_profile(ks[7], 4, u, jnp.full((batch,), wiggle))
    az = az0 + tw * s / length + wig
    t = jnp.stack([jnp.sin(theta) * jnp.cos(az), jnp.sin(theta) * jnp.sin(az),
                   -jnp.cos(theta)], -1)
    base = jax.random.uniform(ks[8], (batch, 3), minval=-base_box, maxval=base_box)
    base = base + jnp.array([0.0, 0.0, base_height])
    return integrate_tangents(t, jnp.full((batch,), length, float), base)


# ---------------------------------------------------------------------------------------
# Cables lying on a table in spirals and serpentines


def _table_tangents(phi, slope):
    """Unit tangents (..., 3) of a cable on a table: heading ``phi`` (rad) in the table's
    plane, rising at ``slope`` (dz/ds) out of it."""
    lean = jnp.arctan(slope)
    return jnp.stack([jnp.cos(phi) * jnp.cos(lean), jnp.sin(phi) * jnp.cos(lean),
                      jnp.sin(lean)], -1)


def _spiral_heading(s, r0, g):
    """Heading (rad) at arc length s along an Archimedean spiral of turn gap g outward from
    radius r0: the area swept, pi (r^2 - r0^2) ~ g s, gives r(s); the curvature is 1 / r(s),
    integrated in closed form so that tight turns are exact at any sampling."""
    return (2 * jnp.pi / g) * (jnp.sqrt(r0 * r0 + g * s / jnp.pi) - r0)


def _serpentine_heading(s, leg, g, lead):
    """Heading (rad) along a boustrophedon: a lead-in of arc length ``lead``, then straight
    legs of ``leg`` joined by semicircles of radius g/2 turning alternately left and right,
    so that neighbouring legs run parallel at a centre distance g. Closed form: every
    completed pair of turns cancels, so the heading is pi after an odd number of turns."""
    half = 0.5 * jnp.pi * g
    period = leg + half
    u = s - lead
    k = jnp.floor(u / period)
    odd = jnp.mod(k, 2) == 1
    part = jnp.clip(u - k * period - leg, 0.0, half) * (2.0 / g)
    phi = jnp.where(odd, jnp.pi - part, part)
    return jnp.where(u >= 0, phi, 0.0)


@partial(jax.jit, static_argnames=("batch", "n_points"))
def loops(key, batch, spacing=1.0 / 15, gap=(0.2, 0.6), diameter=CABLE_DIAMETER, length=1.0,
          n_points=257, spiral=0.5, table_height=0.0, z_noise=2e-4, extent=0.3):
    """Cables lying on a table (z ~ ``table_height``) in spirals and serpentines.

    Non-neighbouring parts of each cable run side by side at a centre distance g drawn per
    curve from ``gap`` x ``spacing`` (clipped to at least ``diameter``, because a cable of
    that diameter cannot come closer to itself): an Archimedean spiral of turn gap g
    (probability ``spiral``), or a serpentine of parallel legs g apart joined by
    semicircular turns of radius g/2 (>= the cable radius, so the turns themselves are
    physically possible). Either family never crosses itself. The closest non-local
    approach (parts at least one ``spacing`` apart along the cable) is close to g; see
    :func:`nonlocal_min_distance`.

    Args:
        spacing: the marker spacing that ``gap`` is relative to, metres (default: 16
            markers on 1 m).
        gap: range of the side-by-side distance, fraction of ``spacing``.
        diameter: cable diameter, metres.
        spiral: probability of a spiral (else a serpentine).
        z_noise: amplitude of a smooth height variation, metres (the tangent stays unit;
            the slope is at most ~ z_noise x 2 pi x 4 / length).
        extent: the start lies uniformly in a square of this half-width on the table.

    Returns:
        (B, P, 3); point 0 is either end of the spiral or the serpentine, at random.
    """
    _check_batch(batch)
    _check_points(n_points)
    ks = jax.random.split(key, 9)
    s = _mid_s(jnp.full((batch,), length, float), n_points)
    lo = jnp.maximum(gap[0] * spacing, diameter)
    hi = jnp.maximum(gap[1] * spacing, lo)
    # The polyline follows tight turns (radius g/2) to O((ds/g)^2): keep that margin
    # off the lower end, so that the sampled cable never comes closer than ``lo``.
    ds = length / (n_points - 1)
    lo = lo * (1.0 + (2.0 * ds / lo) ** 2 / 6.0)
    g = jax.random.uniform(ks[0], (batch, 1), minval=lo, maxval=jnp.maximum(hi, lo))
    # spiral: an inner turn at least as wide as the gap (so that it is not the closest
    # approach) and gentle enough for the cable
    r0 = g * jax.random.uniform(ks[1], (batch, 1), minval=0.6, maxval=1.0) + 0.01
    sign = jnp.where(jax.random.uniform(ks[2], (batch, 1)) < 0.5, -1.0, 1.0)
    h_sp = _spiral_heading(s, r0, g)
    # serpentine: at least two legs fit in the length
    leg = jax.random.uniform(ks[3], (batch, 1), minval=0.1, maxval=0.3) * length
    lead = jax.random.uniform(ks[4], (batch, 1), minval=0.0, maxval=0.1) * length
    h_se = _serpentine_heading(s, leg, g, lead)
    # exact heading at each segment's mid arc length
    phi = sign * jnp.where(jax.random.uniform(ks[5], (batch, 1)) < spiral, h_sp, h_se)
    phi = phi + jax.random.uniform(ks[6], (batch, 1), maxval=2 * jnp.pi)
    u = (jnp.arange(n_points - 1) + 0.5) / (n_points - 1)
    zprof = _random_profile(ks[7], 4, u, jnp.full((batch,), z_noise))
    t = _table_tangents(phi, jnp.gradient(zprof, ds, axis=-1))
    origin = jax.random.uniform(ks[8], (batch, 3), minval=-extent, maxval=extent)
    origin = origin.at[:, 2].set(table_height)
    curve = integrate_tangents(t, jnp.full((batch,), length, float), origin)
    flip = jax.random.bernoulli(jax.random.fold_in(key, 7), 0.5, (batch, 1, 1))
    return jnp.where(flip, curve[:, ::-1], curve)


# ---------------------------------------------------------------------------------------
# Cables lying on a table in loops that cross over themselves


def _loop_heading(s, starts, lengths, signs, skew):
    """Heading (rad) of loops laid one after another: loop j turns by signs_j x 2 pi over
    the arc lengths [starts_j, starts_j + lengths_j] at the curvature
    (2 pi / l_j)(1 - skew_j cos 2 pi u), u the fraction of the loop done. A skew of 0 is a
    circle, whose end would retrace its start; a positive skew opens the loop, so that its
    exit crosses its entry (the exit lies l J1(skew) further along the entry line).
    Shapes: s (P-1,), the rest (B, L) -> (B, P-1)."""
    u = jnp.clip((s[None, None, :] - starts[..., None]) / lengths[..., None], 0.0, 1.0)
    turn = 2 * jnp.pi * u - skew[..., None] * jnp.sin(2 * jnp.pi * u)
    return jnp.sum(signs[..., None] * turn, axis=1)


def _ride_over(planar, s, diameter, ramp, min_separation, depth):
    """Height (B, P), metres, of a cable laid on a table part by part: where a part passes
    over one laid before it (closer than 1.5 diameters in plan and at least
    ``min_separation`` earlier along it) it rides one diameter above that part, on smooth
    ramps ``ramp`` long each side. ``depth`` bounds how many parts may stack."""
    xy = planar[..., :2]
    d = safe_norm(xy[:, :, None, :] - xy[:, None, :, :])
    over = ((s[:, None] - s[None, :]) >= min_separation)[None] & (d < 1.5 * diameter)
    near = jnp.abs(s[:, None] - s[None, :])

    def widen(level):  # each crossing's level held a ramp's length either side
        return jnp.max(jnp.where((near <= ramp)[None], level[:, None, :], 0.0), axis=-1)

    # level of each point: one above the highest earlier part it passes over, that part's
    # ramps included
    held = jnp.zeros(planar.shape[:-1], planar.dtype)
    for _ in range(depth):
        held = widen(jnp.max(jnp.where(over, held[:, None, :] + 1.0, 0.0), axis=-1))
    # round the edges with a raised-cosine window
    win = jnp.cos(0.5 * jnp.pi * jnp.minimum(near / ramp, 1.0)) ** 2
    return diameter * (held @ win.T) / jnp.sum(win, axis=-1)


def ride_over(planar, length, diameter=CABLE_DIAMETER, ramp=0.03, min_separation=None,
              depth=3):
    """Heights that lift a cable laid on a table over the parts laid before it.

    The crossing rule of :func:`crossing_loops`, for any planar centreline: where the cable
    passes closer than 1.5 ``diameter`` (in plan) over a part at least ``min_separation``
    earlier along it, it rides one ``diameter`` above that part, on raised-cosine ramps
    ``ramp`` long each side; up to ``depth`` parts stack (static).

    Args:
        planar: (B, P, 3) polylines evenly spaced in arc length, metres (z is ignored).
        length: their arc length, metres (the points are ``length / (P-1)`` apart).
        diameter: cable diameter, metres.
        ramp: ramp length, metres.
        min_separation: arc length, metres, below which two parts do not ride over each
            other (default 5 ``diameter``).
        depth: most parts stacked, static.

    Returns:
        (B, P) heights above the table, metres. Memory goes as B P^2.
    """
    planar = jnp.asarray(planar)
    s = jnp.arange(planar.shape[1], dtype=planar.dtype) * (length / (planar.shape[1] - 1))
    sep = 5.0 * diameter if min_separation is None else min_separation
    return _ride_over(planar, s, diameter, ramp, sep, int(depth))


@partial(jax.jit, static_argnames=("batch", "n_points", "max_loops"))
def crossing_loops(key, batch, spacing=1.0 / 15, per_loop=(6.0, 12.0), skew=(0.2, 0.8),
                   max_loops=3, diameter=CABLE_DIAMETER, length=1.0, n_points=257,
                   wander=0.5, ramp=0.03, table_height=0.0, extent=0.3):
    """Cables lying on a table in one to ``max_loops`` loops that cross over themselves.

    Each loop turns the cable by a full turn, left or right at random, over an arc length
    of ``per_loop`` x ``spacing`` (so the number of markers on a loop, not its size, is
    what is drawn; the loops fill at most 85 % of the length, as many as fit), at the
    curvature of :func:`_loop_heading` with its skew drawn from ``skew``; the smallest
    radius of curvature is l / (2 pi (1 + skew)). Straight leads of random lengths join
    the loops and the ends, and a smooth random heading of amplitude ``wander`` (rad)
    bends the whole cable gently. Where the cable passes over a part laid before it (at
    each loop's neck, and wherever loops overlap), it rides over it: lifted by one
    ``diameter`` on ramps ``ramp`` long (slopes up to ~ pi diameter / (4 ramp)). The arc
    length is ``length`` exactly. Markers of the two passes at a crossing come as close
    as the marker phases allow, down to about one diameter.

    Returns:
        (B, P, 3), metres; point 0 is either end at random.
    """
    _check_batch(batch)
    _check_points(n_points)
    ks = jax.random.split(key, 9)
    ds = length / (n_points - 1)
    s_mid = length * (jnp.arange(n_points - 1) + 0.5) / (n_points - 1)
    c = jax.random.uniform(ks[0], (batch, 1), minval=per_loop[0], maxval=per_loop[1])
    loop_len = c * spacing
    n_loops = jnp.clip(jnp.floor(0.85 * length / loop_len), 1, max_loops)
    loop_len = jnp.minimum(loop_len, 0.85 * length / n_loops)
    j = jnp.arange(max_loops)[None, :]
    active = j < n_loops
    lengths = jnp.where(active, loop_len, 1.0)
    # the leads before, between and after the loops share what the loops leave
    w = jax.random.uniform(ks[1], (batch, max_loops + 1), minval=0.2, maxval=1.0)
    w = jnp.where(jnp.arange(max_loops + 1)[None, :] <= n_loops, w, 0.0)
    leads = w / jnp.sum(w, -1, keepdims=True) * (length - n_loops * loop_len)
    starts = jnp.cumsum(leads[:, :max_loops], -1) + j * loop_len
    signs = jnp.where(jax.random.uniform(ks[2], (batch, max_loops)) < 0.5, -1.0, 1.0)
    signs = jnp.where(active, signs, 0.0)
    sk = jax.random.uniform(ks[3], (batch, max_loops), minval=skew[0], maxval=skew[1])
    u = s_mid / length
    phi = _loop_heading(s_mid, starts, lengths, signs, sk)
    phi = phi + _random_profile(ks[4], 3, u, jnp.full((batch,), wander))
    phi = phi + jax.random.uniform(ks[5], (batch, 1), maxval=2 * jnp.pi)
    origin = jax.random.uniform(ks[6], (batch, 3), minval=-extent, maxval=extent)
    origin = origin.at[:, 2].set(table_height)
    lengths_b = jnp.full((batch,), length, float)
    flat = jnp.stack([jnp.cos(phi), jnp.sin(phi), jnp.zeros_like(phi)], -1)
    planar = integrate_tangents(flat, lengths_b, origin)
    s_pts = jnp.arange(n_points) * ds
    z = _ride_over(planar, s_pts, diameter, ramp, 5.0 * diameter, depth=max_loops + 1)
    # the heights as slopes of the tangent, so that the arc length stays exact
    curve = integrate_tangents(_table_tangents(phi, jnp.diff(z, axis=-1) / ds), lengths_b,
                               origin)
    flip = jax.random.bernoulli(ks[7], 0.5, (batch, 1, 1))
    return jnp.where(flip, curve[:, ::-1], curve)


# ---------------------------------------------------------------------------------------
# Markers and measures on polylines


@jax.jit
def arclength(curve):
    """Cumulative arc length of polylines (B, P, 3) -> (B, P), starting at 0."""
    seg = safe_norm(jnp.diff(curve, axis=-2))
    return jnp.concatenate([jnp.zeros(seg.shape[:-1] + (1,), seg.dtype),
                            jnp.cumsum(seg, axis=-1)], axis=-1)


def markers_on(curve, arclengths):
    """Positions at given arc lengths along polylines, by linear interpolation.

    Args:
        curve: (B, P, 3) polylines, metres (any point spacing).
        arclengths: (N,) or (B, N) arc lengths from point 0, metres (e.g.
            ``spec.arclengths``); values beyond the ends clamp to the end points.

    Returns:
        (B, N, 3).
    """
    curve = jnp.asarray(curve)
    if curve.ndim != 3 or curve.shape[-1] != 3:
        raise ValueError(f"curve must have shape (B, P, 3), got {curve.shape}")
    s = jnp.broadcast_to(jnp.asarray(arclengths, curve.dtype),
                         curve.shape[:1] + jnp.shape(arclengths)[-1:])
    return _markers_on(curve, s)


@jax.jit
def _markers_on(curve, s):
    def one(c, cs, q):
        return jnp.stack([jnp.interp(q, cs, c[:, d]) for d in range(3)], -1)

    return jax.vmap(one)(curve, arclength(curve), s)


@jax.jit
def nonlocal_min_distance(curve, min_separation):
    """Closest approach between parts of each curve at least ``min_separation`` apart in
    arc length: (B, P, 3) -> (B,), metres (inf when no such pair exists)."""
    cum = arclength(curve)
    d = safe_norm(curve[:, :, None, :] - curve[:, None, :, :])
    far = jnp.abs(cum[:, :, None] - cum[:, None, :]) >= min_separation
    return jnp.min(jnp.where(far, d, jnp.inf), axis=(-2, -1))
