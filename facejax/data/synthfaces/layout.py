"""The canonical face layout: where features sit in the UV domain.

UV ``(u, v)`` in [0, 1]^2 maps linearly to canonical face coordinates ``(fx, fy)`` in millimetres of an
average head: ``fx`` is arc length across the face (0 on the midline, + toward the subject's left, which
is +x), ``fy`` is height (0 at the base of the nose, + up). Features are *fixed* in these coordinates;
identities move them in 3-D with a smooth warp (see ``surface.py``). That is what makes landmarks fixed
UV points that land on the same feature for every identity, expression and topology.
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from facejax.data.synthfaces._fields import sigmoid

__all__ = ["DOMAIN_MM", "FX_MAX", "FY_MIN", "FY_MAX", "uv_to_face", "face_to_uv", "EYE", "MOUTH_Y",
           "lid_upper", "lid_lower", "lip_line", "brow_weight", "eye_opening_weight", "mouth_seam_weight",
           "REGIONS", "regions"]

FX_MAX = 140.0            # half-width of the domain (arc length, mm): past the ears
FY_MIN, FY_MAX = -150.0, 95.0   # neck base to the upper forehead (mm)
DOMAIN_MM = (2 * FX_MAX, FY_MAX - FY_MIN)

EYE = (32.0, 30.0)        # eye centre (|fx|, fy)
EYE_HALF_WIDTH = 13.0
LID_UP, LID_LOW = 5.0, 3.5   # upper / lower lid heights above / below the eye centre at mid-eye
MOUTH_Y = -35.0           # lip line at the midline
MOUTH_HALF_WIDTH = 23.0


def uv_to_face(uv):
    """(..., 2) UV -> (fx, fy) canonical millimetres (works on numpy and JAX arrays)."""
    return (uv[..., 0] - 0.5) * (2 * FX_MAX), FY_MIN + uv[..., 1] * (FY_MAX - FY_MIN)


def face_to_uv(fx, fy) -> np.ndarray:
    """Inverse of :func:`uv_to_face`; returns (..., 2) float32 numpy."""
    fx, fy = np.asarray(fx, np.float64), np.asarray(fy, np.float64)
    return np.stack([fx / (2 * FX_MAX) + 0.5, (fy - FY_MIN) / (FY_MAX - FY_MIN)], -1).astype(np.float32)


def _eye_t(fx):
    """Position across the eye, -1 at the inner corner .. +1 at the outer corner (either eye)."""
    return (jnp.abs(fx) - EYE[0]) / EYE_HALF_WIDTH


def lid_upper(fx):
    """Upper-lid line height (mm) as a function of fx; meets the lower lid at the eye corners."""
    t = jnp.clip(_eye_t(fx), -1.0, 1.0)
    return EYE[1] + LID_UP * (1.0 - t * t) * (1.0 - 0.15 * t)


def lid_lower(fx):
    t = jnp.clip(_eye_t(fx), -1.0, 1.0)
    return EYE[1] - LID_LOW * (1.0 - t * t)


def lip_line(fx):
    """The line where the lips meet (mm); corners slightly raised."""
    return MOUTH_Y + 1.5 * (fx / MOUTH_HALF_WIDTH) ** 2


def brow_weight(fx, fy):
    """How much of a brow is at face coordinates (fx, fy): about 1 on the brows, 0 elsewhere."""
    afx = jnp.abs(fx)
    brow_y = 44.0 + 3.0 * (1.0 - ((afx - 32.0) / 18.0) ** 2)
    return sigmoid((4.5 - jnp.abs(fy - brow_y)) / 0.8) * sigmoid((18.0 - jnp.abs(afx - 32.0)) / 1.5)


def eye_opening_weight(fx, fy):
    """About 1 between the eyelids (where the eye shows), 0 elsewhere."""
    return (sigmoid((lid_upper(fx) - fy) / 0.3) * sigmoid((fy - lid_lower(fx)) / 0.3)
            * (jnp.abs(jnp.abs(fx) - EYE[0]) < EYE_HALF_WIDTH))


def mouth_seam_weight(fx, fy):
    """About 1 along the lip line (the mouth's inside seen between the lips), 0 elsewhere."""
    return (jnp.exp(-(((fy - lip_line(jnp.clip(fx, -30, 30))) / 2.2) ** 2))
            * jnp.exp(-((fx / MOUTH_HALF_WIDTH) ** 4)))


REGIONS = ("skin", "brows", "eyes", "inner_mouth")


def regions(uv) -> np.ndarray:
    """Region index (V,) int into :data:`REGIONS` of each UV point: where a weight above exceeds 0.5."""
    fx, fy = uv_to_face(jnp.asarray(uv))
    out = np.zeros(np.shape(fx), np.int32)
    for k, weight in ((1, brow_weight), (2, eye_opening_weight), (3, mouth_seam_weight)):
        out[np.asarray(weight(fx, fy)) > 0.5] = k
    return out
