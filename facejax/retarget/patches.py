"""Patch layouts: overlapping surface patches for the local retargeting models (thesis Sec. 4.2.3; our construction).

A layout splits a template mesh into ``P`` disjoint **cores** and grows each core by ``R`` one-ring
layers (``overlap_rings``) into an overlapping **patch**:

1. ``P`` seeds by farthest-point sampling, then a few Lloyd (k-means-like) rounds that move each seed
   to the core vertex nearest its core's centroid, so cores come out compact and of similar size.
   ``method="sample"`` measures distance along the mesh (Dijkstra on the edge-length graph),
   ``method="uv"`` in UV space (use it when source and target share a UV layout, so both get the
   same patches: :func:`transfer_patch_layout`).
2. Every vertex takes the label of its nearest seed (multi-source Dijkstra, or nearest in UV).
   A disconnected piece of a core, or a core of fewer than ``min_core`` vertices, is merged into the
   largest neighbouring core, so ``P`` can end up a little below ``n_patches``.
3. Each core grows by ``R`` breadth-first one-ring layers; ``ring`` records the layer (0 = core).
4. Patches ``p`` and ``q`` are neighbours (``N(p)`` in Eq. 4.9) when a mesh edge joins their cores.

Everything is stored padded to the largest patch with a mask, so per-patch maths vmaps: see
:class:`PatchLayout`. Building is host-side (numpy / scipy.sparse.csgraph); :func:`gather`,
:func:`stitch_weights` and :func:`blend` are JAX and jit/vmap friendly.
"""

from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp
import numpy as np
import scipy.sparse as sp
from jaxtyping import Array, Float, Int
from scipy.sparse import csgraph
from scipy.spatial import cKDTree

from facejax import checks
from facejax.geometry import mesh as _mesh

__all__ = ["PatchLayout", "build_patch_layout", "layout", "transfer_patch_layout", "gather",
           "stitch_weights", "blend", "coverage", "adjacency", "patch_laplacian", "layout_colors",
           "METHODS"]

METHODS = ("sample", "uv")


class PatchLayout(NamedTuple):
    """Patches of a mesh with ``V`` vertices, padded to ``K`` = the largest patch size.

    ``index (P, K) int32``: the vertices of each patch, ascending, padded with 0;
    ``mask (P, K) bool``: True on real entries; ``ring (P, K) int8``: ring of each entry, 0 for core
    vertices and 1..R for grown ones (0 on padding);
    ``core (V,) int32``: the core (patch) each vertex belongs to: cores partition the vertices;
    ``seeds (P,) int32``: one vertex per core (its sampling site);
    ``pairs (E, 2) int32``: neighbouring patches ``p < q`` (cores joined by a mesh edge), sorted;
    ``shared (E, S) int32`` / ``shared_mask (E, S) bool``: the vertices that the two patches of each
    pair both contain, ascending, padded with 0 (empty when ``R = 0``).

    A NamedTuple of arrays, so it is a pytree and can be passed to jitted functions. The properties
    read concrete arrays (host side).
    """
    index: Int[Array, "P K"]
    mask: Array
    ring: Int[Array, "P K"]
    core: Int[Array, "V"]
    seeds: Int[Array, "P"]
    pairs: Int[Array, "E 2"]
    shared: Int[Array, "E S"]
    shared_mask: Array

    @property
    def n_patches(self) -> int:
        return self.index.shape[0]

    @property
    def n_verts(self) -> int:
        return self.core.shape[0]

    @property
    def sizes(self) -> np.ndarray:
        """(P,) number of vertices in each patch."""
        return np.asarray(self.mask).sum(1)

    @property
    def overlap_rings(self) -> int:
        """R, the number of rings the cores were grown by."""
        return int(np.asarray(self.ring).max(initial=0))


# ---------------------------------------------------------------------------------------------- checks

def _check_points(x, name: str, n: int | None, dim: int) -> np.ndarray:
    a = checks.require_concrete(x, name, "layouts are built on the host")
    return checks.points(a, name, n, dim).astype(np.float64)


# ------------------------------------------------------------------------------------------ building

