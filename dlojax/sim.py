"""A dynamic cable: position-based dynamics of a discrete rod, batched over episodes.

The cable is a chain of ``P = n_segments + 1`` nodes evenly spaced in arc length (its
material coordinate ``s_i = i * length / n_segments``). Its first segment (nodes 0 and 1)
is clamped to a base, a robot flange say, that stays still or follows a smooth trajectory;
the rest moves under gravity, damping, stretching and bending stiffness, impulses on the
free end and, optionally, contact with friction on a horizontal table.

Why this model. The estimator downstream assumes a cable of known length, so the
simulator must keep the length (the issue asks for 1 %) however hard the base swings,
and must do so at time steps large enough for thousands of episodes on a CPU. An
explicit spring-mass chain needs stiff springs for that, hence tiny steps. Extended
position-based dynamics (XPBD, Macklin et al. 2016, with the "small steps" scheme of
Macklin et al. 2019) treats stretching and bending as compliant constraints, which is
unconditionally stable; its compliances come from the rod's ``EA`` and ``EI``, so the
static equilibrium is the elastic one. XPBD's usual Gauss-Seidel sweeps, though, move a
correction by a node or two per sweep: a 128-segment chain under gravity comes out
stretchy and, worse, nearly without bending stiffness at long wavelengths (a clamped
cantilever sagged 55 times the beam-theory value). So both constraint families are
solved globally, each exactly:

- stretching: the linearised distance constraints of a chain have a tridiagonal
  ``J W J^T`` (a chain is a tree, as in Deul et al.'s direct position-based rod solver);
  one Thomas solve per iteration is the exact Newton step, and the length holds to about
  0.1 % under violent motion;
- bending: the discrete curvature constraint ``x[i-1] - 2 x[i] + x[i+1] = 0`` with the
  compliance of an elastic rod (energy ``EI / (2 l^3) |.|^2``, which is
  ``EI phi^2 / (2 l)`` for a turning angle phi) is linear with a constant Jacobian, so
  its system matrix is fixed for a run: one inverse up front, then a matrix product per
  projection. A clamped cantilever then matches beam theory to a few percent.

The two families alternate (``iterations`` times per substep), then the table contact
projects and applies Coulomb friction. A discrete elastic rod with twist would add
torsion, which marker positions cannot see; we leave it out.

Known limits: no self-collision (a cable may pass through itself; loops laid on the
table stay apart only because friction holds them); the table is a plane
``z = table_height`` that the cable's surface (the centerline ``radius`` above it)
cannot enter; impulses act uniformly on the last ``impulse_span`` of the cable; damping is
one rate for all motion.

Shapes: ``E`` episodes, ``T`` recorded frames, ``P`` nodes. Metres, seconds, kilograms,
radians. Frames are recorded every ``dt`` seconds, each integrated in ``substeps``
substeps; frame 0 is the initial state at ``t = 0``.

Example:
    >>> model = CableModel(n_segments=16)
    >>> base = BaseTrajectory.fixed((0.0, 0.0, 1.0), direction=(1.0, 0.0, 0.0))
    >>> res = simulate(model, straight(model, base), n_frames=50, dt=0.02, base=base)
    >>> res.positions.shape
    (50, 17, 3)
"""

from __future__ import annotations

from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from dlojax.geometry import safe_norm, safe_normalize, sinc_arc

__all__ = [
    "CableModel",
    "BaseTrajectory",
    "Impulses",
    "SimResult",
    "simulate",
    "base_pose",
    "straight",
    "from_curve",
    "base_for",
    "random_base",
    "random_impulses",
    "markers_at",
    "observe",
    "segment_lengths",
    "rotvec_to_matrix",
]


