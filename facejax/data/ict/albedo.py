"""A procedural albedo for the ICT head, in the character of SynthFaceDB's (:mod:`facejax.data.synthfaces.albedo`:
the same skin-tone range, redness, lips, brows, dark mouth inside, freckles, moles and expression
redness, so renders of the two models are comparable), placed from the ICT head's own anatomy: its
iBUG-68 landmarks, its parts and the neutral mesh.

Two halves:

- :func:`fields` (host-side numpy, once per model): identity-independent per-vertex :class:`Fields`
  for all 26,719 vertices: frontal face coordinates ``xy`` and smooth masks (lips, brows, the mouth's
  inside, cheeks, nose tip, forehead, glabella, around the lips, scalp, ...). The model interpolates them
  at its UV points (they are smooth over the skin: a per-vertex array interpolates cleanly), so the
  albedo follows the features through any expression and identity.
- :func:`sample_params` and :func:`albedo` (JAX, jittable, vmappable over keys and parameters): an
  identity's appearance and the linear-RGB albedo at ``n`` points given their fields.

    from facejax.data.ict import facekit, albedo as ia
    kit = facekit.load()
    f = ia.fields(kit)                                  # (V,) arrays, ~1 s
    params = ia.sample_params(jax.random.PRNGKey(0))
    skin = f.take(facekit.part_vertices("skin"))
    rgb = ia.albedo(params, skin)                       # (14062, 3) neutral
    b = jnp.zeros(53).at[kit.expression_names.index("mouthSmile_L")].set(1.0)
    rgb_smile = ia.albedo(params, skin, b)              # the left cheek flushes
    rgb_all = ia.vertex_albedo(params, f, b)            # (V, 3): skin plus eyes, teeth, mouth, lashes

Coordinates: ``xy`` are the neutral's x (+ toward the subject's left) and y (up) in mm, with the origin
at the midpoint of the inner eye corners (landmarks 39 and 42). On the ICT neutral the eye centres sit at
y = 2.4, the brows' upper edges (landmarks 17-26) at 20-30, the nose tip (30) at -28.5, the lip line at
-66 and the chin (8) at -108.

Where SynthFaceDB's layout puts a feature at fixed canonical millimetres, this module derives it from
the ICT landmarks: lips from the outer (48-59) and inner (60-67) contours, brows from 17-26 (the
iBUG points trace a brow's upper edge: the band hangs below them), cheeks below the eyes between the
nose tip and the nose base (as SynthFaceDB's: 54 % of the way from the eyes to the mouth), the mouth's
inside from the ``mouth_socket`` part and the inner lip behind the contact line.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import scipy.sparse as sp
from jaxtyping import Array, Float
from scipy.sparse.csgraph import connected_components

from facejax.data import formats
from facejax.data.ict import facekit
from facejax.data.synthfaces.expressions import soft_clip

__all__ = ["Fields", "fields", "smoothstep", "sample_params", "albedo", "vertex_albedo", "iris_colour", "PART_ALBEDO",
           "EXPRESSION_NAMES", "N_FRECKLES", "N_MOLES", "FRECKLE_BOX", "MOLE_BOX", "IRIS_MM", "PUPIL_MM"]

N_FRECKLES, N_MOLES = 96, 5                 # as SynthFaceDB
# Boxes (x_min, y_min), (x_max, y_max) in face-xy mm where marks are scattered: SynthFaceDB's boxes
# (freckles |fx| < 60, -30 < fy < 50; moles |fx| < 70, -90 < fy < 70) carried to the ICT face: freckles
# from the upper lip to above the brows across nose and cheeks, moles from the upper neck to the forehead
FRECKLE_BOX = ((-58.0, -58.0), (58.0, 35.0))
MOLE_BOX = ((-65.0, -125.0), (65.0, 60.0))
IRIS_MM, PUPIL_MM = 5.5, 2.2                # radii, as SynthFaceDB's albedo

# The ICT model's 53 expression shapes in file order (facekit.load().expression_names)
EXPRESSION_NAMES = (
    "browDown_L", "browDown_R", "browInnerUp_L", "browInnerUp_R", "browOuterUp_L", "browOuterUp_R",
    "cheekPuff_L", "cheekPuff_R", "cheekSquint_L", "cheekSquint_R", "eyeBlink_L", "eyeBlink_R",
    "eyeLookDown_L", "eyeLookDown_R", "eyeLookIn_L", "eyeLookIn_R", "eyeLookOut_L", "eyeLookOut_R",
    "eyeLookUp_L", "eyeLookUp_R", "eyeSquint_L", "eyeSquint_R", "eyeWide_L", "eyeWide_R", "jawForward",
    "jawLeft", "jawOpen", "jawRight", "mouthClose", "mouthDimple_L", "mouthDimple_R", "mouthFrown_L",
    "mouthFrown_R", "mouthFunnel", "mouthLeft", "mouthLowerDown_L", "mouthLowerDown_R", "mouthPress_L",
    "mouthPress_R", "mouthPucker", "mouthRight", "mouthRollLower", "mouthRollUpper", "mouthShrugLower",
    "mouthShrugUpper", "mouthSmile_L", "mouthSmile_R", "mouthStretch_L", "mouthStretch_R", "mouthUpperUp_L",
    "mouthUpperUp_R", "noseSneer_L", "noseSneer_R",
)

# SynthFaceDB's skin colours (linear RGB): light and dark ends of the tone range, the redness direction,
# brow hair, lip red
_LIGHT, _DARK = np.array([0.62, 0.42, 0.33]), np.array([0.16, 0.085, 0.055])
_RED = np.array([0.09, -0.025, -0.02])
_HAIR = np.array([0.05, 0.035, 0.025])
_LIP = np.array([0.12, 0.0, 0.01])
# The lips' darkening per channel: SynthFaceDB's 35 % on average (in luminance), less in red, so the lips
# stay redder (R - G) than flushed cheeks for every skin tone
_LIP_SHADE = np.array([0.25, 0.42, 0.38])
_LINING = np.array([0.42, 0.16, 0.14])      # conjunctiva / caruncle (the synth head's eye lining)

# Constant albedos of the non-skin parts, linear RGB. Values from SynthFaceDB's albedo (sclera, pupil,
# brow hair for the lashes) and the synth head's eyes and mouth (teeth, gums, tongue, lining).
# lacrimal_fluid and eye_occlusion are ICT's overlay meshes: the tear meniscus (a clear film: render it
# as a dielectric or semi-transparent; this is what it shows over the sclera) and a shadow shell meant
# to darken the eye's corners when drawn with partial opacity.
PART_ALBEDO = {
    "sclera": (0.70, 0.66, 0.62),
    "iris": (0.085, 0.09, 0.14),            # iris_colour at the mean iris = 0.5
    "pupil": (0.01, 0.01, 0.01),
    "teeth": (0.78, 0.74, 0.64),
    "gums": (0.55, 0.20, 0.19),
    "tongue": (0.40, 0.11, 0.10),
    "lacrimal_fluid": (0.62, 0.50, 0.47),
    "eye_blend": tuple(_LINING),
    "eye_occlusion": (0.03, 0.02, 0.02),
    "eyelashes": tuple(_HAIR * 0.6),
}


class Fields(NamedTuple):
    """Identity-independent fields of the ICT head (float32, one row per point; from :func:`fields`, one
    per vertex). Masks are in [0, 1]; skin masks are 0 off the skin (``facekit.PARTS["skin"]``).

    xy (n, 2): frontal face coordinates (mm, origin between the inner eye corners, +x the subject's
    left, +y up); front: the front of the face and neck, where freckles and moles go (fades out by 60-80
    deg round the head); left: side weight, 1 on the subject's left (+x), 0 on the right, 0.5 on the
    midline; lip: the red of the lips; mouth_inside: the mouth socket and the inner lip behind the
    contact line, plus the seam where the lips meet (dark); brow; cheek: a blob on each cheek; nose_tip;
    forehead: above the brows, below the hairline; glabella: between the brows; perioral: around the
    mouth; scalp: above the hairline, where hair would grow; eye_socket: the lining round the eyeballs;
    iris, pupil: discs on the eyeball parts (both shells) round each eye's axis; tongue: the tongue's
    part of ``gums_tongue``.
    """

    xy: np.ndarray
    front: np.ndarray
    left: np.ndarray
    lip: np.ndarray
    mouth_inside: np.ndarray
    brow: np.ndarray
    cheek: np.ndarray
    nose_tip: np.ndarray
    forehead: np.ndarray
    glabella: np.ndarray
    perioral: np.ndarray
    scalp: np.ndarray
    eye_socket: np.ndarray
    iris: np.ndarray
    pupil: np.ndarray
    tongue: np.ndarray

    def take(self, ids) -> "Fields":
        """The fields at vertices ``ids`` (any integer index array)."""
        return Fields(*(a[ids] for a in self))


# ------------------------------------------------------------------------------------ host-side fields

def smoothstep(e0, e1, x):
    """0 at ``e0``, 1 at ``e1``, C1 in between (numpy; ``e0 > e1`` falls instead of rising)."""
    t = np.clip((x - e0) / (e1 - e0), 0.0, 1.0)
    return t * t * (3.0 - 2.0 * t)


def _gauss2(a, b):
    return np.exp(-0.5 * (a * a + b * b))


def _catmull_rom(points: np.ndarray, per_segment: int = 16) -> np.ndarray:
    """A uniform Catmull-Rom curve through ``points`` (K, 2), ends kept (the end tangents reflect)."""
    p = np.concatenate([2 * points[:1] - points[1:2], points, 2 * points[-1:] - points[-2:-1]])
    t = np.linspace(0.0, 1.0, per_segment, endpoint=False)[:, None]
    out = []
    for i in range(1, len(p) - 2):
        p0, p1, p2, p3 = p[i - 1], p[i], p[i + 1], p[i + 2]
        out.append(0.5 * (2 * p1 + (-p0 + p2) * t + (2 * p0 - 5 * p1 + 4 * p2 - p3) * t ** 2
                          + (-p0 + 3 * p1 - 3 * p2 + p3) * t ** 3))
    out.append(points[-1:])
    return np.concatenate(out)


def _segments_distance(p: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Distance (N,) from points p (N, 2) to the nearest of the segments a[k]-b[k] (S, 2)."""
    d = b - a
    t = np.clip(((p[:, None] - a) * d).sum(-1) / np.maximum((d * d).sum(-1), 1e-12), 0.0, 1.0)
    return np.linalg.norm(p[:, None] - (a + t[..., None] * d), axis=-1).min(1)


