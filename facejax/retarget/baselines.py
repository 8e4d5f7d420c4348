"""Retargeting baselines of thesis Sec. 4.2.4: global blendshapes, deformation transfer, delta transfer.

All three move a source performance frame ``X_src (V_S, 3)`` onto a target character given ``N``
corresponding shapes per character, ``S (N, V_S, 3)`` and ``T (N, V_T, 3)`` with ``S[0]``, ``T[0]``
the neutrals, in millimetres, stabilised into one canonical frame (thesis Sec. 4.2.3). The output is the
target frame in that canonical frame: the source frame's leftover rigid head motion is removed, not
re-applied. Every function takes one frame ``(V, 3)`` or a sequence ``(T, V, 3)`` (frames are
independent, so sequences are vmapped through one jitted computation).

* :func:`global_blendshape_retarget` (Lewis et al. 2014): fit ``α`` (N-1,) shared by the whole face,
  ``min Σ_v |X_src(v) - R(S_0(v) + Σ_i α_i (S_i(v) - S_0(v)))|² + λ_Reg |α|²`` (λ_Reg = 35, sums over
  vertices as in Eq. 4.7) alternating a closed-form α-step and a Kabsch R-step as in our patch fit, then output
  ``T_0 + Σ_i α_i (T_i - T_0)``. Needs shape correspondence only (any V_S, V_T).
* :func:`deformation_transfer` (Sumner & Popović 2004): per-triangle deformation gradients
  of the source frame relative to the source neutral, built with the fourth-vertex construction, are
  imposed on the target neutral by a sparse linear least-squares solve over target vertices plus one
  free fourth vertex per triangle. The normal matrix depends only on the target neutral, so it is
  factorised once (:func:`prepare_deformation_transfer`) and every frame is one multi-column solve.
  Needs shared topology.
* :func:`delta_transfer`: ``T_0 + (R⁻¹(X_src) - S_0)``. Needs vertex correspondence.

Rigid motion. The global fit solves its rigid transform ``R`` jointly (it is part of its energy). The
other two remove the frame's rigid motion first with one weighted Kabsch fit of ``S_0`` onto the frame
(``rigid_weights``, e.g. a face model's ``stable_weights`` such as
:func:`facejax.data.synthfaces.layout.stable_weights`: skin that expressions barely move; default every vertex with weight 1). With ``rigid=True`` all three are therefore exactly
invariant to a rigid motion of the input frame; ``rigid=False`` takes the frame as already canonical.
Measured on SynthFaceDB (5k, frames without head motion): an all-vertex fit of jaw_open rotates the
frame by 2.5 degrees (up to 9.4 mm of spurious motion); brows_up slides the forehead, so even the
default ``stable_weights`` (forehead weight 0.1) rotate brows_up by 0.87 degrees (3.1 mm); temples
only, ``stable_weights(uv, forehead=0, nose_bridge=0, cheekbones=0)``, stay below 0.012 degrees
(0.04 mm) on jaw_open, brows_up and combinations.
"""

from __future__ import annotations

import numbers
from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import scipy.linalg
import scipy.sparse as sp
from jax.experimental import sparse as jsparse
from jaxtyping import Array, Float, Int

from facejax import checks
from facejax.geometry import mesh as _mesh
from facejax.geometry import rigid as _rigid
from facejax.geometry import sparse as _sparse

__all__ = ["GlobalBlendshapes", "GlobalFit", "build_global_blendshapes", "global_blendshape_fit",
           "global_blendshape_retarget", "DeformationTransfer", "prepare_deformation_transfer",
           "apply_deformation_transfer", "deformation_transfer", "delta_transfer"]


# ---------------------------------------------------------------------------------------- validation

def _dtype(*dtypes):
    """The common floating dtype, float32 at least, as JAX will hold it (float64 only under x64)."""
    return jax.dtypes.canonicalize_dtype(np.result_type(*dtypes, np.float32))


