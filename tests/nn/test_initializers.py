"""Initialisers: variance and bounds on a big sample, within a statistical tolerance."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from facejax.nn import initializers as ini

N = (1000, 1000)  # 1e6 draws: relative s.e. of the sample variance <= sqrt(2/n) = 0.14%
FAN_IN, FAN_OUT = 300, 700


@pytest.mark.parametrize("name,var,bound", [
    ("glorot_uniform", 2 / (FAN_IN + FAN_OUT), np.sqrt(6 / (FAN_IN + FAN_OUT))),
    ("glorot_normal", 2 / (FAN_IN + FAN_OUT), None),
    ("he_normal", 2 / FAN_IN, None),
    ("he_uniform", 2 / FAN_IN, np.sqrt(6 / FAN_IN)),
])
def test_variance_and_bounds(name, var, bound):
    w = ini.get(name)(jax.random.PRNGKey(0), N, FAN_IN, FAN_OUT)
    assert w.shape == N and w.dtype == jnp.float32
    w = np.asarray(w, np.float64)
    # 1% is > 7 standard errors of the variance estimate, and the mean is within 5 s.e. of 0.
    np.testing.assert_allclose(w.var(), var, rtol=0.01)
    assert abs(w.mean()) < 5 * np.sqrt(var / w.size)
    # Kurtosis tells the two families apart: 1.8 for a uniform, 3 for a Gaussian (s.e. ~0.01 here).
    kurt = np.mean((w - w.mean()) ** 4) / w.var() ** 2
    if bound is not None:
        assert np.abs(w).max() <= bound and np.abs(w).max() > 0.999 * bound
        assert abs(kurt - 1.8) < 0.05
    else:
        assert abs(kurt - 3.0) < 0.1


@pytest.mark.parametrize("first", [True, False])
def test_siren_uniform_variance(first):
    bound = 1 / FAN_IN if first else np.sqrt(6 / FAN_IN) / 30.0
    w = np.asarray(ini.siren_uniform(jax.random.PRNGKey(1), N, FAN_IN, FAN_OUT, first=first), np.float64)
    np.testing.assert_allclose(w.var(), bound ** 2 / 3, rtol=0.01)  # U(-a, a) has variance a^2/3
    assert np.abs(w).max() <= bound


def test_dtype_zeros_and_lookup():
    assert ini.glorot_uniform(jax.random.PRNGKey(0), (3, 4), 3, 4).dtype == jnp.float32
    assert ini.he_normal(jax.random.PRNGKey(0), (3, 4), 3, 4, jnp.bfloat16).dtype == jnp.bfloat16
    np.testing.assert_array_equal(ini.zeros(None, (2, 3), 2, 3), np.zeros((2, 3)))
    assert ini.get("glorot") is ini.glorot_uniform and ini.get("he") is ini.he_normal
    assert ini.get(ini.he_uniform) is ini.he_uniform
    with pytest.raises(ValueError, match="unknown initialiser"):
        ini.get("orthogonal-ish")


def test_trunc_normal_bounds_and_variance():
    w = np.asarray(ini.get("trunc_normal")(jax.random.PRNGKey(0), (200_000,), 3, 3))
    assert np.abs(w).max() <= 0.04 + 1e-7
    # variance of a standard normal truncated to [-2, 2]: 1 - 2*2*phi(2)/(2*Phi(2) - 1)
    phi, Phi = np.exp(-2.0) / np.sqrt(2 * np.pi), 0.5 * (1 + math.erf(2 / np.sqrt(2)))
    np.testing.assert_allclose(w.var(), 0.02 ** 2 * (1 - 4 * phi / (2 * Phi - 1)), rtol=0.02)
