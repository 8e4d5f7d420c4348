"""``facejax demo``: the main job on the embedded default face model, at demo size.

1. Samples identities of the face model (default the ICT-FaceKit model that ships with the package;
   ``face_model="synthfaces"`` for the procedural one), evaluates them in SynthFaceDB's 24 named
   expressions (the ICT model maps them onto its 53 shapes, :data:`facejax.data.ict.model.SYNTHFACES_MAP`)
   into ``faces.npz``, and writes a shaded contact sheet (8 identities x 6 expressions, software
   preview) and a performance strip, then renders a few subjects with Mitsuba, skin-only and
   complete, through an expression sequence (``render_sheet.png``).
2. Trains a tiny blendweights -> landmarks MLP on identity 0 with the generic loop, saves a
   checkpoint, reloads it and checks the reloaded model reproduces the trained one.
"""

from __future__ import annotations

import json
import shutil
import time
from pathlib import Path
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from tqdm.auto import tqdm

from facejax import io, train
from facejax.data.face_models import get_face_model
from facejax.data.synthfaces import EXPRESSIONS as NAMED_EXPRESSIONS
from facejax.nn import mlp
from facejax.render import preview
from facejax.synth import training_data

__all__ = ["run", "build_faces", "Faces", "contact_sheet", "performance_strip", "render_sheet",
           "SHEET_EXPRESSIONS", "RENDER_SEQUENCE"]

SHEET_EXPRESSIONS = ("neutral", "smile", "jaw_open", "kiss", "brows_up", "eyes_closed_left")
RENDER_SEQUENCE = ((("neutral", 1.0),), (("smile", 0.5),), (("smile", 1.0),), (("smile", 1.0), ("jaw_open", 0.6)),
                   (("jaw_open", 1.0),), (("kiss", 1.0),))
_SF_CENTRE, _ICT_CENTRE = (0.0, -15.0, 0.0), (0.0, -10.0, 20.0)     # what the preview camera looks at, mm


class Faces(NamedTuple):
    """A face model's identities in SynthFaceDB's named expressions (:data:`NAMED_EXPRESSIONS`):
    ``verts`` (I, 24, V, 3) mm on the model's default mesh (``mesh``), ``landmarks`` (I, 24, 68, 3) mm
    (iBUG-68, exact), ``idents`` (a pytree with a leading axis I)."""
    face_model: object
    idents: object
    mesh: object
    verts: np.ndarray
    landmarks: np.ndarray

    def ident(self, i: int):
        return jax.tree.map(lambda x: x[i], self.idents)


def _b(fm, frame) -> np.ndarray:
    """Blendweights of a frame ((name, weight), ...) of named expressions."""
    return sum(w * fm.blendweights(name) for name, w in frame)


def build_faces(face_model=None, n_identities: int = 8, *, seed: int = 0, path: Path | None = None) -> Faces:
    """:class:`Faces` of ``n_identities`` identities: subjects ``0..n-1`` of the dataset builders
    (:func:`facejax.synth.datasets.subject_identity`; for SynthFaceDB the identities of
    ``build_database`` with the same ``seed``); with ``path``, also written there as ``.npz`` (verts,
    faces, uv, landmarks)."""
    fm = get_face_model(face_model)
    key_id = jax.random.split(jax.random.PRNGKey(seed), 3)[0]          # the builders' identity key
    idents = training_data.sample_identities(fm, key_id, n_identities)
    mesh = fm.mesh()
    bs = np.stack([fm.blendweights(e) for e in NAMED_EXPRESSIONS]).astype(np.float32)
    verts = training_data.surfaces_of_all(fm, idents, mesh.uv, bs)
    lm_uv = fm.landmark_uv("ibug68")
    landmarks = training_data.surfaces_of_all(fm, idents, lm_uv, bs)
    faces = Faces(fm, idents, mesh, verts, landmarks)
    if path is not None:
        np.savez_compressed(path, verts=verts.astype(np.float32), faces=np.asarray(mesh.faces), uv=np.asarray(mesh.uv),
                            landmarks=landmarks.astype(np.float32), expressions=np.array(NAMED_EXPRESSIONS),
                            face_model=fm.name)
    return faces