def _float_array(x, name: str):
    x = x if isinstance(x, jax.Array) else np.asarray(x)
    if not (np.issubdtype(x.dtype, np.floating) or np.issubdtype(x.dtype, np.integer)):
        raise ValueError(f"{name} must be a real array, got dtype {x.dtype}")
    return x if np.issubdtype(x.dtype, np.floating) else x.astype(np.float32)


def _check_shapes(S, name: str):
    """(N, V, 3) shapes, N >= 2 (a neutral and at least one expression), finite."""
    S = _float_array(S, name)
    if S.ndim != 3 or S.shape[2] != 3:
        raise ValueError(f"{name} must be (N, V, 3) shapes (neutral first), got shape {S.shape}")
    if S.shape[0] < 2:
        raise ValueError(f"{name} must hold the neutral and at least one expression (N >= 2), got N = {S.shape[0]}")
    if S.shape[1] < 3:
        raise ValueError(f"{name} must have at least 3 vertices, got {S.shape[1]}")
    checks.finite(S, name, what="shape")
    return S


def _check_points(x, name: str, n_verts: int | None = None):
    x = checks.points(x, name)
    if n_verts is not None and x.shape[0] != n_verts:
        raise ValueError(f"{name} has {x.shape[0]} vertices, expected {n_verts} (vertex correspondence)")
    return x


def _check_frames(X, n_verts: int, name: str = "X_src"):
    """One frame (V, 3) or a sequence (T, V, 3): returns ((T, V, 3), was_single)."""
    X = _float_array(X, name)
    single = X.ndim == 2
    Xb = X[None] if single else X
    if Xb.ndim != 3 or Xb.shape[2] != 3:
        raise ValueError(f"{name} must be one frame (V, 3) or a sequence (T, V, 3), got shape {X.shape}")
    if Xb.shape[1] != n_verts:
        raise ValueError(f"{name} has {Xb.shape[1]} vertices but the source has {n_verts}")
    if Xb.shape[0] == 0:
        raise ValueError(f"{name} is an empty sequence (T = 0)")
    checks.finite(Xb, name, what="frame")
    return Xb, single


def _check_rigid_weights(weights, neutral):
    """(V,) non-negative weights with >= 3 non-collinear positive-weight vertices on ``neutral``; None
    means every vertex with weight 1."""
    if weights is None:
        return jnp.ones(neutral.shape[0], _dtype(neutral.dtype))
    try:   # shape, finiteness, sign, count, and collinearity of the weighted neutral vertices
        _, _, w = _rigid.check_correspondences(neutral, neutral, weights,
                                               names=("source neutral", "source neutral"))
    except ValueError as e:
        raise ValueError(f"rigid_weights: {e}") from None
    return w


def _check_bool(x, name: str) -> bool:
    if not isinstance(x, (bool, np.bool_)):
        raise ValueError(f"{name} must be a bool, got {x!r}")
    return bool(x)


def _check_nonneg(x, name: str) -> float:
    if not isinstance(x, numbers.Real) or isinstance(x, bool) or not (np.isfinite(x) and x >= 0):
        raise ValueError(f"{name} must be a finite number >= 0, got {x!r}")
    return float(x)


def _unrigid(neutral, X, w):
    """R⁻¹(X) for the weighted Kabsch fit R(neutral) ≈ X: the frame put back into the neutral's frame."""
    R, t = _rigid.kabsch(neutral, X, w)
    return (X - t) @ R      # rows: Rᵀ (x - t)


# ------------------------------------------------------------------------------ 1. global blendshapes

class GlobalBlendshapes(NamedTuple):
    """A global blendshape model prepared for fitting (:func:`build_global_blendshapes`); a pytree of arrays.

    ``neutral`` (V, 3) = S_0; ``deltas`` (N-1, V, 3) = S_i - S_0; ``pinv`` (N-1, V, 3): the ridge
    pseudo-inverse, ``α = Σ_{v,c} pinv[:, v, c] y[v, c]`` solves ``min |B α - y|² + λ |α|²`` for
    displacements ``y`` (V, 3); ``lam_reg`` () the λ it was built with. Sums the rounds of the fit use
    instead of passes over the vertices: ``pinv_sum`` (N-1, 3) = Σ_v pinv[:, v], ``pinv_neutral``
    (N-1,) = pinv · S_0, ``neutral_mean`` (3,) and ``deltas_mean`` (N-1, 3), vertex means.
    """
    neutral: Array
    deltas: Array
    pinv: Array
    lam_reg: Array
    pinv_sum: Array
    pinv_neutral: Array
    neutral_mean: Array
    deltas_mean: Array


