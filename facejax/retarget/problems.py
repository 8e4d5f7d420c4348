"""The retargeting fits posed as optimistix least-squares problems (thesis Eq. 4.7-4.10 and 4.12).

As :mod:`facejax.geometry.problems`: each fit is a residual function ``fn(y, args) -> residuals`` (a
dict of arrays) for ``optimistix.least_squares(fn, solver, y0, args=args)``, with a validated ``args``
builder, a start ``y0``, a decoder from ``y`` to the fit's result, and a ``solve_*`` convenience
that runs a sensible default solver:

==============  ==========================  =============================  ==============================
fit             args / y0                   residuals (decoder)            default solver
==============  ==========================  =============================  ==============================
patch fit       :func:`patch_fit_args`,     :func:`patch_fit_residuals`    Gauss-Newton, steps through
(Eq. 4.7-4.10)  :func:`patch_fit_init`      (:func:`patch_fit_transform`)  the Schur complement of the
                                                                           6 rigid unknowns and the
                                                                           sparse factor of A
ALM fit         :func:`alm_args`,           :func:`alm_residuals`          Gauss-Newton, steps by
(Eq. 4.12)      :func:`alm_init`            (:func:`alm_params`)           conjugate gradients
                                                                           preconditioned by the
                                                                           (6+K)-blocks of the patches
==============  ==========================  =============================  ==============================

The fast paths stay :func:`facejax.retarget.patch_fit.fit_frame` (sufficient statistics, a fixed
number of rounds) and :func:`facejax.retarget.alm.fit_alm` (block-Jacobi Levenberg-Marquardt); these
problems minimise the same energies and add what a generic solver gives: residuals that compose with
other terms, ``jit`` / ``vmap`` of the whole solve, and derivatives of the solution with respect to
the data by the implicit function theorem (optimistix's ``ImplicitAdjoint``), through the same
structured linear solvers.

Units are millimetres. Rotations are rotation vectors (radians) about reference rotations held in
``args`` (``Q = exp([rotvec]x) Q_ref``; by default the fast paths' own starting rotations, so
``y = 0`` starts where they start) and translations are parametrised about centroids, which
decouples them from the rotations.

**Patch fit.** Unknowns :class:`PatchFitParams`: ``alpha (P, N-1)``, one global ``rotvec (3,)``
and ``shift (3,)``. Residuals ``{"data", "ridge", "overlap"}``. For any rotation the alpha-alpha
block of the Gauss-Newton matrix is the constant matrix ``A`` that
:func:`~facejax.retarget.patch_fit.prepare_fit` factorises (rotations preserve lengths), and it is
also that block of the Hessian (the residuals are linear in alpha). :class:`PatchSchurSolver` uses
this: it reads the 6 rigid columns off the operator (6 products) and solves through the Schur
complement of the rigid unknowns with the cached sparse factor, so a Gauss-Newton step costs two
sparse solves and is exact, and the same solver serves the implicit-differentiation system. (It is
exact only when the alpha-alpha block is ``A``: not for Levenberg-Marquardt's damped ``A + lambda I``.)

**ALM fit.** Unknowns :class:`ALMUnknowns`: per patch ``rotvec (P, 3)``, ``shift (P, 3)`` and
weights ``w (P, K)``. Residuals ``{"data", "anatomy", "overlap", "ridge"}``. Data, anatomy and ridge
are block diagonal over the patches (one 6+K block each); only the overlap term couples patches that
share a vertex, weakly (``lam_o (|P(v)| - 1)`` against ``lam_d + lam_a1``). Our choice,
:class:`ALMBlockSolver`: conjugate gradients on the whole symmetric operator, preconditioned by
(6+K) x (6+K) diagonal blocks read off an operator by colored probing: patches are colored so that no
two sharing a vertex share a color (:func:`block_colors`, 5-8 colors on the test layouts), and one
product per (color, unknown) pair gives every block of that color exactly. Why this and not the fast
path's block-Jacobi step (the coupling dropped): a dropped coupling is fine inside an iteration whose
gradient is exact, but the implicit-differentiation solve must be exact, and so must a step that
optimistix's convergence test trusts; with the blocks as preconditioner the coupling costs only a
few CG iterations (about 8 for 1e-10 in float64), because it is weak. Probing keeps the solver
generic over the operators it meets (the Gauss-Newton matrix behind ``lineax.Normal``,
Levenberg-Marquardt's damped one, the Hessian of the adjoint), with no hand-written block formulas
to keep in step with the residuals. It costs ``colors x (6+K)`` products, so :func:`solve_alm`
probes the Gauss-Newton matrix once, at the start, and keeps those blocks (they change slowly; the
fast path, too, rebuilds its blocks only every 10 steps): on the test model this cut a float64 solve
from 1.9 s to 0.3 s. The adjoint probes the Hessian at the solution, so its preconditioner is exact.
The termination test scales each weight's step by how far its shape moves the patch
(:func:`alm_solver` says why). A dense solve is no option: the Jacobian of the 5k-vertex, 40-patch
model of ``tests/retarget/test_alm.py`` has 143k rows and 840 columns (1 GB in float64).

Example: ``docs/solvers.md`` (its code blocks run in ``tests/test_docs.py``).
"""

from __future__ import annotations

import numbers
from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import lineax as lx
import numpy as np
import optimistix as optx
import scipy.sparse as sp
from jaxtyping import Array, Bool, Float

