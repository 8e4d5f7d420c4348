"""Nearest and bilinear resizing against naive numpy references."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.test_util import check_grads

from facejax.nn import upsample


def _src_index(i, n_in, n_out, align_corners):
    """PyTorch's source coordinate for output index i (``interpolate(size=...)``)."""
    if align_corners:
        return 0.0 if n_out == 1 else i * (n_in - 1) / (n_out - 1)
    return max((i + 0.5) * n_in / n_out - 0.5, 0.0)


def naive_bilinear(x, size, align_corners):
    b, h, w, c = x.shape
    out = np.zeros((b, size[0], size[1], c))
    for i in range(size[0]):
        sy = _src_index(i, h, size[0], align_corners)
        y0 = min(int(math.floor(sy)), h - 1)
        y1, fy = min(y0 + 1, h - 1), sy - y0
        for j in range(size[1]):
            sx = _src_index(j, w, size[1], align_corners)
            x0 = min(int(math.floor(sx)), w - 1)
            x1, fx = min(x0 + 1, w - 1), sx - x0
            top = (1 - fx) * x[:, y0, x0] + fx * x[:, y0, x1]
            bot = (1 - fx) * x[:, y1, x0] + fx * x[:, y1, x1]
            out[:, i, j] = (1 - fy) * top + fy * bot
    return out


def _img(*shape):
    return np.random.default_rng(0).standard_normal(shape).astype(np.float32)


def test_nearest_repeats_pixels():
    x = _img(2, 3, 4, 5)
    y = upsample.nearest(jnp.asarray(x), (2, 3))
    assert y.shape == (2, 6, 12, 5) and y.dtype == jnp.float32
    ii, jj = np.meshgrid(np.arange(6), np.arange(12), indexing="ij")
    np.testing.assert_array_equal(y, x[:, ii // 2, jj // 3])
    assert upsample.nearest(jnp.asarray(x), 2).shape == (2, 6, 8, 5)


@pytest.mark.parametrize("align_corners", [False, True])
@pytest.mark.parametrize("hw,factor,size", [
    ((4, 5), 2, None),
    ((4, 5), 3, None),
    ((4, 5), None, (7, 9)),
    ((7, 5), None, (3, 2)),  # downsampling
    ((1, 5), None, (3, 1)),  # length-1 axes in and out
])
def test_bilinear_matches_naive(hw, factor, size, align_corners):
    x = _img(2, *hw, 3)
    y = upsample.bilinear(jnp.asarray(x), factor, size=size, align_corners=align_corners)
    out = size if size is not None else (hw[0] * factor, hw[1] * factor)
    assert y.shape == (2, *out, 3) and y.dtype == jnp.float32
    np.testing.assert_allclose(y, naive_bilinear(x, out, align_corners), rtol=1e-5, atol=1e-5)


def test_bilinear_float_factor_floors_size():
    y = upsample.bilinear(jnp.zeros((1, 5, 3, 1)), 1.5)
    assert y.shape == (1, 7, 4, 1)


def test_bilinear_antialias_known_weights():
    # Halving with antialias: the triangle kernel is stretched to radius 2 input pixels, so output i
    # (centre at input 2i + 0.5) weights inputs 2i-1 .. 2i+2 by (1, 3, 3, 1) / 8 away from the border.
    x = _img(1, 12, 1, 1)
    y = np.asarray(upsample.bilinear(jnp.asarray(x), size=(6, 1), antialias=True))[0, :, 0, 0]
    v = x[0, :, 0, 0].astype(np.float64)
    ref = [(v[2 * i - 1] + 3 * v[2 * i] + 3 * v[2 * i + 1] + v[2 * i + 2]) / 8 for i in range(1, 5)]
    np.testing.assert_allclose(y[1:5], ref, rtol=1e-5, atol=1e-6)


def test_resize_gradients_finite_difference():
    with jax.enable_x64(True):
        x = jnp.asarray(np.random.default_rng(1).standard_normal((1, 3, 4, 2)))
        f = jax.jit(lambda x: (upsample.bilinear(x, 2), upsample.bilinear(x, size=(5, 2), align_corners=True),
                               upsample.nearest(x, 2)))
        check_grads(f, (x,), order=1, modes=["rev"])
        assert upsample.bilinear(x, 2).dtype == jnp.float64


def test_upsample_validation():
    with pytest.raises(ValueError, match="exactly one"):
        upsample.bilinear(jnp.zeros((1, 2, 2, 1)), 2, size=(4, 4))
    with pytest.raises(ValueError, match="floating"):
        upsample.bilinear(jnp.zeros((1, 2, 2, 1), jnp.int32), 2)
    with pytest.raises(ValueError, match="factor"):
        upsample.nearest(jnp.zeros((1, 2, 2, 1)), 0)
    with pytest.raises(ValueError, match="NHWC"):
        upsample.nearest(jnp.zeros((2, 2, 1)), 2)
