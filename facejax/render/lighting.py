"""Lighting for the Mitsuba renderer: lat-long HDR environment maps and Mitsuba emitter dicts.

An environment map is a numpy ``float32`` array ``(H, W, 3)`` of linear RGB radiance, laid out the way
Mitsuba 3's ``envmap`` emitter reads it (``src/emitters/envmap.cpp``, checked against the emitter in
``tests/render/test_lighting.py``):

- direction -> texture coordinates: ``u = atan2(d_x, -d_z) / 2 pi`` (wrapped to [0, 1)),
  ``v = acos(d_y) / pi``. So +y (up) is the top row, the image's centre column (u = 1/2) looks along +z
  (the direction our faces look, i.e. towards the camera), u = 1/4 is +x (the subject's left, the right
  of the picture as the camera sees it), u = 3/4 is -x and the left/right edges (u = 0) are behind the
  head (-z). Seen from inside the sphere the image is not mirrored: its left half is the subject's left.
- texels: column ``j`` sits at ``u = (j + 1/2) / W`` but row ``i`` at ``v = i / (H - 1)``, so the first
  and last rows hold the values *at* the zenith and the nadir; Mitsuba interpolates bilinearly between
  texel centres and wraps in u.

Pixel coordinates in this module are continuous ``(x, y) = (column, row)`` with texel centres at
integers (x wraps modulo W, y runs over [0, H - 1]); rounding gives the nearest texel. Angles: azimuth is
measured from +z (the face's front) towards +x, elevation from the horizontal plane towards +y, both in
degrees (see :func:`direction_from_angles`).

Scenes are in millimetres. Radiance is per steradian per scene unit of area, so a point light's
``intensity`` I gives irradiance I / d^2 at a distance of d *millimetres*.

The map builders and :func:`irradiance` are host-side numpy (maps are built once per scene, not in a jit
loop); the emitter builders return dicts for ``mi.load_dict`` with the variant chosen by
:func:`facejax.render._mitsuba.mi`.
"""

from __future__ import annotations

import os
from typing import NamedTuple, Sequence

import numpy as np
from jaxtyping import Float

from facejax import checks

__all__ = ["Softbox", "KEY", "FILL", "RIM", "direction_from_angles", "direction_to_pixel",
           "pixel_to_direction", "texel_directions", "texel_solid_angles", "lookup", "irradiance",
           "uniform", "studio", "outdoor", "from_file", "rotate", "envmap_emitter", "point_light",
           "area_light", "directional"]

# Rec. 709 luminance weights (linear RGB), the ones Mitsuba uses for its sampling distribution.
_LUMA = np.array([0.212671, 0.715160, 0.072169])
# Sub-samples per texel side when rasterising sharp-edged lights, so their edges are box-filtered
# (area-weighted) rather than aliased.
_SUPERSAMPLE = 4


# ------------------------------------------------------------------------------------------- checks

def _check_envmap(envmap, name: str = "envmap") -> np.ndarray:
    e = np.asarray(envmap)
    if e.ndim != 3 or e.shape[2] != 3:
        raise ValueError(f"{name} must be an (H, W, 3) RGB radiance array, got shape {e.shape}")
    # Mitsuba's own minimum; below it the bilinear lookup has no interior rows.
    if e.shape[0] < 3 or e.shape[1] < 2:
        raise ValueError(f"{name} must be at least 3 rows by 2 columns, got {e.shape[:2]}")
    if not np.issubdtype(e.dtype, np.number):
        raise ValueError(f"{name} must be numeric, got dtype {e.dtype}")
    e = checks.finite(e.astype(np.float32), name)
    if np.any(e < 0):
        raise ValueError(f"{name} has negative radiance (min {float(e.min()):.3g}); radiance must be >= 0")
    return e


def _check_shape(size) -> tuple[int, int]:
    try:
        h, w = (int(s) for s in size)
    except (TypeError, ValueError):
        raise ValueError(f"size must be (H, W), got {size!r}") from None
    if (h, w) != tuple(size) or h < 3 or w < 2:
        raise ValueError(f"size must be two integers (H >= 3, W >= 2), got {size!r}")
    return h, w


