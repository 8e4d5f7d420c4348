"""2-D landmarks -> SDFM expression code (spec 03 sections 2.8 and 5): normalisation, the network, its
loss through the frozen SDFM, a SynthFaceDB training set, and landmark-driven tracking / retargeting.

Pipeline (thesis Fig. 3.9). 68 image landmarks (iBUG-68 order, pixels) -> :func:`normalize_landmarks`
(centroid and inter-ocular scale factored out, 136 numbers) -> :func:`apply` (an MLP of residual FC
layers, like the SDFM's own networks) -> an expression code ``z_exp`` -> the SDFM decoder together with
the identity code of the subject (tracking) or of another person (retargeting) -> meshes in mm.

Supervision (spec 2.8 [R]): ``L = mean |z_hat - mu_exp(b)| + lambda_g mean |D_geo(mu_id(x_id), z_hat) - X|``
in the SDFM's normalised units, with the SDFM (``E_exp``, ``E_id``, ``D``) frozen: only the landmark
network receives gradients (the SDFM params pass through ``jax.lax.stop_gradient``).

Normalisation removes image translation and uniform scale only; in-plane rotation, out-of-plane head
rotation and perspective are *not* factored out (the thesis factors out translation and scale), so the
training set :func:`synthfaces_landmark_data` jitters the head pose to teach the network to tolerate
them. Per-actor (one identity, the thesis's setting) and pooled (several identities) training sets are
both supported.

Params are nested dicts: ``input/mean`` (136,) and ``input/scale`` () a frozen input standardisation
(see :func:`init`), ``inp`` (136 -> width), ``blocks/blocks/k/fc`` (width -> width), ``out``
(width -> n_exp). Every function taking ``cfg`` is jittable with ``cfg`` static.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import scipy.spatial.transform
from jaxtyping import Array, Float

from facejax import checks
from facejax.models import sdfm
from facejax.nn import activations, dense, resmlp

__all__ = ["frontal_landmarks",
           "Config", "LandmarkData", "N_LANDMARKS", "EYE_CORNERS", "normalize_landmarks", "init", "n_codes",
           "apply", "loss", "make_loss_fn", "synthfaces_landmark_data", "batch", "make_sampler", "train_landmark_net",
           "landmarks_to_expression", "track_video"]

N_LANDMARKS = 68
EYE_CORNERS = (36, 45)      # outer eye corners of the iBUG-68 layout, 0-based (spec 2.8 [R])
_IN = 2 * N_LANDMARKS
# Eye corners closer than this fraction of the landmarks' RMS spread count as coincident: the scale
# 1 / d would blow the normalised vector up by more than a million.
_MIN_EYE_FRACTION = 1e-6
_DISTANCE_MM = 700.0        # the frontal camera's distance to the face centre (facejax.render.camera's default)


# ------------------------------------------------------------------------------------------------ config

@dataclass(frozen=True)
class Config:
    """Landmark network settings (spec 03 section 2.8 [R]).

    width: hidden width (256); n_layers: residual FC layers (4); slope: leaky-ReLU negative slope (0.01, as
    the SDFM); geometry_weight: lambda_g of the geometry term (1, normalised units); lr: Adam rate (5e-4).
    The code size n_exp is the SDFM's and is passed to :func:`init`."""
    width: int = 256
    n_layers: int = 4
    slope: float = 0.01
    geometry_weight: float = 1.0
    lr: float = 5e-4

    def __post_init__(self):
        for name in ("width", "n_layers"):
            if getattr(self, name) <= 0:
                raise ValueError(f"{name} must be positive, got {getattr(self, name)}")
        for name in ("slope", "geometry_weight"):
            if getattr(self, name) < 0:
                raise ValueError(f"{name} must be >= 0, got {getattr(self, name)}")
        if not self.lr > 0:
            raise ValueError(f"lr must be > 0, got {self.lr}")


