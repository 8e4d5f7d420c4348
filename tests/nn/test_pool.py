"""Pooling against naive loops, and gradients."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.test_util import check_grads

from facejax.nn import pool


def _pads(padding, hw, k, s):
    if padding == "VALID":
        return [(0, 0), (0, 0)]
    if padding == "SAME":
        out = []
        for n, kk, ss in zip(hw, k, s):
            total = max((-(-n // ss) - 1) * ss + kk - n, 0)
            out.append((total // 2, total - total // 2))
        return out
    if isinstance(padding, int):
        return [(padding, padding)] * 2
    return list(padding)


def naive_pool(x, k, s, padding, op, count_include_pad=False):
    b, h, w, c = x.shape
    (pt, pb), (pl, pr) = _pads(padding, (h, w), k, s)
    ho = (h + pt + pb - k[0]) // s[0] + 1
    wo = (w + pl + pr - k[1]) // s[1] + 1
    y = np.zeros((b, ho, wo, c))
    for i in range(ho):
        for j in range(wo):
            r0, c0 = i * s[0] - pt, j * s[1] - pl
            rows = [r for r in range(r0, r0 + k[0]) if 0 <= r < h]
            cols = [q for q in range(c0, c0 + k[1]) if 0 <= q < w]
            win = x[:, rows][:, :, cols]
            if op == "max":
                y[:, i, j] = win.max(axis=(1, 2))
            else:
                y[:, i, j] = win.sum(axis=(1, 2)) / (k[0] * k[1] if count_include_pad else len(rows) * len(cols))
    return y


CASES = [
    ((2, 2), None, "VALID"),
    ((3, 3), (2, 2), "SAME"),
    ((3, 2), (1, 2), 1),
    ((3, 3), (2, 1), ((1, 0), (0, 2))),
]


@pytest.mark.parametrize("window,stride,padding", CASES)
def test_pools_match_naive(window, stride, padding):
    x = np.random.default_rng(0).standard_normal((2, 7, 6, 3)).astype(np.float32)
    s = window if stride is None else stride
    for op, fn in (("max", pool.max_pool), ("avg", pool.avg_pool)):
        y = fn(jnp.asarray(x), window, stride, padding)
        ref = naive_pool(x, window, s, padding, op)
        assert y.shape == ref.shape and y.dtype == jnp.float32
        np.testing.assert_allclose(y, ref, rtol=1e-5, atol=1e-6)
    y = pool.avg_pool(jnp.asarray(x), window, stride, padding, count_include_pad=True)
    np.testing.assert_allclose(y, naive_pool(x, window, s, padding, "avg", True), rtol=1e-5, atol=1e-6)


def test_max_pool_padding_never_wins():
    x = -np.ones((1, 3, 3, 1), np.float32)
    np.testing.assert_array_equal(pool.max_pool(jnp.asarray(x), 3, 1, "SAME"), x)


def test_global_pools():
    x = np.random.default_rng(1).standard_normal((2, 4, 5, 3)).astype(np.float32)
    np.testing.assert_allclose(pool.global_avg_pool(jnp.asarray(x)), x.mean(axis=(1, 2)), rtol=1e-5, atol=1e-6)
    assert pool.global_avg_pool(jnp.asarray(x), keepdims=True).shape == (2, 1, 1, 3)
    np.testing.assert_array_equal(pool.global_max_pool(jnp.asarray(x)), x.max(axis=(1, 2)))


def test_pool_gradients_finite_difference():
    with jax.enable_x64(True):
        # Distinct values keep max pooling differentiable at the test point.
        x = jnp.asarray(np.random.default_rng(2).permutation(50)[:32].reshape(1, 4, 4, 2) / 10.0)
        for f in (lambda x: pool.avg_pool(x, 3, 2, "SAME"), lambda x: pool.max_pool(x, 2, 1, 1),
                  pool.global_avg_pool):
            check_grads(jax.jit(f), (x,), order=1, modes=["rev"], eps=1e-4)
        assert pool.avg_pool(x, 2).dtype == jnp.float64


def test_pool_validation():
    with pytest.raises(ValueError, match="NHWC"):
        pool.max_pool(jnp.zeros((4, 4, 1)), 2)
    with pytest.raises(ValueError, match="floating"):
        pool.avg_pool(jnp.zeros((1, 4, 4, 1), jnp.int32), 2)
    with pytest.raises(ValueError, match="window"):
        pool.avg_pool(jnp.zeros((1, 4, 4, 1)), 0)
