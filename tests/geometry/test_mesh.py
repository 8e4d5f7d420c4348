"""Tests for facejax.geometry.mesh: every function against hand-built meshes with known answers or a
naive reference written here."""

from __future__ import annotations

import math
from collections import deque

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.sparse as sp
import trimesh
from jax.test_util import check_grads

from facejax.geometry import mesh as M

# ---------------------------------------------------------------------------------------------
# Hand-built meshes

TRI_V = np.array([[0.0, 0.0, 0.0], [2.0, 0.0, 0.0], [0.0, 1.0, 0.0]], np.float32)   # area 1
TRI_F = np.array([[0, 1, 2]], np.int32)
SQUARE_V = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]], np.float32)   # two triangles
SQUARE_F = np.array([[0, 1, 2], [0, 2, 3]], np.int32)
TET_V = np.array([[1, 1, 1], [1, -1, -1], [-1, 1, -1], [-1, -1, 1]], np.float64)   # edge 2*sqrt(2)
TET_F = np.array([[0, 1, 2], [0, 3, 1], [0, 2, 3], [1, 3, 2]], np.int32)          # outward
TET_OPPOSITE = [3, 2, 1, 0]                                                          # vertex not in face


def grid(nu: int, nv: int, jitter: float = 0.0, seed: int = 0):
    """Flat nu x nv grid on the unit square (z = 0), vertex j * nu + i, two triangles per cell."""
    x, y = np.meshgrid(np.linspace(0, 1, nu), np.linspace(0, 1, nv))
    v = np.stack([x.ravel(), y.ravel(), np.zeros(nu * nv)], 1)
    if jitter:
        i, j = np.meshgrid(np.arange(nu), np.arange(nv))
        inner = ((i > 0) & (i < nu - 1) & (j > 0) & (j < nv - 1)).ravel()
        rng = np.random.default_rng(seed)
        v[inner, :2] += jitter * rng.uniform(-1, 1, (inner.sum(), 2)) / (nu - 1)
    faces = []
    for j in range(nv - 1):
        for i in range(nu - 1):
            a = j * nu + i
            faces += [[a, a + 1, a + nu + 1], [a, a + nu + 1, a + nu]]
    return v, np.array(faces, np.int32)


def outer_ring(nu, nv):
    i, j = np.meshgrid(np.arange(nu), np.arange(nv))
    return np.flatnonzero(((i == 0) | (i == nu - 1) | (j == 0) | (j == nv - 1)).ravel())


def icosphere(subdivisions=2):
    s = trimesh.creation.icosphere(subdivisions=subdivisions)
    return np.asarray(s.vertices), np.asarray(s.faces, np.int32)


# ---------------------------------------------------------------------------------------------
# Naive references

def naive_edges(faces):
    return sorted({tuple(sorted((int(f[a]), int(f[b])))) for f in faces for a, b in ((0, 1), (1, 2), (2, 0))})


def naive_cotan(v, faces):
    """Dense cotangent Laplacian: for each corner, ½ cot(angle) onto the opposite edge."""
    n = len(v)
    L = np.zeros((n, n))
    for f in faces:
        for c in range(3):
            i, j, k = f[c], f[(c + 1) % 3], f[(c + 2) % 3]        # angle at i, opposite edge (j, k)
            u, w = v[j] - v[i], v[k] - v[i]
            cot = np.dot(u, w) / np.linalg.norm(np.cross(u, w))
            L[j, k] += 0.5 * cot
            L[k, j] += 0.5 * cot
    L -= np.diag(L.sum(1))
    return L


def naive_bfs(adj_lists, start, k):
    dist = {start: 0}
    queue = deque([start])
    while queue:
        x = queue.popleft()
        if dist[x] == k:
            continue
        for y in adj_lists[x]:
            if y not in dist:
                dist[y] = dist[x] + 1
                queue.append(y)
    return sorted(set(dist) - {start})


def sample_surface(v, faces, n, seed, margin=0.05):
    """Random face ids and barycentrics with every coordinate >= margin, and the resulting points."""
    rng = np.random.default_rng(seed)
    fid = rng.integers(0, len(faces), n)
    b = rng.dirichlet(np.ones(3), n) * (1 - 3 * margin) + margin
    pts = np.einsum("kc,kcd->kd", b, np.asarray(v, np.float64)[faces[fid]])
    return fid, b, pts


