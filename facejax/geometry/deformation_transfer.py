"""Deformation transfer (Sumner & Popović 2004) between meshes in one-to-one correspondence.

A source mesh is given at rest and deformed (one pose or K poses); a target mesh with the same
topology (same ``faces``, vertex ``i`` of one corresponds to vertex ``i`` of the other) is given at
rest. The target is deformed so that each of its triangles undergoes the source triangle's
deformation gradient::

    target_deformed = transfer(source_rest, source_deformed, target_rest, faces)      # (K, V, 3) or (V, 3)

    T = prepare(target_rest, faces)              # factorise once per target (and anchors, mask)
    for poses in batches:
        out = T(source_rest, poses)              # one batched solve per call, no refactorisation

**Source gradients** (the paper's Eq. 1-3, computed on the host in float64). For triangle j with
corners v1, v2, v3, the paper's fourth vertex ``v4 = v1 + (e1 x e2) / sqrt(|e1 x e2|)`` (``e1 = v2 -
v1``, ``e2 = v3 - v1``) is built on the rest and on the deformed source, and ``Q_j = Ṽ V⁻¹`` with
``V = [e1, e2, v4 - v1]`` (rest) and ``Ṽ`` the same on the deformed source. A deformed source
triangle of exactly zero area gets ``v4 = v1``, the continuous limit (``|e1 x e2| / sqrt|e1 x e2| =
sqrt|e1 x e2| -> 0``), so collapsing triangles are allowed; a zero-area *rest* triangle has no
``V⁻¹`` and is an error. :func:`deformation_gradients` returns these ``Q``.

**Target solve.** With ``x`` the unknown deformed target vertices, minimise ``sum_j ||T_j(x) -
Q_j||_F²`` (unweighted, as in the paper). The deformed target's fourth vertices are free in the
paper; each appears in one term only, through ``T_j``'s action on the rest normal, and can match
``Q_j``'s action there exactly, so eliminating them leaves the in-plane part:
``T_j(x) = [x2 - x1, x3 - x1] W⁺`` with ``W = [e1, e2]`` (3, 2) of the *target rest* triangle and
``W⁺ = (WᵀW)⁻¹Wᵀ`` its pseudo-inverse (the "2-edge pseudo-inverse" form; the fourth vertex drops
out, Botsch et al. 2006). ``T_j(x) = sum_c x_c g_cᵀ`` where ``g_c`` (the corner's row of ``[-1 -1;
1 0; 0 1] W⁺``) is the gradient of the corner's hat function, so each coordinate d solves the same
least-squares problem ``D x_d = q_d`` with ``D`` (3F, V) the per-triangle gradient operator and
``q_d`` stacking the rows ``Q_j[d, :]`` (their component along the target normal is orthogonal to
``D``'s range and drops out of the normal equations). The normal matrix ``DᵀD`` (the cotangent
Laplacian with each triangle divided by its area) depends only on the target rest mesh, so
:func:`prepare` factorises ``DᵀD + w SᵀS`` (anchors below) once with CHOLMOD
(:func:`facejax.geometry.sparse.factorize`, i.e. ``cholespy.CholeskySolverD``) and every call solves
all K poses and 3 coordinates as one (n, 3K) right-hand side.

**Anchors.** ``DᵀD`` has each connected component's translation as its null space. ``anchors``
(indices) adds ``w sum_a ||x_a - p_a||²`` with ``p_a = target_rest[a] + (source_deformed -
source_rest)[a]`` (the anchor follows the source's displacement), ``w = anchor_weight *
mean(diag(DᵀD))``: a scale-free weight (both terms are in 1/length², so the result does not change
when all meshes are scaled). ``diag(DᵀD)_i`` is the stiffness holding vertex i to its neighbours,
so the default ``anchor_weight = 1e3`` holds an anchor about 1000x harder than the mesh pulls it
away: where several anchors disagree with the gradients, each ends within about 0.1% of its
disagreement (measured on icospheres of 642 and 10,242 vertices with 10 random anchors: at most
0.09%, falling as 1/anchor_weight), while the condition number grows only by that factor (about
1.4e6 on the 642-vertex sphere, so the float64 solve keeps 9 or more digits). With one anchor per component the weight
does not matter: the anchor then only removes the translation and lands on its target exactly.
Every connected component of the solved faces needs an anchor: with explicit ``anchors`` a
component without one is a ``ValueError`` (it names the component's size and a vertex in it). With
``anchors=None`` every component is pinned at its *least-moving* vertex, the one with the smallest
``|source_deformed - source_rest|`` (lowest index on ties), chosen per pose; since a single pin only
fixes the translation this is done exactly, by translating each component of one solve, without a
new factorisation.

**Other vertices.** Vertices referenced by no (active) face are not in the solve and come back as
``target_rest + (source_deformed - source_rest)``. ``mask`` (F,) bool keeps only those triangles in
the energy (and in the connectivity that the anchor rule uses).

**Degenerate triangles.** A target or source rest triangle of zero area (height over its longest
edge ``<= flat_tol * longest edge``, ``flat_tol = 1e-7``, as :func:`facejax.geometry.mesh.validate`)
has no deformation gradient: it is a ``ValueError`` giving how many and the first few, rather than
being dropped silently (dropping changes the result; pass ``mask`` to exclude them knowingly).

**Cost.** :func:`prepare` assembles and factorises a V x V sparse matrix once per target (and
anchors, weight and mask). Each call then costs O(K F) to form the gradients and right-hand side
plus one multi-column CHOLMOD solve. :meth:`Transfer.retarget` prepares another rest shape of the same
mesh (the ICT model's identities) without redoing the connectivity work (numbering, components, sparsity
patterns): what is left is the per-triangle values and the factorisation. Host-side numpy / scipy /
cholespy only; not traced by JAX.
Measured on a 10,242-vertex, 20,480-triangle icosphere (trimesh ``icosphere(5)``), 53 poses, float64,
two shared AMD EPYC cores: ``prepare`` 0.10 s, the call 0.56 s (two thirds of it forming the 53 x
20,480 source gradients, 0.06 s the (10,242, 159) solve); medians of 5.
"""