class GlobalFit(NamedTuple):
    """Result of :func:`global_blendshape_fit` (leading T axis for a sequence): ``alpha`` (N-1,),
    rotation ``R`` (3, 3) and translation ``t`` (3,) with ``X_src ≈ R (S_0 + Σ α_i ΔS_i) + t``, the final
    energy ``energy`` () (mm², ridge included) and the number of alternation rounds ``rounds`` ()."""
    alpha: Array
    R: Array
    t: Array
    energy: Array
    rounds: Array


def build_global_blendshapes(S: Float[Array, "N V 3"], lam_reg: float = 35.0) -> GlobalBlendshapes:
    """Prepare the source rig ``S`` (N, V, 3) (neutral first, mm) for :func:`global_blendshape_fit`.

    The α-step of every round is ``min_α |B α - y|² + λ_Reg |α|²`` with the fixed basis B (3V, N-1), so
    its solution operator is computed once here, on the host in float64, from a QR factorisation of
    ``[B; √λ I]`` (QR, not the normal equations, whose squared condition number float32 could not
    hold for λ = 0). Raises ValueError for bad shapes, non-finite values, a negative λ, or (λ = 0) a
    rank-deficient basis.
    """
    S = _check_shapes(S, "S")
    lam = _check_nonneg(lam_reg, "lam_reg")
    if not checks.is_concrete(S):
        raise ValueError("build_global_blendshapes needs concrete shapes (host precomputation); call it outside jit")
    S64 = np.asarray(S, np.float64)
    n, nv = S.shape[0] - 1, S.shape[1]
    D = S64[1:] - S64[0]
    q, r = np.linalg.qr(np.concatenate([D.reshape(n, -1).T, np.sqrt(lam) * np.eye(n)]))
    diag = np.abs(np.diag(r))
    if diag.min() <= 1e-10 * max(diag.max(), 1e-300):
        raise ValueError("the source deltas S[1:] - S[0] are linearly dependent (a shape repeats or is a "
                         "combination of others); drop it or use lam_reg > 0")
    pinv = scipy.linalg.solve_triangular(r, q[:3 * nv].T).reshape(n, nv, 3)    # R⁻¹ Q₁ᵀ
    a = partial(jnp.asarray, dtype=_dtype(S.dtype))
    return GlobalBlendshapes(a(S64[0]), a(D), a(pinv), a(lam), a(pinv.sum(1)),
                             a(np.einsum("bvc,vc->b", pinv, S64[0])), a(S64[0].mean(0)), a(D.mean(1)))


def _rotation(H):
    """Best rotation R for ``R m ≈ x`` from the cross-covariance ``H = Σ x_c m_cᵀ`` (3, 3) (Kabsch;
    the weakest axis flips when U Vᵀ would be a reflection), as in facejax.geometry.rigid."""
    u, _, vt = jnp.linalg.svd(H)
    d = jnp.sign(jnp.linalg.det(u) * jnp.linalg.det(vt))
    d = jnp.where(d == 0, 1.0, d).astype(H.dtype)
    return (u * jnp.stack([jnp.ones_like(d), jnp.ones_like(d), d])) @ vt


