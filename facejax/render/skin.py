"""Two-layer skin rendering with Mitsuba 3 (spec 08, Sec. 2.1): a microfacet specular layer over a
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

import tempfile
import time
from pathlib import Path
from typing import NamedTuple

import numpy as np
from jaxtyping import Float, Int

from facejax.geometry import mesh as _mesh
from facejax.render import _mitsuba
from facejax.render import camera as _camera
from facejax.render import diffusion as _diffusion

__all__ = ["SKIN_IOR", "F0", "fresnel_schlick", "SkinRender", "irradiance", "render", "srgb"]

SKIN_IOR = 1.4
F0 = ((SKIN_IOR - 1.0) / (SKIN_IOR + 1.0)) ** 2          # 0.0278, d'Eon & Luebke's 0.028
_OFFSET_MM = 0.05                                         # ray origins off the surface (self-hits)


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
    and ``radiosity`` (V, 3) (after diffusion), and ``seconds`` per pass."""
    linear: np.ndarray
    srgb: np.ndarray
    mask: np.ndarray
    depth: np.ndarray
    normals: np.ndarray
    position: np.ndarray
    uv: np.ndarray
    irradiance: np.ndarray
    radiosity: np.ndarray
    seconds: dict


def _per_vertex(name: str, x, n: int, channels: int, lo: float = 0.0, hi: float | None = None) -> np.ndarray:
    a = np.asarray(x, np.float64)
    a = np.broadcast_to(a, (n, channels)) if a.ndim <= 1 and a.size in (1, channels) else a.reshape(a.shape[0], -1)
    if a.shape != (n, channels):
        raise ValueError(f"{name} must be a scalar or ({n}, {channels}) per vertex, got shape {np.shape(x)}")
    if not np.isfinite(a).all() or a.min() < lo or (hi is not None and a.max() > hi):
        raise ValueError(f"{name} must be finite and in [{lo}, {hi if hi is not None else 'inf'}]")
    return np.ascontiguousarray(a, np.float64)


def _write_ply(path: Path, verts, faces, uv, attrs: dict) -> None:
    """Binary PLY with positions, UVs and RGB attributes ``<name>_r/g/b`` (Mitsuba loads each as the
    mesh attribute ``vertex_<name>_color``)."""
    cols = {"x": verts[:, 0], "y": verts[:, 1], "z": verts[:, 2]}
    if uv is not None:
        cols.update(u=uv[:, 0], v=uv[:, 1])
    for k, a in attrs.items():
        cols.update({f"{k}_{c}": a[:, i] for i, c in enumerate("rgb")})
    vert = np.empty(len(verts), dtype=[(k, "<f4") for k in cols])
    for k, c in cols.items():
        vert[k] = c
    face = np.empty(len(faces), dtype=[("n", "u1"), ("i", "<i4", (3,))])
    face["n"], face["i"] = 3, faces
    header = (f"ply\nformat binary_little_endian 1.0\nelement vertex {len(verts)}\n"
              + "".join(f"property float {k}\n" for k in cols)
              + f"element face {len(faces)}\nproperty list uchar int vertex_indices\nend_header\n")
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
    ds, weight = scene.sample_emitter_direction(si, mi.Point2f(rng.random((2, len(p)))), True)
    cos_e = dr.maximum(dr.dot(ds.d, si.n), 0.0)
    pdf_c = cos_e / dr.pi
    mis_e = dr.select(ds.delta, 1.0, ds.pdf / dr.maximum(ds.pdf + pdf_c, 1e-20))
    fres_e = 1.0 - mi.Float(rho_s) * mi.Float(fresnel_schlick(np.asarray(cos_e)))
    c_e = np.asarray(weight * (cos_e * mis_e * fres_e))
    # (2) cosine-weighted hemisphere: what the ray sees (emitters only; skin or occluders shadow it)
    d = si.sh_frame.to_world(mi.warp.square_to_cosine_hemisphere(mi.Point2f(rng.random((2, len(p))))))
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


