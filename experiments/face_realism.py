"""Realism against a detector trained on real photographs: dlib on full-head renders of both face models.

    python -m experiments.face_realism                   # 200 renders per model, 256 px, 8 spp
    python -m experiments.face_realism --n 20 --size 192 --spp 4 --models ict

A render takes 5-15 s on 2 shared CPU cores, nearly independent of ``--spp`` (16 spp costs about 1 s
more than 8: the scene set-up, the per-vertex irradiance and the label passes dominate); the default
run took 68 minutes there (median render 10.2 s SynthFaceDB, 8.2 s ICT). Reruns load the cached
renders (about 15 s).

For each face model (``--models``, default both: SynthFaceDB, :data:`facejax.data.synthfaces.model.SYNTHFACES`,
and the ICT-FaceKit head, :data:`facejax.data.ict.model.ICT`) the experiment renders ``--n`` full-head
images (skin, eyes, mouth, a hair shell, shoulders, backdrop; Mitsuba through
:func:`facejax.render.skin.render`) and runs the dlib peer (:mod:`experiments.dlib_peer`: HOG face
detector + the 68-point iBUG shape predictor, trained on 300-W photographs) on them. The less a
render looks like a photograph to dlib, the less often it finds the face and the further off it places
the points.

Sampling (:func:`sample`): image ``i`` draws everything from ``(--seed, i)`` alone, so each image is
reproducible by itself and both models get the same draws:

* identity: ``fm.sample_identity(jax.random.fold_in(PRNGKey(seed), i))`` (the same key for both models;
  their identity spaces differ);
* expression: neutral with probability :data:`P_NEUTRAL`, else one of SynthFaceDB's 23 other named
  expressions, uniformly, at a weight uniform in :data:`WEIGHT_RANGE`; SynthFaceDB renders the 24-vector
  as it is, ICT through :meth:`~facejax.data.ict.model.ICTFaceModel.from_synthfaces` (its FACS table,
  :data:`facejax.data.ict.model.SYNTHFACES_MAP`);
* camera yaw uniform in +-:data:`YAW_DEG` degrees (:func:`camera`: the same framing for both models,
  scaled to each model's face size, see :data:`FRAMING`: the inter-ocular distance spans about 23% of
  the image width in both);
* lighting (:func:`environment`): :func:`facejax.render.lighting.studio` (turned by up to
  +-:data:`STUDIO_YAW_DEG`) or :func:`~facejax.render.lighting.outdoor` (sun elevation 15-70 degrees,
  turbidity 2-6, turned by up to +-:data:`OUTDOOR_YAW_DEG`, so the sun may be beside or behind the
  head) with probability 1/2 each, turned with :func:`facejax.render.lighting.rotate`;
* the style seed (hair colour and length, clothes, backdrop; :func:`facejax.synth.head.style`) and the
  render's sample seed.

Both heads get a hair shell (:data:`HAIR`; long hair as strands costs 2-3x a render), the same
irradiance samples and the same camera samples per pixel.

Labels (:func:`labels`): :func:`facejax.synth.contour_landmarks.ibug68_2d_labels` of the rendered
identity, expression and camera, projected with :func:`facejax.render.camera.project` (pixel centres at
+0.5, the peer's convention): ``surface`` (the model's exact iBUG-68 points) and ``contour`` (jaw points
0-16 moved onto the view's occluding contour, where 300-W annotators click them).

Cache: each render and its labels go to ``--out/<model>/<config>/<i>.npz`` (written atomically) as soon
as they are made; a rerun with the same settings skips them, so an interrupted run resumes.

Measurements (per model, ``results.json`` ``models.<name>``):

* ``detection_rate``, ``n``, ``n_found``: the frontal HOG detector in detector mode
  (``detect_landmarks(images)``, no boxes); ``n_off_face``: found boxes whose centre lies outside the
  ground truth's bounding box (a false detection);
* ``detector``: NME of the detector-mode points over the found images, ``{label_set: {mean, median}}``
  for ``contour`` (all 68 against the contour labels), ``surface`` (all 68 against the surface points),
  ``inner`` (the 51 inner points 17-67, the same in both label sets) and ``jaw_contour`` /
  ``jaw_surface`` (points 0-16); all normalised by the ground truth's outer-eye-corner distance (300-W),
  as fractions (x 100 for the percentages papers quote);
* ``predictor``: the same NMEs of the shape predictor alone, started from boxes made from the contour
  labels (:func:`experiments.dlib_peer.box_from_landmarks`) on every image: "placed" apart from "found";
* ``framing``: the ground truth's inter-ocular distance and the width of its bounding box, pixels and
  fraction of the image width (mean over images), and the camera distance;
* ``render_seconds_median`` and ``render_seconds_total``: the Mitsuba renders' own time, as cached
  (``wall_seconds`` at the top level is this run's, which a cached rerun makes short).

``results.json`` also holds the ``config``; ``results.md`` the table (both models side by side) and
``face_realism.png`` a few renders per model with the contour labels (green), the surface jaw points
where they differ (cyan) and dlib's detector-mode points (red).
"""

