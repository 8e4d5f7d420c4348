"""Patch blendshape models, their fit to a source frame and the transfer to a target (thesis Sec. 4.2.3).

Model (Eq. 4.1 / 4.11). Each patch ``p`` of a :class:`~facejax.retarget.patches.PatchLayout` has its
own coefficients ``alpha_p (N-1,)`` over the restriction of a global rig of ``N`` shapes::

    X_p = pS_0 + sum_i alpha_{p,i} gamma_{p,i} (pS_i - pS_0)

The rigid motion of each patch stays inside the deltas (nothing is factored out), so the coefficients
explain all skin motion and transfer character-specifically (thesis Fig. 4.16).

Fit (Eq. 4.7-4.10, squares restored, sums over (patch, vertex) pairs in mm)::

    E = lam_fit sum_p sum_{v in p} |X_src(v) - R(X_p(v))|^2 + lam_reg sum |alpha|^2
        + lam_o sum_p sum_{q in N(p)} |alpha_p - alpha_q|^2,      R(x) = Q x + t one global rigid motion

Solver (ours: alternation, made fast). For a fixed R the energy is a ridge least-squares problem in alpha whose
normal matrix ``A = lam_fit blockdiag(Gamma G_p Gamma) + lam_reg I + 2 lam_o (L_P (x) I)`` depends only
on the model and gamma, so :func:`prepare_fit` factors it once: sparse Cholesky (CHOLMOD through
:mod:`facejax.geometry.sparse`, float64, about 0.5 s for P (N-1) = 7,600 unknowns; the dense factor
took 11 s and 230 MB and each dense solve costs O(n^2)). A frame then needs only *sufficient
statistics*: with the frame and the model centred, every quantity of a round (the alpha-step
right-hand side, the Kabsch covariance, the Gauss-Newton coupling of R and alpha) is a contraction of
the per-patch moments ``C_{p,i} = sum_v X(v) (pS_i(v) - pS_0(v))^T`` (P, N-1, 3, 3), computed in one
pass over the deltas. The right-hand sides are linear in the 9 entries of C, so one 9-column solve per
frame (plus 13 frame-independent columns solved in :func:`prepare_fit`) gives the alpha-step for *any*
R: the rounds themselves need no further solves and cost O(P (N-1)), independent of the vertex count.

Rounds. Round 1 is the plain alternation (alpha-step from the Kabsch of the neutral onto the frame,
then a Kabsch R-step). Each further round is a Gauss-Newton step on the joint problem (alpha plus a
rotation / translation update), solved exactly through the Schur complement of the 6 rigid unknowns,
whose alpha is then followed by the exact Kabsch R for it. Plain alternation converges only linearly
here, because a global rotation and the jaw / mouth deltas explain similar motion (on SynthFaceDB
10 alternation rounds leave coefficient errors of 1e-2, two joint rounds 1e-3, three reach the float32
floor of about 1e-4); ``solver="alternate"`` keeps plain alternation. Both are exactly equivariant: a rigid
motion of the frame changes only the recovered R.

Transfer (thesis Sec. 4.2.3): ``alpha' = s * s_p * kappa_p * alpha * gamma`` evaluated on the target's patch model
and blended into one mesh with the ring fall-off weights (our choice; :func:`patch_retarget`).
"""

from __future__ import annotations

import numbers
from dataclasses import dataclass
from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import scipy.sparse as sp
from jaxtyping import Array, Float

from facejax import checks
from facejax.geometry import rigid as _rigid
from facejax.geometry import sparse as _sparse
from facejax.retarget import patches as _patches
from facejax.retarget.patches import PatchLayout

__all__ = ["PatchModel", "PatchFitSystem", "PatchFit", "build_patch_blendshape_model", "evaluate_patches",
           "prepare_fit", "fit_frame", "fit_patch_blendshapes", "patch_energy", "transfer_coefficients",
           "check_compatible", "patch_retarget", "blend_target", "SOLVERS"]

SOLVERS = ("gauss_newton", "alternate")


