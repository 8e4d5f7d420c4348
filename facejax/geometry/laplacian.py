"""Laplacian surface deformation (Sorkine et al. 2004/2005) with positional, contour and
shape-preservation constraints, solved with one cached sparse Cholesky factor.

Energy (thesis Sec. 2.2.2, Eq. 2.2-2.3; weights ours), X the (V, 3) unknown positions::

    w_L ||L X - L X_ref||^2 + w_h sum_i ||x_h(i) - p_i||^2 + w_c ||S_c X - q||^2 + sum_i s_i ||x_i - y_i||^2

``L`` is the row-normalised cotangent Laplacian (differential coordinates in millimetres, so its weight
is comparable to positional weights), ``S_c`` a sparse selection of surface points (barycentric rows),
``s_i`` per-vertex shape-preservation weights towards ``y``. Hard handles are eliminated from the
system instead. The normal matrix depends only on the weights and the constraint *locations*, so
:func:`prepare` factorises it once and :func:`apply` solves for any targets, jit-compatible and
differentiable with respect to the targets (the factor's adjoint is another solve).
"""

from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp
import numpy as np
import scipy.sparse as sp
from jaxtyping import Array, Float, Int

from facejax import checks
from facejax.geometry import mesh as _mesh
from facejax.geometry import sparse as _sparse

__all__ = ["row_normalized_laplacian", "selection_matrix", "vertex_path_selection", "resample_polyline",
           "Deformer", "prepare", "apply", "apply_host", "deform"]


def row_normalized_laplacian(verts, faces, *, kind: str = "cotangent", min_weight: float = 1e-3) -> sp.csr_matrix:
    """``(L X)_i = x_i - sum_j (w_ij / sum_k w_ik) x_j`` (V, V) float64 CSR (row normalisation: our choice).

    ``kind="cotangent"``: ``w_ij = (cot a_ij + cot b_ij) / 2`` clamped to ``>= min_weight`` so obtuse
    triangles give no negative weights; ``kind="uniform"``: ``w_ij = 1``."""
    v = np.asarray(verts, np.float64)
    if kind == "cotangent":
        w = _mesh.cotangent_laplacian(v, faces).tocoo()
        off = w.row != w.col
        w = sp.coo_matrix((np.maximum(w.data[off], min_weight), (w.row[off], w.col[off])), shape=w.shape)
    elif kind == "uniform":
        w = _mesh.vertex_adjacency(faces, len(v)).astype(np.float64).tocoo()
    else:
        raise ValueError(f"kind must be 'cotangent' or 'uniform', got {kind!r}")
    w = w.tocsr()
    deg = np.asarray(w.sum(axis=1)).ravel()
    if np.any(deg <= 0):
        i = int(np.argmin(deg > 0))
        raise ValueError(f"vertex {i} has no neighbours: remove unreferenced vertices before building a Laplacian")
    return (sp.identity(len(v), format="csr") - sp.diags(1.0 / deg) @ w).tocsr()


def selection_matrix(faces, face_ids, bary, n_verts: int) -> sp.csr_matrix:
    """(K, V) rows that pick surface points ``sum_k bary[:, k] * x[faces[face_ids, k]]``."""
    f = np.asarray(faces)[np.asarray(face_ids)]
    b = np.asarray(bary, np.float64)
    k = len(f)
    return sp.csr_matrix((b.ravel(), (np.repeat(np.arange(k), 3), f.ravel())), shape=(k, n_verts))


def _arc_params(points):
    seg = np.linalg.norm(np.diff(points, axis=0), axis=1)
    s = np.r_[0.0, np.cumsum(seg)]
    if s[-1] <= 0:
        raise ValueError("a contour needs at least two distinct points")
    return s / s[-1]


def resample_polyline(points: Float[np.ndarray, "M 3"], n: int) -> np.ndarray:
    """``n`` points evenly spaced by normalised arc length along an open polyline (M, 3)."""
    p = np.asarray(points, np.float64)
    if p.ndim != 2 or p.shape[1] != 3 or len(p) < 2 or not np.isfinite(p).all():
        raise ValueError(f"a polyline must be finite (M >= 2, 3), got shape {p.shape}")
    s, t = _arc_params(p), np.linspace(0.0, 1.0, n)
    return np.stack([np.interp(t, s, p[:, d]) for d in range(3)], -1)


