"""Landmark layouts on the ICT-FaceKit head as surface points: a triangle of ``kit.faces`` and barycentric
weights, so each landmark exists, at the same place on the skin, on every identity and expression.

    from facejax.data.ict import facekit, landmarks
    kit = facekit.load()
    lm = landmarks.studio89(kit)                          # SurfacePoints(face_ids (89,), bary (89, 3))
    xyz = landmarks.xyz_of(kit, *lm, verts=kit.neutral + kit.expression[0])   # (89, 3) mm
    uv = landmarks.uv_of(kit, *lm)                        # (89, 2) in the face texture (u in [0, 1])

Two layouts, in SynthFaceDB's order and with its region groups (:data:`GROUPS`, the same arrays as
:func:`facejax.data.synthfaces.landmarks.regions`):

``"ibug68"`` (:func:`ibug68`)
    The upstream ``vertex_indices.json`` landmark vertices, each as a corner of a face-part triangle
    (barycentric one-hot).

``"studio89"`` (:func:`studio89`)
    Built on the neutral from the upstream landmarks and the mesh's own features. Wherever SynthFaceDB
    places a point at some position between two landmarks of its iBUG layout, the same relative position
    (in x, or in y for the nose bridge) is used here between the ICT's landmarks, read from SynthFaceDB's
    coordinates. Per group:

    - *jaw* (11): evenly by arc length along a spline through iBUG jaw 0-16, each half (0-8, 8-16) on its
      own, so the ends and the middle are the upstream vertices 0, 8, 16.
    - *brow* (7 per eye, outer to inner): along a spline through iBUG 17-21 / 26-22, from end to end.
    - *upper lid* (7, inner corner to outer) and *lower lid* (5, inner to outer): along the visible lid
      margin, the edge loop of the face mesh that carries the upstream lid landmarks (37, 38, 40, 41 and
      43, 44, 46, 47; two rings out from the eye opening), split at the eye corners 39 / 36 (42 / 45).
      The boundary loop of the eye opening itself is not used: it is the back edge of the lid, where the
      skin meets the eye socket, 1.5-3 mm behind and beyond the visible margin and hidden from the front.
    - *pupil*: not skin, and the face part has a hole where it is. By default (``pupil="margin"``) the
      face-part point closest to the centre of the eye opening (the midpoint of the lids' middle points):
      on the neutral that is the upper lid's margin, 0.3 mm from the middle upper-lid point, so it says
      where the opening is but nothing about gaze; its UV is in the face texture like every other point.
      ``pupil="iris"`` puts it on the iris instead (the front of the iris on the eyeball's axis: 2.3 mm
      lateral of the opening's centre on the neutral), which follows the eyeball; its triangle is an iris
      triangle, and its UV is in the iris texture, which overlaps the face tile's coordinates, so a model
      that looks UV up on the face alone must not use it.
    - *lid crease* (inner, outer): the deepest point, below the chord, of the vertical profile from the
      upper-lid margin to the brow curve, at SynthFaceDB's relative x.
    - *nose* (12): bridge 27 to 30 along the midline profile (5), the alae (right, left; see below), the
      nostrils 31-35 (the upstream vertices). An ala point is on the lateral wall of the nose wing: on the
      frontal depth map between the heights of 31 / 35 and 30, the steepest lateral drop of each row, at
      the height where that drop is widest from the midline.
    - *outer lips*: upper 7 (right corner 48 to left corner 54) and lower 5 (54 to 48, the corners left
      out) along splines through iBUG 48-54 and 54-59, 48.
    - *inner lips* (5 + 3): the corners 60 / 64 (upstream vertices), the upper lip's points along the
      edge loop that carries 61-63 and the lower lip's along the one that carries 65-67 (the lips' contact
      line, seven or eight rings out from the mouth opening, whose boundary loop is deep inside the lips).
      Points on the upper contact line are on upper-lip triangles, so they part from the lower lip's when
      the mouth opens.
    - *philtrum*: the midpoint by arc length of the midline profile from the nose base 33 to the upper lip
      51; *mentolabial sulcus*: the deepest point, below the chord, of the midline profile from the lower
      lip 57 to the chin 8.

    Points built in 3-D off the mesh (spline samples, the pupil) are placed with closest-point queries
    (:func:`facejax.geometry.mesh.locate`) on the face part; points on the mesh's edge loops and ray hits
    are exact surface points already. All studio89 points are on face-part triangles (``"face"`` in
    :data:`facejax.data.ict.facekit.PARTS`) except the pupils under ``pupil="iris"``.

Host-side numpy: studio89 takes about 0.25 s on the neutral (ibug68 0.02 s), cached per model (keyed by
the neutral, the triangles and the landmark ids).
"""