class CableModel(NamedTuple):
    """Physical parameters of the cable.

    Attributes:
        length: rest length, m.
        radius: cable radius, m (keeps the centerline this far above the table).
        n_segments: number of segments (static: it fixes shapes); P = n_segments + 1 nodes.
        linear_density: mass per length, kg/m.
        bending_stiffness: EI, N m^2.
        stretch_stiffness: EA, N (large: a cable hardly stretches).
        damping: velocity damping rate, 1/s (air drag and internal losses together).
        gravity: acceleration (3,), m/s^2.
        table_height: z of a horizontal table plane, m, or None for no table.
        friction: Coulomb friction coefficient between cable and table.
        impulse_span: length of the free end that an impulse acts on, m (a hand's grip):
            its nodes all get the same velocity change, impulse / their mass. A kick on
            the last node alone, a few tenths of a gram, would be a whip crack.

    The defaults describe a 1 m, 10 mm thick rubber-jacketed cable of 0.1 kg/m whose
    gravity-bending length ``(EI / (rho g))^(1/3)`` is about 0.17 m: it droops, but keeps
    rounded bends.
    """

    length: float = 1.0
    radius: float = 0.005
    n_segments: int = 128
    linear_density: float = 0.1
    bending_stiffness: float = 5e-3
    stretch_stiffness: float = 1e4
    damping: float = 0.5
    gravity: tuple = (0.0, 0.0, -9.81)
    table_height: float | None = None
    friction: float = 0.5
    impulse_span: float = 0.05

    @property
    def n_nodes(self) -> int:
        return self.n_segments + 1

    @property
    def segment_length(self) -> float:
        return self.length / self.n_segments

    @property
    def node_arclengths(self) -> np.ndarray:
        """Material arc length of each node, (P,), m."""
        return np.linspace(0.0, self.length, self.n_nodes)


class BaseTrajectory(NamedTuple):
    """Pose of the base over time: minimum-jerk moves between waypoints plus smooth waves.

    The base position at time t is the minimum-jerk interpolation of the waypoints (zero
    velocity and acceleration at each, as a robot's point-to-point moves) plus a sum of
    sinusoids faded in by a minimum-jerk ramp (so the motion starts at rest). The
    orientation is the rotation vector built the same way. The cable leaves the base
    along the base frame's z axis: node 1 = position + segment_length * R[:, 2].

    Attributes (a pytree; add a leading E axis to give each episode its own):
        times: (K,) waypoint times, s, increasing (K = 1: no waypoint moves).
        positions: (K, 3) waypoint positions, m.
        rotvecs: (K, 3) waypoint orientations as rotation vectors, rad.
        wave_amplitude: (J, 3) position amplitude of each wave, m.
        wave_rot_amplitude: (J, 3) rotation-vector amplitude of each wave, rad.
        wave_frequency: (J,) Hz.
        wave_phase: (J, 3) phase of each coordinate, rad.
        ramp_time: () s, time over which the waves fade in.
    """

    times: jax.Array
    positions: jax.Array
    rotvecs: jax.Array
    wave_amplitude: jax.Array
    wave_rot_amplitude: jax.Array
    wave_frequency: jax.Array
    wave_phase: jax.Array
    ramp_time: jax.Array

    @staticmethod
    def fixed(position=(0.0, 0.0, 0.0), direction=(0.0, 0.0, -1.0)) -> BaseTrajectory:
        """A base that stays still at ``position`` (3,) or (E, 3) with the cable leaving it
        along ``direction`` (3,) or (E, 3) (default: hanging straight down)."""
        position = jnp.asarray(position, jnp.float32)
        direction = jnp.broadcast_to(jnp.asarray(direction, jnp.float32), position.shape)
        return BaseTrajectory.waypoints(
            jnp.zeros(position.shape[:-1] + (1,)), position[..., None, :],
            _rotvec_from_z(direction)[..., None, :],
        )

    @staticmethod
    def waypoints(times, positions, rotvecs, *, wave_amplitude=None, wave_rot_amplitude=None,
                  wave_frequency=None, wave_phase=None, ramp_time=1.0) -> BaseTrajectory:
        """Waypoints (K,), (K, 3), (K, 3) and optional waves (J, ...); no waves by default."""
        times = jnp.asarray(times, jnp.float32)
        lead = times.shape[:-1]
        z3 = jnp.zeros(lead + (1, 3), jnp.float32)
        return BaseTrajectory(
            times=times,
            positions=jnp.asarray(positions, jnp.float32),
            rotvecs=jnp.asarray(rotvecs, jnp.float32),
            wave_amplitude=z3 if wave_amplitude is None else jnp.asarray(wave_amplitude, jnp.float32),
            wave_rot_amplitude=z3 if wave_rot_amplitude is None
            else jnp.asarray(wave_rot_amplitude, jnp.float32),
            wave_frequency=jnp.zeros(lead + (1,), jnp.float32) if wave_frequency is None
            else jnp.asarray(wave_frequency, jnp.float32),
            wave_phase=z3 if wave_phase is None else jnp.asarray(wave_phase, jnp.float32),
            ramp_time=jnp.broadcast_to(jnp.asarray(ramp_time, jnp.float32), lead),
        )


