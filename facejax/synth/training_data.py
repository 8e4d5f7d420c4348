"""Training data for the models, made from a face model (:class:`facejax.data.face_model.FaceModel`,
SynthFaceDB by default): the SDFM's static and performance meshes (:func:`sdfm_dataset`), the landmark
network's landmark -> code pairs (:func:`landmark_data`, :func:`frontal_landmarks`) and albedo
super-resolution pairs (:func:`sr_data`). The models themselves (``facejax.models``) take arrays only.

Performances (``n_frames``, ``n_perf_frames``) are SynthFaceDB's blendweight animations
(:func:`facejax.data.synthfaces.performance.performance`), defined over its 24 named expressions, and
reach another face model through its optional ``from_synthfaces(b24) -> (..., E)`` mapping
(:func:`performance_weights`; the ICT model has one).
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
import scipy.spatial.transform
from jaxtyping import Array, Float

from facejax.data.face_model import FaceModel, check_face_model, model_weights, neutral_first, on_texels, prepared
from facejax.data.synthfaces import EXPRESSIONS as _SF_EXPRESSIONS
from facejax.data.synthfaces import performance as _perf
from facejax.data.synthfaces.model import SYNTHFACES
from facejax.models import sdfm, uv_texture
from facejax.models.landmark_net import N_LANDMARKS, LandmarkData, normalize_landmarks
from facejax.render import camera as cam_mod

__all__ = ["sdfm_dataset", "landmark_data", "performance_weights", "synthfaces_mapping", "frontal_landmarks", "landmarks_fn",
           "sr_data", "random_blendweights", "sample_identities", "surfaces", "surfaces_of_all",
           "FRONTAL_DISTANCE_MM"]

FRONTAL_DISTANCE_MM = 700.0   # the landmark sets' frontal camera distance to the face centre (camera's default)


def sample_identities(face_model: FaceModel, key, n: int):
    """``n`` identities of ``face_model`` as one pytree with a leading axis n (its ``sample_identity``
    vmapped over ``split(key, n)``; for SynthFaceDB equal to ``sf.sample_identities(key, n)``)."""
    return jax.vmap(face_model.sample_identity)(jax.random.split(key, n))


@functools.lru_cache(maxsize=8)
def _surfaces_fn(fm):
    return jax.jit(jax.vmap(fm.surface, in_axes=(None, None, 0)))


def surfaces(face_model: FaceModel, ident, uv: Float[Array, "V 2"], bs: Float[Array, "T E"], chunk: int = 24
             ) -> np.ndarray:
    """One identity's surfaces (T, V, 3) mm at UV points ``uv`` for every blendweight row of ``bs`` (T, E),
    in zero-padded chunks of ``chunk`` rows so that sequences of every length reuse one compilation."""
    fn = _surfaces_fn(face_model)
    uv = jnp.asarray(uv, jnp.float32)
    return _chunked(lambda c: fn(ident, uv, c), np.asarray(bs, np.float32), chunk)


def surfaces_of_all(face_model: FaceModel, idents, uv: Float[Array, "V 2"], bs: Float[Array, "T E"],
                    chunk: int = 24) -> np.ndarray:
    """:func:`surfaces` of every identity of a batch (leading axis I): (I, T, V, 3) mm."""
    host = jax.tree.map(np.asarray, idents)     # host slices: no device gather compiled per leaf
    n = len(jax.tree.leaves(host)[0])
    one = [jax.tree.map(lambda a: a[i], host) for i in range(n)]
    # a model with per-identity host work (the ICT model's deformation transfer) prepares the next
    # identities while this one is evaluated
    out = []
    for i, _ in enumerate(prepared(face_model, one)):
        out.append(surfaces(face_model, one[i], uv, bs, chunk))
    return np.stack(out)


def synthfaces_mapping(fm, what: str = "performances"):
    """``fm``'s map of SynthFaceDB blendweights (T, 24) to its own (T, E), as a host function: its
    ``from_synthfaces`` when it has one, else the identity when its expressions are SynthFaceDB's; else
    ValueError (``what`` names the request in the message)."""
    n_e = len(fm.expressions)
    to_model = getattr(fm, "from_synthfaces", None)
    if to_model is None:
        if tuple(fm.expressions) != tuple(_SF_EXPRESSIONS):
            raise ValueError(f"{what} are SynthFaceDB's performances over its 24 expressions; face model "
                             f"{fm.name!r} has other expressions and no from_synthfaces(b24) mapping to its "
                             f"{n_e}: give it one, or pass 0 frames")
        return lambda b24: np.asarray(b24)

    def mapped(b24):
        out = np.asarray(to_model(b24))
        if out.shape != np.shape(b24)[:-1] + (n_e,) or not np.all(np.isfinite(out)):
            raise ValueError(f"face model {fm.name!r}: from_synthfaces mapped blendweights of shape "
                             f"{np.shape(b24)} to {out.shape}; expected finite (..., {n_e})")
        return out
    return mapped


def performance_weights(face_model: FaceModel, key, n_frames: int, kind: str) -> np.ndarray:
    """A ``kind`` performance of ``n_frames`` frames (SynthFaceDB's,
    :func:`facejax.data.synthfaces.performance.performance`) as the face model's blendweights (T, E)
    numpy: through the model's ``from_synthfaces`` when it has one, unchanged for a model with
    SynthFaceDB's expressions (SynthFaceDB itself: exactly ``performance(key, n_frames, kind)``).
    Deterministic for ``key``. A model with other expressions and no ``from_synthfaces`` raises
    ValueError."""
    fm = check_face_model(face_model)
    to_model = synthfaces_mapping(fm)
    return to_model(np.asarray(_perf.performance(key, n_frames, kind)))


def random_blendweights(rng: np.random.Generator, n: int, n_blend: int, static_fraction: float,
                         max_active: int) -> np.ndarray:
    """n affine blendweight vectors: with probability ``static_fraction`` a one-hot static (neutral
    included), else 1..max_active distinct expressions with weights U[0, 1]; b[0] = 1 - sum of the rest."""
    b = np.zeros((n, n_blend))
    static = rng.random(n) < static_fraction
    b[np.flatnonzero(static), rng.integers(0, n_blend, static.sum())] = 1.0
    for i in np.flatnonzero(~static):
        idx = rng.choice(np.arange(1, n_blend), size=rng.integers(1, max_active + 1), replace=False)
        b[i, idx] = rng.random(idx.size)
        b[i, 0] = 1.0 - b[i, 1:].sum()
    return b


def _chunked(fn, bs: np.ndarray, chunk: int = 24) -> np.ndarray:
    """fn(bs) in zero-padded chunks of ``chunk`` rows, so every call reuses one compilation (24 rows,
    as :func:`sdfm_dataset` uses, so the two share one compilation of the surface)."""
    n = bs.shape[0]
    padded = np.concatenate([bs, np.zeros((-n % chunk, bs.shape[1]))]).astype(np.float32)
    return np.concatenate([np.asarray(fn(c)) for c in np.split(padded, len(padded) // chunk)])[:n]


@functools.lru_cache(maxsize=8)
def landmarks_fn(face_model: FaceModel = SYNTHFACES):
    """Jitted ``(ident, bs (E, nb)) -> (E, 68, 3)`` mm: the face model's exact iBUG-68 landmarks vmapped over
    blendweights, built once per process and model so that every data set reuses its compilation."""
    uv = jnp.asarray(face_model.landmark_uv("ibug68"), jnp.float32)
    return jax.jit(jax.vmap(lambda i, b: face_model.surface(i, uv, b), in_axes=(None, 0)))


@functools.cache
def _project_fn():
    """Jitted ``(points (N, 68, 3), cam) -> (pixels, depth, visible)``, each with leading axis N."""
    return jax.jit(jax.vmap(cam_mod.project, in_axes=(0, None)))


def frontal_landmarks(ident, bs: Float[Array, "T nb"], image_size: int = 512, *,
                      face_model: FaceModel = SYNTHFACES, camera_distance_mm: float = FRONTAL_DISTANCE_MM
                      ) -> np.ndarray:
    """Exact iBUG-68 landmarks of one identity at blendweights (T, nb) seen by the training sets' frontal
    camera (``camera_distance_mm`` from the origin, no head motion, no detector noise): (T, 68, 2)
    pixels (a noise-free "video")."""
    fm = check_face_model(face_model)
    ident = jax.tree.map(np.asarray, ident)
    bs = np.asarray(bs, np.float32).reshape(-1, len(fm.expressions))
    lm3 = _chunked(lambda c: landmarks_fn(fm)(ident, c), bs)
    cam = cam_mod.camera(image_size, image_size, eye=(0.0, 0.0, _distance(camera_distance_mm)))
    return np.asarray(_project_fn()(jnp.asarray(lm3, jnp.float32), cam)[0])


def landmark_data(key, idents, uv: Float[Array, "V 2"], norm: sdfm.Normaliser, sdfm_cfg: sdfm.Config,
                  n_samples: int, *, static_fraction: float = 0.25, max_active: int = 4, n_perf_frames: int = 0,
                  perf_kind: str = "dialogue", max_rotation_deg: float = 5.0, max_translation_mm: float = 15.0,
                  scale_jitter: float = 0.1, noise_px: float = 0.0, image_size: int = 512,
                  face_model: FaceModel = SYNTHFACES, camera_distance_mm: float = FRONTAL_DISTANCE_MM) -> LandmarkData:
    """A landmark -> code training set of a face model for identities ``idents`` (dict, leading axis S).

    Per identity: ``n_samples`` random affine blendweight vectors over the model's expressions with
    the neutral first (:func:`facejax.data.face_model.neutral_first`; see ``static_fraction``,
    ``max_active``) plus ``n_perf_frames`` frames of a ``perf_kind`` performance
    (:func:`facejax.data.synthfaces.performance.performance`, made affine over SynthFaceDB's 24, then
    mapped to the model's blendweights as :func:`performance_weights` does, with the neutral's affine
    weight in front where the model has no neutral entry). ``b`` is stored in that neutral-first space
    (the SDFM's); the model is evaluated at :func:`facejax.data.face_model.model_weights` of it. For each, the exact 3-D
    iBUG-68 landmarks (mm, at the face model's landmark UV points) are moved by a random head pose -- rotation about the
    origin (face centre) with each rotation-vector component uniform in +-``max_rotation_deg``,
    x / y translation uniform in +-``max_translation_mm``, and a depth change that scales the image by a
    factor uniform in [1 - scale_jitter, 1 + scale_jitter] -- and projected with a frontal 85 mm camera
    ``camera_distance_mm`` from the origin (default 700; a larger head, such as ICT's with the jaw
    open, needs more to stay in frame; ``image_size`` square pixels, :mod:`facejax.render.camera`), plus optional Gaussian
    detector noise of ``noise_px`` pixels. Targets are the identity's faces at ``uv`` (V, 2) for the same
    blendweights, as normalised displacements of ``norm`` (geometry only). One identity makes a
    per-actor set, several a pooled one. Deterministic for ``key``.
    """
    fm = check_face_model(face_model)
    n_blend = len(neutral_first(fm))              # the SDFM's blendweights: the model's, neutral first
    if sdfm_cfg.n_blend != n_blend:
        raise ValueError(f"face model {fm.name!r} has {n_blend} blendweights with the neutral first but the "
                         f"SDFM has n_blend = {sdfm_cfg.n_blend}")
    to_model = synthfaces_mapping(fm, "n_perf_frames") if n_perf_frames else None
    if int(n_samples) < 0 or int(n_perf_frames) < 0 or int(n_samples) + int(n_perf_frames) == 0:
        raise ValueError(f"need n_samples >= 0, n_perf_frames >= 0 and at least one sample, got {n_samples}, "
                         f"{n_perf_frames}")
    if not 0 <= static_fraction <= 1:
        raise ValueError(f"static_fraction must be in [0, 1], got {static_fraction}")
    if not 1 <= max_active < n_blend:
        raise ValueError(f"max_active must be in [1, {n_blend - 1}], got {max_active}")
    if not 0 <= scale_jitter < 1:
        raise ValueError(f"scale_jitter must be in [0, 1), got {scale_jitter}")
    for name, v in (("max_rotation_deg", max_rotation_deg), ("max_translation_mm", max_translation_mm),
                    ("noise_px", noise_px)):
        if not (np.isfinite(v) and v >= 0):
            raise ValueError(f"{name} must be finite and >= 0, got {v}")
    S = int(jax.tree.leaves(idents)[0].shape[0])
    uv = np.asarray(uv, np.float32)
    V = norm.mean_neutral.shape[0]
    if uv.ndim != 2 or uv.shape != (V, 2):
        raise ValueError(f"uv must be ({V}, 2) to match the normaliser, got shape {uv.shape}")
    if sdfm_cfg.albedo and norm.mean_albedo is None:
        raise ValueError("the SDFM encodes XYZRGB neutrals but the normaliser is geometry-only")

    rng = np.random.default_rng(np.asarray(jax.random.randint(key, (2,), 0, 2 ** 31 - 1)))
    k_perf = jax.random.fold_in(key, 1)
    # Host copies: slicing device arrays eagerly would compile one gather per leaf and shape.
    idents = jax.tree.map(np.asarray, idents)
    lm_fn = landmarks_fn(fm)
    e0 = model_weights(fm, np.eye(n_blend, dtype=np.float32)[:1])    # the neutral, as the model's weights

    bs, subject, lm3, geo, x_id = [], [], [], [], []
    perf_keys = jax.random.split(k_perf, S)
    for s in range(S):
        b = random_blendweights(rng, int(n_samples), n_blend, static_fraction, max_active)
        if n_perf_frames:
            p = np.asarray(_perf.performance(perf_keys[s], int(n_perf_frames), perf_kind), np.float64)
            p[:, 0] = 1.0 - p[:, 1:].sum(1)                    # SynthFaceDB ignores b[0]; the SDFM is affine
            m = np.asarray(to_model(p), np.float64)           # the model's own (n, E)
            if m.shape[1] < n_blend:                          # a prepended neutral: its affine weight
                m = np.concatenate([1.0 - m.sum(1, keepdims=True), m], 1)
            b = np.concatenate([b, m])
        ident = jax.tree.map(lambda a: a[s], idents)
        bs.append(b)
        subject.append(np.full(len(b), s))
        own = model_weights(fm, b)                            # what the model is evaluated at
        lm3.append(_chunked(lambda c: lm_fn(ident, c), own))
        geo.append(surfaces(fm, ident, uv, own))
        neutral = surfaces(fm, ident, uv, e0)[0]
        albedo = np.asarray(fm.albedo(ident, uv, e0[0])) if sdfm_cfg.albedo else None
        x_id.append(np.asarray(sdfm.to_displacements(norm, neutral, albedo)))
    b, subject, lm3 = np.concatenate(bs), np.concatenate(subject), np.concatenate(lm3)
    N = b.shape[0]

    # Head pose jitter, then one frontal camera: p_world = R p + t, projected.
    rot = scipy.spatial.transform.Rotation.from_rotvec(
        rng.uniform(-1.0, 1.0, (N, 3)) * np.deg2rad(max_rotation_deg)).as_matrix()
    scale = rng.uniform(1.0 - scale_jitter, 1.0 + scale_jitter, N)
    d = _distance(camera_distance_mm)
    t = np.concatenate([rng.uniform(-1.0, 1.0, (N, 2)) * max_translation_mm,
                        (d - d / scale)[:, None]], -1)                   # distance d -> d / s scales by s
    posed = np.einsum("nij,nkj->nki", rot, lm3) + t[:, None, :]
    cam = cam_mod.camera(image_size, image_size, eye=(0.0, 0.0, d))
    px, _, visible = _project_fn()(jnp.asarray(posed, jnp.float32), cam)
    if not bool(jnp.all(visible)):
        out = int((~np.asarray(visible)).any(1).sum())
        raise ValueError(f"landmarks of {out} of {N} samples fall outside the image (the camera's field of view "
                         f"at {d:g} mm): reduce the pose jitter or move the camera back (camera_distance_mm)")
    px = np.asarray(px, np.float64) + noise_px * rng.standard_normal((N, N_LANDMARKS, 2))
    px = px.astype(np.float32)
    target = np.asarray(sdfm.to_displacements(norm, np.concatenate(geo)), np.float32)
    return LandmarkData(np.asarray(normalize_landmarks(px), np.float32), px, b.astype(np.float32),
                        subject.astype(np.int32), np.stack(x_id).astype(np.float32), target)


def _distance(mm) -> float:
    if not (np.isfinite(mm) and mm > 0):
        raise ValueError(f"camera_distance_mm must be finite and > 0, got {mm}")
    return float(mm)


def sdfm_dataset(key, uv: Float[Array, "V 2"], n_identities: int, *, n_frames: int = 0,
                 kind: str = "keyframes", albedo: bool = True, bounds: tuple[float, float] | None = None,
                 face_model: FaceModel = SYNTHFACES) -> tuple[sdfm.Dataset, dict]:
    """An SDFM training set: ``n_identities`` sampled identities in all expressions at UV points
    ``uv`` (V, 2) (per-expression albedo when ``albedo``), plus ``n_frames`` frames per identity of a
    ``kind`` performance (see :func:`facejax.data.synthfaces.performance.performance`; on another face
    model through its ``from_synthfaces``, :func:`performance_weights`). The frames' blendweights are
    refitted to each subject's statics (:func:`facejax.models.sdfm.build_dataset`), so ``n_blend`` is
    the model's expression count with the neutral first throughout
    (:func:`facejax.data.face_model.neutral_first`: ICT's 53 shapes and a neutral, 54). Returns the
    :class:`facejax.models.sdfm.Dataset` and the identities (pytree with leading axis n_identities)."""
    fm = check_face_model(face_model)
    to_model = synthfaces_mapping(fm, "performance frames") if n_frames else None
    k_id, k_perf = jax.random.split(key)
    idents = sample_identities(fm, k_id, n_identities)
    # the statics, neutral first (build_dataset's convention), as the model's own weights
    eye = jnp.asarray(model_weights(fm, np.eye(len(neutral_first(fm)))))
    host = jax.tree.map(np.asarray, idents)
    static = surfaces_of_all(fm, host, uv, eye)       # one compilation for statics and performances
    static_albedo = None
    if albedo:
        per_expr = jax.vmap(lambda b, i: fm.albedo(i, uv, b), in_axes=(0, None))
        static_albedo = np.asarray(jax.lax.map(lambda i: per_expr(eye, i), idents))
    frames, subjects = None, None
    if n_frames:
        perf = [to_model(np.asarray(_perf.performance(k, n_frames, kind)))
                for k in jax.random.split(k_perf, n_identities)]
        frames = np.concatenate([surfaces(fm, jax.tree.map(lambda a: a[s], host), uv, p)
                                 for s, p in enumerate(perf)])
        subjects = np.repeat(np.arange(n_identities), n_frames)
    return sdfm.build_dataset(static, static_albedo, frames, subjects, bounds=bounds), idents


_TEXTURE_CHUNK = 1 << 18     # texels per albedo call: bounds the temporaries


def sr_data(key, n_identities: int, res_high: int, factor: int, uv: Float[np.ndarray, "V 2"],
            faces: np.ndarray, b: Float[Array, "nb"] | None = None, *, face_model: FaceModel = SYNTHFACES
            ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Albedo super-resolution training pairs from a face model (our choice: inputs built from the
    ground truth).

    For each of ``n_identities`` identities drawn with ``key``: the per-vertex albedo at the mesh's
    vertex ``uv`` (V, 2) (point samples of the continuous ground truth), rasterised over ``faces``
    (F, 3) at ``res_high // factor`` and bilinearly upscaled by ``factor``
    (:func:`facejax.models.uv_texture.low_res_input`) is ``A_up``; the albedo evaluated at the texels of
    a ``res_high`` texture (:func:`facejax.data.face_model.on_texels`) is ``A_GT``.
    ``b`` (24,): blendweights for every identity (neutral when None).

    Returns ``(a_up, a_gt, mask)``: (N, res_high, res_high, 3) float32 each, and the chart mask
    (res_high, res_high) float32 (1 where the UV triangles cover a high-resolution texel centre).
    """
    fm = check_face_model(face_model)
    if not isinstance(factor, int) or factor < 1 or not isinstance(res_high, int) or res_high % factor:
        raise ValueError(f"res_high must be an int multiple of the int factor, got {res_high!r} and {factor!r}")
    if n_identities < 1:
        raise ValueError(f"n_identities must be >= 1, got {n_identities}")
    uv = np.asarray(uv, np.float32)
    idents = sample_identities(fm, key, n_identities)
    per_vertex = jax.jit(fm.albedo)
    a_up, a_gt = [], []
    for i in range(n_identities):
        ident = jax.tree.map(lambda a: a[i], idents)
        a_up.append(uv_texture.low_res_input(np.asarray(per_vertex(ident, jnp.asarray(uv), b)), uv, faces,
                                             res_high // factor, factor)[0])
        a_gt.append(on_texels(lambda t: per_vertex(ident, jnp.asarray(t), b), res_high, _TEXTURE_CHUNK))
    _, mask = uv_texture.rasterise_uv(np.zeros((len(uv), 1), np.float32), uv, faces, res_high)
    return np.stack(a_up), np.stack(a_gt), mask.astype(np.float32)