def _edge_graph(verts: np.ndarray, e: np.ndarray) -> sp.csr_matrix:
    """Symmetric edge-length graph; a tiny floor keeps coincident vertices connected (csgraph drops
    zero-weight edges)."""
    n = len(verts)
    length = np.linalg.norm(verts[e[:, 0]] - verts[e[:, 1]], axis=1)
    length = np.maximum(length, 1e-9 * max(float(length.mean()), 1e-12))
    rows, cols = np.r_[e[:, 0], e[:, 1]], np.r_[e[:, 1], e[:, 0]]
    return sp.csr_matrix((np.r_[length, length], (rows, cols)), shape=(n, n))


def _fps_graph(graph: sp.csr_matrix, n: int, start: int) -> np.ndarray:
    """Farthest-point sampling of ``n`` vertices in graph distance. Each new seed only lowers distances
    that exceed the current maximum, so its Dijkstra is cut off there and stays local."""
    dist = csgraph.dijkstra(graph, indices=start)
    seeds = [start]
    for _ in range(n - 1):
        s = int(np.argmax(dist))
        limit = dist[s]
        seeds.append(s)
        dist = np.minimum(dist, csgraph.dijkstra(graph, indices=s, limit=limit))
    return np.asarray(seeds, np.int64)


def _fps_euclid(points: np.ndarray, n: int, start: int) -> np.ndarray:
    dist = np.sum((points - points[start]) ** 2, 1)
    seeds = [start]
    for _ in range(n - 1):
        s = int(np.argmax(dist))
        seeds.append(s)
        dist = np.minimum(dist, np.sum((points - points[s]) ** 2, 1))
    return np.asarray(seeds, np.int64)


def _voronoi(seeds, graph, uv_tree_points):
    """Label (index into ``seeds``) of each vertex's nearest seed: in graph distance, or in UV when
    ``uv_tree_points`` is given."""
    if uv_tree_points is not None:
        return cKDTree(uv_tree_points[seeds]).query(uv_tree_points)[1].astype(np.int64)
    _, _, src = csgraph.dijkstra(graph, indices=seeds, min_only=True, return_predecessors=True)
    lookup = np.full(graph.shape[0], -1, np.int64)
    lookup[seeds] = np.arange(len(seeds))
    return lookup[src]          # -1 where no seed is reachable (a mesh component without a seed)


def _nearest_to_centroid(points: np.ndarray, labels: np.ndarray, n: int) -> np.ndarray:
    """Per label, the vertex of that label nearest the label's centroid (of ``points``)."""
    count = np.bincount(labels, minlength=n).astype(np.float64)
    cen = np.stack([np.bincount(labels, points[:, k], minlength=n) for k in range(points.shape[1])], 1)
    cen /= np.maximum(count, 1)[:, None]
    d = np.sum((points - cen[labels]) ** 2, 1)
    order = np.lexsort((d, labels))              # by label, then distance
    first = np.r_[True, labels[order][1:] != labels[order][:-1]]
    out = np.full(n, -1, np.int64)
    out[labels[order][first]] = order[first]
    return out


