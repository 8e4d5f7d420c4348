"""Triangle meshes: the ``Mesh`` pytree, validation, topology, Laplacians and point location.

Conventions: ``verts (V, 3)`` float in millimetres (float32 in JAX code, float64 in host-side
solvers) and ``faces (F, 3)`` int32, counter-clockwise seen from the front / outside.

Two kinds of function live here:

* **JAX** (per-vertex / per-face maths; jit, vmap and grad friendly): :func:`face_normals`,
  :func:`vertex_normals`, :func:`face_areas`, :func:`barycentric`, :func:`interpolate`,
  :func:`laplacian_apply`. ``faces`` (and a :class:`Mesh`'s faces) are concrete integer arrays
  treated as constants: topology is static and never differentiated.
* **Host** (topology-only or one-off precomputation with numpy / scipy.sparse / libigl through
  :mod:`facejax.geometry._igl`; needs concrete arrays, not jit-able): :func:`validate`, :func:`edges`,
  :func:`boundary_edges`, :func:`boundary_vertices`, :func:`boundary_loops`,
  :func:`vertex_adjacency`, :func:`k_ring`, :func:`uniform_laplacian`,
  :func:`cotangent_laplacian`, :func:`mass_matrix`, :func:`surface_index`, :func:`locate`.
  They return numpy arrays (floats in float64) or ``scipy.sparse.csr_matrix``. Build operators once
  on the rest pose and apply them in JAX with :func:`laplacian_apply`.

Laplacian sign convention (same for :func:`cotangent_laplacian` and :func:`uniform_laplacian`,
following libigl): ``L`` is symmetric negative semi-definite, ``L_ij = w_ij > 0`` for an edge (i, j),
``L_ii = -sum_j w_ij``, so ``(L X)_i = sum_j w_ij (x_j - x_i)`` and every row sums to zero.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import scipy.sparse as sp
from jax.experimental import sparse as jsparse
from jaxtyping import Array, Float, Int

from facejax import checks
from facejax.geometry import _igl
from facejax.geometry._igl import SurfaceIndex

__all__ = ["Mesh", "validate", "face_normals", "vertex_normals", "face_areas", "edges",
           "boundary_edges", "boundary_vertices", "boundary_loops", "vertex_adjacency", "k_ring",
           "uniform_laplacian", "cotangent_laplacian", "mass_matrix", "to_bcoo", "laplacian_apply",
           "barycentric", "interpolate", "SurfaceIndex", "surface_index", "Location", "locate", "check_faces", "host_mesh"]


# ----------------------------------------------------------------------------------------------
# Mesh pytree

def _check_verts_array(shape, dtype) -> None:
    if len(shape) != 2 or shape[1] != 3:
        raise ValueError(f"verts must have shape (n, 3), got {tuple(shape)}")
    if not jnp.issubdtype(dtype, jnp.floating):
        raise ValueError(f"verts must be a floating-point array, got dtype {dtype}")


def check_faces(faces, n_verts: int | None = None) -> np.ndarray:
    """Check ``faces`` is a concrete (F, 3) integer array with indices in [0, n_verts); int32 copy."""
    if isinstance(faces, Mesh):
        faces = faces.faces
    f = checks.require_concrete(faces, "faces", "topology is static")
    if f.ndim != 2 or f.shape[1] != 3:
        raise ValueError(f"faces must have shape (m, 3), got {f.shape}")
    if not np.issubdtype(f.dtype, np.integer):
        raise ValueError(f"faces must be an integer array, got dtype {f.dtype}")
    if len(f) == 0:
        raise ValueError("faces must hold at least one triangle, got an empty (0, 3) array")
    limit = np.iinfo(np.int32).max if n_verts is None else n_verts
    bad = (f < 0) | (f >= limit)
    if bad.any():
        i, k = np.argwhere(bad)[0]
        raise ValueError(f"face {i} has vertex index {f[i, k]} outside the valid range [0, {limit})")
    return f.astype(np.int32)


class _Faces:
    """Hashable read-only faces, so topology can be pytree aux data (static under jit: meshes with
    equal faces share compiled code, different faces retrace)."""
    __slots__ = ("array", "_hash")

    def __init__(self, array: np.ndarray):
        self.array = np.array(array, dtype=np.int32, order="C")   # copy: caller edits can't leak in
        self.array.setflags(write=False)
        self._hash = None

    def __hash__(self):
        if self._hash is None:
            self._hash = hash((self.array.shape, self.array.tobytes()))
        return self._hash

    def __eq__(self, other):
        return self is other or (isinstance(other, _Faces) and hash(self) == hash(other)
                                 and np.array_equal(self.array, other.array))


@jax.tree_util.register_pytree_node_class
class Mesh:
    """A triangle mesh ``verts (V, 3)`` float, ``faces (F, 3)`` int32, as a JAX pytree.

    Only ``verts`` is a leaf (traced, differentiated, vmapped); ``faces`` is static aux data, kept
    as a read-only numpy int32 array. So ``jax.grad(loss)(mesh)`` returns a Mesh holding
    d loss / d verts, and ``jax.vmap`` over a Mesh with batched verts (B, V, 3) shares one topology.
    The constructor checks shapes, dtypes and index ranges; :func:`validate` checks the values.
    ``verts`` is stored as given (numpy or jax); other array-likes go through ``np.asarray``.
    """
    __slots__ = ("verts", "_faces")

    def __init__(self, verts: Float[Array, "V 3"], faces: Int[Array, "F 3"]):
        if not isinstance(verts, (np.ndarray, jax.Array)):
            verts = np.asarray(verts)
        _check_verts_array(verts.shape, verts.dtype)
        object.__setattr__(self, "verts", verts)
        object.__setattr__(self, "_faces", _Faces(check_faces(faces, verts.shape[0])))

    def __setattr__(self, name, value):
        raise AttributeError("Mesh is immutable; use mesh.with_verts(new_verts)")

    @property
    def faces(self) -> Int[np.ndarray, "F 3"]:
        """(F, 3) int32, read-only."""
        return self._faces.array

    @property
    def n_verts(self) -> int:
        return self.verts.shape[-2]

    @property
    def n_faces(self) -> int:
        return self.faces.shape[0]

    def with_verts(self, verts: Float[Array, "V 3"]) -> Mesh:
        """Same topology, new vertex positions of the same shape."""
        if tuple(verts.shape) != tuple(self.verts.shape):
            raise ValueError(f"new verts must have shape {tuple(self.verts.shape)}, got {tuple(verts.shape)}")
        return Mesh.tree_unflatten(self._faces, (verts,))

    def tree_flatten(self):
        return (self.verts,), self._faces

    @classmethod
    def tree_unflatten(cls, aux, children):
        # No checks: JAX rebuilds pytrees with placeholder leaves (tracers, None, sentinels).
        obj = object.__new__(cls)
        object.__setattr__(obj, "verts", children[0])
        object.__setattr__(obj, "_faces", aux)
        return obj

    @classmethod
    def from_trimesh(cls, tm, dtype=np.float32) -> Mesh:
        """From a ``trimesh.Trimesh``, keeping its vertex and face order; verts cast to ``dtype``."""
        return cls(np.asarray(tm.vertices, dtype=dtype), np.asarray(tm.faces))

    def to_trimesh(self):
        """A ``trimesh.Trimesh`` (float64) built with ``process=False`` so order is kept exactly."""
        import trimesh   # deferred: trimesh is only needed for I/O and interop
        return trimesh.Trimesh(vertices=np.asarray(self.verts, dtype=np.float64),
                               faces=np.asarray(self.faces), process=False)

    def __repr__(self):
        return f"Mesh(verts={self.verts.dtype}{list(self.verts.shape)}, faces=int32{list(self.faces.shape)})"


def validate(verts: Mesh | Float[Array, "V 3"], faces: Int[Array, "F 3"] | None = None, *,
             flat_tol: float = 1e-7) -> Mesh:
    """Check a mesh and return it as a :class:`Mesh`; ``validate(mesh)`` or ``validate(verts, faces)``.

    Checks, in this order, raising ValueError that names the first offender of the first failing
    check: shapes ``(V, 3)`` / ``(F, 3)`` with ``F >= 1``, dtypes (float verts, integer faces),
    finite coordinates, face indices in ``[0, V)``, no index repeated within a face, and no
    zero-area face. A face counts as zero-area when, in float64, its height over its longest edge
    is ``<= flat_tol * longest edge`` (i.e. ``2 * area <= flat_tol * longest_edge**2``); the default
    ``1e-7`` is about float32 resolution, so it flags exact and round-off-level degeneracy (collinear
    or coincident corners) but not genuine slivers. Host-side: needs concrete arrays.
    """
    if isinstance(verts, Mesh):
        if faces is not None:
            raise ValueError("pass either a Mesh or (verts, faces), not both")
        verts, faces = verts.verts, verts.faces
    elif faces is None:
        raise ValueError("validate needs faces when verts is not a Mesh")
    if not checks.is_concrete(verts):
        raise ValueError("validate needs concrete verts, got a traced value; call it outside jit")
    v = np.asarray(verts)
    _check_verts_array(v.shape, v.dtype)
    bad = ~np.isfinite(v).all(axis=1)
    if bad.any():
        i = int(np.argmax(bad))
        raise ValueError(f"vertex {i} has non-finite coordinates {v[i].tolist()}; expected finite values")
    f = check_faces(faces, v.shape[0])
    rep = (f[:, 0] == f[:, 1]) | (f[:, 1] == f[:, 2]) | (f[:, 0] == f[:, 2])
    if rep.any():
        i = int(np.argmax(rep))
        raise ValueError(f"face {i} repeats a vertex index (vertices {', '.join(map(str, f[i]))}); "
                         "expected three distinct vertices")
    v64 = v.astype(np.float64)
    a, b, c = v64[f[:, 0]], v64[f[:, 1]], v64[f[:, 2]]
    twice_area = np.linalg.norm(np.cross(b - a, c - a), axis=1)
    longest2 = np.max(np.stack([((b - a) ** 2).sum(1), ((c - b) ** 2).sum(1), ((a - c) ** 2).sum(1)]), 0)
    flat = twice_area <= flat_tol * longest2
    if flat.any():
        i = int(np.argmax(flat))
        raise ValueError(f"face {i} has zero area (vertices {', '.join(map(str, f[i]))}): area "
                         f"{twice_area[i] / 2:.3g}, longest edge {np.sqrt(longest2[i]):.3g} "
                         f"(flat_tol={flat_tol:g})")
    return Mesh(verts, f)


# ----------------------------------------------------------------------------------------------
# Per-face / per-vertex quantities (JAX)

def face_normals(verts: Float[Array, "V 3"], faces: Int[Array, "F 3"], *, normalize: bool = True
                 ) -> Float[Array, "F 3"]:
    """Per-face normals (counter-clockwise winding is front); area-weighted when ``normalize=False``."""
    a, b, c = verts[faces[:, 0]], verts[faces[:, 1]], verts[faces[:, 2]]
    n = jnp.cross(b - a, c - a)
    if normalize:
        n = n / jnp.maximum(jnp.linalg.norm(n, axis=-1, keepdims=True), 1e-12)
    return n


def vertex_normals(verts: Float[Array, "V 3"], faces: Int[Array, "F 3"]) -> Float[Array, "V 3"]:
    """Area-weighted vertex normals, unit length (zero-area neighbourhoods give a zero vector)."""
    fn = face_normals(verts, faces, normalize=False)
    n = jnp.zeros_like(verts)
    for k in range(3):
        n = n.at[faces[:, k]].add(fn)
    return n / jnp.maximum(jnp.linalg.norm(n, axis=-1, keepdims=True), 1e-12)


def face_areas(verts: Float[Array, "V 3"], faces: Int[Array, "F 3"]) -> Float[Array, "F"]:
    """Triangle areas (F,) in squared verts units."""
    # Double-where: the norm's gradient is NaN at a zero vector, which a degenerate face would hit.
    n = face_normals(verts, faces, normalize=False)
    sq = jnp.sum(n * n, axis=-1)
    safe = jnp.where(sq > 0, sq, 1.0)
    return jnp.where(sq > 0, 0.5 * jnp.sqrt(safe), 0.0)


# ----------------------------------------------------------------------------------------------
# Topology (host)

def _edge_keys(f: np.ndarray) -> tuple[np.ndarray, int]:
    e = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]]).astype(np.int64)
    e.sort(axis=1)
    base = int(f.max()) + 1
    return e[:, 0] * base + e[:, 1], base   # one int64 key per directed-agnostic edge


def edges(faces: Int[np.ndarray, "F 3"]) -> Int[np.ndarray, "E 2"]:
    """Unique undirected edges (E, 2) int32, each row ``i < j``, rows sorted lexicographically."""
    keys, base = _edge_keys(check_faces(faces))
    u = np.unique(keys)
    return np.stack([u // base, u % base], axis=1).astype(np.int32)


def boundary_edges(faces: Int[np.ndarray, "F 3"]) -> Int[np.ndarray, "B 2"]:
    """Edges used by exactly one face (B, 2) int32, rows ``i < j`` sorted; (0, 2) for a closed mesh."""
    keys, base = _edge_keys(check_faces(faces))
    u, count = np.unique(keys, return_counts=True)
    u = u[count == 1]
    return np.stack([u // base, u % base], axis=1).astype(np.int32)


def boundary_vertices(faces: Int[np.ndarray, "F 3"]) -> Int[np.ndarray, "B"]:
    """Sorted indices (B,) int32 of vertices on a boundary edge."""
    return np.unique(boundary_edges(faces)).astype(np.int32)


def boundary_loops(faces: Int[np.ndarray, "F 3"]) -> list[Int[np.ndarray, "L"]]:
    """Ordered boundary loops (libigl ``boundary_loop_all``): a list of int32 vertex arrays,
    consecutive entries (and last -> first) joined by a boundary edge; [] if closed.

    libigl walks the boundary along the faces' orientation and silently returns wrong loops where
    that walk is ambiguous, so this raises ValueError naming the first vertex that lies on more
    than two boundary edges (boundary loops touching there, as in a "bow-tie" of two fans sharing
    one vertex) or whose two boundary edges both leave or both enter it (faces oriented against
    each other beside the boundary). Interior non-manifold edges are not checked."""
    f = check_faces(faces)
    keys, _ = _edge_keys(f)
    _, inverse, count = np.unique(keys, return_inverse=True, return_counts=True)
    directed = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])  # same order as keys
    tail, head = directed[count[inverse] == 1].T
    n = int(f.max()) + 1
    leaving, entering = np.bincount(tail, minlength=n), np.bincount(head, minlength=n)
    crowded = np.flatnonzero(leaving + entering > 2)
    if crowded.size:
        v = int(crowded[0])
        raise ValueError(f"boundary_loops needs a manifold boundary (each boundary vertex on 2 "
                         f"boundary edges), got vertex {v} on {leaving[v] + entering[v]}: "
                         "boundary loops touch there")
    flipped = np.flatnonzero(leaving != entering)
    if flipped.size:
        v = int(flipped[0])
        raise ValueError(f"boundary_loops needs consistently oriented faces along the boundary "
                         f"(one boundary edge leaving each boundary vertex, one entering), got "
                         f"vertex {v} with {leaving[v]} leaving and {entering[v]} entering")
    return _igl.boundary_loops(f)


def vertex_adjacency(faces: Int[np.ndarray, "F 3"], n_verts: int) -> sp.csr_matrix:
    """Symmetric (V, V) CSR adjacency, int32 ones for each edge, empty diagonal, sorted indices."""
    e = edges(check_faces(faces, n_verts))
    rows = np.concatenate([e[:, 0], e[:, 1]])
    cols = np.concatenate([e[:, 1], e[:, 0]])
    a = sp.csr_matrix((np.ones(len(rows), np.int32), (rows, cols)), shape=(n_verts, n_verts))
    a.sort_indices()
    return a


def k_ring(faces: Int[np.ndarray, "F 3"], n_verts: int, k: int,
           vertices: Int[np.ndarray, "Q"] | None = None) -> list[Int[np.ndarray, "N"]]:
    """Vertices within ``k`` edge hops of each query vertex (all vertices when ``vertices=None``).

    Returns a list, one sorted int32 array per query vertex, excluding the vertex itself
    (``k=0`` gives empty arrays).
    """
    if k < 0:
        raise ValueError(f"k must be >= 0, got {k}")
    adj = vertex_adjacency(faces, n_verts)
    q = np.arange(n_verts) if vertices is None else np.asarray(vertices, dtype=np.int64).reshape(-1)
    if q.size and (q.min() < 0 or q.max() >= n_verts):
        raise ValueError(f"query vertices must lie in [0, {n_verts}), got range [{q.min()}, {q.max()}]")
    reach = sp.csr_matrix((np.ones(len(q), np.int32), (np.arange(len(q)), q)), shape=(len(q), n_verts))
    for _ in range(k):   # breadth-first growth as sparse products; reset counts to 1 to avoid overflow
        reach = reach + reach @ adj
        reach.data[:] = 1
    reach.sort_indices()
    out = []
    for r, centre in enumerate(q):
        idx = reach.indices[reach.indptr[r]:reach.indptr[r + 1]]
        out.append(idx[idx != centre].astype(np.int32))
    return out


# ----------------------------------------------------------------------------------------------
# Laplacians and mass matrix (host)

def uniform_laplacian(faces: Int[np.ndarray, "F 3"], n_verts: int) -> sp.csr_matrix:
    """Graph Laplacian (V, V) float64: ``A - diag(degree)`` (negative semi-definite, rows sum to 0)."""
    a = vertex_adjacency(faces, n_verts).astype(np.float64)
    return sp.csr_matrix(a - sp.diags(np.asarray(a.sum(axis=1)).ravel()))


def host_mesh(verts, faces) -> tuple[np.ndarray, np.ndarray]:
    """Checked host copies for host-side (numpy / libigl) work: float64 verts (V, 3), faces (F, 3)."""
    if not checks.is_concrete(verts):
        raise ValueError("host-side mesh functions need concrete verts, got a traced value")
    v = np.asarray(verts)
    _check_verts_array(v.shape, v.dtype)
    return v.astype(np.float64), check_faces(faces, v.shape[0])


def cotangent_laplacian(verts: Float[np.ndarray, "V 3"], faces: Int[np.ndarray, "F 3"]) -> sp.csr_matrix:
    """Cotangent Laplacian (V, V) float64 CSR from libigl ``cotmatrix``.

    ``L_ij = ½(cot α_ij + cot β_ij)`` for an edge with opposite angles α, β (one angle on a boundary
    edge), ``L_ii = -Σ_j L_ij``: negative semi-definite, rows sum to zero. Not area-normalised
    (combine with :func:`mass_matrix` for ``M⁻¹L``) and not clamped (obtuse angles give negative
    weights). Raises if the result is not finite (run :func:`validate` to find degenerate faces).
    """
    v, f = host_mesh(verts, faces)
    lap = _igl.cotmatrix(v, f)
    if not np.isfinite(lap.data).all():
        raise ValueError("cotangent Laplacian has non-finite entries; the mesh has degenerate "
                         "faces (see facejax.geometry.mesh.validate)")
    return lap


def mass_matrix(verts: Float[np.ndarray, "V 3"], faces: Int[np.ndarray, "F 3"], kind: str = "voronoi"
                ) -> sp.csr_matrix:
    """Mass matrix (V, V) float64 CSR from libigl ``massmatrix``; its entries sum to the surface area.

    ``kind``: ``"voronoi"`` (diagonal, mixed Voronoi areas of Meyer et al. 2003, libigl's default
    for triangles), ``"barycentric"`` (diagonal, a third of each incident face's area) or ``"full"``
    (the non-diagonal linear-FEM mass matrix).
    """
    v, f = host_mesh(verts, faces)
    return _igl.massmatrix(v, f, kind)


def to_bcoo(mat: sp.spmatrix, dtype=jnp.float32) -> jsparse.BCOO:
    """A scipy sparse (n, m) matrix as a ``jax.experimental.sparse.BCOO`` of ``dtype`` (a pytree, so
    it can be passed into jitted functions instead of being closed over)."""
    return jsparse.BCOO.from_scipy_sparse(sp.coo_matrix(mat).astype(np.dtype(dtype)))


def laplacian_apply(mat: sp.spmatrix | jsparse.BCOO, x: Float[Array, "V ..."]) -> Float[Array, "V ..."]:
    """``mat @ x`` in JAX for a sparse (V, V) operator and per-vertex values ``x`` (V,) or (V, d).

    ``mat`` is a BCOO (from :func:`to_bcoo`) or a scipy matrix, which is converted to ``x.dtype`` on
    the host each call (or once per trace under jit). Linear, so differentiable in ``x``.
    """
    if not isinstance(mat, jsparse.BCOO):
        if not sp.issparse(mat):
            raise ValueError(f"mat must be a scipy sparse matrix or a BCOO, got {type(mat).__name__}")
        mat = to_bcoo(mat, jnp.result_type(x))
    if mat.ndim != 2 or mat.shape[1] != x.shape[0]:
        raise ValueError(f"mat of shape {tuple(mat.shape)} cannot apply to x of shape {tuple(x.shape)}")
    return mat @ x


# ----------------------------------------------------------------------------------------------
# Points on the surface

def _check_face_ids(face_ids, n_faces: int, n_points: int) -> None:
    if face_ids.ndim != 1 or face_ids.shape[0] != n_points:
        raise ValueError(f"face_ids must have shape ({n_points},), got {tuple(face_ids.shape)}")
    if not jnp.issubdtype(face_ids.dtype, jnp.integer):
        raise ValueError(f"face_ids must be integers, got dtype {face_ids.dtype}")
    fid = checks.concrete(face_ids)
    if fid is not None and fid.size and (fid.min() < 0 or fid.max() >= n_faces):
        raise ValueError(f"face_ids must lie in [0, {n_faces}), got range [{fid.min()}, {fid.max()}]")


def barycentric(points: Float[Array, "K 3"], mesh: Mesh, face_ids: Int[Array, "K"]) -> Float[Array, "K 3"]:
    """Barycentric coordinates (K, 3) of ``points`` w.r.t. the triangles ``face_ids`` (JAX).

    A point off the triangle's plane gets the coordinates of its orthogonal projection onto the plane;
    coordinates sum to 1 and may be negative outside the triangle. Exactly degenerate triangles give
    (⅓, ⅓, ⅓) rather than NaN.
    """
    points, face_ids = jnp.asarray(points), jnp.asarray(face_ids)
    if points.ndim != 2 or points.shape[1] != 3:
        raise ValueError(f"points must have shape (k, 3), got {tuple(points.shape)}")
    _check_face_ids(face_ids, mesh.n_faces, points.shape[0])
    tri = jnp.asarray(mesh.verts)[jnp.asarray(mesh.faces)[face_ids]]          # (K, 3, 3)
    e0, e1, d = tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0], points - tri[:, 0]
    d00, d01, d11 = (e0 * e0).sum(-1), (e0 * e1).sum(-1), (e1 * e1).sum(-1)
    d20, d21 = (d * e0).sum(-1), (d * e1).sum(-1)
    den = d00 * d11 - d01 * d01                      # Gram determinant = (2 area)^2
    ok = den > 0
    den = jnp.where(ok, den, 1.0)                    # double-where keeps gradients finite
    b1 = jnp.where(ok, (d11 * d20 - d01 * d21) / den, 1.0 / 3.0)
    b2 = jnp.where(ok, (d00 * d21 - d01 * d20) / den, 1.0 / 3.0)
    return jnp.stack([1.0 - b1 - b2, b1, b2], axis=-1)


def interpolate(values: Float[Array, "V ..."], faces: Int[Array, "F 3"], face_ids: Int[Array, "K"],
                bary: Float[Array, "K 3"]) -> Float[Array, "K ..."]:
    """Per-vertex ``values`` (V,) or (V, d) evaluated at surface points given by face ids and
    barycentrics: ``Σ_c bary[k, c] * values[faces[face_ids[k], c]]`` (JAX)."""
    values, face_ids, bary = jnp.asarray(values), jnp.asarray(face_ids), jnp.asarray(bary)
    f = check_faces(faces, values.shape[0])
    if bary.ndim != 2 or bary.shape[1] != 3:
        raise ValueError(f"bary must have shape (k, 3), got {tuple(bary.shape)}")
    _check_face_ids(face_ids, f.shape[0], bary.shape[0])
    corners = values[jnp.asarray(f)[face_ids]]                                  # (K, 3, ...)
    return jnp.einsum("kc,kc...->k...", bary.astype(corners.dtype), corners)


class Location(NamedTuple):
    """Closest-point query result (float64 numpy): ``face_ids (K,)`` int32, ``bary (K, 3)``,
    ``points (K, 3)`` closest surface points, ``distance (K,)`` query-to-surface distance."""
    face_ids: np.ndarray
    bary: np.ndarray
    points: np.ndarray
    distance: np.ndarray


def surface_index(mesh: Mesh) -> SurfaceIndex:
    """Build the AABB tree of ``mesh`` once, to reuse across many :func:`locate` calls (ICP loops)."""
    v, f = host_mesh(mesh.verts, mesh.faces)
    return SurfaceIndex.build(v, f)


def locate(points: Float[np.ndarray, "K 3"], target: Mesh | SurfaceIndex) -> Location:
    """Closest point on the surface ``target`` (a Mesh, or a prebuilt :func:`surface_index`) for each
    of ``points`` (K, 3), via libigl's AABB tree (exact point-to-triangle distance). Host-side.
    The target should pass :func:`validate` (degenerate faces make barycentrics undefined)."""
    p = np.asarray(points, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 3:
        raise ValueError(f"points must have shape (k, 3), got {p.shape}")
    if not np.isfinite(p).all():
        raise ValueError(f"point {int(np.argmax(~np.isfinite(p).all(1)))} has non-finite coordinates")
    index = target if isinstance(target, SurfaceIndex) else surface_index(target)
    if len(p) == 0:
        return Location(np.zeros(0, np.int32), np.zeros((0, 3)), np.zeros((0, 3)), np.zeros(0))
    sqd, fid, closest, bary = _igl.closest_points(index, p)
    if not np.isfinite(bary).all():
        raise ValueError("closest point fell on a degenerate face; validate the target mesh")
    return Location(fid, bary, closest, np.sqrt(np.maximum(sqd, 0.0)))