def _camera_scenes(mi, ply: Path, spec: np.ndarray, sensor: dict, emitters: dict, roughness: float
                   ) -> tuple[dict, dict]:
    """The beauty scene (path tracer, emitters visible behind the skin) and the coverage + AOV scene
    (the skin alone emitting 1: its image is exactly the antialiased skin mask)."""
    coat = {"type": "roughplastic", "distribution": "beckmann", "alpha": float(roughness), "int_ior": SKIN_IOR,
            "ext_ior": 1.0, "diffuse_reflectance": {"type": "rgb", "value": [0.0, 0.0, 0.0]}, "nonlinear": False}
    black = {"type": "diffuse", "reflectance": {"type": "rgb", "value": [0.0, 0.0, 0.0]}}
    skin = mi.load_dict({"type": "ply", "filename": str(ply), "emitter": {
        "type": "area", "radiance": {"type": "mesh_attribute", "name": "vertex_exit_color"}}})
    # a one-channel attribute for the blend weight (the PLY loader only makes RGB attributes)
    skin.add_attribute("vertex_specular", 1, np.asarray(spec, np.float32))
    skin.set_bsdf(mi.load_dict({"type": "blendbsdf", "weight": {"type": "mesh_attribute", "name": "vertex_specular"},
                                "black": black, "coat": coat}))
    beauty = {"type": "scene", "skin": skin, "sensor": sensor, **emitters,
              "integrator": {"type": "path", "max_depth": 3}}
    cover = {"type": "scene", "sensor": sensor,
             "skin": {"type": "ply", "filename": str(ply), "bsdf": black,
                      "emitter": {"type": "area", "radiance": {"type": "rgb", "value": [1.0, 1.0, 1.0]}}},
             "integrator": {"type": "aov", "aovs": "dd:depth,nn:sh_normal,pp:position,uv:uv",
                            "image": {"type": "path", "max_depth": 1}}}
    return beauty, cover


def render(verts: Float[np.ndarray, "V 3"], faces: Int[np.ndarray, "F 3"], cam: _camera.Camera, *, albedo,
           uv=None, specular=0.5, roughness: float = 0.3, envmap: dict | None = None, lights=(), spp: int = 64,
           irradiance_samples: int = 128, diffusion: bool | _diffusion.SkinDiffusion = True, seed: int = 0,
           exposure: float = 1.0, check_visible: bool = True) -> SkinRender:
    """Render skin (V vertices, mm) from ``cam`` (:mod:`facejax.render.camera`).

    albedo: (V, 3) linear diffuse albedo in [0, 1]; specular: scalar or (V,) intensity ``rho_s`` in
    [0, 1]; roughness: Beckmann ``m`` of the coating; envmap / lights: Mitsuba emitter dicts
    (:mod:`facejax.render.lighting`); diffusion: True (d'Eon's profile on this mesh), False (none:
    Lambertian diffuse layer), or a prepared :class:`facejax.render.diffusion.SkinDiffusion` to reuse
    across frames of one mesh; uv: (V, 2) for the UV output. The environment shows behind the skin;
    ``mask`` (the skin's own coverage render) says where the skin is. Deterministic for a fixed ``seed``.
    """
    v, f, uv = _check_mesh(verts, faces, uv)
    A = _per_vertex("albedo", albedo, len(v), 3, 0.0, 1.0)
    rho = _per_vertex("specular", specular, len(v), 1, 0.0, 1.0)[:, 0]
    if not (np.isfinite(roughness) and 0.0 < roughness <= 1.0):
        raise ValueError(f"roughness must be in (0, 1], got {roughness}")
    if check_visible:
        _camera.check_sees(cam, v)
    emitters = _emitters(envmap, lights)
    seconds = {}
    t0 = time.perf_counter()
    normals = np.asarray(_mesh.vertex_normals(v, f), np.float64)
    E = irradiance(v, f, envmap=envmap, lights=lights, samples=irradiance_samples, seed=seed, specular=rho,
                   normals=normals)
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
        _write_ply(ply, v, f, uv, {"exit": exit_radiance})
        sensor = _camera.to_mitsuba(cam, spp, seed=seed)
        beauty, cover = (mi.load_dict(d) for d in _camera_scenes(mi, ply, rho, sensor, emitters, roughness))
    rgb = np.asarray(mi.render(beauty, seed=seed), np.float64)
    seconds["camera"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    aov = np.asarray(mi.render(cover, seed=seed), np.float64)
    seconds["mask_and_aovs"] = time.perf_counter() - t0
    mask = aov[..., 0]
    # AOVs are averages over a pixel's samples, misses counting 0: divide by coverage for surface values
    inside = np.where(mask > 0, mask, 1.0)[..., None]
    depth, nrm, pos, uvs = (aov[..., 3:4] / inside)[..., 0], aov[..., 4:7] / inside, aov[..., 7:10] / inside, \
        aov[..., 10:12] / inside
    return SkinRender(rgb, srgb(rgb * exposure), mask, depth, nrm, pos, uvs, E, D, seconds)
