"""Shape Transformer on the real-dataset protocols of the thesis: COMA, DFAUST and MANO (thesis Sec. 3.3.2).

    python -m experiments.shape_transformer_protocols --dataset coma --path DIR --out out/st_coma
    python -m experiments.shape_transformer_protocols --dataset dfaust --path DIR --out out/st_dfaust --steps 20000
    python -m experiments.shape_transformer_protocols --dataset mano --path DIR --out out/st_mano --reuse

``DIR`` holds the dataset in its published layout (:func:`facejax.data.shape_protocols.load_protocol`).
Per protocol (thesis Sec. 3.3.2): the canonical shape is the mean training shape (COMA, MANO) or the mean of the
training rest shapes (DFAUST); C = D = 64 (COMA, MANO) or 128 (DFAUST); every vertex is seen by the encoder
and the decoder, in training and in evaluation. Training is Adam with a linear warm-up and gradient-norm
clipping 1.0 (our choice); the default length is the thesis's epoch count (300 for COMA and MANO, 170 for
DFAUST) converted to steps, which is far beyond 2 CPU cores: pass ``--steps`` there.

Evaluation (our metric): per-vertex Euclidean error in mm of the auto-encoded shapes; ``mean ± std`` and
``median`` over all vertices of all meshes of a split (Table 3.1 statistics), for a random subset of the
training shapes (``--train-shapes``, default 200) and every validation / test shape the protocol defines;
beside it PCA with as many components as the code has dimensions (fewer when the training set cannot
support them), fitted on the same training shapes.

Trained parameters are cached in ``OUT/params.pkl`` (``--reuse`` loads them instead of training); the
training run checkpoints to ``OUT/run`` so an interrupted run resumes. Writes ``OUT/results.json`` and
``OUT/results.md`` (the thesis's numbers beside ours).
"""

from __future__ import annotations

import argparse
import json
import math
import pickle
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from experiments.shape_transformer import THESIS as _THESIS
from facejax import train as _train
from facejax.data import shape_protocols as protocols
from facejax.models import pca
from facejax.models import shape_transformer as st

DATASETS = ("coma", "dfaust", "mano")
WIDTH = {"coma": 64, "dfaust": 128, "mano": 64}     # C = D (thesis Sec. 3.3.2)
BATCH = {"coma": 16, "dfaust": 8, "mano": 16}       # our choice
EPOCHS = {"coma": 300, "dfaust": 170, "mano": 300}  # DFAUST: the thesis; COMA, MANO: our choice

# The thesis's numbers (Sec. 3.3.2). THESIS of experiments.shape_transformer carries the means; Table 3.1's
# std and median and Table 3.2's model size are added here.
THESIS = {
    "coma": {"test": {"mean": _THESIS["coma_mean_mm"], "std": 0.313, "median": 0.323},
             "seconds_per_epoch": 400.0},
    "dfaust": {"train": {"mean": _THESIS["dfaust_train_val_mm"][0]},
               "val": {"mean": _THESIS["dfaust_train_val_mm"][1]}, "n_params": 2.1e6},
    "mano": {"train": {"mean": _THESIS["mano_train_val_mm"][0]}, "val": {"mean": _THESIS["mano_train_val_mm"][1]}},
}


@dataclass(frozen=True)
class Config:
    """Settings of one protocol run. ``None`` fields take the dataset's default (``WIDTH``, ``BATCH``;
    ``steps``: ``EPOCHS`` epochs of the training set). ``lr`` and ``warmup`` are our choice (Adam 1e-4,
    1,000-step warm-up, capped at a tenth of the run). ``n_vertices``: required vertex count (default the
    published one). ``n_val``: MANO's validation size. ``train_shapes``: training shapes evaluated;
    ``eval_shapes``: cap on the validation / test shapes evaluated (None: all, as the protocol says)."""
    dataset: str = "coma"
    width: int | None = None
    steps: int | None = None
    batch: int | None = None
    lr: float = 1e-4
    warmup: int = 1000
    seed: int = 0
    n_vertices: int | None = None
    n_val: int = 70
    train_shapes: int = 200
    eval_shapes: int | None = None
    eval_batch: int = 8
    calibration_batches: int = 16

    def __post_init__(self):
        if self.dataset not in DATASETS:
            raise ValueError(f"dataset must be one of {DATASETS}, got {self.dataset!r}")
        for name in ("width", "steps", "batch", "eval_shapes"):
            v = getattr(self, name)
            if v is not None and v < 1:
                raise ValueError(f"{name} must be a positive integer or None, got {v}")
        if not self.lr > 0 or self.warmup < 0 or self.train_shapes < 1 or self.eval_batch < 1 \
                or self.calibration_batches < 1:
            raise ValueError("lr, train_shapes, eval_batch and calibration_batches must be positive, warmup >= 0")

    @property
    def model(self) -> st.Config:
        w = self.width or WIDTH[self.dataset]
        return st.Config(width=w, code=w)

    @property
    def batch_size(self) -> int:
        return self.batch or BATCH[self.dataset]

    def train_steps(self, n_train: int) -> int:
        return self.steps or EPOCHS[self.dataset] * math.ceil(n_train / self.batch_size)


