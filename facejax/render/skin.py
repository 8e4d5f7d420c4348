"""Two-layer skin rendering with Mitsuba 3 (thesis Sec. 5.3.3): a microfacet specular layer over a
diffuse layer whose subsurface scattering is d'Eon's sum-of-Gaussians diffusion.

The render has three passes:

1. **Irradiance** at every vertex, ray-traced by Mitsuba with visibility: multiple importance
   sampling (balance heuristic) of the emitters (environment map importance sampling, point and
   area lights) and of the cosine-weighted hemisphere, each sample weighted by the Fresnel
   transmission ``1 - rho_s F(n.l)`` into the skin.
2. **Subsurface diffusion** of that irradiance on the surface (:mod:`facejax.render.diffusion`):
   ``E' = E A^0.5``, blurred per channel with the skin profile, ``D = A^0.5 blur(E')``.
3. **Camera pass**, Mitsuba's path tracer: the skin emits the diffuse exit radiance
   ``L_d = D / pi (1 - rho_s F(n.v))`` (``v`` towards the camera) as a per-vertex area emitter, and
   reflects its lights through a rough dielectric coating (``roughplastic`` with no diffuse
   base: Beckmann ``m`` (default 0.3), IOR 1.4, i.e. Schlick ``F0 = 0.028``) scaled by the
   per-vertex specular intensity ``rho_s`` (a ``blendbsdf`` between the coating and black).

With ``rho_s = 0`` and no diffusion the skin is exactly Lambertian with albedo ``A``: the energy
test renders a white sphere under a uniform environment of radiance 1 to 1. Units: millimetres.
"""

from __future__ import annotations

import atexit
import shutil
import tempfile
import time
from pathlib import Path
from typing import NamedTuple

import numpy as np
from jaxtyping import Float, Int

from facejax.geometry import mesh as _mesh
from facejax.geometry import texture as _texture
from facejax.render import _mitsuba
from facejax.render import camera as _camera
from facejax.render import detail as _detail
from facejax.render import diffusion as _diffusion

__all__ = ["SKIN_IOR", "F0", "LABEL_NAMES", "fresnel_schlick", "SkinRender", "irradiance", "render", "srgb"]

SKIN_IOR = 1.4
F0 = ((SKIN_IOR - 1.0) / (SKIN_IOR + 1.0)) ** 2          # 0.0278, d'Eon & Luebke's 0.028
_OFFSET_MM = 0.05                                         # ray origins off the surface (self-hits)
# per-pixel segmentation labels: index into this tuple (0 wherever nothing is hit)
LABEL_NAMES = ("background", "skin", "brows", "eyes", "inner_mouth", "hair", "clothing")


def fresnel_schlick(cos, f0: float = F0):
    """Schlick's Fresnel reflectance for ``cos`` = cosine to the normal (clipped to [0, 1])."""
    c = np.clip(np.asarray(cos, np.float64), 0.0, 1.0)
    return f0 + (1.0 - f0) * (1.0 - c) ** 5


def srgb(linear: np.ndarray) -> np.ndarray:
    """The sRGB OETF of linear values, clipped to [0, 1]."""
    x = np.clip(np.asarray(linear, np.float64), 0.0, 1.0)
    return np.where(x <= 0.0031308, 12.92 * x, 1.055 * x ** (1 / 2.4) - 0.055)


class SkinRender(NamedTuple):
    """One render: ``linear`` (H, W, 3) radiance, ``srgb`` (H, W, 3) in [0, 1] after ``exposure``,
    ``mask`` (H, W) skin coverage in [0, 1], ``depth`` (H, W) mm along the ray (0 off the skin),
    ``normals`` and ``position`` (H, W, 3) world space, ``uv`` (H, W, 2), per-vertex ``irradiance``
    and ``radiosity`` (V, 3) (after diffusion), ``labels`` (H, W) int indices into
    :data:`LABEL_NAMES` (one sample per pixel), ``landmarks`` (N, 2) pixels and ``landmarks_visible``
    (N,) bool of the given 3-D landmarks (None without them), and ``seconds`` per pass."""
    linear: np.ndarray
    srgb: np.ndarray
    mask: np.ndarray
    depth: np.ndarray
    normals: np.ndarray
    position: np.ndarray
    uv: np.ndarray
    irradiance: np.ndarray
    radiosity: np.ndarray
    labels: np.ndarray
    landmarks: np.ndarray | None
    landmarks_visible: np.ndarray | None
    seconds: dict


