"""The cable's weight (dlojax.load): analytic centres of mass, point masses, rigid motion,
gradients, batches, and what the boundary refuses."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from _synth import random_rotation
from jax.test_util import check_grads

from dlojax.load import GRAVITY, centre_of_mass, weight


def _arc(theta, r=0.5, s=257):
    """A circular arc of half-angle ``theta`` about the x axis, centre at the origin."""
    t = np.linspace(-theta, theta, s)
    return np.stack([r * np.cos(t), r * np.sin(t), 0 * t], -1)


def _helix(r, c, turn, s=2001):
    t = np.linspace(0.0, turn, s)
    return np.stack([r * np.cos(t), r * np.sin(t), c * t], -1)


def test_a_straight_line_weighs_at_its_midpoint_and_levers_on_the_clamp():
    s = np.linspace(0.0, 0.8, 9)
    d = np.array([1.0, 2.0, 2.0]) / 3.0
    line = 0.1 + s[:, None] * d  # 0.8 m, starting at (0.1, 0.1, 0.1)
    w = weight(line, density=0.2)
    np.testing.assert_allclose(w.centre_of_mass, 0.1 + 0.4 * d, atol=1e-6)
    np.testing.assert_allclose(w.mass, 0.16, rtol=1e-6)
    np.testing.assert_allclose(w.force, 0.16 * np.array(GRAVITY), rtol=1e-6)
    # the weight acts 0.4 m along the line from the clamp
    np.testing.assert_allclose(w.moment, np.cross(0.4 * d, 0.16 * np.array(GRAVITY)),
                               atol=1e-6)


@pytest.mark.parametrize("theta", [0.3, 1.2, np.pi - 0.2])
def test_a_circular_arc_has_its_centroid_at_r_sin_theta_over_theta(theta):
    r = 0.5
    com = np.asarray(centre_of_mass(_arc(theta, r)))
    h = 2 * theta / 256  # the chord's sagitta bounds the polyline's error: r h^2 / 8
    np.testing.assert_allclose(com, [r * np.sin(theta) / theta, 0.0, 0.0], atol=r * h * h / 4)


def test_a_helix_has_its_analytic_centroid():
    r, c, turn = 0.1, 0.05, 3 * np.pi  # one and a half turns
    com = np.asarray(centre_of_mass(jnp.asarray(_helix(r, c, turn), jnp.float32)))
    want = [r * np.sin(turn) / turn, r * (1 - np.cos(turn)) / turn, c * turn / 2]
    np.testing.assert_allclose(com, want, atol=2e-6)


def test_point_masses_sit_at_their_arc_lengths():
    s = np.linspace(0.0, 1.0, 5)
    line = np.stack([s, 0 * s, 0 * s], -1)
    # 0.1 kg of cable at x = 0.5, 0.3 kg at x = 0.25 and 0.1 kg at the far end
    w = weight(line, density=0.1, point_masses=[0.3, 0.1], point_arclengths=[0.25, 1.0])
    np.testing.assert_allclose(w.mass, 0.5, rtol=1e-6)
    np.testing.assert_allclose(w.centre_of_mass[0], (0.05 + 0.075 + 0.1) / 0.5, rtol=1e-6)
    # beyond the curve: at its end; point masses alone, no cable
    only = centre_of_mass(line, density=0.0, point_masses=[1.0], point_arclengths=[3.0])
    np.testing.assert_allclose(only, [1.0, 0.0, 0.0], atol=1e-6)


def test_rigid_motion_moves_the_centre_and_turns_the_load(rng):
    curve = jnp.asarray(_helix(0.1, 0.05, 4.0, s=65), jnp.float32)
    q, t = random_rotation(rng), rng.normal(size=3)
    w = weight(curve, 0.3, point_masses=[0.02], point_arclengths=[0.1])
    g = q @ np.array(GRAVITY)  # the world turned with the cable
    moved = weight(jnp.asarray(np.asarray(curve) @ q.T + t, jnp.float32), 0.3, gravity=g,
                   point_masses=[0.02], point_arclengths=[0.1])
    np.testing.assert_allclose(moved.centre_of_mass, q @ np.asarray(w.centre_of_mass) + t,
                               atol=1e-5)
    np.testing.assert_allclose(moved.mass, w.mass, rtol=1e-5)
    np.testing.assert_allclose(moved.force, q @ np.asarray(w.force), atol=1e-5)
    np.testing.assert_allclose(moved.moment, q @ np.asarray(w.moment), atol=1e-5)


def test_a_batch_is_its_frames_one_by_one_and_jits(rng):
    curves = jnp.asarray(rng.normal(size=(5, 17, 3)).cumsum(1) * 0.05, jnp.float32)
    clamps = jnp.asarray(rng.normal(size=(5, 3)), jnp.float32)
    batch = weight(curves, 0.1, clamp=clamps)
    for i in range(5):
        one = weight(curves[i], 0.1, clamp=clamps[i])
        for a, b in zip(batch, one, strict=True):
            np.testing.assert_allclose(a[i], b, rtol=1e-6, atol=1e-7)
    jitted = jax.jit(lambda c, d: weight(c, d))(curves, 0.1)
    np.testing.assert_allclose(jitted.moment, weight(curves, 0.1).moment, rtol=1e-6)
    assert batch.centre_of_mass.shape == (5, 3) and batch.mass.shape == (5,)
    assert batch.centre_of_mass.dtype == jnp.float32
    assert weight(curves[:0], 0.1).force.shape == (0, 3)  # no frames, no error


def test_gradients_are_right_and_finite_where_the_curve_degenerates(rng):
    curve = jnp.asarray(_helix(0.1, 0.05, 2.0, s=9))
    masses, at = jnp.array([0.05, 0.02]), jnp.array([0.05, 0.2])

    def f(c, d, m, g):
        w = weight(c, d, gravity=g, point_masses=m, point_arclengths=at)
        return jnp.sum(w.centre_of_mass * jnp.array([1.0, 2.0, 3.0])) + jnp.sum(w.moment)

    with jax.enable_x64(True):
        args = (jnp.asarray(curve, jnp.float64), jnp.float64(0.3), masses.astype(jnp.float64),
                jnp.asarray(GRAVITY, jnp.float64))
        check_grads(f, args, order=1, modes=("fwd", "rev"), atol=1e-5, rtol=1e-5, eps=1e-6)
    # two samples in one place and a curve with no length: no NaN in the gradient
    dup = curve.at[3].set(curve[4])
    point = jnp.zeros((4, 3))
    for c, d in ((dup, 0.3), (point, 0.0)):
        g = jax.grad(lambda c, d=d: jnp.sum(centre_of_mass(c, d)))(c)
        assert np.all(np.isfinite(np.asarray(g)))
    np.testing.assert_allclose(centre_of_mass(point + 1.0, 0.0), [1.0, 1.0, 1.0])


@pytest.mark.parametrize("kw, message", [
    (dict(curve=np.zeros((4, 1, 3))), "S >= 2"),
    (dict(curve=np.zeros((4, 5, 2))), "shape"),
    (dict(density=-1.0), "density"),
    (dict(density=np.ones(3)), "density"),
    (dict(gravity=(0.0, -9.81)), "gravity"),
    (dict(clamp=np.zeros((2, 3))), "clamp"),
    (dict(point_masses=[0.1]), "together"),
    (dict(point_masses=[-0.1], point_arclengths=[0.2]), ">= 0"),
    (dict(point_masses=[0.1, 0.2], point_arclengths=[0.2]), "shape"),
])
def test_the_boundary_refuses_what_it_cannot_weigh(kw, message):
    kw = {"curve": np.zeros((4, 5, 3)), **kw}
    with pytest.raises(ValueError, match=message):
        weight(**kw)
