"""Argument normalisation shared by the spatial (NHWC) layers: conv, pool, upsample.

Internal: public functions validate with these and then trust the normalised values.
"""

from __future__ import annotations

import numbers

Padding = str | int | tuple[int, int] | tuple[tuple[int, int], tuple[int, int]]


def pair(value, name: str, *, minimum: int = 1) -> tuple[int, int]:
    """``k`` or ``(kh, kw)`` -> ``(kh, kw)``, each an int >= ``minimum``."""
    if isinstance(value, numbers.Integral) and not isinstance(value, bool):
        value = (value, value)
    try:
        a, b = value
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be an int or a pair of ints, got {value!r}") from None
    for v in (a, b):
        if not isinstance(v, numbers.Integral) or isinstance(v, bool) or v < minimum:
            raise ValueError(f"{name} must hold ints >= {minimum}, got {value!r}")
    return int(a), int(b)


def padding(value: Padding) -> str | tuple[tuple[int, int], tuple[int, int]]:
    """Normalise a padding spec to ``"SAME"``, ``"VALID"`` or ``((pt, pb), (pl, pr))``.

    Accepted: ``"SAME"``/``"VALID"`` (any case), ``p`` (all sides), ``(ph, pw)`` (symmetric per axis),
    ``((pt, pb), (pl, pr))``. Negative explicit padding (cropping) is rejected: it is almost always a bug.
    """
    if isinstance(value, str):
        up = value.upper()
        if up not in ("SAME", "VALID"):
            raise ValueError(f"padding string must be 'SAME' or 'VALID', got {value!r}")
        return up
    if isinstance(value, int) and not isinstance(value, bool):
        value = (value, value)
    try:
        h, w = value
        if isinstance(h, int) and isinstance(w, int):
            h, w = (h, h), (w, w)
        out = tuple((int(a), int(b)) for a, b in (h, w))
    except (TypeError, ValueError):
        raise ValueError(f"padding must be 'SAME', 'VALID', an int, (ph, pw) or ((pt, pb), (pl, pr)), "
                         f"got {value!r}") from None
    if any(p < 0 for side in out for p in side):
        raise ValueError(f"explicit padding must be non-negative, got {value!r}")
    return out  # type: ignore[return-value]


def same_pads(size: int, kernel: int, stride: int, dilation: int) -> tuple[int, int]:
    """TF/XLA "SAME" padding for one axis: output ceil(size / stride), extra pixel at the end."""
    eff = dilation * (kernel - 1) + 1
    out = -(-size // stride)
    total = max((out - 1) * stride + eff - size, 0)
    return total // 2, total - total // 2


def explicit_pads(pad, spatial: tuple[int, int], kernel: tuple[int, int], stride: tuple[int, int],
                  dilation: tuple[int, int]) -> tuple[tuple[int, int], tuple[int, int]]:
    """A normalised padding spec (from :func:`padding`) as explicit ((pt, pb), (pl, pr))."""
    if pad == "VALID":
        return (0, 0), (0, 0)
    if pad == "SAME":
        h, w = (same_pads(*a) for a in zip(spatial, kernel, stride, dilation))
        return h, w
    return pad


def check_nhwc(x, name: str = "x") -> None:
    """Raise unless ``x`` is a 4-D (B, H, W, C) array."""
    if getattr(x, "ndim", None) != 4:
        raise ValueError(f"{name} must be NHWC with shape (B, H, W, C), "
                         f"got shape {getattr(x, 'shape', None)}")
