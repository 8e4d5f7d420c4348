"""Topology utilities for topology-independent shape models (thesis Sec. 3.3.2, Figs. 3.17, 3.22, 3.24, 3.25):
point subsets (dart throwing, farthest-point sampling), barycentric embeddings of new point sets or
topologies onto a canonical mesh, subdivision / decimation to make new topologies, and perturbations
of the canonical shape.

Conventions: points and vertices ``(V, 3)`` in millimetres, faces ``(F, 3)`` integer, counter-clockwise.
Everything is host-side numpy (float64 inside) except :func:`embedded_points`, which is JAX and
jit-compatible so an embedding can be evaluated inside a jitted model. Indices come back as int64
numpy arrays, embeddings hold int32 ids.
"""

from __future__ import annotations

import warnings
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float, Int
from scipy.spatial import cKDTree

from facejax.geometry import _igl
from facejax.geometry import mesh as _mesh

__all__ = ["poisson_disk", "dart_throw", "farthest_point_sample", "Embedding", "embed_points",
           "embed_uv", "embedded_points", "subdivide", "decimate", "perturb_canonical"]


# ----------------------------------------------------------------------------------------------
# Validation helpers

def _points(x, name: str, dim: int = 3, allow_empty: bool = False) -> np.ndarray:
    a = np.asarray(x)
    if a.ndim != 2 or a.shape[1] != dim:
        raise ValueError(f"{name} must have shape (n, {dim}), got {a.shape}")
    if not np.issubdtype(a.dtype, np.number) or np.issubdtype(a.dtype, np.complexfloating):
        raise ValueError(f"{name} must be a real numeric array, got dtype {a.dtype}")
    if len(a) == 0 and not allow_empty:
        raise ValueError(f"{name} is empty; expected at least one point")
    bad = ~np.isfinite(a).all(axis=1)
    if bad.any():
        i = int(np.argmax(bad))
        raise ValueError(f"{name}[{i}] has non-finite coordinates {a[i].tolist()}")
    return a.astype(np.float64)


def _count(n, name: str) -> int:
    if isinstance(n, bool) or not isinstance(n, (int, np.integer)):
        raise ValueError(f"{name} must be an integer, got {n!r}")
    if n < 1:
        raise ValueError(f"{name} must be >= 1, got {n}")
    return int(n)


# ----------------------------------------------------------------------------------------------
# Point subsets

def _greedy_mis(pairs: np.ndarray, n: int) -> np.ndarray:
    """Lexicographically-first maximal independent set of the graph ``pairs (P, 2)`` on nodes 0..n-1
    whose priority is the node index: exactly what the sequential loop "visit nodes in index order,
    keep one unless an earlier kept node is adjacent" gives, computed in vectorised rounds (a node is
    decided once all its earlier neighbours are; Blelloch et al. 2012: O(log^2 n) rounds for a
    random order). Returns a bool mask of kept nodes."""
    i, j = np.sort(pairs, axis=1).T                 # i < j: i has priority over j
    state = np.zeros(n, np.int8)                    # 0 undecided, 1 kept, 2 rejected
    while True:
        und = state == 0
        if not und.any():
            break
        blocked = np.zeros(n, bool)
        blocked[j] = True                           # every remaining pair has both ends undecided
        new = und & ~blocked
        state[new] = 1
        state[j[new[i]]] = 2                        # later neighbours of a kept node
        keep = (state[i] == 0) & (state[j] == 0)
        i, j = i[keep], j[keep]
    return state == 1


def _disk_select(p: np.ndarray, r: float, stop_above: int | None = None) -> np.ndarray:
    """Greedy r-disk selection over ``p`` already sorted by priority; positions into ``p``.

    Uses the prefix property of the greedy process: chunk by chunk (doubling sizes), drop candidates
    within r of anything kept so far, then resolve the conflicts among the survivors exactly.
    Stops early once more than ``stop_above`` are kept (the bisection only needs to know "too many").
    """
    kept: list[np.ndarray] = []
    n_kept, start, size = 0, 0, 4096
    while start < len(p):
        cand = np.arange(start, min(start + size, len(p)))
        if n_kept:
            acc = np.concatenate(kept)
            d, _ = cKDTree(p[acc]).query(p[cand], k=1, distance_upper_bound=r * (1 + 1e-9) + 1e-300)
            cand = cand[d > r]                      # "farther than r" from every kept point
        if len(cand):
            pairs = cKDTree(p[cand]).query_pairs(r, output_type="ndarray")   # distance <= r
            sel = cand[_greedy_mis(pairs, len(cand))] if len(pairs) else cand
            kept.append(sel)
            n_kept += len(sel)
        if stop_above is not None and n_kept > stop_above:
            break
        start += size
        size *= 2
    return np.concatenate(kept) if kept else np.zeros(0, np.int64)


