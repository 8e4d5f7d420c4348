"""Layer, instance and group norm: statistics, naive numpy formulas, gradients."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.test_util import check_grads

from facejax.nn import norm

RNG = np.random.default_rng(0)
X = (RNG.standard_normal((2, 5, 4, 6)) * 3 + 1.5).astype(np.float32)
SCALE = RNG.standard_normal(6).astype(np.float32)
BIAS = RNG.standard_normal(6).astype(np.float32)


def _affine():
    return {"scale": jnp.asarray(SCALE), "bias": jnp.asarray(BIAS)}


def test_init_params():
    for init in (norm.layer_init, norm.instance_init, norm.group_init):
        p = init(6)
        np.testing.assert_array_equal(p["scale"], np.ones(6))
        np.testing.assert_array_equal(p["bias"], np.zeros(6))
        assert init(6, affine=False) == {}


def test_layer_norm_statistics_and_formula():
    y = norm.layer_apply(norm.layer_init(6), jnp.asarray(X))
    assert y.shape == X.shape and y.dtype == jnp.float32
    np.testing.assert_allclose(np.mean(y, -1), 0, atol=1e-5)
    # var = 1 - eps/(var + eps) exactly; the inputs have var ~ 9 so that is ~1 - 1e-6.
    np.testing.assert_allclose(np.var(np.asarray(y, np.float64), -1), 1, atol=1e-5)
    x64 = X.astype(np.float64)
    ref = (x64 - x64.mean(-1, keepdims=True)) / np.sqrt(x64.var(-1, keepdims=True) + 1e-6)
    y = norm.layer_apply(_affine(), jnp.asarray(X), eps=1e-6)
    np.testing.assert_allclose(y, ref * SCALE + BIAS, rtol=1e-5, atol=1e-5)


def test_instance_norm_matches_naive():
    y = norm.instance_apply({}, jnp.asarray(X))
    np.testing.assert_allclose(np.mean(y, (1, 2)), 0, atol=1e-5)
    np.testing.assert_allclose(np.var(np.asarray(y, np.float64), (1, 2)), 1, atol=1e-4)
    ref = np.zeros_like(X, dtype=np.float64)
    for b in range(X.shape[0]):
        for c in range(X.shape[-1]):
            v = X[b, :, :, c].astype(np.float64)
            ref[b, :, :, c] = (v - v.mean()) / np.sqrt(v.var() + 1e-5) * SCALE[c] + BIAS[c]
    np.testing.assert_allclose(norm.instance_apply(_affine(), jnp.asarray(X)), ref, rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("groups", [1, 2, 3, 6])
def test_group_norm_matches_naive(groups):
    cg = 6 // groups
    ref = np.zeros_like(X, dtype=np.float64)
    for b in range(X.shape[0]):
        for g in range(groups):
            v = X[b, :, :, g * cg:(g + 1) * cg].astype(np.float64)
            ref[b, :, :, g * cg:(g + 1) * cg] = (v - v.mean()) / np.sqrt(v.var() + 1e-5)
    y = norm.group_apply({}, jnp.asarray(X), groups)
    np.testing.assert_allclose(y, ref, rtol=1e-5, atol=1e-5)
    y = norm.group_apply(_affine(), jnp.asarray(X), groups)
    np.testing.assert_allclose(y, ref * SCALE + BIAS, rtol=1e-5, atol=1e-5)


def test_group_norm_limits():
    # groups = C is instance norm; groups = 1 is layer norm over (H, W, C).
    np.testing.assert_allclose(norm.group_apply({}, jnp.asarray(X), 6), norm.instance_apply({}, jnp.asarray(X)),
                               rtol=1e-5, atol=1e-5)
    flat = norm.layer_apply({}, jnp.asarray(X.reshape(2, -1))).reshape(X.shape)
    np.testing.assert_allclose(norm.group_apply({}, jnp.asarray(X), 1), flat, rtol=1e-5, atol=1e-5)


def test_norms_on_tokens_and_low_precision():
    tok = jnp.asarray(X.reshape(2, 20, 6))
    y = norm.instance_apply({}, tok)
    np.testing.assert_allclose(np.mean(y, 1), 0, atol=1e-5)
    # bfloat16 in, bfloat16 out; statistics are taken in float32, so the only error is the final
    # rounding to bfloat16 (8 mantissa bits, relative 2^-8).
    xb = jnp.asarray(X).astype(jnp.bfloat16)
    yb = norm.layer_apply(norm.layer_init(6), xb)
    assert yb.dtype == jnp.bfloat16
    ref = norm.layer_apply(norm.layer_init(6), xb.astype(jnp.float32))
    np.testing.assert_allclose(np.asarray(yb, np.float32), ref, rtol=2 ** -8, atol=2 ** -8)


def test_norm_gradients_finite_difference():
    with jax.enable_x64(True):
        x = jnp.asarray(RNG.standard_normal((2, 3, 2, 4)))
        p = {"scale": jnp.asarray(RNG.standard_normal(4)), "bias": jnp.asarray(RNG.standard_normal(4))}
        for f in (norm.layer_apply, norm.instance_apply, lambda p, x: norm.group_apply(p, x, 2)):
            check_grads(jax.jit(f), (p, x), order=1, modes=["rev"])
        assert norm.group_apply(p, x, 2).dtype == jnp.float64


def test_norm_validation():
    with pytest.raises(ValueError, match="divide"):
        norm.group_apply({}, jnp.asarray(X), 4)
    with pytest.raises(ValueError, match="channels"):
        norm.layer_apply(norm.layer_init(5), jnp.asarray(X))
    with pytest.raises(ValueError, match="spatial"):
        norm.instance_apply({}, jnp.zeros((2, 6)))
