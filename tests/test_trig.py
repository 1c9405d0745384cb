"""endostate.physics.trig against numpy's sine and cosine."""

import jax
import jax.numpy as jnp
import numpy as np

import endostate  # noqa: F401  (float64)
from endostate.physics import trig


def test_sincos_matches_numpy_on_the_chains_range_and_far_beyond():
    # [-10, 10] rad densely (the chain's angles are below 10 rad): within 2.3e-16
    # absolute (one ulp of 1 is 2.2e-16); up to 1e5 rad within 3 ulp of numpy's
    x = np.linspace(-10.0, 10.0, 400_001)
    s, c = jax.jit(trig.sincos)(x)
    assert np.max(np.abs(np.asarray(s) - np.sin(x))) <= 2.3e-16
    assert np.max(np.abs(np.asarray(c) - np.cos(x))) <= 2.3e-16
    y = np.random.default_rng(0).uniform(-1e5, 1e5, 200_000)
    s, c = jax.jit(trig.sincos)(y)
    assert np.max(np.abs(np.asarray(s) - np.sin(y)) / np.spacing(np.abs(np.sin(y)))) <= 3
    assert np.max(np.abs(np.asarray(c) - np.cos(y)) / np.spacing(np.abs(np.cos(y)))) <= 3


def test_sincos_quadrants_exactly_and_nan_outside_its_range():
    k = np.arange(-8, 9)
    s, c = trig.sincos(jnp.asarray(k * np.pi / 2))
    np.testing.assert_allclose(np.asarray(s), np.sin(k * np.pi / 2), atol=1e-15)
    np.testing.assert_allclose(np.asarray(c), np.cos(k * np.pi / 2), atol=1e-15)
    s, c = trig.sincos(jnp.array([np.nan, np.inf, -np.inf, 1e300, 2 * trig.MAX_ABS_RAD]))
    assert np.all(np.isnan(np.asarray(s))) and np.all(np.isnan(np.asarray(c)))
    # signed zeros as numpy's: sin(-0) = -0, and tiny angles exactly
    s, c = trig.sincos(jnp.array([-0.0, 0.0, -1e-300, 1e-300]))
    np.testing.assert_array_equal(np.signbit(np.asarray(s)), [True, False, True, False])
    np.testing.assert_array_equal(np.asarray(s), [-0.0, 0.0, -1e-300, 1e-300])
    np.testing.assert_array_equal(np.asarray(c), 1.0)
    s, c = trig.sincos(jnp.array([trig.MAX_ABS_RAD]))
    np.testing.assert_allclose([float(s[0]), float(c[0])],
                               [np.sin(trig.MAX_ABS_RAD), np.cos(trig.MAX_ABS_RAD)], atol=1e-9)


def test_sincos_derivatives_are_the_pair():
    x = jnp.linspace(-4.0, 4.0, 9)
    ds = jax.vmap(jax.grad(trig.sin))(x)
    dc = jax.vmap(jax.grad(trig.cos))(x)
    s, c = trig.sincos(x)
    np.testing.assert_array_equal(np.asarray(ds), np.asarray(c))
    np.testing.assert_array_equal(np.asarray(dc), np.asarray(-s))
