"""Texture lookup at UV points (host-side numpy): the one UV convention of facejax.

Convention (OBJ / OpenGL): ``u`` runs left to right along the columns, ``v`` runs *up*, so row 0 of an
``(H, W, C)`` image is the top, ``v = 1``; texel ``[i, j]`` is centred at ``u = (j + 0.5) / W``,
``v = 1 - (i + 0.5) / H``. Used by the skin renderer, detail maps, the painted retarget controls and
the UV texture models alike, so a texture painted for one reads the same in the others.
"""

from __future__ import annotations

import numpy as np
from jaxtyping import Float
from scipy.ndimage import map_coordinates

__all__ = ["sample_texture"]


def sample_texture(texture: Float[np.ndarray, "H W C"], uv: Float[np.ndarray, "V 2"]) -> Float[np.ndarray, "V C"]:
    """Bilinear lookup of ``texture`` (H, W, C) at ``uv`` (V, 2) in [0, 1]^2; ``v = 1`` is the top row
    (the OBJ / OpenGL convention), texel centres at ``(i + 0.5) / size``, clamped at the borders.
    Returns (V, C) float64."""
    tex = np.asarray(texture, np.float64)
    if tex.ndim != 3 or min(tex.shape[:2]) < 1 or not np.isfinite(tex).all():
        raise ValueError(f"texture must be a finite (H, W, C) image, got shape {tex.shape}")
    H, W = tex.shape[:2]
    uv = np.asarray(uv, np.float64)
    cols, rows = uv[:, 0] * W - 0.5, (1.0 - uv[:, 1]) * H - 0.5
    return np.stack([map_coordinates(tex[..., c], [rows, cols], order=1, mode="nearest")
                     for c in range(tex.shape[2])], axis=1)
