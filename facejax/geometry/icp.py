"""Iterative closest points: correspondences with validity masks, rigid ICP, and one non-rigid step.

Correspondences are found on the host (libigl's AABB tree for meshes, a KD-tree for point clouds) and
weighted (thesis Sec. 2.2.2; our form): ``c_i = exp(-d_i^2 / (2 sigma^2)) * max(0, n_i . n_k) * k_i`` with
``sigma = d_max / 2`` and ``k_i`` the target's confidence at the match (1 unless given); a match is rejected when ``d_i > d_max``, ``n_i . n_k < tau_n``, or either end is
invalid (source mask; target vertices flagged invalid, e.g. low scan confidence, inner mouth and eyes,
or on a hole / scan boundary). Units are millimetres.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
import scipy.sparse as sp
from jaxtyping import Float
from scipy.spatial import cKDTree

from facejax.geometry import mesh as _mesh
from facejax.geometry import rigid as _rigid
from facejax.geometry import sparse as _sparse

__all__ = ["Target", "Matches", "Gram", "CLOUD_REACH", "make_target", "make_gram", "match", "reweight", "rigid_icp",
           "nonrigid_step"]


CLOUD_REACH = 2.0    # a point-cloud match's largest offset along the cloud's tangent plane, in cloud spacings


class Target(NamedTuple):
    """What correspondences are searched on: an AABB ``index`` of the target mesh (or, for a point
    cloud, None and a KD-tree ``cloud``), its unit vertex ``normals`` (Vt, 3), and ``valid`` (Vt,) bool
    (False on invalid and, for a mesh, boundary vertices); for a cloud, ``spacing`` is its median
    nearest-neighbour distance (mm); ``confidence`` (Vt,) in [0, 1] or None (all 1): each vertex's
    weight on the matches that land next to it."""
    index: object
    normals: np.ndarray
    valid: np.ndarray
    cloud: cKDTree | None = None
    spacing: float | None = None
    confidence: np.ndarray | None = None


class Matches(NamedTuple):
    """Per source point: matched target ``points`` (n, 3), target ``normals`` (n, 3), ``weights`` (n,)
    (0 = rejected) and ``distance`` (n,); invalid source points are not searched (zero point and
    normal, infinite distance, weight 0). ``confidence`` (n,): the target's confidence at each match
    (None: the target has none), a factor of ``weights`` that :func:`reweight` keeps."""
    points: np.ndarray
    normals: np.ndarray
    weights: np.ndarray
    distance: np.ndarray
    confidence: np.ndarray | None = None


def make_target(verts: Float[np.ndarray, "Vt 3"], faces, valid=None, *, normals=None, confidence=None,
                exclude_boundary: bool = True) -> Target:
    """Prepare a target (e.g. a scan) for repeated :func:`match` calls: a mesh (``faces`` (Ft, 3)) or a
    point cloud (``faces=None``, with unit ``normals`` (Vt, 3), which a cloud cannot give itself).
    ``valid`` (Vt,) bool marks usable vertices; for a mesh with ``exclude_boundary``, vertices on holes
    and the scan border are invalid too, since closest points there slide along the border instead of
    matching real surface (a cloud has no known border: mask it in ``valid``). ``confidence`` (Vt,) in
    [0, 1]: a scanner's per-vertex confidence, a weight on the matches next to each vertex (interpolated
    over the matched triangle; a cloud: the nearest point's) instead of a cut-off: low-confidence
    surface still pulls, weakly, so a region seen only at grazing angles is not left without matches."""
    v = np.asarray(verts, np.float64)
    if faces is None:
        if v.ndim != 2 or v.shape[1] != 3 or len(v) == 0 or not np.isfinite(v).all():
            raise ValueError(f"a point-cloud target must be finite (Vt >= 1, 3), got shape {v.shape}")
        if normals is None:
            raise ValueError("a point-cloud target (faces=None) needs its unit normals: pass normals=(Vt, 3)")
        n = np.asarray(normals, np.float64)
        if n.shape != v.shape or not np.isfinite(n).all():
            raise ValueError(f"normals must be finite and match the points' shape {v.shape}, got {n.shape}")
        length = np.linalg.norm(n, axis=1, keepdims=True)
        if (length < 1e-12).any():
            raise ValueError(f"normal {int(np.argmax(length[:, 0] < 1e-12))} is zero: every point needs a direction")
        n = n / length
    else:
        if normals is not None:
            raise ValueError("normals are taken from a target mesh itself; pass normals only for a point cloud "
                             "(faces=None)")
        _mesh.validate(v, faces)
    ok = np.ones(len(v), bool) if valid is None else np.asarray(valid, bool).copy()
    if ok.shape != (len(v),):
        raise ValueError(f"valid must be ({len(v)},), got {ok.shape}")
    if faces is not None and exclude_boundary:
        ok[_mesh.boundary_vertices(np.asarray(faces))] = False
    if not ok.any():
        raise ValueError("the target has no valid vertex")
    conf = None
    if confidence is not None:
        conf = np.asarray(confidence, np.float64)
        if conf.shape != (len(v),) or not np.isfinite(conf).all() or conf.min() < 0.0 or conf.max() > 1.0:
            raise ValueError(f"confidence must be ({len(v)},) with values in [0, 1], got shape {conf.shape}"
                             + (f", range [{conf.min():.3g}, {conf.max():.3g}]" if conf.size else ""))
    if faces is None:
        tree = cKDTree(v)
        spacing = float(np.median(tree.query(v, k=2)[0][:, 1])) if len(v) > 1 else 0.0
        return Target(None, n, ok, tree, spacing, conf)
    normals = np.asarray(_mesh.vertex_normals(v, np.asarray(faces)), np.float64)
    return Target(_mesh.surface_index(_mesh.Mesh(v, faces)), normals, ok, confidence=conf)


def _weights(src_normals, tgt_normals, dist, ok, d_max, tau_n):
    cos = np.sum(src_normals * tgt_normals, axis=1) if src_normals is not None else np.ones(len(dist))
    ok = ok & (dist <= d_max) & (cos >= tau_n)
    w = np.zeros(len(dist))
    if np.isfinite(d_max):
        sigma = d_max / 2.0
        w[ok] = np.exp(-dist[ok] ** 2 / (2 * sigma ** 2))
    else:   # no distance limit: no distance fall-off either
        w[ok] = 1.0
    return w * np.maximum(cos, 0.0)


def _check_source(points, normals, valid):
    p = np.asarray(points, np.float64)
    if p.ndim != 2 or p.shape[1] != 3 or not np.isfinite(p).all():
        raise ValueError(f"source points must be finite (n, 3), got shape {p.shape}")
    n = None if normals is None else np.asarray(normals, np.float64)
    if n is not None and n.shape != p.shape:
        raise ValueError(f"source normals must match the points' shape {p.shape}, got {n.shape}")
    ok = np.ones(len(p), bool) if valid is None else np.asarray(valid, bool)
    if ok.shape != (len(p),):
        raise ValueError(f"source valid mask must be ({len(p)},), got {ok.shape}")
    return p, n, ok


def match(points, target: Target, *, normals=None, valid=None, d_max: float = 10.0, tau_n: float = 0.5) -> Matches:
    """Closest points on the target surface for source ``points`` (n, 3) with optional unit ``normals``
    and ``valid`` mask; a match counts only if all three vertices of the target triangle are valid. On a
    point-cloud target, the closest point of the tangent plane at the nearest cloud point (with that
    point's normal); a match counts if the cloud point is valid and the source point lies over the cloud: its offset along the cloud's tangent plane at most
    :data:`CLOUD_REACH` spacings (a point over a hole or past the cloud's edge is nearest to the rim,
    far to the side: the cloud's version of a mesh's border test)."""
    p, n, ok = _check_source(points, normals, valid)
    if target.cloud is not None:
        rows = np.flatnonzero(ok)
        points_, normals_ = np.zeros_like(p), np.zeros_like(p)
        dist, good = np.full(len(p), np.inf), np.zeros(len(p), bool)
        idx = target.cloud.query(p[rows])[1]
        nq = target.normals[idx]
        r = target.cloud.data[idx] - p[rows]
        along = np.sum(r * nq, 1, keepdims=True)
        # the closest point of the cloud's tangent plane at the nearest point stands in for the closest
        # surface point (off by curvature x spacing^2), not the sample itself (off by up to half a spacing)
        points_[rows], normals_[rows], dist[rows] = p[rows] + along * nq, nq, np.abs(along[:, 0])
        good[rows] = target.valid[idx] & (np.linalg.norm(r - along * nq, axis=1) <= CLOUD_REACH * target.spacing)
        conf = None
        if target.confidence is not None:
            conf = np.zeros(len(p))
            conf[rows] = target.confidence[idx]
        return _matches(points_, normals_, dist, good, conf, n, d_max, tau_n)
    # only valid source points are searched (invalid ones get weight 0 and distance inf)
    rows = np.flatnonzero(ok)
    loc = _mesh.locate(p[rows], target.index)
    tri = target.index.faces[loc.face_ids]
    tn = np.einsum("kj,kjd->kd", loc.bary, target.normals[tri])
    tn /= np.maximum(np.linalg.norm(tn, axis=1, keepdims=True), 1e-12)
    points_, normals_ = np.zeros_like(p), np.zeros_like(p)
    dist, good = np.full(len(p), np.inf), np.zeros(len(p), bool)
    points_[rows], normals_[rows], dist[rows] = loc.points, tn, loc.distance
    good[rows] = target.valid[tri].all(axis=1)
    conf = None
    if target.confidence is not None:
        conf = np.zeros(len(p))
        conf[rows] = np.einsum("kj,kj->k", loc.bary, target.confidence[tri])
    return _matches(points_, normals_, dist, good, conf, n, d_max, tau_n)


def _matches(points, normals, dist, good, conf, src_normals, d_max, tau_n) -> Matches:
    w = _weights(src_normals, normals, dist, good, d_max, tau_n)
    return Matches(points, normals, w if conf is None else w * conf, dist, conf)


def reweight(matches: Matches, *, normals=None, valid=None, d_max: float = 10.0, tau_n: float = 0.5) -> Matches:
    """The weights :func:`match` would give the same correspondences under other source ``normals``,
    ``valid`` mask, ``d_max`` and ``tau_n``. ``matches`` must come from an unrestricted search of the
    same points (``d_max=inf``, ``tau_n <= -1``, no normals), so its nonzero weights mark exactly the
    matches whose target triangle is valid (and, with a confidence, nonzero there); no closest-point
    query is repeated. The target's confidence at each match stays a factor of the new weights."""
    good = matches.weights > 0
    if valid is not None:
        good = good & np.asarray(valid, bool)
    n = None if normals is None else np.asarray(normals, np.float64)
    w = _weights(n, matches.normals, matches.distance, good, d_max, tau_n)
    return matches._replace(weights=w if matches.confidence is None else w * matches.confidence)


def _point_to_plane_rigid(p, q, nq, w):
    """Small-angle linearised point-to-plane rigid step (Low 2004): (R, t)."""
    a = np.concatenate([np.cross(p, nq), nq], axis=1)            # (n, 6)
    b = np.sum((q - p) * nq, axis=1)
    A = (a * w[:, None]).T @ a + 1e-9 * np.eye(6)
    x = np.linalg.solve(A, (a * w[:, None]).T @ b)
    R = np.asarray(_rigid.rotvec_to_matrix(x[:3]), np.float64)
    return R, x[3:]


def rigid_icp(points, target: Target, *, normals=None, valid=None, iterations: int = 30,
              point_to_plane: bool = True, d_max: float = 20.0, tau_n: float = 0.0, tol: float = 1e-6,
              init=None):
    """Rigid ICP aligning source ``points`` (n, 3) to ``target``: returns ``(R, t, history)`` with
    ``target ~ points @ R.T + t`` and per-iteration mean weighted distance and match count."""
    p0, n0, ok = _check_source(points, normals, valid)
    R = np.eye(3) if init is None else np.asarray(init[0], np.float64)
    t = np.zeros(3) if init is None else np.asarray(init[1], np.float64)
    history = []
    for _ in range(iterations):
        p = p0 @ R.T + t
        n = None if n0 is None else n0 @ R.T
        m = match(p, target, normals=n, valid=ok, d_max=d_max, tau_n=tau_n)
        used = m.weights > 0
        if used.sum() < 6:
            raise ValueError(f"rigid ICP found only {int(used.sum())} valid matches; "
                             "increase d_max or start closer")
        history.append({"mean_distance": float(np.average(m.distance[used], weights=m.weights[used])),
                        "matches": int(used.sum())})
        if point_to_plane:
            dR, dt = _point_to_plane_rigid(p[used], m.points[used], m.normals[used], m.weights[used])
        else:
            dR, dt = (np.asarray(a, np.float64) for a in _rigid.kabsch(p[used], m.points[used], m.weights[used]))
        R, t = dR @ R, dR @ t + dt
        if np.linalg.norm(dt) < tol and abs(np.trace(dR) - 3.0) < tol:
            break
    return R, t, history


POINT_TO_PLANE_SOLVES = (False, True, "projected")


class Gram(NamedTuple):
    """``L^T L`` of a Laplacian ``L`` (V, V) for repeated :func:`nonrigid_step` calls: the CSR
    ``matrix`` (V, V) and ``diagonal`` (V,) int, the positions of its diagonal entries in
    ``matrix.data`` (None when it does not store its whole diagonal). Build it with :func:`make_gram`."""
    matrix: sp.csr_matrix
    diagonal: np.ndarray | None


def make_gram(laplacian: sp.spmatrix) -> Gram:
    """The :class:`Gram` of ``laplacian`` (V, V): build it once per Laplacian (its sparsity pattern
    fixes ``diagonal``) and pass it to every :func:`nonrigid_step` as ``laplacian_gram``."""
    L = sp.csr_matrix(laplacian)
    if L.ndim != 2 or L.shape[0] != L.shape[1]:
        raise ValueError(f"laplacian must be square (V, V), got {L.shape}")
    G = (L.T @ L).tocsr()
    rows = np.repeat(np.arange(G.shape[0]), np.diff(G.indptr))
    on_diag = np.flatnonzero(G.indices == rows)
    return Gram(G, on_diag if len(on_diag) == G.shape[0] else None)


def _gram_plus_diagonal(gram: Gram, w: float, d: np.ndarray) -> sp.csr_matrix:
    """``w G + diag(d)`` for ``G = gram.matrix``: where G stores its whole diagonal (a Laplacian's Gram
    matrix does) one pass over G's values instead of a sparse sum, which runs every ICP step."""
    G, on_diag = gram
    if on_diag is None:
        return (w * G + sp.diags(d)).tocsr()
    out = sp.csr_matrix((w * G.data, G.indices, G.indptr), shape=G.shape)
    out.data[on_diag] += d[G.indices[on_diag]]
    return out


def nonrigid_step(X, matches: Matches, laplacian: sp.spmatrix, reference, *, w_icp: float = 1.0,
                  w_laplacian: float = 1.0, point_to_plane: bool | str = False, landmarks=None,
                  landmark_targets=None, w_landmarks: float = 10.0, shape_mask=None, shape_targets=None,
                  w_shape: float = 0.0, laplacian_gram: Gram | None = None,
                  solver: _sparse.WarmSolver | None = None,
                  preconditioner_weights: tuple[float, float] | None = None) -> np.ndarray:
    """One linear solve of the non-rigid ICP energy (thesis Sec. 2.2.2, Eq. 2.2-2.3) for template positions
    ``X`` (V, 3): ICP + Laplacian ``||L X - L reference||^2`` + landmarks + shape preservation on
    ``shape_mask``. Returns (V, 3).

    point_to_plane: ``False`` point-to-point (a V x V system shared by x, y, z); ``True`` exact
    point-to-plane (a 3V x 3V system, ``c n n^T`` blocks couple x, y, z per vertex); ``"projected"``
    point-to-point towards ``q_i = x_i + n n^T (p_i - x_i)``, the current vertex projected onto the
    target's tangent plane. Since ``||x - q||^2 = (n^T (x - p))^2 + ||P_t (x - x_i)||^2`` this is the
    point-to-plane energy plus an equally weighted proximal term on tangential motion: the fixed points
    (``x = x_i``) are those of point-to-plane and the system is the V x V one, about 10x cheaper to
    factorise than the 3V x 3V one at 10k vertices. A step slides less far: repeated steps contract
    the tangential gap to the exact solution by about ``c / (c + regulariser)`` each, so where the
    regulariser is weak they are stiffer tangentially than exact point-to-plane. In the 10k-vertex
    registration benchmark both give the same mean error to 1e-3 mm (``benchmarks/registration.py``).
    laplacian_gram: :func:`make_gram` of ``laplacian``, built once and passed to every step (default:
    built here); solver: a :class:`facejax.geometry.sparse.WarmSolver` reused across steps (V x V
    forms) instead of a fresh factorisation per step;
    preconditioner_weights: ``(w_laplacian, w_shape)`` at which that solver builds the matrix it
    factorises when it needs a new factor (default this step's weights), e.g. the middle of the
    coming steps' weights, so one factor preconditions them all well.
    """
    X = np.asarray(X, np.float64)
    V = len(X)
    L = sp.csr_matrix(laplacian)
    c = np.asarray(matches.weights, np.float64)
    if c.shape != (V,) or L.shape != (V, V):
        raise ValueError(f"matches and laplacian must be for {V} vertices, got {c.shape} and {L.shape}")
    if point_to_plane not in POINT_TO_PLANE_SOLVES:
        raise ValueError(f"point_to_plane must be one of {POINT_TO_PLANE_SOLVES}, got {point_to_plane!r}")
    gram = make_gram(L) if laplacian_gram is None else laplacian_gram
    if not isinstance(gram, Gram):
        raise ValueError(f"laplacian_gram must be make_gram(laplacian), got {type(gram).__name__}")
    if gram.matrix.shape != (V, V):
        raise ValueError(f"laplacian_gram must be for {V} vertices, got {gram.matrix.shape}")
    LtL = gram.matrix
    rhs = w_laplacian * (LtL @ np.asarray(reference, np.float64))
    diag = np.zeros(V)
    if landmarks is not None:
        lm_rows = np.asarray(landmarks, np.int64)
        lt = np.asarray(landmark_targets, np.float64)
        if lt.shape != (len(lm_rows), 3) or not np.isfinite(lt).all():
            raise ValueError(f"landmark_targets must be finite ({len(lm_rows)}, 3)")
        if lm_rows.size and (lm_rows.min() < 0 or lm_rows.max() >= V):
            raise ValueError(f"landmark indices must be in [0, {V})")
        np.add.at(diag, lm_rows, w_landmarks)
        np.add.at(rhs, lm_rows, w_landmarks * lt)
    sm = np.zeros(V, bool) if shape_mask is None else np.asarray(shape_mask, bool)
    if w_shape > 0 and sm.any():
        rhs[sm] += w_shape * np.asarray(shape_targets, np.float64)[sm]
    diag_fixed = diag                  # landmarks: the part that does not follow the schedule
    diag = diag_fixed + (w_shape * sm if w_shape > 0 else 0.0)
    if point_to_plane is True:
        nk = matches.normals
        blocks = (w_icp * c)[:, None, None] * nk[:, :, None] * nk[:, None, :]      # (V, 3, 3) c n n^T
        rows = np.repeat(np.arange(V) * 3, 9) + np.tile(np.repeat(np.arange(3), 3), V)
        cols = np.repeat(np.arange(V) * 3, 9) + np.tile(np.tile(np.arange(3), 3), V)
        B = sp.csr_matrix((blocks.ravel(), (rows, cols)), shape=(3 * V, 3 * V))
        A = sp.kron(w_laplacian * LtL + sp.diags(diag), sp.identity(3)) + B
        b = rhs.reshape(-1) + np.einsum("vij,vj->vi", blocks, matches.points).reshape(-1)
        return _sparse.solve_host(_sparse.factorize(A.tocsr(), check=False), b).reshape(V, 3)
    q = matches.points
    if point_to_plane == "projected":
        n = matches.normals
        q = X + n * np.sum((q - X) * n, axis=1, keepdims=True)
    A = _gram_plus_diagonal(gram, w_laplacian, diag + w_icp * c)
    rhs += (w_icp * c)[:, None] * q
    if solver is not None:
        wl, ws = (w_laplacian, w_shape) if preconditioner_weights is None else preconditioner_weights
        return solver(A, rhs, X, preconditioner=lambda: _gram_plus_diagonal(gram, wl, diag_fixed + ws * sm + w_icp * c))
    return _sparse.solve_host(_sparse.factorize(A, check=False), rhs)
