"""XCiT block with a 1x1 token-wise layer, against a numpy reference of the block equations."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.special
from hypothesis import given, settings
from hypothesis import strategies as st
from jax.test_util import check_grads

from facejax.nn import xcit

# Tests run jitted (one compile per shape instead of one per op) except the validation tests
# and test_unbatched*, which keep the eager path covered.
_jit_apply = jax.jit(xcit.apply, static_argnames="heads")
RTOL, ATOL = 1e-5, 1e-5  # atol 1e-5: outputs are O(1) sums of three residual branches


def _normal(seed, shape, dtype=np.float32):
    """Test data from numpy (eager jax.random compiles once per shape, which dominates test time)."""
    return jnp.asarray(np.random.default_rng(seed).standard_normal(shape), dtype)


def _ln(p, x, eps):
    mu = x.mean(-1, keepdims=True)
    var = ((x - mu) ** 2).mean(-1, keepdims=True)
    return (x - mu) / np.sqrt(var + eps) * p["scale"] + p["bias"]


def _gelu(x):
    return 0.5 * x * (1 + scipy.special.erf(x / np.sqrt(2)))


def _xca(p, x, heads, valid):
    n, d = x.shape
    dh = d // heads
    qkv = (x @ p["qkv"]["w"] + p["qkv"]["b"]) * valid[:, None]
    q, k, v = (qkv[:, i * d:(i + 1) * d].reshape(n, heads, dh).transpose(1, 0, 2) for i in range(3))
    q = q / np.maximum(np.linalg.norm(q, axis=1, keepdims=True), 1e-12)
    k = k / np.maximum(np.linalg.norm(k, axis=1, keepdims=True), 1e-12)
    logits = np.einsum("hna,hnb->hab", q, k) * p["temperature"][:, None, None]
    a = np.exp(logits - logits.max(-1, keepdims=True))
    a /= a.sum(-1, keepdims=True)
    y = np.einsum("hnb,hab->nha", v, a).reshape(n, d)
    return y @ p["out"]["w"] + p["out"]["b"]


def naive_block(params, x, heads, valid, eps=1e-6):
    p = jax.tree_util.tree_map(lambda a: np.asarray(a, np.float64), params)
    x = np.asarray(x, np.float64)
    x = x + p["gamma_attn"] * _xca(p["attn"], _ln(p["norm_attn"], x, eps), heads, valid)
    t = p["tokenwise"]
    x = x + p["gamma_tokenwise"] * _gelu(_ln(p["norm_tokenwise"], x, eps) @ t["w"] + t["b"])
    l1, l2 = p["mlp"]["layers"]
    h = _gelu(_ln(p["norm_mlp"], x, eps) @ l1["w"] + l1["b"]) @ l2["w"] + l2["b"]
    return x + p["gamma_mlp"] * h


def _setup(seed=0, b=2, n=6, d=8, heads=2):
    params = xcit.init(jax.random.PRNGKey(seed), d, heads=heads, mlp_ratio=2.0)
    # randomise the parameters that init sets to constants, so the reference sees their roles
    leaves, tree = jax.tree_util.tree_flatten(params)
    leaves = [l + 0.3 * _normal(seed + 10 + i, l.shape) for i, l in enumerate(leaves)]
    return jax.tree_util.tree_unflatten(tree, leaves), _normal(seed + 1, (b, n, d))


def test_init_structure_and_layer_scale():
    p = xcit.init(jax.random.PRNGKey(0), 16, heads=4)
    assert p["mlp"]["layers"][0]["w"].shape == (16, 64) and p["tokenwise"]["w"].shape == (16, 16)
    for g in ("gamma_attn", "gamma_tokenwise", "gamma_mlp"):
        np.testing.assert_array_equal(p[g], np.ones(16))
    np.testing.assert_array_equal(xcit.init(jax.random.PRNGKey(0), 16, heads=4, layer_scale_init=1e-5)["gamma_mlp"],
                                  np.full(16, 1e-5, np.float32))


def test_matches_naive_block():
    params, x = _setup()
    y = _jit_apply(params, x, heads=2)
    assert y.shape == x.shape and y.dtype == jnp.float32
    for b in range(2):
        np.testing.assert_allclose(y[b], naive_block(params, x[b], 2, np.ones(6)), rtol=RTOL, atol=ATOL)


def test_masked_matches_naive_and_unbatched():
    params, x = _setup(seed=1)
    valid = np.array([[1, 0, 1, 1, 0, 1], [1, 1, 1, 1, 1, 0]], bool)
    y = xcit.apply(params, x, heads=2, mask=jnp.asarray(valid))
    for b in range(2):
        np.testing.assert_allclose(y[b], naive_block(params, x[b], 2, valid[b].astype(float)), rtol=RTOL, atol=ATOL)
    np.testing.assert_allclose(xcit.apply(params, x[0], heads=2, mask=jnp.asarray(valid[0])), y[0],
                               rtol=RTOL, atol=ATOL)


def test_gradients_finite_difference():
    with jax.enable_x64(True):
        params = xcit.init(jax.random.PRNGKey(2), 4, heads=2, mlp_ratio=1.0, dtype=jnp.float64)
        x = _normal(2, (1, 4, 4), jnp.float64)
        mask = jnp.array([[True, False, True, True]])
        f = lambda p, x: _jit_apply(p, x, heads=2, mask=mask)
        check_grads(jax.jit(f), (params, x), order=1, modes=("rev",))


def test_validation_errors():
    params, x = _setup()
    with pytest.raises(ValueError, match="x must be"):
        xcit.apply(params, x[..., :4], heads=2)
    with pytest.raises(ValueError, match="mlp_ratio"):
        xcit.init(jax.random.PRNGKey(0), 8, heads=2, mlp_ratio=0.0)


@settings(max_examples=20, deadline=None)
@given(n=st.integers(2, 7), seed=st.integers(0, 2 ** 16), scale=st.floats(-50, 50), data=st.data())
def test_permutation_equivariance_and_mask_independence(n, seed, scale, data):
    params, x = _setup(seed=seed, b=1, n=n)
    perm = np.array(data.draw(st.permutations(range(n))))
    np.testing.assert_allclose(_jit_apply(params, x[:, perm], heads=2), _jit_apply(params, x, heads=2)[:, perm],
                               rtol=RTOL, atol=ATOL)
    valid = np.array(data.draw(st.lists(st.booleans(), min_size=n, max_size=n)))
    valid[data.draw(st.integers(0, n - 1))] = True
    mask = jnp.asarray(valid)[None]
    x2 = x.at[:, ~valid].set(scale * _normal(seed + 1, x[:, ~valid].shape))
    np.testing.assert_allclose(_jit_apply(params, x2, heads=2, mask=mask)[:, valid],
                               _jit_apply(params, x, heads=2, mask=mask)[:, valid], rtol=RTOL, atol=ATOL)
