"""Linear blendshape model and its rigid + blendweight fit to 3-D landmarks (thesis Sec. 2.2.2, Eq. 2.1).

The model is ``X(w) = neutral + sum_j w_j deltas_j`` in template topology. :func:`fit_to_landmarks`
solves Eq. 2.1, ``min_{w,R,t} sum_i c_i |p_i - (R X(w)[l(i)] + t)|^2 + reg |w|^2`` with optional box
bounds on ``w``, starting from an alternation (our choice; the thesis names no solver):

1. fix (R, t): the residual is linear in w. Because R preserves lengths, the landmark term equals
   ``|R^T (p_i - t) - X(w)[l(i)]|^2``, a bounded ridge least-squares problem in w alone;
2. fix w: closed-form weighted Kabsch from the model landmarks to the targets.

Plain alternation converges only linearly (rigid motion and expression deltas such as the jaw are
strongly coupled: 10 rounds leave weight errors of ~0.5 on SynthFaceDB). So each round first tries a
Gauss-Newton step on the joint problem -- the same bounded solve over w plus a linearised rigid update
(omega, tau), then Kabsch for (R, t) given the new w -- and keeps it if it lowers the energy; otherwise it
takes the alternation step, which cannot raise it. Rounds are therefore monotone, converge
quadratically near the solution (noise-free targets: exact in ~5 rounds), and commute with a rigid
motion of the targets, so the fit is equivariant.

The bounded solve (:func:`_box_lstsq`) is bounded-variable least squares, an active-set method like
scipy's ``lsq_linear``: B is small, so it is cheap, exact, and lands on the bounds
exactly. Projected gradient or ADMM (jaxopt's ProjectedGradient, BoxOSQP) converge only linearly on
ill-conditioned landmark Jacobians, and normal equations square the condition number, which float32
cannot afford; every step here is an SVD least-squares solve on the free columns instead.
"""

from __future__ import annotations

import numbers
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float, Int

from facejax import checks
from facejax.geometry import rigid

__all__ = ["evaluate", "fit_to_landmarks", "FitResult", "check_model", "weight_bounds"]


class FitResult(NamedTuple):
    """Result of :func:`fit_to_landmarks`: blendweights ``w`` (B,), rotation ``R`` (3, 3), translation
    ``t`` (3,), the fitted mesh ``mesh = R X(w) + t`` (V, 3) in the target's frame, the weighted RMS
    landmark residual ``residual_mm`` () (mm, ridge term excluded) and the number of rounds ``steps`` ()."""
    w: Array
    R: Array
    t: Array
    mesh: Array
    residual_mm: Array
    steps: Array


def check_model(neutral, deltas):
    """A blendshape model as arrays: neutral (V, 3), deltas (B, V, 3), B >= 1; ValueError otherwise."""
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


def evaluate(neutral: Float[Array, "V 3"], deltas: Float[Array, "B V 3"], w: Float[Array, "B"]
             ) -> Float[Array, "V 3"]:
    """Linear blendshape model ``neutral + sum_j w_j deltas_j``: neutral (V, 3), deltas (B, V, 3),
    w (B,) -> (V, 3). vmap over w for many frames."""
    neutral, deltas = check_model(neutral, deltas)
    w = jnp.asarray(w)
    if w.shape != deltas.shape[:1]:
        raise ValueError(f"w must have shape ({deltas.shape[0]},) to match deltas, got {w.shape}")
    return neutral + jnp.einsum("b,bvc->vc", w, deltas)


# ------------------------------------------------------------------------------------- bounded ridge LS