from facejax import checks
from facejax.geometry import problems as _gp
from facejax.geometry import rigid as _rigid
from facejax.geometry import sparse as _sparse
from facejax.retarget import alm as _alm
from facejax.retarget import patch_fit as _pf
from facejax.retarget import patches as _patches

__all__ = [
    "PatchFitArgs", "PatchFitParams", "PatchProblemFit", "PatchSchurSolver", "patch_fit_args", "patch_fit_init",
    "patch_fit_residuals", "patch_fit_transform", "patch_fit_solver", "patch_fit_adjoint", "solve_patch_fit",
    "ALMArgs", "ALMUnknowns", "ALMProblemFit", "ALMBlockSolver", "block_colors", "alm_args", "alm_init",
    "alm_residuals", "alm_params", "alm_blocks", "alm_solver", "alm_adjoint", "solve_alm",
]


# ------------------------------------------------------------------------------------------- shared

def _dtype(dtype):
    d = jnp.dtype(jnp.result_type(float) if dtype is None else dtype)
    if not jnp.issubdtype(d, jnp.floating):
        raise ValueError(f"dtype must be a float dtype, got {dtype!r}")
    return d


def _rotations(R, shape, dtype, name="rotation"):
    """Checked rotation matrices of ``shape`` ((3, 3) or (P, 3, 3)): finite, orthonormal, det +1."""
    R = jnp.asarray(R)
    if R.shape != shape:
        raise ValueError(f"{name} must be {shape} rotation matrices, got shape {R.shape}")
    checks.finite(R, name)
    if checks.is_concrete(R):
        Rn = np.asarray(R, np.float64).reshape(-1, 3, 3)
        err = float(np.abs(np.swapaxes(Rn, -1, -2) @ Rn - np.eye(3)).max())
        det = np.linalg.det(Rn)
        if err > 1e-3 or (det < 0).any():
            raise ValueError(f"{name} must be rotations (orthonormal, det +1), found |R^T R - I| = {err:.3g} "
                             f"and det down to {det.min():.3g}")
    return R.astype(dtype)


# jitted once, so that building args eagerly is one call, not op-by-op dispatch
_init_alm = jax.jit(_alm.init_alm)


@jax.jit
def _kabsch(src, dst):
    return _rigid.weighted_procrustes(src, dst, jnp.ones(src.shape[:1], src.dtype), False)[1]


def _cast(tree, dtype):
    """Float leaves of a pytree cast to ``dtype`` (index and mask arrays kept)."""
    return jax.tree.map(lambda a: a.astype(dtype) if jnp.issubdtype(a.dtype, jnp.floating) else a, tree)


# ------------------------------------------------------------------------------ patch fit (Eq. 4.10)

class PatchFitArgs(NamedTuple):
    """``args`` of :func:`patch_fit_residuals` (build with :func:`patch_fit_args`): the ``model``
    (:class:`~facejax.retarget.patch_fit.PatchModel`, cast to the fit's dtype), the frame restricted to
    the patches ``target (P, K, 3)`` mm (zero on padding), ``gamma (P, N-1)``, ``scale (3,)`` =
    ``sqrt(lam_fit), sqrt(lam_reg), sqrt(2 lam_o)``, the reference rotation ``R_ref (3, 3)`` and the
    centroids over (patch, vertex) pairs of the neutral patches ``model_centre (3,)`` and of the
    frame ``target_centre (3,)``."""
    model: _pf.PatchModel
    target: Float[Array, "P K 3"]
    gamma: Float[Array, "P M"]
    scale: Float[Array, "3"]
    R_ref: Float[Array, "3 3"]
    model_centre: Float[Array, "3"]
    target_centre: Float[Array, "3"]


class PatchFitParams(NamedTuple):
    """Unknowns of the patch fit: ``alpha (P, N-1)``, ``rotvec (3,)`` rad (``R = exp([rotvec]x) R_ref``)
    and ``shift (3,)`` mm: ``x -> R (x - model_centre) + target_centre + shift``."""
    alpha: Float[Array, "P M"]
    rotvec: Float[Array, "3"]
    shift: Float[Array, "3"]


class PatchProblemFit(NamedTuple):
    """Result of :func:`solve_patch_fit`, laid out as :class:`~facejax.retarget.patch_fit.PatchFit`
    (``alpha (P, N-1)``, ``R (3, 3)``, ``t (3,)`` with ``X_src ~ R X_p + t``, ``energy ()`` E_PBS,
    ``fit_rms_mm ()``) plus solver ``steps ()`` and ``converged ()``."""
    alpha: Array
    R: Array
    t: Array
    energy: Array
    fit_rms_mm: Array
    steps: Array
    converged: Array


def _check_system(model: _pf.PatchModel, system: _pf.PatchFitSystem):
    if not isinstance(system, _pf.PatchFitSystem):
        raise ValueError(f"system must be a PatchFitSystem from patch_fit.prepare_fit, got {type(system).__name__}")
    if tuple(system.gamma.shape) != tuple(model.deltas.shape[:2]):
        raise ValueError(f"system was prepared for (P, N-1) = {tuple(system.gamma.shape)}, model has "
                         f"{tuple(model.deltas.shape[:2])}")