from __future__ import annotations

import numbers
from typing import NamedTuple

import numpy as np
import scipy.sparse as sp
from scipy.sparse import csgraph
from jaxtyping import Float, Int

from facejax import checks
from facejax.geometry import mesh as _mesh
from facejax.geometry import sparse as _sparse

__all__ = ["Transfer", "prepare", "transfer", "deformation_gradients", "stack_gradients", "StackedGradients",
           "FLAT_TOL"]

FLAT_TOL = 1e-7  # zero-area test, as facejax.geometry.mesh.validate's default


# ------------------------------------------------------------------------------------------- checks

def _verts(x, name: str, n: int | None = None) -> np.ndarray:
    x = checks.points(x, name, n)
    return np.asarray(x, np.float64)


def _poses(x, name: str, n: int) -> tuple[np.ndarray, bool]:
    """``x`` (K, n, 3) float64 and whether it was given as one (n, 3) pose."""
    a = np.asarray(x)
    if a.ndim == 2:
        return _verts(a, name, n)[None], True
    if a.ndim != 3:
        raise ValueError(f"{name} must be an ({n}, 3) pose or a (K, {n}, 3) stack of poses, got shape {a.shape}")
    if a.shape[0] == 0:
        raise ValueError(f"{name} holds no poses, got shape {a.shape}")
    return np.asarray(checks.points(a, name, n, lead=1), np.float64), False


def _flat(v: np.ndarray, f: np.ndarray) -> np.ndarray:
    """(F,) bool: zero-area triangles (``2 area <= FLAT_TOL * longest edge²``, float64)."""
    a, b, c = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
    twice_area = np.linalg.norm(np.cross(b - a, c - a), axis=1)
    longest2 = np.max(np.stack([((b - a) ** 2).sum(1), ((c - b) ** 2).sum(1), ((a - c) ** 2).sum(1)]), 0)
    return twice_area <= FLAT_TOL * longest2