from __future__ import annotations

import argparse
import functools
import io
import json
import time
from pathlib import Path
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from tqdm.auto import tqdm

from experiments import dlib_peer
from facejax import atomic
from facejax.data import synthfaces as sf
from facejax.data.ict.model import ICT
from facejax.data.synthfaces.model import SYNTHFACES
from facejax.render import camera as _camera
from facejax.render import lighting, skin
from facejax.synth import head, ict_head
from facejax.synth.contour_landmarks import camera_centre_of, ibug68_2d_labels

MODELS = {"synthfaces": SYNTHFACES, "ict": ICT}
EXPRESSIONS = tuple(sf.EXPRESSIONS)          # SynthFaceDB's 24 names, "neutral" first; ICT maps them
P_NEUTRAL = 0.2
WEIGHT_RANGE = (0.3, 0.7)                    # "moderate" expression weights
YAW_DEG = 30.0
STUDIO_YAW_DEG = 60.0                        # the studio turned by up to this much (the key stays in front)
OUTDOOR_YAW_DEG = 150.0                      # the sun anywhere but straight behind the head
IRRADIANCE_SAMPLES = 64
HAIR = "shell"                               # both models: the hair shell (strands cost 2-3x a render)
ENV_SIZE = (128, 256)
SUN_IRRADIANCE, SKY_RADIANCE = 4.0, 0.35      # outdoor: about as bright on the face as the studio's key
INNER = np.arange(17, 68)
JAW = np.arange(0, 17)
CACHE_VERSION = 1
RESULT_KEYS = ("detection_rate", "n", "n_found", "n_off_face", "detector", "predictor", "framing",
               "render_seconds_median", "render_seconds_total")
NME_KEYS = ("contour", "surface", "inner", "jaw_contour", "jaw_surface")


# ------------------------------------------------------------------------------------------ sampling

class Draw(NamedTuple):
    """Everything image ``index`` of run ``seed`` renders, but the identity (drawn from :meth:`key`)."""
    seed: int
    index: int
    expression: str
    weight: float
    yaw_deg: float
    light: str                       # "studio" or "outdoor"
    light_yaw_deg: float
    sun_elevation_deg: float         # outdoor only (else 0)
    turbidity: float                 # outdoor only (else 0)
    render_seed: int                 # style (hair, clothes, backdrop) and Mitsuba's samples

    def key(self):
        """The identity's PRNG key: ``fold_in(PRNGKey(seed), index)``."""
        return jax.random.fold_in(jax.random.PRNGKey(self.seed), self.index)

    def b24(self) -> np.ndarray:
        """SynthFaceDB blendweights (24,)."""
        out = np.zeros(len(EXPRESSIONS), np.float32)
        if self.expression != "neutral":
            out[EXPRESSIONS.index(self.expression)] = self.weight
        return out


