"""Fixed-topology MLP autoencoder: a baseline shape model for the Shape Transformer comparison (beside
those of thesis Table 3.3).

Unlike the Shape Transformer it is bound to one mesh topology: a shape is the flat vector of its ``V``
per-vertex offsets (shape minus canonical, 3V numbers), the encoder is an MLP ``3V -> hidden... -> D``
and the decoder its mirror ``D -> ...reversed(hidden) -> 3V``. GELU between layers (our choice) (the activation
our Shape Transformer uses in every point MLP); the code and the output layers are linear.

Data convention. Offsets are in *normalised units*: the caller divides millimetre offsets by the scalar
offset RMS ``sigma_o`` (our normalisation) and multiplies decoded offsets back before measuring errors.
Vertex order must match the training topology.

Params::

    encoder/layers/k/{w, b}    k = 0 .. len(hidden)      (3V -> hidden[0] -> ... -> D)
    decoder/layers/k/{w, b}    k = 0 .. len(hidden)      (D -> hidden[-1] -> ... -> 3V)

Every function taking ``cfg`` is jittable with ``cfg`` static and accepts arbitrary leading batch axes.
Training: ``facejax.train.train(make_loss_fn(cfg), init(key, cfg), data, TrainConfig(...))`` with batches
``{"offsets": (B, V, 3)}``.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from facejax import checks
from facejax.nn import activations, mlp

__all__ = ["Config", "init", "encode", "decode", "apply", "loss", "make_loss_fn", "n_params"]


@dataclass(frozen=True)
class Config:
    """n_verts: vertices V of the (fixed) topology; code: code size D (64, as the Shape Transformer on
    COMA/SDFM, thesis Sec. 3.3.2); hidden: encoder widths from the input side, mirrored by the decoder
    ((512, 256) (our choice); ``()`` makes both maps single linear layers); activation: name for
    :func:`facejax.nn.activations.get` ("gelu" (our choice); "identity" gives a linear autoencoder)."""
    n_verts: int
    code: int = 64
    hidden: tuple[int, ...] = (512, 256)
    activation: str = "gelu"

    def __post_init__(self):
        if int(self.n_verts) <= 0:
            raise ValueError(f"n_verts must be positive, got {self.n_verts}")
        if int(self.code) <= 0:
            raise ValueError(f"code must be positive, got {self.code}")
        # tuple() so a list from a JSON config still gives a hashable (jit-static) Config.
        object.__setattr__(self, "hidden", tuple(int(h) for h in self.hidden))
        if any(h <= 0 for h in self.hidden):
            raise ValueError(f"hidden widths must be positive, got {self.hidden}")
        activations.get(self.activation)  # raises ValueError on an unknown name

    @property
    def dim(self) -> int:
        """Flat shape size 3V."""
        return 3 * int(self.n_verts)


def init(key, cfg: Config) -> dict:
    """Glorot-uniform weights and zero biases (facejax defaults) for both MLPs."""
    k_enc, k_dec = jax.random.split(key)
    sizes = [cfg.dim, *cfg.hidden, cfg.code]
    return {"encoder": mlp.init(k_enc, sizes), "decoder": mlp.init(k_dec, sizes[::-1])}


def n_params(params: dict) -> int:
    """Number of scalar parameters."""
    return sum(int(np.size(p)) for p in jax.tree.leaves(params))


def _check(x, shape_tail: tuple[int, ...], what: str, expected: str) -> Array:
    x = jnp.asarray(x)
    if x.ndim < len(shape_tail) + 1 or tuple(x.shape[-len(shape_tail):]) != shape_tail:
        raise ValueError(f"{what} must be {expected}, got shape {x.shape}")
    if x.size == 0:
        raise ValueError(f"{what} is empty (shape {x.shape})")
    return checks.finite(x, what)          # concrete values only: skipped inside a jit trace


def encode(params: dict, cfg: Config, offsets: Float[Array, "*b V 3"]) -> Float[Array, "*b D"]:
    """Codes (..., D) of normalised offsets (..., V, 3)."""
    x = _check(offsets, (cfg.n_verts, 3), "offsets", f"(B, {cfg.n_verts}, 3) normalised offsets")
    flat = x.reshape(*x.shape[:-2], cfg.dim)
    return mlp.apply(params["encoder"], flat, activation=cfg.activation)


def decode(params: dict, cfg: Config, z: Float[Array, "*b D"]) -> Float[Array, "*b V 3"]:
    """Normalised offsets (..., V, 3) decoded from codes (..., D)."""
    z = _check(z, (cfg.code,), "z", f"(B, {cfg.code}) codes")
    flat = mlp.apply(params["decoder"], z, activation=cfg.activation)
    return flat.reshape(*flat.shape[:-1], cfg.n_verts, 3)


def apply(params: dict, cfg: Config, offsets: Float[Array, "*b V 3"]) -> Float[Array, "*b V 3"]:
    """Auto-encoded offsets: ``decode(encode(offsets))``, (..., V, 3) normalised units."""
    return decode(params, cfg, encode(params, cfg, offsets))


def loss(params: dict, cfg: Config, batch: dict, key=None) -> tuple[Array, dict]:
    """L2 reconstruction loss (the thesis's, as a mean): mean squared error over vertices, coordinates and batch of
    ``batch["offsets"]`` (B, V, 3) in normalised units. ``key`` is unused (no stochastic layers); it is
    accepted for the :func:`facejax.train.train` signature. Returns (loss, {"mse": loss})."""
    del key
    target = batch["offsets"]
    mse = jnp.mean((apply(params, cfg, target) - jnp.asarray(target)) ** 2)
    return mse, {"mse": mse}


def make_loss_fn(cfg: Config):
    """``loss_fn(params, batch, key) -> (loss, aux)`` for :func:`facejax.train.train`."""
    return functools.partial(_loss_for_train, cfg=cfg)


def _loss_for_train(params, batch, key, *, cfg):
    return loss(params, cfg, batch, key)