class PatchModel(NamedTuple):
    """A patch blendshape model of one character (Eq. 4.1 / 4.2), padded to the layout's (P, K).

    ``layout``: its :class:`PatchLayout`; ``neutral (V, 3)``: the full neutral ``S_0`` (mm);
    ``base (P, K, 3)``: ``pS_0`` per patch; ``deltas (P, N-1, K, 3)``: ``pS_i - pS_0``; both zero on
    padding. A pytree of arrays."""
    layout: PatchLayout
    neutral: Float[Array, "V 3"]
    base: Float[Array, "P K 3"]
    deltas: Float[Array, "P M K 3"]

    @property
    def n_shapes(self) -> int:
        """N, the number of rig shapes including the neutral."""
        return self.deltas.shape[1] + 1


class _FactorKey:
    """A :class:`~facejax.geometry.sparse.Factor` that hashes and compares by its matrix, so it can be
    static jit data: systems with equal normal matrices (the same model, gamma and weights, prepared
    again) share one compiled fit instead of recompiling for every new factor object."""
    __slots__ = ("factor", "_hash")

    def __init__(self, factor: _sparse.Factor):
        m = factor.matrix
        self.factor = factor
        self._hash = hash((m.shape, m.indptr.tobytes(), m.indices.tobytes(), m.data.tobytes()))

    def __hash__(self):
        return self._hash

    def __eq__(self, other):
        if self is other:
            return True
        if not isinstance(other, _FactorKey) or self._hash != other._hash:
            return False
        a, b = self.factor.matrix, other.factor.matrix
        return (a.shape == b.shape and np.array_equal(a.indptr, b.indptr) and np.array_equal(a.indices, b.indices)
                and np.array_equal(a.data, b.data))


@partial(jax.tree_util.register_dataclass,
         data_fields=["gamma", "lam", "centre", "n_pairs", "sum_base", "sum_delta", "base_dot_delta",
                      "inv_d", "inv_e", "inv_dx"], meta_fields=["cholesky"])
@dataclass(frozen=True)
class PatchFitSystem:
    """What :func:`prepare_fit` precomputes for one (model, gamma, weights).

    ``cholesky``: the sparse Cholesky factor of the normal matrix A, n = P (N-1), as static pytree
    metadata keyed by the matrix (``.factor`` gives the :class:`facejax.geometry.sparse.Factor`);
    ``gamma (P, N-1)``; ``lam (3,)`` = (lam_fit, lam_reg, lam_o); ``centre (3,)``: the neutral's vertex
    centroid; ``n_pairs ()``: number of (patch, vertex) pairs; model moments about ``centre``:
    ``sum_base (3,)`` = sum b, ``sum_delta (P, N-1, 3)`` = sum_v d_{p,i}, ``base_dot_delta (P, N-1)`` =
    sum_v d_{p,i} . b; and frame-independent solves ``inv_d (P, N-1, 3)`` = A^-1 (lam_fit gamma sum_delta),
    ``inv_e (P, N-1)`` = A^-1 (lam_fit gamma base_dot_delta), ``inv_dx (P, N-1, 3, 3)`` [.., i, j] =
    A^-1 (lam_fit gamma (sum_delta x e_j)_i)."""
    cholesky: _FactorKey
    gamma: Array
    lam: Array
    centre: Array
    n_pairs: Array
    sum_base: Array
    sum_delta: Array
    base_dot_delta: Array
    inv_d: Array
    inv_e: Array
    inv_dx: Array

    @property
    def factor(self) -> _sparse.Factor:
        return self.cholesky.factor


class PatchFit(NamedTuple):
    """Result of a patch fit (leading frame axes where batched): ``alpha (P, N-1)``; the rigid
    transform ``R (3, 3)``, ``t (3,)`` with ``X_src ~ R X_p + t``; ``energy ()`` = E_PBS (Eq. 4.10);
    ``fit_rms_mm ()`` = sqrt(E_Fit / #pairs), the RMS data residual over (patch, vertex) pairs."""
    alpha: Array
    R: Array
    t: Array
    energy: Array
    fit_rms_mm: Array


# ---------------------------------------------------------------------------------------------- checks

