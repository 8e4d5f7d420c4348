"""The Semantic Deep Face Model's experiments on a face model (issues 7 and 21, thesis Sec. 3.2.3): the
ICT-FaceKit model by default, SynthFaceDB with ``--face-model synthfaces``.

    python -m experiments.sdfm --out out/experiments/sdfm_ict                  # ICT, default database
    python -m experiments.sdfm --face-model synthfaces --out out/experiments/sdfm   # SynthFaceDB, ~45 min
    python -m experiments.sdfm --preset quick                                  # a small database, minutes
    python -m experiments.sdfm --dataset facewarehouse --path DIR              # (g) the FaceWarehouse protocol

Data: the face model's database (:func:`facejax.synth.face_database.face_model_database`: for
SynthFaceDB its embedded default database, :func:`facejax.data.synthfaces.database.default_database`;
224 identities in every expression, neutral first, at ~5k vertices, 24 validation identities,
SynthFaceDB's performances of subjects 0-19, on ICT through its ``from_synthfaces`` and with its
anatomical mechanisms on). Training set: every expression (with albedo) of the training identities,
plus every ``frame_stride``-th frame of all but the last performance of each training subject (no
albedo, blendweights fitted to the subject's own shapes). The last performance of each such subject is
held out. The face model knows the truth: a frame with blendweights ``b`` is the model evaluated at ``b``.

Sections (each a table in ``results.md``):

* (a) held-out identities: mean vertex error (mm) of the validation neutrals reconstructed by a PCA
  identity model with k components (fitted on the training neutrals) and by an SDFM with n_id = k
  (neutral in, ``decode(mu_id, mu_exp(e_0))`` out), k in ``dims``; gain = 1 - SDFM / PCA.
* (b) held-out performance frames of training subjects: the per-subject linear blendshape fit (affine
  least squares on the subject's 24 shapes), the SDFM driven by those fitted weights, and the SDFM with
  an optimised expression code (:func:`facejax.models.sdfm_fit.optimize_expression_code`).
* (c) retargeting by identity-code swap: held-out performances of training subjects onto validation
  identities (codes from their neutral and albedo only), against the generator's truth (the target with
  the true weights), beside delta transfer and the SDFM driven by the true weights.
* (d) extrapolation (one weight swept over [-1, 2]) and superposition (pairs of expressions at full
  weight) on validation identities: SDFM and the identity's own linear blendshapes against the truth.
* (e) landmark-driven capture: a landmark -> expression-code network trained on projected, jittered
  68-point landmarks of the training identities; mean vertex error of the tracked held-out frames.
* (f) albedo super-resolution: PSNR / SSIM of bilinear upsampling and of the trained residual generator
  with and without the adversarial term, on held-out identities' ground-truth textures.
* (g) the FaceWarehouse protocol (only with ``--dataset facewarehouse``).

Errors are mean per-vertex Euclidean distances (mm) over all vertices unless a column says "face"
(the face model's ``"face"`` region). Section (f) runs on SynthFaceDB only
(:func:`extra_sections` says why). Writes ``results.json``, ``results.md`` and the
figures (``identities.png``, ``expression_strip.png``, ``retarget_strip.png``, ``pca.png``,
``extrapolation.png``, ``albedo_sr.png``) into ``--out``.
"""

from __future__ import annotations

import argparse
import json
import pickle
import time
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from tqdm.auto import tqdm

from facejax import io
from facejax import train as _train
from facejax.data import formats
from facejax.data import synthfaces as sf
from facejax.data.synthfaces import database as sdb
from facejax.data.synthfaces import layout as L
from facejax.data.face_model import model_weights, neutral_first
from facejax.data.face_models import get_face_model
from facejax.models import facewarehouse as _fw
from facejax.models import pca as _pca
from facejax.models import sdfm, sdfm_fit
from facejax.synth import face_database, training_data

ISSUE = {"pca_gain": 0.15, "pca_dims": (8, 16), "dynamic_gain": 0.30}

# (d)'s sweeps and superpositions, per face model: SynthFaceDB's names, and ICT's nearest single shapes
SWEEPS = {"synthfaces": ("smile", "jaw_open", "mouth_left", "kiss"),
          "ict": ("mouthSmile_L", "jawOpen", "mouthLeft", "mouthPucker")}
PAIRS = {"synthfaces": (("mouth_left", "kiss"), ("mouth_left", "mouth_right"), ("smile", "jaw_open"),
                        ("brows_up", "smile")),
         "ict": (("mouthLeft", "mouthPucker"), ("mouthLeft", "mouthRight"), ("mouthSmile_L", "jawOpen"),
                 ("browInnerUp_L", "mouthSmile_L"))}
# the figures' expression strip: neutral -> SMILE -> KISS
STRIP = {"synthfaces": ("smile", "kiss"), "ict": ("mouthSmile_L", "mouthPucker")}


@dataclass(frozen=True)
class Config:
    """One run. ``face_model``: ``"ict"`` or ``"synthfaces"``; ``vertices``: the mesh of a model other than
    SynthFaceDB (``face_model.mesh(vertices)``); ``database``: a
    :class:`~facejax.data.synthfaces.database.DatabaseConfig` (None = the default); ``steps`` / ``batch``: SDFM training (Adam ``lr``; ``schedule`` "cosine" decays to
    ``final_lr_frac`` [R: our choice for short CPU budgets], "constant" is the thesis's); ``dims``: latent sizes for (a); ``frame_stride``: training-frame subsampling;
    ``mix``: the fraction of each batch made of synthetic identities (convex mixes of two training subjects, :func:`sdfm.make_sampler`);
    ``pca_geometry_only``: (a)'s models are geometry-only like the PCA they are compared with;
    ``eval_frames``: held-out frames per subject in (b) / (c); ``code_steps``: Adam steps of the
    expression-code optimisation; ``landmark_*`` / ``sr_*``: sections (e) and (f)."""
    face_model: str = "ict"
    vertices: int = 5000
    database: sdb.DatabaseConfig | None = None
    steps: int = 2500
    batch: int = 32
    lr: float = 5e-4
    schedule: str = "cosine"
    final_lr_frac: float = 0.05
    dims: tuple = (4, 8, 16, 32, 64, 128)
    frame_stride: int = 10
    mix: float = 0.5
    pca_geometry_only: bool = True
    eval_frames: int = 10
    code_steps: int = 300
    retarget_targets: int = 6
    landmark_steps: int = 2000
    landmark_samples: int = 200
    sr_identities: int = 12
    sr_res: int = 1024
    sr_factor: int = 4
    sr_steps: int = 500
    sr_mesh: str | int = "50k"
    seed: int = 0
    figures: bool = True


