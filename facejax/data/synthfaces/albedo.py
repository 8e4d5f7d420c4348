"""Per-point diffuse albedo (linear RGB in [0, 1]): skin tone, lips, brows, eyes, freckles and moles,
plus expression-dependent redness (blood flow when cheeks lift, lips press or the brows strain)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from facejax.data.face_model import on_texels
from facejax.data.synthfaces import layout as L
from facejax.data.synthfaces import surface
from facejax.data.synthfaces._fields import gauss2, smoothstep
from facejax.data.synthfaces.expressions import INDEX, N_EXPRESSIONS, soft_clip

__all__ = ["albedo", "albedo_texture"]

_LIGHT, _DARK = jnp.array([0.62, 0.42, 0.33]), jnp.array([0.16, 0.085, 0.055])
_RED = jnp.array([0.09, -0.025, -0.02])
_HAIR = jnp.array([0.05, 0.035, 0.025])


def _marks(centres, radii, fx, fy):
    d2 = (fx[..., None] - centres[:, 0]) ** 2 + (fy[..., None] - centres[:, 1]) ** 2
    return jnp.sum(jnp.exp(-0.5 * d2 / jnp.maximum(radii, 1e-3) ** 2) * (radii > 0), -1)


def albedo(ident: dict, uv: Float[Array, "V 2"], b: Float[Array, "24"] | None = None) -> Float[Array, "V 3"]:
    """Albedo at UV points (V, 2) for blendweights ``b`` (24,) (neutral when None); (V, 3) linear RGB."""
    fx, fy = L.uv_to_face(uv)
    afx = jnp.abs(fx)
    skin = _LIGHT + ident["skin_tone"] * (_DARK - _LIGHT)
    skin = skin * (1.0 + 0.6 * (ident["redness"] - 0.5) * _RED / 0.09)
    col = jnp.broadcast_to(skin, fx.shape + (3,))
    cheeks = gauss2((afx - 40.0) / 14.0, (fy + 5.0) / 14.0)
    redness = 0.5 * ident["redness"] * cheeks + 0.25 * gauss2(fx / 8.0, (fy + 2.0) / 8.0)   # cheeks, nose tip
    if b is not None:
        w = soft_clip(b)
        redness += 0.8 * w[INDEX["smile"]] * cheeks + 0.6 * w[INDEX["cheek_puff"]] * cheeks
        redness += 0.5 * (w[INDEX["compress"]] + w[INDEX["brows_down"]]) * gauss2(fx / 40.0, (fy - 10.0) / 40.0)
        redness += 0.4 * w[INDEX["brows_up"]] * smoothstep(45.0, 60.0, fy)
    col = col + redness[..., None] * _RED * (1.0 - 0.6 * ident["skin_tone"])
    relief = surface.lip_relief(ident, fx, fy) / jnp.maximum(ident["lip_thickness"], 1e-3)
    lip = jnp.clip(relief / 3.0, 0.0, 1.0)
    col = col * (1.0 - 0.35 * lip[..., None]) + lip[..., None] * jnp.array([0.12, 0.0, 0.01]) * (1.0 - 0.7 * ident["skin_tone"])
    seam = L.mouth_seam_weight(fx, fy)
    col = col * (1.0 - 0.85 * seam[..., None])                                         # the mouth's inside
    brow = L.brow_weight(fx, fy)
    col = col + (0.8 * brow)[..., None] * (_HAIR - col)
    inside = L.eye_opening_weight(fx, fy)
    r_iris = jnp.hypot(afx - L.EYE[0], fy - L.EYE[1])
    iris_col = jnp.array([0.06, 0.03, 0.015]) + ident["iris"] * jnp.array([0.05, 0.12, 0.25])
    eye = jnp.where((r_iris < 5.5)[..., None], jnp.where((r_iris < 2.2)[..., None], 0.01, iris_col), jnp.array([0.7, 0.66, 0.62]))
    col = col + inside[..., None] * (eye - col)
    freckles = jnp.clip(_marks(ident["freckle_xy"], ident["freckle_r"], fx, fy) * ident["freckles"], 0.0, 1.0)
    moles = jnp.clip(_marks(ident["mole_xy"], ident["mole_r"], fx, fy), 0.0, 1.0)
    col = col * (1.0 - 0.35 * freckles[..., None]) * (1.0 - 0.75 * moles[..., None])
    return jnp.clip(col, 0.0, 1.0)


_albedo_jit = jax.jit(albedo)
_TEXTURE_CHUNK = 1 << 18     # UV points per albedo call: bounds the (points x 96 freckles) temporaries


def albedo_texture(ident: dict, res: int, b: Float[Array, "24"] | None = None) -> np.ndarray:
    """The continuous :func:`albedo` evaluated at the texel centres of a ``res x res`` UV texture:
    (res, res, 3) float32 numpy, linear RGB in [0, 1] (the ground-truth high-resolution albedo A_GT).

    Convention (the OBJ / OpenGL one of :func:`facejax.geometry.texture.sample_texture`): texel ``[i, j]``
    (row i, column j) has its centre at ``u = (j + 0.5) / res``, ``v = 1 - (i + 0.5) / res``, so row 0 is
    the top of the UV square (v near 1, the forehead) and the last row the neck. The UV square spans
    ``layout.DOMAIN_MM`` = 280 x 245 mm, so a texel is 280 / res mm wide and 245 / res mm tall
    (0.273 x 0.239 mm at 1024^2, 1.09 x 0.96 mm at 256^2): texels are not square in millimetres.
    Point sampling (no box filter): features narrower than a texel alias rather than blur.
    """
    if isinstance(res, bool) or not isinstance(res, (int, np.integer)) or res < 1:
        raise ValueError(f"res must be a positive int, got {res!r}")
    if b is not None:
        b = jnp.asarray(b, jnp.float32)
        if b.shape != (N_EXPRESSIONS,) or not bool(jnp.all(jnp.isfinite(b))):
            raise ValueError(f"b must be finite ({N_EXPRESSIONS},) blendweights, got shape {b.shape}")
    return on_texels(lambda uv: _albedo_jit(ident, jnp.asarray(uv), b), res, _TEXTURE_CHUNK)