# ---------------------------------------------------------------------------------------------
# Mesh pytree

def test_mesh_is_pytree_with_static_faces():
    m = M.Mesh(jnp.asarray(SQUARE_V), SQUARE_F)
    leaves, treedef = jax.tree_util.tree_flatten(m)
    assert len(leaves) == 1 and leaves[0] is m.verts
    assert m.faces.dtype == np.int32 and not m.faces.flags.writeable
    assert (m.n_verts, m.n_faces) == (4, 2)
    with pytest.raises(AttributeError):
        m.verts = jnp.zeros((4, 3))
    f_in = SQUARE_F.copy()
    m2 = M.Mesh(SQUARE_V, f_in)
    f_in[0, 0] = 3                      # the mesh keeps its own copy of the topology
    np.testing.assert_array_equal(m2.faces, SQUARE_F)
    assert "faces=int32[2, 3]" in repr(m)


def test_mesh_jit_reuses_compilation_for_equal_faces_and_retraces_otherwise():
    traces = []

    @jax.jit
    def total_area(mesh):
        traces.append(1)
        return M.face_areas(mesh.verts, mesh.faces).sum()

    assert np.isclose(total_area(M.Mesh(jnp.asarray(SQUARE_V), SQUARE_F)), 1.0)
    assert np.isclose(total_area(M.Mesh(jnp.asarray(SQUARE_V) * 2, SQUARE_F.copy())), 4.0)
    assert len(traces) == 1
    total_area(M.Mesh(jnp.asarray(SQUARE_V), SQUARE_F[:, ::-1]))
    assert len(traces) == 2


def test_mesh_grad_and_vmap():
    m = M.Mesh(jnp.asarray(TRI_V), TRI_F)
    g = jax.grad(lambda mesh: M.face_areas(mesh.verts, mesh.faces).sum())(m)
    assert isinstance(g, M.Mesh)
    # d area / d corner = ½ |opposite edge| along the in-plane inward normal of that edge:
    # for the (2, 1) right triangle the corner (0, 1) moves the area at 1 per unit y.
    np.testing.assert_allclose(g.verts[2], [0.0, 1.0, 0.0], atol=1e-6)
    np.testing.assert_allclose(g.verts[1], [0.5, 0.0, 0.0], atol=1e-6)
    batch = jax.tree_util.tree_map(lambda v: jnp.stack([v, 3 * v]), m)
    areas = jax.vmap(lambda mesh: M.face_areas(mesh.verts, mesh.faces).sum())(batch)
    np.testing.assert_allclose(areas, [1.0, 9.0], rtol=1e-6)
    m3 = m.with_verts(jnp.asarray(TRI_V) + 1)
    assert m3.faces is m.faces
    with pytest.raises(ValueError, match=r"shape \(3, 3\)"):
        m.with_verts(jnp.zeros((4, 3)))


def test_face_areas_gradient_matches_finite_differences():
    v, f = icosphere(0)
    with jax.enable_x64(True):
        check_grads(lambda x: M.face_areas(x, f), (jnp.asarray(v, jnp.float64),), order=1,
                    modes=["rev"])


def test_trimesh_round_trip_keeps_order_and_unreferenced_vertices():
    v = np.vstack([SQUARE_V, SQUARE_V[:1], [[5.0, 5.0, 5.0]]])    # a duplicate and an unreferenced vertex
    f = np.array([[4, 1, 2], [0, 2, 3]], np.int32)
    m = M.Mesh(v.astype(np.float32), f)
    tm = m.to_trimesh()
    assert isinstance(tm, trimesh.Trimesh)
    np.testing.assert_array_equal(tm.vertices, v)
    np.testing.assert_array_equal(tm.faces, f)
    back = M.Mesh.from_trimesh(tm)
    assert back.verts.dtype == np.float32
    np.testing.assert_array_equal(back.verts, v.astype(np.float32))
    np.testing.assert_array_equal(back.faces, f)


# ---------------------------------------------------------------------------------------------
# validate

