"""Tests for facejax.geometry.resample against independent references: naive sequential dart throwing,
brute-force farthest-point sampling, exact barycentric recovery, hand-derived Catmull-Clark values,
the Loop/midpoint stencils and invariants of rigid motions."""

from __future__ import annotations


import jax
import jax.numpy as jnp
import numpy as np
import pytest
import trimesh
from scipy.spatial.distance import cdist, pdist

from facejax.data import synthfaces as sf
from facejax.geometry import mesh as M
from facejax.geometry import resample as R


def face_like(uv):
    """A smooth open face-sized surface (mm) over a SynthFaceDB UV grid: a 150 x 245 mm sheet with a
    nose-like bump and cheek curvature (analytic, so no SynthFaceDB compile time in these tests)."""
    uv = np.asarray(uv, np.float64)
    x, y = 150.0 * uv[:, 0] - 75.0, 245.0 * uv[:, 1] - 150.0
    z = 60.0 * np.exp(-(x / 55.0) ** 2 - (y / 90.0) ** 2) + 25.0 * np.exp(-(x / 12.0) ** 2 - (y / 25.0) ** 2)
    return np.stack([x, y, z], axis=1)


@pytest.fixture(scope="module")
def face_mesh():
    """A small open face-like mesh: curved, with a boundary, like the real canonical shapes."""
    top = sf.topology.grid(24, 21)
    return face_like(top.uv), top.faces


def flat_grid(nu: int, nv: int, z=None):
    top = sf.topology.grid(nu, nv)
    v = np.c_[top.uv.astype(np.float64) * 10.0, np.zeros(len(top.uv))]
    if z is not None:
        v[:, 2] = z(v[:, 0], v[:, 1])
    return v, top.faces.astype(np.int64)


def regular_tetrahedron():
    v = np.array([[1, 1, 1], [1, -1, -1], [-1, 1, -1], [-1, -1, 1]], np.float64)
    f = np.array([[0, 1, 2], [0, 3, 1], [0, 2, 3], [1, 3, 2]])
    return v, f


def match_rows(a, b, atol):
    """True when the row sets of a and b coincide (each row of one has a partner within atol)."""
    d = cdist(a, b)
    return len(a) == len(b) and d.min(1).max() < atol and d.min(0).max() < atol


# ---------------------------------------------------------------------------------------------
# Dart throwing

def naive_poisson_disk(p, order, r):
    kept = np.zeros((0, 3))
    idx = []
    for i in order:                                  # the sequential definition, one point at a time
        if len(kept) == 0 or np.sqrt(((kept - p[i]) ** 2).sum(1)).min() > r:
            kept = np.vstack([kept, p[i]])
            idx.append(i)
    return np.sort(idx)


@pytest.mark.parametrize("r", [0.03, 0.08, 0.2])
def test_poisson_disk_matches_sequential_loop(r):
    p = np.random.default_rng(1).uniform(size=(1500, 3)) * [1.0, 1.0, 0.2]
    order = np.random.default_rng(2).permutation(len(p))
    np.testing.assert_array_equal(R.poisson_disk(p, r, order=order), naive_poisson_disk(p, order, r))


def test_poisson_disk_prefix_chunks_match_loop():
    # 12k points: more than one 4096 chunk, so the chunked path is exercised against the loop.
    p = np.random.default_rng(3).uniform(size=(12000, 2))
    p = np.c_[p, 0.1 * np.sin(4 * p[:, 0])]
    order = np.random.default_rng(4).permutation(len(p))
    np.testing.assert_array_equal(R.poisson_disk(p, 0.05, order=order), naive_poisson_disk(p, order, 0.05))


def test_dart_throw_count_spacing_and_coverage(face_mesh):
    v = face_like(sf.topology.grid_for("5k").uv)
    for n in (40, 300):
        idx, r = R.dart_throw(v, n, seed=0, return_radius=True)
        assert n * 0.99 <= len(idx) <= n * 1.01
        assert len(np.unique(idx)) == len(idx)
        assert pdist(v[idx]).min() > r                               # Poisson-disk property
        assert cdist(v, v[idx]).min(1).max() <= r                     # maximal: everything covered
    a, b = R.dart_throw(v, 300, seed=0), R.dart_throw(v, 300, seed=0)
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, R.dart_throw(v, 300, seed=1))


