"""The canonical face layout: where features sit in the UV domain.

UV ``(u, v)`` in [0, 1]^2 maps linearly to canonical face coordinates ``(fx, fy)`` in millimetres of an
average head: ``fx`` is arc length across the face (0 on the midline, + toward the subject's left, which
is +x), ``fy`` is height (0 at the base of the nose, + up). Features are *fixed* in these coordinates;
identities move them in 3-D with a smooth warp (see ``surface.py``). That is what makes landmarks fixed
UV points that land on the same feature for every identity, expression and topology.
"""

from __future__ import annotations

import numbers

import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from facejax.data.synthfaces._fields import sigmoid, smoothstep

__all__ = ["DOMAIN_MM", "FX_MAX", "FY_MIN", "FY_MAX", "uv_to_face", "face_to_uv", "EYE", "MOUTH_Y",
           "lid_upper", "lid_lower", "lip_line", "brow_weight", "eye_opening_weight", "mouth_seam_weight",
           "REGIONS", "regions", "face_region", "stable_weights"]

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


def face_region(uv) -> np.ndarray:
    """Vertices inside the face (the region a face rig animates) (V,) bool: |fx| < 70 mm, -90 < fy < 80 mm."""
    fx, fy = uv_to_face(np.asarray(uv))
    return (np.abs(fx) < 70) & (fy > -90) & (fy < 80)


# Weights toward stable skin for rigid stabilisation (facejax.geometry.stabilization); the measurements
# behind the regions are in that module's docstring.

def _bump(a, b):
    """Compactly supported C1 bump: 1 at (0, 0), exactly 0 outside the unit disc."""
    return jnp.maximum(1.0 - a * a - b * b, 0.0) ** 2


def stable_weights(uv: Float[Array, "V 2"] | None = None, *, fx: Float[Array, "V"] | None = None,
                   fy: Float[Array, "V"] | None = None, temples: float = 1.0, forehead: float = 0.1,
                   nose_bridge: float = 0.3, cheekbones: float = 0.1) -> Float[Array, "V"]:
    """Per-vertex weights (V,) >= 0 emphasising anatomically stable skin, for SynthFaceDB-like layouts.

    Give either ``uv`` (V, 2) of the SynthFaceDB layout, or its canonical face coordinates ``fx``, ``fy``
    (V,) in mm (``fx`` arc length across the face, 0 on the midline; ``fy`` height, 0 at the nose base,
    eyes at 30, brows ~43, mouth at -35), e.g. from another template mapped to that frame. Regions and
    their default weights (the measurements behind them are in :mod:`facejax.geometry.stabilization`):

    - ``temples``: temples and the side of the cranium above the ear line (|fx| >= 75..95, fy >= 20..35);
    - ``forehead``: the upper forehead (fy >= 60..70), low because it slides with the frontalis;
    - ``nose_bridge``: the nasion between the eyes (|fx| < 8, 23 < fy < 35);
    - ``cheekbones``: the upper zygoma (46 < |fx| < 70, 6 < fy < 22).

    Mouth, jaw, eyelids and brows are exactly zero. Ramps are smooth (C1), so weights are differentiable
    in the coordinates. Pass the result to :func:`facejax.geometry.stabilization.stabilize` as ``weights``.
    """
    if uv is not None:
        if fx is not None or fy is not None:
            raise ValueError("give either uv or fx/fy, not both")
        uv = jnp.asarray(uv)
        if uv.ndim != 2 or uv.shape[1] != 2:
            raise ValueError(f"uv must be (V, 2), got shape {uv.shape}")
        fx, fy = uv_to_face(uv.astype(jnp.float32) if not jnp.issubdtype(uv.dtype, jnp.floating) else uv)
    elif fx is None or fy is None:
        raise ValueError("give uv (V, 2) or both fx and fy (V,)")
    fx, fy = jnp.asarray(fx), jnp.asarray(fy)
    if fx.ndim != 1 or fx.shape != fy.shape:
        raise ValueError(f"fx and fy must be (V,) arrays of one shape, got {fx.shape} and {fy.shape}")
    for name, value in (("temples", temples), ("forehead", forehead), ("nose_bridge", nose_bridge),
                        ("cheekbones", cheekbones)):
        if not (isinstance(value, numbers.Real) and np.isfinite(value) and value >= 0):
            raise ValueError(f"{name} must be a finite number >= 0, got {value!r}")
    if not jnp.issubdtype(fx.dtype, jnp.floating):
        fx, fy = fx.astype(jnp.float32), fy.astype(jnp.float32)
    afx = jnp.abs(fx)
    side = smoothstep(75.0, 95.0, afx)
    w = temples * side * smoothstep(20.0, 35.0, fy)
    w += forehead * (1.0 - side) * smoothstep(60.0, 70.0, fy)
    w += nose_bridge * _bump(fx / 8.0, (fy - 29.0) / 6.0)
    w += cheekbones * _bump((afx - 58.0) / 12.0, (fy - 14.0) / 8.0)
    return w