def test_validate_accepts_good_meshes_and_slivers():
    out = M.validate(SQUARE_V, SQUARE_F)
    assert isinstance(out, M.Mesh)
    assert M.validate(out) is not None
    sliver = np.array([[0, 0, 0], [1, 0, 0], [0.5, 1e-4, 0]], np.float32)   # thin, not degenerate
    M.validate(sliver, TRI_F)


@pytest.mark.parametrize("verts, faces, message", [
    (np.vstack([SQUARE_V[:2], [[np.nan, 0, 0]], SQUARE_V[3:]]), SQUARE_F, r"vertex 2 has non-finite coordinates"),
    (np.vstack([SQUARE_V[:3], [[0, np.inf, 0]]]), SQUARE_F, r"vertex 3 has non-finite coordinates"),
    (SQUARE_V, np.array([[0, 1, 2], [0, 2, 7]]), r"face 1 has vertex index 7 outside the valid range \[0, 4\)"),
    (SQUARE_V, np.array([[0, -1, 2], [0, 2, 3]]), r"face 0 has vertex index -1 outside"),
    (SQUARE_V, np.array([[0, 1, 2], [3, 2, 3]]), r"face 1 repeats a vertex index \(vertices 3, 2, 3\)"),
    (np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [2, 0, 0], [4, 0, 0]], np.float32),
     np.array([[0, 1, 2], [0, 3, 4]]), r"face 1 has zero area \(vertices 0, 3, 4\)"),
    (np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 0, 0]], np.float32),
     np.array([[0, 1, 2], [1, 3, 2]]), r"face 1 has zero area \(vertices 1, 3, 2\)"),   # coincident corners
    (SQUARE_V[:, :2], SQUARE_F, r"verts must have shape \(n, 3\), got \(4, 2\)"),
    (SQUARE_V, np.array([[0, 1, 2, 3]]), r"faces must have shape \(m, 3\), got \(1, 4\)"),
    (SQUARE_V, SQUARE_F.astype(np.float32), r"faces must be an integer array, got dtype float32"),
    (SQUARE_V.astype(np.int32), SQUARE_F, r"verts must be a floating-point array, got dtype int32"),
    (SQUARE_V, np.zeros((0, 3), np.int32), r"at least one triangle"),
])
def test_validate_rejects(verts, faces, message):
    with pytest.raises(ValueError, match=message):
        M.validate(verts, faces)


def test_validate_reports_first_offender_and_checks_mesh_objects():
    v = np.array([[0, 0, 0], [1, 0, 0], [2, 0, 0], [3, 0, 0], [0, 1, 0]], np.float32)
    f = np.array([[0, 1, 4], [0, 1, 2], [1, 2, 3]])
    with pytest.raises(ValueError, match=r"^face 1 has zero area"):
        M.validate(v, f)
    with pytest.raises(ValueError, match="vertex 0 has non-finite"):
        M.validate(M.Mesh(np.full((3, 3), np.nan, np.float32), TRI_F))
    with pytest.raises(ValueError, match="not both"):
        M.validate(M.Mesh(TRI_V, TRI_F), TRI_F)
    with pytest.raises(ValueError, match="outside the valid range"):
        M.Mesh(TRI_V, np.array([[0, 1, 3]]))       # the constructor checks index ranges too


# ---------------------------------------------------------------------------------------------
# Normals and areas

def test_face_areas_match_heron():
    v, f = icosphere(1)
    a, b, c = (np.linalg.norm(v[f[:, i]] - v[f[:, j]], axis=1) for i, j in ((0, 1), (1, 2), (2, 0)))
    s = (a + b + c) / 2
    heron = np.sqrt(s * (s - a) * (s - b) * (s - c))
    np.testing.assert_allclose(M.face_areas(jnp.asarray(v, jnp.float32), f), heron, rtol=1e-5)
    np.testing.assert_allclose(M.face_areas(TET_V.astype(np.float32), TET_F), 2 * math.sqrt(3), rtol=1e-6)
    np.testing.assert_allclose(M.face_areas(TRI_V, TRI_F), [1.0])