def poisson_disk(points: Float[np.ndarray, "V 3"], r: float, *, seed: int = 0,
                 order: Int[np.ndarray, "V"] | None = None) -> Int[np.ndarray, "K"]:
    """Poisson-disk selection with a fixed radius ``r`` (mm): visit the points in a random order
    (``np.random.default_rng(seed).permutation(V)``, or the permutation ``order``) and keep a point
    if it is farther than ``r`` from every point kept before. The result is maximal: every point
    lies within ``r`` of a kept one, and kept points are pairwise more than ``r`` apart.
    Returns sorted indices (K,) int64 into ``points``."""
    p = _points(points, "points")
    if not np.isfinite(r) or r < 0:
        raise ValueError(f"r must be a finite distance >= 0, got {r}")
    if order is None:
        order = np.random.default_rng(seed).permutation(len(p))
    else:
        order = np.asarray(order)
        if order.shape != (len(p),) or not np.array_equal(np.sort(order), np.arange(len(p))):
            raise ValueError(f"order must be a permutation of range({len(p)})")
    return np.sort(order[_disk_select(p[order], float(r))]).astype(np.int64)


def dart_throw(points: Float[np.ndarray, "V 3"], n: int, seed: int = 0, tol: float = 0.01, *,
               return_radius: bool = False, max_iter: int = 60):
    """About ``n`` well-spread points by dart throwing (thesis Sec. 3.3.2): :func:`poisson_disk` with the
    radius ``r`` found by bisection (on log r, first guesses from K ∝ r^-2 on a surface) so that the
    count K lies in ``[n(1-tol), n(1+tol)]``. The visiting order is fixed by ``seed`` for all radii.

    Returns sorted indices (K,) int64, and the radius in mm when ``return_radius``. ``n >= V`` returns
    all indices (radius 0). If the window cannot be met (e.g. many equal pairwise distances on a
    regular grid with a tiny ``tol``), warns and returns the count closest to ``n``.
    500k points -> 20k takes about 1 s.
    """
    p = _points(points, "points")
    n = _count(n, "n")
    if not 0.0 <= tol < 1.0:
        raise ValueError(f"tol must be in [0, 1), got {tol}")
    V = len(p)
    if n >= V:
        idx = np.arange(V, dtype=np.int64)
        return (idx, 0.0) if return_radius else idx
    lo_n, hi_n = int(np.ceil(n * (1 - tol))), int(np.floor(n * (1 + tol)))
    order = np.random.default_rng(seed).permutation(V)
    q = p[order]
    # First guess: a jammed random disk packing covers ~2.2 points per disk of radius r (area
    # fraction 0.547 of disks of radius r/2); the surface area is estimated from the spacing.
    sub = q[:min(V, 2000)]
    d_nn = cKDTree(q).query(sub, k=2)[0][:, 1]
    h = float(np.median(d_nn[d_nn > 0])) if (d_nn > 0).any() else 1.0
    r = h * np.sqrt(2.2 * V / (np.pi * n))
    r_lo, r_hi = 0.0, np.inf                  # K(r_lo) > hi_n, K(r_hi) < lo_n
    best = None
    for it in range(max_iter):
        sel = _disk_select(q, r, stop_above=hi_n)
        k = len(sel)
        if best is None or abs(k - n) < abs(len(best[0]) - n):
            best = (sel, r)
        if lo_n <= k <= hi_n:
            break
        if k > hi_n:
            r_lo = r
        else:
            r_hi = r
        # Next radius from the scaling law K ∝ r^-2 (an early-stopped k is only a lower bound, so
        # then grow r by at least 2%); once bracketed, bisect on log r whenever the guess leaves the
        # bracket, and every third step so the bracket keeps shrinking.
        guess = r * np.sqrt(k / n) if k < lo_n else r * max(np.sqrt(k / n), 1.02)
        bracketed = r_lo > 0 and np.isfinite(r_hi)
        if bracketed and r_hi - r_lo <= 1e-12 * r_hi:
            break
        if bracketed and (not r_lo < guess < r_hi or it % 3 == 2):
            guess = np.sqrt(r_lo * r_hi)
        r = guess
    sel, r = best
    if not lo_n <= len(sel) <= hi_n:
        if len(sel) > hi_n:   # an early-stopped selection is incomplete: finish it
            sel = _disk_select(q, r)
        warnings.warn(f"dart_throw: no radius gives {n} points within tol={tol}; returning {len(sel)}",
                      RuntimeWarning, stacklevel=2)
    idx = np.sort(order[sel]).astype(np.int64)
    return (idx, float(r)) if return_radius else idx


