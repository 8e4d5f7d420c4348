"""Full-head Mitsuba scenes of the ICT-FaceKit head (:mod:`facejax.data.ict`), built from ICT's own parts.

The ICT head is a real-anatomy mesh: skin (face, back of the head and neck, mouth and eye sockets),
gums and tongue, 32 teeth, eyeballs (a sclera shell with the corneal bulge over an iris shell),
lacrimal fluid, eye blend and occlusion overlays and eyelash cards. This module turns one identity
and expression of it (:data:`facejax.data.ict.model.ICT`, ``ICT.head(ident, b)``) into the pieces
:func:`facejax.render.skin.render` takes, in the conventions of :mod:`facejax.synth.head` (mm, the
model's frame: +x the subject's left, +y up, +z out of the face):

- :func:`skin`: the skin mesh (all 14,062 skin vertices, ICT's own triangles) with the identity's
  painted albedo (:func:`facejax.data.ict.albedo.vertex_albedo`) per vertex, for ``skin.render``'s
  two-layer material (which works per vertex: irradiance, diffusion and exit radiance live on the
  vertices, so a texture would be sampled at the vertices anyway; the skin keeps one vertex per
  position, without :func:`facejax.data.formats.split_seams`, so diffusion and normals run across the
  UV seams), plus per-vertex segmentation labels and one UV per vertex for the UV output.
- :func:`scene`: the other parts as Mitsuba shape dicts (name -> dict, names in :data:`LABELS`), the
  ``extras`` of ``skin.render``:

  - **eyes** (:func:`eyes`): ``sclera_*`` (ICT's sclera shell with the cornea cut out, a wet
    ``roughplastic`` over a sclera map with the limbal ring and pinker corners), ``iris_*`` (ICT's
    iris shell, seen through that opening: a wet coat over an iris map planar-projected along the
    eye's axis: pupil, radial fibres in the identity's iris colour, limbal ring; the cornea's normals
    for the catch-light), ``lacrimal_*`` (the tear meniscus along the lid margins, wet pink) and
    ``caruncle_*`` (ICT's eye-blend patch at the inner corner, glossy pink). ICT's eye occlusion
    shell is left out: it is an alpha-blended overlay that fakes the lids' shadow in real-time
    renderers and covers the whole lid aperture (drawn opaque it hides the eye; partly transparent,
    Mitsuba's shadow rays would still stop at it), and the path tracer shadows the eye from the lids
    by itself. The cornea is cut out rather than drawn clear because ``skin.render``'s path tracer
    stops at depth 3 and its shadow rays do not pass a dielectric: a clear cornea would black the
    iris out (see :func:`facejax.synth.head.eyes`).
  - **eyelashes** (:func:`eyelashes`): ICT's six lash cards per eye are alpha-textured strips (no
    texture ships with the model); drawn opaque they would be bands. Each card becomes thin dark
    ribbons, one per lash, rooted along the card's root row and following the card's curve to its
    tip, with jittered spacing, length and curl.
  - **mouth** (:func:`mouth`): ``teeth_upper`` / ``teeth_lower`` (ICT's 32 teeth: enamel
    ``roughplastic``, off-white, greyer and bluer towards the biting edges where enamel is
    translucent) and ``gums_tongue`` (gums pink, the tongue redder, wet). They move with the jaw as
    ICT moves them; the mouth socket is part of the skin (painted dark).
  - **hair** (:func:`hair`, :func:`hair_strands`): grown over the scalp of ICT's own skin (the
    albedo's ``fields(kit).scalp`` mask, cut at its 0.5 level): a closed shell offset along the
    skin's normals (a close cut), or Mitsuba ``linearcurve`` strands draped over the head (long hair
    hangs); ``hair="auto"`` picks strands for the identity's hair when it is longer than 60 mm.
    (:func:`facejax.synth.head.hair` and ``hair_strands`` walk SynthFaceDB's canonical surface
    function, so they cannot take another mesh; these follow the same recipes on ICT's mesh.)
  - **shoulders** (:func:`shoulders`): a clothed torso whose collar follows and hides the sloping
    edge where ICT's neck ends, and **background** (:func:`facejax.synth.head.background`).

:func:`render` puts it together (``skin.render`` with the extras and their labels) and
:func:`portrait_camera` frames the head::

    from facejax.data.ict.model import ICT
    from facejax.synth import ict_head
    ident = ICT.sample_identity(jax.random.PRNGKey(0))
    r = ict_head.render(ident, ICT.blendweights("smile"), ict_head.portrait_camera(256, yaw_deg=15))
    r.srgb, r.labels                                # (256, 256, 3), (256, 256)

or by hand, with any camera and lighting of :mod:`facejax.render`::

    v = ICT.head(ident, b)
    s = ict_head.skin(ident, b, head=v)
    extras = ict_head.scene(ident, b, head=v)
    skin.render(s.verts, s.faces, cam, albedo=s.albedo, uv=s.uv, skin_labels=s.labels, envmap=env,
                extras=extras, extra_labels=ict_head.extra_labels(extras))

Appearance the identity does not have (hair colour and length, clothing and backdrop) comes from
:func:`style`, a deterministic function of the identity's arrays and a ``seed``, with the rules of
:func:`facejax.synth.head.style` (hair darker on darker skin, greyer with age, more often short with
masculinity). Meshes are binary PLY files named by their content in one temporary folder per
process (removed at exit).
"""

from __future__ import annotations

import functools
import hashlib
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import scipy.sparse as sp
from scipy.sparse import csgraph
from scipy.spatial import cKDTree

from facejax.data.ict import albedo as _albedo
from facejax.data.ict import facekit
from facejax.data.ict.model import ICT, ICTFaceModel
from facejax.geometry import mesh as _mesh
from facejax.render import _mitsuba
from facejax.render import camera as _camera
from facejax.render import lighting as _lighting
from facejax.render import skin as _skin
from facejax.render.skin import LABEL_NAMES
from facejax.synth import head as _head
from facejax.synth.scene_files import check_rgb as _rgb
from facejax.synth.scene_files import check_seed as _seed
from facejax.synth.scene_files import mesh_shape as _shape
from facejax.synth.scene_files import ply as _ply
from facejax.synth import scene_files as _scene_files

__all__ = ["LABELS", "PART_SHAPES", "Skin", "style", "skin", "eyes", "eyelashes", "mouth", "hair", "hair_strands",
           "shoulders", "scene", "extra_labels", "render", "portrait_camera", "preview_mesh", "TARGET"]

_ID = {name: i for i, name in enumerate(LABEL_NAMES)}
# Every shape name the builders produce -> its label id (index into skin.LABEL_NAMES).
LABELS = {
    **{f"{part}_{side}": _ID["eyes"] for part in ("sclera", "iris", "lacrimal", "caruncle", "eyelashes")
       for side in ("left", "right")},
    "teeth_upper": _ID["inner_mouth"], "teeth_lower": _ID["inner_mouth"], "gums_tongue": _ID["inner_mouth"],
    "hair": _ID["hair"], "shoulders": _ID["clothing"], "background": _ID["background"],
}
# The ICT part (facekit.PARTS) each mesh shape is made of; every vertex of the part is in its PLY
# (the sclera keeps its cornea vertices, unused; the caruncle is ICT's eye blend).
PART_SHAPES = {
    **{f"{p}_{s}": f"{q}_{s}" for p, q in (("sclera", "sclera"), ("iris", "iris"), ("lacrimal", "lacrimal"),
                                           ("caruncle", "eye_blend")) for s in ("left", "right")},
    "teeth_upper": "teeth_upper", "teeth_lower": "teeth_lower", "gums_tongue": "gums_tongue",
}
# Default look-at point of portrait_camera (mm, ICT's frame): between the chin and the brows, a
# little in front of the head's vertical axis, so a yawing camera turns round the head.
TARGET = (0.0, -10.0, 20.0)

_EYE_IOR = 1.376                            # the cornea's (a wet coat over the eye maps)
_SCLERA = np.array([0.72, 0.68, 0.63])      # as facejax.synth.head
_SCLERA_BACK = np.array([0.62, 0.45, 0.40])
_LACRIMAL = 0.5 * (np.asarray(_albedo.PART_ALBEDO["lacrimal_fluid"]) + np.asarray(_albedo.PART_ALBEDO["eye_blend"]))
_LIMBUS = 0.35                              # the limbal ring's darkening factor
_IRIS_TEX_MM = 8.0                          # half-width of the planar iris map
_TEETH_EDGE = np.array([0.55, 0.57, 0.60])  # translucent enamel at the biting edge (bluish grey)
_HANGS_MM = 60.0                            # hair="auto": longer hair is drawn as strands


