"""The anatomical local model (ALM) of the target and its fit to the patch retarget (thesis Sec. 4.2.3).

Model (Eq. 4.3-4.6, [Wu16]). Every patch ``p`` of a :class:`~facejax.retarget.patches.PatchLayout`
has its own rigid motion ``M_p = (Q_p, t_p)`` and weights ``w_p (K,)`` over a deformation subspace
built with rigid motion removed::

    X_p = Q_p (U_p + sum_k w_{p,k} D_{p,k}) + t_p

``U_p`` is the neutral patch and ``D_{p,k}`` the k-th training shape's patch Kabsch-aligned onto it,
minus ``U_p`` (our choice: neutral reference, ``K = N - 1``). The same weights drive per-vertex anatomy
measured against the target's skull (fixed in the canonical frame): bone point ``b``, skin normal
``n`` and soft-tissue thickness ``d`` of every training shape (our choice: a ray from the skin along its
negative vertex normal onto the skull, so ``T_k(v) = b^k_v + d^k_v n^k_v`` holds exactly), blended
linearly with ``w_p`` and the normal renormalised.

Fit (Eq. 4.12 plus [Wu16]'s terms, squares restored, sums over (patch, vertex) pairs)::

    E = lam_d  sum_p sum_{v in p} |X_p(v) - Y_p(v)|^2                          data: the patch targets
      + lam_a1 sum_p sum_{v in p, v in V_A} |X_p(v) - (b~ + d~ n~)(v; w_p)|^2     anatomy
      + lam_o  sum_v sum_{p < q in P(v)} |X_p(v) - X_q(v)|^2                    overlap
      + lam_w  sum_p |w_p|^2                                                    ridge (ours)

The overlap term is evaluated through the identity ``sum_{p<q} |a_p - a_q|^2 = n sum_p |a_p - a|^2``
(``a`` the mean of the ``n`` values), so it costs one scatter-mean per evaluation.

Solver (ours). Levenberg-Marquardt with rotations updated on SO(3) (``Q <- exp([dw]x) Q``) and an
exact gradient. The data, anatomy and ridge terms are block diagonal (one 6+K block per patch); only
the overlap term couples patches, and weakly (``lam_o (|P(v)| - 1)`` against ``lam_d + lam_a1``), so
each step solves the patch blocks alone with the overlap term's own diagonal blocks folded in (a
block-Jacobi Gauss-Newton step). The data and overlap parts of the blocks come from per-patch moments
precomputed with the model, so their cost does not grow with the patch size; the anatomy part is
summed over the entries. Blocks are rebuilt only every few steps and after a rejected one (they
change slowly; the gradient does not need them). Initialisation: Kabsch of ``U_p`` onto ``Y_p`` and
ridge-stabilised least-squares ``w_p``. Stopping: at most ``max_iters`` steps (default 20), a relative
energy decrease below ``rtol`` (default 1e-6) or a step that moves no patch vertex by more than
``xtol_mm``. Everything is pure JAX with fixed shapes, so :func:`fit_alm` is jitted (and vmappable
over frames, though at 95k vertices the fit is memory-bound and frame-by-frame is as fast).
Measured on SynthFaceDB: 2-6 steps; the result is within 0.003 mm of 20-40 steps.

Stitching (our choice): the ring fall-off average of :func:`facejax.retarget.patches.blend`.
"""

from __future__ import annotations

import numbers
from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float, Int

from facejax.geometry import mesh as _mesh
from facejax.geometry import raycast as _raycast
from facejax.geometry import rigid as _rigid
from facejax.retarget import patches as _patches
from facejax.retarget.patches import PatchLayout

__all__ = ["ALM", "Moments", "ALMParams", "ALMFit", "SkullRays", "skull_rays", "build_alm", "evaluate_alm", "alm_energy",
           "init_alm", "fit_alm", "stitch"]


class SkullRays(NamedTuple):
    """Anatomy of ``N`` shapes against one skull (our measurement), per vertex: ``bone (N, V, 3)`` mm the skull
    point under each skin vertex, ``normal (N, V, 3)`` the unit direction bone -> skin, ``thickness
    (N, V)`` mm, ``valid (V,)`` True where every shape hit the skull within the distance and angle
    limits (the anatomical vertex set V_A)."""
    bone: Float[np.ndarray, "N V 3"]
    normal: Float[np.ndarray, "N V 3"]
    thickness: Float[np.ndarray, "N V"]
    valid: np.ndarray