def test_dart_throw_edge_cases():
    p = np.random.default_rng(0).normal(size=(50, 3))
    np.testing.assert_array_equal(R.dart_throw(p, 50), np.arange(50))
    np.testing.assert_array_equal(R.dart_throw(p, 80), np.arange(50))
    assert len(R.dart_throw(p, 1)) == 1
    with pytest.raises(ValueError, match="n must be >= 1"):
        R.dart_throw(p, 0)
    with pytest.raises(ValueError, match="non-finite"):
        R.dart_throw(np.r_[p, [[np.nan, 0, 0]]], 5)
    with pytest.raises(ValueError, match=r"shape \(n, 3\)"):
        R.dart_throw(p[:, :2], 5)


def test_dart_throw_500k_to_20k():
    # A wavy 200 x 150 mm sheet with 500k random points, the size of the high-quality model (thesis Sec. 3.3.2).
    rng = np.random.default_rng(0)
    xy = rng.uniform(size=(500_000, 2)) * [200.0, 150.0]
    p = np.c_[xy, 10 * np.sin(xy[:, 0] / 30) * np.cos(xy[:, 1] / 40)]
    idx, r = R.dart_throw(p, 20_000, seed=0, return_radius=True)   # its speed is a benchmark's job
    assert 19_800 <= len(idx) <= 20_200
    sel = p[idx]
    from scipy.spatial import cKDTree
    assert cKDTree(sel).query(sel, k=2)[0][:, 1].min() > r


# ---------------------------------------------------------------------------------------------
# Farthest-point sampling

def brute_fps(p, n, start):
    sel = [start]
    for _ in range(n - 1):
        d = np.array([min(np.sqrt(((p[i] - p[j]) ** 2).sum()) for j in sel) for i in range(len(p))])
        sel.append(int(np.argmax(d)))
    return np.array(sel)


def test_fps_matches_brute_force():
    p = np.random.default_rng(5).normal(size=(200, 3))
    out = R.farthest_point_sample(p, 25, seed=3)
    np.testing.assert_array_equal(out, brute_fps(p, 25, int(out[0])))
    assert len(np.unique(out)) == 25


def test_fps_candidates_subset():
    p = np.random.default_rng(6).normal(size=(200, 3))
    cand = np.flatnonzero(p[:, 0] > 0)
    out = R.farthest_point_sample(p, 12, seed=0, candidates=cand)
    assert np.isin(out, cand).all()
    local = brute_fps(p[cand], 12, int(np.searchsorted(cand, out[0])))
    np.testing.assert_array_equal(out, cand[local])
    with pytest.raises(ValueError, match="cannot pick"):
        R.farthest_point_sample(p, len(cand) + 1, candidates=cand)


# ---------------------------------------------------------------------------------------------
# Embeddings

def random_surface_points(faces, n_pts, seed, lo=0.05):
    rng = np.random.default_rng(seed)
    fid = rng.integers(len(faces), size=n_pts)
    b = rng.dirichlet(np.ones(3), size=n_pts)
    b = lo + (1 - 3 * lo) * b                     # strictly inside: the generating face is unique
    return fid, b


def test_embed_points_recovers_faces_and_barycentrics(face_mesh):
    v, f = face_mesh
    fid, b = random_surface_points(f, 300, seed=0)
    pts = np.einsum("kc,kcd->kd", b, v[f[fid]])
    emb = R.embed_points(pts, v, f)
    np.testing.assert_array_equal(emb.face_ids, fid)
    np.testing.assert_allclose(emb.bary, b, atol=1e-9)
    np.testing.assert_array_equal(emb.corners, f[fid])
    # float32 JAX evaluation: ~1e-7 relative on coordinates of ~100 mm.
    np.testing.assert_allclose(np.asarray(R.embedded_points(emb, v.astype(np.float32))), pts, atol=1e-4)