class Impulses(NamedTuple):
    """Impulses on the free end (a pytree; add a leading E axis per episode).

    Attributes:
        times: (K,) s; an impulse acts in the substep that contains its time
            (``inf`` = never, to pad).
        impulses: (K, 3) N s, spread over the last ``CableModel.impulse_span`` of the
            cable.
    """

    times: jax.Array
    impulses: jax.Array

    @staticmethod
    def none() -> Impulses:
        return Impulses(jnp.full((1,), jnp.inf, jnp.float32), jnp.zeros((1, 3), jnp.float32))


class SimResult(NamedTuple):
    """A recording (leading E axis where simulate was given batched inputs).

    Attributes:
        positions: (E, T, P, 3) node positions, m; node i at material arc length s_i.
        velocities: (E, P, 3) node velocities at the last frame, m/s (to continue a run).
        times: (T,) s.
        base_position: (E, T, 3) m.
        base_rotation: (E, T, 3, 3).
        kinetic_energy: (E, T) J, of the free nodes.
        ok: (E,) bool, every recorded value finite.
    """

    positions: jax.Array
    velocities: jax.Array
    times: jax.Array
    base_position: jax.Array
    base_rotation: jax.Array
    kinetic_energy: jax.Array
    ok: jax.Array


# --- rotations -------------------------------------------------------------------------

def _hat(r):
    x, y, z = r[..., 0], r[..., 1], r[..., 2]
    o = jnp.zeros_like(x)
    return jnp.stack([jnp.stack([o, -z, y], -1), jnp.stack([z, o, -x], -1),
                      jnp.stack([-y, x, o], -1)], -2)


def rotvec_to_matrix(r):
    """Rotation matrices (..., 3, 3) of rotation vectors r (..., 3), rad (Rodrigues)."""
    theta = safe_norm(r)
    k = _hat(r)
    a = sinc_arc(theta)[..., None, None]
    # (1 - cos t) / t^2 = sinc(t/2)^2 / 2, finite at t = 0.
    b = (0.5 * sinc_arc(0.5 * theta) ** 2)[..., None, None]
    return jnp.eye(3, dtype=r.dtype) + a * k + b * (k @ k)


def _rotvec_from_z(d):
    """Rotation vector (..., 3) turning the z axis onto the direction d (..., 3)."""
    d = safe_normalize(d)
    ez = jnp.array([0.0, 0.0, 1.0], d.dtype)
    axis = jnp.cross(jnp.broadcast_to(ez, d.shape), d)
    s = safe_norm(axis)
    c = d[..., 2]
    angle = jnp.arctan2(s, c)
    # Anti-parallel: any horizontal axis does; take x.
    fallback = jnp.broadcast_to(jnp.array([1.0, 0.0, 0.0], d.dtype), d.shape)
    unit = jnp.where((s > 1e-6)[..., None], safe_normalize(axis), fallback)
    return unit * angle[..., None]


def _min_jerk(tau):
    tau = jnp.clip(tau, 0.0, 1.0)
    return tau**3 * (10.0 - 15.0 * tau + 6.0 * tau * tau)


def base_pose(base: BaseTrajectory, t):
    """Base position (3,) m and rotation (3, 3) at time t (s) of one episode's trajectory."""
    times = base.times
    k = jnp.clip(jnp.searchsorted(times, t, side="right") - 1, 0, times.shape[0] - 1)
    k1 = jnp.minimum(k + 1, times.shape[0] - 1)
    span = times[k1] - times[k]
    tau = jnp.where(span > 0, (t - times[k]) / jnp.where(span > 0, span, 1.0), 1.0)
    s = _min_jerk(tau)
    pos = base.positions[k] + s * (base.positions[k1] - base.positions[k])
    rv = base.rotvecs[k] + s * (base.rotvecs[k1] - base.rotvecs[k])
    ramp = _min_jerk(t / jnp.maximum(base.ramp_time, 1e-6))
    wave = jnp.sin(2 * jnp.pi * base.wave_frequency[:, None] * t + base.wave_phase)  # (J, 3)
    pos = pos + ramp * jnp.sum(base.wave_amplitude * wave, axis=0)
    rv = rv + ramp * jnp.sum(base.wave_rot_amplitude * wave, axis=0)
    return pos, rotvec_to_matrix(rv)


# --- constraint projections -------------------------------------------------------------
#
# The integrator keeps its state as (3, P, E): coordinates first, episodes last. Every
# kernel below is written for one episode and broadcasts over the trailing episode axis,
# so a batch is still one kernel call; the layout only puts the long, independent episode
# axis innermost, which is what the CPU vectorises (per-node 3-vectors innermost made the
# same kernels 5-10 times slower).

