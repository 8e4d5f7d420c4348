"""Multi-layer perceptron: a stack of :mod:`facejax.nn.dense` layers with an activation between them.

params: ``{"layers": [dense params, ...]}``, one entry per consecutive pair in ``sizes``.
"""

from __future__ import annotations

from typing import Sequence

import jax
import jax.numpy as jnp
from jaxtyping import Array, Float

from facejax.nn import activations, dense

__all__ = ["init", "apply"]


def init(key, sizes: Sequence[int], *, bias: bool = True, w_init="glorot_uniform", equalized: bool = False,
         lr_mul: float = 1.0, dtype=jnp.float32) -> dict:
    """Initialise layers ``sizes[0] -> sizes[1] -> ... -> sizes[-1]`` (``len(sizes) - 1`` dense layers).

    ``equalized``/``lr_mul`` are passed to every layer (StyleGAN's mapping network); give the same to
    :func:`apply`.
    """
    sizes = list(sizes)
    if len(sizes) < 2:
        raise ValueError(f"an MLP needs at least an input and an output size, got sizes={sizes}")
    keys = jax.random.split(key, len(sizes) - 1)
    return {"layers": [dense.init(k, a, b, bias=bias, w_init=w_init, equalized=equalized, lr_mul=lr_mul,
                                  dtype=dtype) for k, a, b in zip(keys, sizes[:-1], sizes[1:])]}


def apply(params: dict, x: Float[Array, "... d_in"], *, activation="relu", final_activation=None,
          equalized: bool = False, lr_mul: float = 1.0) -> Float[Array, "... d_out"]:
    """(..., sizes[0]) -> (..., sizes[-1]): ``activation`` after every layer but the last, which gets
    ``final_activation`` (``None``: linear). Activations are names (:func:`activations.get`) or callables."""
    layers = params["layers"]
    w0 = layers[0]["w"]
    if x.shape[-1] != w0.shape[0]:
        raise ValueError(f"MLP expects inputs (..., {w0.shape[0]}), got shape {x.shape}")
    act, final = activations.get(activation), activations.get(final_activation)
    for i, layer in enumerate(layers):
        x = dense.apply(layer, x, equalized=equalized, lr_mul=lr_mul)
        x = final(x) if i == len(layers) - 1 else act(x)
    return x