def _signed_distance(p: np.ndarray, poly: np.ndarray) -> np.ndarray:
    """Signed distance (N,) from points (N, 2) to the closed polygon ``poly`` (M, 2): < 0 inside."""
    a, b = poly, np.roll(poly, -1, 0)
    dist = _segments_distance(p, a, b)
    # even-odd rule: crossings of a ray toward +x
    py = p[:, 1:2]
    straddle = (a[:, 1] > py) != (b[:, 1] > py)
    x_cross = a[:, 0] + (py - a[:, 1]) * (b[:, 0] - a[:, 0]) / np.where(b[:, 1] == a[:, 1], 1e-12, b[:, 1] - a[:, 1])
    inside = (straddle & (p[:, :1] < x_cross)).sum(1) % 2 == 1
    return np.where(inside, -dist, dist)


def _brow(p: np.ndarray, lm_xy: np.ndarray) -> np.ndarray:
    """Both brows (N,) at points (N, 2): each a band hanging below its landmarks' curve (the brow's upper
    edge), ~9.5 mm tall at the head, 3.5 mm at the tail, fading in at the inner end and out past the tail."""
    out = np.zeros(len(p))
    for ids in ((21, 20, 19, 18, 17), (22, 23, 24, 25, 26)):          # inner -> outer, right then left
        pts = lm_xy[list(ids)]
        curve = _catmull_rom(pts)
        t_in = curve[0] - curve[1]
        t_out = curve[-1] - curve[-2]
        t_in, t_out = t_in / np.linalg.norm(t_in), t_out / np.linalg.norm(t_out)
        ext = np.arange(1, 9)[:, None] * 1.0
        curve = np.concatenate([curve[0] + ext[::-1] * t_in, curve, curve[-1] + ext * t_out])
        seg = np.linalg.norm(np.diff(curve, axis=0), axis=1)
        s = np.concatenate([[0.0], np.cumsum(seg)])
        s -= s[8]                                                   # 0 at the inner landmark
        length = s[-9]
        tang = np.gradient(curve, axis=0)
        tang /= np.linalg.norm(tang, axis=1, keepdims=True)
        normal = np.stack([-tang[:, 1], tang[:, 0]], 1)
        normal *= np.sign(normal[:, 1:2] + 1e-9)                    # pointing up
        near = np.argmin(((p[:, None] - curve) ** 2).sum(-1), axis=1)
        off = ((p - curve[near]) * normal[near]).sum(1)             # + above the upper edge
        u = s[near] / length                                        # 0 inner landmark .. 1 tail landmark
        thick = 9.5 - 6.0 * np.clip(u, 0.0, 1.0) ** 1.5
        density = (smoothstep(-0.08, 0.12, u) * (1.0 - 0.3 * smoothstep(0.55, 1.05, u))
                   * smoothstep(1.12, 0.98, u))
        band = 1.0 / (1.0 + np.exp(off / 0.7)) / (1.0 + np.exp(-(off + thick) / 0.9))
        out = np.maximum(out, density * band)
    return out


