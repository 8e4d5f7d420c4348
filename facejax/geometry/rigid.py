"""Rigid and similarity alignment of corresponding 3-D point sets (Procrustes; e.g. the rigid T of thesis Eq. 2.1).

Closed forms: weighted Kabsch (rotation + translation) and Umeyama (adds a uniform scale), both
reflection-safe (``det R = +1``). A robust fit, :func:`robust_rigid`, minimises a Huber or
Geman-McClure loss of the point distances with optimistix's Levenberg-Marquardt, so gross outliers
(wrong correspondences) are ignored. Transforms act on points as ``y = s R x + t``.

Batching: every function here works on one point set; ``jax.vmap(kabsch)(src_b, dst_b)`` aligns a batch
(leading axis) and ``jax.vmap(kabsch, (0, 0, 0))`` a batch with per-set weights. Under ``jit``/``vmap``
only shapes are checked; value checks (finite, weights, degenerate points) run on concrete inputs.
"""

from __future__ import annotations

import numbers

import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx
from jaxtyping import Array, Float
from facejax import checks

__all__ = ["kabsch", "umeyama", "weighted_procrustes", "irls_weight", "apply", "compose", "invert", "rotation_angle",
           "rotvec_to_matrix", "skew", "vee_cross",
           "robust_rigid", "check_correspondences", "check_rigid", "LOSSES"]

LOSSES = ("huber", "geman_mcclure")
# Relative size of the second singular value of the centred points below which a point set counts as
# collinear: the rotation about that line is then undetermined.
_COLLINEAR_RTOL = 1e-6


# ---------------------------------------------------------------------------------------------- checks

def _as_points(x, name: str):
    x = jnp.asarray(x)
    if x.ndim != 2 or x.shape[1] != 3:
        raise ValueError(f"{name} must be an (n, 3) array of points, got shape {x.shape}")
    if not jnp.issubdtype(x.dtype, jnp.floating):
        x = x.astype(jnp.float32)
    return x


def _spread_ok(x: np.ndarray, w: np.ndarray) -> bool:
    """True when the weighted, centred points span at least a plane."""
    c = x - (w[:, None] * x).sum(0) / w.sum()
    s = np.linalg.svd(np.sqrt(w)[:, None] * c, compute_uv=False)
    return bool(s[0] > 0 and s[1] > _COLLINEAR_RTOL * s[0])


def check_correspondences(src, dst, weights=None, *, min_points: int = 3, names=("src", "dst")):
    """Validate an (n, 3) / (n, 3) / (n,) correspondence set; returns ``(src, dst, w)`` as arrays with a
    common floating dtype (``w`` all ones when ``weights`` is None). Raises ValueError on bad shapes and,
    for concrete inputs, on non-finite values, negative or all-zero weights, fewer than ``min_points``
    weighted points or (near-)collinear points. ``names`` label src and dst in the messages."""
    src, dst = _as_points(src, names[0]), _as_points(dst, names[1])
    if src.shape != dst.shape:
        raise ValueError(f"{names[0]} and {names[1]} must hold the same number of points, "
                         f"got {src.shape} and {dst.shape}")
    dtype = jnp.result_type(src.dtype, dst.dtype)
    n = src.shape[0]
    if weights is None:
        w = jnp.ones((n,), dtype)
    else:
        w = jnp.asarray(weights)
        if w.shape != (n,):
            raise ValueError(f"weights must have shape ({n},) to match the points, got {w.shape}")
        w = w.astype(dtype)
    if n < min_points:
        raise ValueError(f"need at least {min_points} non-collinear points, got {n}")
    if checks.is_concrete(src, dst, w):
        for name, a in ((names[0], src), (names[1], dst), ("weights", w)):
            checks.finite(a, name)
        wn = np.asarray(w, np.float64)
        if (wn < 0).any():
            raise ValueError(f"weights must be non-negative, found min {wn.min()}")
        k = int((wn > 0).sum())
        if k < min_points:
            raise ValueError(f"need at least {min_points} points with positive weight, found {k}")
        for name, a in ((names[0], src), (names[1], dst)):
            if not _spread_ok(np.asarray(a, np.float64), wn):
                raise ValueError(f"{name} points (with positive weight) are collinear or coincident; "
                                 "a rotation needs at least 3 non-collinear points")
    return src.astype(dtype), dst.astype(dtype), w


