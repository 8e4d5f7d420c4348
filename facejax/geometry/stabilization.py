"""Rigid stabilisation of a subject's expressions into a canonical head frame (thesis Sec. 2.2.2, after the idea
of Beeler & Bradley 2014).

Every expression (or performance frame) of one subject is registered in template topology, but the head
moved between captures. Stabilisation finds, per expression ``e``, the rigid transform
``x -> R_e x + t_e`` that puts its skull back where the reference's (usually the neutral's) skull is, so
what is left are the expression's own deformations. No skin point moves perfectly rigidly, which is why
the thesis (citing Beeler & Bradley 2014) stabilises through anatomy rather than through plain
alignment. The thesis gives no details; what is done here, and why:

1. **Weights toward stable skin** (a face model's ``stable_weights``, e.g.
   :func:`facejax.data.synthfaces.layout.stable_weights`). Skin over bone that no expression muscle
   moves: the temples and the side of the cranium above the ear line get full weight; the upper
   forehead (it slides over the skull with the frontalis, Beeler & Bradley's central observation),
   the nose bridge and the upper cheekbones get small weights; mouth, jaw, eyelids and brows get zero.
   The defaults were measured on SynthFaceDB (24 expressions, 4 identities): brows_up slides the
   forehead by up to 12 mm and eyes_wide by 1-2 mm, sneer / brows move the nose bridge by ~1 mm and a
   smile lifts the cheekbones by 1-5 mm, while the side of the cranium (|fx| >= 90 mm, fy >= 40 mm)
   moves less than 0.02 mm. Any other layout passes its own ``weights``.
2. **Robust weighted fit** per expression: ``min sum_i w_i rho(|R x_i + t - y_i|)`` with a
   Geman-McClure (default) or Huber ``rho`` of scale ``scale`` mm, solved by Gauss-Newton with
   iteratively reweighted least squares (IRLS) on the small-angle update ``R <- exp([omega]x) R``,
   started from weighted Kabsch (:func:`facejax.geometry.rigid.kabsch`) and, for Geman-McClure,
   refined with Huber first so the non-convex loss starts inside the inliers' basin (the same
   schedule as :func:`facejax.geometry.rigid.robust_rigid`, which solves the positional part alone
   with Levenberg-Marquardt; a fixed number of 6x6 IRLS steps is used here instead: vmapped over 24
   expressions of 5k vertices on 2 CPU cores it compiles in ~2 s instead of ~9 s and runs in 0.4 s
   instead of 1.5 s, and it also carries the skull term below). For both losses ``rho(sqrt(u))`` is
   concave in ``u``, so IRLS is a majorise-minimise scheme (each exactly solved reweighted problem
   lowers the robust objective); each reweighted problem is solved here by one Gauss-Newton step, exact
   in the translation and to second order in the rotation update. ~20 steps per stage reach float32
   precision on SynthFaceDB (1e-6 degrees).
3. **Consensus over expressions** (``consensus`` passes): stabilisation is per subject, so all of its
   expressions are at hand. After a pass, a vertex's stability is its largest residual over all
   expressions, ``m_i = max_e |R_e x_ei + t_e - y_i|``, and its weight is multiplied by the
   Geman-McClure weight ``(1 + (m_i / scale)^2)^-2`` before refitting. Skin that any expression moves
   (the forehead under brows_up) then stops biasing the others (eyes_wide moves the same skin by only
   1-2 mm, too little for the per-expression robust loss to reject): on SynthFaceDB this cuts the
   worst rotation error about threefold (0.06 -> 0.017 degrees). Using the max means a vertex that is
   an outlier in any one expression is down-weighted everywhere; with 5% random outlier vertices per
   expression the remaining vertices still suffice (measured), but drop failed registrations first.
4. **Skull term** (when ``skull`` is known, in the reference frame, in correspondence with the skin):
   Beeler & Bradley fit a skull and require the skin-to-skull distance to stay consistent with the
   tissue thickness, which lets skin slide over the bone. Here each vertex adds
   ``skull_weight * w_i * tau_i * rho(n_i . (R x_i + t - s_i) - h_i)``: the distance of the moved skin
   from the skull's tangent plane at ``s_i`` (normal ``n_i`` = unit skull-to-skin direction in the
   reference) must equal the thickness ``h_i`` (default: the reference's ``|y_i - s_i|``).
   This is the first-order approximation of the distance to the skull surface, cheap and with no
   nearest-point search: sliding by ``d`` along a bone of curvature radius ``r`` costs only
   ``d^2 / (2 r)`` (0.5 mm for 10 mm on a 100 mm cranium), whereas the point distance
   ``|R x + t - s_i| - h_i`` charges ``sqrt(d^2 + h^2) - h`` (6 mm for the same slide over 5 mm of
   tissue) and so treats sliding as motion (measured: slightly worse than the plane on SynthFaceDB).
   ``tau_i`` restricts the term to thin tissue (full weight below ``thin_tissue[0]`` mm, none above
   ``thin_tissue[1]``), where the constant-thickness assumption holds. The positional term keeps full
   weight (rather than a weak 1e-2 positional term): with mainly the tissue-depth term,
   SynthFaceDB's brows_up (which changes the forehead's tissue depth by up to 4 mm while sliding it
   12 mm) biased the rotation by >1 degree. Measured on
   SynthFaceDB's 24 expressions, the default term changes the worst rotation error by < 10% either way
   (default or uniform weights), since those expressions do not keep the tissue depth; when weights
   trust a forehead that slides 1.5-4.5 mm over the bone at constant depth, ``skull_weight=10`` brings
   the worst rotation error from 2.9 to 0.02 degrees (the slide otherwise reads as a head nod).
   Larger ``skull_weight`` trusts the constant-depth assumption more (on SynthFaceDB's own expressions
   with uniform weights, 10 raises the worst error from 0.02-0.03 to 0.03-0.05 degrees).

Transforms map expression space to the canonical (reference) frame: ``stabilized = x @ R.T + t``; the
head pose of the expression is the inverse, ``(R.T, -R.T @ t)``. Units are millimetres.
"""

