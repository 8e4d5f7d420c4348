"""MLP against a numpy forward pass, and gradients."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.test_util import check_grads

from facejax.nn import mlp

X = np.random.default_rng(0).standard_normal((3, 2, 5)).astype(np.float32)


def _np(tree):
    return jax.tree_util.tree_map(lambda a: np.asarray(a, np.float64), tree)


def test_mlp_matches_numpy():
    p = mlp.init(jax.random.PRNGKey(0), [5, 7, 4, 3])
    assert [l["w"].shape for l in p["layers"]] == [(5, 7), (7, 4), (4, 3)]
    y = mlp.apply(p, jnp.asarray(X), activation="relu", final_activation="tanh")
    h = X.astype(np.float64)
    q = _np(p)["layers"]
    h = np.maximum(h @ q[0]["w"] + q[0]["b"], 0)
    h = np.maximum(h @ q[1]["w"] + q[1]["b"], 0)
    ref = np.tanh(h @ q[2]["w"] + q[2]["b"])
    assert y.shape == (3, 2, 3) and y.dtype == jnp.float32
    np.testing.assert_allclose(y, ref, rtol=1e-5, atol=1e-6)


def test_mlp_equalized_and_no_bias():
    p = mlp.init(jax.random.PRNGKey(1), [5, 6, 2], equalized=True, lr_mul=0.01, bias=False)
    assert all("b" not in l for l in p["layers"])
    y = mlp.apply(p, jnp.asarray(X), activation="leaky_relu", equalized=True, lr_mul=0.01)
    q = _np(p)["layers"]
    h = X.astype(np.float64) @ (q[0]["w"] * 0.01 / np.sqrt(5))
    h = np.where(h >= 0, h, 0.2 * h)
    ref = h @ (q[1]["w"] * 0.01 / np.sqrt(6))
    np.testing.assert_allclose(y, ref, rtol=1e-5, atol=1e-6)


def test_mlp_gradients_finite_difference():
    with jax.enable_x64(True):
        x = jnp.asarray(X[:, 0].astype(np.float64))
        p = mlp.init(jax.random.PRNGKey(0), [5, 4, 2], dtype=jnp.float64)
        check_grads(jax.jit(lambda p, x: mlp.apply(p, x, activation="gelu")), (p, x), order=1, modes=["rev"])
        assert mlp.apply(p, x).dtype == jnp.float64


def test_mlp_validation():
    with pytest.raises(ValueError, match="at least"):
        mlp.init(jax.random.PRNGKey(0), [5])
    with pytest.raises(ValueError, match=r"\(\.\.\., 5\)"):
        mlp.apply(mlp.init(jax.random.PRNGKey(0), [5, 2]), jnp.zeros((2, 4)))
