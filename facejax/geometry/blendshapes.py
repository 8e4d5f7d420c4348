"""Linear blendshape model and its rigid + blendweight fit to 3-D landmarks (spec 01, Eq. 2.1).

The model is ``X(w) = neutral + sum_j w_j deltas_j`` in template topology. :func:`fit_to_landmarks`
solves Eq. 2.1, ``min_{w,R,t} sum_i c_i |p_i - (R X(w)[l(i)] + t)|^2 + reg |w|^2`` with optional box
bounds on ``w``, by the alternation of spec 01 section 2.3:

1. fix (R, t): the residual is linear in w. Because R preserves lengths, the landmark term equals
   ``|R^T (p_i - t) - X(w)[l(i)]|^2``, a bounded ridge least-squares problem in w alone, solved exactly
   by a projected Newton method (:func:`_box_lstsq`);
2. fix w: closed-form weighted Kabsch from the model landmarks to the targets.

Each half-step minimises the objective exactly over its block, so the objective never increases, and
both halves commute with a rigid motion of the targets: the whole fit is equivariant.
Why not a generic solver: B (blendshapes) is small, so an exact active-set-style solve is cheap and
hits the bounds exactly; projected gradient / ADMM (jaxopt's ProjectedGradient, BoxOSQP) converge only
linearly on the ill-conditioned landmark Jacobians, and normal equations square their condition number,
which float32 cannot afford. The Newton step uses a least-squares (SVD) solve on the free columns instead.
"""

from __future__ import annotations

import numbers
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float, Int

from facejax.geometry import rigid

__all__ = ["evaluate", "fit_to_landmarks", "FitResult"]


class FitResult(NamedTuple):
    """Result of :func:`fit_to_landmarks`: blendweights ``w`` (B,), rotation ``R`` (3, 3), translation
    ``t`` (3,), the fitted mesh ``mesh = R X(w) + t`` (V, 3) in the target's frame, the weighted RMS
    landmark residual ``residual_mm`` () and the number of alternation ``steps`` ()."""
    w: Array
    R: Array
    t: Array
    mesh: Array
    residual_mm: Array
    steps: Array


def _check_model(neutral, deltas):
    neutral, deltas = jnp.asarray(neutral), jnp.asarray(deltas)
    if neutral.ndim != 2 or neutral.shape[1] != 3:
        raise ValueError(f"neutral must be (V, 3), got shape {neutral.shape}")
    if deltas.ndim != 3 or deltas.shape[2] != 3:
        raise ValueError(f"deltas must be (B, V, 3), got shape {deltas.shape}")
    if deltas.shape[1] != neutral.shape[0]:
        raise ValueError(f"deltas have {deltas.shape[1]} vertices but neutral has {neutral.shape[0]}")
    if deltas.shape[0] < 1:
        raise ValueError("deltas must hold at least one blendshape, got B = 0")
    return neutral, deltas


def _check_finite(**arrays):
    for name, a in arrays.items():
        if not isinstance(a, jax.core.Tracer) and not bool(jnp.all(jnp.isfinite(a))):
            raise ValueError(f"{name} must be finite, found NaN or inf")


def evaluate(neutral: Float[Array, "V 3"], deltas: Float[Array, "B V 3"], w: Float[Array, "B"]
             ) -> Float[Array, "V 3"]:
    """Linear blendshape model ``neutral + sum_j w_j deltas_j``: neutral (V, 3), deltas (B, V, 3),
    w (B,) -> (V, 3). vmap over w for many frames."""
    neutral, deltas = _check_model(neutral, deltas)
    w = jnp.asarray(w)
    if w.shape != deltas.shape[:1]:
        raise ValueError(f"w must have shape ({deltas.shape[0]},) to match deltas, got {w.shape}")
    return neutral + jnp.einsum("b,bvc->vc", w, deltas)


# ------------------------------------------------------------------------------------- bounded ridge LS

