"""Tests for facejax.retarget.patches: layouts checked against independent graph computations."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.sparse import csgraph

from facejax.data import synthfaces as sf
from facejax.geometry import mesh
from facejax.retarget import patches as pt


@pytest.fixture(scope="module")
def face():
    top = sf.topology.grid_for("5k")
    verts = np.asarray(sf.face(sf.sample_identity(jax.random.PRNGKey(0)), top.uv))
    return verts, top.faces, top.uv


@pytest.fixture(scope="module")
def lay(face):
    return pt.build_patch_layout(face[0], face[1], 60, 2)


def _unweighted(faces, n):
    return mesh.vertex_adjacency(faces, n).astype(np.float64)


def _rows(lay):
    idx, mask = np.asarray(lay.index), np.asarray(lay.mask)
    return [idx[p][mask[p]] for p in range(lay.n_patches)]


def test_cores_partition_and_patches_cover(face, lay):
    V = len(face[0])
    P = lay.n_patches
    assert 48 <= P <= 60                          # merging may drop a few of the 60 seeds
    core = np.asarray(lay.core)
    assert core.shape == (V,) and core.min() == 0 and core.max() == P - 1
    assert len(np.unique(core)) == P
    # ring-0 entries are exactly the cores: every vertex once, in the patch named by core[v]
    idx, mask, ring = np.asarray(lay.index), np.asarray(lay.mask), np.asarray(lay.ring)
    zero = mask & (ring == 0)
    assert np.array_equal(np.bincount(idx[zero], minlength=V), np.ones(V))
    rows = np.nonzero(zero)[0]
    assert np.array_equal(core[idx[zero]], rows)
    assert (pt.coverage(lay) >= 1).all()
    assert np.array_equal(core[np.asarray(lay.seeds)], np.arange(P))
    # rows ascending without repeats, padding is index 0 / ring 0
    for r in _rows(lay):
        assert (np.diff(r) > 0).all()
    assert (idx[~mask] == 0).all() and (ring[~mask] == 0).all()


def test_cores_are_connected_and_not_tiny(face, lay):
    adj = _unweighted(face[1], len(face[0]))
    core = np.asarray(lay.core)
    for p in range(lay.n_patches):
        members = np.nonzero(core == p)[0]
        n_comp, _ = csgraph.connected_components(adj[members][:, members], directed=False)
        assert n_comp == 1
        assert len(members) >= 20


@pytest.mark.parametrize("rings", [0, 1, 3])
def test_patch_is_ring_neighbourhood_of_core(face, rings):
    """Patch p = vertices within `rings` edge hops of core p, ring = hop distance (BFS reference)."""
    verts, faces, _ = face
    lay = pt.build_patch_layout(verts, faces, 40, rings)
    adj = _unweighted(faces, len(verts))
    core = np.asarray(lay.core)
    rows = _rows(lay)
    ring = np.asarray(lay.ring)
    for p in range(0, lay.n_patches, 3):
        dist = csgraph.dijkstra(adj, directed=False, unweighted=True, indices=np.nonzero(core == p)[0],
                               min_only=True)
        expect = np.nonzero(dist <= rings)[0]
        assert np.array_equal(rows[p], expect)
        assert np.array_equal(ring[p][:len(expect)], dist[expect].astype(int))
    assert lay.overlap_rings == rings


def test_overlap_grows_with_rings(face):
    verts, faces, _ = face
    lays = [pt.build_patch_layout(verts, faces, 40, r) for r in (0, 1, 2, 3)]
    for a in lays[1:]:
        assert np.array_equal(a.core, lays[0].core)        # cores do not depend on the overlap
    assert np.array_equal(pt.coverage(lays[0]), np.ones(len(verts)))
    assert not lays[0].shared_mask.any()
    sizes = [lay.sizes for lay in lays]
    for small, big, lo, hi in zip(sizes, sizes[1:], lays, lays[1:]):
        assert (big > small).all()
        for p in range(lo.n_patches):                      # nested: patch(R) is inside patch(R + 1)
            assert np.isin(_rows(lo)[p], _rows(hi)[p]).all()
    means = [pt.coverage(lay).mean() for lay in lays]
    assert all(b > a for a, b in zip(means, means[1:]))
    # with overlap every neighbouring pair shares vertices
    for lay in lays[1:]:
        assert lay.shared_mask.any(1).all()


def test_adjacency_symmetric_and_matches_core_edges(face, lay):
    core = np.asarray(lay.core)
    e = mesh.edges(face[1])
    lu, lv = core[e[:, 0]], core[e[:, 1]]
    expect = {(min(a, b), max(a, b)) for a, b in zip(lu, lv) if a != b}
    pairs = np.asarray(lay.pairs)
    assert {tuple(p) for p in pairs.tolist()} == expect
    assert (pairs[:, 0] < pairs[:, 1]).all() and len(pairs) == len(expect)
    a = pt.adjacency(lay)
    assert (a != a.T).nnz == 0 and a.diagonal().sum() == 0
    assert a.sum() == 2 * len(expect)
    rows = [set(r.tolist()) for r in _rows(lay)]
    shared, smask = np.asarray(lay.shared), np.asarray(lay.shared_mask)
    for k, (p, q) in enumerate(pairs):
        assert set(shared[k][smask[k]].tolist()) == rows[p] & rows[q]
    L = pt.patch_laplacian(lay)
    x = np.random.default_rng(0).normal(size=lay.n_patches)
    np.testing.assert_allclose(x @ (L @ x), sum((x[p] - x[q]) ** 2 for p, q in pairs), rtol=1e-12)


def test_uv_method_partitions_and_is_deterministic(face):
    verts, faces, uv = face
    a = pt.build_patch_layout(verts, faces, 50, 1, method="uv", uv=uv, seed=3)
    b = pt.build_patch_layout(verts, faces, 50, 1, method="uv", uv=uv, seed=3)
    c = pt.build_patch_layout(verts, faces, 50, 1, method="uv", uv=uv, seed=4)
    for x, y in zip(a, b):
        assert np.array_equal(x, y)
    assert not np.array_equal(a.seeds, c.seeds)
    zero = np.asarray(a.mask) & (np.asarray(a.ring) == 0)
    assert np.array_equal(np.bincount(np.asarray(a.index)[zero], minlength=len(verts)), np.ones(len(verts)))
    # UV cores are Voronoi cells of the seeds in UV: (almost) every vertex is nearest its own seed
    seeds_uv = uv[np.asarray(a.seeds)]
    nearest = np.argmin(((uv[:, None] - seeds_uv[None]) ** 2).sum(-1), 1)
    assert np.mean(nearest == np.asarray(a.core)) > 0.97


def test_transfer_patch_layout_to_other_topology(face):
    verts, faces, uv = face
    src = pt.build_patch_layout(verts, faces, 50, 2, method="uv", uv=uv)
    top = sf.topology.irregular(3000, seed=1)
    tgt = pt.transfer_patch_layout(src, uv, top.uv, top.faces)
    assert tgt.n_patches == src.n_patches and tgt.n_verts == len(top.uv)
    assert tgt.overlap_rings == 2
    # each target vertex takes the core of the nearest source vertex in UV, up to connectivity repair
    near = np.argmin(((top.uv[:, None] - uv[None]) ** 2).sum(-1), 1)
    assert np.mean(np.asarray(src.core)[near] == np.asarray(tgt.core)) > 0.97
    adj = _unweighted(top.faces, len(top.uv))
    core = np.asarray(tgt.core)
    for p in range(tgt.n_patches):
        m = np.nonzero(core == p)[0]
        assert csgraph.connected_components(adj[m][:, m], directed=False)[0] == 1


def test_gather_and_blend(lay):
    V = lay.n_verts
    x = jax.random.normal(jax.random.PRNGKey(0), (V, 3))
    g = pt.gather(lay, x)
    assert g.shape == lay.index.shape + (3,)
    assert float(jnp.abs(jnp.where(jnp.asarray(lay.mask)[..., None], 0.0, g)).max()) == 0.0
    for mode in ("ring", "uniform"):
        np.testing.assert_allclose(pt.blend(lay, g, mode), x, atol=1e-6)
    # a weighted average of *different* per-patch values against a loop reference
    vals = np.asarray(jax.random.normal(jax.random.PRNGKey(1), lay.index.shape))
    w = np.asarray(pt.stitch_weights(lay, "ring"))
    R = lay.overlap_rings
    np.testing.assert_allclose(w[lay.mask], 1.0 - lay.ring[lay.mask] / (R + 1.0), rtol=1e-6)
    out = np.asarray(jax.jit(lambda v: pt.blend(lay, v))(vals))
    idx, mask = np.asarray(lay.index), np.asarray(lay.mask)
    for v in range(0, V, 97):
        sel = (idx == v) & mask
        np.testing.assert_allclose(out[v], (w[sel] * vals[sel]).sum() / w[sel].sum(), rtol=1e-5)
    # batched
    xb = jnp.stack([x, 2 * x])
    np.testing.assert_allclose(jax.vmap(lambda y: pt.blend(lay, pt.gather(lay, y)))(xb), xb, atol=1e-5)


def test_layout_colors(lay):
    col = pt.layout_colors(lay)
    assert col.shape == (lay.n_verts, 3) and col.min() >= 0 and col.max() <= 1
    core = np.asarray(lay.core)
    per_patch = np.stack([col[np.nonzero(core == p)[0][0]] for p in range(lay.n_patches)])
    for p, q in np.asarray(lay.pairs):
        assert not np.array_equal(per_patch[p], per_patch[q])
    cov = pt.layout_colors(lay, "coverage")
    assert cov.shape == (lay.n_verts, 3) and np.isfinite(cov).all()


def test_bad_inputs(face, lay):
    verts, faces, uv = face
    with pytest.raises(ValueError, match="n_patches"):
        pt.build_patch_layout(verts, faces, 0)
    with pytest.raises(ValueError, match="n_patches"):
        pt.build_patch_layout(verts, faces, len(verts) + 1)
    with pytest.raises(ValueError, match="overlap_rings"):
        pt.build_patch_layout(verts, faces, 10, -1)
    with pytest.raises(ValueError, match="method"):
        pt.build_patch_layout(verts, faces, 10, method="geodesic")
    with pytest.raises(ValueError, match="uv"):
        pt.build_patch_layout(verts, faces, 10, method="uv")
    with pytest.raises(ValueError, match="uv"):
        pt.build_patch_layout(verts, faces, 10, method="uv", uv=uv[:-1])
    with pytest.raises(ValueError, match="uv"):
        pt.build_patch_layout(verts, faces, 10, uv=uv)
    bad = verts.copy()
    bad[5, 1] = np.nan
    with pytest.raises(ValueError, match="finite"):
        pt.build_patch_layout(bad, faces, 10)
    with pytest.raises(ValueError, match="verts"):
        pt.build_patch_layout(verts[:, :2], faces, 10)
    bad_faces = faces.copy()
    bad_faces[0, 0] = len(verts)
    with pytest.raises(ValueError, match="outside"):
        pt.build_patch_layout(verts, bad_faces, 10)
    with pytest.raises(ValueError, match="uv_src"):
        pt.transfer_patch_layout(lay, uv[:10], uv, faces)
    with pytest.raises(ValueError, match="leading axis"):
        pt.gather(lay, verts[:-1])
    with pytest.raises(ValueError, match="patch_values"):
        pt.blend(lay, np.zeros((lay.n_patches, 3)))
    with pytest.raises(ValueError, match="mode"):
        pt.stitch_weights(lay, "cosine")
