"""synth.scan: simulated stereo scans of any face model, checked against the model's own surface."""

import jax
import numpy as np
import pytest

from facejax.data.synthfaces.model import SYNTHFACES
from facejax.synth.scan import scan

N_VERTICES = 3000
NOISE_MM = 0.2


def _model(name):
    if name == "synthfaces":
        return SYNTHFACES
    from facejax.data.ict import facekit
    if not facekit.COMPACT_PATH.is_file():
        pytest.skip("compact ICT model not present")
    from facejax.data.ict.model import ICT
    return ICT


@pytest.fixture(scope="module", params=["synthfaces", "ict"])
def case(request):
    fm = _model(request.param)
    ident = fm.sample_identity(jax.random.PRNGKey(7))
    b = 0.7 * fm.blendweights("smile") + 0.4 * fm.blendweights("jaw_open")
    mesh = fm.mesh(N_VERTICES)
    s = scan(fm, jax.random.PRNGKey(2), ident, b, n_vertices=N_VERTICES, noise_mm=NOISE_MM, outlier_fraction=0.01)
    # the clean surface on the whole mesh (one compiled shape), then each scan vertex by its UV
    full = np.asarray(jax.jit(fm.surface)(ident, mesh.uv, b), np.float64)
    row = {tuple(u): i for i, u in enumerate(np.asarray(mesh.uv))}
    idx = np.array([row[tuple(u)] for u in s.uv_gt])
    return fm, ident, b, mesh, s, full, idx


def test_topology_and_types(case):
    fm, _, _, mesh, s, _, _ = case
    vs = len(s.verts)
    assert 0.5 * len(mesh.uv) < vs < len(mesh.uv)
    assert s.verts.shape == s.normals.shape == (vs, 3) and s.uv_gt.shape == (vs, 2)
    assert s.faces.dtype == np.int32 and s.faces.min() == 0 and np.unique(s.faces).size == vs
    np.testing.assert_allclose(np.linalg.norm(s.normals, axis=1), 1.0, atol=1e-5)
    assert np.all((s.confidence >= 0) & (s.confidence <= 1))
    assert s.is_outlier.sum() == round(0.01 * vs)
    np.testing.assert_allclose(s.R @ s.R.T, np.eye(3), atol=1e-5)
    assert np.linalg.det(s.R) > 0 and np.arccos(np.clip((np.trace(s.R) - 1) / 2, -1, 1)) <= np.deg2rad(15) + 1e-5
    assert np.all(np.abs(s.t) <= 20.0)


def test_clean_positions_are_the_surface_at_uv_gt(case):
    fm, ident, b, mesh, s, full, idx = case
    # every scan vertex is a mesh vertex: its UV, hence its clean position, is the model's
    np.testing.assert_array_equal(s.uv_gt, np.asarray(mesh.uv)[idx])
    R, t = s.R.astype(np.float64), s.t.astype(np.float64)
    back = (s.verts - t) @ R                                  # undo the pose
    n = s.normals.astype(np.float64) @ R                      # the clean normal in the model frame
    clean = back - s.noise[:, None] * n                       # undo the noise
    ok = ~s.is_outlier
    np.testing.assert_allclose(clean[ok], full[idx][ok], atol=2e-3)
    off = np.linalg.norm(clean[~ok] - full[idx][~ok], axis=1)
    assert np.all((off >= 3.0 - 1e-3) & (off <= 15.0 + 1e-3))
    # the normal is the clean scan mesh's, so the confidence's view factor is 0 for back-facing points
    assert np.all(s.confidence[n[:, 2] < 0.1] == 0)


def test_noise_is_along_the_normal_with_the_requested_std(case):
    _, _, _, _, s, full, idx = case
    ok = ~s.is_outlier
    R, t = s.R.astype(np.float64), s.t.astype(np.float64)
    d = ((s.verts - t) @ R - full[idx])[ok]                   # displacement from the clean surface
    n = (s.normals.astype(np.float64) @ R)[ok]
    along = np.sum(d * n, axis=1)
    np.testing.assert_allclose(along, s.noise[ok], atol=2e-3)
    assert np.abs(d - along[:, None] * n).max() < 2e-3       # nothing tangential
    m = len(along)
    # sample std within 5 standard errors (se of s / sigma ~ 1 / sqrt(2m)); mean within 5 se
    assert abs(np.std(along) / NOISE_MM - 1.0) < 5.0 / np.sqrt(2 * m)
    assert abs(np.mean(along)) < 5.0 * NOISE_MM / np.sqrt(m)


def test_holes_remove_the_named_regions(case):
    fm, ident, b, mesh, s, _, _ = case
    uv = np.asarray(mesh.uv)
    assert fm.region("eyes", uv).sum() > 0                   # there was something to cut
    for name in ("eyes", "mouth"):
        assert not fm.region(name, s.uv_gt).any()
    # no holes, no disks: the whole mesh; random disks take more away; region= keeps only that region
    whole = scan(fm, jax.random.PRNGKey(2), ident, b, n_vertices=N_VERTICES, holes=(), hole_fraction=0.0,
                 outlier_fraction=0.0)
    assert len(whole.verts) == len(np.unique(np.asarray(mesh.faces)))
    assert fm.region("eyes", whole.uv_gt).any()
    disks = scan(fm, jax.random.PRNGKey(2), ident, b, n_vertices=N_VERTICES, holes=(), hole_fraction=0.1,
                 n_holes=(3, 3), outlier_fraction=0.0)
    assert len(disks.verts) < 0.97 * len(whole.verts)
    face = scan(fm, jax.random.PRNGKey(2), ident, b, n_vertices=N_VERTICES, hole_fraction=0.0, region="face")
    assert fm.region("face", face.uv_gt).all()
    again = scan(fm, jax.random.PRNGKey(2), ident, b, n_vertices=N_VERTICES, hole_fraction=0.0, region="face")
    for a, c in zip(face, again):
        np.testing.assert_array_equal(a, c)


def test_bad_input_raises():
    fm = SYNTHFACES
    key = jax.random.PRNGKey(0)
    ident = fm.sample_identity(key)
    b = fm.blendweights("smile")
    batch = jax.vmap(fm.sample_identity)(jax.random.split(key, 2))
    bad = [
        (dict(face_model=object()), "not a face model"),
        (dict(key=0), "PRNG key"),
        (dict(ident=batch), "one identity"),
        (dict(ident={"x": 1.0}), "identity"),
        (dict(b=np.zeros(53)), r"shape \(24,\)"),
        (dict(b=np.full(24, np.nan)), "finite"),
        (dict(n_vertices=50), "n_vertices"),
        (dict(noise_mm=-0.1), "noise_mm"),
        (dict(holes=("eyes", "ears")), "ears"),
        (dict(holes="eyes"), "tuple of region names"),
        (dict(region="ears"), "ears"),
        (dict(hole_fraction=0.9), "hole_fraction"),
        (dict(n_holes=(4, 2)), "n_holes"),
        (dict(outlier_mm=(5.0, 1.0)), "outlier_mm"),
        (dict(max_rotation_deg=float("inf")), "max_rotation_deg"),
    ]
    for change, match in bad:
        args = dict(face_model=fm, key=key, ident=ident, b=b) | change
        with pytest.raises(ValueError, match=match):
            scan(args.pop("face_model"), args.pop("key"), args.pop("ident"), args.pop("b"), **args)
