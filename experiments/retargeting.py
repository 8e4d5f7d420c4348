"""Performance retargeting on a face model (issues 6 and 21, thesis Sec. 4.2.4): ours vs global blendshapes,
deformation transfer and delta transfer, with the thesis's ablations.

    python -m experiments.retargeting                                  # ICT-FaceKit, 5k, 5 x 6 pairs
    python -m experiments.retargeting --face-model synthfaces          # the same on SynthFaceDB
    python -m experiments.retargeting --quick                          # 2 x 2 pairs, no ablations

The characters come from a face model (``--face-model``, :data:`facejax.data.face_models.FACE_MODELS`,
default ICT; one with a skull and a ``stable_weights`` method), which knows the exact answer: the
retarget of a source frame with blendweights ``b`` is the *target* identity evaluated with the same
``b`` (``face_model.surface(target, uv, b)``), in the canonical frame (no head motion). Sources and
targets are distinct identities of ``training_data.sample_identities``.

The experiment works in SynthFaceDB's expression space on every model. Every character's rig is
SynthFaceDB's first 20 expressions by name (:data:`RIG_EXPRESSIONS`, neutral first), evaluated through
the model's ``blendweights`` (:func:`rig_weights`), and the performances are SynthFaceDB's blendweight
animations over its 24 expressions (:mod:`facejax.data.synthfaces.performance`) mapped to the model's
weights by :func:`facejax.synth.training_data.performance_weights`. On SynthFaceDB both are its own
weights, unchanged. ICT's 53 ARKit-style shapes have no neutral and other names; through its
``SYNTHFACES_MAP`` (``ICT.from_synthfaces``, the upstream FACS table) its rig holds the same 20
expressions (``smile`` is both ``mouthSmile`` shapes with a little ``cheekSquint``; the neutral is all
zeros) and its performances the same animations, so the protocols, the held-out expressions and the
per-expression tables compare between the models. ICT's own first 20 shapes would be brows, cheeks and
eyes only, and the performances, which move the jaw and lips most, would fall mostly outside the rig.
On ICT the ground truth is the model itself (its jaw, lip contact, composition and correctives), which
no rig of its shapes spans exactly.

The mesh (:func:`character_mesh`): SynthFaceDB's grid (``"5k"``: 5,016 vertices); ICT's skin without
the mouth and eye sockets at about as many vertices. Errors are measured over SynthFaceDB's ``"face"``
region and ICT's ``"narrow_face"`` (:data:`ERROR_REGION`: ICT's ``"face"`` runs down the throat and round
the ears).

Protocols.

* (a) leave-out (protocol A): per target ``t`` a split ``leave_out_split(20, n_out, seed + t)``; every
  model of every pair with that target is built from the training shapes, the held-out source shapes
  are retargeted and compared with the held-out target shapes. Each source frame carries a random rigid
  motion (:func:`facejax.data.synthfaces.performance.head_motion`, one draw per source and shape) and
  Gaussian noise. All sources of one target share the split, so the same held-out expression arrives
  from several sources: "cross-source spread" is the mean distance between those retargets (the thesis
  asks that they agree).
  A perfect-source row (:func:`target_rig_fit`) retargets each target onto itself from its held-out
  shapes: what it leaves is, up to the fit's regularisers, what the target's rig cannot represent.
* (b) performances: one ``perf_kind`` performance per source (blendweights, head motion, noise),
  retargeted onto every target with models on all 20 shapes; the ground truth is the target with the
  same blendweights. "Jitter" is the mean norm of the second temporal difference of the error field
  ``Y_t - G_t`` (motion the ground truth does not have).

Methods: ``ours`` (patch retarget + ALM, :func:`facejax.retarget.pipeline.retarget`), ``ours_local``
(patch retarget only), ``global`` (global blendshapes, same rig), ``deformation`` (deformation transfer),
``delta`` (delta transfer); ``neutral`` (the target neutral, doing nothing) is a reference row. The
rigid motion is handled alike: every method starts from one weighted Kabsch fit of the source neutral
onto the frame with temples-only weights (``stable_weights(uv, forehead=0, nose_bridge=0,
cheekbones=0)``, see :mod:`facejax.retarget.baselines`); ours and the global rig then refine it in
their fits, deformation and delta transfer use it as is (``rigid=True``); deformation transfer's
translation anchor uses the same weights. Errors are per-vertex Euclidean distances (mm) over the error
region, pooled over frames; per-region means use the model's ``brows``, ``eyes`` and ``mouth`` regions
where it has them inside the error region, the rest of the face counting as ``skin``. ICT names no brows
and its ``"mouth"`` is the mouth socket, which its mesh leaves out: its tables have ``skin`` and ``eyes``
(the eyelid skin over the eyeballs) only; no region is derived for it.

Ablations (protocol A on the first ``ablation_sources`` x ``ablation_targets`` pairs): patch count,
overlap rings, λ_O (source patch-fit error, patch disagreement, local-only and two-step retarget),
shape count (kept by :func:`~facejax.retarget.evaluation.select_shapes_by_deformation` from the
training shapes, so at most ``20 - n_out``), the ALM step (from the main run), "7 local shapes vs a
19-shape global rig" (reconstructing a held-out source shape with ``K`` shapes of the other 19) and
rigid kept vs separated (ours vs ALM-coefficient transfer: a source ALM fitted to the frame stabilised
with the patch fit's rigid motion, its rotations and weights copied to the target ALM, each rotation
taken about its own patch centroid).

Writes ``results.json``, ``results.md`` (the tables), ``heatmap.png`` (per-vertex error of every method
on one held-out example, one colour scale) and ``strip.png`` (source frame, each retarget, ground truth
and our error map) into ``--out``. The thesis reports no numbers for these comparisons (only heat maps
and Table 4.1's user study), so its qualitative findings are quoted beside ours.
"""

from __future__ import annotations

import argparse
import json
import time
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from tqdm.auto import tqdm

from experiments.registration import template_mesh
from facejax.data.face_models import DEFAULT_FACE_MODEL, FACE_MODELS, get_face_model
from facejax.data.synthfaces import performance as perf
from facejax.data.synthfaces.expressions import EXPRESSIONS as SF_EXPRESSIONS
from facejax.retarget import alm as _alm
from facejax.retarget import baselines as rb
from facejax.retarget import evaluation as ev
from facejax.retarget import patch_fit as pf
from facejax.retarget import patches as _patches
from facejax.retarget import pipeline
from facejax.synth import regions as synth_regions
from facejax.synth import training_data

RIG = 20                                       # shapes per character: SynthFaceDB's first 20 expressions
RIG_EXPRESSIONS = tuple(SF_EXPRESSIONS[:RIG])  # by SynthFaceDB's names (neutral first), on every face model
# The error region per face model: ICT's "face" part runs down the throat and round the ears, so its
# "narrow_face" (as experiments.registration) is the one comparable with SynthFaceDB's "face"
ERROR_REGION = {"ict": "narrow_face"}
RESOLUTIONS = {"5k": 5000, "50k": 50000, "95k": 95000}    # a grid name as a vertex count (cut meshes)
METHODS = ("ours", "ours_local", "global", "deformation", "delta")
BASELINES = ("global", "deformation", "delta")
REFERENCE = "neutral"
ABLATIONS = ("patches", "rings", "lam_o", "shapes", "local_vs_global", "rigid")
# per-region errors; "skin": the face outside the others. A face model's run keeps those it names with
# vertices in its error region (Data.regions): ICT has no brows, and its "mouth" is the mouth socket,
# which the skin mesh leaves out, so its tables show skin and eyes (its eyelids) only
REGIONS = ("skin", "brows", "eyes", "mouth")
LABELS = {"ours": "ours (patch retarget + ALM)", "ours_local": "ours, local only (no ALM)",
          "global": "global blendshapes (same rig)", "deformation": "deformation transfer",
          "delta": "delta transfer", "alm_coef": "ALM-coefficient transfer (rigid separated)",
          "neutral": "target neutral (reference: no retarget)"}
