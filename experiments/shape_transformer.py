"""Shape Transformer experiments (thesis Sec. 3.3.2) on a face model's database: the ICT-FaceKit model by
default, SynthFaceDB with ``--face-model synthfaces``; and the COMA / DFAUST / MANO protocols on
user-supplied data.

    python -m experiments.shape_transformer --preset tiny --out out/experiments/st_tiny    # tests, minutes
    python -m experiments.shape_transformer --preset cpu --out out/experiments/st_ict      # ICT, ~1 h on 2 cores
    python -m experiments.shape_transformer --face-model synthfaces --steps 3600 --baseline-steps 1500 \
        --eval-shapes 24 --out out/experiments/st                                          # docs/shape_transformer.md
    python -m experiments.shape_transformer --dataset coma --path DIR --out out/st_coma --steps N   # real data
    experiments/gpu/shape_transformer_ict.sh OUT                                           # one GPU, <= 12 min

Data: :func:`facejax.synth.face_database.face_model_database` (SynthFaceDB: its embedded default database,
unchanged; ICT: the same layout on ``fm.mesh(vertices)``, ICT's 53 shapes with a neutral prepended). The
ground truth at other UV points (topologies, retargeting) is the face model evaluated there. ``--budget F``
multiplies every training run's steps (the Shape Transformers' and the baselines'), after the preset and
``--steps`` / ``--baseline-steps``.

Trained parameters are cached in ``OUT/params_<model>.pkl`` (with ``--reuse`` they are loaded instead of
retrained) and training runs checkpoint to ``OUT/runs/<model>`` so an interrupted run resumes.
Writes ``results.json``, ``results.md`` and figures to ``--out``.
"""

from __future__ import annotations

import argparse
import json
import pickle
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from tqdm.auto import tqdm

from facejax import io
from facejax import train as _train
from facejax.data import synthfaces as sf
from facejax.data.synthfaces import database as sdb
from facejax.data.face_models import get_face_model
from facejax.geometry import resample
from facejax.models import shape_transformer as st
from facejax.synth import face_database


@dataclass(frozen=True)
class Config:
    """Experiment settings. ``st_*`` configure the Shape Transformer's training (our Adam settings,
    with a larger learning rate and far fewer steps than the thesis's 200 epochs: this runs on 2 CPU cores).
    ``face_model``: ``"ict"`` or ``"synthfaces"``; ``vertices``: the training mesh of a model other than
    SynthFaceDB (``fm.mesh(vertices)``)."""
    face_model: str = "ict"
    vertices: int = 5000
    database: sdb.DatabaseConfig | None = None
    width: int = 64
    lpi: str = "dense"
    steps: int = 3000
    batch: int = 8
    lr: float = 3e-4
    warmup: int = 200
    encoder_points: int = 1024          # fixed dart-throwing subset seen by the encoder in training
    decoder_points: int = 1024          # random vertices per shape and step for the decoder
    eval_shapes: int | None = 96        # validation shapes evaluated (None: all 576)
    baseline_steps: int = 3000
    implicit_width: int = 256           # DeepSDF's 512 costs 4x per point on 2 cores
    implicit_fit_points: int = 256      # validation codes fitted on this many random vertices per shape
    implicit_fit_steps: int = 300       # full setting: 800 (each step costs a training step on 2 cores)
    section_shapes: int = 8             # validation shapes in the context / completion / sparse sections
    topology_shapes: int = 4
    radius_vertices: int = 100
    projection_shapes: int = 1
    # global, per-region, per-vertex; the full setting is 500 / 500 / 1000: 2 CPU cores take ~0.3 s a step
    projection_steps: tuple = (300, 300, 600)
    disentangled_steps: int = 1500
    seed: int = 0
    figures: bool = True


PRESETS = {
    "tiny": dict(database=sdb.DatabaseConfig(n_identities=12, n_validation=2, n_performance_subjects=1,
                                             n_sequences=1, frames=(10, 12)),
                 width=16, steps=30, batch=2, warmup=5, encoder_points=256, decoder_points=256, eval_shapes=4,
                 baseline_steps=20, implicit_width=32, implicit_fit_points=64, implicit_fit_steps=10, section_shapes=2, topology_shapes=1, radius_vertices=4,
                 projection_shapes=1, projection_steps=(5, 5, 5), disentangled_steps=10),
    "default": dict(),
    # ~1 hour in all on 2 CPU cores on ICT's default database: an estimate from measured seconds per step
    # of each trainer at these sizes (docs/shape_transformer.md, "Budgets"); --budget scales its training
    "cpu": dict(steps=1500, warmup=150, baseline_steps=500, disentangled_steps=300, eval_shapes=48,
                projection_steps=(150, 150, 300)),
    # experiments/gpu/shape_transformer_ict.sh: one GPU, <= 12 minutes with the database build; sized by an
    # estimate made without a GPU (docs/shape_transformer.md, "On one GPU"); the thesis's fitting settings
    "gpu": dict(steps=6000, warmup=500, baseline_steps=2000, disentangled_steps=2000, implicit_fit_steps=800,
                projection_steps=(500, 500, 1000)),
}


def scale_budget(cfg: Config, factor: float) -> Config:
    """``cfg`` with every training run's steps times ``factor``: the Shape Transformer's (and its warm-up),
    the disentangled model's and the baselines'. The code fits at evaluation (implicit MLP codes, code
    optimisation) are evaluation settings and keep theirs."""
    if not (np.isfinite(factor) and factor > 0):
        raise ValueError(f"budget must be a positive factor, got {factor}")
    if factor == 1.0:
        return cfg
    n = lambda k: max(2, int(round(k * factor)))      # >= 2: a warm-up shorter than the run
    return replace(cfg, steps=n(cfg.steps), warmup=max(1, int(round(cfg.warmup * factor))),
                   baseline_steps=n(cfg.baseline_steps), disentangled_steps=n(cfg.disentangled_steps))


# ------------------------------------------------------------------------------------------------ data

@dataclass
class Data:
    """Training and validation shapes of a face model's database (one topology), their canonical shape and
    offsets, and the face model (its ground truth at other UV points)."""
    db: sdb.Database
    canonical: np.ndarray          # (V, 3) mean training shape, mm
    train_offsets: np.ndarray      # (S, V, 3) mm
    val_shapes: np.ndarray         # (Sv, V, 3) mm
    normaliser: st.Normaliser
    train_b: np.ndarray            # (S, nb) blendweights (one-hot: the static expressions, neutral first)
    neutral_of: np.ndarray         # (S,) index of each training shape's subject neutral
    val_ids: np.ndarray            # (Sv,) validation identity of each validation shape
    encoder_idx: np.ndarray = field(default=None)
    fm: object = None              # the face model (facejax.data.face_models.get_face_model)