def check_rigid(R, t):
    """Validate a rigid transform: R (3, 3) and t (3,); returns them as arrays."""
    R, t = jnp.asarray(R), jnp.asarray(t)
    if R.shape != (3, 3) or t.shape != (3,):
        raise ValueError(f"expected R (3, 3) and t (3,), got {R.shape} and {t.shape}")
    return R, t


# ------------------------------------------------------------------------------------------ closed form

def weighted_procrustes(src: Float[Array, "n 3"], dst: Float[Array, "n 3"], w: Float[Array, "n"], with_scale: bool
                        ) -> tuple[Float[Array, ""], Float[Array, "3 3"], Float[Array, "3"]]:
    """Weighted Umeyama (1991) closed form: ``(s, R, t)`` minimising ``sum_i w_i |s R src_i + t - dst_i|^2``
    with det R = +1; ``s = 1`` when ``with_scale`` is False (Kabsch). Returns s (), R (3, 3), t (3,).

    src, dst (n, 3) corresponding points, w (n,) weights >= 0 (zero on padding). The unchecked kernel of
    :func:`kabsch` and :func:`umeyama`, for callers that vmap it over many small padded problems: only
    shapes are checked, so the caller guarantees a positive weight sum and >= 3 non-collinear weighted
    points (otherwise the result is meaningless or NaN). Not jitted; ``with_scale`` is a Python bool."""
    if (jnp.ndim(src) != 2 or jnp.shape(src)[1] != 3 or jnp.shape(dst) != jnp.shape(src)
            or jnp.shape(w) != jnp.shape(src)[:1]):
        raise ValueError(f"expected src (n, 3), dst (n, 3) and w (n,), got {jnp.shape(src)}, {jnp.shape(dst)} "
                         f"and {jnp.shape(w)}")
    wsum = jnp.sum(w)
    mu_s = w @ src / wsum
    mu_d = w @ dst / wsum
    xs, xd = src - mu_s, dst - mu_d
    cov = (xd * w[:, None]).T @ xs / wsum            # (3, 3) maps source directions to target ones
    u, sv, vt = jnp.linalg.svd(cov)
    # Flip the weakest axis when U V^T is a reflection, giving the best proper rotation.
    d = jnp.sign(jnp.linalg.det(u) * jnp.linalg.det(vt))
    d = jnp.where(d == 0, 1.0, d).astype(cov.dtype)
    sign = jnp.stack([jnp.ones_like(d), jnp.ones_like(d), d])
    R = (u * sign) @ vt
    if with_scale:
        var_s = jnp.sum(w * jnp.sum(xs * xs, -1)) / wsum
        s = jnp.sum(sv * sign) / var_s
    else:
        s = jnp.ones((), cov.dtype)
    t = mu_d - s * R @ mu_s
    return s, R, t


_procrustes_jit = jax.jit(weighted_procrustes, static_argnames=("with_scale",))


def kabsch(src: Float[Array, "n 3"], dst: Float[Array, "n 3"], weights: Float[Array, "n"] | None = None
           ) -> tuple[Float[Array, "3 3"], Float[Array, "3"]]:
    """Weighted least-squares rigid transform: ``argmin_{R,t} sum_i w_i |R src_i + t - dst_i|^2``.

    src, dst: (n, 3) corresponding points, n >= 3 and not collinear; weights: (n,) >= 0 (default ones;
    zero-weight points are ignored). Returns R (3, 3) with det R = +1 (a mirrored target gives the best
    proper rotation, never a reflection) and t (3,). Batch with ``jax.vmap(kabsch)``.
    """
    src, dst, w = check_correspondences(src, dst, weights)
    _, R, t = _procrustes_jit(src, dst, w, False)
    return R, t


