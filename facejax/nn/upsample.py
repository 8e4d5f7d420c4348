"""Parameter-free resizing of NHWC images: nearest-neighbour repeat and bilinear interpolation."""

from __future__ import annotations

import math
import numbers

import jax
import jax.numpy as jnp
from jaxtyping import Array, Float

from facejax.nn import _args

__all__ = ["nearest", "bilinear"]

# jax.image.resize is jitted internally but scale_and_translate is not; op-by-op it takes ~2 s per shape
# to compile on CPU, jitted ~0.3 s.
_scale_and_translate = jax.jit(jax.image.scale_and_translate,
                               static_argnames=("shape", "spatial_dims", "method", "antialias"))


def nearest(x: Float[Array, "b h w c"], factor) -> Float[Array, "b fh_h fw_w c"]:
    """Repeat every pixel ``factor`` (int or (fh, fw)) times: (B, H, W, C) -> (B, fh H, fw W, C)."""
    _args.check_nhwc(x)
    fh, fw = _args.pair(factor, "factor")
    return jnp.repeat(jnp.repeat(x, fh, axis=1), fw, axis=2)


def bilinear(x: Float[Array, "b h w c"], factor=None, *, size=None, align_corners: bool = False,
             antialias: bool = False) -> Float[Array, "b h2 w2 c"]:
    """Bilinear resize of (B, H, W, C) to (B, H2, W2, C); give exactly one of ``factor`` and ``size``.

    ``factor`` (number or (fh, fw)) gives ``H2 = floor(fh H)``; ``size`` is ``(H2, W2)``. The sampling
    grid is set by the size ratio, as in PyTorch's ``interpolate(size=...)``:
    ``align_corners=False`` samples at ``(i + 0.5) H / H2 - 0.5`` (clamped at the borders);
    ``align_corners=True`` at ``i (H - 1) / (H2 - 1)``, so corner pixels map to corner pixels.
    ``antialias=False`` (default, matches PyTorch) takes the 2 x 2 neighbours even when shrinking;
    ``True`` widens the kernel when downsampling (``jax.image.resize``'s default).
    """
    _args.check_nhwc(x)
    if not jnp.issubdtype(x.dtype, jnp.floating):
        raise ValueError(f"bilinear needs a floating-point image, got dtype {x.dtype}")
    if (factor is None) == (size is None):
        raise ValueError(f"give exactly one of factor and size, got factor={factor!r}, size={size!r}")
    h, w = x.shape[1:3]
    if size is None:
        fh, fw = (factor, factor) if isinstance(factor, numbers.Real) else factor
        if not (fh > 0 and fw > 0):
            raise ValueError(f"factor must be positive, got {factor!r}")
        size = (max(int(math.floor(h * fh)), 1), max(int(math.floor(w * fw)), 1))
    size = _args.pair(tuple(size), "size")
    shape = (x.shape[0], size[0], size[1], x.shape[3])
    if not align_corners:
        return jax.image.resize(x, shape, "linear", antialias=antialias)
    # scale_and_translate samples input index ((i + 0.5) - t) / s - 0.5; s = (H2 - 1)/(H - 1) and
    # t = (1 - s)/2 turn that into i (H - 1)/(H2 - 1). Length-1 axes: every sample reads index 0.
    scale, trans = [], []
    for n_in, n_out in zip((h, w), size):
        if n_in == 1:  # samples spread over (-0.5, 0.5) all read the one pixel
            s, t = float(n_out), 0.0
        else:
            s = (n_out - 1) / (n_in - 1) if n_out > 1 else 1.0
            t = 0.5 * (1.0 - s)
        scale.append(s)
        trans.append(t)
    # float32 grid even for low-precision images: a bfloat16 scale would misplace samples by pixels.
    return _scale_and_translate(x, shape, (1, 2), jnp.array(scale, jnp.float32), jnp.array(trans, jnp.float32),
                                method="linear", antialias=antialias)