def _repair(labels: np.ndarray, e: np.ndarray, n_labels: int, min_core: int) -> np.ndarray:
    """Merge disconnected core pieces and cores below ``min_core`` vertices into their largest
    neighbouring core (step 2 of the module docstring). Labels are not renumbered; labels may disappear."""
    labels = labels.copy()
    V = len(labels)
    both_u, both_v = np.r_[e[:, 0], e[:, 1]], np.r_[e[:, 1], e[:, 0]]
    for _ in range(100):
        same = labels[e[:, 0]] == labels[e[:, 1]]
        g = sp.csr_matrix((np.ones(int(same.sum())), (e[same, 0], e[same, 1])), shape=(V, V))
        n_comp, comp = csgraph.connected_components(g, directed=False)
        comp_size = np.bincount(comp, minlength=n_comp)
        comp_label = np.zeros(n_comp, np.int64)
        comp_label[comp] = labels
        label_size = np.bincount(labels, minlength=n_labels)
        order = np.lexsort((-comp_size, comp_label))
        main = np.zeros(n_comp, bool)
        main[order[np.r_[True, comp_label[order][1:] != comp_label[order][:-1]]]] = True
        good_label = label_size >= min_core
        bad = ~main | ~good_label[comp_label]
        if not bad.any():
            break
        # Candidate merges: an edge from a bad piece into the main piece of a good core.
        cu, cv = comp[both_u], comp[both_v]
        ok = bad[cu] & main[cv] & good_label[comp_label[cv]]
        if not ok.any():
            break                       # e.g. a tiny isolated mesh component: nothing to merge into
        cu, target = cu[ok], comp_label[cv[ok]]
        pick = np.lexsort((label_size[target], cu))   # per bad piece, largest target last
        last = np.r_[cu[pick][1:] != cu[pick][:-1], True]
        new = np.full(n_comp, -1, np.int64)
        new[cu[pick][last]] = target[pick][last]
        move = new[comp] >= 0
        labels[move] = new[comp][move]
    return labels


def _grow(core: np.ndarray, adj: sp.csr_matrix, n_patches: int, rings: int):
    """Patch membership after ``rings`` one-ring layers: CSR (P, V) with ring index + 1 as data."""
    V = len(core)
    reach = sp.csr_matrix((np.ones(V, np.int32), (core, np.arange(V))), shape=(n_patches, V))
    count = reach.copy()
    for _ in range(rings):
        reach = reach + reach @ adj
        reach.data[:] = 1                       # membership, not path counts
        count = count + reach
    count.sort_indices()
    # A vertex first reached at layer k is in layers k..R, so (R + 1) - count is its ring.
    count.data = (rings + 1 - count.data) + 1   # store ring + 1 so ring 0 is not an implicit zero
    return count


def _pad_rows(m: sp.csr_matrix):
    """CSR rows as padded (rows, K) index / value / mask arrays."""
    sizes = np.diff(m.indptr)
    K = max(int(sizes.max(initial=0)), 1)
    rows = np.repeat(np.arange(m.shape[0]), sizes)
    pos = np.arange(m.nnz) - m.indptr[rows]
    index = np.zeros((m.shape[0], K), np.int32)
    value = np.zeros((m.shape[0], K), m.data.dtype)
    mask = np.zeros((m.shape[0], K), bool)
    index[rows, pos], value[rows, pos], mask[rows, pos] = m.indices, m.data, True
    return index, value, mask


def _assemble(core: np.ndarray, seeds: np.ndarray, e: np.ndarray, n_verts: int, rings: int) -> PatchLayout:
    P = int(core.max()) + 1
    adj = sp.csr_matrix((np.ones(2 * len(e), np.int32), (np.r_[e[:, 0], e[:, 1]], np.r_[e[:, 1], e[:, 0]])),
                        shape=(n_verts, n_verts))
    member = _grow(core, adj, P, rings)
    index, ring1, mask = _pad_rows(member)
    ring = np.where(mask, ring1 - 1, 0).astype(np.int8)
    lu, lv = core[e[:, 0]], core[e[:, 1]]
    cross = lu != lv
    pairs = np.unique(np.stack([np.minimum(lu, lv)[cross], np.maximum(lu, lv)[cross]], 1), axis=0)
    pairs = pairs.reshape(-1, 2).astype(np.int32)
    rows = [member.indices[member.indptr[p]:member.indptr[p + 1]] for p in range(P)]
    shared_rows = [np.intersect1d(rows[p], rows[q], assume_unique=True) for p, q in pairs]
    S = max([len(s) for s in shared_rows] + [1])
    shared = np.zeros((len(pairs), S), np.int32)
    shared_mask = np.zeros((len(pairs), S), bool)
    for k, s in enumerate(shared_rows):
        shared[k, :len(s)], shared_mask[k, :len(s)] = s, True
    return PatchLayout(index, mask, ring, core.astype(np.int32), seeds.astype(np.int32), pairs,
                       shared, shared_mask)