def _check_frames(model: PatchModel, X, name: str = "X_src"):
    X = jnp.asarray(X)
    V = model.neutral.shape[0]
    if X.ndim not in (2, 3) or X.shape[-2:] != (V, 3):
        raise ValueError(f"{name} must be (V, 3) or (B, V, 3) with V = {V}, got shape {X.shape}")
    if not jnp.issubdtype(X.dtype, jnp.floating):
        X = X.astype(jnp.float32)
    checks.finite(X, name, what="frame" if X.ndim == 3 else "vertex")
    return X.astype(model.base.dtype)


def _check_lam(name: str, x) -> float:
    if not isinstance(x, numbers.Real) or isinstance(x, bool) or not np.isfinite(x) or x < 0:
        raise ValueError(f"{name} must be a finite number >= 0, got {x!r}")
    return float(x)


def _check_per_patch(name: str, x, P: int, M: int | None, lo: float, hi: float | None):
    """A per-shape (M,) / per-patch (P,) or (P, M) control, broadcast to (P,) or (P, M)."""
    shape = (P,) if M is None else (P, M)
    if x is None:
        return jnp.ones(shape, jnp.float32)
    a = jnp.asarray(x, jnp.float32)
    ok = a.shape == shape or a.ndim == 0 or (M is not None and a.shape == (M,))
    if not ok:
        want = f"({P},)" if M is None else f"({M},) per shape or ({P}, {M}) per patch and shape"
        raise ValueError(f"{name} must have shape {want}, got {a.shape}")
    if checks.is_concrete(a):
        an = np.asarray(checks.finite(a, name))
        if an.min() < lo or (hi is not None and an.max() > hi):
            rng = f"[{lo}, {hi}]" if hi is not None else f">= {lo}"
            raise ValueError(f"{name} must lie in {rng}, got range [{an.min():.4g}, {an.max():.4g}]")
    return jnp.broadcast_to(a, shape)


# ---------------------------------------------------------------------------------------------- model

def build_patch_blendshape_model(shapes: Float[Array, "N V 3"], layout: PatchLayout) -> PatchModel:
    """The patch blendshape model of ``shapes (N, V, 3)`` (mm; ``shapes[0]`` the neutral, N >= 2, all in
    one canonical frame) on ``layout`` (Eq. 4.1 / 4.2). float32."""
    S = jnp.asarray(shapes)
    if S.ndim != 3 or S.shape[2] != 3 or S.shape[0] < 2:
        raise ValueError(f"shapes must be (N, V, 3) with N >= 2 (neutral first), got shape {S.shape}")
    if S.shape[1] != layout.n_verts:
        raise ValueError(f"shapes have {S.shape[1]} vertices but the layout has {layout.n_verts}")
    S = S.astype(jnp.float32)
    checks.finite(S, "shapes", what="shape")
    lay = PatchLayout(*(jnp.asarray(a) for a in layout))
    base = _patches.gather(lay, S[0])
    deltas = jax.vmap(lambda s: _patches.gather(lay, s - S[0]))(S[1:])       # (M, P, K, 3)
    return PatchModel(lay, S[0], base, jnp.moveaxis(deltas, 0, 1))


def evaluate_patches(model: PatchModel, coeffs: Float[Array, "... P M"]) -> Float[Array, "... P K 3"]:
    """Every patch of ``model`` at coefficients ``coeffs (..., P, N-1)``:
    ``base_p + sum_i coeffs_{p,i} deltas_{p,i}`` (..., P, K, 3), zero on padding."""
    coeffs = jnp.asarray(coeffs)
    want = model.deltas.shape[:2]
    if coeffs.shape[-2:] != want:
        raise ValueError(f"coeffs must end with (P, N-1) = {tuple(want)}, got {coeffs.shape}")
    return model.base + jnp.einsum("...pm,pmkc->...pkc", coeffs.astype(model.base.dtype), model.deltas)


# ------------------------------------------------------------------------------------------ the fit

