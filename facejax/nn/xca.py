"""Cross-covariance attention, XCA (El-Nouby et al. 2021, "XCiT", Sec. 3.1; thesis Sec. 3.3.1).

Attention runs between the d_h channels of each head instead of between tokens:

    Q̂, K̂ = Q, K with each channel L2-normalised over the N tokens
    A_h   = softmax_b(τ_h · (Q̂_hᵀ K̂_h)[a, b])        (d_h x d_h)
    Y_h   = V_h A_hᵀ                                   (N x d_h)

so time is O(N · D · d_h) and the attention matrix O(heads · d_h²): linear in N. Tokens interact only
through the sums over tokens in Q̂ᵀK̂ and in the norms, so the layer is permutation-equivariant.

params: ``{"qkv": dense(dim, 3 dim), "temperature": (heads,) ones, "out": dense(dim, dim)}``.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jaxtyping import Array, Bool, Float

from facejax.nn import dense

__all__ = ["init", "apply", "statistics", "attention_from_statistics", "apply_attention"]

_EPS = 1e-12  # norm floor of F.normalize, as in the official XCiT code


def init(key, dim: int, *, heads: int, qkv_bias: bool = True, w_init="glorot_uniform",
         dtype=jnp.float32) -> dict:
    """Initialise XCA of width ``dim`` with ``heads`` heads; temperatures start at 1 (XCiT)."""
    if heads <= 0 or dim % heads:
        raise ValueError(f"dim must be a positive multiple of heads, got dim={dim}, heads={heads}")
    k_qkv, k_out = jax.random.split(key)
    return {
        "qkv": dense.init(k_qkv, dim, 3 * dim, bias=qkv_bias, w_init=w_init, dtype=dtype),
        "temperature": jnp.ones((heads,), dtype),
        "out": dense.init(k_out, dim, dim, w_init=w_init, dtype=dtype),
    }


def apply(params: dict, x: Float[Array, "*b n d"], *, heads: int,
          mask: Bool[Array, "*b n"] | None = None) -> Float[Array, "*b n d"]:
    """XCA of tokens ``x`` (B, N, D) or unbatched (N, D); returns the same shape.

    ``mask`` (B, N) (or (N,) unbatched), True = valid token: q, k, v of masked tokens are zeroed
    before the normalisation, so they enter neither the norms nor the covariance, and outputs at
    valid tokens do not depend on masked tokens. Outputs at masked tokens are the output bias only.
    """
    d = params["out"]["w"].shape[0]
    if x.ndim not in (2, 3) or x.shape[-1] != d:
        raise ValueError(f"x must be (B, N, {d}) or (N, {d}), got shape {x.shape}")
    if params["temperature"].shape != (heads,) or d % heads:
        raise ValueError(f"heads={heads} does not match params (temperature shape "
                         f"{params['temperature'].shape}, dim {d})")
    if mask is not None and (mask.shape != x.shape[:-1] or mask.dtype != jnp.bool_):
        raise ValueError(f"mask must be boolean of shape {x.shape[:-1]}, got {mask.dtype} {mask.shape}")
    unbatched = x.ndim == 2
    if unbatched:
        x = x[None]
        mask = None if mask is None else mask[None]
    q, k, v = _qkv(params, x, heads, mask)
    y = _mix(params, attention_from_statistics(params, _statistics(q, k)), v)
    return y[0] if unbatched else y


# --- the same computation in pieces, for accumulating over chunks of tokens (thesis Sec. 3.3.1) --------
# XCA's only reductions over tokens are sum_n q_a k_b, sum_n q_a^2 and sum_n k_b^2, so a long token set can
# be processed chunk by chunk: accumulate ``statistics`` over chunks, form the attention once, then
# ``apply_attention`` chunk by chunk. The result equals ``apply`` on all tokens at once.

def statistics(params: dict, x: Float[Array, "b n d"], *, heads: int,
               mask: Bool[Array, "b n"] | None = None) -> dict:
    """Sums over the tokens of ``x`` (B, N, D) that XCA needs: ``{"qk": (B, h, d_h, d_h), "qq": (B, h, d_h),
    "kk": (B, h, d_h)}``. Statistics of disjoint token sets add."""
    q, k, _ = _qkv(params, x, heads, mask)
    return _statistics(q, k)


def attention_from_statistics(params: dict, stats: dict) -> Float[Array, "b h dh dh"]:
    """The (B, h, d_h, d_h) channel attention from accumulated :func:`statistics`."""
    rq = jax.lax.rsqrt(jnp.maximum(stats["qq"], _EPS * _EPS))
    rk = jax.lax.rsqrt(jnp.maximum(stats["kk"], _EPS * _EPS))
    logits = stats["qk"] * rq[..., :, None] * rk[..., None, :] * params["temperature"][None, :, None, None]
    return jax.nn.softmax(logits, axis=-1)


def apply_attention(params: dict, x: Float[Array, "b n d"], attn: Float[Array, "b h dh dh"], *,
                    heads: int, mask: Bool[Array, "b n"] | None = None) -> Float[Array, "b n d"]:
    """XCA output for tokens ``x`` (B, N, D) given the attention of the whole token set."""
    _, _, v = _qkv(params, x, heads, mask)
    return _mix(params, attn, v)


def _qkv(params, x, heads, mask):
    b, n, d = x.shape
    qkv = dense.apply(params["qkv"], x).reshape(b, n, 3, heads, d // heads)
    if mask is not None:
        qkv = qkv * mask[:, :, None, None, None].astype(qkv.dtype)
    return tuple(qkv[:, :, i].transpose(0, 2, 1, 3) for i in range(3))  # (B, h, N, d_h) each


def _statistics(q, k):
    return {"qk": jnp.einsum("bhna,bhnc->bhac", q, k), "qq": jnp.sum(q * q, axis=-2),
            "kk": jnp.sum(k * k, axis=-2)}


def _mix(params, attn, v):
    b, h, n, dh = v.shape
    y = jnp.einsum("bhac,bhnc->bnha", attn, v).reshape(b, n, h * dh)
    return dense.apply(params["out"], y)