def patch_fit_args(model: _pf.PatchModel, system: _pf.PatchFitSystem, X_src: Float[Array, "V 3"], *,
                   rotation: Float[Array, "3 3"] | None = None, dtype=None) -> PatchFitArgs:
    """Checked ``args`` of the patch fit of one frame ``X_src (V, 3)`` mm with the weights and gamma
    of ``system`` (:func:`~facejax.retarget.patch_fit.prepare_fit` for ``model``). ``rotation``: the
    reference ``R_ref (3, 3)``; default the Kabsch rotation of the neutral onto the frame, the fast
    path's start (held constant for derivatives: the minimiser does not depend on it). ``dtype``: of
    the fit (default JAX's default float: float64 under ``jax.enable_x64``; a float64 fit wants a
    system prepared with ``dtype=float64``, else weights that float32 cannot hold, e.g. 0.85, leave
    ~1e-8 relative between the residuals and the factorised ``A``, and :class:`PatchSchurSolver`'s
    steps and derivatives are only that exact). Raises ValueError on a wrong shape, a system of
    another model and, for concrete arrays, NaN / inf."""
    _check_system(model, system)
    dtype = _dtype(dtype)
    V = model.neutral.shape[0]
    X = jnp.asarray(X_src)
    if X.shape != (V, 3):
        raise ValueError(f"X_src must be ({V}, 3), got shape {X.shape} (vmap for several frames)")
    X = checks.finite(X, "X_src", what="vertex").astype(dtype)
    model = _cast(model, dtype)
    lay = model.layout
    m = lay.mask.astype(dtype)[..., None]
    n = jnp.sum(m)
    target = _patches.gather(lay, X) * m
    if rotation is None:
        R_ref = jax.lax.stop_gradient(_kabsch(model.neutral, X))
    else:
        R_ref = _rotations(rotation, (3, 3), dtype)
    lam = system.lam.astype(dtype)
    scale = jnp.sqrt(jnp.stack([lam[0], lam[1], 2.0 * lam[2]]))
    return PatchFitArgs(model, target, system.gamma.astype(dtype), scale, R_ref,
                        jnp.sum(model.base * m, (0, 1)) / n, jnp.sum(target, (0, 1)) / n)


def patch_fit_init(args: PatchFitArgs, alpha: Float[Array, "P M"] | None = None) -> PatchFitParams:
    """``y0`` of the patch fit: the reference rotation, centroids aligned, and ``alpha`` (default 0)."""
    dtype = args.target.dtype
    shape = args.gamma.shape
    if alpha is None:
        a = jnp.zeros(shape, dtype)
    else:
        a = jnp.asarray(alpha)
        if a.shape != shape:
            raise ValueError(f"alpha must be {tuple(shape)}, got shape {a.shape}")
        a = checks.finite(a, "alpha").astype(dtype)
    z = jnp.zeros((3,), dtype)
    return PatchFitParams(a, z, z)


def _patch_moved(y: PatchFitParams, args: PatchFitArgs):
    R = _rigid.rotvec_to_matrix(y.rotvec) @ args.R_ref
    Z = _pf.evaluate_patches(args.model, args.gamma * y.alpha)
    return (Z - args.model_centre) @ R.T + args.target_centre + y.shift


def patch_fit_residuals(y: PatchFitParams, args: PatchFitArgs) -> dict:
    """Eq. 4.7-4.10's residuals at ``y``, a dict: ``"data"`` (P, K, 3) mm,
    ``sqrt(lam_fit) (X_src(v) - R(X_p(v)))`` on every (patch, vertex) pair (0 on padding);
    ``"ridge"`` (P, N-1) ``sqrt(lam_reg) alpha``; ``"overlap"`` (E, N-1)
    ``sqrt(2 lam_o) (alpha_p - alpha_q)`` over the layout's neighbour pairs (Eq. 4.9 counts each pair
    twice). Their squared norm is :func:`~facejax.retarget.patch_fit.patch_energy`'s E_PBS."""
    m = args.model.layout.mask.astype(args.target.dtype)[..., None]
    pairs = args.model.layout.pairs
    return {"data": args.scale[0] * m * (args.target - _patch_moved(y, args)),
            "ridge": args.scale[1] * y.alpha,
            "overlap": args.scale[2] * (y.alpha[pairs[:, 0]] - y.alpha[pairs[:, 1]])}


def patch_fit_transform(y: PatchFitParams, args: PatchFitArgs
                        ) -> tuple[Float[Array, "P M"], Float[Array, "3 3"], Float[Array, "3"]]:
    """``(alpha (P, N-1), R (3, 3), t (3,))`` from unknowns ``y``, with ``X_src ~ R X_p + t``."""
    R = _rigid.rotvec_to_matrix(y.rotvec) @ args.R_ref
    return y.alpha, R, args.target_centre + y.shift - R @ args.model_centre


