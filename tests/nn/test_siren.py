"""SIREN layers and network: init bounds (and that they are nearly reached), forward formula, gradients."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.test_util import check_grads

from facejax.nn import siren


def test_siren_init_bounds_are_respected_and_nearly_reached():
    # 256 x 256 = 65k draws: the largest |w| is within 0.1% of the bound with probability ~1 - e^-65.
    d = 256
    first = siren.init(jax.random.PRNGKey(0), d, d, first=True)
    hidden = siren.init(jax.random.PRNGKey(1), d, d, omega0=30.0)
    for p, bound in ((first, 1.0 / d), (hidden, np.sqrt(6.0 / d) / 30.0)):
        w = np.abs(np.asarray(p["w"]))
        assert w.max() <= bound
        assert w.max() > 0.999 * bound
        b = np.abs(np.asarray(p["b"]))
        assert b.max() <= 1.0 / np.sqrt(d)
        assert b.max() > 0.9 * (1.0 / np.sqrt(d))  # 256 draws: P(max < 0.9 bound) = 0.9^256 ~ 2e-12
    # omega0 enters the hidden bound.
    h1 = siren.init(jax.random.PRNGKey(1), d, d, omega0=1.0)
    np.testing.assert_allclose(np.asarray(h1["w"]), np.asarray(hidden["w"]) * 30.0, rtol=1e-5)


def test_siren_layer_formula():
    p = siren.init(jax.random.PRNGKey(0), 3, 4, first=True)
    x = np.random.default_rng(0).uniform(-1, 1, (5, 3)).astype(np.float32)
    ref = np.sin(30.0 * (x.astype(np.float64) @ np.asarray(p["w"], np.float64) + np.asarray(p["b"], np.float64)))
    y = siren.apply(p, jnp.asarray(x))
    assert y.shape == (5, 4) and y.dtype == jnp.float32
    # sin(30 z): the float32 error of z (~1e-7) is amplified by omega0 = 30.
    np.testing.assert_allclose(y, ref, rtol=1e-5, atol=3e-5)
    np.testing.assert_allclose(siren.apply(p, jnp.asarray(x), omega0=2.0),
                               np.sin(2.0 * (x @ np.asarray(p["w"]) + np.asarray(p["b"]))), rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize("final_linear", [True, False])
def test_siren_net(final_linear):
    p = siren.net_init(jax.random.PRNGKey(0), [1, 16, 16, 8], final_linear=final_linear)
    ws = [np.asarray(l["w"], np.float64) for l in p["layers"]]
    bs = [np.asarray(l["b"], np.float64) for l in p["layers"]]
    assert np.abs(ws[0]).max() <= 1.0  # first layer U(-1/1, 1/1)
    for w in ws[1:]:
        assert np.abs(w).max() <= np.sqrt(6.0 / 16) / 30.0
    t = np.linspace(0, 1, 7, dtype=np.float32)[:, None]
    h = t.astype(np.float64)
    for i, (w, b) in enumerate(zip(ws, bs)):
        h = h @ w + b
        if not (final_linear and i == 2):
            h = np.sin(30.0 * h)
    y = siren.net_apply(p, jnp.asarray(t), final_linear=final_linear)
    assert y.shape == (7, 8)
    np.testing.assert_allclose(y, h, rtol=1e-5, atol=3e-5)  # omega0-amplified float32 error, as above


def test_siren_gradients_finite_difference():
    with jax.enable_x64(True):
        p = siren.net_init(jax.random.PRNGKey(0), [2, 4, 3], dtype=jnp.float64)
        x = jnp.asarray(np.random.default_rng(0).uniform(-1, 1, (3, 2)))
        # omega0 = 30 makes the function steep; a small step keeps the central difference accurate.
        check_grads(jax.jit(siren.net_apply), (p, x), order=1, modes=["rev"], eps=1e-6)
        assert siren.net_apply(p, x).dtype == jnp.float64


def test_siren_validation():
    with pytest.raises(ValueError, match="at least"):
        siren.net_init(jax.random.PRNGKey(0), [3])
    with pytest.raises(ValueError, match="expects inputs"):
        siren.apply(siren.init(jax.random.PRNGKey(0), 3, 2), jnp.zeros((4, 2)))