def sample(seed: int, index: int) -> Draw:
    """The draws of image ``index`` (a function of ``(seed, index)`` only; the same for every model)."""
    rng = np.random.default_rng([int(seed), int(index)])
    neutral = rng.uniform() < P_NEUTRAL
    expr = "neutral" if neutral else EXPRESSIONS[1 + rng.integers(len(EXPRESSIONS) - 1)]
    weight = 0.0 if neutral else float(rng.uniform(*WEIGHT_RANGE))
    yaw = float(rng.uniform(-YAW_DEG, YAW_DEG))
    outdoor = bool(rng.uniform() < 0.5)
    if outdoor:
        light_yaw, elev, turb = (float(rng.uniform(-OUTDOOR_YAW_DEG, OUTDOOR_YAW_DEG)),
                                 float(rng.uniform(15.0, 70.0)), float(rng.uniform(2.0, 6.0)))
    else:
        light_yaw, elev, turb = float(rng.uniform(-STUDIO_YAW_DEG, STUDIO_YAW_DEG)), 0.0, 0.0
    return Draw(int(seed), int(index), expr, weight, yaw, "outdoor" if outdoor else "studio", light_yaw, elev, turb,
                int(rng.integers(0, 2 ** 31 - 1)))


def blendweights(model: str, draw: Draw) -> np.ndarray:
    """The draw's expression as the model's blendweights (SynthFaceDB 24, ICT 53)."""
    b24 = draw.b24()
    return b24 if model == "synthfaces" else np.asarray(ICT.from_synthfaces(b24), np.float32)


def environment(draw: Draw) -> np.ndarray:
    """The draw's lat-long environment map (H, W, 3): studio or outdoor, turned by its yaw."""
    if draw.light == "studio":
        env = lighting.studio(ENV_SIZE)
    else:
        env = lighting.outdoor(ENV_SIZE, sun_elevation_deg=draw.sun_elevation_deg, sun_azimuth_deg=0.0,
                               turbidity=draw.turbidity, sun_irradiance=SUN_IRRADIANCE, sky_radiance=SKY_RADIANCE)
    return lighting.rotate(env, draw.light_yaw_deg)


# ------------------------------------------------------------------------------------------- framing

class Framing(NamedTuple):
    """Where a model's camera looks (``target``, mm) and from how far (``distance_mm``)."""
    target: tuple
    distance_mm: float
    iod_mm: float                    # the mean neutral outer-eye-corner distance it was scaled by


# The ICT portrait framing (facejax.synth.ict_head.portrait_camera: 760 mm from ict_head.TARGET, 30 degrees)
# carried over to SynthFaceDB by derive_framing() (rounded; x = 0 by symmetry): its target sits where ICT's
# does relative to the mean face's landmark centre, and target offset and distance scale with the mean
# inter-ocular distance (SynthFaceDB 76.0 mm, ICT 89.1 mm), so the face fills the same fraction of the
# image in both models and a yawing camera turns round the same place in the head.
FRAMING = {"ict": Framing(tuple(float(x) for x in ict_head.TARGET), 760.0, 89.1),
           "synthfaces": Framing((0.0, -20.3, 34.8), 648.0, 76.0)}


def _mean_face(model: str, n: int) -> tuple[np.ndarray, float]:
    """Bounding-box centre (3,) and outer-eye-corner distance of the model's neutral iBUG-68 points,
    averaged over ``n`` identities (keys ``PRNGKey(10_000 + j)``)."""
    fm = MODELS[model]
    centres, iods = [], []
    for j in range(n):
        ident = fm.sample_identity(jax.random.PRNGKey(10_000 + j))
        lm = np.asarray(fm.surface(ident, fm.landmark_uv("ibug68"), None), np.float64)
        centres.append(0.5 * (lm.min(0) + lm.max(0)))
        iods.append(np.linalg.norm(lm[dlib_peer.EYE_CORNERS[0]] - lm[dlib_peer.EYE_CORNERS[1]]))
    return np.mean(centres, 0), float(np.mean(iods))


def derive_framing(model: str, n: int = 8) -> Framing:
    """How :data:`FRAMING` was made (about 20 s on 2 cores, so the experiment uses the stored values):
    ICT's portrait framing moved to ``model``'s mean face (over ``n`` identities) and scaled by its mean
    inter-ocular distance."""
    c_ref, iod_ref = _mean_face("ict", n)
    ref = FRAMING["ict"]
    if model == "ict":
        return ref._replace(iod_mm=iod_ref)
    c, iod = _mean_face(model, n)
    s = iod / iod_ref
    target = c + s * (np.asarray(ref.target, np.float64) - c_ref)
    return Framing(tuple(float(x) for x in target), ref.distance_mm * s, iod)