# ----------------------------------------------------------------------------------------- validation

def _model(model) -> ICTFaceModel:
    m = ICT if model is None else model
    if not isinstance(m, ICTFaceModel):
        raise ValueError(f"model must be an ICTFaceModel (facejax.data.ict.model.ICT), got {type(m).__name__}")
    return m


def _check_ident(ident) -> dict:
    if not isinstance(ident, dict) or any(k not in ident for k in ("shape", "gain", "albedo")):
        raise ValueError("ident must be an ICT identity dict (ICT.sample_identity) with keys shape, gain, albedo")
    if np.ndim(ident["shape"]) != 1:
        raise ValueError("ident must be a single identity, not a batch (leading axis)")
    for k, x in (("shape", ident["shape"]), ("gain", ident["gain"]),
                 *((f"albedo.{a}", ident["albedo"][a]) for a in sorted(ident["albedo"]))):
        if not np.isfinite(np.asarray(x, np.float64)).all():
            raise ValueError(f"ident[{k!r}] must be finite, found NaN or inf")
    return ident


def _check_b(b, m: ICTFaceModel):
    if b is None:
        return None
    a = np.asarray(b, np.float64)
    n = len(m.expressions)
    if a.shape != (n,) or not np.isfinite(a).all():
        raise ValueError(f"b must be None or a finite ({n},) ICT blendweight vector, got shape {a.shape}")
    return a.astype(np.float32)


def _positive(x, name: str, hi: float = np.inf) -> float:
    if isinstance(x, bool) or not np.isscalar(x) or not np.isfinite(x) or not 0.0 < x <= hi:
        raise ValueError(f"{name} must be a number in (0, {hi}], got {x!r}")
    return float(x)


def _count(x, name: str, lo: int) -> int:
    if isinstance(x, bool) or not isinstance(x, (int, np.integer)) or x < lo:
        raise ValueError(f"{name} must be an integer >= {lo}, got {x!r}")
    return int(x)


@functools.lru_cache(maxsize=4)
def _jit_head(m: ICTFaceModel):
    return jax.jit(m.head)


def _head_verts(ident, b, head, m: ICTFaceModel) -> np.ndarray:
    """The head's vertices (26719, 3) mm: ``head`` when given (checked), else ``m.head(ident, b)``."""
    if head is None:
        n_e = len(m.expressions)
        v = _jit_head(m)(ident, jnp.zeros(n_e, jnp.float32) if b is None else jnp.asarray(b, jnp.float32))
        return np.asarray(v, np.float64)
    v = np.asarray(head, np.float64)
    if v.shape != (facekit.N_VERTICES, 3) or not np.isfinite(v).all():
        raise ValueError(f"head must be finite ICT head vertices ({facekit.N_VERTICES}, 3) (ICT.head), got {v.shape}")
    return v


# --------------------------------------------------------------------------------------- mesh files

def _part(name: str, verts: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The vertices of ICT part ``name`` and those of ``faces`` that lie in it, renumbered from 0."""
    lo, hi = facekit.PARTS[name]
    f = faces[((faces >= lo) & (faces < hi)).all(1)] - lo
    return verts[lo:hi], f


def _bitmap(img: np.ndarray, filter_type: str = "bilinear", wrap: str = "clamp") -> dict:
    mi = _mitsuba.mi()
    return {"type": "bitmap", "bitmap": mi.Bitmap(np.ascontiguousarray(np.clip(img, 0, 1), np.float32)),
            "raw": True, "filter_type": filter_type, "wrap_mode": wrap}


def _palette(colours) -> dict:
    """A 1 x n bitmap: with u = t in [0, 1] on a mesh, ``roughplastic`` blends ``colours`` along t
    (Mitsuba's ``roughplastic`` needs a texture with a mean: per-vertex colours cannot feed it)."""
    return _bitmap(np.asarray(colours, np.float64)[None], "bilinear")


def _palette_uv(t) -> np.ndarray:
    """UVs that read texel centres of a palette from t = 0 (first) to t = 1 (last), for n = 256 texels."""
    t = np.clip(np.asarray(t, np.float64), 0.0, 1.0)
    return np.stack([(0.5 + 255.0 * t) / 256.0, np.full_like(t, 0.5)], -1)


def _coat(diffuse: dict, alpha: float, ior: float = _EYE_IOR) -> dict:
    return {"type": "roughplastic", "distribution": "ggx", "alpha": float(alpha), "int_ior": float(ior),
            "ext_ior": 1.0, "nonlinear": False, "diffuse_reflectance": diffuse}


def _smoothstep(a, b, x):
    t = np.clip((np.asarray(x, np.float64) - a) / (b - a), 0.0, 1.0)
    return t * t * (3.0 - 2.0 * t)


def _components(faces: np.ndarray, n: int) -> np.ndarray:
    """Connected-component label (n,) of each of ``n`` vertices under triangles ``faces``, labels
    numbered in order of each component's smallest vertex."""
    e = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]]])
    graph = sp.coo_matrix((np.ones(len(e)), (e[:, 0], e[:, 1])), shape=(n, n))
    return csgraph.connected_components(graph, directed=False)[1]


def _directed_boundary(f: np.ndarray) -> np.ndarray:
    """Boundary edges (B, 2) of triangles ``f``, each directed as in its face."""
    directed = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
    _, inv, count = np.unique(np.sort(directed, 1), axis=0, return_inverse=True, return_counts=True)
    return directed[count[inv.reshape(-1)] == 1]


def _material_faces(kit, *names) -> np.ndarray:
    ids = [kit.materials.index(n) for n in names]
    return kit.faces[np.isin(kit.material, ids)].astype(np.int64)


# -------------------------------------------------------------------------------------------- style

def _identity_hash(ident: dict, seed: int) -> int:
    h = hashlib.sha256(f"ict{seed}".encode())
    flat = {"shape": ident["shape"], "gain": ident["gain"], **{f"albedo.{k}": v for k, v in ident["albedo"].items()}}
    for k in sorted(flat):
        h.update(k.encode())
        h.update(np.ascontiguousarray(np.asarray(flat[k], np.float32)).tobytes())
    return int.from_bytes(h.digest()[:8], "little")


def style(ident: dict, seed: int = 0) -> _head.Style:
    """Hair colour and length, iris, clothing and backdrop colours of an ICT identity
    (:class:`facejax.synth.head.Style`): a deterministic function of the identity's arrays and ``seed``,
    with :func:`facejax.synth.head.style`'s rules on the identity's painted albedo
    (``ident["albedo"]``: skin tone, traits masculinity and age): hair darker on darker skin, greyer
    with age, more often short with masculinity (short 15-50 mm, long 70-220 mm). The iris is the
    albedo's own colour (:func:`facejax.data.ict.albedo.iris_colour`)."""
    _check_ident(ident)
    p = ident["albedo"]
    rng = np.random.default_rng(_identity_hash(ident, _seed(seed)))
    masc, age = (float(t) for t in np.asarray(p["traits"])[:2])
    return _head.style_from_traits(rng, masc, age, float(p["skin_tone"]), np.asarray(_albedo.iris_colour(p)))


# --------------------------------------------------------------------------------------------- skin

class Skin(NamedTuple):
    """The ICT skin for :func:`facejax.render.skin.render`: ``verts`` (14062, 3) mm, ``faces`` (F, 3)
    (ICT's skin triangles: face, back of the head and neck, mouth and eye sockets), ``uv`` (14062, 2)
    one UV per vertex (its first corner's, ``ICT.mesh().uv``), ``albedo`` (14062, 3) linear RGB,
    ``labels`` (14062,) indices into ``skin.LABEL_NAMES`` (skin, brows, eyes for the eye sockets,
    inner_mouth for the mouth socket and the inner lip)."""
    verts: np.ndarray
    faces: np.ndarray
    uv: np.ndarray
    albedo: np.ndarray
    labels: np.ndarray


@functools.lru_cache(maxsize=4)
def _albedo_fn(m: ICTFaceModel):
    names = m.expressions
    return jax.jit(lambda params, f, b: _albedo.vertex_albedo(params, f, b, names))


def _vertex_albedo(ident, b, m: ICTFaceModel) -> np.ndarray:
    n_e = len(m.expressions)
    b = jnp.zeros(n_e, jnp.float32) if b is None else jnp.asarray(b, jnp.float32)
    f = _albedo.Fields(*(jnp.asarray(a) for a in m.fields))
    return np.asarray(_albedo_fn(m)(ident["albedo"], f, b), np.float64)