def _check_vectors(x, name: str, normalise: bool = True) -> np.ndarray:
    a = np.asarray(x, np.float64)
    if a.ndim != 2 or a.shape[1] != 3:
        raise ValueError(f"{name} must have shape (N, 3), got {a.shape}")
    checks.finite(a, name)
    if normalise:
        n = np.linalg.norm(a, axis=1, keepdims=True)
        if np.any(n < 1e-12):
            raise ValueError(f"{name} contains zero-length vectors")
        a = a / n
    return a


def _check_point(x, name: str) -> np.ndarray:
    a = np.asarray(x, np.float64)
    if a.shape != (3,) or not np.all(np.isfinite(a)):
        raise ValueError(f"{name} must be a finite 3-vector, got {np.asarray(x).tolist()!r}")
    return a


def _rgb(x, name: str) -> np.ndarray:
    """A scalar or RGB triple as a non-negative finite (3,) float array."""
    a = np.asarray(x, np.float64)
    if a.ndim == 0:
        a = np.full(3, float(a))
    if a.shape != (3,):
        raise ValueError(f"{name} must be a scalar or an RGB triple, got shape {a.shape}")
    if not np.all(np.isfinite(a)) or np.any(a < 0):
        raise ValueError(f"{name} must be finite and >= 0, got {a.tolist()}")
    return a


# -------------------------------------------------------------------------------- the mapping itself

def direction_from_angles(azimuth_deg, elevation_deg) -> np.ndarray:
    """Unit direction(s) ``(..., 3)`` from azimuth (from +z towards +x) and elevation (towards +y), degrees."""
    a, e = np.deg2rad(np.asarray(azimuth_deg, np.float64)), np.deg2rad(np.asarray(elevation_deg, np.float64))
    return np.stack(np.broadcast_arrays(np.cos(e) * np.sin(a), np.sin(e), np.cos(e) * np.cos(a)), -1)