def _lip_contours(lm_xy: np.ndarray):
    """The outer lip outline (closed, sharp at the corners) and the inner contour as dense polygons."""
    upper = _catmull_rom(lm_xy[48:55])                              # corner 48 -> 54 over the top
    lower = _catmull_rom(lm_xy[[54, 55, 56, 57, 58, 59, 48]])
    outer = np.concatenate([upper[:-1], lower[:-1]])
    inner_up = _catmull_rom(lm_xy[[60, 61, 62, 63, 64]])
    inner_low = _catmull_rom(lm_xy[[64, 65, 66, 67, 60]])
    inner = np.concatenate([inner_up[:-1], inner_low[:-1]])
    return outer, inner


def _hairline(phi_deg: np.ndarray) -> np.ndarray:
    """Lowest height (mm, face-xy y) of the scalp at azimuth phi (deg round the head, 0 = the face's
    midline, either sign): the forehead hairline ~50 mm above the brows, the temples, sideburns in front
    of the ear, over the ear, down behind it to the nape."""
    knots = np.array([0.0, 20.0, 35.0, 48.0, 57.0, 64.0, 70.0, 78.0, 88.0, 105.0, 118.0, 132.0, 155.0, 180.0])
    level = np.array([78.0, 77.0, 74.0, 72.0, 64.0, 45.0, 14.0, 18.0, 30.0, 30.0, 14.0, -40.0, -68.0, -72.0])
    grid = np.arange(-30.0, 211.0)
    line = np.interp(np.abs(np.where(grid > 180.0, 360.0 - grid, grid)), knots, level)
    k = np.exp(-0.5 * (np.arange(-12, 13) / 4.0) ** 2)                # rounded over ~4 deg
    line = np.convolve(line, k / k.sum(), "same")
    return np.interp(np.abs(phi_deg), grid, line)


