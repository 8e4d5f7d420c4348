"""Feature-wise modulation by a condition: FiLM, and StyleGAN2 weight (de)modulation for dense layers.

Used by the Shape Transformer's style-modulated XCiT decoder (thesis Sec. 3.3.1, Fig. 3.13) and the performance
transformer's decoder (thesis Sec. 4.3.3).
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
from jaxtyping import Array, Float

from facejax.nn import dense

__all__ = ["film_init", "film_apply", "modulated_dense_init", "modulated_weights", "modulated_dense_apply"]


# --- FiLM (Perez et al. 2018) -----------------------------------------------------------------------------

def film_init(key, cond_dim: int, feat_dim: int, *, shift: bool = True, w_init="glorot_uniform",
              dtype=jnp.float32) -> dict:
    """Dense maps from a condition to a scale and a shift:
    ``{"scale": {"w": (cond_dim, feat_dim), "b": (feat_dim,)}, "shift": {...}}`` (no ``"shift"`` without
    ``shift``). Biases start at zero, so a zero condition is the identity at init."""
    ks, kt = jax.random.split(key)
    params = {"scale": dense.init(ks, cond_dim, feat_dim, w_init=w_init, dtype=dtype)}
    if shift:
        params["shift"] = dense.init(kt, cond_dim, feat_dim, w_init=w_init, dtype=dtype)
    return params


def film_apply(params: dict, x: Float[Array, "*shape f"],
               cond: Float[Array, "*lead c"]) -> Float[Array, "*shape f"]:
    """``x (1 + scale(cond)) + shift(cond)``; without a shift, ``x (1 + scale(cond))`` (the multiplicative
    ``x * s`` of the thesis's decoders, with ``s = 1 + scale``).

    ``cond`` has shape (*lead, cond_dim) where ``lead`` is a prefix of ``x.shape[:-1]``; scale and shift
    are broadcast over the remaining (token or spatial) axes, e.g. x (B, N, F) with cond (B, D) or
    (B, N, D) (one code per token), or x (B, H, W, F) with cond (B, D).
    """
    w = params["scale"]["w"]
    lead = cond.shape[:-1]
    if cond.shape[-1] != w.shape[0] or x.shape[-1] != w.shape[1] or x.shape[:len(lead)] != lead \
            or len(lead) >= x.ndim:
        raise ValueError(f"FiLM for {w.shape[0]} -> {w.shape[1]} expects cond (*lead, {w.shape[0]}) and "
                         f"x (*lead, ..., {w.shape[1]}); got x {x.shape}, cond {cond.shape}")
    expand = lead + (1,) * (x.ndim - 1 - len(lead)) + (x.shape[-1],)
    y = x * (1.0 + dense.apply(params["scale"], cond).reshape(expand))
    if "shift" in params:
        y = y + dense.apply(params["shift"], cond).reshape(expand)
    return y


# --- StyleGAN2 modulation / demodulation (Karras et al. 2020, Sec. 2.2) ------------------------------------

def modulated_dense_init(key, d_in: int, d_out: int, style_dim: int, *, bias: bool = True,
                         dtype=jnp.float32) -> dict:
    """``{"w": (d_in, d_out), "b": (d_out,), "affine": {"w": (style_dim, d_in), "b": (d_in,)}}``.

    As in StyleGAN2: ``w`` ~ N(0, 1) with the equalized-lr gain 1/sqrt(d_in) at run time, and the
    style affine is an equalized dense whose bias starts at 1 so the styles start near 1.
    """
    if min(d_in, d_out, style_dim) <= 0:
        raise ValueError(f"sizes must be positive, got d_in={d_in}, d_out={d_out}, style_dim={style_dim}")
    kw, ka = jax.random.split(key)
    affine = dense.init(ka, style_dim, d_in, equalized=True, dtype=dtype)
    affine["b"] = jnp.ones((d_in,), dtype)
    params = {"w": jax.random.normal(kw, (d_in, d_out), dtype), "affine": affine}
    if bias:
        params["b"] = jnp.zeros((d_out,), dtype)
    return params


def _styles(params, style):
    style_dim = params["affine"]["w"].shape[0]
    if style.ndim != 2 or style.shape[1] != style_dim:
        raise ValueError(f"style must be (B, {style_dim}), got shape {style.shape}")
    return dense.apply(params["affine"], style, equalized=True)


def modulated_weights(params: dict, style: Float[Array, "b s"], demodulate: bool = True,
                      eps: float = 1e-8) -> Float[Array, "b d_in d_out"]:
    """Per-sample weights ``w'_io = g w_io s_i`` (g = 1/sqrt(d_in)), demodulated to
    ``w'_io / sqrt(sum_i w'_io^2 + eps)`` so each output channel has unit norm. (B, d_in, d_out)."""
    s = _styles(params, style)
    w = params["w"] * (1.0 / math.sqrt(params["w"].shape[0]))
    wm = w[None] * s[:, :, None]
    if demodulate:
        wm = wm * jax.lax.rsqrt(jnp.sum(jnp.square(wm), axis=1, keepdims=True) + eps)
    return wm


def modulated_dense_apply(params: dict, x: Float[Array, "b *n d_in"], style: Float[Array, "b s"],
                          demodulate: bool = True, eps: float = 1e-8) -> Float[Array, "b *n d_out"]:
    """``y[b] = x[b] @ modulated_weights(style)[b] + bias`` for x (B, N, d_in) (any token axes between
    B and d_in) and style (B, style_dim): (B, N, d_out)."""
    w = params["w"]
    if x.ndim < 2 or x.shape[-1] != w.shape[0] or x.shape[0] != style.shape[0]:
        raise ValueError(f"expected x (B, ..., {w.shape[0]}) with the style's batch {style.shape[0]}, "
                         f"got x {x.shape}")
    s = _styles(params, style)
    w = w * (1.0 / math.sqrt(w.shape[0]))
    # Scale the activations instead of materialising (B, d_in, d_out) weights: same result, less memory.
    expand = (slice(None),) + (None,) * (x.ndim - 2)
    y = (x * s[expand]) @ w
    if demodulate:
        y = y * jax.lax.rsqrt(jnp.square(s) @ jnp.square(w) + eps)[expand]
    if "b" in params:
        y = y + params["b"]
    return y