def _dir_to_uv(d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    u = np.arctan2(d[..., 0], -d[..., 2]) / (2 * np.pi)
    return u - np.floor(u), np.arccos(np.clip(d[..., 1], -1.0, 1.0)) / np.pi


def _uv_to_dir(u: np.ndarray, v: np.ndarray) -> np.ndarray:
    theta, phi = np.pi * v, 2 * np.pi * u
    st = np.sin(theta)
    return np.stack([np.sin(phi) * st, np.cos(theta), -np.cos(phi) * st], -1)


def direction_to_pixel(dirs: Float[np.ndarray, "n 3"], shape: Sequence[int]) -> Float[np.ndarray, "n 2"]:
    """Continuous pixel coordinates ``(x, y)`` (texel centres at integers) of unit directions ``(N, 3)``
    in an envmap of ``shape = (H, W[, 3])``. ``x`` is in [-1/2, W - 1/2), ``y`` in [0, H - 1]."""
    h, w = _check_shape(tuple(shape)[:2])
    d = _check_vectors(dirs, "dirs")
    u, v = _dir_to_uv(d)
    return np.stack([u * w - 0.5, v * (h - 1)], -1)


def pixel_to_direction(pixels: Float[np.ndarray, "n 2"], shape: Sequence[int]) -> Float[np.ndarray, "n 3"]:
    """Unit directions ``(N, 3)`` of continuous pixel coordinates ``(N, 2) = (x, y)`` (texel centres at
    integers; x wraps modulo W, y must lie in [0, H - 1]) of an envmap of ``shape = (H, W[, 3])``."""
    h, w = _check_shape(tuple(shape)[:2])
    p = np.asarray(pixels, np.float64)
    if p.ndim != 2 or p.shape[1] != 2 or not np.all(np.isfinite(p)):
        raise ValueError(f"pixels must be a finite (N, 2) array of (x, y), got shape {p.shape}")
    if np.any(p[:, 1] < 0) or np.any(p[:, 1] > h - 1):
        raise ValueError(f"pixel rows must lie in [0, {h - 1}] (texel centres; row 0 is the zenith)")
    return _uv_to_dir((p[:, 0] + 0.5) / w, p[:, 1] / (h - 1))


def texel_directions(shape: Sequence[int]) -> Float[np.ndarray, "h w 3"]:
    """The direction ``(H, W, 3)`` of every texel centre of an envmap of ``shape = (H, W[, 3])``."""
    h, w = _check_shape(tuple(shape)[:2])
    x, y = np.meshgrid(np.arange(w), np.arange(h))
    return _uv_to_dir((x + 0.5) / w, y / (h - 1))


def texel_solid_angles(shape: Sequence[int]) -> Float[np.ndarray, "h w"]:
    """Solid angle (sr) ``(H, W)`` each texel carries under Mitsuba's bilinear reconstruction; sums to 4 pi.

    Rows sit at theta_i = i * dt, dt = pi / (H - 1), and the tent of row i weighs
    ``integral (1 - |theta - theta_i| / dt) sin(theta) dtheta``, which is ``2 (1 - cos dt) / dt * sin(theta_i)``
    inside and ``1 - sin(dt) / dt`` at the poles. So ``sum(L * texel_solid_angles)`` is exactly the
    integral of the radiance Mitsuba reconstructs from L.
    """
    h, w = _check_shape(tuple(shape)[:2])
    dt = np.pi / (h - 1)
    row = 2.0 * (1.0 - np.cos(dt)) / dt * np.sin(np.arange(h) * dt)
    row[0] = row[-1] = 1.0 - np.sin(dt) / dt
    return np.repeat((row * (2 * np.pi / w))[:, None], w, axis=1)


def lookup(envmap: Float[np.ndarray, "h w 3"], dirs: Float[np.ndarray, "n 3"]) -> Float[np.ndarray, "n 3"]:
    """Radiance ``(N, 3)`` of ``envmap`` in directions ``(N, 3)``, bilinear and wrapped in u as Mitsuba does."""
    e = _check_envmap(envmap)
    h, w = e.shape[:2]
    u, v = _dir_to_uv(_check_vectors(dirs, "dirs"))
    x = (u - 0.5 / w) % 1.0 * w
    y = v * (h - 1)
    x0 = np.minimum(np.floor(x).astype(np.int64), w - 1)
    y0 = np.minimum(np.floor(y).astype(np.int64), h - 2)
    fx, fy = (x - x0)[:, None], (y - y0)[:, None]
    x1 = (x0 + 1) % w
    top = (1 - fx) * e[y0, x0] + fx * e[y0, x1]
    bottom = (1 - fx) * e[y0 + 1, x0] + fx * e[y0 + 1, x1]
    return ((1 - fy) * top + fy * bottom).astype(np.float32)


def irradiance(envmap: Float[np.ndarray, "h w 3"], normals: Float[np.ndarray, "n 3"],
               chunk: int = 256) -> Float[np.ndarray, "n 3"]:
    """Unoccluded irradiance ``(N, 3)`` from ``envmap`` on surfaces with unit ``normals (N, 3)``.

    Texel quadrature ``E(n) = sum_ij L_ij max(0, n . w_ij) dOmega_ij`` with the weights of
    :func:`texel_solid_angles`; no Monte Carlo, so it is an independent check of ray-traced irradiance.
    Error: O(texel size) from the kink of the clamped cosine (well under 1% at 32 x 64 for smooth maps).
    """
    e = _check_envmap(envmap).astype(np.float64)
    n = _check_vectors(normals, "normals")
    dirs = texel_directions(e.shape).reshape(-1, 3)
    weighted = e.reshape(-1, 3) * texel_solid_angles(e.shape).reshape(-1, 1)
    out = np.empty((len(n), 3))
    for s in range(0, len(n), chunk):   # chunks bound the (chunk, H*W) cosine matrix
        out[s:s + chunk] = np.maximum(n[s:s + chunk] @ dirs.T, 0.0) @ weighted
    return out.astype(np.float32)


def _subsample_directions(h: int, w: int, ss: int) -> np.ndarray:
    """Directions ``(H, W, ss*ss, 3)`` of an ss x ss grid inside each texel's cell (rows clipped to the poles)."""
    o = (np.arange(ss) + 0.5) / ss - 0.5
    ox, oy = (a.ravel() for a in np.meshgrid(o, o))
    x = np.arange(w)[None, :, None] + ox
    y = np.clip(np.arange(h)[:, None, None] + oy, 0, h - 1)
    return _uv_to_dir((x + 0.5) / w, np.broadcast_to(y, (h, w, ss * ss)) / (h - 1))


# ------------------------------------------------------------------------------------------ builders

def uniform(radiance=1.0, size: Sequence[int] = (32, 64)) -> Float[np.ndarray, "h w 3"]:
    """A constant environment of ``radiance`` (scalar or RGB); its irradiance is pi * radiance."""
    h, w = _check_shape(size)
    return np.broadcast_to(_rgb(radiance, "radiance"), (h, w, 3)).astype(np.float32).copy()


class Softbox(NamedTuple):
    """A studio light seen from the face: a planar rectangle (or a disc) facing the origin.

    ``width_deg``/``height_deg`` are its full angular extents (for a disc ``width_deg`` is the angular
    diameter); ``radiance`` a scalar or RGB.
    """
    azimuth_deg: float
    elevation_deg: float
    width_deg: float
    height_deg: float
    radiance: float | tuple[float, float, float]
    shape: str = "rect"


# Classic three-point portrait lighting. Key: in front, 45 deg to the subject's left (+x), 35 deg up.
KEY = Softbox(45.0, 35.0, 40.0, 40.0, 6.0)
FILL = Softbox(-60.0, 10.0, 50.0, 60.0, 1.0)                 # larger and dimmer, the other side
RIM = Softbox(-150.0, 30.0, 20.0, 70.0, 4.0)                 # a tall strip behind, for the hair/edge light


def _softbox_coverage(box: Softbox, sub_dirs: np.ndarray) -> np.ndarray:
    """Fraction (H, W) of each texel the softbox covers."""
    if box.shape not in ("rect", "disc"):
        raise ValueError(f"Softbox.shape must be 'rect' or 'disc', got {box.shape!r}")
    if not (0 < box.width_deg < 180 and 0 < box.height_deg < 180):
        raise ValueError(f"Softbox extents must lie in (0, 180) degrees, got {box.width_deg}, {box.height_deg}")
    c = direction_from_angles(box.azimuth_deg, box.elevation_deg)
    cos_c = sub_dirs @ c
    if box.shape == "disc":
        inside = cos_c >= np.cos(np.deg2rad(box.width_deg) / 2)
    else:
        # Gnomonic coordinates on the softbox's plane: a flat rectangle seen from the origin.
        up = np.array([0.0, 1.0, 0.0]) if abs(c[1]) < 0.99 else np.array([0.0, 0.0, 1.0])
        r = np.cross(up, c)
        r /= np.linalg.norm(r)
        t = np.cross(c, r)
        safe = np.where(cos_c > 1e-6, cos_c, 1.0)
        inside = ((cos_c > 1e-6) & (np.abs(sub_dirs @ r / safe) <= np.tan(np.deg2rad(box.width_deg) / 2))
                  & (np.abs(sub_dirs @ t / safe) <= np.tan(np.deg2rad(box.height_deg) / 2)))
    return inside.mean(-1)


def studio(size: Sequence[int] = (256, 512), key: Softbox | float | None = KEY,
           fill: Softbox | float | None = FILL, rim: Softbox | float | None = RIM,
           background=0.03) -> Float[np.ndarray, "h w 3"]:
    """A procedural photo studio: soft key, fill and rim boxes on a dim background.

    Each light is a :class:`Softbox`, a float (the default box of that role with its radiance multiplied
    by the float) or ``None`` (off). ``background`` (scalar or RGB) is the radiance of the walls; the floor
    (below the horizon) is half as bright. Softbox edges are box-filtered over 4 x 4 sub-texels.
    """
    h, w = _check_shape(size)
    bg = _rgb(background, "background")
    dirs = texel_directions((h, w))
    env = np.where(dirs[..., 1:2] >= 0, bg, 0.5 * bg)
    sub = _subsample_directions(h, w, _SUPERSAMPLE)
    for box, default in ((key, KEY), (fill, FILL), (rim, RIM)):
        if box is None:
            continue
        if not isinstance(box, Softbox):
            scale = float(box)
            if not np.isfinite(scale) or scale < 0:
                raise ValueError(f"a light given as a float is a radiance scale and must be >= 0, got {box}")
            box = default._replace(radiance=tuple(_rgb(default.radiance, "radiance") * scale))
        cov = _softbox_coverage(box, sub)[..., None]
        env = (1 - cov) * env + cov * _rgb(box.radiance, "Softbox.radiance")   # the box occludes the wall
    return env.astype(np.float32)


def outdoor(size: Sequence[int] = (256, 512), sun_elevation_deg: float = 45.0, sun_azimuth_deg: float = 30.0,
            turbidity: float = 3.0, sun_irradiance: float = 8.0, sky_radiance: float = 0.6,
            ground_albedo: float = 0.2, sun_radius_deg: float = 0.27) -> Float[np.ndarray, "h w 3"]:
    """A procedural clear-to-hazy sky: a zenith-to-horizon gradient, a circumsolar glow, a small bright sun
    disc and a diffuse ground below the horizon.

    ``turbidity`` in [1, 10] is a haze control in the spirit of Preetham et al. 1999 (1: deep blue sky and
    white sun; 10: milky sky, broad glow, redder sun); it is not their model. ``sun_irradiance`` is the
    luminance of the irradiance the sun disc delivers on a surface facing it (its colour reddens with air
    mass, its luminance does not change); the disc's radiance is set numerically so the map delivers exactly
    that. The disc is widened to at least 1.5 texels so it is never lost between texel centres.
    ``sky_radiance`` is the zenith luminance; the ground is Lambertian with ``ground_albedo``, lit by sun
    and sky.
    """
    h, w = _check_shape(size)
    for name, val, lo, hi in (("sun_elevation_deg", sun_elevation_deg, -90, 90), ("turbidity", turbidity, 1, 10),
                              ("ground_albedo", ground_albedo, 0, 1), ("sun_radius_deg", sun_radius_deg, 0, 10)):
        if not np.isfinite(val) or not lo <= val <= hi:
            raise ValueError(f"{name} must lie in [{lo}, {hi}], got {val}")
    if not np.isfinite(sun_azimuth_deg):
        raise ValueError(f"sun_azimuth_deg must be finite, got {sun_azimuth_deg}")
    for name, val in (("sun_irradiance", sun_irradiance), ("sky_radiance", sky_radiance)):
        if not np.isfinite(val) or val < 0:
            raise ValueError(f"{name} must be finite and >= 0, got {val}")
    haze = (turbidity - 1.0) / 9.0
    sun = direction_from_angles(sun_azimuth_deg, sun_elevation_deg)
    dirs = texel_directions((h, w))
    up = np.clip(dirs[..., 1:2], 0.0, 1.0)

    zenith = (1 - 0.7 * haze) * np.array([0.25, 0.45, 1.0]) + 0.7 * haze * np.array([0.85, 0.9, 0.95])
    horizon = (1 - haze) * np.array([0.8, 0.9, 1.0]) + haze * np.array([1.0, 1.0, 1.0])
    zenith, horizon = zenith / (zenith @ _LUMA), horizon / (horizon @ _LUMA) * (1.6 + 0.6 * haze)
    sky = horizon + (zenith - horizon) * up ** 0.4
    gamma = np.arccos(np.clip(dirs @ sun, -1.0, 1.0))[..., None]
    sky = sky + (0.6 + 2.5 * haze) * np.exp(-gamma / (0.12 + 0.25 * haze)) * np.array([1.0, 0.9, 0.75])
    sky = sky_radiance * sky

    # Sun colour: Rayleigh-like extinction over the Kasten-Young air mass, stronger with haze.
    el = max(sun_elevation_deg, 0.0)
    airmass = 1.0 / (np.sin(np.deg2rad(el)) + 0.50572 * (el + 6.07995) ** -1.6364)
    tint = np.exp(-np.array([0.03, 0.07, 0.16]) * (1 + 2 * haze) * airmass)
    tint = tint / (tint @ _LUMA)

    # Sun disc, area-weighted over sub-texels, with radiance normalised on this very grid.
    texel_deg = max(180.0 / (h - 1), 360.0 / w)
    radius = np.deg2rad(max(sun_radius_deg, 1.5 * texel_deg / 2))
    cov = (_subsample_directions(h, w, _SUPERSAMPLE) @ sun >= np.cos(radius)).mean(-1)
    if sun_elevation_deg < 0:
        cov = np.zeros_like(cov)                          # below the horizon: the ground hides it
    weight = np.sum(cov * np.maximum(dirs @ sun, 0.0) * texel_solid_angles((h, w)))
    sun_radiance = sun_irradiance * tint / weight if weight > 0 else np.zeros(3)

    sky_e = np.sum((sky * up * texel_solid_angles((h, w))[..., None]).reshape(-1, 3), 0)   # on the ground
    sun_e = sun_irradiance * tint * max(sun[1], 0.0) if sun_elevation_deg >= 0 else 0.0
    ground = ground_albedo * (sky_e + sun_e) / np.pi
    # Hard horizon, box-filtered through the sub-samples of each texel.
    above = (_subsample_directions(h, w, _SUPERSAMPLE)[..., 1] >= 0).mean(-1)[..., None]
    env = above * sky + (1 - above) * ground
    env = env + cov[..., None] * sun_radiance
    return env.astype(np.float32)


def from_file(path: str | os.PathLike) -> Float[np.ndarray, "h w 3"]:
    """Load an environment map (EXR, RGBE .hdr, PNG, JPEG, ...) with ``mitsuba.Bitmap`` as linear RGB float32.

    8-bit and 16-bit images that Mitsuba marks as sRGB-encoded (PNG, JPEG) are converted to linear;
    grey images are replicated to RGB; alpha is dropped.
    """
    from facejax.render._mitsuba import mi

    mitsuba = mi()
    p = os.fspath(path)
    if not os.path.isfile(p):
        raise ValueError(f"environment map file not found: {p}")
    bmp = mitsuba.Bitmap(p)
    bmp = bmp.convert(mitsuba.Bitmap.PixelFormat.RGB, mitsuba.Struct.Type.Float32, srgb_gamma=False)
    return _check_envmap(np.array(bmp, dtype=np.float32, copy=True), name=f"the image in {p}")


def rotate(envmap: Float[np.ndarray, "h w 3"], yaw_deg: float) -> Float[np.ndarray, "h w 3"]:
    """Turn the environment about +y by ``yaw_deg`` (right-handed: +90 carries +z to +x).

    The result R satisfies ``R(Rot_y(yaw) d) = envmap(d)``, the same as ``envmap_emitter(envmap,
    to_world=rotate_y(yaw))``. A yaw is a shift in u; whole-texel shifts are exact, others interpolate
    linearly in u (Mitsuba's own reconstruction).
    """
    e = _check_envmap(envmap)
    if not np.isfinite(yaw_deg):
        raise ValueError(f"yaw_deg must be finite, got {yaw_deg}")
    w = e.shape[1]
    # Rot_y(a) maps phi to phi - a, so content moves to smaller u: R(x) = E(x + shift).
    shift = (yaw_deg / 360.0 * w) % w
    k = int(np.floor(shift))
    f = shift - k
    a = np.roll(e, -k, axis=1)
    return a if f < 1e-9 else ((1 - f) * a + f * np.roll(a, -1, axis=1)).astype(np.float32)


# ------------------------------------------------------------------------------------ Mitsuba dicts

def _spectrum(rgb: np.ndarray) -> dict:
    return {"type": "rgb", "value": [float(c) for c in rgb]}


def _transform(to_world):
    from facejax.render._mitsuba import mi

    mitsuba = mi()
    if to_world is None or isinstance(to_world, mitsuba.ScalarTransform4f):
        return to_world
    m = np.asarray(to_world, np.float64)
    if m.shape == (3, 3):
        m = np.block([[m, np.zeros((3, 1))], [np.zeros((1, 3)), np.ones((1, 1))]])
    if m.shape != (4, 4) or not np.all(np.isfinite(m)):
        raise ValueError(f"to_world must be a (3, 3) or (4, 4) finite matrix or an mi.ScalarTransform4f, got {m.shape}")
    return mitsuba.ScalarTransform4f(m.tolist())


def envmap_emitter(envmap: Float[np.ndarray, "h w 3"], scale: float = 1.0, to_world=None) -> dict:
    """Mitsuba ``envmap`` emitter dict for ``envmap`` (passed as an in-memory ``mi.Bitmap``).

    ``to_world``: None, a (3, 3) rotation / (4, 4) matrix, or an ``mi.ScalarTransform4f`` (only its
    rotation matters for a light at infinity).
    """
    from facejax.render._mitsuba import mi

    e = _check_envmap(envmap)
    if not np.isfinite(scale) or scale < 0:
        raise ValueError(f"scale must be finite and >= 0, got {scale}")
    d = {"type": "envmap", "bitmap": mi().Bitmap(np.ascontiguousarray(e)), "scale": float(scale)}
    t = _transform(to_world)
    if t is not None:
        d["to_world"] = t
    return d


def point_light(position_mm, intensity) -> dict:
    """Mitsuba ``point`` emitter at ``position_mm (3,)`` with radiant ``intensity`` (scalar or RGB, per sr).

    Irradiance at distance d mm facing the light is ``intensity / d**2`` (scene units are millimetres).
    """
    return {"type": "point", "position": _check_point(position_mm, "position_mm").tolist(),
            "intensity": _spectrum(_rgb(intensity, "intensity"))}


def area_light(position_mm, target_mm, size_mm=(200.0, 200.0), radiance=1.0, up=(0.0, 1.0, 0.0)) -> dict:
    """A one-sided rectangular area light centred at ``position_mm`` whose emitting face looks at ``target_mm``.

    ``size_mm = (width, height)`` are full side lengths (width along ``up x forward``, height along the
    projection of ``up``); ``radiance`` is a scalar or RGB. Returns a Mitsuba ``rectangle`` shape dict with
    an ``area`` emitter, to put in a scene dict.
    """
    from facejax.render._mitsuba import mi

    p, t = _check_point(position_mm, "position_mm"), _check_point(target_mm, "target_mm")
    u = _check_point(up, "up")
    fwd = t - p
    if np.linalg.norm(fwd) < 1e-9:
        raise ValueError("area_light: position_mm and target_mm coincide")
    if np.linalg.norm(np.cross(fwd / np.linalg.norm(fwd), u)) < 1e-6 * np.linalg.norm(u):
        raise ValueError("area_light: up is parallel to the direction to the target")
    sz = np.asarray(size_mm, np.float64)
    if sz.shape != (2,) or not np.all(np.isfinite(sz)) or np.any(sz <= 0):
        raise ValueError(f"size_mm must be two positive lengths (width, height), got {np.asarray(size_mm).tolist()}")
    mitsuba = mi()
    # Mitsuba's rectangle spans [-1, 1]^2 in local xy with its normal along local +z; look_at sends +z to
    # the target.
    to_world = (mitsuba.ScalarTransform4f().look_at(origin=p.tolist(), target=t.tolist(), up=u.tolist())
                @ mitsuba.ScalarTransform4f().scale([sz[0] / 2, sz[1] / 2, 1.0]))
    return {"type": "rectangle", "to_world": to_world,
            "emitter": {"type": "area", "radiance": _spectrum(_rgb(radiance, "radiance"))}}


def directional(direction, irradiance) -> dict:
    """Mitsuba ``directional`` emitter (a light at infinity, e.g. the sun without its disc).

    ``direction (3,)`` is the direction the light *travels* (Mitsuba's convention): ``(0, 0, -1)`` lights a
    face looking towards +z from the front. ``irradiance`` (scalar or RGB) is received by a surface facing
    the light.
    """
    d = _check_point(direction, "direction")
    n = np.linalg.norm(d)
    if n < 1e-12:
        raise ValueError("direction must be non-zero")
    return {"type": "directional", "direction": (d / n).tolist(), "irradiance": _spectrum(_rgb(irradiance, "irradiance"))}