def _check_flat(v: np.ndarray, f: np.ndarray, face_ids: np.ndarray, name: str) -> None:
    flat = _flat(v, f)
    if flat.any():
        bad = face_ids[flat]
        shown = ", ".join(map(str, bad[:5])) + (", ..." if len(bad) > 5 else "")
        raise ValueError(f"{name} has {len(bad)} zero-area triangle(s) (faces {shown}): they have no deformation "
                         f"gradient; exclude them with mask= (zero area: height <= {FLAT_TOL:g} x longest edge)")


# ---------------------------------------------------------------------------------------- gradients

def _frames(v: np.ndarray, f: np.ndarray) -> np.ndarray:
    """(..., F, 3, 3) the paper's ``[e1, e2, v4 - v1]`` as columns; ``v`` (..., V, 3)."""
    v1, v2, v3 = v[..., f[:, 0], :], v[..., f[:, 1], :], v[..., f[:, 2], :]
    e1, e2 = v2 - v1, v3 - v1
    n = np.cross(e1, e2)
    norm = np.linalg.norm(n, axis=-1, keepdims=True)
    # v4 - v1 = n / sqrt|n|; its limit at |n| = 0 is 0 (collapsed deformed triangles)
    e3 = np.divide(n, np.sqrt(norm), out=np.zeros_like(n), where=norm > 0)
    return np.stack([e1, e2, e3], axis=-1)


def deformation_gradients(rest: Float[np.ndarray, "V 3"], deformed: Float[np.ndarray, "*K V 3"],
                          faces: Int[np.ndarray, "F 3"]) -> np.ndarray:
    """The paper's per-triangle deformation gradients ``Q_j = Ṽ_j V_j⁻¹`` (fourth-vertex frames),
    (*K, F, 3, 3) float64, acting on column vectors (``Q_j (v_b - v_a) = ṽ_b - ṽ_a`` along the
    triangle's edges). ``deformed`` is (V, 3) or (K, V, 3). Raises ValueError for bad shapes,
    non-finite input or zero-area rest triangles (see the module docstring)."""
    r = _verts(rest, "rest")
    d, single = _poses(deformed, "deformed", len(r))
    f = _mesh.check_faces(faces, len(r))
    _check_flat(r, f, np.arange(len(f)), "rest")
    q = _frames(d, f) @ np.linalg.inv(_frames(r, f))
    return q[0] if single else q


# ----------------------------------------------------------------------------------------- transfer

class StackedGradients(NamedTuple):
    """K poses' gradients laid out for the solve: ``matrix`` (3F, 3K) with row ``3f + s`` and column
    ``3k + d`` holding ``Q[k, f, d, s]``."""
    matrix: np.ndarray
    k: int


def stack_gradients(Q) -> StackedGradients:
    """Lay out gradients ``Q`` (K, F, 3, 3) (or (F, 3, 3)) for :meth:`Transfer.from_gradients`."""
    q = np.asarray(Q)
    q = q[None] if q.ndim == 3 else q
    if q.ndim != 4 or q.shape[2:] != (3, 3):
        raise ValueError(f"Q must be (K, F, 3, 3) deformation gradients, got {q.shape}")
    k, f = q.shape[:2]
    return StackedGradients(np.ascontiguousarray(q.transpose(1, 3, 0, 2).reshape(3 * f, 3 * k)), k)


class _Layout(NamedTuple):
    """What a prepared target depends on besides its rest positions: built from the faces, mask and
    anchors alone, so that :meth:`Transfer.retarget` reuses it and only refills values."""
    face_ids: np.ndarray        # (Fm,) the masked faces
    local_faces: np.ndarray     # (Fm, 3) them in solve numbering
    solved: np.ndarray          # (n,) the vertices in the solve, sorted
    labels: np.ndarray          # (n,) connected component of each solved vertex
    n_comp: int
    pins: np.ndarray            # (P,) solve indices held by the anchor term
    given: np.ndarray | None    # the anchors given, sorted and unique (None: chosen automatically)
    indptr: np.ndarray          # DᵀD's CSR pattern (n, n), sorted, every diagonal entry present ...
    indices: np.ndarray
    gram_slot: np.ndarray       # ... (9 Fm,) the data index each triangle's Gram entry (f, a, b) adds to
    diagonal: np.ndarray        # (n,) the data index of each diagonal entry
    g_indptr: np.ndarray        # Dᵀ's CSR pattern (n, 3 Fm) ...
    g_indices: np.ndarray
    g_order: np.ndarray         # ... and which entry of g (Fm, 3, 3).ravel() each data slot holds