def skin(ident: dict, b=None, *, head=None, hair_colour=None, model=None) -> Skin:
    """The skin of ``ident`` under blendweights ``b`` (ICT's 53; None: neutral) as a :class:`Skin`.
    head: the head's vertices (``ICT.head(ident, b)``) when already computed; hair_colour: linear RGB
    the scalp (the albedo's ``scalp`` mask) is tinted towards (85 %), as under hair, so gaps between
    strands and the thin edge of a shell read as hair rather than bare skin (None: untinted)."""
    m = _model(model)
    _check_ident(ident)
    b = _check_b(b, m)
    v = _head_verts(ident, b, head, m)
    n = facekit.PARTS["skin"][1]
    f = m.fields
    labels = np.full(n, _ID["skin"], np.int64)
    labels[np.asarray(f.brow[:n]) > 0.5] = _ID["brows"]
    labels[np.asarray(f.eye_socket[:n]) > 0.5] = _ID["eyes"]
    labels[np.asarray(f.mouth_inside[:n]) > 0.5] = _ID["inner_mouth"]
    alb = _vertex_albedo(ident, b, m)[:n]
    if hair_colour is not None:
        w = 0.85 * np.asarray(f.scalp[:n], np.float64)[:, None]
        alb = (1 - w) * alb + w * _rgb(hair_colour, "hair_colour")
    return Skin(v[:n], np.asarray(m.data.skin_faces, np.int64), np.asarray(m.data.vertex_uv, np.float64),
                np.clip(alb, 0.0, 1.0), labels)


_OPAQUE_END = facekit.PARTS["lacrimal_left"][0]     # skin, gums and tongue, teeth, eyeballs come first


