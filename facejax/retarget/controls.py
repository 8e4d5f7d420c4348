"""Per-patch artist controls of the retarget (thesis Sec. 4.2.3-4.2.4): a painted strength map and the
calibrated strength map kappa.

Both produce a (P,) map for :func:`facejax.retarget.patch_fit.transfer_coefficients`
(``patch_strength`` and ``kappa``), which scales every coefficient of a patch before the target is
evaluated: ``alpha' = s * s_p * kappa_p * alpha * gamma``.

**Painted strength (our lookup).** ``s_p`` is the mean of the bilinear lookups of a strength texture at the
UVs of the *core* vertices of patch ``p``. Cores partition the mesh, so every vertex counts for
exactly one patch and a sharp painted edge stays sharp at core resolution (the overlap rings would
smear it over neighbouring patches).

**Calibration (thesis Fig. 4.18).** With M extra corresponding pairs (S^c, T^c) that are *not* in the rig,
kappa_p is the least-squares gain that maps the transferred patch deformation onto the calibration
target, at patch level (before any ALM step)::

    D_c   = sum_i alpha^c_{p,i} gamma_{p,i} (pT_i - pT_0)     alpha^c: the source patch fit of S^c
    Delta_c = pT^c - pT_0
    E(kappa) = sum_p sum_c ||kappa_p D_c - Delta_c||^2 + lam_kappa sum_p sum_{q in N(p)} (kappa_p - kappa_q)^2

The sums are over the real (unpadded) vertices of each patch, in mm^2 (our convention). As in Eq. 4.9 the
smoothing sum runs over ordered pairs, so every unordered neighbour pair counts twice:
``lam_kappa sum_{p,q in N(p)} (...)^2 = 2 lam_kappa kappa^T L_P kappa`` with the patch graph
Laplacian L_P of :func:`facejax.retarget.patches.patch_laplacian`. The normal equations are
``(diag(a) + 2 lam_kappa L_P) kappa = b`` with ``a_p = sum_c <D_c, D_c>`` and
``b_p = sum_c <D_c, Delta_c>``; with lam_kappa = 0 this is the closed form ``kappa_p = b_p / a_p``.
Patches the calibration leaves (nearly) still, a_p ~ 0, carry no information and keep kappa = 1;
with smoothing they are fixed at 1 and the normal equations are solved for the others.
"""

from __future__ import annotations

import numbers

import jax
import numpy as np
import scipy.sparse as sp
from jaxtyping import Array, Float

from facejax.geometry import sparse as _sparse
from facejax.geometry.texture import sample_texture
from facejax.retarget import patch_fit as _pf
from facejax.retarget import patches as _patches
from facejax.retarget.patches import PatchLayout

__all__ = ["strength_from_texture", "calibrate_strength_map", "calibration_moments"]


# -------------------------------------------------------------------------------- painted strength

def strength_from_texture(texture: Float[np.ndarray, "H W"], uv: Float[np.ndarray, "V 2"],
                          layout: PatchLayout) -> Float[np.ndarray, "P"]:
    """Per-patch strength ``s_p`` (P,) float32 from a painted strength ``texture (H, W)`` (our lookup).

    ``uv (V, 2)`` in [0, 1]^2 are the UVs of the layout's ``V`` vertices. UV convention (OBJ /
    OpenGL, the one of :func:`facejax.geometry.texture.sample_texture`, which does the lookup): ``u`` runs
    left to right along the columns, ``v`` runs *up*, so row 0 of the image is the top, ``v = 1``
    (on SynthFaceDB ``v = 1`` is the forehead and ``u`` grows towards the subject's left, +x).
    Texel ``(i, j)`` is centred at ``u = (j + 0.5) / W``, ``v = 1 - (i + 0.5) / H``; lookups are
    bilinear and clamp to the border texels. ``s_p`` is the mean lookup over the core vertices of
    patch ``p`` (``layout.core``). Host-side (numpy); the texture's values are not restricted, but
    :func:`~facejax.retarget.patch_fit.transfer_coefficients` needs ``s_p >= 0``.
    """
    tex = np.asarray(texture)
    if tex.ndim != 2 or min(tex.shape) < 1:
        raise ValueError(f"texture must be a 2-D (H, W) image with H, W >= 1, got shape {tex.shape}")
    if not np.issubdtype(tex.dtype, np.number) or not np.isfinite(tex).all():
        raise ValueError("texture must hold finite numbers, found NaN, inf or a non-numeric dtype")
    V = layout.n_verts
    uv = np.asarray(uv)
    if uv.shape != (V, 2):
        raise ValueError(f"uv must have shape ({V}, 2) for the layout's {V} vertices, got {uv.shape}")
    if not np.issubdtype(uv.dtype, np.number) or not np.isfinite(uv).all():
        raise ValueError("uv must hold finite numbers, found NaN, inf or a non-numeric dtype")
    if uv.min() < 0.0 or uv.max() > 1.0:
        raise ValueError(f"uv must lie in [0, 1], got range [{uv.min():.4g}, {uv.max():.4g}]")
    value = sample_texture(tex[..., None].astype(np.float64), uv.astype(np.float64))[:, 0]
    core = np.asarray(layout.core)
    P = layout.n_patches
    count = np.bincount(core, minlength=P)
    return (np.bincount(core, value, minlength=P) / count).astype(np.float32)   # cores are never empty


