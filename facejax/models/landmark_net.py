"""2-D landmarks -> SDFM expression code (thesis Sec. 3.2.3, Fig. 3.8): normalisation, the network, its
loss through the frozen SDFM, and landmark-driven tracking / retargeting (training sets from a face model:
:func:`facejax.synth.training_data.landmark_data`).

Pipeline (thesis Fig. 3.9). 68 image landmarks (iBUG-68 order, pixels) -> :func:`normalize_landmarks`
(centroid and inter-ocular scale factored out, 136 numbers) -> :func:`apply` (an MLP of residual FC
layers, like the SDFM's own networks) -> an expression code ``z_exp`` -> the SDFM decoder together with
the identity code of the subject (tracking) or of another person (retargeting) -> meshes in mm.

Supervision (our form): ``L = mean |z_hat - mu_exp(b)| + lambda_g mean |D_geo(mu_id(x_id), z_hat) - X|``
in the SDFM's normalised units, with the SDFM (``E_exp``, ``E_id``, ``D``) frozen: only the landmark
network receives gradients (the SDFM params pass through ``jax.lax.stop_gradient``).

Normalisation removes image translation and uniform scale only; in-plane rotation, out-of-plane head
rotation and perspective are *not* factored out (the thesis factors out translation and scale), so the
training set (:func:`facejax.synth.training_data.landmark_data`) jitters the head pose to teach the network to tolerate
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
from jaxtyping import Array, Float

from facejax import checks
from facejax.models import sdfm
from facejax.nn import activations, dense, resmlp

__all__ = ["Config", "LandmarkData", "N_LANDMARKS", "EYE_CORNERS", "normalize_landmarks", "init", "n_codes",
           "apply", "loss", "make_loss_fn", "batch", "make_sampler", "train_landmark_net",
           "landmarks_to_expression", "track_video"]

N_LANDMARKS = 68
EYE_CORNERS = (36, 45)      # outer eye corners of the iBUG-68 layout, 0-based (our choice)
_IN = 2 * N_LANDMARKS
# Eye corners closer than this fraction of the landmarks' RMS spread count as coincident: the scale
# 1 / d would blow the normalised vector up by more than a million.
_MIN_EYE_FRACTION = 1e-6


# ------------------------------------------------------------------------------------------------ config

@dataclass(frozen=True)
class Config:
    """Landmark network settings (our choices; the thesis gives no layout).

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
    """Factor translation and scale out of 2-D landmarks (thesis Sec. 3.2.3; the exact recipe is ours).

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
    """Glorot-uniform weights, zero biases (as the SDFM, thesis Sec. 3.2.2) for a network 136 -> ``n_exp``.

    ``landmarks`` (N, 136): the training set's normalised landmarks, from which the frozen input
    standardisation ``input/mean`` (136,) and scalar ``input/scale`` (RMS deviation from that mean) are
    set [R, our addition]. Normalised landmarks are a large mean face plus expression changes of a few
    per cent of it, which a Glorot-initialised network learns from very slowly; centring and one scalar
    scale (isotropic, so the 2-D geometry is not distorted) fix that. Without ``landmarks`` they are 0
    and 1 (a plain network). They are never trained (``stop_gradient`` in :func:`apply`)."""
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
    ``n_layers`` residual FC layers ``h + LReLU(W h + c)``, linear ``width -> n_exp`` (our layout)."""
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
    """Our form of the thesis's losses (Sec. 3.2.3): ``L = l1_code + lambda_g * l1_geo`` with the SDFM frozen.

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