def framing(model: str) -> Framing:
    """The model's camera framing (:data:`FRAMING`)."""
    return FRAMING[model]


def camera(model: str, size: int, yaw_deg: float) -> _camera.Camera:
    """The model's portrait camera (:func:`framing`) at ``yaw_deg``, ``size`` x ``size`` pixels."""
    f = framing(model)
    return ict_head.portrait_camera(size, yaw_deg=yaw_deg, distance_mm=f.distance_mm, target=f.target)


# ------------------------------------------------------------------------------------------ rendering

@functools.cache
def _open_topology():
    return head.open_topology(sf.topology.grid_for("5k"))


def _facing(cam) -> np.ndarray:
    """The backdrop's normal: towards the camera, horizontal (as :func:`ict_head.render` turns ICT's)."""
    eye = camera_centre_of(cam)
    return np.array([eye[0], 0.0, eye[2]]) / np.hypot(eye[0], eye[2])


def render_synthfaces(ident, b, cam, envmap, *, spp: int, seed: int,
                      irradiance_samples: int = IRRADIANCE_SAMPLES) -> skin.SkinRender:
    """A full SynthFaceDB head (:mod:`facejax.synth.head`: the skin opened at the eyes and mouth, eyes,
    mouth, hair shell, shoulders, a backdrop facing the camera), as ``facejax.demo.render_sheet`` does."""
    top = _open_topology()
    extras = {**head.scene(ident, b, hair=HAIR, background=False, seed=seed),
              **head.background(head.style(ident, seed).backdrop_colour, facing=_facing(cam))}
    return skin.render(np.asarray(sf.face(ident, top.uv, b), np.float64), top.faces, cam,
                       albedo=np.asarray(sf.albedo(ident, top.uv, b), np.float64), uv=top.uv, envmap=envmap,
                       spp=spp, irradiance_samples=irradiance_samples, seed=seed, extras=extras,
                       extra_labels=head.extra_labels(extras))


def render_ict(ident, b, cam, envmap, *, spp: int, seed: int,
               irradiance_samples: int = IRRADIANCE_SAMPLES) -> skin.SkinRender:
    """A full ICT-FaceKit head in one call (:func:`facejax.synth.ict_head.render`)."""
    return ict_head.render(ident, b, cam, hair=HAIR, envmap=envmap, spp=spp, irradiance_samples=irradiance_samples,
                           seed=seed)


RENDERERS = {"synthfaces": render_synthfaces, "ict": render_ict}


def labels(model: str, ident, b, cam) -> dict:
    """iBUG-68 labels of the render in pixels: ``surface`` and ``contour`` (68, 2), and both in 3-D (mm)."""
    lab = ibug68_2d_labels(MODELS[model], ident, b, cam)
    out = {}
    for k in ("surface", "contour"):
        px, _, _ = _camera.project(jnp.asarray(lab[k], jnp.float32), cam)
        out[k] = np.asarray(px, np.float64)
        out[f"{k}_3d"] = lab[k]
    return out


def make_image(model: str, draw: Draw, size: int, spp: int, irradiance_samples: int = IRRADIANCE_SAMPLES) -> dict:
    """Render image ``draw`` of ``model`` and label it: ``image`` (size, size, 3) uint8 sRGB, the
    :func:`labels`, ``draw`` (JSON) and ``seconds``."""
    fm = MODELS[model]
    ident = fm.sample_identity(draw.key())
    b = blendweights(model, draw)
    cam = camera(model, size, draw.yaw_deg)
    env = lighting.envmap_emitter(environment(draw))
    t0 = time.perf_counter()
    r = RENDERERS[model](ident, b, cam, env, spp=spp, seed=draw.render_seed, irradiance_samples=irradiance_samples)
    seconds = time.perf_counter() - t0
    return {"image": np.round(np.clip(r.srgb, 0, 1) * 255).astype(np.uint8), **labels(model, ident, b, cam),
            "draw": json.dumps(draw._asdict()), "framing": json.dumps(framing(model)._asdict()), "seconds": seconds}


# ---------------------------------------------------------------------------------------------- cache