def _global_fit_one(model: GlobalBlendshapes, X, w_init, tol, n_alt: int, use_rigid: bool) -> GlobalFit:
    neutral, deltas, pinv, lam = model.neutral, model.deltas, model.pinv, model.lam_reg
    dtype = X.dtype

    def energy(a, R, t):
        r = (neutral + jnp.einsum("b,bvc->vc", a, deltas)) @ R.T + t - X
        return jnp.sum(r * r) + lam * (a @ a)

    eye, zero = jnp.eye(3, dtype=dtype), jnp.zeros(3, dtype)
    if not use_rigid:
        a = jnp.einsum("bvc,vc->b", pinv, X - neutral)
        return GlobalFit(a, eye, zero, energy(a, eye, zero), jnp.ones((), jnp.int32))

    # Both steps are linear in the frame, so one pass over the vertices gathers the moments they need
    # and every round then costs O(N), not O(N V) (95k vertices: 10 ms a frame instead of 260 ms).
    # The frame is centred first so that the moments carry no large common offset.
    x_mean = jnp.mean(X, 0)
    Xc = X - x_mean
    K = jnp.einsum("bvc,vd->bcd", pinv, Xc)                   # Σ_v pinv[b, v, c] x_c[v, d]
    H0 = Xc.T @ neutral                                        # Σ_v x_c S_0ᵀ
    Hb = jnp.einsum("vd,bve->bde", Xc, deltas)                 # Σ_v x_c ΔS_bᵀ

    def alpha_step(R, t):
        # |X - R(Z)| = |R⁻¹X - Z| (R is rigid): with R fixed, the ridge LS of R⁻¹(X) - S_0 onto the basis.
        return (jnp.einsum("dc,bcd->b", R, K) + model.pinv_sum @ (R.T @ (x_mean - t)) - model.pinv_neutral)

    def rigid_step(a):
        # Kabsch of the model shape onto the frame, with every vertex weighted alike as in the energy.
        R = _rotation(H0 + jnp.einsum("b,bde->de", a, Hb))
        return R, x_mean - R @ (model.neutral_mean + a @ model.deltas_mean)

    def body(state):
        a_prev, R, t, _, k = state
        a = alpha_step(R, t)
        R, t = rigid_step(a)
        return a, R, t, jnp.max(jnp.abs(a - a_prev)), k + 1

    def cond(state):
        *_, change, k = state
        return (k < n_alt) & (change > tol)

    # Initialisation as in the patch fit: Kabsch from the neutral to the frame over the (stable) weighted vertices.
    R0, t0 = _rigid.kabsch(neutral, X, w_init)
    state = (jnp.zeros(deltas.shape[0], dtype), R0, t0, jnp.asarray(jnp.inf, dtype), jnp.zeros((), jnp.int32))
    a, R, t, _, k = jax.lax.while_loop(cond, body, state)
    return GlobalFit(a, R, t, energy(a, R, t), k)


@partial(jax.jit, static_argnames=("n_alt", "use_rigid"))
def _global_fit_frames(model, X, w_init, tol, n_alt, use_rigid):
    return jax.vmap(_global_fit_one, in_axes=(None, 0, None, None, None, None))(model, X, w_init, tol, n_alt,
                                                                             use_rigid)


@partial(jax.jit, static_argnames=("n_alt", "use_rigid"))
def _global_retarget_frames(model, T0, T_deltas, X, w_init, tol, n_alt, use_rigid):
    fit = jax.vmap(_global_fit_one, in_axes=(None, 0, None, None, None, None))(model, X, w_init, tol, n_alt,
                                                                            use_rigid)
    return T0 + jnp.einsum("fb,bvc->fvc", fit.alpha.astype(T0.dtype), T_deltas)


def _fit_args(model, X_src, rigid, rigid_weights, n_alt, tol):
    if not isinstance(model, GlobalBlendshapes):
        raise ValueError(f"model must be a GlobalBlendshapes from build_global_blendshapes, got {type(model).__name__}")
    use_rigid = _check_bool(rigid, "rigid")
    if not isinstance(n_alt, numbers.Integral) or isinstance(n_alt, bool) or n_alt < 1:
        raise ValueError(f"n_alt must be a positive int, got {n_alt!r}")
    tol = _check_nonneg(tol, "tol")
    Xb, single = _check_frames(X_src, model.neutral.shape[0])
    w = _check_rigid_weights(rigid_weights, model.neutral)
    dtype = model.neutral.dtype
    return Xb.astype(dtype), single, w.astype(dtype), jnp.asarray(tol, dtype), int(n_alt), use_rigid