def test_face_normals_of_tetrahedron_point_outward():
    n = np.asarray(M.face_normals(TET_V.astype(np.float32), TET_F))
    expected = -TET_V[TET_OPPOSITE] / np.linalg.norm(TET_V[TET_OPPOSITE], axis=1, keepdims=True)
    np.testing.assert_allclose(n, expected, atol=1e-6)
    raw = np.asarray(M.face_normals(TET_V.astype(np.float32), TET_F, normalize=False))
    np.testing.assert_allclose(np.linalg.norm(raw, axis=1), 2 * 2 * math.sqrt(3), rtol=1e-6)


def test_vertex_normals_of_sphere_are_radial():
    v, f = icosphere(3)
    n = np.asarray(M.vertex_normals(jnp.asarray(v, jnp.float32), f))
    radial = v / np.linalg.norm(v, axis=1, keepdims=True)
    np.testing.assert_allclose(np.linalg.norm(n, axis=1), 1.0, rtol=1e-5)
    # Area weighting on an icosphere is not exactly radial (faces differ in size and shape): 0.9999
    # allows 0.81 degrees; measured worst is 0.99993 (0.68 degrees) at 3 subdivisions.
    assert (n * radial).sum(1).min() > 0.9999


# ---------------------------------------------------------------------------------------------
# Topology

@pytest.mark.parametrize("v, f, n_edges", [(TRI_V, TRI_F, 3), (SQUARE_V, SQUARE_F, 5), (TET_V, TET_F, 6)])
def test_edges_small_meshes(v, f, n_edges):
    e = M.edges(f)
    assert e.dtype == np.int32 and e.shape == (n_edges, 2)
    assert [tuple(r) for r in e] == naive_edges(f)


def test_edges_and_adjacency_match_naive_on_sphere():
    v, f = icosphere(2)
    e = M.edges(f)
    assert [tuple(r) for r in e] == naive_edges(f)
    assert len(v) - len(e) + len(f) == 2                     # Euler characteristic of a sphere
    a = M.vertex_adjacency(f, len(v))
    dense = np.zeros((len(v), len(v)), int)
    for i, j in naive_edges(f):
        dense[i, j] = dense[j, i] = 1
    assert sp.isspmatrix_csr(a) and a.shape == (len(v), len(v))
    np.testing.assert_array_equal(a.toarray(), dense)


def test_adjacency_keeps_isolated_vertices():
    a = M.vertex_adjacency(TRI_F, 5)
    assert a.shape == (5, 5) and a[3].nnz == 0 and a[4].nnz == 0
    np.testing.assert_array_equal(M.vertex_adjacency(TET_F, 4).toarray(), 1 - np.eye(4))


def test_k_ring_sizes_on_regular_grid():
    nu = nv = 11
    _, f = grid(nu, nv)
    centre = 5 * nu + 5
    # This triangulation is the hexagonal lattice: the k-ring holds 3k(k+1) vertices.
    for k in (1, 2, 3):
        ring = M.k_ring(f, nu * nv, k, vertices=[centre])[0]
        assert len(ring) == 3 * k * (k + 1)
        assert centre not in ring
    one = M.k_ring(f, nu * nv, 1, vertices=[centre])[0]
    np.testing.assert_array_equal(one, sorted([centre - 1, centre + 1, centre - nu, centre + nu,
                                               centre + nu + 1, centre - nu - 1]))
    assert all(len(r) == 0 for r in M.k_ring(f, nu * nv, 0, vertices=[0, centre]))


def test_k_ring_matches_bfs():
    v, f = icosphere(2)
    adj_lists = [[] for _ in range(len(v))]
    for i, j in naive_edges(f):
        adj_lists[i].append(j)
        adj_lists[j].append(i)
    rings = M.k_ring(f, len(v), 2)
    assert len(rings) == len(v)
    for i in range(0, len(v), 7):
        assert rings[i].tolist() == naive_bfs(adj_lists, i, 2)
    with pytest.raises(ValueError, match="k must be >= 0"):
        M.k_ring(f, len(v), -1)