from __future__ import annotations

import hashlib
from typing import NamedTuple

import numpy as np
import scipy.sparse.csgraph as csgraph
from scipy.interpolate import CubicSpline

from facejax.data.ict import facekit
from facejax.data.synthfaces.landmarks import LAYOUTS as _SF_LAYOUTS
from facejax.data.synthfaces.landmarks import regions as _sf_regions
from facejax.geometry import mesh as gmesh
from facejax.geometry import raycast

__all__ = ["SurfacePoints", "LAYOUTS", "GROUPS", "ibug68", "studio89", "layout", "uv_of", "xyz_of", "PUPILS"]

LAYOUTS = ("ibug68", "studio89")
GROUPS = {name: _sf_regions(name) for name in LAYOUTS}
PUPILS = ("margin", "iris")

# studio89's order (SynthFaceDB's): the jaw, then per eye (subject's right, then left) brow 7, upper lid 7,
# lower lid 5, pupil, lid crease 2; nose 12; mouth 22
_EYE = {"brow": slice(0, 7), "upper": slice(7, 14), "lower": slice(14, 19), "pupil": 19, "crease": slice(20, 22)}
_RIGHT_EYE0, _LEFT_EYE0, _NOSE0, _MOUTH0 = 11, 33, 55, 67
# iBUG ids per eye: (outer corner, inner corner, brow outer..inner, upper lid, lower lid)
_IBUG_EYE = {-1: (36, 39, (17, 18, 19, 20, 21), (37, 38), (40, 41)),
             +1: (45, 42, (26, 25, 24, 23, 22), (44, 43), (47, 46))}


class SurfacePoints(NamedTuple):
    """Points on the ICT surface: ``face_ids (n,)`` int32 rows of ``kit.faces`` and ``bary (n, 3)``
    float64 weights of their corners (rows sum to 1)."""
    face_ids: np.ndarray
    bary: np.ndarray


def xyz_of(kit: facekit.FaceKit, face_ids, bary, verts=None) -> np.ndarray:
    """(n, 3) positions of surface points on ``verts`` (V, 3) (default: the neutral)."""
    v = kit.neutral if verts is None else np.asarray(verts, np.float64)
    f = np.asarray(kit.faces)[np.asarray(face_ids)]
    return np.einsum("nk,nkd->nd", np.asarray(bary, np.float64), v[f])


def uv_of(kit: facekit.FaceKit, face_ids, bary) -> np.ndarray:
    """(n, 2) texture coordinates of surface points: ``kit.corner_uv`` of their triangles, interpolated."""
    uv = np.asarray(kit.corner_uv, np.float64)[np.asarray(face_ids)]
    return np.einsum("nk,nkd->nd", np.asarray(bary, np.float64), uv)


# ------------------------------------------------------------------------------------------ the surface

