"""XCiT block (El-Nouby et al. 2021) for unordered point tokens (spec 04 §2.4).

Pre-norm residual block on tokens X (B, N, D):

    X <- X + gamma_attn      * XCA(LN(X))
    X <- X + gamma_tokenwise * GELU(LN(X) W + c)       # 1x1 token-wise layer in place of LPI
    X <- X + gamma_mlp       * MLP(LN(X))              # D -> mlp_ratio D -> D, GELU

XCiT's local patch interaction is a 3x3 depthwise conv over the image grid; Shape Transformer tokens
are unordered points, so it becomes a per-token (1x1) linear layer, which keeps the block
permutation-equivariant. LayerScale vectors start at ``layer_scale_init`` (1.0, XCiT-nano's value).

params: ``{"norm_attn", "attn" (xca), "gamma_attn", "norm_tokenwise", "tokenwise" (dense D x D),
"gamma_tokenwise", "norm_mlp", "mlp" (mlp), "gamma_mlp"}``.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jaxtyping import Array, Bool, Float

from facejax.nn import activations, dense, mlp, norm, xca

__all__ = ["init", "apply"]


def init(key, dim: int, *, heads: int, mlp_ratio: float = 4.0, layer_scale_init: float = 1.0,
         qkv_bias: bool = True, w_init="glorot_uniform", dtype=jnp.float32) -> dict:
    """Initialise an XCiT block of width ``dim`` (``heads`` must divide it); MLP hidden = mlp_ratio dim."""
    hidden = int(round(dim * mlp_ratio))
    if hidden <= 0:
        raise ValueError(f"mlp_ratio * dim must be positive, got mlp_ratio={mlp_ratio}, dim={dim}")
    ka, kt, km = jax.random.split(key, 3)
    gamma = lambda: jnp.full((dim,), layer_scale_init, dtype)
    return {
        "norm_attn": norm.layer_init(dim, dtype=dtype),
        "attn": xca.init(ka, dim, heads=heads, qkv_bias=qkv_bias, w_init=w_init, dtype=dtype),
        "gamma_attn": gamma(),
        "norm_tokenwise": norm.layer_init(dim, dtype=dtype),
        "tokenwise": dense.init(kt, dim, dim, w_init=w_init, dtype=dtype),
        "gamma_tokenwise": gamma(),
        "norm_mlp": norm.layer_init(dim, dtype=dtype),
        "mlp": mlp.init(km, [dim, hidden, dim], w_init=w_init, dtype=dtype),
        "gamma_mlp": gamma(),
    }


def apply(params: dict, x: Float[Array, "*b n d"], *, heads: int, mask: Bool[Array, "*b n"] | None = None,
          eps: float = 1e-6) -> Float[Array, "*b n d"]:
    """Apply the block to tokens ``x`` (B, N, D) or (N, D); returns the same shape.

    ``mask`` (B, N), True = valid, is passed to XCA; the other sub-layers act per token, so outputs
    at valid tokens do not depend on masked tokens. ``eps`` is the LayerNorm epsilon (1e-6, XCiT).
    """
    d = params["gamma_attn"].shape[0]
    if x.ndim not in (2, 3) or x.shape[-1] != d:
        raise ValueError(f"x must be (B, N, {d}) or (N, {d}), got shape {x.shape}")
    h = norm.layer_apply(params["norm_attn"], x, eps)
    x = x + params["gamma_attn"] * xca.apply(params["attn"], h, heads=heads, mask=mask)
    h = norm.layer_apply(params["norm_tokenwise"], x, eps)
    x = x + params["gamma_tokenwise"] * activations.gelu(dense.apply(params["tokenwise"], h))
    h = norm.layer_apply(params["norm_mlp"], x, eps)
    return x + params["gamma_mlp"] * mlp.apply(params["mlp"], h, activation="gelu")