PRESETS = {
    "quick": dict(database=sdb.DatabaseConfig(n_identities=36, n_validation=6, n_performance_subjects=4,
                                              n_sequences=8, frames=(60, 90)),
                  steps=300, dims=(8, 16), frame_stride=6, eval_frames=10, code_steps=50, retarget_targets=2,
                  landmark_steps=200, landmark_samples=40, sr_identities=3, sr_res=128, sr_steps=10, sr_mesh="5k"),
    "default": dict(),
}


# ------------------------------------------------------------------------------------------------ data

@dataclass
class Data:
    """The face model, its database and what every section shares: train / validation identity indices,
    the training :class:`sdfm.Dataset`, held-out sequences (index, subject), the face-region mask and the
    database's expression names (neutral first)."""
    fm: object
    db: sdb.Database
    train: np.ndarray
    val: np.ndarray
    dataset: sdfm.Dataset
    heldout: list
    face: np.ndarray
    expressions: tuple

    def index(self, name: str) -> int:
        return self.expressions.index(name)


def _ident(db, i):
    return jax.tree.map(lambda a: jnp.asarray(a[i]), db.identities)


def _frames(fm, db, subject: int, weights: np.ndarray) -> np.ndarray:
    """Stabilised meshes (T, V, 3) of ``subject`` of database ``db`` at database blendweights (T, nb),
    exactly as the face model ``fm`` makes them (no head motion: the SDFM works on stabilised shapes)."""
    if fm.name == "synthfaces":          # SynthFaceDB's own path, as the issue-7 results were made
        one = jax.tree.map(lambda a: a[None], _ident(db, subject))
        return sf.faces_in_chunks(one, jnp.asarray(db.uv), weights)[0]
    return face_database.database_surfaces(fm, jax.tree.map(lambda a: np.asarray(a)[subject], db.identities),
                                           db.uv, weights)


def load_data(cfg: Config, progress: bool = True) -> Data:
    fm = get_face_model(cfg.face_model)
    db = face_database.face_model_database(fm, cfg.database or sdb.DatabaseConfig(), vertices=cfg.vertices,
                                           progress=progress)
    names = neutral_first(fm)
    train, val = np.asarray(db.train), np.asarray(db.validation)
    seqs = {}
    for k in range(db.n_sequences):
        seqs.setdefault(int(db.performances["subject"][k]), []).append(k)
    frames, subjects, heldout = [], [], []
    row = {int(s): r for r, s in enumerate(train)}
    for s, ks in sorted(seqs.items()):
        if s not in row:
            continue                               # a validation identity: never seen in training
        heldout.append((ks[-1], s))
        for k in ks[:-1]:
            w = db.sequence(k)["weights"][:: cfg.frame_stride]
            frames.append(_frames(fm, db, s, w))
            subjects.append(np.full(len(w), row[s]))
    static = np.asarray(db.verts[train], np.float32)
    albedo = np.asarray(db.albedo[train], np.float32)
    ds = sdfm.build_dataset(static, albedo, np.concatenate(frames) if frames else None,
                            np.concatenate(subjects) if subjects else None)
    return Data(fm, db, train, val, ds, heldout, np.asarray(fm.region("face", db.uv), bool), names)


def geometry_only(data: Data) -> Data:
    """The same samples without albedo (for geometry-only models)."""
    ds = data.dataset
    geo = ds._replace(identity_inputs=ds.identity_inputs[..., :3], target=ds.target[..., :3],
                      normaliser=ds.normaliser._replace(mean_albedo=None))
    return replace(data, dataset=geo)


def _err(a, b, mask=None) -> float:
    e = np.linalg.norm(np.asarray(a, np.float64) - np.asarray(b, np.float64), axis=-1)
    return float(e.mean() if mask is None else e[..., mask].mean())


# ---------------------------------------------------------------------------------------------- training