class _Face:
    """The face part of the neutral: triangles (kit.faces rows), a closest-point/ray index, edge map."""

    def __init__(self, kit):
        lo, hi = facekit.PARTS["face"]
        faces = np.asarray(kit.faces)
        self.ids = np.flatnonzero(((faces >= lo) & (faces < hi)).all(1)).astype(np.int32)
        self.faces = faces[self.ids]
        self.verts = np.asarray(kit.neutral, np.float64)[:hi]
        self.index = gmesh.surface_index(gmesh.Mesh(self.verts, self.faces))
        self.adjacency = gmesh.vertex_adjacency(self.faces, hi)
        self.holes = gmesh.boundary_loops(self.faces)
        self.kit = kit

    def locate(self, points) -> SurfacePoints:
        loc = gmesh.locate(np.asarray(points, np.float64).reshape(-1, 3), self.index)
        return SurfacePoints(self.ids[loc.face_ids], loc.bary)

    def at_vertex(self, v) -> SurfacePoints:
        """Each vertex as a corner (one-hot weights) of its lowest-numbered face-part triangle."""
        v = np.atleast_1d(np.asarray(v))
        rows, corners = [], []
        for x in v:
            r, c = np.nonzero(self.faces == x)
            rows.append(r[0])
            corners.append(c[0])
        bary = np.zeros((len(v), 3))
        bary[np.arange(len(v)), corners] = 1.0
        return SurfacePoints(self.ids[np.array(rows)], bary)

    def on_edge(self, a, b, t) -> SurfacePoints:
        """The point (1 - t) a + t b on the mesh edge (a, b), on a face-part triangle holding that edge."""
        has = ((self.faces == a).any(1) & (self.faces == b).any(1))
        r = int(np.flatnonzero(has)[0])
        bary = np.zeros(3)
        bary[int(np.flatnonzero(self.faces[r] == a)[0])] = 1.0 - t
        bary[int(np.flatnonzero(self.faces[r] == b)[0])] = t
        return SurfacePoints(self.ids[[r]], bary[None])

    def is_edge(self, a, b) -> bool:
        return bool(self.adjacency[a, b])

    def hole_near(self, point) -> np.ndarray:
        """The boundary loop of the face part whose centroid is closest to ``point``."""
        return min(self.holes, key=lambda h: np.linalg.norm(self.verts[h].mean(0) - point))

    def ring(self, hole, vertices) -> np.ndarray:
        """The ordered edge loop around ``hole`` through ``vertices``: the vertices at one graph distance k
        from the hole (the distance of ``vertices``, which must agree), as the inner boundary loop of the
        triangles at distance >= k."""
        d = csgraph.dijkstra(self.adjacency, unweighted=True, indices=hole, min_only=True)
        k = set(d[np.asarray(vertices)].astype(int).tolist())
        if len(k) != 1:
            raise ValueError(f"ICT landmarks {list(vertices)} are not on one edge loop around the opening "
                             f"(graph distances {sorted(k)})")
        k = k.pop()
        if k == 0:
            return np.asarray(hole)
        keep = (d[self.faces] >= k).all(1)
        loops = [lp for lp in gmesh.boundary_loops(self.faces[keep]) if (d[lp] == k).all()]
        return min(loops, key=lambda lp: np.linalg.norm(self.verts[lp].mean(0) - self.verts[hole].mean(0)))


def _chain(face, loop, a, b, upper: bool) -> list:
    """Vertex ids from ``a`` to ``b`` (both on the closed ``loop``) along the loop's upper or lower arc
    (the one whose inner vertices are higher or lower on average)."""
    loop = [int(v) for v in loop]
    i, j, n = loop.index(a), loop.index(b), len(loop)
    fwd = [loop[(i + s) % n] for s in range((j - i) % n + 1)]
    bwd = [loop[(i - s) % n] for s in range((i - j) % n + 1)]
    y = lambda c: face.verts[c[1:-1], 1].mean() if len(c) > 2 else -np.inf
    hi, lo = (fwd, bwd) if y(fwd) > y(bwd) else (bwd, fwd)
    return hi if upper else lo


def _nearest_on(face, loop, point):
    return int(loop[np.argmin(np.linalg.norm(face.verts[loop] - point, axis=1))])


def _at_x(poly, x):
    """The first point of the polyline ``poly`` (m, 3) with abscissa ``x``: (segment index, t)."""
    px = poly[:, 0] - x
    cross = np.flatnonzero((px[:-1] * px[1:] <= 0) & (px[:-1] != px[1:]))
    if cross.size == 0:
        raise ValueError(f"curve does not reach x = {x:.2f} mm (spans [{poly[:, 0].min():.2f}, "
                         f"{poly[:, 0].max():.2f}])")
    i = int(cross[0])
    return i, float(px[i] / (px[i] - px[i + 1]))