def umeyama(src: Float[Array, "n 3"], dst: Float[Array, "n 3"], weights: Float[Array, "n"] | None = None
            ) -> tuple[Float[Array, ""], Float[Array, "3 3"], Float[Array, "3"]]:
    """Weighted least-squares similarity transform (Umeyama 1991):
    ``argmin_{s,R,t} sum_i w_i |s R src_i + t - dst_i|^2``.

    Shapes as :func:`kabsch`; returns the scale s () > 0, R (3, 3) with det R = +1 and t (3,).
    """
    src, dst, w = check_correspondences(src, dst, weights)
    return _procrustes_jit(src, dst, w, True)


# ------------------------------------------------------------------------------------------ transforms

def apply(R: Float[Array, "3 3"], t: Float[Array, "3"], x: Float[Array, "... 3"], s=1.0) -> Float[Array, "... 3"]:
    """``s R x + t`` for points x (..., 3)."""
    x = jnp.asarray(x)
    if x.shape[-1:] != (3,):
        raise ValueError(f"points must have a last axis of 3, got shape {x.shape}")
    R, t = check_rigid(R, t)
    return s * (x @ R.T) + t


def compose(R1: Float[Array, "3 3"], t1: Float[Array, "3"], R2: Float[Array, "3 3"], t2: Float[Array, "3"]
            ) -> tuple[Float[Array, "3 3"], Float[Array, "3"]]:
    """The rigid transform "first (R2, t2), then (R1, t1)": x -> R1 (R2 x + t2) + t1 = (R1 R2, R1 t2 + t1)."""
    R1, t1 = check_rigid(R1, t1)
    R2, t2 = check_rigid(R2, t2)
    return R1 @ R2, R1 @ t2 + t1


def invert(R: Float[Array, "3 3"], t: Float[Array, "3"]) -> tuple[Float[Array, "3 3"], Float[Array, "3"]]:
    """Inverse of a rigid transform: (R^T, -R^T t)."""
    R, t = check_rigid(R, t)
    return R.T, -R.T @ t


def rotation_angle(R: Float[Array, "... 3 3"]) -> Float[Array, "..."]:
    """Rotation angle in radians, in [0, pi], of rotation matrices (..., 3, 3).

    Uses atan2(|axis part|, cos part), which stays accurate near 0 and pi where acos(trace) does not.
    """
    R = jnp.asarray(R)
    if R.shape[-2:] != (3, 3):
        raise ValueError(f"rotation matrices must be (..., 3, 3), got shape {R.shape}")
    cos = (jnp.trace(R, axis1=-2, axis2=-1) - 1.0) / 2.0
    v = jnp.stack([R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0], R[..., 1, 0] - R[..., 0, 1]], -1)
    sq = jnp.sum(v * v, -1)
    safe = jnp.where(sq > 0, sq, 1.0)                 # keep the gradient finite at R = I
    sin = jnp.where(sq > 0, jnp.sqrt(safe), 0.0) / 2.0
    return jnp.arctan2(sin, cos)


def skew(a: Float[Array, "... 3"]) -> Float[Array, "... 3 3"]:
    """Cross-product matrices [a]x (..., 3, 3) of vectors (..., 3): ``skew(a) @ b == cross(a, b)``."""
    z = jnp.zeros_like(a[..., 0])
    return jnp.stack([jnp.stack([z, -a[..., 2], a[..., 1]], -1), jnp.stack([a[..., 2], z, -a[..., 0]], -1),
                      jnp.stack([-a[..., 1], a[..., 0], z], -1)], -2)


def vee_cross(W: Float[Array, "... 3 3"]) -> Float[Array, "... 3"]:
    """``sum_k a_k x b_k`` from ``W = sum_k a_k b_k^T`` (..., 3, 3): the cross-product part of a sum of
    outer products, so sums of cross products can be taken from accumulated moments."""
    return jnp.stack([W[..., 1, 2] - W[..., 2, 1], W[..., 2, 0] - W[..., 0, 2], W[..., 0, 1] - W[..., 1, 0]], -1)