def _scalp(phi_deg: np.ndarray, y: np.ndarray, radius: float) -> np.ndarray:
    """Smooth scalp mask: a 12 mm ramp across :func:`_hairline`, measured perpendicular to the line in the
    head's unrolled surface (arc length ``radius * phi``, height), so it is as wide where the line is steep
    (round the ear) as on the forehead, wider than the back of the head's ~7-13 mm triangles."""
    grid = np.arange(-200.0, 201.0, 1.0)
    line = np.stack([np.radians(grid) * radius, _hairline(grid)], 1)
    q = np.stack([np.radians(phi_deg) * radius, y], 1)
    dist = _segments_distance(q, line[:-1], line[1:])
    signed = np.where(y > _hairline(phi_deg), dist, -dist)
    return smoothstep(-6.0, 6.0, signed)


def _eye_discs(x: np.ndarray, sclera: np.ndarray, ball: np.ndarray):
    """Iris and pupil masks of one eyeball's vertices ``ball`` round its axis: from the centre of the
    sphere fitted to ``sclera`` through the apex of the cornea (the sclera shell's most forward point)."""
    s = x[sclera]
    sol = np.linalg.lstsq(np.c_[2 * s, np.ones(len(s))], (s * s).sum(1), rcond=None)[0]
    c = sol[:3]
    apex = s[s[:, 2] > s[:, 2].max() - 0.5].mean(0)
    axis = (apex - c) / np.linalg.norm(apex - c)
    q = x[ball] - c
    along = q @ axis
    rho = np.linalg.norm(q - along[:, None] * axis, axis=1)
    fore = along > 0
    return fore * smoothstep(IRIS_MM + 0.3, IRIS_MM - 0.3, rho), fore * smoothstep(PUPIL_MM + 0.2, PUPIL_MM - 0.2, rho)