def _on_chain(face, chain, xs) -> SurfacePoints:
    """Points at abscissae ``xs`` along a vertex chain: exact edge points where the segment is a mesh edge,
    closest points otherwise."""
    poly = face.verts[chain]
    out = []
    for x in np.atleast_1d(xs):
        i, t = _at_x(poly, x)
        a, b = chain[i], chain[i + 1]
        out.append(face.on_edge(a, b, t) if face.is_edge(a, b) else face.locate((1 - t) * poly[i] + t * poly[i + 1]))
    return _cat(out)


def _spline(points, n=400, between=None):
    """A dense polyline (n, 3) through ``points`` (k, 3): a natural cubic spline in chord length, from the
    first to the last point or, with ``between=(i, j)``, from point i to point j."""
    p = np.asarray(points, np.float64)
    s = np.r_[0.0, np.cumsum(np.linalg.norm(np.diff(p, axis=0), axis=1))]
    i, j = (0, len(p) - 1) if between is None else between
    out = CubicSpline(s, p, bc_type="natural")(np.linspace(s[i], s[j], n))
    out[0], out[-1] = p[i], p[j]
    return out


def _along_x(poly, xs):
    out = []
    for x in np.atleast_1d(xs):
        i, t = _at_x(poly, x)
        out.append((1 - t) * poly[i] + t * poly[i + 1])
    return np.array(out)


def _along_arclength(poly, fractions):
    s = np.r_[0.0, np.cumsum(np.linalg.norm(np.diff(poly, axis=0), axis=1))]
    return np.stack([np.interp(np.asarray(fractions) * s[-1], s, poly[:, k]) for k in range(3)], axis=1)


def _profile(face, a, b, plane_normal, n=241, reach=40.0):
    """The surface under the chord a -> b, in the plane through it with normal ``plane_normal``: the first
    hits of rays perpendicular to the chord from ``reach`` mm outside it (the side facing +z).
    Returns the chord parameters (n,), depths below the chord (n,) and hits as SurfacePoints."""
    a, b, nrm = (np.asarray(x, np.float64) for x in (a, b, plane_normal))
    u = np.cross(nrm, b - a)
    u = u / np.linalg.norm(u) * (1.0 if u[2] >= 0 else -1.0)
    t = np.linspace(0.0, 1.0, n)
    # a hair off the plane: a plane holding mesh edges (the midline) would make rays graze them
    origins = a + t[:, None] * (b - a) + reach * u + 1e-4 * nrm
    hits = raycast.cast_rays(origins, np.tile(-u, (n, 1)), face.index, max_distance=2 * reach)
    if not hits.hit.all():
        raise ValueError(f"profile between {a.round(1)} and {b.round(1)} misses the face part")
    return t, hits.distance - reach, SurfacePoints(face.ids[hits.face_ids], hits.bary)


def _deepest(face, a, b, plane_normal, t_max=0.98) -> SurfacePoints:
    """The point of the profile a -> b (see :func:`_profile`) deepest below the chord, for a chord
    parameter in (0.02, t_max)."""
    t, depth, pts = _profile(face, a, b, plane_normal)
    inner = (t > 0.02) & (t < t_max)
    i = int(np.flatnonzero(inner)[np.argmax(depth[inner])])
    return _take(pts, [i])


def _frontal(face, p):
    """The surface point in front of (or behind) ``p`` along z: the first hit of a ray along -z."""
    o = np.array([[p[0], p[1], face.verts[:, 2].max() + 10.0]])
    hits = raycast.cast_rays(o, np.array([[0.0, 0.0, -1.0]]), face.index)
    if not hits.hit[0]:
        raise ValueError(f"no face-part surface along z at x = {p[0]:.1f}, y = {p[1]:.1f} mm")
    return o[0] - [0.0, 0.0, hits.distance[0]]


