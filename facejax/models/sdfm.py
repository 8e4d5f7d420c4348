"""Semantic Deep Face Model (SDFM; thesis Sec. 3.2): an identity VAE, an expression VAE and a
joint decoder of per-vertex geometry (and albedo) displacements.

Data convention. The networks see *normalised displacements* ``d`` of shape (..., V, c): columns 0-2
are the geometry displacement from the mean neutral ``R`` divided by the scalar ``sigma_geo`` (mm / mm),
and, when ``cfg.albedo``, columns 3-5 are the albedo displacement from the mean albedo ``abar`` divided
by ``sigma_alb`` (c = 6; geometry-only models have c = 3). :func:`to_displacements` and
:func:`from_displacements` convert to and from millimetres and linear RGB with a :class:`Normaliser`
(our scaling). Internally an input is flattened to the model's vector ``[geometry (3V) ; albedo (3V)]``
(:func:`_flatten`), and the decoder's 6V output is split back the same way.

Disentanglement is by design (thesis Sec. 3.2.1): :func:`encode_identity` takes only the displacements of a
subject's *neutral* and :func:`encode_expression` only a blendweight vector ``b`` (..., n_blend), so the
expression code cannot depend on the identity and vice versa; only the decoder sees both.

Params are nested dicts::

    id/inp, id/blocks/blocks/k/fc, id/mu, id/logvar     identity VAE (width n_id)
    exp/inp, exp/blocks/blocks/k/fc, exp/mu, exp/logvar  expression VAE (width n_exp)
    dec/inp, dec/blocks/blocks/k/fc, dec/out             joint decoder (width cfg.width)

Every function taking ``cfg`` is jittable with ``cfg`` static (``jax.jit(f, static_argnums=1)``) and
accepts arbitrary leading batch axes (or ``vmap``). Training: ``facejax.train.train(make_loss_fn(cfg),
params, make_sampler(dataset, 32), TrainConfig(lr=cfg.lr, ...))``.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass
from typing import NamedTuple, Sequence

import jax
import jax.numpy as jnp
import numpy as np
import scipy.optimize
from jaxtyping import Array, Float, Int

from facejax import checks
from facejax.nn import activations, dense, resmlp

__all__ = ["Config", "Output", "Normaliser", "Dataset", "init", "n_vertices", "encode_identity",
           "encode_expression", "reparameterise", "decode", "apply", "kl_divergence", "loss", "make_loss_fn",
           "build_reference", "to_displacements", "from_displacements", "fit_blendweights", "build_dataset",
           "batch", "make_sampler", "identity_code", "synthesize", "sample_identities",
           "interpolate", "affine_blendweights", "expression_sweep", "superimpose", "interpolate_expressions",
           "edit_performance", "retarget_blendweights", "retarget_frames"]


# ------------------------------------------------------------------------------------------------ config

@dataclass(frozen=True)
class Config:
    """SDFM settings (thesis Sec. 3.2; [T] thesis, [R] our resolution).

    n_id / n_exp: code sizes (32 / 256 [T]); n_blend: blendweights (24 [T]); n_layers: residual FC
    layers per network (4 [T]); slope: leaky-ReLU negative slope (0.01 [R]); decoder_width: None = n_id +
    n_exp [R]; albedo: XYZRGB model (True) or geometry-only (False, 3V outputs); kl_weight: beta_id =
    beta_exp (1e-4 [R]); albedo_weight: lambda_a (1 [R]); lr: Adam learning rate (5e-4 [T]).
    zero_logvar_init: start the log-variance heads' weights at 0 (every code starts at unit variance)
    instead of Glorot [R, our deviation]: Glorot heads after four residual layers give initial
    log-variances of +10 or more, so the sampled codes are pure noise and the KL term dominates the
    first thousands of steps; False restores the thesis's all-Glorot init.
    """
    n_id: int = 32
    n_exp: int = 256
    n_blend: int = 24
    n_layers: int = 4
    slope: float = 0.01
    decoder_width: int | None = None
    albedo: bool = True
    kl_weight: float = 1e-4
    albedo_weight: float = 1.0
    lr: float = 5e-4
    zero_logvar_init: bool = True

    def __post_init__(self):
        for name in ("n_id", "n_exp", "n_blend", "n_layers"):
            if getattr(self, name) <= 0:
                raise ValueError(f"{name} must be positive, got {getattr(self, name)}")
        if self.decoder_width is not None and self.decoder_width <= 0:
            raise ValueError(f"decoder_width must be positive or None, got {self.decoder_width}")
        for name in ("kl_weight", "albedo_weight", "slope"):
            if getattr(self, name) < 0:
                raise ValueError(f"{name} must be >= 0, got {getattr(self, name)}")
        if not self.lr > 0:
            raise ValueError(f"lr must be > 0, got {self.lr}")

    @property
    def width(self) -> int:
        """Decoder width W_D (our default: n_id + n_exp)."""
        return self.decoder_width if self.decoder_width is not None else self.n_id + self.n_exp

    @property
    def channels(self) -> int:
        """Per-vertex channels c of displacements: 6 (XYZRGB) or 3 (geometry only)."""
        return 6 if self.albedo else 3


def _act(cfg: Config):
    return functools.partial(activations.leaky_relu, slope=cfg.slope)


# ------------------------------------------------------------------------------------------------- init

def _vae_init(key, d_in: int, width: int, depth: int, zero_logvar: bool) -> dict:
    # Input projection (ours) to the code width, then `depth` residual layers of that width (thesis Sec. 3.2.1).
    k = jax.random.split(key, 4)
    return {"inp": dense.init(k[0], d_in, width), "blocks": resmlp.stack_init(k[1], width, depth),
            "mu": dense.init(k[2], width, width),
            "logvar": dense.init(k[3], width, width, w_init="zeros" if zero_logvar else "glorot_uniform")}


def init(key, cfg: Config, n_verts: int) -> dict:
    """Glorot-uniform weights, zero biases (thesis Sec. 3.2.2) for a model of ``n_verts`` vertices (log-variance
    heads: see ``Config.zero_logvar_init``)."""
    if int(n_verts) <= 0:
        raise ValueError(f"n_verts must be positive, got {n_verts}")
    out = cfg.channels * int(n_verts)
    k_id, k_exp, k_in, k_blocks, k_out = jax.random.split(key, 5)
    return {"id": _vae_init(k_id, out, cfg.n_id, cfg.n_layers, cfg.zero_logvar_init),
            "exp": _vae_init(k_exp, cfg.n_blend, cfg.n_exp, cfg.n_layers, cfg.zero_logvar_init),
            "dec": {"inp": dense.init(k_in, cfg.n_id + cfg.n_exp, cfg.width),
                    "blocks": resmlp.stack_init(k_blocks, cfg.width, cfg.n_layers),
                    "out": dense.init(k_out, cfg.width, out)}}


def n_vertices(params: dict, cfg: Config) -> int:
    """The model's vertex count V (from the decoder's output layer)."""
    return params["dec"]["out"]["w"].shape[1] // cfg.channels


# ------------------------------------------------------------------------------------------- validation

def _check_faces(params: dict, cfg: Config, x, name: str) -> Array:
    x = jnp.asarray(x, jnp.float32)
    V, c = n_vertices(params, cfg), cfg.channels
    if x.ndim < 2 or x.shape[-1] != c:
        raise ValueError(f"{name} must be normalised displacements (..., {V}, {c}), got shape {x.shape}")
    if x.shape[-2] != V:
        raise ValueError(f"{name} has {x.shape[-2]} vertices but the model has {V}")
    checks.finite(x, name)
    return x


def _flatten(d: Float[Array, "... V c"]) -> Float[Array, "... cV"]:
    """(..., V, c) -> the model's (..., cV) vector [geometry xyz of all vertices ; albedo rgb of all vertices]."""
    lead = d.shape[:-2]
    parts = [d[..., :3]] + ([d[..., 3:]] if d.shape[-1] == 6 else [])
    return jnp.concatenate([p.reshape(lead + (-1,)) for p in parts], -1)