def _compact(labels: np.ndarray, seeds: np.ndarray):
    """Renumber surviving labels 0..P-1 (in seed order); keep each core's seed if it still belongs to
    it, else take the core's first vertex."""
    used, core = np.unique(labels, return_inverse=True)
    new_seeds = seeds[used].copy()
    wrong = core[new_seeds] != np.arange(len(used))
    if wrong.any():
        first = np.full(len(used), -1, np.int64)
        first[core[::-1]] = np.arange(len(core))[::-1]
        new_seeds[wrong] = first[wrong]
    return core.astype(np.int64), new_seeds


def build_patch_layout(verts: Float[Array, "V 3"], faces: Int[Array, "F 3"], n_patches: int = 400,
                       overlap_rings: int = 6, *, method: str = "sample", uv: Float[Array, "V 2"] | None = None,
                       seed: int = 0, lloyd_iters: int = 3, min_core: int = 20) -> PatchLayout:
    """A patch layout of the mesh ``verts (V, 3)`` (mm; normally the neutral), ``faces (F, 3)``.

    ``n_patches``: number of seeds P (the result may have slightly fewer after merging, see the module
    docstring); ``overlap_rings``: R, one-ring layers grown around each core (6 in the thesis);
    ``method``: ``"sample"`` (farthest points and Voronoi cores in edge-length graph distance) or
    ``"uv"`` (in UV space; needs ``uv (V, 2)``); ``seed``: picks the first farthest-point sample, so a
    layout is deterministic for a seed; ``lloyd_iters``: centroid-relaxation rounds;
    ``min_core``: smallest core kept on its own (capped at a quarter of the mean core size
    ``V / n_patches``). Host-side; returns a :class:`PatchLayout`.
    """
    v = _check_points(verts, "verts", None, 3)
    V = v.shape[0]
    n_patches = checks.integer(n_patches, "n_patches", 1)
    overlap_rings = checks.integer(overlap_rings, "overlap_rings", 0)
    lloyd_iters = checks.integer(lloyd_iters, "lloyd_iters", 0)
    min_core = checks.integer(min_core, "min_core", 1)
    seed = checks.integer(seed, "seed", 0)
    if n_patches > V:
        raise ValueError(f"n_patches must be at most the vertex count {V}, got {n_patches}")
    if method not in METHODS:
        raise ValueError(f"method must be one of {METHODS}, got {method!r}")
    if method == "uv":
        if uv is None:
            raise ValueError("method='uv' needs uv (V, 2)")
        uvp = _check_points(uv, "uv", V, 2)
    elif uv is not None:
        raise ValueError("uv is only used with method='uv'; pass method='uv' or drop uv")
    e = _mesh.edges(_mesh.Mesh(np.asarray(v, np.float32), faces).faces).astype(np.int64)  # checks faces
    graph = _edge_graph(v, e)
    start = int(np.random.default_rng(seed).integers(V))
    if method == "sample":
        seeds = _fps_graph(graph, n_patches, start)
        labels = _voronoi(seeds, graph, None)
        if (labels < 0).any():   # mesh components without a seed: nearest seed in 3-D
            far = labels < 0
            labels[far] = cKDTree(v[seeds]).query(v[far])[1]
    else:
        seeds = _fps_euclid(uvp, n_patches, start)
        labels = _voronoi(seeds, None, uvp)
    pts = uvp if method == "uv" else v
    for _ in range(lloyd_iters):
        new = _nearest_to_centroid(pts, labels, n_patches)
        new = np.where(new >= 0, new, seeds)
        if np.array_equal(new, seeds):
            break
        seeds = new
        labels = _voronoi(seeds, graph if method == "sample" else None, uvp if method == "uv" else None)
        if (labels < 0).any():
            far = labels < 0
            labels[far] = cKDTree(v[seeds]).query(v[far])[1]
    # Cap the threshold at a quarter of the mean core size: on a coarse mesh with many patches a fixed
    # 20 would flag every core and merging would cascade into a few huge ones.
    labels = _repair(labels, e, n_patches, min(min_core, max(1, V // (4 * n_patches))))
    core, seeds = _compact(labels, seeds)
    return _assemble(core, seeds, e, V, overlap_rings)


layout = build_patch_layout   # short name used in the issue


def transfer_patch_layout(layout_src: PatchLayout, uv_src: Float[Array, "Vs 2"], uv_tgt: Float[Array, "Vt 2"],
                          faces_tgt: Int[Array, "F 3"], overlap_rings: int | None = None) -> PatchLayout:
    """The source layout carried to another topology through UV: every target vertex takes
    the core of the source vertex nearest in UV, disconnected pieces join a neighbouring core, and the
    cores are grown on the target mesh by ``overlap_rings`` (default: the source's R). Patch ``p`` of
    the result corresponds to patch ``p`` of the source. Raises if a core gets no target vertex."""
    P = layout_src.n_patches
    us = _check_points(uv_src, "uv_src", layout_src.n_verts, 2)
    ut = _check_points(uv_tgt, "uv_tgt", None, 2)
    R = layout_src.overlap_rings if overlap_rings is None else checks.integer(overlap_rings, "overlap_rings", 0)
    Vt = ut.shape[0]
    e = _mesh.edges(_mesh.Mesh(np.zeros((Vt, 3), np.float32), faces_tgt).faces).astype(np.int64)
    tree = cKDTree(us)
    labels = np.asarray(layout_src.core, np.int64)[tree.query(ut)[1]]
    labels = _repair(labels, e, P, 1)           # min_core = 1: connectivity only, never drop a core
    missing = np.setdiff1d(np.arange(P), labels)
    if len(missing):
        raise ValueError(f"{len(missing)} source patches (e.g. {missing[:5].tolist()}) get no target vertex; "
                         "the target mesh is too coarse for this layout")
    seeds = cKDTree(ut).query(us[np.asarray(layout_src.seeds)])[1]
    core, seeds = _compact(labels, seeds)
    return _assemble(core, seeds, e, Vt, R)


# ------------------------------------------------------------------------------------------ JAX maths

def gather(lay: PatchLayout, values: Float[Array, "V ..."]) -> Float[Array, "P K ..."]:
    """Per-vertex ``values (V, ...)`` restricted to every patch: (P, K, ...), zero on padding."""
    values = jnp.asarray(values)
    if values.shape[:1] != (lay.core.shape[0],):
        raise ValueError(f"values must have a leading axis of {lay.core.shape[0]} vertices, got {values.shape}")
    out = values[jnp.asarray(lay.index)]
    m = jnp.asarray(lay.mask).reshape(lay.mask.shape + (1,) * (values.ndim - 1))
    return jnp.where(m, out, jnp.zeros((), out.dtype))


def stitch_weights(lay: PatchLayout, mode: str = "ring") -> Float[Array, "P K"]:
    """Blending weight of each patch entry (0 on padding). ``"ring"`` (our choice): ``1 - ring / (R + 1)``, a
    linear fall-off across the overlap so seams stay smooth; ``"uniform"``: 1."""
    mask = jnp.asarray(lay.mask)
    if mode == "uniform":
        return mask.astype(jnp.float32)
    if mode != "ring":
        raise ValueError(f"mode must be 'ring' or 'uniform', got {mode!r}")
    ring = jnp.asarray(lay.ring).astype(jnp.float32)
    R = jnp.max(jnp.where(mask, ring, 0.0))
    return jnp.where(mask, 1.0 - ring / (R + 1.0), 0.0)


def blend(lay: PatchLayout, patch_values: Float[Array, "P K ..."], weights: str | Float[Array, "P K"] = "ring"
          ) -> Float[Array, "V ..."]:
    """Blend per-patch values (P, K, ...) back into one per-vertex array (V, ...): the weighted average
    over the patches that contain each vertex. ``weights``: ``"ring"``, ``"uniform"`` (see
    :func:`stitch_weights`) or an explicit (P, K) array >= 0, positive somewhere on every vertex."""
    patch_values = jnp.asarray(patch_values)
    if patch_values.shape[:2] != tuple(lay.index.shape):
        raise ValueError(f"patch_values must start with (P, K) = {tuple(lay.index.shape)}, got {patch_values.shape}")
    w = stitch_weights(lay, weights) if isinstance(weights, str) else jnp.asarray(weights) * jnp.asarray(lay.mask)
    if w.shape != tuple(lay.index.shape):
        raise ValueError(f"weights must have shape {tuple(lay.index.shape)}, got {w.shape}")
    V, tail = lay.core.shape[0], patch_values.shape[2:]
    idx = jnp.asarray(lay.index).reshape(-1)
    wv = w.astype(patch_values.dtype).reshape((-1,) + (1,) * len(tail))
    num = jnp.zeros((V,) + tail, patch_values.dtype).at[idx].add(wv * patch_values.reshape((-1,) + tail))
    den = jnp.zeros((V,), patch_values.dtype).at[idx].add(wv.reshape(-1))
    return num / den.reshape((V,) + (1,) * len(tail))


# ------------------------------------------------------------------------------------- host helpers

def coverage(lay: PatchLayout) -> np.ndarray:
    """(V,) int: how many patches contain each vertex (|P(v)|)."""
    return np.bincount(np.asarray(lay.index)[np.asarray(lay.mask)], minlength=lay.n_verts)


def adjacency(lay: PatchLayout) -> sp.csr_matrix:
    """Symmetric (P, P) 0/1 CSR patch adjacency from ``pairs`` (N(p) of Eq. 4.9), empty diagonal."""
    p = np.asarray(lay.pairs)
    P = lay.n_patches
    a = sp.csr_matrix((np.ones(2 * len(p), np.int8), (np.r_[p[:, 0], p[:, 1]], np.r_[p[:, 1], p[:, 0]])),
                      shape=(P, P))
    a.sort_indices()
    return a


def patch_laplacian(lay: PatchLayout) -> sp.csr_matrix:
    """(P, P) float64 CSR graph Laplacian of the patch adjacency, degree minus adjacency (positive
    semi-definite): ``a^T L a = sum over pairs (a_p - a_q)^2``."""
    a = adjacency(lay).astype(np.float64)
    return sp.csr_matrix(sp.diags(np.asarray(a.sum(1)).ravel()) - a)


_PALETTE = np.array([[0.90, 0.25, 0.20], [0.20, 0.55, 0.90], [0.30, 0.75, 0.30], [0.95, 0.75, 0.15],
                     [0.65, 0.35, 0.80], [0.15, 0.75, 0.75], [0.95, 0.50, 0.70], [0.55, 0.40, 0.25],
                     [0.60, 0.80, 0.20], [0.95, 0.55, 0.15], [0.40, 0.40, 0.75], [0.75, 0.75, 0.75]])


def layout_colors(lay: PatchLayout, mode: str = "core") -> Float[np.ndarray, "V 3"]:
    """Per-vertex linear-RGB colours (V, 3) in [0, 1] for a layout figure (e.g. with
    :func:`facejax.render.preview.render` as ``albedo``). ``"core"``: each core one colour from a
    12-colour palette, chosen greedily so neighbouring cores differ (a colour repeats only if a core
    has 12 or more neighbours); ``"coverage"``: a dark-to-bright ramp over |P(v)|, so overlaps show."""
    if mode == "coverage":
        c = coverage(lay).astype(np.float64)
        x = (c - c.min()) / max(c.max() - c.min(), 1.0)
        return np.stack([0.15 + 0.8 * x, 0.1 + 0.75 * x ** 2, 0.45 - 0.3 * x], 1)
    if mode != "core":
        raise ValueError(f"mode must be 'core' or 'coverage', got {mode!r}")
    a = adjacency(lay)
    colour = np.full(lay.n_patches, -1, np.int64)
    for p in np.argsort(-np.diff(a.indptr), kind="stable"):   # most-connected first
        taken = set(colour[a.indices[a.indptr[p]:a.indptr[p + 1]]].tolist())
        free = [k for k in range(len(_PALETTE)) if k not in taken]
        colour[p] = free[0] if free else p % len(_PALETTE)
    return _PALETTE[colour[np.asarray(lay.core)]]
