"""The non-skin parts of a full-head synthetic scene: eyes, inner mouth, hair, clothing and a backdrop.

:func:`scene` returns Mitsuba shape dicts for one SynthFaceDB identity and expression, ready to pass
as ``extras`` to :func:`facejax.render.skin.render` (which renders them, lets them shadow and hide the
skin, and labels them with :func:`extra_labels`). Every component is built from the identity's own
geometry, in the canonical face frame (mm; x to the subject's left, y up, z out of the face):

- **eyes**: an eyeball sphere (radius ``EYEBALL_RADIUS`` = 12 mm) at each of the rig's eye centres
  with a wet coating over a sclera / iris / pupil texture, a cornea cap bulging 1.3 mm in front of it
  (its coating gives the environment's catch-light), and a dark-pink lining behind the lid aperture.
- **mouth**: a dark cavity behind the lips, upper and lower tooth rows with gums, and a tongue; the
  lower half of the cavity, the lower teeth and the tongue move with the mandible
  (:func:`facejax.data.synthfaces.expressions.jaw_pose` / ``move_jaw``).
- **hair**: a shell offset outward from the head surface above a hairline that runs round the whole
  head (SynthFaceDB's surface function evaluated beyond its UV domain, closed at the crown), with an
  anisotropic sheen; colour and length per identity.
- **shoulders**: a clothed torso whose collar hides the bottom edge of the neck.
- **background**: a diffuse backdrop plane.

SynthFaceDB's skin is one open sheet that also covers the eye apertures and the mouth slit (painted
with the albedo's sclera and a dark seam). Eyeballs and teeth sit *behind* that sheet, so render the
skin on :func:`open_topology` (a topology with those openings cut out) to see them::

    top = head.open_topology(sf.topology.grid_for("5k"))
    verts, albedo = sf.face(ident, top.uv, b), sf.albedo(ident, top.uv, b)
    extras = head.scene(ident, b)
    skin.render(verts, top.faces, cam, albedo=albedo, uv=top.uv, envmap=env, extras=extras,
                extra_labels=head.extra_labels(extras))

Appearance parameters the identity does not have (hair colour and length, clothing and backdrop
colour) come from :func:`style`: a deterministic function of the identity's arrays and a ``seed``.
Meshes are written as binary PLY files, named by their content, into one temporary folder per
process (removed at exit); the returned dicts reference them by file name.
"""

from __future__ import annotations

import hashlib
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from scipy.interpolate import PchipInterpolator

from facejax.data import synthfaces as sf
from facejax.data.synthfaces import expressions as _expr
from facejax.data.synthfaces import layout as L
from facejax.geometry import mesh as _mesh
from facejax.render import _mitsuba
from facejax.render.skin import LABEL_NAMES
from facejax.synth.scene_files import check_rgb as _rgb
from facejax.synth.scene_files import check_seed as _seed
from facejax.synth.scene_files import mesh_shape as _shape
from facejax.synth.scene_files import ply as _ply
from facejax.synth import scene_files as _scene_files

__all__ = ["LABEL_NAMES", "LABELS", "EYEBALL_RADIUS", "CORNEA_RADIUS", "CORNEA_OFFSET", "Style", "style",
           "style_from_traits", "eyes", "mouth", "hair", "hair_strands", "hairline", "shoulders", "background", "scene", "extra_labels",
           "open_topology", "iris_colour"]

# Segmentation labels (ids = index into skin.LABEL_NAMES)
_ID = {name: i for i, name in enumerate(LABEL_NAMES)}
# Every shape name the builders below produce -> its label id.
LABELS = {
    **{f"{part}_{side}": _ID["eyes"] for part in ("eyeball", "cornea", "eye_lining") for side in ("left", "right")},
    "mouth_cavity": _ID["inner_mouth"], "teeth_upper": _ID["inner_mouth"], "teeth_lower": _ID["inner_mouth"],
    "tongue": _ID["inner_mouth"], "hair": _ID["hair"], "shoulders": _ID["clothing"],
    "background": _ID["background"],
}

EYEBALL_RADIUS = _expr.EYEBALL_RADIUS     # 12 mm, the rig's eyeball
CORNEA_RADIUS = 7.8                        # mm, Gullstrand's eye: anterior corneal curvature
CORNEA_OFFSET = 5.5                        # mm from the eyeball centre: the apex stands 1.3 mm proud
_CORNEA_IOR = 1.376
_PUPIL_MM, _IRIS_MM = 2.2, 6.0             # radii, as in SynthFaceDB's albedo
_SCLERA = np.array([0.72, 0.68, 0.63])
_LINING = np.array([0.42, 0.16, 0.14])     # conjunctiva / caruncle
_EYE_TEX = (256, 512)                      # (rows over the polar angle, columns over the azimuth)


# ----------------------------------------------------------------------------------------- validation

def _check_ident(ident) -> dict:
    need = ("head_width", "head_depth", "head_height", "height_scale", "neck_radius", "skin_tone", "iris",
            "traits", "residual_xy", "expr_gain", "hinge")
    if not isinstance(ident, dict) or any(k not in ident for k in need):
        raise ValueError(f"ident must be a SynthFaceDB identity dict (sample_identity) with keys {need}")
    if np.ndim(ident["head_width"]) != 0:
        raise ValueError("ident must be a single identity, not a batch (leading axis)")
    for k in need:
        if not np.isfinite(np.asarray(ident[k], np.float64)).all():
            raise ValueError(f"ident[{k!r}] must be finite, found NaN or inf")
    return ident


def _check_b(b):
    if b is None:
        return None
    a = np.asarray(b, np.float64)
    if a.shape != (sf.N_EXPRESSIONS,) or not np.isfinite(a).all():
        raise ValueError(f"b must be None or a finite ({sf.N_EXPRESSIONS},) blendweight vector, got shape {a.shape}")
    return jnp.asarray(a, jnp.float32)


def _positive(x, name: str, hi: float = np.inf) -> float:
    if isinstance(x, bool) or not np.isscalar(x) or not np.isfinite(x) or not 0.0 < x <= hi:
        raise ValueError(f"{name} must be a number in (0, {hi}] mm, got {x!r}")
    return float(x)


def _unit(x, name: str) -> np.ndarray:
    a = np.asarray(x, np.float64)
    if a.shape != (3,) or not np.isfinite(a).all() or np.linalg.norm(a) < 1e-9:
        raise ValueError(f"{name} must be a finite non-zero (3,) direction, got {x!r}")
    return a / np.linalg.norm(a)


# --------------------------------------------------------------------------------------- mesh helpers

def _grid_faces(n_u: int, n_v: int, periodic: bool) -> np.ndarray:
    """Two triangles per cell of an n_v x n_u vertex grid (vertex ``j * n_u + i``), counter-clockwise
    when u runs to the right and v up; with ``periodic`` column n_u - 1 joins column 0."""
    i, j = np.meshgrid(np.arange(n_u if periodic else n_u - 1), np.arange(n_v - 1))
    a = (j * n_u + i).ravel()
    b = (j * n_u + (i + 1) % n_u).ravel()
    c, d = a + n_u, b + n_u
    return np.concatenate([np.stack([a, b, d], -1), np.stack([a, d, c], -1)]).astype(np.int64)


def _fan(ring: np.ndarray, pole: int, flip: bool) -> np.ndarray:
    """Triangles joining a closed ring of vertex indices to a pole vertex."""
    f = np.stack([ring, np.roll(ring, -1), np.full_like(ring, pole)], -1)
    return f[:, ::-1] if flip else f