def _shift(a, before, after):
    """Pad axis 1 (nodes) of (3, n, E) with ``before`` and ``after`` zero rows."""
    return jnp.pad(a, ((0, 0), (before, after), (0, 0)))


def _dot3(a, b):
    # Written out: XLA's CPU reductions over a major axis are far slower than three adds.
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


def _bending_inverse(w, alpha):
    """(J W J^T + alpha I)^-1 for the curvature constraints, (P-2, P-2).

    The constraints C_i = x[i-1] - 2 x[i] + x[i+1] are linear with a constant Jacobian
    (the second difference, the same for each coordinate), so this matrix is fixed for a
    whole run: one inverse, then every projection is one matrix product. A local
    (Gauss-Seidel) sweep would spread a correction by a node or two per sweep and leave a
    clamped 128-segment cable with almost no bending stiffness at its long wavelengths.
    """
    p = w.shape[0]
    d = jnp.zeros((p - 2, p), w.dtype)
    i = jnp.arange(p - 2)
    d = d.at[i, i].set(1.0).at[i, i + 1].set(-2.0).at[i, i + 2].set(1.0)
    a = (d * w[:, 0]) @ d.T + alpha * jnp.eye(p - 2, dtype=w.dtype)
    return jnp.linalg.inv(a)


def _bend(x, w, lam, alpha, a_inv):
    """All curvature constraints at once (exact: they are linear).

    x (3, P, E); w (P, 1) inverse masses; lam (3, P-2, E) accumulated multipliers;
    a_inv from :func:`_bending_inverse`.
    """
    c = x[:, :-2] - 2.0 * x[:, 1:-1] + x[:, 2:]
    dlam = jnp.einsum("ij,cje->cie", a_inv, -c - alpha * lam)
    dx = w * (_shift(dlam, 0, 2) - 2.0 * _shift(dlam, 1, 1) + _shift(dlam, 2, 0))
    return x + dx, lam + dlam


def _tridiagonal(dl, d, du, b):
    """Thomas algorithm along axis 0 of (S, E) arrays: dl[j] x[j-1] + d[j] x[j] + du[j] x[j+1]
    = b[j]. Stable without pivoting here: the chain's J W J^T is symmetric positive
    definite and diagonally dominant."""

    def fwd(carry, row):
        cp, bp = carry
        a, dd, c, bb = row
        m = dd - a * cp
        cn, bn = c / m, (bb - a * bp) / m
        return (cn, bn), (cn, bn)

    zero = jnp.zeros_like(d[0])
    _, (cs, bs) = jax.lax.scan(fwd, (zero, zero), (dl, d, du, b))

    def bwd(xn, row):
        c, bb = row
        xi = bb - c * xn
        return xi, xi

    _, xs = jax.lax.scan(bwd, zero, (cs, bs), reverse=True)
    return xs


def _stretch(x, w, lam, alpha, rest):
    """All distance constraints at once: the exact Newton step of the linearised chain.

    x (3, P, E); w (P, 1); lam (P-1, E). J W J^T is tridiagonal: segment j couples with
    j-1 and j+1 through their shared node.
    """
    d = x[:, 1:] - x[:, :-1]  # (3, S, E)
    length = jnp.sqrt(_dot3(d, d))
    n = d / jnp.where(length > 0, length, 1.0)
    c = length - rest
    diag = w[:-1] + w[1:] + alpha  # (S, 1)
    diag = jnp.broadcast_to(jnp.where(diag > 0, diag, 1.0), c.shape)
    off = -w[1:-1] * _dot3(n[:, :-1], n[:, 1:])  # (S-1, E)
    zero = jnp.zeros_like(c[:1])
    dl = jnp.concatenate([zero, off])
    du = jnp.concatenate([off, zero])
    dlam = _tridiagonal(dl, diag, du, -c - alpha * lam)
    f = n * dlam
    dx = w * (_shift(f, 1, 0) - _shift(f, 0, 1))
    return x + dx, lam + dlam


def _table(xp, x, floor, mu):
    """Keep nodes at or above ``floor``; Coulomb friction on this substep's slide.

    xp, x (3, P, E): positions after and before the substep.
    """
    depth = floor - xp[2]
    touch = depth > 0
    z = jnp.maximum(xp[2], floor)
    sx, sy = xp[0] - x[0], xp[1] - x[1]
    ls = jnp.sqrt(sx * sx + sy * sy)
    limit = mu * jnp.maximum(depth, 0.0)
    # Static friction cancels the slide inside the cone, kinetic friction shortens it.
    keep = jnp.where(touch, jnp.where(ls > limit, 1.0 - limit / jnp.where(ls > 0, ls, 1.0),
                                      0.0), 1.0)
    return jnp.stack([x[0] + keep * sx, x[1] + keep * sy, z])