def _tongue(kit) -> np.ndarray:
    """The tongue's vertices in ``gums_tongue`` (V,) bool: the UV island holding the highest midline point
    of the part inside the lower dental arch, below the occlusal plane (the tongue's back)."""
    x = kit.neutral
    gums = facekit.part_vertices("gums_tongue")
    lower, upper = x[facekit.part_vertices("teeth_lower")], x[facekit.part_vertices("teeth_upper")]
    occlusal = 0.5 * (upper[:, 1].min() + lower[:, 1].max())
    cand = gums[(np.abs(x[gums, 0]) < 3.0) & (np.abs(x[gums, 2] - lower[:, 2].mean()) < 12.0) & (x[gums, 1] < occlusal)]
    out = np.zeros(len(x), bool)
    if not len(cand):
        return out
    top = cand[np.argmax(x[cand, 1])]
    faces, _uv, vertex_of = formats.split_seams(kit.faces, kit.corner_uv)
    fs = faces[np.isin(vertex_of[faces], gums).all(1)]
    n = len(vertex_of)
    graph = sp.coo_matrix((np.ones(fs.size), (fs.ravel(), fs[:, [1, 2, 0]].ravel())), shape=(n, n))
    _n, island = connected_components(graph, directed=False)        # UV islands (seams cut the mesh)
    mine = np.isin(island, island[vertex_of == top])
    out[vertex_of[mine]] = True
    return out


