"""The 24 named expressions as geometric operators on a neutral face.

Expressions are not stored offsets: each is an operator driven by one blendweight, applied in a fixed
order (depth changes, lip and cheek motion, the jaw, then brows and eyelids). The jaw rotates about an
identity-specific hinge with smooth skinning weights, the mouth corners travel around the face on arcs,
eyelids rotate over the eyeball, and wrinkles appear with identity-specific depth. Because later
operators rotate what earlier ones moved, combinations compose non-additively. ``b[0]`` (neutral) has no
operator: the neutral is the face with every other weight at zero.
"""

from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp
from jaxtyping import Array, Float

from facejax.data.synthfaces import layout as L
from facejax.data.synthfaces import surface
from facejax.data.synthfaces._fields import gauss, gauss2, rotate, sigmoid, smoothstep

__all__ = ["EXPRESSIONS", "N_EXPRESSIONS", "INDEX", "Rig", "rig", "soft_clip", "deform", "one_hot",
           "JawPose", "jaw_pose", "move_jaw", "jaw_weight"]

EXPRESSIONS = (
    "neutral", "jaw_open", "smile", "kiss", "funnel", "mouth_left", "mouth_right", "stretch_wide",
    "compress", "cheek_puff", "brows_up", "brows_down", "eyes_closed_left", "eyes_closed_right",
    "sneer", "chin_raise", "lip_roll", "jaw_left", "jaw_right", "jaw_forward", "upper_lip_raise",
    "lower_lip_depress", "frown", "eyes_wide",
)
N_EXPRESSIONS = len(EXPRESSIONS)
INDEX = {name: i for i, name in enumerate(EXPRESSIONS)}
_DEG = jnp.pi / 180.0
_X, _Y = jnp.array([1.0, 0.0, 0.0]), jnp.array([0.0, 1.0, 0.0])
EYEBALL_RADIUS = 12.0


class Rig(NamedTuple):
    """Identity-specific pivots (mm): jaw ``hinge`` point and unit ``hinge_axis``, ``head_centre``,
    ``eye_centres`` (2, 3) for the subject's left (+x) and right eye, ``mouth_centre``."""
    hinge: jnp.ndarray
    hinge_axis: jnp.ndarray
    head_centre: jnp.ndarray
    eye_centres: jnp.ndarray
    mouth_centre: jnp.ndarray


def one_hot(name: str) -> jnp.ndarray:
    """The (24,) blendweight vector of one named expression."""
    if name not in INDEX:
        raise ValueError(f"unknown expression {name!r}; expected one of {EXPRESSIONS}")
    return jnp.zeros(N_EXPRESSIONS).at[INDEX[name]].set(1.0)


def rig(ident: dict) -> Rig:
    """Pivots of an identity, found by evaluating its neutral face at fixed canonical points."""
    pts = jnp.stack([L.face_to_uv(L.EYE[0], L.EYE[1]), L.face_to_uv(-L.EYE[0], L.EYE[1]),
                     L.face_to_uv(0.0, L.MOUTH_Y)])
    nt = surface.neutral(ident, pts)
    eyes = nt.points[:2] - EYEBALL_RADIUS * nt.normals[:2]
    hs = ident["height_scale"]
    hinge = jnp.array([0.0, -8.0, 5.0]) * jnp.array([1.0, hs, 1.0]) + ident["hinge"]
    ty, tz = ident["hinge_tilt"][0], ident["hinge_tilt"][1]
    axis = jnp.array([jnp.cos(ty) * jnp.cos(tz), jnp.sin(tz), -jnp.sin(ty)])
    return Rig(hinge, axis / jnp.linalg.norm(axis), jnp.array([0.0, 10.0 * hs, -25.0]), eyes, nt.points[2])


def soft_clip(b):
    """Identity on [0, 1]; outside, saturates smoothly (C1) at -0.3 and 1.3 so wild weights degrade
    gracefully instead of tearing the surface."""
    hi = 1.0 + 0.3 * jnp.tanh((b - 1.0) / 0.3)
    lo = 0.3 * jnp.tanh(b / 0.3)
    return jnp.where(b > 1.0, hi, jnp.where(b < 0.0, lo, b))