class Moments(NamedTuple):
    """Per-patch sums over the entries of each patch that give the Gauss-Newton blocks of the data and
    overlap terms without touching the entries (see :func:`_blocks`). With ``c = lam_d + lam_o (|P(v)| -
    1)`` on real entries: ``s0 = sum c``, ``sU = sum c U``, ``sD = sum c D_k``, ``UU = sum c U U^T``,
    ``UD = sum c U D_k^T``, ``DD = sum c D_k D_l^T`` (U centred)."""
    s0: Array
    sU: Array
    sD: Array
    UU: Array
    UD: Array
    DD: Array


class ALM(NamedTuple):
    """The target's anatomical local model on a layout with P patches of at most Kp entries, with
    K = N - 1 deformation components. All arrays float32, zero on padding.

    ``centre (P, 3)``: the centroid o_p of each rest patch; ``rest (P, Kp, 3)``: U_p - o_p (patches are
    kept centred so the rotation and translation unknowns decouple); ``basis (P, Kp, 3, K)``: D_{p,k}
    (components last, so Jacobians are slices and contractions are plain matrix products);
    ``bone0 / normal0 (P, Kp, 3)``, ``thick0 (P, Kp)``: the neutral's anatomy; ``bone_d / normal_d
    (P, Kp, 3, K)``, ``thick_d (P, Kp, K)``: shape k minus the neutral; ``anat (P, Kp)``: 1 on entries
    in V_A; ``cover (P, Kp)``: |P(v)| of each entry; ``gram (P, K, K)``: ``sum_v D_v^T D_v`` (the
    linear initialisation); ``mom``: :class:`Moments`; ``lam (4,)``: lam_d, lam_a1, lam_o, lam_w."""
    layout: PatchLayout
    centre: Array
    rest: Array
    basis: Array
    bone0: Array
    bone_d: Array
    normal0: Array
    normal_d: Array
    thick0: Array
    thick_d: Array
    anat: Array
    cover: Array
    gram: Array
    mom: Moments
    lam: Array

    @property
    def n_components(self) -> int:
        return self.basis.shape[-1]


class ALMParams(NamedTuple):
    """Per-patch rigid motions ``Q (P, 3, 3)``, ``t (P, 3)`` and weights ``w (P, K)``:
    ``X_p = Q_p (U_p + D_p w_p) + t_p`` with the uncentred rest patch U_p."""
    Q: Array
    t: Array
    w: Array


class ALMFit(NamedTuple):
    """Result of :func:`fit_alm`: ``params``, ``energy ()`` (E_ALM at the result), ``energy0 ()`` (at the
    initialisation) and ``iterations ()`` (LM steps taken, accepted or not)."""
    params: ALMParams
    energy: Array
    energy0: Array
    iterations: Array


# ------------------------------------------------------------------------------------------ checks

def _check_shapes(shapes, n_verts: int, name: str) -> np.ndarray:
    S = np.asarray(shapes, np.float64)
    if S.ndim != 3 or S.shape[2] != 3 or S.shape[0] < 2:
        raise ValueError(f"{name} must be (N, V, 3) with N >= 2 (neutral first), got shape {S.shape}")
    if S.shape[1] != n_verts:
        raise ValueError(f"{name} have {S.shape[1]} vertices but the layout has {n_verts}")
    if not np.isfinite(S).all():
        i = np.argwhere(~np.isfinite(S))[0]
        raise ValueError(f"{name} contain NaN/inf (first at shape {i[0]}, vertex {i[1]})")
    return S


def _check_lam(name: str, x) -> float:
    if not isinstance(x, numbers.Real) or isinstance(x, bool) or not np.isfinite(x) or x < 0:
        raise ValueError(f"{name} must be a finite number >= 0, got {x!r}")
    return float(x)


# ------------------------------------------------------------------------------------------ anatomy