def fields(kit) -> Fields:
    """The :class:`Fields` of every vertex of ``kit`` (a :class:`facekit.FaceKit`), from its neutral."""
    if kit.neutral.shape != (facekit.N_VERTICES, 3) or kit.landmarks.shape != (68,):
        raise ValueError(f"expected the ICT topology ({facekit.N_VERTICES} vertices, 68 landmarks), found "
                         f"{kit.neutral.shape} and {kit.landmarks.shape}")
    n_v = facekit.N_VERTICES
    x = np.asarray(kit.neutral, np.float64)
    lm = kit.landmarks
    origin = 0.5 * (x[lm[39]] + x[lm[42]])
    p = x - origin
    xy = p[:, :2]
    lxy = xy[lm]
    ids = np.arange(n_v)

    def part(name):
        lo, hi = facekit.PARTS[name]
        return (ids >= lo) & (ids < hi)

    face, outer_skin = part("face"), part("face") | part("head_neck")
    skin = part("skin")
    # azimuth round the cranium's vertical axis (at the middle of its depth at brow height)
    band = outer_skin & (np.abs(p[:, 1] - 30.0) < 10.0)
    zc = 0.5 * (p[band, 2].min() + p[band, 2].max())
    phi = np.degrees(np.arctan2(p[:, 0], p[:, 2] - zc))
    front = outer_skin * smoothstep(80.0, 60.0, np.abs(phi))
    left = skin * smoothstep(-20.0, 20.0, p[:, 0])

    # lips, the seam and the inner lip (face part only: nothing else of it lies inside the outline)
    outer, inner = _lip_contours(lxy)
    fx = xy[face]
    sd = _signed_distance(fx, outer)
    lip_face = smoothstep(0.6, -0.6, sd)
    contact = np.concatenate([[lm[48]], lm[60:68], [lm[54]]])
    zc_x = np.interp(fx[:, 0], *zip(*sorted(zip(xy[contact, 0], p[contact, 2]))))   # contact line depth
    behind = np.clip(zc_x - p[face, 2], 0.0, None)
    region = smoothstep(1.5, -1.5, sd)
    seam = np.exp(-(_segments_distance(fx, inner, np.roll(inner, -1, 0)) / 0.9) ** 2) * region
    seam = np.maximum(seam, smoothstep(0.3, -0.3, _signed_distance(fx, inner)) * region)
    width = 0.5 * (lxy[54, 0] - lxy[48, 0])
    seam *= smoothstep(1.05, 0.8, np.abs(fx[:, 0]) / width)
    inside_face = np.maximum(0.8 * seam, region * smoothstep(1.5, 5.0, behind))
    lip, mouth_inside = np.zeros(n_v), np.zeros(n_v)
    lip[face] = lip_face
    mouth_inside[face] = inside_face
    mouth_inside[part("mouth_socket")] = 1.0

    brow = np.zeros(n_v)
    brow[face] = _brow(fx, lxy)

    eye_y = lxy[36:48, 1].mean()
    mouth_y = lxy[48:68, 1].mean()
    eye_x = 0.5 * (np.abs(lxy[36:42, 0]).mean() + np.abs(lxy[42:48, 0]).mean())
    outer_x = 0.5 * (abs(lxy[36, 0]) + abs(lxy[45, 0]))
    drop = eye_y - mouth_y
    cheek = front * _gauss2((np.abs(xy[:, 0]) - 0.5 * (eye_x + outer_x)) / (0.21 * drop),
                            (xy[:, 1] - 0.5 * (lxy[30, 1] + lxy[33, 1])) / (0.21 * drop))
    nose_tip = front * _gauss2((xy[:, 0] - lxy[30, 0]) / 7.0, (xy[:, 1] - lxy[30, 1]) / 8.0)
    radius = 0.5 * (p[band, 0].max() - p[band, 0].min())                 # the cranium's half-width
    scalp = np.zeros(n_v)
    scalp[outer_skin] = _scalp(phi[outer_skin], xy[outer_skin, 1], radius)
    brow_top = lxy[17:27, 1].max()
    forehead = (face * smoothstep(brow_top + 2.0, brow_top + 12.0, xy[:, 1]) * (1.0 - scalp)
                * smoothstep(70.0, 50.0, np.abs(xy[:, 0])) * front)
    glabella = front * _gauss2(xy[:, 0] / 12.0, (xy[:, 1] - (0.5 * (lxy[21, 1] + lxy[22, 1]) - 4.0)) / 9.0)
    perioral = front * _gauss2(xy[:, 0] / 26.0, (xy[:, 1] - mouth_y) / 16.0)
    eye_socket = (part("eye_socket_left") | part("eye_socket_right")).astype(np.float64)

    iris, pupil = np.zeros(n_v), np.zeros(n_v)
    for side in ("left", "right"):
        ball = facekit.part_vertices(f"eyeball_{side}")
        iris[ball], pupil[ball] = _eye_discs(x, facekit.part_vertices(f"sclera_{side}"), ball)
    tongue = _tongue(kit).astype(np.float64)

    zero_off_skin = lambda a: np.where(skin, a, 0.0)   # noqa: E731
    out = Fields(xy, zero_off_skin(front), left, lip, mouth_inside, brow, zero_off_skin(cheek),
                 zero_off_skin(nose_tip), zero_off_skin(forehead), zero_off_skin(glabella),
                 zero_off_skin(perioral), zero_off_skin(scalp), eye_socket, iris, pupil, tongue)
    return Fields(*(np.ascontiguousarray(a, np.float32) for a in out))


# ---------------------------------------------------------------------------------------- JAX side