def preview_mesh(ident: dict, b=None, *, head=None, model=None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The opaque parts of the head (skin, gums and tongue, teeth, eyeballs; the thin overlays and the
    lash cards left out) as ``(verts (V, 3) mm, faces (F, 3), albedo (V, 3))`` with the painted
    per-vertex albedo (iris and pupil on the eyeballs): what a software preview
    (:func:`facejax.render.preview.render`) draws, where Mitsuba renders use :func:`render`."""
    m = _model(model)
    _check_ident(ident)
    b = _check_b(b, m)
    v = _head_verts(ident, b, head, m)
    f = np.asarray(m.data.kit.faces, np.int64)
    f = f[(f < _OPAQUE_END).all(1)]
    return v[:_OPAQUE_END], f, np.clip(_vertex_albedo(ident, b, m)[:_OPAQUE_END], 0.0, 1.0)


# --------------------------------------------------------------------------------------------- eyes

class _EyeFrame(NamedTuple):
    centre: np.ndarray      # (3,) of the sphere fitted to the sclera shell (the neutral's)
    axis: np.ndarray        # (3,) from the centre through the cornea's apex
    ex: np.ndarray          # (3,) the iris map's u direction (towards +x)
    ey: np.ndarray          # (3,) its v direction (up)
    radius: float


def _eye_frame(x: np.ndarray, side: str) -> _EyeFrame:
    """The eye's frame from the sclera shell, as :mod:`facejax.data.ict.albedo` places the iris disc."""
    s = x[slice(*facekit.PARTS[f"sclera_{side}"])]
    sol = np.linalg.lstsq(np.c_[2 * s, np.ones(len(s))], (s * s).sum(1), rcond=None)[0]
    c = sol[:3]
    r = float(np.sqrt(sol[3] + c @ c))
    apex = s[s[:, 2] > s[:, 2].max() - 0.5].mean(0)
    axis = (apex - c) / np.linalg.norm(apex - c)
    ex = np.cross([0.0, 1.0, 0.0], axis)
    ex /= np.linalg.norm(ex)
    return _EyeFrame(c, axis, ex, np.cross(axis, ex), r)


@functools.lru_cache(maxsize=4)
def _eye_layout(m: ICTFaceModel) -> dict:
    """Identity-independent eye data from the model's neutral: per side the frame, the sclera faces
    without the cornea, and the UVs of the sclera (angle from the axis) and iris (planar) shells."""
    kit = m.data.kit
    x = np.asarray(kit.neutral, np.float64)
    iris_field = np.asarray(m.fields.iris, np.float64)
    out = {}
    for side, sclera_mat, iris_mat in (("left", "M_ScleraLeft", "M_IrisLeft"),
                                       ("right", "M_ScleraRight", "M_IrisRight")):
        fr = _eye_frame(x, side)
        lo, hi = facekit.PARTS[f"sclera_{side}"]
        fs = _material_faces(kit, sclera_mat)
        cornea = (iris_field[fs] > 0.5).any(1)
        q = x[lo:hi] - fr.centre
        theta = np.arccos(np.clip((q @ fr.axis) / np.linalg.norm(q, axis=1), -1.0, 1.0))
        ilo, ihi = facekit.PARTS[f"iris_{side}"]
        fi = _material_faces(kit, iris_mat)
        qi = x[ilo:ihi] - fr.centre
        front = qi @ fr.axis > 0.0
        uv = np.stack([0.5 + (qi @ fr.ex) / (2 * _IRIS_TEX_MM), 0.5 + (qi @ fr.ey) / (2 * _IRIS_TEX_MM)], -1)
        uv = np.where(front[:, None], np.clip(uv, 0.0, 1.0), 0.0)       # the hidden back: a sclera texel
        rho = np.linalg.norm(qi - (qi @ fr.axis)[:, None] * fr.axis, axis=1)
        out[side] = {"frame": fr, "sclera_faces": fs[~cornea] - lo, "cornea": np.unique(fs[cornea]) - lo,
                     "sclera_uv": _palette_uv(theta / np.pi), "iris_faces": fi - ilo, "iris_uv": uv,
                     "under_cornea": front * _smoothstep(_albedo.IRIS_MM + 0.8, _albedo.IRIS_MM, rho)}
    return out


def _sclera_palette(radius: float) -> np.ndarray:
    """Sclera colour over the angle from the eye's axis (256 texels over [0, pi]): the dark limbal ring
    at the iris's edge (``albedo.IRIS_MM``), white, pinker towards the corners."""
    theta = (np.arange(256) + 0.5) / 256 * np.pi
    limbus = np.arcsin(min(_albedo.IRIS_MM / radius, 1.0))
    ring = 1.0 - (1.0 - _LIMBUS) * np.exp(-((theta - limbus) / 0.07) ** 2)
    ring = np.where(theta < limbus, _LIMBUS, ring)
    back = _smoothstep(1.0, 1.6, theta)[:, None]
    return (_SCLERA * (1 - back) + _SCLERA_BACK * back) * ring[:, None]


def _iris_map(iris, seed: int, size: int = 256) -> np.ndarray:
    """The planar iris map (size x size over +-_IRIS_TEX_MM along the eye's ex, ey): pupil
    (``albedo.PUPIL_MM``), radial fibres in ``iris``, a brighter collarette, the darker outer iris and
    the limbal ring at ``albedo.IRIS_MM``, sclera outside."""
    s = (np.arange(size) + 0.5) / size * 2 * _IRIS_TEX_MM - _IRIS_TEX_MM
    X, Y = np.meshgrid(s, s)
    rho, az = np.hypot(X, Y), np.arctan2(Y, X)
    rng = np.random.default_rng(seed)
    k = np.arange(1, 25)[:, None, None]
    amp, phase = rng.normal(size=(24, 1, 1)) / k ** 0.6, rng.uniform(0, 2 * np.pi, (24, 1, 1))
    fibres = (amp * np.cos(4 * k * az + phase)).sum(0)
    fibres = 1.0 + 0.35 * fibres / np.abs(fibres).max()
    pupil, iris_r = _albedo.PUPIL_MM, _albedo.IRIS_MM
    t = np.clip((rho - pupil) / (iris_r - pupil), 0.0, 1.0)
    shade = fibres * (1.0 + 0.5 * np.exp(-((t - 0.25) / 0.12) ** 2)) * (1.0 - 0.55 * np.clip((t - 0.75) / 0.25, 0, 1))
    col = np.where((rho < iris_r)[..., None], np.asarray(iris)[None, None] * shade[..., None], _SCLERA)
    col = np.where((rho < pupil)[..., None], np.asarray(_albedo.PART_ALBEDO["pupil"]), col)
    col = col * (1.0 - (1.0 - _LIMBUS) * np.exp(-(((rho - iris_r) / 0.45) ** 2)))[..., None]
    return np.clip(col, 0.0, 1.0)


def _sphere_fit(p: np.ndarray) -> tuple[np.ndarray, float]:
    sol = np.linalg.lstsq(np.c_[2 * p, np.ones(len(p))], (p * p).sum(1), rcond=None)[0]
    return sol[:3], float(np.sqrt(sol[3] + sol[:3] @ sol[:3]))


def _iris_normals(x: np.ndarray, layout: dict, cornea: np.ndarray) -> np.ndarray:
    """Shading normals of the iris shell ``x``: the shell's own, turned under the cut-out cornea into
    the normals of the sphere fitted to the cornea (``cornea``: its posed vertices), so the iris's wet
    coat gives the catch-light where the cornea's bulge would."""
    f = layout["iris_faces"]
    n = np.asarray(_mesh.vertex_normals(jnp.asarray(x, jnp.float32), jnp.asarray(f)), np.float64)
    c_eye = x.mean(0)
    n = np.where((np.sum(n * (x - c_eye), 1) < 0)[:, None], -n, n)
    cc, _ = _sphere_fit(cornea)
    nc = x - cc
    nc /= np.linalg.norm(nc, axis=1, keepdims=True)
    w = layout["under_cornea"][:, None]
    out = (1 - w) * n + w * nc
    return out / np.maximum(np.linalg.norm(out, axis=1, keepdims=True), 1e-9)


def eyes(ident: dict, b=None, *, head=None, iris=None, seed: int = 0, model=None) -> dict[str, dict]:
    """Both eyes of ``ident`` from ICT's eye parts ("left" is the subject's left, +x):

    - ``sclera_left/right``: the sclera shell without its cornea (the faces with a corner in the
      albedo's iris disc), a wet coat (``roughplastic``, IOR 1.376, GGX 0.12) over the sclera: a dark
      limbal ring round the opening, pinker towards the corners;
    - ``iris_left/right``: the iris shell, seen through that opening, coated the same way (GGX 0.05)
      over an iris map projected along the eye's axis (pupil, fibres, limbal ring); under the opening
      its shading normals are those of a sphere fitted to the cut-out cornea, so the coat gives the
      catch-light where the cornea's bulge would;
    - ``lacrimal_left/right``: the tear meniscus along the lid margins, a wet pink (between the
      albedo's lacrimal fluid and eye blend colours, GGX 0.1);
    - ``caruncle_left/right``: ICT's eye-blend patch at the inner corner, glossy pink.

    Every shape holds all of its part's vertices, moved as ``ICT.head(ident, b)`` moves them (the
    eyeballs turn under ``eyeLook*``). iris: linear RGB (default the identity's,
    :func:`facejax.data.ict.albedo.iris_colour`); seed: the fibre pattern; head: the head's vertices
    when already computed. ICT's eye occlusion overlay is left out (see the module docstring)."""
    m = _model(model)
    _check_ident(ident)
    b = _check_b(b, m)
    seed = _seed(seed)
    v = _head_verts(ident, b, head, m)
    iris = np.asarray(_albedo.iris_colour(ident["albedo"]), np.float64) if iris is None else _rgb(iris, "iris")
    layout = _eye_layout(m)
    lining = _palette([_albedo.PART_ALBEDO["eye_blend"]] * 2)
    out = {}
    for k, side in enumerate(("left", "right")):
        L = layout[side]
        lo, hi = facekit.PARTS[f"sclera_{side}"]
        out[f"sclera_{side}"] = _shape(v[lo:hi], L["sclera_faces"], _coat(_palette(_sclera_palette(L["frame"].radius)),
                                                                         0.12), uv=L["sclera_uv"])
        cornea = v[lo:hi][L["cornea"]]
        lo, hi = facekit.PARTS[f"iris_{side}"]
        out[f"iris_{side}"] = _shape(v[lo:hi], L["iris_faces"], _coat(_bitmap(_iris_map(iris, seed + k)), 0.05),
                                     uv=L["iris_uv"], normals=_iris_normals(v[lo:hi], L, cornea))
        lv, lf = _part(f"lacrimal_{side}", v, _material_faces(m.data.kit, "M_LacrimalFluid"))
        out[f"lacrimal_{side}"] = _shape(lv, lf, _coat(_palette([_LACRIMAL] * 2), 0.1),
                                         uv=_palette_uv(np.zeros(len(lv))))
        cv, cf = _part(f"eye_blend_{side}", v, _material_faces(m.data.kit, "M_EyeBlend"))
        out[f"caruncle_{side}"] = _shape(cv, cf, _coat(lining, 0.1), uv=_palette_uv(np.zeros(len(cv))))
    return out


# ----------------------------------------------------------------------------------------- eyelashes

@functools.lru_cache(maxsize=4)
def _lash_cards(m: ICTFaceModel) -> list[tuple[str, np.ndarray]]:
    """ICT's lash cards: (side, grid (rows root -> tip, columns along the lid) of vertex ids). Each card
    is a strip of quads; its rows are found by the card's UV v, the root row as the one nearest the
    eyeball's centre, the columns by u."""
    kit = m.data.kit
    x = np.asarray(kit.neutral, np.float64)
    sel = kit.material == kit.materials.index("M_EyeLashes")
    f, cuv = kit.faces[sel], kit.corner_uv[sel]
    uv = np.zeros((facekit.N_VERTICES, 2))
    uv[f.ravel()] = cuv.reshape(-1, 2)
    cards = []
    for side in ("left", "right"):
        lo, hi = facekit.PARTS[f"eyelashes_{side}"]
        centre = _eye_frame(x, side).centre
        fc = f[(f >= lo).all(1) & (f < hi).all(1)]
        roots = _components(fc - lo, hi - lo)               # cards: connected components of the faces
        for r in np.unique(roots):
            ids = lo + np.flatnonzero(roots == r)
            vv = uv[ids, 1]
            gaps = np.diff(np.sort(vv))
            n_rows = int((gaps > 0.3 * gaps.max()).sum()) + 1
            if len(ids) % n_rows:
                raise ValueError(f"ICT lash card of {len(ids)} vertices is not a grid of {n_rows} rows")
            grid = ids[np.argsort(vv, kind="stable")].reshape(n_rows, -1)
            grid = np.take_along_axis(grid, np.argsort(uv[grid, 0], axis=1, kind="stable"), 1)
            d = np.linalg.norm(x[grid] - centre, axis=-1).mean(1)
            if d[-1] < d[0]:
                grid = grid[::-1]
            cards.append((side, grid))
    return cards


def _bilinear(grid_pts: np.ndarray, s: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Points of a card (rows t, columns s: (R, C, 3)) at (s, t) in [0, 1]^2 (broadcast)."""
    R, C = grid_pts.shape[:2]
    fs, ft = np.clip(s, 0, 1) * (C - 1), np.clip(t, 0, 1) * (R - 1)
    i, j = np.minimum(fs.astype(int), C - 2), np.minimum(ft.astype(int), R - 2)
    a, c = (fs - i)[..., None], (ft - j)[..., None]
    p00, p01, p10, p11 = grid_pts[j, i], grid_pts[j, i + 1], grid_pts[j + 1, i], grid_pts[j + 1, i + 1]
    return (1 - c) * ((1 - a) * p00 + a * p01) + c * ((1 - a) * p10 + a * p11)


def eyelashes(ident: dict, b=None, *, head=None, colour=None, per_card: int = 36, width_mm: float = 0.12,
              seed: int = 0, model=None) -> dict[str, dict]:
    """Eyelashes ``eyelashes_left/right`` from ICT's lash cards (three upper and three lower per eye):
    ``per_card`` lashes per upper card (half as many per lower card), each a ribbon ``width_mm`` wide at
    the root tapering to a third of that, rooted along the card's root row and following the card
    (so it moves with the lids) from the root to 75-100 % of the card's length, shorter towards the
    corners, with jittered spacing and a sideways sway. Two-sided diffuse, colour (linear RGB) by
    default the identity's hair colour (:func:`style`) darkened towards the albedo's lash colour."""
    m = _model(model)
    _check_ident(ident)
    b = _check_b(b, m)
    per_card = _count(per_card, "per_card", 1)
    width = _positive(width_mm, "width_mm", 1.0)
    seed = _seed(seed)
    v = _head_verts(ident, b, head, m)
    colour = (0.3 * np.asarray(style(ident, seed).hair_colour) + 0.7 * np.asarray(_albedo.PART_ALBEDO["eyelashes"])
              if colour is None else _rgb(colour, "colour"))
    rng = np.random.default_rng(_identity_hash(ident, seed) % (2 ** 32))
    n_t = 6
    per_side: dict[str, tuple[list, list]] = {"left": ([], []), "right": ([], [])}
    for side, grid in _lash_cards(m):
        pts = v[grid]                                               # (rows, cols, 3)
        upper = pts[..., 1].mean() > v[slice(*facekit.PARTS[f"sclera_{side}"])][:, 1].mean()
        n = per_card if upper else max(per_card // 2, 1)
        s0 = (np.arange(n) + rng.uniform(0.1, 0.9, n)) / n
        reach = rng.uniform(0.75, 1.0, n) * (0.55 + 0.45 * np.sin(np.pi * s0) ** 0.5)   # shorter at the corners
        t = np.linspace(0.0, 1.0, n_t)[None] * reach[:, None]
        sway = rng.normal(0.0, 0.35 / (grid.shape[1] - 1), n)[:, None] * (t / np.maximum(t[:, -1:], 1e-6)) ** 2
        s = np.clip(s0[:, None] + sway, 0.0, 1.0)
        centre = _bilinear(pts, s, t)                               # (n, n_t, 3)
        along = _bilinear(pts, np.clip(s + 0.01, 0, 1), t) - _bilinear(pts, np.clip(s - 0.01, 0, 1), t)
        along /= np.maximum(np.linalg.norm(along, axis=-1, keepdims=True), 1e-9)
        half = 0.5 * width * np.linspace(1.0, 1.0 / 3.0, n_t)[None, :, None]
        ribbon = np.stack([centre - half * along, centre + half * along], 2)   # (n, n_t, 2, 3)
        vs, fs = per_side[side]
        base = sum(len(a) for a in vs)
        k = np.arange(n_t - 1)
        quad = np.concatenate([np.stack([2 * k, 2 * k + 1, 2 * k + 3], -1),
                               np.stack([2 * k, 2 * k + 3, 2 * k + 2], -1)])
        fs.append((base + (np.arange(n) * 2 * n_t)[:, None, None] + quad[None]).reshape(-1, 3))
        vs.append(ribbon.reshape(-1, 3))
    bsdf = {"type": "twosided", "bsdf": {"type": "diffuse", "reflectance": {"type": "rgb", "value": colour.tolist()}}}
    return {f"eyelashes_{side}": _shape(np.concatenate(vs), np.concatenate(fs), bsdf)
            for side, (vs, fs) in per_side.items()}


# -------------------------------------------------------------------------------------------- mouth

@functools.lru_cache(maxsize=4)
def _mouth_layout(m: ICTFaceModel) -> dict:
    """Per tooth vertex the fraction of the way from its tooth's biting edge to its root (0 at the
    edge; 1 on the teeth more than 12 mm behind the front of the arch, whose edges are not
    translucent), per gums_tongue vertex the tongue mask, and the parts' faces."""
    kit = m.data.kit
    x = np.asarray(kit.neutral, np.float64)
    ft = _material_faces(kit, "M_Teeth")
    out = {}
    for name, upper in (("teeth_upper", True), ("teeth_lower", False)):
        lo, hi = facekit.PARTS[name]
        f = ft[((ft >= lo) & (ft < hi)).all(1)] - lo
        p = x[lo:hi]
        comp = _components(f, hi - lo)                      # each tooth is a connected component
        edge = np.ones(hi - lo)
        for c in np.unique(comp):
            sel = comp == c
            if p[sel, 2].mean() < p[:, 2].max() - 12.0:       # molars and premolars: no translucent edge
                continue
            y = p[sel, 1]
            tip = y.min() if upper else y.max()
            edge[sel] = np.abs(y - tip) / max(np.ptp(y), 1e-6)
        out[name] = (f, edge)
    lo, hi = facekit.PARTS["gums_tongue"]
    fg = _material_faces(kit, "M_GumsTongue")
    out["gums_tongue"] = (fg[((fg >= lo) & (fg < hi)).all(1)] - lo, np.asarray(m.fields.tongue[lo:hi], np.float64))
    return out


def mouth(ident: dict, b=None, *, head=None, teeth_colour=None, gum_colour=None, tongue_colour=None,
          model=None) -> dict[str, dict]:
    """The inner mouth from ICT's parts: ``teeth_upper`` / ``teeth_lower`` (32 teeth; enamel
    ``roughplastic`` GGX 0.25 over ``teeth_colour``, turning to a translucent bluish grey over the
    last 12 % towards the biting edge of the incisors and canines) and ``gums_tongue`` (``gum_colour`` blending to
    ``tongue_colour`` over the albedo's tongue mask, wet: GGX 0.3). Defaults: the albedo's
    :data:`facejax.data.ict.albedo.PART_ALBEDO`. They move as ``ICT.head`` moves them (the lower teeth,
    gums and tongue with the jaw)."""
    m = _model(model)
    _check_ident(ident)
    b = _check_b(b, m)
    v = _head_verts(ident, b, head, m)
    pa = _albedo.PART_ALBEDO
    teeth = _rgb(pa["teeth"] if teeth_colour is None else teeth_colour, "teeth_colour")
    gums = _rgb(pa["gums"] if gum_colour is None else gum_colour, "gum_colour")
    tongue = _rgb(pa["tongue"] if tongue_colour is None else tongue_colour, "tongue_colour")
    layout = _mouth_layout(m)
    t = np.linspace(0.0, 1.0, 256)[:, None]
    enamel = _palette(_TEETH_EDGE + (teeth - _TEETH_EDGE) * _smoothstep(0.0, 0.12, t))
    out = {}
    for name in ("teeth_upper", "teeth_lower"):
        f, edge = layout[name]
        lo, hi = facekit.PARTS[name]
        out[name] = _shape(v[lo:hi], f, _coat(enamel, 0.25, 1.5), uv=_palette_uv(edge))
    f, mask = layout["gums_tongue"]
    lo, hi = facekit.PARTS["gums_tongue"]
    out["gums_tongue"] = _shape(v[lo:hi], f, _coat(_palette(gums + (tongue - gums) * t), 0.3, 1.4),
                                uv=_palette_uv(mask))
    return out


# --------------------------------------------------------------------------------------------- hair

def _hair_settings(ident, seed, colour, length_mm, thickness_mm):
    st = style(ident, _seed(seed))
    colour = np.asarray(st.hair_colour) if colour is None else _rgb(colour, "colour")
    length = st.hair_length_mm if length_mm is None else _positive(length_mm, "length_mm", 400.0)
    thick = float(np.clip(4.0 + 0.05 * length, 4.0, 14.0)) if thickness_mm is None else \
        _positive(thickness_mm, "thickness_mm", 30.0)
    return colour, length, thick


def _scalp_region(m: ICTFaceModel, v: np.ndarray, level: float = 0.5, subdivisions: int = 1):
    """The scalp of the skin ``v`` cut at ``fields.scalp == level``: points (P, 3), their smooth skin
    normals (P, 3), triangles (T, 3) and each point's distance (mm) to the cut (the hairline). Skin
    triangles near the scalp are first split in four ``subdivisions`` times (midpoints, so the pieces
    stay on the skin's facets), then clipped along the level line of the linearly interpolated mask."""
    n_skin = facekit.PARTS["skin"][1]
    x = v[:n_skin]
    f = np.asarray(m.data.skin_faces, np.int64)
    f = f[(f < facekit.PARTS["head_neck"][1]).all(1)]           # face and back of the head, not the sockets
    nrm = np.asarray(_mesh.vertex_normals(jnp.asarray(x, jnp.float32), jnp.asarray(m.data.skin_faces)), np.float64)
    s = np.asarray(m.fields.scalp[:n_skin], np.float64)
    f = f[(s[f] > 0.02).any(1)]
    used = np.unique(f)
    remap = np.full(n_skin, -1)
    remap[used] = np.arange(len(used))
    p, n, s, f = x[used], nrm[used], s[used], remap[f]
    for _ in range(subdivisions):
        e = np.sort(np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]]), 1)
        keys, inv = np.unique(e, axis=0, return_inverse=True)
        mid = len(p) + inv.reshape(3, -1).T                        # midpoints of (01), (12), (20)
        p = np.concatenate([p, 0.5 * (p[keys[:, 0]] + p[keys[:, 1]])])
        n = np.concatenate([n, 0.5 * (n[keys[:, 0]] + n[keys[:, 1]])])
        s = np.concatenate([s, 0.5 * (s[keys[:, 0]] + s[keys[:, 1]])])
        a, b_, c = f.T
        m01, m12, m20 = mid.T
        f = np.concatenate([np.stack([a, m01, m20], 1), np.stack([m01, b_, m12], 1), np.stack([m20, m12, c], 1),
                            np.stack([m01, m12, m20], 1)])
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    # no vertex right at the level (crossings there would make slivers): move the level line off them
    near = np.abs(s - level) < 0.03
    s = np.where(near, level + np.where(s >= level, 0.03, -0.03), s)
    inside = s >= level
    # clip the triangles that straddle the level line (Sutherland-Hodgman, keeps the winding); the
    # crossing on an edge is shared by the triangles on both sides
    e = np.sort(np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]]), 1)
    e = np.unique(e[inside[e[:, 0]] != inside[e[:, 1]]], axis=0)
    w = ((level - s[e[:, 0]]) / (s[e[:, 1]] - s[e[:, 0]]))[:, None]
    cross = len(p) + np.arange(len(e))
    lookup = {(int(i), int(j)): int(c) for (i, j), c in zip(e, cross)}
    p = np.concatenate([p, p[e[:, 0]] + w * (p[e[:, 1]] - p[e[:, 0]])])
    nc = n[e[:, 0]] + w * (n[e[:, 1]] - n[e[:, 0]])
    n = np.concatenate([n, nc / np.linalg.norm(nc, axis=1, keepdims=True)])
    keep = [f[inside[f].all(1)]]
    for tri in f[inside[f].any(1) & ~inside[f].all(1)]:
        poly = []
        for k in range(3):
            i, j = int(tri[k]), int(tri[(k + 1) % 3])
            if inside[i]:
                poly.append(i)
            if inside[i] != inside[j]:
                poly.append(lookup[(min(i, j), max(i, j))])
        keep.append(np.asarray([[poly[0], poly[k], poly[k + 1]] for k in range(1, len(poly) - 1)],
                               np.int64).reshape(-1, 3))
    f = np.concatenate(keep)
    used = np.unique(f)
    remap = np.full(len(p), -1)
    remap[used] = np.arange(len(used))
    p, n, f = p[used], n[used], remap[f]
    # distance to the hairline: to the cut points, densified along the boundary edges
    be = _directed_boundary(f)
    t = np.linspace(0.0, 1.0, 5)[:, None, None]
    line = (p[be[:, 0]][None] * (1 - t) + p[be[:, 1]][None] * t).reshape(-1, 3)
    dist = cKDTree(line).query(p)[0] if len(line) else np.full(len(p), np.inf)
    return p, n, f, dist