def _save_png(path: Path, image: np.ndarray) -> None:
    import matplotlib.pyplot as plt
    plt.imsave(path, preview.to_srgb(image))


def _preview(fm, ident, b, verts, mesh, size: int, yaw_deg: float = 12.0) -> np.ndarray:
    """One software-preview render: the ICT model's opaque head parts (eyes and teeth in), or a
    surface mesh with the model's albedo."""
    if fm.name == "ict":
        from facejax.synth import ict_head
        v, f, a = ict_head.preview_mesh(ident, b, model=fm)
        return preview.render(v, f, a, size=size, yaw_deg=yaw_deg, center=_ICT_CENTRE)
    a = np.asarray(fm.albedo(ident, mesh.uv, b), np.float32)
    return preview.render(verts, mesh.faces, a, size=size, yaw_deg=yaw_deg, center=_SF_CENTRE)


def contact_sheet(faces: Faces, path: Path, *, identities=range(8), expressions=SHEET_EXPRESSIONS,
                  size: int = 160) -> Path:
    """Shaded previews (rows: identities, columns: named expressions) of :class:`Faces` into one PNG."""
    fm, ids = faces.face_model, list(identities)
    ims = [_preview(fm, faces.ident(i), fm.blendweights(e), faces.verts[i, NAMED_EXPRESSIONS.index(e)], faces.mesh,
                    size) for i in ids for e in expressions]
    _save_png(path, preview.grid_image(ims, len(ids), len(expressions)))
    return path


def performance_strip(faces: Faces, path: Path, *, subject: int = 0, n_frames: int = 8, kind: str = "dialogue",
                      size: int = 160, seed: int = 1) -> Path:
    """Evenly spaced frames of one SynthFaceDB performance (:func:`training_data.performance_weights`)
    played on identity ``subject``, side by side."""
    fm = faces.face_model
    bs = training_data.performance_weights(fm, jax.random.PRNGKey(seed), 90, kind)
    frames = np.linspace(0, len(bs) - 1, n_frames).astype(int)
    ident = faces.ident(subject)
    verts = training_data.surfaces(fm, ident, faces.mesh.uv, bs[frames])
    ims = [_preview(fm, ident, bs[t], verts[k], faces.mesh, size, yaw_deg=0.0) for k, t in enumerate(frames)]
    _save_png(path, preview.grid_image(ims, 1, n_frames))
    return path


def _sf_render_row(fm, ident, sequence, size, spp, full, seed):
    """SynthFaceDB: the skin (open at eyes and mouth when ``full``) with :mod:`facejax.synth.head`'s parts."""
    from facejax.data import synthfaces as sf
    from facejax.render import camera, lighting, skin
    from facejax.synth import head

    cam = camera.camera(size, size, eye=(0.0, 0.0, 700.0), target=(0.0, -20.0, 0.0))
    env = lighting.envmap_emitter(lighting.studio())
    grid = sf.topology.grid_for("5k")
    top = head.open_topology(grid) if full else grid
    row = []
    for frame in sequence:
        b = _b(fm, frame)
        extras = head.scene(ident, b) if full else None
        r = skin.render(np.asarray(sf.face(ident, top.uv, b), np.float64), top.faces, cam,
                        albedo=np.asarray(sf.albedo(ident, top.uv, b), np.float64), uv=top.uv, envmap=env,
                        spp=spp, irradiance_samples=64, seed=seed, extras=extras,
                        extra_labels=head.extra_labels(extras) if full else None)
        row.append(r.srgb)
    return row


def _ict_render_row(fm, ident, sequence, size, spp, full, seed):
    """ICT: :func:`facejax.synth.ict_head.render`, every part (``full``) or the skin alone."""
    from facejax.synth import ict_head

    cam = ict_head.portrait_camera(size, yaw_deg=10.0)
    parts = None if full else dict(eyes=False, lashes=False, mouth=False, shoulders=False, background=False)
    return [ict_head.render(ident, _b(fm, frame), cam, hair="auto" if full else False, parts=parts, spp=spp,
                            irradiance_samples=64, seed=seed, model=fm).srgb for frame in sequence]