# ------------------------------------------------------------------------------------- calibration

def _check_clip(clip):
    if clip is None:
        return None
    try:
        lo, hi = (float(c) for c in clip)
    except (TypeError, ValueError):
        raise ValueError(f"clip must be None or a pair (lo, hi), got {clip!r}") from None
    if not (np.isfinite(lo) and np.isfinite(hi)) or lo < 0 or hi < lo:
        raise ValueError(f"clip must be finite with 0 <= lo <= hi (kappa is a gain >= 0), got {clip!r}")
    return lo, hi


def _check_calib(model: _pf.PatchModel, X, name: str) -> np.ndarray:
    V = model.neutral.shape[0]
    if isinstance(X, jax.core.Tracer):
        raise ValueError(f"{name} must be concrete (calibration runs on the host), got a traced value")
    a = np.asarray(X)
    if a.ndim != 3 or a.shape[1:] != (V, 3) or a.shape[0] < 1:
        raise ValueError(f"{name} must be (M, V, 3) with M >= 1 and V = {V}, got shape {a.shape}")
    if not np.issubdtype(a.dtype, np.number) or not np.isfinite(a).all():
        raise ValueError(f"{name} must be finite, found NaN, inf or a non-numeric dtype")
    return a


def _moments(tgt: _pf.PatchModel, coeffs: np.ndarray, calib_tgt: np.ndarray):
    """a (P,) = sum_c <D_c, D_c> and b (P,) = sum_c <D_c, Delta_c>, in float64 on the host.

    D_c is contracted from the deltas directly rather than as ``evaluate_patches(tgt, .) - base``:
    subtracting the ~100 mm base in float32 would leave a ~1e-5 mm floor that swamps patches the
    calibration barely moves."""
    lay = tgt.layout
    mask = np.asarray(lay.mask)[..., None]
    base = np.asarray(tgt.base, np.float64)
    D = np.einsum("cpm,pmkx->cpkx", coeffs, np.asarray(tgt.deltas, np.float64))     # (M, P, K, 3), 0 on padding
    Delta = (calib_tgt[:, np.asarray(lay.index)] - base) * mask                     # pT^c - pT_0
    return np.einsum("cpkx,cpkx->p", D, D), np.einsum("cpkx,cpkx->p", D, Delta)


def calibration_moments(src: _pf.PatchModel, tgt: _pf.PatchModel, calib_src: Float[Array, "M V_S 3"],
                        calib_tgt: Float[Array, "M V_T 3"], gamma=None, *,
                        system: _pf.PatchFitSystem | None = None, **fit_kwargs) -> tuple[np.ndarray, np.ndarray]:
    """The per-patch sufficient statistics of the calibration: ``a (P,) = sum_c <D_c, D_c>`` and
    ``b (P,) = sum_c <D_c, Delta_c>`` (float64, mm^2), see the module docstring. Arguments as in
    :func:`calibrate_strength_map`. Useful to inspect which patches the calibration informs."""
    _pf.check_compatible(src, tgt)
    Xs = _check_calib(src, calib_src, "calib_src")
    Xt = _check_calib(tgt, calib_tgt, "calib_tgt").astype(np.float64)
    if Xs.shape[0] != Xt.shape[0]:
        raise ValueError(f"calib_src and calib_tgt must hold the same number M of shapes, got "
                         f"{Xs.shape[0]} and {Xt.shape[0]}")
    if system is not None:
        if gamma is not None:
            raise ValueError("with a prepared system, gamma comes from prepare_fit; do not pass it again")
        gamma = system.gamma
    # The fit removes any rigid motion of the source shapes (its R); D is then built on the target's
    # canonical patch model, so calib_tgt must be in the target's canonical frame, like the rig T.
    fit = _pf.fit_patch_blendshapes(src, Xs, None if system is not None else gamma, system=system, **fit_kwargs)
    coeffs = np.asarray(_pf.transfer_coefficients(fit.alpha, gamma), np.float64)   # alpha * gamma (M, P, N-1)
    return _moments(tgt, coeffs, Xt)


