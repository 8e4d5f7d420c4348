"""Transformer block (Vaswani et al. 2017): self-attention, optional cross-attention, GELU MLP.

Pre-norm (default, Xiong et al. 2020):

    x <- x + MHA(LN(x); bias, mask)
    x <- x + MHA(LN(x), context; context_mask)       # only when built with cross_dim
    x <- x + MLP(LN(x))                                # D -> mlp_ratio D -> D, GELU

``post_norm=True`` gives the original / PyTorch-default ordering ``x <- LN(x + f(x))`` with the same
params, which the performance transformer uses (our choice). No dropout: callers that train
with it add it outside (it needs a key).

params: ``{"norm_attn", "attn", ["norm_cross", "cross"], "norm_mlp", "mlp"}``.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jaxtyping import Array, Bool, Float

from facejax.nn import attention, mlp, norm

__all__ = ["init", "apply"]


def init(key, dim: int, *, heads: int, mlp_ratio: float = 4.0, cross_dim: int | None = None,
         qkv_bias: bool = True, w_init="glorot_uniform", dtype=jnp.float32) -> dict:
    """Initialise a block of width ``dim``; ``cross_dim`` (context width) adds a cross-attention layer."""
    hidden = int(round(dim * mlp_ratio))
    if hidden <= 0:
        raise ValueError(f"mlp_ratio * dim must be positive, got mlp_ratio={mlp_ratio}, dim={dim}")
    ka, kc, km = jax.random.split(key, 3)
    params = {"norm_attn": norm.layer_init(dim, dtype=dtype),
              "attn": attention.init(ka, dim, heads=heads, qkv_bias=qkv_bias, w_init=w_init, dtype=dtype)}
    if cross_dim is not None:
        params["norm_cross"] = norm.layer_init(dim, dtype=dtype)
        params["cross"] = attention.init(kc, dim, heads=heads, qkv_bias=qkv_bias, kv_dim=cross_dim,
                                         w_init=w_init, dtype=dtype)
    params["norm_mlp"] = norm.layer_init(dim, dtype=dtype)
    params["mlp"] = mlp.init(km, [dim, hidden, dim], w_init=w_init, dtype=dtype)
    return params


def apply(params: dict, x: Float[Array, "*b n d"], *, heads: int,
          bias: Float[Array, "..."] | None = None, mask: Bool[Array, "..."] | None = None,
          context: Float[Array, "*b m dk"] | None = None, context_mask: Bool[Array, "..."] | None = None,
          post_norm: bool = False, eps: float = 1e-5) -> Float[Array, "*b n d"]:
    """Apply the block to ``x`` (B, N, D) or (N, D); returns the same shape.

    ``bias``/``mask`` go to self-attention and broadcast to (B, heads, N, N) (see
    :func:`facejax.nn.attention.apply`); ``context`` (B, M, Dk) and ``context_mask`` (broadcast to
    (B, heads, N, M)) go to cross-attention, which the block must have been built with.
    ``eps`` is the LayerNorm epsilon.
    """
    has_cross = "cross" in params
    if has_cross != (context is not None):
        raise ValueError("context must be given exactly when the block has cross-attention "
                         f"(block has cross-attention: {has_cross}, context given: {context is not None})")
    if context is None and context_mask is not None:
        raise ValueError("context_mask given without context")

    def residual(name, f, x):
        p = params["norm_" + name]
        if post_norm:
            return norm.layer_apply(p, x + f(x), eps)
        return x + f(norm.layer_apply(p, x, eps))

    x = residual("attn", lambda h: attention.apply(params["attn"], h, heads=heads, bias=bias, mask=mask), x)
    if has_cross:
        x = residual("cross", lambda h: attention.apply(params["cross"], h, heads=heads, context=context,
                                                        mask=context_mask), x)
    return residual("mlp", lambda h: mlp.apply(params["mlp"], h, activation="gelu"), x)
