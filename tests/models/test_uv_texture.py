"""Tests of UV rasterisation, the SR input and the image metrics (facejax.models.uv_texture), and of the
ground-truth albedo textures (facejax.data.synthfaces.albedo.albedo_texture), thesis Sec. 3.2.1-3.2.2."""

import cv2
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from matplotlib.path import Path
from scipy.spatial import Delaunay

from facejax.data import synthfaces as sf
from facejax.data.synthfaces.albedo import albedo_texture
from facejax.data.synthfaces.layout import face_to_uv
from facejax.geometry.texture import sample_texture
from facejax.models import albedo_sr as sr
from facejax.models import uv_texture as ut
from facejax.synth import training_data


def _centres(res):
    """Texel-centre UVs (res, res, 2) by the documented convention: u = (j + .5)/res, v = 1 - (i + .5)/res."""
    c = (np.arange(res) + 0.5) / res
    return np.stack(np.meshgrid(c, 1.0 - c), -1)


def _linear(uv):
    # Two channels of affine functions of (u, v): barycentric interpolation reproduces them exactly.
    return np.stack([0.3 + 2.0 * uv[..., 0] - 1.5 * uv[..., 1], -0.7 * uv[..., 0] + 0.25 * uv[..., 1]], -1)


@pytest.fixture(scope="module")
def holey():
    """A Delaunay mesh of random UV points with ~30 % of its triangles removed (holes, ragged border)."""
    rng = np.random.default_rng(0)
    uv = np.concatenate([rng.uniform(0.05, 0.95, (120, 2)), [[0.02, 0.02], [0.98, 0.02], [0.5, 0.99]]])
    tri = Delaunay(uv)
    keep = np.sort(rng.permutation(len(tri.simplices))[: int(0.7 * len(tri.simplices))])
    return uv, tri, keep


@pytest.mark.parametrize("res", [37, 64])
def test_rasterising_a_linear_function_is_exact(holey, res):
    uv, tri, keep = holey
    tex, mask = ut.rasterise_uv(_linear(uv), uv, tri.simplices[keep], res)
    assert tex.shape == (res, res, 2) and tex.dtype == np.float32 and mask.shape == (res, res)
    assert 0.3 < mask.mean() < 0.9
    ref = _linear(_centres(res))
    # float32 output of values of magnitude ~2: ~2e-7 round-off.
    np.testing.assert_allclose(tex[mask], ref[mask], atol=2e-6)
    assert np.all(tex[~mask] == 0)
    # Orientation: row 0 is the top of the UV square (v near 1), so channel 1 (0.25 v - 0.7 u) rises upward.
    full, _ = ut.rasterise_uv(_linear(np.array([[0, 0], [1, 0], [1, 1], [0, 1.0]])), np.array(
        [[0, 0], [1, 0], [1, 1], [0, 1.0]]), np.array([[0, 1, 2], [0, 2, 3]]), res)
    np.testing.assert_allclose(full[0, 0, 1], -0.7 * 0.5 / res + 0.25 * (1 - 0.5 / res), atol=1e-6)


def test_mask_matches_scipy_find_simplex(holey):
    uv, tri, keep = holey
    res = 96
    _, mask = ut.rasterise_uv(np.ones((len(uv), 1)), uv, tri.simplices[keep], res)
    q = _centres(res).reshape(-1, 2)
    ref = np.isin(tri.find_simplex(q), keep).reshape(res, res)   # random vertices: no centre on an edge
    np.testing.assert_array_equal(mask, ref)


def test_mask_matches_matplotlib_path_for_two_charts_and_either_winding():
    # Two separate charts (a clockwise triangle, a counter-clockwise quad) with a gap between them.
    # Irrational offsets keep texel centres off the outlines (where point-in-polygon is ambiguous); the
    # outlines, not the triangles, are the reference, so the quad's diagonal is interior to it.
    uv = np.array([[0.05, 0.1], [0.4, 0.85], [0.45, 0.15],                  # chart A, clockwise
                   [0.55, 0.2], [0.95, 0.3], [0.9, 0.9], [0.6, 0.7]]) + np.sqrt(2) * 1e-3
    faces = np.array([[0, 1, 2], [3, 4, 5], [3, 5, 6]])
    res = 80
    _, mask = ut.rasterise_uv(np.ones((7, 1)), uv, faces, res)
    q = _centres(res).reshape(-1, 2)
    ref = Path(uv[[0, 1, 2]]).contains_points(q) | Path(uv[[3, 4, 5, 6]]).contains_points(q)
    np.testing.assert_array_equal(mask, ref.reshape(res, res))