# --------------------------------------------------------------------------------------- normalisation

def _check_landmarks(lm, name: str = "landmarks") -> Array:
    lm = jnp.asarray(lm)
    if not jnp.issubdtype(lm.dtype, jnp.floating):
        lm = lm.astype(jnp.float32)
    if lm.ndim < 2 or lm.shape[-2:] != (N_LANDMARKS, 2):
        raise ValueError(f"{name} must be 2-D iBUG-68 landmarks (..., {N_LANDMARKS}, 2), got shape {lm.shape}")
    checks.finite(lm, name)
    return lm


def normalize_landmarks(lm: Float[Array, "... 68 2"]) -> Float[Array, "... 136"]:
    """Factor translation and scale out of 2-D landmarks (spec 2.8 [R]).

    ``lm`` (..., 68, 2) in any consistent unit (pixels, say), iBUG-68 order. Subtracts the centroid of
    all 68 points, divides by the distance between the outer eye corners (0-based 36 and 45) and
    flattens to ``(x0, y0, x1, y1, ...)`` (..., 136). The result is invariant to translating and
    uniformly scaling (s > 0) the landmarks; a rotation R of the image rotates every normalised point by
    R (it is not factored out). Raises ValueError for a wrong shape, NaN / inf, or coincident eye corners
    (concrete inputs; under jit only shapes are checked)."""
    lm = _check_landmarks(lm)
    out, d, spread = _normalise(lm)
    if checks.is_concrete(d):
        d, spread = np.asarray(d), np.asarray(spread)
        bad = (d <= _MIN_EYE_FRACTION * spread) | (d == 0)
        if bad.any():
            raise ValueError(f"outer eye corners {EYE_CORNERS} coincide in {int(bad.sum())} landmark set(s): "
                             "the inter-ocular distance is 0, so the scale cannot be normalised")
    return out


@jax.jit
def _normalise(lm):
    # One jitted kernel rather than a handful of eager ops (each of which compiles on a new shape).
    centred = lm - jnp.mean(lm, axis=-2, keepdims=True)
    d = jnp.linalg.norm(lm[..., EYE_CORNERS[1], :] - lm[..., EYE_CORNERS[0], :], axis=-1)
    spread = jnp.sqrt(jnp.mean(jnp.sum(centred ** 2, -1), -1))
    out = centred / d[..., None, None]
    return out.reshape(out.shape[:-2] + (_IN,)), d, spread


# -------------------------------------------------------------------------------------------- network

def _act(cfg: Config):
    return functools.partial(activations.leaky_relu, slope=cfg.slope)


def init(key, cfg: Config, n_exp: int, landmarks: Float[Array, "N 136"] | None = None) -> dict:
    """Glorot-uniform weights, zero biases (as the SDFM, spec 2.3) for a network 136 -> ``n_exp``.

    ``landmarks`` (N, 136): the training set's normalised landmarks, from which the frozen input
    standardisation ``input/mean`` (136,) and scalar ``input/scale`` (RMS deviation from that mean) are
    set [R, our addition]. Normalised landmarks are a large mean face plus expression changes of a few
    per cent of it, which a Glorot-initialised network learns from very slowly; centring and one scalar
    scale (isotropic, so the 2-D geometry is not distorted) fix that. Without ``landmarks`` they are 0
    and 1 (the spec's plain network). They are never trained (``stop_gradient`` in :func:`apply`)."""
    if int(n_exp) <= 0:
        raise ValueError(f"n_exp must be positive, got {n_exp}")
    mean, scale = jnp.zeros(_IN, jnp.float32), jnp.ones((), jnp.float32)
    if landmarks is not None:
        lm = np.asarray(landmarks, np.float64)
        if lm.ndim != 2 or lm.shape[1] != _IN or lm.shape[0] < 2:
            raise ValueError(f"landmarks must be normalised training landmarks (N >= 2, {_IN}), got shape {lm.shape}")
        if not np.all(np.isfinite(lm)):
            raise ValueError("landmarks contain NaN or inf")
        mean = lm.mean(0)
        rms = float(np.sqrt(np.mean((lm - mean) ** 2)))
        if not rms > 0:
            raise ValueError("the training landmarks do not vary; cannot set the input scale")
        mean, scale = jnp.asarray(mean, jnp.float32), jnp.asarray(rms, jnp.float32)
    k_in, k_blocks, k_out = jax.random.split(key, 3)
    return {"input": {"mean": mean, "scale": scale},
            "inp": dense.init(k_in, _IN, cfg.width),
            "blocks": resmlp.stack_init(k_blocks, cfg.width, cfg.n_layers),
            "out": dense.init(k_out, cfg.width, int(n_exp))}


