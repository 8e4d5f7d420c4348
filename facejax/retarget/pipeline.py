"""The two-step retarget of thesis Sec. 4.2.3 (Fig. 4.2), frames in and meshes out.

:func:`prepare` builds everything that depends only on the characters (the patch layout, both patch
blendshape models, the factored patch-fit system and the target's ALM); :func:`retarget` then maps
source frames to target frames:

1. fit the source patch model to every frame (one global rigid motion absorbs leftover head motion),
   batched over frames (:func:`facejax.retarget.patch_fit.fit_patch_blendshapes`);
2. transfer the coefficients with the artist controls, ``alpha' = s * s_p * kappa_p * alpha * gamma``,
   and evaluate the target patches;
3. fit the target's ALM to those patch targets and stitch (:mod:`facejax.retarget.alm`), frame by
   frame (the ALM fit is memory-bound at 95k vertices, so batching frames does not pay).

Without the ALM (``use_alm=False``) step 3 is the ring-weighted blend of the target patches
("local-only" retarget, the thesis's λ_O ablation).

Example (5k vertices, 60 patches; a source model shape maps close to the matching target shape,
not exactly: the thesis weights lam_reg = 35, lam_o = 100 regularise the fit; lam_reg=0 makes it
exact)::

    import jax, jax.numpy as jnp, numpy as np
    from facejax.data import synthfaces as sf
    from facejax.retarget import pipeline
    from facejax.synth.regions import skull_mesh

    top = sf.topology.grid_for("5k")
    ids = sf.sample_identities(jax.random.PRNGKey(0), 2)
    shapes = np.asarray(sf.faces_for(ids, top.uv, jnp.eye(24)))[:, :20]     # (2, 20, V, 3) mm
    skull = skull_mesh(jax.tree.map(lambda a: a[1], ids), top)
    rt = pipeline.prepare(shapes[0], shapes[1], top.faces, skull=skull, n_patches=60, overlap_rings=3)
    out = pipeline.retarget(rt, shapes[0, 2])                               # smile -> (V, 3)
    err = np.linalg.norm(np.asarray(out) - shapes[1, 2], axis=1)
    print(err.mean() < 0.1, err.max() < 1.5)                                # True True
"""

from __future__ import annotations

import numbers
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float, Int

from facejax.retarget import alm as _alm
from facejax.retarget import patch_fit as _pf
from facejax.retarget import patches as _patches
from facejax.retarget.patches import PatchLayout

__all__ = ["Retargeter", "prepare", "retarget", "retarget_frame", "retarget_sequence"]


class Retargeter(NamedTuple):
    """Everything :func:`retarget` needs for one (source, target) pair: the patch ``layout``, the
    ``source`` and ``target`` :class:`~facejax.retarget.patch_fit.PatchModel`, the factored patch-fit
    ``system`` (gamma and the Eq. 4.10 weights live in it) and the target ``alm``
    (:class:`~facejax.retarget.alm.ALM`, None when no skull was given)."""
    layout: PatchLayout
    source: _pf.PatchModel
    target: _pf.PatchModel
    system: _pf.PatchFitSystem
    alm: _alm.ALM | None


def prepare(source_shapes: Float[Array, "N V 3"], target_shapes: Float[Array, "N V 3"], faces: Int[Array, "F 3"], *,
            skull: tuple | None = None, layout: PatchLayout | None = None, uv: Float[Array, "V 2"] | None = None,
            n_patches: int = 400,
            overlap_rings: int = 6, layout_seed: int = 0, gamma=None, lam_fit: float = 1.0, lam_reg: float = 35.0,
            lam_o: float = 100.0, alm_weights: dict | None = None) -> Retargeter:
    """Set up the retarget of a source character onto a target character with shared topology.

    ``source_shapes``, ``target_shapes``: (N, V, 3) mm, corresponding expressions (neutral first,
    stabilised, canonical frame); ``faces (F, 3)``; ``skull``: the target's skull mesh ``(verts,
    faces)`` fixed in the canonical frame (None: no ALM, only the local retarget is available; for
    a face model use :func:`facejax.synth.regions.skull_mesh`); ``layout``: a patch layout to reuse (default: built on
    the target neutral with ``n_patches``, ``overlap_rings`` and ``layout_seed``, with seeds sampled
    in UV space when the shared ``uv (V, 2)`` is given (our preference); on a UV grid that also
    balances the patches' vertex counts, which the padded per-patch arrays reward); ``gamma``:
    preference weights ((N-1,) or (P, N-1) in [0, 1]); ``lam_*``: Eq. 4.10 weights (thesis 1, 35,
    100); ``alm_weights``: keyword arguments for :func:`facejax.retarget.alm.build_alm` (``lam_d``,
    ``lam_a1``, ``lam_o``, ``lam_w``, ``max_thickness_mm``). Host work, seconds at 95k vertices."""
    S = np.asarray(source_shapes, np.float32)
    T = np.asarray(target_shapes, np.float32)
    if S.ndim != 3 or T.ndim != 3 or S.shape[2] != 3 or T.shape[2] != 3:
        raise ValueError(f"shapes must be (N, V, 3), got {S.shape} and {T.shape}")
    if S.shape[0] != T.shape[0]:
        raise ValueError(f"source and target rigs differ: {S.shape[0]} vs {T.shape[0]} shapes")
    if S.shape[1] != T.shape[1]:
        raise ValueError(f"source and target have {S.shape[1]} and {T.shape[1]} vertices; prepare needs shared "
                         "topology (build the models yourself with patches.transfer_patch_layout otherwise)")
    if layout is None:
        layout = _patches.build_patch_layout(T[0], faces, n_patches, overlap_rings, seed=layout_seed,
                                             method="sample" if uv is None else "uv", uv=uv)
    src = _pf.build_patch_blendshape_model(S, layout)
    tgt = _pf.build_patch_blendshape_model(T, layout)
    system = _pf.prepare_fit(src, gamma, lam_fit=lam_fit, lam_reg=lam_reg, lam_o=lam_o)
    alm = None if skull is None else _alm.build_alm(T, layout, faces, skull, **(alm_weights or {}))
    return Retargeter(layout, src, tgt, system, alm)


