"""The neutral face surface of an identity, as a function of UV.

``P0(uv) = B(W(fx, fy)) + d(fx, fy) * n_B`` where ``(fx, fy)`` are the canonical coordinates of ``uv``
(``layout.py``), ``W`` is the identity's smooth warp (moves eyes, mouth, nose tip, lower face), ``B`` a
base head (elliptic cross-sections blending into a neck), ``n_B`` its unit normal and ``d`` a depth field
of features (sockets, nose, lips, chin, cheekbones, a random residual) that stay fixed in UV.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
from jaxtyping import Array, Float

from facejax.data.synthfaces import layout as L
from facejax.data.synthfaces._fields import gauss, gauss2, segment_distance, sigmoid, smoothstep

__all__ = ["Neutral", "neutral", "neutral_points", "depth_field", "lip_relief", "nasolabial_groove",
           "skin_thickness", "skull"]

_R_CANON = 75.0  # canonical head half-width: arc length fx maps to the angle fx / _R_CANON


class Neutral(NamedTuple):
    """A neutral face sampled at V UV points: ``points`` (V, 3) mm, ``normals`` (V, 3) unit normals of the
    base head (the direction expression depth offsets act along), ``fx``/``fy`` (V,) canonical mm."""
    points: jax.Array
    normals: jax.Array
    fx: jax.Array
    fy: jax.Array


def _warp(ident, fx, fy):
    gx = (fx + ident["eye_spacing"] * jnp.tanh(fx / 18.0) * gauss((fy - 30.0) / 20.0)
          + ident["mouth_width"] * (fx / 25.0) * gauss2(fx / 28.0, (fy + 36.0) / 14.0))
    gy = (fy - ident["lower_face"] * smoothstep(20.0, -70.0, fy)
          - ident["nose_length"] * gauss(fx / 20.0) * gauss((fy + 2.0) / 14.0))
    return gx, gy


def _base(ident, g):
    """Base head point for warped coordinates ``g = (gx, gy)``: (..., 2) -> (..., 3)."""
    y = g[..., 1] * ident["height_scale"]
    theta = g[..., 0] / _R_CANON
    r = (y - 15.0) / ident["head_height"]
    e = jnp.sqrt(jnp.clip(1.0 - r * r, 0.05, 1.0))
    a_face = ident["head_width"] * e * (1.0 - (1.0 - ident["jaw_width"]) * smoothstep(10.0, -75.0, y))
    c_face = ident["head_depth"] * e
    s = smoothstep(-82.0, -112.0, y)   # face -> neck
    a = a_face + s * (ident["neck_radius"] - a_face)
    c = c_face + s * (0.95 * ident["neck_radius"] - c_face)
    zc = -22.0 * s
    return jnp.stack([a * jnp.sin(theta), y, zc + c * jnp.cos(theta)], -1)


def _base_and_normal(ident, gx, gy):
    g = jnp.stack([gx, gy], -1)
    f = lambda gg: _base(ident, gg)
    p, du = jax.jvp(f, (g,), (jnp.stack([jnp.ones_like(gx), jnp.zeros_like(gy)], -1),))
    _, dv = jax.jvp(f, (g,), (jnp.stack([jnp.zeros_like(gx), jnp.ones_like(gy)], -1),))
    n = jnp.cross(du, dv)
    return p, n / jnp.linalg.norm(n, axis=-1, keepdims=True)


def lip_relief(ident, fx, fy):
    """Height (mm) of the lips' red part over the surrounding skin."""
    ym = L.lip_line(fx)
    h = jnp.exp(-((fx / L.MOUTH_HALF_WIDTH) ** 4))
    bow = 0.8 * gauss((jnp.abs(fx) - 5.0) / 3.0)       # Cupid's bow peaks beside the philtrum
    upper = 4.0 * jnp.exp(-(((fy - ym - 4.0 - bow) / 2.8) ** 2))
    lower = 5.0 * jnp.exp(-(((fy - ym + 4.5) / 3.2) ** 2))
    return ident["lip_thickness"] * (upper + lower) * h


def nasolabial_groove(ident, fx, fy):
    """0..1 mask of the nasolabial fold (nose wing to mouth corner)."""
    d, t = segment_distance(jnp.abs(fx), fy, 14.0 * ident["nose_width"], -8.0, 29.0, -40.0)
    return jnp.exp(-((d / 3.0) ** 2)) * smoothstep(0.0, 0.15, t)


def _eye_depth(ident, fx, fy):
    afx = jnp.abs(fx)
    eh = jnp.exp(-(((afx - L.EYE[0]) / 15.0) ** 4))
    socket = -ident["eye_depth"] * gauss2((afx - L.EYE[0]) / 13.0, (fy - 29.0) / 10.0)
    ball = 0.55 * ident["eye_depth"] * gauss2((afx - L.EYE[0]) / 8.5, (fy - L.EYE[1]) / 7.0)
    crease = 1.0 * jnp.exp(-(((fy - L.lid_upper(fx) - 3.0) / 1.6) ** 2)) * eh
    inside = sigmoid((L.lid_upper(fx) - fy) / 0.5) * sigmoid((fy - L.lid_lower(fx)) / 0.5)
    inside = inside * jnp.exp(-(((afx - L.EYE[0]) / L.EYE_HALF_WIDTH) ** 8))
    return socket + ball + crease - 0.8 * inside


