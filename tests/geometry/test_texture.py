"""Tests for facejax.geometry.texture.sample_texture: the UV convention on hand values, a naive bilinear
reference with clamped borders, and bad input."""

import numpy as np
import pytest

from facejax.geometry.texture import sample_texture


def _naive_bilinear(tex, uv):
    """Texel [i, j] centred at u = (j + 0.5) / W, v = 1 - (i + 0.5) / H; border texels extend outwards."""
    H, W, C = tex.shape
    out = np.zeros((len(uv), C))
    for k, (u, v) in enumerate(uv):
        x = min(max(u * W - 0.5, 0.0), W - 1.0)              # column, clamped to the texel centres
        y = min(max((1.0 - v) * H - 0.5, 0.0), H - 1.0)      # row (row 0 is v = 1)
        j0, i0 = int(np.floor(x)), int(np.floor(y))
        j1, i1 = min(j0 + 1, W - 1), min(i0 + 1, H - 1)
        fx, fy = x - j0, y - i0
        out[k] = ((1 - fy) * ((1 - fx) * tex[i0, j0] + fx * tex[i0, j1])
                  + fy * ((1 - fx) * tex[i1, j0] + fx * tex[i1, j1]))
    return out


def test_uv_convention_on_hand_values():
    tex = np.zeros((4, 8, 3))
    tex[..., 0] = np.arange(8)[None, :]                                  # red = column index
    tex[..., 1] = np.arange(4)[::-1, None]                               # green = 3 - row: v up
    uv = np.array([[0.5 / 8, 0.5 / 4], [1.0, 1.0], [0.5, 0.5]])
    got = sample_texture(tex, uv)
    np.testing.assert_allclose(got[:, 0], [0.0, 7.0, 3.5])
    np.testing.assert_allclose(got[:, 1], [0.0, 3.0, 1.5])


def test_matches_a_naive_bilinear_lookup_with_clamped_borders():
    rng = np.random.default_rng(0)
    tex = rng.uniform(-1.0, 2.0, (5, 7, 2))
    uv = np.concatenate([rng.uniform(0.0, 1.0, (200, 2)), [[0, 0], [1, 1], [0, 1], [1, 0]]])
    got = sample_texture(tex, uv)
    assert got.shape == (len(uv), 2) and got.dtype == np.float64
    np.testing.assert_allclose(got, _naive_bilinear(tex, uv), rtol=1e-12, atol=1e-12)
    one = sample_texture(np.full((1, 1, 1), 0.25), uv)                   # a single texel is constant
    np.testing.assert_allclose(one, 0.25, rtol=1e-12)                    # weights sum to 1 up to rounding


@pytest.mark.parametrize("bad", [np.zeros((4, 0, 3)), np.zeros((4, 4)), np.full((2, 2, 1), np.nan)])
def test_rejects_bad_textures(bad):
    with pytest.raises(ValueError, match="texture"):
        sample_texture(bad, np.zeros((3, 2)))