ISSUE_RATIO = 0.8          # issue 6: ours <= 0.8 x the best baseline's mean error (held-out shapes); issue 21: on performances
MODEL_NAMES = {"synthfaces": "SynthFaceDB", "ict": "ICT-FaceKit"}
THESIS = {  # the thesis's findings (Ch. 4.2; qualitative, no numbers), quoted beside our tables
    "main": "ours has the lowest error; deformation and delta transfer vary between sources; the 20-shape "
            "global rig lacks expressiveness (heat maps, Fig. 4.12-4.13; user study Table 4.1: ours chosen "
            "best in 7/10 expressions, 9/10 animations)",
    "patches": "dense layouts perform alike; too few patches lose accuracy",
    "rings": "too little overlap gives discontinuities, too much over-smooths; 6 rings used",
    "lam_o": "small λ_O fits the source better but the patches come apart; large λ_O loses expression; 100 chosen",
    "shapes": "20 -> 15 shapes costs little; below that the error grows steadily",
    "local_vs_global": "the local model with 7 shapes beats a global rig with 19 shapes (Fig. 4.14, no values)",
    "rigid": "separating the rigid part (ALM-coefficient transfer) produces artifacts (Fig. 4.16)",
    "alm": "the ALM step keeps the target's anatomy (skin thickness over the skull)",
}


# ---------------------------------------------------------------------------------------------- config

@dataclass(frozen=True)
class Config:
    """One run. ``face_model``: a name of :data:`facejax.data.face_models.FACE_MODELS` (see
    :func:`character_mesh` for its mesh); ``resolution``: ``"5k"``, ``"50k"``, ``"95k"`` or a vertex
    count (tests); ``patches``:
    None = 100 below 20k vertices, else 400 (thesis); ``rot_deg`` / ``trans_mm``: bounds of the source
    frames' rigid motion; ``noise_mm``: Gaussian noise (per coordinate) on source frames; ``lam_reg``,
    ``lam_o``: Eq. 4.10 weights; ``max_iters``: ALM steps; ``ablations``: which of :data:`ABLATIONS` to
    run on the first ``ablation_sources`` x ``ablation_targets`` pairs; ``ablate_*``: their settings
    (``ablate_patches`` None = by resolution); ``figures`` / ``figure_px``: write the PNGs, panel size."""
    face_model: str = DEFAULT_FACE_MODEL
    resolution: str | int = "5k"
    sources: int = 5
    targets: int = 6
    patches: int | None = None
    rings: int = 6
    n_out: int = 4
    perf_frames: int = 30
    perf_kind: str = "dialogue"
    rot_deg: float = 10.0
    trans_mm: float = 10.0
    noise_mm: float = 0.1
    lam_reg: float = 35.0
    lam_o: float = 100.0
    max_iters: int = 20
    seed: int = 0
    ablations: tuple = ABLATIONS
    ablation_sources: int = 2
    ablation_targets: int = 2
    ablate_patches: tuple | None = None
    ablate_rings: tuple = (0, 2, 4, 6, 8)
    ablate_lam_o: tuple = (0.0, 25.0, 100.0, 500.0)
    ablate_shapes: tuple = (5, 7, 10, 15, 16)
    ablate_local_global: tuple = (3, 5, 7, 10, 15, 19)
    figures: bool = True
    figure_px: int = 300


PRESETS = {
    "tiny": dict(resolution="5k", sources=2, targets=2, patches=50, perf_frames=10, ablations=()),
    "default": {},
    "paper": dict(resolution="95k"),
}


def n_patches(cfg: Config, n_verts: int) -> int:
    """The patch count of ``cfg`` on a mesh of ``n_verts`` vertices (thesis 400; 100 on the 5k grid,
    where 400 patches would leave cores of about 12 vertices)."""
    return cfg.patches if cfg.patches is not None else (100 if n_verts < 20000 else 400)


def ablation_patch_counts(cfg: Config, n_verts: int) -> tuple:
    if cfg.ablate_patches is not None:
        return tuple(cfg.ablate_patches)
    return (25, 50, 100, 200) if n_verts < 20000 else (50, 100, 200, 400)


# ------------------------------------------------------------------------------------------------ data

class Data(NamedTuple):
    """Shared data: ``topology``; ``uv`` (V, 2); ``faces`` (F, 3); ``region`` (V,) bool, where errors are
    measured (the face model's ``region_name`` region); ``labels`` (V,) int into ``regions``, the names
    of :data:`REGIONS` this model has in ``region``; ``rigid_weights`` (V,), the Kabsch weights all
    methods start from; ``S`` (I_s, 20, V, 3) and ``T`` (I_t, 20, V, 3) float32 mm, the rigs of the
    sources and targets; ``idents``: the identity batch (sources first, then targets); ``fm``: the face
    model."""
    topology: object
    uv: np.ndarray
    faces: np.ndarray
    region: np.ndarray
    labels: np.ndarray
    rigid_weights: np.ndarray
    S: np.ndarray
    T: np.ndarray
    idents: dict
    fm: object
    region_name: str
    regions: tuple


def character_mesh(fm, resolution):
    """The characters' topology: SynthFaceDB's grid ``fm.mesh(resolution)``; ICT's skin cut to its
    ``"skin"`` region (the mouth and eye sockets, inside the head, left out as a capture sees the face)
    at about ``resolution`` vertices (:func:`experiments.registration.template_mesh`; the 5k grid's 5,016
    against about 5,000), so both models run at comparable sizes."""
    if fm.name == "synthfaces":
        return fm.mesh(resolution)
    n = RESOLUTIONS.get(resolution, resolution)
    if isinstance(n, bool) or not isinstance(n, (int, np.integer)):
        raise ValueError(f"resolution must be one of {sorted(RESOLUTIONS)} or a vertex count, got {resolution!r}")
    return template_mesh(fm, int(n))


def rig_weights(fm) -> np.ndarray:
    """The rig's blendweights (20, E) over ``fm``'s expressions: :data:`RIG_EXPRESSIONS` by SynthFaceDB's
    names (``fm.blendweights``: one-hot on SynthFaceDB, ICT's shapes through its ``SYNTHFACES_MAP``), so
    every model's rig holds the same expressions, neutral first, and the performances, SynthFaceDB's
    blendweight animations, map onto the same shapes (:func:`performance_frames`)."""
    return np.stack([np.asarray(fm.blendweights(e), np.float32) for e in RIG_EXPRESSIONS])


def make_data(cfg: Config) -> Data:
    """Sample ``cfg.sources + cfg.targets`` distinct identities from ``cfg.seed`` and evaluate their rigs."""
    if cfg.sources < 1 or cfg.targets < 1:
        raise ValueError(f"need at least one source and one target, got {cfg.sources} and {cfg.targets}")
    if cfg.face_model not in FACE_MODELS:
        raise ValueError(f"face_model must be one of {FACE_MODELS}, got {cfg.face_model!r}")
    fm = get_face_model(cfg.face_model)
    if not fm.has_skull or not hasattr(fm, "stable_weights"):
        raise ValueError(f"face model {fm.name!r} needs a skull and a stable_weights method")
    top = character_mesh(fm, cfg.resolution)
    uv = np.asarray(top.uv)
    region_name = ERROR_REGION.get(fm.name, "face")
    region = np.asarray(fm.region(region_name, uv), bool)
    labels, regions = _labels(fm, uv, region)
    ids = training_data.sample_identities(fm, jax.random.PRNGKey(cfg.seed), cfg.sources + cfg.targets)
    data = Data(top, uv, np.asarray(top.faces), region, labels,
                np.asarray(fm.stable_weights(uv, forehead=0.0, nose_bridge=0.0, cheekbones=0.0), np.float32),
                None, None, ids, fm, region_name, regions)
    shapes = _faces(data, rig_weights(fm))
    return data._replace(S=shapes[:cfg.sources], T=shapes[cfg.sources:])


def _labels(fm, uv, region) -> tuple[np.ndarray, tuple]:
    """Region index (V,) of every vertex into the returned names: ``"skin"`` (0, where no other region
    claims it), then each of :data:`REGIONS` that ``fm`` names and that has vertices in ``region`` (a
    region the model lacks, or one outside the error region, is left out rather than reported empty)."""
    labels = np.zeros(len(uv), np.int32)
    names = [REGIONS[0]]
    for name in REGIONS[1:]:
        if name not in fm.regions:
            continue
        mask = np.asarray(fm.region(name, uv), bool)
        if (mask & region).any():
            labels[mask] = len(names)
            names.append(name)
    return labels, tuple(names)


def _ident(data: Data, i: int) -> dict:
    return jax.tree.map(lambda a: a[i], data.idents)


def skull(data: Data, who: str, i: int):
    """The cranium mesh of source or target ``i`` (``who`` ``"source"`` / ``"target"``)."""
    k = i if who == "source" else data.S.shape[0] + i
    return synth_regions.skull_mesh(_ident(data, k), data.topology, data.fm)


def _noise(cfg: Config, shape, *tag) -> np.ndarray:
    return np.random.default_rng([cfg.seed, *tag]).normal(0.0, cfg.noise_mm, shape).astype(np.float32)