def vertex_path_selection(rest_verts, path: Int[np.ndarray, "P"], n: int) -> sp.csr_matrix:
    """(n, V) rows picking ``n`` points evenly spaced by arc length along a template vertex path
    (measured on the rest pose); each row has two non-zeros (a point on a path edge)."""
    v = np.asarray(rest_verts, np.float64)
    path = np.asarray(path)
    if path.ndim != 1 or len(path) < 2 or path.min() < 0 or path.max() >= len(v):
        raise ValueError(f"a vertex path needs >= 2 indices in [0, {len(v)}), got {path}")
    s, t = _arc_params(v[path]), np.linspace(0.0, 1.0, n)
    seg = np.clip(np.searchsorted(s, t, side="right") - 1, 0, len(path) - 2)
    a = (t - s[seg]) / np.maximum(s[seg + 1] - s[seg], 1e-12)
    rows = np.repeat(np.arange(n), 2)
    cols = np.stack([path[seg], path[seg + 1]], -1).ravel()
    return sp.csr_matrix((np.stack([1 - a, a], -1).ravel(), (rows, cols)), shape=(n, len(v)))


class Deformer(NamedTuple):
    """A factorised deformation system: everything :func:`apply` needs.

    ``free`` (Vf,) unknown vertices; ``hard`` (H,) eliminated hard handles; the soft handles,
    contour selections and weights are folded into the matrices below."""
    factor: _sparse.Factor
    free: np.ndarray
    hard: np.ndarray
    lap_rhs: sp.csr_matrix       # (Vf, V): w_L (L^T L)[free, :], applied to X_ref
    handle_rhs: sp.csr_matrix    # (Vf, Hs): w_h S_h^T restricted to free
    contour_rhs: sp.csr_matrix   # (Vf, K): w_c S_c^T restricted to free
    shape_rhs: sp.csr_matrix     # (Vf, V): diag(s) restricted to free
    hard_rhs: sp.csr_matrix      # (Vf, H): -A[free, hard]
    n_verts: int


def prepare(rest_verts, faces, *, handles=None, handle_weight: float = 100.0, hard_handles=None,
            contours=None, contour_weight: float = 100.0, laplacian_weight: float = 1.0,
            shape_weights=None, laplacian: sp.spmatrix | None = None, kind: str = "cotangent",
            factor_method: str = "auto") -> Deformer:
    """Build and factorise the deformation system on a rest mesh.

    handles: (Hs,) vertex indices with soft constraints (weight ``handle_weight``); hard_handles:
    (H,) vertices fixed exactly at their targets; contours: a (K, V) selection matrix
    (:func:`selection_matrix`, :func:`vertex_path_selection`, stacked with ``scipy.sparse.vstack``)
    weighted by ``contour_weight``; shape_weights: (V,) non-negative per-vertex weights pulling towards
    shape targets; laplacian: a precomputed (V, V) Laplacian (default: :func:`row_normalized_laplacian`);
    factor_method: :func:`facejax.geometry.sparse.factorize`'s ``method`` (the default factorises
    fastest; "cholespy" solves faster, for a deformer applied many dozens of times).
    """
    v = np.asarray(rest_verts, np.float64)
    _mesh.validate(v, faces)
    n = len(v)
    L = row_normalized_laplacian(v, faces, kind=kind) if laplacian is None else sp.csr_matrix(laplacian)
    if L.shape != (n, n):
        raise ValueError(f"laplacian must be ({n}, {n}), got {L.shape}")
    if laplacian_weight <= 0:
        raise ValueError(f"laplacian_weight must be > 0, got {laplacian_weight}")

    def indices(name, idx):
        idx = np.zeros(0, np.int64) if idx is None else np.asarray(idx, np.int64).ravel()
        if idx.size and (idx.min() < 0 or idx.max() >= n):
            raise ValueError(f"{name} indices must be in [0, {n}), got min {idx.min()} max {idx.max()}")
        return idx

    soft, hard = indices("handle", handles), indices("hard handle", hard_handles)
    if len(np.unique(hard)) != len(hard):
        raise ValueError("hard handles must be distinct vertices")
    Sh = sp.csr_matrix((np.ones(len(soft)), (np.arange(len(soft)), soft)), shape=(len(soft), n))
    Sc = sp.csr_matrix((0, n)) if contours is None else sp.csr_matrix(contours)
    if Sc.shape[1] != n:
        raise ValueError(f"contour selection must have {n} columns, got {Sc.shape}")
    s = np.zeros(n) if shape_weights is None else np.asarray(shape_weights, np.float64)
    if s.shape != (n,) or np.any(s < 0) or not np.isfinite(s).all():
        raise ValueError(f"shape_weights must be ({n},) finite and non-negative")
    LtL = (L.T @ L).tocsr()
    A = (laplacian_weight * LtL + handle_weight * (Sh.T @ Sh) + contour_weight * (Sc.T @ Sc) + sp.diags(s)).tocsr()
    free = np.setdiff1d(np.arange(n), hard)
    if len(free) == 0:
        raise ValueError("every vertex is a hard handle: nothing to solve")
    # without hard handles every vertex is free: skip the (large) row and column selections
    rows = (lambda M: M.tocsr()) if len(hard) == 0 else (lambda M: M.tocsr()[free])
    Af = rows(A)
    return Deformer(
        factor=_sparse.factorize(Af if len(hard) == 0 else Af[:, free], method=factor_method),
        free=free, hard=hard,
        lap_rhs=rows(laplacian_weight * LtL),
        handle_rhs=rows(handle_weight * Sh.T),
        contour_rhs=rows(contour_weight * Sc.T),
        shape_rhs=rows(sp.diags(s)),
        hard_rhs=(-Af[:, hard]).tocsr(),
        n_verts=n,
    )