def _azimuth_uv(p: np.ndarray, f: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """UVs for an anisotropic hair BSDF: u round the head's vertical axis, v up; triangles across the
    seam at the back get copies of their low-u vertices at u + 1 (the textures repeat). Returns the
    vertex ids of the split mesh into the input, faces and uv."""
    zc = 0.5 * (p[:, 2].min() + p[:, 2].max())
    u = (np.arctan2(p[:, 0], p[:, 2] - zc) / (2 * np.pi)) % 1.0
    v = (p[:, 1] - p[:, 1].min()) / max(np.ptp(p[:, 1]), 1e-6)
    fu = u[f]
    seam = fu.max(1) - fu.min(1) > 0.5
    low = seam[:, None] & (fu < 0.5)
    src = np.arange(len(p))
    dup = np.unique(f[low])
    new = np.full(len(p), -1)
    new[dup] = len(p) + np.arange(len(dup))
    f = np.where(low, new[f], f)
    src = np.concatenate([src, dup])
    uv = np.stack([np.concatenate([u, u[dup] + 1.0]), np.concatenate([v, v[dup]])], -1)
    return src, f, uv


def hair(ident: dict, b=None, *, head=None, colour=None, length_mm: float | None = None,
         thickness_mm: float | None = None, seed: int = 0, subdivisions: int = 1, model=None) -> dict[str, dict]:
    """A hair shell over the ICT scalp of ``ident`` under ``b``: shape ``hair``.

    The scalp is the skin where :func:`facejax.data.ict.albedo.fields`' ``scalp`` mask is at least 0.5,
    cut exactly along that level (the skin's triangles there split ``subdivisions`` times first, so the
    hairline is smooth); it is offset along the skin's normals by ``thickness_mm`` (default
    ``clip(4 + 0.05 length, 4, 14)`` from :func:`style`'s length) tapering to 0.5 mm over the last 12 mm
    before the hairline, and closed (an inner surface 0.2 mm off the skin and a rim along the hairline)
    so every side faces outward. The shell follows the scalp: a close cut whatever the length (strands,
    :func:`hair_strands`, let long hair hang). BSDF as :func:`facejax.synth.head.hair`: two-sided, 88 %
    diffuse with a strand-clump texture, 12 % anisotropic GGX sheen."""
    m = _model(model)
    _check_ident(ident)
    b = _check_b(b, m)
    colour, length, thick = _hair_settings(ident, seed, colour, length_mm, thickness_mm)
    subdivisions = _count(subdivisions, "subdivisions", 0)
    v = _head_verts(ident, b, head, m)
    p, n, f, dist = _scalp_region(m, v, subdivisions=subdivisions)
    ramp = _smoothstep(0.0, 12.0, dist)
    offset = 0.5 + (thick - 0.5) * ramp
    outer, inner = p + offset[:, None] * n, p + 0.2 * n
    k = len(p)
    be = _directed_boundary(f)
    a, c = be[:, 0], be[:, 1]
    rim = np.concatenate([np.stack([a + k, c + k, c], 1), np.stack([a + k, c, a], 1)])
    verts = np.concatenate([outer, inner])
    faces = np.concatenate([f, f[:, ::-1] + k, rim])
    vol = np.einsum("ij,ij->", verts[faces[:, 0]], np.cross(verts[faces[:, 1]], verts[faces[:, 2]]))
    if vol < 0:
        faces = faces[:, ::-1]
    normals = np.concatenate([n, -n])
    src, faces, uv = _azimuth_uv(verts, faces)
    tex = _scene_files.hair_clump_texture(colour, _identity_hash(ident, _seed(seed)) % (2 ** 32))
    sheen = np.clip(0.55 + 0.45 * colour, 0.0, 1.0)
    bsdf = {"type": "twosided", "bsdf": {
        "type": "blendbsdf", "weight": 0.12,
        "bsdf_0": {"type": "diffuse", "reflectance": _bitmap(tex, wrap="repeat")},
        "bsdf_1": {"type": "roughconductor", "material": "none", "distribution": "ggx", "alpha_u": 0.35,
                   "alpha_v": 0.06, "specular_reflectance": {"type": "rgb", "value": sheen.tolist()}}}}
    return {"hair": _shape(verts[src], faces, bsdf, uv=uv, normals=normals[src])}


def hair_strands(ident: dict, b=None, *, head=None, colour=None, length_mm: float | None = None,
                 thickness_mm: float | None = None, n_strands: int | None = None, points: int = 12,
                 radius_mm: float = 0.2, seed: int = 0, model=None) -> dict[str, dict]:
    """Strand hair draped over the ICT scalp of ``ident``: shape ``hair``, ``n_strands`` Mitsuba
    ``linearcurve`` polylines of ``points`` control points with Mitsuba's ``hair`` BSDF (absorption
    fitted to the colour, as :func:`facejax.synth.head.hair_strands`).

    Roots are spread by area over the scalp (as :func:`hair`'s), each at a random height in the
    shell's thickness. A strand is grown in ``length_mm / (points - 1)`` steps (with momentum and a
    gentle sideways wave): swept back (combed along the skin away from a point in front of the
    forehead's hairline) while it rests on the head, pulled down by gravity, and pushed back out
    whenever it would come closer to the skin than its height (so it rests on the head where the head
    is below it and hangs free elsewhere). Over the face (the albedo's ``front`` region below the
    hairline) a strand stops at the hairline; elsewhere long hair falls past it (round the ears, the
    nape, the shoulders). A strand also ends where that push would stall it or turn it back.
    Default ``n_strands``: about four layers over the scalp, 12,000 to 40,000, more for short hair.
    Render the skin with :func:`skin`'s ``hair_colour`` so the scalp between the strands reads as hair."""
    m = _model(model)
    _check_ident(ident)
    b = _check_b(b, m)
    colour, length, thick = _hair_settings(ident, seed, colour, length_mm, thickness_mm)
    radius = _positive(radius_mm, "radius_mm", 2.0)
    points = _count(points, "points", 2)
    v = _head_verts(ident, b, head, m)
    rng = np.random.default_rng(_identity_hash(ident, _seed(seed)) % (2 ** 32))
    p, n, f, _dist = _scalp_region(m, v, subdivisions=1)
    area = 0.5 * np.linalg.norm(np.cross(p[f[:, 1]] - p[f[:, 0]], p[f[:, 2]] - p[f[:, 0]]), axis=1)
    if n_strands is None:       # about four layers over the scalp, each strand 2 r wide along its reach
        n_strands = int(np.clip(4 * area.sum() / (2 * radius * min(length, 100.0)), 12000, 40000))
    n_strands = _count(n_strands, "n_strands", 1)
    pick = rng.choice(len(f), n_strands, p=area / area.sum())
    w = rng.dirichlet(np.ones(3), n_strands)
    root = np.einsum("sk,skd->sd", w, p[f[pick]])
    rn = np.einsum("sk,skd->sd", w, n[f[pick]])
    rn /= np.linalg.norm(rn, axis=1, keepdims=True)
    # the skin the strands drape over: every skin triangle (the sockets lie inside the head)
    n_skin = facekit.PARTS["skin"][1]
    sf = np.asarray(m.data.skin_faces, np.int64)
    index = _mesh.surface_index(_mesh.Mesh(v[:n_skin], sf))
    skin_n = np.asarray(_mesh.vertex_normals(jnp.asarray(v[:n_skin], jnp.float32), jnp.asarray(sf)), np.float64)
    fld = m.fields
    stop_field = np.asarray(fld.front, np.float64)[:n_skin] * (1.0 - np.asarray(fld.scalp, np.float64)[:n_skin])
    height = 0.5 + (thick - 0.5) * rng.uniform(0.15, 1.0, n_strands)
    # swept back: combed away from a point in front of the middle of the forehead's hairline
    mid = np.abs(p[:, 0]) < 10.0
    source = p[mid][np.argmax(p[mid, 2])] + np.array([0.0, -10.0, 30.0])
    step = length / (points - 1)
    pos = root + 0.5 * rn
    out = [pos]
    alive = np.ones(n_strands, bool)
    d_prev = np.zeros_like(pos)
    wave_phase = rng.uniform(0, 2 * np.pi, n_strands)
    for k in range(1, points):
        loc = _mesh.locate(pos, index)
        nn = np.einsum("sk,skd->sd", loc.bary, skin_n[sf[loc.face_ids]])
        nn /= np.linalg.norm(nn, axis=1, keepdims=True)
        away = pos - source
        away -= np.sum(away * nn, 1, keepdims=True) * nn
        away /= np.maximum(np.linalg.norm(away, axis=1, keepdims=True), 1e-9)
        grav = np.array([0.0, -1.0, 0.0])
        resting = (loc.distance < height + 3.0)[:, None]          # combed while on the head, else it falls
        d = 0.5 * (0.6 * resting * away + 0.8 * grav[None]) + 0.5 * d_prev
        side = np.cross(nn, d)
        d = d + 0.15 * np.sin(wave_phase + 1.3 * k)[:, None] * side
        d /= np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-9)
        new = pos + step * d
        loc = _mesh.locate(new, index)
        nn = np.einsum("sk,skd->sd", loc.bary, skin_n[sf[loc.face_ids]])
        nn /= np.linalg.norm(nn, axis=1, keepdims=True)
        h = np.sum((new - loc.points) * nn, 1)
        lift = np.clip(height * min(1.0, 2.0 * k / (points - 1)), 0.5, None)
        near = (h < lift) & (loc.distance < step)           # (far below the neck's edge it hangs free)
        new = np.where(near[:, None], loc.points + lift[:, None] * nn, new)
        # over the face below the hairline a strand stops (stays where it was)
        stop = np.einsum("sk,sk->s", loc.bary, stop_field[sf[loc.face_ids]]) > 0.5
        # ... and where the push out of the skin stalls it or turns it back (a kink the tube
        # stand-in of skin.render could not follow)
        moved = new - pos
        dist = np.linalg.norm(moved, axis=1)
        stall = dist < 0.3 * step
        if k > 1:
            stall |= np.sum(moved * (pos - out[-2]), 1) <= 0.0
        alive &= ~stop & ~stall
        new = np.where(alive[:, None], new, pos)
        d_prev = np.where(alive[:, None], moved / np.maximum(dist, 1e-9)[:, None], d_prev)
        pos = new
        out.append(pos)
    strands = np.stack(out, 1)
    if not np.isfinite(strands).all():
        raise ValueError("generated hair strands are not finite (check the identity and blendweights)")
    moved = np.linalg.norm(np.diff(strands, axis=1), axis=-1) > 1e-6      # a stopped strand stops moving
    n_pts = 1 + np.cumprod(moved, axis=1).sum(1)
    keep = [strands[i, :n_pts[i]] for i in np.flatnonzero(n_pts >= 2)]
    if not keep:
        raise ValueError("no hair strand grew (the scalp is empty or length_mm too short)")
    bsdf = _scene_files.hair_bsdf(colour)
    radii = [radius * (1.0 - 0.5 * np.linspace(0.0, 1.0, len(p))) for p in keep]     # tapering to half at the tip
    return {"hair": {"type": "linearcurve", "filename": _scene_files.curves_file(keep, radii), "bsdf": bsdf}}


