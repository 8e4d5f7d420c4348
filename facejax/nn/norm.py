"""Normalisation layers: layer norm (last axis), instance norm and group norm (channels-last images).

Each normalises ``(x - mean) / sqrt(var + eps)`` (biased variance) over its axes, then applies the
optional per-channel affine ``y * scale + bias``; params are ``{"scale": (C,), "bias": (C,)}``, or ``{}``
without affine. Statistics are computed in at least float32; the output has the input's dtype.
"""

from __future__ import annotations

import jax.numpy as jnp
from jaxtyping import Array, Float

__all__ = ["layer_init", "layer_apply", "instance_init", "instance_apply", "group_init", "group_apply"]


def _affine_params(dim: int, affine: bool, dtype) -> dict:
    if dim <= 0:
        raise ValueError(f"normalised dimension must be positive, got {dim}")
    return {"scale": jnp.ones((dim,), dtype), "bias": jnp.zeros((dim,), dtype)} if affine else {}


def _normalise(params: dict, x, axes, eps: float, shape=None):
    """Normalise ``x`` (viewed as ``shape`` if given) over ``axes``, then the affine on the last axis."""
    if params and params["scale"].shape != (x.shape[-1],):
        raise ValueError(f"norm params are for {params['scale'].shape[0]} channels, input has {x.shape[-1]}")
    xf = x.astype(jnp.promote_types(x.dtype, jnp.float32))
    v = xf if shape is None else xf.reshape(shape)
    mean = jnp.mean(v, axis=axes, keepdims=True)
    var = jnp.mean(jnp.square(v - mean), axis=axes, keepdims=True)  # two-pass: no cancellation
    y = ((v - mean) / jnp.sqrt(var + eps)).reshape(x.shape)
    if params:
        y = y * params["scale"] + params["bias"]
    return y.astype(x.dtype)


def layer_init(dim: int, *, affine: bool = True, dtype=jnp.float32) -> dict:
    """Layer norm params ``{"scale": ones (dim,), "bias": zeros (dim,)}`` (``{}`` if not affine)."""
    return _affine_params(dim, affine, dtype)


def layer_apply(params: dict, x: Float[Array, "... d"], eps: float = 1e-5) -> Float[Array, "... d"]:
    """Normalise each vector over the last axis: (..., D) -> (..., D) (Ba et al. 2016)."""
    if x.ndim < 1:
        raise ValueError(f"layer norm needs at least one axis, got shape {x.shape}")
    return _normalise(params, x, (-1,), eps)


def instance_init(channels: int, *, affine: bool = True, dtype=jnp.float32) -> dict:
    """Instance norm params ``{"scale", "bias"}`` of shape (channels,) (``{}`` if not affine)."""
    return _affine_params(channels, affine, dtype)


def instance_apply(params: dict, x: Float[Array, "b *spatial c"],
                   eps: float = 1e-5) -> Float[Array, "b *spatial c"]:
    """Normalise per sample and channel over the spatial axes: (B, H, W, C) -> same (Ulyanov et al. 2016).

    Any channels-last (B, *spatial, C) with at least one spatial axis works, e.g. tokens (B, N, C).
    """
    if x.ndim < 3:
        raise ValueError(f"instance norm expects (B, *spatial, C) with a spatial axis, got shape {x.shape}")
    return _normalise(params, x, tuple(range(1, x.ndim - 1)), eps)


def group_init(channels: int, *, affine: bool = True, dtype=jnp.float32) -> dict:
    """Group norm params ``{"scale", "bias"}`` of shape (channels,) (``{}`` if not affine)."""
    return _affine_params(channels, affine, dtype)


def group_apply(params: dict, x: Float[Array, "b *spatial c"], groups: int,
                eps: float = 1e-5) -> Float[Array, "b *spatial c"]:
    """Normalise per sample over the spatial axes and each of ``groups`` blocks of C/groups consecutive
    channels: (B, H, W, C) -> same (Wu & He 2018). ``groups=1`` is layer norm over (H, W, C);
    ``groups=C`` is instance norm."""
    if x.ndim < 3:
        raise ValueError(f"group norm expects (B, *spatial, C) with a spatial axis, got shape {x.shape}")
    c = x.shape[-1]
    if groups <= 0 or c % groups:
        raise ValueError(f"groups={groups} must be positive and divide the {c} channels")
    shape = (*x.shape[:-1], groups, c // groups)
    return _normalise(params, x, tuple(range(1, x.ndim - 1)) + (x.ndim,), eps, shape)
