"""Transformer block (pre- and post-norm, optional cross-attention) against a numpy reference."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.special
from jax.test_util import check_grads

from facejax.nn import transformer

# Tests run jitted (one compile per shape instead of one per op) except the validation tests
# and test_unbatched*, which keep the eager path covered.
_jit_apply = jax.jit(transformer.apply, static_argnames=("heads", "post_norm"))
RTOL, ATOL = 1e-5, 1e-5  # atol 1e-5: outputs are O(1) sums of residual branches


def _normal(seed, shape, dtype=np.float32):
    """Test data from numpy (eager jax.random compiles once per shape, which dominates test time)."""
    return jnp.asarray(np.random.default_rng(seed).standard_normal(shape), dtype)


def _ln(p, x, eps):
    mu = x.mean(-1, keepdims=True)
    return (x - mu) / np.sqrt(((x - mu) ** 2).mean(-1, keepdims=True) + eps) * p["scale"] + p["bias"]


def _mha(p, x, kv, heads, bias, mask):
    """Vectorised float64 MHA of one sample: x (N, D), kv (M, Dk), bias/mask (heads, N, M)."""
    n, d = x.shape
    dh = d // heads
    q = (x @ p["q"]["w"] + p["q"]["b"]).reshape(n, heads, dh).transpose(1, 0, 2)
    k = (kv @ p["k"]["w"] + p["k"]["b"]).reshape(len(kv), heads, dh).transpose(1, 0, 2)
    v = (kv @ p["v"]["w"] + p["v"]["b"]).reshape(len(kv), heads, dh).transpose(1, 0, 2)
    logits = np.where(mask, q @ k.transpose(0, 2, 1) / np.sqrt(dh) + bias, -np.inf)
    w = np.exp(logits - logits.max(-1, keepdims=True))
    w /= w.sum(-1, keepdims=True)
    return (w @ v).transpose(1, 0, 2).reshape(n, d) @ p["out"]["w"] + p["out"]["b"]


def naive_block(params, x, heads, bias, mask, ctx, ctx_mask, post_norm, eps=1e-5):
    p = jax.tree_util.tree_map(lambda a: np.asarray(a, np.float64), params)
    x = np.asarray(x, np.float64)
    gelu = lambda t: 0.5 * t * (1 + scipy.special.erf(t / np.sqrt(2)))
    l1, l2 = p["mlp"]["layers"]
    subs = [("attn", lambda h: _mha(p["attn"], h, h, heads, bias, mask)),
            ("cross", lambda h: _mha(p["cross"], h, np.asarray(ctx, np.float64), heads, 0.0, ctx_mask)),
            ("mlp", lambda h: gelu(h @ l1["w"] + l1["b"]) @ l2["w"] + l2["b"])]
    for name, f in subs:
        if name == "cross" and ctx is None:
            continue
        if post_norm:
            x = _ln(p["norm_" + name], x + f(x), eps)
        else:
            x = x + f(_ln(p["norm_" + name], x, eps))
    return x


def _setup(seed=0, b=2, n=5, m=4, d=8, dk=6, heads=2):
    params = transformer.init(jax.random.PRNGKey(seed), d, heads=heads, mlp_ratio=2.0, cross_dim=dk)
    # randomise biases and norm affines (init sets them to constants) so the reference sees their roles
    leaves, tree = jax.tree_util.tree_flatten(params)
    leaves = [l + 0.3 * _normal(seed + 10 + i, l.shape) for i, l in enumerate(leaves)]
    return jax.tree_util.tree_unflatten(tree, leaves), _normal(seed + 1, (b, n, d)), _normal(seed + 2, (b, m, dk))


def test_init_structure():
    p = transformer.init(jax.random.PRNGKey(0), 16, heads=4)
    assert set(p) == {"norm_attn", "attn", "norm_mlp", "mlp"}
    assert p["mlp"]["layers"][0]["w"].shape == (16, 64)
    p = transformer.init(jax.random.PRNGKey(0), 16, heads=4, cross_dim=5)
    assert p["cross"]["k"]["w"].shape == (5, 16) and "norm_cross" in p


@pytest.mark.parametrize("post_norm", [False, True])
def test_matches_naive_block(post_norm):
    params, x, ctx = _setup()
    bias = _normal(7, (2, 5, 5))
    mask = jnp.asarray((np.random.default_rng(8).random((2, 1, 5, 5)) < 0.7) | np.eye(5, dtype=bool))
    cmask = jnp.array([[True, True, False, True], [True, False, True, True]])[:, None, None, :]
    y = _jit_apply(params, x, heads=2, bias=bias, mask=mask, context=ctx, context_mask=cmask,
                          post_norm=post_norm)
    assert y.shape == x.shape and y.dtype == jnp.float32
    for b in range(2):
        ref = naive_block(params, x[b], 2, np.asarray(bias), np.asarray(mask[b]), ctx[b], np.asarray(cmask[b]),
                          post_norm)
        np.testing.assert_allclose(y[b], ref, rtol=RTOL, atol=ATOL)


def test_self_attention_only_block_and_unbatched():
    params = transformer.init(jax.random.PRNGKey(1), 8, heads=4)
    x = _normal(1, (1, 3, 8))
    y = transformer.apply(params, x, heads=4)
    ref = naive_block(params, x[0], 4, 0.0, np.ones((4, 3, 3), bool), None, None, False)
    np.testing.assert_allclose(y[0], ref, rtol=RTOL, atol=ATOL)
    np.testing.assert_allclose(transformer.apply(params, x[0], heads=4), y[0], rtol=RTOL, atol=ATOL)


def test_gradients_finite_difference():
    with jax.enable_x64(True):
        params = transformer.init(jax.random.PRNGKey(2), 4, heads=2, mlp_ratio=1.0, cross_dim=3, dtype=jnp.float64)
        x = _normal(2, (1, 3, 4), jnp.float64)
        ctx = _normal(3, (1, 2, 3), jnp.float64)
        f = lambda p, x, c: _jit_apply(p, x, heads=2, context=c)
        check_grads(jax.jit(f), (params, x, ctx), order=1, modes=("rev",))


def test_permutation_equivariance_over_tokens_and_invariance_over_context():
    params, x, ctx = _setup(seed=3, b=1, n=6, m=5)
    px, pc = np.array([3, 0, 5, 1, 4, 2]), np.array([4, 2, 0, 1, 3])
    y = _jit_apply(params, x, heads=2, context=ctx)
    np.testing.assert_allclose(_jit_apply(params, x[:, px], heads=2, context=ctx[:, pc]), y[:, px],
                               rtol=RTOL, atol=ATOL)


def test_validation_errors():
    params, x, ctx = _setup()
    with pytest.raises(ValueError, match="context must be given"):
        transformer.apply(params, x, heads=2)
    plain = transformer.init(jax.random.PRNGKey(0), 8, heads=2)
    with pytest.raises(ValueError, match="context must be given"):
        transformer.apply(plain, x, heads=2, context=ctx)
    with pytest.raises(ValueError, match="context_mask"):
        transformer.apply(plain, x, heads=2, context_mask=jnp.ones((2, 1, 1, 4), bool))