def test_boundary_of_grid_is_outer_ring():
    nu, nv = 7, 5
    _, f = grid(nu, nv)
    ring = outer_ring(nu, nv)
    np.testing.assert_array_equal(M.boundary_vertices(f), ring)
    assert len(M.boundary_edges(f)) == 2 * (nu - 1) + 2 * (nv - 1)
    loops = M.boundary_loops(f)
    assert len(loops) == 1
    loop = loops[0]
    assert sorted(loop.tolist()) == ring.tolist()
    bedges = {tuple(r) for r in M.boundary_edges(f)}
    for a, b in zip(loop, np.roll(loop, -1)):           # consecutive loop vertices share a boundary edge
        assert (min(a, b), max(a, b)) in bedges


def test_boundary_small_meshes():
    np.testing.assert_array_equal(M.boundary_vertices(SQUARE_F), [0, 1, 2, 3])
    np.testing.assert_array_equal(M.boundary_edges(SQUARE_F), [[0, 1], [0, 3], [1, 2], [2, 3]])
    np.testing.assert_array_equal(M.boundary_vertices(TRI_F), [0, 1, 2])
    assert M.boundary_edges(TET_F).shape == (0, 2)
    assert len(M.boundary_vertices(TET_F)) == 0
    assert M.boundary_loops(TET_F) == []


def annulus_faces(n_around: int, n_rings: int):
    """``n_rings`` rings of ``n_around`` vertices (ring r, angle k -> r * n_around + k) joined by
    consistently oriented triangles: an annulus with boundary rings 0 and n_rings - 1."""
    faces = []
    for r in range(n_rings - 1):
        for k in range(n_around):
            a, b = r * n_around + k, r * n_around + (k + 1) % n_around
            faces += [[a, b, b + n_around], [a, b + n_around, a + n_around]]
    return np.array(faces, np.int32)


def naive_boundary_edges(faces):
    count = {}
    for e in (tuple(sorted((int(f[a]), int(f[b])))) for f in faces for a, b in ((0, 1), (1, 2), (2, 0))):
        count[e] = count.get(e, 0) + 1
    return {e for e, c in count.items() if c == 1}


def assert_loops_cover_boundary(loops, faces):
    bedges = naive_boundary_edges(faces)
    walked = [tuple(sorted((int(a), int(b)))) for loop in loops for a, b in zip(loop, np.roll(loop, -1))]
    assert sorted(walked) == sorted(bedges)          # each boundary edge walked exactly once


@pytest.mark.parametrize("shape", ["disc", "annulus"])
def test_boundary_loops_of_disc_and_annulus(shape):
    n = 7
    f = annulus_faces(n, 3)
    rings = {frozenset(range(n)), frozenset(range(2 * n, 3 * n))}
    if shape == "disc":                              # close ring 0 with a centre vertex 3n
        f = np.concatenate([f, [[(k + 1) % n, k, 3 * n] for k in range(n)]]).astype(np.int32)
        rings = {frozenset(range(2 * n, 3 * n))}
    loops = M.boundary_loops(f)
    assert len(loops) == len(rings)
    assert {frozenset(loop.tolist()) for loop in loops} == rings
    assert_loops_cover_boundary(loops, f)


def test_boundary_loops_rejects_a_bow_tie():
    # two fans of two triangles sharing only vertex 3: libigl returned one "loop" [0, 1, ..., 6]
    # (6 -> 0 is no edge) instead of two loops through 3
    f = np.array([[3, 0, 1], [3, 1, 2], [3, 4, 5], [3, 5, 6]], np.int32)
    assert sum(3 in e for e in naive_boundary_edges(f)) == 4       # premise: vertex 3 on 4 boundary edges
    with pytest.raises(ValueError, match="vertex 3 on 4"):
        M.boundary_loops(f)


def test_boundary_loops_rejects_faces_oriented_against_each_other():
    # [1, 2, 3] runs 1 -> 2 like [0, 1, 2]: libigl returned the non-loops [0, 1] and [2, 3]
    with pytest.raises(ValueError, match="vertex 1 with 0 leaving and 2 entering"):
        M.boundary_loops(np.array([[0, 1, 2], [1, 2, 3]], np.int32))
    loops = M.boundary_loops(np.array([[0, 1, 2], [2, 1, 3]], np.int32))   # the same square, oriented
    assert_loops_cover_boundary(loops, [[0, 1, 2], [2, 1, 3]])