def test_overlap_degenerate_and_out_of_range():
    big = np.array([[-0.5, -0.5], [2.5, -0.5], [-0.5, 2.5]])       # covers the whole square and beyond
    small = np.array([[0.2, 0.2], [0.6, 0.2], [0.2, 0.6]])
    line = np.array([[0.1, 0.9], [0.5, 0.9], [0.9, 0.9]])          # zero area
    uv = np.concatenate([big, small, line])
    vals = np.repeat([[1.0], [2.0], [3.0]], 3, axis=0)               # a constant per triangle
    tex, mask = ut.rasterise_uv(vals, uv, np.array([[0, 1, 2], [3, 4, 5]]), 32)
    assert mask.all()
    inside_small = Path(small).contains_points(_centres(32).reshape(-1, 2)).reshape(32, 32)
    assert inside_small.sum() > 20
    np.testing.assert_array_equal(tex[..., 0], np.where(inside_small, 2.0, 1.0))   # the later triangle wins
    _, m_line = ut.rasterise_uv(vals, uv, np.array([[6, 7, 8]]), 32)
    assert not m_line.any()
    tex0, m0 = ut.rasterise_uv(vals, uv, np.zeros((0, 3), np.int32), 8)
    assert tex0.shape == (8, 8, 1) and not m0.any()


def test_rasterise_validates():
    uv, f = np.zeros((3, 2)), np.array([[0, 1, 2]])
    with pytest.raises(ValueError, match="faces index"):
        ut.rasterise_uv(np.zeros((3, 1)), uv, np.array([[0, 1, 3]]), 8)
    with pytest.raises(ValueError, match="uv must be"):
        ut.rasterise_uv(np.zeros((4, 1)), uv, f, 8)
    with pytest.raises(ValueError, match="finite"):
        ut.rasterise_uv(np.full((3, 1), np.nan), uv, f, 8)
    with pytest.raises(ValueError, match="res"):
        ut.rasterise_uv(np.zeros((3, 1)), uv, f, 0)


def test_upsample_bilinear_half_pixel():
    # 2 pixels [0, 1] upsampled x2 with half-pixel centres: [0, 0.25, 0.75, 1] along that axis.
    x = jnp.array([0.0, 1.0]).reshape(1, 1, 2, 1) * jnp.ones((1, 2, 1, 1))
    np.testing.assert_allclose(np.asarray(ut.upsample(x, 2))[0, 0, :, 0], [0, 0.25, 0.75, 1], atol=1e-6)
    for bad in (0, 2.0):
        with pytest.raises(ValueError, match="factor"):
            ut.upsample(x, bad)


def test_low_res_input_matches_opencv_bilinear():
    top = sf.topology.irregular(400, seed=1)
    rng = np.random.default_rng(2)
    vals = rng.uniform(size=(len(top.uv), 3))
    a_up, mask = ut.low_res_input(vals, top.uv, top.faces, res_low=16, factor=4)
    low, m = ut.rasterise_uv(vals, top.uv, top.faces, 16)
    np.testing.assert_array_equal(mask, m)
    assert a_up.shape == (64, 64, 3)
    # OpenCV's INTER_LINEAR also samples at half-pixel centres and clamps at the borders.
    ref = cv2.resize(low, (64, 64), interpolation=cv2.INTER_LINEAR)
    np.testing.assert_allclose(a_up, ref, atol=1e-5)
    with pytest.raises(ValueError, match="per_vertex_albedo"):
        ut.low_res_input(vals[:, :2], top.uv, top.faces)


def test_psnr_hand_values_and_opencv():
    a = np.zeros((8, 8, 3))
    assert ut.psnr(a, a) == np.inf
    np.testing.assert_allclose(ut.psnr(a, a + 0.1), 20.0, rtol=1e-12)          # MSE 0.01 -> 20 dB
    np.testing.assert_allclose(ut.psnr(a, a + 0.1, data_range=255.0), 10 * np.log10(255 ** 2 / 0.01), rtol=1e-12)
    # Masked: only the masked-in pixels count. Error 0.2 inside (MSE 0.04 -> 13.98 dB), 1.0 outside.
    m = np.zeros((8, 8), bool)
    m[:, :4] = True
    b = np.where(m[..., None], 0.2, 1.0) * np.ones((8, 8, 3))
    np.testing.assert_allclose(ut.psnr(a, b, m), 10 * np.log10(1 / 0.04), rtol=1e-12)
    assert ut.psnr(a, np.where(m[..., None], 0.0, 1.0) * np.ones((8, 8, 3)), m) == np.inf
    rng = np.random.default_rng(3)
    x, y = rng.uniform(size=(2, 20, 24, 3))
    np.testing.assert_allclose(ut.psnr(x, y), cv2.PSNR(x, y, 1.0), rtol=1e-10)
    with pytest.raises(ValueError, match="same shape|one shape"):
        ut.psnr(x, y[:, :10])
    with pytest.raises(ValueError, match="no pixels"):
        ut.psnr(x, y, np.zeros((20, 24)))