def farthest_point_sample(points: Float[np.ndarray, "V 3"], n: int, seed: int = 0, *,
                          candidates: Int[np.ndarray, "C"] | None = None) -> Int[np.ndarray, "n"]:
    """Greedy farthest-point sampling of ``n`` points (e.g. 160 evenly placed mocap markers,
    thesis Fig. 3.22): start at a random candidate (from ``seed``), then repeatedly add the
    candidate whose Euclidean distance to the selected set is largest (first index on ties).

    ``candidates``: optional subset of indices (e.g. the face region) to choose from. Returns indices
    (n,) int64 into ``points``, in selection order. Cost O(n * C)."""
    p = _points(points, "points")
    n = _count(n, "n")
    if candidates is None:
        cand = np.arange(len(p))
    else:
        cand = np.unique(np.asarray(candidates).reshape(-1))
        if not np.issubdtype(cand.dtype, np.integer):
            raise ValueError(f"candidates must be integer indices, got dtype {cand.dtype}")
        if cand.size == 0 or cand.min() < 0 or cand.max() >= len(p):
            raise ValueError(f"candidates must be non-empty indices in [0, {len(p)})")
    if n > len(cand):
        raise ValueError(f"cannot pick n={n} distinct points from {len(cand)} candidates")
    c = p[cand]
    picked = np.empty(n, np.int64)
    picked[0] = np.random.default_rng(seed).integers(len(c))
    dist = np.linalg.norm(c - c[picked[0]], axis=1)
    for t in range(1, n):
        picked[t] = int(np.argmax(dist))
        dist = np.minimum(dist, np.linalg.norm(c - c[picked[t]], axis=1))
    return cand[picked].astype(np.int64)


# ----------------------------------------------------------------------------------------------
# Embeddings

class Embedding(NamedTuple):
    """Points on a canonical mesh as triangle ids and barycentric weights (our representation).

    ``face_ids (K,)`` int32 into the canonical faces, ``bary (K, 3)`` float64 (rows sum to 1) and
    ``corners (K, 3)`` int32 = ``faces[face_ids]``, the canonical vertices they weight (kept so the
    embedding can be evaluated without the faces). A NamedTuple, hence a pytree."""
    face_ids: np.ndarray
    bary: np.ndarray
    corners: np.ndarray


def _embedding(faces: np.ndarray, face_ids: np.ndarray, bary: np.ndarray) -> Embedding:
    fid = np.asarray(face_ids, np.int32)
    return Embedding(fid, np.asarray(bary, np.float64), faces[fid].astype(np.int32))


def embed_points(points: Float[np.ndarray, "K 3"], verts: Float[np.ndarray, "V 3"],
                 faces: Int[np.ndarray, "F 3"]) -> Embedding:
    """Embed arbitrary points (K, 3) mm onto the canonical mesh (verts, faces) by closest surface
    point (libigl AABB via :func:`facejax.geometry.mesh.locate`). Points off the surface are
    represented by their closest point; use this for a new topology already registered to (lying on)
    the canonical surface, e.g. a subdivided or decimated canonical mesh."""
    p = _points(points, "points")
    v = _points(verts, "verts")
    m = _mesh.Mesh(v, faces)
    loc = _mesh.locate(p, m)
    return _embedding(m.faces, loc.face_ids, loc.bary)