def prepare_fit(model: PatchModel, gamma=None, *, lam_fit: float = 1.0, lam_reg: float = 35.0,
                lam_o: float = 100.0, dtype=jnp.float32) -> PatchFitSystem:
    """Assemble and factor the normal matrix of the alpha-step for ``model`` and preference weights
    ``gamma`` (None = 1; (N-1,) per shape or (P, N-1) per patch, in [0, 1]) with the energy weights of
    Eq. 4.10, ``A = lam_fit blockdiag(Gamma_p G_p Gamma_p) + lam_reg I + 2 lam_o (L_P (x) I)``.
    Host work (sparse CHOLMOD factorisation in float64, about 1 s for P (N-1) = 7,600); reuse the
    result for every frame. Raises if A is not positive definite (e.g. lam_reg = 0 with a zero gamma).
    ``dtype``: of the stored arrays (float32; float64 under ``jax.enable_x64`` keeps the precomputed
    solves exact to float64, so that :func:`fit_frame` on a float64 model and frame converges to the
    float64 minimiser, e.g. to check it against another solver)."""
    P, M = model.deltas.shape[:2]
    if not jnp.issubdtype(dtype, jnp.floating):
        raise ValueError(f"dtype must be a float dtype, got {dtype!r}")
    lam_fit, lam_reg, lam_o = (_check_lam(n, x) for n, x in (("lam_fit", lam_fit), ("lam_reg", lam_reg),
                                                                ("lam_o", lam_o)))
    g = np.asarray(_check_per_patch("gamma", gamma, P, M, 0.0, 1.0), np.float64)
    D = np.asarray(model.deltas, np.float64)
    G = np.einsum("pikc,pjkc->pij", D, D) * (g[:, :, None] * g[:, None, :])
    A = (sp.block_diag(list(lam_fit * G), format="csr") + lam_reg * sp.eye(P * M)
         + sp.kron(2.0 * lam_o * _patches.patch_laplacian(model.layout), sp.eye(M)))
    try:
        # cholespy: slower to factorise than the default, faster to solve, and every frame solves with it
        factor = _sparse.factorize(sp.csr_matrix(A), method="cholespy")
    except ValueError:
        raise ValueError("the patch-fit normal matrix is not positive definite: with lam_reg = 0 every "
                         "shape needs gamma > 0 and linearly independent deltas") from None
    mask = np.asarray(model.layout.mask, np.float64)
    centre = np.asarray(model.neutral, np.float64).mean(0)
    bc = (np.asarray(model.base, np.float64) - centre) * mask[..., None]
    sum_delta = D.sum(2)
    base_dot_delta = np.einsum("pkc,pmkc->pm", bc, D)
    dx = np.cross(sum_delta[:, :, None, :], np.eye(3))            # [p, m, j, :] = sum_delta x e_j
    rhs = lam_fit * g[..., None] * np.concatenate([sum_delta, base_dot_delta[..., None],
                                                   np.swapaxes(dx, 2, 3).reshape(P, M, 9)], -1)
    sol = _sparse.solve_host(factor, rhs.reshape(P * M, -1)).reshape(P, M, -1)
    cast = lambda a: jnp.asarray(a, dtype)
    return PatchFitSystem(cholesky=_FactorKey(factor), gamma=cast(g), lam=cast([lam_fit, lam_reg, lam_o]),
                          centre=cast(centre), n_pairs=cast(mask.sum()), sum_base=cast(bc.sum((0, 1))), sum_delta=cast(sum_delta),
                          base_dot_delta=cast(base_dot_delta), inv_d=cast(sol[..., :3]), inv_e=cast(sol[..., 3]),
                          inv_dx=cast(sol[..., 4:].reshape(P, M, 3, 3)))


def _rotation_from_cov(cov):
    """Proper rotation maximising tr(Q^T cov) (Kabsch on a cross-covariance sum x z^T)."""
    u, _, vt = jnp.linalg.svd(cov)
    d = jnp.sign(jnp.linalg.det(u) * jnp.linalg.det(vt))
    d = jnp.where(d == 0, 1.0, d)
    return (u * jnp.stack([jnp.ones_like(d), jnp.ones_like(d), d])) @ vt