def load_data(cfg: Config, progress: bool = True) -> Data:
    fm = get_face_model(cfg.face_model)
    # SynthFaceDB: its embedded default database, exactly as before the face-model option existed
    db = face_database.face_model_database(fm, cfg.database or sdb.DatabaseConfig(), vertices=cfg.vertices,
                                           progress=progress)
    n_expr = db.verts.shape[1]
    train = np.asarray(db.verts[db.train], np.float32).reshape(-1, *db.verts.shape[2:])
    val = np.asarray(db.verts[db.validation], np.float32).reshape(-1, *db.verts.shape[2:])
    canonical, offsets, norm = st.prepare_dataset(train, "mean")
    b = np.tile(np.eye(n_expr, dtype=np.float32), (len(db.train), 1))
    neutral_of = np.repeat(np.arange(len(db.train)) * n_expr, n_expr)
    enc = resample.dart_throw(canonical, min(cfg.encoder_points, canonical.shape[0]), seed=cfg.seed)
    return Data(db, canonical, offsets, val, norm, b, neutral_of, np.repeat(np.asarray(db.validation), n_expr),
                np.sort(enc), fm)


def surfaces(data: Data, i: int, uv, w, chunk: int | None = None) -> np.ndarray:
    """Exact surfaces (T, K, 3) mm of database identity ``i`` at database blendweights ``w`` (T, nb) at UV
    points ``uv`` (K, 2), no head motion: the face model's ground truth. SynthFaceDB goes through its
    generator's ``faces_in_chunks`` (``chunk`` rows at a time), as its published results were made."""
    if data.fm.name == "synthfaces":
        ident = jax.tree.map(lambda a: jnp.asarray(a[i])[None], data.db.identities)
        kw = {} if chunk is None else {"chunk": chunk}
        return sf.faces_in_chunks(ident, jnp.asarray(uv), w, **kw)[0]
    ident = jax.tree.map(lambda a: np.asarray(a)[i], data.db.identities)
    return face_database.database_surfaces(data.fm, ident, np.asarray(uv, np.float32), np.asarray(w, np.float32))


# ---------------------------------------------------------------------------------------------- training