class Config(NamedTuple):
    n: int = 200
    size: int = 256
    spp: int = 8
    seed: int = 0
    irradiance_samples: int = IRRADIANCE_SAMPLES

    def tag(self) -> str:
        """The cache folder of these render settings (``n`` is not in it: a larger run reuses a smaller)."""
        return f"v{CACHE_VERSION}_size{self.size}_spp{self.spp}_irr{self.irradiance_samples}_seed{self.seed}"


def cache_path(out: Path, model: str, cfg: Config, index: int) -> Path:
    return Path(out) / model / cfg.tag() / f"{index:05d}.npz"


def load_cached(path: Path) -> dict | None:
    """A cached image's arrays, or None when the file is missing or unreadable (then it is redone)."""
    try:
        with np.load(path, allow_pickle=False) as z:
            d = {k: z[k] for k in z.files}
        d["draw"], d["framing"] = str(d["draw"]), str(d["framing"])
        d["seconds"] = float(d["seconds"])
        return d
    except (OSError, ValueError, KeyError, EOFError):
        return None


def save(path: Path, item: dict) -> None:
    buf = io.BytesIO()
    np.savez_compressed(buf, **{k: np.asarray(v) for k, v in item.items()})
    atomic.write_file(path, buf.getvalue())


def _current(item: dict, model: str, cfg: Config, index: int) -> bool:
    """Whether a cached image is the one these settings would render (the same draws, framing, size)."""
    return (json.loads(item["draw"]) == json.loads(json.dumps(sample(cfg.seed, index)._asdict()))
            and json.loads(item["framing"]) == json.loads(json.dumps(framing(model)._asdict()))
            and item["image"].shape == (cfg.size, cfg.size, 3))


def ensure_renders(out: Path, model: str, cfg: Config, progress: bool = True) -> list[dict]:
    """The ``cfg.n`` images of ``model``, rendering (and caching) those not cached yet."""
    items = []
    todo = []
    for i in range(cfg.n):
        d = load_cached(cache_path(out, model, cfg, i))
        if d is None or not _current(d, model, cfg, i):
            todo.append(i)
        items.append(d)
    for i in tqdm(todo, desc=f"{model} renders", disable=not progress):
        d = make_image(model, sample(cfg.seed, i), cfg.size, cfg.spp, cfg.irradiance_samples)
        save(cache_path(out, model, cfg, i), d)
        items[i] = d
    return items


# ---------------------------------------------------------------------------------------- measurement

def nme_points(pred, gt, idx=None) -> np.ndarray:
    """Per-image NME (N,) over the points ``idx`` (default all 68), normalised by the ground truth's
    outer-eye-corner distance (:func:`experiments.dlib_peer.nme`'s convention); NaN rows stay NaN."""
    p, g = np.asarray(pred, np.float64), np.asarray(gt, np.float64)
    if idx is None:
        return dlib_peer.nme(p, g)
    dlib_peer.nme(g, g)                                       # its checks (shapes, finite, eye corners)
    iod = np.linalg.norm(g[:, dlib_peer.EYE_CORNERS[0]] - g[:, dlib_peer.EYE_CORNERS[1]], axis=-1)
    return np.linalg.norm(p[:, idx] - g[:, idx], axis=-1).mean(-1) / iod


def _stats(found, e) -> dict:
    s = dlib_peer.summary(found, e)
    return {"mean": s["nme_mean"], "median": s["nme_median"]}


def nmes(found, pred, surface, contour) -> dict:
    """``{label_set: {mean, median}}`` for :data:`NME_KEYS` over the found images."""
    per = {"contour": nme_points(pred, contour), "surface": nme_points(pred, surface),
           "inner": nme_points(pred, contour, INNER), "jaw_contour": nme_points(pred, contour, JAW),
           "jaw_surface": nme_points(pred, surface, JAW)}
    return {k: _stats(found, per[k]) for k in NME_KEYS}, per