def _layout(nv: int, fa: np.ndarray, face_ids: np.ndarray, anchors) -> _Layout:
    """The :class:`_Layout` of the masked faces ``fa`` (their ids ``face_ids``) and ``anchors`` (validated)."""
    solved = np.unique(fa)
    local = np.full(nv, -1, np.int64)
    local[solved] = np.arange(len(solved))
    fl = local[fa]                                                     # faces in solve numbering
    n = len(solved)

    adj = sp.csr_matrix((np.ones(fl.size), (fl.ravel(), np.roll(fl, 1, axis=1).ravel())), shape=(n, n))
    n_comp, labels = csgraph.connected_components(adj, directed=False)

    if anchors is None:
        # one representative per component (its lowest vertex) removes the null space; __call__
        # then translates each component so that its least-moving vertex follows the source
        pins = np.array([np.flatnonzero(labels == c)[0] for c in range(n_comp)], np.int64)
        given = None
    else:
        a = np.asarray(anchors)
        if a.ndim == 0:
            a = a[None]
        if a.ndim != 1 or a.size == 0 or not (np.issubdtype(a.dtype, np.integer)):
            raise ValueError(f"anchors must be a non-empty 1-D integer array of vertex indices (or None), "
                             f"got shape {a.shape} and dtype {a.dtype}")
        if a.min() < 0 or a.max() >= nv:
            raise ValueError(f"anchors must be vertex indices in [0, {nv}), got min {a.min()} max {a.max()}")
        given = np.unique(a).astype(np.int64)
        pins = local[given]
        pins = pins[pins >= 0]           # anchors outside the solve already get rest + displacement
        missing = np.setdiff1d(np.arange(n_comp), labels[pins])
        if len(missing):
            sizes = np.bincount(labels, minlength=n_comp)
            c = missing[0]
            raise ValueError(f"{len(missing)} of the {n_comp} connected components of the mesh have no anchor "
                             f"(e.g. the component of {sizes[c]} vertices holding vertex "
                             f"{solved[np.flatnonzero(labels == c)[0]]}): each component's translation is free; "
                             f"add an anchor in each, or pass anchors=None to pin each at its least-moving vertex")

    # DᵀD sums a 3 x 3 Gram block per triangle into rows and columns fl[f]: its pattern (sorted CSR)
    # and the slot each block entry lands in, so a new rest shape only bin-counts values
    key = (np.repeat(fl, 3, axis=1) * n + np.tile(fl, (1, 3))).ravel()
    pattern, gram_slot = np.unique(key, return_inverse=True)
    indptr = np.searchsorted(pattern, np.arange(n + 1) * n)
    diagonal = np.searchsorted(pattern, np.arange(n) * (n + 1))
    # Dᵀ (n, 3F): entry (v, 3f + s) = g[f, c, s] where corner c of f is v; rows in order, columns rising
    rows = np.repeat(fl[:, :, None], 3, 2).ravel()
    g_order = np.argsort(rows, kind="stable")
    cols = np.broadcast_to(3 * np.arange(len(fl))[:, None, None] + np.arange(3), fl.shape + (3,)).ravel()
    g_indptr = np.concatenate([[0], np.cumsum(np.bincount(rows, minlength=n))])
    return _Layout(face_ids, fl, solved, labels, n_comp, pins, given, indptr, pattern % n, gram_slot, diagonal,
                   g_indptr, cols[g_order], g_order)