def test_embedded_points_batched_and_jit(face_mesh):
    v, f = face_mesh
    fid, b = random_surface_points(f, 50, seed=1)
    emb = R.Embedding(fid.astype(np.int32), b, f[fid].astype(np.int32))
    batch = np.stack([v, v * 1.5 + 2.0, np.cos(v)]).astype(np.float32)
    ref = np.stack([np.einsum("kc,kcd->kd", b, x[f[fid]]) for x in batch.astype(np.float64)])
    out = jax.jit(R.embedded_points)(emb, jnp.asarray(batch))
    assert out.shape == (3, 50, 3)
    np.testing.assert_allclose(np.asarray(out), ref, rtol=1e-5, atol=1e-4)
    with pytest.raises(ValueError, match="refers to vertex"):
        R.embedded_points(emb, v[:10])


def test_embed_uv_recovers_known_triangles():
    top = sf.topology.irregular(300, seed=2)
    fid, b = random_surface_points(top.faces, 400, seed=3)
    uv = np.einsum("kc,kcd->kd", b, top.uv.astype(np.float64)[top.faces[fid]])
    emb = R.embed_uv(uv, top.uv, top.faces)
    np.testing.assert_array_equal(emb.face_ids, fid)
    np.testing.assert_allclose(emb.bary, b, atol=1e-9)


def test_embed_uv_fine_grid_in_coarse_grid_is_exact():
    coarse, fine = sf.topology.grid(9, 7), sf.topology.grid_for(3000)
    emb = R.embed_uv(fine.uv, coarse.uv, coarse.faces)
    assert (emb.bary >= 0).all()
    np.testing.assert_allclose(emb.bary.sum(1), 1.0, atol=1e-12)
    # UV is linear on each triangle, so interpolating the coarse UVs gives back the fine ones exactly.
    ref = np.einsum("kc,kcd->kd", emb.bary, coarse.uv.astype(np.float64)[emb.corners])
    np.testing.assert_allclose(ref, fine.uv, atol=1e-12)
    np.testing.assert_allclose(np.asarray(R.embedded_points(emb, coarse.uv)), fine.uv, atol=1e-6)  # float32


def test_embed_uv_snaps_just_outside_and_rejects_far_outside():
    top = sf.topology.grid(6, 5)
    emb = R.embed_uv(np.array([[-1e-5, 0.4], [0.3, 1.0 + 1e-5]]), top.uv, top.faces)
    snapped = np.asarray(R.embedded_points(emb, top.uv))
    np.testing.assert_allclose(snapped, [[0.0, 0.4], [0.3, 1.0]], atol=1e-6)
    with pytest.raises(ValueError, match="outside the canonical UV domain"):
        R.embed_uv(np.array([[-0.5, 0.5]]), top.uv, top.faces)
    with pytest.raises(ValueError, match=r"shape \(n, 2\)"):
        R.embed_uv(np.zeros((3, 3)), top.uv, top.faces)


# ---------------------------------------------------------------------------------------------
# Subdivision

def edge_points_expected(v, f, interior_rule):
    """Expected new edge vertices, computed edge by edge with a face dictionary."""
    opp = {}
    for a, b, c in f:
        for x, y, z in ((a, b, c), (b, c, a), (c, a, b)):
            opp.setdefault((min(x, y), max(x, y)), []).append(z)
    return np.array([interior_rule(v[i], v[j], [v[k] for k in ks]) if len(ks) == 2 else (v[i] + v[j]) / 2
                     for (i, j), ks in sorted(opp.items())])


@pytest.mark.parametrize("scheme", ["midpoint", "loop", "catmull_clark"])
def test_subdivide_counts(scheme, face_mesh):
    for v, f in (face_mesh, regular_tetrahedron()):
        n_e = len(M.edges(f))
        nv, nf = R.subdivide(v, f, scheme)
        extra = len(f) if scheme == "catmull_clark" else 0
        assert nv.shape == (len(v) + n_e + extra, 3)
        assert nf.shape == ((6 if scheme == "catmull_clark" else 4) * len(f), 3)
        M.validate(nv, nf)                                        # no degenerate faces, indices valid
        assert len(np.unique(nf)) == len(nv)                      # every vertex used
    with pytest.raises(ValueError, match="scheme must be"):
        R.subdivide(v, f, "butterfly")


def test_midpoint_adds_edge_midpoints_and_keeps_originals(face_mesh):
    v, f = face_mesh
    nv, _ = R.subdivide(v, f, "midpoint")
    np.testing.assert_array_equal(nv[:len(v)], v)
    mids = edge_points_expected(v, f, lambda a, b, _: (a + b) / 2)
    assert match_rows(nv[len(v):], mids, 1e-9)