# ------------------------------------------------------------------------------------------------ data

def load_split(cfg: Config, path) -> protocols.ShapeSplit:
    """The protocol's split of the dataset at ``path`` (mm)."""
    kw = {"coma": {}, "dfaust": {"seed": cfg.seed}, "mano": {"seed": cfg.seed, "n_val": cfg.n_val}}[cfg.dataset]
    return protocols.load_protocol(cfg.dataset, path, n_vertices=cfg.n_vertices, **kw)


def split_sizes(split: protocols.ShapeSplit, dataset: str) -> dict:
    """Shapes per split; for DFAUST also sequences (frame names are ``<sequence>.<t>``)."""
    out = {k: int(len(getattr(split, k))) for k in ("train", "val", "test")}
    if dataset == "dfaust":
        out["sequences"] = {k: len({str(n).rsplit(".", 1)[0] for n in getattr(split, f"{k}_names")})
                            for k in ("train", "val", "test")}
    return out


# ---------------------------------------------------------------------------------------------- training

def train_model(canonical: np.ndarray, offsets: np.ndarray, normaliser: st.Normaliser, cfg: Config,
                run_dir: Path | None = None, *, progress: bool = True):
    """Train a Shape Transformer on training ``offsets`` (S, V, 3) mm from ``canonical`` (V, 3) mm, all
    vertices in encoder and decoder; BatchNorm statistics calibrated on training batches afterwards.
    Returns ``(params, history, steps, seconds)``."""
    mcfg = cfg.model
    steps = cfg.train_steps(len(offsets))
    params = st.init(jax.random.PRNGKey(cfg.seed), mcfg, normaliser)
    tcfg = _train.TrainConfig(steps=steps, lr=cfg.lr, warmup_steps=min(cfg.warmup, steps // 10), clip_norm=1.0,
                              batch_size=cfg.batch_size, log_every=max(steps // 100, 1),
                              ckpt_every=max(steps // 20, 1), seed=cfg.seed)
    sampler = st.make_sampler(canonical, offsets, cfg.batch_size)
    t0 = time.perf_counter()
    res = _train.train(st.make_loss_fn(mcfg), params, sampler, tcfg, run_dir=run_dir, progress=progress)
    keys = jax.random.split(jax.random.PRNGKey(cfg.seed + 1), cfg.calibration_batches)
    params = st.calibrate_batchnorm(res.state.params, mcfg, (sampler(i, k) for i, k in enumerate(keys)))
    return jax.device_get(params), res.history, steps, time.perf_counter() - t0


def trained(split: protocols.ShapeSplit, cfg: Config, out: Path, *, reuse: bool = False,
            progress: bool = True) -> dict:
    """Train (or with ``reuse`` load from ``out/params.pkl``) the model of ``split``; returns the cached
    record ``{"params", "model", "dataset", "vertices", "history", "steps", "seconds"}``. A run interrupted
    before it cached its parameters resumes from its newest checkpoint in ``out/run`` (then ``history`` and
    ``seconds`` cover the resumed part only)."""
    cache = out / "params.pkl"
    mcfg = cfg.model
    if reuse and cache.exists():
        rec = pickle.loads(cache.read_bytes())
        if rec.get("model") != asdict(mcfg) or rec.get("dataset") != cfg.dataset \
                or rec.get("vertices") != split.train.shape[1]:
            raise ValueError(f"{cache} holds a {rec.get('dataset')} model {rec.get('model')} on "
                             f"{rec.get('vertices')} vertices, not the requested {cfg.dataset} model {asdict(mcfg)} "
                             f"on {split.train.shape[1]}; drop --reuse or use another --out")
        return rec
    canonical, offsets, normaliser = st.prepare_dataset(split.train, canonical=split.canonical)
    params, hist, steps, sec = train_model(canonical, offsets, normaliser, cfg, out / "run", progress=progress)
    rec = {"params": params, "model": asdict(mcfg), "dataset": cfg.dataset, "vertices": int(split.train.shape[1]),
           "history": hist, "steps": steps, "seconds": sec}
    cache.write_bytes(pickle.dumps(rec))
    return rec


# -------------------------------------------------------------------------------------------- evaluation

def reconstructor(params: dict, mcfg: st.Config, canonical: np.ndarray, batch: int = 8):
    """``f(shapes (S, V, 3) mm) -> (S, V, 3) mm``: encode every vertex, decode every vertex, ``batch`` shapes
    per call (the last batch padded, so one compilation serves all)."""
    canon = jnp.asarray(canonical, jnp.float32)

    @jax.jit
    def run(p, canon, shapes):      # params as arguments, not baked-in constants
        pts = jnp.broadcast_to(canon, shapes.shape)
        z = st.encode(p, mcfg, pts, shapes - canon)
        return canon + st.decode(p, mcfg, z, pts)

    def f(shapes):
        shapes = np.asarray(shapes, np.float32)
        out = []
        for i in range(0, len(shapes), batch):
            s = shapes[i:i + batch]
            pad = batch - len(s)
            s = np.concatenate([s, np.repeat(s[-1:], pad, 0)]) if pad else s
            out.append(np.asarray(run(params, canon, s))[:batch - pad])
        return np.concatenate(out) if out else np.zeros_like(shapes)

    return f


def eval_indices(n: int, limit: int | None, seed: int) -> np.ndarray:
    """All of ``range(n)``, or a sorted random subset of ``limit`` (``numpy.random.default_rng(seed)``)."""
    if limit is None or limit >= n:
        return np.arange(n)
    return np.sort(np.random.default_rng(seed).choice(n, limit, replace=False))


def pca_components(cfg: Config, n_train: int, n_vertices: int) -> int:
    """PCA size: the code size D, capped by what ``n_train`` shapes support (N - 1) and by 3V."""
    return max(1, min(cfg.model.code, n_train - 1, 3 * n_vertices))


def evaluate(params: dict, split: protocols.ShapeSplit, cfg: Config) -> dict:
    """Table 3.1 statistics (mm) of the Shape Transformer and of PCA per split: ``{split: {"n_shapes",
    "shape_transformer": {mean, std, median}, "pca": {...}}}`` for train (subset), and val / test where the
    protocol has them."""
    mcfg = cfg.model
    rec = reconstructor(params, mcfg, split.canonical, cfg.eval_batch)
    model = pca.fit_pca(split.train, pca_components(cfg, len(split.train), split.train.shape[1]))
    out = {}
    for name in ("train", "val", "test"):
        shapes = getattr(split, name)
        if len(shapes) == 0:
            continue
        idx = eval_indices(len(shapes), cfg.train_shapes if name == "train" else cfg.eval_shapes, cfg.seed)
        gt = shapes[idx]
        out[name] = {"n_shapes": int(len(idx)),
                     "shape_transformer": protocols.summary(protocols.vertex_errors(rec(gt), gt)),
                     "pca": protocols.summary(protocols.vertex_errors(np.asarray(pca.reconstruct(model, gt)), gt))}
    return out


# ------------------------------------------------------------------------------------------------- report

def _fmt(s: dict | None) -> tuple[str, str]:
    if not s:
        return "-", "-"
    mean = f"{s['mean']:.3f}" + (f" ± {s['std']:.3f}" if "std" in s else "")
    return mean, f"{s['median']:.3f}" if "median" in s else "-"


def report(res: dict) -> str:
    """Markdown: errors per split (ours, PCA, thesis), model size and training time."""
    m = res["model"]
    lines = [f"# Shape Transformer on {res['dataset'].upper()} (thesis Sec. 3.3.2)", "",
             f"{res['vertices']} vertices; split sizes {res['split_sizes']}. Model C = D = {m['width']}, "
             f"{m['n_params']:,} parameters; {m['steps']} steps of batch {m['batch']} "
             f"({m['epochs']:.2f} epochs) in {m['train_seconds']:.0f} s with compilation and calibration; "
             f"{m['seconds_per_epoch']:.1f} s / epoch at the steady rate. "
             f"PCA: {res['pca_components']} components. Errors in mm over all vertices of all evaluated meshes.", "",
             "| split | shapes | ours mean ± std | ours median | PCA mean ± std | PCA median | thesis mean | "
             "thesis median |", "|---|---|---|---|---|---|---|---|"]
    thesis = res["thesis"]
    for name, e in res["errors"].items():
        ours, p, t = _fmt(e["shape_transformer"]), _fmt(e["pca"]), _fmt(thesis.get(name))
        lines.append(f"| {name} | {e['n_shapes']} | {ours[0]} | {ours[1]} | {p[0]} | {p[1]} | {t[0]} | {t[1]} |")
    extra = {k: v for k, v in thesis.items() if not isinstance(v, dict)}
    if extra:
        lines += ["", "Thesis: " + ", ".join(f"{k} {v:g}" for k, v in extra.items()) + "."]
    return "\n".join(lines) + "\n"


def steady_step_seconds(history: list[dict]) -> float | None:
    """Seconds per training step between the first and the last logged step (compilation excluded);
    None with fewer than two records."""
    if len(history) < 2 or history[-1]["step"] <= history[0]["step"]:
        return None
    return (history[-1]["wall_time"] - history[0]["wall_time"]) / (history[-1]["step"] - history[0]["step"])


def run(cfg: Config, path, out: Path, *, reuse: bool = False, progress: bool = True) -> dict:
    """Load, train (or reuse), evaluate; writes ``out/results.json`` and ``out/results.md``."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    split = load_split(cfg, path)
    rec = trained(split, cfg, out, reuse=reuse, progress=progress)
    params = rec["params"]
    errors = evaluate(params, split, cfg)
    n_train = len(split.train)
    epochs = rec["steps"] * cfg.batch_size / n_train
    step_s = steady_step_seconds(rec["history"])
    epoch_s = float(rec["seconds"]) / epochs if step_s is None else step_s * n_train / cfg.batch_size
    res = {"dataset": cfg.dataset, "config": asdict(cfg), "vertices": int(split.train.shape[1]),
           "split_sizes": split_sizes(split, cfg.dataset),
           "model": {"width": cfg.model.width, "code": cfg.model.code, "n_params": st.n_params(params),
                     "steps": int(rec["steps"]), "batch": cfg.batch_size, "epochs": epochs,
                     "train_seconds": float(rec["seconds"]), "seconds_per_step": step_s,
                     "seconds_per_epoch": epoch_s,
                     "final_loss": rec["history"][-1]["loss"] if rec["history"] else None},
           "pca_components": pca_components(cfg, n_train, split.train.shape[1]),
           "errors": errors, "thesis": THESIS[cfg.dataset]}
    (out / "results.json").write_text(json.dumps(res, indent=1))
    (out / "results.md").write_text(report(res))
    return res


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--dataset", choices=DATASETS, required=True)
    ap.add_argument("--path", type=Path, required=True, help="dataset folder in its published layout")
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--steps", type=int, help="training steps (default: the thesis's epochs)")
    ap.add_argument("--batch", type=int, help="shapes per step (default 16; DFAUST 8)")
    ap.add_argument("--width", type=int, help="token width C = code size D (default 64; DFAUST 128)")
    ap.add_argument("--lr", type=float, default=Config.lr)
    ap.add_argument("--warmup", type=int, default=Config.warmup)
    ap.add_argument("--seed", type=int, default=Config.seed, help="model init, batches and DFAUST/MANO splits")
    ap.add_argument("--n-vertices", type=int, help="vertex count to require (default: the published one)")
    ap.add_argument("--n-val", type=int, default=Config.n_val, help="MANO validation shapes")
    ap.add_argument("--train-shapes", type=int, default=Config.train_shapes, help="training shapes evaluated")
    ap.add_argument("--eval-shapes", type=int, help="cap on validation / test shapes evaluated (default all)")
    ap.add_argument("--eval-batch", type=int, default=Config.eval_batch)
    ap.add_argument("--reuse", action="store_true", help="load OUT/params.pkl instead of training")
    ap.add_argument("--no-progress", action="store_true")
    a = ap.parse_args(argv)
    cfg = Config(dataset=a.dataset, width=a.width, steps=a.steps, batch=a.batch, lr=a.lr, warmup=a.warmup,
                 seed=a.seed, n_vertices=a.n_vertices, n_val=a.n_val, train_shapes=a.train_shapes,
                 eval_shapes=a.eval_shapes, eval_batch=a.eval_batch)
    return run(cfg, a.path, a.out, reuse=a.reuse, progress=not a.no_progress)


if __name__ == "__main__":
    print(json.dumps(main()["errors"], indent=1))
