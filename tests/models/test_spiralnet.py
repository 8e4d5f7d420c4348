"""SpiralNet++ baseline: spiral sequences, the COMA hierarchy, the spiral conv and the autoencoder.

References are independent of the module: mesh adjacency / k-rings from facejax.geometry.mesh, oriented
faces read straight off the face array, brute-force loops for the conv, analytic affine functions for
the up-sampling weights.
"""

import numpy as np
import jax
import jax.numpy as jnp
import pytest

import facejax.data.synthfaces as sf
from facejax import train as ftrain
from facejax.geometry import mesh as M
from facejax.models import spiralnet as sn


def _grid_mesh(n=20, bumpy=True):
    t = sf.topology.grid(n, n)
    uv = np.asarray(t.uv, np.float64)
    z = 0.15 * np.sin(3.0 * uv[:, 0]) * np.cos(2.0 * uv[:, 1]) if bumpy else np.zeros(len(uv))
    return np.c_[uv, z], np.asarray(t.faces)


def _neighbours(faces, n):
    adj = M.vertex_adjacency(faces, n)
    return [set(adj.indices[adj.indptr[v]:adj.indptr[v + 1]].tolist()) for v in range(n)]


def _oriented_triples(faces):
    """Every face as its three cyclic rotations: (v, a, b) in the set <=> b follows a around v."""
    return {tuple(r) for f in faces.tolist() for r in (f, f[1:] + f[:1], f[2:] + f[:2])}


@pytest.fixture(scope="module")
def grid():
    return _grid_mesh()


@pytest.fixture(scope="module")
def hier(grid):
    v, f = grid
    return sn.build_hierarchy(v, f, factors=(4, 4), spiral_length=9)


# ---------------------------------------------------------------- spirals

def test_spiral_starts_at_vertex_and_first_ring_is_the_one_ring(grid):
    v, f = grid
    n = len(v)
    s = sn.spiral_indices(f, n, length=12)
    assert s.shape == (n, 12) and s.dtype == np.int32
    np.testing.assert_array_equal(s[:, 0], np.arange(n))
    nb = _neighbours(f, n)
    boundary = set(M.boundary_vertices(f).tolist())
    for i in range(n):
        d = len(nb[i])            # max degree on this grid is 6 < 11, so the whole 1-ring fits
        assert set(s[i, 1:1 + d].tolist()) == nb[i], i
        assert len(set(s[i].tolist())) == 12, i   # no padding needed on a 400-vertex mesh
    assert boundary  # the grid is open: boundary vertices were exercised too


def test_one_ring_follows_the_face_orientation(grid):
    v, f = grid
    n = len(v)
    s = sn.spiral_indices(f, n, length=9)
    nb = _neighbours(f, n)
    tri = _oriented_triples(f)
    interior = np.setdiff1d(np.arange(n), M.boundary_vertices(f))
    for i in interior:
        ring = s[i, 1:1 + len(nb[i])].tolist()
        for a, b in zip(ring, ring[1:] + ring[:1]):      # cyclic: the fan is closed
            assert b in nb[a], (i, a, b)                  # consecutive entries share an edge
            assert (i, a, b) in tri, (i, a, b)            # ... counter-clockwise (face winding)
    # boundary vertices: the open fan is still walked counter-clockwise, without the wrap-around
    for i in M.boundary_vertices(f):
        ring = s[i, 1:1 + len(nb[i])].tolist()
        for a, b in zip(ring, ring[1:]):
            assert (i, a, b) in tri, (i, a, b)