class PatchSchurSolver(lx.AbstractLinearSolver):
    """A lineax solver for symmetric operators on :class:`PatchFitParams` whose alpha-alpha block is
    the factorised matrix ``A`` of :func:`~facejax.retarget.patch_fit.prepare_fit`: the patch fit's
    Gauss-Newton matrix (as ``lineax.Normal(PatchSchurSolver(factor))`` on the Jacobian) and its
    Hessian (the implicit adjoint). ``init`` applies the operator to the 6 rigid unit vectors, giving
    the coupling ``E (n, 6)`` and the rigid block ``F (6, 6)``; each solve is then
    ``x_rigid = S^-1 (b_rigid - E^T A^-1 b_alpha)``, ``x_alpha = A^-1 (b_alpha - E x_rigid)`` with
    the Schur complement ``S = F - E^T A^-1 E``: two solves with the cached factor (one of them, for
    ``A^-1 E``, in ``init``). Exact for such operators; wrong for others (e.g. the damped
    ``A + lambda I`` of Levenberg-Marquardt), which it cannot detect."""

    factor: _sparse.Factor = eqx.field(static=True)

    def init(self, operator: lx.AbstractLinearOperator, options):
        s = operator.in_structure()
        if not isinstance(s, PatchFitParams) or int(np.prod(s.alpha.shape)) != self.factor.n:
            raise ValueError(f"PatchSchurSolver needs an operator on PatchFitParams with {self.factor.n} "
                             f"coefficients, got input structure {s}")
        dtype = s.alpha.dtype

        def column(k):
            e = jnp.zeros(6, dtype).at[k].set(1.0)
            out = operator.mv(PatchFitParams(jnp.zeros(s.alpha.shape, dtype), e[:3], e[3:]))
            return out.alpha.reshape(-1), jnp.concatenate([out.rotvec, out.shift])

        E, F = jax.vmap(column, out_axes=(1, 0))(jnp.arange(6))           # (n, 6), (6, 6)
        AinvE = _sparse.solve(self.factor, E)
        S = 0.5 * (F + F.T) - E.T @ AinvE
        return E, AinvE, S

    def compute(self, state, vector: PatchFitParams, options):
        E, AinvE, S = state
        Ab = _sparse.solve(self.factor, vector.alpha.reshape(-1))
        x_r = jnp.linalg.solve(S, jnp.concatenate([vector.rotvec, vector.shift]) - E.T @ Ab)
        x_a = (Ab - AinvE @ x_r).reshape(vector.alpha.shape)
        return PatchFitParams(x_a, x_r[:3], x_r[3:]), lx.RESULTS.successful, {}

    def transpose(self, state, options):
        return state, options  # symmetric operators only

    def conj(self, state, options):
        return state, options  # real

    def assume_full_rank(self):
        return True


def patch_fit_solver(system: _pf.PatchFitSystem, *, rtol: float | None = None, atol: float | None = None,
                     dtype=None) -> optx.GaussNewton:
    """``optimistix.GaussNewton`` whose steps solve through :class:`PatchSchurSolver` with the
    system's factor. Tolerances as :mod:`facejax.geometry.problems` (1e-8 in float64, 1e-4 in
    float32; ``dtype`` default JAX's default float)."""
    rtol, atol = _gp.tolerances(_dtype(dtype), rtol, atol)
    return optx.GaussNewton(rtol=rtol, atol=atol, linear_solver=lx.Normal(PatchSchurSolver(system.factor)))


def patch_fit_adjoint(system: _pf.PatchFitSystem) -> optx.ImplicitAdjoint:
    """``optimistix.ImplicitAdjoint`` through :class:`PatchSchurSolver`: the Hessian's alpha-alpha block
    is ``A`` too, so derivatives cost 6 Hessian products and two sparse solves."""
    return optx.ImplicitAdjoint(linear_solver=PatchSchurSolver(system.factor))


def solve_patch_fit(model: _pf.PatchModel, system: _pf.PatchFitSystem, X_src: Float[Array, "V 3"], *,
                    rotation: Float[Array, "3 3"] | None = None, init: Float[Array, "P M"] | None = None,
                    solver: optx.AbstractLeastSquaresSolver | None = None, max_steps: int = 32,
                    rtol: float | None = None, atol: float | None = None, dtype=None) -> PatchProblemFit:
    """The patch fit of Eq. 4.10 for one frame ``X_src (V, 3)`` mm, the energy of
    :func:`facejax.retarget.patch_fit.fit_frame` (weights and gamma from ``system``), by Gauss-Newton
    on :func:`patch_fit_residuals` (:func:`patch_fit_solver`; ``solver`` any other optimistix
    least-squares solver), from ``rotation`` (see :func:`patch_fit_args`) and coefficients ``init``
    (P, N-1) (default 0). jit / vmap friendly (``jax.vmap`` over frames); derivatives with respect to
    the frame by the implicit function theorem (:func:`patch_fit_adjoint`). Returns a
    :class:`PatchProblemFit` (no error when not converged: see ``converged``)."""
    args = patch_fit_args(model, system, X_src, rotation=rotation, dtype=dtype)
    dtype = args.target.dtype
    solver = patch_fit_solver(system, rtol=rtol, atol=atol, dtype=dtype) if solver is None else solver
    sol = optx.least_squares(patch_fit_residuals, solver, patch_fit_init(args, init), args=args,
                             max_steps=checks.integer(max_steps, "max_steps", lo=1), throw=False,
                             adjoint=patch_fit_adjoint(system))
    alpha, R, t = patch_fit_transform(sol.value, args)
    r = patch_fit_residuals(sol.value, args)
    energy = sum(jnp.sum(v * v) for v in r.values())
    m = args.model.layout.mask.astype(dtype)[..., None]
    e_fit = jnp.sum((m * (args.target - _patch_moved(sol.value, args))) ** 2)
    return PatchProblemFit(alpha, R, t, energy, jnp.sqrt(e_fit / jnp.sum(m)), sol.stats["num_steps"],
                           _gp.converged(sol))


