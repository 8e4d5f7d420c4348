"""Multi-head scaled dot-product attention (Vaswani et al. 2017), self or cross, with ALiBi helpers.

params: ``{"q": dense, "k": dense, "v": dense, "out": dense}``; ``q`` and ``out`` are ``dim x dim``,
``k`` and ``v`` are ``kv_dim x dim`` (``kv_dim = dim`` for self-attention).

Masking: ``mask`` is boolean, True = attend. Masked logits are replaced by the most negative finite
value of the dtype (not -inf), so a partially masked row gives exactly zero weight to masked keys,
and a fully masked row gives uniform weights over all keys (the mean of the values) instead of NaN.
Callers that need such rows to be ignored must mask them downstream (e.g. exclude them from a loss).

ALiBi (Press et al. 2022, "Train Short, Test Long") is provided as functions producing an additive
``bias`` for ``apply``: ``alibi_slopes`` and ``alibi_bias``.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
from jaxtyping import Array, Bool, Float, Int

from facejax.nn import dense

__all__ = ["init", "apply", "alibi_slopes", "alibi_bias", "causal_mask", "padding_mask"]


def init(key, dim: int, *, heads: int, qkv_bias: bool = True, kv_dim: int | None = None,
         w_init="glorot_uniform", dtype=jnp.float32) -> dict:
    """Initialise multi-head attention with model width ``dim`` split into ``heads`` heads.

    ``kv_dim`` is the width of the context for cross-attention (defaults to ``dim``). The output
    projection always has a bias; ``qkv_bias`` controls the q/k/v projections.
    """
    _check_heads(dim, heads)
    kv_dim = dim if kv_dim is None else kv_dim
    kq, kk, kv, ko = jax.random.split(key, 4)
    return {
        "q": dense.init(kq, dim, dim, bias=qkv_bias, w_init=w_init, dtype=dtype),
        "k": dense.init(kk, kv_dim, dim, bias=qkv_bias, w_init=w_init, dtype=dtype),
        "v": dense.init(kv, kv_dim, dim, bias=qkv_bias, w_init=w_init, dtype=dtype),
        "out": dense.init(ko, dim, dim, w_init=w_init, dtype=dtype),
    }


def apply(params: dict, x: Float[Array, "*b n d"], *, heads: int,
          context: Float[Array, "*b m dk"] | None = None,
          bias: Float[Array, "..."] | None = None,
          mask: Bool[Array, "..."] | None = None) -> Float[Array, "*b n d"]:
    """Attention of the tokens ``x`` (B, N, D) over ``context`` (B, M, Dk), or over ``x`` itself.

    Unbatched inputs (N, D) and (M, Dk) are accepted and give (N, D).
    ``bias`` is added to the logits and must broadcast to (B, heads, N, M) (e.g. ``alibi_bias``'s
    (heads, N, M)); ``mask`` is boolean, broadcastable to (B, heads, N, M), True = attend
    (see the module docstring for fully masked rows).
    """
    d = params["q"]["w"].shape[0]
    if x.ndim not in (2, 3) or x.shape[-1] != d:
        raise ValueError(f"x must be (B, N, {d}) or (N, {d}), got shape {x.shape}")
    _check_heads(d, heads)
    unbatched = x.ndim == 2
    kv = x if context is None else context
    dk = params["k"]["w"].shape[0]
    if kv.ndim != x.ndim or kv.shape[-1] != dk or (not unbatched and kv.shape[0] != x.shape[0]):
        want = f"(M, {dk})" if unbatched else f"({x.shape[0]}, M, {dk})"
        raise ValueError(f"context must be {want} to match x of shape {x.shape}, got shape {kv.shape}")
    if unbatched:
        x, kv = x[None], kv[None]
    b, n, m = x.shape[0], x.shape[1], kv.shape[1]
    full = (b, heads, n, m)
    _check_broadcast("bias", bias, full)
    _check_broadcast("mask", mask, full)
    if mask is not None and mask.dtype != jnp.bool_:
        raise ValueError(f"mask must be boolean (True = attend), got dtype {mask.dtype}")

    dh = d // heads
    q = dense.apply(params["q"], x).reshape(b, n, heads, dh)
    k = dense.apply(params["k"], kv).reshape(b, m, heads, dh)
    v = dense.apply(params["v"], kv).reshape(b, m, heads, dh)
    logits = jnp.einsum("bnhc,bmhc->bhnm", q, k) / math.sqrt(dh)
    if bias is not None:
        logits = logits + bias
    if mask is not None:
        # Finite, not -inf: a fully masked row must not give exp(-inf - -inf) = NaN.
        logits = jnp.where(mask, logits, jnp.finfo(logits.dtype).min)
    weights = jax.nn.softmax(logits, axis=-1)
    y = jnp.einsum("bhnm,bmhc->bnhc", weights, v).reshape(b, n, d)
    y = dense.apply(params["out"], y)
    return y[0] if unbatched else y


def alibi_slopes(heads: int) -> Float[Array, "heads"]:
    """ALiBi head slopes (Press et al. 2022, Sec. 3).

    For ``heads`` a power of two: 2^(-8 i / heads), i = 1..heads (8 heads: 1/2, 1/4, ..., 1/256).
    Otherwise, with p the largest power of two below ``heads``: the p slopes of that rule, followed
    by every other slope of the 2p-head rule (odd i) until ``heads`` slopes are reached
    (6 heads: 1/4, 1/16, 1/64, 1/256, 1/2, 1/8).
    """
    if heads <= 0:
        raise ValueError(f"heads must be positive, got {heads}")

    def power_of_two(n):
        return [2.0 ** (-8.0 * i / n) for i in range(1, n + 1)]

    p = 2 ** int(math.floor(math.log2(heads)))
    slopes = power_of_two(p) + power_of_two(2 * p)[0::2][: heads - p]
    return jnp.asarray(slopes, jnp.float32)


def alibi_bias(slopes: Float[Array, "heads"], n_q: int, n_k: int,
               causal: bool = False) -> Float[Array, "heads n_q n_k"]:
    """ALiBi logit bias -slope_h * distance(i, j) for query position i and key position j.

    Positions are 0..n_q-1 and 0..n_k-1. ``causal=False`` (default) uses the symmetric distance
    |i - j|, for bidirectional encoders (our choice). ``causal=True`` is the paper's form, distance
    i - j for keys j <= i; future keys (j > i) get 0 and must be removed with ``causal_mask``.
    """
    slopes = jnp.asarray(slopes)
    if slopes.ndim != 1:
        raise ValueError(f"slopes must be 1-D (heads,), got shape {slopes.shape}")
    rel = jnp.arange(n_q)[:, None] - jnp.arange(n_k)[None, :]
    dist = jnp.maximum(rel, 0) if causal else jnp.abs(rel)
    return -slopes[:, None, None] * dist.astype(slopes.dtype)


def causal_mask(n: int) -> Bool[Array, "n n"]:
    """(n, n) boolean mask, True where key j <= query i."""
    return jnp.tril(jnp.ones((n, n), jnp.bool_))


def padding_mask(lengths: Int[Array, "b"], n: int) -> Bool[Array, "b 1 1 n"]:
    """Key mask (B, 1, 1, n) for sequences padded to n: True where position j < lengths[b].

    Broadcasts against (B, heads, N, n) in ``apply``.
    """
    lengths = jnp.asarray(lengths)
    if lengths.ndim != 1:
        raise ValueError(f"lengths must be 1-D (B,), got shape {lengths.shape}")
    return (jnp.arange(n)[None, :] < lengths[:, None])[:, None, None, :]


def _check_heads(dim: int, heads: int) -> None:
    if heads <= 0 or dim % heads:
        raise ValueError(f"dim must be a positive multiple of heads, got dim={dim}, heads={heads}")


def _check_broadcast(name: str, a, full: tuple) -> None:
    if a is None:
        return
    try:
        ok = jnp.broadcast_shapes(jnp.shape(a), full) == full
    except ValueError:
        ok = False
    if not ok:
        raise ValueError(f"{name} must broadcast to (B, heads, N, M) = {full}, got shape {jnp.shape(a)}")
