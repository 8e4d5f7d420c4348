"""2-D convolutions on NHWC images: plain/grouped, depthwise, depthwise-separable and transposed.

Kernels are HWIO: ``w`` has shape (kh, kw, in_ch // groups, out_ch); ``b`` has shape (out_ch,).
Padding everywhere is ``"SAME"``, ``"VALID"``, an int, ``(ph, pw)`` or ``((pt, pb), (pl, pr))``.
Output size per axis of :func:`apply`: ``floor((H + pt + pb - d (k - 1) - 1) / s) + 1``
(``ceil(H / s)`` for ``"SAME"``).
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
from jaxtyping import Array, Float

from facejax.nn import _args, initializers

__all__ = [
    "init", "apply",
    "depthwise_init", "depthwise_apply",
    "separable_init", "separable_apply",
    "transpose_init", "transpose_apply", "transpose_output_size",
]

_DN = ("NHWC", "HWIO", "NHWC")


def init(key, in_ch: int, out_ch: int, kernel_size, *, groups: int = 1, bias: bool = True,
         w_init="glorot_uniform", equalized: bool = False, lr_mul: float = 1.0,
         dtype=jnp.float32) -> dict:
    """Initialise a (grouped) conv: ``{"w": (kh, kw, in_ch // groups, out_ch), "b": (out_ch,)}``.

    ``fan_in = kh kw in_ch / groups`` and ``fan_out = kh kw out_ch / groups`` (what one input or output
    unit actually connects to). With ``equalized=True`` weights are N(0, 1/lr_mul^2) and scaled at run
    time by ``lr_mul / sqrt(fan_in)`` (Karras et al. 2018); pass the same flags to :func:`apply`.
    """
    kh, kw = _args.pair(kernel_size, "kernel_size")
    if in_ch <= 0 or out_ch <= 0 or groups <= 0:
        raise ValueError(f"conv sizes must be positive, got in_ch={in_ch}, out_ch={out_ch}, groups={groups}")
    if in_ch % groups or out_ch % groups:
        raise ValueError(f"in_ch={in_ch} and out_ch={out_ch} must both be divisible by groups={groups}")
    # Draw a 2-D (kh kw cin, out) matrix and reshape: same iid law, but XLA on CPU compiles the 4-D
    # random draw about 7x slower (about 2 s per kernel shape with jax 0.10).
    flat = (kh * kw * (in_ch // groups), out_ch)
    if equalized:
        w = jax.random.normal(key, flat, dtype) / lr_mul
    else:
        w = initializers.get(w_init)(key, flat, kh * kw * in_ch // groups, kh * kw * out_ch // groups, dtype)
    params = {"w": w.reshape(kh, kw, in_ch // groups, out_ch)}
    if bias:
        params["b"] = jnp.zeros((out_ch,), dtype)
    return params


def apply(params: dict, x: Float[Array, "b h w c"], *, stride=1, padding="SAME", groups: int = 1,
          dilation=1, equalized: bool = False, lr_mul: float = 1.0) -> Float[Array, "b h2 w2 o"]:
    """Convolve ``x`` (B, H, W, C) with ``params["w"]`` (kh, kw, C // groups, O): (B, H', W', O).

    ``stride`` and ``dilation`` (of the kernel) are ints or pairs. See the module docstring for H', W'.
    """
    _args.check_nhwc(x)
    w = params["w"]
    if w.ndim != 4:
        raise ValueError(f"conv kernel must be (kh, kw, in_ch // groups, out_ch), got shape {w.shape}")
    if groups <= 0 or x.shape[-1] != w.shape[2] * groups or w.shape[3] % groups:
        raise ValueError(f"input has {x.shape[-1]} channels; kernel {w.shape} with groups={groups} expects "
                         f"{w.shape[2] * groups} (and out_ch divisible by groups)")
    stride = _args.pair(stride, "stride")
    dilation = _args.pair(dilation, "dilation")
    pad = _args.padding(padding)
    if equalized:
        w = w * (lr_mul / math.sqrt(w.shape[0] * w.shape[1] * w.shape[2]))
    y = jax.lax.conv_general_dilated(x, w, stride, pad, rhs_dilation=dilation, dimension_numbers=_DN,
                                     feature_group_count=groups)
    if "b" in params:
        y = y + (params["b"] * lr_mul if equalized else params["b"])
    return y


# --- depthwise and depthwise-separable ------------------------------------------------------------

def depthwise_init(key, channels: int, kernel_size, *, multiplier: int = 1, bias: bool = True,
                   w_init="glorot_uniform", dtype=jnp.float32) -> dict:
    """Depthwise conv: ``{"w": (kh, kw, 1, channels * multiplier), "b": (channels * multiplier,)}``.

    Output channel ``c * multiplier + j`` filters input channel ``c`` only.
    """
    if multiplier <= 0:
        raise ValueError(f"multiplier must be positive, got {multiplier}")
    return init(key, channels, channels * multiplier, kernel_size, groups=channels, bias=bias,
                w_init=w_init, dtype=dtype)


def depthwise_apply(params: dict, x: Float[Array, "b h w c"], *, stride=1, padding="SAME",
                    dilation=1) -> Float[Array, "b h2 w2 cm"]:
    """Depthwise conv of ``x`` (B, H, W, C) with ``w`` (kh, kw, 1, C m): (B, H', W', C m)."""
    _args.check_nhwc(x)
    w = params["w"]
    if w.ndim != 4 or w.shape[2] != 1 or w.shape[3] % x.shape[-1]:
        raise ValueError(f"depthwise kernel must be (kh, kw, 1, C * multiplier) with C={x.shape[-1]}, "
                         f"got shape {w.shape}")
    return apply(params, x, stride=stride, padding=padding, dilation=dilation, groups=x.shape[-1])


def separable_init(key, in_ch: int, out_ch: int, kernel_size, *, multiplier: int = 1, bias: bool = True,
                   w_init="glorot_uniform", dtype=jnp.float32) -> dict:
    """Depthwise k x k (no bias: the pointwise bias absorbs it) then pointwise 1 x 1.

    ``{"depthwise": {"w": (kh, kw, 1, in_ch m)},
    "pointwise": {"w": (1, 1, in_ch m, out_ch), "b": (out_ch,)}}``
    """
    kd, kp = jax.random.split(key)
    return {"depthwise": depthwise_init(kd, in_ch, kernel_size, multiplier=multiplier, bias=False,
                                        w_init=w_init, dtype=dtype),
            "pointwise": init(kp, in_ch * multiplier, out_ch, 1, bias=bias, w_init=w_init, dtype=dtype)}


def separable_apply(params: dict, x: Float[Array, "b h w c"], *, stride=1, padding="SAME",
                    dilation=1) -> Float[Array, "b h2 w2 o"]:
    """Depthwise (with the given stride/padding/dilation) then 1 x 1 conv: (B, H', W', out_ch)."""
    h = depthwise_apply(params["depthwise"], x, stride=stride, padding=padding, dilation=dilation)
    return apply(params["pointwise"], h, padding="VALID")


# --- transposed ---------------------------------------------------------------------------------------

def transpose_init(key, in_ch: int, out_ch: int, kernel_size, *, bias: bool = True,
                   w_init="glorot_uniform", dtype=jnp.float32) -> dict:
    """Transposed conv: ``{"w": (kh, kw, in_ch, out_ch), "b": (out_ch,)}`` (in_ch = channels of its input)."""
    return init(key, in_ch, out_ch, kernel_size, bias=bias, w_init=w_init, dtype=dtype)


def transpose_output_size(size: int, kernel: int, stride: int = 1, padding=0, dilation: int = 1,
                          output_padding: int = 0) -> int:
    """Output length along one axis of :func:`transpose_apply`.

    Explicit padding (pt, pb): ``(size - 1) s + d (k - 1) + 1 - pt - pb + output_padding``, the inverse of
    the forward conv's size formula. ``"SAME"``: ``size * s``. ``"VALID"``: padding 0.
    ``padding`` here is one axis' spec: ``"SAME"``, ``"VALID"``, ``p`` or ``(pt, pb)``.
    """
    if padding == "SAME" or padding == "same":
        return size * stride
    if padding == "VALID" or padding == "valid":
        padding = 0
    pt, pb = (padding, padding) if isinstance(padding, int) else padding
    return (size - 1) * stride + dilation * (kernel - 1) + 1 - pt - pb + output_padding


def transpose_apply(params: dict, x: Float[Array, "b h w c"], *, stride=1, padding="SAME", dilation=1,
                    output_padding=0) -> Float[Array, "b h2 w2 o"]:
    """Transposed conv of ``x`` (B, H, W, C) with ``w`` (kh, kw, C, O): (B, H', W', O).

    This is the adjoint of the forward conv: with ``K = swapaxes(w, 2, 3)``,
    ``<apply({"w": K}, u, stride=s, padding=p), x> == <u, transpose_apply({"w": w}, x, stride=s, padding=p)>``
    for ``u`` of the output size. H', W' follow :func:`transpose_output_size`; ``"SAME"`` gives
    ``H * stride``. ``output_padding`` (int or pair, < stride) adds rows/cols at the bottom/right to pick
    among the input sizes the forward conv maps to the same output size.
    """
    _args.check_nhwc(x)
    w = params["w"]
    if w.ndim != 4 or w.shape[2] != x.shape[-1]:
        raise ValueError(f"transposed-conv kernel must be (kh, kw, {x.shape[-1]}, out_ch), "
                         f"got shape {w.shape}")
    kernel = (w.shape[0], w.shape[1])
    stride = _args.pair(stride, "stride")
    dilation = _args.pair(dilation, "dilation")
    opad = _args.pair(output_padding, "output_padding", minimum=0)
    pad = _args.padding(padding)
    if pad == "SAME":
        if any(opad):
            raise ValueError(f"output_padding must be 0 with padding='SAME' (its size is H * stride), "
                             f"got {opad}")
        # Pads of the forward SAME conv whose input is H * s; extra output_padding makes up the size
        # when the effective kernel is shorter than the stride.
        out = [n * s for n, s in zip(x.shape[1:3], stride)]
        pads = [_args.same_pads(*a) for a in zip(out, kernel, stride, dilation)]
        opad = tuple(o - transpose_output_size(n, k, s, p, d) for o, n, k, s, p, d
                     in zip(out, x.shape[1:3], kernel, stride, pads, dilation))
    else:
        pads = _args.explicit_pads(pad, x.shape[1:3], kernel, stride, dilation)
        if any(o >= max(s, d) for o, s, d in zip(opad, stride, dilation)):
            raise ValueError(f"output_padding must be smaller than stride or dilation, got {opad}")
    # Gradient of a strided conv: dilate the input by the stride, pad by (d(k-1) - p), and correlate
    # with the spatially flipped kernel. Negative pads crop.
    lax_pads = [(d * (k - 1) - pt, d * (k - 1) - pb + o)
                for k, d, (pt, pb), o in zip(kernel, dilation, pads, opad)]
    y = jax.lax.conv_general_dilated(x, w[::-1, ::-1], (1, 1), lax_pads, lhs_dilation=stride,
                                     rhs_dilation=dilation, dimension_numbers=_DN)
    if "b" in params:
        y = y + params["b"]
    return y