def leave_out_frames(data: Data, cfg: Config, s: int, shapes) -> tuple[np.ndarray, np.ndarray]:
    """Source frames of source ``s``'s rig shapes ``shapes`` (n,): ``(X, clean)``, both (n, V, 3) mm;
    ``clean`` carries a random rigid motion (one draw per source and shape, the same whatever the
    target), ``X`` adds the noise."""
    X, clean = [], []
    for h in np.asarray(shapes).tolist():
        key = jax.random.fold_in(jax.random.fold_in(jax.random.PRNGKey(cfg.seed + 1), s), h)
        rv, tt = perf.head_motion(key, 1, max_rotation_deg=cfg.rot_deg, max_translation_mm=cfg.trans_mm)
        c = np.asarray(perf.apply_rigid(data.S[s, h], rv[0], tt[0]), np.float32)
        clean.append(c)
        X.append(c + _noise(cfg, c.shape, 1, s, h))
    return np.stack(X), np.stack(clean)


def _faces(data: Data, b: np.ndarray) -> np.ndarray:
    """Every identity (sources, then targets) under the model's blendweights ``b`` (n, E): (I, n, V, 3)
    float32 mm. Evaluated in zero-padded chunks of the rig's size, so the surface compiled for the rigs
    is reused."""
    return training_data.surfaces_of_all(data.fm, data.idents, data.uv, b, chunk=RIG).astype(np.float32)


