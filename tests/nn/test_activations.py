"""Activations: known values, formulas, gradients and the name lookup."""

import functools
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.test_util import check_grads

from facejax.nn import activations as act

X = np.linspace(-4, 4, 33).astype(np.float32)


def test_relu_and_leaky_relu_values():
    np.testing.assert_array_equal(act.relu(jnp.asarray(X)), np.maximum(X, 0))
    np.testing.assert_allclose(act.leaky_relu(jnp.asarray(X)), np.where(X >= 0, X, 0.2 * X), rtol=1e-6)
    np.testing.assert_allclose(act.leaky_relu(jnp.asarray(X), 0.01), np.where(X >= 0, X, 0.01 * X), rtol=1e-6)


def test_gelu_known_values():
    # x Phi(x): Phi(1) = 0.841344746..., Phi(-1) = 0.158655254..., Phi(2) = 0.977249868...
    got = np.asarray(act.gelu(jnp.array([0.0, 1.0, -1.0, 2.0])))
    np.testing.assert_allclose(got, [0.0, 0.8413447460685429, -0.15865525393145707, 1.9544997361036416],
                               rtol=1e-6, atol=1e-7)
    ref = np.array([0.5 * v * (1 + math.erf(v / math.sqrt(2))) for v in X.astype(np.float64)])
    np.testing.assert_allclose(act.gelu(jnp.asarray(X)), ref, rtol=1e-5, atol=1e-6)


def test_gelu_tanh_formula_and_closeness():
    x = X.astype(np.float64)
    ref = 0.5 * x * (1 + np.tanh(np.sqrt(2 / np.pi) * (x + 0.044715 * x ** 3)))
    np.testing.assert_allclose(act.gelu(jnp.asarray(X), approximate=True), ref, rtol=1e-5, atol=1e-6)
    np.testing.assert_array_equal(act.gelu_tanh(jnp.asarray(X)), act.gelu(jnp.asarray(X), approximate=True))
    # The tanh form is a good but not exact fit (max error ~4.7e-4 here): it must differ, a little.
    diff = np.abs(np.asarray(act.gelu_tanh(jnp.asarray(X))) - np.asarray(act.gelu(jnp.asarray(X))))
    assert 1e-5 < diff.max() < 1e-3


def test_sine():
    np.testing.assert_allclose(act.sine(jnp.asarray(X)), np.sin(30.0 * X.astype(np.float64)), rtol=1e-4, atol=1e-4)
    np.testing.assert_allclose(act.sine(jnp.asarray(X), omega0=1.0), np.sin(X), rtol=1e-6, atol=1e-6)


def test_activation_gradients_finite_difference():
    with jax.enable_x64(True):
        x = jnp.asarray(np.array([-1.7, -0.3, 0.4, 2.1]))  # away from relu's kink
        fns = (act.relu, act.leaky_relu, act.gelu, act.gelu_tanh, act.sine)
        check_grads(jax.jit(lambda x: [f(x) for f in fns]), (x,), order=1, modes=["rev"])
        assert act.gelu(x).dtype == jnp.float64


def test_get():
    assert act.get("relu") is act.relu and act.get("gelu") is act.gelu and act.get("gelu_tanh") is act.gelu_tanh
    assert act.get("leaky_relu") is act.leaky_relu and act.get("sine") is act.sine
    assert act.get(None) is act.identity and act.get("linear") is act.identity
    fn = functools.partial(act.leaky_relu, slope=0.01)
    assert act.get(fn) is fn
    with pytest.raises(ValueError, match="unknown activation"):
        act.get("swishy")