# ------------------------------------------------------------------------------------ ALM (Eq. 4.12)

class ALMArgs(NamedTuple):
    """``args`` of :func:`alm_residuals` (build with :func:`alm_args`): the ``alm``
    (:class:`~facejax.retarget.alm.ALM`, cast to the fit's dtype), patch ``targets (P, Kp, 3)`` mm
    (zero on padding) and their centroids ``target_centre (P, 3)``, reference rotations
    ``R_ref (P, 3, 3)``, and the square roots of the term weights: ``data_scale ()``,
    ``anatomy_scale (P, Kp)`` (0 off V_A), ``overlap_scale (P, Kp)`` (``sqrt(lam_o |P(v)|)``, 0 on
    padding) and ``ridge_scale ()``."""
    alm: _alm.ALM
    targets: Float[Array, "P Kp 3"]
    target_centre: Float[Array, "P 3"]
    R_ref: Float[Array, "P 3 3"]
    data_scale: Float[Array, ""]
    anatomy_scale: Float[Array, "P Kp"]
    overlap_scale: Float[Array, "P Kp"]
    ridge_scale: Float[Array, ""]


class ALMUnknowns(NamedTuple):
    """Unknowns of the ALM fit, per patch: ``rotvec (P, 3)`` rad (``Q_p = exp([rotvec_p]x) R_ref_p``),
    ``shift (P, 3)`` mm (the rest patch's centroid lands at ``target_centre_p + shift_p``) and
    weights ``w (P, K)``: ``X_p = Q_p (U_p - o_p + D_p w_p) + target_centre_p + shift_p``."""
    rotvec: Float[Array, "P 3"]
    shift: Float[Array, "P 3"]
    w: Float[Array, "P K"]


class ALMProblemFit(NamedTuple):
    """Result of :func:`solve_alm`: ``params`` (:class:`~facejax.retarget.alm.ALMParams`, for
    :func:`~facejax.retarget.alm.stitch`), ``energy ()`` E_ALM, solver ``steps ()`` and ``converged ()``."""
    params: _alm.ALMParams
    energy: Array
    steps: Array
    converged: Array


def alm_args(alm: _alm.ALM, patch_targets: Float[Array, "P Kp 3"], *, rotation: Float[Array, "P 3 3"] | None = None,
             dtype=None) -> ALMArgs:
    """Checked ``args`` of the ALM fit to one frame's patch targets ``(P, Kp, 3)`` mm (the evaluated
    target patch blendshapes; values on padding are ignored). ``rotation``: the reference rotations
    ``(P, 3, 3)``; default those of :func:`~facejax.retarget.alm.init_alm` (per-patch Kabsch, the fast
    path's start; held constant for derivatives). ``dtype``: of the fit (default JAX's default float).
    Raises ValueError on a wrong shape and, for concrete arrays, NaN / inf on a patch entry."""
    if not isinstance(alm, _alm.ALM):
        raise ValueError(f"alm must be an ALM from alm.build_alm, got {type(alm).__name__}")
    dtype = _dtype(dtype)
    want = tuple(alm.rest.shape)
    Y = jnp.asarray(patch_targets)
    if Y.shape != want:
        raise ValueError(f"patch_targets must be (P, Kp, 3) = {want}, got shape {Y.shape} (vmap for several frames)")
    if checks.is_concrete(Y):
        bad = ~np.isfinite(np.asarray(Y)) & np.asarray(alm.layout.mask)[..., None]
        if bad.any():
            raise ValueError(f"patch_targets must be finite, got NaN or inf at {tuple(np.argwhere(bad)[0])}")
    alm = _cast(alm, dtype)
    m = alm.layout.mask.astype(dtype)
    Y = jnp.where(m[..., None] > 0, Y.astype(dtype), 0.0)
    centre = jnp.sum(Y, 1) / jnp.sum(m, 1)[:, None]
    if rotation is None:
        R_ref = jax.lax.stop_gradient(_init_alm(alm, Y).Q)
    else:
        R_ref = _rotations(rotation, (alm.rest.shape[0], 3, 3), dtype)
    lam_d, lam_a, lam_o, lam_w = alm.lam
    return ALMArgs(alm, Y, centre, R_ref, jnp.sqrt(lam_d), jnp.sqrt(lam_a * alm.anat),
                   jnp.sqrt(lam_o * alm.cover) * m, jnp.sqrt(lam_w))


def alm_init(args: ALMArgs) -> ALMUnknowns:
    """``y0`` of the ALM fit: the reference rotations, centroids aligned, and the ridge least-squares
    weights of :func:`~facejax.retarget.alm.init_alm` (with :func:`alm_args`' default rotations this is
    the fast path's start: its Kabsch translation puts the rest centroid on the target centroid)."""
    w = _init_alm(args.alm, args.targets).w
    z = jnp.zeros(args.target_centre.shape, w.dtype)
    return ALMUnknowns(z, z, w)


def _alm_patches(y: ALMUnknowns, args: ALMArgs):
    """The patches X_p (P, Kp, 3) (0 on padding) and rotations Q (P, 3, 3) at ``y``."""
    alm = args.alm
    Q = _rigid.rotvec_to_matrix(y.rotvec) @ args.R_ref
    local = alm.rest + jnp.einsum("pkcm,pm->pkc", alm.basis, y.w)
    X = jnp.einsum("pij,pkj->pki", Q, local) + (args.target_centre + y.shift)[:, None]
    return X * alm.layout.mask.astype(X.dtype)[..., None], Q