def measure(items: list[dict]) -> tuple[dict, dict]:
    """dlib on the images of one model: the ``results.json`` entry and the per-image arrays."""
    images = [d["image"] for d in items]
    surface = np.stack([d["surface"] for d in items])
    contour = np.stack([d["contour"] for d in items])
    found, pts, boxes = dlib_peer.detect_landmarks(images, return_boxes=True)
    lo, hi = contour.min(1), contour.max(1)
    centre = 0.5 * (boxes[:, :2] + boxes[:, 2:])
    off = found & ~np.all((centre >= lo) & (centre <= hi), axis=1)
    det, det_per = nmes(found, pts, surface, contour)
    pfound, ppts = dlib_peer.detect_landmarks(images, boxes=dlib_peer.box_from_landmarks(contour))
    pred, pred_per = nmes(pfound, ppts, surface, contour)
    size = images[0].shape[1]
    iod = np.linalg.norm(contour[:, dlib_peer.EYE_CORNERS[0]] - contour[:, dlib_peer.EYE_CORNERS[1]], axis=-1)
    width = hi[:, 0] - lo[:, 0]
    s = dlib_peer.summary(found, det_per["contour"])
    res = {"detection_rate": s["detection_rate"], "n": s["n"], "n_found": s["n_found"], "n_off_face": int(off.sum()),
           "detector": det, "predictor": pred,
           "framing": {"iod_px": float(iod.mean()), "iod_fraction": float(iod.mean() / size),
                       "face_width_px": float(width.mean()), "face_width_fraction": float(width.mean() / size)},
           "render_seconds_median": float(np.median([d["seconds"] for d in items])),
           "render_seconds_total": float(np.sum([d["seconds"] for d in items]))}
    per = {"found": found, "points": pts, "boxes": boxes, "nme_contour": det_per["contour"],
           "predictor_points": ppts, "predictor_nme_contour": pred_per["contour"]}
    return res, per


# ---------------------------------------------------------------------------------------------- output

_ROWS = (("detection rate", lambda r: f"{100 * r['detection_rate']:.1f}% ({r['n_found']}/{r['n']})"),
         ("false detections (box off the face)", lambda r: f"{r['n_off_face']}"),
         *((f"NME {mode} {k} mean / median (%)",
            (lambda mode, k: lambda r: f"{100 * r[mode][k]['mean']:.2f} / {100 * r[mode][k]['median']:.2f}")(mode, k))
           for mode in ("detector", "predictor") for k in NME_KEYS),
         ("inter-ocular distance (px, fraction of width)",
          lambda r: f"{r['framing']['iod_px']:.1f} ({r['framing']['iod_fraction']:.3f})"),
         ("face width, landmarks (px, fraction of width)",
          lambda r: f"{r['framing']['face_width_px']:.1f} ({r['framing']['face_width_fraction']:.3f})"),
         ("camera distance (mm)", lambda r: f"{r['framing']['distance_mm']:.0f}"),
         ("render time, median / total (s)",
          lambda r: f"{r['render_seconds_median']:.1f} / {r['render_seconds_total']:.0f}"))


def table(results: dict) -> str:
    """The markdown table of ``results.json``: a row per measurement, a column per model."""
    models = list(results["models"])
    c = results["config"]
    lines = [f"dlib (HOG detector + 68-point predictor) on {c['n']} full-head renders per model, "
             f"{c['size']}x{c['size']} px, {c['spp']} spp, seed {c['seed']}. NME: mean point error over "
             "the outer-eye-corner distance; `detector`: detector mode, over the found images; `predictor`: "
             "predictor only, from boxes made from the contour labels, every image. `contour`: jaw points on "
             "the occluding contour; `surface`: the model's own jaw points; `inner`: points 17-67.", "",
             "| | " + " | ".join(models) + " |", "|---|" + "---|" * len(models)]
    for name, fmt in _ROWS:
        lines.append(f"| {name} | " + " | ".join(fmt(results["models"][m]) for m in models) + " |")
    return "\n".join(lines) + "\n"


