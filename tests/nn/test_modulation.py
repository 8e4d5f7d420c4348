"""FiLM and StyleGAN2 modulated dense layers against numpy loops; identity at zero params; unit norms."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.test_util import check_grads

from facejax.nn import modulation

RNG = np.random.default_rng(0)


def _f64(a):
    return np.asarray(a, np.float64)


@pytest.mark.parametrize("x_shape,cond_shape", [((2, 5, 4), (2, 3)), ((2, 3, 3, 4), (2, 3)), ((2, 5, 4), (2, 5, 3))])
def test_film_zero_params_is_identity(x_shape, cond_shape):
    p = modulation.film_init(jax.random.PRNGKey(0), 3, 4)
    p = jax.tree_util.tree_map(jnp.zeros_like, p)
    x = RNG.standard_normal(x_shape).astype(np.float32)
    y = modulation.film_apply(p, jnp.asarray(x), jnp.asarray(RNG.standard_normal(cond_shape), jnp.float32))
    assert y.shape == x_shape and y.dtype == jnp.float32
    np.testing.assert_array_equal(y, x)


def test_film_matches_numpy_and_broadcasts():
    p = modulation.film_init(jax.random.PRNGKey(1), 3, 4)
    p["scale"]["b"] = jnp.asarray(RNG.standard_normal(4), jnp.float32)
    p["shift"]["b"] = jnp.asarray(RNG.standard_normal(4), jnp.float32)
    assert p["scale"]["w"].shape == (3, 4) and p["shift"]["w"].shape == (3, 4)
    x = RNG.standard_normal((2, 5, 4)).astype(np.float32)
    c = RNG.standard_normal((2, 3)).astype(np.float32)
    q = jax.tree_util.tree_map(_f64, p)
    ref = np.zeros((2, 5, 4))
    for i in range(2):
        scale = c[i] @ q["scale"]["w"] + q["scale"]["b"]
        shift = c[i] @ q["shift"]["w"] + q["shift"]["b"]
        for n in range(5):
            ref[i, n] = x[i, n] * (1 + scale) + shift
    np.testing.assert_allclose(modulation.film_apply(p, jnp.asarray(x), jnp.asarray(c)), ref, rtol=1e-5, atol=1e-5)
    # One code per token gives the same result when every token's code is the sample's code.
    per_tok = np.repeat(c[:, None], 5, axis=1)
    np.testing.assert_allclose(modulation.film_apply(p, jnp.asarray(x), jnp.asarray(per_tok)), ref,
                               rtol=1e-5, atol=1e-5)


def test_film_without_shift_is_multiplicative():
    p = modulation.film_init(jax.random.PRNGKey(2), 3, 4, shift=False)
    assert set(p) == {"scale"}
    x = RNG.standard_normal((2, 2, 2, 4)).astype(np.float32)
    c = RNG.standard_normal((2, 3)).astype(np.float32)
    s = 1 + c @ _f64(p["scale"]["w"]) + _f64(p["scale"]["b"])
    np.testing.assert_allclose(modulation.film_apply(p, jnp.asarray(x), jnp.asarray(c)), x * s[:, None, None, :],
                               rtol=1e-5, atol=1e-5)


def _naive_modulated(p, x, style, demodulate, eps=1e-8):
    w, aw, ab = _f64(p["w"]), _f64(p["affine"]["w"]), _f64(p["affine"]["b"])
    d_in, d_out = w.shape
    out = np.zeros(x.shape[:-1] + (d_out,))
    for b in range(x.shape[0]):
        s = style[b] @ (aw / np.sqrt(aw.shape[0])) + ab  # equalized affine
        wb = np.zeros((d_in, d_out))
        for i in range(d_in):
            for o in range(d_out):
                wb[i, o] = w[i, o] / np.sqrt(d_in) * s[i]
        if demodulate:
            for o in range(d_out):
                wb[:, o] /= np.sqrt(np.sum(wb[:, o] ** 2) + eps)
        out[b] = x[b] @ wb + _f64(p["b"])
    return out


@pytest.mark.parametrize("demodulate", [True, False])
def test_modulated_dense_matches_naive(demodulate):
    p = modulation.modulated_dense_init(jax.random.PRNGKey(0), 6, 5, 4)
    np.testing.assert_array_equal(p["affine"]["b"], np.ones(6))  # styles start near 1
    p["b"] = jnp.asarray(RNG.standard_normal(5), jnp.float32)
    x = RNG.standard_normal((3, 7, 6)).astype(np.float32)
    st = RNG.standard_normal((3, 4)).astype(np.float32)
    y = modulation.modulated_dense_apply(p, jnp.asarray(x), jnp.asarray(st), demodulate=demodulate)
    assert y.shape == (3, 7, 5) and y.dtype == jnp.float32
    np.testing.assert_allclose(y, _naive_modulated(p, x, st, demodulate), rtol=1e-5, atol=1e-5)
    wm = modulation.modulated_weights(p, jnp.asarray(st), demodulate=demodulate)
    assert wm.shape == (3, 6, 5)
    np.testing.assert_allclose(jnp.einsum("bni,bio->bno", x, wm) + p["b"], y, rtol=1e-5, atol=1e-5)


def test_demodulated_weights_have_unit_norm_per_output_channel():
    p = modulation.modulated_dense_init(jax.random.PRNGKey(3), 16, 8, 4)
    st = RNG.standard_normal((5, 4)).astype(np.float32) * 3
    wm = np.asarray(modulation.modulated_weights(p, jnp.asarray(st)), np.float64)
    np.testing.assert_allclose(np.sqrt(np.sum(wm ** 2, axis=1)), 1.0, rtol=1e-5)
    # Without demodulation they do not (the test would pass trivially otherwise).
    raw = np.asarray(modulation.modulated_weights(p, jnp.asarray(st), demodulate=False), np.float64)
    assert np.abs(np.sqrt(np.sum(raw ** 2, axis=1)) - 1.0).max() > 0.1


def test_modulation_gradients_finite_difference():
    with jax.enable_x64(True):
        p = modulation.modulated_dense_init(jax.random.PRNGKey(0), 3, 2, 2, dtype=jnp.float64)
        x = jnp.asarray(RNG.standard_normal((2, 4, 3)))
        st = jnp.asarray(RNG.standard_normal((2, 2)))
        check_grads(jax.jit(modulation.modulated_dense_apply), (p, x, st), order=1, modes=["rev"])
        f = modulation.film_init(jax.random.PRNGKey(1), 2, 3, dtype=jnp.float64)
        check_grads(jax.jit(modulation.film_apply), (f, x, st), order=1, modes=["rev"])
        assert modulation.modulated_dense_apply(p, x, st).dtype == jnp.float64


def test_modulation_validation():
    p = modulation.film_init(jax.random.PRNGKey(0), 3, 4)
    with pytest.raises(ValueError, match="FiLM"):
        modulation.film_apply(p, jnp.zeros((2, 5, 4)), jnp.zeros((3, 3)))
    with pytest.raises(ValueError, match="FiLM"):
        modulation.film_apply(p, jnp.zeros((2, 5, 6)), jnp.zeros((2, 3)))
    m = modulation.modulated_dense_init(jax.random.PRNGKey(0), 3, 2, 4)
    with pytest.raises(ValueError, match="style"):
        modulation.modulated_dense_apply(m, jnp.zeros((2, 5, 3)), jnp.zeros((2, 3)))
    with pytest.raises(ValueError, match="batch"):
        modulation.modulated_dense_apply(m, jnp.zeros((2, 5, 3)), jnp.zeros((3, 4)))