def n_codes(params: dict) -> int:
    """The code size n_exp the network predicts."""
    return params["out"]["w"].shape[1]


def apply(params: dict, cfg: Config, lm_normalised: Float[Array, "... 136"]) -> Float[Array, "... n_exp"]:
    """Normalised landmarks (..., 136) (see :func:`normalize_landmarks`) -> expression codes (..., n_exp).

    ``(x - input/mean) / input/scale`` (frozen, see :func:`init`), ``Linear(136 -> width) + LReLU``,
    ``n_layers`` residual FC layers ``h + LReLU(W h + c)``, linear ``width -> n_exp`` (spec 2.8 [R])."""
    x = jnp.asarray(lm_normalised, jnp.float32)
    if x.ndim < 1 or x.shape[-1] != _IN:
        raise ValueError(f"normalised landmarks must have a last axis of {_IN} (68 x 2 flattened), "
                         f"got shape {x.shape}")
    checks.finite(x, "normalised landmarks")
    return _apply(params, cfg, x)


@functools.partial(jax.jit, static_argnums=1)
def _apply(params: dict, cfg: Config, x):
    std = jax.lax.stop_gradient(params["input"])        # frozen input standardisation (see init)
    x = (x - std["mean"]) / std["scale"]
    act = _act(cfg)
    h = act(dense.apply(params["inp"], x))
    h = resmlp.stack_apply(params["blocks"], h, activation=act)
    return dense.apply(params["out"], h)


# ------------------------------------------------------------------------------------------------ loss

def loss(params: dict, cfg: Config, sdfm_params: dict, sdfm_cfg: sdfm.Config, batch: dict, key=None
         ) -> tuple[Array, dict]:
    """Spec 2.8 [R]: ``L = l1_code + lambda_g * l1_geo`` with the SDFM frozen.

    batch: ``landmarks`` (B, 136) normalised; ``b`` (B, n_blend) ground-truth blendweights (affine, as the
    SDFM is trained); ``x_id`` (B, V, c) the subject's normalised neutral displacements; ``target``
    (B, V, 3 or c) normalised ground-truth displacements (only the geometry columns 0-2 are used).
    ``l1_code = mean |z_hat - mu_exp(b)|`` over batch and code dimensions; ``l1_geo = mean |decode(mu_id(
    x_id), z_hat)[..., :3] - target[..., :3]|`` over batch, vertices and xyz. ``key`` is unused (the
    network is deterministic; the SDFM's means are used). Returns (loss, {"l1_code", "l1_geo"})."""
    if n_codes(params) != sdfm_cfg.n_exp:
        raise ValueError(f"the landmark network predicts {n_codes(params)} codes but the SDFM has "
                         f"n_exp = {sdfm_cfg.n_exp}")
    # Frozen SDFM: no gradient reaches its params, whatever the optimiser is handed.
    sp = jax.lax.stop_gradient(sdfm_params)
    target = jnp.asarray(batch["target"], jnp.float32)
    V = sdfm.n_vertices(sp, sdfm_cfg)
    if target.ndim != 3 or target.shape[1] != V or target.shape[2] not in (3, sdfm_cfg.channels):
        raise ValueError(f"target must be (B, {V}, 3 or {sdfm_cfg.channels}), got shape {target.shape}")
    z_hat = apply(params, cfg, batch["landmarks"])
    mu_exp = sdfm.encode_expression(sp, sdfm_cfg, batch["b"])[0]
    mu_id = sdfm.encode_identity(sp, sdfm_cfg, batch["x_id"])[0]
    geo = sdfm.decode(sp, sdfm_cfg, mu_id, z_hat)[..., :3]
    l1_code = jnp.mean(jnp.abs(z_hat - mu_exp))
    l1_geo = jnp.mean(jnp.abs(geo - target[..., :3]))
    return l1_code + cfg.geometry_weight * l1_geo, {"l1_code": l1_code, "l1_geo": l1_geo}