def embed_uv(uv_new: Float[np.ndarray, "K 2"], uv_canon: Float[np.ndarray, "V 2"],
             faces: Int[np.ndarray, "F 3"], *, max_snap: float | None = 1e-3) -> Embedding:
    """Embed UV samples (K, 2) into a canonical mesh through its UV parameterisation: for each sample
    the canonical UV triangle containing it and its barycentrics in UV. SynthFaceDB topologies all
    correspond through UV, so this embeds a new topology exactly.

    Done as closest-point queries on the UV mesh lifted to z = 0 (exact point-triangle distance, so
    any valid, non-overlapping triangulation works): a sample inside a triangle gets its own
    barycentrics, a sample just outside the domain snaps to the closest point of the closest
    triangle. Raises if a sample lies farther than ``max_snap`` (UV units; None disables) outside.
    """
    q = _points(uv_new, "uv_new", dim=2)
    c = _points(uv_canon, "uv_canon", dim=2)
    lift = lambda a: np.concatenate([a, np.zeros((len(a), 1))], axis=1)
    m = _mesh.Mesh(lift(c), faces)
    loc = _mesh.locate(lift(q), m)
    if max_snap is not None and loc.distance.max() > max_snap:
        i = int(np.argmax(loc.distance))
        raise ValueError(f"uv_new[{i}] = {q[i].tolist()} lies {loc.distance[i]:.3g} outside the canonical "
                         f"UV domain (max_snap={max_snap:g})")
    return _embedding(m.faces, loc.face_ids, loc.bary)


def embedded_points(emb: Embedding, verts: Float[Array, "*B V 3"]) -> Float[Array, "*B K 3"]:
    """Evaluate an embedding on canonical vertex positions ``verts`` (V, 3) or (B, V, 3):
    ``Σ_c bary[k, c] * verts[..., corners[k, c], :]`` (JAX, jit/vmap/grad friendly). Also works for any
    per-vertex quantity of width 3 (offsets, normals) and, for (V, 2) UVs, returns (K, 2)."""
    verts = jnp.asarray(verts)
    if verts.ndim not in (2, 3):
        raise ValueError(f"verts must have shape (V, d) or (B, V, d), got {tuple(verts.shape)}")
    corners, bary = emb.corners, jnp.asarray(emb.bary)
    if not isinstance(corners, (np.ndarray, jax.Array)):
        corners = np.asarray(corners)
    if corners.ndim != 2 or corners.shape[1] != 3 or bary.shape != corners.shape:
        raise ValueError(f"embedding corners/bary must both be (K, 3), got {tuple(corners.shape)} "
                         f"and {tuple(bary.shape)}")
    c = None if isinstance(corners, jax.core.Tracer) else np.asarray(corners)
    if c is not None and c.size and (c.min() < 0 or c.max() >= verts.shape[-2]):
        raise ValueError(f"embedding refers to vertex {int(c.max())} but verts has {verts.shape[-2]}")
    g = verts[..., jnp.asarray(corners), :]                          # (..., K, 3, d)
    return jnp.einsum("kc,...kcd->...kd", bary.astype(verts.dtype), g)


# ----------------------------------------------------------------------------------------------
# New topologies

def _mesh_np(verts, faces) -> tuple[np.ndarray, np.ndarray]:
    v = _points(verts, "verts")
    return v, _mesh.Mesh(v, faces).faces.astype(np.int64)   # Mesh checks shape, dtype, index range


