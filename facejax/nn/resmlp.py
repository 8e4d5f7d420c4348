"""Residual fully connected blocks, and stacks of them.

Two forms, chosen by ``hidden`` at init (the params' keys record which):

* ``hidden=None``, the thesis's residual FC layer: ``x + act(W x + c)`` (SDFM encoders/decoder with leaky
  ReLU, thesis Sec. 3.2.1; performance-transformer encoder and shape decoder and the Shape Transformer's
  Output Offset MLP with GELU, thesis Sec. 4.3.3 and 3.3.1). params ``{"fc": dense}``.
* ``hidden=h``, a two-layer bottleneck: ``x + W2 act(W1 x + c1) + c2``.
  params ``{"fc1": dense, "fc2": dense}``.

``norm=True`` adds a pre-norm: the branch sees ``LayerNorm(x)`` (params ``"norm"``).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jaxtyping import Array, Float

from facejax.nn import activations, dense, norm as _norm

__all__ = ["init", "apply", "stack_init", "stack_apply"]


def init(key, dim: int, *, hidden: int | None = None, norm: bool = False, bias: bool = True,
         w_init="glorot_uniform", dtype=jnp.float32) -> dict:
    """Initialise one residual block of width ``dim`` (see the module docstring for the two forms).

    Glorot weights and zero biases by default, as the thesis's SDFM and performance transformer use.
    """
    if dim <= 0 or (hidden is not None and hidden <= 0):
        raise ValueError(f"residual block sizes must be positive, got dim={dim}, hidden={hidden}")
    k1, k2 = jax.random.split(key)
    if hidden is None:
        params = {"fc": dense.init(k1, dim, dim, bias=bias, w_init=w_init, dtype=dtype)}
    else:
        params = {"fc1": dense.init(k1, dim, hidden, bias=bias, w_init=w_init, dtype=dtype),
                  "fc2": dense.init(k2, hidden, dim, bias=bias, w_init=w_init, dtype=dtype)}
    if norm:
        params["norm"] = _norm.layer_init(dim, dtype=dtype)
    return params


def apply(params: dict, x: Float[Array, "... d"], *, activation="gelu",
          eps: float = 1e-5) -> Float[Array, "... d"]:
    """(..., dim) -> (..., dim). ``activation`` is a name or callable, e.g.
    ``functools.partial(activations.leaky_relu, slope=0.01)`` for the SDFM. ``eps`` is the pre-norm's."""
    dim = (params["fc"] if "fc" in params else params["fc1"])["w"].shape[0]
    if x.shape[-1] != dim:
        raise ValueError(f"residual block expects inputs (..., {dim}), got shape {x.shape}")
    act = activations.get(activation)
    h = _norm.layer_apply(params["norm"], x, eps) if "norm" in params else x
    if "fc" in params:
        return x + act(dense.apply(params["fc"], h))
    return x + dense.apply(params["fc2"], act(dense.apply(params["fc1"], h)))


def stack_init(key, dim: int, depth: int, **kwargs) -> dict:
    """``depth`` residual blocks of width ``dim``: ``{"blocks": [block params, ...]}``; ``kwargs`` go to
    :func:`init` (``hidden``, ``norm``, ...)."""
    if depth <= 0:
        raise ValueError(f"depth must be positive, got {depth}")
    return {"blocks": [init(k, dim, **kwargs) for k in jax.random.split(key, depth)]}


def stack_apply(params: dict, x: Float[Array, "... d"], *, activation="gelu",
                eps: float = 1e-5) -> Float[Array, "... d"]:
    """Apply the blocks in order: (..., dim) -> (..., dim)."""
    for block in params["blocks"]:
        x = apply(block, x, activation=activation, eps=eps)
    return x