from __future__ import annotations

import numbers
from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from facejax import checks
from facejax.geometry import rigid


__all__ = ["Stabilization", "stabilize", "stabilize_sequence", "apply_transforms", "ROBUST"]

ROBUST = (None, "huber", "geman_mcclure")


class Stabilization(NamedTuple):
    """Result of :func:`stabilize` for E expressions of V vertices.

    ``R`` (E, 3, 3) and ``t`` (E, 3): expression -> canonical frame, ``stabilized = x @ R.T + t``;
    ``stabilized`` (E, V, 3) mm; ``residual_mm`` (E,): RMS distance to the reference over the vertices the
    fit relied on (weights ``inlier_weights``); ``inlier_weights`` (E, V): the final per-vertex weight of
    the positional term, caller's weight x consensus factor x robust weight (near 0: treated as moving).
    """
    R: Float[Array, "E 3 3"]
    t: Float[Array, "E 3"]
    stabilized: Float[Array, "E V 3"]
    residual_mm: Float[Array, "E"]
    inlier_weights: Float[Array, "E V"]


# --------------------------------------------------------------------------------------------- weights

def _smoothstep(e0, e1, x):
    """0 at e0, 1 at e1 (either order), C1 in between."""
    u = jnp.clip((x - e0) / (e1 - e0), 0.0, 1.0)
    return u * u * (3.0 - 2.0 * u)


# ---------------------------------------------------------------------------------------------- solver

