"""Geometry fits posed as optimistix least-squares problems (thesis Eq. 2.1-2.3).

Each fit is a residual function ``fn(y, args) -> residuals`` (a pytree) for
``optimistix.least_squares(fn, solver, y0, args=args)``, with a validated ``args`` builder, a start
``y0``, a decoder from ``y`` to the geometric result, and a ``solve_*`` convenience that runs a
sensible default solver:

==================  ============================  =============================  ======================
fit                 args / y0                     residuals (decoder)            default solver
==================  ============================  =============================  ======================
rigid, similarity   :func:`correspondences`,      :func:`rigid_residuals`,       Levenberg-Marquardt
                    :func:`rigid_init`,           :func:`similarity_residuals`
                    :func:`similarity_init`       (:func:`rigid_transform`,
                                                  :func:`similarity_transform`)
blendshapes         :func:`landmarks`,            :func:`blendshape_residuals`   Levenberg-Marquardt
(Eq. 2.1)           :func:`blendshape_init`       (:func:`blendshape_fit`)
Laplacian           :func:`laplacian_system`,     :func:`laplacian_residuals`    Gauss-Newton through
(Eq. 2.2-2.3)       :func:`laplacian_targets`     (:func:`laplacian_positions`)  the sparse Cholesky
                                                                                 factor
one ICP step        :func:`icp_system`,           :func:`icp_residuals`          Gauss-Newton through
                    :func:`icp_targets`                                          the sparse Cholesky
                                                                                 factor
==================  ============================  =============================  ======================

The closed forms and host solvers stay the fast paths (:func:`facejax.geometry.rigid.kabsch`,
:func:`~facejax.geometry.blendshapes.fit_to_landmarks`, :func:`~facejax.geometry.laplacian.deform`,
:func:`~facejax.geometry.icp.nonrigid_step`); these problems minimise the same energies and add what
a generic solver gives: residuals that compose with other terms, ``jit`` / ``vmap`` of the whole
solve, and derivatives of the solution with respect to the data by the implicit function theorem
(optimistix's default ``ImplicitAdjoint``: one linear solve with the Hessian at the solution, never
a backward pass through the iterations).

Units are millimetres. Rotations are rotation vectors (radians) composed with a reference rotation
``R_ref`` held in ``args``: ``R = exp([rotvec]x) R_ref``, so ``y = 0`` is the reference pose and a
caller with a good guess (e.g. from the closed form) passes it as ``rotation=``; translations are
parametrised about centroids (``shift``), which decouples them from the rotation.

The Laplacian and ICP residuals are linear in the positions and their normal matrix ``JᵀJ`` is the
sparse SPD matrix of the fast path: :func:`laplacian_solver` / :func:`icp_solver` are
``optimistix.GaussNewton`` with ``lineax.Normal(CholmodSolver(factor))``, so each Gauss-Newton step is
one solve with the cached factor and the first step is exact (two more certify convergence), and
:func:`laplacian_adjoint` / :func:`icp_adjoint` solve the implicit-differentiation system (the same
matrix, the Hessian of a linear least-squares problem) with that factor too.

Example (runnable)::

    import jax.numpy as jnp
    import optimistix as optx
    from facejax.geometry import problems, rigid

    src = jnp.array([[0.0, 0, 0], [100, 0, 0], [0, 80, 0], [0, 0, 60], [30, 40, 20]])
    R_true = rigid.rotvec_to_matrix(jnp.array([0.1, -0.4, 0.3]))
    dst = src @ R_true.T + jnp.array([5.0, -2.0, 30.0])             # mm
    args = problems.correspondences(src, dst)
    sol = optx.least_squares(problems.rigid_residuals, optx.LevenbergMarquardt(rtol=1e-6, atol=1e-6),
                             problems.rigid_init(args), args=args)
    R, t = problems.rigid_transform(sol.value, args)
    fit = problems.solve_rigid(src, dst)                             # the same in one call
    assert jnp.allclose(fit.R, R_true, atol=1e-4) and jnp.allclose(R, R_true, atol=1e-4)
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
from jax.experimental import sparse as jsparse
from jaxtyping import Array, Bool, Float, Int

from facejax import checks
from facejax.geometry import blendshapes as _bs
from facejax.geometry import laplacian as _lap
from facejax.geometry import mesh as _mesh
from facejax.geometry import rigid as _rigid
from facejax.geometry import sparse as _sparse

__all__ = [
    "tolerances", "converged",
    "TransformFit", "Correspondences", "Rigid", "Similarity", "correspondences", "rigid_init", "similarity_init",
    "rigid_residuals", "similarity_residuals", "rigid_transform", "similarity_transform", "solve_rigid",
    "BlendshapeFit", "Landmarks", "BlendshapeParams", "landmarks", "blendshape_init", "blendshape_residuals",
    "blendshape_fit", "bounded_weights", "solve_blendshapes",
    "LinearFit", "LaplacianOperators", "LaplacianTargets", "LaplacianSystem", "laplacian_system",
    "laplacian_targets", "laplacian_residuals", "laplacian_positions", "laplacian_solver", "laplacian_adjoint",
    "solve_laplacian",
    "IcpOperators", "IcpTargets", "IcpSystem", "icp_system", "icp_targets", "icp_residuals", "icp_solver",
    "icp_adjoint", "solve_icp_step",
]


# ------------------------------------------------------------------------------------------- shared

def tolerances(dtype, rtol=None, atol=None) -> tuple[float, float]:
    """Cauchy termination tolerances (relative per entry of y and of the residuals), ``None`` for the
    default: 1e-8 in float64; 1e-4 in float32, where rounding of residuals of ~100 mm points (~1e-5 mm)
    keeps a solver from certifying smaller steps (as :func:`facejax.geometry.rigid.robust_rigid`).
    Given values must be finite numbers >= 0 (ValueError)."""
    default = 1e-8 if jnp.dtype(dtype) == jnp.float64 else 1e-4
    out = []
    for name, x in (("rtol", rtol), ("atol", atol)):
        if x is not None and not (isinstance(x, numbers.Real) and np.isfinite(x) and x >= 0):
            raise ValueError(f"{name} must be a finite number >= 0, got {x!r}")
        out.append(default if x is None else float(x))
    return out[0], out[1]


def _max_steps(max_steps) -> int:
    return checks.integer(max_steps, "max_steps", lo=1)


def converged(sol) -> Bool[Array, ""]:
    """Whether an optimistix solution ended successfully (a traced bool; solves run with throw=False)."""
    return sol.result == optx.RESULTS.successful


def _rotation(rotation, dtype, name="rotation"):
    R = jnp.asarray(rotation)
    if R.shape != (3, 3):
        raise ValueError(f"{name} must be a (3, 3) rotation matrix, got shape {R.shape}")
    checks.finite(R, name)
    if checks.is_concrete(R):
        Rn = np.asarray(R, np.float64)
        err = float(np.abs(Rn.T @ Rn - np.eye(3)).max())
        if err > 1e-3 or np.linalg.det(Rn) < 0:
            raise ValueError(f"{name} must be a rotation (orthonormal, det +1), found |R^T R - I| = {err:.3g} "
                             f"and det {np.linalg.det(Rn):.3g}")
    return R.astype(dtype)


def _nonneg(x, name):
    if not (isinstance(x, numbers.Real) and np.isfinite(x) and x >= 0):
        raise ValueError(f"{name} must be a finite number >= 0, got {x!r}")
    return float(x)


def _rotate(rotvec, R_ref):
    return _rigid.rotvec_to_matrix(rotvec) @ R_ref


# ------------------------------------------------------------------------------- rigid / similarity

class Correspondences(NamedTuple):
    """``args`` of :func:`rigid_residuals` and :func:`similarity_residuals` (build with
    :func:`correspondences`): points ``src`` and ``dst`` (n, 3) mm, ``sqrt_w`` (n,) square roots of the
    weights, weighted centroids ``src_centre``, ``dst_centre`` (3,) and the reference rotation
    ``R_ref`` (3, 3)."""
    src: Float[Array, "n 3"]
    dst: Float[Array, "n 3"]
    sqrt_w: Float[Array, "n"]
    src_centre: Float[Array, "3"]
    dst_centre: Float[Array, "3"]
    R_ref: Float[Array, "3 3"]


class Rigid(NamedTuple):
    """Unknowns of the rigid fit: ``rotvec`` (3,) rad, ``R = exp([rotvec]x) R_ref``; ``shift`` (3,) mm,
    where the source centroid lands relative to the target centroid: ``x -> R (x - c_src) + c_dst + shift``."""
    rotvec: Float[Array, "3"]
    shift: Float[Array, "3"]


class Similarity(NamedTuple):
    """Unknowns of the similarity fit: :class:`Rigid`'s plus ``log_scale`` (), the log of the uniform
    scale s: ``x -> s R (x - c_src) + c_dst + shift`` (a log keeps s > 0 without a bound)."""
    rotvec: Float[Array, "3"]
    shift: Float[Array, "3"]
    log_scale: Float[Array, ""]


class TransformFit(NamedTuple):
    """Result of :func:`solve_rigid`: ``dst ~ s R src + t`` with scale ``s`` () (1 for a rigid fit),
    ``R`` (3, 3), ``t`` (3,) mm; ``steps`` () solver steps and ``converged`` () bool."""
    s: Array
    R: Array
    t: Array
    steps: Array
    converged: Array


def correspondences(src: Float[Array, "n 3"], dst: Float[Array, "n 3"], weights: Float[Array, "n"] | None = None,
                    *, rotation: Float[Array, "3 3"] | None = None) -> Correspondences:
    """Checked ``args`` for the rigid and similarity residuals: src, dst (n, 3) mm, n >= 3 and not
    collinear, weights (n,) >= 0 (default ones), ``rotation`` the reference ``R_ref`` (3, 3) (default
    the identity: the solver then finds the whole rotation; in tests Levenberg-Marquardt converged from
    it for every rotation up to 3.1 rad, but a guess near a half turn is safer). Raises ValueError as
    :func:`facejax.geometry.rigid.check_correspondences`
    (shapes always; finiteness, weights and collinearity for concrete inputs)."""
    src, dst, w = _rigid.check_correspondences(src, dst, weights)
    dtype = src.dtype
    R_ref = jnp.eye(3, dtype=dtype) if rotation is None else _rotation(rotation, dtype)
    wsum = jnp.sum(w)
    return Correspondences(src, dst, jnp.sqrt(w), w @ src / wsum, w @ dst / wsum, R_ref)


def rigid_init(args: Correspondences) -> Rigid:
    """``y0`` of the rigid fit: the reference rotation, centroids aligned (zeros)."""
    z = jnp.zeros((3,), args.src.dtype)
    return Rigid(z, z)


def similarity_init(args: Correspondences) -> Similarity:
    """``y0`` of the similarity fit: :func:`rigid_init` and scale 1."""
    z = jnp.zeros((3,), args.src.dtype)
    return Similarity(z, z, jnp.zeros((), args.src.dtype))


def _points_residuals(rotvec, shift, log_scale, args: Correspondences):
    R = _rotate(rotvec, args.R_ref)
    moved = jnp.exp(log_scale) * (args.src - args.src_centre) @ R.T + args.dst_centre + shift
    return args.sqrt_w[:, None] * (moved - args.dst)


def rigid_residuals(y: Rigid, args: Correspondences) -> Float[Array, "n 3"]:
    """``sqrt(w_i) (R src_i + t - dst_i)`` (n, 3) mm, whose squared norm is the weighted Procrustes
    energy ``sum_i w_i |R src_i + t - dst_i|^2`` (:func:`facejax.geometry.rigid.kabsch`'s)."""
    return _points_residuals(y.rotvec, y.shift, jnp.zeros((), args.src.dtype), args)


def similarity_residuals(y: Similarity, args: Correspondences) -> Float[Array, "n 3"]:
    """``sqrt(w_i) (s R src_i + t - dst_i)`` (n, 3) mm: Umeyama's energy
    (:func:`facejax.geometry.rigid.umeyama`)."""
    return _points_residuals(y.rotvec, y.shift, y.log_scale, args)


def similarity_transform(y: Similarity, args: Correspondences
                         ) -> tuple[Float[Array, ""], Float[Array, "3 3"], Float[Array, "3"]]:
    """``(s, R, t)`` with ``x -> s R x + t`` from similarity unknowns ``y``."""
    s = jnp.exp(y.log_scale)
    R = _rotate(y.rotvec, args.R_ref)
    return s, R, args.dst_centre + y.shift - s * R @ args.src_centre


def rigid_transform(y: Rigid, args: Correspondences) -> tuple[Float[Array, "3 3"], Float[Array, "3"]]:
    """``(R, t)`` with ``x -> R x + t`` from rigid unknowns ``y``."""
    _, R, t = similarity_transform(Similarity(y.rotvec, y.shift, jnp.zeros((), args.src.dtype)), args)
    return R, t


def solve_rigid(src: Float[Array, "n 3"], dst: Float[Array, "n 3"], weights: Float[Array, "n"] | None = None, *,
                with_scale: bool = False, rotation: Float[Array, "3 3"] | None = None,
                solver: optx.AbstractLeastSquaresSolver | None = None, max_steps: int = 100,
                rtol: float | None = None, atol: float | None = None) -> TransformFit:
    """Weighted rigid (``with_scale=False``) or similarity fit ``argmin sum_i w_i |s R src_i + t - dst_i|^2``
    by Levenberg-Marquardt on :func:`rigid_residuals` / :func:`similarity_residuals`.

    src, dst (n, 3) mm; weights (n,) >= 0; rotation: reference (3, 3) (see :func:`correspondences`);
    solver: any optimistix least-squares solver (default ``LevenbergMarquardt(rtol, atol)``, tolerances
    1e-8 in float64, 1e-4 in float32); max_steps: solver steps. jit / vmap / grad friendly; gradients of
    the result with respect to src, dst and weights come from the implicit function theorem. Returns a
    :class:`TransformFit` (``converged`` False when the solver did not certify convergence: no error is
    raised, so a batch under vmap is not stopped by one member).
    """
    if not isinstance(with_scale, bool):
        raise ValueError(f"with_scale must be a Python bool (it picks the residual function), got {with_scale!r}")
    args = correspondences(src, dst, weights, rotation=rotation)
    rtol, atol = tolerances(args.src.dtype, rtol, atol)
    solver = optx.LevenbergMarquardt(rtol=rtol, atol=atol) if solver is None else solver
    if with_scale:
        fn, y0 = similarity_residuals, similarity_init(args)
    else:
        fn, y0 = rigid_residuals, rigid_init(args)
    sol = optx.least_squares(fn, solver, y0, args=args, max_steps=_max_steps(max_steps), throw=False)
    if with_scale:
        s, R, t = similarity_transform(sol.value, args)
    else:
        R, t = rigid_transform(sol.value, args)
        s = jnp.ones((), args.src.dtype)
    return TransformFit(s, R, t, sol.stats["num_steps"], converged(sol))


# ------------------------------------------------------------------------------ blendshapes (Eq. 2.1)

# |z| beyond which a weight counts as saturated, i.e. within about sigmoid(-7) = 1e-3 of the box width
# (or softplus(-7) = 1e-3 absolute for a one-sided bound) of its bound.
_Z_SATURATED = 7.0


class Landmarks(NamedTuple):
    """``args`` of :func:`blendshape_residuals` (build with :func:`landmarks`): ``target`` (L, 3) mm, the
    model at the landmarks ``base`` (L, 3) (neutral) and ``deltas`` (B, L, 3), ``sqrt_w`` (L,) square
    roots of the landmark weights c_i, bounds ``lo``, ``hi`` (B,) (may be -inf / inf), ``sqrt_reg`` ()
    square root of the ridge weight, reference rotation ``R_ref`` (3, 3), the centroids
    ``base_centre``, ``target_centre`` (3,) (weighted by c) the rigid part turns about, and how each
    weight is parametrised (see :func:`blendshape_residuals`): ``fixed`` (B,) bool, held at
    ``fixed_value`` (B,); else ``linear`` (B,) bool, ``w = z``; else ``w = bounded_weights(z)``."""
    target: Float[Array, "L 3"]
    base: Float[Array, "L 3"]
    deltas: Float[Array, "B L 3"]
    sqrt_w: Float[Array, "L"]
    lo: Float[Array, "B"]
    hi: Float[Array, "B"]
    sqrt_reg: Float[Array, ""]
    R_ref: Float[Array, "3 3"]
    base_centre: Float[Array, "3"]
    target_centre: Float[Array, "3"]
    fixed: Bool[Array, "B"]
    fixed_value: Float[Array, "B"]
    linear: Bool[Array, "B"]


class BlendshapeParams(NamedTuple):
    """Unknowns of the Eq. 2.1 fit: ``z`` (B,) giving the weights (:func:`blendshape_residuals`),
    ``rotvec`` (3,) rad (``R = exp([rotvec]x) R_ref``) and ``shift`` (3,) mm
    (``X -> R (X - base_centre) + target_centre + shift``)."""
    z: Float[Array, "B"]
    rotvec: Float[Array, "3"]
    shift: Float[Array, "3"]


class BlendshapeFit(NamedTuple):
    """Result of :func:`solve_blendshapes`, laid out as
    :class:`facejax.geometry.blendshapes.FitResult`: weights ``w`` (B,), ``R`` (3, 3), ``t`` (3,), the
    fitted ``mesh = R X(w) + t`` (V, 3), the weighted RMS landmark residual ``residual_mm`` () (ridge
    excluded), solver ``steps`` () (all solves) and ``converged`` () bool (the last solve converged, its
    weights lie in the box and its active set passes the optimality test)."""
    w: Array
    R: Array
    t: Array
    mesh: Array
    residual_mm: Array
    steps: Array
    converged: Array


def _safe_bounds(lo, hi):
    flo, fhi = jnp.isfinite(lo), jnp.isfinite(hi)
    # Finite stand-ins in the unused branches keep jnp.where's gradients free of inf * 0 = NaN.
    return flo, fhi, jnp.where(flo, lo, 0.0), jnp.where(fhi, hi, 0.0)


def bounded_weights(z: Float[Array, "B"], lo: Float[Array, "B"], hi: Float[Array, "B"]) -> Float[Array, "B"]:
    """The smooth map from unbounded ``z`` (B,) onto the box ``[lo, hi]`` (B,) of the blendshape fit:
    ``lo + (hi - lo) sigmoid(z)`` where both bounds are finite, ``lo + softplus(z)`` or
    ``hi - softplus(-z)`` where one is, and ``z`` where neither is. Strictly inside the box for finite
    z; a weight reaches a bound only as ``z -> -+inf``."""
    flo, fhi, lo_s, hi_s = _safe_bounds(lo, hi)
    box = lo_s + (hi_s - lo_s) * jax.nn.sigmoid(z)
    above = lo_s + jax.nn.softplus(z)
    below = hi_s - jax.nn.softplus(-z)
    return jnp.where(flo & fhi, box, jnp.where(flo, above, jnp.where(fhi, below, z)))


def _unbound(w, lo, hi, margin=1e-4):
    """The ``z`` with ``bounded_weights(z) = w``, after moving w at least ``margin`` (relative to the
    box width, or absolute for a one-sided bound) inside the box: a weight on a bound has z = -+inf."""
    flo, fhi, lo_s, hi_s = _safe_bounds(lo, hi)
    width = jnp.where(flo & fhi & (hi_s > lo_s), hi_s - lo_s, 1.0)
    u = jnp.clip((w - lo_s) / width, margin, 1.0 - margin)
    box = jnp.log(u) - jnp.log1p(-u)
    above = jnp.log(jnp.expm1(jnp.maximum(w - lo_s, margin)))
    below = -jnp.log(jnp.expm1(jnp.maximum(hi_s - w, margin)))
    return jnp.where(flo & fhi, box, jnp.where(flo, above, jnp.where(fhi, below, w)))


def _check_landmark_inputs(target, neutral, deltas, landmark_index, weights, bounds, reg):
    """fit_to_landmarks' checks: (target, neutral, deltas, idx, c, lo, hi, reg) in a common float dtype."""
    neutral, deltas = _bs.check_model(neutral, deltas)
    target = jnp.asarray(target)
    if target.ndim != 2 or target.shape[1] != 3:
        raise ValueError(f"target must be (L, 3) landmark positions, got shape {target.shape}")
    nl, nb, nv = target.shape[0], deltas.shape[0], neutral.shape[0]
    idx = jnp.asarray(landmark_index)
    if idx.shape != (nl,) or not jnp.issubdtype(idx.dtype, jnp.integer):
        raise ValueError(f"landmark_index must be an ({nl},) integer array (one vertex per target landmark), "
                         f"got shape {idx.shape} dtype {idx.dtype}")
    ii = checks.concrete(idx)
    if ii is not None and nl and (ii.min() < 0 or ii.max() >= nv):
        raise ValueError(f"landmark_index must lie in [0, {nv}), found range [{ii.min()}, {ii.max()}]")
    dtype = jnp.result_type(target.dtype, neutral.dtype, deltas.dtype, jnp.float32)
    target, neutral, deltas = target.astype(dtype), neutral.astype(dtype), deltas.astype(dtype)
    for name, a in (("target", target), ("neutral", neutral), ("deltas", deltas)):
        checks.finite(a, name)
    _, target, c = _rigid.check_correspondences(neutral[idx], target, weights, names=("neutral landmarks", "target"))
    lo, hi = _bs.weight_bounds(bounds, nb, dtype)
    if checks.is_concrete(reg):
        r = np.asarray(reg)
        if r.shape != () or not (np.isfinite(r) and float(r) >= 0):
            raise ValueError(f"reg must be a finite number >= 0, got {reg!r}")
    return target, neutral, deltas, idx, c, lo, hi, jnp.asarray(reg, dtype)


def landmarks(target: Float[Array, "L 3"], neutral: Float[Array, "V 3"], deltas: Float[Array, "B V 3"],
              landmark_index: Int[Array, "L"], *, weights: Float[Array, "L"] | None = None, bounds=(0.0, 1.0),
              reg: float = 0.0, rotation: Float[Array, "3 3"] | None = None) -> Landmarks:
    """Checked ``args`` for :func:`blendshape_residuals`, every weight in the sigmoid parametrisation
    (weights with ``lo == hi`` fixed); arguments and checks as
    :func:`facejax.geometry.blendshapes.fit_to_landmarks` (target (L, 3) mm, neutral (V, 3), deltas
    (B, V, 3), landmark_index (L,) int, weights (L,) >= 0, bounds ``(lo, hi)`` scalars or (B,) arrays
    (+-inf allowed) or None, reg >= 0). ``rotation``: reference ``R_ref`` (3, 3); default the weighted
    Kabsch rotation from the model at :func:`blendshape_init`'s default weights to the target."""
    target, neutral, deltas, idx, c, lo, hi, reg = _check_landmark_inputs(
        target, neutral, deltas, landmark_index, weights, bounds, reg)
    base, D = neutral[idx], deltas[:, idx, :]
    if rotation is None:
        w0 = bounded_weights(jnp.zeros_like(lo), lo, hi)
        _, R_ref, _ = _rigid.weighted_procrustes(base + jnp.einsum("b,blc->lc", w0, D), target, c, False)
    else:
        R_ref = _rotation(rotation, target.dtype)
    csum = jnp.sum(c)
    pinned = lo == hi
    return Landmarks(target, base, D, jnp.sqrt(c), lo, hi, jnp.sqrt(reg), R_ref, c @ base / csum, c @ target / csum,
                     pinned, jnp.where(pinned, lo, 0.0), jnp.zeros(lo.shape, bool))


def blendshape_init(args: Landmarks, weights: Float[Array, "B"] | None = None) -> BlendshapeParams:
    """``y0`` of the Eq. 2.1 fit: the reference rotation, centroids aligned, and blendweights ``weights``
    (B,), in the sigmoid parametrisation moved at least 1e-4 of the box inside it (a weight on a bound
    would have z = -+inf and no gradient); default ``z = 0``: the box centres (``lo + log 2`` or
    ``hi - log 2`` for one-sided bounds, 0 for unbounded weights), where the sigmoid is steepest."""
    dtype = args.target.dtype
    if weights is None:
        w = bounded_weights(jnp.zeros_like(args.lo), args.lo, args.hi)
    else:
        w = jnp.asarray(weights, dtype)
        if w.shape != args.lo.shape:
            raise ValueError(f"weights must have shape {args.lo.shape} to match deltas, got {w.shape}")
        w = checks.finite(w, "weights")
    z = jnp.where(args.fixed, 0.0, jnp.where(args.linear, w, _unbound(w, args.lo, args.hi)))
    zero = jnp.zeros((3,), dtype)
    return BlendshapeParams(z, zero, zero)


def _weights(z, args: Landmarks):
    w = jnp.where(args.linear, z, bounded_weights(z, args.lo, args.hi))
    return jnp.where(args.fixed, args.fixed_value, w)


def _landmark_residuals(w, rotvec, shift, args: Landmarks):
    R = _rotate(rotvec, args.R_ref)
    X = args.base + jnp.einsum("b,blc->lc", w, args.deltas)
    moved = (X - args.base_centre) @ R.T + args.target_centre + shift
    return args.sqrt_w[:, None] * (moved - args.target), args.sqrt_reg * w


def blendshape_residuals(y: BlendshapeParams, args: Landmarks
                         ) -> tuple[Float[Array, "L 3"], Float[Array, "B"], Float[Array, "B"]]:
    """Eq. 2.1's residuals ``(sqrt(c_i) (R X(w)[l(i)] + t - target_i), sqrt(reg) w, pin)`` ((L, 3) mm,
    (B,), (B,)): the squared norm of the first two is
    :func:`facejax.geometry.blendshapes.fit_to_landmarks`' energy
    ``sum_i c_i |target_i - (R X(w)[l(i)] + t)|^2 + reg |w|^2``; ``pin = z`` on fixed weights (0
    elsewhere) only gives their unused z a unique value (0), so the Hessian stays invertible.

    The weights, per ``args`` (:class:`Landmarks`): ``w = bounded_weights(z, lo, hi)`` (a sigmoid on a
    finite box), ``w = z`` (``linear``), or a fixed bound (``fixed``). Bounds are kept by this smooth
    reparametrisation, not by projection: optimistix's solvers are unconstrained, and a smooth map keeps
    the residuals differentiable, so Levenberg-Marquardt and the implicit function theorem apply
    unchanged (a projection ``w = clip(z)`` has a zero derivative outside the box, so a weight that
    once crosses a bound never comes back). The sigmoid's price: an optimum on a bound sits at
    z = -+inf, which Levenberg-Marquardt approaches only slowly (its damping shrinks the steps as the
    sigmoid flattens), and near a bound the z-Hessian is badly conditioned. So :func:`solve_blendshapes`
    uses the sigmoid only to guess which weights end on a bound (the active set), then fixes those
    exactly on it and solves for the rest in ``w = z``, correcting the set in bounded-variable least
    squares rounds: the last solve has an interior optimum of a smooth problem, which converges
    quadratically and differentiates accurately. Calling ``optimistix.least_squares`` on these
    residuals with :func:`landmarks`' args is the plain sigmoid fit.
    """
    r, q = _landmark_residuals(_weights(y.z, args), y.rotvec, y.shift, args)
    return r, q, jnp.where(args.fixed, y.z, 0.0)


def blendshape_fit(y: BlendshapeParams, args: Landmarks
                   ) -> tuple[Float[Array, "B"], Float[Array, "3 3"], Float[Array, "3"]]:
    """``(w (B,), R (3, 3), t (3,))`` from unknowns ``y``: the model ``X(w)`` maps to ``R X(w) + t``."""
    R = _rotate(y.rotvec, args.R_ref)
    return _weights(y.z, args), R, args.target_centre + y.shift - R @ args.base_centre


def _weight_gradient(w, y: BlendshapeParams, args: Landmarks):
    """dE/dw (B,) of ``E = |residuals|^2 / 2`` at weights ``w`` and pose ``y``, the column norms (B,) of
    dr/dw, and a rounding-level threshold (B,) for the gradient's sign (column norm x residual norm)."""
    def energy(w_):
        r, q = _landmark_residuals(w_, y.rotvec, y.shift, args)
        return 0.5 * (jnp.sum(r * r) + jnp.sum(q * q))

    g = jax.grad(energy)(w)
    r, q = _landmark_residuals(w, y.rotvec, y.shift, args)
    col = jnp.sqrt(jnp.sum((args.sqrt_w[None, :, None] * args.deltas) ** 2, axis=(1, 2)) + args.sqrt_reg ** 2)
    return g, col, 1e3 * jnp.finfo(w.dtype).eps * col * (jnp.sqrt(jnp.sum(r * r) + jnp.sum(q * q)) + col)


def _inward_pull(w, y: BlendshapeParams, args: Landmarks):
    """How strongly each fixed weight's energy gradient points into the box (> 0: it wants to move in;
    per unit column norm, so barely visible blendshapes are judged fairly), -inf for free weights, and
    whether that beats rounding."""
    g, col, tol = _weight_gradient(w, y, args)
    at_lo = args.fixed_value == args.lo
    raw = jnp.where(at_lo, -g, g)
    can = args.fixed & (args.lo < args.hi)
    return jnp.where(can, raw / jnp.maximum(col, jnp.finfo(w.dtype).tiny), -jnp.inf), can & (raw > tol)


def _guess_active_set(y: BlendshapeParams, args: Landmarks) -> tuple[BlendshapeParams, Landmarks]:
    """After the sigmoid solve: fix on its bound every weight whose sigmoid saturated (``|z| > 7``,
    within about 1e-3 of the box width of the bound) while the gradient does not pull it back in, and
    make the other weights plain unknowns, ``w = z`` (feasible: the sigmoid kept them in the box)."""
    w = _weights(y.z, args)
    g, _, tol = _weight_gradient(w, y, args)
    free = ~args.fixed
    to_lo = free & jnp.isfinite(args.lo) & (y.z < -_Z_SATURATED) & (g > -tol)
    to_hi = free & jnp.isfinite(args.hi) & (y.z > _Z_SATURATED) & (g < tol) & ~to_lo
    fixed = args.fixed | to_lo | to_hi
    value = jnp.where(to_lo, args.lo, jnp.where(to_hi, args.hi, args.fixed_value))
    args = args._replace(fixed=fixed, fixed_value=jnp.where(fixed, value, 0.0), linear=~fixed)
    return y._replace(z=jnp.where(fixed, 0.0, w)), args


def _active_set_round(y_old: BlendshapeParams, y_new: BlendshapeParams, args: Landmarks):
    """One round of bounded-variable least squares (Stark & Parker 1995, as in
    :func:`facejax.geometry.blendshapes._box_lstsq`) on top of a nonlinear solve: ``y_old`` is the
    round's feasible start, ``y_new`` the solve's result with the current active set. If ``y_new``
    leaves the box, walk from ``y_old`` towards it up to the first bound and fix the weights that reach
    one; else release the fixed weight whose gradient points most strongly into the box, or stop when
    none does (KKT point). Returns ``(y, args, done)``."""
    w_old, w_new = _weights(y_old.z, args), _weights(y_new.z, args)
    free = ~args.fixed
    d = w_new - w_old
    safe = jnp.where(d == 0, 1.0, d)
    ratio = jnp.where(free & (w_new > args.hi), (args.hi - w_old) / safe,
                      jnp.where(free & (w_new < args.lo), (args.lo - w_old) / safe, jnp.inf))
    first = jnp.argmin(ratio)
    feasible = ~jnp.isfinite(ratio[first])
    alpha = jnp.clip(ratio[first], 0.0, 1.0)
    y_walk = jax.tree.map(lambda a, b: a + alpha * (b - a), y_old, y_new)
    w_walk = jnp.clip(_weights(y_walk.z, args), args.lo, args.hi)
    w_walk = w_walk.at[first].set(jnp.where(d[first] > 0, args.hi[first], args.lo[first]))
    hit_lo, hit_hi = free & (w_walk <= args.lo), free & (w_walk >= args.hi)
    fixed_walk = args.fixed | hit_lo | hit_hi
    value_walk = jnp.where(hit_lo, args.lo, jnp.where(hit_hi, args.hi, args.fixed_value))
    # feasible: the KKT test on the fixed weights
    pull, beats = _inward_pull(w_new, y_new, args)
    j = jnp.argmax(pull)
    release = beats[j]
    fixed_ok = args.fixed.at[j].set(args.fixed[j] & ~release)
    fixed = jnp.where(feasible, fixed_ok, fixed_walk)
    value = jnp.where(feasible, args.fixed_value, value_walk)
    w = jnp.where(feasible, w_new, w_walk)
    y = jax.tree.map(lambda a, b: jnp.where(feasible, a, b), y_new, y_walk)
    args = args._replace(fixed=fixed, fixed_value=jnp.where(fixed, value, 0.0), linear=~fixed)
    # free weights are plain unknowns (a released one starts on its bound and moves in)
    return y._replace(z=jnp.where(fixed, 0.0, w)), args, feasible & ~release


def _settled(y: BlendshapeParams, args: Landmarks) -> Bool[Array, ""]:
    """True at a KKT point of the box-constrained problem (given that the solve converged): every weight
    in the box and no fixed weight's gradient pointing into it beyond rounding."""
    w = _weights(y.z, args)
    _, beats = _inward_pull(w, y, args)
    return jnp.all((w >= args.lo) & (w <= args.hi)) & ~jnp.any(beats)


def solve_blendshapes(target: Float[Array, "L 3"], neutral: Float[Array, "V 3"], deltas: Float[Array, "B V 3"],
                      landmark_index: Int[Array, "L"], *, weights: Float[Array, "L"] | None = None,
                      bounds=(0.0, 1.0), reg: float = 0.0, rotation: Float[Array, "3 3"] | None = None,
                      init_weights: Float[Array, "B"] | None = None,
                      solver: optx.AbstractLeastSquaresSolver | None = None, max_rounds: int | None = None,
                      max_steps: int = 100, rtol: float | None = None, atol: float | None = None) -> BlendshapeFit:
    """Eq. 2.1 (rigid + bounded blendweights to landmarks) by Levenberg-Marquardt on
    :func:`blendshape_residuals`; arguments as :func:`facejax.geometry.blendshapes.fit_to_landmarks`
    (target (L, 3) mm, neutral (V, 3), deltas (B, V, 3), landmark_index (L,), weights (L,), bounds,
    reg), plus ``rotation`` (see :func:`landmarks`), ``init_weights`` (B,) (see
    :func:`blendshape_init`), an optimistix ``solver`` (default ``LevenbergMarquardt(rtol, atol)``,
    1e-8 in float64, 1e-4 in float32) and ``max_steps`` per solve.

    Method (see :func:`blendshape_residuals` for why): a first solve with every weight in the sigmoid
    parametrisation; the weights whose sigmoid saturated (within ~1e-3 of the box width of a bound)
    with the gradient pushing outwards are then fixed on that bound and the rest become plain unknowns
    (``w = z``). Active-set rounds follow (at most ``max_rounds``, default ``4 B + 30`` as the fast
    path's inner solver, in a ``lax.while_loop`` that stops at the first KKT point), each a
    solve with the current set and then a bounded-variable least-squares update (Stark & Parker 1995,
    as the fast path's inner solver): a solution that leaves the box is cut back to the first bound on
    the way from the round's start and the weights reaching a bound are fixed; a feasible one releases
    the fixed weight whose gradient points most strongly into the box, or ends the search when none
    does (a KKT point). A last solve with the final set, from that point, takes a step or two and is
    what the derivatives go through.

    jit / vmap / grad friendly: gradients with respect to the target, model, weights and reg come from
    the implicit function theorem at the last solve with its active set held (a weight on a bound has
    zero derivative, as it should there; the search itself is not differentiated), solved with an SVD
    pseudo-inverse so that an unidentifiable direction (a blendshape no landmark sees, with reg = 0)
    gets the minimum-norm answer instead of a division by zero. Returns a :class:`BlendshapeFit` (no
    error when not converged: see ``converged``).
    """
    args = landmarks(target, neutral, deltas, landmark_index, weights=weights, bounds=bounds, reg=reg,
                     rotation=rotation)
    dtype = args.target.dtype
    y0 = blendshape_init(args, init_weights)
    rtol, atol = tolerances(dtype, rtol, atol)
    solver = optx.LevenbergMarquardt(rtol=rtol, atol=atol) if solver is None else solver
    return _solve_blendshapes(args, y0, jnp.asarray(neutral, dtype), jnp.asarray(deltas, dtype), solver,
                              _max_steps(max_steps),
                              # a round releases at most one weight: with many on a bound (29 of 53 in
                              # benchmarks/geometry_problems.py) a small cap stops outside the box
                              4 * args.lo.shape[0] + 30 if max_rounds is None
                              else checks.integer(max_rounds, "max_rounds", lo=0))


@eqx.filter_jit
def _solve_blendshapes(args: Landmarks, y0: BlendshapeParams, neutral, deltas, solver, max_steps: int,
                       max_rounds: int) -> BlendshapeFit:
    adjoint = optx.ImplicitAdjoint(linear_solver=lx.SVD())

    def lm(y, a):
        sol = optx.least_squares(blendshape_residuals, solver, y, args=a, max_steps=max_steps, throw=False,
                                 adjoint=adjoint)
        return sol.value, sol.stats["num_steps"], sol

    # The active-set search works on a copy cut off from autodiff: only the last solve is differentiated.
    y, a0 = jax.lax.stop_gradient((y0, args))
    y, steps, _ = lm(y, a0)

    y, a = _guess_active_set(y, a0)

    def body(state):
        y, a, _, k, steps = state
        y_new, n, _ = lm(y, a)
        y, a, done = _active_set_round(y, y_new, a)
        return y, a, done, k + 1, steps + n

    def cond(state):
        return ~state[2] & (state[3] < max_rounds)

    y, a, _, _, steps = jax.lax.while_loop(cond, body, (y, a, jnp.zeros((), bool), 0, steps))
    args = args._replace(fixed=a.fixed, fixed_value=a.fixed_value, linear=a.linear)
    y, n, sol = lm(y, args)
    w, R, t = blendshape_fit(y, args)
    mesh = (neutral + jnp.einsum("b,bvc->vc", w, deltas)) @ R.T + t
    r, _ = _landmark_residuals(w, y.rotvec, y.shift, args)
    rms = jnp.sqrt(jnp.sum(r * r) / jnp.sum(args.sqrt_w ** 2))
    return BlendshapeFit(w, R, t, mesh, rms, steps + n, converged(sol) & _settled(y, args))


# -------------------------------------------------------------------- sparse linear problems (shared)

class LinearFit(NamedTuple):
    """Result of :func:`solve_laplacian` and :func:`solve_icp_step`: positions ``verts`` (V, 3) mm,
    Gauss-Newton ``steps`` () and ``converged`` () bool."""
    verts: Array
    steps: Array
    converged: Array


def _bcoo(mat: sp.spmatrix, dtype) -> jsparse.BCOO:
    return _mesh.to_bcoo(sp.csr_matrix(mat), dtype)


def _dtype(dtype):
    return jnp.dtype(jnp.result_type(float) if dtype is None else dtype)


def _gauss_newton(factor: _sparse.Factor, dtype, rtol, atol) -> optx.GaussNewton:
    rtol, atol = tolerances(dtype, rtol, atol)
    return optx.GaussNewton(rtol=rtol, atol=atol, linear_solver=lx.Normal(_sparse.CholmodSolver(factor)))


def _target(name, x, rows: int, dtype, default=None):
    if x is None:
        if default is not None:
            return default
        if rows:
            raise ValueError(f"{name} must be given ({rows}, 3) for the {rows} constraints, got None")
        return jnp.zeros((0, 3), dtype)
    x = jnp.asarray(x)
    if x.shape != (rows, 3):
        raise ValueError(f"{name} must be ({rows}, 3), got shape {x.shape}")
    return checks.finite(x, name, what="row").astype(dtype)


# ------------------------------------------------------------------------ Laplacian (Eq. 2.2-2.3)

class LaplacianOperators(NamedTuple):
    """The fixed part of ``args`` of :func:`laplacian_residuals` (arrays only, so it passes through
    jit): ``lap`` (V, V) BCOO ``sqrt(w_L) L``; ``handles`` (Hs,) int soft-handle vertices and
    ``handle_scale`` () ``sqrt(w_h)``; ``contours`` (K, V) BCOO selection ``S_c`` (None without
    contours) and ``contour_scale`` () ``sqrt(w_c)``; ``shape_scale`` (V,) ``sqrt(s)`` (None without
    shape weights); ``free`` (Vf,) and ``hard`` (H,) int vertex lists."""
    lap: jsparse.BCOO
    handles: Int[Array, "Hs"]
    handle_scale: Float[Array, ""]
    contours: jsparse.BCOO | None
    contour_scale: Float[Array, ""]
    shape_scale: Float[Array, "V"] | None
    free: Int[Array, "Vf"]
    hard: Int[Array, "H"]


class LaplacianTargets(NamedTuple):
    """The data part of ``args`` of :func:`laplacian_residuals` (differentiable): ``reference`` (V, 3)
    whose differential coordinates the surface keeps, ``handle`` (Hs, 3), ``hard`` (H, 3), ``contour``
    (K, 3) and ``shape`` (V, 3) targets, mm. Build with :func:`laplacian_targets`."""
    reference: Float[Array, "V 3"]
    handle: Float[Array, "Hs 3"]
    hard: Float[Array, "H 3"]
    contour: Float[Array, "K 3"]
    shape: Float[Array, "V 3"]


class LaplacianSystem(NamedTuple):
    """A prepared Laplacian deformation problem: ``operators`` (:class:`LaplacianOperators`), the
    :class:`facejax.geometry.laplacian.Deformer` it was factorised with (``deformer.factor``: sparse
    Cholesky factor of the normal matrix over the free vertices) and ``n_verts``."""
    operators: LaplacianOperators
    deformer: _lap.Deformer
    n_verts: int


def laplacian_system(rest_verts: Float[np.ndarray, "V 3"], faces: Int[np.ndarray, "F 3"], *, handles=None,
                     handle_weight: float = 100.0, hard_handles=None, contours=None, contour_weight: float = 100.0,
                     laplacian_weight: float = 1.0, shape_weights=None, laplacian: sp.spmatrix | None = None,
                     kind: str = "cotangent", factor_method: str = "auto", dtype=None) -> LaplacianSystem:
    """Build the residual operators and the factor of the Laplacian deformation energy (host work, once
    per constraint layout); arguments as :func:`facejax.geometry.laplacian.prepare`, whose
    :class:`~facejax.geometry.laplacian.Deformer` (and checks) this reuses, so both paths solve the
    same matrix. Energy, X the (V, 3) positions (mm)::

        w_L |L (X - X_ref)|^2 + w_h sum_i |x_h(i) - p_i|^2 + w_c |S_c X - q|^2 + sum_i s_i |x_i - y_i|^2

    Hard handles by elimination (as ``prepare``), not by a large weight: the unknowns are the free
    vertices only and the hard vertices sit at their targets, so hard constraints hold exactly and the
    normal matrix keeps the conditioning of the soft problem (a penalty weight W would leave the
    constraints off by O(1/W) and raise the normal matrix's condition number about W-fold).

    ``dtype``: of the operators and so of the solve (default JAX's default float: float64 under
    ``jax.enable_x64``, else float32).
    """
    handle_weight, contour_weight = _nonneg(handle_weight, "handle_weight"), _nonneg(contour_weight, "contour_weight")
    v = np.asarray(rest_verts, np.float64)
    L = _lap.row_normalized_laplacian(v, faces, kind=kind) if laplacian is None else sp.csr_matrix(laplacian)
    d = _lap.prepare(v, faces, handles=handles, handle_weight=handle_weight, hard_handles=hard_handles,
                     contours=contours, contour_weight=contour_weight, laplacian_weight=laplacian_weight,
                     shape_weights=shape_weights, laplacian=L, factor_method=factor_method)
    dtype = _dtype(dtype)
    soft = np.zeros(0, np.int64) if handles is None else np.asarray(handles, np.int64).ravel()
    Sc = None if contours is None or sp.csr_matrix(contours).shape[0] == 0 else sp.csr_matrix(contours)
    s = None if shape_weights is None else np.asarray(shape_weights, np.float64)
    ops = LaplacianOperators(
        lap=_bcoo(np.sqrt(laplacian_weight) * L, dtype),
        handles=jnp.asarray(soft, jnp.int32), handle_scale=jnp.asarray(np.sqrt(handle_weight), dtype),
        contours=None if Sc is None else _bcoo(Sc, dtype), contour_scale=jnp.asarray(np.sqrt(contour_weight), dtype),
        shape_scale=None if s is None or not s.any() else jnp.asarray(np.sqrt(s), dtype),
        free=jnp.asarray(d.free, jnp.int32), hard=jnp.asarray(d.hard, jnp.int32))
    return LaplacianSystem(ops, d, len(v))


def laplacian_targets(system: LaplacianSystem, reference: Float[Array, "V 3"], *, handle_targets=None,
                      hard_targets=None, contour_targets=None, shape_targets=None) -> LaplacianTargets:
    """Checked :class:`LaplacianTargets`: reference (V, 3), handle_targets (Hs, 3), hard_targets (H, 3),
    contour_targets (K, 3), shape_targets (V, 3) (default ``reference``), mm, cast to the system's
    dtype. Targets of constraints that exist must be given (``laplacian.apply`` would pull them to the
    origin instead). Raises ValueError on a wrong shape or, for concrete arrays, NaN / inf."""
    ops, n = system.operators, system.n_verts
    dtype = ops.lap.dtype
    ref = _target("reference", reference, n, dtype)
    k = 0 if ops.contours is None else ops.contours.shape[0]
    if ops.contours is None and contour_targets is not None and jnp.shape(contour_targets)[0]:
        raise ValueError("contour_targets given but the system has no contours")
    return LaplacianTargets(ref, _target("handle_targets", handle_targets, ops.handles.shape[0], dtype),
                            _target("hard_targets", hard_targets, ops.hard.shape[0], dtype),
                            _target("contour_targets", None if k == 0 else contour_targets, k, dtype),
                            _target("shape_targets", shape_targets, n, dtype, default=ref))


def laplacian_positions(y: Float[Array, "Vf 3"], args: tuple[LaplacianOperators, LaplacianTargets]
                        ) -> Float[Array, "V 3"]:
    """All positions (V, 3): the free vertices ``y`` (Vf, 3) and the hard handles at their targets."""
    ops, tg = args
    X = jnp.zeros_like(tg.reference).at[ops.free].set(y)
    return X.at[ops.hard].set(tg.hard)


def laplacian_residuals(y: Float[Array, "Vf 3"], args: tuple[LaplacianOperators, LaplacianTargets]) -> dict:
    """The weighted residuals of :func:`laplacian_system`'s energy at free positions ``y`` (Vf, 3), a
    dict of (rows, 3) arrays, mm: ``"laplacian"`` (V, 3), ``"handles"`` (Hs, 3) and, where present,
    ``"contours"`` (K, 3) and ``"shape"`` (V, 3). Linear in y; ``args = (system.operators, targets)``."""
    ops, tg = args
    X = laplacian_positions(y, args)
    out = {"laplacian": ops.lap @ (X - tg.reference), "handles": ops.handle_scale * (X[ops.handles] - tg.handle)}
    if ops.contours is not None:
        out["contours"] = ops.contour_scale * (ops.contours @ X - tg.contour)
    if ops.shape_scale is not None:
        out["shape"] = ops.shape_scale[:, None] * (X - tg.shape)
    return out


def laplacian_solver(system: LaplacianSystem, *, rtol: float | None = None, atol: float | None = None
                     ) -> optx.GaussNewton:
    """``optimistix.GaussNewton`` whose steps solve the normal equations with the system's cached
    factor (``lineax.Normal(CholmodSolver(factor))``): the residuals are linear, so the first step is
    exact. Tolerances as :func:`solve_rigid` (1e-8 in float64, 1e-4 in float32), in mm."""
    return _gauss_newton(system.deformer.factor, system.operators.lap.dtype, rtol, atol)


def laplacian_adjoint(system: LaplacianSystem) -> optx.ImplicitAdjoint:
    """``optimistix.ImplicitAdjoint`` solving with the cached factor: the Hessian of the (linear) least
    squares problem is the factorised normal matrix, so derivatives cost one sparse solve instead of a
    dense factorisation of a (3 Vf) x (3 Vf) matrix (lineax's default)."""
    return optx.ImplicitAdjoint(linear_solver=_sparse.CholmodSolver(system.deformer.factor))


def solve_laplacian(system: LaplacianSystem, reference: Float[Array, "V 3"], *, handle_targets=None,
                    hard_targets=None, contour_targets=None, shape_targets=None,
                    init: Float[Array, "V 3"] | None = None,
                    max_steps: int = 16, rtol: float | None = None, atol: float | None = None) -> LinearFit:
    """Laplacian deformation of a prepared system by Gauss-Newton on :func:`laplacian_residuals`
    (targets as :func:`laplacian_targets`; ``init`` (V, 3) start, default ``reference``: the solve then
    finds the displacement from the reference, which float32 resolves more finely than positions).
    The same minimiser as :func:`facejax.geometry.laplacian.apply` on ``system.deformer``; jit and
    grad friendly in the targets (one more solve with the factor). Returns a :class:`LinearFit`."""
    tg = laplacian_targets(system, reference, handle_targets=handle_targets, hard_targets=hard_targets,
                           contour_targets=contour_targets, shape_targets=shape_targets)
    ops = system.operators
    y0 = tg.reference if init is None else _target("init", init, system.n_verts, ops.lap.dtype)
    sol = optx.least_squares(laplacian_residuals, laplacian_solver(system, rtol=rtol, atol=atol), y0[ops.free],
                             args=(ops, tg), max_steps=_max_steps(max_steps), throw=False,
                             adjoint=laplacian_adjoint(system))
    return LinearFit(laplacian_positions(sol.value, (ops, tg)), sol.stats["num_steps"], converged(sol))


# --------------------------------------------------------------------------------- one ICP step

class IcpOperators(NamedTuple):
    """The fixed part of ``args`` of :func:`icp_residuals` (arrays only): ``lap`` (V, V) BCOO
    ``sqrt(w_L) L``; ``icp_scale`` (V,) ``sqrt(w_icp c_i)`` from the match weights; ``normals`` (V, 3)
    target normals for point-to-plane (None: point-to-point); ``landmarks`` (Lm,) int and
    ``landmark_scale`` () ``sqrt(w_landmarks)``; ``shape_scale`` (V,) ``sqrt(w_shape)`` on the shape
    mask, 0 elsewhere (None without a shape term)."""
    lap: jsparse.BCOO
    icp_scale: Float[Array, "V"]
    normals: Float[Array, "V 3"] | None
    landmarks: Int[Array, "Lm"]
    landmark_scale: Float[Array, ""]
    shape_scale: Float[Array, "V"] | None


class IcpTargets(NamedTuple):
    """The data part of ``args`` of :func:`icp_residuals` (differentiable), mm: matched target
    ``points`` (V, 3), the Laplacian ``reference`` (V, 3), ``landmark`` targets (Lm, 3) and ``shape``
    targets (V, 3). Build with :func:`icp_targets`."""
    points: Float[Array, "V 3"]
    reference: Float[Array, "V 3"]
    landmark: Float[Array, "Lm 3"]
    shape: Float[Array, "V 3"]


class IcpSystem(NamedTuple):
    """A prepared ICP step: ``operators`` (:class:`IcpOperators`), ``factor`` of the normal matrix
    (V x V for point-to-point, 3V x 3V for point-to-plane) and ``n_verts``."""
    operators: IcpOperators
    factor: _sparse.Factor
    n_verts: int


def icp_system(matches, laplacian: sp.spmatrix, *, w_icp: float = 1.0, w_laplacian: float = 1.0,
               point_to_plane: bool = False, landmarks=None, w_landmarks: float = 10.0, shape_mask=None,
               w_shape: float = 0.0, factor_method: str = "auto", dtype=None) -> IcpSystem:
    """Build the residual operators and factorise the normal matrix of one non-rigid ICP step (thesis
    Sec. 2.2.2, Eq. 2.2-2.3), the energy of :func:`facejax.geometry.icp.nonrigid_step` for positions
    X (V, 3) mm::

        w_L |L (X - X_ref)|^2 + w_icp sum_i c_i e_i(x_i) + w_landmarks sum_k |x_l(k) - t_k|^2
            + w_shape sum_{i in mask} |x_i - y_i|^2

    with ``e_i = |x_i - p_i|^2`` (point-to-point) or ``(n_i . (x_i - p_i))^2`` (``point_to_plane=True``;
    nonrigid_step's ``"projected"`` variant is not offered: its targets depend on the current
    positions, so it is no fixed energy). ``matches``: :class:`facejax.geometry.icp.Matches` (weights
    c (V,) and, for point-to-plane, normals n (V, 3) enter the matrix; the points go into
    :func:`icp_targets`); laplacian (V, V); landmarks (Lm,) vertex indices (repeats add up);
    shape_mask (V,) bool. The matrix changes with the match weights, so each step factorises afresh
    (host work) and, with a new static factor, compiles its solve once. Raises ValueError on bad
    shapes, indices or weights, and when the matrix is singular (e.g. no matches, no landmarks).
    """
    c = np.asarray(matches.weights, np.float64)
    V = c.shape[0] if c.ndim == 1 else -1
    L = sp.csr_matrix(laplacian)
    if c.ndim != 1 or L.shape != (V, V):
        raise ValueError(f"matches.weights (V,) and laplacian (V, V) must agree, got {c.shape} and {L.shape}")
    if not np.isfinite(c).all() or (c < 0).any():
        raise ValueError("matches.weights must be finite and >= 0")
    if point_to_plane not in (False, True):
        raise ValueError(f"point_to_plane must be False or True, got {point_to_plane!r}")
    w_icp, w_laplacian, w_landmarks, w_shape = (_nonneg(w, n) for w, n in (
        (w_icp, "w_icp"), (w_laplacian, "w_laplacian"), (w_landmarks, "w_landmarks"), (w_shape, "w_shape")))
    lm = np.zeros(0, np.int64) if landmarks is None else np.asarray(landmarks, np.int64).ravel()
    if lm.size and (lm.min() < 0 or lm.max() >= V):
        raise ValueError(f"landmark indices must be in [0, {V}), found range [{lm.min()}, {lm.max()}]")
    sm = np.zeros(V, bool) if shape_mask is None else np.asarray(shape_mask, bool)
    if sm.shape != (V,):
        raise ValueError(f"shape_mask must be ({V},) bool, got shape {sm.shape}")
    shape_w = w_shape * sm
    diag = np.bincount(lm, minlength=V) * w_landmarks + shape_w
    G = w_laplacian * (L.T @ L)
    if point_to_plane:
        n = np.asarray(matches.normals, np.float64)
        if n.shape != (V, 3) or not np.isfinite(n).all():
            raise ValueError(f"matches.normals must be finite ({V}, 3) for point-to-plane, got shape {n.shape}")
        blocks = (w_icp * c)[:, None, None] * n[:, :, None] * n[:, None, :]          # c n n^T per vertex
        rows = np.repeat(3 * np.arange(V), 9) + np.tile(np.repeat(np.arange(3), 3), V)
        cols = np.repeat(3 * np.arange(V), 9) + np.tile(np.tile(np.arange(3), 3), V)
        B = sp.csr_matrix((blocks.ravel(), (rows, cols)), shape=(3 * V, 3 * V))
        # unknowns raveled row-major: entry 3 v + d is coordinate d of vertex v
        A = sp.kron(G + sp.diags(diag), sp.identity(3)) + B
    else:
        n = None
        A = G + sp.diags(diag + w_icp * c)
    dtype = _dtype(dtype)
    ops = IcpOperators(lap=_bcoo(np.sqrt(w_laplacian) * L, dtype), icp_scale=jnp.asarray(np.sqrt(w_icp * c), dtype),
                       normals=None if n is None else jnp.asarray(n, dtype), landmarks=jnp.asarray(lm, jnp.int32),
                       landmark_scale=jnp.asarray(np.sqrt(w_landmarks), dtype),
                       shape_scale=jnp.asarray(np.sqrt(shape_w), dtype) if shape_w.any() else None)
    return IcpSystem(ops, _sparse.factorize(A.tocsr(), method=factor_method), V)


def icp_targets(system: IcpSystem, points: Float[Array, "V 3"], reference: Float[Array, "V 3"], *,
                landmark_targets=None, shape_targets=None) -> IcpTargets:
    """Checked :class:`IcpTargets` (mm, cast to the system's dtype): matched ``points`` (V, 3) (e.g.
    ``matches.points``), ``reference`` (V, 3), ``landmark_targets`` (Lm, 3) (required with landmarks),
    ``shape_targets`` (V, 3) (required with a shape term; ignored without one). Raises ValueError on a
    wrong shape or, for concrete arrays, NaN / inf."""
    ops, V = system.operators, system.n_verts
    dtype = ops.lap.dtype
    shape = None if ops.shape_scale is None else _target("shape_targets", shape_targets, V, dtype)
    ref = _target("reference", reference, V, dtype)
    return IcpTargets(_target("points", points, V, dtype), ref,
                      _target("landmark_targets", landmark_targets, ops.landmarks.shape[0], dtype),
                      ref if shape is None else shape)


def icp_residuals(y: Float[Array, "V 3"], args: tuple[IcpOperators, IcpTargets]) -> dict:
    """The weighted residuals of :func:`icp_system`'s energy at positions ``y`` (V, 3), a dict, mm:
    ``"laplacian"`` (V, 3), ``"icp"`` (V, 3) point-to-point or (V,) point-to-plane (``sqrt(w_icp c_i)``
    times ``x_i - p_i`` or ``n_i . (x_i - p_i)``), ``"landmarks"`` (Lm, 3) and, with a shape term,
    ``"shape"`` (V, 3). Linear in y; ``args = (system.operators, targets)``."""
    ops, tg = args
    d = y - tg.points
    icp = (ops.icp_scale[:, None] * d if ops.normals is None
           else ops.icp_scale * jnp.sum(ops.normals * d, axis=-1))
    out = {"laplacian": ops.lap @ (y - tg.reference), "icp": icp,
           "landmarks": ops.landmark_scale * (y[ops.landmarks] - tg.landmark)}
    if ops.shape_scale is not None:
        out["shape"] = ops.shape_scale[:, None] * (y - tg.shape)
    return out


def icp_solver(system: IcpSystem, *, rtol: float | None = None, atol: float | None = None) -> optx.GaussNewton:
    """``optimistix.GaussNewton`` through the step's factor (see :func:`laplacian_solver`): the V x V
    point-to-point factor acts on the three columns of y, the 3V x 3V point-to-plane one on y raveled
    (x, y, z of a vertex adjacent, the layout of :func:`facejax.geometry.icp.nonrigid_step`)."""
    return _gauss_newton(system.factor, system.operators.lap.dtype, rtol, atol)


def icp_adjoint(system: IcpSystem) -> optx.ImplicitAdjoint:
    """``optimistix.ImplicitAdjoint`` solving with the step's factor (see :func:`laplacian_adjoint`)."""
    return optx.ImplicitAdjoint(linear_solver=_sparse.CholmodSolver(system.factor))


def solve_icp_step(X: Float[Array, "V 3"], matches, laplacian: sp.spmatrix, reference: Float[Array, "V 3"], *,
                   w_icp: float = 1.0, w_laplacian: float = 1.0, point_to_plane: bool = False, landmarks=None,
                   landmark_targets=None, w_landmarks: float = 10.0, shape_mask=None, shape_targets=None,
                   w_shape: float = 0.0, max_steps: int = 16, rtol: float | None = None,
                   atol: float | None = None, dtype=None) -> LinearFit:
    """One non-rigid ICP step as :func:`facejax.geometry.icp.nonrigid_step` (same arguments and energy,
    see :func:`icp_system`; ``point_to_plane`` False or True), by Gauss-Newton on
    :func:`icp_residuals` started from the current positions ``X`` (V, 3). Returns a
    :class:`LinearFit`."""
    system = icp_system(matches, laplacian, w_icp=w_icp, w_laplacian=w_laplacian, point_to_plane=point_to_plane,
                        landmarks=landmarks, w_landmarks=w_landmarks, shape_mask=shape_mask, w_shape=w_shape,
                        dtype=dtype)
    tg = icp_targets(system, matches.points, reference, landmark_targets=landmark_targets,
                     shape_targets=shape_targets)
    y0 = _target("X", X, system.n_verts, system.operators.lap.dtype)
    sol = optx.least_squares(icp_residuals, icp_solver(system, rtol=rtol, atol=atol), y0,
                             args=(system.operators, tg), max_steps=_max_steps(max_steps), throw=False,
                             adjoint=icp_adjoint(system))
    return LinearFit(sol.value, sol.stats["num_steps"], converged(sol))