def _ellipsoid(n_lat: int = 16, n_lon: int = 32) -> tuple[np.ndarray, np.ndarray]:
    """A unit UV sphere mesh, outward-facing, poles on +-y."""
    th = np.linspace(0.0, np.pi, n_lat + 1)[1:-1]
    ph = np.linspace(0.0, 2 * np.pi, n_lon, endpoint=False)
    T, P = np.meshgrid(th[::-1], ph, indexing="ij")             # rows from the south pole up
    v = np.stack([np.sin(T) * np.sin(P), np.cos(T), np.sin(T) * np.cos(P)], -1).reshape(-1, 3)
    v = np.concatenate([v, [[0.0, -1.0, 0.0], [0.0, 1.0, 0.0]]])
    f = [_grid_faces(n_lon, n_lat - 1, True),
         _fan(np.arange(n_lon), len(v) - 2, True), _fan(np.arange(n_lon) + (n_lat - 2) * n_lon, len(v) - 1, False)]
    return v, np.concatenate(f)


def _outward(v: np.ndarray, f: np.ndarray) -> np.ndarray:
    """Faces of a closed, consistently wound mesh turned so that they face outward (positive volume)."""
    a, b, c = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
    return f if np.einsum("ij,ij->", a, np.cross(b, c)) > 0 else f[:, ::-1]


def _frame(z) -> np.ndarray:
    """A rotation (3, 3) whose third column is the unit vector ``z`` (the first stays near world x)."""
    z = np.asarray(z, np.float64) / np.linalg.norm(z)
    x = np.cross([0.0, 1.0, 0.0], z)
    x = x / np.linalg.norm(x) if np.linalg.norm(x) > 1e-6 else np.array([1.0, 0.0, 0.0])
    return np.stack([x, np.cross(z, x), z], -1)


def _transform(rotation=np.eye(3), translation=(0.0, 0.0, 0.0), scale=1.0):
    m = np.eye(4)
    m[:3, :3] = np.asarray(rotation, np.float64) * np.asarray(scale, np.float64)
    m[:3, 3] = translation
    return _mitsuba.mi().ScalarTransform4f(m.tolist())


def _bitmap(img: np.ndarray, filter_type: str = "bilinear") -> dict:
    mi = _mitsuba.mi()
    return {"type": "bitmap", "bitmap": mi.Bitmap(np.ascontiguousarray(np.clip(img, 0, 1), np.float32)),
            "raw": True, "filter_type": filter_type}


_BUCKET = 4096      # surface queries are padded to multiples of this: one compiled shape serves them all
_face = jax.jit(sf.face)
_rig = jax.jit(_expr.rig)
_jaw = jax.jit(lambda ident, b, p, w: _expr.move_jaw(p, _expr.rig(ident), _expr.jaw_pose(ident, b), w))


def _padded(x: np.ndarray, bucket: int) -> np.ndarray:
    n = len(x)
    return np.concatenate([x, np.repeat(x[-1:], -n % bucket, 0)])


def _surface(ident, fx, fy, b) -> np.ndarray:
    """SynthFaceDB's surface at canonical points (mm), also outside the UV domain (the base head's
    elliptic sections continue round the back and up to the crown). Neutral when ``b`` is None."""
    uv = np.stack([np.ravel(fx) / (2 * L.FX_MAX) + 0.5, (np.ravel(fy) - L.FY_MIN) / (L.FY_MAX - L.FY_MIN)], -1)
    b = jnp.zeros(sf.N_EXPRESSIONS) if b is None else b
    p = _face(ident, jnp.asarray(_padded(uv, _BUCKET), jnp.float32), b)
    return np.asarray(p, np.float64)[:len(uv)].reshape(np.shape(fx) + (3,))


def _normals(v, f) -> np.ndarray:
    return np.asarray(_mesh.vertex_normals(jnp.asarray(v, jnp.float32), jnp.asarray(f)), np.float64)


def _lids(fx) -> tuple[np.ndarray, np.ndarray]:
    """``layout.lid_upper`` and ``lid_lower`` in numpy (the layout's are jnp: a compile per array shape)."""
    t = np.clip((np.abs(fx) - L.EYE[0]) / L.EYE_HALF_WIDTH, -1.0, 1.0)
    return L.EYE[1] + L.LID_UP * (1.0 - t * t) * (1.0 - 0.15 * t), L.EYE[1] - L.LID_LOW * (1.0 - t * t)


def _lip_line(fx) -> np.ndarray:
    """``layout.lip_line`` in numpy."""
    return L.MOUTH_Y + 1.5 * (np.asarray(fx) / L.MOUTH_HALF_WIDTH) ** 2


# -------------------------------------------------------------------------------------------- style

class Style(NamedTuple):
    """Per-identity appearance of the non-skin parts (linear RGB in [0, 1], mm)."""
    hair_colour: tuple
    hair_length_mm: float
    iris_colour: tuple
    cloth_colour: tuple
    backdrop_colour: tuple


_BLOND, _BLACK = np.array([0.40, 0.28, 0.15]), np.array([0.012, 0.010, 0.009])
_CLOTH = np.array([[0.05, 0.07, 0.16], [0.18, 0.18, 0.18], [0.04, 0.04, 0.04], [0.25, 0.05, 0.06],
                   [0.06, 0.14, 0.08], [0.55, 0.53, 0.48], [0.12, 0.20, 0.32], [0.35, 0.22, 0.10]])


def _identity_hash(ident: dict, seed: int) -> int:
    h = hashlib.sha256(str(seed).encode())
    for k in sorted(ident):
        h.update(k.encode())
        h.update(np.ascontiguousarray(np.asarray(ident[k], np.float32)).tobytes())
    return int.from_bytes(h.digest()[:8], "little")


def iris_colour(ident: dict) -> np.ndarray:
    """SynthFaceDB's iris albedo for ``ident["iris"]`` (0 dark brown .. 1 blue), as in its albedo map."""
    return np.array([0.06, 0.03, 0.015]) + float(ident["iris"]) * np.array([0.05, 0.12, 0.25])


def style(ident: dict, seed: int = 0) -> Style:
    """Hair colour and length, iris, clothing and backdrop colours of ``ident``: a deterministic function
    of the identity's arrays and ``seed`` (another seed restyles the same person).

    Hair is darker on darker skin (melanin), greyer with age (trait 1), more often short with
    masculinity (trait 0): short 15-50 mm, long 70-220 mm. The iris is SynthFaceDB's own colour."""
    _check_ident(ident)
    rng = np.random.default_rng(_identity_hash(ident, _seed(seed)))
    masc, age = (float(t) for t in np.asarray(ident["traits"])[:2])
    return style_from_traits(rng, masc, age, float(ident["skin_tone"]), iris_colour(ident))


def style_from_traits(rng: np.random.Generator, masculinity: float, age: float, skin_tone: float, iris) -> Style:
    """The :class:`Style` draws of :func:`style` from an identity's traits (masculinity and age in
    [0, 1], skin tone) and iris colour, with ``rng`` seeded by the identity: shared by every face
    model's head scenes (:func:`facejax.synth.ict_head.style`), so hair and clothes follow the same
    recipe whatever the face."""
    masc = masculinity
    melanin = float(np.clip(0.25 + 0.7 * skin_tone + 0.3 * rng.normal(), 0.0, 1.0))
    colour = np.exp((1 - melanin) * np.log(_BLOND) + melanin * np.log(_BLACK))    # log-blend: melanin absorbs
    red = float(np.clip(rng.normal(0.05, 0.2), 0.0, 1.0)) * (1.0 - melanin)       # pheomelanin: auburn, rare
    colour = colour * np.array([1.0 + 0.8 * red, 1.0 - 0.1 * red, 1.0 - 0.45 * red])
    grey = float(np.clip((age - 0.6) / 0.4, 0.0, 1.0)) * rng.uniform(0.4, 1.0)
    colour = (1 - grey) * colour + grey * np.array([0.40, 0.40, 0.39])
    short = rng.uniform() < 0.15 + 0.7 * masc
    length = rng.uniform(15.0, 50.0) if short else rng.uniform(70.0, 220.0)
    cloth = np.clip(_CLOTH[rng.integers(len(_CLOTH))] * rng.uniform(0.8, 1.2, 3), 0.0, 1.0)
    backdrop = np.clip(rng.uniform(0.15, 0.45) * (1.0 + rng.uniform(-0.15, 0.15, 3)), 0.0, 1.0)
    tup = lambda a: tuple(float(x) for x in np.clip(a, 0.0, 1.0))   # noqa: E731
    return Style(tup(colour), float(length), tup(np.asarray(iris)), tup(cloth), tup(backdrop))