# --- the integrator ---------------------------------------------------------------------

def _run(phys, x0, v0, base, imp, dt, *, n_frames, substeps, iterations, has_table):
    """x0, v0 (3, P, E); base and impulses with leading E axes. Returns (T, ...) records."""
    n_nodes = x0.shape[1]
    seg = phys["length"] / (n_nodes - 1)
    h = dt / substeps
    m_node = jnp.full((n_nodes,), phys["linear_density"] * seg)
    m_node = m_node.at[0].multiply(0.5).at[-1].multiply(0.5)
    free = jnp.arange(n_nodes) >= 2
    w = jnp.where(free, 1.0 / m_node, 0.0)[:, None]  # (P, 1)
    s_node = jnp.arange(n_nodes) * seg
    grip = free & (s_node >= phys["length"] - phys["impulse_span"] - 1e-6 * seg)
    grip = grip.at[-1].set(True)  # at least the last node
    kick_w = (grip / jnp.sum(jnp.where(grip, m_node, 0.0)))[:, None]  # dv per unit impulse
    m_free = jnp.where(free, m_node, 0.0)[:, None]
    alpha_s = seg / phys["stretch_stiffness"] / h**2
    alpha_b = seg**3 / phys["bending_stiffness"] / h**2
    a_inv = _bending_inverse(w, alpha_b)
    decay = jnp.exp(-phys["damping"] * h)
    g = phys["gravity"][:, None, None] * free[None, :, None]
    floor = phys["table_height"] + phys["radius"]
    n_ep = x0.shape[2]
    pose = jax.vmap(base_pose, in_axes=(0, None))

    def clamp(xp, t):
        p, r = pose(base, t)  # (E, 3), (E, 3, 3)
        tip = p + seg * r[:, :, 2]
        return xp.at[:, 0].set(p.T).at[:, 1].set(tip.T), p, r

    def substep(carry, t):
        x, v = carry
        hit = (imp.times >= t) & (imp.times < t + h)  # (E, K)
        kick = jnp.sum(jnp.where(hit[..., None], imp.impulses, 0.0), axis=1)  # (E, 3)
        v = (v + h * g + kick_w * kick.T[:, None, :]) * decay
        xp, _, _ = clamp(x + h * v, t + h)
        lam_b = jnp.zeros((3, n_nodes - 2, n_ep), x.dtype)
        lam_s = jnp.zeros((n_nodes - 1, n_ep), x.dtype)
        for _ in range(iterations):
            xp, lam_b = _bend(xp, w, lam_b, alpha_b, a_inv)
            xp, lam_s = _stretch(xp, w, lam_s, alpha_s, seg)
        if has_table:
            xp = _table(xp, x, floor, phys["friction"])
        return (xp, (xp - x) / h), None

    def record(carry, t):
        x, v = carry
        _, p, r = clamp(x, t)
        ke = 0.5 * jnp.sum(m_free * _dot3(v, v), axis=0)
        return x, p, r, ke

    def frame(carry, k):
        ts = k * dt + h * jnp.arange(substeps)
        carry, _ = jax.lax.scan(substep, carry, ts)
        return carry, record(carry, (k + 1) * dt)

    x0, _, _ = clamp(x0, jnp.zeros((), x0.dtype))
    first = record((x0, v0), jnp.zeros((), x0.dtype))
    (_, ve), rec = jax.lax.scan(frame, (x0, v0), jnp.arange(n_frames - 1))
    rec = jax.tree.map(lambda a, b: jnp.concatenate([a[None], b]), first, rec)
    return rec, ve


@partial(jax.jit, static_argnames=("n_frames", "substeps", "iterations", "has_table"))
def _simulate(phys, x0, v0, base, imp, dt, *, n_frames, substeps, iterations, has_table):
    """x0, v0 (E, P, 3); base, imp with leading E. Returns the (E, ...) recording."""
    to_internal = lambda a: jnp.transpose(a, (2, 1, 0))  # noqa: E731
    (pos, bp, br, ke), ve = _run(phys, to_internal(x0), to_internal(v0), base, imp, dt,
                                 n_frames=n_frames, substeps=substeps,
                                 iterations=iterations, has_table=has_table)
    pos = jnp.transpose(pos, (3, 0, 2, 1))  # (T, 3, P, E) -> (E, T, P, 3)
    ve = to_internal(ve)
    ok = jnp.all(jnp.isfinite(pos), axis=(1, 2, 3)) & jnp.all(jnp.isfinite(ve), axis=(1, 2))
    return pos, ve, jnp.swapaxes(bp, 0, 1), jnp.swapaxes(br, 0, 1), ke.T, ok