def test_ssim_hand_values_and_opencv():
    rng = np.random.default_rng(4)
    x = rng.uniform(size=(40, 36, 3))
    y = np.clip(x + 0.1 * rng.normal(size=x.shape), 0, 1)
    assert ut.ssim(x, x) == pytest.approx(1.0, abs=1e-12)
    # OpenCV's quality module (8-bit constants) on the same images scaled to [0, 255].
    ref = np.mean(cv2.quality.QualitySSIM_compute(x * 255, y * 255)[0][:3])
    np.testing.assert_allclose(ut.ssim(x, y), ref, rtol=1e-9)
    # Constant images a, b: no variance, so SSIM = (2ab + C1) / (a^2 + b^2 + C1) everywhere.
    a, b, c1 = 0.3, 0.5, 0.01 ** 2
    np.testing.assert_allclose(ut.ssim(np.full((16, 16), a), np.full((16, 16), b)),
                               (2 * a * b + c1) / (a * a + b * b + c1), rtol=1e-9)
    # Masked: identical inside the mask, unrelated outside -> exactly 1; unmasked well below.
    m = np.zeros((40, 36), bool)
    m[5:30, 4:20] = True
    z = np.where(m[..., None], x, rng.uniform(size=x.shape))
    assert ut.ssim(x, z, m) == pytest.approx(1.0, abs=1e-12)
    assert ut.ssim(x, z) < 0.6


def test_albedo_texture_convention_and_renderer_lookup():
    ident = sf.sample_identity(jax.random.PRNGKey(5))
    tex = albedo_texture(ident, 48)
    assert tex.shape == (48, 48, 3) and tex.dtype == np.float32 and 0 <= tex.min() and tex.max() <= 1
    ref = np.asarray(sf.albedo(ident, _centres(48).reshape(-1, 2).astype(np.float32))).reshape(48, 48, 3)
    np.testing.assert_allclose(tex, ref, rtol=1e-5, atol=1e-6)      # jitted vs eager float32 round-off
    smile = sf.one_hot("smile")
    ref_s = np.asarray(sf.albedo(ident, _centres(48).reshape(-1, 2).astype(np.float32), smile)).reshape(48, 48, 3)
    np.testing.assert_allclose(albedo_texture(ident, 48, smile), ref_s, rtol=1e-5, atol=1e-6)
    assert np.abs(ref_s - ref).max() > 0.01                         # blood flow shows in the texture
    # The renderer's texture lookup reads the same convention back (bilinear: error only from curvature
    # and sharp features, so compare the median; a vertically flipped texture is far off).
    big = albedo_texture(ident, 512)
    uv = np.random.default_rng(6).uniform(size=(2000, 2)).astype(np.float32)
    truth = np.asarray(sf.albedo(ident, uv))
    assert np.median(np.abs(sample_texture(big, uv) - truth)) < 1e-4
    assert np.mean(np.abs(sample_texture(big[::-1], uv) - truth)) > 10 * np.mean(np.abs(sample_texture(big, uv) - truth))
    # ... and so does rasterising the per-vertex albedo of a fine mesh (texture interpolation error only).
    top = sf.topology.grid_for("50k")
    rast, mask = ut.rasterise_uv(np.asarray(sf.albedo(ident, top.uv)), top.uv, top.faces, 48)
    assert mask.all() and np.median(np.abs(rast - tex)) < 1e-3
    with pytest.raises(ValueError, match="res"):
        albedo_texture(ident, 0)
    with pytest.raises(ValueError, match="blendweights"):
        albedo_texture(ident, 8, np.zeros(3))


# synth.training_data.sr_data is tested here, beside the rasteriser and textures it combines (and to keep
# test_albedo_sr.py within its time budget).
def test_synthfaces_sr_data_pairs():
    top = sf.topology.grid_for(500)                                  # ~12 mm vertex spacing
    key = jax.random.PRNGKey(8)
    a_up, a_gt, mask = training_data.sr_data(key, 2, 32, 4, top.uv, top.faces)
    assert a_up.shape == a_gt.shape == (2, 32, 32, 3) and mask.shape == (32, 32) and a_up.dtype == np.float32
    assert mask.all()                                                # a grid covers the whole UV square
    # Ground truth = the albedo at the texel centres (row i <-> v = 1 - (i + .5)/32), identity 1 of the key.
    ident = jax.tree.map(lambda a: a[1], sf.sample_identities(key, 2))
    i, j = 9, 20
    uv = np.array([[(j + 0.5) / 32, 1 - (i + 0.5) / 32]], np.float32)
    np.testing.assert_allclose(a_gt[1, i, j], np.asarray(sf.albedo(ident, uv))[0], rtol=1e-5)
    # The input is a blurred version of it: close on the skin, not equal (the eyes are lost at 12 mm).
    assert 0 < np.abs(a_up - a_gt).mean() < 0.05
    eye = face_to_uv(32.0, 30.0)
    ei, ej = int((1 - eye[1]) * 32), int(eye[0] * 32)
    assert np.abs(a_up[:, ei, ej] - a_gt[:, ei, ej]).max() > 5 * np.abs(a_up - a_gt).mean()
    with pytest.raises(ValueError, match="multiple"):
        training_data.sr_data(key, 1, 30, 4, top.uv, top.faces)