def global_blendshape_fit(model: GlobalBlendshapes, X_src: Float[Array, "*T V 3"], *, rigid: bool = True,
                          rigid_weights: Float[Array, "V"] | None = None, n_alt: int = 50, tol: float = 1e-5
                          ) -> GlobalFit:
    """Fit the global rig ``model`` to source frame(s) ``X_src`` (V, 3) or (T, V, 3) (mm): thesis Sec. 4.2.4.

    Minimises ``Σ_v |X_src(v) - R(S_0(v) + Σ_i α_i ΔS_i(v))|² + λ_Reg |α|²`` over α (N-1,) and a rigid
    ``R(x) = R x + t`` (``rigid=True``), alternating as in the patch fit: R starts as the Kabsch fit of S_0 onto
    the frame weighted by ``rigid_weights`` (V,) (default all ones; stable skin is better), then each
    round solves α exactly with R fixed and R by Kabsch (all vertices alike, as in the energy) with α
    fixed, so the energy never rises. It stops after ``n_alt`` rounds or once no coefficient changes by
    more than ``tol`` in a round. A stop after "5 rounds or a 1e-6 relative energy change" is avoided
    because rounds here cost O(N) (the frame's moments are gathered once), and on SynthFaceDB (started
    from an all-vertex fit) 5 rounds left coefficients 5e-3 off while 10-30 reach the float32 floor; the
    energy cannot resolve 1e-6 relative changes in float32, the coefficients resolve about 1e-5.
    ``rigid=False``: R = I, one exact ridge solve. Each step commutes with a rigid motion of the frame,
    so with ``rigid=True`` ``alpha`` is invariant to it. Frames of a sequence are vmapped.
    """
    Xb, single, w, tol, n_alt, use_rigid = _fit_args(model, X_src, rigid, rigid_weights, n_alt, tol)
    fit = _global_fit_frames(model, Xb, w, tol, n_alt, use_rigid)
    return jax.tree.map(lambda x: x[0], fit) if single else fit


def global_blendshape_retarget(S: Float[Array, "N V_S 3"] | GlobalBlendshapes, T: Float[Array, "N V_T 3"],
                               X_src: Float[Array, "*T V_S 3"], lam_reg: float = 35.0, *, rigid: bool = True,
                               rigid_weights: Float[Array, "V_S"] | None = None, n_alt: int = 50,
                               tol: float = 1e-5) -> Float[Array, "*T V_T 3"]:
    """Global blendshape retarget (thesis Sec. 4.2.4): fit α to ``X_src`` with the source rig (see
    :func:`global_blendshape_fit`) and return ``T_0 + Σ_i α_i (T_i - T_0)``, (V_T, 3) or (T, V_T, 3) mm.

    ``S`` (N, V_S, 3) source shapes, or a :func:`build_global_blendshapes` model of them (skips the
    per-call QR; ``lam_reg`` is then the model's); ``T`` (N, V_T, 3) target shapes, ``T[i]`` the same
    expression as ``S[i]``. The two may have different vertex counts; N must match.
    """
    model = S if isinstance(S, GlobalBlendshapes) else build_global_blendshapes(S, lam_reg)
    T = _check_shapes(T, "T")
    n_src = model.deltas.shape[0] + 1
    if T.shape[0] != n_src:
        raise ValueError(f"S and T must hold the same number of corresponding shapes, got {n_src} and {T.shape[0]}")
    Xb, single, w, tol, n_alt, use_rigid = _fit_args(model, X_src, rigid, rigid_weights, n_alt, tol)
    T = jnp.asarray(T, _dtype(T.dtype))
    out = _global_retarget_frames(model, T[0], T[1:] - T[0:1], Xb, w, tol, n_alt, use_rigid)
    return out[0] if single else out


# ---------------------------------------------------------------------------- 2. deformation transfer

def _frame_np(v: np.ndarray, f: np.ndarray) -> np.ndarray:
    """Sumner & Popović's per-triangle frame V_j = [v2-v1, v3-v1, v4-v1] (F, 3, 3) (columns), float64,
    with the fourth vertex v4 = v1 + n / sqrt|n|, n = (v2-v1) x (v3-v1): it lifts the triangle's
    normal direction into the affine map, scaled so the frame stays comparable to the edges."""
    e1, e2 = v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]]
    n = np.cross(e1, e2)
    return np.stack([e1, e2, n / np.sqrt(np.linalg.norm(n, axis=1, keepdims=True))], -1)