def skull_rays(shapes: Float[np.ndarray, "N V 3"], faces: Int[np.ndarray, "F 3"],
               skull_verts: Float[np.ndarray, "B 3"], skull_faces: Int[np.ndarray, "G 3"], *,
               max_thickness_mm: float = 25.0, max_angle_deg: float = 60.0) -> SkullRays:
    """Cast a ray from every skin vertex of every shape along its negative area-weighted vertex normal
    onto the skull mesh (:func:`facejax.geometry.raycast.cast_rays`) and record bone point, bone -> skin
    direction and thickness (our measurement). A vertex is valid only if every shape hits the skull within
    ``max_thickness_mm`` at an incidence angle (ray vs skull normal) under ``max_angle_deg``.
    Skin normals must point out of the head (counter-clockwise faces seen from outside)."""
    S = np.asarray(shapes, np.float64)
    sv = np.asarray(skull_verts, np.float64)
    sf = np.asarray(skull_faces, np.int64)
    if sv.ndim != 2 or sv.shape[1] != 3 or not np.isfinite(sv).all():
        raise ValueError(f"skull_verts must be a finite (B, 3) array, got shape {sv.shape}")
    if sf.ndim != 2 or sf.shape[1] != 3 or len(sf) == 0 or sf.min() < 0 or sf.max() >= len(sv):
        raise ValueError(f"skull_faces must be (G, 3) indices into the {len(sv)} skull vertices")
    index = _mesh.surface_index(_mesh.Mesh(sv, sf))            # one tree for all N shapes
    skull_n = np.asarray(_mesh.face_normals(sv, sf), np.float64)
    N, V = S.shape[:2]
    bone, normal, thick = np.zeros((N, V, 3)), np.zeros((N, V, 3)), np.zeros((N, V))
    valid = np.ones(V, bool)
    cos_max = np.cos(np.deg2rad(max_angle_deg))
    for k in range(N):
        n = np.asarray(_mesh.vertex_normals(jnp.asarray(S[k], jnp.float32), jnp.asarray(faces)), np.float64)
        length = np.linalg.norm(n, axis=-1)
        has_n = length > 0                                 # a vertex in no face has no normal to follow
        u = n[has_n] / length[has_n, None]
        rays = _raycast.cast_rays(S[k][has_n], -u, index, max_distance=float(max_thickness_mm))
        hit, b, cos = np.zeros(V, bool), S[k].copy(), np.zeros(V)
        hit[has_n] = rays.hit
        b[has_n] -= np.where(rays.hit, rays.distance, 0.0)[:, None] * u
        cos[has_n] = np.abs(np.sum(skull_n[np.maximum(rays.face_ids, 0)] * u, -1))
        valid &= hit & (cos >= cos_max)
        b = np.where(hit[:, None], b, S[k] - n)            # placeholders where nothing was hit
        d = np.linalg.norm(S[k] - b, axis=-1)
        bone[k], thick[k] = b, d
        normal[k] = (S[k] - b) / np.maximum(d, 1e-12)[:, None]
    return SkullRays(bone, normal, thick, valid)


# ------------------------------------------------------------------------------------------ model

def _kabsch_batch(src, dst, w):
    return jax.vmap(lambda a, b, c: _rigid.weighted_procrustes(a, b, c, False)[1:])(src, dst, w)


