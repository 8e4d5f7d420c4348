"""SIREN: dense layers with sine activations (Sitzmann et al. 2020), as in the performance transformer's
time encoder (thesis Sec. 4.3.3, Fig. A.5).

Layer params ``{"w": (d_in, d_out), "b": (d_out,)}``; network params ``{"layers": [layer, ...]}``.
Initialisation follows the official code: weights from :func:`initializers.siren_uniform`
(first layer U(-1/d_in, 1/d_in), others U(-sqrt(6/d_in)/omega0, sqrt(6/d_in)/omega0)) and biases
U(-1/sqrt(d_in), 1/sqrt(d_in)) (PyTorch's default Linear bias, which that code keeps).
"""

from __future__ import annotations

import math
from typing import Sequence

import jax
import jax.numpy as jnp
from jaxtyping import Array, Float

from facejax.nn import dense, initializers

__all__ = ["init", "apply", "net_init", "net_apply"]


def init(key, d_in: int, d_out: int, *, first: bool = False, omega0: float = 30.0, dtype=jnp.float32) -> dict:
    """One SIREN layer (also used for the network's final linear layer, which the official code inits
    with the hidden-layer bound)."""
    if d_in <= 0 or d_out <= 0:
        raise ValueError(f"SIREN sizes must be positive, got d_in={d_in}, d_out={d_out}")
    kw, kb = jax.random.split(key)
    bound = 1.0 / math.sqrt(d_in)
    w = initializers.siren_uniform(kw, (d_in, d_out), d_in, d_out, dtype, omega0=omega0, first=first)
    return {"w": w, "b": jax.random.uniform(kb, (d_out,), dtype, -bound, bound)}


def apply(params: dict, x: Float[Array, "... d_in"], omega0: float = 30.0) -> Float[Array, "... d_out"]:
    """sin(omega0 (x W + b)): (..., d_in) -> (..., d_out)."""
    if x.shape[-1] != params["w"].shape[0]:
        raise ValueError(f"SIREN layer expects inputs (..., {params['w'].shape[0]}), got shape {x.shape}")
    return jnp.sin(omega0 * dense.apply(params, x))


def net_init(key, sizes: Sequence[int], omega0: float = 30.0, final_linear: bool = True,
             dtype=jnp.float32) -> dict:
    """A SIREN network ``sizes[0] -> ... -> sizes[-1]``; the first layer uses the first-layer init.

    ``final_linear`` does not change the init (a final linear layer gets the hidden-layer bound, as in
    the official code); it is taken so a config can pass the same arguments to :func:`net_apply`.
    """
    sizes = list(sizes)
    if len(sizes) < 2:
        raise ValueError(f"a SIREN network needs at least an input and an output size, got sizes={sizes}")
    keys = jax.random.split(key, len(sizes) - 1)
    return {"layers": [init(k, a, b, first=(i == 0), omega0=omega0, dtype=dtype)
                       for i, (k, a, b) in enumerate(zip(keys, sizes[:-1], sizes[1:]))]}


def net_apply(params: dict, x: Float[Array, "... d_in"], omega0: float = 30.0,
              final_linear: bool = True) -> Float[Array, "... d_out"]:
    """(..., sizes[0]) -> (..., sizes[-1]); with ``final_linear`` the last layer is ``x W + b`` (no sine).
    Pass the ``omega0`` and ``final_linear`` given to :func:`net_init`."""
    layers = params["layers"]
    for i, layer in enumerate(layers):
        if final_linear and i == len(layers) - 1:
            if x.shape[-1] != layer["w"].shape[0]:
                raise ValueError(f"SIREN layer expects inputs (..., {layer['w'].shape[0]}), "
                                 f"got shape {x.shape}")
            x = dense.apply(layer, x)
        else:
            x = apply(layer, x, omega0)
    return x