# ---------------------------------------------------------------------------------------------
# Laplacians and mass matrix

def test_uniform_laplacian_matches_naive():
    v, f = icosphere(1)
    L = M.uniform_laplacian(f, len(v))
    ref = np.zeros((len(v), len(v)))
    for i, j in naive_edges(f):
        ref[i, j] = ref[j, i] = 1.0
    ref -= np.diag(ref.sum(1))
    np.testing.assert_array_equal(L.toarray(), ref)
    np.testing.assert_allclose(np.asarray(L.sum(axis=1)).ravel(), 0.0, atol=0)


@pytest.mark.parametrize("mesh", ["flat_jittered", "sphere"])
def test_cotangent_laplacian_matches_naive_formula(mesh):
    v, f = grid(6, 5, jitter=0.3) if mesh == "flat_jittered" else icosphere(1)
    L = M.cotangent_laplacian(v, f)
    assert sp.isspmatrix_csr(L) and L.dtype == np.float64
    np.testing.assert_allclose(L.toarray(), naive_cotan(v, f), atol=1e-12)


def test_cotangent_laplacian_annihilates_linear_functions_on_flat_mesh():
    nu, nv = 9, 8
    v, f = grid(nu, nv, jitter=0.35, seed=3)
    L = M.cotangent_laplacian(v, f)
    interior = np.setdiff1d(np.arange(nu * nv), outer_ring(nu, nv))
    lin = 0.3 + 1.7 * v[:, 0] - 2.2 * v[:, 1]
    np.testing.assert_allclose((L @ lin)[interior], 0.0, atol=1e-12)
    np.testing.assert_allclose((L @ v)[interior], 0.0, atol=1e-12)
    assert np.abs(L @ lin)[outer_ring(nu, nv)].max() > 1e-3      # boundary rows are not harmonic


def test_cotangent_laplacian_tetrahedron_and_sign():
    L = M.cotangent_laplacian(TET_V, TET_F).toarray()
    w = 1 / math.sqrt(3)                     # every angle is 60 deg; two faces per edge: ½(2 cot 60)
    np.testing.assert_allclose(L, w * (np.ones((4, 4)) - 4 * np.eye(4)), atol=1e-12)
    v, f = icosphere(1)
    eig = np.linalg.eigvalsh(M.cotangent_laplacian(v, f).toarray())
    assert eig.max() < 1e-10 and eig.min() < -1e-3          # negative semi-definite, libigl's sign


def test_cotangent_laplacian_rejects_degenerate_faces():
    v = np.array([[0, 0, 0], [1, 0, 0], [2, 0, 0]], np.float64)
    with pytest.raises(ValueError, match="non-finite"):
        M.cotangent_laplacian(v, TRI_F)


@pytest.mark.parametrize("kind", ["voronoi", "barycentric", "full"])
def test_mass_matrix_sums_to_total_area(kind):
    v, f = icosphere(2)
    total = np.asarray(M.face_areas(jnp.asarray(v, jnp.float32), f), np.float64).sum()
    mm = M.mass_matrix(v, f, kind)
    # Reference area is float32 from face_areas; 1e-6 relative covers its summation round-off.
    np.testing.assert_allclose(mm.sum(), total, rtol=1e-6)
    if kind != "full":
        assert abs(mm - sp.diags(mm.diagonal())).max() == 0      # diagonal (lumped) kinds
        assert mm.diagonal().min() > 0


def test_mass_matrix_barycentric_matches_naive_and_equilateral_voronoi():
    v, f = grid(5, 4, jitter=0.3)
    mm = M.mass_matrix(v, f, "barycentric").diagonal()
    ref = np.zeros(len(v))
    for tri in f:
        area = 0.5 * np.linalg.norm(np.cross(v[tri[1]] - v[tri[0]], v[tri[2]] - v[tri[0]]))
        ref[tri] += area / 3
    np.testing.assert_allclose(mm, ref, rtol=1e-12)
    eq = np.array([[0, 0, 0], [1, 0, 0], [0.5, math.sqrt(3) / 2, 0]])
    np.testing.assert_allclose(M.mass_matrix(eq, TRI_F, "voronoi").diagonal(), math.sqrt(3) / 12, rtol=1e-12)
    with pytest.raises(ValueError, match="kind"):
        M.mass_matrix(eq, TRI_F, "lumped")