def build_alm(target_shapes: Float[Array, "N V 3"], layout: PatchLayout, faces: Int[Array, "F 3"], skull: tuple, *,
              max_thickness_mm: float = 25.0, max_angle_deg: float = 60.0, lam_d: float = 10.0,
              lam_a1: float = 10.0, lam_o: float = 0.85, lam_w: float = 1e-3,
              rays: SkullRays | None = None) -> ALM:
    """The ALM of the target (Eq. 4.3-4.6) from its ``N`` training shapes ``(N, V, 3)`` mm (neutral
    first, canonical frame), the patch ``layout``, the target ``faces`` and ``skull = (verts (B, 3),
    faces (G, 3))``, the skull fitted to the target and fixed in the canonical frame (only the
    cranium: the thesis uses no jaw bone). ``lam_*`` are the fit weights stored with the model (thesis
    10, 10, 0.85; ``lam_w`` ours). ``rays``: a precomputed :func:`skull_rays` to reuse. Host side."""
    S = _check_shapes(target_shapes, layout.n_verts, "target_shapes")
    lams = [_check_lam(n, x) for n, x in (("lam_d", lam_d), ("lam_a1", lam_a1), ("lam_o", lam_o), ("lam_w", lam_w))]
    if lams[0] <= 0:
        raise ValueError("lam_d must be > 0: the data term is what the ALM is fitted to")
    if rays is None:
        rays = skull_rays(S, faces, *skull, max_thickness_mm=max_thickness_mm, max_angle_deg=max_angle_deg)
    if rays.bone.shape != S.shape or rays.valid.shape != (S.shape[1],):
        raise ValueError(f"rays were measured for {rays.bone.shape}, shapes are {S.shape}")
    if not rays.valid.any():
        raise ValueError("no skin vertex reaches the skull along its inward normal: check that the skin "
                         "normals point out of the head, the units (mm) and that the skull is inside the skin")
    lay = PatchLayout(*(jnp.asarray(a) for a in layout))
    f32 = lambda a: jnp.asarray(a, jnp.float32)
    mask = np.asarray(lay.mask)
    g = lambda x: np.asarray(_patches.gather(lay, jnp.asarray(x)))          # (V, ...) -> (P, Kp, ...)
    rest = g(S[0])
    pats = np.stack([g(s) for s in S[1:]])                                    # (K, P, Kp, 3)
    w = np.broadcast_to(mask, pats.shape[:3]).astype(np.float64)
    Q, t = _kabsch_batch(jnp.asarray(pats.reshape(-1, *pats.shape[2:])),
                         jnp.asarray(np.broadcast_to(rest, pats.shape).reshape(-1, *pats.shape[2:])),
                         jnp.asarray(w.reshape(-1, w.shape[-1])))
    Q, t = np.asarray(Q).reshape(pats.shape[:2] + (3, 3)), np.asarray(t).reshape(pats.shape[:2] + (3,))
    aligned = np.einsum("kpij,kpvj->kpvi", Q, pats) + t[:, :, None]
    basis = np.moveaxis((aligned - rest) * mask[..., None], 0, -1)             # (P, Kp, 3, K)
    anat = (mask & rays.valid[np.asarray(lay.index)]).astype(np.float32)
    delta = lambda a: np.moveaxis(np.stack([g(x - a[0]) for x in a[1:]]), 0, -1)
    centre = (rest * mask[..., None]).sum(1) / mask.sum(1)[:, None]
    cover = g(_patches.coverage(layout).astype(np.float64)) * mask
    alm = ALM(layout=lay, centre=f32(centre), rest=f32((rest - centre[:, None]) * mask[..., None]), basis=f32(basis),
              bone0=f32(g(rays.bone[0])), bone_d=f32(delta(rays.bone)), normal0=f32(g(rays.normal[0])),
              normal_d=f32(delta(rays.normal)), thick0=f32(g(rays.thickness[0])), thick_d=f32(delta(rays.thickness)),
              anat=f32(anat), cover=f32(cover), gram=f32(np.einsum("pkci,pkcj->pij", basis, basis)),
              mom=None, lam=f32(lams))
    return alm._replace(mom=_moments(alm))


@jax.jit
def _moments(alm: ALM) -> Moments:
    lam_d, _, lam_o, _ = alm.lam
    c = (lam_d + lam_o * (alm.cover - 1.0)) * alm.layout.mask
    U, D = alm.rest, alm.basis
    return Moments(s0=c.sum(1), sU=jnp.einsum("pk,pkc->pc", c, U), sD=jnp.einsum("pk,pkcm->pmc", c, D),
                   UU=jnp.einsum("pk,pka,pkb->pab", c, U, U), UD=jnp.einsum("pk,pka,pkbm->pmab", c, U, D),
                   DD=jnp.einsum("pk,pkam,pkbn->pmnab", c, D, D))


# Contractions written as broadcasts and last-axis reductions: XLA's CPU einsum transposes the
# (P, Kp, 3, K) arrays for most index orders, which cost several times the arithmetic.

def _combine(B, w):
    """sum_k w_{p,k} B_{p,:,:,k}: (P, Kp, 3, K), (P, K) -> (P, Kp, 3)."""
    P, Kp, _, K = B.shape
    return jnp.matmul(B.reshape(P, Kp * 3, K), w[:, :, None]).reshape(P, Kp, 3)


def _contract(B, r):
    """B^T r per patch: (P, Kp, 3, K), (P, Kp, 3) -> (P, K)."""
    P, Kp, _, K = B.shape
    return jnp.matmul(r.reshape(P, 1, Kp * 3), B.reshape(P, Kp * 3, K))[:, 0]


def _rotate(Q, x):
    """Q_p x for every entry: (P, 3, 3), (P, Kp, 3) -> (P, Kp, 3)."""
    return jnp.sum(Q[:, None] * x[:, :, None, :], -1)