def _catmull_clark(v: np.ndarray, f: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """One Catmull-Clark step on a triangle mesh, quads split into triangles (see :func:`subdivide`)."""
    nv, nf = len(v), len(f)
    he = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])        # half-edge k*F + face
    key = np.sort(he, axis=1)
    e, inv, cnt = np.unique(key, axis=0, return_inverse=True, return_counts=True)
    inv = inv.reshape(-1)
    if cnt.max() > 2:
        raise ValueError("catmull_clark needs an edge-manifold mesh (an edge is shared by > 2 faces)")
    face_pt = v[f].mean(axis=1)                                             # (F, 3)
    fid = np.tile(np.arange(nf), 3)
    face_sum = np.zeros((len(e), 3))
    np.add.at(face_sum, inv, face_pt[fid])
    mid = 0.5 * (v[e[:, 0]] + v[e[:, 1]])
    boundary = cnt == 1
    # Interior edge point: average of its two ends and the two adjacent face points; boundary: midpoint.
    edge_pt = np.where(boundary[:, None], mid, (2 * mid + face_sum) / 4)
    # Interior vertex: (F + 2R + (n - 3) P) / n, F / R the mean adjacent face point / edge midpoint.
    val = np.bincount(e.ravel(), minlength=nv).astype(np.float64)          # edge valence n
    fcount = np.bincount(f.ravel(), minlength=nv).astype(np.float64)
    favg = np.zeros((nv, 3))
    np.add.at(favg, f.ravel(), np.repeat(face_pt, 3, axis=0))
    ravg = np.zeros((nv, 3))
    np.add.at(ravg, e[:, 0], mid)
    np.add.at(ravg, e[:, 1], mid)
    with np.errstate(invalid="ignore", divide="ignore"):
        favg /= fcount[:, None]
        ravg /= val[:, None]
        new_v = (favg + 2 * ravg + (val - 3)[:, None] * v) / val[:, None]
    # Boundary vertex (two boundary edges, to a and b): (a + 6P + b) / 8, i.e. the cubic B-spline rule
    # along the boundary curve; vertices with > 2 boundary edges and isolated vertices stay put.
    be = e[boundary]
    bval = np.bincount(be.ravel(), minlength=nv)
    bsum = np.zeros((nv, 3))
    np.add.at(bsum, be[:, 0], v[be[:, 1]])
    np.add.at(bsum, be[:, 1], v[be[:, 0]])
    on_b = bval == 2
    new_v[on_b] = (bsum[on_b] + 6 * v[on_b]) / 8
    fixed = (bval > 2) | (fcount == 0)
    new_v[fixed] = v[fixed]
    # Each triangle (a, b, c) -> quads (a, e_ab, f, e_ca), (b, e_bc, f, e_ab), (c, e_ca, f, e_bc), each
    # split along its corner-to-face-point diagonal; winding follows the parent triangle.
    eid = nv + inv.reshape(3, nf).T                                         # edge-point ids of ab, bc, ca
    fp = nv + len(e) + np.arange(nf)
    tris = []
    for k in range(3):
        corner, e_out, e_in = f[:, k], eid[:, k], eid[:, (k + 2) % 3]
        tris += [np.stack([corner, e_out, fp], 1), np.stack([corner, fp, e_in], 1)]
    return np.concatenate([new_v, edge_pt, face_pt]), np.concatenate(tris)


def subdivide(verts: Float[np.ndarray, "V 3"], faces: Int[np.ndarray, "F 3"], scheme: str = "midpoint"
              ) -> tuple[np.ndarray, np.ndarray]:
    """One subdivision step of a triangle mesh (new topologies as in thesis Fig. 3.17).

    * ``"midpoint"``: libigl ``upsample``; original vertices kept, one new vertex at each edge
      midpoint, 4 triangles per face -> V + E vertices, 4F faces.
    * ``"loop"``: libigl ``loop`` (Loop 1987, with the boundary-curve rules) -> V + E, 4F.
    * ``"catmull_clark"``: one Catmull-Clark step (Catmull & Clark 1978) giving 3 quads per triangle
      (face points, edge points, repositioned vertices; boundary edges -> midpoints, boundary vertices
      -> (a + 6P + b) / 8, non-manifold boundary vertices fixed), each quad split into two triangles ->
      V + E + F vertices ordered [updated originals, edge points, face points], 6F faces.

    Edge points follow the edge order of :func:`facejax.geometry.mesh.edges` for Catmull-Clark.
    Returns ``(verts (V', 3) float64, faces (F', 3) int32)``.
    """
    v, f = _mesh_np(verts, faces)
    if scheme == "catmull_clark":
        nv, nf = _catmull_clark(v, f)
    elif scheme in ("midpoint", "loop"):
        nv, nf = _igl.subdivide(v, f, scheme)
    else:
        raise ValueError(f"scheme must be 'midpoint', 'loop' or 'catmull_clark', got {scheme!r}")
    return np.asarray(nv, np.float64), np.asarray(nf, np.int32)