def calibrate_strength_map(src: _pf.PatchModel, tgt: _pf.PatchModel, calib_src: Float[Array, "M V_S 3"],
                           calib_tgt: Float[Array, "M V_T 3"], gamma=None, *, lam_kappa: float = 0.0,
                           clip: tuple[float, float] | None = (0.0, 3.0), min_rms_mm: float = 1e-3,
                           system: _pf.PatchFitSystem | None = None, **fit_kwargs) -> Float[np.ndarray, "P"]:
    """The calibrated per-patch strength map kappa (P,) float32 (thesis Sec. 4.2.4, Fig. 4.18).

    ``src`` / ``tgt``: the source and target patch models (one-to-one patches, the same rig size N);
    ``calib_src (M, V_S, 3)``: extra source shapes, not in the rig (mm; they may carry rigid head
    motion, which the patch fit removes); ``calib_tgt (M, V_T, 3)``: the corresponding target shapes
    in the target's canonical frame (the frame of the target rig); ``gamma``: preference weights as
    for :func:`~facejax.retarget.patch_fit.prepare_fit` (None = 1), or ``system``: a prepared fit
    system to reuse (then gamma comes from it); ``fit_kwargs``: further arguments of
    :func:`~facejax.retarget.patch_fit.fit_patch_blendshapes` (``lam_*``, ``n_alt``, ``solver``,
    ``rigid_weights``).

    ``lam_kappa >= 0``: smoothing weight over neighbouring patches (ordered pairs, each unordered pair
    twice, as in Eq. 4.9); 0 gives the per-patch closed form. ``min_rms_mm``: a patch whose transferred
    calibration motion is below this, ``sqrt(a_p / (M n_p)) < min_rms_mm`` (the RMS of |D_c| over its
    n_p vertices and the M shapes; default a micron), is uninformative: the calibration barely moves
    it, so nearly any gain fits and b_p / a_p would be dominated by float32 rounding (about 1e-5 mm
    at face-sized coordinates) and by whatever the rig cannot explain. Such patches get kappa = 1, the
    identity gain that leaves the transfer as it is (the default); with smoothing they are held
    at 1 and act as boundary values for their neighbours, which also keeps the system positive definite
    for any patch graph. Set ``min_rms_mm=0`` to keep every patch with a_p > 0.

    ``clip``: (lo, hi) with 0 <= lo <= hi, applied last (thesis [0, 3]); None returns the raw
    least-squares gains (which may then be negative). Host-side: the fit is jitted, the moments are
    float64 numpy (memory about 16 M K P bytes per array, e.g. 70 MB for M = 10 at 95k vertices) and the
    smoothed system is one sparse (P, P) factorisation.
    """
    if not isinstance(lam_kappa, numbers.Real) or isinstance(lam_kappa, bool) or not np.isfinite(lam_kappa) \
            or lam_kappa < 0:
        raise ValueError(f"lam_kappa must be a finite number >= 0, got {lam_kappa!r}")
    if not isinstance(min_rms_mm, numbers.Real) or isinstance(min_rms_mm, bool) or not np.isfinite(min_rms_mm) \
            or min_rms_mm < 0:
        raise ValueError(f"min_rms_mm must be a finite number >= 0, got {min_rms_mm!r}")
    clip = _check_clip(clip)
    a, b = calibration_moments(src, tgt, calib_src, calib_tgt, gamma, system=system, **fit_kwargs)
    P, M = a.shape[0], np.shape(calib_src)[0]
    free = (a > 0) & (a >= M * tgt.layout.sizes * min_rms_mm ** 2)
    kappa = np.ones(P)
    if lam_kappa == 0.0:
        kappa[free] = b[free] / a[free]
    elif free.any():
        # Normal equations of E over the informative patches, the others fixed at 1 (moved to the rhs).
        L = 2.0 * lam_kappa * _patches.patch_laplacian(tgt.layout)
        L = sp.csr_matrix(L)
        A = sp.diags(a[free]) + L[free][:, free]
        rhs = b[free] - L[free][:, ~free] @ np.ones(int((~free).sum()))
        kappa[free] = _sparse.solve_host(_sparse.factorize(sp.csr_matrix(A)), rhs)
    if clip is not None:
        kappa = np.clip(kappa, *clip)
    return kappa.astype(np.float32)