def _hat(v):
    """Cross-product matrices (..., 3, 3) of vectors (..., 3): ``_hat(a) @ b = a x b``."""
    z = jnp.zeros_like(v[..., 0])
    return jnp.stack([jnp.stack([z, -v[..., 2], v[..., 1]], -1), jnp.stack([v[..., 2], z, -v[..., 0]], -1),
                      jnp.stack([-v[..., 1], v[..., 0], z], -1)], -2)


def _irls(loss, sq, c, huber_now=False):
    """IRLS weight rho'(d)/d of each squared residual; Geman-McClure fits warm up with Huber while
    ``huber_now`` (a traced bool, so one compiled loop body serves both stages)."""
    if loss is None:
        return jnp.ones_like(sq)
    if loss == "huber":
        return rigid.irls_weight(sq, "huber", c)
    return jnp.where(huber_now, rigid.irls_weight(sq, "huber", c), rigid.irls_weight(sq, "geman_mcclure", c))


def _gn_step(R, t, x, y, w, skull, loss, c, huber_now):
    """One reweighted Gauss-Newton step of the positional (+ skull) energy; returns the updated (R, t).

    Unknowns (omega, tau) move the current points p about their weighted centroid m,
    p' = exp([omega]x)(p - m) + m + tau, which decouples rotation from translation. A point's positional
    Jacobian is J = [-[q]x, I] with q = p - m, so the normal equations need only weighted moments of q."""
    p = x @ R.T + t
    m = w @ p / jnp.sum(w)
    q = p - m
    r = p - y
    wp = w * _irls(loss, jnp.sum(r * r, -1), c, huber_now)
    s0, s1 = jnp.sum(wp), wp @ q
    s2 = (q * wp[:, None]).T @ q
    eye = jnp.eye(3, dtype=x.dtype)
    H = jnp.block([[jnp.trace(s2) * eye - s2, _hat(s1)], [-_hat(s1), s0 * eye]])
    g = jnp.concatenate([wp @ jnp.cross(q, r), wp @ r])
    if skull is not None:
        s, n, h, ws, lam = skull
        rs = jnp.sum(n * (p - s), -1) - h                       # distance from the skull's tangent plane - h
        Js = jnp.concatenate([jnp.cross(q, n), n], -1)          # (V, 6) = d rs / d (omega, tau)
        wsk = lam * ws * _irls(loss, rs * rs, c, huber_now)
        H = H + (Js * wsk[:, None]).T @ Js
        g = g + (wsk * rs) @ Js
    # A whisper of damping keeps the 6x6 solve finite if a degenerate weighting makes H singular.
    delta = -jnp.linalg.solve(H + 1e-9 * jnp.trace(H) * jnp.eye(6, dtype=H.dtype), g)
    E = rigid.rotvec_to_matrix(delta[:3])
    return E @ R, E @ (t - m) + m + delta[3:]


def _fit_one(x, R, t, y, w, skull, c, steps, huber_steps, *, loss):
    """``steps`` reweighted Gauss-Newton steps for one expression x (V, 3) from (R, t), the first
    ``huber_steps`` of them with Huber weights (the warm-up of a Geman-McClure fit)."""
    body = lambda i, Rt: _gn_step(*Rt, x, y, w, skull, loss, c, i < huber_steps)
    return jax.lax.fori_loop(0, steps, body, (R, t))