def train_shape_transformer(data: Data, mcfg: st.Config, cfg: Config, run_dir: Path | None = None, *,
                            progress: bool = True, steps: int | None = None):
    """Train a Shape Transformer on ``data``; BatchNorm statistics calibrated on 16 training batches.
    Returns (params, history, seconds)."""
    params = st.init(jax.random.PRNGKey(cfg.seed), mcfg, data.normaliser)
    steps = cfg.steps if steps is None else steps
    tcfg = _train.TrainConfig(steps=steps, lr=cfg.lr, warmup_steps=min(cfg.warmup, steps - 1), clip_norm=1.0,
                              batch_size=cfg.batch, log_every=max(steps // 50, 1), ckpt_every=max(steps // 20, 1),
                              seed=cfg.seed)
    dec = None if cfg.decoder_points >= data.canonical.shape[0] else cfg.decoder_points
    kw = dict(blendweights=data.train_b, neutral_of=data.neutral_of) if mcfg.disentangled else {}
    sampler = st.make_sampler(data.canonical, data.train_offsets, cfg.batch, encoder_points=data.encoder_idx,
                              decoder_points=dec, **kw)
    t0 = time.perf_counter()
    res = _train.train(st.make_loss_fn(mcfg), params, sampler, tcfg, run_dir=run_dir, progress=progress)
    keys = jax.random.split(jax.random.PRNGKey(cfg.seed + 1), 16)
    params = st.calibrate_batchnorm(res.state.params, mcfg, (sampler(i, k) for i, k in enumerate(keys)))
    return jax.device_get(params), res.history, time.perf_counter() - t0


def _seconds_per_step(history: list) -> float | None:
    """Steady-state seconds per training step from the logged wall times, the first record (which holds
    the compilation) excluded; None with fewer than two records (or a reloaded run without wall times)."""
    h = [r for r in history if "wall_time" in r]
    if len(h) < 2 or h[-1]["step"] <= h[0]["step"]:
        return None
    return (h[-1]["wall_time"] - h[0]["wall_time"]) / (h[-1]["step"] - h[0]["step"])


def trained(name: str, mcfg: st.Config, data: Data, cfg: Config, out: Path, *, reuse: bool, progress: bool):
    """Train (or with ``reuse`` load) model ``name``; cached in ``out/params_<name>.pkl``."""
    cache = out / f"params_{name}.pkl"
    if reuse and cache.exists():
        return pickle.loads(cache.read_bytes())
    params, hist, sec = train_shape_transformer(data, mcfg, cfg, out / "runs" / name, progress=progress)
    record = {"params": params, "config": asdict(mcfg), "history": hist, "seconds": sec}
    cache.write_bytes(pickle.dumps(record))
    return record


# -------------------------------------------------------------------------------------------- evaluation

def _errors(pred, gt) -> np.ndarray:
    return np.linalg.norm(np.asarray(pred, np.float64) - np.asarray(gt, np.float64), axis=-1)


def _stats(err) -> dict:
    e = np.asarray(err).ravel()
    return {"mean": float(e.mean()), "median": float(np.median(e)), "std": float(e.std())}


def _eval_idx(data: Data, cfg: Config) -> np.ndarray:
    n = len(data.val_shapes)
    if cfg.eval_shapes is None or cfg.eval_shapes >= n:
        return np.arange(n)
    return np.sort(np.random.default_rng(cfg.seed).choice(n, cfg.eval_shapes, replace=False))


# One compilation per shape signature for the whole run (params are arguments, the config is static),
# rather than a new closure, and so a new compilation, for every call of a helper.
_encode = jax.jit(st.encode, static_argnums=1, static_argnames=("chunk_size", "bn"))
_decode = jax.jit(st.decode, static_argnums=1, static_argnames=("chunk_size", "mode", "seed", "bn", "code_axes"))


def st_codes(params, mcfg, data: Data, shapes: np.ndarray, encoder_idx=None, batch: int = 8) -> np.ndarray:
    """Codes (S, D) of ``shapes`` (S, V, 3) mm encoded at ``encoder_idx`` (default all vertices), in padded
    batches of ``batch`` so every call reuses one compilation."""
    canon = data.canonical
    e_idx = np.arange(canon.shape[0]) if encoder_idx is None else encoder_idx
    pts = jnp.broadcast_to(canon[e_idx], (batch, len(e_idx), 3))
    zs = []
    for i in range(0, len(shapes), batch):
        s = shapes[i:i + batch]
        pad = batch - len(s)
        s = np.concatenate([s, np.repeat(s[-1:], pad, 0)]) if pad else s
        zs.append(np.asarray(_encode(params, mcfg, pts, (s - canon)[:, e_idx]))[:batch - pad])
    return np.concatenate(zs)


def st_reconstruct(params, mcfg, data: Data, shapes: np.ndarray, encoder_idx=None, batch: int = 8) -> np.ndarray:
    """Auto-encoded ``shapes`` (S, V, 3) mm: encode at ``encoder_idx`` (default all vertices), decode all."""
    canon = data.canonical
    z = st_codes(params, mcfg, data, shapes, encoder_idx, batch)
    q = jnp.broadcast_to(canon, (batch,) + canon.shape)
    out = []
    for i in range(0, len(z), batch):
        zb = z[i:i + batch]
        pad = batch - len(zb)
        zb = np.concatenate([zb, np.repeat(zb[-1:], pad, 0)]) if pad else zb
        out.append(np.asarray(canon + _decode(params, mcfg, zb, q))[:batch - pad])
    return np.concatenate(out)


def section_reconstruction(params, mcfg, data: Data, cfg: Config, baselines: dict) -> dict:
    """Mean / median / std vertex error (mm) on held-out shapes: the Shape Transformer encoding every vertex
    and the training dart set, and each baseline's reconstructions (``baselines``: name -> (S, V, 3))."""
    idx = _eval_idx(data, cfg)
    gt = data.val_shapes[idx]
    res = {"n_shapes": int(len(idx)),
           "shape_transformer": _stats(_errors(st_reconstruct(params, mcfg, data, gt), gt)),
           "shape_transformer_dart_encoder": _stats(_errors(st_reconstruct(params, mcfg, data, gt, data.encoder_idx),
                                                            gt))}
    for name, pred in baselines.items():
        res[name] = _stats(_errors(pred, gt))
    return res


def _val_b(data: Data, k: int):
    """One-hot database blendweights (1, nb) of validation shape ``k`` (its identity: ``data.val_ids[k]``)."""
    n_expr = data.db.verts.shape[1]
    return np.eye(n_expr, dtype=np.float32)[k % n_expr][None]


# Test topologies of a model other than SynthFaceDB: its meshes ``fm.mesh(spec)`` ("native": the ICT
# artist's skin, 14,062 vertices; an int: the skin decimated or midpoint-subdivided then decimated to that
# count). Every vertex is a UV point of the surface, so each is in exact correspondence with the truth. No
# jittered-Delaunay sampling as on SynthFaceDB: ICT's UV layout has seams, and a Delaunay triangulation
# in UV would bridge them; the native mesh is the independent irregular topology (other connectivity,
# other density) and the decimations are irregular too. 50k is the largest: 500k would need the
# decimation of a 900k-vertex subdivision.
MESH_TOPOLOGIES = {"native_14k": "native", "coarse_1k": 1000, "mesh_20k": 20000, "mesh_50k": 50000}
MESH_TOPOLOGIES_TINY = {"coarse_1k": 1000, "native_14k": "native"}
MESH_FIGURE = {"native 14k (artist)": "native", "coarse 1k": 1000, "50k": 50000}


def _is_tiny(cfg: Config) -> bool:
    return cfg.database is not None and cfg.database.n_identities < 50


def test_topologies(cfg: Config, data: Data | None = None) -> dict:
    """Evaluation topologies, each as UV samples + triangles (exact ground truth through UV). SynthFaceDB
    (``data`` None or on it): irregular (jittered, Delaunay) samplings at 5k and 20k, a coarse 1k grid,
    and 50k and 500k grids. Another face model: :data:`MESH_TOPOLOGIES` (see there)."""
    tiny = _is_tiny(cfg)
    if data is not None and data.fm.name != "synthfaces":
        specs = MESH_TOPOLOGIES_TINY if tiny else MESH_TOPOLOGIES
        return {name: tuple(np.asarray(a) for a in data.fm.mesh(n)) for name, n in specs.items()}
    names = {"irregular_5k": ("irregular", 5000), "irregular_20k": ("irregular", 20000),
             "coarse_1k": ("grid", 1000), "grid_50k": ("grid", "50k"), "grid_500k": ("grid", "500k")}
    if tiny:
        names = {"irregular_2k": ("irregular", 2000), "grid_20k": ("grid", 20000)}
    out = {}
    for name, (kind, n) in names.items():
        t = sf.topology.irregular(n, seed=1) if kind == "irregular" else sf.topology.grid_for(n)
        out[name] = (np.asarray(t.uv), np.asarray(t.faces))
    return out


def embed_topology(data: Data, uv) -> tuple[resample.Embedding, dict]:
    """Embed UV points (K, 2) of another topology into the training mesh, to decode them at canonical
    positions. SynthFaceDB: through its UV layout (exact: its topologies are grids over one chart). Another
    face model: its UV layout has seams, where a training triangle's UV image is no triangle of the
    surface, so the points are embedded in 3-D instead: evaluated on the first training identity's
    neutral and placed at their closest point of its training mesh. That is close to, not exactly, the
    correspondence through UV (the training mesh is a decimation, so a point lands a little off its own
    UV place, and on the closed lips it can land on the other lip); the second dict says by how much
    (mm on that neutral: the point's distance to its embedding)."""
    uv0, f0 = np.asarray(data.db.uv), np.asarray(data.db.faces)
    if data.fm.name == "synthfaces":
        return resample.embed_uv(uv, uv0, f0), {}
    i = int(np.asarray(data.db.train)[0])
    ref = np.asarray(data.db.verts[i, 0], np.float64)
    w = np.eye(data.db.verts.shape[1], dtype=np.float32)[:1]
    at = surfaces(data, i, uv, w)[0]
    emb = resample.embed_points(at, ref, f0)
    d = _errors(np.asarray(resample.embedded_points(emb, ref)), at)
    return emb, {"embedding_residual_mean": float(d.mean()), "embedding_residual_max": float(d.max())}


def section_topology(params, mcfg, data: Data, cfg: Config, n_shapes: int = 4, chunk: int = 5000) -> dict:
    """Topology independence (thesis Figs. 3.10, 3.17): the model trained on the 5k grid decodes other
    topologies, embedded through UV on the canonical mesh; errors against the generator's exact surface.
    Beside each: barycentric interpolation of the 5k reconstruction onto the same points (what a
    fixed-topology model could do at best), and the ratio to the training topology's error."""
    idx = _eval_idx(data, cfg)[:n_shapes]
    gt5 = data.val_shapes[idx]
    rec5 = st_reconstruct(params, mcfg, data, gt5)
    base = float(_errors(rec5, gt5).mean())
    res = {"training_topology_5k": {"vertices": int(data.canonical.shape[0]), "mean": base, "ratio": 1.0}}
    canon = data.canonical
    zs = st_codes(params, mcfg, data, gt5)
    for name, (uv, faces) in tqdm(test_topologies(cfg, data).items(), desc="topologies", leave=False):
        emb, residual = embed_topology(data, uv)
        q = np.asarray(resample.embedded_points(emb, canon))
        errs, interp = [], []
        for j, k in enumerate(idx):
            gt = surfaces(data, data.val_ids[k], uv, _val_b(data, k), chunk=1)[0]
            pred = q + np.asarray(_decode(params, mcfg, zs[j:j + 1], q[None], chunk_size=chunk))[0]
            errs.append(_errors(pred, gt).mean())
            interp.append(_errors(np.asarray(resample.embedded_points(emb, rec5[j])), gt).mean())
        m = float(np.mean(errs))
        res[name] = {"vertices": int(len(uv)), "mean": m, "ratio": m / base,
                     "interpolated_5k_reconstruction": float(np.mean(interp)), **residual}
    res["max_ratio"] = max(v["ratio"] for v in res.values() if isinstance(v, dict))
    return res


def section_context(params, mcfg, data: Data, cfg: Config, sizes=(50, 100, 250, 500, 1000, 2500, None),
                    n_shapes: int = 8, draws: int = 3) -> dict:
    """Decoding context (thesis Fig. 3.18): error at M simultaneously decoded random vertices, code from
    encoding every vertex."""
    idx = _eval_idx(data, cfg)[:n_shapes]
    gt = data.val_shapes[idx]
    canon = data.canonical
    z = st_codes(params, mcfg, data, gt)
    rng = np.random.default_rng(cfg.seed)
    res = {}
    v = canon.shape[0]
    for m in sizes:
        m = v if m is None or m > v else m
        errs = []
        for _ in range(draws if m < v else 1):
            sel = np.stack([rng.choice(v, m, replace=False) for _ in idx])
            q = canon[sel]
            pred = q + np.asarray(_decode(params, mcfg, z, q))
            errs.append(_errors(pred, np.take_along_axis(gt, sel[..., None], 1)).mean())
        res[str(m)] = float(np.mean(errs))
    return res


def section_radius(params, mcfg, data: Data, cfg: Config, radii=(10, 20, 35, 50, 75, 100, 150, 200),
                   n_vertices: int = 100, n_shapes: int = 2, draws: int = 5) -> dict:
    """Attention radius (thesis Fig. 3.19, mode fixed_count): error at a vertex when only points within r
    mm (canonical space) are decoded with it; K = the smallest ball at 10 mm (>= 16) points per decode."""
    from facejax.models import shape_transformer_apps as apps
    idx = _eval_idx(data, cfg)[:n_shapes]
    canon = data.canonical
    rng = np.random.default_rng(cfg.seed)
    centres = rng.choice(canon.shape[0], min(n_vertices, canon.shape[0]), replace=False)
    d = np.linalg.norm(canon[centres, None] - canon[None], axis=-1)
    k = max(16, int((d <= radii[0]).sum(1).min()))
    z = st_codes(params, mcfg, data, data.val_shapes[idx])
    res = {"k": k}
    for r in radii:
        errs = []
        for j, sk in enumerate(idx):
            for c in centres:
                if (d[list(centres).index(c)] <= r).sum() < k:
                    continue
                off = apps.decode_with_radius(params, mcfg, z[j], canon, int(c), float(r), k=k, draws=draws,
                                              seed=int(c))
                errs.append(float(np.linalg.norm(canon[c] + np.asarray(off) - data.val_shapes[sk, c])))
        # NaN where no centre has k points within r (ICT's 5k vertices cover the whole head, so its 10 mm
        # balls hold fewer than 16 points; SynthFaceDB's face grid is denser)
        res[str(r)] = float(np.mean(errs)) if errs else float("nan")
    return res


def face_regions(canonical: np.ndarray) -> dict:
    """Vertex masks of the regions removed for completion (thesis Fig. 3.20), as boxes / balls in the
    canonical frame (x right, y up, z out of the face; mm, around the canonical's own landmarks)."""
    c = canonical - canonical.mean(0)
    x, y, z = c.T
    front = z > np.percentile(z, 35)
    nose_tip = c[np.argmax(np.where(np.abs(x) < 15, z, -np.inf))]
    regions = {
        "nose": np.linalg.norm(c - nose_tip, axis=1) < 22,
        "left_cheek": front & (x > 25) & (x < 60) & (y > nose_tip[1] - 35) & (y < nose_tip[1] + 5),
        "upper_lip": (np.abs(x) < 22) & (y < nose_tip[1] - 12) & (y > nose_tip[1] - 30) & front,
        "chin": (np.abs(x) < 30) & (y < nose_tip[1] - 50) & (y > nose_tip[1] - 80) & front,
    }
    return {k: v for k, v in regions.items() if v.sum() >= 10 and (~v).sum() >= 10}


def section_completion(params, mcfg, data: Data, cfg: Config, n_shapes: int = 8) -> dict:
    """Shape completion (thesis Fig. 3.20): a region removed from the encoder input, the whole shape
    decoded; the error inside the removed region against the full-encoding error there."""
    idx = _eval_idx(data, cfg)[:n_shapes]
    gt = data.val_shapes[idx]
    canon = data.canonical
    full = st_reconstruct(params, mcfg, data, gt)
    res = {}
    for name, region in face_regions(canon).items():
        keep = np.flatnonzero(~region)
        part = st_reconstruct(params, mcfg, data, gt, keep)
        res[name] = {"vertices_removed": int(region.sum()),
                     "removed_region_completed": float(_errors(part, gt)[:, region].mean()),
                     "removed_region_full_input": float(_errors(full, gt)[:, region].mean()),
                     "mean_template_offset": float(_errors(canon, gt)[:, region].mean())}
    return res


def section_sparse(params, mcfg, data: Data, cfg: Config, counts=(4000, 2000, 1000, 500, 250, 100),
                   n_shapes: int = 8) -> dict:
    """Sparse encoding (thesis Figs. 3.21-3.22): random encoder subsets of decreasing size, the 68 landmark
    vertices and 160 farthest-point 'markers'; full decoding. The thesis used an actor-specific model for
    landmarks and markers; this is the general model."""
    idx = _eval_idx(data, cfg)[:n_shapes]
    gt = data.val_shapes[idx]
    canon = data.canonical
    v = canon.shape[0]
    rng = np.random.default_rng(cfg.seed)
    res = {}
    for n in counts:
        if n < v:
            res[f"random_{n}"] = float(_errors(st_reconstruct(params, mcfg, data, gt, np.sort(rng.choice(v, n, replace=False))),
                                               gt).mean())
    # landmark vertices: closest canonical vertices to the mean training iBUG-68 landmarks (the thesis used
    # its detector's 64-point layout; ours has 68)
    lm = np.asarray(data.db.landmarks["ibug68"])[data.db.train].reshape(-1, 68, 3).mean(0)
    lm_idx = np.unique(np.argmin(np.linalg.norm(canon[None] - lm[:, None], axis=-1), axis=1))
    res["landmarks_ibug68"] = float(_errors(st_reconstruct(params, mcfg, data, gt, lm_idx), gt).mean())
    markers = np.sort(resample.farthest_point_sample(canon, 160, seed=cfg.seed))
    res["markers_160"] = float(_errors(st_reconstruct(params, mcfg, data, gt, markers), gt).mean())
    return res


def section_projection(params, mcfg, data: Data, cfg: Config, n_shapes: int = 2) -> dict:
    """Code optimisation (thesis Fig. 3.23): Adam on the decoded-offset L2, network frozen, initialised with
    the encoder's code; global (500 steps), per-region (4 regions + rest, 500 steps), per-vertex (1000
    steps; ``cfg.projection_steps``). Seconds per shape and mean error."""
    from facejax.models import shape_transformer_apps as apps
    idx = _eval_idx(data, cfg)[:n_shapes]
    canon = data.canonical
    regions = face_regions(canon)
    labels = np.zeros(canon.shape[0], np.int32)
    for r, m in enumerate(regions.values(), 1):
        labels[m & (labels == 0)] = r
    res = {}
    for mode, steps in zip(("global", "per_region", "per_vertex"), cfg.projection_steps):
        errs, secs = [], []
        for k in idx:
            gt = data.val_shapes[k]
            z0 = st_codes(params, mcfg, data, gt[None])[0]
            t = time.perf_counter()
            codes = apps.project(params, mcfg, canon, gt - canon, init=z0, mode=mode, region_labels=labels,
                                 steps=steps)
            codes = jax.block_until_ready(codes)
            secs.append(time.perf_counter() - t)
            z = codes[labels] if mode == "per_region" else codes
            pred = apps.decode_points(params, mcfg, z, canon, code_axes="tokens")
            errs.append(float(_errors(pred, gt).mean()))
        res[mode] = {"steps": steps, "seconds_per_shape": float(np.median(secs)), "mean": float(np.mean(errs))}
    res["encoder_only"] = float(_errors(st_reconstruct(params, mcfg, data, data.val_shapes[idx]),
                                        data.val_shapes[idx]).mean())
    return res


def section_codes(params, mcfg, data: Data, cfg: Config, history: list) -> dict:
    """How much the codes say: per-dimension std of the validation codes beside their mean absolute value,
    and the training loss (normalised MSE) averaged over consecutive tenths of the run."""
    z = st_codes(params, mcfg, data, data.val_shapes[_eval_idx(data, cfg)])
    steps = np.array([h["step"] for h in history])
    loss = np.array([h["loss"] for h in history])
    edges = np.linspace(0, steps.max(), 11)
    curve = {f"{int(a) + 1}-{int(b)}": float(loss[(steps > a) & (steps <= b)].mean())
             for a, b in zip(edges[:-1], edges[1:]) if ((steps > a) & (steps <= b)).any()}
    return {"code_std_per_dim": float(z.std(0).mean()), "code_mean_abs": float(np.abs(z).mean()),
            "training_loss_by_tenth": curve}


def section_disentangled(params, mcfg, data: Data, cfg: Config, n_ids: int = 4, n_combos: int = 8) -> dict:
    """Disentangled retargeting (thesis Fig. 3.29): held-out identities' codes from their neutral, driven
    by blendweights (the static expressions but the neutral, SynthFaceDB's 23 or ICT's 53, and random
    mixes of 2-3 expressions at weights 0.3-1), against the face model's exact surfaces. Beside it: delta
    transfer of the mean training identity's blendshapes (neutral + sum_k b_k (mean expression k - mean
    neutral))."""
    n_expr = data.db.verts.shape[1]
    canon = data.canonical
    train = (canon + data.train_offsets).reshape(-1, n_expr, *canon.shape)
    deltas = train.mean(0) - train.mean(0)[:1]                         # (nb, V, 3), row 0 = 0
    rng = np.random.default_rng(cfg.seed)
    bs = [np.eye(n_expr, dtype=np.float32)[1:]]
    for _ in range(n_combos):
        b = np.zeros(n_expr, np.float32)
        b[rng.choice(np.arange(1, n_expr), rng.integers(2, 4), replace=False)] = rng.uniform(0.3, 1.0, 1)[0]
        bs.append(b[None])
    bs = np.concatenate(bs)
    b_full = bs.copy()
    b_full[:, 0] = 0.0
    errs, delta_errs = [], []
    val = np.asarray(data.db.validation)[:n_ids]
    idm = jax.jit(lambda pts, off: st.identity_code(params, mcfg, pts, off))
    for i in val:
        neutral = np.asarray(data.db.verts[i, 0], np.float32)
        gt = surfaces(data, i, data.db.uv, bs)
        z_id = idm(jnp.asarray(canon[data.encoder_idx])[None], jnp.asarray((neutral - canon)[data.encoder_idx])[None])
        z = jnp.concatenate([jnp.repeat(z_id, len(bs), 0), st.expression_code(params, mcfg, jnp.asarray(bs))], -1)
        pred = canon + np.asarray(_decode(params, mcfg, z, jnp.broadcast_to(canon, (len(bs),) + canon.shape)))
        errs.append(_errors(pred, gt).mean(-1))
        delta = neutral + np.einsum("tk,kvc->tvc", b_full, deltas)
        delta_errs.append(_errors(delta, gt).mean(-1))
    errs, delta_errs = np.stack(errs), np.stack(delta_errs)
    k = n_expr - 1
    return {"identities": int(len(val)),
            "static_expressions": {"shape_transformer": float(errs[:, :k].mean()),
                                   "delta_transfer": float(delta_errs[:, :k].mean())},
            "expression_mixes": {"shape_transformer": float(errs[:, k:].mean()),
                                 "delta_transfer": float(delta_errs[:, k:].mean())}}


# ---------------------------------------------------------------------------------------------- baselines

def _norm_pts(data: Data, x):
    n = data.normaliser
    return (np.asarray(x, np.float32) - n.centre.astype(np.float32)) / np.float32(n.radius)


def _train_baseline(loss_fn, params, sampler, cfg: Config, steps: int, lr: float, progress: bool):
    tcfg = _train.TrainConfig(steps=steps, lr=lr, warmup_steps=min(100, steps - 1), clip_norm=1.0,
                              batch_size=cfg.batch, log_every=max(steps // 20, 1), seed=cfg.seed)
    t0 = time.perf_counter()
    res = _train.train(loss_fn, params, sampler, tcfg, progress=progress)
    return jax.device_get(res.state.params), time.perf_counter() - t0


def _shape_sampler(data: Data, cfg: Config, extra=None):
    sig = np.float32(data.normaliser.offset_scale)
    s = len(data.train_offsets)

    def sample(step, key):
        idx = np.asarray(jax.random.choice(key, s, (cfg.batch,)))
        return {"offsets": data.train_offsets[idx] / sig}
    return sample


def baseline_reconstructions(data: Data, cfg: Config, *, progress: bool = True) -> tuple[dict, dict]:
    """Train the comparison models with the same code size and reconstruct the evaluated validation shapes
    (thesis Table 3.3): PCA, an MLP autoencoder, the implicit offset MLP (auto-decoder;
    validation codes fitted by Adam, lr 5e-3, ``cfg.implicit_fit_steps`` steps on ``implicit_fit_points``
    random vertices), and a SpiralNet++
    mesh-convolution autoencoder. Returns ({name: (S, V, 3) mm}, {name: training seconds})."""
    from facejax.models import implicit_mlp, mlp_autoencoder, pca, spiralnet
    idx = _eval_idx(data, cfg)
    gt = data.val_shapes[idx]
    canon, sig = data.canonical, np.float32(data.normaliser.offset_scale)
    preds, secs = {}, {}
    d = cfg.width
    t0 = time.perf_counter()
    model = pca.fit_pca(canon + data.train_offsets, d)
    preds[f"pca_{d}"] = np.asarray(pca.reconstruct(model, gt))
    secs[f"pca_{d}"] = time.perf_counter() - t0

    acfg = mlp_autoencoder.Config(n_verts=canon.shape[0], code=d)
    ap, secs["mlp_autoencoder"] = _train_baseline(mlp_autoencoder.make_loss_fn(acfg),
                                                  mlp_autoencoder.init(jax.random.PRNGKey(cfg.seed), acfg),
                                                  _shape_sampler(data, cfg), cfg, cfg.baseline_steps, 1e-3, progress)
    preds["mlp_autoencoder"] = canon + sig * np.asarray(mlp_autoencoder.apply(ap, acfg, (gt - canon) / sig))

    hier = spiralnet.build_hierarchy(canon, np.asarray(data.db.faces))
    scfg = spiralnet.Config(code=d)
    sp, secs["spiralnet"] = _train_baseline(spiralnet.make_loss_fn(scfg, hier),
                                            spiralnet.init(jax.random.PRNGKey(cfg.seed), scfg, hier),
                                            _shape_sampler(data, cfg), cfg, cfg.baseline_steps, 1e-3, progress)
    preds["spiralnet"] = canon + sig * np.asarray(spiralnet.apply(sp, scfg, hier, jnp.asarray((gt - canon) / sig)))

    icfg = implicit_mlp.Config(code=d, width=cfg.implicit_width)
    s, v = data.train_offsets.shape[:2]
    pts_n = _norm_pts(data, canon)

    def isample(step, key):
        k1, k2 = jax.random.split(key)
        i = np.asarray(jax.random.choice(k1, s, (cfg.batch,)))
        sel = np.asarray(jax.random.choice(k2, v, (cfg.batch, cfg.decoder_points)))
        return {"index": i, "points": pts_n[sel], "offsets": data.train_offsets[i[:, None], sel] / sig}
    ip, secs["implicit_mlp"] = _train_baseline(implicit_mlp.make_loss_fn(icfg),
                                               implicit_mlp.init(jax.random.PRNGKey(cfg.seed), icfg, s),
                                               isample, cfg, cfg.baseline_steps, 5e-4, progress)
    rng = np.random.default_rng(cfg.seed)
    fit_pts = min(cfg.implicit_fit_points, v)
    sel = np.stack([rng.choice(v, fit_pts, replace=False) for _ in gt])
    z = implicit_mlp.fit_codes(ip["net"], icfg, jnp.asarray(pts_n[sel]),
                               jnp.asarray((gt - canon)[np.arange(len(gt))[:, None], sel] / sig),
                               steps=cfg.implicit_fit_steps)
    decode = jax.jit(lambda z: implicit_mlp.apply(ip["net"], icfg, z[None], jnp.asarray(pts_n)[None])[0])
    out = [canon + sig * np.asarray(decode(zi)) for zi in z]
    preds["implicit_mlp"] = np.stack(out)
    return preds, secs


# ------------------------------------------------------------------------------------------------ figures

def _colour(err, vmax):
    import matplotlib
    return matplotlib.colormaps["viridis"](np.clip(np.asarray(err) / vmax, 0, 1))[:, :3]


def figure_topologies(params, mcfg, data: Data, cfg: Config, out: Path) -> None:
    """One validation shape decoded on four topologies by the same model; error maps (0-2 mm)."""
    import matplotlib.pyplot as plt
    from facejax.render import preview
    k = int(_eval_idx(data, cfg)[0])
    b = _val_b(data, k)
    z = st_codes(params, mcfg, data, data.val_shapes[k:k + 1])
    if data.fm.name == "synthfaces":
        tops = {"5k grid (training)": (np.asarray(data.db.uv), np.asarray(data.db.faces))}
        for name, t in (("irregular 5k", sf.topology.irregular(5000, seed=1)),
                        ("coarse 1k grid", sf.topology.grid_for(1000)), ("50k grid", sf.topology.grid_for("50k"))):
            tops[name] = (np.asarray(t.uv), np.asarray(t.faces))
    else:
        tops = {f"{len(data.db.uv) / 1000:.0f}k (training)": (np.asarray(data.db.uv), np.asarray(data.db.faces))}
        tops.update({name: tuple(np.asarray(a) for a in data.fm.mesh(n)) for name, n in MESH_FIGURE.items()})
    panels = []
    for name, (uv, faces) in tops.items():
        q = np.asarray(resample.embedded_points(embed_topology(data, uv)[0], data.canonical))
        pred = q + np.asarray(st.decode(params, mcfg, jnp.asarray(z), jnp.asarray(q[None]), chunk_size=5000))[0]
        gt = surfaces(data, data.val_ids[k], uv, b, chunk=1)[0]
        panels.append((name, preview.render(pred, faces, size=260),
                       preview.render(pred, faces, _colour(_errors(pred, gt), 2.0), size=260)))
    fig, ax = plt.subplots(2, len(panels), figsize=(3.2 * len(panels), 6.6))
    for j, (name, shaded, err) in enumerate(panels):
        ax[0, j].imshow(preview.to_srgb(shaded)); ax[0, j].set_title(name, fontsize=10)
        ax[1, j].imshow(preview.to_srgb(err)); ax[1, j].set_title("error, 0-2 mm", fontsize=9)
    for a in ax.ravel():
        a.axis("off")
    fig.suptitle(MODEL_NAMES.get(data.fm.name, data.fm.name), fontsize=10)
    fig.tight_layout(); fig.savefig(out / "st_topologies.png", dpi=90); plt.close(fig)


def figure_strips(params, mcfg, data: Data, cfg: Config, out: Path) -> None:
    """Completion (input with the nose and the upper lip removed, completed, truth), 160-marker
    reconstruction, a code interpolation strip between two validation shapes, and style mixing."""
    import matplotlib.pyplot as plt
    from facejax.models import shape_transformer_apps as apps
    from facejax.render import preview
    faces = np.asarray(data.db.faces)
    canon = data.canonical
    idx = _eval_idx(data, cfg)
    a, b = int(idx[0]), int(idx[min(len(idx) - 1, 5)])
    ga, gb = data.val_shapes[a], data.val_shapes[b]
    regions = face_regions(canon)
    removed = regions.get("nose", np.zeros(len(canon), bool)) | regions.get("upper_lip", np.zeros(len(canon), bool))
    keep = np.flatnonzero(~removed)
    comp = np.asarray(apps.complete_shape(params, mcfg, canon[keep], (ga - canon)[keep], canon))
    markers = np.sort(resample.farthest_point_sample(canon, 160, seed=cfg.seed))
    mark = np.asarray(apps.complete_shape(params, mcfg, canon[markers], (ga - canon)[markers], canon))
    shown_input = ga.copy(); shown_input[removed] = np.nan
    za, zb = st_codes(params, mcfg, data, np.stack([ga, gb]))
    strip = np.asarray(apps.interpolate(params, mcfg, za, zb, np.linspace(0, 1, 5), canon))
    mixes = [np.asarray(apps.style_mix(params, mcfg, np.stack([za] * j + [zb] * (mcfg.blocks - j)), canon))
             for j in range(mcfg.blocks + 1)]
    # the input with a hole: drop the triangles touching removed vertices
    f_in = faces[~removed[faces].any(1)]
    rows = [("completion", [("input (nose + upper lip removed)", ga, f_in), ("completed", comp, faces),
                            ("truth", ga, faces), ("160 markers -> shape", mark, faces)]),
            ("interpolation", [(f"t = {t:.2f}", v, faces) for t, v in zip(np.linspace(0, 1, 5), strip)]),
            ("style mixing", [(f"A in blocks < {j}", v, faces) for j, v in enumerate(mixes)])]
    fig, ax = plt.subplots(3, 5, figsize=(15, 9.6))
    for r, (_, items) in enumerate(rows):
        for c in range(5):
            ax[r, c].axis("off")
            if c < len(items):
                title, v, f = items[c]
                ax[r, c].imshow(preview.to_srgb(preview.render(v, f, size=240)))
                ax[r, c].set_title(title, fontsize=9)
    fig.suptitle(MODEL_NAMES.get(data.fm.name, data.fm.name), fontsize=10)
    fig.tight_layout(rect=(0, 0, 1, 0.97))       # room for the title above the first row's titles
    fig.savefig(out / "st_applications.png", dpi=90); plt.close(fig)


def figure_plots(res: dict, out: Path) -> None:
    import matplotlib.pyplot as plt
    fig, ax = plt.subplots(1, 3, figsize=(14, 3.8))
    if "context" in res:
        c = res["context"]
        ax[0].semilogx([int(k) for k in c], list(c.values()), "o-")
        ax[0].set(xlabel="simultaneously decoded points", ylabel="mean error (mm)", title="decoding context")
    if "radius" in res:
        r = {k: v for k, v in res["radius"].items() if k != "k"}
        ax[1].plot([float(k) for k in r], list(r.values()), "o-")
        ax[1].set(xlabel="attention radius (mm)", ylabel="error at centre (mm)",
                  title=f"attention radius ({res['radius']['k']} points)")
    if "sparse" in res:
        sp = {k: v for k, v in res["sparse"].items() if k.startswith("random_")}
        ax[2].semilogx([int(k.split("_")[1]) for k in sp], list(sp.values()), "o-", label="random subsets")
        for k in ("landmarks_ibug68", "markers_160"):
            if k in res["sparse"]:
                ax[2].plot([68 if "land" in k else 160], [res["sparse"][k]], "s", label=k)
        ax[2].set(xlabel="encoded points", ylabel="mean error (mm)", title="sparse encoding")
        ax[2].legend(fontsize=8)
    fig.suptitle(MODEL_NAMES.get(res.get("face_model", "synthfaces"), res.get("face_model")), fontsize=10)
    fig.tight_layout(); fig.savefig(out / "st_curves.png", dpi=90); plt.close(fig)


# ------------------------------------------------------------------------------------------------- report

THESIS = {"table_3_3_mm": {"implicit_mlp": 1.76, "deepsdf": 1.35, "shape_transformer": 0.768},
          "coma_mean_mm": 0.413, "dfaust_train_val_mm": [4.58, 5.31], "mano_train_val_mm": [1.628, 2.657]}


MODEL_NAMES = {"synthfaces": "SynthFaceDB", "ict": "the ICT-FaceKit model"}


def report(res: dict) -> str:
    model = MODEL_NAMES.get(res.get("face_model", "synthfaces"), res.get("face_model"))
    lines = [f"# Shape Transformer on {model}", "",
             f"Training: {res.get('train', {}).get('steps')} steps, {res.get('train', {}).get('seconds', 0):.0f} s "
             f"(thesis: 200 epochs). Units: mm.", ""]
    if res.get("face_model") and res["face_model"] != "synthfaces":
        lines += [f"Database: {res.get('training_shapes')} training shapes ({res.get('expressions')} per identity, "
                  f"neutral first) at {res.get('vertices')} vertices; backend {res.get('backend')}. Topologies: the "
                  "model's own meshes (native, decimated, subdivided), embedded in 3-D (embedding residuals in "
                  "results.json).", ""]
    if "stage_seconds" in res:
        lines += ["Seconds per stage: " + ", ".join(f"{k} {v:.0f}" for k, v in res["stage_seconds"].items()), ""]
    rec = res.get("reconstruction", {})
    if rec:
        lines += [f"## Reconstruction of {rec['n_shapes']} held-out shapes (Table 3.3 ordering: thesis "
                  "ST 0.768 < DeepSDF 1.35 < implicit MLP 1.76)", "", "| model | mean | median | std |", "|---|---|---|---|"]
        for k, v in rec.items():
            if isinstance(v, dict):
                lines.append(f"| {k} | {v['mean']:.3f} | {v['median']:.3f} | {v['std']:.3f} |")
        lines.append("")
    top = res.get("topology", {})
    if top:
        lines += ["## Topology independence (figure: every ratio <= 1.25)", "",
                  "| topology | vertices | mean | ratio to 5k | interpolated 5k reconstruction |", "|---|---|---|---|---|"]
        for k, v in top.items():
            if isinstance(v, dict):
                lines.append(f"| {k} | {v['vertices']} | {v['mean']:.3f} | {v['ratio']:.3f} | "
                             f"{v.get('interpolated_5k_reconstruction', float('nan')):.3f} |")
        lines.append("")
    for key, title in (("context", "Decoding context: error vs simultaneously decoded points"),
                       ("radius", "Attention radius: error at the centre vs radius (mm)"),
                       ("sparse", "Sparse encoding: error vs encoded points")):
        if key in res:
            lines += [f"## {title}", "", "| setting | mean error |", "|---|---|"]
            lines += [f"| {k} | {v:.3f} |" if isinstance(v, float) else f"| {k} | {v} |" for k, v in res[key].items()]
            lines.append("")
    if "completion" in res:
        lines += ["## Completion: error inside the removed region", "",
                  "| region | removed vertices | completed | full input | mean-template |", "|---|---|---|---|---|"]
        for k, v in res["completion"].items():
            lines.append(f"| {k} | {v['vertices_removed']} | {v['removed_region_completed']:.3f} | "
                         f"{v['removed_region_full_input']:.3f} | {v['mean_template_offset']:.3f} |")
        lines.append("")
    if "projection" in res:
        lines += ["## Code optimisation (from the encoder's code)", "", "| mode | steps | s / shape | mean |",
                  "|---|---|---|---|"]
        for k, v in res["projection"].items():
            if isinstance(v, dict):
                lines.append(f"| {k} | {v['steps']} | {v['seconds_per_shape']:.1f} | {v['mean']:.3f} |")
        lines.append(f"| encoder only | - | - | {res['projection']['encoder_only']:.3f} |")
        lines.append("")
    if "disentangled" in res:
        d = res["disentangled"]
        lines += [f"## Disentangled retargeting ({d['identities']} held-out identities, "
                  f"{d['train']['steps']} training steps)", "", "| blendweights | shape transformer | delta transfer |",
                  "|---|---|---|"]
        for k in ("static_expressions", "expression_mixes"):
            lines.append(f"| {k} | {d[k]['shape_transformer']:.3f} | {d[k]['delta_transfer']:.3f} |")
        lines.append("")
    return "\n".join(lines)


_json = io.jsonable



def run(cfg: Config, out: Path, *, progress: bool = True, reuse: bool = False, sections=None) -> dict:
    """Every section on ``cfg.face_model``'s database (or those named in ``sections``; with ``reuse`` they are
    merged into an existing results.json); writes results.json / results.md / figures."""
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    data = load_data(cfg, progress)
    t_data = time.perf_counter() - t0
    mcfg = st.Config(width=cfg.width, code=cfg.width, lpi=cfg.lpi)
    rec = trained("st", mcfg, data, cfg, out, reuse=reuse, progress=progress)
    params = rec["params"]
    res = {"config": _json(asdict(cfg)), "face_model": data.fm.name, "backend": jax.default_backend(),
           "expressions": int(data.db.verts.shape[1]), "vertices": int(data.canonical.shape[0]),
           "training_shapes": int(len(data.train_offsets)), "thesis": THESIS,
           "train": {"steps": len(rec["history"]) and rec["history"][-1]["step"], "seconds": rec["seconds"],
                     "final_loss": rec["history"][-1]["loss"], "n_params": st.n_params(params)}}
    stage = res["stage_seconds"] = {"load_data": t_data, "train_st": rec["seconds"]}
    res["train"]["seconds_per_step"] = _seconds_per_step(rec["history"])
    want = (lambda name: sections is None or name in sections)
    if want("reconstruction"):
        t = time.perf_counter()
        cache = out / "baselines.pkl"
        if reuse and cache.exists():
            preds, secs = pickle.loads(cache.read_bytes())
        else:
            preds, secs = baseline_reconstructions(data, cfg, progress=progress)
            cache.write_bytes(pickle.dumps((preds, secs)))
        res["reconstruction"] = section_reconstruction(params, mcfg, data, cfg, preds)
        res["baseline_train_seconds"] = secs
        stage["reconstruction_with_baselines"] = time.perf_counter() - t
    kw = {"topology": dict(n_shapes=cfg.topology_shapes), "context": dict(n_shapes=cfg.section_shapes),
          "radius": dict(n_vertices=cfg.radius_vertices), "completion": dict(n_shapes=cfg.section_shapes),
          "sparse": dict(n_shapes=cfg.section_shapes), "projection": dict(n_shapes=cfg.projection_shapes)}
    for name, fn in (("topology", section_topology), ("context", section_context), ("radius", section_radius),
                     ("completion", section_completion), ("sparse", section_sparse),
                     ("projection", section_projection)):  # "disentangled" below trains its own model
        if want(name):
            t = time.perf_counter()
            res[name] = fn(params, mcfg, data, cfg, **kw[name])
            stage[name] = time.perf_counter() - t
    if want("codes"):
        log = out / "runs" / "st" / _train.METRICS_FILE      # the whole run, resumed parts included
        hist = [json.loads(line) for line in log.read_text().splitlines() if '"loss"' in line] \
            if log.exists() else rec["history"]
        res["codes"] = section_codes(params, mcfg, data, cfg, hist)
    if want("disentangled"):
        t = time.perf_counter()
        dcfg = replace(mcfg, disentangled=True, n_blend=int(data.db.verts.shape[1]))   # neutral + E
        drec = trained("st_disentangled", dcfg, data, replace(cfg, steps=cfg.disentangled_steps), out, reuse=reuse,
                       progress=progress)
        res["disentangled"] = section_disentangled(drec["params"], dcfg, data, cfg,
                                                   n_ids=cfg.topology_shapes)
        res["disentangled"]["train"] = {"steps": drec["history"][-1]["step"], "seconds": drec["seconds"],
                                        "seconds_per_step": _seconds_per_step(drec["history"])}
        stage["disentangled_with_training"] = time.perf_counter() - t
    res["seconds"] = time.perf_counter() - t0
    res = _json(res)
    previous = out / "results.json"
    if sections is not None and reuse and previous.exists():
        # a partial rerun adds its sections to the earlier results of the same models
        res = {**json.loads(previous.read_text()), **res}
    if cfg.figures:
        t = time.perf_counter()
        figure_topologies(params, mcfg, data, cfg, out)
        figure_strips(params, mcfg, data, cfg, out)
        figure_plots(res, out)
        res["stage_seconds"]["figures"] = time.perf_counter() - t
    (out / "results.json").write_text(json.dumps(res, indent=1))
    (out / "results.md").write_text(report(res))
    return res


def main(argv=None) -> dict:
    import sys
    argv = sys.argv[1:] if argv is None else list(argv)
    if "--dataset" in argv and argv[argv.index("--dataset") + 1:][:1] != ["synthfaces"]:
        # a real dataset's protocol: COMA, DFAUST or MANO (experiments/shape_transformer_protocols.py)
        from experiments import shape_transformer_protocols
        return shape_transformer_protocols.main(argv)
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--dataset", choices=["synthfaces", "coma", "dfaust", "mano"], default="synthfaces",
                    help="synthfaces (default): the database of --face-model; or a real dataset with --path "
                         "(see shape_transformer_protocols)")
    ap.add_argument("--face-model", choices=("ict", "synthfaces"), default="ict",
                    help="the face model whose database is used (default ict)")
    ap.add_argument("--preset", choices=sorted(PRESETS), default="default")
    ap.add_argument("--out", type=Path, default=Path("out/experiments/shape_transformer"))
    ap.add_argument("--steps", type=int, help="override the preset's training steps")
    ap.add_argument("--budget", type=float, default=1.0,
                    help="multiply every training run's steps (Shape Transformer, disentangled model, baselines) "
                         "by this factor, after the preset and --steps / --baseline-steps")
    ap.add_argument("--reuse", action="store_true", help="load cached trained parameters from --out")
    ap.add_argument("--train-only", choices=["st", "st_disentangled"], help="only train this model")
    ap.add_argument("--sections", nargs="+", help="run only these sections (reconstruction, topology, context, "
                                                  "radius, completion, sparse, projection, codes, disentangled)")
    ap.add_argument("--no-figures", action="store_true")
    ap.add_argument("--eval-shapes", type=int, help="validation shapes in the reconstruction table")
    ap.add_argument("--baseline-steps", type=int, help="training steps of each baseline")
    args = ap.parse_args(argv)
    cfg = replace(Config(**PRESETS[args.preset]), figures=not args.no_figures, face_model=args.face_model)
    if args.steps:
        cfg = replace(cfg, steps=args.steps)
    if args.eval_shapes:
        cfg = replace(cfg, eval_shapes=args.eval_shapes)
    if args.baseline_steps:
        cfg = replace(cfg, baseline_steps=args.baseline_steps)
    cfg = scale_budget(cfg, args.budget)
    args.out.mkdir(parents=True, exist_ok=True)
    if args.train_only:
        data = load_data(cfg)
        mcfg = st.Config(width=cfg.width, code=cfg.width, lpi=cfg.lpi,
                         disentangled=args.train_only == "st_disentangled", n_blend=int(data.db.verts.shape[1]))
        if args.train_only == "st_disentangled":        # as run() trains it
            cfg = replace(cfg, steps=cfg.disentangled_steps)
        rec = trained(args.train_only, mcfg, data, cfg, args.out, reuse=args.reuse, progress=True)
        return {"seconds": rec["seconds"], "final_loss": rec["history"][-1]["loss"]}
    return run(cfg, args.out, reuse=args.reuse, sections=args.sections)


if __name__ == "__main__":
    print(json.dumps(main(), indent=1))
