"""XCiT block with a 1x1 token-wise layer, against a numpy reference of the block equations."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.special
from hypothesis import given, settings
from hypothesis import strategies as st
from jax.test_util import check_grads

from facejax.nn import xca, xcit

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


def naive_lpi(p, h, valid, bn):
    """1x1 LPI (thesis Sec. 3.3.1) by its formulas: BN(GELU(h W1 + c1)) W2 + c2 (diagonal W for depthwise)."""
    lin = lambda q, v: v * q["w"] + q["b"] if q["w"].ndim == 1 else v @ q["w"] + q["b"]  # noqa: E731
    y = _gelu(lin(p["fc1"], h))
    if "bn" not in p:
        return y
    if bn == "batch":
        rows = y[valid > 0]
        mean, var = rows.mean(0), rows.var(0)
    else:
        mean, var = p["bn_stats"]["mean"], p["bn_stats"]["var"]
    return lin(p["fc2"], (y - mean) / np.sqrt(var + 1e-5) * p["bn"]["scale"] + p["bn"]["bias"])


def naive_block(params, x, heads, valid, eps=1e-6, bn="stats"):
    p = jax.tree_util.tree_map(lambda a: np.asarray(a, np.float64), params)
    x = np.asarray(x, np.float64)
    x = x + p["gamma_attn"] * _xca(p["attn"], _ln(p["norm_attn"], x, eps), heads, valid)
    x = x + p["gamma_lpi"] * naive_lpi(p["lpi"], _ln(p["norm_lpi"], x, eps), valid, bn)
    l1, l2 = p["mlp"]["layers"]
    h = _gelu(_ln(p["norm_mlp"], x, eps) @ l1["w"] + l1["b"]) @ l2["w"] + l2["b"]
    return x + p["gamma_mlp"] * h


def _setup(seed=0, b=2, n=6, d=8, heads=2, lpi="linear"):
    params = xcit.init(jax.random.PRNGKey(seed), d, heads=heads, mlp_ratio=2.0, lpi=lpi)
    # randomise the parameters that init sets to constants, so the reference sees their roles
    leaves, tree = jax.tree_util.tree_flatten(params)
    leaves = [l + 0.3 * _normal(seed + 10 + i, l.shape) for i, l in enumerate(leaves)]
    return jax.tree_util.tree_unflatten(tree, leaves), _normal(seed + 1, (b, n, d))


def test_init_structure_and_layer_scale():
    p = xcit.init(jax.random.PRNGKey(0), 16, heads=4)
    assert p["mlp"]["layers"][0]["w"].shape == (16, 64) and p["lpi"]["fc1"]["w"].shape == (16, 16)
    assert set(p["lpi"]) == {"fc1"}
    dense = xcit.init(jax.random.PRNGKey(0), 16, heads=4, lpi="dense")["lpi"]
    assert dense["fc2"]["w"].shape == (16, 16) and set(dense["bn_stats"]) == {"mean", "var"}
    assert xcit.init(jax.random.PRNGKey(0), 16, heads=4, lpi="depthwise")["lpi"]["fc1"]["w"].shape == (16,)
    for g in ("gamma_attn", "gamma_lpi", "gamma_mlp"):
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


@pytest.mark.parametrize("lpi", ["dense", "depthwise"])
@pytest.mark.parametrize("bn", ["batch", "stats"])
def test_lpi_with_batchnorm_matches_naive(lpi, bn):
    params, x = _setup(seed=3, lpi=lpi)
    valid = np.array([[1, 0, 1, 1, 0, 1], [1, 1, 1, 1, 1, 0]], bool)
    y, stats = xcit.apply(params, x, heads=2, mask=jnp.asarray(valid), bn=bn, return_bn_stats=True)
    if bn == "stats":
        for b in range(2):
            np.testing.assert_allclose(y[b], naive_block(params, x[b], 2, valid[b].astype(float)),
                                       rtol=RTOL, atol=ATOL)
        return
    # batch statistics pool the valid tokens of both samples: compare the whole batch at once
    p = jax.tree_util.tree_map(lambda a: np.asarray(a, np.float64), params)
    xs = np.asarray(x, np.float64)
    h = np.stack([xs[b] + p["gamma_attn"] * _xca(p["attn"], _ln(p["norm_attn"], xs[b], 1e-6), 2,
                                                    valid[b].astype(float)) for b in range(2)])
    hn = _ln(p["norm_lpi"], h.reshape(-1, 8), 1e-6)
    want = h.reshape(-1, 8) + p["gamma_lpi"] * naive_lpi(p["lpi"], hn, valid.reshape(-1), "batch")
    got = np.asarray(y).reshape(-1, 8)
    l1, l2 = p["mlp"]["layers"]
    want = want + p["gamma_mlp"] * (_gelu(_ln(p["norm_mlp"], want, 1e-6) @ l1["w"] + l1["b"]) @ l2["w"] + l2["b"])
    np.testing.assert_allclose(got[valid.reshape(-1)], want[valid.reshape(-1)], rtol=RTOL, atol=ATOL)
    # the returned batch statistics are those of the valid tokens only
    lin = (lambda q, v: v * q["w"] + q["b"]) if lpi == "depthwise" else (lambda q, v: v @ q["w"] + q["b"])
    pre = _gelu(lin(p["lpi"]["fc1"], hn))[valid.reshape(-1)]
    np.testing.assert_allclose(stats["mean"], pre.mean(0), rtol=RTOL, atol=ATOL)
    np.testing.assert_allclose(stats["var"], pre.var(0), rtol=RTOL, atol=ATOL)


def test_attention_from_chunk_statistics_equals_whole_set():
    params, x = _setup(seed=4, n=9, lpi="dense")
    whole = xcit.apply(params, x, heads=2)
    chunks = [x[:, :4], x[:, 4:7], x[:, 7:]]
    stats = [xcit.attention_statistics(params, c, heads=2) for c in chunks]
    total = jax.tree_util.tree_map(lambda *a: sum(a), *stats)
    attn = xca.attention_from_statistics(params["attn"], total)
    parts = jnp.concatenate([xcit.apply(params, c, heads=2, attn=attn) for c in chunks], axis=1)
    np.testing.assert_allclose(parts, whole, rtol=RTOL, atol=ATOL)


def test_set_bn_stats_is_used_in_stats_mode():
    params, x = _setup(seed=5, lpi="dense")
    _, stats = xcit.apply(params, x, heads=2, bn="batch", return_bn_stats=True)
    p2 = xcit.set_bn_stats(params, stats)
    np.testing.assert_allclose(xcit.apply(p2, x, heads=2, bn="stats"), xcit.apply(params, x, heads=2, bn="batch"),
                               rtol=RTOL, atol=ATOL)
    with pytest.raises(ValueError, match="no BatchNorm"):
        xcit.set_bn_stats(_setup(lpi="linear")[0], stats)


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
    with pytest.raises(ValueError, match="lpi must be"):
        xcit.init(jax.random.PRNGKey(0), 8, heads=2, lpi="conv3x3")
    with pytest.raises(ValueError, match="bn must be"):
        xcit.apply(_setup(lpi="dense")[0], x, heads=2, bn="train")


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
