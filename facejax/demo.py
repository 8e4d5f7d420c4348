"""``facejax demo``: the main job on the embedded default, at demo size.

1. Builds a small SynthFaceDB (8 identities x 24 expressions + a few performances) and writes a shaded
   contact sheet (8 identities x 6 expressions) and a performance strip, then renders a few subjects
   with Mitsuba, complete and skin-only, through an expression sequence (``render_sheet.png``).
2. Trains a tiny blendweights -> landmarks MLP on it with the generic loop, saves a checkpoint,
   reloads it and checks the reloaded model reproduces the trained one.
"""

from __future__ import annotations

import json
import shutil
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from facejax import io, train
from facejax.data import synthfaces as sf
from facejax.data.synthfaces import database as sfdb
from facejax.nn import mlp
from facejax.render import preview

__all__ = ["run", "contact_sheet", "performance_strip", "render_sheet", "SHEET_EXPRESSIONS", "RENDER_SEQUENCE"]

SHEET_EXPRESSIONS = ("neutral", "smile", "jaw_open", "kiss", "brows_up", "eyes_closed_left")
RENDER_SEQUENCE = ((("neutral", 1.0),), (("smile", 0.5),), (("smile", 1.0),), (("smile", 1.0), ("jaw_open", 0.6)),
                   (("jaw_open", 1.0),), (("kiss", 1.0),))


def _save_png(path: Path, image: np.ndarray) -> None:
    import matplotlib.pyplot as plt
    plt.imsave(path, preview.to_srgb(image))


def contact_sheet(db: sfdb.Database, path: Path, *, identities=range(8), expressions=SHEET_EXPRESSIONS,
                  size: int = 160) -> Path:
    """Shaded renders (rows: identities, columns: expressions) of a database into one PNG."""
    ids = list(identities)
    ims = [preview.render(db.verts[i, sf.INDEX[e]], db.faces, db.albedo[i, sf.INDEX[e]].astype(np.float32),
                          size=size, yaw_deg=12.0)
           for i in ids for e in expressions]
    _save_png(path, preview.grid_image(ims, len(ids), len(expressions)))
    return path


def performance_strip(db: sfdb.Database, path: Path, *, sequence: int = 0, n_frames: int = 8,
                      size: int = 160) -> Path:
    """Evenly spaced frames of one performance (with its head motion), side by side."""
    meshes = sfdb.performance_meshes(db, sequence)
    seq = db.sequence(sequence)
    ident = jax.tree.map(lambda x: jnp.asarray(x[seq["subject"]]), db.identities)
    frames = np.linspace(0, len(meshes) - 1, n_frames).astype(int)
    alb = jax.jit(sf.albedo)
    ims = [preview.render(meshes[t], db.faces, np.asarray(alb(ident, jnp.asarray(db.uv), jnp.asarray(seq["weights"][t]))),
                          size=size) for t in frames]
    _save_png(path, preview.grid_image(ims, 1, n_frames))
    return path


def render_sheet(db: sfdb.Database, path: Path, *, identities=range(3), sequence=RENDER_SEQUENCE, size: int = 160,
                 spp: int = 16, resolution: str = "5k", complete: bool = True, progress: bool = True) -> Path:
    """Mitsuba renders (:func:`facejax.render.skin.render`, studio lighting) of the database's
    ``identities`` through an expression ``sequence`` (columns; each a tuple of (expression, weight)):
    per identity a skin-only row and, with ``complete``, a full-head row (:mod:`facejax.synth.head`:
    eyes, mouth, hair, shoulders, backdrop, with the skin cut open at the eyes and mouth)."""
    from PIL import Image
    from tqdm.auto import tqdm

    from facejax.render import camera, lighting, skin
    from facejax.synth import head

    cam = camera.camera(size, size, eye=(0.0, 0.0, 700.0), target=(0.0, -20.0, 0.0))
    env = lighting.envmap_emitter(lighting.studio())
    grid = sf.topology.grid_for(resolution)
    tops = {False: grid, True: head.open_topology(grid)} if complete else {False: grid}
    rows = []
    for i in tqdm(list(identities), desc="render sheet", disable=not progress):
        ident = jax.tree.map(lambda x: jnp.asarray(x[i]), db.identities)
        for full, top in tops.items():
            row = []
            for frame in sequence:
                b = sum(w * sf.one_hot(name) for name, w in frame)
                extras = head.scene(ident, b) if full else None
                r = skin.render(np.asarray(sf.face(ident, top.uv, b), np.float64), top.faces, cam,
                                albedo=np.asarray(sf.albedo(ident, top.uv, b), np.float64), uv=top.uv, envmap=env,
                                spp=spp, irradiance_samples=64, seed=i, extras=extras,
                                extra_labels=head.extra_labels(extras) if full else None)
                row.append(r.srgb)
            rows.append(np.concatenate(row, axis=1))
    Image.fromarray(np.round(np.concatenate(rows, axis=0) * 255).astype(np.uint8)).save(path)
    return path


