"""Ray-mesh queries: the first triangle each of many rays hits (host-side, numpy / libigl).

:func:`cast_rays` finds the first face along every ray with libigl's AABB tree (through
:mod:`facejax.geometry._igl`; the tree of a :func:`facejax.geometry.mesh.surface_index` is reused
across calls) and then recomputes the distance and barycentrics in float64 on that face with
Möller-Trumbore, because libigl keeps them in float32. Faces are two-sided (a ray hits a face from
behind as well as from the front); a ray through an edge or a corner hits one of the faces there; a
ray in a face's plane does not hit it. Units: the mesh's (millimetres).

Measured on 80k rays (16 skins of 5k vertices) against a 7.6k-face skull, 2 shared cores: this
function 0.13-0.16 s (tree included); trimesh's ``RayMeshIntersector`` (rtree) about 60 s; libigl's
per-ray ``ray_mesh_intersect`` (no tree) about 18 s; Mitsuba's ``llvm_ad_rgb`` ray tracer 0.04 s, but
in float32, and it lets rays through some edges and corners (within ~1e-7 of them) that this finds.
"""

from __future__ import annotations

import numbers
from typing import NamedTuple

import numpy as np
from jaxtyping import Bool, Float, Int

from facejax.geometry import _igl
from facejax.geometry import mesh as _mesh
from facejax.geometry._igl import SurfaceIndex

__all__ = ["RayHits", "cast_rays"]


class RayHits(NamedTuple):
    """First hits of ``R`` rays (numpy): ``hit (R,)`` bool; ``distance (R,)`` float64 mm along the unit
    ray direction (inf where missed); ``face_ids (R,)`` int32 (-1 where missed); ``bary (R, 3)`` float64
    weights of the face's three corners at the hit point (rows sum to 1; zeros where missed)."""
    hit: Bool[np.ndarray, "R"]
    distance: Float[np.ndarray, "R"]
    face_ids: Int[np.ndarray, "R"]
    bary: Float[np.ndarray, "R 3"]


def _check_rays(origins, directions) -> tuple[np.ndarray, np.ndarray]:
    o, d = np.asarray(origins), np.asarray(directions)
    for name, a in (("origins", o), ("directions", d)):
        if a.ndim != 2 or a.shape[1] != 3:
            raise ValueError(f"{name} must have shape (R, 3), got {a.shape}")
        if not np.issubdtype(a.dtype, np.number) or np.issubdtype(a.dtype, np.complexfloating):
            raise ValueError(f"{name} must be real numbers, got dtype {a.dtype}")
    if o.shape != d.shape:
        raise ValueError(f"origins and directions must hold the same number of rays, got {o.shape} and {d.shape}")
    o, d = o.astype(np.float64), d.astype(np.float64)
    for name, a in (("origins", o), ("directions", d)):
        bad = ~np.isfinite(a).all(1)
        if bad.any():
            raise ValueError(f"{name} must be finite, ray {int(np.argmax(bad))} is {a[np.argmax(bad)].tolist()}")
    length = np.linalg.norm(d, axis=1)
    if (length == 0).any():
        raise ValueError(f"directions must be non-zero, ray {int(np.argmax(length == 0))} has a zero direction")
    return o, d / length[:, None]


def cast_rays(origins: Float[np.ndarray, "R 3"], directions: Float[np.ndarray, "R 3"],
              target: _mesh.Mesh | SurfaceIndex, *, max_distance: float = np.inf) -> RayHits:
    """The first face of ``target`` (a Mesh, or a prebuilt :func:`~facejax.geometry.mesh.surface_index`)
    hit by each ray ``origins (R, 3) + s directions (R, 3)``, ``0 < s < max_distance`` mm along the
    normalised direction (the origin itself does not count, so a ray leaving a surface does not hit
    it at distance 0). ``directions`` need not be unit length but must be non-zero. Host-side.

    Returns :class:`RayHits`; the hit point is ``origins + distance * directions / |directions|``,
    which equals the ``bary``-weighted corners of ``face_ids`` to round-off."""
    o, d = _check_rays(origins, directions)
    if not isinstance(max_distance, numbers.Real) or isinstance(max_distance, bool) or not max_distance > 0:
        raise ValueError(f"max_distance must be a number > 0 (inf for no limit), got {max_distance!r}")
    if isinstance(target, SurfaceIndex):
        index = target
    elif isinstance(target, _mesh.Mesh):
        index = _mesh.surface_index(target)
    else:
        raise ValueError(f"target must be a Mesh or a SurfaceIndex, got {type(target).__name__}")
    R = len(o)
    hit, dist = np.zeros(R, bool), np.full(R, np.inf)
    fid, bary = np.full(R, -1, np.int32), np.zeros((R, 3))
    if R == 0:
        return RayHits(hit, dist, fid, bary)
    found = _igl.first_ray_hits(index, o, d, max_distance)
    k = np.flatnonzero(found >= 0)
    f = found[k]
    a, b, c = (index.verts[index.faces[f, j]] for j in range(3))
    # Möller-Trumbore in float64 on the face libigl found: s = t, (u, v) the weights of corners 1, 2.
    e1, e2, w = b - a, c - a, o[k] - a
    p = np.cross(d[k], e2)
    det = np.einsum("ij,ij->i", e1, p)
    ok = det != 0                        # a zero-area face (or one edge-on) cannot hold a hit
    inv = 1.0 / np.where(ok, det, 1.0)
    q = np.cross(w, e1)
    u, v = np.einsum("ij,ij->i", w, p) * inv, np.einsum("ij,ij->i", d[k], q) * inv
    s = np.einsum("ij,ij->i", e2, q) * inv
    # libigl compared in float32: re-apply the distance limits in float64 so they are exact.
    ok &= (s > 0) & (s < max_distance)
    k, f, u, v, s = k[ok], f[ok], u[ok], v[ok], s[ok]
    # At an edge or corner float64 may put the point a round-off outside the face libigl chose.
    lam = np.clip(np.stack([1.0 - u - v, u, v], axis=1), 0.0, None)
    hit[k], dist[k], fid[k] = True, s, f
    bary[k] = lam / lam.sum(1, keepdims=True)
    return RayHits(hit, dist, fid, bary)
