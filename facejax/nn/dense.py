"""Dense (fully connected) layer, optionally with the equalized learning rate of StyleGAN.

params: ``{"w": (d_in, d_out), "b": (d_out,)}`` (``"b"`` absent when ``bias=False``).
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
from jaxtyping import Array, Float

from facejax.nn import initializers

__all__ = ["init", "apply"]


def init(key, d_in: int, d_out: int, *, bias: bool = True, w_init="glorot_uniform",
         equalized: bool = False, lr_mul: float = 1.0, dtype=jnp.float32) -> dict:
    """Initialise a dense layer.

    With ``equalized=True`` weights are drawn from N(0, 1/lr_mul^2) and scaled at run time by
    ``lr_mul / sqrt(d_in)`` (Karras et al. 2018), so ``apply`` must get the same flags.
    """
    if d_in <= 0 or d_out <= 0:
        raise ValueError(f"dense sizes must be positive, got d_in={d_in}, d_out={d_out}")
    if equalized:
        w = jax.random.normal(key, (d_in, d_out), dtype) / lr_mul
    else:
        w = initializers.get(w_init)(key, (d_in, d_out), d_in, d_out, dtype)
    params = {"w": w}
    if bias:
        params["b"] = jnp.zeros((d_out,), dtype)
    return params


def apply(params: dict, x: Float[Array, "... d_in"], *, equalized: bool = False,
          lr_mul: float = 1.0) -> Float[Array, "... d_out"]:
    """y = x @ (s W) + lr_mul b, with s = lr_mul/sqrt(d_in) when equalized else s = 1, lr_mul = 1."""
    w = params["w"]
    if equalized:
        w = w * (lr_mul / math.sqrt(w.shape[0]))
    y = x @ w
    if "b" in params:
        y = y + (params["b"] * lr_mul if equalized else params["b"])
    return y