# --------------------------------------------------------------------------------------------- eyes

def _eye_texture(sphere_radius: float, gaze: np.ndarray, iris, seed: int, pupil_mm: float = _PUPIL_MM
                 ) -> np.ndarray:
    """Texture of a sphere of ``sphere_radius`` mm whose eye looks along ``gaze`` (3,), in Mitsuba's
    sphere parametrisation of an unrotated sphere (row = polar angle from world +z, v = theta / pi,
    first row on +z; column = azimuth from +x towards +y). The pattern (pupil, iris with radial fibres,
    limbal ring, sclera) is a function of ``rho``, the distance from the gaze axis, so the eyeball and
    the cornea cap agree at the limbus. Painting the gaze into the texture rather than rotating the
    sphere keeps ``to_world`` a pure translate-and-scale (Mitsuba warns about any other)."""
    rows, cols = _EYE_TEX
    theta = (np.arange(rows) + 0.5) / rows * np.pi
    phi = (np.arange(cols) + 0.5) / cols * 2 * np.pi
    T, P = np.meshgrid(theta, phi, indexing="ij")
    d = np.stack([np.sin(T) * np.cos(P), np.sin(T) * np.sin(P), np.cos(T)], -1)
    R = _frame(gaze)
    local = d @ R                                              # direction in the gaze frame (z = gaze)
    cos_g = np.clip(local[..., 2], -1.0, 1.0)
    rho = np.where(cos_g > 0, sphere_radius * np.sqrt(1.0 - cos_g ** 2), np.inf)
    az = np.arctan2(local[..., 1], local[..., 0])
    rng = np.random.default_rng(seed)
    k = np.arange(1, 25)[:, None, None]                        # radial fibres: a random Fourier series in az
    amp, phase = rng.normal(size=(24, 1, 1)) / k ** 0.6, rng.uniform(0, 2 * np.pi, (24, 1, 1))
    fibres = (amp * np.cos(4 * k * az + phase)).sum(0)
    fibres = 1.0 + 0.35 * fibres / np.abs(fibres).max()
    t = np.clip((rho - pupil_mm) / (_IRIS_MM - pupil_mm), 0.0, 1.0)
    shade = fibres * (1.0 + 0.5 * np.exp(-((t - 0.25) / 0.12) ** 2)) * (1.0 - 0.55 * np.clip((t - 0.75) / 0.25, 0, 1))
    col = np.where((rho < _IRIS_MM)[..., None], np.asarray(iris)[None, None] * shade[..., None], _SCLERA)
    col = np.where((rho < pupil_mm)[..., None], 0.01, col)
    col = col * (1.0 - 0.6 * np.exp(-(((rho - _IRIS_MM) / 0.35) ** 2)))[..., None]      # the dark limbal ring
    back = np.clip((np.arccos(cos_g) - 1.0) / 0.8, 0.0, 1.0)[..., None]                  # towards the corners: pinker
    return np.clip(col * (1 - back) + back * np.array([0.62, 0.45, 0.40]), 0.0, 1.0)


def _gazes(ident, r) -> np.ndarray:
    """Default gaze per eye (2, 3): from the eyeball centre to the skin at the canonical eye centre,
    so the iris sits in the middle of the lid aperture (and on SynthFaceDB's pupil landmark)."""
    p = _surface(ident, np.array([L.EYE[0], -L.EYE[0]]), np.full(2, L.EYE[1]), None)
    g = p - np.asarray(r.eye_centres, np.float64)
    return g / np.linalg.norm(g, axis=1, keepdims=True)


def _lining(ident, b, side: float, depth_mm: float = 3.0) -> tuple[np.ndarray, np.ndarray]:
    """The skin over the lid aperture (and 2.5 mm around it) pushed ``depth_mm`` inward: it closes the
    socket behind the eyeball where a view through the aperture would miss the ball (the corners).
    Built on the neutral (``b=None``) like the eyeball: the lids rotate about the eyeball centre,
    so they stay in front of it."""
    t = np.linspace(-L.EYE_HALF_WIDTH - 2.5, L.EYE_HALF_WIDTH + 2.5, 25)
    fx = side * (L.EYE[0] + t)
    up, low = _lids(fx)
    lo, hi = low - 2.5, up + 2.5
    s = np.linspace(0.0, 1.0, 9)
    FX = np.broadcast_to(fx, (len(s), len(fx)))
    FY = lo[None] + s[:, None] * (hi - lo)[None]
    order = slice(None) if side > 0 else slice(None, None, -1)      # u must run towards +x for outward faces
    FX, FY = FX[:, order], FY[:, order]
    v = _surface(ident, FX, FY, b).reshape(-1, 3)
    f = _grid_faces(len(fx), len(s), False)
    return v - depth_mm * _normals(v, f), f


def eyes(ident: dict, b=None, *, iris=None, gaze=None, lining: bool = True, pupil_mm: float = _PUPIL_MM,
         seed: int = 0) -> dict[str, dict]:
    """Both eyes of ``ident``: shapes ``eyeball_left/right`` (Mitsuba spheres of radius 12 mm at
    ``expressions.rig(ident).eye_centres``; "left" is the subject's left, +x), ``cornea_left/right``
    (spheres of radius 7.8 mm, 5.5 mm along the gaze: their caps bulge 1.3 mm out of the ball) and,
    with ``lining``, ``eye_lining_left/right`` (dark-pink meshes 3 mm behind the skin of the lid
    apertures, which close the sockets where a view past the ball would otherwise see into the
    head). The ball and the cap are ``roughplastic``: a wet coating (IOR 1.376) over the sclera /
    iris / pupil texture, so the environment leaves a catch-light on the cornea. (A clear refracting
    cap would black the iris out: skin.render's path tracer stops at depth 3, and shadow rays do not
    pass a dielectric.) Eyes do not move with expressions (the lids rotate about the eyeball
    centres), so ``b`` only keeps the signature uniform with :func:`mouth` and :func:`hair`.

    iris: linear RGB (default the identity's, :func:`iris_colour`); gaze: a world direction (3,) for
    both eyes (default: each eye looks through the middle of its lid aperture, see ``_gazes``);
    pupil_mm: pupil radius in (0, 5.5); seed: the iris fibre pattern."""
    _check_ident(ident)
    b = _check_b(b)
    iris = iris_colour(ident) if iris is None else _rgb(iris, "iris")
    if not (np.isscalar(pupil_mm) and np.isfinite(pupil_mm) and 0.0 < pupil_mm < _IRIS_MM - 0.5):
        raise ValueError(f"pupil_mm must be in (0, {_IRIS_MM - 0.5}) mm, got {pupil_mm!r}")
    seed = _seed(seed)
    r = _rig(ident)
    centres = np.asarray(r.eye_centres, np.float64)
    gazes = _gazes(ident, r) if gaze is None else np.repeat(_unit(gaze, "gaze")[None], 2, 0)
    out = {}
    for k, (side, sgn) in enumerate((("left", 1.0), ("right", -1.0))):
        for part, radius, offset, rough in (("eyeball", EYEBALL_RADIUS, 0.0, 0.08),
                                            ("cornea", CORNEA_RADIUS, CORNEA_OFFSET, 0.02)):
            tex = _eye_texture(radius, gazes[k], iris, seed + k, pupil_mm)
            out[f"{part}_{side}"] = {
                "type": "sphere", "to_world": _transform(np.eye(3), centres[k] + offset * gazes[k], radius),
                "bsdf": {"type": "roughplastic", "distribution": "ggx", "alpha": rough, "int_ior": _CORNEA_IOR,
                         "ext_ior": 1.0, "nonlinear": False, "diffuse_reflectance": _bitmap(tex)}}
        if lining:
            v, f = _lining(ident, None, sgn)
            out[f"eye_lining_{side}"] = _shape(v, f, {"type": "twosided", "bsdf": {
                "type": "diffuse", "reflectance": {"type": "rgb", "value": _LINING.tolist()}}})
    return out