def simulate(model: CableModel, init, n_frames: int, dt: float = 0.01, substeps: int = 10,
             base: BaseTrajectory | None = None, impulses: Impulses | None = None,
             init_velocity=None, iterations: int = 2) -> SimResult:
    """Integrate the cable and record every ``dt`` seconds.

    Args:
        model: the cable's physical parameters.
        init: initial node positions (P, 3) or (E, P, 3), m, at rest unless
            ``init_velocity`` is given, above the table if there is one. Nodes 0 and 1
            are moved onto the base at t = 0.
        n_frames: T, recorded frames including the initial one (static).
        dt: time between frames, s.
        substeps: integration steps per frame (static); the step is dt / substeps.
        base: the base trajectory, shared or with a leading E axis; default: fixed where
            ``init`` starts, along its first segment.
        impulses: impulses on the free end, shared or with a leading E axis.
        init_velocity: (P, 3) or (E, P, 3), m/s, default zero.
        iterations: constraint sweeps per substep (static).

    Returns:
        A :class:`SimResult`; batched over E exactly when ``init`` is (E, P, 3) or ``base``
        or ``impulses`` carry an E axis.
    """
    x0 = jnp.asarray(init, jnp.float32)
    if x0.ndim not in (2, 3) or x0.shape[-1] != 3 or x0.shape[-2] != model.n_segments + 1:
        raise ValueError(f"init must have shape (P, 3) or (E, P, 3) with P = "
                         f"{model.n_segments + 1}, got {x0.shape}")
    if not (isinstance(n_frames, int) and n_frames >= 1):
        raise ValueError(f"n_frames must be a positive integer, got {n_frames!r}")
    if not (isinstance(substeps, int) and substeps >= 1):
        raise ValueError(f"substeps must be a positive integer, got {substeps!r}")
    if not (isinstance(iterations, int) and iterations >= 1):
        raise ValueError(f"iterations must be a positive integer, got {iterations!r}")
    if model.n_segments < 2:
        raise ValueError(f"n_segments must be at least 2, got {model.n_segments}")
    for name in ("length", "radius", "linear_density", "bending_stiffness",
                 "stretch_stiffness"):
        if not float(getattr(model, name)) > 0:
            raise ValueError(f"model.{name} must be positive, got {getattr(model, name)!r}")
    if not float(model.damping) >= 0 or not float(dt) > 0:
        raise ValueError("damping must be non-negative and dt positive")
    if model.table_height is not None:
        try:
            # A tenth of the radius of slack: laid-out shapes carry a little height noise.
            below = np.asarray(x0[..., 2]).min() < model.table_height + 0.9 * model.radius
        except jax.errors.TracerArrayConversionError:  # traced: the caller's to check
            below = False
        if below:
            raise ValueError("init lies inside the table: every node needs "
                             "z >= table_height + radius (to a tenth of the radius)")
    if base is None:
        base = base_for(x0)
    if impulses is None:
        impulses = Impulses.none()
    base = BaseTrajectory(*(jnp.asarray(a, jnp.float32) for a in base))
    impulses = Impulses(*(jnp.asarray(a, jnp.float32) for a in impulses))
    v0 = jnp.zeros_like(x0) if init_velocity is None else jnp.broadcast_to(
        jnp.asarray(init_velocity, jnp.float32), x0.shape)

    b_base = base.times.ndim == 2
    b_imp = impulses.times.ndim == 2
    b_init = x0.ndim == 3
    sizes = {s for s, b in ((x0.shape[0], b_init), (base.times.shape[0], b_base),
                            (impulses.times.shape[0], b_imp)) if b}
    if len(sizes) > 1:
        raise ValueError(f"episode counts disagree between init, base and impulses: {sizes}")
    batched = b_init or b_base or b_imp
    n_ep = sizes.pop() if sizes else 1
    if not b_init:
        x0, v0 = jnp.broadcast_to(x0, (n_ep,) + x0.shape), jnp.broadcast_to(v0, (n_ep,) + x0.shape)
    # Shared base or impulses are copied per episode: they are tiny beside the cable.
    if not b_base:
        base = jax.tree.map(lambda a: jnp.broadcast_to(a, (n_ep,) + a.shape), base)
    if not b_imp:
        impulses = jax.tree.map(lambda a: jnp.broadcast_to(a, (n_ep,) + a.shape), impulses)
    phys = dict(
        length=model.length, radius=model.radius, linear_density=model.linear_density,
        bending_stiffness=model.bending_stiffness, stretch_stiffness=model.stretch_stiffness,
        damping=model.damping, friction=model.friction, impulse_span=model.impulse_span,
        table_height=0.0 if model.table_height is None else model.table_height,
    )
    phys = {k: jnp.float32(v) for k, v in phys.items()}
    phys["gravity"] = jnp.asarray(model.gravity, jnp.float32)
    pos, ve, bp, br, ke, ok = _simulate(
        phys, x0, v0, base, impulses, jnp.float32(dt), n_frames=n_frames, substeps=substeps,
        iterations=iterations, has_table=model.table_height is not None)
    times = jnp.arange(n_frames, dtype=jnp.float32) * dt
    res = SimResult(pos, ve, times, bp, br, ke, ok)
    if not batched:
        res = res._replace(**{f: getattr(res, f)[0] for f in res._fields if f != "times"})
    return res