def _anatomy(alm: _alm.ALM, w):
    """The anatomical skin position b~ + d~ n~ / |n~| (P, Kp, 3) at weights w, as alm's energy (the
    same 1e-12 under the square root keeps padding, where n~ = 0, finite)."""
    b = alm.bone0 + jnp.einsum("pkcm,pm->pkc", alm.bone_d, w)
    n = alm.normal0 + jnp.einsum("pkcm,pm->pkc", alm.normal_d, w)
    d = alm.thick0 + jnp.einsum("pkm,pm->pk", alm.thick_d, w)
    return b + d[..., None] * n / jnp.sqrt(jnp.sum(n * n, -1) + 1e-12)[..., None]


def alm_residuals(y: ALMUnknowns, args: ALMArgs) -> dict:
    """E_ALM's residuals at ``y`` (:mod:`facejax.retarget.alm`'s energy), a dict of (P, Kp, 3) arrays,
    mm, and (P, K): ``"data"`` ``sqrt(lam_d) (X_p(v) - Y_p(v))``; ``"anatomy"``
    ``sqrt(lam_a1) (X_p(v) - (b~ + d~ n~)(v; w_p))`` on V_A; ``"overlap"``
    ``sqrt(lam_o |P(v)|) (X_p(v) - mean_q X_q(v))`` (``sum_{p<q} |a_p - a_q|^2 = n sum_p |a_p - a|^2``);
    ``"ridge"`` ``sqrt(lam_w) w``. Their squared norm is :func:`~facejax.retarget.alm.alm_energy`."""
    alm = args.alm
    X, _ = _alm_patches(y, args)
    m = alm.layout.mask.astype(X.dtype)[..., None]
    mean = _patches.blend(alm.layout, X, "uniform")[alm.layout.index]
    return {"data": args.data_scale * m * (X - args.targets),
            "anatomy": args.anatomy_scale[..., None] * (X - _anatomy(alm, y.w)),
            "overlap": args.overlap_scale[..., None] * (X - mean),
            "ridge": args.ridge_scale * y.w}


def alm_params(y: ALMUnknowns, args: ALMArgs) -> _alm.ALMParams:
    """:class:`~facejax.retarget.alm.ALMParams` ``(Q (P, 3, 3), t (P, 3), w (P, K))`` from ``y``, with the
    uncentred rest patches: ``X_p = Q_p (U_p + D_p w_p) + t_p``."""
    Q = _rigid.rotvec_to_matrix(y.rotvec) @ args.R_ref
    t = args.target_centre + y.shift - jnp.einsum("pij,pj->pi", Q, args.alm.centre)
    return _alm.ALMParams(Q, t, y.w)


def block_colors(layout: _patches.PatchLayout) -> tuple[int, ...]:
    """A coloring of the patches (one int per patch) in which no two patches that share a vertex share
    a color (greedy, most-overlapped patch first): then no residual of the ALM depends on two patches
    of one color, which :class:`ALMBlockSolver`'s probing needs. Host work on a concrete layout."""
    idx = checks.require_concrete(layout.index, "layout.index", "the coloring is computed on the host")
    mask = np.asarray(layout.mask, bool)
    P, V = idx.shape[0], layout.n_verts
    p, k = np.nonzero(mask)
    member = sp.csr_matrix((np.ones(len(p)), (p, idx[p, k])), shape=(P, V))
    share = (member @ member.T).tocsr()
    color = np.full(P, -1)
    for q in np.argsort(-np.diff(share.indptr), kind="stable"):
        taken = set(color[share.indices[share.indptr[q]:share.indptr[q + 1]]].tolist())
        color[q] = next(c for c in range(P) if c not in taken)
    return tuple(int(c) for c in color)


def _flat(y: ALMUnknowns):
    return jnp.concatenate([y.rotvec, y.shift, y.w], -1)                # (P, 6 + K)


def _unflat(x) -> ALMUnknowns:
    return ALMUnknowns(x[:, :3], x[:, 3:6], x[:, 6:])


def _probe_blocks(operator: lx.AbstractLinearOperator, colors: tuple[int, ...]) -> Float[Array, "P n n"]:
    """The (6+K) x (6+K) diagonal blocks of a symmetric operator on :class:`ALMUnknowns` by colored
    probing (see :class:`ALMBlockSolver`)."""
    s = operator.in_structure()
    if not isinstance(s, ALMUnknowns) or s.w.shape[0] != len(colors):
        raise ValueError(f"ALMBlockSolver needs an operator on ALMUnknowns with {len(colors)} patches, "
                         f"got input structure {s}")
    P, n = s.w.shape[0], 6 + s.w.shape[1]
    color = jnp.asarray(colors)

    def products(c):
        def one(j):
            probe = ((color == c)[:, None] & (jnp.arange(n) == j)[None, :]).astype(s.w.dtype)
            return _flat(operator.mv(_unflat(probe)))                           # (P, n)
        return jax.vmap(one)(jnp.arange(n))                                     # (n: j, P, n: i)

    cols = jax.lax.map(products, jnp.arange(max(colors) + 1))                   # (C, n, P, n)
    blocks = cols[color, :, jnp.arange(P), :]                                   # (P, j, i)
    return 0.5 * (blocks + jnp.swapaxes(blocks, -1, -2))