def _unflatten(v: Float[Array, "... cV"], c: int) -> Float[Array, "... V c"]:
    lead = v.shape[:-1]
    parts = jnp.split(v, c // 3, axis=-1)
    return jnp.concatenate([p.reshape(lead + (-1, 3)) for p in parts], -1)


# ------------------------------------------------------------------------------------------------ apply

def _vae_apply(p: dict, x, act):
    h = act(dense.apply(p["inp"], x))
    h = resmlp.stack_apply(p["blocks"], h, activation=act)
    return dense.apply(p["mu"], h), dense.apply(p["logvar"], h)     # linear heads (thesis Sec. 3.2.1)


def encode_identity(params: dict, cfg: Config, x_id: Float[Array, "... V c"]
                    ) -> tuple[Float[Array, "... n_id"], Float[Array, "... n_id"]]:
    """Identity VAE (thesis Eq. 3.1-3.2): normalised displacements of a subject's *neutral* (..., V, c) ->
    (mu_id, logvar_id), each (..., n_id)."""
    x = _check_faces(params, cfg, x_id, "x_id")
    return _vae_apply(params["id"], _flatten(x), _act(cfg))


def encode_expression(params: dict, cfg: Config, b: Float[Array, "... nb"]
                      ) -> tuple[Float[Array, "... n_exp"], Float[Array, "... n_exp"]]:
    """Expression VAE (thesis Eq. 3.3-3.4): blendweights (..., n_blend) -> (mu_exp, logvar_exp), each (..., n_exp)."""
    b = checks.last_axis(b, "blendweights b", cfg.n_blend)
    return _vae_apply(params["exp"], b, _act(cfg))


def reparameterise(key, mu: Float[Array, "... n"], logvar: Float[Array, "... n"]) -> Float[Array, "... n"]:
    """z = mu + exp(logvar / 2) * eps, eps ~ N(0, I) (Kingma & Welling 2013)."""
    return mu + jnp.exp(0.5 * logvar) * jax.random.normal(key, mu.shape, mu.dtype)


def decode(params: dict, cfg: Config, z_id: Float[Array, "... n_id"], z_exp: Float[Array, "... n_exp"]
           ) -> Float[Array, "... V c"]:
    """Joint decoder (thesis Eq. 3.5): codes -> normalised displacements (..., V, c). Leading axes of the two
    codes broadcast (one identity code against a sequence of expression codes, say)."""
    z_id = checks.last_axis(z_id, "z_id", cfg.n_id)
    z_exp = checks.last_axis(z_exp, "z_exp", cfg.n_exp)
    lead = jnp.broadcast_shapes(z_id.shape[:-1], z_exp.shape[:-1])
    z = jnp.concatenate([jnp.broadcast_to(z_id, lead + z_id.shape[-1:]),
                         jnp.broadcast_to(z_exp, lead + z_exp.shape[-1:])], -1)
    act, p = _act(cfg), params["dec"]
    h = act(dense.apply(p["inp"], z))
    h = resmlp.stack_apply(p["blocks"], h, activation=act)
    return _unflatten(dense.apply(p["out"], h), cfg.channels)   # linear output


class Output(NamedTuple):
    """:func:`apply` results: ``displacements`` (..., V, c); codes (..., n_id) / (..., n_exp)."""
    displacements: Array
    mu_id: Array
    logvar_id: Array
    mu_exp: Array
    logvar_exp: Array
    z_id: Array
    z_exp: Array


def apply(params: dict, cfg: Config, x_id: Float[Array, "... V c"], b: Float[Array, "... nb"],
          key=None) -> Output:
    """Encode a neutral (..., V, c) and blendweights (..., n_blend), decode their codes. With ``key`` the
    codes are reparameterised samples (training); without, the means (inference, our choice)."""
    mu_id, lv_id = encode_identity(params, cfg, x_id)
    mu_exp, lv_exp = encode_expression(params, cfg, b)
    if key is None:
        z_id, z_exp = mu_id, mu_exp
    else:
        k_id, k_exp = jax.random.split(key)
        z_id, z_exp = reparameterise(k_id, mu_id, lv_id), reparameterise(k_exp, mu_exp, lv_exp)
    return Output(decode(params, cfg, z_id, z_exp), mu_id, lv_id, mu_exp, lv_exp, z_id, z_exp)


# ----------------------------------------------------------------------------------------------- losses

def kl_divergence(mu: Float[Array, "... n"], logvar: Float[Array, "... n"]) -> Float[Array, "..."]:
    """KL(N(mu, diag exp(logvar)) || N(0, I)) = -1/2 sum_j (1 + logvar_j - mu_j^2 - exp(logvar_j)) (Sec. 3.2.2)."""
    return -0.5 * jnp.sum(1.0 + logvar - mu ** 2 - jnp.exp(logvar), -1)


def loss(params: dict, cfg: Config, batch: dict, key=None) -> tuple[Array, dict]:
    """Thesis Sec. 3.2.2: ``L = L1_geo + lambda_a * L1_alb + beta (KL_id + KL_exp)``.

    batch: ``x_id`` (B, V, c) normalised neutral displacements, ``b`` (B, n_blend), ``target``
    (B, V, c), and for albedo models ``albedo_mask`` (B,) (1 where the sample has albedo, else 0).
    L1 = mean absolute error over elements in normalised units; the albedo term is the per-sample L1
    times its mask, averaged over the batch; KL summed over code dimensions, averaged over the batch.
    ``key=None`` decodes the means (for evaluation). Returns (loss, aux) with the four terms in aux.
    """
    target = _check_faces(params, cfg, batch["target"], "target")
    out = apply(params, cfg, batch["x_id"], batch["b"], key)
    err = jnp.abs(out.displacements - target)
    l1_geo = jnp.mean(err[..., :3])
    kl_id = jnp.mean(kl_divergence(out.mu_id, out.logvar_id))
    kl_exp = jnp.mean(kl_divergence(out.mu_exp, out.logvar_exp))
    total = l1_geo + cfg.kl_weight * (kl_id + kl_exp)
    aux = {"l1_geo": l1_geo, "kl_id": kl_id, "kl_exp": kl_exp}
    if cfg.albedo:
        mask = jnp.asarray(batch["albedo_mask"], jnp.float32)
        if mask.shape != err.shape[:-2]:
            raise ValueError(f"albedo_mask must have shape {err.shape[:-2]}, got {mask.shape}")
        l1_alb = jnp.mean(mask * jnp.mean(err[..., 3:], (-2, -1)))
        total = total + cfg.albedo_weight * l1_alb
        aux["l1_alb"] = l1_alb
    return total, aux


def make_loss_fn(cfg: Config):
    """``loss_fn(params, batch, key) -> (loss, aux)`` for :func:`facejax.train.train`."""
    return functools.partial(_loss_for_train, cfg=cfg)


def _loss_for_train(params, batch, key, *, cfg):
    return loss(params, cfg, batch, key)


# ----------------------------------------------------------------------------------------- normalising

class Normaliser(NamedTuple):
    """Mean-subtraction and scalar scaling (thesis Sec. 3.2.1): ``mean_neutral`` R (V, 3) mm, ``mean_albedo``
    abar (V, 3) linear RGB or None (geometry only), scalar ``sigma_geo`` (mm) and ``sigma_alb``."""
    mean_neutral: np.ndarray
    mean_albedo: np.ndarray | None
    sigma_geo: float
    sigma_alb: float


def _as_meshes(x, name: str, n_verts: int | None = None) -> np.ndarray:
    x = np.asarray(x, np.float64)
    if x.ndim < 2 or x.shape[-1] != 3:
        raise ValueError(f"{name} must be (..., V, 3), got shape {x.shape}")
    if n_verts is not None and x.shape[-2] != n_verts:
        raise ValueError(f"{name} has {x.shape[-2]} vertices, expected {n_verts}")
    if not np.all(np.isfinite(x)):
        raise ValueError(f"{name} contains NaN or inf")
    return x


def build_reference(neutrals: Float[Array, "S V 3"], neutral_albedos: Float[Array, "S V 3"] | None = None,
                    shapes: Float[Array, "N V 3"] | None = None, albedos: Float[Array, "N V 3"] | None = None
                    ) -> Normaliser:
    """R = mean neutral, abar = mean neutral albedo (our choice); sigma_geo / sigma_alb = scalar std of the
    displacements of ``shapes`` / ``albedos`` (all training meshes; default: the neutrals) from R / abar."""
    neutrals = _as_meshes(neutrals, "neutrals")
    if neutrals.ndim != 3:
        raise ValueError(f"neutrals must be (S, V, 3), got shape {neutrals.shape}")
    V = neutrals.shape[1]
    R = neutrals.mean(0)
    shapes = neutrals if shapes is None else _as_meshes(shapes, "shapes", V)
    sigma_geo = float(np.std(shapes - R))
    if not sigma_geo > 0:
        raise ValueError("the training shapes do not vary (sigma_geo = 0); need at least two different shapes")
    abar, sigma_alb = None, 1.0
    if neutral_albedos is not None:
        neutral_albedos = _as_meshes(neutral_albedos, "neutral_albedos", V)
        abar = neutral_albedos.mean(0)
        albedos = neutral_albedos if albedos is None else _as_meshes(albedos, "albedos", V)
        sigma_alb = float(np.std(albedos - abar))
        if not sigma_alb > 0:
            raise ValueError("the training albedos do not vary (sigma_alb = 0)")
    return Normaliser(R.astype(np.float32), None if abar is None else abar.astype(np.float32),
                      sigma_geo, sigma_alb)


def to_displacements(norm: Normaliser, verts: Float[Array, "... V 3"], albedo: Float[Array, "... V 3"] | None = None
                     ) -> Float[Array, "... V c"]:
    """mm vertices (..., V, 3) (+ albedo) -> normalised displacements (..., V, 3) or (..., V, 6)."""
    V = norm.mean_neutral.shape[0]
    d = (_as_meshes(verts, "verts", V) - norm.mean_neutral) / norm.sigma_geo
    if albedo is None:
        return jnp.asarray(d, jnp.float32)
    if norm.mean_albedo is None:
        raise ValueError("albedo given but the normaliser is geometry-only (mean_albedo is None)")
    t = (_as_meshes(albedo, "albedo", V) - norm.mean_albedo) / norm.sigma_alb
    if t.shape != d.shape:
        raise ValueError(f"albedo shape {t.shape} does not match verts shape {d.shape}")
    return jnp.asarray(np.concatenate([d, t], -1), jnp.float32)


def from_displacements(norm: Normaliser, d: Float[Array, "... V c"]
                       ) -> tuple[Float[Array, "... V 3"], Float[Array, "... V 3"] | None]:
    """Normalised displacements (..., V, 3 or 6) -> (vertices mm (..., V, 3), albedo (..., V, 3) or None).
    Jittable (no host conversion)."""
    if d.shape[-1] not in (3, 6) or d.shape[-2] != norm.mean_neutral.shape[0]:
        raise ValueError(f"displacements must be (..., {norm.mean_neutral.shape[0]}, 3|6), got shape {d.shape}")
    verts = norm.mean_neutral + norm.sigma_geo * d[..., :3]
    if d.shape[-1] == 3:
        return verts, None
    if norm.mean_albedo is None:
        raise ValueError("6-channel displacements but the normaliser is geometry-only")
    return verts, norm.mean_albedo + norm.sigma_alb * d[..., 3:]


# ----------------------------------------------------------------------------------------- blendweights

def fit_blendweights(shapes: Float[Array, "nb V 3"], frame: Float[Array, "V 3"],
                     bounds: tuple[float, float] | None = None) -> np.ndarray:
    """Affine least-squares blendweights of a frame in a subject's shapes (thesis Sec. 3.2.1; affine: ours).

    ``b* = argmin_b |sum_j b_j S_j - F|^2`` s.t. ``sum_j b_j = 1``, shapes (nb, V, 3) with the neutral
    first, frame (V, 3) mm; returns b (nb,) float64. Unbounded: closed form from the KKT system. We
    first subtract S_0 from every shape and from F, which leaves the objective unchanged under the
    constraint but removes the large common component that makes the Gram matrix of raw shapes
    ill-conditioned. ``bounds=(lo, hi)`` solves the equivalent delta form ``F - S_0 = sum_{j>0} b_j
    (S_j - S_0)`` with ``scipy.optimize.lsq_linear`` under ``lo <= b_j <= hi`` for j > 0, then
    ``b_0 = 1 - sum_{j>0} b_j`` (the neutral weight is implied, not bounded).
    """
    shapes = _as_meshes(shapes, "shapes")
    if shapes.ndim != 3 or shapes.shape[0] < 2:
        raise ValueError(f"shapes must be (nb >= 2, V, 3), got shape {shapes.shape}")
    frame = _as_meshes(frame, "frame", shapes.shape[1])
    if frame.ndim != 2:
        raise ValueError(f"frame must be (V, 3), got shape {frame.shape}")
    nb = shapes.shape[0]
    A = (shapes - shapes[0]).reshape(nb, -1).T                     # (3V, nb), first column 0
    f = (frame - shapes[0]).ravel()
    if bounds is None:
        # KKT: [[A^T A, 1], [1^T, 0]] [b; lam] = [A^T f; 1]
        K = np.zeros((nb + 1, nb + 1))
        K[:nb, :nb] = A.T @ A
        K[:nb, nb] = K[nb, :nb] = 1.0
        rhs = np.concatenate([A.T @ f, [1.0]])
        sol = np.linalg.lstsq(K, rhs, rcond=None)[0]              # lstsq: min-norm if shapes are dependent
        return sol[:nb]
    lo, hi = (float(v) for v in bounds)
    if not lo < hi:
        raise ValueError(f"bounds must satisfy lo < hi, got {bounds}")
    res = scipy.optimize.lsq_linear(A[:, 1:], f, bounds=(lo, hi), method="bvls")
    return np.concatenate([[1.0 - res.x.sum()], res.x])


def affine_blendweights(cfg: Config, indices: Sequence[int], weights: Sequence[float] | np.ndarray
                        ) -> np.ndarray:
    """``b = (1 - sum_k w_k) e_0 + sum_k w_k e_{i_k}`` (..., n_blend): expression weights on the neutral in
    the affine convention the model is trained with (one-hot statics, sum b = 1). ``weights`` (..., K)."""
    w = np.asarray(weights, np.float64)
    idx = np.asarray(indices, int).reshape(-1)
    if w.shape[-1:] != idx.shape:
        raise ValueError(f"weights must have a last axis of {idx.size} (one per index), got shape {w.shape}")
    if np.any(idx <= 0) or np.any(idx >= cfg.n_blend):
        raise ValueError(f"expression indices must be in [1, {cfg.n_blend}), got {idx.tolist()}")
    b = np.zeros(w.shape[:-1] + (cfg.n_blend,))
    for k, i in enumerate(idx):          # a loop, not fancy indexing, so repeated indices add up
        b[..., i] += w[..., k]
    b[..., 0] += 1.0 - w.sum(-1)
    return b


# -------------------------------------------------------------------------------------------- datasets

class Dataset(NamedTuple):
    """Training samples (thesis Sec. 3.2.1). ``identity_inputs`` (S, V, c): each subject's normalised neutral,
    the only thing the identity encoder ever sees; ``subject`` (N,) its row for each sample; ``b``
    (N, n_blend); ``target`` (N, V, c) normalised displacements; ``albedo_mask`` (N,) (0 for frames
    without albedo); ``normaliser``. :func:`batch` gathers ``x_id`` per sample."""
    identity_inputs: np.ndarray
    subject: np.ndarray
    b: np.ndarray
    target: np.ndarray
    albedo_mask: np.ndarray
    normaliser: Normaliser


def build_dataset(static: Float[Array, "S nb V 3"], static_albedo: Float[Array, "S nb V 3"] | None = None,
                  frames: Float[Array, "M V 3"] | None = None, frame_subjects: Int[Array, "M"] | None = None,
                  *, bounds: tuple[float, float] | None = None) -> Dataset:
    """Assemble SDFM training data from registered, stabilised meshes (mm).

    static (S, nb, V, 3): every subject in every predefined expression, neutral first; its blendweights
    are one-hot ``e_j``. static_albedo (S, nb, V, 3) or None (geometry-only model). frames (M, V, 3):
    optional dynamic frames of subjects ``frame_subjects`` (M,); their blendweights come from
    :func:`fit_blendweights` on the subject's static shapes (``bounds`` passed on) while the captured frame
    stays the target, and their albedo mask is 0. The normaliser uses every static and dynamic shape.
    """
    static = _as_meshes(static, "static")
    if static.ndim != 4:
        raise ValueError(f"static must be (S, nb, V, 3), got shape {static.shape}")
    S, nb, V, _ = static.shape
    if static_albedo is not None:
        static_albedo = _as_meshes(static_albedo, "static_albedo", V)
        if static_albedo.shape != static.shape:
            raise ValueError(f"static_albedo shape {static_albedo.shape} != static shape {static.shape}")
    if frames is None:
        frames, frame_subjects = np.zeros((0, V, 3)), np.zeros((0,), int)
    frames = _as_meshes(frames, "frames", V).reshape(-1, V, 3)
    frame_subjects = np.asarray(frame_subjects, int).reshape(-1)
    if frame_subjects.shape != (frames.shape[0],):
        raise ValueError(f"frame_subjects must have one entry per frame ({frames.shape[0]}), "
                         f"got shape {frame_subjects.shape}")
    if np.any(frame_subjects < 0) or np.any(frame_subjects >= S):
        raise ValueError(f"frame_subjects must be in [0, {S}), got {frame_subjects.min()}..{frame_subjects.max()}")

    norm = build_reference(static[:, 0], None if static_albedo is None else static_albedo[:, 0],
                           shapes=np.concatenate([static.reshape(-1, V, 3), frames]),
                           albedos=None if static_albedo is None else static_albedo.reshape(-1, V, 3))
    has_alb = static_albedo is not None
    identity_inputs = np.asarray(to_displacements(norm, static[:, 0], static_albedo[:, 0] if has_alb else None))
    c = identity_inputs.shape[-1]
    targets = [np.asarray(to_displacements(norm, static.reshape(-1, V, 3),
                                           static_albedo.reshape(-1, V, 3) if has_alb else None))]
    bs = [np.tile(np.eye(nb), (S, 1))]
    subject = [np.repeat(np.arange(S), nb)]
    mask = [np.ones(S * nb)]
    if frames.shape[0]:
        geo = np.asarray(to_displacements(norm, frames))
        # Frames have no albedo: zero target, masked out of the loss (our choice).
        targets.append(np.concatenate([geo, np.zeros(geo.shape[:-1] + (c - 3,))], -1))
        bs.append(np.stack([fit_blendweights(static[s], f, bounds) for s, f in zip(frame_subjects, frames)]))
        subject.append(frame_subjects)
        mask.append(np.zeros(frames.shape[0]))
    return Dataset(identity_inputs.astype(np.float32), np.concatenate(subject).astype(np.int32),
                   np.concatenate(bs).astype(np.float32), np.concatenate(targets).astype(np.float32),
                   np.concatenate(mask).astype(np.float32), norm)


def batch(ds: Dataset, idx) -> dict:
    """The training batch for sample indices ``idx`` (B,): ``x_id`` (B, V, c) gathered from the subjects'
    neutrals, ``b``, ``target``, ``albedo_mask``."""
    idx = np.asarray(idx)
    return {"x_id": ds.identity_inputs[ds.subject[idx]], "b": ds.b[idx], "target": ds.target[idx],
            "albedo_mask": ds.albedo_mask[idx]}


def make_sampler(ds: Dataset, batch_size: int, mix: float = 0.0):
    """``data(step, key) -> batch`` for :func:`facejax.train.train`: ``batch_size`` samples drawn
    uniformly (with replacement) over all static and dynamic samples (our choice).

    ``mix`` in [0, 1): the fraction of each batch replaced by *synthetic identities* (Jiang et al.'s
    augmentation, as we read it): two subjects a != b and alpha ~ U(0, 1), the neutral ``alpha x_a + (1 -
    alpha) x_b`` and, for one static expression j, the target ``alpha T_a,j + (1 - alpha) T_b,j`` with
    b = e_j. Normalisation is affine, so mixing normalised displacements is mixing the meshes. It
    gives the identity encoder more than the S neutrals it would otherwise memorise."""
    n = ds.b.shape[0]
    if batch_size <= 0 or n == 0:
        raise ValueError(f"need batch_size > 0 and a non-empty dataset, got {batch_size} and {n} samples")
    if not 0.0 <= mix < 1.0:
        raise ValueError(f"mix must be in [0, 1), got {mix}")
    S, nb = ds.identity_inputs.shape[0], ds.b.shape[1]
    n_mix = int(mix * batch_size + 1e-9)          # floor: mix = k / B gives exactly k synthetic rows
    if n_mix and S < 2:
        raise ValueError("identity mixing needs at least 2 subjects")

    def data(step, key):
        k_real, k_a, k_b, k_al, k_j = jax.random.split(key, 5)
        out = batch(ds, np.asarray(jax.random.randint(k_real, (batch_size - n_mix,), 0, n)))
        if not n_mix:
            return out
        a = np.asarray(jax.random.randint(k_a, (n_mix,), 0, S))
        b = (a + np.asarray(jax.random.randint(k_b, (n_mix,), 1, S))) % S          # b != a
        al = np.asarray(jax.random.uniform(k_al, (n_mix,)), np.float32)[:, None, None]
        j = np.asarray(jax.random.randint(k_j, (n_mix,), 0, nb))
        syn = {"x_id": al * ds.identity_inputs[a] + (1 - al) * ds.identity_inputs[b],
               "b": np.eye(nb, dtype=np.float32)[j],
               "target": al * ds.target[a * nb + j] + (1 - al) * ds.target[b * nb + j],
               "albedo_mask": np.ones(n_mix, np.float32)}       # statics (rows s * nb + j) carry albedo
        return {k: np.concatenate([out[k], syn[k]]) for k in out}
    return data


# --------------------------------------------------------------------------------------- applications

def identity_code(params: dict, cfg: Config, norm: Normaliser, neutral: Float[Array, "... V 3"],
                  albedo: Float[Array, "... V 3"] | None = None) -> Float[Array, "... n_id"]:
    """mu_id of a neutral mesh (..., V, 3) mm (+ its albedo, required for albedo models)."""
    if cfg.albedo and albedo is None:
        raise ValueError("this model encodes XYZRGB neutrals: pass the neutral's albedo")
    return encode_identity(params, cfg, to_displacements(norm, neutral, albedo if cfg.albedo else None))[0]


def synthesize(params: dict, cfg: Config, norm: Normaliser, z_id: Float[Array, "... n_id"],
               b: Float[Array, "... nb"]) -> tuple[Float[Array, "... V 3"], Float[Array, "... V 3"] | None]:
    """Identity code (..., n_id) in expression b (..., n_blend) -> (vertices mm, albedo or None), using the
    expression mean code. Leading axes broadcast."""
    return from_displacements(norm, decode(params, cfg, z_id, encode_expression(params, cfg, b)[0]))


def sample_identities(key, cfg: Config, n: int, codes: Float[Array, "S n_id"] | None = None
                      ) -> Float[Array, "n n_id"]:
    """n identity codes from the prior N(0, I), or with ``codes`` (the mu_id of the training neutrals,
    (S, n_id)) from a Gaussian fitted to them. The second matters when the KL weight is small: the
    codes then spread far wider than N(0, I), and prior samples all decode to near-average faces."""
    if codes is None:
        return jax.random.normal(key, (n, cfg.n_id))
    codes = np.asarray(codes, np.float64)
    if codes.ndim != 2 or codes.shape[1] != cfg.n_id or codes.shape[0] < 2:
        raise ValueError(f"codes must be (S >= 2, {cfg.n_id}), got shape {codes.shape}")
    # z = mean + A^T w, A = centred codes / sqrt(S - 1), w ~ N(0, I_S): exactly the sample covariance,
    # with no factorisation (it is singular whenever S <= n_id).
    mean = codes.mean(0)
    A = (codes - mean) / np.sqrt(codes.shape[0] - 1)
    w = jax.random.normal(key, (n, codes.shape[0]))
    return jnp.asarray(mean, jnp.float32) + w @ jnp.asarray(A, jnp.float32)


def interpolate(z_a: Float[Array, "n"], z_b: Float[Array, "n"], ts: Float[Array, "T"]) -> Float[Array, "T n"]:
    """Linear interpolation of codes (identity or expression): (1 - t) z_a + t z_b for each t."""
    z_a, z_b, ts = jnp.asarray(z_a), jnp.asarray(z_b), jnp.asarray(ts)
    if z_a.shape != z_b.shape or z_a.ndim != 1:
        raise ValueError(f"codes must be two vectors of equal length, got {z_a.shape} and {z_b.shape}")
    return (1.0 - ts)[:, None] * z_a + ts[:, None] * z_b


def expression_sweep(params: dict, cfg: Config, norm: Normaliser, z_id: Float[Array, "n_id"], expr_index: int,
                     weights=np.linspace(-2.0, 2.0, 21)):
    """One expression weight swept over ``weights`` (W,) at a fixed identity (Fig. 3.5a): vertices
    (W, V, 3) mm and albedo (W, V, 3) or None."""
    b = affine_blendweights(cfg, [expr_index], np.asarray(weights, np.float64)[:, None])
    return synthesize(params, cfg, norm, z_id, b)


def superimpose(params: dict, cfg: Config, norm: Normaliser, z_id: Float[Array, "n_id"], expr_indices: Sequence[int],
                weights: Sequence[float]):
    """Several expressions at once on the neutral (Fig. 3.5b), ``b = (1 - sum w) e_0 + sum_k w_k e_{i_k}``:
    vertices (V, 3) mm and albedo (V, 3) or None."""
    b = affine_blendweights(cfg, expr_indices, np.asarray(weights, np.float64))
    return synthesize(params, cfg, norm, z_id, b)


def interpolate_expressions(params: dict, cfg: Config, norm: Normaliser, z_id: Float[Array, "n_id"],
                            b_a: Float[Array, "nb"], b_b: Float[Array, "nb"], ts=np.linspace(0.0, 1.0, 11),
                            track_vertex: int | None = None):
    """Meshes along the straight blendweight path ``(1 - t) b_a + t b_b`` (Fig. 3.6): vertices (T, V, 3) mm,
    albedo (T, V, 3) or None, and with ``track_vertex`` the trajectory (T, 3) mm of that vertex (the
    decoder bends it even though the weights move on a line)."""
    b_a, b_b = checks.last_axis(b_a, "b_a", cfg.n_blend), checks.last_axis(b_b, "b_b", cfg.n_blend)
    ts = jnp.asarray(ts, jnp.float32).reshape(-1)
    verts, alb = synthesize(params, cfg, norm, z_id, (1.0 - ts)[:, None] * b_a + ts[:, None] * b_b)
    if track_vertex is None:
        return verts, alb, None
    if not 0 <= int(track_vertex) < verts.shape[-2]:
        raise ValueError(f"track_vertex must be in [0, {verts.shape[-2]}), got {track_vertex}")
    return verts, alb, verts[:, int(track_vertex)]


def edit_performance(b_sequence: Float[Array, "T nb"], keyframes: Sequence[int], expr_index: int, delta: float,
                     falloff: int = 15) -> np.ndarray:
    """Performance editing (thesis video: add a smile or a frown at key-frames): add ``delta`` to
    expression ``expr_index``'s weight at each key-frame, fading to 0 over ``falloff`` frames on either
    side with a raised cosine; the neutral weight absorbs the change so every frame stays affine
    (sum b = 1). Overlapping edits take the strongest fade, not the sum, so nearby key-frames do not
    stack. b_sequence (T, nb) -> (T, nb) float64."""
    b = np.array(b_sequence, np.float64)
    if b.ndim != 2 or not np.all(np.isfinite(b)):
        raise ValueError(f"b_sequence must be a finite (T, nb) array, got shape {b.shape}")
    T, nb = b.shape
    if not 0 < int(expr_index) < nb:
        raise ValueError(f"expr_index must be in [1, {nb}) (0 is the neutral), got {expr_index}")
    keys = np.asarray(keyframes, int).reshape(-1)
    if keys.size == 0 or np.any(keys < 0) or np.any(keys >= T):
        raise ValueError(f"keyframes must be frame indices in [0, {T}), got {keys.tolist()}")
    if falloff < 0:
        raise ValueError(f"falloff must be >= 0 frames, got {falloff}")
    dist = np.abs(np.arange(T)[:, None] - keys[None]).min(1).astype(np.float64)
    fade = (dist == 0).astype(np.float64) if falloff == 0 else \
        np.where(dist < falloff, 0.5 + 0.5 * np.cos(np.pi * dist / falloff), 0.0)
    b[:, int(expr_index)] += delta * fade
    b[:, 0] -= delta * fade
    return b


def retarget_blendweights(params: dict, cfg: Config, norm: Normaliser, target_neutral: Float[Array, "V 3"],
                          b_sequence: Float[Array, "T nb"], target_albedo: Float[Array, "V 3"] | None = None):
    """Identity swap (Fig. 3.7): a blendweight performance (T, n_blend) decoded with the target's identity
    code -> vertices (T, V, 3) mm, albedo (T, V, 3) or None."""
    z = identity_code(params, cfg, norm, target_neutral, target_albedo)
    return synthesize(params, cfg, norm, z, b_sequence)


def retarget_frames(params: dict, cfg: Config, norm: Normaliser, source_shapes: Float[Array, "nb V 3"],
                    frames: Float[Array, "T V 3"], target_neutral: Float[Array, "V 3"],
                    target_albedo: Float[Array, "V 3"] | None = None, bounds=None):
    """Retarget a captured performance: fit each source frame (T, V, 3) mm to the source's nb shapes
    (:func:`fit_blendweights`), then decode those weights with the target's identity code."""
    frames = _as_meshes(frames, "frames")
    b = np.stack([fit_blendweights(source_shapes, f, bounds) for f in frames.reshape(-1, *frames.shape[-2:])])
    return retarget_blendweights(params, cfg, norm, target_neutral, b, target_albedo)