def _box_lstsq(A, b, lo, hi, x0, max_iter: int):
    """``argmin_{lo <= x <= hi} |A x - b|^2``: A (m, n), b (m,), bounds (n,) (may be +-inf), start x0 (n,).

    Bounded-variable least squares (Stark & Parker 1995, the method behind scipy's ``lsq_linear(method=
    "bvls")``), written with masks so shapes stay static. Start with every variable free; each round
    takes the exact least-squares step on the free columns; if that leaves the box, walk to the first
    bound on the way and fix the variables that reach one; once a step is feasible, free the fixed
    variable whose gradient most strongly points into the box, or stop when none does (KKT point).
    Exact in a finite number of rounds (one for an interior or unbounded solution). Ridge terms go in
    as extra rows of A.
    """
    eps = jnp.finfo(A.dtype).eps
    col = jnp.sqrt(jnp.sum(A * A, 0))
    norm_a = jnp.sqrt(jnp.sum(col * col))
    col = jnp.maximum(col, jnp.finfo(A.dtype).tiny)
    can_move = lo < hi

    def body(state):
        x, free, _, k = state
        r = b - A @ x
        d = jnp.linalg.lstsq(jnp.where(free[None, :], A, 0.0), r)[0]
        d = jnp.where(free, d, 0.0)                               # min-norm: zero on fixed columns
        z = x + d
        feasible = jnp.all((z >= lo) & (z <= hi))
        # Infeasible step: largest alpha keeping x + alpha d in the box; fix who lands on a bound.
        ratio = jnp.where(z > hi, (hi - x) / jnp.where(d == 0, 1.0, d),
                          jnp.where(z < lo, (lo - x) / jnp.where(d == 0, 1.0, d), jnp.inf))
        first = jnp.argmin(ratio)
        alpha = jnp.clip(ratio[first], 0.0, 1.0)
        x_walk = jnp.clip(x + alpha * d, lo, hi)
        x_walk = x_walk.at[first].set(jnp.where(d[first] > 0, hi[first], lo[first]))
        at_bound = (x_walk <= lo) | (x_walk >= hi)
        free_walk = free & ~at_bound & (jnp.arange(x.shape[0]) != first)
        # Feasible step: KKT test on the fixed variables, per unit column norm so that barely
        # identifiable weights (tiny columns) are judged fairly; the threshold is the rounding level.
        x_ok = jnp.clip(z, lo, hi)
        g = A.T @ (A @ x_ok - b) / col
        tol = 100.0 * eps * (norm_a * jnp.sqrt(jnp.sum(x_ok * x_ok)) + jnp.sqrt(jnp.sum(b * b)))
        pull = jnp.where(x_ok <= lo, -g, jnp.where(x_ok >= hi, g, 0.0))   # > 0: wants to move inwards
        pull = jnp.where(free | ~can_move, -jnp.inf, pull)
        j = jnp.argmax(pull)
        release = pull[j] > tol
        free_ok = free.at[j].set(free[j] | release)
        x = jnp.where(feasible, x_ok, x_walk)
        free = jnp.where(feasible, free_ok, free_walk)
        return x, free, feasible & ~release, k + 1

    def cond(state):
        _, _, done, k = state
        return (~done) & (k < max_iter)

    state = (jnp.clip(x0, lo, hi), can_move, jnp.zeros((), bool), 0)
    return jax.lax.while_loop(cond, body, state)[0]


# ----------------------------------------------------------------------------------------------- fit

def _cross_matrix(a):
    """[a]x for rows a (..., 3): [a]x b = a x b."""
    z = jnp.zeros_like(a[..., 0])
    return jnp.stack([jnp.stack([z, -a[..., 2], a[..., 1]], -1),
                      jnp.stack([a[..., 2], z, -a[..., 0]], -1),
                      jnp.stack([-a[..., 1], a[..., 0], z], -1)], -2)