def make_loss_fn(cfg: Config, sdfm_params: dict, sdfm_cfg: sdfm.Config):
    """``loss_fn(params, batch, key) -> (loss, aux)`` for :func:`facejax.train.train`; the frozen SDFM params
    are closed over (jit embeds them as constants)."""
    return functools.partial(_loss_for_train, cfg=cfg, sdfm_params=sdfm_params, sdfm_cfg=sdfm_cfg)


def _loss_for_train(params, batch, key, *, cfg, sdfm_params, sdfm_cfg):
    return loss(params, cfg, sdfm_params, sdfm_cfg, batch, key)


# ------------------------------------------------------------------------------------------ training set

class LandmarkData(NamedTuple):
    """Landmark-net training samples. ``landmarks`` (N, 136) normalised; ``pixels`` (N, 68, 2) the image
    landmarks they came from (pixels, origin top-left, v down); ``b`` (N, 24) affine blendweights
    (b[0] = 1 - sum of the others); ``subject`` (N,) row of the sample's identity; ``identity_inputs``
    (S, V, c) each identity's normalised neutral (what the SDFM's identity encoder sees); ``target``
    (N, V, 3) normalised ground-truth geometry displacements. :func:`batch` gathers ``x_id``."""
    landmarks: np.ndarray
    pixels: np.ndarray
    b: np.ndarray
    subject: np.ndarray
    identity_inputs: np.ndarray
    target: np.ndarray