def retarget(rt: Retargeter, X_src: Float[Array, "V 3"] | Float[Array, "T V 3"], *, global_strength: float = 1.0,
             patch_strength: Float[Array, "P"] | None = None, kappa: Float[Array, "P"] | None = None,
             use_alm: bool = True, max_iters: int = 20, rtol: float = 1e-6, xtol_mm: float = 1e-3, stitch: str = "ring",
             batch_size: int = 16, progress: bool = False, **fit_kwargs) -> Float[Array, "*T V 3"]:
    """Retarget one source frame (V, 3) or a sequence (T, V, 3) mm; returns target frames of the same
    leading shape in the target's canonical frame (the source's head motion is not applied).

    Controls (thesis Sec. 4.2.3): ``global_strength`` s (1.5 exaggerates, 0 gives the target neutral),
    ``patch_strength`` s_p (P,) (e.g. :func:`facejax.retarget.controls.strength_from_texture`),
    ``kappa`` (P,) (:func:`facejax.retarget.controls.calibrate_strength_map`); gamma is fixed in
    :func:`prepare`. ``use_alm``: fit the ALM (needs a skull) or only blend the target patches;
    ``max_iters`` / ``rtol`` / ``xtol_mm``: ALM stopping rule (:func:`facejax.retarget.alm.fit_alm`); ``stitch``: ``"ring"`` or ``"uniform"``;
    ``batch_size``: frames per batched patch fit; ``fit_kwargs``: ``n_alt``, ``rigid_weights``,
    ``solver`` of the patch fit."""
    X = jnp.asarray(X_src, jnp.float32)
    single = X.ndim == 2
    X = X[None] if single else X
    if X.ndim != 3 or X.shape[1:] != tuple(rt.source.neutral.shape):
        raise ValueError(f"X_src must be (V, 3) or (T, V, 3) with V = {rt.source.neutral.shape[0]}, got "
                         f"{jnp.shape(X_src)}")
    _pf.check_compatible(rt.source, rt.target)
    if use_alm and rt.alm is None:
        raise ValueError("use_alm=True needs an ALM: pass skull= to prepare (or use_alm=False)")
    if not isinstance(batch_size, numbers.Integral) or batch_size < 1:
        raise ValueError(f"batch_size must be an int >= 1, got {batch_size!r}")
    if stitch not in ("ring", "uniform"):
        raise ValueError(f"stitch must be 'ring' or 'uniform', got {stitch!r}")
    P, M = rt.source.deltas.shape[:2]
    controls = dict(gamma=rt.system.gamma, global_strength=global_strength, patch_strength=patch_strength,
                    kappa=kappa)
    _pf.transfer_coefficients(jnp.zeros((P, M)), **controls)          # check the controls before any fit
    from tqdm.auto import tqdm

    out = []
    starts = range(0, X.shape[0], batch_size)
    for s in tqdm(starts, desc="retarget", disable=not progress, unit="batch"):
        chunk = X[s:s + batch_size]
        n = chunk.shape[0]
        if X.shape[0] > batch_size and n < batch_size:   # pad the last batch: one compiled shape per sequence
            chunk = jnp.concatenate([chunk, jnp.broadcast_to(chunk[-1:], (batch_size - n,) + chunk.shape[1:])])
        fit = _pf.fit_patch_blendshapes(rt.source, chunk, system=rt.system, **fit_kwargs)
        alpha_t = _pf.transfer_coefficients(fit.alpha, **controls)[:n]
        if not use_alm:
            out.append(_pf.blend_target(rt.target, alpha_t, stitch))
            continue
        for a in alpha_t:
            Y = _pf.evaluate_patches(rt.target, a)
            # the frames were checked for NaN by the patch fit: no per-frame host copy of the targets
            res = _alm.fit_alm(rt.alm, Y, max_iters=max_iters, rtol=rtol, xtol_mm=xtol_mm, check=False)
            out.append(_alm.stitch(rt.alm, res.params, stitch)[None])
    result = jnp.concatenate(out)
    return result[0] if single else result


def retarget_frame(rt: Retargeter, X_src: Float[Array, "V 3"], **kwargs) -> Float[Array, "V 3"]:
    """:func:`retarget` of one frame (V, 3) only."""
    if jnp.ndim(X_src) != 2:
        raise ValueError(f"retarget_frame takes one frame (V, 3), got shape {jnp.shape(X_src)}")
    return retarget(rt, X_src, **kwargs)


def retarget_sequence(rt: Retargeter, X_src_seq: Float[Array, "T V 3"], **kwargs) -> Float[Array, "T V 3"]:
    """:func:`retarget` of a sequence (T, V, 3) only."""
    if jnp.ndim(X_src_seq) != 3:
        raise ValueError(f"retarget_sequence takes frames (T, V, 3), got shape {jnp.shape(X_src_seq)}")
    return retarget(rt, X_src_seq, **kwargs)