class Transfer:
    """A target mesh prepared for deformation transfer: the factorised normal matrix and what the
    solve needs. Build it with :func:`prepare`; call it as ``T(source_rest, source_deformed)``;
    :meth:`retarget` prepares another rest shape of the same mesh.

    Attributes: ``target_rest`` (V, 3) float64; ``faces`` (F, 3) int32 (all of them); ``mask`` (F,)
    bool (the triangles in the energy); ``solved`` (n,) the vertices in the solve (referenced by a
    masked face), sorted; ``anchors`` (A,) the anchors given (None when chosen automatically);
    ``components`` (V,) int component label of each solved vertex (-1 for the others);
    ``weight`` the absolute anchor weight ``w``; ``matrix`` (n, n) CSR the factorised
    ``DᵀD + w SᵀS`` over ``solved``; ``factor`` its :class:`facejax.geometry.sparse.Factor`.
    """

    def __init__(self, target_rest, faces, *, anchors=None, anchor_weight: float = 1e3, mask=None):
        tr = _verts(target_rest, "target_rest")
        nv = len(tr)
        f = _mesh.check_faces(faces, nv)
        if mask is None:
            m = np.ones(len(f), bool)
        else:
            m = np.asarray(mask)
            if m.shape != (len(f),) or m.dtype != np.bool_:
                raise ValueError(f"mask must be a ({len(f)},) bool array (one per face), got shape {m.shape} "
                                 f"and dtype {m.dtype}")
            if not m.any():
                raise ValueError("mask selects no triangle: nothing to transfer")
        if (isinstance(anchor_weight, bool) or not isinstance(anchor_weight, numbers.Real)
                or not (np.isfinite(anchor_weight) and anchor_weight > 0)):
            raise ValueError(f"anchor_weight must be a finite number > 0, got {anchor_weight!r}")
        face_ids = np.flatnonzero(m)
        _check_flat(tr, f[face_ids], face_ids, "target_rest")
        self.faces, self.mask, self._anchor_weight = f, m, float(anchor_weight)
        self._set_rest(tr, _layout(nv, f[face_ids], face_ids, anchors))

    def retarget(self, target_rest) -> "Transfer":
        """This preparation for another rest shape of the same mesh (same faces, mask, anchors and
        ``anchor_weight``): equal to ``prepare(target_rest, self.faces, anchors=self.anchors, mask=self.mask,
        ...)`` up to rounding, but the work that depends only on the connectivity (solve numbering,
        components, sparsity patterns) is reused from this one: only values are computed and factorised."""
        tr = _verts(target_rest, "target_rest", len(self.target_rest))
        lay = self._layout
        _check_flat(tr, self.faces[lay.face_ids], lay.face_ids, "target_rest")
        new = object.__new__(Transfer)
        new.faces, new.mask, new._anchor_weight = self.faces, self.mask, self._anchor_weight
        new._set_rest(tr, lay)
        return new

    def _set_rest(self, tr: np.ndarray, lay: _Layout) -> None:
        fa = tr[self.faces[lay.face_ids]]                                  # (F, 3 corners, 3)
        n = len(lay.solved)
        # per-triangle hat-function gradients g (F, 3 corners, 3) in the target rest frame
        W = np.stack([fa[:, 1] - fa[:, 0], fa[:, 2] - fa[:, 0]], axis=-1)  # (F, 3, 2)
        Wp = np.linalg.solve(np.swapaxes(W, -1, -2) @ W, np.swapaxes(W, -1, -2))  # (F, 2, 3) = W⁺
        g = np.stack([-Wp[:, 0] - Wp[:, 1], Wp[:, 0], Wp[:, 1]], axis=1)  # (F, 3, 3)

        gram = np.einsum("fas,fbs->fab", g, g)
        data = np.bincount(lay.gram_slot, gram.ravel(), minlength=len(lay.indices))    # DᵀD
        w = self._anchor_weight * float(data[lay.diagonal].mean())
        data[lay.diagonal[lay.pins]] += w                                  # + w SᵀS
        # (index copies: factorize may sort a matrix's indices in place; the layout's are shared)
        A = sp.csr_matrix((data, lay.indices.copy(), lay.indptr.copy()), shape=(n, n))

        self.target_rest, self._layout = tr, lay
        self.solved, self.anchors, self.weight, self.matrix = lay.solved, lay.given, w, A
        comp = np.full(len(tr), -1, np.int64)
        comp[lay.solved] = lay.labels
        self.components = comp
        # cholespy: slower to factorise than the default, faster to solve, and this factor serves every pose
        self.factor = _sparse.factorize(A, method="cholespy")
        self._face_ids, self._local_faces, self._g = lay.face_ids, lay.local_faces, g
        self._pins, self._n_comp, self._labels = lay.pins, lay.n_comp, lay.labels
        # Dᵀ as a sparse (n, 3F) matrix over the stacked gradient rows (f, s), so Dᵀ q_d for every pose
        # and coordinate is one sparse-dense product
        self._G = sp.csr_matrix((g.ravel()[lay.g_order], lay.g_indices, lay.g_indptr), shape=(n, 3 * len(g)))

    def __repr__(self):
        return (f"Transfer(verts={len(self.target_rest)}, triangles={int(self.mask.sum())}/{len(self.faces)}, "
                f"solved={len(self.solved)}, components={self._n_comp}, "
                f"anchors={'auto' if self.anchors is None else len(self.anchors)})")

    def gradients(self, source_rest, source_deformed) -> np.ndarray:
        """The source's deformation gradients on the masked triangles, (K, Fm, 3, 3) (or (Fm, 3, 3))."""
        sr = _verts(source_rest, "source_rest", len(self.target_rest))
        sd, single = _poses(source_deformed, "source_deformed", len(sr))
        q = self._gradients(sr, sd)
        return q[0] if single else q

    def _gradients(self, sr: np.ndarray, sd: np.ndarray) -> np.ndarray:
        fa = self.faces[self._face_ids]
        _check_flat(sr, fa, self._face_ids, "source_rest")
        return _frames(sd, fa) @ np.linalg.inv(_frames(sr, fa))

    def from_gradients(self, Q, anchor_targets=None) -> np.ndarray:
        """Solve for the deformed solved vertices given gradients ``Q`` (K, Fm, 3, 3) on the masked
        triangles (in mask order), or the same already laid out by :func:`stack_gradients` (to transfer one
        source's shapes onto many targets without re-laying them out each time). Returns (K, n, 3)
        positions of ``solved``.

        ``anchor_targets`` (K, A, 3) (or (A, 3)) are the positions for ``anchors`` (in the sorted,
        unique order of ``self.anchors``); default: their rest positions. With automatic anchors
        (``anchors=None``) each component's lowest vertex is held at its rest position instead (no
        least-moving rule: there is no source motion here). The result is linear in (Q,
        anchor_targets)."""
        fm = len(self._face_ids)
        if isinstance(Q, StackedGradients):
            if Q.matrix.shape != (3 * fm, 3 * Q.k):
                raise ValueError(f"stacked gradients are for {Q.matrix.shape[0] // 3} triangles; this target has {fm}")
        else:
            Q = np.asarray(Q, np.float64)
            if Q.ndim == 3:
                Q = Q[None]
            if Q.ndim != 4 or Q.shape[1:] != (fm, 3, 3):
                raise ValueError(f"Q must be (K, {fm}, 3, 3) deformation gradients of the masked triangles, got {Q.shape}")
            checks.finite(Q, "Q", what=None)
        k = Q.k if isinstance(Q, StackedGradients) else len(Q)
        pins_global = self.solved[self._pins]
        if anchor_targets is None:
            p = np.broadcast_to(self.target_rest[pins_global], (k, len(pins_global), 3))
        else:
            if self.anchors is None:
                raise ValueError("anchor_targets needs explicit anchors (this Transfer chose them automatically)")
            p = np.asarray(anchor_targets, np.float64)
            p = p[None] if p.ndim == 2 else p
            if p.shape != (k, len(self.anchors), 3):
                raise ValueError(f"anchor_targets must be ({k}, {len(self.anchors)}, 3), got {p.shape}")
            checks.finite(p, "anchor_targets", what=None)
            p = p[:, self._anchor_rows()]
        return self._solve(Q, p)

    def _anchor_rows(self) -> np.ndarray:
        """Indices into ``anchors`` of the anchors that are in the solve (the others are ignored)."""
        loc = np.searchsorted(self.solved, self.anchors)
        loc = np.minimum(loc, len(self.solved) - 1)
        return np.flatnonzero(self.solved[loc] == self.anchors)

    def _solve(self, Q, p: np.ndarray) -> np.ndarray:
        st = Q if isinstance(Q, StackedGradients) else stack_gradients(Q)
        k, n = st.k, len(self.solved)
        b = (self._G @ st.matrix).reshape(n, k, 3)                         # Dᵀ q for all poses: (n, K, 3)
        np.add.at(b, self._pins, self.weight * np.moveaxis(p, 0, 1))
        x = _sparse.solve_host(self.factor, b.reshape(n, 3 * k))
        return np.moveaxis(x.reshape(n, k, 3), 1, 0)

    def __call__(self, source_rest, source_deformed) -> np.ndarray:
        """Transfer the source's deformation(s) onto this target: (V, 3) or (K, V, 3) float64, the shape
        of ``source_deformed``. Raises ValueError for bad shapes, non-finite input or zero-area
        source rest triangles."""
        sr = _verts(source_rest, "source_rest", len(self.target_rest))
        sd, single = _poses(source_deformed, "source_deformed", len(sr))
        disp = sd - sr
        out = self.target_rest + disp                                      # vertices outside the solve
        Q = self._gradients(sr, sd)
        pins = self.solved[self._pins]
        x = self._solve(Q, self.target_rest[pins] + disp[:, pins])
        if self.anchors is None:
            # pin each component at its least-moving vertex (per pose): a translation of the solve
            motion = np.linalg.norm(disp[:, self.solved], axis=-1)        # (K, n)
            for c in range(self._n_comp):
                idx = np.flatnonzero(self._labels == c)
                best = idx[np.argmin(motion[:, idx], axis=1)]              # (K,) local indices
                goal = self.target_rest[self.solved[best]] + disp[np.arange(len(sd)), self.solved[best]]
                x[:, idx] += (goal - x[np.arange(len(sd)), best])[:, None]
        out[:, self.solved] = x
        return out[0] if single else out