def _rotate_cols(Q, B):
    """Q_p B_{p,k} for every entry and column: (P, 3, 3), (P, Kp, 3, K) -> (P, Kp, 3, K)."""
    return jnp.sum(Q[:, None, :, :, None] * B[:, :, None, :, :], 3)


def _gram(G, a):
    """sum_entries a G^T G per patch: (P, Kp, 3, K), (P, Kp) -> (P, K, K)."""
    P, Kp, _, K = G.shape
    Ga = (G * jnp.sqrt(a)[..., None, None]).reshape(P, Kp * 3, K)
    return jnp.matmul(jnp.swapaxes(Ga, -1, -2), Ga)


# ------------------------------------------------------------------------------------------ energy

def _anatomy(alm: ALM, w):
    """Anatomical skin position b~ + d~ n~/|n~| (P, Kp, 3) and its pieces n^, |n~|, d~ for the Jacobian."""
    b = alm.bone0 + _combine(alm.bone_d, w)
    n = alm.normal0 + _combine(alm.normal_d, w)
    d = alm.thick0 + jnp.matmul(alm.thick_d, w[:, :, None])[..., 0]
    nlen = jnp.sqrt(jnp.sum(n * n, -1) + 1e-12)
    nh = n / nlen[..., None]
    return b + d[..., None] * nh, nh, nlen, d


def _anatomy_jacobian(alm: ALM, nh, nlen, d):
    """d(b~ + d~ n~/|n~|)/dw (P, Kp, 3, K) = B + n^ dd^T + d~ (I - n^ n^T) N / |n~| at
    the current weights."""
    Nd = alm.normal_d
    proj = Nd - nh[..., None] * jnp.sum(nh[..., None] * Nd, 2)[..., None, :]
    return (alm.bone_d + nh[..., None] * alm.thick_d[..., None, :]
            + (d / nlen)[..., None, None] * proj)


def _anatomy_vjp(alm: ALM, nh, nlen, d, r):
    """(d anatomy / dw)^T r (P, K) for per-entry vectors r (P, Kp, 3), without forming the Jacobian."""
    nr = jnp.sum(nh * r, -1)
    tang = (d / nlen)[..., None] * (r - nh * nr[..., None])
    return _contract(alm.bone_d, r) + jnp.einsum("pkm,pk->pm", alm.thick_d, nr) + _contract(alm.normal_d, tang)


class _Forward(NamedTuple):
    """Everything the energy and the gradient need at one parameter value (centred coordinates)."""
    x: Array        # Q (U - o + D w), (P, Kp, 3)
    X: Array        # x + t', masked
    anat: tuple
    energy: Array


def _forward(alm: ALM, Q, tc, w, targets) -> _Forward:
    lam_d, lam_a, lam_o, lam_w = alm.lam
    m = alm.layout.mask[..., None]
    x = _rotate(Q, alm.rest + _combine(alm.basis, w))
    X = (x + tc[:, None]) * m
    an = _anatomy(alm, w)
    Xbar = _vertex_mean(alm, X)
    e = (lam_d * jnp.sum(m * (X - targets) ** 2) + lam_a * jnp.sum(alm.anat[..., None] * (X - an[0]) ** 2)
         + lam_o * jnp.sum(alm.cover[..., None] * m * (X - Xbar) ** 2) + lam_w * jnp.sum(w ** 2))
    return _Forward(x * m, X, an, e)


def _centred_t(alm: ALM, params: ALMParams):
    return params.t + jnp.einsum("pij,pj->pi", params.Q, alm.centre)


def evaluate_alm(alm: ALM, params: ALMParams) -> Float[Array, "P Kp 3"]:
    """Every patch X_p = Q_p (U_p + D_p w_p) + t_p (P, Kp, 3), zero on padding."""
    x = _rotate(params.Q, alm.rest + _combine(alm.basis, params.w))
    return (x + _centred_t(alm, params)[:, None]) * alm.layout.mask[..., None]


def _vertex_mean(alm: ALM, X):
    """Mean over P(v) of the patch values of every vertex, gathered back to (P, Kp, 3)."""
    return _patches.blend(alm.layout, X, "uniform")[alm.layout.index]


def alm_energy(alm: ALM, params: ALMParams, targets: Float[Array, "P Kp 3"]) -> Float[Array, ""]:
    """E_ALM of the module docstring at ``params`` for patch targets ``targets (P, Kp, 3)`` mm, with the
    overlap term in its mean form (centred, so float32 sums do not cancel)."""
    return _forward(alm, params.Q, _centred_t(alm, params), params.w, targets).energy