def performance_frames(data: Data, cfg: Config, s: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Source ``s``'s performance: ``(b (F, E) the model's blendweights, X (F, V, 3) source frames with
    head motion and noise, G (I_t, F, V, 3) the ground truth of every target, canonical frame)``. The
    performance is SynthFaceDB's (F, 24) animation mapped to the model's weights
    (:func:`facejax.synth.training_data.performance_weights`: unchanged on SynthFaceDB, ICT's
    ``from_synthfaces``), the map :func:`rig_weights` uses, so a frame with one expression at full
    strength is that rig shape."""
    b = training_data.performance_weights(data.fm, jax.random.fold_in(jax.random.PRNGKey(cfg.seed + 2), s),
                                          cfg.perf_frames, cfg.perf_kind)
    rv, tt = perf.head_motion(jax.random.fold_in(jax.random.PRNGKey(cfg.seed + 3), s), cfg.perf_frames,
                              max_rotation_deg=cfg.rot_deg, max_translation_mm=cfg.trans_mm)
    allf = _faces(data, np.asarray(b))
    X = np.asarray(perf.apply_rigid(allf[s], rv, tt), np.float32)
    return np.asarray(b), X + _noise(cfg, X.shape, 2, s), allf[data.S.shape[0]:]


# ---------------------------------------------------------------------------------------------- models

class SourceModels(NamedTuple):
    """A source rig ``shapes`` (N, V, 3) prepared for every method: the patch model, its factored
    patch-fit ``system`` (Eq. 4.10 weights), the global rig, and (ALM-coefficient transfer only) its ALM."""
    shapes: np.ndarray
    patch: pf.PatchModel
    system: pf.PatchFitSystem
    global_rig: rb.GlobalBlendshapes
    alm: _alm.ALM | None


class TargetModels(NamedTuple):
    """A target rig ``shapes`` (N, V, 3) with its patch model and ALM (None without a skull)."""
    shapes: np.ndarray
    patch: pf.PatchModel
    alm: _alm.ALM | None


def source_models(S: np.ndarray, layout, *, lam_reg: float = 35.0, lam_o: float = 100.0,
                  skull_mesh=None, faces=None) -> SourceModels:
    """Everything that depends on the source rig ``S (N, V, 3)`` only (skull: build its ALM too)."""
    patch = pf.build_patch_blendshape_model(S, layout)
    system = pf.prepare_fit(patch, lam_reg=lam_reg, lam_o=lam_o)
    a = None if skull_mesh is None else _alm.build_alm(S, layout, faces, skull_mesh)
    return SourceModels(S, patch, system, rb.build_global_blendshapes(S, lam_reg), a)


def target_models(T: np.ndarray, layout, faces, skull_mesh) -> TargetModels:
    """Everything that depends on the target rig ``T (N, V, 3)`` only (its ALM needs ``skull_mesh``)."""
    a = None if skull_mesh is None else _alm.build_alm(T, layout, faces, skull_mesh)
    return TargetModels(T, pf.build_patch_blendshape_model(T, layout), a)


def _stabilise(src: SourceModels, X: np.ndarray, w: np.ndarray) -> tuple[np.ndarray, pf.PatchFit]:
    """The frames (F, V, 3) moved into the source's canonical frame by the inverse of the patch fit's R."""
    fit = pf.fit_patch_blendshapes(src.patch, X, system=src.system, rigid_weights=w)
    R, t = np.asarray(fit.R), np.asarray(fit.t)
    return np.einsum("fvc,fcd->fvd", X - t[:, None], R), fit        # rows: R^T (x - t)


def alm_coefficient_transfer(src: SourceModels, tgt: TargetModels, X: np.ndarray, w: np.ndarray,
                             max_iters: int = 20) -> np.ndarray:
    """The ALM-coefficient ablation (thesis Fig. 4.16): fit the source ALM to the stabilised frames, copy each patch's
    rotation and weights to the target ALM and stitch. The rotation is copied about each patch's own
    rest centroid (the source patch's centroid displacement is kept), since the two characters' patches
    sit at different places: a rotation about the world origin would add ``(Q - I)(o_T - o_S)``. (F, V, 3)."""
    if src.alm is None or tgt.alm is None:
        raise ValueError("ALM-coefficient transfer needs source and target ALMs (skulls)")
    Z, _ = _stabilise(src, X, w)
    lay = src.patch.layout
    d = tgt.alm.centre - src.alm.centre                                        # (P, 3) o_T - o_S
    out = []
    for z in Z:
        p = _alm.fit_alm(src.alm, _patches.gather(lay, jnp.asarray(z)), max_iters=max_iters).params
        t = p.t + d - jnp.einsum("pij,pj->pi", p.Q, d)                       # t + (I - Q)(o_T - o_S)
        out.append(np.asarray(_alm.stitch(tgt.alm, p._replace(t=t))))
    return np.stack(out).astype(np.float32)


def retarget_methods(src: SourceModels, tgt: TargetModels, dt: rb.DeformationTransfer | None, X: np.ndarray,
                     w: np.ndarray, methods=METHODS, max_iters: int = 20) -> tuple[dict, dict]:
    """Retarget source frames ``X`` (F, V, 3) mm with every method in ``methods`` (see the module
    docstring; ``dt`` is the pair's prepared deformation transfer). Returns ({method: (F, V, 3)
    float32 mm in the target's canonical frame}, {method: wall seconds})."""
    rt = pipeline.Retargeter(src.patch.layout, src.patch, tgt.patch, src.system, tgt.alm)
    out, secs = {}, {}
    for m in methods:
        t0 = time.perf_counter()
        if m in ("ours", "ours_local"):
            # one batch for the whole clip: each batch shape compiles the fit again for every new system
            y = pipeline.retarget(rt, X, use_alm=m == "ours", max_iters=max_iters, rigid_weights=w,
                                  batch_size=max(16, len(X)))
        elif m == "global":
            y = rb.global_blendshape_retarget(src.global_rig, tgt.shapes, X, rigid_weights=w)
        elif m == "deformation":
            y = rb.apply_deformation_transfer(dt, X, rigid_weights=w)
        elif m == "delta":
            y = rb.delta_transfer(src.shapes[0], tgt.shapes[0], X, rigid_weights=w)
        elif m == "alm_coef":
            y = alm_coefficient_transfer(src, tgt, X, w, max_iters)
        elif m == REFERENCE:
            y = np.broadcast_to(tgt.shapes[0], X.shape)
        else:
            raise ValueError(f"unknown method {m!r}")
        out[m] = np.asarray(y, np.float32)
        secs[m] = time.perf_counter() - t0
    return out, secs


# ---------------------------------------------------------------------------------------------- errors

def region_errors(Y: np.ndarray, G: np.ndarray, region: np.ndarray) -> np.ndarray:
    """Per-vertex errors (F, V_region) mm of frames ``Y`` against ground truth ``G`` (F, V, 3)."""
    return np.asarray(ev.per_vertex_error(jnp.asarray(Y), jnp.asarray(G)))[:, region]


def summarise(err: np.ndarray, data: Data) -> dict:
    """mean / p95 / max (mm) over pooled errors (n, V_region), and the mean of each of ``data.regions``."""
    return ev.error_summary(err, data.labels[data.region], data.regions)


def cross_source_spread(outputs: list[np.ndarray], region: np.ndarray) -> float | None:
    """Mean over source pairs, frames and region vertices of the distance between the retargets of the
    same expression from different sources (each (F, V, 3)); None with fewer than two sources."""
    if len(outputs) < 2:
        return None
    d = [np.linalg.norm(a - b, axis=-1)[:, region].mean() for i, a in enumerate(outputs) for b in outputs[i + 1:]]
    return float(np.mean(d))


def jitter(Y: np.ndarray, G: np.ndarray, region: np.ndarray) -> float:
    """Mean norm (mm) of the second temporal difference of the error field ``Y - G`` (F, V, 3)."""
    if len(Y) < 3:
        return float("nan")
    e = (Y - G)[:, region]
    return float(np.linalg.norm(e[2:] - 2 * e[1:-1] + e[:-2], axis=-1).mean())


def ratio_to_best_baseline(summary: dict, key: str = "mean") -> dict:
    """``ours / min(baselines)`` of statistic ``key`` and which baseline is best."""
    best = min(BASELINES, key=lambda m: summary[m][key])
    return {"ratio": summary["ours"][key] / summary[best][key], "best_baseline": best,
            "ours": summary["ours"][key], "best": summary[best][key]}


# ---------------------------------------------------------------------------------------------- protocols

def run_leave_out(data: Data, cfg: Config, layout, sources, targets, methods=METHODS + (REFERENCE,), *,
                  lam_o: float | None = None, budget: int | None = None, keep: str = "first",
                  source_alm: bool = False, desc: str = "leave-out") -> dict:
    """Protocol A on the pairs ``sources x targets`` with one patch ``layout``.

    ``lam_o``: override of cfg.lam_o; ``budget``: keep only that many training shapes (per pair, by
    :func:`~facejax.retarget.evaluation.select_shapes_by_deformation` of both rigs); ``keep``:
    ``"first"`` keeps the outputs of the first pair, ``"all"`` of every pair; ``source_alm``: build
    source ALMs (ALM-coefficient transfer). Returns ``errors`` {method: pooled (n, V_region)},
    ``summary``, ``pairs`` (per-pair means), ``spread`` {method: cross-source spread}, ``outputs``
    {(s, t): {method: (n_out, V, 3)}, "gt": ..., "X": ...}, ``val`` {t: held-out indices},
    ``target_models`` {t: TargetModels on the whole training split} (when some pair used it),
    ``per_expression`` {expression: {"pairs": n, method: mean over those pairs}} and ``seconds_per_frame``
    (wall time including the per-pair jit compilation of the patch fit and deformation transfer)."""
    lam_o = cfg.lam_o if lam_o is None else lam_o
    w = data.rigid_weights
    errors = {m: [] for m in methods}
    spread_parts = {m: [] for m in methods}
    pairs, outputs, vals, secs, per_expr = [], {}, {}, {m: 0.0 for m in methods}, {}
    target_split_models = {}
    n_frames = 0
    skulls_t = {t: skull(data, "target", t) for t in targets}
    skulls_s = {s: skull(data, "source", s) for s in sources} if source_alm else {}
    bar = tqdm(total=len(sources) * len(targets), desc=desc, leave=False)
    for t in targets:
        train, val = ev.leave_out_split(RIG, cfg.n_out, cfg.seed + t)
        vals[t] = val
        per_target = {m: [] for m in methods}
        tgt_cache = {}
        for s in sources:
            idx = train
            if budget is not None:
                idx = train[ev.select_shapes_by_deformation(data.S[s, train], budget, data.T[t, train])]
            key = tuple(idx.tolist())
            if key not in tgt_cache:
                tgt_cache[key] = target_models(data.T[t, idx], layout, data.faces, skulls_t[t])
            tgt = tgt_cache[key]
            src = source_models(data.S[s, idx], layout, lam_reg=cfg.lam_reg, lam_o=lam_o,
                                skull_mesh=skulls_s.get(s), faces=data.faces)
            dt = rb.prepare_deformation_transfer(src.shapes[0], tgt.shapes[0], data.faces, anchor_weights=w) \
                if "deformation" in methods else None
            X, _ = leave_out_frames(data, cfg, s, val)
            G = data.T[t, val]
            Y, sec = retarget_methods(src, tgt, dt, X, w, methods, cfg.max_iters)
            row = {"source": s, "target": t, "held_out": [RIG_EXPRESSIONS[i] for i in val], "n_shapes": len(idx)}
            for m in methods:
                e = region_errors(Y[m], G, data.region)
                errors[m].append(e)
                per_target[m].append(Y[m])
                row[m] = float(e.mean())
                secs[m] += sec[m]
                for name, ek in zip(row["held_out"], e):
                    per_expr.setdefault(name, {k: [] for k in methods})[m].append(float(ek.mean()))
            pairs.append(row)
            n_frames += len(val)
            if keep == "all" or not outputs:
                outputs[(s, t)] = {**Y, "gt": G, "X": X}
            bar.update()
        for m in methods:
            spread_parts[m].append(cross_source_spread(per_target[m], data.region))
        if tuple(train.tolist()) in tgt_cache:
            target_split_models[t] = tgt_cache[tuple(train.tolist())]
    bar.close()
    errors = {m: np.concatenate(v) for m, v in errors.items()}
    spread = {m: (None if any(x is None for x in v) else float(np.mean(v))) for m, v in spread_parts.items()}
    return {"errors": errors, "summary": {m: summarise(e, data) for m, e in errors.items()}, "pairs": pairs,
            "spread": spread, "outputs": outputs, "val": vals, "target_models": target_split_models,
            "per_expression": {k: {"pairs": len(v[methods[0]]), **{m: float(np.mean(x)) for m, x in v.items()}}
                               for k, v in sorted(per_expr.items(),
                                                   key=lambda kv: RIG_EXPRESSIONS.index(kv[0]))},
            "seconds_per_frame": {m: v / max(n_frames, 1) for m, v in secs.items()}}


def run_performances(data: Data, cfg: Config, layout, sources, targets, methods=METHODS + (REFERENCE,)) -> dict:
    """Protocol B: each source's performance onto every target, models on every rig shape of ``data``.
    Returns ``summary`` {method: error summary plus ``jitter``}, ``pairs`` (per-pair means and jitter),
    ``seconds_per_frame`` and ``perfect_source`` {method: mean}: every target retargeted onto itself from
    its own ground-truth frames (its rig as the source; no noise, no motion) by ours, ours without the
    ALM and the global rig, i.e. what each method's use of the 20 rig shapes cannot represent of the
    performances, the floor under its row."""
    w = data.rigid_weights
    errors = {m: [] for m in methods}
    floor_methods = ("ours", "ours_local", "global")
    floor = {m: [] for m in floor_methods}
    pairs, secs, n_frames = [], {m: 0.0 for m in methods}, 0
    tgts = {t: target_models(data.T[t], layout, data.faces, skull(data, "target", t)) for t in targets}
    bar = tqdm(total=len(sources) * len(targets), desc="performances", leave=False)
    for s in sources:
        src = source_models(data.S[s], layout, lam_reg=cfg.lam_reg, lam_o=cfg.lam_o)
        _, X, G_all = performance_frames(data, cfg, s)
        for t in targets:
            dt = rb.prepare_deformation_transfer(src.shapes[0], tgts[t].shapes[0], data.faces, anchor_weights=w)
            Y, sec = retarget_methods(src, tgts[t], dt, X, w, methods, cfg.max_iters)
            row = {"source": s, "target": t}
            for m in methods:
                e = region_errors(Y[m], G_all[t], data.region)
                errors[m].append(e)
                row[m] = float(e.mean())
                row[f"{m}_jitter"] = jitter(Y[m], G_all[t], data.region)
                secs[m] += sec[m]
            pairs.append(row)
            n_frames += len(X)
            bar.update()
    bar.close()
    own = {t: source_models(data.T[t], layout, lam_reg=cfg.lam_reg, lam_o=cfg.lam_o) for t in targets}
    for s in tqdm(sources, desc="performances, perfect source", leave=False):
        G_all = performance_frames(data, cfg, s)[2]
        for t in targets:
            Y, _ = retarget_methods(own[t], tgts[t], None, G_all[t], w, floor_methods, cfg.max_iters)
            for m in floor_methods:
                floor[m].append(region_errors(Y[m], G_all[t], data.region))
    errors = {m: np.concatenate(v) for m, v in errors.items()}
    summary = {m: summarise(e, data) for m, e in errors.items()}
    for m in methods:
        summary[m]["jitter"] = float(np.nanmean([p[f"{m}_jitter"] for p in pairs]))
    return {"summary": summary, "pairs": pairs, "seconds_per_frame": {m: v / max(n_frames, 1) for m, v in secs.items()},
            "perfect_source": {m: float(np.concatenate(v).mean()) for m, v in floor.items()}}


# ---------------------------------------------------------------------------------------------- ablations

def _layout(data: Data, cfg: Config, patches: int, rings: int):
    """The shared patch layout, built on the first target's neutral (all characters share the grid)."""
    return _patches.build_patch_layout(data.T[0, 0], data.faces, patches, rings, seed=cfg.seed)


def _short(res: dict, methods) -> dict:
    return {m: {k: res["summary"][m][k] for k in ("mean", "p95")} for m in methods}


def ablate_patches(data, cfg, sources, targets) -> list[dict]:
    rows = []
    for P in ablation_patch_counts(cfg, len(data.uv)):
        lay = _layout(data, cfg, P, cfg.rings)
        res = run_leave_out(data, cfg, lay, sources, targets, ("ours", "ours_local"), desc=f"patches {P}")
        rows.append({"patches": int(P), "patches_actual": lay.n_patches, "mean_patch_size": float(lay.sizes.mean()),
                     **_short(res, ("ours", "ours_local"))})
    return rows


def ablate_rings(data, cfg, sources, targets) -> list[dict]:
    rows = []
    P = n_patches(cfg, len(data.uv))
    for R in cfg.ablate_rings:
        lay = _layout(data, cfg, P, R)
        res = run_leave_out(data, cfg, lay, sources, targets, ("ours", "ours_local"), desc=f"rings {R}")
        rows.append({"rings": int(R), "mean_patch_size": float(lay.sizes.mean()),
                     **_short(res, ("ours", "ours_local"))})
    return rows


def source_fit(src: SourceModels, X: np.ndarray, clean: np.ndarray, w: np.ndarray, region: np.ndarray) -> dict:
    """How well the source patch model explains source frames ``X`` (F, V, 3): ``fit_rms_mm`` (the
    per-patch data residual of Eq. 4.7), ``recon_mm`` (mean error of the blended model, moved by the
    fitted R, against the noise-free frames ``clean``) and ``disagreement_mm`` (RMS deviation of the
    patches from their vertex mean, over vertices in two or more patches: how far patches come apart)."""
    fit = pf.fit_patch_blendshapes(src.patch, X, system=src.system, rigid_weights=w)
    lay = src.patch.layout
    Xp = pf.evaluate_patches(src.patch, pf.transfer_coefficients(fit.alpha, src.system.gamma))   # (F, P, K, 3)
    Z = jax.vmap(lambda x: _patches.blend(lay, x))(Xp)
    recon = np.einsum("fvc,fdc->fvd", np.asarray(Z), np.asarray(fit.R)) + np.asarray(fit.t)[:, None]
    mean = jax.vmap(lambda x: _patches.gather(lay, _patches.blend(lay, x, "uniform")))(Xp)
    shared = _patches.gather(lay, jnp.asarray(_patches.coverage(lay) >= 2)) & lay.mask
    dev = np.asarray(jnp.sum((Xp - mean) ** 2, -1))[:, np.asarray(shared)]
    return {"fit_rms_mm": float(np.sqrt(np.mean(np.asarray(fit.fit_rms_mm) ** 2))),
            "recon_mm": float(np.linalg.norm(recon - clean, axis=-1)[:, region].mean()),
            "disagreement_mm": float(np.sqrt(dev.mean())) if dev.size else 0.0}


def ablate_lam_o(data, cfg, sources, targets, layout) -> list[dict]:
    rows = []
    for lo in cfg.ablate_lam_o:
        res = run_leave_out(data, cfg, layout, sources, targets, ("ours_local", "ours"), lam_o=lo, desc=f"lam_o {lo:g}")
        fits = []
        for s in sources:
            train, val = ev.leave_out_split(RIG, cfg.n_out, cfg.seed + targets[0])
            src = source_models(data.S[s, train], layout, lam_reg=cfg.lam_reg, lam_o=lo)
            X, clean = leave_out_frames(data, cfg, s, val)
            fits.append(source_fit(src, X, clean, data.rigid_weights, data.region))
        rows.append({"lam_o": float(lo), **{k: float(np.mean([f[k] for f in fits])) for k in fits[0]},
                     **_short(res, ("ours_local", "ours"))})
    return rows


def ablate_shapes(data, cfg, sources, targets, layout) -> list[dict]:
    """Shape budgets (at most the training-set size); errors against the ground truth and against the
    result with every training shape (the thesis's "error vs the 20-shape result")."""
    n_train = RIG - cfg.n_out
    budgets = sorted({min(int(b), n_train) for b in cfg.ablate_shapes} | {n_train})
    full = run_leave_out(data, cfg, layout, sources, targets, ("ours",), keep="all", desc="shapes full")
    rows = []
    for b in budgets:
        res = full if b == n_train else run_leave_out(data, cfg, layout, sources, targets, ("ours",), budget=b,
                                                      keep="all", desc=f"shapes {b}")
        vs_full = [np.linalg.norm(res["outputs"][k]["ours"] - full["outputs"][k]["ours"], axis=-1)[:, data.region]
                   for k in full["outputs"]]
        rows.append({"shapes": b, "requested": b in cfg.ablate_shapes, **_short(res, ("ours",)),
                     "vs_full_mean": float(np.concatenate(vs_full).mean())})
    return rows


def target_rig_fit(data: Data, cfg: Config, layout, targets, lam_reg_ls: float = 1e-3,
                   target_split_models: dict | None = None) -> dict:
    """Protocol A with a perfect source: each target's own rig (its training shapes) fitted to its
    held-out shapes directly (canonical frame, no noise, no motion) and evaluated on the target's
    patches, i.e. the target retargeted onto itself. What is left is, up to the fit's regularisers
    (hence the least-squares row), what the rig's patch shapes cannot represent.

    ``thesis``: with the thesis's weights (``ours`` with the ALM step, ``ours_local`` without);
    ``least_squares``: per-patch least squares (λ_O = 0, a ridge of ``lam_reg_ls`` for conditioning),
    stitched as usual. ``target_split_models`` {t: TargetModels of the split's training shapes} (from
    :func:`run_leave_out`) are reused instead of built again. Returns {"thesis": {method: mean},
    "least_squares": mean, "per_expression": {expression: {"thesis": mean, "least_squares": mean}}}
    (mm, face region)."""
    w = data.rigid_weights
    err = {"ours": [], "ours_local": [], "least_squares": []}
    per_expr = {}
    for t in targets:
        train, val = ev.leave_out_split(RIG, cfg.n_out, cfg.seed + t)
        G = data.T[t, val]
        tgt = (target_split_models or {}).get(t)
        if tgt is None:
            tgt = target_models(data.T[t, train], layout, data.faces, skull(data, "target", t))
        own = source_models(data.T[t, train], layout, lam_reg=cfg.lam_reg, lam_o=cfg.lam_o)
        Y, _ = retarget_methods(own, tgt, None, G, w, ("ours", "ours_local"), cfg.max_iters)
        plain = source_models(data.T[t, train], layout, lam_reg=lam_reg_ls, lam_o=0.0)
        Y["least_squares"] = retarget_methods(plain, tgt, None, G, w, ("ours_local",),
                                              cfg.max_iters)[0]["ours_local"]
        for m in err:
            e = region_errors(Y[m], G, data.region)
            err[m].append(e)
            for i, ek in zip(val, e):
                per_expr.setdefault(RIG_EXPRESSIONS[i], {k: [] for k in err})[m].append(float(ek.mean()))
    mean = {m: float(np.concatenate(v).mean()) for m, v in err.items()}
    per_expr = {k: {"thesis": float(np.mean(v["ours_local"])), "least_squares": float(np.mean(v["least_squares"]))}
                for k, v in sorted(per_expr.items(), key=lambda kv: RIG_EXPRESSIONS.index(kv[0]))}
    return {"thesis": {"ours": mean["ours"], "ours_local": mean["ours_local"]},
            "least_squares": mean["least_squares"], "per_expression": per_expr}


def local_vs_global(data, cfg, sources, layout) -> list[dict]:
    """Reconstruct each held-out source shape (the first target's split) with ``K`` shapes chosen from the
    other 19 (neutral included): the local patch model (fit + blend) vs the global rig (fit), each moved
    by its fitted R and compared with the noise-free frame. Mean error (mm) over the face region."""
    _, val = ev.leave_out_split(RIG, cfg.n_out, cfg.seed)
    w = data.rigid_weights
    acc = {K: {"local": [], "global": []} for K in cfg.ablate_local_global}
    jobs = [(s, h) for s in sources for h in val.tolist()]
    for s, h in tqdm(jobs, desc="local vs global", leave=False):
        pool = np.array([i for i in range(RIG) if i != h])
        X, clean = leave_out_frames(data, cfg, s, [h])
        for K in cfg.ablate_local_global:
            idx = pool[ev.select_shapes_by_deformation(data.S[s, pool], min(int(K), len(pool)))]
            src = source_models(data.S[s, idx], layout, lam_reg=cfg.lam_reg, lam_o=cfg.lam_o)
            acc[K]["local"].append(source_fit(src, X, clean, w, data.region)["recon_mm"])
            g = rb.global_blendshape_fit(src.global_rig, X, rigid_weights=w)
            model = np.asarray(src.global_rig.neutral) + np.einsum("fb,bvc->fvc", np.asarray(g.alpha),
                                                                  np.asarray(src.global_rig.deltas))
            recon = np.einsum("fvc,fdc->fvd", model, np.asarray(g.R)) + np.asarray(g.t)[:, None]
            acc[K]["global"].append(float(np.linalg.norm(recon - clean, axis=-1)[:, data.region].mean()))
    return [{"shapes": int(K), "local_mean": float(np.mean(v["local"])), "global_mean": float(np.mean(v["global"]))}
            for K, v in acc.items()]


def ablate_rigid(data, cfg, sources, targets, layout) -> dict:
    res = run_leave_out(data, cfg, layout, sources, targets, ("ours", "alm_coef"), source_alm=True, desc="rigid")
    return {m: {**res["summary"][m], "spread": res["spread"][m]} for m in ("ours", "alm_coef")}


# ---------------------------------------------------------------------------------------------- figures

def _vmax(errors) -> float:
    top = max(float(np.percentile(e, 99)) for e in errors)
    steps = np.array([1.0, 2.0, 2.5, 5.0, 10.0]) * 10.0 ** np.floor(np.log10(max(top, 1e-3)))
    return float(steps[np.argmax(steps >= top)])


# frontal view of the face region; reversed magma: low error light, so the shading stays readable
VIEW = dict(fov_deg=17.0, center=(0.0, -5.0, 0.0), light=(0.2, 0.3, 1.0))
CMAP = "magma_r"


def view(data: Data) -> dict:
    """The figures' camera: :data:`VIEW` on SynthFaceDB; on another model, centred on the error region of
    the first target's neutral, its height filling the frame as SynthFaceDB's face fills :data:`VIEW`'s
    (1.2 x its half-height at the preview's 700 mm)."""
    if data.fm.name == "synthfaces":
        return VIEW
    x = data.T[0, 0][data.region]
    lo, hi = x.min(0), x.max(0)
    half = 0.5 * max(hi[0] - lo[0], hi[1] - lo[1])
    return {**VIEW, "center": (float(0.5 * (lo[0] + hi[0])), float(0.5 * (lo[1] + hi[1])), 0.0),
            "fov_deg": float(2 * np.degrees(np.arctan(1.2 * half / 700.0)))}


def heatmap(path: Path, data: Data, mesh: np.ndarray, errors: dict, title: str, size: int = 300) -> float:
    """Render the ground-truth target ``mesh`` (V, 3) once per method of ``errors`` ({method: (V,) mm}),
    coloured by that method's error (grey outside the face region) on one linear colour scale from 0 to
    a round number above every method's 99th percentile; writes a PNG and returns that maximum (mm)."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.cm import ScalarMappable
    from matplotlib.colors import Normalize

    from facejax.render import preview

    vmax = _vmax([e[data.region] for e in errors.values()])
    cols = len(errors)
    fig, axes = plt.subplots(1, cols, figsize=(2.7 * cols + 1.0, 3.4), squeeze=False)
    for ax, (m, e) in zip(axes[0], errors.items()):
        albedo = np.where(data.region[:, None], ev.error_heatmap_colors(e, vmax, CMAP), 0.35)
        img = preview.render(mesh, data.faces, albedo, size=size, **view(data))
        ax.imshow(preview.to_srgb(img))
        ax.axis("off")
        ax.set_title(f"{LABELS[m].split(' (')[0]}\nmean {e[data.region].mean():.2f} mm", fontsize=9)
    fig.colorbar(ScalarMappable(Normalize(0.0, vmax), matplotlib.colormaps[CMAP]), ax=axes.ravel().tolist(),
                 shrink=0.8, extend="max", label="per-vertex error (mm)")
    fig.suptitle(title, fontsize=10)
    fig.savefig(path, dpi=110, bbox_inches="tight")
    plt.close(fig)
    return vmax


def strip(path: Path, data: Data, source_frame: np.ndarray, outputs: dict, gt: np.ndarray, title: str,
          size: int = 300) -> None:
    """Shaded meshes side by side: the source frame (as given: head motion and noise), every method's
    retarget, the ground truth, and our error map."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from facejax.render import preview

    cam = view(data)
    render = lambda v, a=None: preview.to_srgb(preview.render(v, data.faces, a, size=size, **cam))
    e = np.linalg.norm(outputs["ours"] - gt, axis=-1)
    vmax = _vmax([e[data.region]])
    panels = [("source frame (input)", render(source_frame))]
    panels += [(LABELS[m].split(" (")[0], render(outputs[m])) for m in METHODS]
    panels += [("ground truth", render(gt)),
               (f"ours: error (0-{vmax:g} mm)",
                render(gt, np.where(data.region[:, None], ev.error_heatmap_colors(e, vmax, CMAP), 0.35)))]
    fig, axes = plt.subplots(1, len(panels), figsize=(2.6 * len(panels), 3.2))
    for ax, (name, img) in zip(axes, panels):
        ax.imshow(img)
        ax.axis("off")
        ax.set_title(name, fontsize=8)
    fig.suptitle(title, fontsize=10)
    fig.savefig(path, dpi=110, bbox_inches="tight")
    plt.close(fig)


# ---------------------------------------------------------------------------------------------- tables

def _region_cells(s: dict, names) -> str:
    return " | ".join(f"{s['regions'].get(r, float('nan')):.3f}" for r in names)


def _f(x, spec=".3f"):
    return "–" if x is None or (isinstance(x, float) and not np.isfinite(x)) else format(x, spec)


def _target_rig_lines(a: dict, r: dict) -> list[str]:
    """Protocol A with a perfect source (:func:`target_rig_fit`), beside the figure."""
    f = a.get("target_rig_fit")
    if not f:
        return []
    goal = ISSUE_RATIO * r["best"]
    worst = max(f["per_expression"], key=lambda k: f["per_expression"][k]["thesis"])
    return [f"A perfect source (each target retargeted onto itself from its held-out shapes, no noise or motion) "
            f"leaves {f['thesis']['ours_local']:.3f} mm with the thesis's weights ({f['thesis']['ours']:.3f} mm "
            f"with the ALM step; {f['least_squares']:.3f} mm as plain per-patch least squares; worst held-out "
            f"expression {worst}, {f['per_expression'][worst]['thesis']:.3f} mm), against {goal:.3f} mm = "
            f"{ISSUE_RATIO} x {r['best_baseline']} needed: "
            + ("out of reach of the rig's patch shapes, not of the transfer."
               if min(f["least_squares"], *f["thesis"].values()) > goal else "within the rig's reach.")]


def tables(res: dict) -> str:
    """The Markdown report of a :func:`run` result."""
    c, a, b = res["config"], res["leave_out"], res.get("performances")
    names = c["regions"]
    missing = [r for r in REGIONS if r not in names]
    L = [f"{MODEL_NAMES.get(c['face_model'], c['face_model'])} retargeting (--face-model {c['face_model']}), "
         f"{c['vertices']} vertices, {c['patches_actual']} patches, {c['rings']} rings; "
         f"{c['sources']} sources x {c['targets']} targets; errors over the model's {c['error_region']!r} region "
         f"(mm), pooled over frames"
         + (f"; no {' or '.join(repr(r) for r in missing)} column: the model has no such region on its mesh's "
            f"error region (skin is the rest)." if missing else "."),
         "", f"Thesis: {THESIS['main']}.", "",
         f"### (a) Leave-out: {c['n_out']} held-out shapes per target split, models from {RIG - c['n_out']} shapes",
         "", f"| method | mean | p95 | {' | '.join(names)} | cross-source spread |",
         "|---|---|---|" + "---|" * len(names) + "---|"]
    for m in METHODS + (REFERENCE,):
        s = a["summary"][m]
        L.append(f"| {LABELS[m]} | {s['mean']:.3f} | {s['p95']:.3f} | {_region_cells(s, names)} | "
                 f"{_f(a['spread'][m])} |")
    L += ["", "Per held-out expression (mean over the pairs that hold it out):", "",
          "| expression | pairs | " + " | ".join(METHODS) + " |", "|---|---|" + "---|" * len(METHODS)]
    for name, v in a["per_expression"].items():
        L.append(f"| {name} | {v['pairs']} | " + " | ".join(f"{v[m]:.3f}" for m in METHODS) + " |")
    r = a["ratio"]
    L += ["", f"ours / best baseline ({r['best_baseline']}), mean: **{r['ratio']:.2f}x** (issue 6 asks <= "
          f"{ISSUE_RATIO}x: {'met' if r['ratio'] <= ISSUE_RATIO else 'not met'}); p95: {a['ratio_p95']['ratio']:.2f}x "
          f"(best {a['ratio_p95']['best_baseline']}).",
          f"Held-out shapes per target: " + "; ".join(f"t{t}: {', '.join(v)}" for t, v in a["held_out"].items()) + ".",
          f"Ours on 4 training shapes (first pair, same noise and motion): mean {a['training']['ours']:.3f} mm, "
          f"local only {a['training']['ours_local']:.3f} mm, target neutral {a['training']['neutral']:.3f} mm "
          f"(thesis weights λ_Reg = {c['lam_reg']:g}, λ_O = {c['lam_o']:g}).",
          *_target_rig_lines(a, r),
          "Wall seconds per frame (including each pair's jit compilation of the patch fit and deformation "
          "transfer, whose factors are static jit data): "
          + ", ".join(f"{m} {a['seconds_per_frame'][m]:.3f}" for m in METHODS) + "."]
    if b:
        L += ["", f"### (b) Performances: {c['perf_frames']} frames of '{c['perf_kind']}' per pair, models on all "
              f"{RIG} shapes", "", f"| method | mean | p95 | {' | '.join(names)} | jitter |",
              "|---|---|---|" + "---|" * len(names) + "---|"]
        for m in METHODS + (REFERENCE,):
            s = b["summary"][m]
            L.append(f"| {LABELS[m]} | {s['mean']:.3f} | {s['p95']:.3f} | {_region_cells(s, names)} | "
                     f"{_f(s['jitter'])} |")
        r = b["ratio"]
        L += ["", f"ours / best baseline ({r['best_baseline']}), mean: **{r['ratio']:.2f}x** (issue 21 asks <= "
              f"{ISSUE_RATIO}x on performances: {'met' if r['ratio'] <= ISSUE_RATIO else 'not met'}); "
              "wall seconds per frame (as in (a)): "
              + ", ".join(f"{m} {b['seconds_per_frame'][m]:.3f}" for m in METHODS) + "."]
        if "perfect_source" in b:
            f = b["perfect_source"]
            L.append(f"A perfect source (each target retargeted onto itself from its true frames, no noise or "
                     f"motion) leaves: ours {f['ours']:.3f} mm, local only {f['ours_local']:.3f}, global rig "
                     f"{f['global']:.3f}; the ratio of those floors, ours / global, is "
                     f"{f['ours'] / f['global']:.2f}x.")
    ab = res.get("ablations", {})
    if ab:
        L += ["", f"### Ablations (protocol A, {c['ablation_pairs']} pairs)"]
    if "alm" in ab:
        L += ["", f"**ALM step** (all pairs of (a)). Thesis: {THESIS['alm']}.", "",
              "| | mean | p95 | cross-source spread |", "|---|---|---|---|"]
        for m, s in ab["alm"].items():
            L.append(f"| {LABELS[m]} | {s['mean']:.3f} | {s['p95']:.3f} | {_f(s['spread'])} |")
    if "patches" in ab:
        L += ["", f"**Patch count** ({c['rings']} rings). Thesis: {THESIS['patches']}.", "",
              "| patches (built) | mean patch size | ours mean | ours p95 | local-only mean |", "|---|---|---|---|---|"]
        for r in ab["patches"]:
            L.append(f"| {r['patches']} ({r['patches_actual']}) | {r['mean_patch_size']:.0f} | "
                     f"{r['ours']['mean']:.3f} | {r['ours']['p95']:.3f} | {r['ours_local']['mean']:.3f} |")
    if "rings" in ab:
        L += ["", f"**Overlap rings** ({c['patches_actual']} patches). Thesis: {THESIS['rings']}.", "",
              "| rings | mean patch size | ours mean | ours p95 | local-only mean |", "|---|---|---|---|---|"]
        for r in ab["rings"]:
            L.append(f"| {r['rings']} | {r['mean_patch_size']:.0f} | {r['ours']['mean']:.3f} | "
                     f"{r['ours']['p95']:.3f} | {r['ours_local']['mean']:.3f} |")
    if "lam_o" in ab:
        L += ["", f"**λ_O**. Thesis: {THESIS['lam_o']}.", "",
              "| λ_O | source fit RMS (per patch) | source reconstruction mean | patch disagreement RMS | "
              "local-only retarget mean | two-step retarget mean |", "|---|---|---|---|---|---|"]
        for r in ab["lam_o"]:
            L.append(f"| {r['lam_o']:g} | {r['fit_rms_mm']:.3f} | {r['recon_mm']:.3f} | {r['disagreement_mm']:.3f} | "
                     f"{r['ours_local']['mean']:.3f} | {r['ours']['mean']:.3f} |")
    if "shapes" in ab:
        L += ["", f"**Shape count** (kept by deformation energy from the {RIG - c['n_out']} training shapes; "
              f"20 is impossible with {c['n_out']} held out). Thesis: {THESIS['shapes']}.", "",
              "| shapes | ours mean | ours p95 | vs the all-training-shapes result |", "|---|---|---|---|"]
        for r in ab["shapes"]:
            L.append(f"| {r['shapes']} | {r['ours']['mean']:.3f} | {r['ours']['p95']:.3f} | {r['vs_full_mean']:.3f} |")
    if "local_vs_global" in ab:
        L += ["", f"**Local vs global shape count**: reconstructing a held-out source shape with K shapes of the "
              f"other 19. Thesis: {THESIS['local_vs_global']}.", "", "| K | local patch model mean | global rig mean |",
              "|---|---|---|"]
        rows = {r["shapes"]: r for r in ab["local_vs_global"]}
        for r in ab["local_vs_global"]:
            L.append(f"| {r['shapes']} | {r['local_mean']:.3f} | {r['global_mean']:.3f} |")
        if 7 in rows and 19 in rows:
            better = "local" if rows[7]["local_mean"] < rows[19]["global_mean"] else "global"
            L += ["", f"Local with 7 shapes: {rows[7]['local_mean']:.3f} mm; global with 19: "
                  f"{rows[19]['global_mean']:.3f} mm ({better} better)."]
    if "rigid" in ab:
        L += ["", f"**Rigid motion kept in the blendshapes vs separated**. Thesis: {THESIS['rigid']}.", "",
              "| method | mean | p95 | cross-source spread |", "|---|---|---|---|"]
        for m, s in ab["rigid"].items():
            L.append(f"| {LABELS[m]} | {s['mean']:.3f} | {s['p95']:.3f} | {_f(s['spread'])} |")
    if "figures" in res:
        f = res["figures"]
        L += ["", f"Figures: heatmap.png and strip.png show held-out '{f['expression']}' of source {f['source']} -> "
              f"target {f['target']}, the first pair's held-out shape with the most target motion (a fixed rule, "
              f"not a typical case: see the per-expression table)."]
    L += ["", f"Wall time: " + ", ".join(f"{k} {v:.0f} s" for k, v in res["seconds"].items()) + "."]
    return "\n".join(L)


# ---------------------------------------------------------------------------------------------- driver

def run(cfg: Config, out: Path | None = None, performances: bool = True) -> dict:
    """The whole experiment for ``cfg``: a JSON-friendly result dict (figures and files when ``out``)."""
    unknown = set(cfg.ablations) - set(ABLATIONS)
    if unknown:
        raise ValueError(f"unknown ablations {sorted(unknown)}; expected a subset of {ABLATIONS}")
    if cfg.ablations and (cfg.ablation_sources < 1 or cfg.ablation_targets < 1):
        raise ValueError(f"ablations need ablation_sources and ablation_targets >= 1, got "
                         f"{cfg.ablation_sources} and {cfg.ablation_targets}")
    if cfg.perf_frames < 0 or cfg.noise_mm < 0 or cfg.rot_deg < 0 or cfg.trans_mm < 0:
        raise ValueError(f"perf_frames, noise_mm, rot_deg and trans_mm must be >= 0, got {cfg.perf_frames}, "
                         f"{cfg.noise_mm}, {cfg.rot_deg} and {cfg.trans_mm}")
    timer = {}
    t0 = time.perf_counter()
    data = make_data(cfg)
    V = len(data.uv)
    layout = _layout(data, cfg, n_patches(cfg, V), cfg.rings)
    timer["data"] = time.perf_counter() - t0
    sources, targets = list(range(cfg.sources)), list(range(cfg.targets))

    t0 = time.perf_counter()
    lo = run_leave_out(data, cfg, layout, sources, targets)
    (s0, t0_), first = next(iter(lo["outputs"].items()))
    # ours on training shapes of the first pair: close to the target shapes (up to the regularisers)
    train, _ = ev.leave_out_split(RIG, cfg.n_out, cfg.seed + t0_)
    tr = train[1:5]
    src = source_models(data.S[s0, train], layout, lam_reg=cfg.lam_reg, lam_o=cfg.lam_o)
    tgt = target_models(data.T[t0_, train], layout, data.faces, skull(data, "target", t0_))
    Xtr, _ = leave_out_frames(data, cfg, s0, tr)
    Ytr, _ = retarget_methods(src, tgt, None, Xtr, data.rigid_weights, ("ours", "ours_local", REFERENCE),
                              cfg.max_iters)
    training = {m: float(region_errors(Ytr[m], data.T[t0_, tr], data.region).mean()) for m in Ytr}
    timer["leave_out"] = time.perf_counter() - t0
    leave_out = {"summary": lo["summary"], "spread": lo["spread"], "ratio": ratio_to_best_baseline(lo["summary"]),
                 "ratio_p95": ratio_to_best_baseline(lo["summary"], "p95"), "pairs": lo["pairs"],
                 "held_out": {str(t): [RIG_EXPRESSIONS[i] for i in v] for t, v in lo["val"].items()},
                 "per_expression": lo["per_expression"],
                 "training": training, "training_shapes": [RIG_EXPRESSIONS[i] for i in tr],
                 "target_rig_fit": target_rig_fit(data, cfg, layout, targets,
                                                  target_split_models=lo["target_models"]),
                 "seconds_per_frame": lo["seconds_per_frame"]}
    res = {"config": {**asdict(cfg), "vertices": V, "patches_actual": layout.n_patches,
                      "error_region": data.region_name, "error_region_vertices": int(data.region.sum()),
                      "regions": list(data.regions),
                      "mean_patch_size": float(layout.sizes.mean()),
                      "ablation_pairs": len(sources[:cfg.ablation_sources]) * len(targets[:cfg.ablation_targets])},
           "labels": LABELS, "thesis": THESIS, "leave_out": leave_out}

    if performances and cfg.perf_frames > 0:
        t0 = time.perf_counter()
        pb = run_performances(data, cfg, layout, sources, targets)
        pb["ratio"] = ratio_to_best_baseline(pb["summary"])
        res["performances"] = pb
        timer["performances"] = time.perf_counter() - t0

    abl = {"alm": {m: {"mean": lo["summary"][m]["mean"], "p95": lo["summary"][m]["p95"], "spread": lo["spread"][m]}
                   for m in ("ours", "ours_local")}}
    a_src, a_tgt = sources[:cfg.ablation_sources], targets[:cfg.ablation_targets]
    steps = {"patches": lambda: ablate_patches(data, cfg, a_src, a_tgt),
             "rings": lambda: ablate_rings(data, cfg, a_src, a_tgt),
             "lam_o": lambda: ablate_lam_o(data, cfg, a_src, a_tgt, layout),
             "shapes": lambda: ablate_shapes(data, cfg, a_src, a_tgt, layout),
             "local_vs_global": lambda: local_vs_global(data, cfg, a_src, layout),
             "rigid": lambda: ablate_rigid(data, cfg, a_src, a_tgt, layout)}
    for name in cfg.ablations:
        t0 = time.perf_counter()
        abl[name] = steps[name]()
        timer[f"ablation_{name}"] = time.perf_counter() - t0
    res["ablations"] = abl
    res["seconds"] = {**timer, "total": sum(timer.values())}

    if out is not None:
        out.mkdir(parents=True, exist_ok=True)
        if cfg.figures:
            # the held-out example of the first pair with the most target motion
            G, X = first["gt"], first["X"]
            k = int(np.argmax(np.linalg.norm(G - data.T[t0_, 0], axis=-1)[:, data.region].mean(1)))
            name = RIG_EXPRESSIONS[lo["val"][t0_][k]]
            errs = {m: np.linalg.norm(first[m][k] - G[k], axis=-1) for m in METHODS}
            title = f"held-out '{name}': source {s0} -> target {t0_} (rig of {RIG - cfg.n_out} shapes)"
            vmax = heatmap(out / "heatmap.png", data, G[k], errs, title, cfg.figure_px)
            strip(out / "strip.png", data, X[k], {m: first[m][k] for m in METHODS}, G[k], title, cfg.figure_px)
            res["figures"] = {"heatmap": "heatmap.png", "strip": "strip.png", "expression": name, "source": s0,
                              "target": t0_, "colour_max_mm": vmax}
        (out / "results.json").write_text(json.dumps(res, indent=1))
        (out / "results.md").write_text(tables(res) + "\n")
    return res


def config_from_args(args) -> Config:
    cfg = Config(**PRESETS["tiny" if args.quick else args.preset])
    over = {k: getattr(args, k) for k in ("face_model", "resolution", "sources", "targets", "patches", "rings", "perf_frames",
                                          "perf_kind", "noise_mm", "rot_deg", "trans_mm", "seed", "ablation_sources",
                                          "ablation_targets")
            if getattr(args, k) is not None}
    if "resolution" in over and over["resolution"].isdigit():
        over["resolution"] = int(over["resolution"])
    if args.ablations is not None:
        over["ablations"] = () if args.ablations in ("none", "") else \
            (ABLATIONS if args.ablations == "all" else tuple(a.strip() for a in args.ablations.split(",")))
    return replace(cfg, **over)


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--preset", choices=sorted(PRESETS), default="default")
    ap.add_argument("--quick", action="store_true", help="tiny run: 2 x 2 pairs, 5k, 50 patches, no ablations")
    ap.add_argument("--face-model", choices=FACE_MODELS, dest="face_model",
                    help=f"where the characters come from (default {DEFAULT_FACE_MODEL})")
    ap.add_argument("--out", help="output folder (default out/experiments/retargeting_<face model>)")
    ap.add_argument("--resolution", help="5k, 50k, 95k or a vertex count")
    ap.add_argument("--sources", type=int)
    ap.add_argument("--targets", type=int)
    ap.add_argument("--patches", type=int, help="patch count (default 100 at 5k, 400 at 50k and up)")
    ap.add_argument("--rings", type=int)
    ap.add_argument("--perf-frames", type=int, dest="perf_frames")
    ap.add_argument("--perf-kind", choices=perf.KINDS, dest="perf_kind")
    ap.add_argument("--noise-mm", type=float, dest="noise_mm")
    ap.add_argument("--rot-deg", type=float, dest="rot_deg",
                    help="bound of the source frames' head rotation (degrees; default 10, 0: no rotation)")
    ap.add_argument("--trans-mm", type=float, dest="trans_mm",
                    help="bound of the source frames' head translation (mm; default 10, 0: none)")
    ap.add_argument("--seed", type=int)
    ap.add_argument("--ablations", help=f"'all', 'none' or a comma list of {','.join(ABLATIONS)}")
    ap.add_argument("--ablation-sources", type=int, dest="ablation_sources")
    ap.add_argument("--ablation-targets", type=int, dest="ablation_targets")
    args = ap.parse_args(argv)
    cfg = config_from_args(args)
    res = run(cfg, Path(args.out or f"out/experiments/retargeting_{cfg.face_model}"))
    print(tables(res))
    return res


if __name__ == "__main__":
    main()