# ---------------------------------------------------------------------------------------- shoulders

def _neck_edge(m: ICTFaceModel, v: np.ndarray, n_around: int) -> tuple[np.ndarray, np.ndarray, float]:
    """The skin's open edge (the bottom of ICT's neck, sloping from the chest up to the upper back)
    resampled at ``n_around`` azimuths round the head's vertical axis (phi = 0 at the front, +x at
    +90 degrees): points (n_around, 3), the skin's outward normals there, and the axis' z."""
    f = np.asarray(m.data.skin_faces, np.int64)
    loops = _mesh.boundary_loops(f)
    loop = max(loops, key=len)
    q = v[loop]
    zc = 0.5 * (q[:, 2].min() + q[:, 2].max())
    phi = np.arctan2(q[:, 0], q[:, 2] - zc)
    order = np.argsort(phi)
    phi, q = phi[order], q[order]
    grid = np.linspace(-np.pi, np.pi, n_around, endpoint=False) + np.pi / n_around
    ext = np.concatenate([phi - 2 * np.pi, phi, phi + 2 * np.pi])
    pts = np.stack([np.interp(grid, ext, np.tile(q[:, k], 3)) for k in range(3)], -1)
    return pts, grid, float(zc)


def shoulders(ident: dict, b=None, *, head=None, colour=None, width_mm: float | None = None, seed: int = 0,
              n_around: int = 96, model=None) -> dict[str, dict]:
    """A clothed torso under ICT's neck: shape ``shoulders``. Its collar follows the sloping edge where
    the neck ends (low at the chest, high at the upper back), hugging the skin 3 mm off it and 12 mm
    above the edge, so the edge never shows; below, the sections slope out to the shoulders
    (half-breadth ``width_mm``, default 180-205 mm with masculinity) and go straight down as
    superellipses, as
    :func:`facejax.synth.head.shoulders`. colour: linear RGB (default :func:`style`). A closed mesh with
    a two-sided diffuse cloth BSDF."""
    m = _model(model)
    _check_ident(ident)
    b = _check_b(b, m)
    st = style(ident, _seed(seed))
    colour = np.asarray(st.cloth_colour) if colour is None else _rgb(colour, "colour")
    masc = float(np.asarray(ident["albedo"]["traits"])[0])
    W = 180.0 + 25.0 * masc if width_mm is None else _positive(width_mm, "width_mm", 400.0)
    n_around = _count(n_around, "n_around", 16)
    v = _head_verts(ident, b, head, m)
    edge, phi, zc = _neck_edge(m, v, n_around)
    radial = np.stack([np.sin(phi), np.zeros_like(phi), np.cos(phi)], -1)
    y_side = float(np.interp(np.pi / 2, phi, edge[:, 1]))
    depth = 0.5 * (edge[:, 2].max() - edge[:, 2].min())
    # the collar hugs the neck: 3 mm off the skin, 12 mm above the edge
    n_skin = facekit.PARTS["skin"][1]
    sf = np.asarray(m.data.skin_faces, np.int64)
    loc = _mesh.locate(edge + np.array([0.0, 12.0, 0.0]), _mesh.Mesh(v[:n_skin], sf))
    skin_n = np.asarray(_mesh.vertex_normals(jnp.asarray(v[:n_skin], jnp.float32), jnp.asarray(sf)), np.float64)
    nn = np.einsum("sk,skd->sd", loc.bary, skin_n[sf[loc.face_ids]])
    nn /= np.linalg.norm(nn, axis=1, keepdims=True)
    rows = [loc.points + 3.0 * nn, edge + 5.0 * radial, edge + 9.0 * radial - [0.0, 5.0, 0.0]]
    # then superellipse sections (height below the edge at the sides, half-width, half-depth,
    # exponent: rounder at the top, boxier below), blended in from sections that follow the edge
    prof = np.array([[-22.0, W - 42, depth + 8, 2.2], [-40.0, W - 14, depth + 14, 2.5], [-60.0, W - 2, depth + 18, 2.8],
                     [-95.0, W, depth + 20, 3.0], [-160.0, W - 8, depth + 20, 3.0], [-330.0, W - 16, depth + 16, 3.0]])
    blend = [0.5, 0.85, 1.0, 1.0, 1.0, 1.0]
    s, c = np.sin(phi), np.cos(phi)
    for (dy, A, C, P), beta in zip(prof, blend):
        e = 2.0 / P
        sec = np.stack([A * np.sign(s) * np.abs(s) ** e, np.full_like(phi, y_side + dy),
                        zc + 8.0 + C * np.sign(c) * np.abs(c) ** e], -1)
        follow = edge + 14.0 * radial + np.array([0.0, dy + 10.0, 0.0])
        row = (1 - beta) * follow + beta * sec
        row[:, 1] = np.minimum(row[:, 1], rows[-1][:, 1] - 4.0)          # every column keeps going down
        rows.append(row)
    grid = np.stack(rows)                                                  # (R, n_around, 3), top first
    R = len(grid)
    verts = np.concatenate([grid[::-1].reshape(-1, 3), grid[0].mean(0, keepdims=True) - [0.0, 30.0, 0.0],
                            grid[-1].mean(0, keepdims=True)])
    i, j = np.meshgrid(np.arange(n_around), np.arange(R - 1))
    a_ = (j * n_around + i).ravel()
    b_ = (j * n_around + (i + 1) % n_around).ravel()
    quads = np.concatenate([np.stack([a_, b_, b_ + n_around], -1), np.stack([a_, b_ + n_around, a_ + n_around], -1)])
    ring = np.arange(n_around)
    top = (R - 1) * n_around + ring
    caps = np.concatenate([np.stack([top, np.roll(top, -1), np.full_like(ring, len(verts) - 2)], -1),
                           np.stack([np.roll(ring, -1), ring, np.full_like(ring, len(verts) - 1)], -1)])
    faces = np.concatenate([quads, caps])
    vol = np.einsum("ij,ij->", verts[faces[:, 0]], np.cross(verts[faces[:, 1]], verts[faces[:, 2]]))
    if vol < 0:
        faces = faces[:, ::-1]
    bsdf = {"type": "twosided", "bsdf": {"type": "diffuse", "reflectance": {"type": "rgb", "value": colour.tolist()}}}
    return {"shoulders": _shape(verts, faces, bsdf)}