def _per_vertex(name: str, x, n: int, channels: int, lo: float = 0.0, hi: float | None = None) -> np.ndarray:
    a = np.asarray(x, np.float64)
    a = np.broadcast_to(a, (n, channels)) if a.ndim <= 1 and a.size in (1, channels) else a.reshape(a.shape[0], -1)
    if a.shape != (n, channels):
        raise ValueError(f"{name} must be a scalar or ({n}, {channels}) per vertex, got shape {np.shape(x)}")
    if not np.isfinite(a).all() or a.min() < lo or (hi is not None and a.max() > hi):
        raise ValueError(f"{name} must be finite and in [{lo}, {hi if hi is not None else 'inf'}]")
    return np.ascontiguousarray(a, np.float64)


def _write_ply(path: Path, verts, faces, uv, attrs: dict, face_attrs: dict | None = None) -> None:
    """Binary PLY with positions, UVs and RGB attributes ``<name>_r/g/b`` per vertex (Mitsuba loads each
    as the mesh attribute ``vertex_<name>_color``) and per face (``face_<name>_color``)."""
    cols = {"x": verts[:, 0], "y": verts[:, 1], "z": verts[:, 2]}
    if uv is not None:
        cols.update(u=uv[:, 0], v=uv[:, 1])
    for k, a in attrs.items():
        cols.update({f"{k}_{c}": a[:, i] for i, c in enumerate("rgb")})
    vert = np.empty(len(verts), dtype=[(k, "<f4") for k in cols])
    for k, c in cols.items():
        vert[k] = c
    fcols = {f"{k}_{c}": a[:, i] for k, a in (face_attrs or {}).items() for i, c in enumerate("rgb")}
    face = np.empty(len(faces), dtype=[("n", "u1"), ("i", "<i4", (3,))] + [(k, "<f4") for k in fcols])
    face["n"], face["i"] = 3, faces
    for k, c in fcols.items():
        face[k] = c
    header = (f"ply\nformat binary_little_endian 1.0\nelement vertex {len(verts)}\n"
              + "".join(f"property float {k}\n" for k in cols)
              + f"element face {len(faces)}\nproperty list uchar int vertex_indices\n"
              + "".join(f"property float {k}\n" for k in fcols) + "end_header\n")
    with open(path, "wb") as fh:
        fh.write(header.encode())
        fh.write(vert.tobytes())
        fh.write(face.tobytes())


def _check_mesh(verts, faces, uv):
    v = np.asarray(verts, np.float64)
    f = np.asarray(faces, np.int64)
    _mesh.validate(v, f)
    if uv is not None:
        uv = np.asarray(uv, np.float64)
        if uv.shape != (len(v), 2) or not np.isfinite(uv).all():
            raise ValueError(f"uv must be finite ({len(v)}, 2) per vertex, got {uv.shape}")
    return v, f, uv


def _emitters(envmap, lights) -> dict:
    out = {} if envmap is None else {"environment": envmap}
    for i, light in enumerate(lights):
        if not isinstance(light, dict) or "type" not in light:
            raise ValueError(f"light {i} must be a Mitsuba emitter dict (see facejax.render.lighting)")
        out[f"light_{i}"] = light
    if not out:
        raise ValueError("nothing lights the skin: give an envmap and/or lights")
    return out