def _fourth(v, f):
    """JAX v4 - v1 (F, 3); 0 for a collapsed triangle of a deformed frame (double-where: no NaN)."""
    n = jnp.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    sq = jnp.sum(n * n, -1, keepdims=True)
    ok = sq > 0
    return jnp.where(ok, n * jax.lax.rsqrt(jnp.sqrt(jnp.where(ok, sq, 1.0))), 0.0)


class DeformationTransfer(NamedTuple):
    """A prepared deformation transfer (:func:`prepare_deformation_transfer`) for one (source neutral,
    target neutral, faces). ``factor``: Cholesky factor of the (V+F)×(V+F) normal matrix ``AᵀA`` plus
    the anchor term; ``At`` (V+F, 3F) BCOO = Aᵀ; ``faces`` (F, 3) int32; ``source_neutral`` /
    ``target_neutral`` (V, 3); ``source_inv`` (F, 3, 3) = V_j⁻¹ of the source neutral; ``source_fourth``
    (F, 3) its v4 - v1; ``anchor`` (V,) the normalised anchor weights used to fix the translation."""
    factor: _sparse.Factor
    At: jsparse.BCOO
    faces: Array
    source_neutral: Array
    target_neutral: Array
    source_inv: Array
    source_fourth: Array
    anchor: Array


def _check_neutrals(S0, T0, faces):
    S0, T0 = _check_points(S0, "S0"), _check_points(T0, "T0")
    if S0.shape != T0.shape:
        raise ValueError(f"S0 and T0 must have the same vertex count (shared topology), got {S0.shape[0]} and "
                         f"{T0.shape[0]}")
    if not checks.is_concrete(S0, T0):
        raise ValueError("prepare_deformation_transfer needs concrete neutrals (host factorisation); call it "
                         "outside jit")
    for name, v in (("source neutral S0", S0), ("target neutral T0", T0)):
        try:
            _mesh.validate(np.asarray(v, np.float64), faces)   # shapes, indices, repeated and zero-area faces
        except ValueError as e:
            raise ValueError(f"{name}: {e}") from None
    return S0, T0, np.asarray(faces, np.int32)