def test_second_ring_continues_the_spiral():
    v, f = _grid_mesh(9)
    n = len(v)
    s = sn.spiral_indices(f, n, length=19)     # 1 + 6 + 12: the full 2-ring of a regular interior vertex
    two = M.k_ring(f, n, 2)
    one = _neighbours(f, n)
    centre = 4 * 9 + 4
    assert set(s[centre, 7:19].tolist()) == set(two[centre].tolist()) - one[centre]
    ring2 = s[centre, 7:19].tolist()
    for a, b in zip(ring2, ring2[1:] + ring2[:1]):   # the 2-ring is walked as one closed loop
        assert b in one[a], (a, b)
    # same rotational sense as the 1-ring: the 2-ring turns counter-clockwise seen from +z
    p = v[ring2, :2] - v[centre, :2]
    ang = np.unwrap(np.arctan2(p[:, 1], p[:, 0]))
    assert ang[-1] - ang[0] > np.pi


def test_spiral_padding_dilation_and_errors():
    tri = np.array([[0, 1, 2]])
    # one triangle: vertex 0's fan is (1, 2); the 6 missing slots repeat the vertex itself
    np.testing.assert_array_equal(sn.spiral_indices(tri, 3, length=9)[0], [0, 1, 2, 0, 0, 0, 0, 0, 0])
    np.testing.assert_array_equal(sn.spiral_indices(tri, 4, length=3)[3], [3, 3, 3])  # isolated vertex
    _, f = _grid_mesh(9)
    full = sn.spiral_indices(f, 81, length=19)
    np.testing.assert_array_equal(sn.spiral_indices(f, 81, length=5, dilation=2), full[:, 0:10:2])
    with pytest.raises(ValueError, match="length"):
        sn.spiral_indices(f, 81, length=0)
    with pytest.raises(ValueError, match="dilation"):
        sn.spiral_indices(f, 81, dilation=0)
    with pytest.raises(ValueError, match="outside"):
        sn.spiral_indices(f, 50)
    with pytest.raises(ValueError, match="shape"):
        sn.spiral_indices(f[:, :2], 81)
    flipped = np.array([[0, 1, 2], [0, 1, 3]])      # inconsistent orientation across edge (0, 1)
    with pytest.raises(ValueError, match="non-manifold or inconsistently oriented"):
        sn.spiral_indices(flipped, 4)


# ---------------------------------------------------------------- hierarchy

def test_hierarchy_counts_and_selection(grid, hier):
    v, f = grid
    counts = hier.n_verts
    assert counts[0] == 400 and hier.n_levels == 2
    for l, factor in enumerate((4, 4)):
        assert abs(counts[l + 1] - counts[l] / factor) <= 0.05 * counts[l] / factor + 1, counts
        kept = np.asarray(hier.down[l])
        assert len(np.unique(kept)) == len(kept)
        # coarse vertices are exactly the kept fine vertices (COMA selection)
        np.testing.assert_array_equal(np.asarray(hier.meshes[l + 1].verts), np.asarray(hier.meshes[l].verts)[kept])
        assert hier.spirals[l].shape == (counts[l], 9)
        d, _ = sn.operators(hier, l)
        assert d.shape == (counts[l + 1], counts[l])
        np.testing.assert_array_equal(d.toarray().sum(1), 1)
        x = np.random.default_rng(l).normal(size=(counts[l], 2))
        np.testing.assert_allclose(np.asarray(sn.downsample(hier, l, jnp.asarray(x))), d @ x, rtol=1e-6)
        M.validate(hier.meshes[l + 1])   # no zero-area faces after snapping to birth vertices
    assert len(M.boundary_loops(hier.meshes[-1].faces)) == 1   # the open surface stays a disk