def patch_energy(model: PatchModel, system: PatchFitSystem, X: Float[Array, "V 3"], alpha, R, t):
    """E_PBS of Eq. 4.10 and E_Fit (both ()) evaluated directly on the residuals; a reference for the
    fit and for tests. ``alpha (P, N-1)`` are the fit coefficients (gamma applied inside)."""
    lay = model.layout
    lam_fit, lam_reg, lam_o = system.lam
    Z = evaluate_patches(model, system.gamma * alpha)
    Xg = _patches.gather(lay, X)
    r = (Xg - Z @ R.T - t) * lay.mask[..., None]
    e_fit = jnp.sum(r * r)
    diff = alpha[lay.pairs[:, 0]] - alpha[lay.pairs[:, 1]]
    e_o = 2.0 * jnp.sum(diff * diff)          # Eq. 4.9 sums over p and q in N(p): each pair twice
    return lam_fit * e_fit + lam_reg * jnp.sum(alpha * alpha) + lam_o * e_o, e_fit


def _fit(model: PatchModel, system: PatchFitSystem, X, rigid_weights, n_alt: int, solver: str):
    lay = model.layout
    P, M = model.deltas.shape[:2]
    lam_fit = system.lam[0]
    gam, n, d, sb = system.gamma, system.n_pairs, system.sum_delta, system.sum_base
    mask = lay.mask.astype(X.dtype)

    # Initial R: Kabsch of the neutral onto the frame (optionally weighted to a stable region).
    R0, t0 = _rigid.kabsch(model.neutral, X, rigid_weights)

    # Per-frame moments over (patch, vertex) pairs, with the frame centred on its centroid and the
    # model on the neutral's, so float32 sums do not cancel. t' below is the translation in these
    # coordinates and s = Q^T t'.
    mx = jnp.mean(X, 0)
    Xg = _patches.gather(lay, X - mx) * mask[..., None]                       # (P, K, 3)
    bc = (model.base - system.centre) * mask[..., None]
    sx = jnp.sum(Xg, (0, 1))
    Sxx = jnp.einsum("pka,pkb->ab", Xg, Xg)
    Cxb = jnp.einsum("pka,pkb->ab", Xg, bc)
    C = jnp.einsum("pka,pmkb->pmab", Xg, model.deltas)                        # (P, M, 3, 3)
    # The only sparse solve of the frame: every alpha-step right-hand side is
    # lam_fit gamma (<Q, C> - d . s - e), linear in the 9 entries of C, so A^-1 of those 9 columns
    # (and the precomputed solves for d and e) give the alpha-step for any R as a contraction.
    Ch = _sparse.solve(system.factor, (lam_fit * gam[..., None, None] * C).reshape(P * M, 9)).reshape(P, M, 3, 3)

    def alpha_step(Q, tp):
        return jnp.einsum("ab,pmab->pm", Q, Ch) - system.inv_d @ (Q.T @ tp) - system.inv_e

    def r_step(alpha):
        beta = gam * alpha
        sz = sb + jnp.einsum("pm,pma->a", beta, d)
        cov = Cxb + jnp.einsum("pm,pmab->ab", beta, C) - jnp.outer(sx, sz) / n
        Q = _rotation_from_cov(cov)
        return Q, (sx - Q @ sz) / n

    def alternate(carry, _):
        Q, tp = r_step(carry[0])
        return (alpha_step(Q, tp), Q, tp), None

    def gauss_newton(carry, _):
        alpha, Q, tp = carry
        beta = gam * alpha
        # Joint step in (alpha, w, tau) on the residual r = Y - Z, Y = Q^T (X - t): with the update
        # Q <- Q exp([w]x), t <- t + Q tau, dr = [Y]x w - tau - B Gamma d_alpha. Its normal equations
        # [[A, E], [E^T, F]] are solved through the Schur complement of the 6 rigid unknowns.
        s = Q.T @ tp
        u = _rigid.vee_cross(jnp.einsum("pmab,ac->pmbc", C, Q)) - jnp.cross(d, s)    # sum_v delta x Y (P, M, 3)
        E = jnp.concatenate([-lam_fit * gam[..., None] * u, lam_fit * gam[..., None] * d], -1)   # (P, M, 6)
        AinvE = jnp.concatenate([-_rigid.vee_cross(jnp.einsum("pmab,ac->pmbc", Ch, Q)) + system.inv_dx @ s,
                                 system.inv_d], -1)
        sY = Q.T @ (sx - n * tp)
        SYY = Q.T @ (Sxx - jnp.outer(sx, tp) - jnp.outer(tp, sx) + n * jnp.outer(tp, tp)) @ Q
        H_wt = lam_fit * _rigid.skew(sY)
        F = jnp.block([[lam_fit * (jnp.trace(SYY) * jnp.eye(3) - SYY), H_wt], [H_wt.T, lam_fit * n * jnp.eye(3)]])
        sz = sb + jnp.einsum("pm,pma->a", beta, d)
        SYZ = Q.T @ (Cxb + jnp.einsum("pm,pmab->ab", beta, C) - jnp.outer(tp, sz))
        # Rigid gradient: ~0 right after a Kabsch step, kept so this stays the full joint GN step.
        g_rho = lam_fit * jnp.concatenate([_rigid.vee_cross(SYZ), sz - sY])
        alpha_lin = alpha_step(Q, tp)             # A^-1 g_alpha = alpha - alpha_lin
        S = F - jnp.einsum("pmi,pmj->ij", E, AinvE)
        rho = jnp.linalg.solve(S, jnp.einsum("pmi,pm->i", E, alpha - alpha_lin) - g_rho)
        alpha = alpha_lin - AinvE @ rho
        # The rigid part of the step is replaced by the exact Kabsch R for the new alpha.
        Q, tp = r_step(alpha)
        return (alpha, Q, tp), None

    # Round 1: alpha-step from the initial R, then the Kabsch R-step; then n_alt - 1 further rounds.
    alpha = alpha_step(R0, R0 @ system.centre + t0 - mx)
    Q, tp = r_step(alpha)
    if solver == "gauss_newton":
        (alpha, Q, tp), _ = jax.lax.scan(gauss_newton, (alpha, Q, tp), None, length=n_alt - 1)
    else:       # plain alternation; finish on an R-step like the other branch
        (alpha, _, _), _ = jax.lax.scan(alternate, (alpha, Q, tp), None, length=n_alt - 1)
        Q, tp = r_step(alpha)
    t = tp + mx - Q @ system.centre
    energy, e_fit = patch_energy(model, system, X, alpha, Q, t)
    return PatchFit(alpha, Q, t, energy, jnp.sqrt(e_fit / n))


