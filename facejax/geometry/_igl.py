"""Thin adapter over libigl (the only module that imports ``igl``).

Everything here is host-side: inputs are converted to the dtypes libigl's bindings expect
(``float64`` vertices, ``int64`` faces, C-contiguous), results come back as numpy arrays or
``scipy.sparse.csr_matrix``. Callers (``facejax.geometry.mesh``) validate shapes first.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import igl
import numpy as np
import scipy.sparse as sp
from jaxtyping import Float, Int

__all__ = ["cotmatrix", "massmatrix", "boundary_loops", "SurfaceIndex", "closest_points", "first_ray_hits",
           "subdivide", "decimate", "qslim"]

_MASS_TYPES = {
    "voronoi": igl.MASSMATRIX_TYPE_VORONOI,
    "barycentric": igl.MASSMATRIX_TYPE_BARYCENTRIC,
    "full": igl.MASSMATRIX_TYPE_FULL,
}


def _v64(verts) -> np.ndarray:
    return np.ascontiguousarray(np.asarray(verts, dtype=np.float64))


def _f64(faces) -> np.ndarray:
    return np.ascontiguousarray(np.asarray(faces, dtype=np.int64))


def cotmatrix(verts: Float[np.ndarray, "V 3"], faces: Int[np.ndarray, "F 3"]) -> sp.csr_matrix:
    """libigl cotangent matrix (V, V): off-diagonal ½(cot α + cot β), negative semi-definite."""
    return sp.csr_matrix(igl.cotmatrix(_v64(verts), _f64(faces)))


def massmatrix(verts: Float[np.ndarray, "V 3"], faces: Int[np.ndarray, "F 3"], kind: str = "voronoi"
               ) -> sp.csr_matrix:
    """libigl mass matrix (V, V) of ``kind`` in ``{"voronoi", "barycentric", "full"}``."""
    if kind not in _MASS_TYPES:
        raise ValueError(f"mass matrix kind must be one of {sorted(_MASS_TYPES)}, got {kind!r}")
    return sp.csr_matrix(igl.massmatrix(_v64(verts), _f64(faces), _MASS_TYPES[kind]))


def boundary_loops(faces: Int[np.ndarray, "F 3"]) -> list[np.ndarray]:
    """All ordered boundary loops of a manifold mesh, each an int32 vertex array; [] if closed."""
    return [np.asarray(loop, dtype=np.int32) for loop in igl.boundary_loop_all(_f64(faces))]


@dataclass(frozen=True, eq=False)
class SurfaceIndex:
    """An AABB tree over a triangle mesh, built once and reused for many closest-point queries
    (building dominates the cost: ~0.13 s for 190k faces vs ~3 ms to query 5k points)."""
    verts: np.ndarray            # (V, 3) float64, the exact arrays the tree was built on
    faces: np.ndarray            # (F, 3) int64
    tree: igl.AABB = field(repr=False)

    @classmethod
    def build(cls, verts: Float[np.ndarray, "V 3"], faces: Int[np.ndarray, "F 3"]) -> "SurfaceIndex":
        v, f = _v64(verts), _f64(faces)
        tree = igl.AABB()
        tree.init(v, f)
        return cls(v, f, tree)


def closest_points(index: SurfaceIndex, points: Float[np.ndarray, "K 3"]
                   ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Closest surface point of each query point.

    Returns ``(squared_distance (K,), face_id (K,) int32, closest (K, 3), bary (K, 3))`` in float64.
    Barycentrics are of the closest point, which lies on the triangle, so round-off negatives are
    clipped and each row renormalised to sum to 1.
    """
    p = _v64(points)
    sqd, fid, closest = index.tree.squared_distance(index.verts, index.faces, p)
    tri = index.faces[fid]
    bary = igl.barycentric_coordinates(closest, index.verts[tri[:, 0]], index.verts[tri[:, 1]],
                                       index.verts[tri[:, 2]])
    bary = np.clip(bary, 0.0, None)
    bary = bary / bary.sum(axis=1, keepdims=True)
    return sqd, fid.astype(np.int32), closest, bary


def first_ray_hits(index: SurfaceIndex, origins: Float[np.ndarray, "R 3"], directions: Float[np.ndarray, "R 3"],
                   max_t: float) -> Int[np.ndarray, "R"]:
    """The first face hit by each ray ``origins + t directions`` with ``0 < t < max_t`` (libigl's AABB
    ``intersect_ray_first``; faces are two-sided, edges and corners count), -1 where none is.

    Only the face index is returned: libigl stores ``t`` and the barycentrics in float32 (and leaves
    them uninitialised on a miss), so callers recompute them in float64 on the face found."""
    fid, _, _ = index.tree.intersect_ray_first(index.verts, index.faces, _v64(origins), _v64(directions),
                                               min_t=float(max_t))
    return np.asarray(fid, np.int64)


def subdivide(verts: Float[np.ndarray, "V 3"], faces: Int[np.ndarray, "F 3"], scheme: str
              ) -> tuple[np.ndarray, np.ndarray]:
    """One step of libigl's ``upsample`` (``scheme="midpoint"``) or ``loop`` subdivision."""
    fn = {"midpoint": igl.upsample, "loop": igl.loop}[scheme]
    v, f = fn(_v64(verts), np.ascontiguousarray(np.asarray(faces, np.int64)), 1)
    return np.asarray(v, np.float64), np.asarray(f, np.int32)


def decimate(verts: Float[np.ndarray, "V 3"], faces: Int[np.ndarray, "F 3"], target_faces: int
             ) -> tuple[np.ndarray, np.ndarray]:
    """libigl ``decimate`` (shortest edge first, collapsed to its midpoint) to ``target_faces``."""
    out = igl.decimate(np.asfortranarray(_v64(verts)), np.asfortranarray(np.asarray(faces, np.int32)),
                       int(target_faces))
    return np.asarray(out[0], np.float64), np.asarray(out[1], np.int64)


def qslim(verts: Float[np.ndarray, "V 3"], faces: Int[np.ndarray, "F 3"], target_faces: int
          ) -> tuple[np.ndarray, np.ndarray]:
    """libigl ``qslim`` (quadric error edge collapse) to ``target_faces``: (coarse faces, birth vertex
    index of each coarse vertex)."""
    _, g, _, birth = igl.qslim(_v64(verts), np.ascontiguousarray(np.asarray(faces, np.int32)), int(target_faces))
    return np.asarray(g, np.int32), np.asarray(birth, np.int32)