# -------------------------------------------------------------------------------------------- mouth

# Mesiodistal crown widths (mm) from the midline backwards: incisors, canine, premolars, molars.
_UPPER_TEETH = (8.5, 6.5, 7.5, 7.0, 6.5, 10.0, 9.0)
_LOWER_TEETH = (5.5, 6.0, 7.0, 7.0, 7.0, 11.0, 10.0)


def _arch(width_mm: float, depth_mm: float, n: int = 81):
    """The dental arch in the mouth's local (x, z): z = -depth (|x| / width)^2.2, sampled evenly in
    arc length from one end to the other. Returns points (n, 2), outward normals (n, 2), arc length
    from the midline (n,) mm."""
    x = np.linspace(-width_mm, width_mm, 2001)
    z = -depth_mm * (np.abs(x) / width_mm) ** 2.2
    s = np.concatenate([[0.0], np.cumsum(np.hypot(np.diff(x), np.diff(z)))])
    s -= np.interp(0.0, x, s)
    q = np.linspace(s[0], s[-1], n)
    px, pz = np.interp(q, s, x), np.interp(q, s, z)
    tx, tz = np.gradient(px), np.gradient(pz)
    t = np.hypot(tx, tz)
    return np.stack([px, pz], -1), np.stack([-tz / t, tx / t], -1), q      # x runs to +x: (-tz, tx) is outward