def test_loop_edge_stencil_and_planarity():
    sphere = trimesh.creation.icosphere(subdivisions=1)
    v, f = np.asarray(sphere.vertices), np.asarray(sphere.faces)
    nv, _ = R.subdivide(v, f, "loop")
    # Loop's edge rule: 3/8 of each end plus 1/8 of each opposite vertex.
    expected = edge_points_expected(v, f, lambda a, b, o: 3 / 8 * (a + b) + 1 / 8 * (o[0] + o[1]))
    assert match_rows(nv[len(v):], expected, 1e-9)
    assert (np.linalg.norm(nv, axis=1) < 1.0 + 1e-12).all()      # convex hull property: shrinks inside
    # A tilted plane stays that plane, boundary included.
    plane = lambda x, y: 0.3 * x - 0.2 * y + 1.0
    pv, pf = flat_grid(7, 6, plane)
    sv, _ = R.subdivide(pv, pf, "loop")
    np.testing.assert_allclose(sv[:, 2], plane(sv[:, 0], sv[:, 1]), atol=1e-12)
    assert sv[:, 0].min() == pytest.approx(0) and sv[:, 0].max() == pytest.approx(10)


def test_catmull_clark_regular_tetrahedron_by_hand():
    # Derived on paper: valence 3, face point of face opposite l = -P_l / 3, mean face point P_i / 9,
    # mean edge midpoint P_i / 3 -> new P_i = (P_i/9 + 2 P_i/3) / 3 = 7/27 P_i; edge point of (i, j) =
    # (P_i + P_j - (P_k + P_l) / 3) / 4 = (P_i + P_j) / 3.
    v, f = regular_tetrahedron()
    nv, nf = R.subdivide(v, f, "catmull_clark")
    np.testing.assert_allclose(nv[:4], 7 / 27 * v, atol=1e-12)
    e = M.edges(f)
    np.testing.assert_allclose(nv[4:10], (v[e[:, 0]] + v[e[:, 1]]) / 3, atol=1e-12)
    np.testing.assert_allclose(nv[10:], v[f].mean(1), atol=1e-12)
    # Winding follows the parent: every new normal points outward (away from the centre).
    fn = np.asarray(M.face_normals(nv, nf))
    assert (np.einsum("fd,fd->f", fn, nv[nf].mean(1)) > 0).all()


def test_catmull_clark_grid_vertices_by_hand():
    rng = np.random.default_rng(0)
    v, f = flat_grid(6, 5)
    v[:, 2] = rng.normal(size=len(v))                            # non-planar, so every term matters
    nv, nf = R.subdivide(v, f, "catmull_clark")
    faces_of = {i: [k for k, t in enumerate(f) if i in t] for i in range(len(v))}
    nbrs = {i: sorted({int(j) for k in faces_of[i] for j in f[k]} - {i}) for i in range(len(v))}
    edge_faces = {}
    for k, t in enumerate(f):
        for a, b in ((t[0], t[1]), (t[1], t[2]), (t[2], t[0])):
            edge_faces.setdefault((min(a, b), max(a, b)), []).append(k)
    for i in (8, 14, 15):                                        # interior vertices of a 6 x 5 grid
        n = len(nbrs[i])
        F = np.mean([v[f[k]].mean(0) for k in faces_of[i]], axis=0)
        Rm = np.mean([(v[i] + v[j]) / 2 for j in nbrs[i]], axis=0)
        np.testing.assert_allclose(nv[i], (F + 2 * Rm + (n - 3) * v[i]) / n, atol=1e-12)
    for i in (2, 6, 0):                                          # bottom edge, left edge, corner
        b = [j for j in nbrs[i] if len(edge_faces[(min(i, j), max(i, j))]) == 1]
        assert len(b) == 2
        np.testing.assert_allclose(nv[i], (v[b[0]] + 6 * v[i] + v[b[1]]) / 8, atol=1e-12)
    # A planar grid stays planar and keeps its winding (+z normals).
    pv, pf = flat_grid(6, 5, lambda x, y: 0.5 * x + 2.0)
    sv, sf_ = R.subdivide(pv, pf, "catmull_clark")
    np.testing.assert_allclose(sv[:, 2], 0.5 * sv[:, 0] + 2.0, atol=1e-12)
    assert (np.asarray(M.face_normals(sv, sf_))[:, 2] > 0).all()