def figure(path: Path, items: dict, per: dict, k: int = 4) -> Path:
    """``k`` renders per model (rows) with the contour labels (green), the surface jaw points where they
    differ (cyan) and dlib's detector-mode points (red); picked evenly over the yaws."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    models = list(items)
    fig, axes = plt.subplots(len(models), k, figsize=(3 * k, 3.6 * len(models)), squeeze=False)
    for r, m in enumerate(models):
        yaws = np.array([json.loads(d["draw"])["yaw_deg"] for d in items[m]])
        order = np.argsort(yaws)
        picks = order[np.unique(np.round(np.linspace(0, len(yaws) - 1, k)).astype(int))]
        for c, i in enumerate(picks):
            d, ax = items[m][i], axes[r, c]
            ax.imshow(d["image"], extent=(0, d["image"].shape[1], d["image"].shape[0], 0), interpolation="nearest")
            moved = np.linalg.norm(d["surface"][JAW] - d["contour"][JAW], axis=-1) > 0.25
            ax.scatter(*d["surface"][JAW][moved].T, s=5, c="cyan", linewidths=0)
            ax.scatter(*d["contour"].T, s=5, c="lime", linewidths=0)
            draw = json.loads(d["draw"])
            if per[m]["found"][i]:
                ax.scatter(*per[m]["points"][i].T, s=7, c="red", marker="x", linewidths=0.7)
                err = f"NME {100 * per[m]['nme_contour'][i]:.1f}%"
            else:
                err = "not found"
            ax.set_title(f"{m} #{i}: {draw['expression']} {draw['weight']:.2f}\nyaw {draw['yaw_deg']:+.0f}, "
                         f"{draw['light']}; {err}", fontsize=7)
            ax.set_axis_off()
        for c in range(len(picks), k):
            axes[r, c].set_axis_off()
    fig.suptitle("green: ground truth (jaw on the occluding contour); cyan: the model's own jaw points where they "
                 "differ; red x: dlib (detector mode)", fontsize=8)
    fig.tight_layout(rect=(0, 0, 1, 0.97))
    fig.savefig(path, dpi=130)
    plt.close(fig)
    return path


def run(out: str | Path = "out/experiments/face_realism", *, models=("synthfaces", "ict"), cfg: Config = Config(),
        progress: bool = True) -> dict:
    """Render (or load) and measure every model; write ``results.json``, ``results.md`` and
    ``face_realism.png`` into ``out``; return the results."""
    unknown = [m for m in models if m not in MODELS]
    if unknown or not models:
        raise ValueError(f"models must be some of {tuple(MODELS)}, got {tuple(models)}")
    reason = dlib_peer.unavailable_reason()
    if reason is not None:
        raise RuntimeError(f"the dlib peer is unavailable: {reason}")
    out = Path(out)
    t0 = time.perf_counter()
    items, per, res = {}, {}, {}
    for m in models:
        items[m] = ensure_renders(out, m, cfg, progress)
        res[m], per[m] = measure(items[m])
        res[m]["framing"]["distance_mm"] = framing(m).distance_mm
    results = {"config": {**cfg._asdict(), "models": list(models), "hair": HAIR, "p_neutral": P_NEUTRAL,
                          "weight_range": list(WEIGHT_RANGE), "yaw_deg": YAW_DEG},
               "models": res, "wall_seconds": time.perf_counter() - t0}
    out.mkdir(parents=True, exist_ok=True)
    atomic.write_file(out / "results.json", json.dumps(results, indent=1).encode())
    atomic.write_file(out / "results.md", table(results).encode())
    figure(out / "face_realism.png", items, per, k=min(4, cfg.n))
    return results


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--models", default="synthfaces,ict", help="comma-separated: synthfaces, ict")
    ap.add_argument("--n", type=int, default=Config().n, help="renders per model")
    ap.add_argument("--size", type=int, default=Config().size, help="pixels (square)")
    ap.add_argument("--spp", type=int, default=Config().spp, help="camera samples per pixel")
    ap.add_argument("--irradiance-samples", type=int, default=IRRADIANCE_SAMPLES)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default="out/experiments/face_realism")
    ap.add_argument("--no-progress", action="store_true")
    a = ap.parse_args(argv)
    if a.n < 1 or a.size < 32 or a.spp < 1 or a.seed < 0:
        ap.error("need --n >= 1, --size >= 32, --spp >= 1, --seed >= 0")
    cfg = Config(a.n, a.size, a.spp, a.seed, a.irradiance_samples)
    results = run(a.out, models=tuple(m for m in a.models.split(",") if m), cfg=cfg, progress=not a.no_progress)
    print(table(results))
    print(f"wrote {Path(a.out) / 'results.json'}, results.md, face_realism.png in {results['wall_seconds']:.0f} s")
    return results


if __name__ == "__main__":
    main()