def prepare_deformation_transfer(S0: Float[Array, "V 3"], T0: Float[Array, "V 3"], faces: Int[Array, "F 3"], *,
                                 anchor_weights: Float[Array, "V"] | None = None, anchor_weight: float = 1e3
                                 ) -> DeformationTransfer:
    """Build and factorise deformation transfer (Sumner & Popović 2004) from source neutral ``S0`` onto
    target neutral ``T0`` (both (V, 3) mm) sharing the triangles ``faces`` (F, 3). Host-side, once per pair.

    Unknowns are the target vertices and one free fourth vertex per triangle, x (V+F, 3). The target
    gradient ``T_j(x) = [x2-x1, x3-x1, x4-x1] (V^T_j)⁻¹`` is linear in x: T_j(x)[c, k] = (A x)[3j+k, c]
    with A (3F, V+F), four entries per row, the same for the three coordinates. The energy
    ``Σ_j |S_j - T_j(x)|²_F`` (no area weights, as in the paper) is translation invariant, so an anchor
    ``anchor_weight · Σ_v a_v |x_v - T0_v|²`` is added: by default ``a`` pins vertex 0 (any positive weight
    then gives the exact constrained minimiser); with ``anchor_weights`` (V,) >= 0 (e.g. a stable-skin
    mask) it softly holds that region at the target neutral. :func:`apply_deformation_transfer` then
    shifts the result so the anchor-weighted centroid matches T0's. ``AᵀA`` + anchor is factorised with
    :func:`facejax.geometry.sparse.factorize`.

    Raises ValueError for mismatched vertex counts, non-finite neutrals, bad faces and degenerate
    (zero-area) triangles in either neutral, which have no deformation gradient.
    """
    S0, T0, f = _check_neutrals(S0, T0, faces)
    nv, nf = S0.shape[0], f.shape[0]
    aw = _check_nonneg(anchor_weight, "anchor_weight")
    if aw == 0:
        raise ValueError("anchor_weight must be > 0: the energy alone leaves the translation free")
    if anchor_weights is None:
        a = np.zeros(nv)
        a[0] = 1.0
    else:
        a = np.asarray(anchor_weights, np.float64)
        if a.shape != (nv,) or not np.isfinite(a).all() or (a < 0).any() or a.sum() <= 0:
            raise ValueError(f"anchor_weights must be ({nv},) finite, >= 0 and not all zero, got shape {a.shape}")
    s64, t64 = np.asarray(S0, np.float64), np.asarray(T0, np.float64)
    inv_s = np.linalg.inv(_frame_np(s64, f))
    inv_t = np.linalg.inv(_frame_np(t64, f))                       # (F, 3, 3) rows m, columns k
    # Row 3j+k: coefficient inv_t[j, m, k] on the m-th frame corner (x2, x3, x4), minus their sum on x1.
    cols = np.stack([f[:, 0], f[:, 1], f[:, 2], nv + np.arange(nf)], 1)          # (F, 4)
    vals = np.concatenate([-inv_t.sum(1)[:, None, :], inv_t], 1)                 # (F, 4, 3): [corner, k]
    rows = 3 * np.arange(nf)[:, None, None] + np.arange(3)[None, None, :]        # (F, 1, 3)
    A = sp.csr_matrix((vals.ravel(), (np.broadcast_to(rows, vals.shape).ravel(),
                                      np.broadcast_to(cols[:, :, None], vals.shape).ravel())),
                      shape=(3 * nf, nv + nf))
    anchor = sp.diags(np.concatenate([aw * a, np.zeros(nf)]))
    factor = _sparse.factorize((A.T @ A + anchor).tocsc())
    dtype = _dtype(S0.dtype, T0.dtype)
    return DeformationTransfer(
        factor=factor, At=_mesh.to_bcoo(A.T.tocsr(), dtype), faces=jnp.asarray(f),
        source_neutral=jnp.asarray(S0, dtype), target_neutral=jnp.asarray(T0, dtype),
        source_inv=jnp.asarray(inv_s, dtype), source_fourth=jnp.asarray(_frame_np(s64, f)[:, :, 2], dtype),
        anchor=jnp.asarray(a / a.sum(), dtype))


def _dt_one(factor, At, f, S0, T0, inv_s, fourth_s, anchor, X, w, use_rigid):
    X = _unrigid(S0, X, w) if use_rigid else X
    # Work with displacements: the target neutral x0 = [T0; its v4] solves T_j(x0) = I exactly, so the
    # solve is for u = x - x0 with right-hand side S_j - I = (Ṽ_j - V_j) V_j⁻¹, whose entries are small.
    # That keeps float32 right-hand sides accurate (S_j itself would carry the identity's rounding).
    d = X - S0
    dV = jnp.stack([d[f[:, 1]] - d[f[:, 0]], d[f[:, 2]] - d[f[:, 0]], _fourth(X, f) - fourth_s], -1)
    G = dV @ inv_s                                               # (F, 3, 3) = S_j - I
    rhs = At @ jnp.swapaxes(G, 1, 2).reshape(-1, 3)              # Aᵀ c, c[3j+k, coord] = G[j, coord, k]
    u = _sparse.solve(factor, rhs)[:S0.shape[0]]
    u = u - anchor @ u                                           # anchor-weighted centroid -> T0's
    return T0 + u


@partial(jax.jit, static_argnums=(0,), static_argnames=("use_rigid",))
def _dt_frames(factor, At, f, S0, T0, inv_s, fourth_s, anchor, X, w, use_rigid):
    # vmapped right-hand sides fold into one multi-column CHOLMOD solve (facejax.geometry.sparse)
    return jax.vmap(_dt_one, in_axes=(None,) * 8 + (0, None, None))(factor, At, f, S0, T0, inv_s, fourth_s,
                                                                    anchor, X, w, use_rigid)