def _fit(target, neutral, deltas, idx, c, lo, hi, reg, R0, t0, max_steps, tol, qp_iter: int):
    dtype = target.dtype
    v = neutral[idx]                                   # (L, 3) neutral landmarks
    D = deltas[:, idx, :]                              # (B, L, 3)
    nb, nl = D.shape[0], D.shape[1]
    sc = jnp.sqrt(c)[:, None, None]
    csum = jnp.sum(c)
    ridge = jnp.sqrt(reg) * jnp.eye(nb, dtype=dtype)
    inf6 = jnp.full((6,), jnp.inf, dtype)
    lo_j, hi_j = jnp.concatenate([lo, -inf6]), jnp.concatenate([hi, inf6])

    def model(w):
        return v + jnp.einsum("b,blc->lc", w, D)

    def energy(w, R, t):
        r = model(w) @ R.T + t - target
        return jnp.sum(c * jnp.sum(r * r, -1)) + reg * (w @ w)

    def rms(w, R, t):
        r = model(w) @ R.T + t - target
        return jnp.sqrt(jnp.sum(c * jnp.sum(r * r, -1)) / csum)

    def finish(w):
        R, t = rigid.kabsch(model(w), target, c)
        return w, R, t, energy(w, R, t)

    def solve(J, rhs, lo_, hi_, x0, lam):
        # Rows: landmarks (3L) weighted by sqrt(c), the ridge on the B weight columns, and
        # Levenberg-Marquardt damping lam |S (x - x0)|^2 with S the column norms (Marquardt scaling).
        n = J.shape[-1]
        A = jnp.concatenate([(sc * J).reshape(3 * nl, -1), jnp.pad(ridge, ((0, 0), (0, n - nb)))])
        s = jnp.sqrt(lam) * jnp.sqrt(jnp.sum(A * A, 0))
        A = jnp.concatenate([A, jnp.diag(s)])
        b = jnp.concatenate([(sc[..., 0] * rhs).reshape(-1), jnp.zeros((nb,), dtype), s * x0])
        return _box_lstsq(A, b, lo_, hi_, x0, qp_iter)

    def alternate(w, R, t):
        # Alternation block step: exact bounded ridge LS in w with (R, t) fixed (lengths are kept by R^T).
        q = (target - t) @ R
        return finish(solve(D.transpose(1, 2, 0), q - v, lo, hi, w, jnp.zeros((), dtype)))

    def body(state):
        w, R, t, e, lam, _, rms_now, _, k = state
        # Joint Gauss-Newton step: a small rotation omega about the fitted points' centroid and a shift
        # tau enter linearly; solve the bounded LS in (w, omega, tau), keep w, re-solve (R, t) exactly.
        # Damping lam grows on rejection, so near-unidentifiable weight directions cannot take the
        # step far outside the linearisation's validity twice in a row.
        y = model(w) @ R.T + t
        a = y - c @ y / csum
        J = jnp.concatenate([jnp.einsum("ij,blj->lib", R, D), -_cross_matrix(a),
                             jnp.broadcast_to(jnp.eye(3, dtype=dtype), (nl, 3, 3))], -1)
        x0 = jnp.concatenate([w, jnp.zeros((6,), dtype)])
        cand = finish(solve(J, target - v @ R.T - t, lo_j, hi_j, x0, lam)[:nb])
        ok = cand[3] <= e
        w, R, t, e = jax.lax.cond(ok, lambda: cand, lambda: alternate(w, R, t))
        lam = jnp.where(ok, 0.1 * lam, jnp.maximum(10.0 * lam, 1e-6))
        return w, R, t, e, lam, rms_now, rms(w, R, t), ok, k + 1

    def cond(state):
        *_, rms_prev, rms_now, ok, k = state
        # A rejected Gauss-Newton round says nothing about convergence, so only accepted ones stop.
        return (k < max_steps) & ((jnp.abs(rms_prev - rms_now) >= tol) | ~ok)

    w0 = jnp.clip(jnp.zeros((nb,), dtype), lo, hi)
    inf = jnp.asarray(jnp.inf, dtype)
    zero = jnp.zeros((), dtype)
    state = (w0, R0, t0, energy(w0, R0, t0), zero, -inf, inf, jnp.ones((), bool), 0)
    w, R, t, _, _, _, e, _, k = jax.lax.while_loop(cond, body, state)
    mesh = (neutral + jnp.einsum("b,bvc->vc", w, deltas)) @ R.T + t
    return FitResult(w, R, t, mesh, e, k)


_fit_jit = jax.jit(_fit, static_argnames=("qp_iter",))


def weight_bounds(bounds, nb: int, dtype):
    """(lo, hi), each (nb,), from ``bounds``: None (unbounded) or a pair of scalars or (nb,) arrays with lo <= hi."""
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
    if checks.is_concrete(lo, hi):
        if bool(jnp.any(jnp.isnan(lo) | jnp.isnan(hi))) or not bool(jnp.all(lo <= hi)):
            raise ValueError(f"bounds need lo <= hi everywhere, got lo={lo} hi={hi}")
    return lo, hi