def render_sheet(faces: Faces, path: Path, *, identities=range(3), sequence=RENDER_SEQUENCE, size: int = 160,
                 spp: int = 16, complete: bool = True, progress: bool = True) -> Path:
    """Mitsuba renders (:func:`facejax.render.skin.render`, studio lighting) of ``identities`` through an
    expression ``sequence`` (columns; each a tuple of (named expression, weight)): per identity a
    skin-only row and, with ``complete``, a full-head row (eyes, mouth, hair, shoulders, backdrop:
    :mod:`facejax.synth.ict_head` for the ICT model, :mod:`facejax.synth.head` for SynthFaceDB)."""
    from PIL import Image

    fm = faces.face_model
    row_of = _ict_render_row if fm.name == "ict" else _sf_render_row
    rows = []
    for i in tqdm(list(identities), desc="render sheet", disable=not progress):
        for full in ((False, True) if complete else (False,)):
            rows.append(np.concatenate(row_of(fm, faces.ident(i), sequence, size, spp, full, i), axis=1))
    Image.fromarray(np.round(np.clip(np.concatenate(rows, axis=0), 0, 1) * 255).astype(np.uint8)).save(path)
    return path


def _train_landmark_mlp(faces: Faces, run_dir: Path, steps: int) -> dict:
    """Fit identity 0's 68 landmarks as a function of its named-expression one-hots."""
    lms = np.asarray(faces.landmarks[0])                              # (24, 68, 3)
    n = len(NAMED_EXPRESSIONS)
    x = np.eye(n, dtype=np.float32)
    y = (lms - lms[NAMED_EXPRESSIONS.index("neutral")]).reshape(n, -1)      # offsets from the neutral, mm
    data = {"x": jnp.asarray(x), "y": jnp.asarray(y)}
    cfg = train.TrainConfig(steps=steps, lr=3e-3, schedule="cosine", log_every=50, ckpt_every=steps, seed=0)
    params = mlp.init(jax.random.PRNGKey(0), [n, 128, 128, y.shape[1]])

    def loss_fn(p, batch, key):
        pred = mlp.apply(p, batch["x"], activation="gelu")
        err = jnp.linalg.norm((pred - batch["y"]).reshape(len(pred), -1, 3), axis=-1)
        return jnp.mean(err ** 2), {"mean_error_mm": jnp.mean(err)}

    result = train.train(loss_fn, params, lambda step, key: data, cfg, run_dir=run_dir, resume=False,
                         progress=None)
    ckpt = io.load_checkpoint(result.checkpoint, params_template=params, config=cfg)
    trained = mlp.apply(result.state.params, data["x"], activation="gelu")
    reloaded = mlp.apply(ckpt.params, data["x"], activation="gelu")
    initial = float(jnp.mean(jnp.linalg.norm(y.reshape(n, -1, 3), axis=-1)))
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


def run(out_dir: str | Path = "out/demo", *, n_identities: int = 8, steps: int = 300, face_model=None,
        render: bool = True) -> dict:
    """Run the demo into ``out_dir`` on ``face_model`` (None: the default, the ICT model; ``"synthfaces"``:
    the procedural one); ``render=False`` skips the Mitsuba render sheet. Returns (and writes as
    ``summary.json``) what it measured."""
    fm = get_face_model(face_model)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    faces = build_faces(fm, n_identities, path=out / "faces.npz")
    t_faces = time.perf_counter() - t0
    sheet = contact_sheet(faces, out / "contact_sheet.png", identities=range(min(8, n_identities)))
    strip = performance_strip(faces, out / "performance_strip.png")
    renders = render_sheet(faces, out / "render_sheet.png", identities=range(min(3, n_identities))) if render else None
    _clear_demo_run(out / "run")                          # rerunning the demo trains afresh
    fit = _train_landmark_mlp(faces, out / "run", steps)
    summary = {"face_model": fm.name, "faces": str(out / "faces.npz"), "faces_seconds": round(t_faces, 2),
               "n_meshes": int(np.prod(faces.verts.shape[:2])), "n_vertices": int(faces.verts.shape[2]),
               "contact_sheet": str(sheet), "performance_strip": str(strip),
               "render_sheet": None if renders is None else str(renders), "landmark_mlp": fit,
               "total_seconds": round(time.perf_counter() - t0, 2)}
    (out / "summary.json").write_text(json.dumps(summary, indent=1))
    return summary