def test_upsampling_is_barycentric_and_affine_exact(hier):
    rng = np.random.default_rng(0)
    for l in range(hier.n_levels):
        fine, coarse = hier.meshes[l], hier.meshes[l + 1]
        idx, w = np.asarray(hier.up_idx[l]), np.asarray(hier.up_w[l], np.float64)
        assert (w >= 0).all()
        np.testing.assert_allclose(w.sum(1), 1.0, atol=1e-6)
        face_rows = {tuple(sorted(r)) for r in coarse.faces.tolist()}
        assert all(tuple(sorted(r)) in face_rows for r in idx.tolist())    # corners of one coarse face
        # an affine function of position is reproduced exactly at the interpolated point
        a, b = rng.normal(size=(3, 2)), rng.normal(size=2)
        fc = np.asarray(coarse.verts) @ a + b
        got = np.asarray(sn.upsample(hier, l, jnp.asarray(fc, jnp.float32)))
        p = np.einsum("vk,vkd->vd", w, np.asarray(coarse.verts)[idx])
        np.testing.assert_allclose(got, p @ a + b, rtol=1e-5, atol=1e-5)
        # kept vertices interpolate to themselves: upsample(downsample(x)) == x there
        kept = np.asarray(hier.down[l])
        x = rng.normal(size=(fine.n_verts, 3)).astype(np.float32)
        back = np.asarray(sn.upsample(hier, l, sn.downsample(hier, l, jnp.asarray(x))))
        np.testing.assert_allclose(back[kept], x[kept], atol=1e-5)
        _, u = sn.operators(hier, l)
        np.testing.assert_allclose(u @ fc, got, rtol=1e-5, atol=1e-5)


def test_upsampling_reproduces_positions_on_a_plane():
    """On a flat square the coarse vertices are fine grid vertices, so the coarse surface covers every
    interior fine vertex, which must be reproduced exactly; only boundary vertices cut off by a coarse
    boundary edge are projected onto it (by less than two grid spacings)."""
    v, f = _grid_mesh(20, bumpy=False)
    h = sn.build_hierarchy(v, f, factors=(4,))
    up = np.asarray(sn.upsample(h, 0, jnp.asarray(np.asarray(h.meshes[1].verts), jnp.float32)))
    err = np.linalg.norm(up - v, axis=1)
    interior = np.setdiff1d(np.arange(len(v)), M.boundary_vertices(f))
    assert err[interior].max() < 1e-5
    assert err.max() < 2.0 / 19


def test_hierarchy_errors(grid):
    v, f = grid
    with pytest.raises(ValueError, match="factor"):
        sn.build_hierarchy(v, f, factors=(1,))
    with pytest.raises(ValueError, match="factors is empty"):
        sn.build_hierarchy(v, f, factors=())
    with pytest.raises(ValueError, match="too many or too large"):
        sn.build_hierarchy(v, f, factors=(4, 4, 4, 4, 4))
    bad = v.copy()
    bad[3, 0] = np.nan
    with pytest.raises(ValueError, match="non-finite"):
        sn.build_hierarchy(bad, f)
    fan3 = np.array([[0, 1, 2], [1, 0, 3], [0, 1, 4]])
    with pytest.raises(ValueError, match="edge-manifold"):
        sn.build_hierarchy(np.random.default_rng(0).normal(size=(5, 3)), fan3, factors=(2,))


# ---------------------------------------------------------------- model

def test_spiral_conv_matches_brute_force():
    rng = np.random.default_rng(1)
    B, V, L, C, O = 2, 7, 4, 3, 5
    x = rng.normal(size=(B, V, C)).astype(np.float32)
    spiral = rng.integers(0, V, size=(V, L))
    w = rng.normal(size=(L * C, O)).astype(np.float32)
    b = rng.normal(size=O).astype(np.float32)
    ref = np.zeros((B, V, O))
    for bi in range(B):
        for v in range(V):
            for k in range(L):
                for c in range(C):
                    ref[bi, v] += w[k * C + c] * x[bi, spiral[v, k], c]
            ref[bi, v] += b
    got = sn.spiral_conv({"w": jnp.asarray(w), "b": jnp.asarray(b)}, jnp.asarray(x), jnp.asarray(spiral))
    np.testing.assert_allclose(np.asarray(got), ref, rtol=1e-5, atol=1e-5)


