"""Tests for synthfaces.scan: simulated stereo scans against their ground truth.

The clean surface is re-evaluated here with the generator (un-jitted, at the scan's own UVs), normals
and boundaries are computed with naive numpy, and the hole regions are re-derived from the layout
constants, so nothing is compared against values the scan code produced for itself.
"""

from __future__ import annotations

import jax
import numpy as np
import pytest

from facejax.data import synthfaces as sf
from facejax.data.synthfaces import layout as L
from facejax.data.synthfaces import scan as S

N, SEED, NOISE, OUTLIERS = 3000, 7, 0.2, 0.01


@pytest.fixture(scope="module")
def case():
    ident = sf.sample_identity(jax.random.PRNGKey(0))
    b = np.zeros(24, np.float32)
    b[sf.INDEX["jaw_open"]], b[sf.INDEX["smile"]] = 0.8, 0.3
    sc = S.scan(jax.random.key(0), ident, b, n_vertices=N, seed=SEED, noise_mm=NOISE, outlier_fraction=OUTLIERS)
    clean = np.asarray(sf.face(ident, sc.uv_gt, b), np.float64)
    return ident, b, sc, clean


@pytest.fixture(scope="module")
def topo():
    return sf.topology.irregular(N, SEED)


def _naive_normals(verts, faces):
    n = np.zeros_like(verts)
    a, b, c = verts[faces[:, 0]], verts[faces[:, 1]], verts[faces[:, 2]]
    fn = np.cross(b - a, c - a)                       # area-weighted
    for k in range(3):
        np.add.at(n, faces[:, k], fn)
    return n / np.linalg.norm(n, axis=1, keepdims=True)


def _naive_feature_holes(uv):
    """The documented hole regions, written out point by point from the layout constants."""
    out = np.zeros(len(uv), bool)
    for i, (u, v) in enumerate(np.asarray(uv, np.float64)):
        fx, fy = (u - 0.5) * 2 * L.FX_MAX, L.FY_MIN + v * (L.FY_MAX - L.FY_MIN)
        lip = L.MOUTH_Y + 1.5 * (fx / L.MOUTH_HALF_WIDTH) ** 2
        mouth = abs(fx) < L.MOUTH_HALF_WIDTH and abs(fy - lip) < S.MOUTH_HOLE_HALF_HEIGHT
        e = (abs(fx) - L.EYE[0]) / L.EYE_HALF_WIDTH
        upper = L.EYE[1] + L.LID_UP * (1 - e * e) * (1 - 0.15 * e)
        lower = L.EYE[1] - L.LID_LOW * (1 - e * e)
        out[i] = mouth or (abs(e) < 1 and lower < fy < upper)
    return out


def _boundary_mask(faces, n):
    count = {}
    for f in faces:
        for a, b in ((f[0], f[1]), (f[1], f[2]), (f[2], f[0])):
            key = (min(a, b), max(a, b))
            count[key] = count.get(key, 0) + 1
    mask = np.zeros(n, bool)
    for (a, b), c in count.items():
        if c == 1:
            mask[a] = mask[b] = True
    return mask


def test_shapes_and_mesh(case):
    _, _, sc, _ = case
    vs = len(sc.verts)
    assert 0.5 * N < vs < N
    assert sc.verts.shape == (vs, 3) and sc.verts.dtype == np.float32
    assert sc.faces.ndim == 2 and sc.faces.shape[1] == 3 and sc.faces.dtype == np.int32
    assert sc.uv_gt.shape == (vs, 2) and sc.normals.shape == (vs, 3)
    assert sc.confidence.shape == sc.noise.shape == sc.is_outlier.shape == (vs,)
    assert sc.is_outlier.dtype == bool and sc.R.shape == (3, 3) and sc.t.shape == (3,)
    assert sc.faces.min() >= 0 and sc.faces.max() < vs
    np.testing.assert_array_equal(np.unique(sc.faces), np.arange(vs))      # every vertex used
    assert np.all((sc.faces[:, 0] != sc.faces[:, 1]) & (sc.faces[:, 1] != sc.faces[:, 2])
                  & (sc.faces[:, 0] != sc.faces[:, 2]))