# -------------------------------------------------------------------------------------------- scene

_eyes, _mouth, _hair, _shoulders = eyes, mouth, hair, shoulders


def scene(ident: dict, b=None, *, eyes: bool = True, lashes: bool = True, mouth: bool = True,
          hair: bool | str = True, shoulders: bool = True, background: bool = True, seed: int = 0,
          facing=(0.0, 0.0, 1.0), head=None, model=None) -> dict[str, dict]:
    """Every part of the ICT head of ``ident`` under blendweights ``b`` (ICT's 53; None: neutral) but
    the skin (:func:`skin`), each switchable: name -> Mitsuba shape dict (names in :data:`LABELS`),
    the ``extras`` of :func:`facejax.render.skin.render`. hair: True or "shell" (:func:`hair`),
    "strands" (:func:`hair_strands`), "auto" (strands for hair longer than 60 mm, which hangs, else
    the shell), or False; appearance from :func:`style` (``seed``); facing: the
    backdrop's normal, towards the camera (:func:`facejax.synth.head.background`); head: the head's
    vertices (``ICT.head(ident, b)``) when already computed (else computed once here)."""
    if hair not in (True, False, "shell", "strands", "auto"):
        raise ValueError(f"hair must be True, False, 'shell', 'strands' or 'auto', got {hair!r}")
    m = _model(model)
    _check_ident(ident)
    b = _check_b(b, m)
    seed = _seed(seed)
    st = style(ident, seed)
    need = eyes or lashes or mouth or hair or shoulders
    v = _head_verts(ident, b, head, m) if need else None
    kw = dict(head=v, model=m)
    out = {}
    if eyes:
        out.update(_eyes(ident, b, seed=seed, **kw))
    if lashes:
        out.update(eyelashes(ident, b, seed=seed, **kw))
    if mouth:
        out.update(_mouth(ident, b, **kw))
    if hair == "auto":
        hair = "strands" if st.hair_length_mm > _HANGS_MM else "shell"
    if hair:
        out.update(hair_strands(ident, b, seed=seed, **kw) if hair == "strands" else _hair(ident, b, seed=seed, **kw))
    if shoulders:
        out.update(_shoulders(ident, b, seed=seed, **kw))
    if background:
        out.update(_head.background(st.backdrop_colour, facing=facing))
    return out


