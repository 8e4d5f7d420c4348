"""Skin mesostructure: displacement maps, tangent-space normal maps, and procedural pores.

Two ways to add detail finer than the mesh:

- a **displacement map** (heights in mm over UV) moves the vertices along their normals
  (:func:`displace`): real geometry, so silhouettes, shadows, masks and depth all change, but only
  down to the mesh's vertex spacing;
- a **normal map** (tangent space, RGB in [0, 1] encoding [-1, 1]) tilts the shading normal only.
  :func:`facejax.render.skin.render` feeds it to Mitsuba's ``normalmap`` BSDF per pixel for the
  specular layer, and samples it at the vertices for the diffuse layer (whose light is blurred by
  subsurface diffusion anyway, which is why pores show mostly in the specular reflection).

:func:`normal_map_from_height` turns a height map into the matching normal map, so one height map can
drive both (coarse part displaced, fine part shaded). Tangent frames follow Mitsuba's convention:
``s`` along increasing ``u`` (dp/du projected onto the tangent plane), ``t = n x s``, so a map value
``(x, y, z)`` means the normal ``x s + y t + z n``. Textures use
:func:`facejax.geometry.texture.sample_texture`'s orientation (``v = 1`` is the top row). Units: millimetres.
"""

from __future__ import annotations

import numpy as np
from jaxtyping import Float, Int

from facejax.geometry import mesh as _mesh
from facejax.geometry.texture import sample_texture

__all__ = ["tangent_frames", "perturbed_normals", "displace", "normal_map_from_height", "encode_normals",
           "pore_height_map", "check_image"]


def _check(verts, faces, uv):
    v = np.asarray(verts, np.float64)
    f = np.asarray(faces, np.int64)
    _mesh.validate(v, f)
    if uv is None:
        raise ValueError("a displacement or normal map needs the mesh's uv (V, 2)")
    t = np.asarray(uv, np.float64)
    if t.shape != (len(v), 2) or not np.isfinite(t).all():
        raise ValueError(f"uv must be finite ({len(v)}, 2) per vertex, got {t.shape}")
    return v, f, t


def check_image(name: str, x, channels: int | None) -> np.ndarray:
    """``x`` as a float64 map: (H, W) for ``channels=1`` (a trailing axis of 1 is dropped), else (H, W,
    channels); finite and at least 2 x 2 texels, else ValueError naming ``name``."""
    a = np.asarray(x, np.float64)
    if channels == 1 and a.ndim == 3 and a.shape[2] == 1:
        a = a[..., 0]
    ok = a.ndim == 2 if channels == 1 else (a.ndim == 3 and a.shape[2] == channels)
    if not ok or min(a.shape[:2]) < 2 or not np.isfinite(a).all():
        want = "(H, W)" if channels == 1 else f"(H, W, {channels})"
        raise ValueError(f"{name} must be a finite {want} image of at least 2 x 2 texels, got shape {a.shape}")
    return a


