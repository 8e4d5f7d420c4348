"""Multi-head attention and ALiBi helpers against a naive numpy reference and exact values."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from jax.test_util import check_grads

from facejax.nn import attention

# Tests run jitted (one compile per shape instead of one per op) except the validation tests
# and test_unbatched*, which keep the eager path covered.
_jit_apply = jax.jit(attention.apply, static_argnames="heads")
RTOL, ATOL = 1e-5, 1e-6


def _normal(seed, shape, dtype=np.float32):
    """Test data from numpy (eager jax.random compiles once per shape, which dominates test time)."""
    return jnp.asarray(np.random.default_rng(seed).standard_normal(shape), dtype)


def naive_mha(params, x, heads, context=None, bias=None, mask=None):
    """Loop over batch and heads in float64 numpy; masked logits -> -inf, fully masked row -> uniform."""
    p = jax.tree_util.tree_map(lambda a: np.asarray(a, np.float64), params)
    x = np.asarray(x, np.float64)
    kv = x if context is None else np.asarray(context, np.float64)
    b, n, d = x.shape
    m, dh = kv.shape[1], d // heads
    q = x @ p["q"]["w"] + p["q"].get("b", 0.0)
    k = kv @ p["k"]["w"] + p["k"].get("b", 0.0)
    v = kv @ p["v"]["w"] + p["v"].get("b", 0.0)
    full = (b, heads, n, m)
    bias = np.zeros(full) if bias is None else np.broadcast_to(np.asarray(bias, np.float64), full)
    mask = np.ones(full, bool) if mask is None else np.broadcast_to(np.asarray(mask), full)
    y = np.zeros((b, n, d))
    for bi in range(b):
        for h in range(heads):
            sl = slice(h * dh, (h + 1) * dh)
            for i in range(n):
                logits = np.array([q[bi, i, sl] @ k[bi, j, sl] / math.sqrt(dh) + bias[bi, h, i, j]
                                   for j in range(m)])
                if mask[bi, h, i].any():
                    logits = np.where(mask[bi, h, i], logits, -np.inf)
                    w = np.exp(logits - logits.max())
                else:
                    w = np.ones(m)
                w /= w.sum()
                y[bi, i, sl] = w @ v[bi, :, sl]
    return y @ p["out"]["w"] + p["out"]["b"]


def _setup(seed=0, b=2, n=5, d=8, heads=2, m=None, dk=None):
    params = attention.init(jax.random.PRNGKey(seed), d, heads=heads, kv_dim=dk)
    x = _normal(seed, (b, n, d))
    ctx = None if m is None else _normal(seed + 1, (b, m, dk or d))
    return params, x, ctx


def test_init_shapes():
    p = attention.init(jax.random.PRNGKey(0), 8, heads=2, kv_dim=6, qkv_bias=False)
    assert p["q"]["w"].shape == (8, 8) and p["k"]["w"].shape == (6, 8) and p["v"]["w"].shape == (6, 8)
    assert "b" not in p["q"] and p["out"]["b"].shape == (8,)


def test_self_attention_matches_naive():
    params, x, _ = _setup()
    y = _jit_apply(params, x, heads=2)
    assert y.shape == x.shape and y.dtype == jnp.float32
    np.testing.assert_allclose(y, naive_mha(params, x, 2), rtol=RTOL, atol=ATOL)


def test_cross_attention_with_bias_and_mask_matches_naive():
    params, x, ctx = _setup(seed=1, n=4, m=6, dk=3, heads=4)
    bias = _normal(5, (4, 4, 6))  # (heads, N, M)
    mask = np.random.default_rng(6).random((2, 1, 4, 6)) < 0.6
    mask[0, 0, 1] = False  # one fully masked row
    mask = jnp.asarray(mask)
    y = _jit_apply(params, x, heads=4, context=ctx, bias=bias, mask=mask)
    assert y.shape == (2, 4, 8)
    assert np.all(np.isfinite(y))
    np.testing.assert_allclose(y, naive_mha(params, x, 4, ctx, bias, mask), rtol=RTOL, atol=ATOL)


def test_unbatched_equals_batched():
    params, x, _ = _setup(b=1)
    np.testing.assert_allclose(attention.apply(params, x[0], heads=2), attention.apply(params, x, heads=2)[0],
                               rtol=RTOL, atol=ATOL)


def test_alibi_causal_through_apply_matches_naive():
    params, x, _ = _setup(seed=2, n=6, heads=2)
    bias = attention.alibi_bias(attention.alibi_slopes(2), 6, 6, causal=True)
    mask = attention.causal_mask(6)
    y = _jit_apply(params, x, heads=2, bias=bias, mask=mask)
    np.testing.assert_allclose(y, naive_mha(params, x, 2, bias=bias, mask=mask), rtol=RTOL, atol=ATOL)
    # causal: the output at position 0 cannot depend on later tokens
    x2 = x.at[:, 1:].set(7.0)
    np.testing.assert_allclose(_jit_apply(params, x2, heads=2, bias=bias, mask=mask)[:, 0], y[:, 0],
                               rtol=RTOL, atol=ATOL)


def test_gradients_finite_difference():
    with jax.enable_x64(True):
        params = attention.init(jax.random.PRNGKey(3), 4, heads=2, kv_dim=3, dtype=jnp.float64)
        x = _normal(3, (1, 3, 4), jnp.float64)
        ctx = _normal(4, (1, 4, 3), jnp.float64)
        bias = _normal(5, (2, 3, 4), jnp.float64)
        mask = jnp.array([True, True, False, True])[None, None, None]
        f = lambda p, x, c, bb: _jit_apply(p, x, heads=2, context=c, bias=bb, mask=mask)
        check_grads(jax.jit(f), (params, x, ctx, bias), order=1, modes=("rev",))


def test_alibi_slopes_known_values():
    np.testing.assert_array_equal(attention.alibi_slopes(8), [2.0 ** -i for i in range(1, 9)])
    # 6 heads: the 4-head slopes, then the odd-indexed 8-head slopes (Press et al. 2022)
    np.testing.assert_array_equal(attention.alibi_slopes(6), [1 / 4, 1 / 16, 1 / 64, 1 / 256, 1 / 2, 1 / 8])
    np.testing.assert_array_equal(attention.alibi_slopes(1), [2.0 ** -8])
    np.testing.assert_allclose(attention.alibi_slopes(16)[:2], [2 ** -0.5, 2 ** -1.0], rtol=1e-7)


def test_alibi_bias_values():
    s = jnp.array([0.5, 0.25])
    sym = attention.alibi_bias(s, 3, 4)
    i, j = np.arange(3)[:, None], np.arange(4)[None]
    np.testing.assert_array_equal(sym, -np.array([0.5, 0.25])[:, None, None] * np.abs(i - j))
    cau = attention.alibi_bias(s, 3, 3, causal=True)
    assert cau[0, 2, 0] == -1.0 and cau[1, 2, 1] == -0.25 and cau[0, 0, 2] == 0.0


def test_masks():
    np.testing.assert_array_equal(attention.causal_mask(3), [[1, 0, 0], [1, 1, 0], [1, 1, 1]])
    pm = attention.padding_mask(jnp.array([2, 0, 3]), 3)
    assert pm.shape == (3, 1, 1, 3)
    np.testing.assert_array_equal(pm[:, 0, 0], [[1, 1, 0], [0, 0, 0], [1, 1, 1]])


def test_validation_errors():
    params, x, _ = _setup()
    with pytest.raises(ValueError, match="multiple of heads"):
        attention.init(jax.random.PRNGKey(0), 6, heads=4)
    with pytest.raises(ValueError, match="x must be"):
        attention.apply(params, x[..., :4], heads=2)
    with pytest.raises(ValueError, match="context must be"):
        attention.apply(params, x, heads=2, context=x[:1])
    with pytest.raises(ValueError, match="mask must broadcast"):
        attention.apply(params, x, heads=2, mask=jnp.ones((3, 5), bool))
    with pytest.raises(ValueError, match="boolean"):
        attention.apply(params, x, heads=2, mask=jnp.ones((5, 5)))
    with pytest.raises(ValueError, match="bias must broadcast"):
        attention.apply(params, x, heads=2, bias=jnp.ones((3, 5, 5)))


@settings(max_examples=20, deadline=None)
@given(n=st.integers(2, 6), seed=st.integers(0, 2 ** 16), data=st.data())
def test_permutation_equivariance(n, seed, data):
    params, x, _ = _setup(seed=seed, b=1, n=n)
    perm = np.array(data.draw(st.permutations(range(n))))
    y = _jit_apply(params, x, heads=2)
    y_perm = _jit_apply(params, x[:, perm], heads=2)
    np.testing.assert_allclose(y_perm, y[:, perm], rtol=RTOL, atol=ATOL)


@settings(max_examples=20, deadline=None)
@given(n=st.integers(2, 6), seed=st.integers(0, 2 ** 16), scale=st.floats(-100, 100), data=st.data())
def test_masked_keys_do_not_affect_valid_outputs(n, seed, scale, data):
    params, x, _ = _setup(seed=seed, b=1, n=n)
    valid = np.array(data.draw(st.lists(st.booleans(), min_size=n, max_size=n)))
    valid[data.draw(st.integers(0, n - 1))] = True
    mask = jnp.asarray(valid)[None, None, None, :]  # key mask (B, 1, 1, N)
    x2 = x.at[:, ~valid].set(scale * _normal(seed + 1, x[:, ~valid].shape))
    y = _jit_apply(params, x, heads=2, mask=mask)
    y2 = _jit_apply(params, x2, heads=2, mask=mask)
    np.testing.assert_allclose(y2[:, valid], y[:, valid], rtol=RTOL, atol=ATOL)