def train_model(data: Data, mcfg: sdfm.Config, cfg: Config, *, progress: bool = True, eval_every: int = 0):
    """Train one SDFM on ``data.dataset``; returns (params, history, evals, seconds). The eval (every
    ``eval_every`` steps) is the mean vertex error (mm) of the validation identities in all their
    expressions, with ``eval_seconds`` (its own cost) and ``train_seconds`` (wall clock so far without
    the evals) beside it."""
    ds = data.dataset
    params = sdfm.init(jax.random.PRNGKey(cfg.seed), mcfg, ds.target.shape[1])
    tcfg = _train.TrainConfig(steps=cfg.steps, lr=cfg.lr, schedule=cfg.schedule, final_lr_frac=cfg.final_lr_frac,
                              batch_size=cfg.batch, log_every=max(cfg.steps // 20, 1), eval_every=eval_every,
                              seed=cfg.seed)
    spent = [0.0]

    def eval_fn(p, step):
        t = time.perf_counter()
        val = validation_error(p, mcfg, data)
        spent[0] += time.perf_counter() - t
        return {"val_mm": val, "train_seconds": time.perf_counter() - t0 - spent[0]}
    t0 = time.perf_counter()
    res = _train.train(sdfm.make_loss_fn(mcfg), params, sdfm.make_sampler(ds, cfg.batch, cfg.mix), tcfg,
                       eval_fn=eval_fn if eval_every else None, progress=progress)
    return res.state.params, res.history, res.evals, time.perf_counter() - t0


def validation_error(params, mcfg: sdfm.Config, data: Data, n: int | None = None) -> float:
    """Mean vertex error (mm) of validation identities (first ``n``) in all expressions, identity codes
    from their neutral (+ albedo)."""
    db, norm = data.db, data.dataset.normaliser
    ids = data.val if n is None else data.val[:n]
    errs = []
    for i in ids:
        truth = np.asarray(db.verts[i])
        z = sdfm.identity_code(params, mcfg, norm, truth[0], np.asarray(db.albedo[i, 0], np.float32)
                               if mcfg.albedo else None)
        pred, _ = sdfm.synthesize(params, mcfg, norm, z, jnp.eye(mcfg.n_blend))
        errs.append(_err(pred, truth))
    return float(np.mean(errs))


def _neutral_reconstruction(params, mcfg, data: Data) -> np.ndarray:
    db, norm = data.db, data.dataset.normaliser
    out = []
    for i in data.val:
        z = sdfm.identity_code(params, mcfg, norm, np.asarray(db.verts[i, 0]),
                               np.asarray(db.albedo[i, 0], np.float32) if mcfg.albedo else None)
        out.append(np.asarray(sdfm.synthesize(params, mcfg, norm, z, jnp.eye(mcfg.n_blend)[0])[0]))
    return np.stack(out)


# ---------------------------------------------------------------------------------------------- sections

def section_pca(models: dict, data: Data) -> dict:
    """(a): PCA vs SDFM reconstruction of held-out neutrals per latent size."""
    db = data.db
    train_n = np.asarray(db.verts[data.train, 0], np.float64)
    val_n = np.asarray(db.verts[data.val, 0], np.float64)
    recon = {k: _neutral_reconstruction(p, c, data) for k, (p, c) in models.items()}
    table = _pca.compare_pca(train_n, val_n, dims=tuple(sorted(models)), nonlinear=lambda k: recon[k])
    return {"validation_identities": len(data.val), "training_identities": len(data.train),
            "mean_neutral_mm": _err(train_n.mean(0), val_n), "table": table}


def _heldout_frames(data: Data, cfg: Config):
    """Per held-out sequence: (subject, frame indices, true weights, meshes, blendweights fitted to the
    meshes with the subject's 24 shapes), shared by sections (b), (c) and (e)."""
    out = []
    for k, s in data.heldout:
        w = data.db.sequence(k)["weights"]
        idx = np.linspace(0, len(w) - 1, min(cfg.eval_frames, len(w))).round().astype(int)
        X = _frames(data.fm, data.db, s, w[idx])
        shapes = np.asarray(data.db.verts[s], np.float64)
        out.append((s, idx, w[idx], X, np.stack([sdfm.fit_blendweights(shapes, x) for x in X])))
    return out


def section_dynamic(params, mcfg, data: Data, cfg: Config, frames) -> dict:
    """(b): linear blendshape fit vs SDFM with the same weights vs SDFM with an optimised code; gains
    are 1 - SDFM / linear (issue 7 asked it of the same weights, issue 21 of the optimised code)."""
    db, norm = data.db, data.dataset.normaliser
    rows = {"linear": [], "sdfm_same_weights": [], "sdfm_optimised_code": []}
    face = {k: [] for k in rows}
    # scale and floor: how far the frames move from the neutral, and how well the SDFM reproduces the
    # subject's own training statics (one-hot weights), which bounds what any weights can reach
    motion, statics, statics_face = [], [], []
    for s, _, _, X, B in tqdm(frames, desc="(b) dynamic frames", leave=False):
        shapes = np.asarray(db.verts[s], np.float64)
        z = sdfm.identity_code(params, mcfg, norm, shapes[0], np.asarray(db.albedo[s, 0], np.float32))
        models = np.asarray(sdfm.synthesize(params, mcfg, norm, z, B)[0])           # every frame at once
        own = np.asarray(sdfm.synthesize(params, mcfg, norm, z, jnp.eye(mcfg.n_blend))[0])
        statics.append(_err(own, shapes))
        statics_face.append(_err(own, shapes, data.face))
        motion.append(_err(X, shapes[0][None], data.face))
        for x, b, model in zip(X, B, models):
            lin = np.tensordot(b, shapes, 1)
            opt = sdfm_fit.optimize_expression_code(params, mcfg, norm, x, z, b, steps=cfg.code_steps, lr=1e-2)
            for k, y in (("linear", lin), ("sdfm_same_weights", model), ("sdfm_optimised_code", opt.vertices)):
                rows[k].append(_err(y, x))
                face[k].append(_err(y, x, data.face))
    out = {k: {"mean_mm": float(np.mean(v)), "face_mean_mm": float(np.mean(face[k]))} for k, v in rows.items()}
    out["frames"] = len(rows["linear"])
    out["sdfm_training_statics"] = {"mean_mm": float(np.mean(statics)), "face_mean_mm": float(np.mean(statics_face))}
    out["frame_motion_face_mm"] = float(np.mean(motion))
    out["gain_same_weights_vs_linear"] = 1.0 - out["sdfm_same_weights"]["mean_mm"] / out["linear"]["mean_mm"]
    out["gain_optimised_code_vs_linear"] = 1.0 - out["sdfm_optimised_code"]["mean_mm"] / out["linear"]["mean_mm"]
    return out


def section_retarget(params, mcfg, data: Data, cfg: Config, frames) -> dict:
    """(c): code-swap retargeting of held-out performances onto validation identities."""
    db, norm = data.db, data.dataset.normaliser
    targets = data.val[: cfg.retarget_targets]
    rows = {"sdfm_code_swap": [], "sdfm_true_weights": [], "delta_transfer": [], "target_neutral": []}
    face = {k: [] for k in rows}
    strip = None
    for s, idx, w, X, b_fit in tqdm(frames, desc="(c) retargeting", leave=False):
        shapes = np.asarray(db.verts[s], np.float64)
        for t in targets:
            T0 = np.asarray(db.verts[t, 0], np.float64)
            z_t = sdfm.identity_code(params, mcfg, norm, T0, np.asarray(db.albedo[t, 0], np.float32))
            truth = _frames(data.fm, data.db, t, w)
            preds = {"sdfm_code_swap": np.asarray(sdfm.synthesize(params, mcfg, norm, z_t, b_fit)[0]),
                     "sdfm_true_weights": np.asarray(sdfm.synthesize(params, mcfg, norm, z_t, w)[0]),
                     "delta_transfer": T0 + (X - shapes[0]), "target_neutral": np.broadcast_to(T0, X.shape)}
            for k, y in preds.items():
                rows[k].append(_err(y, truth))
                face[k].append(_err(y, truth, data.face))
            if strip is None:
                strip = {"source": X, "retarget": preds["sdfm_code_swap"], "truth": truth, "subject": s, "target": int(t),
                         "albedo": np.asarray(sdfm.synthesize(params, mcfg, norm, z_t, b_fit)[1])}
    out = {k: {"mean_mm": float(np.mean(v)), "face_mean_mm": float(np.mean(face[k]))} for k, v in rows.items()}
    out["pairs"] = len(frames) * len(targets)
    return out, strip


def _linear(shapes, b):
    return np.tensordot(np.asarray(b, np.float64), shapes, 1)


def section_extrapolation(params, mcfg, data: Data, weights=np.linspace(-1.0, 2.0, 13)) -> dict:
    """(d): sweep and superposition errors of the SDFM and the identity's linear blendshapes vs truth."""
    db, norm = data.db, data.dataset.normaliser
    sweeps, pairs_of = SWEEPS[data.fm.name], PAIRS[data.fm.name]
    sweep = {e: {"weights": weights.tolist(), "sdfm": [], "linear": []} for e in sweeps}
    corner = int(np.argmin(np.linalg.norm(db.uv - data.fm.landmark_uv("ibug68")[54], axis=1)))   # left corner
    trace = {}
    for n_i, i in enumerate(data.val):
        shapes = np.asarray(db.verts[i], np.float64)
        z = sdfm.identity_code(params, mcfg, norm, shapes[0], np.asarray(db.albedo[i, 0], np.float32))
        for e in sweeps:
            b = sdfm.affine_blendweights(mcfg, [data.index(e)], weights[:, None])
            truth = _frames(data.fm, data.db, i, b)
            model = np.asarray(sdfm.synthesize(params, mcfg, norm, z, b)[0])
            lin = _linear(shapes, b)
            sweep[e]["sdfm"].append([_err(model[j], truth[j], data.face) for j in range(len(b))])
            sweep[e]["linear"].append([_err(lin[j], truth[j], data.face) for j in range(len(b))])
            if n_i == 0:
                trace[e] = {"truth": truth[:, corner].tolist(), "sdfm": model[:, corner].tolist(),
                            "linear": lin[:, corner].tolist()}
    for e in sweeps:
        for k in ("sdfm", "linear"):
            sweep[e][k] = np.mean(sweep[e][k], 0).tolist()
    pairs = {}
    for a, c in pairs_of:
        es, el = [], []
        for i in data.val:
            shapes = np.asarray(db.verts[i], np.float64)
            z = sdfm.identity_code(params, mcfg, norm, shapes[0], np.asarray(db.albedo[i, 0], np.float32))
            b = sdfm.affine_blendweights(mcfg, [data.index(a), data.index(c)], [1.0, 1.0])
            truth = _frames(data.fm, data.db, i, b[None])[0]
            es.append(_err(np.asarray(sdfm.synthesize(params, mcfg, norm, z, b)[0]), truth, data.face))
            el.append(_err(_linear(shapes, b), truth, data.face))
        pairs[f"{a}+{c}"] = {"sdfm_face_mm": float(np.mean(es)), "linear_face_mm": float(np.mean(el))}
    return {"sweep": sweep, "superposition": pairs, "trace_vertex": corner, "trace": trace}


# ---------------------------------------------------------------------------------------------- figures

def _save(img, path: Path) -> None:
    import matplotlib.pyplot as plt
    from facejax.render import preview
    plt.imsave(path, preview.to_srgb(img))


def _panels(meshes, faces, albedos=None, size: int = 200) -> list:
    from facejax.render import preview
    return [preview.render(v, faces, None if albedos is None else np.clip(albedos[j], 0, 1), size=size)
            for j, v in enumerate(meshes)]


def figure_identities(params, mcfg, data: Data, out: Path, n: int = 6) -> None:
    """Row 1: identities sampled from a Gaussian fitted to the training identity codes, neutral; row 2:
    the same identities smiling."""
    from facejax.render import preview
    norm = data.dataset.normaliser
    codes = sdfm.encode_identity(params, mcfg, jnp.asarray(data.dataset.identity_inputs))[0]
    z = sdfm.sample_identities(jax.random.PRNGKey(7), mcfg, n, codes=codes)
    imgs = []
    eye = np.eye(mcfg.n_blend)
    for b in (eye[0], eye[data.index(STRIP[data.fm.name][0])]):
        v, a = sdfm.synthesize(params, mcfg, norm, z, jnp.broadcast_to(b, (n, mcfg.n_blend)))
        imgs += _panels(np.asarray(v), data.db.faces, np.asarray(a))
    _save(preview.grid_image(imgs, 2, n), out / "identities.png")


def figure_expression_strip(params, mcfg, data: Data, out: Path) -> None:
    """One validation identity: neutral -> smile -> kiss along straight blendweight paths."""
    from facejax.render import preview
    norm, db = data.dataset.normaliser, data.db
    i = data.val[0]
    z = sdfm.identity_code(params, mcfg, norm, np.asarray(db.verts[i, 0]), np.asarray(db.albedo[i, 0], np.float32))
    e = np.eye(mcfg.n_blend)
    smile, kiss = (data.index(n) for n in STRIP[data.fm.name])
    v1, a1, _ = sdfm.interpolate_expressions(params, mcfg, norm, z, e[0], e[smile], np.linspace(0, 1, 4))
    v2, a2, _ = sdfm.interpolate_expressions(params, mcfg, norm, z, e[smile], e[kiss],
                                             np.linspace(0, 1, 4)[1:])
    v, a = np.concatenate([v1, v2]), np.concatenate([a1, a2])
    _save(preview.grid_image(_panels(v, db.faces, a), 1, len(v)), out / "expression_strip.png")


def figure_retarget_strip(strip: dict, data: Data, out: Path, n: int = 6) -> None:
    """Rows: source frames, SDFM code-swap retargets (with decoded albedo), the generator's truth."""
    from facejax.render import preview
    idx = np.linspace(0, len(strip["source"]) - 1, n).round().astype(int)
    f = data.db.faces
    imgs = (_panels(strip["source"][idx], f) + _panels(strip["retarget"][idx], f, strip["albedo"][idx])
            + _panels(strip["truth"][idx], f))
    _save(preview.grid_image(imgs, 3, n), out / "retarget_strip.png")


def figure_plots(res: dict, out: Path) -> None:
    """pca.png: (a) error vs latent size; extrapolation.png: (d) error vs weight and a vertex's path."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    rows = [r for r in res["pca"]["table"] if r.get("nonlinear_mm") is not None]
    fig, ax = plt.subplots(figsize=(4.5, 3.2))
    ax.plot([r["dim"] for r in rows], [r["pca_mm"] for r in rows], "o-", label="PCA")
    ax.plot([r["dim"] for r in rows], [r["nonlinear_mm"] for r in rows], "s-", label="SDFM")
    ax.set(xscale="log", yscale="log", xlabel="identity latent size", ylabel="held-out neutral error (mm)")
    ax.set_xticks([r["dim"] for r in rows], [str(r["dim"]) for r in rows])
    ax.legend()
    fig.tight_layout()
    fig.savefig(out / "pca.png", dpi=120)
    plt.close(fig)
    d = res["extrapolation"]
    fig, axs = plt.subplots(1, 2, figsize=(9, 3.4))
    for j, (e, s) in enumerate(d["sweep"].items()):
        c = f"C{j}"
        axs[0].plot(s["weights"], s["sdfm"], "-", color=c, label=f"{e} SDFM")
        axs[0].plot(s["weights"], s["linear"], "--", color=c, label=f"{e} linear")
    axs[0].set(xlabel="expression weight", ylabel="face error vs truth (mm)", yscale="log")
    axs[0].legend(fontsize=6, ncol=2)
    smile = next(iter(d["trace"]))           # the first sweep: SynthFaceDB's smile, ICT's mouthSmile_L
    t = d["trace"][smile]
    w = d["sweep"][smile]["weights"]
    for k, style in (("truth", "k-"), ("sdfm", "C0-"), ("linear", "C0--")):
        axs[1].plot(w, np.asarray(t[k])[:, 1], style, label=k)
    axs[1].set(xlabel=f"{smile} weight", ylabel="mouth-corner height y (mm)")
    axs[1].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(out / "extrapolation.png", dpi=120)
    plt.close(fig)


# ---------------------------------------------------------------------------------------------- report

def _row(name, d):
    return f"| {name} | {d['mean_mm']:.3f} | {d['face_mean_mm']:.3f} |"


def report(res: dict) -> str:
    a = res["pca"]
    model = MODEL_NAMES.get(res.get("face_model", "synthfaces"), res.get("face_model"))
    nb = res.get("expressions", 24)
    L = [f"# SDFM on {model} ({res['vertices']} vertices, {a['training_identities']} training identities, "
         f"{nb} static expressions with the neutral, {res['training_samples']} training samples)", "",
         f"Training: {res['config']['steps']} Adam steps per model, batch {res['config']['batch']}, "
         f"{100 * res['config']['mix']:.0f}% synthetic identities per batch; main model (XYZRGB, n_id = 32, "
         f"n_exp = 256) trained in {res['train_seconds']['main']:.0f} s (2 CPU cores); its validation error over all "
         f"{nb} expressions: {res['validation_all_expressions_mm']:.3f} mm.", "",
         f"## (a) held-out identities ({a['validation_identities']} neutrals; mean neutral alone: "
         f"{a['mean_neutral_mm']:.3f} mm; SDFMs {'geometry-only' if a['geometry_only'] else 'XYZRGB'})", "",
         "| latent size | PCA (mm) | SDFM (mm) | gain 1 - SDFM/PCA |", "|---|---|---|---|"]
    for r in a["table"]:
        nl = "-" if r.get("nonlinear_mm") is None else f"{r['nonlinear_mm']:.3f}"
        g = "-" if r.get("gain") is None else f"{100 * r['gain']:+.1f}%"
        if r.get("pca_mm") is not None and r["pca_mm"] < 1e-4 * a["mean_neutral_mm"]:
            g = "- (PCA exact: the identities span fewer dimensions)"   # ICT: 100 identity shapes
        L.append(f"| {r['dim']} | {r['pca_mm'] if r['pca_mm'] is None else round(r['pca_mm'], 3)} | {nl} | {g} |")
    b = res["dynamic"]
    if res.get("face_model") == "ict":
        L += ["", "ICT's identities are a linear Gaussian model (100 identity shapes with N(0, 1) weights), so "
              "for them PCA is the optimal linear code: an autoencoder can only match it with a linear map, and "
              "any gain over PCA at a latent size would have to come from the training procedure, not from "
              "structure in the data. The ordering above is what was measured."]
    L += ["", f"Issue figure: SDFM at least {100 * ISSUE['pca_gain']:.0f}% below PCA at latent sizes "
          f"{ISSUE['pca_dims']}: " + ", ".join(f"{r['dim']}: {'holds' if r['gain'] is not None and r['gain'] >= ISSUE['pca_gain'] else 'fails'}"
                                                   for r in a["table"] if r["dim"] in ISSUE["pca_dims"]),
          "", f"## (b) held-out performance frames ({b['frames']} frames of {len(res['heldout'])} training subjects)",
          "", "| method | mean (mm) | face (mm) |", "|---|---|---|",
          _row("linear blendshapes (fitted weights)", b["linear"]), _row("SDFM, same weights", b["sdfm_same_weights"]),
          _row("SDFM, optimised expression code", b["sdfm_optimised_code"])]
    if "sdfm_training_statics" in b:
        L += [_row("floor: SDFM on the subjects' own training statics", b["sdfm_training_statics"]), "",
              f"The frames move the face {b['frame_motion_face_mm']:.2f} mm from the subject's neutral on "
              "average; the last row is the SDFM's error on shapes it was trained on."]
    L += ["",
          f"Issue figure: SDFM with the same weights at least {100 * ISSUE['dynamic_gain']:.0f}% below the linear "
          f"fit: gain {100 * b['gain_same_weights_vs_linear']:+.1f}% -> "
          f"{'holds' if b['gain_same_weights_vs_linear'] >= ISSUE['dynamic_gain'] else 'fails'}"]
    if "gain_optimised_code_vs_linear" in b:
        g = b["gain_optimised_code_vs_linear"]
        L.append(f"\nIssue 21 figure: SDFM with an optimised expression code at least "
                 f"{100 * ISSUE['dynamic_gain']:.0f}% below the linear fit: gain {100 * g:+.1f}% -> "
                 f"{'holds' if g >= ISSUE['dynamic_gain'] else 'fails'}")
    c = res["retarget"]
    L += ["", f"## (c) retargeting by identity-code swap ({c['pairs']} sequence x target pairs, validation targets)",
          "", "| method | mean (mm) | face (mm) |", "|---|---|---|"]
    L += [_row(k.replace("_", " "), c[k]) for k in ("sdfm_code_swap", "sdfm_true_weights", "delta_transfer",
                                                    "target_neutral")]
    d = res["extrapolation"]
    first = next(iter(d["sweep"]))
    L += ["", "## (d) extrapolation and superposition (face-region error vs the generator, validation identities)",
          "", "| expression | " + " | ".join(f"w={w:g}" for w in d["sweep"][first]["weights"]) + " |",
          "|---|" + "---|" * len(d["sweep"][first]["weights"])]
    for e, s in d["sweep"].items():
        L.append(f"| {e} SDFM | " + " | ".join(f"{x:.2f}" for x in s["sdfm"]) + " |")
        L.append(f"| {e} linear | " + " | ".join(f"{x:.2f}" for x in s["linear"]) + " |")
    L += ["", "| pair at (1, 1) | SDFM (mm) | linear (mm) |", "|---|---|---|"]
    L += [f"| {k} | {v['sdfm_face_mm']:.3f} | {v['linear_face_mm']:.3f} |" for k, v in d["superposition"].items()]
    if "landmarks" in res:
        e = res["landmarks"]
        L += ["", f"## (e) landmark-driven capture (pooled network over {e['subjects']} subjects, "
              f"{e['training_samples']} samples, {e['steps']} steps, {e['seconds']:.0f} s; the held-out frames of (b))",
              "", "| method | face error (mm) |", "|---|---|",
              f"| tracked from frontal 2-D landmarks | {e['landmark_tracking_face_mm']:.3f} |",
              f"| SDFM with blendweights fitted to the true 3-D frame | {e['sdfm_fitted_weights_face_mm']:.3f} |",
              f"| the subject's neutral (doing nothing) | {e['neutral_face_mm']:.3f} |"]
    if "albedo_sr" in res:
        f = res["albedo_sr"]
        L += ["", f"## (f) albedo super-resolution ({f['low_res']} -> {f['high_res']}, {f['mesh_vertices']}-vertex "
              f"mesh, {f['train_identities']} train / {f['test_identities']} held-out identities, {f['steps']} steps)",
              "", "| method | texture PSNR (dB) | texture SSIM | face box PSNR (dB) | face box SSIM |",
              "|---|---|---|---|---|"]
        for k, v in f["scores"].items():
            L.append(f"| {k.replace('_', ' ')} | {v['texture']['psnr_db']:.2f} | {v['texture']['ssim']:.4f} | "
                     f"{v['face_box']['psnr_db']:.2f} | {v['face_box']['ssim']:.4f} |")
    return "\n".join(L) + "\n"


_json = io.jsonable
MODEL_NAMES = {"synthfaces": "SynthFaceDB", "ict": "the ICT-FaceKit model"}



# ------------------------------------------------------------------------------------------------- main

def run(cfg: Config, out: Path, *, progress: bool = True, reuse: bool = False) -> dict:
    """Every section of the face model's database ((f) on SynthFaceDB only); trained parameters are kept in ``out/params_<model>.pkl`` and, with
    ``reuse``, loaded from there instead of retraining (same config assumed)."""
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    data = load_data(cfg, progress)
    nb = len(data.expressions)
    res = {"config": _json(asdict(cfg)), "face_model": data.fm.name, "expressions": nb,
           "vertices": int(data.db.uv.shape[0]),
           "training_samples": int(data.dataset.b.shape[0]), "heldout": data.heldout, "train_seconds": {}}

    def trained(name, mcfg, d):
        cache = out / f"params_{name}.pkl"
        if reuse and cache.exists():
            params, hist, sec = pickle.loads(cache.read_bytes())
        else:
            params, hist, _, sec = train_model(d, mcfg, cfg, progress=progress)
            cache.write_bytes(pickle.dumps((jax.device_get(params), hist, sec)))
        res["train_seconds"][name] = sec
        res.setdefault("final_loss", {})[name] = hist[-1]["loss"]
        return params, mcfg

    # (a) compares identity models with PCA of the geometry, so its SDFMs are geometry-only by default.
    pca_data = geometry_only(data) if cfg.pca_geometry_only else data
    models = {k: trained(f"{'geo' if cfg.pca_geometry_only else 'xyzrgb'}_n_id{k}",
                         sdfm.Config(n_id=k, n_blend=nb, albedo=not cfg.pca_geometry_only), pca_data)
              for k in tqdm(cfg.dims, desc="training (a)'s SDFMs", disable=not progress)}
    params, mcfg = trained("main", sdfm.Config(n_blend=nb), data)
    res["validation_all_expressions_mm"] = validation_error(params, mcfg, data)
    res["pca"] = section_pca(models, pca_data)
    res["pca"]["geometry_only"] = cfg.pca_geometry_only
    frames = _heldout_frames(data, cfg)
    res["dynamic"] = section_dynamic(params, mcfg, data, cfg, frames)
    res["retarget"], strip = section_retarget(params, mcfg, data, cfg, frames)
    res["extrapolation"] = section_extrapolation(params, mcfg, data)
    res.update(extra_sections(params, mcfg, data, cfg, frames, out, progress))
    res["seconds"] = time.perf_counter() - t0
    res = _json(res)
    if cfg.figures:
        figure_identities(params, mcfg, data, out)
        figure_expression_strip(params, mcfg, data, out)
        figure_retarget_strip(strip, data, out)
        figure_plots(res, out)
    (out / "results.json").write_text(json.dumps(res, indent=1))
    (out / "results.md").write_text(report(res))
    return res


# (e)'s frontal camera, distance from the model's origin (mm): ICT's head is larger, and with the jaw
# open its chin leaves the frame at 700 mm (5 of 7,200 posed samples of 24 identities did with the
# section's jitter; none at 850)
LANDMARK_CAMERA_MM = {"synthfaces": training_data.FRONTAL_DISTANCE_MM, "ict": 850.0}


def extra_sections(params, mcfg, data, cfg, frames, out, progress) -> dict:
    """(e) landmarks on every model, and (f) albedo super-resolution on SynthFaceDB only: (f)'s crops
    and face box are in SynthFaceDB's UV layout."""
    res = {"landmarks": section_landmarks(params, mcfg, data, cfg, frames, progress)}
    if data.fm.name == "synthfaces":
        res["albedo_sr"] = section_albedo_sr(cfg, out, progress)
    return res


def _texel_box(res: int, fx=(-70.0, 70.0), fy=(-47.0, 61.0)) -> tuple[slice, slice]:
    """Rows / columns of a res x res UV texture (row 0 = top) covering the face box ``fx`` x ``fy`` mm:
    eyes, brows, lips and every freckle; the rest of the square is flat skin."""
    (u0, v0), (u1, v1) = L.face_to_uv(fx[0], fy[0]), L.face_to_uv(fx[1], fy[1])
    return slice(int((1 - v1) * res), int(np.ceil((1 - v0) * res))), slice(int(u0 * res), int(np.ceil(u1 * res)))


def section_albedo_sr(cfg: Config, out: Path, progress: bool) -> dict:
    """(f): albedo super-resolution on held-out SynthFaceDB identities. Inputs (our choice): the
    per-vertex albedo of a ``sr_mesh`` grid mesh rasterised at sr_res / sr_factor and bilinearly upscaled
    (A_up); targets: the generator's albedo at every texel of an sr_res texture. A narrow residual
    generator (base 16, 2 downsamplings, 3 residual blocks, He init, zero last layer so it starts at
    A_up) is trained on random 64-texel crops of the face box for ``sr_steps`` steps, once with L1 +
    perceptual (random-weight VGG stand-in) and once with the WGAN-GP term added (2 critic scales, one
    critic step per generator step, Adam betas (0.5, 0.999): Pix2PixHD's setting). PSNR / SSIM
    are over the chart mask, on the whole texture and on the face box."""
    from facejax.models import albedo_sr as sr
    from facejax.models import uv_texture as ut
    top = sf.topology.grid_for(cfg.sr_mesh)
    res, fac = cfg.sr_res, cfg.sr_factor
    if cfg.sr_identities < 2:
        raise ValueError(f"sr_identities must be >= 2 (training and held-out), got {cfg.sr_identities}")
    n_tr = cfg.sr_identities - max(cfg.sr_identities // 3, 1)
    t0 = time.perf_counter()
    tr_up, tr_gt, mask = training_data.sr_data(jax.random.PRNGKey(cfg.seed + 100), n_tr, res, fac, top.uv, top.faces)
    te_up, te_gt, _ = training_data.sr_data(jax.random.PRNGKey(cfg.seed + 200), cfg.sr_identities - n_tr, res, fac,
                                            top.uv, top.faces)
    scfg = sr.Config.tiny(base=16, n_down=2, n_res=3, n_scales=2, disc_base=16, betas=(0.5, 0.999), n_critic=1,
                          weight_init="he", zero_output=True)
    g0 = sr.generator_init(jax.random.PRNGKey(cfg.seed), scfg)
    box = _texel_box(res)
    crop = min(64, box[0].stop - box[0].start, box[1].stop - box[1].start) // 4 * 4   # a multiple of 2**n_down

    def scores(pred):
        return {name: {"psnr_db": float(np.mean([ut.psnr(p[sl], t[sl], mask[sl]) for p, t in zip(pred, te_gt)])),
                       "ssim": float(np.mean([ut.ssim(p[sl], t[sl], mask[sl]) for p, t in zip(pred, te_gt)]))}
                for name, sl in (("texture", (slice(None), slice(None))), ("face_box", box))}

    preds, table = {"bilinear": te_up}, {"bilinear": scores(te_up)}
    run_sr = jax.jit(sr.super_resolve, static_argnums=1)
    for adv in (False, True):
        g, _, _ = sr.train_sr(jax.random.PRNGKey(cfg.seed + 1), scfg, tr_up[:, box[0], box[1]],
                              tr_gt[:, box[0], box[1]], mask[box], cfg.sr_steps, adversarial=adv, gen_params=g0,
                              crop=crop, batch_size=2, progress=progress)
        pred = np.concatenate([np.asarray(run_sr(g, scfg, jnp.asarray(te_up[i:i + 1]))) for i in range(len(te_up))])
        name = "sr_l1_perceptual_adversarial" if adv else "sr_l1_perceptual"
        preds[name], table[name] = pred, scores(pred)
    if cfg.figures:
        figure_albedo_sr(preds, te_gt, res, out)
    return {"mesh_vertices": int(len(top.uv)), "low_res": res // fac, "high_res": res, "train_identities": n_tr,
            "test_identities": int(len(te_up)), "steps": cfg.sr_steps, "seconds": time.perf_counter() - t0,
            "scores": table}


def figure_albedo_sr(preds: dict, truth: np.ndarray, res: int, out: Path, n: int = 2) -> None:
    """Crops of the subject's left cheek (fx 22..52, fy -6..24 mm): bilinear | SR | SR + adversarial |
    ground truth, for the first ``n`` held-out identities (sRGB)."""
    from facejax.render import preview
    rows, cols = _texel_box(res, (22.0, 52.0), (-6.0, 24.0))
    tiles = []
    for i in range(min(n, len(truth))):
        for img in list(preds.values()) + [truth]:
            tiles.append(np.kron(np.clip(img[i][rows, cols], 0, 1), np.ones((max(1, 256 // (rows.stop - rows.start)),) * 2 + (1,))))
    h = min(t.shape[0] for t in tiles)
    w = min(t.shape[1] for t in tiles)
    _save(preview.grid_image([t[:h, :w] for t in tiles], min(n, len(truth)), len(preds) + 1), out / "albedo_sr.png")


def section_landmarks(params, mcfg, data: Data, cfg: Config, frames, progress: bool) -> dict:
    """(e): a pooled landmark -> expression-code network over the training performance subjects (random
    expression mixes and a dialogue performance each, with head-pose jitter), then the held-out
    performances tracked from frontal landmarks, against the truth; beside it the SDFM driven by the
    blendweights fitted to the true 3-D frame (an upper bound the landmarks have to approach) and the
    subject's neutral (doing nothing)."""
    from facejax.models import landmark_net as ln
    db, norm = data.db, data.dataset.normaliser
    subjects = sorted({s for _, s in data.heldout})
    idents = jax.tree.map(lambda a: np.asarray(a)[np.asarray(subjects)], db.identities)
    t0 = time.perf_counter()
    distance = LANDMARK_CAMERA_MM.get(data.fm.name, training_data.FRONTAL_DISTANCE_MM)
    ldata = training_data.landmark_data(jax.random.PRNGKey(cfg.seed + 5), idents, jnp.asarray(db.uv), norm, mcfg,
                                        cfg.landmark_samples, n_perf_frames=cfg.landmark_samples // 2,
                                        face_model=data.fm, camera_distance_mm=distance)
    lcfg = ln.Config()
    params_l, res = ln.train_landmark_net(jax.random.PRNGKey(cfg.seed + 6), params, mcfg, ldata, lcfg,
                                          steps=cfg.landmark_steps, progress=progress)
    seconds = time.perf_counter() - t0
    rows = {"landmark_tracking": [], "sdfm_fitted_weights": [], "neutral": []}
    for s, _, w, X, B in frames:
        shapes = np.asarray(db.verts[s], np.float64)
        alb = np.asarray(db.albedo[s, 0], np.float32)
        lm = training_data.frontal_landmarks(_ident(db, s), model_weights(data.fm, w), face_model=data.fm,
                                             camera_distance_mm=distance)
        Y = np.asarray(ln.track_video(params, mcfg, norm, params_l, lcfg, shapes[0], lm, neutral_albedo=alb))
        z = sdfm.identity_code(params, mcfg, norm, shapes[0], alb)
        fitted = np.asarray(sdfm.synthesize(params, mcfg, norm, z, B)[0])
        for k, y in (("landmark_tracking", Y), ("sdfm_fitted_weights", fitted), ("neutral", shapes[0])):
            rows[k].append(_err(np.broadcast_to(y, X.shape), X, data.face))
    out = {k + "_face_mm": float(np.mean(v)) for k, v in rows.items()}
    out.update(training_samples=int(ldata.b.shape[0]), steps=cfg.landmark_steps, seconds=seconds,
               final_loss=res.history[-1]["loss"], subjects=len(subjects))
    return out


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--preset", choices=sorted(PRESETS), default="default")
    ap.add_argument("--out", default="out/experiments/sdfm")
    ap.add_argument("--steps", type=int, help="override the preset's training steps per model")
    ap.add_argument("--dataset", choices=("model", "facewarehouse"), default="model",
                    help="model: the face model's database (--face-model); facewarehouse: (g) with --path")
    ap.add_argument("--face-model", choices=("ict", "synthfaces"), default="ict")
    ap.add_argument("--path", help="FaceWarehouse root (Tester_<i>/Blendshape/shape_<j>.obj)")
    ap.add_argument("--n-train", type=int, default=140, help="FaceWarehouse: training identities (protocol: 140)")
    ap.add_argument("--scale", type=float, default=1.0, help="FaceWarehouse: multiply coordinates to get mm")
    ap.add_argument("--no-figures", action="store_true")
    ap.add_argument("--reuse", action="store_true", help="load trained models from --out instead of training")
    ap.add_argument("--mix", type=float, help="fraction of synthetic identities per batch (default 0.5)")
    ap.add_argument("--pca-xyzrgb", action="store_true", help="(a) with XYZRGB models instead of geometry-only")
    args = ap.parse_args(argv)
    cfg = replace(Config(**PRESETS[args.preset]), figures=not args.no_figures, face_model=args.face_model)
    if args.steps:
        cfg = replace(cfg, steps=args.steps)
    if args.mix is not None:
        cfg = replace(cfg, mix=args.mix)
    if args.pca_xyzrgb:
        cfg = replace(cfg, pca_geometry_only=False)
    out = Path(args.out)
    if args.dataset == "facewarehouse":
        if not args.path:
            ap.error("--dataset facewarehouse needs --path DIR")
        res = run_facewarehouse(Path(args.path), cfg, out, args.n_train, args.scale)
    else:
        res = run(cfg, out, reuse=args.reuse)
    print((out / "results.md").read_text())
    return res


def run_facewarehouse(root: Path, cfg: Config, out: Path, n_train: int = 140, scale: float = 1.0) -> dict:
    """(g) the FaceWarehouse protocol (Jiang et al. 2019; thesis Fig. 3.4 left): the first ``n_train``
    testers train the geometry-only 75-d SDFM (n_id 50 + n_exp 25) on identity-augmented batches for
    ``cfg.steps`` steps, the rest are tested: Kabsch-aligned mean vertex error of every (identity,
    expression) mesh predicted from the identity's neutral. ``scale`` converts the files' units to mm.
    The thesis's comparison numbers are not in its text, so this prints ours only."""
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    r = _fw.run_protocol(formats.load_facewarehouse(root), cfg.steps, n_train=n_train, batch_size=cfg.batch,
                         seed=cfg.seed, scale=scale, progress=None)
    res = {"config": _json(asdict(cfg)), "dataset": str(root), "n_train": n_train,
           "tester_train": r["tester_train"], "tester_test": r["tester_test"],
           "latent": {"n_id": r["config"].n_id, "n_exp": r["config"].n_exp},
           "facewarehouse": {"mean_mm": r["mean"], "median_mm": r["median"], "max_mm": r["max"],
                             "meshes": int(np.size(r["per_mesh"]))},
           "final_loss": r["history"][-1]["loss"], "seconds": time.perf_counter() - t0}
    res = _json(res)
    (out / "results.json").write_text(json.dumps(res, indent=1))
    f = res["facewarehouse"]
    (out / "results.md").write_text(
        f"# SDFM, FaceWarehouse protocol ({len(res['tester_train'])} train / {len(res['tester_test'])} test "
        f"identities, latent {res['latent']['n_id']} + {res['latent']['n_exp']}, {cfg.steps} steps)\n\n"
        f"| mean | median | max | meshes |\n|---|---|---|---|\n"
        f"| {f['mean_mm']:.3f} | {f['median_mm']:.3f} | {f['max_mm']:.3f} | {f['meshes']} |\n\n"
        "Kabsch-aligned mean per-vertex error in the files' units times --scale (mm for FaceWarehouse "
        "in mm). The thesis's comparison table is not in its text.\n")
    return res


if __name__ == "__main__":
    main()