# --- initial states and episode generators ----------------------------------------------

def straight(model: CableModel, base: BaseTrajectory | None = None, t: float = 0.0):
    """Straight cable leaving the base along its z axis at time t: (P, 3) or (E, P, 3) m.

    Default base: fixed at the origin, hanging straight down.
    """
    if base is None:
        base = BaseTrajectory.fixed()
    s = jnp.asarray(model.node_arclengths, jnp.float32)

    def one(b):
        p, r = base_pose(b, jnp.float32(t))
        return p + s[:, None] * r[:, 2]

    return jax.vmap(one)(base) if base.times.ndim == 2 else one(base)


def from_curve(curve, model: CableModel):
    """Resample centerlines (..., Q, 3) to the model's P nodes evenly spaced in arc length.

    The curve's arc length should be ``model.length`` (a different length starts the
    cable stretched or slack); raises ValueError when it is off by more than 1 %.
    """
    curve = jnp.asarray(curve, jnp.float32)
    seg = safe_norm(curve[..., 1:, :] - curve[..., :-1, :])
    s = jnp.concatenate([jnp.zeros(seg.shape[:-1] + (1,)), jnp.cumsum(seg, -1)], -1)
    total = s[..., -1]
    try:
        rel = np.abs(np.asarray(total) / model.length - 1.0)
    except jax.errors.TracerArrayConversionError:  # under jit: checked where it was built
        rel = np.zeros(())
    if np.any(rel > 0.01):
        raise ValueError(f"curve length differs from model.length by {rel.max():.1%}")
    frac = jnp.linspace(0.0, 1.0, model.n_nodes)

    def one(c, sc):
        q = frac * sc[-1]
        return jnp.stack([jnp.interp(q, sc, c[:, i]) for i in range(3)], -1)

    flat = curve.reshape((-1,) + curve.shape[-2:])
    out = jax.vmap(one)(flat, s.reshape((-1, s.shape[-1])))
    return out.reshape(curve.shape[:-2] + out.shape[-2:])


def base_for(nodes) -> BaseTrajectory:
    """A fixed base that clamps the first segment of ``nodes`` (P, 3) or (E, P, 3) where it is."""
    nodes = jnp.asarray(nodes, jnp.float32)
    return BaseTrajectory.fixed(nodes[..., 0, :], nodes[..., 1, :] - nodes[..., 0, :])