def rotvec_to_matrix(rotvec: Float[Array, "... 3"]) -> Float[Array, "... 3 3"]:
    """Rodrigues' formula: axis-angle vectors (..., 3) (angle = norm, radians) to rotations (..., 3, 3).
    Smooth at zero (Taylor series there), so it can be differentiated at the identity."""
    r = jnp.asarray(rotvec)
    if r.shape[-1:] != (3,):
        raise ValueError(f"rotation vectors must have a last axis of 3, got shape {r.shape}")
    th2 = jnp.sum(r * r, -1)[..., None, None]
    small = th2 < 1e-8
    th2s = jnp.where(small, 1.0, th2)
    th = jnp.sqrt(th2s)
    a = jnp.where(small, 1.0 - th2 / 6.0, jnp.sin(th) / th)
    b = jnp.where(small, 0.5 - th2 / 24.0, (1.0 - jnp.cos(th)) / th2s)
    k = skew(r)
    return jnp.eye(3, dtype=k.dtype) + a * k + b * (k @ k)


# --------------------------------------------------------------------------------------------- robust

def _robust_factor(sq, loss: str, c):
    """sqrt(2 rho(d) / d^2) for squared distances ``sq``: scaling a residual vector by it makes its squared
    norm 2 rho(d), so plain least squares on the scaled residuals minimises the robust loss exactly."""
    if loss == "geman_mcclure":          # rho(d) = (d^2 / 2) / (1 + d^2 / c^2): smooth, redescending
        return jax.lax.rsqrt(1.0 + sq / (c * c))
    # Huber: d^2/2 for d <= c, c d - c^2/2 beyond; the factor is C1 at d = c.
    big = sq > c * c
    d = jnp.sqrt(jnp.where(big, sq, c * c))
    return jnp.where(big, jnp.sqrt(jnp.maximum(2.0 * c / d - (c / d) ** 2, 0.0)), 1.0)


def irls_weight(sq: Float[Array, "*n"], loss: str, c) -> Float[Array, "*n"]:
    """rho'(d) / d in [0, 1] for squared residuals ``sq`` (any shape; the result has the same) and scale
    ``c``: the weight each point gets in iteratively reweighted least squares (small = treated as
    outlier); ``loss`` "huber" or "geman_mcclure"."""
    if loss == "geman_mcclure":
        return 1.0 / (1.0 + sq / (c * c)) ** 2
    return jnp.minimum(1.0, c / jnp.sqrt(jnp.maximum(sq, 1e-30)))


def _robust_solve(src, dst, w, R0, t0, loss: str, c, max_steps, rtol, atol):
    centre = w @ src / jnp.sum(w)
    sw = jnp.sqrt(w)[:, None]
    y0 = R0 @ centre + t0                      # where the init puts the source centroid

    # Unknowns (omega, tau) update the init about the source centroid, which decouples rotation from
    # translation (better conditioned than rotating about the origin) and starts at zero.
    def transform(p):
        R = rotvec_to_matrix(p[0]) @ R0
        return R, y0 + p[1] - R @ centre

    def residuals(p, _):
        R, t = transform(p)
        r = src @ R.T + t - dst
        return sw * r * _robust_factor(jnp.sum(r * r, -1), loss, c)[:, None]

    p0 = (jnp.zeros((3,), src.dtype), jnp.zeros((3,), src.dtype))
    sol = optx.least_squares(residuals, optx.LevenbergMarquardt(rtol=rtol, atol=atol), p0,
                             max_steps=max_steps, throw=False)
    R, t = transform(sol.value)
    r = src @ R.T + t - dst
    sq = jnp.sum(r * r, -1)
    info = {"steps": sol.stats["num_steps"], "converged": sol.result == optx.RESULTS.successful,
            "loss": jnp.sum(w * sq * _robust_factor(sq, loss, c) ** 2) / 2.0,
            "weights": w * irls_weight(sq, loss, c)}
    return R, t, info


_robust_solve_jit = jax.jit(_robust_solve, static_argnames=("loss", "max_steps", "rtol", "atol"))