def alm_blocks(args: ALMArgs, y: ALMUnknowns, colors: tuple[int, ...] | None = None) -> Float[Array, "P n n"]:
    """The Gauss-Newton blocks (P, 6+K, 6+K) of the ALM fit at ``y``, i.e. the diagonal blocks of
    ``J^T J`` for the Jacobian J of :func:`alm_residuals`, by colored probing (``colors`` default
    :func:`block_colors` of the layout): a preconditioner to hand to :class:`ALMBlockSolver`."""
    colors = block_colors(args.alm.layout) if colors is None else colors
    _, lin = jax.linearize(lambda u: alm_residuals(u, args), y)
    J = lx.FunctionLinearOperator(lin, jax.eval_shape(lambda: y))
    return _probe_blocks(J.T @ J, colors)


class ALMBlockSolver(lx.AbstractLinearSolver):
    """Preconditioned conjugate gradients for symmetric positive definite operators on
    :class:`ALMUnknowns` whose patches couple only through shared vertices (the ALM fit's Gauss-Newton
    and Levenberg-Marquardt matrices, as ``lineax.Normal(ALMBlockSolver(colors))`` on the Jacobian,
    and its Hessian), with (6+K) x (6+K) diagonal blocks as preconditioner: ``blocks`` (P, 6+K, 6+K)
    when given (e.g. :func:`alm_blocks` at the start of a solve), else the operator's own, exact ones.

    Those are read off the operator in ``init``: for every color c of ``colors`` (:func:`block_colors`)
    and unknown j, one product with the vector that is 1 in unknown j of every patch of color c; since
    no two patches of a color share a vertex, entry (p, i) of that product is block p's (i, j) entry
    for each patch p of color c. Each color's 6+K products are batched (vmap), the colors run in
    sequence, so memory stays at 6+K residual vectors. The blocks are Jacobi-scaled and factorised by
    Cholesky (plus a rounding-level diagonal shift, so that a block a patch barely constrains stays
    factorisable); CG stops when ``|b - A x| <= rtol |b|`` (2-norms of the recursively updated
    residual; ``rtol`` default 1e-10 in float64, 1e-5 in float32) or after ``max_steps`` (then the
    result is flagged ``max_steps_reached``). Symmetric operators only (``transpose`` is the identity)."""

    colors: tuple[int, ...] = eqx.field(static=True)
    blocks: Array | None = None
    rtol: float | None = None
    max_steps: int = eqx.field(static=True, default=200)

    def init(self, operator: lx.AbstractLinearOperator, options):
        blocks = _probe_blocks(operator, self.colors) if self.blocks is None else self.blocks
        n, dtype = blocks.shape[-1], blocks.dtype
        # Jacobi scaling first: rotations (rad), translations (mm) and weights give diagonal entries
        # orders of magnitude apart, which float32 Cholesky would not survive.
        scale = jax.lax.rsqrt(jnp.maximum(jnp.diagonal(blocks, axis1=-2, axis2=-1), jnp.finfo(dtype).tiny))
        unit = blocks * scale[:, :, None] * scale[:, None, :]
        chol = jnp.linalg.cholesky(unit + n * jnp.finfo(dtype).eps * jnp.eye(n, dtype=dtype))
        return operator, (chol, scale)

    def compute(self, state, vector: ALMUnknowns, options):
        operator, (chol, scale) = state
        b = _flat(vector)
        rtol = self.rtol if self.rtol is not None else (1e-10 if b.dtype == jnp.float64 else 1e-5)
        mv = lambda x: _flat(operator.mv(_unflat(x)))
        prec = lambda r: scale * jax.scipy.linalg.cho_solve((chol, True), (scale * r)[..., None])[..., 0]
        dot = lambda u, v: jnp.sum(u * v)
        limit = (rtol * jnp.sqrt(dot(b, b))) ** 2

        def cond(c):
            _, r, _, _, k = c
            return (dot(r, r) > limit) & (k < self.max_steps)

        def body(c):
            x, r, p, rz, k = c
            Ap = mv(p)
            pAp = dot(p, Ap)
            a = jnp.where(pAp > 0, rz / jnp.where(pAp > 0, pAp, 1.0), 0.0)
            x, r = x + a * p, r - a * Ap
            z = prec(r)
            rz_new = dot(r, z)
            p = z + jnp.where(rz > 0, rz_new / jnp.where(rz > 0, rz, 1.0), 0.0) * p
            return x, r, p, rz_new, k + 1

        z = prec(b)
        x, r, _, _, k = jax.lax.while_loop(cond, body, (jnp.zeros_like(b), b, z, dot(b, z), 0))
        ok = dot(r, r) <= limit
        result = lx.RESULTS.where(ok, lx.RESULTS.successful, lx.RESULTS.max_steps_reached)
        return _unflat(x), result, {"num_steps": k}

    def transpose(self, state, options):
        return state, options  # symmetric operators only

    def conj(self, state, options):
        return state, options  # real

    def assume_full_rank(self):
        return True


def _alm_colors(alm: _alm.ALM) -> tuple[int, ...]:
    if not isinstance(alm, _alm.ALM):
        raise ValueError(f"alm must be an ALM from alm.build_alm, got {type(alm).__name__}")
    return block_colors(alm.layout)