def extra_labels(extras: dict) -> dict[str, str]:
    """Label names (``LABEL_NAMES``) of the shapes in ``extras`` (from :func:`scene`)."""
    unknown = sorted(set(extras) - set(LABELS))
    if unknown:
        raise ValueError(f"no label for extra shapes {unknown}; known: {sorted(LABELS)}")
    return {k: LABEL_NAMES[LABELS[k]] for k in extras}


# ------------------------------------------------------------------------------------------- render

def portrait_camera(size: int = 256, *, yaw_deg: float = 0.0, pitch_deg: float = 0.0, distance_mm: float = 760.0,
                    fov_deg: float = 30.0, target=TARGET) -> _camera.Camera:
    """A square head-and-shoulders camera for the ICT head: ``distance_mm`` from ``target`` (default
    :data:`TARGET`), turned ``yaw_deg`` round the vertical axis (positive towards the subject's left,
    +x) and ``pitch_deg`` up, horizontal field of view ``fov_deg`` (30 degrees frames about 400 mm)."""
    size = _count(size, "size", 1)
    for name, x, lim in (("yaw_deg", yaw_deg, 180.0), ("pitch_deg", pitch_deg, 89.0)):
        if isinstance(x, bool) or not np.isscalar(x) or not np.isfinite(x) or abs(x) > lim:
            raise ValueError(f"{name} must be a number in [-{lim}, {lim}], got {x!r}")
    d = _positive(distance_mm, "distance_mm", 1e5)
    tgt = np.asarray(target, np.float64)
    a, e = np.radians(yaw_deg), np.radians(pitch_deg)
    eye = tgt + d * np.array([np.sin(a) * np.cos(e), np.sin(e), np.cos(a) * np.cos(e)])
    return _camera.camera(size, size, eye=eye, target=tgt, fov_deg=_positive(fov_deg, "fov_deg", 179.0))


@functools.lru_cache(maxsize=1)
def _studio():
    return _lighting.envmap_emitter(_lighting.studio())


def render(ident: dict, b=None, cam: _camera.Camera | None = None, *, hair: bool | str = "auto",
           envmap: dict | None = None, lights=(), spp: int = 16, irradiance_samples: int = 128, seed: int = 0,
           exposure: float = 1.0, parts: dict | None = None, model=None, **kw) -> _skin.SkinRender:
    """Render the full ICT head of ``ident`` under ``b`` from ``cam`` (default :func:`portrait_camera`
    at 256 px) with :func:`facejax.render.skin.render`: the skin of :func:`skin` with its labels (the
    scalp tinted with the hair colour when there is hair), every part of :func:`scene` with theirs
    (``hair`` as there, default "auto"; the backdrop faces the camera; ``parts``: further keyword
    arguments for :func:`scene`, e.g. ``{"shoulders": False}``). envmap / lights: Mitsuba emitters
    (default the procedural studio map, :func:`facejax.render.lighting.studio`); ``seed`` sets the
    style and the render's samples; other keywords go to ``skin.render``. Returns its
    :class:`facejax.render.skin.SkinRender`."""
    m = _model(model)
    _check_ident(ident)
    b = _check_b(b, m)
    cam = portrait_camera(256) if cam is None else _camera.check_camera(cam)
    v = _head_verts(ident, b, None, m)
    s = skin(ident, b, head=v, hair_colour=style(ident, _seed(seed)).hair_colour if hair else None, model=m)
    eye = np.linalg.inv(np.asarray(cam.world_to_camera, np.float64))[:3, 3]
    facing = np.array([eye[0], 0.0, eye[2]]) if np.hypot(eye[0], eye[2]) > 1e-6 else np.array([0.0, 0.0, 1.0])
    extras = scene(ident, b, hair=hair, seed=seed, head=v, model=m, **{"facing": facing, **(parts or {})})
    env = _studio() if envmap is None and not lights else envmap
    return _skin.render(s.verts, s.faces, cam, albedo=s.albedo, uv=s.uv, skin_labels=s.labels, envmap=env,
                        lights=lights, spp=spp, irradiance_samples=irradiance_samples, seed=seed, exposure=exposure,
                        extras=extras, extra_labels=extra_labels(extras), **kw)