def _box_lstsq(A, b, lo, hi, w0, max_iter: int):
    """``argmin_{lo <= w <= hi} |A w - b|^2``: A (m, B), b (m,), bounds (B,), start w0 (B,).

    Projected Newton (Bertsekas 1982): variables at a bound whose gradient pushes outwards are held
    there; the others take the exact least-squares step on their columns; an Armijo search along the
    projection arc keeps every iterate feasible and decreasing. With the right active set one step is
    exact, so this finishes in a few iterations and gives the unconstrained solution at once for
    infinite bounds. Ridge terms are expected as extra rows of A.
    """
    def f(w):
        r = A @ w - b
        return r @ r

    def proj(w):
        return jnp.clip(w, lo, hi)

    def body(state):
        w, _, k = state
        g = 2.0 * A.T @ (A @ w - b)
        pg = jnp.abs(w - proj(w - g))                            # zero exactly at a KKT point
        eps = jnp.minimum(1e-3, jnp.max(pg))
        held = ((w <= lo + eps) & (g > 0)) | ((w >= hi - eps) & (g < 0))
        free = ~held
        Af = jnp.where(free[None, :], A, 0.0)
        step_free = jnp.linalg.lstsq(Af, b - A @ w)[0]             # zero on held columns
        diag = jnp.maximum(jnp.sum(A * A, 0), 1e-30)
        d = jnp.where(free, step_free, -0.5 * g / diag)
        f0 = f(w)

        def ls_cond(s):
            alpha, w_new, ok = s
            return (~ok) & (alpha > 1e-6)

        def ls_body(s):
            alpha, _, _ = s
            alpha = alpha * 0.5
            w_new = proj(w + alpha * d)
            return alpha, w_new, f0 - f(w_new) >= 1e-4 * (g @ (w - w_new))

        w1 = proj(w + d)
        ok1 = f0 - f(w1) >= 1e-4 * (g @ (w - w1))
        _, w_new, ok = jax.lax.while_loop(ls_cond, ls_body, (jnp.ones((), w.dtype), w1, ok1))
        moved = ok & jnp.any(w_new != w)
        return jnp.where(moved, w_new, w), ~moved, k + 1

    def cond(state):
        _, stop, k = state
        return (~stop) & (k < max_iter)

    w, _, _ = jax.lax.while_loop(cond, body, (proj(w0), jnp.zeros((), bool), 0))
    return w


# ----------------------------------------------------------------------------------------------- fit

def _fit(target, neutral, deltas, idx, c, lo, hi, reg, R0, t0, max_steps, tol, qp_iter: int):
    dtype = target.dtype
    v = neutral[idx]                                   # (L, 3) neutral landmarks
    D = deltas[:, idx, :]                              # (B, L, 3)
    nb = D.shape[0]
    sc = jnp.sqrt(c)[:, None]
    # Rows of the weighted design matrix, with the ridge as B extra rows.
    A = jnp.concatenate([(sc[None] * D).reshape(nb, -1).T, jnp.sqrt(reg) * jnp.eye(nb, dtype=dtype)])
    csum = jnp.sum(c)

    def model(w):
        return v + jnp.einsum("b,blc->lc", w, D)

    def rms(w, R, t):
        r = model(w) @ R.T + t - target
        return jnp.sqrt(jnp.sum(c * jnp.sum(r * r, -1)) / csum)

    def w_step(w, R, t):
        q = (target - t) @ R                           # R^T (p_i - t), row-wise
        rhs = jnp.concatenate([(sc * (q - v)).reshape(-1), jnp.zeros((nb,), dtype)])
        return _box_lstsq(A, rhs, lo, hi, w, qp_iter)

    def body(state):
        w, R, t, e_prev, _, k = state
        w = w_step(w, R, t)
        _, R, t = rigid._procrustes(model(w), target, c, False)
        e = rms(w, R, t)
        return w, R, t, e, e_prev, k + 1

    def cond(state):
        *_, e, e_prev, k = state
        return (k < max_steps) & (jnp.abs(e_prev - e) >= tol)

    w0 = jnp.clip(jnp.zeros((nb,), dtype), lo, hi)
    inf = jnp.asarray(jnp.inf, dtype)
    w, R, t, e, _, k = jax.lax.while_loop(cond, body, (w0, R0, t0, inf, -inf, 0))
    mesh = (neutral + jnp.einsum("b,bvc->vc", w, deltas)) @ R.T + t
    return FitResult(w, R, t, mesh, e, k)


_fit_jit = jax.jit(_fit, static_argnames=("qp_iter",))


def _bounds(bounds, nb, dtype):
    if bounds is None:
        return jnp.full((nb,), -jnp.inf, dtype), jnp.full((nb,), jnp.inf, dtype)
    try:
        lo, hi = bounds
    except (TypeError, ValueError):
        raise ValueError(f"bounds must be None or a pair (lo, hi) of scalars or ({nb},) arrays, "
                         f"got {bounds!r}") from None
    lo = jnp.broadcast_to(jnp.asarray(lo, dtype), (nb,)) if jnp.ndim(lo) in (0, 1) else None
    hi = jnp.broadcast_to(jnp.asarray(hi, dtype), (nb,)) if jnp.ndim(hi) in (0, 1) else None
    if lo is None or hi is None:
        raise ValueError(f"bounds must be scalars or ({nb},) arrays")
    if not isinstance(lo, jax.core.Tracer) and not isinstance(hi, jax.core.Tracer):
        if bool(jnp.any(jnp.isnan(lo) | jnp.isnan(hi))) or not bool(jnp.all(lo <= hi)):
            raise ValueError(f"bounds need lo <= hi everywhere, got lo={lo} hi={hi}")
    return lo, hi


