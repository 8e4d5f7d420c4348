"""Element-wise activations, and :func:`get` to look one up by name (for string-valued configs)."""

from __future__ import annotations

import math

import jax
import jax.scipy.special
import jax.numpy as jnp
from jaxtyping import Array, Float

__all__ = ["relu", "leaky_relu", "gelu", "gelu_tanh", "sine", "identity", "get"]


def relu(x: Float[Array, "..."]) -> Float[Array, "..."]:
    """max(x, 0)."""
    return jax.nn.relu(x)


def leaky_relu(x: Float[Array, "..."], slope: float = 0.2) -> Float[Array, "..."]:
    """x for x >= 0, slope x otherwise (0.2 is StyleGAN's slope; the SDFM uses 0.01)."""
    return jnp.where(x >= 0, x, slope * x)


def gelu(x: Float[Array, "..."], approximate: bool = False) -> Float[Array, "..."]:
    """x Phi(x) with Phi the standard normal CDF (exact erf form by default, Hendrycks & Gimpel 2016);
    ``approximate=True`` uses 0.5 x (1 + tanh(sqrt(2/pi) (x + 0.044715 x^3)))."""
    if approximate:
        return 0.5 * x * (1.0 + jnp.tanh(math.sqrt(2.0 / math.pi) * (x + 0.044715 * x ** 3)))
    return 0.5 * x * (1.0 + jax.scipy.special.erf(x / math.sqrt(2.0)))


def gelu_tanh(x: Float[Array, "..."]) -> Float[Array, "..."]:
    """The tanh approximation of :func:`gelu`."""
    return gelu(x, approximate=True)


def sine(x: Float[Array, "..."], omega0: float = 30.0) -> Float[Array, "..."]:
    """sin(omega0 x), the SIREN activation (Sitzmann et al. 2020)."""
    return jnp.sin(omega0 * x)


def identity(x: Float[Array, "..."]) -> Float[Array, "..."]:
    """x unchanged (a linear layer's "activation")."""
    return x


_BY_NAME = {
    "relu": relu,
    "leaky_relu": leaky_relu,
    "lrelu": leaky_relu,
    "gelu": gelu,
    "gelu_tanh": gelu_tanh,
    "sine": sine,
    "sin": sine,
    "identity": identity,
    "linear": identity,
    "tanh": jnp.tanh,
    "sigmoid": jax.nn.sigmoid,
}


def get(name_or_fn):
    """The activation called ``name`` (see ``_BY_NAME``); a callable passes through, ``None`` is identity."""
    if name_or_fn is None:
        return identity
    if callable(name_or_fn):
        return name_or_fn
    try:
        return _BY_NAME[name_or_fn]
    except (KeyError, TypeError):
        raise ValueError(f"unknown activation {name_or_fn!r}; expected a callable or one of "
                         f"{sorted(_BY_NAME)}") from None
