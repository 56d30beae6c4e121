"""The cable simulator against physics it must reproduce.

Small segment counts where the property allows; the length bar is checked on the full
128-segment cable under base motion and impulses in a short run.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from dlojax import sim
from dlojax.sim import BaseTrajectory, CableModel, Impulses

G = 9.81
# One compiled configuration (16 segments, 100 frames, 20 substeps) for the runs to rest;
# the physical parameters are traced, so these tests share one compilation.
SHARED = dict(n_frames=100, dt=0.08, substeps=20)
TABLE = dict(n_frames=50, substeps=10)


def _total_length(pos):
    return np.asarray(sim.segment_lengths(pos)).sum(-1)


@pytest.fixture(scope="module")
def moving_128():
    """Full cable, two episodes, swaying base and hard flicks of the free end."""
    model = CableModel()
    key = jax.random.PRNGKey(3)
    base = sim.random_base(key, 2, amplitude=0.1, rot_amplitude=0.4, frequency=(0.5, 1.5),
                           ramp_time=0.2, moves=1, duration=0.6)
    imp = sim.random_impulses(jax.random.PRNGKey(4), 2, n_impulses=3, duration=0.6,
                              max_impulse=0.05)
    res = sim.simulate(model, sim.straight(model, base), n_frames=60, dt=0.01, substeps=10,
                       base=base, impulses=imp)
    return model, base, imp, res


def test_length_within_one_percent_under_motion_and_impulses(moving_128):
    model, base, _, res = moving_128
    assert res.positions.shape == (2, 60, 129, 3)
    assert res.positions.dtype == jnp.float32
    assert bool(jnp.all(res.ok))
    rel = np.abs(_total_length(res.positions) / model.length - 1.0)
    assert rel.max() < 0.01, rel.max()
    # The cable really moved: the tip travelled and picked up energy.
    tip = np.asarray(res.positions[:, :, -1])
    assert np.linalg.norm(tip - tip[:, :1], axis=-1).max() > 0.05
    assert float(res.kinetic_energy.max()) > 1e-3


def test_base_segment_follows_the_trajectory(moving_128):
    model, base, _, res = moving_128
    poses = jax.jit(jax.vmap(jax.vmap(sim.base_pose, in_axes=(None, 0)), in_axes=(0, None)))
    p, r = poses(base, res.times)  # (E, T, 3), (E, T, 3, 3)
    np.testing.assert_allclose(res.positions[:, :, 0], p, atol=1e-5)
    np.testing.assert_allclose(res.positions[:, :, 1], p + model.segment_length * r[..., 2],
                               atol=1e-5)
    np.testing.assert_allclose(res.base_position, p, atol=1e-6)
    np.testing.assert_allclose(res.base_rotation, r, atol=1e-6)
    assert float(jnp.ptp(p, axis=1).max()) > 0.05  # it did move


def test_hangs_straight_down_at_rest_without_bending_stiffness():
    # Clamped horizontally, no bending stiffness: the cable falls, swings, and must come to
    # rest hanging plumb from node 1 (a chain's only static equilibrium).
    model = CableModel(length=0.5, n_segments=16, bending_stiffness=1e-9, damping=2.0)
    base = BaseTrajectory.fixed((0.0, 0.0, 1.0), direction=(1.0, 0.0, 0.0))
    res = sim.simulate(model, sim.straight(model, base), base=base, **SHARED)
    ke = np.asarray(res.kinetic_energy)
    assert ke.max() > 0.01
    assert ke[-1] < 1e-6 * ke.max()
    # Energy decays overall: each second's peak is below the previous second's.
    peaks = ke.reshape(-1, 10).max(axis=1)
    assert np.all(np.diff(peaks[1:]) < 0)
    x = np.asarray(res.positions[-1])
    seg = model.segment_length
    hang = x[1] + np.outer(np.arange(0, 16), [0.0, 0.0, -seg])
    np.testing.assert_allclose(x[1:], hang, atol=2e-3)


def test_cantilever_deflection_matches_beam_theory():
    # Short stiff cantilever, clamped horizontally: small-deflection Euler-Bernoulli
    # theory gives the tip deflection q L^4 / (8 EI) under its own weight q = rho g.
    length, ei, rho = 0.3, 0.2, 0.1
    model = CableModel(length=length, n_segments=16, bending_stiffness=ei, linear_density=rho,
                       damping=8.0)
    base = BaseTrajectory.fixed((0.0, 0.0, 0.0), direction=(1.0, 0.0, 0.0))
    res = sim.simulate(model, sim.straight(model, base), base=base,
                       **dict(SHARED, dt=0.04))
    # The clamp holds the tangent of the first segment, i.e. at its midpoint.
    span = length - 0.5 * model.segment_length
    expected = rho * G * span**4 / (8 * ei)
    tip = -float(res.positions[-1, -1, 2])
    assert float(res.kinetic_energy[-1]) < 1e-8
    assert abs(tip / expected - 1.0) < 0.15, (tip, expected)


def test_table_keeps_nodes_above_plane_and_cable_lies_on_it():
    # Held horizontally 15 cm above the table, the cable falls, drapes over the edge of
    # its own hang and lies flat beyond it.
    model = CableModel(length=0.6, n_segments=16, table_height=0.0, damping=1.0,
                       bending_stiffness=1e-4)
    base = BaseTrajectory.fixed((0.0, 0.0, 0.15), direction=(1.0, 0.0, 0.0))
    res = sim.simulate(model, sim.straight(model, base), base=base, dt=0.04, **TABLE)
    z = np.asarray(res.positions[..., 2])
    assert z.min() >= model.radius - 1e-6
    on_table = np.abs(z[-1] - model.radius) < 1e-3
    assert on_table.sum() >= 8  # most of the 0.45 m beyond the drop lies flat
    assert float(res.kinetic_energy[-1]) < 1e-4 * float(res.kinetic_energy.max())
    rel = np.abs(_total_length(res.positions) / model.length - 1.0)
    assert rel.max() < 0.01


@pytest.mark.parametrize("mu, slides", [(0.5, False), (0.1, True)])
def test_table_friction_holds_below_the_cone_and_slides_above(mu, slides):
    # The cable lies on the table; a sideways gravity component of 0.3 g pulls it. Coulomb
    # friction holds it when mu > 0.3 and lets it swing round the base when mu < 0.3.
    model = CableModel(length=0.4, n_segments=16, table_height=0.0, friction=mu,
                       gravity=(0.0, 0.3 * G, -G), bending_stiffness=1e-4)
    base = BaseTrajectory.fixed((0.0, 0.0, model.radius), direction=(1.0, 0.0, 0.0))
    res = sim.simulate(model, sim.straight(model, base), base=base, dt=0.01, **TABLE)
    drift = float(jnp.linalg.norm(res.positions[-1, -1] - res.positions[0, -1]))
    assert (drift > 0.05) if slides else (drift < 2e-3), drift


def test_jit_and_vmap_agree_and_runs_are_deterministic():
    model = CableModel(length=0.5, n_segments=8)
    key = jax.random.PRNGKey(7)
    base = sim.random_base(key, 3, n_waves=1)
    imp = sim.random_impulses(key, 3, duration=0.3)
    x0 = sim.straight(model, base)
    kw = dict(n_frames=20, dt=0.02, substeps=5)
    batch = sim.simulate(model, x0, base=base, impulses=imp, **kw)
    again = sim.simulate(model, x0, base=base, impulses=imp, **kw)
    np.testing.assert_array_equal(batch.positions, again.positions)
    for e in range(3):
        pick = lambda a: a[e]  # noqa: E731
        one = sim.simulate(model, x0[e], base=jax.tree.map(pick, base),
                           impulses=jax.tree.map(pick, imp), **kw)
        assert one.positions.shape == (20, 9, 3)
        np.testing.assert_allclose(one.positions, batch.positions[e], atol=2e-5)
        np.testing.assert_allclose(one.kinetic_energy, batch.kinetic_energy[e], rtol=1e-3,
                                   atol=1e-8)
    jitted = jax.jit(lambda x: sim.simulate(model, x, base=base, impulses=imp, **kw).positions)
    np.testing.assert_allclose(jitted(x0), batch.positions, atol=2e-5)
    # Same key, same episodes; another key, other episodes.
    b2 = sim.random_base(key, 3, n_waves=1)
    assert all(np.array_equal(a, b) for a, b in zip(base, b2))
    b3 = sim.random_base(jax.random.PRNGKey(8), 3, n_waves=1)
    assert not np.allclose(base.wave_amplitude, b3.wave_amplitude)


def test_shared_impulse_kicks_the_tip():
    # Same shapes as the single-episode runs above (K = 2 impulses), to share a compile.
    model = CableModel(length=0.5, n_segments=8, damping=0.0)
    imp = Impulses(jnp.array([0.0, jnp.inf]), jnp.array([[0.01, 0.0, 0.0], [1.0, 1.0, 1.0]]))
    x0 = sim.straight(model)
    kw = dict(n_frames=20, dt=0.02, substeps=5)
    res = sim.simulate(model, x0, impulses=imp, **kw)
    still = sim.simulate(model, x0, impulses=imp._replace(times=jnp.full((2,), jnp.inf)), **kw)
    # x momentum: the clamp can only take it out through the chain, so the tip swings out
    # along +x while the unkicked cable hangs still.
    assert float(res.positions[2, -1, 0]) > 0.005
    assert float(res.positions[:, :, 1].std()) < 1e-6
    np.testing.assert_allclose(still.positions[..., :2], 0.0, atol=1e-6)


def test_impulse_gives_its_momentum_to_the_grip():
    # No gravity, no tension: a sideways impulse on a straight cable is not resisted to
    # first order (the clamp only reacts through the chain's rotation), so the free
    # nodes' centre of mass moves at exactly J / M, and the nodes within impulse_span of
    # the end move together.
    model = CableModel(length=0.5, n_segments=8, damping=0.0, gravity=(0.0, 0.0, 0.0),
                       bending_stiffness=1e-9, impulse_span=0.2)
    j = 0.002
    imp = Impulses(jnp.array([0.0, jnp.inf]), jnp.array([[j, 0.0, 0.0], [1.0, 1.0, 1.0]]))
    res = sim.simulate(model, sim.straight(model), impulses=imp, n_frames=20, dt=0.02,
                       substeps=5)
    m = np.full(9, model.linear_density * model.segment_length)
    m[-1] *= 0.5
    m[:2] = 0.0  # clamped
    for k in (1, 3):
        xcm = float((m * np.asarray(res.positions[k, :, 0])).sum() / m.sum())
        np.testing.assert_allclose(xcm, j / m.sum() * k * 0.02, rtol=1e-4)
    grip = np.asarray(res.positions[1, 5:, 0])  # s >= 0.3 m
    np.testing.assert_allclose(grip, grip[-1], rtol=2e-3)
    assert float(res.positions[1, 3, 0]) < 1e-3 * float(grip[-1])


def test_rotvec_to_matrix_matches_scipy(rng):
    r = rng.normal(size=(20, 3)) * rng.uniform(0, 3, size=(20, 1))
    r[0] = 0.0
    r[1] = [1e-7, 0, 0]
    got = np.asarray(sim.rotvec_to_matrix(jnp.asarray(r, jnp.float32)))
    np.testing.assert_allclose(got, Rotation.from_rotvec(r).as_matrix(), atol=1e-5)
    d = jnp.array([[0.0, 0, -1], [0, 0, 1], [1, 1, 0], [0.2, -0.3, 0.9]])
    z = np.asarray(sim.rotvec_to_matrix(sim._rotvec_from_z(d)))[:, :, 2]
    np.testing.assert_allclose(z, d / np.linalg.norm(d, axis=1, keepdims=True), atol=1e-6)


def test_base_trajectory_min_jerk_waypoints_and_smooth_start():
    times = jnp.array([0.0, 1.0, 2.5])
    pos = jnp.array([[0.0, 0, 1], [0.2, 0, 1], [0.2, 0.3, 0.8]])
    rv = jnp.array([[np.pi, 0, 0], [np.pi, 0.3, 0], [np.pi, 0.3, 0.5]])
    base = BaseTrajectory.waypoints(times, pos, rv, wave_amplitude=jnp.array([[0.05, 0, 0]]),
                                    wave_frequency=jnp.array([2.0]),
                                    wave_phase=jnp.array([[0.5, 0, 0]]), ramp_time=0.5)
    noise_free = base._replace(wave_amplitude=jnp.zeros((1, 3)))
    for k in range(3):
        p, r = sim.base_pose(noise_free, times[k])
        np.testing.assert_allclose(p, pos[k], atol=1e-6)
        np.testing.assert_allclose(r, Rotation.from_rotvec(rv[k]).as_matrix(), atol=1e-5)
    # Zero velocity at the waypoints (minimum jerk) and at the start, waves included.
    f = lambda t: sim.base_pose(base, t)[0]  # noqa: E731
    for t in (0.0, 1.0):
        v = jax.jacfwd(f)(jnp.float32(t)) if t == 0.0 else jax.jacfwd(
            lambda t: sim.base_pose(noise_free, t)[0])(jnp.float32(t))
        np.testing.assert_allclose(v, 0.0, atol=1e-5)
    # Midway the move is halfway (minimum jerk is symmetric).
    p, _ = sim.base_pose(noise_free, jnp.float32(0.5))
    np.testing.assert_allclose(p, 0.5 * (pos[0] + pos[1]), atol=1e-6)


def test_from_curve_resamples_a_helix_by_arc_length():
    model = CableModel(length=1.0, n_segments=32)
    a, c = 0.1, 0.05  # radius, pitch / (2 pi)
    speed = np.hypot(a, c)
    u = np.linspace(0, 1.0 / speed, 2001)
    helix = np.stack([a * np.cos(u), a * np.sin(u), c * u], -1)
    nodes = np.asarray(sim.from_curve(helix[None], model))[0]
    s = model.node_arclengths
    truth = np.stack([a * np.cos(s / speed), a * np.sin(s / speed), c * s / speed], -1)
    np.testing.assert_allclose(nodes, truth, atol=2e-5)
    with pytest.raises(ValueError, match="length"):
        sim.from_curve(helix * 1.1, model)


def test_markers_at_material_arc_lengths():
    model = CableModel(length=1.0, n_segments=16)
    x = sim.straight(model)  # hanging down from the origin
    arcs = jnp.linspace(0, 1.0, 7)
    m = sim.markers_at(x[None, None], arcs, model)
    assert m.shape == (1, 1, 7, 3)
    np.testing.assert_allclose(m[0, 0], np.stack([0 * arcs, 0 * arcs, -arcs], -1), atol=1e-6)
    nodes = sim.markers_at(x, jnp.asarray(model.node_arclengths), model)
    np.testing.assert_allclose(nodes, x, atol=1e-6)


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(init=np.zeros((5, 3))), "shape"),
        (dict(n_frames=0), "n_frames"),
        (dict(model=CableModel(n_segments=8, table_height=0.5)), "inside the table"),
        (dict(substeps=0), "substeps"),
        (dict(model=CableModel(n_segments=8, length=-1.0)), "length"),
        (dict(base=sim.random_base(jax.random.PRNGKey(0), 2),
              impulses=sim.random_impulses(jax.random.PRNGKey(0), 3)), "disagree"),
    ],
)
def test_simulate_rejects_bad_input(kwargs, match):
    model = kwargs.pop("model", CableModel(n_segments=8))
    args = dict(init=np.zeros((9, 3)), n_frames=2)
    args.update(kwargs)
    with pytest.raises(ValueError, match=match):
        sim.simulate(model, **args)


def test_observe_places_markers_on_the_recording():
    from dlojax.sensor import TrackerModel
    from dlojax.spec import DLOSpec

    model = CableModel(length=1.0, n_segments=8)
    x0 = sim.straight(model)
    res = sim.simulate(model, x0, n_frames=20, dt=0.02, substeps=5,
                       impulses=Impulses(jnp.array([0.0, jnp.inf]),
                                         jnp.array([[0.01, 0.0, 0.0], [0.0, 0.0, 0.0]])))
    spec = DLOSpec(n_markers=5, spacing=0.25)
    obs, markers = sim.observe(jax.random.PRNGKey(0), res, spec, model,
                               TrackerModel(noise_std=0.0, n_ghosts=1))
    assert markers.shape == (20, 5, 3)
    assert obs.points.shape == (20, 5 + 1 + 2, 3) and obs.order.shape == (20, 5)
    # Markers at 0, 0.25, ... are nodes 0, 2, 4, 6, 8.
    np.testing.assert_allclose(markers, res.positions[:, ::2], atol=1e-6)
    rows = np.take_along_axis(np.asarray(obs.points), np.asarray(obs.order)[..., None], 1)
    vis = np.asarray(obs.visible)
    np.testing.assert_allclose(rows[vis], np.asarray(markers)[vis], atol=1e-6)
    with pytest.raises(ValueError, match="span"):
        sim.observe(jax.random.PRNGKey(0), res, DLOSpec(n_markers=5, spacing=0.3), model)


def test_limp_cable_lies_in_loops_and_stiff_one_springs_open():
    # Spirals and serpentines from dlojax.shapes laid on the table: a limp cable stays as
    # laid (friction holds it), a stiff one's elastic energy unwinds it.
    from dlojax import shapes

    drift = {}
    for ei in (1e-5, 5e-3):
        model = CableModel(table_height=0.0, bending_stiffness=ei)
        curve = shapes.loops(jax.random.PRNGKey(0), 2, table_height=model.radius)
        res = sim.simulate(model, sim.from_curve(curve, model), dt=0.01, **TABLE)
        assert float(res.positions[:, 1:, :, 2].min()) >= model.radius - 1e-6
        assert np.abs(_total_length(res.positions) - 1.0).max() < 0.01
        drift[ei] = float(jnp.linalg.norm(res.positions[:, -1] - res.positions[:, 0],
                                          axis=-1).max())
    assert drift[1e-5] < 0.015 and drift[5e-3] > 0.1, drift
