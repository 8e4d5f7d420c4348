"""Occluding contours: where the jaw line's landmarks appear in an image (host-side numpy).

Manual iBUG-68 annotators do not mark fixed skin points on the jaw line (points 0-16): they mark the
visible outline of the jaw and cheek, i.e. the *occluding contour* of the face as seen from the camera,
where the view ray grazes the surface. :func:`jaw_contour` moves exact 3-D jaw landmarks (surface points)
onto that contour, so that projecting the result gives annotator-style 2-D labels. It knows nothing
about face models: it takes a mesh, 3-D points and a camera centre.

Construction (for each landmark ``i``; ``c`` the camera centre):

1. **Foot point.** ``p0``: the closest point of the mesh to the landmark
   (:func:`~facejax.geometry.mesh.locate`), ``n0`` the barycentric interpolation of the area-weighted vertex
   normals (:func:`~facejax.geometry.mesh.vertex_normals`) there.
2. **Across-jaw direction.** ``t``: the jaw curve's tangent, the central difference of the neighbouring
   landmarks (second-order one-sided differences at points 0 and 16), made orthogonal to ``n0``;
   ``a = n0 x t``, the direction in the tangent plane perpendicular to the jaw curve.
3. **Section plane.** The plane through ``p0`` spanned by the view ray ``r = p0 - c`` and ``a`` (normal
   ``r x a``). It contains the camera centre, so every point of it projects onto one image line: the line
   through the landmark's pixel in the direction in which ``a`` projects. Moving within this plane is
   "sliding the landmark across the jaw line in the image". When ``a`` is (nearly) parallel to ``r`` the
   landmark is itself on the contour; the plane normal is then ``t`` made orthogonal to ``r``.
4. **Section polyline.** The plane cuts the mesh in a polyline (vertices on the plane count as on its
   positive side, so each cut triangle has exactly two cut edges); it is walked from ``p0`` both ways,
   triangle to neighbouring triangle through the cut edges, until ``reach_mm`` of arc length, a mesh
   boundary, a non-manifold edge or a return to the start triangle.
5. **Contour test.** Along the polyline ``h(p) = n(p) . (p - c)``, with ``n`` the linearly interpolated
   vertex normal (the smooth-contour definition of Hertzmann and Zorin 2000: within a triangle ``n`` and
   ``p`` are linear along a segment, so ``h`` is an exact quadratic there). ``h < 0`` is front-facing.
   The contour point is the first sign change of ``h`` along the walk, solved exactly on its segment; for a
   front-facing landmark it is where the surface turns away from the camera, for a back-facing one
   (the far cheek of a turned head) where it turns back into view. Of the two walks the one with the
   shorter arc wins. Because the plane contains the ray through the point, ``h = 0`` there means the ray
   is tangent to the section curve: the point is on the image outline.
6. **Turn-back stop.** Along the walk the normal must keep turning towards grazing: once its angle to the
   view ray is more than ``turn_back_deg`` farther from 90 degrees than the closest it has come so far,
   the walk stops. A walk across a convex jaw or cheek turns monotonically; one that first crosses a
   crease (in front of an ear, beside the nose) or bulges towards the camera would otherwise find an ear's
   or a lip's outline instead of the jaw's.
7. **Keep.** Without a root within ``reach_mm`` on either walk (e.g. the chin seen frontally, with no
   contour close below it) the landmark itself is kept.
8. **Occlusion.** A contour point may still be hidden behind another part of the face (the far cheek
   behind the nose at a large yaw): :attr:`JawContour.occluded` flags points with a surface on the ray
   from the camera more than ``occlusion_tol_mm`` before them (:func:`~facejax.geometry.raycast.cast_rays`).

The smooth contour differs from the polygonal mesh's silhouette (made of mesh edges) by a fraction of an
edge along the view ray and by about ``edge^2 / (8 R)`` across it (``R`` the curvature radius), far below
a pixel for face meshes of a few thousand vertices.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
from jaxtyping import Bool, Float

from facejax.geometry import mesh as _mesh
from facejax.geometry import raycast as _raycast

__all__ = ["JawContour", "jaw_contour", "N_JAW"]

N_JAW = 17                 # iBUG-68 points 0-16
_ON_CONTOUR = 1e-9         # |cos(angle between n and the ray)| below this: the landmark is on the contour
_PARALLEL = 1e-6           # |r x a| below this: the section plane falls back to the curve tangent


class JawContour(NamedTuple):
    """Result of :func:`jaw_contour` (numpy float64 / bool), one row per landmark.

    ``points (17, 3)`` mm: the contour points (the input landmark where kept); ``moved (17,)``: True
    where a contour point within ``reach_mm`` replaced the landmark; ``arc_mm (17,)``: the arc length
    walked along the section polyline (0 where kept); ``direction (17,)``: +1 where it moved along
    ``a = n0 x t``, -1 against it, 0 where kept; ``facing (17,)``: True where the landmark itself is
    front-facing (``n0 . (p0 - c) < 0``); ``occluded (17,)``: True where another part of the mesh lies on
    the ray from the camera to ``points`` more than ``occlusion_tol_mm`` before it."""
    points: Float[np.ndarray, "17 3"]
    moved: Bool[np.ndarray, "17"]
    arc_mm: Float[np.ndarray, "17"]
    direction: np.ndarray
    facing: Bool[np.ndarray, "17"]
    occluded: Bool[np.ndarray, "17"]


def _unit(x: np.ndarray) -> np.ndarray:
    n = np.linalg.norm(x)
    return x / n if n > 0 else x


def _curve_tangents(lm: np.ndarray) -> np.ndarray:
    t = np.empty_like(lm)
    t[1:-1] = lm[2:] - lm[:-2]
    if len(lm) >= 3:                       # second-order one-sided differences at the two ends
        t[0], t[-1] = 4 * lm[1] - 3 * lm[0] - lm[2], 3 * lm[-1] - 4 * lm[-2] + lm[-3]
    else:
        t[0] = t[-1] = lm[1] - lm[0]
    return t


class _EdgeFaces:
    """Undirected edge -> the (at most two) faces using it, for walking across cut edges."""

    def __init__(self, faces: np.ndarray):
        self.base = int(faces.max()) + 1
        e = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]]).astype(np.int64)
        e.sort(axis=1)
        keys = e[:, 0] * self.base + e[:, 1]
        owner = np.tile(np.arange(len(faces)), 3)
        order = np.argsort(keys, kind="stable")
        self.keys, self.owner = keys[order], owner[order]

    def key(self, i, j) -> int:
        i, j = int(i), int(j)                      # python ints: int32 vertex ids would overflow the key
        i, j = (i, j) if i < j else (j, i)
        return i * self.base + j

    def faces_of(self, key: int) -> np.ndarray:
        lo, hi = np.searchsorted(self.keys, key, "left"), np.searchsorted(self.keys, key, "right")
        return self.owner[lo:hi]


def _first_root(A: float, B: float, C: float) -> float | None:
    """Smallest root in [0, 1] of ``A + B t + C t^2``; None if none is found there."""
    roots = np.roots([C, B, A]) if (C or B) else np.zeros(0)
    roots = roots.real[(np.abs(roots.imag) < 1e-12) & (roots.real >= -1e-9) & (roots.real <= 1 + 1e-9)]
    return float(np.clip(roots.min(), 0.0, 1.0)) if roots.size else None


def _off_grazing_deg(n: np.ndarray, p: np.ndarray, c: np.ndarray) -> float:
    """|angle(n, p - c) - 90| in degrees: 0 on the contour, 90 facing the camera (or straight away)."""
    cos = float(n @ (p - c)) / max(float(np.linalg.norm(n) * np.linalg.norm(p - c)), 1e-300)
    return abs(np.degrees(np.arccos(np.clip(cos, -1.0, 1.0))) - 90.0)


def _walk(verts, faces, vn, edge_faces, side, s, f0, start, n_start, entry_key, c, reach, turn_back):
    """Walk the section polyline from ``start`` in face ``f0``, leaving it through its cut edge other than
    ``entry_key``: ``(point, arc)`` of the first root of h, or None (reach, turn-back, boundary, loop)."""
    p_prev, n_prev = start, n_start
    h_prev = float(n_prev @ (p_prev - c))
    least = _off_grazing_deg(n_prev, p_prev, c)
    face, arc, key_in = f0, 0.0, entry_key
    for _ in range(len(faces)):
        tri = faces[face]
        exit_edge = next(((int(tri[k]), int(tri[(k + 1) % 3])) for k in range(3)
                          if side[tri[k]] != side[tri[(k + 1) % 3]]
                          and edge_faces.key(tri[k], tri[(k + 1) % 3]) != key_in), None)
        if exit_edge is None:
            return None
        i, j = exit_edge
        w = s[i] / (s[i] - s[j])
        q = (1 - w) * verts[i] + w * verts[j]
        nq = (1 - w) * vn[i] + w * vn[j]
        hq = float(nq @ (q - c))
        seg = float(np.linalg.norm(q - p_prev))
        if (h_prev < 0) != (hq < 0):                 # the root: h is quadratic along the segment
            dp, dn = q - p_prev, nq - n_prev
            t = _first_root(h_prev, float(n_prev @ dp + dn @ (p_prev - c)), float(dn @ dp))
            if t is None:
                t = h_prev / (h_prev - hq)
            return (p_prev + t * dp, arc + t * seg) if arc + t * seg <= reach else None
        arc += seg
        off = _off_grazing_deg(nq, q, c)
        if arc > reach or off > least + turn_back:   # out of reach, or turning back towards the camera
            return None
        least = min(least, off)
        key_in = edge_faces.key(i, j)
        nb = edge_faces.faces_of(key_in)
        if len(nb) != 2:                             # boundary or non-manifold edge: stop
            return None
        face = int(nb[0] if nb[1] == face else nb[1])
        if face == f0:
            return None
        p_prev, n_prev, h_prev = q, nq, hq
    return None


def jaw_contour(verts: Float[np.ndarray, "V 3"], faces, landmarks: Float[np.ndarray, "17 3"],
                camera_centre: Float[np.ndarray, "3"], *, reach_mm: float = 30.0,
                turn_back_deg: float = 10.0, occlusion_tol_mm: float = 5.0) -> JawContour:
    """Move 3-D jaw landmarks ``(17, 3)`` (in order along the jaw, iBUG-68 points 0-16; any number >= 2
    works) onto the mesh's occluding contour seen from ``camera_centre (3,)`` (world mm), as described in
    the module docstring: within the plane through each landmark spanned by its view ray and the
    across-jaw direction, to the nearest point along the surface within ``reach_mm`` where the
    interpolated normal is perpendicular to the view ray and that the walk reaches without turning back
    towards the camera by more than ``turn_back_deg``; else the landmark itself is kept. Returns
    :class:`JawContour` (3-D points: project them with the caller's camera).

    ``verts (V, 3)`` and ``faces (F, 3)`` (counter-clockwise seen from outside, so normals point out) form
    the surface; it need not be closed. ``occlusion_tol_mm`` sets :attr:`JawContour.occluded`'s test
    (a grazing ray may touch the surface just before its contour point)."""
    v, f = _mesh.host_mesh(verts, faces)
    lm = np.asarray(landmarks, np.float64)
    if lm.ndim != 2 or lm.shape[1] != 3 or len(lm) < 2:
        raise ValueError(f"landmarks must have shape (n, 3) with n >= 2, got {lm.shape}")
    c = np.asarray(camera_centre, np.float64)
    if c.shape != (3,) or not np.isfinite(c).all():
        raise ValueError(f"camera_centre must be a finite (3,) point, got {camera_centre!r}")
    if not np.isfinite(lm).all():
        raise ValueError("landmarks must be finite")
    if not (np.isfinite(reach_mm) and reach_mm >= 0):
        raise ValueError(f"reach_mm must be >= 0, got {reach_mm}")
    if not turn_back_deg >= 0:
        raise ValueError(f"turn_back_deg must be >= 0 (inf: never stop), got {turn_back_deg}")
    vn = np.asarray(_mesh.vertex_normals(v.astype(np.float32), f), np.float64)
    mesh = _mesh.Mesh(v, f)
    index = _mesh.surface_index(mesh)
    loc = _mesh.locate(lm, index)
    edge_faces = _EdgeFaces(f)
    tang = _curve_tangents(lm)
    n = len(lm)
    points, moved = lm.copy(), np.zeros(n, bool)
    arc_mm, direction, facing = np.zeros(n), np.zeros(n, np.int8), np.zeros(n, bool)
    for k in range(n):
        f0, p0 = int(loc.face_ids[k]), loc.points[k]
        n0 = _unit(loc.bary[k] @ vn[f[f0]])
        r = p0 - c
        h0 = float(n0 @ _unit(r))
        facing[k] = h0 < 0
        if abs(h0) < _ON_CONTOUR:
            continue
        t = _unit(tang[k] - (tang[k] @ n0) * n0)
        a = np.cross(n0, t)
        m = np.cross(_unit(r), a)
        if np.linalg.norm(m) < _PARALLEL:
            m = tang[k] - (tang[k] @ _unit(r)) * _unit(r)
        m = _unit(m)
        s = (v - p0) @ m
        best = None
        for side in (s >= 0, s > 0):                  # a second tie rule when p0 sits on a vertex
            tri = f[f0]
            cut = [(int(tri[e]), int(tri[(e + 1) % 3])) for e in range(3)
                   if side[tri[e]] != side[tri[(e + 1) % 3]]]
            if len(cut) == 2:
                break
        else:
            continue
        for oi, oj in (cut[1], cut[0]):
            # leave f0 through one cut edge, as if it had been entered through the other one (oi, oj)
            w = s[oi] / (s[oi] - s[oj])
            q = (1 - w) * v[oi] + w * v[oj]
            sign = 1 if (p0 - q) @ a > 0 else -1       # the walk heads away from q: along +a or -a
            found = _walk(v, f, vn, edge_faces, side, s, f0, p0, n0, edge_faces.key(oi, oj), c, reach_mm,
                          turn_back_deg)
            if found is not None and (best is None or found[1] < best[1]):
                best = (found[0], found[1], sign)
        if best is not None:
            points[k], arc_mm[k], direction[k], moved[k] = best[0], best[1], best[2], True
    dirs = points - c
    dist = np.linalg.norm(dirs, axis=1)
    hits = _raycast.cast_rays(np.broadcast_to(c, points.shape), dirs, index,
                              max_distance=float(dist.max()) + 1.0)
    occluded = hits.hit & (hits.distance < dist - occlusion_tol_mm)
    return JawContour(points, moved, arc_mm, direction, facing, occluded)