def test_model_shapes_and_errors(hier):
    cfg = sn.Config(channels=(8, 8), code=6)
    params = sn.init(jax.random.PRNGKey(0), cfg, hier)
    x = jnp.zeros((3, 400, 3))
    z = sn.encode(params, cfg, hier, x)
    assert z.shape == (3, 6)
    assert sn.decode(params, cfg, hier, z).shape == (3, 400, 3)
    # L * C_in -> C_out per conv (as SpiralNet++), and the latent dense sees the coarsest level
    assert params["encoder"]["convs"][0]["w"].shape == (9 * 3, 8)
    assert params["encoder"]["code"]["w"].shape == (hier.n_verts[-1] * 8, 6)
    assert params["decoder"]["out"]["w"].shape == (9 * 8, 3)
    with pytest.raises(ValueError, match="400"):
        sn.encode(params, cfg, hier, jnp.zeros((3, 399, 3)))
    with pytest.raises(ValueError, match="offsets"):
        sn.encode(params, cfg, hier, jnp.zeros((400, 3)))
    with pytest.raises(ValueError, match="NaN"):
        sn.encode(params, cfg, hier, jnp.full((1, 400, 3), jnp.nan))
    with pytest.raises(ValueError, match="codes"):
        sn.decode(params, cfg, hier, jnp.zeros((3, 5)))
    with pytest.raises(ValueError, match="levels"):
        sn.init(jax.random.PRNGKey(0), sn.Config(channels=(8, 8, 8)), hier)
    with pytest.raises(ValueError, match="spiral_length"):
        sn.init(jax.random.PRNGKey(0), sn.Config(channels=(8, 8), spiral_length=12), hier)
    with pytest.raises(ValueError, match="loss"):
        sn.Config(loss="huber")
    with pytest.raises(ValueError, match="offsets"):
        sn.loss(params, cfg, hier, {"x": x})


def _training_shapes(v):
    """4 smooth, distinct offset fields on the grid (normalised units)."""
    u, w = v[:, 0], v[:, 1]
    fields = [np.c_[np.sin(2 * u), np.zeros_like(u), np.cos(3 * w)],
              np.c_[np.zeros_like(u), u * w, np.sin(4 * u * w)],
              np.c_[np.cos(2 * w), np.sin(3 * u), 0.5 * u],
              np.c_[(u - 0.5) ** 2, -(w - 0.5), np.sin(2 * (u + w))]]
    x = np.stack(fields).astype(np.float32)
    return x / np.sqrt(np.mean(x ** 2))


@pytest.mark.parametrize("kind", ["l1", "l2"])
def test_small_model_overfits_four_shapes(grid, hier, kind):
    x = jnp.asarray(_training_shapes(grid[0]))
    cfg = sn.Config(channels=(16, 16), code=8, loss=kind)
    params = sn.init(jax.random.PRNGKey(0), cfg, hier)
    loss_fn = sn.make_loss_fn(cfg, hier)
    l0, aux0 = loss_fn(params, {"offsets": x}, None)
    res = ftrain.train(loss_fn, params, lambda step, key: {"offsets": x},
                       ftrain.TrainConfig(steps=200, lr=2e-3, log_every=0), progress=False)
    l1, aux1 = loss_fn(res.state.params, {"offsets": x}, None)
    assert float(l1) < 0.1 * float(l0), (float(l0), float(l1))
    assert float(aux1["vertex_error"]) < 0.25 * float(aux0["vertex_error"])


@pytest.mark.slow
def test_hierarchy_on_the_5k_face_mesh():
    top = sf.topology.grid_for("5k")
    verts = np.asarray(sf.face(sf.mean_identity(), top.uv), np.float64)
    h = sn.build_hierarchy(verts, top.faces)
    for a, b in zip(h.n_verts, h.n_verts[1:]):
        assert abs(b - a / 4) <= 0.05 * a / 4 + 1
    for w in h.up_w:
        assert (np.asarray(w) >= 0).all() and np.allclose(np.asarray(w).sum(1), 1, atol=1e-6)
