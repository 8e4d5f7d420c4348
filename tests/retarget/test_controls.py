"""Tests for facejax.retarget.controls: the painted strength map and the calibrated strength map
kappa (thesis Sec. 4.2.4, Fig. 4.18) on SynthFaceDB (5k grid, about 40 patches, two identities, a rig of the first
12 expressions; the other 12 are calibration shapes).

References: texture lookups written out by hand (a linear ramp is reproduced exactly by bilinear
interpolation; a naive per-vertex bilinear loop for a random image); kappa against a dense
least-squares solve of the same objective built from the raw shapes with per-patch loops and
neighbours from the mesh edges; an exact-gain construction where kappa must come out as 1.7."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from facejax.data import synthfaces as sf
from facejax.geometry import mesh
from facejax.retarget import controls as ct
from facejax.retarget import patch_fit as pf
from facejax.retarget import patches as pt

N_RIG = 12
CALIB = list(range(N_RIG, 24))           # held out of the rig


@pytest.fixture(scope="module")
def data():
    top = sf.topology.grid_for("5k")
    ids = sf.sample_identities(jax.random.PRNGKey(0), 2)
    shapes = np.asarray(sf.faces_for(ids, top.uv, jnp.eye(24)), np.float64)     # (2, 24, V, 3)
    lay = pt.build_patch_layout(shapes[0, 0], top.faces, 40, 2)
    src = pf.build_patch_blendshape_model(shapes[0, :N_RIG], lay)
    tgt = pf.build_patch_blendshape_model(shapes[1, :N_RIG], lay)
    return dict(S=shapes[0], T=shapes[1], uv=np.asarray(top.uv, np.float64), faces=top.faces, lay=lay,
                src=src, tgt=tgt)


@pytest.fixture(scope="module")
def system(data):
    return pf.prepare_fit(data["src"])


def _core_means(lay, values):
    core = np.asarray(lay.core)
    return np.array([values[core == p].mean() for p in range(lay.n_patches)])


# --------------------------------------------------------------------------------- painted strength

def test_constant_texture_gives_the_constant(data):
    s = ct.strength_from_texture(np.full((16, 24), 0.37), data["uv"], data["lay"])
    assert s.shape == (data["lay"].n_patches,) and s.dtype == np.float32
    np.testing.assert_allclose(s, 0.37, rtol=1e-6)


def test_linear_ramps_give_the_core_mean_of_the_ramp(data):
    """A ramp in u (along the columns) or in v (up, row 0 = v = 1) sampled at texel centres is
    reproduced exactly by bilinear interpolation, and clamps to the border texels' values."""
    uv, lay = data["uv"], data["lay"]
    H, W = 12, 20
    u_centre = (np.arange(W) + 0.5) / W
    v_centre = 1.0 - (np.arange(H) + 0.5) / H                      # row 0 is the top of the image
    ramp_u = np.broadcast_to(0.2 + 1.5 * u_centre[None, :], (H, W))
    ramp_v = np.broadcast_to(-0.3 + 2.0 * v_centre[:, None], (H, W))
    u = np.clip(uv[:, 0], 0.5 / W, 1 - 0.5 / W)
    v = np.clip(uv[:, 1], 0.5 / H, 1 - 0.5 / H)
    np.testing.assert_allclose(ct.strength_from_texture(ramp_u, uv, lay), _core_means(lay, 0.2 + 1.5 * u),
                               rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(ct.strength_from_texture(ramp_v, uv, lay), _core_means(lay, -0.3 + 2.0 * v),
                               rtol=1e-6, atol=1e-6)


def test_random_texture_against_a_naive_bilinear_lookup(data):
    uv, lay = data["uv"], data["lay"]
    H, W = 7, 9
    tex = np.random.default_rng(0).uniform(0, 2, (H, W))
    vals = np.empty(len(uv))
    for n, (u, v) in enumerate(uv):
        x = min(max(u * W - 0.5, 0.0), W - 1.0)                   # column coordinate, clamped
        y = min(max((1.0 - v) * H - 0.5, 0.0), H - 1.0)           # row coordinate, v up
        j0, i0 = min(int(x), W - 2), min(int(y), H - 2)
        fx, fy = x - j0, y - i0
        vals[n] = ((1 - fy) * ((1 - fx) * tex[i0, j0] + fx * tex[i0, j0 + 1])
                   + fy * ((1 - fx) * tex[i0 + 1, j0] + fx * tex[i0 + 1, j0 + 1]))
    np.testing.assert_allclose(ct.strength_from_texture(tex, uv, lay), _core_means(lay, vals), rtol=1e-5)


def test_painted_half_face(data):
    """A texture that is 0 on the subject's left half (u > 0.5, +x on SynthFaceDB) and 1 elsewhere gives
    0 on the patches whose cores lie there and 1 on those on the other side."""
    uv, lay, S = data["uv"], data["lay"], data["S"]
    tex = np.ones((8, 64))
    tex[:, 32:] = 0.0
    s = ct.strength_from_texture(tex, uv, lay)
    core = np.asarray(lay.core)
    cu = np.array([[uv[core == p, 0].min(), uv[core == p, 0].max()] for p in range(lay.n_patches)])
    right, left = cu[:, 1] < 0.5 - 1 / 64, cu[:, 0] > 0.5 + 1 / 64
    assert right.sum() >= 5 and left.sum() >= 5
    np.testing.assert_array_equal(s[right], 1.0)
    np.testing.assert_array_equal(s[left], 0.0)
    assert all(S[0, core == p, 0].mean() > 0 for p in np.nonzero(left)[0])


def test_texture_bad_inputs(data):
    uv, lay = data["uv"], data["lay"]
    tex = np.ones((4, 4))
    with pytest.raises(ValueError, match="texture"):
        ct.strength_from_texture(np.ones((4, 4, 1)), uv, lay)
    with pytest.raises(ValueError, match="texture"):
        ct.strength_from_texture(np.ones((0, 4)), uv, lay)
    bad = tex.copy()
    bad[1, 2] = np.nan
    with pytest.raises(ValueError, match="finite"):
        ct.strength_from_texture(bad, uv, lay)
    with pytest.raises(ValueError, match="uv must have shape"):
        ct.strength_from_texture(tex, uv[:-1], lay)          # vertex count differs from the layout
    with pytest.raises(ValueError, match="uv must have shape"):
        ct.strength_from_texture(tex, uv[:, :1], lay)
    out = uv.copy()
    out[3, 1] = 1.2
    with pytest.raises(ValueError, match=r"\[0, 1\]"):
        ct.strength_from_texture(tex, out, lay)
    out[3, 1] = np.nan
    with pytest.raises(ValueError, match="finite"):
        ct.strength_from_texture(tex, out, lay)


# -------------------------------------------------------------------------------------- calibration

def _reference_kappa(data, alpha, gamma, calib_tgt, lam_kappa, min_rms_mm=1e-3):
    """Dense least squares of sum_p sum_c ||k_p D_c - Delta_c||^2 + lam sum_p sum_{q in N(p)} (k_p - k_q)^2,
    written from the raw target shapes: per-patch vertex lists, neighbours from the mesh edges between
    cores (ordered pairs: each unordered pair twice), patches moved by less than ``min_rms_mm`` RMS
    fixed at 1."""
    T, lay, faces = data["T"], data["lay"], data["faces"]
    idx, mask = np.asarray(lay.index), np.asarray(lay.mask)
    P = lay.n_patches
    blocks, targets, sq, count = [], [], np.zeros(P), np.zeros(P)
    for p in range(P):
        verts = idx[p][mask[p]]
        dT = T[1:N_RIG, verts] - T[0, verts]                           # (N-1, n_p, 3)
        for c in range(len(calib_tgt)):
            D = np.einsum("i,ivk->vk", alpha[c, p] * gamma[p], dT).ravel()
            col = np.zeros((D.size, P))
            col[:, p] = D
            blocks.append(col)
            targets.append((calib_tgt[c, verts] - T[0, verts]).ravel())
            sq[p] += D @ D
            count[p] += len(verts)
    core = np.asarray(lay.core)
    e = mesh.edges(faces)
    ordered = {(a, b) for u, v in zip(core[e[:, 0]], core[e[:, 1]]) if u != v for a, b in ((u, v), (v, u))}
    for a, b in sorted(ordered):
        row = np.zeros((1, P))
        row[0, a], row[0, b] = np.sqrt(lam_kappa), -np.sqrt(lam_kappa)
        blocks.append(row)
        targets.append(np.zeros(1))
    A, y = np.concatenate(blocks), np.concatenate(targets)
    fixed = np.sqrt(sq / count) < min_rms_mm
    y = y - A[:, fixed].sum(1)                                         # kappa = 1 there
    kappa = np.ones(P)
    kappa[~fixed] = np.linalg.lstsq(A[:, ~fixed], y, rcond=None)[0]
    return kappa, fixed


@pytest.mark.parametrize("lam_kappa", [0.0, 30.0])
def test_kappa_matches_a_dense_least_squares_reference(data, system, lam_kappa):
    """Held-out calibration expressions, source shapes under a rigid motion, thesis fit weights."""
    S, T, src, tgt = data["S"], data["T"], data["src"], data["tgt"]
    rot = Rotation.from_rotvec([0.1, -0.15, 0.05]).as_matrix()
    calib_src = S[CALIB] @ rot.T + np.array([3.0, -8.0, 12.0])
    calib_tgt = T[CALIB]
    kappa = ct.calibrate_strength_map(src, tgt, calib_src, calib_tgt, lam_kappa=lam_kappa, clip=None, system=system)
    alpha = np.asarray(pf.fit_patch_blendshapes(src, calib_src, system=system).alpha, np.float64)
    ref, fixed = _reference_kappa(data, alpha, np.ones(alpha.shape[1:]), calib_tgt, lam_kappa)
    assert kappa.shape == (data["lay"].n_patches,) and kappa.dtype == np.float32
    # the calibration informs most patches and moves kappa away from 1 (the test can fail)
    assert (~fixed).sum() >= 30 and np.abs(ref[~fixed] - 1).max() > 0.2
    # the moments are float64 from the same (float32) fit coefficients; the result is float32
    np.testing.assert_allclose(kappa, ref, rtol=1e-5, atol=1e-6)
    np.testing.assert_array_equal(kappa[fixed], 1.0)
    if lam_kappa > 0:        # the smoothing is active: neighbours are closer than without it
        raw, _ = _reference_kappa(data, alpha, np.ones(alpha.shape[1:]), calib_tgt, 0.0)
        pairs = np.asarray(data["lay"].pairs)
        rough = lambda k: np.sum((k[pairs[:, 0]] - k[pairs[:, 1]]) ** 2)
        assert rough(kappa) < 0.5 * rough(raw)


def _exact_gain_case(data, gain, seed=0):
    """Calibration sources that the rig spans exactly (global blends of rig shapes, under a rigid
    motion) and targets = the target rig at ``gain`` times the same blend weights: with lam_reg = 0
    the fit recovers the weights in every patch, so the least-squares gain is ``gain`` exactly."""
    S, T = data["S"], data["T"]
    rng = np.random.default_rng(seed)
    w = rng.uniform(-0.2, 1.0, (3, N_RIG - 1))
    src_shapes = S[0] + np.einsum("ci,ivk->cvk", w, S[1:N_RIG] - S[0])
    rot = Rotation.from_rotvec(rng.normal(0, 0.12, 3)).as_matrix()
    calib_src = src_shapes @ rot.T + rng.normal(0, 10.0, 3)
    calib_tgt = T[0] + gain * np.einsum("ci,ivk->cvk", w, T[1:N_RIG] - T[0])
    # RMS motion of each patch (mm): below the library's default cut of 1e-3 mm a patch is
    # uninformative (kappa = 1)
    idx, mask = np.asarray(data["lay"].index), np.asarray(data["lay"].mask)
    disp = np.einsum("ci,ivk->cvk", w, T[1:N_RIG] - T[0])
    rms = np.array([np.sqrt(np.mean(np.sum(disp[:, idx[p][mask[p]]] ** 2, -1)))
                    for p in range(data["lay"].n_patches)])
    return calib_src, calib_tgt, rms


def _still_free(rms):
    """Patches clearly below / above the default 1e-3 mm cut (a factor 2 margin either way)."""
    return rms < 5e-4, rms > 2e-3


def test_exact_gain_is_recovered(data):
    src, tgt = data["src"], data["tgt"]
    calib_src, calib_tgt, rms = _exact_gain_case(data, 1.7)
    still, free = _still_free(rms)
    gamma = np.random.default_rng(3).uniform(0.5, 1.0, N_RIG - 1)    # alpha * gamma is what transfers
    kappa = ct.calibrate_strength_map(src, tgt, calib_src, calib_tgt, gamma, clip=None, lam_reg=0.0)
    assert free.sum() >= 30 and still.sum() >= 1
    # float32 fit under the rigid motion: measured max error 2e-5
    np.testing.assert_allclose(kappa[free], 1.7, atol=2e-4)
    np.testing.assert_array_equal(kappa[still], 1.0)
    # with min_rms_mm = 0 even the barely moving patches give the exact gain (float64 moments)
    every = ct.calibrate_strength_map(src, tgt, calib_src, calib_tgt, gamma, clip=None, lam_reg=0.0, min_rms_mm=0.0)
    np.testing.assert_allclose(every, 1.7, atol=2e-4)
    # with smoothing and no patch held at 1: the constant gain zeroes every residual, so it is still the
    # minimum, and the smoothing steadies the barely moving patches too
    smooth = ct.calibrate_strength_map(src, tgt, calib_src, calib_tgt, gamma, clip=None, lam_kappa=30.0,
                                       lam_reg=0.0, min_rms_mm=0.0)
    np.testing.assert_allclose(smooth, 1.7, atol=2e-4)


def test_clip(data):
    src, tgt = data["src"], data["tgt"]
    system = pf.prepare_fit(src, lam_reg=0.0)
    big_src, big_tgt, rms = _exact_gain_case(data, 5.0)
    still, free = _still_free(rms)
    np.testing.assert_allclose(ct.calibrate_strength_map(src, tgt, big_src, big_tgt, system=system)[free], 3.0)
    neg_src, neg_tgt, _ = _exact_gain_case(data, -1.0)
    k = ct.calibrate_strength_map(src, tgt, neg_src, neg_tgt, system=system)
    np.testing.assert_array_equal(k[free], 0.0)
    raw = ct.calibrate_strength_map(src, tgt, neg_src, neg_tgt, system=system, clip=None)
    np.testing.assert_allclose(raw[free], -1.0, atol=2e-4)
    mid_src, mid_tgt, _ = _exact_gain_case(data, 1.7)
    k = ct.calibrate_strength_map(src, tgt, mid_src, mid_tgt, system=system, clip=(1.2, 1.5))
    np.testing.assert_allclose(k[free], 1.5)
    np.testing.assert_allclose(k[still], 1.2)          # the uninformative 1 is clipped too


def test_calibration_bad_inputs(data, system):
    S, T, src, tgt, lay = data["S"], data["T"], data["src"], data["tgt"], data["lay"]
    cs, ctg = S[CALIB[:2]], T[CALIB[:2]]
    with pytest.raises(ValueError, match="same number"):
        ct.calibrate_strength_map(src, tgt, cs, T[CALIB[:3]], system=system)
    with pytest.raises(ValueError, match="calib_src"):
        ct.calibrate_strength_map(src, tgt, cs[:, :-1], ctg, system=system)
    with pytest.raises(ValueError, match="calib_tgt"):
        ct.calibrate_strength_map(src, tgt, cs, ctg[0], system=system)
    with pytest.raises(ValueError, match="calib_src"):
        ct.calibrate_strength_map(src, tgt, cs[:0], ctg[:0], system=system)
    nan = ctg.copy()
    nan[1, 5, 0] = np.nan
    with pytest.raises(ValueError, match="finite"):
        ct.calibrate_strength_map(src, tgt, cs, nan, system=system)
    for clip in [(2.0, 1.0), (-1.0, 3.0), (0.0, np.inf), 3.0, (1.0,)]:
        with pytest.raises(ValueError, match="clip"):
            ct.calibrate_strength_map(src, tgt, cs, ctg, system=system, clip=clip)
    with pytest.raises(ValueError, match="lam_kappa"):
        ct.calibrate_strength_map(src, tgt, cs, ctg, system=system, lam_kappa=-1.0)
    with pytest.raises(ValueError, match="min_rms_mm"):
        ct.calibrate_strength_map(src, tgt, cs, ctg, system=system, min_rms_mm=-1.0)
    with pytest.raises(ValueError, match="gamma"):
        ct.calibrate_strength_map(src, tgt, cs, ctg, np.ones(N_RIG - 1), system=system)
    with pytest.raises(ValueError, match="gamma"):
        ct.calibrate_strength_map(src, tgt, cs, ctg, np.full(N_RIG - 1, 2.0))
    with pytest.raises(ValueError, match="shapes"):
        ct.calibrate_strength_map(src, pf.build_patch_blendshape_model(T[:N_RIG - 1], lay), cs, ctg, system=system)
    with pytest.raises(ValueError, match="n_alt"):
        ct.calibrate_strength_map(src, tgt, cs, ctg, system=system, n_alt=0)