def test_ground_truth_reproduces_scan(case):
    _, _, sc, clean = case
    r, t = sc.R.astype(np.float64), sc.t.astype(np.float64)
    back = (sc.verts.astype(np.float64) - t) @ r                           # R orthonormal: inverse is R.T
    n = _naive_normals(clean, sc.faces)
    # Normals: float32 cross products in the scan code vs float64 here.
    np.testing.assert_allclose(sc.normals.astype(np.float64) @ r, n, atol=1e-4)
    res = back - clean
    along = np.sum(res * n, axis=1)
    ok = ~sc.is_outlier
    # 1e-3 mm: float32 coordinates of ~100 mm (ulp ~1e-5) through jitted vs eager evaluation and the
    # rigid transform there and back.
    np.testing.assert_allclose(along[ok], sc.noise[ok], atol=1e-3)
    assert np.linalg.norm(res[ok] - along[ok, None] * n[ok], axis=1).max() < 1e-3
    # The noise has the requested spread (2.8k samples: ~1.3% standard error of the std).
    assert abs(sc.noise.std() - NOISE) < 0.1 * NOISE and abs(sc.noise.mean()) < 0.02
    # Outliers are offset by 3-15 mm beyond their noise.
    offset = np.linalg.norm(res[~ok] - sc.noise[~ok, None] * n[~ok], axis=1)
    assert np.all(offset >= 3.0 - 1e-3) and np.all(offset <= 15.0 + 1e-3)


def test_no_surface_in_mouth_or_eyes(case, topo):
    _, _, sc, _ = case
    assert not _naive_feature_holes(sc.uv_gt).any()
    centroids = sc.uv_gt[sc.faces].mean(1)
    assert not _naive_feature_holes(centroids).any()
    # Not vacuous: the original topology has vertices there.
    assert _naive_feature_holes(topo.uv).sum() > 10


@pytest.fixture(scope="module")
def plain(case):
    """The same topology without random holes, noise, outliers or pose."""
    ident, b, _, _ = case
    return S.scan(jax.random.key(1), ident, b, n_vertices=N, seed=SEED, hole_fraction=0.0, noise_mm=0.0,
                  outlier_fraction=0.0, max_rotation_deg=0.0, max_translation_mm=0.0)


def test_hole_rule_exactly_without_random_holes(case, plain, topo):
    _, _, sc, _ = case
    top = topo
    # A triangle survives when none of its corners, edge midpoints or centroid is in a hole.
    c = top.uv[top.faces].astype(np.float64)
    probes = np.concatenate([c, 0.5 * (c + c[:, [1, 2, 0]]), c.mean(1, keepdims=True)], 1)
    bad = _naive_feature_holes(probes.reshape(-1, 2)).reshape(-1, 7).any(1)
    expected = np.unique(top.faces[~bad])
    np.testing.assert_array_equal(plain.uv_gt, top.uv[expected])
    # Scan vertices are topology vertices (exact UVs), and random holes remove about hole_fraction more.
    index = {tuple(p): i for i, p in enumerate(top.uv)}
    ids = np.array([index[tuple(p)] for p in sc.uv_gt])
    missing = 1.0 - np.isin(expected, ids).mean()
    # Disks may overlap (less) and take triangles with them at their rims (more); a 3k mesh is coarse.
    assert 0.3 * 0.03 < missing < 2.0 * 0.03, missing


def test_pose(case):
    _, _, sc, _ = case
    r = sc.R.astype(np.float64)
    np.testing.assert_allclose(r @ r.T, np.eye(3), atol=1e-6)
    assert abs(np.linalg.det(r) - 1.0) < 1e-6
    angle = np.degrees(np.arccos(np.clip((np.trace(r) - 1) / 2, -1, 1)))
    assert angle <= 15.0 + 1e-3
    assert np.all(np.abs(sc.t) <= 20.0)