def _random_blendweights(rng: np.random.Generator, n: int, n_blend: int, static_fraction: float,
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
    as :func:`facejax.models.sdfm.synthfaces_dataset` uses, so the two share ``faces_for``'s)."""
    n = bs.shape[0]
    padded = np.concatenate([bs, np.zeros((-n % chunk, bs.shape[1]))]).astype(np.float32)
    return np.concatenate([np.asarray(fn(c)) for c in np.split(padded, len(padded) // chunk)])[:n]


@functools.cache
def _landmarks_fn():
    """Jitted ``(ident, bs (E, 24)) -> (E, 68, 3)`` mm: ``sf.landmarks`` vmapped over blendweights, built once
    per process so that every data set reuses its compilation."""
    from facejax.data import synthfaces as sf
    return jax.jit(jax.vmap(lambda i, b: sf.landmarks(i, b, "ibug68"), in_axes=(None, 0)))


@functools.cache
def _project_fn():
    """Jitted ``(points (N, 68, 3), cam) -> (pixels, depth, visible)``, each with leading axis N."""
    from facejax.render import camera as cam_mod
    return jax.jit(jax.vmap(cam_mod.project, in_axes=(0, None)))


def frontal_landmarks(ident: dict, bs: Float[Array, "T 24"], image_size: int = 512) -> np.ndarray:
    """Exact iBUG-68 landmarks of one identity at blendweights (T, 24) seen by the training sets' frontal
    camera (700 mm, no head motion, no detector noise): (T, 68, 2) pixels (a noise-free "video")."""
    from facejax.render import camera as cam_mod
    ident = jax.tree.map(np.asarray, ident)
    lm3 = _chunked(lambda c: _landmarks_fn()(ident, c), np.asarray(bs, np.float32).reshape(-1, 24))
    cam = cam_mod.camera(image_size, image_size, eye=(0.0, 0.0, _DISTANCE_MM))
    return np.asarray(_project_fn()(jnp.asarray(lm3, jnp.float32), cam)[0])


def synthfaces_landmark_data(key, idents: dict, uv: Float[Array, "V 2"], norm: sdfm.Normaliser,
                             sdfm_cfg: sdfm.Config, n_samples: int, *, static_fraction: float = 0.25,
                             max_active: int = 4, n_perf_frames: int = 0, perf_kind: str = "dialogue",
                             max_rotation_deg: float = 5.0, max_translation_mm: float = 15.0,
                             scale_jitter: float = 0.1, noise_px: float = 0.0, image_size: int = 512
                             ) -> LandmarkData:
    """A SynthFaceDB landmark -> code training set for identities ``idents`` (dict, leading axis S).

    Per identity: ``n_samples`` random affine blendweight vectors (see ``static_fraction``,
    ``max_active``) plus ``n_perf_frames`` frames of a ``perf_kind`` performance
    (:func:`facejax.data.synthfaces.performance.performance`, made affine). For each, the exact 3-D
    iBUG-68 landmarks (``sf.landmarks``, mm) are moved by a random head pose -- rotation about the
    origin (face centre) with each rotation-vector component uniform in +-``max_rotation_deg``,
    x / y translation uniform in +-``max_translation_mm``, and a depth change that scales the image by a
    factor uniform in [1 - scale_jitter, 1 + scale_jitter] -- and projected with a frontal 85 mm camera
    700 mm away (``image_size`` square pixels, :mod:`facejax.render.camera`), plus optional Gaussian
    detector noise of ``noise_px`` pixels. Targets are the identity's faces at ``uv`` (V, 2) for the same
    blendweights, as normalised displacements of ``norm`` (geometry only). One identity makes a
    per-actor set, several a pooled one. Deterministic for ``key``.
    """
    from facejax.data import synthfaces as sf        # data is not a dependency of the model code proper
    from facejax.data.synthfaces import performance as perf
    from facejax.render import camera as cam_mod

    if sdfm_cfg.n_blend != sf.N_EXPRESSIONS:
        raise ValueError(f"SynthFaceDB has {sf.N_EXPRESSIONS} blendweights but the SDFM has "
                         f"n_blend = {sdfm_cfg.n_blend}")
    if int(n_samples) < 0 or int(n_perf_frames) < 0 or int(n_samples) + int(n_perf_frames) == 0:
        raise ValueError(f"need n_samples >= 0, n_perf_frames >= 0 and at least one sample, got {n_samples}, "
                         f"{n_perf_frames}")
    if not 0 <= static_fraction <= 1:
        raise ValueError(f"static_fraction must be in [0, 1], got {static_fraction}")
    if not 1 <= max_active < sf.N_EXPRESSIONS:
        raise ValueError(f"max_active must be in [1, {sf.N_EXPRESSIONS - 1}], got {max_active}")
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
    lm_fn = _landmarks_fn()
    e0 = np.eye(sf.N_EXPRESSIONS, dtype=np.float32)[:1]

    bs, subject, lm3, geo, x_id = [], [], [], [], []
    perf_keys = jax.random.split(k_perf, S)
    for s in range(S):
        b = _random_blendweights(rng, int(n_samples), sf.N_EXPRESSIONS, static_fraction, max_active)
        if n_perf_frames:
            p = np.asarray(perf.performance(perf_keys[s], int(n_perf_frames), perf_kind), np.float64)
            p[:, 0] = 1.0 - p[:, 1:].sum(1)                    # SynthFaceDB ignores b[0]; the SDFM is affine
            b = np.concatenate([b, p])
        ident = jax.tree.map(lambda a: a[s], idents)
        ident1 = jax.tree.map(lambda a: a[s:s + 1], idents)
        bs.append(b)
        subject.append(np.full(len(b), s))
        lm3.append(_chunked(lambda c: lm_fn(ident, c), b))
        geo.append(sf.faces_in_chunks(ident1, uv, b)[0])
        neutral = sf.faces_in_chunks(ident1, uv, e0)[0, 0]
        albedo = np.asarray(sf.albedo(ident, uv, e0[0])) if sdfm_cfg.albedo else None
        x_id.append(np.asarray(sdfm.to_displacements(norm, neutral, albedo)))
    b, subject, lm3 = np.concatenate(bs), np.concatenate(subject), np.concatenate(lm3)
    N = b.shape[0]

    # Head pose jitter, then one frontal camera: p_world = R p + t, projected.
    rot = scipy.spatial.transform.Rotation.from_rotvec(
        rng.uniform(-1.0, 1.0, (N, 3)) * np.deg2rad(max_rotation_deg)).as_matrix()
    scale = rng.uniform(1.0 - scale_jitter, 1.0 + scale_jitter, N)
    t = np.concatenate([rng.uniform(-1.0, 1.0, (N, 2)) * max_translation_mm,
                        (_DISTANCE_MM - _DISTANCE_MM / scale)[:, None]], -1)   # depth d -> d / s scales by s
    posed = np.einsum("nij,nkj->nki", rot, lm3) + t[:, None, :]
    cam = cam_mod.camera(image_size, image_size, eye=(0.0, 0.0, _DISTANCE_MM))
    px, _, visible = _project_fn()(jnp.asarray(posed, jnp.float32), cam)
    if not bool(jnp.all(visible)):
        raise ValueError("some landmarks fall outside the image: reduce the pose jitter or enlarge image_size")
    px = np.asarray(px, np.float64) + noise_px * rng.standard_normal((N, N_LANDMARKS, 2))
    px = px.astype(np.float32)
    target = np.asarray(sdfm.to_displacements(norm, np.concatenate(geo)), np.float32)
    return LandmarkData(np.asarray(normalize_landmarks(px), np.float32), px, b.astype(np.float32),
                        subject.astype(np.int32), np.stack(x_id).astype(np.float32), target)


def batch(data: LandmarkData, idx) -> dict:
    """The training batch for sample indices ``idx`` (B,): ``landmarks`` (B, 136), ``b`` (B, 24), ``x_id``
    (B, V, c) gathered from the subjects' neutrals, ``target`` (B, V, 3)."""
    idx = np.asarray(idx)
    return {"landmarks": data.landmarks[idx], "b": data.b[idx],
            "x_id": data.identity_inputs[data.subject[idx]], "target": data.target[idx]}


def make_sampler(data: LandmarkData, batch_size: int):
    """``data(step, key) -> batch`` for :func:`facejax.train.train`: uniform draws with replacement."""
    n = data.b.shape[0]
    if batch_size <= 0 or n == 0:
        raise ValueError(f"need batch_size > 0 and a non-empty data set, got {batch_size} and {n} samples")

    def sample(step, key):
        return batch(data, np.asarray(jax.random.randint(key, (batch_size,), 0, n)))
    return sample


def train_landmark_net(key, sdfm_params: dict, sdfm_cfg: sdfm.Config, data: LandmarkData,
                       cfg: Config = Config(), *, steps: int = 2000, batch_size: int = 32, **train_kwargs):
    """Initialise (input standardisation from ``data.landmarks``) and train a landmark network on ``data``
    against the frozen SDFM with :func:`facejax.train.train` (Adam at ``cfg.lr``, which leaves the
    zero-gradient ``input`` entries unchanged); ``train_kwargs`` go to ``train`` (``progress=False``,
    ``run_dir``, ...).
    Returns (params, TrainResult)."""
    from facejax import train as _train

    params = init(key, cfg, sdfm_cfg.n_exp, data.landmarks)
    seed = int(jax.random.randint(jax.random.fold_in(key, 1), (), 0, 2 ** 31 - 1))
    res = _train.train(make_loss_fn(cfg, sdfm_params, sdfm_cfg), params, make_sampler(data, batch_size),
                       _train.TrainConfig(steps=steps, batch_size=batch_size, lr=cfg.lr, seed=seed,
                                          log_every=max(steps // 10, 1)), **train_kwargs)
    return res.state.params, res


# -------------------------------------------------------------------------------------------- applications

def landmarks_to_expression(params: dict, cfg: Config, lm68: Float[Array, "... 68 2"]) -> Float[Array, "... n_exp"]:
    """Raw 2-D landmarks (..., 68, 2) (pixels) -> expression codes (..., n_exp); normalises internally."""
    return apply(params, cfg, normalize_landmarks(lm68))


def track_video(sdfm_params: dict, sdfm_cfg: sdfm.Config, norm: sdfm.Normaliser, params_L: dict, cfg: Config,
                neutral: Float[Array, "V 3"], landmark_sequence: Float[Array, "T 68 2"],
                neutral_albedo: Float[Array, "V 3"] | None = None, target_neutral: Float[Array, "V 3"] | None = None,
                target_albedo: Float[Array, "V 3"] | None = None) -> Float[Array, "T V 3"]:
    """Landmark-driven capture (thesis Fig. 3.9): a landmark sequence (T, 68, 2) of the subject with neutral
    ``neutral`` (V, 3) mm -> vertices (T, V, 3) mm, the subject's identity code decoded with the predicted
    expression codes. With ``target_neutral`` (V, 3) the target's identity code is decoded instead
    (retargeting; the subject's neutral is then only validated, since the landmark network does not see
    identity). Albedo models need the neutrals' albedo (``neutral_albedo`` / ``target_albedo``, (V, 3))."""
    V = sdfm.n_vertices(sdfm_params, sdfm_cfg)
    if neutral is None:
        raise ValueError("neutral (the tracked subject's neutral mesh, (V, 3) mm) is required")
    for name, x in (("neutral", neutral), ("target_neutral", target_neutral)):
        if x is not None and np.shape(x) != (V, 3):
            raise ValueError(f"{name} must be ({V}, 3) mm to match the SDFM, got shape {np.shape(x)}")
    if n_codes(params_L) != sdfm_cfg.n_exp:
        raise ValueError(f"the landmark network predicts {n_codes(params_L)} codes but the SDFM has "
                         f"n_exp = {sdfm_cfg.n_exp}")
    lms = _check_landmarks(landmark_sequence, "landmark_sequence")
    if lms.ndim != 3:
        raise ValueError(f"landmark_sequence must be (T, {N_LANDMARKS}, 2), got shape {lms.shape}")
    lm_norm = normalize_landmarks(lms)
    if target_neutral is None:
        z_id = sdfm.identity_code(sdfm_params, sdfm_cfg, norm, neutral, neutral_albedo)
    else:
        sdfm.identity_code(sdfm_params, sdfm_cfg, norm, neutral, neutral_albedo)   # validate the subject too
        z_id = sdfm.identity_code(sdfm_params, sdfm_cfg, norm, target_neutral, target_albedo)
    return _track(sdfm_params, sdfm_cfg, params_L, cfg, norm, z_id, lm_norm)


@functools.partial(jax.jit, static_argnums=(1, 3))
def _track(sdfm_params, sdfm_cfg, params_L, cfg, norm, z_id, lm_norm):
    # One program for the whole sequence: codes, decoder, back to millimetres.
    d = sdfm.decode(sdfm_params, sdfm_cfg, z_id, _apply(params_L, cfg, lm_norm))
    return sdfm.from_displacements(norm, d)[0]
