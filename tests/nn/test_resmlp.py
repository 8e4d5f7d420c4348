"""Residual FC blocks (both forms, optional pre-norm) and stacks against numpy, and gradients."""

import functools
from math import erf, sqrt

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.test_util import check_grads

from facejax.nn import activations, resmlp

X = np.random.default_rng(0).standard_normal((3, 2, 5)).astype(np.float32)


def _np(tree):
    return jax.tree_util.tree_map(lambda a: np.asarray(a, np.float64), tree)


def _gelu(v):
    return 0.5 * v * (1 + np.vectorize(erf)(v / sqrt(2)))


@pytest.mark.parametrize("norm", [False, True])
def test_resmlp_single_layer_form(norm):
    # The thesis's residual FC layer: x + act(W x + c).
    p = resmlp.init(jax.random.PRNGKey(2), 5, norm=norm)
    p["fc"]["b"] = jnp.full((5,), 0.1)
    slope01 = functools.partial(activations.leaky_relu, slope=0.01)
    y = resmlp.apply(p, jnp.asarray(X), activation=slope01)
    x = X.astype(np.float64)
    h = (x - x.mean(-1, keepdims=True)) / np.sqrt(x.var(-1, keepdims=True) + 1e-5) if norm else x
    q = _np(p)
    z = h @ q["fc"]["w"] + q["fc"]["b"]
    np.testing.assert_allclose(y, x + np.where(z >= 0, z, 0.01 * z), rtol=1e-5, atol=1e-5)
    assert set(p) == ({"fc", "norm"} if norm else {"fc"})


def test_resmlp_two_layer_form_and_stack():
    p = resmlp.init(jax.random.PRNGKey(3), 5, hidden=8)
    assert p["fc1"]["w"].shape == (5, 8) and p["fc2"]["w"].shape == (8, 5)
    q = _np(p)
    x = X.astype(np.float64)
    ref = x + _gelu(x @ q["fc1"]["w"] + q["fc1"]["b"]) @ q["fc2"]["w"] + q["fc2"]["b"]
    np.testing.assert_allclose(resmlp.apply(p, jnp.asarray(X)), ref, rtol=1e-5, atol=1e-5)

    s = resmlp.stack_init(jax.random.PRNGKey(4), 5, 3)
    assert len(s["blocks"]) == 3
    h = x
    for b in _np(s)["blocks"]:
        h = h + _gelu(h @ b["fc"]["w"] + b["fc"]["b"])
    np.testing.assert_allclose(resmlp.stack_apply(s, jnp.asarray(X)), h, rtol=1e-5, atol=1e-5)


def test_resmlp_gradients_finite_difference():
    with jax.enable_x64(True):
        x = jnp.asarray(X[:, 0].astype(np.float64))
        r = resmlp.stack_init(jax.random.PRNGKey(1), 5, 2, hidden=3, norm=True, dtype=jnp.float64)
        check_grads(jax.jit(resmlp.stack_apply), (r, x), order=1, modes=["rev"])
        assert resmlp.stack_apply(r, x).dtype == jnp.float64


def test_resmlp_validation():
    with pytest.raises(ValueError, match="residual block expects"):
        resmlp.apply(resmlp.init(jax.random.PRNGKey(0), 5), jnp.zeros((2, 4)))
    with pytest.raises(ValueError, match="depth"):
        resmlp.stack_init(jax.random.PRNGKey(0), 5, 0)