def tangent_frames(verts: Float[np.ndarray, "V 3"], faces: Int[np.ndarray, "F 3"], uv: Float[np.ndarray, "V 2"]
                   ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per-vertex unit frames ``(s, t, n)``, each (V, 3): ``n`` the area-weighted vertex normal, ``s``
    the area-weighted dp/du of the incident faces projected onto the tangent plane, ``t = n x s``.
    Faces whose UV triangle is degenerate contribute nothing; a vertex with no usable face gets an
    arbitrary tangent perpendicular to ``n``."""
    v, f, t = _check(verts, faces, uv)
    n = np.asarray(_mesh.vertex_normals(v, f), np.float64)
    e1, e2 = v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]]
    d1, d2 = t[f[:, 1]] - t[f[:, 0]], t[f[:, 2]] - t[f[:, 0]]
    det = d1[:, 0] * d2[:, 1] - d2[:, 0] * d1[:, 1]
    ok = np.abs(det) > 1e-14
    dpdu = (d2[:, 1:2] * e1 - d1[:, 1:2] * e2) / np.where(ok, det, 1.0)[:, None]
    area = 0.5 * np.linalg.norm(np.cross(e1, e2), axis=1)
    contrib = np.where(ok[:, None], dpdu * (area / np.maximum(np.linalg.norm(dpdu, axis=1), 1e-300))[:, None], 0.0)
    s = np.zeros_like(v)
    for k in range(3):
        np.add.at(s, f[:, k], contrib)
    s -= np.sum(s * n, axis=1, keepdims=True) * n
    length = np.linalg.norm(s, axis=1)
    bad = length < 1e-12
    if bad.any():   # any unit vector perpendicular to n
        helper = np.where(np.abs(n[bad, :1]) < 0.9, [[1.0, 0.0, 0.0]], [[0.0, 1.0, 0.0]])
        s[bad] = np.cross(n[bad], helper)
        length[bad] = np.linalg.norm(s[bad], axis=1)
    s /= length[:, None]
    return s, np.cross(n, s), n


def perturbed_normals(verts, faces, uv, normal_map: Float[np.ndarray, "H W 3"]) -> Float[np.ndarray, "V 3"]:
    """Unit shading normals (V, 3): the tangent-space ``normal_map`` (values in [0, 1], i.e. ``2 c - 1``
    in [-1, 1]; flat is (0.5, 0.5, 1)) sampled bilinearly at each vertex's ``uv``, in its frame
    :func:`tangent_frames`."""
    nm = check_image("normal_map", normal_map, 3)
    s, t, n = tangent_frames(verts, faces, uv)
    c = 2.0 * sample_texture(nm, np.asarray(uv, np.float64)) - 1.0
    out = c[:, :1] * s + c[:, 1:2] * t + c[:, 2:3] * n
    norm = np.linalg.norm(out, axis=1, keepdims=True)
    if (norm < 1e-8).any() or (np.sum(out * n, axis=1) <= 0).any():
        raise ValueError("normal_map has texels pointing into the surface (z <= 0 after decoding 2 c - 1)")
    return out / norm


def displace(verts, faces, uv, height_map: Float[np.ndarray, "H W"], scale: float = 1.0) -> Float[np.ndarray, "V 3"]:
    """Vertices (V, 3) moved along their normals by ``scale`` times ``height_map`` (mm, (H, W) or
    (H, W, 1)) sampled bilinearly at their ``uv``."""
    v, f, t = _check(verts, faces, uv)
    h = check_image("height_map", height_map, 1)
    if not np.isfinite(scale):
        raise ValueError(f"scale must be finite, got {scale}")
    n = np.asarray(_mesh.vertex_normals(v, f), np.float64)
    return v + scale * sample_texture(h[..., None], t) * n


def encode_normals(normals: Float[np.ndarray, "H W 3"]) -> Float[np.ndarray, "H W 3"]:
    """Unit tangent-space normals in [-1, 1] to a normal-map image in [0, 1]."""
    n = np.asarray(normals, np.float64)
    return 0.5 * (n / np.linalg.norm(n, axis=-1, keepdims=True) + 1.0)


def normal_map_from_height(height_map: Float[np.ndarray, "H W"], texel_mm: tuple[float, float]
                           ) -> Float[np.ndarray, "H W 3"]:
    """The tangent-space normal map (H, W, 3) in [0, 1] of a surface displaced by ``height_map`` (mm),
    with ``texel_mm = (du, dv)`` the size of one texel along u and v on the surface, assuming the
    surface is locally flat and its UV map isometric up to those scales: ``n ~ (-dh/du, -dh/dv, 1)``.
    Rows run from v = 1 (top) down, as in :func:`facejax.geometry.texture.sample_texture`."""
    h = check_image("height_map", height_map, 1)
    du, dv = (float(x) for x in texel_mm)
    if not (du > 0 and dv > 0):
        raise ValueError(f"texel_mm must be two positive sizes, got {texel_mm}")
    dh_drow, dh_dcol = np.gradient(h)
    # columns go with +u; rows go with -v (row 0 is v = 1)
    n = np.stack([-dh_dcol / du, dh_drow / dv, np.ones_like(h)], axis=-1)
    return encode_normals(n)


def pore_height_map(size: int | tuple[int, int], *, domain_mm: tuple[float, float], seed: int = 0,
                    pores_per_cm2: float = 60.0, pore_radius_mm: float = 0.18, pore_depth_mm: float = 0.04,
                    roughness_mm: float = 0.008) -> Float[np.ndarray, "H W"]:
    """A procedural skin-microstructure height map (H, W) in mm over a UV domain that covers
    ``domain_mm`` (width, height) of surface: Gaussian pits (pores) at Poisson-disk-like random
    places, ``pores_per_cm2`` of them, plus fine isotropic noise of standard deviation
    ``roughness_mm``. Mean zero. Deterministic for a fixed ``seed``. SynthFaceDB's layout:
    ``domain_mm=facejax.data.synthfaces.layout.DOMAIN_MM``."""
    from scipy.ndimage import gaussian_filter

    H, W = (size, size) if np.isscalar(size) else size
    H, W = int(H), int(W)
    wmm, hmm = (float(x) for x in domain_mm)
    if H < 2 or W < 2 or not (wmm > 0 and hmm > 0) or min(pores_per_cm2, pore_radius_mm, pore_depth_mm, roughness_mm) < 0:
        raise ValueError("pore_height_map needs size >= 2, a positive domain and non-negative pore parameters")
    rng = np.random.default_rng(seed)
    texel = np.array([wmm / W, hmm / H])
    count = rng.poisson(pores_per_cm2 * wmm * hmm / 100.0)
    # jittered grid: pores spread evenly, as on skin, rather than clumping
    g = max(int(np.ceil(np.sqrt(count))), 1)
    cells = rng.permutation(g * g)[:count]
    centres = (np.stack([cells % g, cells // g], 1) + rng.uniform(0.2, 0.8, (count, 2))) / g   # in [0, 1)^2
    impulses = np.zeros((H, W))
    rows = np.minimum((centres[:, 1] * H).astype(int), H - 1)
    cols = np.minimum((centres[:, 0] * W).astype(int), W - 1)
    np.add.at(impulses, (rows, cols), -pore_depth_mm * rng.uniform(0.5, 1.5, count))
    sigma = pore_radius_mm / texel[::-1]          # (rows, cols) in texels
    # a Gaussian of peak 1 per impulse: scale by the filter's peak response
    peak = 1.0 / (2 * np.pi * max(sigma[0], 0.3) * max(sigma[1], 0.3))
    pits = gaussian_filter(impulses, sigma=np.maximum(sigma, 0.3), mode="wrap") / peak
    noise = gaussian_filter(rng.standard_normal((H, W)), sigma=np.maximum(0.05 / texel[::-1], 0.5), mode="wrap")
    noise *= roughness_mm / max(noise.std(), 1e-12)
    h = pits + noise
    return h - h.mean()