def test_identity_pose_and_no_noise(case, plain):
    _, _, sc, clean = case
    np.testing.assert_array_equal(plain.R, np.eye(3, dtype=np.float32))
    np.testing.assert_array_equal(plain.t, np.zeros(3, np.float32))
    assert not plain.is_outlier.any() and np.all(plain.noise == 0.0)
    # Without random holes, `plain` holds every vertex of `sc`: there it is the clean surface itself.
    index = {tuple(p): i for i, p in enumerate(plain.uv_gt)}
    ids = np.array([index[tuple(p)] for p in sc.uv_gt])
    np.testing.assert_allclose(plain.verts[ids], clean, atol=1e-3)   # jitted vs eager float32, as above


def test_outliers_and_confidence(case):
    _, _, sc, clean = case
    vs = len(sc.verts)
    assert abs(sc.is_outlier.sum() - OUTLIERS * vs) <= 1
    assert np.all((sc.confidence >= 0.0) & (sc.confidence <= 1.0))
    assert sc.confidence[sc.is_outlier].max() <= S.OUTLIER_CONFIDENCE
    assert sc.confidence[sc.is_outlier].mean() < 0.5 * sc.confidence[~sc.is_outlier].mean()
    # The documented factors at their ends: full confidence facing the view and away from borders,
    # zero at grazing angles, at most 0.25 on a boundary.
    nz = _naive_normals(clean, sc.faces)[:, 2]
    boundary = _boundary_mask(sc.faces, vs)
    dist = np.sqrt(((clean[:, None, :] - clean[None, boundary, :]) ** 2).sum(-1)).min(1)
    ok = ~sc.is_outlier
    facing = ok & (nz >= 0.7 + 1e-3) & (dist >= S.BOUNDARY_FALLOFF_MM + 1e-3)
    assert facing.sum() > 100
    np.testing.assert_allclose(sc.confidence[facing], 1.0, atol=1e-6)
    grazing = nz <= 0.1 - 1e-3
    assert grazing.sum() > 20
    np.testing.assert_allclose(sc.confidence[grazing], 0.0, atol=1e-6)
    assert sc.confidence[boundary].max() <= 0.25 + 1e-6
    inside = ok & (nz > 0.7 + 1e-3) & ~boundary
    assert sc.confidence[inside].mean() > sc.confidence[ok & boundary & (nz > 0.7)].mean() + 0.3


def test_deterministic_and_key_dependent(case):
    ident, b, sc, _ = case
    again = S.scan(jax.random.key(0), ident, b, n_vertices=N, seed=SEED, noise_mm=NOISE, outlier_fraction=OUTLIERS)
    for x, y in zip(sc, again):
        np.testing.assert_array_equal(x, y)
    # With seed=None the topology comes from the key.
    a = S.scan(jax.random.key(3), ident, b, n_vertices=N)
    a2 = S.scan(jax.random.key(3), ident, b, n_vertices=N)
    for x, y in zip(a, a2):
        np.testing.assert_array_equal(x, y)
    assert a.uv_gt.shape != sc.uv_gt.shape or np.abs(a.uv_gt - sc.uv_gt).max() > 1e-3
    other = S.scan(jax.random.key(1), ident, b, n_vertices=N, seed=SEED)
    assert np.abs(other.R - sc.R).max() > 1e-3


@pytest.mark.parametrize("bad", [
    dict(b=np.zeros(23)), dict(b=np.full(24, np.nan)), dict(n_vertices=10), dict(n_vertices=3000.0),
    dict(noise_mm=-0.1), dict(hole_fraction=0.9), dict(n_holes=(3, 2)), dict(n_holes=(1.5, 2)),
    dict(n_holes=5), dict(outlier_fraction=2.0), dict(outlier_mm=(5.0, 3.0)), dict(outlier_mm=(-1.0, 3.0)),
    dict(max_rotation_deg=200.0), dict(max_translation_mm=float("inf")), dict(seed=-1), dict(key=0),
    dict(ident="alice"), dict(batched=True)])
def test_validation(bad):
    ident = sf.sample_identity(jax.random.PRNGKey(0))
    if bad.pop("batched", False):
        ident = {k: np.stack([v, v]) for k, v in ident.items()}
    args = dict(key=jax.random.key(0), ident=ident, b=np.zeros(24, np.float32)) | bad
    with pytest.raises(ValueError):
        S.scan(args.pop("key"), args.pop("ident"), args.pop("b"), **args)