def sample_params(key) -> dict:
    """An identity's appearance, with SynthFaceDB's distributions (:mod:`facejax.data.synthfaces.identity`:
    ``mean + spread * (0.6 noise + 0.6 trait shift)``, the same traits masculinity, age, weight):

    - ``traits`` (3,) uniform in [0, 1];
    - ``skin_tone`` (0 light .. 1 dark), ``redness``, ``freckles`` (density), ``iris`` (0 dark brown .. 1
      blue), all in [0, 1], as SynthFaceDB's;
    - ``lip_tint`` (ratio, mean 1, 0.5 .. 1.5): strength of the lips' red; ``brow_darkness`` (0.5 .. 0.95,
      mean 0.8, SynthFaceDB's fixed value): how far the brows go toward hair colour;
    - ``freckle_xy`` (96, 2) uniform in :data:`FRECKLE_BOX`, ``freckle_r`` (96,) 0.6 .. 1.8 mm;
      ``mole_xy`` (5, 2) in :data:`MOLE_BOX`, ``mole_r`` (5,) 0.8 .. 2.2 mm with about half the slots
      empty (radius 0).
    """
    k = jax.random.split(key, 9)
    traits = jax.random.uniform(k[0], (3,))
    noise = jax.random.normal(k[1], (6,))
    shift = lambda coeff: sum(c * (traits[j] - 0.5) * 2.0 for j, c in enumerate(coeff))   # noqa: E731

    def draw(i, mean, spread, coeff, lo, hi):
        return jnp.clip(mean + spread * (0.6 * noise[i] + 0.6 * shift(coeff)), lo, hi)

    out = {"traits": traits,
           "skin_tone": draw(0, 0.5, 0.3, (0.0, 0.0, 0.0), 0.0, 1.0),
           "redness": draw(1, 0.5, 0.2, (0.1, 0.2, 0.0), 0.0, 1.0),
           "freckles": draw(2, 0.3, 0.3, (0.0, -0.3, 0.0), 0.0, 1.0),
           "iris": draw(3, 0.5, 0.4, (0.0, 0.0, 0.0), 0.0, 1.0),
           "lip_tint": draw(4, 1.0, 0.25, (-0.2, -0.3, 0.0), 0.5, 1.5),
           "brow_darkness": draw(5, 0.8, 0.12, (0.3, -0.2, 0.0), 0.5, 0.95)}
    (fx0, fy0), (fx1, fy1) = FRECKLE_BOX
    (mx0, my0), (mx1, my1) = MOLE_BOX
    out["freckle_xy"] = jax.random.uniform(k[2], (N_FRECKLES, 2), minval=jnp.array([fx0, fy0]),
                                           maxval=jnp.array([fx1, fy1]))
    out["freckle_r"] = jax.random.uniform(k[3], (N_FRECKLES,), minval=0.6, maxval=1.8)
    out["mole_xy"] = jax.random.uniform(k[4], (N_MOLES, 2), minval=jnp.array([mx0, my0]), maxval=jnp.array([mx1, my1]))
    out["mole_r"] = jax.random.uniform(k[5], (N_MOLES,), minval=0.8, maxval=2.2) * (
        jax.random.uniform(k[6], (N_MOLES,)) < 0.5)
    return out


def iris_colour(params: dict) -> Float[Array, "3"]:
    """SynthFaceDB's iris albedo for ``params["iris"]`` (0 dark brown .. 1 blue)."""
    return jnp.array([0.06, 0.03, 0.015]) + params["iris"] * jnp.array([0.05, 0.12, 0.25])


def _marks(centres, radii, xy):
    d2 = ((xy[:, None, :] - centres[None]) ** 2).sum(-1)
    return jnp.sum(jnp.exp(-0.5 * d2 / jnp.maximum(radii, 1e-3) ** 2) * (radii > 0), -1)


def _weights(b, names):
    """Soft-clipped blendweights by name (0 for names the model lacks)."""
    w = soft_clip(jnp.asarray(b, jnp.float32))
    if w.shape != (len(names),):
        raise ValueError(f"b must be ({len(names)},) blendweights over `names`, got shape {w.shape}")
    index = {n: i for i, n in enumerate(names)}
    return lambda n: w[index[n]] if n in index else jnp.float32(0.0)


