"""Tests of the fixed-topology MLP autoencoder baseline (facejax.models.mlp_autoencoder, thesis Sec. 3.3.2)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.special
from jax.flatten_util import ravel_pytree

from facejax import train
from facejax.models import mlp_autoencoder as ae

TINY = ae.Config(n_verts=5, code=3, hidden=(7, 4))


def _np_forward(params, x, act):
    """Reference MLP in float64 numpy: act between layers, linear last layer."""
    h = np.asarray(x, np.float64)
    layers = params["layers"]
    for i, layer in enumerate(layers):
        h = h @ np.asarray(layer["w"], np.float64) + np.asarray(layer["b"], np.float64)
        if i < len(layers) - 1:
            h = act(h)
    return h


def _np_gelu(x):
    return 0.5 * x * (1.0 + scipy.special.erf(x / np.sqrt(2.0)))


def test_param_shapes_and_defaults():
    cfg = ae.Config(n_verts=100)
    assert (cfg.code, cfg.hidden, cfg.activation, cfg.dim) == (64, (512, 256), "gelu", 300)
    p = ae.init(jax.random.PRNGKey(0), cfg)
    enc = [layer["w"].shape for layer in p["encoder"]["layers"]]
    dec = [layer["w"].shape for layer in p["decoder"]["layers"]]
    assert enc == [(300, 512), (512, 256), (256, 64)]
    assert dec == [(64, 256), (256, 512), (512, 300)]
    # weights + biases, counted by hand
    expected = 2 * (300 * 512 + 512 * 256 + 256 * 64) + (512 + 256 + 64) + (256 + 512 + 300)
    assert ae.n_params(p) == expected
    # a list of widths (e.g. from JSON) is normalised to a hashable tuple, so cfg can be jit-static
    assert hash(ae.Config(n_verts=4, hidden=[8, 4])) == hash(ae.Config(n_verts=4, hidden=(8, 4)))


def test_shapes_and_matches_numpy_reference():
    p = ae.init(jax.random.PRNGKey(1), TINY)
    x = jax.random.normal(jax.random.PRNGKey(2), (2, 3, 5, 3))     # two leading batch axes
    z = ae.encode(p, TINY, x)
    y = ae.apply(p, TINY, x)
    assert z.shape == (2, 3, 3) and y.shape == (2, 3, 5, 3)
    z_ref = _np_forward(p["encoder"], np.asarray(x).reshape(2, 3, 15), _np_gelu)
    y_ref = _np_forward(p["decoder"], z_ref, _np_gelu).reshape(2, 3, 5, 3)
    np.testing.assert_allclose(z, z_ref, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(y, y_ref, rtol=1e-5, atol=1e-6)
    # loss = numpy MSE of the reference reconstruction
    l, aux = ae.loss(p, TINY, {"offsets": x})
    np.testing.assert_allclose(l, np.mean((y_ref - np.asarray(x, np.float64)) ** 2), rtol=1e-5)
    assert float(aux["mse"]) == float(l)
    # jit with static cfg gives the same
    np.testing.assert_allclose(jax.jit(ae.apply, static_argnums=1)(p, TINY, x), y, rtol=1e-6, atol=1e-6)


def test_bad_inputs():
    p = ae.init(jax.random.PRNGKey(0), TINY)
    with pytest.raises(ValueError, match="offsets"):
        ae.encode(p, TINY, jnp.zeros((2, 6, 3)))                      # wrong V
    with pytest.raises(ValueError, match="offsets"):
        ae.encode(p, TINY, jnp.zeros((2, 5, 2)))                      # not 3-D points
    with pytest.raises(ValueError, match="empty"):
        ae.encode(p, TINY, jnp.zeros((0, 5, 3)))
    with pytest.raises(ValueError, match="NaN"):
        ae.apply(p, TINY, jnp.full((1, 5, 3), jnp.nan))
    with pytest.raises(ValueError, match="z must be"):
        ae.decode(p, TINY, jnp.zeros((2, 4)))                         # wrong code size
    with pytest.raises(ValueError, match="empty"):
        ae.decode(p, TINY, jnp.zeros((0, 3)))
    for bad in (dict(n_verts=0), dict(n_verts=3, code=0), dict(n_verts=3, hidden=(4, 0)),
                dict(n_verts=3, activation="swishy")):
        with pytest.raises(ValueError):
            ae.Config(**bad)


def test_exact_reproduction_gives_zero_loss():
    # No hidden layers, code = 3V, identity encoder and decoder: a perfect autoencoder for any activation.
    cfg = ae.Config(n_verts=4, code=12, hidden=())
    p = ae.init(jax.random.PRNGKey(0), cfg)
    eye = {"layers": [{"w": jnp.eye(12), "b": jnp.zeros(12)}]}
    p = {"encoder": eye, "decoder": eye}
    x = jax.random.normal(jax.random.PRNGKey(1), (3, 4, 3))
    assert float(ae.loss(p, cfg, {"offsets": x})[0]) == 0.0
    # and a shifted decoder bias b gives loss exactly mean(b^2)
    b = jnp.linspace(-1.0, 1.0, 12)
    p["decoder"] = {"layers": [{"w": jnp.eye(12), "b": b}]}
    np.testing.assert_allclose(ae.loss(p, cfg, {"offsets": x})[0], np.mean(np.asarray(b) ** 2), rtol=1e-6)


def test_gradient_matches_finite_differences():
    with jax.enable_x64(True):
        p = jax.tree.map(lambda a: jnp.asarray(a, jnp.float64), ae.init(jax.random.PRNGKey(3), TINY))
        x = jax.random.normal(jax.random.PRNGKey(4), (4, 5, 3), jnp.float64)
        f = lambda q: ae.loss(q, TINY, {"offsets": x})[0]
        g = jax.grad(f)(p)
        flat, unravel = ravel_pytree(p)
        gflat = ravel_pytree(g)[0]
        rng = np.random.default_rng(0)
        for _ in range(3):
            d = rng.normal(size=flat.shape)
            eps = 1e-6
            fd = (f(unravel(flat + eps * d)) - f(unravel(flat - eps * d))) / (2 * eps)
            np.testing.assert_allclose(float(gflat @ d), float(fd), rtol=1e-6)


def _subspace_data(n=64, k=3, seed=0):
    """n shapes of 3 vertices (9 numbers) in a k-dim affine subspace with well separated scales."""
    rng = np.random.default_rng(seed)
    basis = np.linalg.qr(rng.normal(size=(9, k)))[0].T               # (k, 9) orthonormal
    coeffs = rng.normal(size=(n, k)) * np.array([3.0, 2.0, 1.0][:k])
    coeffs -= coeffs.mean(0)
    mean = rng.normal(size=9) * 0.5
    return (mean + coeffs @ basis).reshape(n, 3, 3).astype(np.float32)


@pytest.mark.parametrize("code,hidden", [(3, ()), (2, ()), (2, (6,))])
def test_linear_autoencoder_reaches_pca_optimum(code, hidden):
    # A linear autoencoder's optimum is the PCA reconstruction (Baldi & Hornik 1989; Eckart-Young): MSE =
    # sum of the discarded squared singular values of the centred data / (n * 3V). Data in a 3-dim
    # subspace: code 3 reaches ~0, code 2 reaches exactly the third direction's energy.
    X = _subspace_data()
    cfg = ae.Config(n_verts=3, code=code, hidden=hidden, activation="identity")
    flat = X.reshape(len(X), 9).astype(np.float64)
    s = np.linalg.svd(flat - flat.mean(0), compute_uv=False)
    optimum = np.sum(s[code:] ** 2) / flat.size
    init_loss = float(ae.loss(ae.init(jax.random.PRNGKey(0), cfg), cfg, {"offsets": X})[0])
    res = train.train(ae.make_loss_fn(cfg), ae.init(jax.random.PRNGKey(0), cfg), lambda step, key: {"offsets": X},
                      train.TrainConfig(steps=600, lr=3e-2, schedule="cosine", log_every=0), progress=False)
    final = float(ae.loss(res.state.params, cfg, {"offsets": X})[0])
    if code == 3:
        assert optimum < 1e-10
        assert final < 1e-6 * init_loss
    else:
        assert optimum > 0.05
        # gradient descent cannot beat the global optimum, and should be within 1% of it after 600 steps
        assert optimum * (1 - 1e-4) <= final < optimum * 1.01
