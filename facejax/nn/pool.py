"""Average, max and global pooling of NHWC images via ``jax.lax.reduce_window``.

``window`` and ``stride`` are ints or pairs (``stride`` defaults to ``window``); padding is ``"SAME"``,
``"VALID"``, an int, ``(ph, pw)`` or ``((pt, pb), (pl, pr))``. Output size per axis:
``floor((H + pt + pb - k) / s) + 1``.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jaxtyping import Array, Float

from facejax.nn import _args

__all__ = ["avg_pool", "max_pool", "global_avg_pool", "global_max_pool"]


def _window_args(x, window, stride, padding):
    _args.check_nhwc(x)
    if not jnp.issubdtype(x.dtype, jnp.floating):
        raise ValueError(f"pooling needs a floating-point input, got dtype {x.dtype}")
    window = _args.pair(window, "window")
    stride = window if stride is None else _args.pair(stride, "stride")
    pads = _args.explicit_pads(_args.padding(padding), x.shape[1:3], window, stride, (1, 1))
    return (1, *window, 1), (1, *stride, 1), ((0, 0), *pads, (0, 0))


def avg_pool(x: Float[Array, "b h w c"], window, stride=None, padding="VALID", *,
             count_include_pad: bool = False) -> Float[Array, "b h2 w2 c"]:
    """Mean over each window: (B, H, W, C) -> (B, H', W', C).

    With padding, ``count_include_pad=False`` (default) divides by the number of real pixels in the
    window, so borders are not darkened; ``True`` divides by the full window size (zeros padded in).
    """
    dims, strides, pads = _window_args(x, window, stride, padding)
    total = jax.lax.reduce_window(x, 0.0, jax.lax.add, dims, strides, pads)
    if count_include_pad:
        return total / (dims[1] * dims[2])
    # Count real pixels per window by pooling a ones image of the same spatial size.
    ones = jnp.ones((1, *x.shape[1:3], 1), x.dtype)
    count = jax.lax.reduce_window(ones, 0.0, jax.lax.add, dims, strides, pads)
    return total / count


def max_pool(x: Float[Array, "b h w c"], window, stride=None, padding="VALID") -> Float[Array, "b h2 w2 c"]:
    """Maximum over each window (padding never wins): (B, H, W, C) -> (B, H', W', C)."""
    dims, strides, pads = _window_args(x, window, stride, padding)
    return jax.lax.reduce_window(x, -jnp.inf, jax.lax.max, dims, strides, pads)


def global_avg_pool(x: Float[Array, "b h w c"], *, keepdims: bool = False) -> Float[Array, "b c"]:
    """Mean over H and W: (B, C), or (B, 1, 1, C) with ``keepdims``."""
    _args.check_nhwc(x)
    return jnp.mean(x, axis=(1, 2), keepdims=keepdims)


def global_max_pool(x: Float[Array, "b h w c"], *, keepdims: bool = False) -> Float[Array, "b c"]:
    """Maximum over H and W: (B, C), or (B, 1, 1, C) with ``keepdims``."""
    _args.check_nhwc(x)
    return jnp.max(x, axis=(1, 2), keepdims=keepdims)