def albedo(params: dict, f: Fields, b: Float[Array, "E"] | None = None,
           names: tuple = EXPRESSION_NAMES) -> Float[Array, "n 3"]:
    """Linear-RGB albedo (n, 3) in [0, 1] of the skin at n points with fields ``f`` (each array with n
    rows), for blendweights ``b`` (E,) over the expressions ``names`` (None = neutral).

    Expression redness (blood flow), as SynthFaceDB's: ``mouthSmile_L/R`` and ``cheekPuff_L/R`` flush
    their side's cheek, ``mouthPress_L/R`` and ``mouthRollLower/Upper`` the skin round the lips,
    ``browDown_L/R`` the glabella, ``browInnerUp_L/R`` the forehead.
    """
    tone = params["skin_tone"]
    skin = jnp.asarray(_LIGHT) + tone * jnp.asarray(_DARK - _LIGHT)
    skin = skin * (1.0 + 0.6 * (params["redness"] - 0.5) * jnp.asarray(_RED) / 0.09)
    n = f.lip.shape[0]
    col = jnp.broadcast_to(skin, (n, 3))
    redness = 0.5 * params["redness"] * f.cheek + 0.25 * f.nose_tip
    if b is not None:
        w = _weights(b, names)
        left, right = f.left, 1.0 - f.left
        side = lambda base: w(base + "_L") * left + w(base + "_R") * right   # noqa: E731
        redness += (0.8 * side("mouthSmile") + 0.6 * side("cheekPuff")) * f.cheek
        redness += (0.5 * side("mouthPress") + 0.25 * (w("mouthRollLower") + w("mouthRollUpper"))) * f.perioral
        redness += 0.5 * side("browDown") * f.glabella
        redness += 0.4 * side("browInnerUp") * f.forehead
    col = col + redness[:, None] * jnp.asarray(_RED) * (1.0 - 0.6 * tone)
    lip = f.lip[:, None]
    col = col * (1.0 - lip * jnp.asarray(_LIP_SHADE)) + lip * params["lip_tint"] * jnp.asarray(_LIP) * (1.0 - 0.6 * tone)
    col = col + f.eye_socket[:, None] * (jnp.asarray(_LINING) * (1.0 - 0.4 * tone) - col)
    col = col * (1.0 - 0.85 * f.mouth_inside[:, None])
    col = col + (params["brow_darkness"] * f.brow)[:, None] * (jnp.asarray(_HAIR) - col)
    freckles = jnp.clip(_marks(params["freckle_xy"], params["freckle_r"], f.xy) * params["freckles"], 0.0, 1.0)
    moles = jnp.clip(_marks(params["mole_xy"], params["mole_r"], f.xy), 0.0, 1.0)
    col = col * (1.0 - 0.35 * (f.front * freckles)[:, None]) * (1.0 - 0.75 * (f.front * moles)[:, None])
    return jnp.clip(col, 0.0, 1.0)


def _part_ids() -> tuple[np.ndarray, tuple]:
    """Per-vertex row (V,) into the colour table of :func:`vertex_albedo` (0 = skin)."""
    rows = ("skin", "sclera", "teeth", "gums", "lacrimal_fluid", "eye_blend", "eye_occlusion", "eyelashes")
    ids = np.zeros(facekit.N_VERTICES, np.int32)
    for name, row in (("eyeball_left", 1), ("eyeball_right", 1), ("teeth", 2), ("gums_tongue", 3),
                      ("lacrimal_left", 4), ("lacrimal_right", 4), ("eye_blend_left", 5), ("eye_blend_right", 5),
                      ("eye_occlusion_left", 6), ("eye_occlusion_right", 6), ("eyelashes_left", 7),
                      ("eyelashes_right", 7)):
        ids[slice(*facekit.PARTS[name])] = row
    return ids, rows


_PART_IDS, _PART_ROWS = _part_ids()


def vertex_albedo(params: dict, f: Fields, b: Float[Array, "E"] | None = None,
                  names: tuple = EXPRESSION_NAMES) -> Float[Array, "V 3"]:
    """Albedo (V, 3) of every ICT vertex: :func:`albedo` on the skin, :data:`PART_ALBEDO` on the other
    parts, the eyeballs with the identity's iris (:func:`iris_colour`) and a pupil (both eyeball shells
    get the discs, for opaque previews), the tongue apart from the gums. ``f`` must be :func:`fields`'
    full per-vertex fields."""
    if f.lip.shape[0] != facekit.N_VERTICES:
        raise ValueError(f"vertex_albedo needs the fields of all {facekit.N_VERTICES} vertices, got {f.lip.shape[0]}")
    table = jnp.asarray(np.array([(0.0, 0.0, 0.0)] + [PART_ALBEDO[r] for r in _PART_ROWS[1:]], np.float32))
    col = table[_PART_IDS]
    col = col + f.tongue[:, None] * (jnp.asarray(PART_ALBEDO["tongue"]) - col)
    col = col + f.iris[:, None] * (iris_colour(params) - col)
    col = col + f.pupil[:, None] * (jnp.asarray(PART_ALBEDO["pupil"]) - col)
    return jnp.where(jnp.asarray(_PART_IDS == 0)[:, None], albedo(params, f, b, names), col)