# ------------------------------------------------------------------------------------------ the fit

def init_alm(alm: ALM, targets: Float[Array, "P Kp 3"]) -> ALMParams:
    """Patch-wise initialisation (ours): Kabsch of U_p onto the target patch, then the ridge
    least-squares weights of ``Q_p^T (Y_p - t_p) - U_p`` on the columns D_{p,k}."""
    m = alm.layout.mask.astype(targets.dtype)
    Q, tc = _kabsch_batch(alm.rest, targets, m)
    local = _rotate(jnp.swapaxes(Q, -1, -2), targets - tc[:, None]) - alm.rest
    rhs = _contract(alm.basis, local * m[..., None])
    K = alm.basis.shape[-1]
    # A patch's deformation columns are often nearly dependent (shapes that barely move it), so the
    # plain least-squares weights blow up along them (hundreds, in float32); a ridge of 1e-4 of the
    # mean eigenvalue keeps the start sensible, and LM then minimises the real energy from there.
    ridge = jnp.maximum(alm.lam[3] / alm.lam[0], 1e-4 * jnp.trace(alm.gram, axis1=-2, axis2=-1) / K)
    w = jnp.linalg.solve(alm.gram + ridge[:, None, None] * jnp.eye(K), rhs[..., None])[..., 0]
    return ALMParams(Q, tc - jnp.einsum("pij,pj->pi", Q, alm.centre), w)


def _blocks(alm: ALM, Q, w, fw: _Forward):
    """The (6+K) x (6+K) Gauss-Newton block of every patch in the unknowns (dw, dt', dw_k) of
    ``X = exp([dw]x) Q (U - o + D w) + t' + dt'``. The data term and the overlap term's diagonal blocks
    come from the precomputed moments (their cost does not grow with the patch size); the anatomy term,
    whose Jacobian in w changes with w (bone sliding, thickness, renormalised normal), is summed over
    the entries. Ignoring the overlap coupling between patches keeps the blocks independent: the
    overlap term is weak (lam_o 0.85 against lam_d + lam_a1 = 20), so these block-Jacobi Gauss-Newton
    steps converge in a few iterations (the gradient is exact, so the fixed point is the true one)."""
    mo = alm.mom
    K = w.shape[-1]
    eye = jnp.eye(3)
    Qt = jnp.swapaxes(Q, -1, -2)
    # data + overlap diagonal, from the moments
    sy = mo.sU + jnp.einsum("pm,pmc->pc", w, mo.sD)                                    # sum c y
    Y2 = (mo.UU + jnp.einsum("pm,pmab->pab", w, mo.UD + jnp.swapaxes(mo.UD, -1, -2))
          + jnp.einsum("pm,pn,pmnab->pab", w, w, mo.DD))                                # sum c y y^T
    YD = mo.UD + jnp.einsum("pm,pmnab->pnab", w, mo.DD)                                # sum c y D_l^T
    H_oo = Q @ (jnp.trace(Y2, axis1=-2, axis2=-1)[:, None, None] * eye - Y2) @ Qt
    H_ot = _rigid.skew(jnp.einsum("pij,pj->pi", Q, sy))
    H_tt = mo.s0[:, None, None] * eye
    H_ow = jnp.einsum("pij,pmj->pim", Q, _rigid.vee_cross(YD))
    H_tw = jnp.einsum("pij,pmj->pim", Q, mo.sD)
    H_ww = jnp.trace(mo.DD, axis1=-2, axis2=-1) + alm.lam[3] * jnp.eye(K)
    # anatomy: residual X - A(w) with Jacobian [-[x]x, I, Q D - dA/dw], summed over V_A entries
    a = alm.lam[1] * alm.anat
    x = fw.x
    _, nh, nlen, d = fw.anat
    G = _rotate_cols(Q, alm.basis) - _anatomy_jacobian(alm, nh, nlen, d)                     # (P, Kp, 3, K)
    P, Kp = a.shape
    Jr = jnp.concatenate([-_rigid.skew(x), jnp.broadcast_to(eye, x.shape + (3,))], -1).reshape(P, Kp * 3, 6)
    aJr = jnp.swapaxes(Jr * jnp.repeat(a, 3, axis=1)[..., None], -1, -2)                # (P, 6, Kp 3)
    H_rr = jnp.matmul(aJr, Jr)
    H_rw = jnp.matmul(aJr, G.reshape(P, Kp * 3, K))
    H_oo, H_ot, H_tt = H_oo + H_rr[:, :3, :3], H_ot + H_rr[:, :3, 3:], H_tt + H_rr[:, 3:, 3:]
    H_ow, H_tw = H_ow + H_rw[:, :3], H_tw + H_rw[:, 3:]
    H_ww = H_ww + _gram(G, a)
    top = jnp.concatenate([H_oo, H_ot, H_ow], -1)
    mid = jnp.concatenate([jnp.swapaxes(H_ot, -1, -2), H_tt, H_tw], -1)
    bot = jnp.concatenate([jnp.swapaxes(H_ow, -1, -2), jnp.swapaxes(H_tw, -1, -2), H_ww], -1)
    return jnp.concatenate([top, mid, bot], -2)