def robust_rigid(src: Float[Array, "n 3"], dst: Float[Array, "n 3"], weights: Float[Array, "n"] | None = None,
                 *, loss: str = "huber", scale: float = 1.0,
                 init: tuple[Float[Array, "3 3"], Float[Array, "3"]] | None = None, max_steps: int = 50,
                 rtol: float | None = None, atol: float | None = None
                 ) -> tuple[Float[Array, "3 3"], Float[Array, "3"], dict]:
    """Rigid fit that ignores gross outliers: ``argmin_{R,t} sum_i w_i rho(|R src_i + t - dst_i|)``.

    src, dst: (n, 3); weights: (n,) >= 0 or None. ``loss``: ``"huber"`` (convex in the residual, so it
    converges from a poor start, but every outlier still pulls with a bounded force c, a small bias) or
    ``"geman_mcclure"`` (redescending: far outliers get zero influence, exact on clean inliers, but
    non-convex). ``scale`` c (same units as the points, e.g. mm): distances beyond about c count as
    outliers. ``init``: (R (3,3), t (3,)); by default plain weighted Kabsch, and for Geman-McClure that
    start is first refined with a Huber fit so the non-convex loss starts inside the inliers' basin.

    Method: R is parametrised as exp([omega]x) R_init with an axis-angle omega, and the residual of
    each point is scaled by sqrt(2 rho(d)/d^2). The scaled residuals' squared norms are exactly
    2 rho(d), so optimistix's Levenberg-Marquardt minimises the robust loss itself (weights differentiated
    along, not frozen as in IRLS), and its trust region guarantees monotone decrease of that single
    objective, so the usual convergence test is meaningful.

    ``rtol``/``atol``: optimistix's Cauchy termination on the update (rad, point units) and the loss;
    default 1e-8 in float64 and 1e-4 in float32, where rounding of the residual sums stops
    Levenberg-Marquardt from certifying smaller steps (the fit itself is then still good to ~1e-5).

    Returns R (3, 3), t (3,) and ``info``: ``steps`` (LM steps, summed over stages), ``converged``
    (bool), ``loss`` (final robust objective), ``weights`` (n,) = w_i rho'(d_i)/d_i, the effective
    per-point weights in [0, w_i] (near 0 marks an outlier).
    """
    src, dst, w = check_correspondences(src, dst, weights)
    if loss not in LOSSES:
        raise ValueError(f"loss must be one of {LOSSES}, got {loss!r}")
    if not isinstance(scale, numbers.Real) and checks.is_concrete(scale):
        scale = float(np.asarray(scale))
    if checks.is_concrete(scale) and not (np.isfinite(scale) and float(scale) > 0):
        raise ValueError(f"scale must be a positive finite number, got {scale!r}")
    if not isinstance(max_steps, numbers.Integral) or isinstance(max_steps, bool) or max_steps < 1:
        raise ValueError(f"max_steps must be a positive int, got {max_steps!r}")
    c = jnp.asarray(scale, src.dtype)
    default_tol = 1e-8 if src.dtype == jnp.float64 else 1e-4
    rtol = default_tol if rtol is None else float(rtol)
    atol = default_tol if atol is None else float(atol)
    if init is None:
        _, R0, t0 = _procrustes_jit(src, dst, w, False)
    else:
        try:
            R0, t0 = init
        except (TypeError, ValueError):
            raise ValueError("init must be a pair (R (3, 3), t (3,))") from None
        R0, t0 = check_rigid(R0, t0)
        R0, t0 = R0.astype(src.dtype), t0.astype(src.dtype)
    steps = 0
    if init is None and loss == "geman_mcclure":
        R0, t0, info = _robust_solve_jit(src, dst, w, R0, t0, "huber", c, max_steps, rtol, atol)
        steps = info["steps"]
    R, t, info = _robust_solve_jit(src, dst, w, R0, t0, loss, c, max_steps, rtol, atol)
    info["steps"] = info["steps"] + steps
    return R, t, info
