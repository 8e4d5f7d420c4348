"""Cross-covariance attention against a naive per-head numpy loop, plus invariances."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from jax.test_util import check_grads

from facejax.nn import xca

# Tests run jitted (one compile per shape instead of one per op) except the validation tests
# and test_unbatched*, which keep the eager path covered.
_jit_apply = jax.jit(xca.apply, static_argnames="heads")
RTOL, ATOL = 1e-5, 1e-6


def _normal(seed, shape, dtype=np.float32):
    """Test data from numpy (eager jax.random compiles once per shape, which dominates test time)."""
    return jnp.asarray(np.random.default_rng(seed).standard_normal(shape), dtype)


def naive_xca(params, x, heads):
    """XCA of one unbatched token set x (N, D), per-head loop in float64."""
    p = jax.tree_util.tree_map(lambda a: np.asarray(a, np.float64), params)
    x = np.asarray(x, np.float64)
    n, d = x.shape
    dh = d // heads
    qkv = x @ p["qkv"]["w"] + p["qkv"]["b"]
    q, k, v = qkv[:, :d], qkv[:, d:2 * d], qkv[:, 2 * d:]
    y = np.zeros((n, d))
    for h in range(heads):
        sl = slice(h * dh, (h + 1) * dh)
        qh = q[:, sl] / np.maximum(np.linalg.norm(q[:, sl], axis=0), 1e-12)
        kh = k[:, sl] / np.maximum(np.linalg.norm(k[:, sl], axis=0), 1e-12)
        logits = p["temperature"][h] * (qh.T @ kh)  # (d_h, d_h)
        a = np.exp(logits - logits.max(axis=1, keepdims=True))
        a /= a.sum(axis=1, keepdims=True)
        y[:, sl] = v[:, sl] @ a.T
    return y @ p["out"]["w"] + p["out"]["b"]


def _setup(seed=0, b=2, n=7, d=8, heads=2):
    params = xca.init(jax.random.PRNGKey(seed), d, heads=heads)
    # non-unit temperatures so the test sees which head gets which
    params["temperature"] = jnp.asarray(np.random.default_rng(seed).uniform(0.5, 2.0, heads), jnp.float32)
    return params, _normal(seed + 1, (b, n, d))


def test_init_shapes():
    p = xca.init(jax.random.PRNGKey(0), 12, heads=3)
    assert p["qkv"]["w"].shape == (12, 36) and p["out"]["w"].shape == (12, 12)
    np.testing.assert_array_equal(p["temperature"], np.ones(3))


def test_matches_naive_per_head_loop():
    params, x = _setup()
    y = _jit_apply(params, x, heads=2)
    assert y.shape == x.shape and y.dtype == jnp.float32
    for b in range(x.shape[0]):
        np.testing.assert_allclose(y[b], naive_xca(params, x[b], 2), rtol=RTOL, atol=ATOL)


def test_unbatched_equals_batched():
    params, x = _setup(b=1)
    np.testing.assert_allclose(xca.apply(params, x[0], heads=2), xca.apply(params, x, heads=2)[0],
                               rtol=RTOL, atol=ATOL)


def test_mask_equals_dropping_masked_tokens():
    # Masking tokens out of the XCA sums == running XCA on the valid subset (the thesis Fig. 3.19 probe).
    params, x = _setup(seed=1, n=9, heads=4)
    valid = np.array([[1, 1, 0, 1, 0, 1, 1, 1, 0], [0, 1, 1, 1, 1, 1, 1, 1, 1]], bool)
    y = _jit_apply(params, x, heads=4, mask=jnp.asarray(valid))
    for b in range(2):
        np.testing.assert_allclose(y[b, valid[b]], naive_xca(params, x[b, valid[b]], 4), rtol=RTOL, atol=ATOL)
        # masked tokens carry only the output bias
        np.testing.assert_allclose(y[b, ~valid[b]], np.broadcast_to(params["out"]["b"], (int((~valid[b]).sum()), 8)))


def test_gradients_finite_difference():
    with jax.enable_x64(True):
        params = xca.init(jax.random.PRNGKey(2), 4, heads=2, dtype=jnp.float64)
        x = _normal(2, (1, 5, 4), jnp.float64)
        mask = jnp.array([[True, True, False, True, True]])
        f = lambda p, x: _jit_apply(p, x, heads=2, mask=mask)
        check_grads(jax.jit(f), (params, x), order=1, modes=("rev",))


def test_all_masked_gives_finite_gradients():
    params, x = _setup(b=1, n=3)
    mask = jnp.zeros((1, 3), bool)
    g = jax.grad(lambda p, x: _jit_apply(p, x, heads=2, mask=mask).sum(), argnums=(0, 1))(params, x)
    assert all(np.all(np.isfinite(leaf)) for leaf in jax.tree_util.tree_leaves(g))


def test_memory_is_linear_in_tokens():
    # Compiled temp memory for 4x the tokens stays ~4x (an N x N matrix would make it 16x).
    params, _ = _setup(d=32, heads=4)
    temp = []
    for n in (2048, 8192):
        x = jnp.zeros((1, n, 32))
        stats = jax.jit(lambda p, x: _jit_apply(p, x, heads=4)).lower(params, x).compile().memory_analysis()
        temp.append(stats.temp_size_in_bytes + stats.output_size_in_bytes)
    assert temp[1] <= 5 * temp[0], temp


def test_validation_errors():
    params, x = _setup()
    with pytest.raises(ValueError, match="multiple of heads"):
        xca.init(jax.random.PRNGKey(0), 6, heads=4)
    with pytest.raises(ValueError, match="x must be"):
        xca.apply(params, x[..., :4], heads=2)
    with pytest.raises(ValueError, match="heads"):
        xca.apply(params, x, heads=4)
    with pytest.raises(ValueError, match="mask must be boolean"):
        xca.apply(params, x, heads=2, mask=jnp.ones(x.shape[:-1]))
    with pytest.raises(ValueError, match="mask must be boolean"):
        xca.apply(params, x, heads=2, mask=jnp.ones((2, 3), bool))


@settings(max_examples=20, deadline=None)
@given(n=st.integers(2, 8), seed=st.integers(0, 2 ** 16), data=st.data())
def test_permutation_equivariance(n, seed, data):
    params, x = _setup(seed=seed, b=1, n=n)
    perm = np.array(data.draw(st.permutations(range(n))))
    np.testing.assert_allclose(_jit_apply(params, x[:, perm], heads=2), _jit_apply(params, x, heads=2)[:, perm],
                               rtol=RTOL, atol=ATOL)


@settings(max_examples=20, deadline=None)
@given(n=st.integers(2, 8), seed=st.integers(0, 2 ** 16), scale=st.floats(-100, 100), data=st.data())
def test_masked_tokens_do_not_affect_valid_outputs(n, seed, scale, data):
    params, x = _setup(seed=seed, b=1, n=n)
    valid = np.array(data.draw(st.lists(st.booleans(), min_size=n, max_size=n)))
    valid[data.draw(st.integers(0, n - 1))] = True
    mask = jnp.asarray(valid)[None]
    x2 = x.at[:, ~valid].set(scale * _normal(seed + 1, x[:, ~valid].shape))
    y = _jit_apply(params, x, heads=2, mask=mask)
    y2 = _jit_apply(params, x2, heads=2, mask=mask)
    np.testing.assert_allclose(y2[:, valid], y[:, valid], rtol=RTOL, atol=ATOL)
