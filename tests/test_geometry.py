import jax
import jax.numpy as jnp
import numpy as np
from jax.test_util import check_grads

from dlojax.geometry import safe_arccos, safe_div, safe_norm, safe_normalize, sinc_arc


def test_values_match_numpy():
    x = np.array([[3.0, 4.0, 0.0], [0.0, 0.0, 0.0], [1.0, -2.0, 2.0]])
    np.testing.assert_allclose(safe_norm(jnp.asarray(x)), np.linalg.norm(x, axis=-1), rtol=1e-6)
    u = safe_normalize(jnp.asarray(x))
    np.testing.assert_allclose(u[0], [0.6, 0.8, 0.0], rtol=1e-6)
    np.testing.assert_array_equal(u[1], 0.0)
    t = np.linspace(-3.0, 3.0, 61)
    np.testing.assert_allclose(sinc_arc(jnp.asarray(t)), np.sinc(t / np.pi), rtol=1e-5, atol=1e-7)
    np.testing.assert_allclose(safe_div(jnp.array([1.0, 1.0]), jnp.array([4.0, 0.0])), [0.25, 0.0])


def test_gradients_finite_at_degenerate_points():
    zero = jnp.zeros(3)
    for f in (lambda v: safe_norm(v), lambda v: jnp.sum(safe_normalize(v))):
        g = jax.grad(f)(zero)
        assert np.all(np.isfinite(g))
    assert np.isfinite(jax.grad(sinc_arc)(0.0))
    np.testing.assert_allclose(jax.grad(sinc_arc)(0.0), 0.0, atol=1e-7)
    assert np.isfinite(jax.grad(safe_arccos)(1.0))
    assert np.isfinite(jax.grad(lambda d: safe_div(1.0, d))(0.0))


def test_gradients_match_finite_differences():
    v = jnp.array([0.3, -0.2, 0.5])
    check_grads(safe_norm, (v,), order=1, modes=("rev",), atol=1e-2, rtol=1e-2)
    check_grads(safe_normalize, (v,), order=1, modes=("rev",), atol=1e-2, rtol=1e-2)
    check_grads(sinc_arc, (jnp.array([1e-5, 0.7, 2.0]),), order=1, modes=("rev",), atol=1e-2)
