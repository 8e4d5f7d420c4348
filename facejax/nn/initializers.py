"""Weight initialisers: Glorot (the thesis's default), He, and SIREN (Sitzmann et al. 2020).

Each takes ``(key, shape, fan_in, fan_out, dtype)`` so conv kernels and dense matrices share them.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

__all__ = ["glorot_uniform", "glorot_normal", "he_normal", "he_uniform", "trunc_normal", "siren_uniform", "zeros",
           "get"]


def glorot_uniform(key, shape, fan_in, fan_out, dtype=jnp.float32):
    """U(-a, a) with a = sqrt(6 / (fan_in + fan_out)) (Glorot & Bengio 2010)."""
    a = jnp.sqrt(6.0 / (fan_in + fan_out))
    return jax.random.uniform(key, shape, dtype, -a, a)


def glorot_normal(key, shape, fan_in, fan_out, dtype=jnp.float32):
    """N(0, 2 / (fan_in + fan_out))."""
    return jax.random.normal(key, shape, dtype) * jnp.sqrt(2.0 / (fan_in + fan_out))


def he_normal(key, shape, fan_in, fan_out, dtype=jnp.float32):
    """N(0, 2 / fan_in) (He et al. 2015), for ReLU networks."""
    return jax.random.normal(key, shape, dtype) * jnp.sqrt(2.0 / fan_in)


def he_uniform(key, shape, fan_in, fan_out, dtype=jnp.float32):
    """U(-a, a) with a = sqrt(6 / fan_in)."""
    a = jnp.sqrt(6.0 / fan_in)
    return jax.random.uniform(key, shape, dtype, -a, a)


def trunc_normal(key, shape, fan_in, fan_out, dtype=jnp.float32, *, std=0.02):
    """N(0, std^2) truncated to [-2 std, 2 std]; std 0.02 is the ViT/XCiT init of linear layers (timm truncates at
    +-2 absolute, which at this std is no truncation; +-2 std only trims outliers)."""
    return std * jax.random.truncated_normal(key, -2.0, 2.0, shape, dtype)


def siren_uniform(key, shape, fan_in, fan_out, dtype=jnp.float32, *, omega0=30.0, first=False):
    """SIREN initialisation: U(-1/fan_in, 1/fan_in) for the first layer,
    U(-sqrt(6/fan_in)/omega0, +sqrt(6/fan_in)/omega0) for the others (Sitzmann et al. 2020, Sec. 3.2)."""
    a = (1.0 / fan_in) if first else jnp.sqrt(6.0 / fan_in) / omega0
    return jax.random.uniform(key, shape, dtype, -a, a)


def zeros(key, shape, fan_in, fan_out, dtype=jnp.float32):
    return jnp.zeros(shape, dtype)


_BY_NAME = {
    "glorot_uniform": glorot_uniform,
    "glorot": glorot_uniform,
    "glorot_normal": glorot_normal,
    "he_normal": he_normal,
    "he": he_normal,
    "he_uniform": he_uniform,
    "trunc_normal": trunc_normal,
    "zeros": zeros,
}


def get(name_or_fn):
    """Look an initialiser up by name, or pass a callable through."""
    if callable(name_or_fn):
        return name_or_fn
    try:
        return _BY_NAME[name_or_fn]
    except KeyError:
        raise ValueError(f"unknown initialiser {name_or_fn!r}; expected one of {sorted(_BY_NAME)}") from None