def random_base(key, n_episodes: int, *, center=(0.0, 0.0, 1.2), tilt: float = 0.5,
                amplitude: float = 0.15, rot_amplitude: float = 0.4,
                frequency=(0.2, 1.0), n_waves: int = 3, ramp_time: float = 0.5,
                moves: int = 0, duration: float = 2.0, reach: float = 0.2) -> BaseTrajectory:
    """Random robot-like base trajectories, (E, ...) leaves.

    Each base starts near ``center`` pointing down with a random tilt up to ``tilt`` rad,
    then sways with ``n_waves`` sinusoids of position amplitude up to ``amplitude`` m per
    wave, rotation up to ``rot_amplitude`` rad and frequencies in ``frequency`` Hz, faded
    in over ``ramp_time`` s; ``moves`` > 0 adds that many minimum-jerk moves of up to
    ``reach`` m spread over ``duration`` s.
    """
    ks = jax.random.split(key, 8)
    e = n_episodes
    k_way = moves + 1
    down = jnp.array([jnp.pi, 0.0, 0.0])
    tilt_rv = jax.random.uniform(ks[0], (e, k_way, 3), minval=-tilt, maxval=tilt) * jnp.array(
        [1.0, 1.0, 0.0])
    rotvecs = down + tilt_rv
    offs = jax.random.uniform(ks[1], (e, k_way, 3), minval=-reach, maxval=reach)
    offs = offs.at[:, 0].set(0.0)
    positions = jnp.asarray(center, jnp.float32) + offs
    times = jnp.broadcast_to(jnp.linspace(0.0, duration, k_way) if moves else jnp.zeros(1),
                             (e, k_way))
    amp = jax.random.uniform(ks[2], (e, n_waves, 3), minval=-amplitude, maxval=amplitude)
    ramp = jax.random.uniform(ks[3], (e, n_waves, 3), minval=-rot_amplitude,
                              maxval=rot_amplitude)
    freq = jax.random.uniform(ks[4], (e, n_waves), minval=frequency[0], maxval=frequency[1])
    phase = jax.random.uniform(ks[5], (e, n_waves, 3), maxval=2 * jnp.pi)
    return BaseTrajectory(times.astype(jnp.float32), positions, rotvecs.astype(jnp.float32),
                          amp, ramp, freq, phase, jnp.full((e,), ramp_time, jnp.float32))


def random_impulses(key, n_episodes: int, n_impulses: int = 2, *, duration: float = 2.0,
                    max_impulse: float = 0.02) -> Impulses:
    """Random impulses on the free end: times uniform in [0, duration) s, directions
    uniform on the sphere, magnitudes uniform up to ``max_impulse`` N s; (E, K) leaves."""
    k1, k2, k3 = jax.random.split(key, 3)
    times = jax.random.uniform(k1, (n_episodes, n_impulses), maxval=duration)
    d = safe_normalize(jax.random.normal(k2, (n_episodes, n_impulses, 3)))
    mag = jax.random.uniform(k3, (n_episodes, n_impulses, 1), maxval=max_impulse)
    return Impulses(times, d * mag)


# --- recordings to tracker data ---------------------------------------------------------

def segment_lengths(positions):
    """Lengths of the segments of node chains (..., P, 3) -> (..., P-1), m."""
    return safe_norm(positions[..., 1:, :] - positions[..., :-1, :])


def markers_at(positions, arclengths, model: CableModel):
    """Positions of markers fixed on the cable at material arc lengths (N,) m.

    A marker moves with the material, so it sits between the two nodes that bracket its
    rest arc length, linearly interpolated: (..., P, 3) -> (..., N, 3).
    """
    positions = jnp.asarray(positions)
    u = jnp.asarray(arclengths, positions.dtype) / model.segment_length
    i = jnp.clip(jnp.floor(u).astype(jnp.int32), 0, model.n_segments - 1)
    f = (u - i)[:, None]
    return (1.0 - f) * positions[..., i, :] + f * positions[..., i + 1, :]


def observe(key, result: SimResult, spec, model: CableModel, tracker=None):
    """Tracker detections of markers placed at ``spec.arclengths`` on a recording.

    Args:
        key: jax random key.
        result: a :class:`SimResult` with positions (..., T, P, 3).
        spec: a :class:`dlojax.spec.DLOSpec`; its length must not exceed model.length.
        model: the cable model the recording was made with.
        tracker: a ``dlojax.sensor.TrackerModel`` (default: its defaults).

    Returns:
        ``(observation, markers)``: ``dlojax.sensor.Observation`` with fields of leading
        shape (..., T) and the true marker positions (..., T, N, 3).
    """
    from dlojax import sensor  # the tracker model lives in its own module

    if float(spec.length) > model.length * (1 + 1e-6):
        raise ValueError("the markers span more than the cable")
    markers = markers_at(result.positions, spec.arclengths, model)
    lead = markers.shape[:-2]
    flat = markers.reshape((-1,) + markers.shape[-2:])
    # Ghost reflections gather around the true centerline, i.e. the nodes.
    curve = result.positions.reshape((-1,) + result.positions.shape[-2:])
    obs = sensor.observe(key, flat, sensor.TrackerModel() if tracker is None else tracker,
                         curve=curve)
    obs = jax.tree.map(lambda a: a.reshape(lead + a.shape[1:]), obs)
    return obs, markers