def _matmul(mat: sp.csr_matrix, x):
    if mat.shape[1] == 0:
        return jnp.zeros((mat.shape[0],) + x.shape[1:], x.dtype)
    return _mesh.laplacian_apply(mat, x)


def _targets(d: Deformer, reference, handle_targets, hard_targets, contour_targets, shape_targets, xp, dtype):
    """Checked (reference, soft, hard, contour, shape) targets as ``xp`` arrays (jnp or np)."""
    ref = xp.asarray(reference) if dtype is None else xp.asarray(reference, dtype)
    if ref.shape != (d.n_verts, 3):
        raise ValueError(f"reference must be ({d.n_verts}, 3), got {ref.shape}")
    # One NaN/inf target makes every solved vertex NaN: name the first bad row (concrete arrays only).
    checks.finite(ref, "reference")

    def target(name, x, rows):
        x = xp.zeros((rows, 3), ref.dtype) if x is None else xp.asarray(x, ref.dtype)
        if x.shape != (rows, 3):
            raise ValueError(f"{name} must be ({rows}, 3), got {x.shape}")
        checks.finite(x, name)
        return x

    return (ref, target("handle_targets", handle_targets, d.handle_rhs.shape[1]),
            target("hard_targets", hard_targets, len(d.hard)),
            target("contour_targets", contour_targets, d.contour_rhs.shape[1]),
            ref if shape_targets is None else target("shape_targets", shape_targets, d.n_verts))


def _rhs(d: Deformer, matmul, ref, hs, hh, ct, st):
    return (matmul(d.lap_rhs, ref) + matmul(d.handle_rhs, hs) + matmul(d.contour_rhs, ct)
            + matmul(d.shape_rhs, st) + matmul(d.hard_rhs, hh))


def apply(d: Deformer, reference: Float[Array, "V 3"], *, handle_targets=None, hard_targets=None,
          contour_targets=None, shape_targets=None) -> Float[Array, "V 3"]:
    """Solve the prepared system: ``reference`` (V, 3) gives ``X_ref`` of the Laplacian term;
    targets: soft handles (Hs, 3), hard handles (H, 3), contour points (K, 3), shape targets (V, 3)
    (default: ``reference``). Jit-compatible and differentiable in all arrays. Raises ValueError naming
    the argument and row on a NaN/inf in ``reference`` or a target (one would make every vertex NaN);
    under ``jax.jit`` (or ``grad``) the arrays are traced and this check cannot run."""
    ref, hs, hh, ct, st = _targets(d, reference, handle_targets, hard_targets, contour_targets, shape_targets,
                                   jnp, None)
    x_free = _sparse.solve(d.factor, _rhs(d, _matmul, ref, hs, hh, ct, st))
    out = jnp.zeros((d.n_verts, 3), ref.dtype).at[d.free].set(x_free.astype(ref.dtype))
    return out.at[d.hard].set(hh) if len(d.hard) else out


def apply_host(d: Deformer, reference, *, handle_targets=None, hard_targets=None, contour_targets=None,
               shape_targets=None) -> np.ndarray:
    """:func:`apply` on the host in float64 numpy (no JAX dispatch, not differentiable): for host loops
    such as registration. NaN/inf in ``reference`` or a target raise ValueError like :func:`apply`."""
    ref, hs, hh, ct, st = _targets(d, reference, handle_targets, hard_targets, contour_targets, shape_targets,
                                   np, np.float64)
    out = np.zeros((d.n_verts, 3))
    out[d.free] = _sparse.solve_host(d.factor, _rhs(d, lambda m, x: m @ x, ref, hs, hh, ct, st))
    out[d.hard] = hh
    return out


def deform(rest_verts, faces, *, handles=None, handle_targets=None, hard_handles=None, hard_targets=None,
           contour_targets=None, shape_targets=None, reference=None, **prepare_kwargs) -> Float[Array, "V 3"]:
    """One-shot Laplacian deformation: :func:`prepare` (with ``prepare_kwargs``) then :func:`apply`, with
    ``reference`` defaulting to the rest pose (so the surface keeps its rest differential coordinates).
    NaN/inf in ``reference`` or a target raise ValueError like :func:`apply`."""
    d = prepare(rest_verts, faces, handles=handles, hard_handles=hard_handles, **prepare_kwargs)
    ref = jnp.asarray(rest_verts, jnp.float32) if reference is None else reference
    return apply(d, ref, handle_targets=handle_targets, hard_targets=hard_targets,
                 contour_targets=contour_targets, shape_targets=shape_targets)