def _gradient(alm: ALM, Q, w, fw: _Forward, targets):
    """Exact gradient (halved) of E_ALM in the unknowns of :func:`_blocks`, (P, 6+K)."""
    lam_d, lam_a, lam_o, lam_w = alm.lam
    m = alm.layout.mask[..., None]
    A, nh, nlen, d = fw.anat
    rA = alm.anat[..., None] * (fw.X - A)
    e = lam_d * m * (fw.X - targets) + lam_a * rA + lam_o * alm.cover[..., None] * m * (fw.X - _vertex_mean(alm, fw.X))
    g_o = jnp.sum(jnp.cross(fw.x, e), 1)
    g_t = jnp.sum(e, 1)
    g_w = (_contract(alm.basis, _rotate(jnp.swapaxes(Q, -1, -2), e))
           - lam_a * _anatomy_vjp(alm, nh, nlen, d, rA) + lam_w * w)
    return jnp.concatenate([g_o, g_t, g_w], -1)


_MU_MIN = 1e-6


def _fit(alm: ALM, targets, max_iters: int, rtol: float, xtol_mm: float, refresh: int):
    p0 = init_alm(alm, targets)
    Q, tc, w = p0.Q, _centred_t(alm, p0), p0.w
    fw = _forward(alm, Q, tc, w, targets)
    H0 = _blocks(alm, Q, w, fw)

    def cond(state):
        return jnp.logical_and(state[6] < max_iters, jnp.logical_not(state[7]))

    def body(state):
        Q, tc, w, fw, H, mu, it, _, stale = state
        # The blocks are the costly part of a step; they change slowly once w has settled, so they are
        # rebuilt only every `refresh` steps or after a rejected step (the gradient is always exact).
        H = jax.lax.cond(stale, lambda: _blocks(alm, Q, w, fw), lambda: H)
        g = _gradient(alm, Q, w, fw, targets)
        # Jacobi-scaled solve (rotations in rad, translations and weights in mm-like units differ by
        # orders of magnitude). mu is the damping in the scaled space; its floor of 1e-6 keeps float32
        # round-off in the directions a patch barely constrains (a shape that does not move it) from
        # turning into large steps.
        s = jax.lax.rsqrt(jnp.maximum(jnp.diagonal(H, axis1=-2, axis2=-1), 1e-20))
        Hs = H * s[:, :, None] * s[:, None, :] + mu * jnp.eye(H.shape[-1])
        delta = -s * jnp.linalg.solve(Hs, (s * g)[..., None])[..., 0]
        Qn = jnp.einsum("pij,pjk->pik", _rigid.rotvec_to_matrix(delta[:, :3]), Q)
        tn, wn = tc + delta[:, 3:6], w + delta[:, 6:]
        fn = _forward(alm, Qn, tn, wn, targets)
        ok = fn.energy < fw.energy
        pick = lambda new, old: jax.tree.map(lambda a, b: jnp.where(ok, a, b), new, old)
        moved = jnp.max(jnp.abs(fn.X - fw.X))
        small = jnp.logical_and(ok, jnp.logical_or(fw.energy - fn.energy <= rtol * fw.energy, moved <= xtol_mm))
        mu = jnp.where(ok, jnp.maximum(mu * 0.1, _MU_MIN), mu * 10.0)
        stale = jnp.logical_or(jnp.logical_not(ok), (it + 1) % refresh == 0)
        return (*pick((Qn, tn, wn, fn), (Q, tc, w, fw)), H, mu, it + 1, small, stale)

    state = (Q, tc, w, fw, H0, jnp.asarray(_MU_MIN, targets.dtype), jnp.asarray(0), jnp.asarray(False),
             jnp.asarray(False))
    Q, tc, w, fwf, _, _, it, _, _ = jax.lax.while_loop(cond, body, state)
    params = ALMParams(Q, tc - jnp.einsum("pij,pj->pi", Q, alm.centre), w)
    return ALMFit(params, fwf.energy, fw.energy, it)


