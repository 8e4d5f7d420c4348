"""Dense layer: plain and equalized-lr forms, their equivalence, the gradient scaling, finite differences."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.test_util import check_grads

from facejax.nn import dense

X = np.random.default_rng(0).standard_normal((4, 3, 6)).astype(np.float32)


def test_plain_dense_matches_numpy():
    p = dense.init(jax.random.PRNGKey(0), 6, 5)
    assert p["w"].shape == (6, 5) and p["b"].shape == (5,) and not np.any(p["b"])
    assert np.abs(p["w"]).max() <= np.sqrt(6 / 11)  # Glorot-uniform bound
    p["b"] = jnp.arange(5.0)
    y = dense.apply(p, jnp.asarray(X))
    assert y.shape == (4, 3, 5) and y.dtype == jnp.float32
    np.testing.assert_allclose(y, X.astype(np.float64) @ np.asarray(p["w"], np.float64) + np.arange(5.0),
                               rtol=1e-5, atol=1e-5)
    assert "b" not in dense.init(jax.random.PRNGKey(0), 6, 5, bias=False)


def test_equalized_init_std():
    lr_mul = 0.1
    w = np.asarray(dense.init(jax.random.PRNGKey(1), 500, 400, equalized=True, lr_mul=lr_mul)["w"], np.float64)
    # 2e5 draws: relative s.e. of the std is ~0.16%; 1% is > 6 s.e.
    np.testing.assert_allclose(w.std(), 1 / lr_mul, rtol=0.01)


def test_equalized_equals_plain_with_rescaled_params():
    lr_mul = 0.01
    pe = dense.init(jax.random.PRNGKey(2), 6, 5, equalized=True, lr_mul=lr_mul)
    pe["b"] = jnp.asarray(np.random.default_rng(1).standard_normal(5), jnp.float32)
    plain = {"w": pe["w"] * (lr_mul / np.sqrt(6)), "b": pe["b"] * lr_mul}
    np.testing.assert_allclose(dense.apply(pe, jnp.asarray(X), equalized=True, lr_mul=lr_mul),
                               dense.apply(plain, jnp.asarray(X)), rtol=1e-5, atol=1e-6)


def test_equalized_gradient_is_scaled_by_the_gain():
    # The point of equalized lr: d loss / d stored w = gain * d loss / d effective w.
    lr_mul = 0.5
    pe = dense.init(jax.random.PRNGKey(3), 6, 5, equalized=True, lr_mul=lr_mul)
    gain = lr_mul / np.sqrt(6)
    plain = {"w": pe["w"] * gain, "b": pe["b"] * lr_mul}
    loss_e = lambda p: jnp.sum(jnp.sin(dense.apply(p, jnp.asarray(X), equalized=True, lr_mul=lr_mul)))
    loss_p = lambda p: jnp.sum(jnp.sin(dense.apply(p, jnp.asarray(X))))
    ge, gp = jax.grad(loss_e)(pe), jax.grad(loss_p)(plain)
    np.testing.assert_allclose(ge["w"], gain * gp["w"], rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(ge["b"], lr_mul * gp["b"], rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize("equalized", [False, True])
def test_dense_gradients_finite_difference(equalized):
    with jax.enable_x64(True):
        p = dense.init(jax.random.PRNGKey(4), 3, 2, equalized=equalized, lr_mul=0.5, dtype=jnp.float64)
        x = jnp.asarray(X[:2, 0, :3].astype(np.float64))
        f = jax.jit(lambda p, x: jnp.tanh(dense.apply(p, x, equalized=equalized, lr_mul=0.5)))
        check_grads(f, (p, x), order=1, modes=["rev"])


def test_dense_validation():
    with pytest.raises(ValueError, match="positive"):
        dense.init(jax.random.PRNGKey(0), 0, 3)