def prepare(target_rest: Float[np.ndarray, "V 3"], faces: Int[np.ndarray, "F 3"], *, anchors=None,
            anchor_weight: float = 1e3, mask=None) -> Transfer:
    """Prepare ``target_rest`` for deformation transfer: assemble and factorise the normal matrix once
    (the cost of a sparse Cholesky factorisation of a V x V Laplacian-like matrix); the returned
    :class:`Transfer` maps ``(source_rest, source_deformed)`` to the deformed target with one batched
    solve per call. ``anchors``, ``anchor_weight`` and ``mask`` as in :func:`transfer`. Raises
    ValueError for bad shapes, non-finite input, zero-area target triangles, a bad mask or
    anchors, or a connected component without an anchor."""
    return Transfer(target_rest, faces, anchors=anchors, anchor_weight=anchor_weight, mask=mask)


def transfer(source_rest: Float[np.ndarray, "V 3"], source_deformed: Float[np.ndarray, "*K V 3"],
             target_rest: Float[np.ndarray, "V 3"], faces: Int[np.ndarray, "F 3"], *, anchors=None,
             anchor_weight: float = 1e3, mask=None) -> np.ndarray:
    """Deformation transfer: ``target_rest`` deformed like ``source_rest -> source_deformed``
    (Sumner & Popović 2004; see the module docstring), float64 of ``source_deformed``'s shape
    ((V, 3) or (K, V, 3)). Same as ``prepare(target_rest, faces, ...)(source_rest, source_deformed)``.

    ``anchors`` (A,) vertex indices held (soft weight ``anchor_weight * mean(diag(DᵀD))``) at
    ``target_rest + (source_deformed - source_rest)``; every connected component needs one. None:
    each component is pinned at its least-moving vertex, per pose. ``mask`` (F,) bool: only these
    triangles enter the energy; vertices in no masked triangle follow the source's displacement.
    """
    return prepare(target_rest, faces, anchors=anchors, anchor_weight=anchor_weight, mask=mask)(
        source_rest, source_deformed)