def _midpoint(face, a, b, plane_normal) -> SurfacePoints:
    t, _, pts = _profile(face, a, b, plane_normal)
    xyz = xyz_of(face.kit, *pts)
    s = np.r_[0.0, np.cumsum(np.linalg.norm(np.diff(xyz, axis=0), axis=1))]
    return _take(pts, [int(np.argmin(np.abs(s - s[-1] / 2)))])


def _take(p: SurfacePoints, idx) -> SurfacePoints:
    return SurfacePoints(p.face_ids[idx], p.bary[idx])


def _cat(parts) -> SurfacePoints:
    return SurfacePoints(np.concatenate([p.face_ids for p in parts]).astype(np.int32),
                         np.concatenate([p.bary for p in parts]).astype(np.float64))


# --------------------------------------------------------------------------------- SynthFaceDB fractions

_SF_IBUG, _SF_S89 = _SF_LAYOUTS["ibug68"][0], _SF_LAYOUTS["studio89"][0]


def _frac(studio_ids, ibug_a, ibug_b, axis=0):
    """Where SynthFaceDB's studio89 points sit between two of its iBUG points, as the fraction of the
    distance in x (axis 0) or y (axis 1)."""
    a, b = _SF_IBUG[ibug_a, axis], _SF_IBUG[ibug_b, axis]
    return (_SF_S89[np.asarray(studio_ids), axis] - a) / (b - a)


# ---------------------------------------------------------------------------------------------- layouts

_CACHE: dict = {}


def _key(kit, *extra):
    h = hashlib.sha1(np.ascontiguousarray(kit.neutral).tobytes())
    h.update(np.ascontiguousarray(kit.faces).tobytes())
    h.update(np.ascontiguousarray(kit.landmarks).tobytes())
    return (h.hexdigest(),) + extra


def _cached(key, make):
    if key not in _CACHE:
        if len(_CACHE) >= 16:        # a handful of models per process; never grow without bound
            _CACHE.clear()
        _CACHE[key] = make()
    return _CACHE[key]


def _face(kit) -> _Face:
    return _cached(_key(kit, "face"), lambda: _Face(kit))


def ibug68(kit: facekit.FaceKit) -> SurfacePoints:
    """The 68 upstream landmark vertices (``kit.landmarks``) as corners of face-part triangles."""
    p = _face(kit).at_vertex(np.asarray(kit.landmarks))
    return SurfacePoints(p.face_ids.astype(np.int32), p.bary)


def _eye(face, kit, s, pupil):
    lmv = np.asarray(kit.landmarks)
    P = face.verts[lmv]
    outer, inner, brow_ids, up_ids, low_ids = _IBUG_EYE[s]
    base = _RIGHT_EYE0 if s < 0 else _LEFT_EYE0
    sid = lambda part: np.arange(89)[base:base + 22][_EYE[part]]
    x_in, x_out = P[inner, 0], P[outer, 0]
    # brow: spline through the iBUG brow, at SynthFaceDB's relative x between its ends
    brow_poly = _spline(P[list(brow_ids)])
    f = _frac(sid("brow"), brow_ids[0], brow_ids[-1])
    brow_x = P[brow_ids[0], 0] + f * (P[brow_ids[-1], 0] - P[brow_ids[0], 0])
    brow = face.locate(_along_x(brow_poly, brow_x))
    # lids: the visible margin loop through the iBUG lid points, split at the corners
    hole = face.hole_near(P[list(up_ids) + list(low_ids)].mean(0))
    margin = face.ring(hole, lmv[list(up_ids) + list(low_ids)])
    a, b = _nearest_on(face, margin, P[inner]), _nearest_on(face, margin, P[outer])
    lid_x = lambda part: x_in + _frac(sid(part), inner, outer) * (x_out - x_in)

    def lid(upper):
        ch = _chain(face, margin, a, b, upper)
        if ch[0] != lmv[inner]:
            ch = [int(lmv[inner])] + ch
        if ch[-1] != lmv[outer]:
            ch = ch + [int(lmv[outer])]
        return ch
    up_chain, low_chain = lid(True), lid(False)
    upper = _cat([face.at_vertex([lmv[inner]]), _on_chain(face, up_chain, lid_x("upper")[1:-1]),
                  face.at_vertex([lmv[outer]])])
    lower = _on_chain(face, low_chain, lid_x("lower"))
    # pupil
    mid = 0.5 * (xyz_of(kit, *_on_chain(face, up_chain, [0.5 * (x_in + x_out)]))
                 + xyz_of(kit, *_on_chain(face, low_chain, [0.5 * (x_in + x_out)])))
    pup = face.locate(mid) if pupil == "margin" else _iris_centre(kit, s)
    # lid crease: deepest point of the vertical profile from the upper-lid margin up to the brow curve
    crease = []
    for x in lid_x("crease"):
        lo = xyz_of(kit, *_on_chain(face, up_chain, [x]))[0]
        hi = _frontal(face, _along_x(brow_poly, [x])[0])
        crease.append(_deepest(face, lo, hi, (1.0, 0.0, 0.0), t_max=0.5))
    return _cat([brow, upper, lower, pup] + crease)