def jaw_weight(fx, fy):
    """Skinning weight of the jaw: 1 on the lower lip and chin, 0 above the lip line, blending smoothly
    along a line that rises from the mouth corners to the hinge; the lower neck and the skin behind the
    jaw's angle stay put (fading them over a wide band keeps the under-jaw from folding as it opens)."""
    afx = jnp.abs(fx)
    boundary = L.lip_line(jnp.clip(fx, -L.MOUTH_HALF_WIDTH, L.MOUTH_HALF_WIDTH)) + 28.0 * smoothstep(23.0, 105.0, afx)
    width = 0.4 + 8.0 * smoothstep(18.0, 45.0, afx)
    return sigmoid((boundary - fy) / width) * (1.0 - smoothstep(-80.0, -140.0, fy)) * smoothstep(115.0, 60.0, afx)


def _early(x):
    """Fast onset, slow finish; 1 at 1, monotonic on the soft-clipped range [-0.3, 1.3]."""
    return x * (1.6 - 0.6 * x)


def _late(x):
    """Slow onset (x |x|): parts of an expression that only appear as it gets strong."""
    return x * jnp.abs(x)


class JawPose(NamedTuple):
    """How far the mandible moves: ``opening`` (unitless, 1 = a full jaw_open), ``drop`` and ``yaw``
    (radians about the hinge axis and the vertical), ``lift`` and ``slide`` (mm along y and z)."""
    opening: jnp.ndarray
    drop: jnp.ndarray
    yaw: jnp.ndarray
    lift: jnp.ndarray
    slide: jnp.ndarray


def jaw_pose(ident: dict, b: Float[Array, "24"]) -> JawPose:
    """The mandible's motion for blendweights ``b``: it rotates about the hinge first and the condyle
    slides forward in the second half of a wide opening, so the chin drops more than it swings back;
    some people drop the jaw a little as they move it sideways."""
    w = soft_clip(b) * ident["expr_gain"]
    st = ident["expr_style"]
    i = INDEX
    smile_open = smoothstep(0.6, 1.0, soft_clip(b[i["smile"]]))
    opening = (_early(w[i["jaw_open"]]) * (1.15 - 0.3 * st[i["jaw_open"]]) + 0.25 * smile_open
               + 0.2 * w[i["funnel"]] + 0.08 * w[i["kiss"]])
    drop = (st[i["jaw_left"]] * w[i["jaw_left"]] + st[i["jaw_right"]] * w[i["jaw_right"]]) * 4.0 * _DEG
    yaw = (w[i["jaw_left"]] - w[i["jaw_right"]]) * 7.0 * _DEG
    lift = w[i["jaw_forward"]] * (st[i["jaw_forward"]] - 0.5) * 6.0
    slide = 5.0 * w[i["jaw_forward"]] + (6.0 + 8.0 * st[i["jaw_open"]]) * _late(jnp.clip(opening, -0.3, 1.3))
    return JawPose(opening, drop, yaw, lift, slide)


def move_jaw(points: Float[Array, "V 3"], r: Rig, pose: JawPose, weight: Float[Array, "V"]) -> Float[Array, "V 3"]:
    """Move ``points`` with the mandible, each by its skinning ``weight`` (1 = fully with the jaw)."""
    p = rotate(points, r.hinge, r.hinge_axis, (pose.opening * 21.0 * _DEG + pose.drop) * weight)
    p = rotate(p, r.hinge, _Y, pose.yaw * weight)
    return p + weight[:, None] * jnp.stack([0.0 * pose.lift, pose.lift, pose.slide])


_RIGID = ("jaw_open", "jaw_left", "jaw_right", "jaw_forward", "eyes_closed_left", "eyes_closed_right")