def _stratified(rng, n: int, k: int) -> np.ndarray:
    """(2, n * k) points in [0, 1)^2: for each of n vertices, k jittered samples on a g x ceil(k / g)
    grid (g = floor(sqrt(k))), shifted by a random toroidal offset per vertex (Cranley-Patterson), so
    every vertex's samples cover the square evenly: far less noise than independent samples."""
    g = max(int(np.sqrt(k)), 1)
    rows = -(-k // g)
    cell = np.arange(k)
    base = np.stack([(cell % g + rng.random((n, k))) / g, (cell // g + rng.random((n, k))) / rows])  # (2, n, k)
    return ((base + rng.random((2, n, 1))) % 1.0).reshape(2, n * k)


def irradiance(verts: Float[np.ndarray, "V 3"], faces: Int[np.ndarray, "F 3"], *, envmap: dict | None = None,
               lights=(), samples: int = 64, seed: int = 0, specular=0.0, occluders: dict | None = None,
               normals=None) -> Float[np.ndarray, "V 3"]:
    """Irradiance (V, 3) transmitted into the skin at each vertex, ray-traced with shadows.

    envmap / lights: Mitsuba emitter dicts (e.g. :mod:`facejax.render.lighting`); ``samples`` per
    vertex, half from the emitters and half cosine-weighted, combined by the balance heuristic
    (uniform lighting and unoccluded vertices: exact for the cosine half); ``specular``: scalar or
    (V,) intensity ``rho_s`` of the Fresnel loss ``1 - rho_s F(n.l)``; ``occluders``: extra Mitsuba
    shapes (dict of name -> shape dict) that cast shadows; normals: (V, 3) unit vertex normals (default
    the mesh's area-weighted ones). Deterministic for a fixed ``seed``.
    """
    v, f, _ = _check_mesh(verts, faces, None)
    if int(samples) != samples or samples < 2:
        raise ValueError(f"samples must be an integer >= 2, got {samples}")
    rho = _per_vertex("specular", specular, len(v), 1, 0.0, 1.0)[:, 0]
    n = np.asarray(_mesh.vertex_normals(v, f), np.float64) if normals is None else np.asarray(normals, np.float64)
    if n.shape != v.shape or not np.isfinite(n).all():
        raise ValueError(f"normals must be finite ({len(v)}, 3), got shape {n.shape}")
    mi = _mitsuba.mi()
    import drjit as dr

    with tempfile.TemporaryDirectory() as tmp:
        ply = Path(tmp) / "skin.ply"
        _write_ply(ply, v, f, None, {})
        scene = mi.load_dict({"type": "scene", "skin": {"type": "ply", "filename": str(ply),
                                                        "bsdf": {"type": "diffuse"}},
                              **(occluders or {}), **_emitters(envmap, lights)})
    half = int(samples) // 2
    rng = np.random.default_rng(seed)
    p = np.repeat(v + _OFFSET_MM * n, half, axis=0)
    nn = np.repeat(n, half, axis=0)
    rho_s = np.repeat(rho, half)
    si = dr.zeros(mi.SurfaceInteraction3f, len(p))
    si.p, si.n = mi.Point3f(p.T), mi.Normal3f(nn.T)
    si.sh_frame = mi.Frame3f(si.n)
    si.wi = mi.Vector3f(0.0, 0.0, 1.0)
    # (1) emitter sampling, with the shadow ray
    ds, weight = scene.sample_emitter_direction(si, mi.Point2f(_stratified(rng, len(v), half)), True)
    cos_e = dr.maximum(dr.dot(ds.d, si.n), 0.0)
    pdf_c = cos_e / dr.pi
    mis_e = dr.select(ds.delta, 1.0, ds.pdf / dr.maximum(ds.pdf + pdf_c, 1e-20))
    fres_e = 1.0 - mi.Float(rho_s) * mi.Float(fresnel_schlick(np.asarray(cos_e)))
    c_e = np.asarray(weight * (cos_e * mis_e * fres_e))
    # (2) cosine-weighted hemisphere: what the ray sees (emitters only; skin or occluders shadow it)
    d = si.sh_frame.to_world(mi.warp.square_to_cosine_hemisphere(mi.Point2f(_stratified(rng, len(v), half))))
    ray = si.spawn_ray(d)
    hit = scene.ray_intersect(ray)
    le = hit.emitter(scene).eval(hit)
    ds_c = mi.DirectionSample3f(scene, si=hit, ref=si)
    pdf_e = scene.pdf_emitter_direction(si, ds_c)
    cos_c = dr.maximum(dr.dot(d, si.n), 0.0)
    pdf_cos = cos_c / dr.pi
    mis_c = pdf_cos / dr.maximum(pdf_cos + pdf_e, 1e-20)
    fres_c = 1.0 - mi.Float(rho_s) * mi.Float(fresnel_schlick(np.asarray(cos_c)))
    c_c = np.asarray(le * (dr.pi * mis_c * fres_c))     # rays onto skin or occluders: no emitter, 0
    # Dr.Jit colours come out channel-first (3, N)
    total = (np.asarray(c_e).T + np.asarray(c_c).T).reshape(len(v), half, 3).mean(axis=1)
    return np.maximum(total, 0.0)


def _camera_scenes(mi, ply: Path, spec: np.ndarray, sensor: dict, emitters: dict, roughness: np.ndarray,
                   extras: dict, normal_map: np.ndarray | None = None) -> tuple[dict, dict]:
    """The beauty scene (path tracer, emitters visible behind the skin) and the coverage + AOV scene
    (the skin alone emitting 1, the extra shapes black: its image is exactly the antialiased mask of
    the visible skin)."""
    coat = lambda m: {"type": "roughplastic", "distribution": "beckmann", "alpha": float(m), "int_ior": SKIN_IOR,
                      "ext_ior": 1.0, "diffuse_reflectance": {"type": "rgb", "value": [0.0, 0.0, 0.0]},
                      "nonlinear": False}
    black = {"type": "diffuse", "reflectance": {"type": "rgb", "value": [0.0, 0.0, 0.0]}}
    skin = mi.load_dict({"type": "ply", "filename": str(ply), "emitter": {
        "type": "area", "radiance": {"type": "mesh_attribute", "name": "vertex_exit_color"}}})
    # one-channel attributes for the blend weights (the PLY loader only makes RGB attributes)
    skin.add_attribute("vertex_specular", 1, np.asarray(spec, np.float32))
    lo, hi = float(roughness.min()), float(roughness.max())
    if hi - lo < 1e-6:
        lobe = coat(lo)
    else:   # a roughness map: the lobes of the smoothest and roughest value, mixed per vertex
        skin.add_attribute("vertex_roughness_mix", 1, ((roughness - lo) / (hi - lo)).astype(np.float32))
        lobe = {"type": "blendbsdf", "weight": {"type": "mesh_attribute", "name": "vertex_roughness_mix"},
                "smooth": coat(lo), "rough": coat(hi)}
    bsdf = {"type": "blendbsdf", "weight": {"type": "mesh_attribute", "name": "vertex_specular"},
            "black": black, "coat": lobe}
    if normal_map is not None:
        # Mitsuba's bitmap puts v = 0 on the first row; ours (geometry.texture.sample_texture) puts v = 1 there
        bitmap = mi.Bitmap(np.ascontiguousarray(normal_map[::-1], np.float32))
        bsdf = {"type": "normalmap", "bsdf": bsdf,
                "normalmap": {"type": "bitmap", "bitmap": bitmap, "raw": True, "filter_type": "bilinear"}}
    skin.set_bsdf(mi.load_dict(bsdf))
    beauty = {"type": "scene", "skin": skin, "sensor": sensor, **emitters, **extras,
              # hair's colour comes from light scattered through many fibres: deeper paths with curves
              "integrator": {"type": "path", "max_depth": 10 if any(d.get("type") in _CURVES for d in extras.values()) else 3}}
    # coverage: the skin emits red, the extras green, so R is the visible skin's coverage and R + G
    # that of any surface (for averaging the AOVs)
    glowing = lambda d, radiance: {**{a: b for a, b in _emitting_form(d).items() if a != "emitter"}, "bsdf": black,
                                   "emitter": {"type": "area", "radiance": radiance}}
    rgb = lambda *c: {"type": "rgb", "value": list(c)}
    cover = {"type": "scene", "sensor": sensor, **{k: glowing(d, rgb(0.0, 1.0, 0.0)) for k, d in extras.items()},
             "skin": glowing({"type": "ply", "filename": str(ply)}, rgb(1.0, 0.0, 0.0)),
             "integrator": {"type": "aov", "aovs": "dd:depth,nn:sh_normal,pp:position,uv:uv",
                            "image": {"type": "path", "max_depth": 1}}}
    return beauty, cover


_CURVES = ("linearcurve", "bsplinecurve")
_TUBES: dict[str, str] = {}
_TUBE_DIR: list[Path] = []       # one folder per process, removed at exit


def _tube_ply(curve_file: str, sides: int = 4) -> str:
    """A triangle-mesh stand-in for the curves in ``curve_file`` (Mitsuba's ``x y z r`` text format):
    a ``sides``-gon tube along each polyline whose mean width equals the curve's diameter. Curves
    cannot carry Mitsuba area emitters, which the mask and label passes give every surface."""
    if curve_file in _TUBES and Path(_TUBES[curve_file]).exists():
        return _TUBES[curve_file]
    strands = [np.array([[float(x) for x in line.split()] for line in block.splitlines() if line.strip()])
               for block in Path(curve_file).read_text().split("\n\n") if block.strip()]
    verts, faces, base = [], [], 0
    ang = 2 * np.pi * np.arange(sides) / sides
    scale = np.pi / (sides * np.sin(np.pi / sides))      # circumradius of a polygon of mean width 2 r
    for s in strands:
        p, r = s[:, :3], s[:, 3] * scale
        d = np.gradient(p, axis=0)
        d /= np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-12)
        a = np.cross(d, np.where(np.abs(d[:, 1:2]) < 0.9, [[0.0, 1.0, 0.0]], [[1.0, 0.0, 0.0]]))
        a /= np.linalg.norm(a, axis=1, keepdims=True)
        c = np.cross(d, a)
        ring = p[:, None] + r[:, None, None] * (np.cos(ang)[None, :, None] * a[:, None] + np.sin(ang)[None, :, None] * c[:, None])
        verts.append(ring.reshape(-1, 3))
        k, j = np.meshgrid(np.arange(len(p) - 1), np.arange(sides), indexing="ij")
        v00, v01 = base + k * sides + j, base + k * sides + (j + 1) % sides
        v10, v11 = v00 + sides, v01 + sides
        faces.append(np.stack([np.stack([v00, v01, v11], -1), np.stack([v00, v11, v10], -1)], 2).reshape(-1, 3))
        base += len(p) * sides
    if not _TUBE_DIR:
        _TUBE_DIR.append(Path(tempfile.mkdtemp(prefix="facejax-tubes-")))
        atexit.register(shutil.rmtree, _TUBE_DIR[0], True)
    out = _TUBE_DIR[0] / f"{len(_TUBES)}.ply"
    _write_ply(out, np.concatenate(verts), np.concatenate(faces), None, {})
    _TUBES[curve_file] = str(out)
    return str(out)


def _emitting_form(d: dict) -> dict:
    """``d`` as a shape that can carry an area emitter (curves become their tube stand-in)."""
    if d.get("type") in _CURVES:
        return {"type": "ply", "filename": _tube_ply(d["filename"]), **({"to_world": d["to_world"]} if "to_world" in d else {})}
    return d


def _label_scene(ply: Path, sensor: dict, extras: dict, extra_labels: dict) -> dict:
    """Every surface emits its label index (the skin per face), so one sample per pixel reads it back."""
    black = {"type": "diffuse", "reflectance": {"type": "rgb", "value": [0.0, 0.0, 0.0]}}
    shapes = {k: {**{a: b for a, b in _emitting_form(d).items() if a != "emitter"}, "bsdf": black,
                  "emitter": {"type": "area", "radiance": {"type": "rgb", "value": [float(extra_labels[k])] * 3}}}
              for k, d in extras.items()}
    skin = {"type": "ply", "filename": str(ply), "bsdf": black,
            "emitter": {"type": "area", "radiance": {"type": "mesh_attribute", "name": "face_label_color"}}}
    return {"type": "scene", "sensor": sensor, "skin": skin, **shapes, "integrator": {"type": "path", "max_depth": 1}}


def _face_labels(vertex_labels: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Per-face label: the one at least two of its vertices share, else its first vertex's."""
    a, b, c = (vertex_labels[faces[:, k]] for k in range(3))
    return np.where((a == b) | (a == c), a, np.where(b == c, b, a))


def _occluded(mi, scene, eye: np.ndarray, points: np.ndarray, tolerance_mm: float = 0.5) -> np.ndarray:
    """True where a surface of ``scene`` lies between ``eye`` and a point (ignoring the last
    ``tolerance_mm``, where the point's own surface is)."""
    d = points - eye
    dist = np.linalg.norm(d, axis=1)
    ray = mi.Ray3f(mi.Point3f(*(np.full(len(points), e, np.float32) for e in eye)), mi.Vector3f((d / dist[:, None]).T))
    ray.maxt = mi.Float(np.maximum(dist - tolerance_mm, 0.0))
    return np.asarray(scene.ray_test(ray), bool)


def render(verts: Float[np.ndarray, "V 3"], faces: Int[np.ndarray, "F 3"], cam: _camera.Camera, *, albedo,
           uv=None, specular=0.5, roughness: float = 0.3, envmap: dict | None = None, lights=(), spp: int = 64,
           irradiance_samples: int = 128, diffusion: bool | _diffusion.SkinDiffusion = True, seed: int = 0,
           exposure: float = 1.0, check_visible: bool = True, extras: dict | None = None,
           extra_labels: dict | None = None, skin_labels=None, landmarks=None, normal_map=None,
           displacement=None, displacement_scale: float = 1.0) -> SkinRender:
    """Render skin (V vertices, mm) from ``cam`` (:mod:`facejax.render.camera`).

    albedo: (V, 3) linear diffuse albedo in [0, 1] per vertex, or an (H, W, 3) UV texture sampled at
    the vertices' ``uv`` (:func:`facejax.geometry.texture.sample_texture`; detail finer than the mesh is
    lost, since lighting and diffusion live on the vertices); specular: scalar or (V,) intensity
    ``rho_s`` in [0, 1]; roughness: Beckmann ``m`` of the coating, scalar or (V,) (a map: the smoothest
    and the roughest lobe mixed per vertex, an approximation of a lobe of in-between roughness);
    envmap / lights: Mitsuba emitter dicts
    (:mod:`facejax.render.lighting`); diffusion: True (d'Eon's profile on this mesh), False (none:
    Lambertian diffuse layer), or a prepared :class:`facejax.render.diffusion.SkinDiffusion` to reuse
    across frames of one mesh; uv: (V, 2), for textures and the UV output; extras: further Mitsuba
    shape dicts (name -> dict with its own ``bsdf``; eyes, teeth, hair, clothing, a backdrop) that
    are rendered, shadow the skin and hide it where they are in front, labelled by ``extra_labels``
    (name -> a name in :data:`LABEL_NAMES`, default "background"); skin_labels: (V,) indices into
    :data:`LABEL_NAMES` for skin regions (default all "skin"; e.g. from
    ``facejax.data.synthfaces.layout.regions``); landmarks: (N, 3) points to project, visible when in
    front of the camera, inside the image and not hidden by any surface; normal_map: (H, W, 3)
    tangent-space normal map in [0, 1] over ``uv`` (:mod:`facejax.render.detail`), per pixel in the
    specular layer and at the vertices for the diffuse one; displacement: (H, W) heights (mm, times
    ``displacement_scale``) over ``uv`` that move the vertices along their normals before anything
    else (the outputs show the displaced surface). The environment shows
    behind everything; ``mask`` (the visible skin's own coverage) says where the skin is; depth,
    normals and position are those of the first surface hit. Deterministic for a fixed ``seed``.
    """
    v, f, uv = _check_mesh(verts, faces, uv)
    if displacement is not None:
        v = _detail.displace(v, f, uv, displacement, displacement_scale)
    if normal_map is not None:
        normal_map = _detail.check_image("normal_map", normal_map, 3)
        if normal_map.min() < 0.0 or normal_map.max() > 1.0:
            raise ValueError("normal_map values must be in [0, 1] (2 c - 1 is the normal)")
    if np.ndim(albedo) == 3:
        if uv is None:
            raise ValueError("an albedo texture needs the mesh's uv (V, 2)")
        albedo = _texture.sample_texture(albedo, uv)
    A = _per_vertex("albedo", albedo, len(v), 3, 0.0, 1.0)
    rho = _per_vertex("specular", specular, len(v), 1, 0.0, 1.0)[:, 0]
    m = _per_vertex("roughness", roughness, len(v), 1, 1e-3, 1.0)[:, 0]
    if check_visible:
        _camera.check_sees(cam, v)
    emitters = _emitters(envmap, lights)
    extras = {} if extras is None else dict(extras)
    for name, shape in extras.items():
        if not isinstance(shape, dict) or "type" not in shape or name in ("skin", "sensor", "integrator"):
            raise ValueError(f"extra {name!r} must be a Mitsuba shape dict under a name other than skin/sensor")
    extra_labels = dict(extra_labels or {})
    if set(extra_labels) - set(extras) or set(extra_labels.values()) - set(LABEL_NAMES):
        raise ValueError(f"extra_labels must map names of extras to one of {LABEL_NAMES}, got {extra_labels}")
    label_ids = {k: LABEL_NAMES.index(extra_labels.get(k, "background")) for k in extras}
    vl = np.ones(len(v), np.int64) if skin_labels is None else np.asarray(skin_labels)
    if vl.shape != (len(v),) or not np.issubdtype(vl.dtype, np.integer) or vl.min() < 0 or vl.max() >= len(LABEL_NAMES):
        raise ValueError(f"skin_labels must be ({len(v)},) ints in [0, {len(LABEL_NAMES)})")
    lm = None if landmarks is None else np.asarray(landmarks, np.float64)
    if lm is not None and (lm.ndim != 2 or lm.shape[1] != 3 or not np.isfinite(lm).all()):
        raise ValueError(f"landmarks must be finite (N, 3), got shape {lm.shape}")
    seconds = {}
    t0 = time.perf_counter()
    normals = (np.asarray(_mesh.vertex_normals(v, f), np.float64) if normal_map is None
               else _detail.perturbed_normals(v, f, uv, normal_map))
    E = irradiance(v, f, envmap=envmap, lights=lights, samples=irradiance_samples, seed=seed, specular=rho,
                   normals=normals, occluders=extras)
    seconds["irradiance"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    if diffusion is False:
        D = E * A
    else:
        prepared = _diffusion.prepare(v, f) if diffusion is True else diffusion
        D = _diffusion.apply(prepared, E, A)
    seconds["diffusion"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    eye = np.linalg.inv(np.asarray(cam.world_to_camera, np.float64))[:3, 3]
    view = eye - v
    view /= np.linalg.norm(view, axis=1, keepdims=True)
    exit_radiance = D / np.pi * (1.0 - rho[:, None] * fresnel_schlick(np.sum(normals * view, 1))[:, None])
    mi = _mitsuba.mi()
    with tempfile.TemporaryDirectory() as tmp:
        ply = Path(tmp) / "skin.ply"
        _write_ply(ply, v, f, uv, {"exit": exit_radiance},
                   {"label": np.repeat(_face_labels(vl, f)[:, None].astype(np.float64), 3, 1)})
        sensor = _camera.to_mitsuba(cam, spp, seed=seed)
        beauty, cover = (mi.load_dict(d) for d in _camera_scenes(mi, ply, rho, sensor, emitters, m, extras,
                                                                         normal_map))
        labels_scene = mi.load_dict(_label_scene(ply, _camera.to_mitsuba(cam, 1, seed=seed), extras, label_ids))
    rgb = np.asarray(mi.render(beauty, seed=seed), np.float64)
    seconds["camera"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    aov = np.asarray(mi.render(cover, seed=seed), np.float64)
    labels = np.rint(np.asarray(mi.render(labels_scene, seed=seed), np.float64)[..., 0]).astype(np.int32)
    mask = aov[..., 0]
    # AOVs are averages over a pixel's samples, misses counting 0: divide by any surface's coverage
    covered = aov[..., 0] + aov[..., 1]
    inside = np.where(covered > 0, covered, 1.0)[..., None]
    depth, nrm, pos, uvs = (aov[..., 3:4] / inside)[..., 0], aov[..., 4:7] / inside, aov[..., 7:10] / inside, \
        aov[..., 10:12] / inside
    lm_px = lm_vis = None
    if lm is not None:
        px, _, vis = _camera.project(lm, cam)
        lm_px = np.asarray(px, np.float64)
        lm_vis = np.asarray(vis, bool) & ~_occluded(mi, cover, eye, lm)
    seconds["mask_labels_aovs"] = time.perf_counter() - t0
    return SkinRender(rgb, srgb(rgb * exposure), mask, depth, nrm, pos, uvs, E, D, labels, lm_px, lm_vis, seconds)