@partial(jax.jit, static_argnames=("loss", "use_skull", "consensus", "iterations", "batch_size"))
def _stabilize(X, y, w, s, n, h, tau, c, lam, *, loss, use_skull, consensus, iterations, batch_size):
    E = X.shape[0]

    def batched(f, *args):
        if batch_size is None or batch_size >= E:
            return jax.vmap(f)(*args)
        return jax.lax.map(lambda a: f(*a), args, batch_size=batch_size)

    def apply_all(R, t):
        return jnp.einsum("evk,ejk->evj", X, R) + t[:, None, :]

    def gate(worst):
        """Consensus factor: Geman-McClure weight of a vertex's worst residual over all expressions."""
        g = w * rigid.irls_weight(worst * worst, "geman_mcclure", c)
        g = jnp.maximum(g, 1e-12 * jnp.max(w))     # if everything moved, weights stay relative, never all 0
        return jnp.where(w > 0, g, 0.0)

    def one_pass(k, carry):
        """Pass 0 fits from weighted Kabsch (GM: Huber warm-up first); later passes re-weight by consensus
        and refine from the previous pass. One traced body serves all passes (compiles once)."""
        R, t, _ = carry
        first = k == 0
        wv = jnp.where(first, w, gate(jnp.max(jnp.linalg.norm(apply_all(R, t) - y, axis=-1), axis=0)))
        skull = (s, n, h, wv * tau, lam) if use_skull else None
        huber = iterations if loss == "geman_mcclure" else 0
        steps = jnp.where(first, iterations + huber, iterations)
        fit = lambda x, R0, t0: _fit_one(x, R0, t0, y, wv, skull, c, steps, jnp.where(first, huber, 0), loss=loss)
        R, t = batched(fit, X, R, t)
        return R, t, wv

    R, t = batched(lambda x: rigid.kabsch(x, y, w), X)
    wv = w
    if loss is not None or use_skull:
        passes = 1 + (consensus if loss is not None else 0)
        R, t, wv = jax.lax.fori_loop(0, passes, one_pass, (R, t, w))
    Xs = apply_all(R, t)
    sq = jnp.sum((Xs - y) ** 2, -1)                                              # (E, V)
    we = wv * _irls(loss, sq, c)
    res = jnp.sqrt(jnp.sum(we * sq, -1) / jnp.maximum(jnp.sum(we, -1), jnp.finfo(X.dtype).tiny))
    return Stabilization(R, t, Xs, res, we)


# -------------------------------------------------------------------------------------------- checking

def _float(x):
    x = jnp.asarray(x)
    return x if jnp.issubdtype(x.dtype, jnp.floating) else x.astype(jnp.float32)


def _positive_number(name, value, *, allow_zero=False):
    ok = isinstance(value, numbers.Real) and not isinstance(value, bool) and np.isfinite(value) and (
        value >= 0 if allow_zero else value > 0)
    if not ok:
        raise ValueError(f"{name} must be a finite number {'>= 0' if allow_zero else '> 0'}, got {value!r}")
    return float(value)