def _iris_centre(kit, s) -> SurfacePoints:
    """The front of the iris on the eyeball's axis (eyeball centroid -> iris centroid)."""
    side = "left" if s > 0 else "right"
    lo, hi = facekit.PARTS[f"iris_{side}"]
    faces = np.asarray(kit.faces)
    ids = np.flatnonzero(((faces >= lo) & (faces < hi)).all(1))
    v = np.asarray(kit.neutral, np.float64)
    eye = v[slice(*facekit.PARTS[f"eyeball_{side}"])].mean(0)
    axis = v[lo:hi].mean(0) - eye
    axis /= np.linalg.norm(axis)
    hits = raycast.cast_rays((eye + 100.0 * axis)[None], -axis[None],
                             gmesh.Mesh(v, faces[ids]))
    if not hits.hit[0]:
        raise ValueError(f"the {side} eyeball's axis misses its iris")
    return SurfacePoints(ids[hits.face_ids].astype(np.int32), hits.bary)


def _nose(face, kit):
    lmv = np.asarray(kit.landmarks)
    P = face.verts[lmv]
    sid = np.arange(_NOSE0, _NOSE0 + 5)
    t = _frac(sid, 27, 30, axis=1)[1:-1]
    tt, _, prof = _profile(face, P[27], P[30], (1.0, 0.0, 0.0), n=1001)
    bridge = _cat([face.at_vertex([lmv[27]]), _take(prof, [int(np.argmin(np.abs(tt - x))) for x in t]),
                   face.at_vertex([lmv[30]])])
    alae = [_ala(face, P, s) for s in (-1, 1)]
    return _cat([bridge] + alae + [face.at_vertex(lmv[31:36])])


def _ala(face, P, s):
    """The lateral wall of the nose wing on side s: on the frontal depth map between the heights of the
    outer nostril landmark and the nose tip, each row's steepest lateral drop; the row where it is widest."""
    nostril = P[31] if s < 0 else P[35]
    xs = s * np.arange(abs(nostril[0]) + 2.0, abs(nostril[0]) + 14.0, 0.1)
    ys = np.arange(nostril[1], P[30, 1], 0.25)
    X, Y = np.meshgrid(xs, ys)
    o = np.c_[X.ravel(), Y.ravel(), np.full(X.size, P[:, 2].max() + 50.0)]
    hits = raycast.cast_rays(o, np.tile([0.0, 0.0, -1.0], (len(o), 1)), face.index)
    z = (o[:, 2] - hits.distance).reshape(X.shape)
    drop = z[:, :-1] - z[:, 1:]                      # fall per 0.1 mm step away from the midline
    col = np.argmax(drop, axis=1)
    width = np.abs(xs[col])
    rows = np.flatnonzero(width >= width.max() - 0.2)
    r = int(rows[np.argmin(np.abs(rows - rows.mean()))])
    k = r * len(xs) + int(col[r])
    return SurfacePoints(face.ids[hits.face_ids[[k]]], hits.bary[[k]])