def test_laplacian_apply_matches_dense_product_and_is_differentiable():
    v, f = icosphere(1)
    L = M.cotangent_laplacian(v, f)
    x = jnp.asarray(np.random.default_rng(0).normal(size=(len(v), 3)), jnp.float32)
    ref = L.toarray() @ np.asarray(x, np.float64)
    np.testing.assert_allclose(M.laplacian_apply(L, x), ref, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(M.laplacian_apply(L, x[:, 0]), ref[:, 0], rtol=1e-5, atol=1e-5)
    B = M.to_bcoo(L)
    out = jax.jit(M.laplacian_apply)(B, x)
    np.testing.assert_allclose(out, ref, rtol=1e-5, atol=1e-5)
    g = np.random.default_rng(1).normal(size=(len(v), 3))
    grad = jax.grad(lambda y: (M.laplacian_apply(B, y) * g).sum())(x)
    np.testing.assert_allclose(grad, L.T.toarray() @ g, rtol=1e-5, atol=1e-5)
    with pytest.raises(ValueError, match="cannot apply"):
        M.laplacian_apply(L, x[:-1])
    with pytest.raises(ValueError, match="scipy sparse"):
        M.laplacian_apply(L.toarray(), x)


# ---------------------------------------------------------------------------------------------
# Barycentric lookup, interpolation, closest points

def test_barycentric_recovers_sampled_coordinates_and_projects_off_plane_points():
    v, f = icosphere(2)
    m = M.Mesh(jnp.asarray(v, jnp.float32), f)
    fid, b, pts = sample_surface(v, f, 50, seed=0)
    np.testing.assert_allclose(M.barycentric(pts.astype(np.float32), m, fid), b, atol=1e-5)
    normals = np.asarray(M.face_normals(v, f))[fid]
    off = (pts + 0.3 * normals).astype(np.float32)
    got = jax.jit(M.barycentric)(jnp.asarray(off), m, jnp.asarray(fid))
    # 1e-4: coordinates are recovered from float32 points 0.3 off a triangle of edge ~0.3.
    np.testing.assert_allclose(got, b, atol=1e-4)
    outside = np.array([[2.0, 1.0, 0.0]], np.float32)           # outside the triangle: negative coordinate
    np.testing.assert_allclose(M.barycentric(outside, M.Mesh(TRI_V, TRI_F), np.array([0])), [[-1.0, 1.0, 1.0]],
                               atol=1e-6)


def test_barycentric_degenerate_and_bad_inputs():
    v = np.array([[0, 0, 0], [1, 0, 0], [2, 0, 0]], np.float32)
    out = M.barycentric(np.zeros((1, 3), np.float32), M.Mesh(v, TRI_F), np.array([0]))
    np.testing.assert_allclose(out, [[1 / 3, 1 / 3, 1 / 3]], atol=1e-7)
    m = M.Mesh(TRI_V, TRI_F)
    with pytest.raises(ValueError, match=r"face_ids must lie in \[0, 1\)"):
        M.barycentric(np.zeros((1, 3), np.float32), m, np.array([1]))
    with pytest.raises(ValueError, match=r"points must have shape"):
        M.barycentric(np.zeros((1, 2), np.float32), m, np.array([0]))


def test_interpolate_matches_naive_and_reproduces_positions():
    v, f = icosphere(1)
    fid, b, pts = sample_surface(v, f, 20, seed=1)
    np.testing.assert_allclose(M.interpolate(v.astype(np.float32), f, fid, b), pts, rtol=1e-5, atol=1e-6)
    vals = np.random.default_rng(2).normal(size=len(v)).astype(np.float32)
    ref = np.array([sum(b[k, c] * vals[f[fid[k], c]] for c in range(3)) for k in range(len(fid))])
    np.testing.assert_allclose(M.interpolate(vals, f, fid, b), ref, rtol=1e-5, atol=1e-6)
    with pytest.raises(ValueError, match="bary must have shape"):
        M.interpolate(vals, f, fid, b[:, :2])


def test_locate_round_trips_surface_samples():
    v, f = icosphere(2)
    m = M.Mesh(v, f)
    fid, b, pts = sample_surface(v, f, 200, seed=4)
    loc = M.locate(pts, m)
    np.testing.assert_array_equal(loc.face_ids, fid)
    np.testing.assert_allclose(loc.bary, b, atol=1e-10)
    np.testing.assert_allclose(loc.points, pts, atol=1e-12)
    np.testing.assert_allclose(loc.distance, 0.0, atol=1e-7)   # sqrt of a ~1e-16 squared distance
    index = M.surface_index(m)
    again = M.locate(pts, index)
    np.testing.assert_array_equal(again.face_ids, fid)


def test_locate_off_surface_points_on_flat_grid():
    v, f = grid(5, 5)
    rng = np.random.default_rng(5)
    xy = rng.uniform(0.05, 0.95, (30, 2))
    h = rng.uniform(-0.5, 0.5, 30)
    loc = M.locate(np.c_[xy, h], M.Mesh(v, f))
    np.testing.assert_allclose(loc.points, np.c_[xy, np.zeros(30)], atol=1e-12)
    np.testing.assert_allclose(loc.distance, np.abs(h), atol=1e-12)
    np.testing.assert_allclose(np.einsum("kc,kcd->kd", loc.bary, v[f[loc.face_ids]]), loc.points, atol=1e-12)
    assert (loc.bary >= 0).all()
    far = M.locate(np.array([[2.0, 0.5, 0.0]]), M.Mesh(v, f))       # beyond the x = 1 border
    np.testing.assert_allclose(far.points, [[1.0, 0.5, 0.0]], atol=1e-12)
    np.testing.assert_allclose(far.distance, [1.0], atol=1e-12)
    assert M.locate(np.zeros((0, 3)), M.Mesh(v, f)).face_ids.shape == (0,)
    with pytest.raises(ValueError, match="non-finite"):
        M.locate(np.array([[np.nan, 0, 0]]), M.Mesh(v, f))


# ---------------------------------------------------------------------------------------------
# A realistic mesh: SynthFaceDB 5k face

@pytest.fixture(scope="module")
def synth_face():
    from facejax.data import synthfaces as sf
    top = sf.topology.grid_for("5k")
    v = sf.face(sf.sample_identity(jax.random.PRNGKey(0)), top.uv)
    return np.asarray(v), np.asarray(top.faces)


def test_synthface_mesh_validates_and_locate_round_trips(synth_face):
    v, f = synth_face
    m = M.validate(v, f)
    assert m.verts.dtype == np.float32 and m.n_faces == len(f)
    fid, b, pts = sample_surface(v, f, 300, seed=6)
    loc = M.locate(pts, m)
    np.testing.assert_array_equal(loc.face_ids, fid)
    np.testing.assert_allclose(loc.bary, b, atol=1e-10)
    np.testing.assert_allclose(loc.points, pts, atol=1e-10)   # millimetres, float64 query
    # float32 coordinates up to ~150 mm on ~4 mm triangles: ~1e-5 mm round-off is ~3e-6 in barycentric
    # units (measured 3.8e-6), hence 2e-5 rather than 1e-5.
    np.testing.assert_allclose(M.barycentric(pts.astype(np.float32), m, fid), b, atol=2e-5)


def test_synthface_boundary_and_laplacian(synth_face):
    v, f = synth_face
    nu, nv = 76, 66                                        # RESOLUTIONS["5k"]
    np.testing.assert_array_equal(M.boundary_vertices(f), outer_ring(nu, nv))
    L = M.cotangent_laplacian(v, f)
    np.testing.assert_allclose(abs(L - L.T).max(), 0.0, atol=1e-12)
    np.testing.assert_allclose(np.asarray(L.sum(axis=1)).ravel(), 0.0, atol=1e-9)
    total = 0.5 * np.linalg.norm(np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]]).astype(np.float64),
                                 axis=1).sum()
    np.testing.assert_allclose(M.mass_matrix(v, f).sum(), total, rtol=1e-6)   # float32 cross products