def _prepare(frames, reference, weights, skull, thickness, robust, scale, skull_weight, thin_tissue,
             consensus, iterations, name):
    X, y = jnp.asarray(frames), jnp.asarray(reference)
    if X.ndim != 3 or X.shape[-1] != 3 or X.shape[0] < 1:
        raise ValueError(f"{name} must be an (E, V, 3) array with E >= 1, got shape {X.shape}")
    if y.shape != X.shape[1:]:
        raise ValueError(f"reference must be (V, 3) = {X.shape[1:]} to match the {name}, got shape {y.shape}")
    V = y.shape[0]
    if V < 3:
        raise ValueError(f"need at least 3 vertices, got {V}")
    dtype = jnp.result_type(_float(X).dtype, _float(y).dtype)
    X, y = X.astype(dtype), y.astype(dtype)
    checks.finite(X, name, what="frame")
    checks.finite(y, "reference")
    if robust not in ROBUST:
        raise ValueError(f"robust must be one of {ROBUST}, got {robust!r}")
    scale = _positive_number("scale", scale)
    skull_weight = _positive_number("skull_weight", skull_weight, allow_zero=True)
    for label, value in (("consensus", consensus), ("iterations", iterations)):
        if not isinstance(value, numbers.Integral) or isinstance(value, bool) or value < (label == "iterations"):
            raise ValueError(f"{label} must be an int >= {int(label == 'iterations')}, got {value!r}")

    # weights: shape, finite, non-negative, >= 3 positive, reference not collinear where weighted
    _, _, w = rigid.check_correspondences(y, y, weights, names=("reference", "reference"))

    if skull is None:
        if thickness is not None:
            raise ValueError("thickness needs a skull: pass skull (V, 3) too")
        zeros = jnp.zeros((V,), dtype)
        return X, y, w, y, y, zeros, zeros, scale, skull_weight, False
    s = jnp.asarray(skull)
    if s.shape != (V, 3):
        raise ValueError(f"skull must be (V, 3) = ({V}, 3) points in correspondence with the skin, got {s.shape}")
    s = s.astype(dtype)
    checks.finite(s, "skull")
    d = y - s
    depth = jnp.linalg.norm(d, axis=-1)
    if checks.is_concrete(depth, w):
        bad = np.flatnonzero((np.asarray(depth) <= 1e-6) & (np.asarray(w) > 0))
        if bad.size:
            raise ValueError(f"skull coincides with the reference skin at weighted vertex {bad[0]}; the tissue "
                             "direction is undefined there")
    n = d / jnp.where(depth > 0, depth, 1.0)[:, None]
    if thickness is None:
        h = depth
    else:
        h = jnp.asarray(thickness)
        if h.shape != (V,):
            raise ValueError(f"thickness must have shape ({V},), got {h.shape}")
        h = h.astype(dtype)
        checks.finite(h, "thickness")
        if checks.is_concrete(h) and bool(jnp.any(h < 0)):
            raise ValueError(f"thickness must be >= 0 mm, found min {float(jnp.min(h))}")
    if thin_tissue is None:
        tau = jnp.ones((V,), dtype)
    else:
        try:
            lo, hi = (float(v) for v in thin_tissue)
        except (TypeError, ValueError):
            raise ValueError(f"thin_tissue must be a pair (full_mm, none_mm) or None, got {thin_tissue!r}") from None
        if not (np.isfinite(lo) and np.isfinite(hi) and 0 <= lo < hi):
            raise ValueError(f"thin_tissue must satisfy 0 <= full_mm < none_mm, got {thin_tissue!r}")
        tau = _smoothstep(hi, lo, h)
    return X, y, w, s, n, h, tau, scale, skull_weight, True


# ---------------------------------------------------------------------------------------------- public

_COMMON = """
    reference: (V, 3) mm, the canonical frame (usually the neutral; stabilising it gives the identity).
    weights: (V,) >= 0 per-vertex weights, e.g. a face model's ``stable_weights``; None = uniform (all skin, which
    the robust loss and the consensus passes must then sort out). At least 3 non-collinear weighted points.
    skull: (V, 3) skull points in correspondence with the skin, in the reference frame (None: no skull
    term); thickness: (V,) target skin-to-skull distance in mm (default: the reference's, |y_i - s_i|).
    robust: "geman_mcclure" (redescending; far-moving skin gets no influence), "huber" (convex, but every
    moving vertex still pulls with a bounded force) or None (plain weighted least squares: Kabsch, or
    Gauss-Newton with a skull; no reweighting of any kind, consensus ignored). scale: robust scale c in mm
    (residuals beyond ~c count as expression motion). skull_weight: weight of the tissue-depth term
    relative to the positional one. thin_tissue: (full_mm, none_mm) thickness range over which the skull
    term fades out, or None for everywhere. consensus: number of cross-expression reweighting passes (see
    the module docstring). iterations: reweighted Gauss-Newton steps per stage (converges to float32
    precision in ~20 on SynthFaceDB).
"""