def decimate(verts: Float[np.ndarray, "V 3"], faces: Int[np.ndarray, "F 3"], target_faces: int
             ) -> tuple[np.ndarray, np.ndarray]:
    """Reduce an edge-manifold mesh (open or closed) to about ``target_faces`` triangles by libigl's
    edge-collapse decimation (``igl.decimate``: shortest edge first, collapsed to its midpoint).
    Unreferenced vertices are dropped. Returns ``(verts (V', 3) float64, faces (F', 3) int32)``;
    ``target_faces >= F`` returns a copy. Raises ValueError if libigl cannot get within 5% (+2 faces)
    of the target (it stops when no collapse keeps the mesh manifold)."""
    v, f = _mesh_np(verts, faces)
    target = _count(target_faces, "target_faces")
    if target >= len(f):
        return v.copy(), f.astype(np.int32)
    key = np.sort(np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]]), axis=1)
    if np.unique(key, axis=0, return_counts=True)[1].max() > 2:
        raise ValueError("decimate needs an edge-manifold mesh (an edge is shared by > 2 faces)")
    u, g = _igl.decimate(v, f, target)
    if len(g) > 1.05 * target + 2:
        raise ValueError(f"libigl decimation stopped at {len(g)} faces, short of the target "
                         f"{target}; the mesh may be too small or not manifold enough to collapse")
    used = np.unique(g)                                   # compact away unreferenced vertices
    remap = np.full(len(u), -1, np.int64)
    remap[used] = np.arange(len(used))
    return u[used], remap[g].astype(np.int32)


# ----------------------------------------------------------------------------------------------
# Canonical-shape perturbations (thesis Fig. 3.25)

def perturb_canonical(verts: Float[np.ndarray, "V 3"], kind: str = "scale", amount: float = 0.1,
                      seed: int = 0, *, n_centres: int = 6, width: float = 0.5) -> np.ndarray:
    """A modified canonical shape (V, 3), same dtype as ``verts``:

    * ``"scale"``: scale about the centroid by ``1 + amount`` (``amount > -1``).
    * ``"nonrigid"``: add a smooth random displacement field, a sum of ``n_centres`` Gaussian RBFs
      centred on random vertices with random directions and width ``width`` x the RMS radius,
      rescaled so the largest vertex displacement is exactly ``amount`` mm (``amount >= 0``).
    * ``"pose"``: rotate by ``amount`` degrees about the vertical (+y) axis through the centroid
      (right-handed: positive turns +z towards +x).
    """
    v = _points(verts, "verts")
    dtype = np.asarray(verts).dtype if np.issubdtype(np.asarray(verts).dtype, np.floating) else np.float64
    if not np.isfinite(amount):
        raise ValueError(f"amount must be finite, got {amount}")
    c = v.mean(axis=0)
    if kind == "scale":
        if amount <= -1:
            raise ValueError(f"scale amount must be > -1 (factor 1 + amount > 0), got {amount}")
        out = c + (1.0 + amount) * (v - c)
    elif kind == "pose":
        t = np.deg2rad(amount)
        rot = np.array([[np.cos(t), 0.0, np.sin(t)], [0.0, 1.0, 0.0], [-np.sin(t), 0.0, np.cos(t)]])
        out = c + (v - c) @ rot.T
    elif kind == "nonrigid":
        if amount < 0:
            raise ValueError(f"nonrigid amount is a displacement magnitude in mm, must be >= 0, got {amount}")
        n_centres = _count(n_centres, "n_centres")
        if not width > 0:
            raise ValueError(f"width must be > 0, got {width}")
        rng = np.random.default_rng(seed)
        radius = np.sqrt(((v - c) ** 2).sum(axis=1).mean())
        if radius == 0 or amount == 0:
            return v.astype(dtype)
        centres = v[rng.choice(len(v), size=min(n_centres, len(v)), replace=False)]
        dirs = rng.normal(size=(len(centres), 3))
        dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
        d2 = ((v[:, None, :] - centres[None]) ** 2).sum(-1)                 # (V, n_centres)
        field = np.exp(-d2 / (2 * (width * radius) ** 2)) @ dirs
        out = v + amount * field / np.linalg.norm(field, axis=1).max()
    else:
        raise ValueError(f"kind must be 'scale', 'nonrigid' or 'pose', got {kind!r}")
    return out.astype(dtype)