_fit_one = jax.jit(_fit, static_argnames=("max_iters", "refresh"))
_fit_batch = jax.jit(jax.vmap(_fit, in_axes=(None, 0, None, None, None, None)), static_argnames=("max_iters", "refresh"))


def fit_alm(alm: ALM, patch_targets: Float[Array, "*B P Kp 3"], *, max_iters: int = 20,
            rtol: float = 1e-6, xtol_mm: float = 1e-3, refresh: int = 10, check: bool = True) -> ALMFit:
    """Fit the ALM to patch targets ``(P, Kp, 3)`` or a batch ``(B, P, Kp, 3)`` mm (the evaluated target
    patch blendshapes of step 1). Levenberg-Marquardt (module docstring) for at most ``max_iters``
    steps (thesis 20), stopping when an accepted step lowers E_ALM by at most ``rtol`` of it (thesis
    1e-6) or moves no patch vertex by more than ``xtol_mm`` (a parameter tolerance in the units that
    matter: in float32 the energy's tail of 1e-4..1e-6 relative decreases comes from weights of
    shapes that barely move a patch, so it changes the stitched mesh by far less than 1e-3 mm; pass
    0 for the thesis rule alone). ``refresh``: rebuild the patch blocks every ``refresh`` steps (and
    after a rejected step); the gradient is exact at every step. ``check``: look for NaN/inf in the
    targets on the host (a device-to-host copy; callers whose targets come from checked frames skip
    it). Returns an :class:`ALMFit`
    (leading batch axis for batched input); :func:`stitch` turns its params into one mesh."""
    Y = jnp.asarray(patch_targets, jnp.float32)
    want = tuple(alm.rest.shape)
    if Y.shape[-3:] != want or Y.ndim not in (3, 4):
        raise ValueError(f"patch_targets must be (P, Kp, 3) = {want} or (B, P, Kp, 3), got {Y.shape}")
    if not isinstance(max_iters, numbers.Integral) or isinstance(max_iters, bool) or max_iters < 1:
        raise ValueError(f"max_iters must be an int >= 1, got {max_iters!r}")
    if not isinstance(refresh, numbers.Integral) or isinstance(refresh, bool) or refresh < 1:
        raise ValueError(f"refresh must be an int >= 1, got {refresh!r}")
    if not isinstance(xtol_mm, numbers.Real) or not xtol_mm >= 0:
        raise ValueError(f"xtol_mm must be a number >= 0, got {xtol_mm!r}")
    if not isinstance(rtol, numbers.Real) or not 0 <= rtol < 1:
        raise ValueError(f"rtol must be in [0, 1), got {rtol!r}")
    if check and not isinstance(Y, jax.core.Tracer):
        bad = ~np.isfinite(np.asarray(Y)) & np.asarray(alm.layout.mask)[..., None]
        if bad.any():
            raise ValueError(f"patch_targets contain NaN/inf (first at {tuple(np.argwhere(bad)[0])})")
    Y = Y * alm.layout.mask[..., None]
    fn = _fit_batch if Y.ndim == 4 else _fit_one
    return fn(alm, Y, int(max_iters), float(rtol), float(xtol_mm), int(refresh))


@partial(jax.jit, static_argnames=("mode",))
def _stitch(alm, params, mode):
    one = lambda p: _patches.blend(alm.layout, evaluate_alm(alm, p), mode)
    return one(params) if params.w.ndim == 2 else jax.vmap(one)(params)


def stitch(alm: ALM, params: ALMParams, mode: str = "ring") -> Float[Array, "*B V 3"]:
    """One mesh (V, 3) (or (B, V, 3)) from the fitted patches: the weighted average over the patches
    containing each vertex, ``mode`` ``"ring"`` (linear fall-off across the overlap, our choice) or ``"uniform"``."""
    if mode not in ("ring", "uniform"):
        raise ValueError(f"mode must be 'ring' or 'uniform', got {mode!r}")
    return _stitch(alm, params, mode)