def stabilize(expressions: Float[Array, "E V 3"], reference: Float[Array, "V 3"], *,
              weights: Float[Array, "V"] | None = None, skull: Float[Array, "V 3"] | None = None,
              thickness: Float[Array, "V"] | None = None, robust: str | None = "geman_mcclure",
              scale: float = 1.0, skull_weight: float = 1.0, thin_tissue: tuple[float, float] | None = (7.0, 14.0),
              consensus: int = 1, iterations: int = 20) -> Stabilization:
    """Rigidly stabilise a subject's expressions into the reference's frame; see :class:`Stabilization`.

    expressions: (E, V, 3) mm, in correspondence with the reference (same template). All expressions
    are fitted at once (vmapped); for long performances use :func:`stabilize_sequence`. Other arguments:
    see the end of this docstring.
    """
    args = _prepare(expressions, reference, weights, skull, thickness, robust, scale, skull_weight, thin_tissue,
                    consensus, iterations, "expressions")
    return _run(args, robust, consensus, iterations, None)


def stabilize_sequence(frames: Float[Array, "T V 3"], reference: Float[Array, "V 3"], *, batch_size: int = 16,
                       weights: Float[Array, "V"] | None = None, skull: Float[Array, "V 3"] | None = None,
                       thickness: Float[Array, "V"] | None = None, robust: str | None = "geman_mcclure",
                       scale: float = 1.0, skull_weight: float = 1.0,
                       thin_tissue: tuple[float, float] | None = (7.0, 14.0), consensus: int = 1,
                       iterations: int = 20) -> Stabilization:
    """Stabilise a performance, frames (T, V, 3) mm, into the reference's frame; see :class:`Stabilization`.

    Same fit as :func:`stabilize`, but the frames are solved ``batch_size`` at a time (``lax.map`` over
    vmapped batches), which bounds the working memory for long sequences. Frames are independent except
    for the consensus passes, which look at the whole sequence. batch_size: int >= 1. Other arguments:
    see the end of this docstring.
    """
    if not isinstance(batch_size, numbers.Integral) or isinstance(batch_size, bool) or batch_size < 1:
        raise ValueError(f"batch_size must be an int >= 1, got {batch_size!r}")
    args = _prepare(frames, reference, weights, skull, thickness, robust, scale, skull_weight, thin_tissue,
                    consensus, iterations, "frames")
    return _run(args, robust, consensus, iterations, int(batch_size))


if stabilize.__doc__:             # None under python -OO
    stabilize.__doc__ += _COMMON
    stabilize_sequence.__doc__ += _COMMON


def _run(args, robust, consensus, iterations, batch_size):
    X, y, w, s, n, h, tau, scale, skull_weight, use_skull = args
    c, lam = jnp.asarray(scale, X.dtype), jnp.asarray(skull_weight, X.dtype)
    return _stabilize(X, y, w, s, n, h, tau, c, lam, loss=robust, use_skull=use_skull and skull_weight > 0,
                      consensus=int(consensus), iterations=int(iterations), batch_size=batch_size)


def apply_transforms(R: Float[Array, "E 3 3"], t: Float[Array, "E 3"], points: Float[Array, "E ... 3"]
                     ) -> Float[Array, "E ... 3"]:
    """Apply per-expression rigid transforms to per-expression geometry: ``points[e] @ R[e].T + t[e]``.

    R (E, 3, 3), t (E, 3) as returned in :class:`Stabilization`; points (E, ..., 3), e.g. another mesh
    resolution, eyeballs, teeth or landmarks of each expression (E, K, 3). Returns (E, ..., 3).
    """
    R, t, points = jnp.asarray(R), jnp.asarray(t), jnp.asarray(points)
    if R.ndim != 3 or R.shape[1:] != (3, 3) or t.shape != (R.shape[0], 3):
        raise ValueError(f"expected R (E, 3, 3) and t (E, 3), got {R.shape} and {t.shape}")
    if points.ndim < 2 or points.shape[0] != R.shape[0] or points.shape[-1] != 3:
        raise ValueError(f"points must be (E, ..., 3) with E = {R.shape[0]}, got shape {points.shape}")
    flat = points.reshape(points.shape[0], -1, 3)
    out = jnp.einsum("evk,ejk->evj", flat, R) + t[:, None, :]
    return out.reshape(points.shape)