def fit_frame(model: PatchModel, system: PatchFitSystem, X_src: Float[Array, "V 3"],
              rigid_weights: Float[Array, "V"] | None = None, *, n_alt: int = 5,
              solver: str = "gauss_newton") -> PatchFit:
    """Fit ``model`` to one frame ``X_src (V, 3)`` (mm) with a system from :func:`prepare_fit`.

    Pure and jit/vmap friendly (``jax.vmap(fit_frame, (None, None, 0))`` fits a batch); values are not
    checked here (see :func:`fit_patch_blendshapes`). ``rigid_weights (V,)``: weights of the initial
    Kabsch of the neutral onto the frame (e.g. a stable-region mask; default all ones). ``n_alt``:
    rounds (the first is an alpha-step and a Kabsch R-step from that initial R; each further round a
    Gauss-Newton step, or with ``solver="alternate"`` another alpha / R alternation)."""
    return _fit(model, system, X_src, rigid_weights, n_alt, solver)


_fit_one = jax.jit(_fit, static_argnames=("n_alt", "solver"))
_fit_batch = jax.jit(jax.vmap(_fit, in_axes=(None, None, 0, None, None, None)), static_argnames=("n_alt", "solver"))


def fit_patch_blendshapes(model: PatchModel, X_src: Float[Array, "V 3"] | Float[Array, "B V 3"], gamma=None, *,
                          lam_fit: float = 1.0, lam_reg: float = 35.0, lam_o: float = 100.0, n_alt: int = 5,
                          rigid_weights: Float[Array, "V"] | None = None, solver: str = "gauss_newton",
                          system: PatchFitSystem | None = None) -> PatchFit:
    """Fit the source patch model to one frame (V, 3) or a batch of frames (B, V, 3) (Eq. 4.10).

    ``gamma``: preference weights (see :func:`prepare_fit`); ``lam_*``: Eq. 4.10 weights (thesis 1, 35,
    100); ``system``: a prepared system to reuse (then gamma and the weights come from it and must not
    be passed differently); ``n_alt``, ``rigid_weights``, ``solver``: see :func:`fit_frame`. Checks the
    inputs (shapes, NaN), compiles once per shape and returns a :class:`PatchFit` with a leading batch
    axis for batched input."""
    X = _check_frames(model, X_src)
    if not isinstance(n_alt, numbers.Integral) or isinstance(n_alt, bool) or n_alt < 1:
        raise ValueError(f"n_alt must be an int >= 1, got {n_alt!r}")
    if solver not in SOLVERS:
        raise ValueError(f"solver must be one of {SOLVERS}, got {solver!r}")
    if rigid_weights is not None:
        rigid_weights = jnp.asarray(rigid_weights, X.dtype)
        if rigid_weights.shape != (X.shape[-2],):
            raise ValueError(f"rigid_weights must have shape ({X.shape[-2]},), got {rigid_weights.shape}")
        checks.finite(rigid_weights, "rigid_weights")
        if checks.is_concrete(rigid_weights) and (float(jnp.min(rigid_weights)) < 0 or float(jnp.sum(rigid_weights)) <= 0):
            raise ValueError("rigid_weights must be >= 0 with a positive sum")
    if system is None:
        system = prepare_fit(model, gamma, lam_fit=lam_fit, lam_reg=lam_reg, lam_o=lam_o)
    elif gamma is not None:
        raise ValueError("pass gamma to prepare_fit when giving a prepared system")
    if system.gamma.shape != model.deltas.shape[:2]:
        raise ValueError(f"system was prepared for (P, N-1) = {system.gamma.shape}, model has "
                         f"{tuple(model.deltas.shape[:2])}")
    fn = _fit_batch if X.ndim == 3 else _fit_one
    return fn(model, system, X, rigid_weights, int(n_alt), solver)