def apply_deformation_transfer(dt: DeformationTransfer, X_src: Float[Array, "*T V 3"], *, rigid: bool = True,
                               rigid_weights: Float[Array, "V"] | None = None) -> Float[Array, "*T V 3"]:
    """Transfer source frame(s) ``X_src`` (V, 3) or (T, V, 3) (mm) with a prepared ``dt``: returns the
    target frame(s), same shape. With ``rigid=True`` the frame's rigid motion is first removed by a
    Kabsch fit of the source neutral weighted by ``rigid_weights`` (V,) (default all ones). The source
    gradients S_j = Ṽ_j V_j⁻¹ use the same fourth-vertex construction on the frame (a collapsed frame
    triangle gets v4 = v1 instead of NaN). Sequences are one vmapped multi-column solve."""
    if not isinstance(dt, DeformationTransfer):
        raise ValueError(f"dt must be a DeformationTransfer from prepare_deformation_transfer, got {type(dt).__name__}")
    use_rigid = _check_bool(rigid, "rigid")
    S0 = dt.source_neutral
    Xb, single = _check_frames(X_src, S0.shape[0])
    w = _check_rigid_weights(rigid_weights, S0).astype(S0.dtype)
    out = _dt_frames(dt.factor, dt.At, dt.faces, S0, dt.target_neutral, dt.source_inv, dt.source_fourth,
                     dt.anchor, Xb.astype(S0.dtype), w, use_rigid=use_rigid)
    return out[0] if single else out


def deformation_transfer(S0: Float[Array, "V 3"], T0: Float[Array, "V 3"], faces: Int[Array, "F 3"],
                         X_src: Float[Array, "*T V 3"], *, anchor_weights: Float[Array, "V"] | None = None,
                         anchor_weight: float = 1e3, rigid: bool = True,
                         rigid_weights: Float[Array, "V"] | None = None) -> Float[Array, "*T V 3"]:
    """One-shot deformation transfer: :func:`prepare_deformation_transfer` then
    :func:`apply_deformation_transfer`. Prepare once and apply many times for a sequence."""
    dt = prepare_deformation_transfer(S0, T0, faces, anchor_weights=anchor_weights, anchor_weight=anchor_weight)
    return apply_deformation_transfer(dt, X_src, rigid=rigid, rigid_weights=rigid_weights)


# --------------------------------------------------------------------------------- 3. delta transfer

@partial(jax.jit, static_argnames=("use_rigid",))
def _delta_frames(S0, T0, X, w, use_rigid):
    def one(x):
        x = _unrigid(S0, x, w) if use_rigid else x
        return T0 + (x - S0)
    return jax.vmap(one)(X)


def delta_transfer(S0: Float[Array, "V 3"], T0: Float[Array, "V 3"], X_src: Float[Array, "*T V 3"], *,
                   rigid: bool = True, rigid_weights: Float[Array, "V"] | None = None) -> Float[Array, "*T V 3"]:
    """Per-vertex delta transfer (thesis Sec. 4.2.4): ``T0 + (R⁻¹(X_src) - S0)``, (V, 3) or (T, V, 3) mm.

    ``S0``, ``T0`` (V, 3) source and target neutrals in vertex correspondence; R is the Kabsch fit of S0
    onto each frame weighted by ``rigid_weights`` (V,) (default all ones; pass stable-skin weights,
    since expression motion biases an all-vertex fit), skipped with ``rigid=False``.
    """
    use_rigid = _check_bool(rigid, "rigid")
    S0 = _check_points(S0, "S0")
    T0 = _check_points(T0, "T0", S0.shape[0])
    Xb, single = _check_frames(X_src, S0.shape[0])
    w = _check_rigid_weights(rigid_weights, S0)
    dtype = _dtype(S0.dtype, T0.dtype)
    out = _delta_frames(jnp.asarray(S0, dtype), jnp.asarray(T0, dtype), Xb.astype(dtype), w.astype(dtype),
                        use_rigid=use_rigid)
    return out[0] if single else out