class _MotionNorm(eqx.Module):
    """optimistix's RMS norm, with each weight's entry of an :class:`ALMUnknowns` (as in the termination
    test's scaled step) multiplied by ``motion`` (P, K): how far the weight's shape moves its patch,
    relative to the patch's most moving shape (1)."""

    motion: Array

    def __call__(self, x):
        if isinstance(x, ALMUnknowns):
            x = x._replace(w=x.w * self.motion)
        return optx.rms_norm(x)


def alm_solver(alm: _alm.ALM, *, blocks: Float[Array, "P n n"] | None = None, rtol: float | None = None,
               atol: float | None = None, dtype=None) -> optx.GaussNewton:
    """``optimistix.GaussNewton`` whose normal equations are solved by :class:`ALMBlockSolver` with the
    colors of ``alm``'s layout (host work: pass the ALM as a constant, not a traced argument) and the
    preconditioner ``blocks`` (None: each step probes its own). Tolerances as :func:`patch_fit_solver`.

    The termination test (optimistix's: steps and residual changes within ``atol + rtol |.|``) takes
    the RMS over the entries, with each weight's step scaled by how far its shape moves the patch,
    relative to the patch's most moving shape (square roots of ``alm.gram``'s diagonal): a shape that
    barely moves a patch has a curvature of little more than the ridge ``lam_w`` (1e-3), so in float32
    rounding alone moves its weight by up to 1e-2 per step while the positions move by a few 1e-5 mm,
    and the plain max-norm test never certified convergence (the fast path stops on position steps
    for the same reason). Measured on the test model (5 frames): 5-10 steps in float32, 10-19 in
    float64; the plain RMS norm 8-60+ and 12-30. Why Gauss-Newton: from :func:`alm_init`'s start
    (per-patch Kabsch, as the fast path) its exact steps converge fast; optimistix's
    Levenberg-Marquardt, whose damping ``lambda I`` ignores the units of the unknowns, needed 17 and
    45 steps where Gauss-Newton needed 8 and 14. For a damped solve from a poorer start pass
    ``solver=optx.LevenbergMarquardt(..., linear_solver=lineax.Normal(ALMBlockSolver(colors)))`` to
    :func:`solve_alm`."""
    dtype = _dtype(dtype)
    rtol, atol = _gp.tolerances(dtype, rtol, atol)
    g = jnp.diagonal(alm.gram, axis1=-2, axis2=-1).astype(dtype)
    motion = jnp.sqrt(g / jnp.maximum(jnp.max(g, -1, keepdims=True), jnp.finfo(dtype).tiny))
    return optx.GaussNewton(rtol=rtol, atol=atol, norm=_MotionNorm(motion),
                            linear_solver=lx.Normal(ALMBlockSolver(_alm_colors(alm), blocks)))


def alm_adjoint(alm: _alm.ALM) -> optx.ImplicitAdjoint:
    """``optimistix.ImplicitAdjoint`` through :class:`ALMBlockSolver` on the Hessian (symmetric positive
    definite at a strict minimum, with the same coupling pattern)."""
    return optx.ImplicitAdjoint(linear_solver=ALMBlockSolver(_alm_colors(alm)))


def solve_alm(alm: _alm.ALM, patch_targets: Float[Array, "P Kp 3"], *, rotation: Float[Array, "P 3 3"] | None = None,
              solver: optx.AbstractLeastSquaresSolver | None = None, max_steps: int = 50,
              rtol: float | None = None, atol: float | None = None, dtype=None) -> ALMProblemFit:
    """The ALM fit (Eq. 4.12 with [Wu16]'s terms, :func:`facejax.retarget.alm.fit_alm`'s energy) to one
    frame's patch targets ``(P, Kp, 3)`` mm, by Gauss-Newton on :func:`alm_residuals`
    (:func:`alm_solver`; ``solver`` any other optimistix least-squares solver) from
    :func:`alm_init`'s start (``rotation`` see :func:`alm_args`). jit / vmap friendly with ``alm``
    a constant (its layout is colored on the host); derivatives with respect to the targets by the
    implicit function theorem (:func:`alm_adjoint`). Returns an :class:`ALMProblemFit` (no error when
    not converged: see ``converged``)."""
    tolerances = _gp.tolerances(_dtype(dtype), rtol, atol)     # checked before the costly part
    max_steps = checks.integer(max_steps, "max_steps", lo=1)
    args = alm_args(alm, patch_targets, rotation=rotation, dtype=dtype)
    dtype = args.targets.dtype
    y0 = alm_init(args)
    if solver is None:
        # The blocks are probed once, at the start (they change slowly: the fast path, too, rebuilds its
        # blocks only every 10 steps); probing costs colors x (6+K) operator products, some ten CG steps.
        colors = _alm_colors(alm)
        blocks = jax.lax.stop_gradient(alm_blocks(args, y0, colors))
        solver = alm_solver(alm, blocks=blocks, rtol=tolerances[0], atol=tolerances[1], dtype=dtype)
    sol = optx.least_squares(alm_residuals, solver, y0, args=args, max_steps=max_steps, throw=False,
                             adjoint=alm_adjoint(alm))
    r = alm_residuals(sol.value, args)
    return ALMProblemFit(alm_params(sol.value, args), sum(jnp.sum(v * v) for v in r.values()),
                         sol.stats["num_steps"], _gp.converged(sol))