def deform(ident: dict, nt: surface.Neutral, b: Float[Array, "24"], r: Rig | None = None
           ) -> Float[Array, "V 3"]:
    """Apply blendweights ``b`` (24,) to a neutral face ``nt`` (V points); returns (V, 3) mm.

    Each expression's weight is soft-clipped, scaled by the identity's gain and, for soft tissue, by
    its left/right imbalance. Sub-motions follow their own response curves (a smile lifts the mouth
    corners early and the cheeks late; the jaw rotates first and slides later), the identity's style
    mixes them, and antagonistic or mechanically coupled expressions interact (a puffed cheek needs a
    closed mouth, a kiss resists a smile's widening, an open jaw stretches the lips thin).
    """
    r = rig(ident) if r is None else r
    fx, fy, p, n = nt.fx, nt.fy, nt.points, nt.normals
    w = soft_clip(b) * ident["expr_gain"]
    tilt = jnp.tanh(fx / 20.0)
    e, st = {}, {}
    for i, name in enumerate(EXPRESSIONS):
        e[name] = w[i] if name in _RIGID else w[i] * (1.0 + ident["expr_asym"][i] * tilt)
        st[name] = ident["expr_style"][i]
    afx, sgn = jnp.abs(fx), jnp.tanh(fx / 4.0)
    ym = L.lip_line(jnp.clip(fx, -30.0, 30.0))
    hm = jnp.exp(-((fx / L.MOUTH_HALF_WIDTH) ** 4))
    upper = sigmoid((fy - ym) / 0.4)
    lower = 1.0 - upper
    lips = hm * jnp.exp(-(((fy - ym) / 9.0) ** 2))
    corner = gauss2((afx - 22.0) / 11.0, (fy - ym) / 11.0)
    cheek = gauss2((afx - 38.0) / 13.0, (fy - 2.0) / 11.0)
    wd = ident["wrinkle_depth"]
    relief = surface.lip_relief(ident, fx, fy)
    smile_open = smoothstep(0.6, 1.0, soft_clip(b[INDEX["smile"]]))   # a big smile parts the lips
    pose = jaw_pose(ident, b)
    jaw = pose.opening
    opening = jnp.clip(jaw + 0.1 * smile_open + 0.05 * e["funnel"] + 0.3 * e["upper_lip_raise"]
                       + 0.3 * e["lower_lip_depress"], 0.0, 1.3)
    closed = jnp.clip(1.0 - opening, 0.0, 1.0)

    # 1. Depth changes along the base normal: bulges, flattening and wrinkles.
    dd = 10.0 * _late(e["cheek_puff"]) * closed * gauss2((afx - 36.0) / 15.0, (fy + 28.0) / 15.0)
    dd -= e["compress"] * (1.0 - 0.8 * opening) * (0.5 * relief + lips)
    dd -= (0.6 * e["lip_roll"] + 0.35 * opening) * relief
    dd += 0.3 * e["kiss"] * relief - 0.3 * e["stretch_wide"] * relief
    dd += 1.5 * _late(e["stretch_wide"]) * (0.5 + 0.5 * jnp.cos(2 * jnp.pi * (afx - 12.0) / 16.0)) * \
        gauss((fy + 112.0) / 14.0) * gauss(fx / 45.0)                                          # platysma bands
    dd -= wd * _late(e["brows_up"]) * (0.5 + st["brows_up"]) * (0.5 - 0.5 * jnp.cos(2 * jnp.pi * (fy - 52.0) / 8.5)) * \
        smoothstep(48.0, 56.0, fy) * smoothstep(90.0, 80.0, fy) * jnp.exp(-((fx / 45.0) ** 4))  # forehead lines
    dd -= 1.3 * wd * _late(e["brows_down"]) * (0.5 - 0.5 * jnp.cos(2 * jnp.pi * fx / 7.0)) * gauss2(fx / 9.0, (fy - 40.0) / 7.0)
    squeeze = (0.5 + st["smile"]) * smoothstep(0.3, 1.0, e["smile"]) + 0.6 * (
        e["eyes_closed_left"] * (fx > 0) + e["eyes_closed_right"] * (fx < 0))
    psi = jnp.arctan2(fy - 30.0, afx - 44.0)
    dd -= 0.8 * wd * squeeze * (0.5 - 0.5 * jnp.cos(9.0 * psi)) * gauss2((afx - 52.0) / 6.0, (fy - 28.0) / 8.0) \
        * smoothstep(45.0, 50.0, afx)                                                          # crow's feet
    dd -= wd * _late(e["sneer"]) * (0.5 - 0.5 * jnp.cos(2 * jnp.pi * (fy - 18.0) / 4.0)) * gauss2(fx / 8.0, (fy - 18.0) / 6.0)
    dd += e["chin_raise"] * (2.5 * gauss2(fx / 14.0, (fy + 62.0) / 9.0) - 0.8 * wd * (
        0.5 - 0.5 * jnp.cos(0.9 * fx) * jnp.cos(0.8 * fy)) * gauss2(fx / 12.0, (fy + 64.0) / 8.0))
    cheek_lift = _late(e["smile"]) * (0.6 + 0.8 * st["smile"])
    dd += 3.5 * cheek_lift * cheek - 2.5 * _late(e["smile"]) * surface.nasolabial_groove(ident, fx, fy)
    dd -= 16.0 * opening * jnp.exp(-(((fy - ym) / 2.5) ** 2)) * hm                             # into the mouth
    p = p + dd[:, None] * n

    # 2. Lips and cheeks: translations in the face, then arcs around the head.
    mc = r.mouth_centre
    pucker = gauss2(fx / 20.0, (fy - ym) / 11.0)
    rel = p - mc
    lipband = hm * jnp.exp(-(((fy - ym) / 8.0) ** 2))
    contract = _late(e["kiss"]) * (1.0 - 0.5 * e["smile"]) * pucker
    d = jnp.stack([-0.45 * contract * rel[:, 0], -0.3 * contract * rel[:, 1], 11.0 * _early(e["kiss"]) * pucker], -1)
    d += (e["funnel"] * pucker)[:, None] * jnp.stack([-0.25 * rel[:, 0], 0 * fx, jnp.full_like(fx, 8.0)], -1)
    d += (_late(e["funnel"]) * 3.5 * (upper - lower) * lipband)[:, None] * _Y
    d += (e["compress"] * closed * lips)[:, None] * jnp.stack([0 * fx, -1.8 * upper + 1.8 * lower, -jnp.ones_like(fx)], -1)
    d += (e["upper_lip_raise"] * gauss2(fx / 18.0, (fy - ym - 8.0) / 9.0) * upper)[:, None] * jnp.array([0.0, 5.5, 1.5])
    d += (_late(e["lower_lip_depress"]) * gauss2(fx / 18.0, (fy - ym + 8.0) / 9.0) * lower)[:, None] * jnp.array([0.0, -6.0, 2.0])
    d += (_late(e["sneer"]) * gauss2((afx - 13.0) / 7.0, (fy + 14.0) / 9.0))[:, None] * jnp.array([0.0, 4.5, 0.5])
    chin_dir = jnp.array([0.0, 4.0 * (1.4 - 0.8 * st["chin_raise"]), 3.0 * (0.4 + 1.2 * st["chin_raise"])])
    d += (_early(e["chin_raise"]) * gauss2(fx / 16.0, (fy + 60.0) / 12.0))[:, None] * chin_dir
    d += (e["chin_raise"] * closed * gauss2(fx / 18.0, (fy - ym + 6.0) / 5.0) * lower)[:, None] * jnp.array([0.0, 2.5, 3.0])
    d += (e["frown"] * corner)[:, None] * jnp.array([0.0, -5.0, -1.0])
    stretch = gauss2((afx - 21.0) / 12.0, (fy - ym) / 12.0)
    d += (_early(e["stretch_wide"]) * stretch)[:, None] * jnp.stack([4.0 * sgn, 0 * fx, -2.0 * jnp.ones_like(fx)], -1)
    d += (_late(e["stretch_wide"]) * stretch * -3.5)[:, None] * _Y
    lift = _early(e["smile"]) * (1.2 - 0.4 * st["smile"]) * (1.0 - 0.3 * e["jaw_open"]) * 6.5 * corner
    lift += 3.5 * cheek_lift * cheek + 3.0 * smile_open * upper * hm * gauss((fy - ym) / 8.0)
    d += lift[:, None] * _Y
    p = p + d
    shift = _early(e["mouth_left"]) - _early(e["mouth_right"])
    mouth_area = gauss2(fx / (28.0 + 16.0 * st["mouth_left"]), (fy + 38.0) / (16.0 + 8.0 * st["mouth_right"]))
    # how far the mouth slides, and whether it drags the lower or the upper lip more, is personal
    p = p + (mouth_area * jnp.abs(shift) * (st["mouth_left"] - 0.5) * 6.0 * (lower - 0.5))[:, None] * _Y
    side = mouth_area * shift * 10.0 * _DEG
    widen = 5.0 * e["smile"] * (1.0 - 0.6 * e["kiss"]) + 4.0 * e["stretch_wide"] + 4.0 * e["smile"] * e["jaw_open"]
    side += sgn * gauss2((afx - 22.0) / 13.0, (fy - ym) / 13.0) * widen * _DEG
    p = rotate(p, r.head_centre, _Y, side)
    roll = e["lip_roll"] * lipband * (-50.0 * upper + 45.0 * lower) * _DEG
    p = rotate(p, mc - jnp.array([0.0, 0.0, 5.0]), _X, roll)

    # 3. The jaw (see jaw_pose). Lip seal: expressions that need the lips together (pressing, rolling,
    # puffing, pouting) keep the lower lip with the upper one as the jaw opens, and pull the upper lip
    # down to meet it.
    seal = jnp.clip(e["compress"] + e["lip_roll"] + e["cheek_puff"] + 0.6 * e["chin_raise"] + 0.5 * e["kiss"], 0.0, 1.0)
    lower_lip = lower * jnp.exp(-((fx / 30.0) ** 2)) * smoothstep(-26.0, -4.0, fy - ym)
    upper_lip = upper * hm * smoothstep(14.0, 4.0, fy - ym)
    p = p + (-0.35 * 21.0 * _DEG * 80.0 * seal * jaw * upper_lip)[:, None] * _Y
    p = move_jaw(p, r, pose, jaw_weight(fx, fy) * (1.0 - 0.65 * seal * lower_lip))

    # 4. Brows (arcs over the forehead) and eyelids (rotations about each eyeball's centre).
    brow_up = smoothstep(31.0, 40.0, fy) * (1.0 - 0.6 * smoothstep(50.0, 90.0, fy)) * jnp.exp(-((fx / 58.0) ** 4))
    brow_down = gauss((fy - 43.0) / 9.0) * smoothstep(30.0, 38.0, fy) * jnp.exp(-((fx / 55.0) ** 4))
    inner = gauss2((afx - 16.0) / 10.0, (fy - 42.0) / 8.0)
    worry = e["brows_up"] * e["brows_down"] * inner          # both together lift the inner brows
    frontalis = e["brows_up"] + 0.5 * st["eyes_wide"] * e["eyes_wide"]
    p = rotate(p, r.head_centre, _X, (-5.0 * frontalis * brow_up
                                      + 3.5 * (1.4 - 0.8 * st["brows_down"]) * _early(e["brows_down"]) * brow_down
                                      - 6.0 * worry) * _DEG)
    p = p + (-3.0 * (0.4 + 1.2 * st["brows_down"]) * e["brows_down"] * jnp.tanh(fx / 5.0) * inner)[:, None] * _X
    up, low = L.lid_upper(fx), L.lid_lower(fx)
    gap = jnp.maximum(up - low, 0.3)
    lid = jnp.where(fy >= up, smoothstep(up + 7.0, up + 1.5, fy), jnp.clip((fy - low) / gap, 0.0, 1.0))
    eh = jnp.exp(-(((afx - L.EYE[0]) / 15.0) ** 4))
    below = smoothstep(low - 8.0, low - 1.0, fy) * (fy < low)
    for k, (name, s) in enumerate((("eyes_closed_left", 1.0), ("eyes_closed_right", -1.0))):
        sel = sigmoid(s * fx / 2.0) * eh
        close = (1.0 - st[name]) * e[name] + st[name] * _late(e[name])
        angle = close * (up - low) / EYEBALL_RADIUS * lid - (0.12 * e[name] + 0.15 * e[name] * e["smile"]) * below
        angle -= _early(e["eyes_wide"]) * 0.25 * (1.3 - 0.6 * st["eyes_wide"]) * lid * (fy >= up - 0.5 * gap)
        p = rotate(p, r.eye_centres[k], _X, angle * sel)
    return p