def fit_to_landmarks(target: Float[Array, "L 3"], neutral: Float[Array, "V 3"], deltas: Float[Array, "B V 3"],
                     landmark_index: Int[Array, "L"], *, weights: Float[Array, "L"] | None = None,
                     bounds=(0.0, 1.0), reg: float = 0.0,
                     init: tuple[Float[Array, "3 3"], Float[Array, "3"]] | None = None,
                     max_steps: int = 50, tol: float = 1e-6) -> FitResult:
    """Blendweights and rigid transform that best explain 3-D landmarks (thesis Eq. 2.1).

    Minimises ``sum_i c_i |target_i - (R X(w)[landmark_index[i]] + t)|^2 + reg |w|^2`` over w (B,) in the
    box ``bounds`` and (R, t) rigid (no scale, as the thesis says), where ``X(w) = neutral + deltas . w``.

    target: (L, 3) landmark positions (mm); neutral: (V, 3); deltas: (B, V, 3) basis displacements;
    landmark_index: (L,) int vertex of each landmark; weights: (L,) >= 0 per-landmark c_i (default ones);
    bounds: ``(lo, hi)`` scalars or (B,) arrays (may hold +-inf), or None for unbounded weights;
    reg: Tikhonov weight on |w|^2 (suggested 1e-2 * L for real data; 0 for exact recovery).
    init: (R, t); default weighted Kabsch from the neutral's landmarks to the targets (with w = 0).
    Runs at most ``max_steps`` rounds (Gauss-Newton or alternation, see the module docstring),
    stopping once the weighted RMS residual changes by less than ``tol`` mm between rounds (a common
    setting: 10 rounds, 1e-4 mm; the defaults are tighter because rounds are cheap and, near the solution,
    quadratically convergent, so tightening costs one or two rounds).

    Returns a :class:`FitResult`. Shapes are static, so the fit jit-compiles once per (L, V, B).
    """
    neutral, deltas = check_model(neutral, deltas)
    target = jnp.asarray(target)
    nb, nv = deltas.shape[0], neutral.shape[0]
    if target.ndim != 2 or target.shape[1] != 3:
        raise ValueError(f"target must be (L, 3) landmark positions, got shape {target.shape}")
    nl = target.shape[0]
    idx = jnp.asarray(landmark_index)
    if idx.shape != (nl,) or not jnp.issubdtype(idx.dtype, jnp.integer):
        raise ValueError(f"landmark_index must be an ({nl},) integer array (one vertex per target landmark), "
                         f"got shape {idx.shape} dtype {idx.dtype}")
    if checks.is_concrete(idx):
        ii = np.asarray(idx)
        if nl and (ii.min() < 0 or ii.max() >= nv):
            raise ValueError(f"landmark_index must lie in [0, {nv}), found range [{ii.min()}, {ii.max()}]")
    dtype = jnp.result_type(target.dtype, neutral.dtype, deltas.dtype, jnp.float32)
    target, neutral, deltas = target.astype(dtype), neutral.astype(dtype), deltas.astype(dtype)
    for name, a in (("target", target), ("neutral", neutral), ("deltas", deltas)):
        checks.finite(a, name)
    # Weights and the landmark geometry (>= 3 non-collinear points on both sides).
    _, target, c = rigid.check_correspondences(neutral[idx], target, weights,
                                               names=("neutral landmarks", "target"))
    lo, hi = weight_bounds(bounds, nb, dtype)
    if checks.is_concrete(reg) and not (np.isfinite(reg) and float(reg) >= 0):
        raise ValueError(f"reg must be a finite number >= 0, got {reg!r}")
    if not isinstance(max_steps, numbers.Integral) or isinstance(max_steps, bool) or max_steps < 1:
        raise ValueError(f"max_steps must be a positive int, got {max_steps!r}")
    if checks.is_concrete(tol) and not (float(tol) >= 0):
        raise ValueError(f"tol must be >= 0, got {tol!r}")
    if init is None:
        R0, t0 = rigid.kabsch(neutral[idx], target, c)
    else:
        try:
            R0, t0 = init
        except (TypeError, ValueError):
            raise ValueError("init must be a pair (R (3, 3), t (3,))") from None
        R0, t0 = rigid.check_rigid(R0, t0)
        R0, t0 = R0.astype(dtype), t0.astype(dtype)
    return _fit_jit(target, neutral, deltas, idx, c, lo, hi, jnp.asarray(reg, dtype), R0, t0,
                    max_steps, jnp.asarray(tol, dtype), qp_iter=4 * nb + 30)