def _tooth_row(widths, edge_y: float, crown_mm: float, gum_mm: float, arch_w: float, arch_d: float,
               upper: bool) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A closed tube swept along the arch: enamel crowns (rounded notches between the teeth) under a
    gum band, in the mouth's local frame (origin at the mouth centre). Returns verts (N, 3), outward
    faces, and a (N,) bool that marks gum vertices."""
    pts, nrm, s = _arch(arch_w, arch_d)
    bounds = np.concatenate([[0.0], np.cumsum(widths)])
    a = np.abs(s)
    idx = np.clip(np.searchsorted(bounds, a) - 1, 0, len(widths) - 1)
    frac = np.clip((a - bounds[idx]) / np.asarray(widths)[idx], 0.0, 1.0)
    notch = 1.2 * (1.0 - np.sin(np.pi * frac) ** 0.35)                       # rounded crown corners
    thick = np.interp(a, [0.0, 14.0, 40.0], [6.0, 7.5, 10.0])               # labio-lingual depth
    sgn = 1.0 if upper else -1.0                                             # crowns grow away from the bite
    edge = edge_y + sgn * notch                                              # incisal / occlusal edge
    gum_line, gum_end = edge_y + sgn * crown_mm, edge_y + sgn * (crown_mm + gum_mm)
    # the cross-section loop: (fraction of the labio-lingual depth behind the front face, height); the
    # crowns taper towards the biting edge (incisors are about 2 mm thick there)
    loop = [(0.0, edge), (0.0, 0.5 * (edge + gum_line)), (0.0, gum_line), (0.1, gum_end), (0.5, gum_end),
            (0.9, gum_end), (1.0, gum_line), (0.8, 0.5 * (edge + gum_line)), (0.3, edge), (0.15, edge - sgn * 0.4)]
    gum = [False, False, False, True, True, True, False, False, False, False]
    ring = []
    for depth, y in loop:
        xz = pts - (depth * thick)[:, None] * nrm
        ring.append(np.stack([xz[:, 0], np.broadcast_to(y, len(s)), xz[:, 1]], -1))
    m, n = len(loop), len(s)
    v = np.stack(ring, 1).reshape(-1, 3)                 # vertex i * m + j: arch sample i, loop point j
    f = _grid_faces(m, n, True)                          # periodic round the loop, rows along the arch
    caps = np.stack([np.zeros(m - 2, int), np.arange(1, m - 1), np.arange(2, m)], -1)
    f = np.concatenate([f, caps[:, ::-1], (n - 1) * m + caps])
    return v, _outward(v, f), np.tile(gum, n)


def _jawed(points, ident, b, weight) -> np.ndarray:
    """Move ``points`` (mm) with the mandible for blendweights ``b`` (None: stay), each by ``weight``."""
    if b is None:
        return points
    p = _jaw(ident, b, jnp.asarray(_padded(points, 1024), jnp.float32),
             jnp.asarray(_padded(np.asarray(weight, np.float64), 1024), jnp.float32))
    return np.asarray(p, np.float64)[:len(points)]


def _mouth_frame(ident):
    """Mouth centre (3,) mm and the dental arch's half-width and depth (mm): wider with a wider mouth
    and jaw (about 23 mm, the mouth's half-width, on the average face)."""
    mc = np.asarray(_rig(ident).mouth_centre, np.float64)
    w = 23.0 + 0.5 * float(ident["mouth_width"]) + 17.0 * (float(ident["jaw_width"]) - 0.84)
    return mc, w, 26.0


def mouth(ident: dict, b=None, *, cavity: bool = True, teeth: bool = True, tongue: bool = True,
          teeth_colour=(0.78, 0.74, 0.64), gum_colour=(0.55, 0.20, 0.19)) -> dict[str, dict]:
    """The inner mouth of ``ident`` under blendweights ``b`` (None: neutral): ``mouth_cavity`` (a
    closed dark-red ellipsoid mesh behind the lips), ``teeth_upper`` / ``teeth_lower`` (tooth rows
    with gums along a parabolic arch, enamel as ``roughplastic``) and ``tongue``. The upper teeth
    are fixed to the skull; the lower teeth, the tongue and the lower half of the cavity move with the
    mandible (``expressions.jaw_pose(ident, b)`` applied by ``expressions.move_jaw``), like the lower
    lip. Positions are relative to ``rig(ident).mouth_centre``: incisors 7 mm behind it, their edges
    at its height, so with closed lips everything stays inside the head."""
    _check_ident(ident)
    b = _check_b(b)
    teeth_colour, gum_colour = _rgb(teeth_colour, "teeth_colour"), _rgb(gum_colour, "gum_colour")
    mc, arch_w, arch_d = _mouth_frame(ident)
    out = {}
    if cavity:
        v, f = _ellipsoid(16, 32)
        f = _outward(v, f)
        # inside the arch, behind the incisors: seen between the tooth rows, never in front of them
        v = v * np.array([arch_w - 3.0, 14.0, 18.0]) + mc + np.array([0.0, -2.0, -34.0])
        w = 1.0 / (1.0 + np.exp(-(mc[1] - 2.0 - v[:, 1]) / 3.0))          # below the lip line: the jaw
        out["mouth_cavity"] = _shape(_jawed(v, ident, b, w), f, {
            "type": "diffuse", "reflectance": {"type": "rgb", "value": [0.05, 0.012, 0.012]}})
    if teeth:
        # enamel over gum: a two-texel map picked by v (roughplastic needs a texture with a mean)
        enamel = {"type": "roughplastic", "distribution": "ggx", "alpha": 0.25, "int_ior": 1.5, "nonlinear": False,
                  "diffuse_reflectance": _bitmap(np.stack([teeth_colour, gum_colour])[:, None], "nearest")}
        for name, widths, edge, z0, upper in (("teeth_upper", _UPPER_TEETH, -1.0, -7.0, True),
                                              ("teeth_lower", _LOWER_TEETH, 0.8, -10.0, False)):
            v, f, gum = _tooth_row(widths, edge, 10.0 if upper else 8.5, 4.0, arch_w - (0 if upper else 2.0),
                                   arch_d, upper)
            uv = np.stack([np.full(len(v), 0.5), np.where(gum, 0.75, 0.25)], -1)
            v = v + mc + np.array([0.0, 0.0, z0])
            if not upper:
                v = _jawed(v, ident, b, np.ones(len(v)))
            out[name] = _shape(v, f, enamel, uv=uv)
    if tongue:
        v, f = _ellipsoid(12, 24)
        f = _outward(v, f)
        v = v * np.array([arch_w - 8.0, 5.0, 13.0]) + mc + np.array([0.0, -6.5, -27.5])
        out["tongue"] = _shape(_jawed(v, ident, b, np.ones(len(v))), f, {
            "type": "roughplastic", "distribution": "ggx", "alpha": 0.35, "int_ior": 1.4, "nonlinear": False,
            "diffuse_reflectance": {"type": "rgb", "value": [0.40, 0.11, 0.10]}})
    return out


# --------------------------------------------------------------------------------------------- hair

_RING = np.pi * 75.0        # fx (arc length, mm) half-way round the head: SynthFaceDB's theta = fx / 75


def hairline(fx, length_mm: float = 40.0) -> np.ndarray:
    """Lowest canonical height fy (mm) of the hair at arc length ``fx`` (any shape, mm; beyond +-140 it
    continues round the back, +-235.6 is the back midline): the forehead hairline about 73 mm above
    the base of the nose, the temples, sideburns down to fy = 16, up round the ear and down to the nape
    at fy = -55. Hair longer than 50 mm (``length_mm``) covers the ears and comes down the sides and
    the back to ``16 - (length - 50)``."""
    afx = np.abs(np.asarray(fx, np.float64))
    knots = np.array([0.0, 22.0, 42.0, 55.0, 63.0, 70.0, 78.0, 86.0, 98.0, 110.0, 124.0, 150.0, 240.0])
    level = np.array([74.0, 73.0, 69.0, 68.0, 58.0, 30.0, 16.0, 36.0, 40.0, 34.0, -43.0, -55.0, -55.0])
    line = np.interp(afx, knots, level)
    if length_mm > 50.0:
        bottom = 16.0 - (float(length_mm) - 50.0)
        line = np.minimum(line, np.interp(afx, [70.0, 76.0], [line.max(), bottom]))
    return line


def _hair_settings(ident, b, seed, colour, length_mm, thickness_mm):
    """Checked (b, colour, length, thickness) of a hair: the given values, else :func:`style`'s, and a
    thickness of ``clip(4 + 0.05 length, 4, 14)`` mm."""
    _check_ident(ident)
    b = _check_b(b)
    st = style(ident, _seed(seed))
    colour = np.asarray(st.hair_colour) if colour is None else _rgb(colour, "colour")
    length = st.hair_length_mm if length_mm is None else _positive(length_mm, "length_mm", 400.0)
    thick = float(np.clip(4.0 + 0.05 * length, 4.0, 14.0)) if thickness_mm is None else \
        _positive(thickness_mm, "thickness_mm", 30.0)
    return b, colour, length, thick


def hair(ident: dict, b=None, *, colour=None, length_mm: float | None = None, thickness_mm: float | None = None,
         seed: int = 0, n_around: int = 160, n_up: int = 32) -> dict[str, dict]:
    """A hair shell for ``ident`` under blendweights ``b``: shape ``hair``.

    The head surface is evaluated on canonical points from :func:`hairline` up to the crown, all the
    way round the head (SynthFaceDB's surface function, continued past its UV domain round the back),
    closed at the crown, and offset outward along its normals by ``thickness_mm`` (default
    ``clip(4 + 0.05 length, 4, 14)``), tapering to 0.5 mm over the first 10 mm above the hairline
    (more where the hairline is steep, so the shell's facets stay clear of the skin). The shell is a
    closed volume: that outer surface, an inner one 0.2 mm off the head and a rim at the hairline.
    Hair longer than 60 mm hangs (fully from 120 mm): below the skull's widest section the shell
    falls straight down, so long hair frames the face and leaves the neck.
    colour: linear RGB, length_mm in (0, 400] (defaults from :func:`style` with ``seed``).
    BSDF (two-sided): 88 % diffuse with strand-clump texture, 12 % anisotropic GGX mirror
    (roughness 0.35 across the strands, 0.06 along them), which gives the band-like sheen of hair;
    Mitsuba's ``hair`` BSDF needs curve geometry (one fibre per curve), not a shell."""
    b, colour, length, thick = _hair_settings(ident, b, seed, colour, length_mm, thickness_mm)
    for name, n, lo in (("n_around", n_around, 16), ("n_up", n_up, 4)):
        if isinstance(n, bool) or int(n) != n or n < lo:
            raise ValueError(f"{name} must be an integer >= {lo}, got {n!r}")
    n_around, n_up = int(n_around), int(n_up)
    fx = np.linspace(-_RING, _RING, n_around, endpoint=False) + _RING / n_around      # seam at the back
    hl = hairline(fx, length)
    hs, hh = float(ident["height_scale"]), float(ident["head_height"])
    fy_top = (15.0 + 0.97 * hh) / hs            # the base head's sections shrink to a point at 15 + hh
    s = np.linspace(0.0, 1.0, n_up) ** 1.3       # denser near the hairline
    FY = hl[None] + s[:, None] * (fy_top - hl)[None]
    FX = np.broadcast_to(fx, FY.shape)
    v = _surface(ident, FX, FY, b)
    # long hair hangs straight down from the widest section of the skull (fy = 15) instead of hugging
    # the jaw and the neck: below that the shell becomes a curtain (how much: 0 at 60 mm, 1 at 120 mm)
    hang = float(np.clip((length - 60.0) / 60.0, 0.0, 1.0))
    if hang > 0 and (FY < 15.0).any():
        top = _surface(ident, fx, np.full_like(fx, 15.0), b)                     # (n_around, 3)
        drop = np.maximum(15.0 - FY, 0.0) * hs
        curtain = top[None] + np.stack([np.zeros_like(drop), -drop, np.zeros_like(drop)], -1)
        curtain[..., [0, 2]] = top[None, :, [0, 2]] * (1.0 + 0.0015 * drop[..., None])   # flares a little
        v = np.where((FY < 15.0)[..., None], (1 - hang) * v + hang * curtain, v)
    v = v.reshape(-1, 3)
    crown = v[-n_around:].mean(0) + np.array([0.0, 15.0 + hh - fy_top * hs, 0.0])
    v = np.concatenate([v, crown[None]])
    f = np.concatenate([_grid_faces(n_around, n_up, True), _fan(np.arange(n_around) + (n_up - 1) * n_around,
                                                                 len(v) - 1, False)])
    above = np.concatenate([(FY - hl[None]).ravel(), [1e3]])
    ramp = np.clip(above / 10.0, 0.0, 1.0)
    # where the hairline is steep, neighbouring columns of a row lie far apart in fy and the chord
    # between them sags into the head by about gap^2 / (8 R) (R ~ 50 mm): lift the thin edge by that
    gap = np.maximum(np.abs(FY - np.roll(FY, 1, axis=1)), np.abs(FY - np.roll(FY, -1, axis=1)))
    base = np.concatenate([0.5 + gap.ravel() ** 2 / 400.0, [0.5]])
    offset = base + np.maximum(thick - base, 0.0) * ramp ** 2 * (3 - 2 * ramp)
    n = _normals(v, f)
    # a closed volume (outer surface, inner surface 0.2 mm off the head, a rim along the hairline), so
    # every side a camera can see faces outward (one-sided emitters, e.g. a label pass, see it too)
    outer, inner = v + offset[:, None] * n, v + np.minimum(0.2, 0.5 * offset)[:, None] * n
    m = len(v)
    ring = np.arange(n_around)
    rim = np.concatenate([np.stack([ring + m, (ring + 1) % n_around + m, (ring + 1) % n_around], -1),
                          np.stack([ring + m, (ring + 1) % n_around, ring], -1)])
    v, f = np.concatenate([outer, inner]), np.concatenate([f, f[:, ::-1] + m, rim])
    f = _outward(v, f)
    uv = np.stack([np.broadcast_to((fx + _RING) / (2 * _RING), FY.shape).ravel(), s.repeat(n_around)], -1)
    uv = np.tile(np.concatenate([uv, [[0.5, 1.0]]]), (2, 1))            # u round the head, v up the strands
    tex = _scene_files.hair_clump_texture(colour, _identity_hash(ident, _seed(seed)) % (2 ** 32))
    sheen = np.clip(0.55 + 0.45 * colour, 0.0, 1.0)
    bsdf = {"type": "twosided", "bsdf": {
        "type": "blendbsdf", "weight": 0.12,
        "bsdf_0": {"type": "diffuse", "reflectance": _bitmap(tex)},
        "bsdf_1": {"type": "roughconductor", "material": "none", "distribution": "ggx", "alpha_u": 0.35,
                   "alpha_v": 0.06, "specular_reflectance": {"type": "rgb", "value": sheen.tolist()}}}}
    return {"hair": _shape(v, f, bsdf, uv=uv)}


def hair_strands(ident: dict, b=None, *, colour=None, length_mm: float | None = None,
                 thickness_mm: float | None = None, n_strands: int | None = None, points: int = 12,
                 radius_mm: float = 0.15, seed: int = 0) -> dict[str, dict]:
    """Strand hair for ``ident`` under blendweights ``b``: shape ``hair``, ``n_strands`` polylines of
    ``points`` control points (Mitsuba ``linearcurve``; default ``n_strands``: about three layers of
    strands over the scalp, 8,000 to 30,000 with shorter hair needing more) with Mitsuba's ``hair`` BSDF (Chiang et al.
    2016, absorption fitted to the hair colour of :func:`style`).

    Roots are spread over the scalp (the same region as :func:`hair`: from :func:`hairline` to the
    crown, all round the head) in proportion to its area. Each strand is combed down the scalp in the
    canonical frame by up to ``length_mm``, no further than 2 mm below the hairline, with a gentle
    wave, at a height above the skin that grows from 0.5 mm at the hairline to a random layer of the
    hair's thickness (default as for the shell), so the strands fill the shell's volume; long hair
    hangs from the skull's widest section as the shell does. Radius ``radius_mm`` at the root, half
    that at the tip (strands are fewer and thicker than real hair, about 100k of 0.03-0.05 mm, to
    cover the scalp at render resolutions). Deterministic for a fixed ``seed``."""
    b, colour, length, thick = _hair_settings(ident, b, seed, colour, length_mm, thickness_mm)
    radius = _positive(radius_mm, "radius_mm", 2.0)
    if n_strands is None:    # about three layers over a 400 cm^2 scalp, each strand 2 r wide along its reach
        n_strands = int(np.clip(3 * 40000.0 / (2 * radius * min(length, 100.0)), 8000, 30000))
    for name, n, lo in (("n_strands", n_strands, 1), ("points", points, 2)):
        if isinstance(n, bool) or int(n) != n or n < lo:
            raise ValueError(f"{name} must be an integer >= {lo}, got {n!r}")
    n_strands, points = int(n_strands), int(points)
    rng = np.random.default_rng(_identity_hash(ident, _seed(seed)) % (2 ** 32))
    hs, hh = float(ident["height_scale"]), float(ident["head_height"])
    fy_top = (15.0 + 0.97 * hh) / hs
    # roots: area-weighted over a canonical grid of the scalp (columns wrap round the back)
    n_around, n_up = 96, 24
    fx = np.linspace(-_RING, _RING, n_around, endpoint=False) + _RING / n_around
    hl = hairline(fx, length)
    FY = hl[None] + np.linspace(0.0, 1.0, n_up)[:, None] ** 1.3 * (fy_top - hl)[None]
    FX = np.broadcast_to(fx, FY.shape)
    grid = _surface(ident, FX, FY, b).reshape(-1, 3)
    tri = _grid_faces(n_around, n_up, True)
    area = 0.5 * np.linalg.norm(np.cross(grid[tri[:, 1]] - grid[tri[:, 0]], grid[tri[:, 2]] - grid[tri[:, 0]]), axis=1)
    pick = rng.choice(len(tri), n_strands, p=area / area.sum())
    w = rng.dirichlet(np.ones(3), n_strands)
    cfx, cfy = FX.ravel()[tri[pick]], FY.ravel()[tri[pick]]
    cfx = np.where(cfx - cfx[:, :1] > _RING, cfx - 2 * _RING, np.where(cfx[:, :1] - cfx > _RING, cfx + 2 * _RING, cfx))
    fx0, fy0 = np.sum(w * cfx, 1), np.sum(w * cfy, 1)
    # the path down the scalp
    t = np.linspace(0.0, 1.0, points)[None]
    reach = np.maximum(np.minimum(length, fy0 - (hairline(fx0, length) - 2.0)), 1.0)
    SFY = fy0[:, None] - t * reach[:, None]
    wave = 1.5 * rng.uniform(0.3, 1.0, (n_strands, 1))
    SFX = fx0[:, None] + wave * np.sin(2 * np.pi * t * reach[:, None] / rng.uniform(20, 40, (n_strands, 1))
                                       + rng.uniform(0, 2 * np.pi, (n_strands, 1)))
    above = np.clip((SFY - hairline(SFX, length)) / 10.0, 0.0, 1.0)
    height = 0.5 + (thick - 0.5) * rng.uniform(0.15, 1.0, (n_strands, 1)) * above ** 2 * (3 - 2 * above)
    eps = 0.5
    P = _surface(ident, np.stack([SFX, SFX + eps, SFX - eps, SFX, SFX]), np.stack([SFY, SFY, SFY, SFY + eps, SFY - eps]), b)
    normal = np.cross(P[1] - P[2], P[3] - P[4])
    normal /= np.maximum(np.linalg.norm(normal, axis=-1, keepdims=True), 1e-12)
    strands = P[0] + height[..., None] * normal
    hang = float(np.clip((length - 60.0) / 60.0, 0.0, 1.0))
    if hang > 0 and (SFY < 15.0).any():      # as the shell: below the widest section, a curtain
        top = _surface(ident, SFX, np.full_like(SFY, 15.0), b) + height[..., None] * normal
        drop = np.maximum(15.0 - SFY, 0.0) * hs
        curtain = top - np.stack([np.zeros_like(drop), drop, np.zeros_like(drop)], -1)
        curtain[..., [0, 2]] = top[..., [0, 2]] * (1.0 + 0.0015 * drop[..., None])
        strands = np.where((SFY < 15.0)[..., None], (1 - hang) * strands + hang * curtain, strands)
    if not np.isfinite(strands).all():
        raise ValueError("generated hair strands are not finite (check the identity and blendweights)")
    radii = np.broadcast_to(radius * (1.0 - 0.5 * t), (n_strands, points))
    bsdf = _scene_files.hair_bsdf(colour)
    return {"hair": {"type": "linearcurve", "filename": _scene_files.curves_file(strands, radii),
                     "bsdf": bsdf}}


# ---------------------------------------------------------------------------------------- shoulders

def _neck(ident) -> tuple[float, np.ndarray, np.ndarray]:
    """Bottom of SynthFaceDB's neck: its height y (mm), centre (x, z) and half-axes (x, z) of the ring
    of skin at fy = FY_MIN (fitted by extent, since the sheet only wraps about 107 degrees each way)."""
    fx = np.linspace(-L.FX_MAX, L.FX_MAX, 57)
    p = _surface(ident, fx, np.full_like(fx, L.FY_MIN), None)
    zc = -22.0
    a = np.abs(p[:, 0]).max()
    c = p[:, 2].max() - zc
    return float(p[:, 1].mean()), np.array([0.0, zc]), np.array([a, c])


def shoulders(ident: dict, *, colour=None, width_mm: float | None = None, seed: int = 0,
              n_around: int = 96) -> dict[str, dict]:
    """A clothed torso below the neck of ``ident``: shape ``shoulders``, a stack of superellipse
    sections (rounder at the collar, boxier at the shoulders) whose collar (5 mm outside the neck,
    14 mm above its bottom edge) hides where SynthFaceDB's neck sheet ends. width_mm: half the shoulder
    breadth (default 170-205 mm with masculinity and weight); colour: linear RGB (default
    :func:`style`). A closed mesh (capped at the collar, inside the neck, and at the bottom) with a
    two-sided diffuse cloth BSDF."""
    _check_ident(ident)
    st = style(ident, _seed(seed))
    colour = np.asarray(st.cloth_colour) if colour is None else _rgb(colour, "colour")
    masc, _, weight = (float(t) for t in np.asarray(ident["traits"]))
    W = 170.0 + 20.0 * masc + 15.0 * weight if width_mm is None else _positive(width_mm, "width_mm", 400.0)
    if isinstance(n_around, bool) or int(n_around) != n_around or n_around < 16:
        raise ValueError(f"n_around must be an integer >= 16, got {n_around!r}")
    y0, (xc, zc), (a0, c0) = _neck(ident)
    D = 105.0 + 15.0 * weight

    # (height above the neck's bottom edge, half-width, half-depth, centre z, superellipse exponent)
    prof = np.array([[14.0, a0 + 5, c0 + 5, zc, 2.0], [4.0, a0 + 7, c0 + 7, zc, 2.0],
                     [-8.0, a0 + 20, c0 + 14, zc - 3, 2.2], [-24.0, 0.5 * (a0 + W), 0.8 * D, zc - 6, 2.6],
                     [-42.0, W - 22, 0.95 * D, zc - 8, 3.0], [-62.0, W - 4, D, zc - 8, 3.2],
                     [-90.0, W, D, zc - 8, 3.2], [-140.0, W - 6, D + 4, zc - 6, 3.0],
                     [-330.0, W - 16, D, zc - 6, 3.0]])
    h = np.linspace(prof[0, 0], prof[-1, 0], 48)
    A, C, Z, P = (PchipInterpolator(prof[::-1, 0], prof[::-1, k])(h) for k in range(1, 5))
    phi = np.linspace(0.0, 2 * np.pi, n_around, endpoint=False)
    cs, sn = np.cos(phi), np.sin(phi)
    e = 2.0 / P[:, None]
    x = xc + A[:, None] * np.sign(sn) * np.abs(sn) ** e                     # phi = 0 at the front (+z)
    z = Z[:, None] + C[:, None] * np.sign(cs) * np.abs(cs) ** e
    y = np.broadcast_to(y0 + h[:, None], x.shape)
    v = np.stack([x, y, z], -1)[::-1].reshape(-1, 3)                        # rows from the bottom up
    rows = len(h)
    # closed at both ends (the top cap sits inside the neck), so it faces outward wherever it is seen
    v = np.concatenate([v, [[xc, y0 + h[-1], Z[-1]], [xc, y0 + h[0], Z[0]]]])
    ring = np.arange(n_around)
    f = np.concatenate([_grid_faces(n_around, rows, True), _fan(ring, len(v) - 2, True),
                        _fan(ring + (rows - 1) * n_around, len(v) - 1, False)])
    f = _outward(v, f)
    bsdf = {"type": "twosided", "bsdf": {"type": "diffuse", "reflectance": {"type": "rgb", "value": colour.tolist()}}}
    return {"shoulders": _shape(v, f, bsdf)}


# --------------------------------------------------------------------------------------- background

def background(colour=(0.3, 0.3, 0.3), *, distance_mm: float = 400.0, size_mm: float = 3000.0,
               facing=(0.0, 0.0, 1.0)) -> dict[str, dict]:
    """A backdrop: shape ``background``, a square (``size_mm`` wide) diffuse plane ``distance_mm``
    behind the origin (the head's vertical axis), perpendicular to ``facing`` (the direction towards
    the camera; default +z, a frontal portrait). colour: linear RGB albedo."""
    colour = _rgb(colour, "colour")
    d = _positive(distance_mm, "distance_mm", 1e5)
    size = _positive(size_mm, "size_mm", 1e6)
    n = _unit(facing, "facing")
    return {"background": {"type": "rectangle", "to_world": _transform(_frame(n), -d * n, size / 2),
                           "bsdf": {"type": "diffuse", "reflectance": {"type": "rgb", "value": colour.tolist()}}}}


# -------------------------------------------------------------------------------------------- scene

_eyes, _mouth, _hair, _shoulders, _background = eyes, mouth, hair, shoulders, background


def scene(ident: dict, b=None, *, eyes: bool = True, mouth: bool = True, hair: bool | str = True,
          shoulders: bool = True, background: bool = True, seed: int = 0) -> dict[str, dict]:
    """Every non-skin part of a head for ``ident`` under blendweights ``b`` (None: neutral), each
    component switched on or off, appearance from :func:`style` (``seed``). Returns name -> Mitsuba
    shape dict (names in :data:`LABELS`), ready for ``skin.render(..., extras=...)``; render the skin
    with :func:`open_topology` so the eyes and the mouth show through their openings. hair: True or
    "shell" (:func:`hair`), "strands" (:func:`hair_strands`), or False."""
    if hair not in (True, False, "shell", "strands"):
        raise ValueError(f"hair must be True, False, 'shell' or 'strands', got {hair!r}")
    _check_ident(ident)
    b = _check_b(b)
    seed = _seed(seed)
    st = style(ident, seed)
    out = {}
    if eyes:
        out.update(_eyes(ident, b, seed=seed))
    if mouth:
        out.update(_mouth(ident, b))
    if hair:
        out.update(hair_strands(ident, b, seed=seed) if hair == "strands" else _hair(ident, b, seed=seed))
    if shoulders:
        out.update(_shoulders(ident, seed=seed))
    if background:
        out.update(_background(st.backdrop_colour))
    return out


def extra_labels(extras: dict) -> dict[str, str]:
    """Label names (``LABEL_NAMES``) of the shapes in ``extras`` (from :func:`scene`), for
    ``skin.render(..., extra_labels=...)``. Raises ValueError for a name not in :data:`LABELS`."""
    unknown = sorted(set(extras) - set(LABELS))
    if unknown:
        raise ValueError(f"no label for extra shapes {unknown}; known: {sorted(LABELS)}")
    return {k: LABEL_NAMES[LABELS[k]] for k in extras}


# ------------------------------------------------------------------------------ openings in the skin

def _hole_field(fx, fy, eyes: bool, mouth: bool, mouth_half_height_mm: float) -> np.ndarray:
    """Signed distance-like field (mm) of the openings in canonical coordinates: negative inside a lid
    aperture (between ``lid_lower`` and ``lid_upper``, which meet at the eye corners) or the mouth slit
    (``lip_line`` +- a half-height that closes towards the mouth corners), positive outside."""
    fx, fy = np.asarray(fx, np.float64), np.asarray(fy, np.float64)
    phi = np.full(np.shape(fx), np.inf)
    if eyes:
        inside_eye = np.abs(np.abs(fx) - L.EYE[0]) < L.EYE_HALF_WIDTH
        up, low = _lids(fx)
        e = np.maximum(fy - up, low - fy)
        corner = np.hypot(np.abs(np.abs(fx) - L.EYE[0]) - L.EYE_HALF_WIDTH, fy - L.EYE[1])   # beyond the corners
        phi = np.minimum(phi, np.where(inside_eye, e, corner + 1e-3))
    if mouth:
        w = np.clip(1.0 - (fx / L.MOUTH_HALF_WIDTH) ** 2, 0.0, 1.0) ** 0.5
        m = np.abs(fy - _lip_line(np.clip(fx, -L.MOUTH_HALF_WIDTH, L.MOUTH_HALF_WIDTH))) \
            - mouth_half_height_mm * w
        corner = np.hypot(np.abs(fx) - L.MOUTH_HALF_WIDTH, fy - _lip_line(L.MOUTH_HALF_WIDTH))
        phi = np.minimum(phi, np.where(w > 0, m, corner + 1e-3))
    return phi


def _split(q: np.ndarray, f: np.ndarray, mark: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """One level of red-green refinement of a 2-D triangle mesh: the ``mark``-ed triangles split in
    four at their edge midpoints; neighbours with one or two split edges split in two or three, so
    no T-junction (and no crack in 3-D) remains. Keeps the winding. Returns points, faces."""
    e = np.sort(np.stack([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]], 1), -1)          # (F, 3, 2)
    keys, inv = np.unique(e.reshape(-1, 2), axis=0, return_inverse=True)
    eid = inv.reshape(-1, 3)
    cut = np.zeros(len(keys), bool)
    cut[eid[mark].ravel()] = True
    mid = np.full(len(keys), -1, np.int64)
    mid[cut] = len(q) + np.arange(cut.sum())
    q = np.concatenate([q, 0.5 * (q[keys[cut, 0]] + q[keys[cut, 1]])])
    m = mid[eid]                                      # midpoints of edges (v0 v1), (v1 v2), (v2 v0)
    n = (m >= 0).sum(1)
    # rotate each face so that its split edges come first (one: edge 0; two: edges 0 and 1)
    r = np.where(n == 1, np.argmax(m >= 0, 1), np.where(n == 2, (np.argmin(m >= 0, 1) + 1) % 3, 0))
    rot = (np.arange(3)[None] + r[:, None]) % 3
    v, mm = np.take_along_axis(f, rot, 1), np.take_along_axis(m, rot, 1)
    out = [f[n == 0]]
    for count, pattern in ((1, [(0, 3, 2), (3, 1, 2)]),
                           (2, [(3, 1, 4), (0, 3, 4), (0, 4, 2)]),
                           (3, [(0, 3, 5), (3, 1, 4), (5, 4, 2), (3, 4, 5)])):
        sel = np.concatenate([v, mm], 1)[n == count]  # columns: v0 v1 v2 m0 m1 m2
        out += [sel[:, list(t)] for t in pattern]
    return q, np.concatenate(out).astype(np.int64)


def open_topology(topology, *, eyes: bool = True, mouth: bool = True, mouth_half_height_mm: float = 1.0,
                  max_edge_mm: float = 1.5) -> sf.topology.Topology:
    """A SynthFaceDB topology (``sf.topology.Topology``: ``uv`` (V, 2), ``faces`` (F, 3)) with the lid
    apertures and the mouth slit cut out, where :func:`eyes` and :func:`mouth` take over: the skin
    sheet otherwise covers them (painted with the albedo's sclera and a dark seam) and hides the
    eyeballs and teeth behind it. Returns a new ``Topology``: evaluate ``sf.face`` / ``sf.albedo``
    on its ``uv`` as on any other.

    The cut follows the openings exactly whatever the resolution: triangles within 3 edge lengths of
    an opening are first refined (red-green, so no cracks) until their edges are at most
    ``max_edge_mm`` (canonical mm) long, so no coarse triangle bridges the thin slit; triangles across
    an edge are then clipped along it (new vertices where the edges cross it, found by bisection in canonical mm),
    and vertices closer to it than a quarter of their shortest edge are first moved onto it, so no
    slivers appear; triangles inside go, and vertices no triangle uses any more. The apertures close
    with the lids (zero area in 3-D), so one cut serves every expression. ``mouth_half_height_mm``:
    half the slit's height (canonical mm) in the middle; it closes towards the mouth corners."""
    uv = np.asarray(getattr(topology, "uv", None), np.float64)
    f = np.asarray(getattr(topology, "faces", None))
    if uv.ndim != 2 or uv.shape[1:] != (2,) or not np.isfinite(uv).all():
        raise ValueError(f"topology.uv must be a finite (V, 2) array, got shape {uv.shape}")
    if f.ndim != 2 or f.shape[1:] != (3,) or not np.issubdtype(f.dtype, np.integer) or f.size == 0 \
            or f.min() < 0 or f.max() >= len(uv):
        raise ValueError(f"topology.faces must be (F, 3) integer indices into the {len(uv)} uv points, "
                         f"got shape {f.shape}")
    if not (np.isscalar(mouth_half_height_mm) and np.isfinite(mouth_half_height_mm) and mouth_half_height_mm > 0):
        raise ValueError(f"mouth_half_height_mm must be positive, got {mouth_half_height_mm!r}")
    if not (np.isscalar(max_edge_mm) and np.isfinite(max_edge_mm) and max_edge_mm > 0.05):
        raise ValueError(f"max_edge_mm must be > 0.05 mm, got {max_edge_mm!r}")
    scale = np.array([2 * L.FX_MAX, L.FY_MAX - L.FY_MIN])
    q = np.stack(L.uv_to_face(uv), -1)                                  # canonical mm
    field = lambda p: _hole_field(p[..., 0], p[..., 1], eyes, mouth, mouth_half_height_mm)
    f = f.astype(np.int64)
    for _ in range(8):                                                  # refine near the openings
        tri = q[f]
        longest = np.linalg.norm(tri - np.roll(tri, 1, axis=1), axis=-1).max(1)
        near = np.minimum(field(tri).min(1), field(tri.mean(1))) < 1.5 * longest
        mark = near & (longest > max_edge_mm)
        if not mark.any():
            break
        q, f = _split(q, f, mark)
    phi = field(q)
    # snap near vertices onto the edge (Newton steps along the field's gradient), so no slivers
    e = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
    length = np.linalg.norm(q[e[:, 0]] - q[e[:, 1]], axis=1)
    shortest = np.full(len(q), np.inf)
    np.minimum.at(shortest, e.ravel(), np.repeat(length, 2))
    near = np.flatnonzero(np.abs(phi) < 0.25 * shortest)
    p = q[near]
    for _ in range(8):
        h = 1e-3
        val = field(p)
        grad = np.stack([(field(p + [h, 0]) - field(p - [h, 0])) / (2 * h),
                         (field(p + [0, h]) - field(p - [0, h])) / (2 * h)], -1)
        p = p - (val / np.maximum(np.sum(grad ** 2, -1), 1e-12))[:, None] * grad
    ok = np.abs(field(p)) < 1e-3
    q[near[ok]] = p[ok]
    phi[near[ok]] = 0.0
    inside = phi < 0.0
    # crossings of the edge on every edge with one end inside, by bisection (vectorised)
    e = np.sort(np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]]), 1)
    e = np.unique(e[inside[e[:, 0]] != inside[e[:, 1]]], axis=0)
    a, b = q[e[:, 0]], q[e[:, 1]]
    lo, hi = np.zeros(len(e)), np.ones(len(e))
    a_in = inside[e[:, 0]]
    for _ in range(30):
        mid = 0.5 * (lo + hi)
        same = (field(a + mid[:, None] * (b - a)) < 0) == a_in
        lo, hi = np.where(same, mid, lo), np.where(same, hi, mid)
    cross = len(q) + np.arange(len(e))
    # an end snapped onto the edge (phi == 0, counted outside) is itself the crossing
    cross = np.where(phi[e[:, 0]] == 0.0, e[:, 0], np.where(phi[e[:, 1]] == 0.0, e[:, 1], cross))
    points = np.concatenate([q, a + (0.5 * (lo + hi))[:, None] * (b - a)])
    lookup = {(int(i), int(j)): int(c) for (i, j), c in zip(e, cross)}
    out = [f[~inside[f].any(1)]]
    for tri in f[inside[f].any(1) & ~inside[f].all(1)]:          # Sutherland-Hodgman keeps the winding
        poly = []
        for k in range(3):
            i, j = int(tri[k]), int(tri[(k + 1) % 3])
            if not inside[i]:
                poly.append(i)
            if inside[i] != inside[j]:
                poly.append(lookup[(min(i, j), max(i, j))])
        poly = [i for k, i in enumerate(poly) if i != poly[k - 1]]
        out.append(np.asarray([[poly[0], poly[k], poly[k + 1]] for k in range(1, len(poly) - 1)],
                              np.int64).reshape(-1, 3))
    faces = np.concatenate(out)
    pts = points
    used = np.unique(faces)
    remap = np.full(len(pts), -1, np.int64)
    remap[used] = np.arange(len(used))
    uv_new = (pts[used] - [-L.FX_MAX, L.FY_MIN]) / scale
    return sf.topology.Topology(uv_new.astype(np.float32), remap[faces].astype(np.int32))