# ------------------------------------------------------------------------------------------ transfer

def transfer_coefficients(alpha: Float[Array, "... P M"], gamma=None, global_strength: float = 1.0,
                          patch_strength: Float[Array, "P"] | None = None, kappa: Float[Array, "P"] | None = None
                          ) -> Float[Array, "... P M"]:
    """Coefficients to evaluate on the target (thesis Sec. 4.2.3): ``s * s_p * kappa_p * alpha * gamma``.

    ``alpha (..., P, N-1)`` from the fit; ``gamma`` as given to the fit (None = 1); ``global_strength``
    s (finite, e.g. 1.5 exaggerates); ``patch_strength (P,)`` s_p >= 0 (a painted map, e.g. 0 to leave a
    region neutral); ``kappa (P,)``: calibrated strength map (thesis Fig. 4.18), >= 0."""
    alpha = jnp.asarray(alpha)
    if alpha.ndim < 2:
        raise ValueError(f"alpha must be (..., P, N-1), got shape {alpha.shape}")
    P, M = alpha.shape[-2:]
    s = jnp.asarray(global_strength)
    if s.ndim != 0 or not jnp.issubdtype(s.dtype, jnp.number) or (checks.is_concrete(s) and not np.isfinite(float(s))):
        raise ValueError(f"global_strength must be a finite scalar, got {global_strength!r}")
    g = _check_per_patch("gamma", gamma, P, M, 0.0, 1.0)
    sp_ = _check_per_patch("patch_strength", patch_strength, P, None, 0.0, None)
    k = _check_per_patch("kappa", kappa, P, None, 0.0, None)
    return s * (sp_ * k)[:, None] * g * alpha