def fit_to_landmarks(target: Float[Array, "L 3"], neutral: Float[Array, "V 3"], deltas: Float[Array, "B V 3"],
                     landmark_index: Int[Array, "L"], *, weights: Float[Array, "L"] | None = None,
                     bounds=(0.0, 1.0), reg: float = 0.0,
                     init: tuple[Float[Array, "3 3"], Float[Array, "3"]] | None = None,
                     max_steps: int = 50, tol: float = 1e-6) -> FitResult:
    """Blendweights and rigid transform that best explain 3-D landmarks (spec 01, Eq. 2.1).

    Minimises ``sum_i c_i |target_i - (R X(w)[landmark_index[i]] + t)|^2 + reg |w|^2`` over w (B,) in the
    box ``bounds`` and (R, t) rigid (no scale, as the thesis says), where ``X(w) = neutral + deltas . w``.

    target: (L, 3) landmark positions (mm); neutral: (V, 3); deltas: (B, V, 3) basis displacements;
    landmark_index: (L,) int vertex of each landmark; weights: (L,) >= 0 per-landmark c_i (default ones);
    bounds: ``(lo, hi)`` scalars or (B,) arrays (may hold +-inf), or None for unbounded weights;
    reg: Tikhonov weight on |w|^2 (spec default 1e-2 * L for real data; 0 for exact recovery).
    init: (R, t); default weighted Kabsch from the neutral's landmarks to the targets (with w = 0).
    Alternates an exact bounded ridge solve for w and Kabsch for (R, t) (see the module docstring) for
    at most ``max_steps`` rounds, stopping once the weighted RMS residual changes by less than ``tol``
    mm between rounds (spec 01: 10 rounds, 1e-4 mm; the defaults here are tighter because each round
    is cheap and coupled rigid/expression motion converges linearly).

    Returns a :class:`FitResult`. Shapes are static, so the fit jit-compiles once per (L, V, B).
    """
    neutral, deltas = _check_model(neutral, deltas)
    target = jnp.asarray(target)
    nb, nv = deltas.shape[0], neutral.shape[0]
    if target.ndim != 2 or target.shape[1] != 3:
        raise ValueError(f"target must be (L, 3) landmark positions, got shape {target.shape}")
    nl = target.shape[0]
    idx = jnp.asarray(landmark_index)
    if idx.shape != (nl,) or not jnp.issubdtype(idx.dtype, jnp.integer):
        raise ValueError(f"landmark_index must be an ({nl},) integer array (one vertex per target landmark), "
                         f"got shape {idx.shape} dtype {idx.dtype}")
    if not isinstance(idx, jax.core.Tracer):
        ii = np.asarray(idx)
        if nl and (ii.min() < 0 or ii.max() >= nv):
            raise ValueError(f"landmark_index must lie in [0, {nv}), found range [{ii.min()}, {ii.max()}]")
    dtype = jnp.result_type(target.dtype, neutral.dtype, deltas.dtype, jnp.float32)
    target, neutral, deltas = target.astype(dtype), neutral.astype(dtype), deltas.astype(dtype)
    _check_finite(neutral=neutral, deltas=deltas)
    # Validates target (finite), weights and the landmark geometry (>= 3 non-collinear points).
    _, target, c = rigid.check_correspondences(neutral[idx], target, weights)
    lo, hi = _bounds(bounds, nb, dtype)
    if not isinstance(reg, jax.core.Tracer) and not (np.isfinite(reg) and float(reg) >= 0):
        raise ValueError(f"reg must be a finite number >= 0, got {reg!r}")
    if not isinstance(max_steps, numbers.Integral) or isinstance(max_steps, bool) or max_steps < 1:
        raise ValueError(f"max_steps must be a positive int, got {max_steps!r}")
    if not isinstance(tol, jax.core.Tracer) and not (float(tol) >= 0):
        raise ValueError(f"tol must be >= 0, got {tol!r}")
    if init is None:
        _, R0, t0 = rigid._procrustes(neutral[idx], target, c, False)
    else:
        try:
            R0, t0 = init
        except (TypeError, ValueError):
            raise ValueError("init must be a pair (R (3, 3), t (3,))") from None
        R0, t0 = rigid._check_rigid(R0, t0)
        R0, t0 = R0.astype(dtype), t0.astype(dtype)
    return _fit_jit(target, neutral, deltas, idx, c, lo, hi, jnp.asarray(reg, dtype), R0, t0,
                    max_steps, jnp.asarray(tol, dtype), qp_iter=4 * nb + 10)