def _mouth(face, kit):
    lmv = np.asarray(kit.landmarks)
    P = face.verts[lmv]
    sid = lambda lo, hi: np.arange(_MOUTH0 + lo, _MOUTH0 + hi)
    x_of = lambda ids, a, b: P[a, 0] + _frac(ids, a, b) * (P[b, 0] - P[a, 0])
    # outer contours: splines through the iBUG outer lip, corners are the upstream vertices
    top = _spline(P[48:55])
    bottom = _spline(P[[54, 55, 56, 57, 58, 59, 48]])
    outer_up = _cat([face.at_vertex([lmv[48]]), face.locate(_along_x(top, x_of(sid(1, 6), 48, 54))),
                     face.at_vertex([lmv[54]])])
    outer_low = face.locate(_along_x(bottom, x_of(sid(7, 12), 54, 48)))
    # inner contours: the edge loops carrying 61-63 (upper lip) and 65-67 (lower lip)
    hole = face.hole_near(P[60:68].mean(0))
    ring_up = face.ring(hole, lmv[[60, 61, 62, 63, 64]])
    ring_low = face.ring(hole, lmv[[65, 66, 67]])
    up_chain = _chain(face, ring_up, int(lmv[60]), int(lmv[64]), True)
    a, b = _nearest_on(face, ring_low, P[64]), _nearest_on(face, ring_low, P[60])
    low_chain = _chain(face, ring_low, a, b, False)
    low_chain = ([int(lmv[64])] if a != lmv[64] else []) + low_chain + ([int(lmv[60])] if b != lmv[60] else [])
    inner = _cat([face.at_vertex([lmv[60]]), _on_chain(face, up_chain, x_of(sid(13, 16), 60, 64)),
                  face.at_vertex([lmv[64]]), _on_chain(face, low_chain, x_of(sid(17, 20), 64, 60))])
    philtrum = _midpoint(face, P[33], P[51], (1.0, 0.0, 0.0))
    sulcus = _deepest(face, P[57], P[8], (1.0, 0.0, 0.0))
    return _cat([outer_up, outer_low, inner, philtrum, sulcus])


def studio89(kit: facekit.FaceKit, pupil: str = "margin") -> SurfacePoints:
    """The 89-point studio layout in SynthFaceDB's order (see the module docstring for each group).
    ``pupil``: ``"margin"`` (default; on the face part) or ``"iris"`` (on the eyeball)."""
    if pupil not in PUPILS:
        raise ValueError(f"unknown pupil placement {pupil!r}; expected one of {PUPILS}")
    p = _cached(_key(kit, "studio89", pupil), lambda: _studio89(kit, pupil))
    return SurfacePoints(p.face_ids.copy(), p.bary.copy())


def _studio89(kit, pupil) -> SurfacePoints:
    face = _face(kit)
    P = face.verts[np.asarray(kit.landmarks)]
    # jaw: evenly by arc length along the spline through iBUG 0-16, half by half (0-8, 8-16) so that the
    # ends and the middle are the upstream vertices (on the symmetric neutral the halves are equal)
    lmv = np.asarray(kit.landmarks)
    f = np.linspace(0.0, 1.0, 6)[1:-1]
    jaw = _cat([face.at_vertex([lmv[0]]), face.locate(_along_arclength(_spline(P[0:17], between=(0, 8)), f)),
                face.at_vertex([lmv[8]]), face.locate(_along_arclength(_spline(P[0:17], between=(8, 16)), f)),
                face.at_vertex([lmv[16]])])
    out = _cat([jaw, _eye(face, kit, -1, pupil), _eye(face, kit, 1, pupil), _nose(face, kit), _mouth(face, kit)])
    if len(out.face_ids) != 89:
        raise AssertionError(f"studio89 built {len(out.face_ids)} points")
    return out


def layout(kit: facekit.FaceKit, name: str = "ibug68") -> SurfacePoints:
    """:func:`ibug68` or :func:`studio89` by name."""
    if name == "ibug68":
        return ibug68(kit)
    if name == "studio89":
        return studio89(kit)
    raise ValueError(f"unknown landmark layout {name!r}; expected one of {LAYOUTS}")