def _train_landmark_mlp(db: sfdb.Database, run_dir: Path, steps: int) -> dict:
    """Fit identity 0's 68 landmarks as a function of its blendweights (one-hots plus performances)."""
    lms = np.asarray(db.landmarks["ibug68"][0])                      # (24, 68, 3)
    x = np.eye(sf.N_EXPRESSIONS, dtype=np.float32)
    y = (lms - lms[0]).reshape(sf.N_EXPRESSIONS, -1)                  # offsets from the neutral, mm
    data = {"x": jnp.asarray(x), "y": jnp.asarray(y)}
    cfg = train.TrainConfig(steps=steps, lr=3e-3, schedule="cosine", log_every=50, ckpt_every=steps, seed=0)
    params = mlp.init(jax.random.PRNGKey(0), [sf.N_EXPRESSIONS, 128, 128, y.shape[1]])

    def loss_fn(p, batch, key):
        pred = mlp.apply(p, batch["x"], activation="gelu")
        err = jnp.linalg.norm((pred - batch["y"]).reshape(len(pred), -1, 3), axis=-1)
        return jnp.mean(err ** 2), {"mean_error_mm": jnp.mean(err)}

    result = train.train(loss_fn, params, lambda step, key: data, cfg, run_dir=run_dir, resume=False,
                         progress=None)
    ckpt = io.load_checkpoint(result.checkpoint, params_template=params, config=cfg)
    trained = mlp.apply(result.state.params, data["x"], activation="gelu")
    reloaded = mlp.apply(ckpt.params, data["x"], activation="gelu")
    initial = float(jnp.mean(jnp.linalg.norm(y.reshape(sf.N_EXPRESSIONS, -1, 3), axis=-1)))
    return {"steps": int(ckpt.step), "checkpoint": str(result.checkpoint),
            "mean_landmark_offset_mm": initial,
            "final_mean_error_mm": float(result.history[-1]["aux"]["mean_error_mm"]),
            "reload_max_abs_diff": float(jnp.max(jnp.abs(trained - reloaded)))}


def _clear_demo_run(run: Path) -> None:
    """Remove an earlier demo run (its checkpoints and metrics log), refusing a folder that holds
    anything else: ``--out`` may point at a folder of the user's."""
    if not run.exists():
        return
    ours = {p for _, p in io.list_checkpoints(run)} | {run / train.METRICS_FILE}
    other = [p.name for p in run.iterdir() if p not in ours]
    if other:
        raise ValueError(f"{run} holds files that are not a demo training run (e.g. {other[0]!r}); "
                         "refusing to delete them: use another --out")
    for p in ours:
        shutil.rmtree(p) if p.is_dir() else p.unlink(missing_ok=True)


def run(out_dir: str | Path = "out/demo", *, n_identities: int = 8, steps: int = 300) -> dict:
    """Run the demo into ``out_dir``; returns (and writes as ``summary.json``) what it measured."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    cfg = sfdb.DatabaseConfig(n_identities=n_identities, n_validation=1, n_performance_subjects=2,
                              n_sequences=3, frames=(90, 150))
    # overwrite: the folder is the demo's own, rebuilt when --identities changes
    db = sfdb.load_database(sfdb.build_database(cfg, out / "synthfacedb", overwrite=True))
    t_db = time.perf_counter() - t0
    sheet = contact_sheet(db, out / "contact_sheet.png", identities=range(min(8, n_identities)))
    strip = performance_strip(db, out / "performance_strip.png")
    renders = render_sheet(db, out / "render_sheet.png", identities=range(min(3, n_identities)))
    _clear_demo_run(out / "run")                          # rerunning the demo trains afresh
    fit = _train_landmark_mlp(db, out / "run", steps)
    summary = {"database": str(db.path), "database_seconds": round(t_db, 2),
               "n_meshes": int(np.prod(db.verts.shape[:2])), "n_vertices": int(db.verts.shape[2]),
               "contact_sheet": str(sheet), "performance_strip": str(strip), "render_sheet": str(renders),
               "landmark_mlp": fit,
               "total_seconds": round(time.perf_counter() - t0, 2)}
    (out / "summary.json").write_text(json.dumps(summary, indent=1))
    return summary