def check_compatible(src: PatchModel, tgt: PatchModel) -> None:
    """Raise ValueError unless source and target patch models can exchange coefficients: the same
    patch count P and shape count N; with the same vertex count (shared topology) also the same
    cores, since patches must correspond one-to-one by index (thesis Sec. 4.2.3)."""
    if src.deltas.shape[0] != tgt.deltas.shape[0]:
        raise ValueError(f"source and target layouts differ: {src.deltas.shape[0]} vs {tgt.deltas.shape[0]} patches")
    if src.n_shapes != tgt.n_shapes:
        raise ValueError(f"source and target rigs differ: {src.n_shapes} vs {tgt.n_shapes} shapes")
    if src.neutral.shape == tgt.neutral.shape and checks.is_concrete(src.layout.core, tgt.layout.core) \
            and not np.array_equal(np.asarray(src.layout.core), np.asarray(tgt.layout.core)):
        raise ValueError("source and target share a vertex count but their patch cores differ; build both "
                         "models on one layout (or use patches.transfer_patch_layout for another topology)")


def patch_retarget(src: PatchModel, tgt: PatchModel, X_src: Float[Array, "V_S 3"] | Float[Array, "B V_S 3"], *,
                   gamma=None, global_strength: float = 1.0, patch_strength: Float[Array, "P"] | None = None,
                   kappa: Float[Array, "P"] | None = None, stitch: str = "ring", system: PatchFitSystem | None = None,
                   **fit_kwargs) -> tuple[Float[Array, "... V_T 3"], PatchFit]:
    """Local-only retarget (step 1 of thesis Sec. 4.2.3, without the ALM): fit ``src`` to the frame(s), transfer
    the coefficients with the artist controls (:func:`transfer_coefficients`), evaluate the target
    patches and blend them (``stitch``: ``"ring"`` fall-off (our choice) or ``"uniform"`` average).

    Returns the target frame(s) ``(V_T, 3)`` / ``(B, V_T, 3)`` in the canonical frame (the source's rigid
    motion is not applied) and the source :class:`PatchFit`. ``fit_kwargs`` go to
    :func:`fit_patch_blendshapes` (``lam_*``, ``n_alt``, ``rigid_weights``, ``solver``)."""
    check_compatible(src, tgt)
    P, M = src.deltas.shape[:2]
    if system is not None:
        if gamma is not None:
            raise ValueError("with a prepared system, gamma comes from prepare_fit; do not pass it again")
        gamma = system.gamma
    g = _check_per_patch("gamma", gamma, P, M, 0.0, 1.0)
    if stitch not in ("ring", "uniform"):
        raise ValueError(f"stitch must be 'ring' or 'uniform', got {stitch!r}")
    alpha_t_fn = partial(transfer_coefficients, gamma=g, global_strength=global_strength,
                         patch_strength=patch_strength, kappa=kappa)
    alpha_t_fn(jnp.zeros((P, M)))             # validate the controls before the (costly) fit
    fit = fit_patch_blendshapes(src, X_src, None if system is not None else g, system=system, **fit_kwargs)
    alpha_t = alpha_t_fn(fit.alpha)
    out = blend_target(tgt, alpha_t, stitch)
    return out, fit


@partial(jax.jit, static_argnames=("stitch",))
def blend_target(tgt: PatchModel, alpha_t: Float[Array, "*B P M"], stitch: str) -> Float[Array, "*B V 3"]:
    """The target frame ``(V, 3)`` (or a batch ``(B, V, 3)``) from transferred coefficients ``alpha_t``
    ``(P, N-1)`` (or ``(B, P, N-1)``): every patch of ``tgt`` evaluated (:func:`evaluate_patches`) and
    blended with ``stitch`` (``"ring"`` fall-off of R-9 or ``"uniform"`` average). Jitted, ``stitch``
    static."""
    if stitch not in ("ring", "uniform"):
        raise ValueError(f"stitch must be 'ring' or 'uniform', got {stitch!r}")
    if alpha_t.ndim not in (2, 3):
        raise ValueError(f"alpha_t must be (P, N-1) or (B, P, N-1), got shape {alpha_t.shape}")
    one = lambda a: _patches.blend(tgt.layout, evaluate_patches(tgt, a), stitch)
    return one(alpha_t) if alpha_t.ndim == 2 else jax.vmap(one)(alpha_t)
