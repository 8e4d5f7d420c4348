"""XCiT block (El-Nouby et al. 2021) for unordered point tokens (thesis Sec. 3.3.1).

Pre-norm residual block on tokens X (B, N, D):

    X <- X + gamma_attn * XCA(LN(X))
    X <- X + gamma_lpi  * LPI(LN(X))                   # 1x1 local patch interaction
    X <- X + gamma_mlp  * MLP(LN(X))                   # D -> mlp_ratio D -> D, GELU

XCiT's local patch interaction is conv3x3 -> GELU -> BatchNorm -> conv3x3 (depthwise) over the image
grid; Shape Transformer tokens are unordered points, so the convolutions become 1x1 (per token), which
keeps the block permutation-equivariant. ``lpi`` picks the form:

* ``"dense"``: ``BN(GELU(X W1 + c1)) W2 + c2`` with dense D x D matrices (our choice; with it
  the C = 128 count, 2.13 M, matches the 2.1 M of thesis Table 3.2);
* ``"depthwise"``: the same with per-channel (diagonal) W1, W2, as in XCiT;
* ``"linear"``: ``GELU(X W + c)``, one dense layer and no BatchNorm (the lighter variant).

BatchNorm normalises over all valid tokens of the batch when ``bn="batch"`` (training) and with the
stored ``bn_stats`` when ``bn="stats"`` (inference; per token, so it is independent of which tokens are
processed together). The stored statistics are not trained (``stop_gradient``); set them from data with
:func:`set_bn_stats` (in place of running averages: population statistics computed after training).

LayerScale vectors start at ``layer_scale_init`` (1.0, XCiT-nano's value).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jaxtyping import Array, Bool, Float

from facejax.nn import activations, dense, initializers, mlp, norm, xca

__all__ = ["init", "apply", "attention_statistics", "set_bn_stats", "LPI_KINDS"]

LPI_KINDS = ("dense", "depthwise", "linear")
_BN_EPS = 1e-5  # PyTorch BatchNorm default, as in XCiT


def init(key, dim: int, *, heads: int, mlp_ratio: float = 4.0, layer_scale_init: float = 1.0,
         qkv_bias: bool = True, lpi: str = "linear", w_init="glorot_uniform", dtype=jnp.float32) -> dict:
    """Initialise an XCiT block of width ``dim`` (``heads`` must divide it); MLP hidden = mlp_ratio dim.

    params: ``{"norm_attn", "attn" (xca), "gamma_attn", "norm_lpi", "lpi", "gamma_lpi", "norm_mlp",
    "mlp", "gamma_mlp"}``; ``lpi`` holds ``{"fc1", "bn": {"scale", "bias"}, "bn_stats": {"mean", "var"},
    "fc2"}`` (``{"fc1"}`` for ``"linear"``)."""
    if lpi not in LPI_KINDS:
        raise ValueError(f"lpi must be one of {LPI_KINDS}, got {lpi!r}")
    hidden = int(round(dim * mlp_ratio))
    if hidden <= 0:
        raise ValueError(f"mlp_ratio * dim must be positive, got mlp_ratio={mlp_ratio}, dim={dim}")
    ka, k1, k2, km = jax.random.split(key, 4)
    gamma = lambda: jnp.full((dim,), layer_scale_init, dtype)  # noqa: E731
    if lpi == "depthwise":
        diag = lambda k: {"w": _diag_weights(k, dim, w_init, dtype), "b": jnp.zeros((dim,), dtype)}  # noqa: E731
        p_lpi = {"fc1": diag(k1), "fc2": diag(k2)}
    else:
        p_lpi = {"fc1": dense.init(k1, dim, dim, w_init=w_init, dtype=dtype)}
        if lpi == "dense":
            p_lpi["fc2"] = dense.init(k2, dim, dim, w_init=w_init, dtype=dtype)
    if lpi != "linear":
        p_lpi["bn"] = norm.layer_init(dim, dtype=dtype)
        p_lpi["bn_stats"] = {"mean": jnp.zeros((dim,), dtype), "var": jnp.ones((dim,), dtype)}
    return {
        "norm_attn": norm.layer_init(dim, dtype=dtype),
        "attn": xca.init(ka, dim, heads=heads, qkv_bias=qkv_bias, w_init=w_init, dtype=dtype),
        "gamma_attn": gamma(),
        "norm_lpi": norm.layer_init(dim, dtype=dtype),
        "lpi": p_lpi,
        "gamma_lpi": gamma(),
        "norm_mlp": norm.layer_init(dim, dtype=dtype),
        "mlp": mlp.init(km, [dim, hidden, dim], w_init=w_init, dtype=dtype),
        "gamma_mlp": gamma(),
    }


def _diag_weights(key, dim, w_init, dtype):
    """Per-channel weights of a depthwise 1x1 conv (fan-in = fan-out = 1), drawn with ``w_init``."""
    return initializers.get(w_init)(key, (dim,), 1, 1, dtype)


def _check(params, x, mask):
    d = params["gamma_attn"].shape[0]
    if x.ndim not in (2, 3) or x.shape[-1] != d:
        raise ValueError(f"x must be (B, N, {d}) or (N, {d}), got shape {x.shape}")
    if mask is not None and mask.shape != x.shape[:-1]:
        raise ValueError(f"mask must have shape {x.shape[:-1]}, got {mask.shape}")


def attention_statistics(params: dict, x: Float[Array, "b n d"], *, heads: int,
                         mask: Bool[Array, "b n"] | None = None, eps: float = 1e-6) -> dict:
    """The XCA token sums (:func:`facejax.nn.xca.statistics`) of the block's attention input LN(x), for
    tokens ``x`` (B, N, D). Sums of disjoint chunks add; pass the attention formed from the total
    (:func:`facejax.nn.xca.attention_from_statistics`) to :func:`apply` as ``attn``."""
    _check(params, x, mask)
    h = norm.layer_apply(params["norm_attn"], x, eps)
    return xca.statistics(params["attn"], h, heads=heads, mask=mask)


def _lpi(p: dict, h, mask, bn: str):
    """The 1x1 LPI of normalised tokens h (B, N, D); returns (output, batch BN statistics or None)."""
    diag = p["fc1"]["w"].ndim == 1
    lin = (lambda q, v: v * q["w"] + q["b"]) if diag else dense.apply  # noqa: E731
    y = activations.gelu(lin(p["fc1"], h))
    if "bn" not in p:
        return y, None
    if bn == "batch":
        w = jnp.ones(y.shape[:-1], y.dtype) if mask is None else mask.astype(y.dtype)
        count = jnp.maximum(jnp.sum(w), 1.0)
        mean = jnp.einsum("bn,bnd->d", w, y) / count
        var = jnp.einsum("bn,bnd->d", w, jnp.square(y - mean)) / count
        stats = {"mean": mean, "var": var}
    elif bn == "stats":
        stats = jax.lax.stop_gradient(p["bn_stats"])
    else:
        raise ValueError(f"bn must be 'batch' or 'stats', got {bn!r}")
    y = (y - stats["mean"]) * jax.lax.rsqrt(stats["var"] + _BN_EPS) * p["bn"]["scale"] + p["bn"]["bias"]
    return lin(p["fc2"], y), stats


def apply(params: dict, x: Float[Array, "*b n d"], *, heads: int, mask: Bool[Array, "*b n"] | None = None,
          eps: float = 1e-6, bn: str = "stats", attn: Float[Array, "b h dh dh"] | None = None,
          return_bn_stats: bool = False):
    """Apply the block to tokens ``x`` (B, N, D) or (N, D); returns the same shape.

    ``mask`` (B, N), True = valid, is passed to XCA (and to BatchNorm's batch statistics); the other
    sub-layers act per token, so outputs at valid tokens do not depend on masked tokens. ``eps`` is the
    LayerNorm epsilon (1e-6, XCiT). ``bn``: "batch" | "stats" (see the module docstring). ``attn``:
    the channel attention of a larger token set this chunk belongs to (default: computed from ``x``).
    With ``return_bn_stats`` returns ``(y, {"mean", "var"})``, the BatchNorm statistics used (None
    without BatchNorm).
    """
    _check(params, x, mask)
    unbatched = x.ndim == 2
    if unbatched:
        x, mask = x[None], None if mask is None else mask[None]
        attn = None if attn is None else attn[None]
    h = norm.layer_apply(params["norm_attn"], x, eps)
    if attn is None:
        y = xca.apply(params["attn"], h, heads=heads, mask=mask)
    else:
        y = xca.apply_attention(params["attn"], h, attn, heads=heads, mask=mask)
    x = x + params["gamma_attn"] * y
    h = norm.layer_apply(params["norm_lpi"], x, eps)
    y, stats = _lpi(params["lpi"], h, mask, bn)
    x = x + params["gamma_lpi"] * y
    h = norm.layer_apply(params["norm_mlp"], x, eps)
    x = x + params["gamma_mlp"] * mlp.apply(params["mlp"], h, activation="gelu")
    x = x[0] if unbatched else x
    return (x, stats) if return_bn_stats else x


def set_bn_stats(params: dict, stats: dict) -> dict:
    """A copy of block ``params`` with BatchNorm statistics ``{"mean": (D,), "var": (D,)}``."""
    if "bn_stats" not in params["lpi"]:
        raise ValueError("this block has no BatchNorm (lpi='linear')")
    lpi = dict(params["lpi"], bn_stats={"mean": jnp.asarray(stats["mean"]), "var": jnp.asarray(stats["var"])})
    return dict(params, lpi=lpi)