# ---------------------------------------------------------------------------------------------
# Decimation

def test_decimate_open_face_mesh(face_mesh):
    v, f = face_mesh
    dv, df = R.decimate(v, f, 300)
    assert 280 <= len(df) <= 300
    assert np.array_equal(np.unique(df), np.arange(len(dv)))     # no unreferenced vertices
    M.validate(dv, df)
    assert len(M.boundary_edges(df)) > 0                          # still open
    # Midpoint collapses stay close to the surface: well under one original edge length (~9 mm).
    assert M.locate(dv, M.Mesh(v, f)).distance.max() < 2.0
    cv, cf = R.decimate(v, f, 10 * len(f))
    np.testing.assert_array_equal(cf, f)
    np.testing.assert_array_equal(cv, v)


def test_decimate_rejects_non_manifold_and_bad_target(face_mesh):
    v, f = face_mesh
    fan = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1.0]])
    with pytest.raises(ValueError, match="edge-manifold"):
        R.decimate(fan, np.array([[0, 1, 2], [1, 0, 3], [0, 1, 4]]), 1)
    with pytest.raises(ValueError, match="target_faces must be >= 1"):
        R.decimate(v, f, 0)


# ---------------------------------------------------------------------------------------------
# Canonical perturbations

def rms_radius(x):
    return np.sqrt(((x - x.mean(0)) ** 2).sum(1).mean())


def test_perturb_scale_and_pose(face_mesh):
    v, _ = face_mesh
    s = R.perturb_canonical(v, "scale", 0.2)
    assert rms_radius(s) == pytest.approx(1.2 * rms_radius(v), rel=1e-12)
    np.testing.assert_allclose(s.mean(0), v.mean(0), atol=1e-9)
    p = R.perturb_canonical(v, "pose", 30.0)
    np.testing.assert_allclose(pdist(p), pdist(v), atol=1e-9)     # rigid
    np.testing.assert_allclose(p[:, 1], v[:, 1], atol=1e-12)      # about the vertical axis
    np.testing.assert_allclose(p.mean(0), v.mean(0), atol=1e-9)   # through the centroid
    # Angle: the horizontal direction of each vertex from the centroid turns by 30 degrees.
    d0, d1 = v - v.mean(0), p - p.mean(0)
    ang = np.degrees(np.arctan2(d1[:, 0], d1[:, 2]) - np.arctan2(d0[:, 0], d0[:, 2]))
    np.testing.assert_allclose((ang + 180) % 360 - 180, 30.0, atol=1e-6)
    q = R.perturb_canonical(np.array([[0, 0, 0], [0, 0, 2.0]]), "pose", 90.0)
    np.testing.assert_allclose(q, [[-1, 0, 1], [1, 0, 1]], atol=1e-12)  # +z turns towards +x


def test_perturb_nonrigid(face_mesh):
    v, f = face_mesh
    n = R.perturb_canonical(v, "nonrigid", 3.0, seed=4)
    disp = np.linalg.norm(n - v, axis=1)
    assert disp.max() == pytest.approx(3.0, rel=1e-12)
    assert np.median(disp) > 0.1                                   # a field, not a single bump
    # Smooth: along mesh edges (~9 mm) the displacement changes by a small fraction of its size.
    e = M.edges(f)
    assert np.linalg.norm((n - v)[e[:, 0]] - (n - v)[e[:, 1]], axis=1).max() < 0.5 * 3.0
    np.testing.assert_array_equal(n, R.perturb_canonical(v, "nonrigid", 3.0, seed=4))
    assert not np.allclose(n, R.perturb_canonical(v, "nonrigid", 3.0, seed=5))
    assert R.perturb_canonical(v.astype(np.float32), "nonrigid", 1.0).dtype == np.float32


def test_perturb_validation(face_mesh):
    v, _ = face_mesh
    with pytest.raises(ValueError, match="kind must be"):
        R.perturb_canonical(v, "twist", 1.0)
    with pytest.raises(ValueError, match="> -1"):
        R.perturb_canonical(v, "scale", -1.0)
    with pytest.raises(ValueError, match=">= 0"):
        R.perturb_canonical(v, "nonrigid", -2.0)