def _nose_depth(ident, fx, fy):
    w = ident["nose_width"]
    t = jnp.clip((32.0 - fy) / 37.0, 0.0, 1.0)          # 0 at the nasion, 1 at the tip
    bridge = 0.25 * ident["nose_bridge"]
    height = ident["nose_projection"] * (bridge + (1.0 - bridge) * t ** 1.5)
    height = height * smoothstep(44.0, 30.0, fy) * sigmoid((fy + 11.0) / 2.0)
    ridge = height * gauss(fx / (w * (5.5 + 4.5 * t)))
    tip = 4.0 * gauss2(fx / (6.5 * w), (fy + 3.0) / 5.5)
    alae = 6.0 * gauss2((jnp.abs(fx) - 13.5 * w) / 4.5, (fy + 9.0) / 4.5)
    return ridge + tip + alae


def depth_field(ident, fx, fy):
    """Depth offset (mm) of all neutral features along the base normal; fixed in canonical coordinates."""
    afx = jnp.abs(fx)
    d = _eye_depth(ident, fx, fy) + _nose_depth(ident, fx, fy)
    d += ident["brow_ridge"] * jnp.exp(-(((fy - 43.0) / 6.0) ** 2)) * jnp.exp(-((fx / 48.0) ** 4))
    d += ident["cheekbones"] * gauss2((afx - 50.0) / 14.0, (fy - 10.0) / 11.0)
    d += ident["cheek_fat"] * gauss2((afx - 42.0) / 18.0, (fy + 25.0) / 18.0)
    d -= (1.0 + 0.8 * ident["wrinkle_depth"]) * nasolabial_groove(ident, fx, fy)
    d += 6.0 * gauss2(fx / 26.0, (fy + 36.0) / 16.0)                 # the dental arch under the lips
    d += lip_relief(ident, fx, fy)
    h = jnp.exp(-((fx / L.MOUTH_HALF_WIDTH) ** 4))
    d -= 2.0 * jnp.exp(-(((fy - L.lip_line(fx)) / 0.9) ** 2)) * h      # lip seam
    d -= 1.0 * gauss2(fx / 2.5, (fy + 24.0) / 5.0)                     # philtrum
    d -= 2.5 * jnp.exp(-(((fy + 50.0) / 3.5) ** 2)) * jnp.exp(-((fx / 18.0) ** 2))   # mentolabial sulcus
    d += ident["chin"] * gauss2(fx / 15.0, (fy + 66.0) / 10.0)
    diff = jnp.stack([fx, fy], -1)[..., None, :] - ident["residual_xy"]
    d += jnp.sum(ident["residual_amp"] * jnp.exp(-0.5 * jnp.sum(diff * diff, -1) / ident["residual_sigma"] ** 2), -1)
    return d


def neutral(ident: dict, uv: Float[Array, "V 2"]) -> Neutral:
    """The identity's neutral face at UV points ``uv`` (V, 2); see :class:`Neutral`."""
    fx, fy = L.uv_to_face(uv)
    gx, gy = _warp(ident, fx, fy)
    base, n = _base_and_normal(ident, gx, gy)
    return Neutral(base + depth_field(ident, fx, fy)[..., None] * n, n, fx, fy)


def neutral_points(ident: dict, uv: Float[Array, "V 2"]) -> Float[Array, "V 3"]:
    return neutral(ident, uv).points


def skin_thickness(ident: dict, uv: Float[Array, "V 2"]) -> Float[Array, "V"]:
    """Soft-tissue thickness (mm) between skin and bone: thin over forehead (~5) and nose bridge (~3),
    thick over the cheeks (~18); the nose cartilage and lips count as soft tissue."""
    fx, fy = L.uv_to_face(uv)
    afx = jnp.abs(fx)
    t = 11.0 + 7.0 * gauss2((afx - 45.0) / 18.0, (fy + 15.0) / 20.0) + ident["cheek_fat"] * gauss2(
        (afx - 42.0) / 18.0, (fy + 25.0) / 18.0)
    t -= 6.0 * smoothstep(38.0, 55.0, fy) * jnp.exp(-((fx / 60.0) ** 4))           # forehead
    bridge = gauss2(fx / 6.0, (fy - 22.0) / 9.0)
    t = t * (1.0 - bridge) + 3.0 * bridge                                          # nose bridge
    t += 0.85 * jnp.where(fy < 18.0, _nose_depth(ident, fx, fy), 0.0)             # cartilage: no bone
    t += lip_relief(ident, fx, fy) + 9.0 * gauss2(fx / 28.0, (fy + 36.0) / 18.0) * 0.3
    return jnp.maximum(t, 2.0)


def skull(ident: dict, uv: Float[Array, "V 2"]) -> Float[Array, "V 3"]:
    """Skull surface under the neutral face: the skin pushed inward by :func:`skin_thickness` along the
    true surface normal (mm). Defined on the whole domain; below the jaw it stands for the neck's core."""
    def point(q):
        return neutral_points(ident, q[None])[0]
    jac = jax.vmap(jax.jacfwd(point))(uv)                  # (V, 3, 2)
    n = jnp.cross(jac[..., 0], jac[..., 1])
    n = n / jnp.linalg.norm(n, axis=-1, keepdims=True)
    return neutral_points(ident, uv) - skin_thickness(ident, uv)[..., None] * n
