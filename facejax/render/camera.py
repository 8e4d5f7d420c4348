"""Pinhole cameras for rendering faces: intrinsics, look-at extrinsics, projection, rigs, Mitsuba sensors.

Conventions (all geometry in millimetres, like SynthFaceDB):

- **World**: the canonical face frame, x right, y up, z out of the face (the face looks towards +z),
  face centre near the origin, head about 150 mm wide.
- **Camera** (OpenCV): the camera looks down +z, x points right and y down in the image.
  ``world_to_camera`` maps world points to camera points, ``p_cam = R p_world + t``.
- **Pixels**: continuous image coordinates with the origin at the *top-left corner* of the image, u to
  the right and v down; pixel ``(row r, col c)`` covers ``[c, c+1) x [r, r+1)`` and its centre is
  ``(c + 0.5, r + 0.5)``. A centred principal point is ``(W/2, H/2)``. This is Mitsuba's film
  convention, so :func:`project` lands exactly where Mitsuba renders a point. (OpenCV puts pixel
  centres on integers: subtract 0.5 from ``cx, cy`` before handing ``K`` to ``cv2.projectPoints``.)
- ``K = [[fx, s, cx], [0, fy, cy], [0, 0, 1]]`` in pixels; :func:`intrinsics` makes square pixels
  (``fx == fy``, ``s == 0``), which is also all that Mitsuba's ``perspective`` sensor can represent.

Mitsuba's perspective sensor looks down +z of its local frame with +y up and +x to the *left* of the
image (image u grows towards local -x, image v towards local -y; checked against ``sample_ray`` and
against rendered markers in the tests). The OpenCV camera is that frame turned 180 degrees about z, so
``to_world = inverse(world_to_camera) @ diag(-1, -1, 1, 1)``. Its ``principal_point_offset_x/y`` are
fractions of the film width/height by which the optical axis moves *against* the pixel axes:
``cx = W (0.5 - offset_x)``, ``cy = H (0.5 - offset_y)``.

Batching: :func:`project` is pure ``jax.numpy``; ``jax.vmap(project, (0, None))`` projects a batch of
point sets, and ``jax.vmap(project, (None, 0))`` a stack of cameras
(``jax.tree.map(lambda *a: jnp.stack(a), *cams)``). Under ``jit``/``vmap`` only shapes are checked;
value checks (finite, positive focal length, rotation) run on concrete inputs.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float

from facejax import checks

__all__ = ["Camera", "intrinsics", "look_at", "camera", "project", "check_camera", "check_sees",
           "orbit", "rig", "RIGS", "to_mitsuba", "fov_x_deg"]

RIGS = ("thesis", "geometry", "appearance", "frontal")
# Capture defaults: an 85 mm portrait lens on a 36 mm (full-frame) sensor at 700 mm frames about
# 300 mm at the subject, so a 150 mm-wide head fills about half of the image width.
_DISTANCE_MM = 700.0
_FOCAL_MM = 85.0
# Thesis rig (Beeler et al. 2010 style, Fig. 2.1 of the thesis only sketches it): four stereo pairs
# whose centres sit at (azimuth, elevation) in degrees around the face; the two cameras of a pair are
# +-_BASELINE_DEG apart in azimuth (about 180 mm at 700 mm) and the appearance camera sits between them.
_PAIRS = (("left", -40.0, 0.0), ("right", 40.0, 0.0), ("top", 0.0, 25.0), ("bottom", 0.0, -20.0))
_BASELINE_DEG = 7.5
# Below this length a direction counts as zero (eye on target, up parallel to the view direction).
_DEGENERATE = 1e-6
_ORTHO_TOL = 1e-4


class Camera(NamedTuple):
    """A pinhole camera (a pytree of arrays).

    ``K`` (3, 3) intrinsics in pixels (pixel centres at integer + 0.5); ``world_to_camera`` (4, 4)
    rigid extrinsics, OpenCV convention (looks down +z, x right, y down); ``width``, ``height`` the
    image size in pixels."""

    K: Float[Array, "3 3"]
    world_to_camera: Float[Array, "4 4"]
    width: int
    height: int


# ---------------------------------------------------------------------------------------------- checks

def _float(x, name: str, shape: tuple[int, ...]):
    x = jnp.asarray(x)
    if x.shape != shape:
        raise ValueError(f"{name} must have shape {shape}, got {x.shape}")
    if not jnp.issubdtype(x.dtype, jnp.floating):
        x = x.astype(jnp.float32)
    return checks.finite(x, name)


def _size(x, name: str) -> int:
    if not checks.is_concrete(x):
        return x
    if isinstance(x, (bool, np.bool_)) or not float(x).is_integer() or int(x) <= 0:
        raise ValueError(f"{name} must be a positive integer number of pixels, got {x!r}")
    return int(x)


def check_camera(cam: Camera) -> Camera:
    """Validate a :class:`Camera` and return it with float arrays. Raises ValueError on bad shapes,
    non-finite entries, a non-positive focal length, a malformed ``K`` (last row must be ``0 0 1``,
    ``K[1, 0] == 0``), non-rigid extrinsics (rotation not orthonormal with det +1, last row not
    ``0 0 0 1``) or a non-positive image size. Value checks run on concrete inputs only."""
    if not isinstance(cam, Camera):
        raise ValueError(f"expected a Camera, got {type(cam).__name__}")
    K = _float(cam.K, "K", (3, 3))
    w2c = _float(cam.world_to_camera, "world_to_camera", (4, 4))
    width, height = _size(cam.width, "width"), _size(cam.height, "height")
    if checks.is_concrete(K):
        k = np.asarray(K, np.float64)
        if not (k[0, 0] > 0 and k[1, 1] > 0):
            raise ValueError(f"focal lengths must be positive, got fx={k[0, 0]}, fy={k[1, 1]}")
        if not (np.allclose(k[2], [0, 0, 1]) and k[1, 0] == 0):
            raise ValueError(f"K must be upper triangular with last row (0, 0, 1), got {k.tolist()}")
    if checks.is_concrete(w2c):
        m = np.asarray(w2c, np.float64)
        r = m[:3, :3]
        if not np.allclose(m[3], [0, 0, 0, 1]):
            raise ValueError(f"world_to_camera's last row must be (0, 0, 0, 1), got {m[3].tolist()}")
        if not (np.allclose(r @ r.T, np.eye(3), atol=_ORTHO_TOL) and np.linalg.det(r) > 0):
            raise ValueError("world_to_camera must be rigid: its 3x3 block must be a rotation "
                             f"(orthonormal, det +1), got det {np.linalg.det(r):.6g}")
    return Camera(K, w2c, width, height)


# ----------------------------------------------------------------------------------------- construction

def intrinsics(width: int, height: int, fov_deg: float | None = None, focal_mm: float | None = None,
               sensor_mm: float = 36.0, principal_point=None) -> Float[Array, "3 3"]:
    """Square-pixel intrinsics ``K`` (3, 3) for a ``width`` x ``height`` image.

    Give exactly one of ``fov_deg`` (the *horizontal* field of view, across the image width, in
    (0, 180) degrees) or ``focal_mm`` (a lens focal length; ``sensor_mm`` is the sensor *width*, 36 mm
    for full frame): ``fx = fy = width / (2 tan(fov/2)) = width * focal_mm / sensor_mm``.
    ``principal_point`` (cx, cy) in pixels defaults to the image centre ``(width/2, height/2)``."""
    width, height = _size(width, "width"), _size(height, "height")
    if (fov_deg is None) == (focal_mm is None):
        raise ValueError("give exactly one of fov_deg or focal_mm")
    if fov_deg is not None:
        if not (math.isfinite(fov_deg) and 0 < fov_deg < 180):
            raise ValueError(f"fov_deg must be in (0, 180) degrees, got {fov_deg}")
        f = width / (2.0 * math.tan(math.radians(fov_deg) / 2))
    else:
        if not (math.isfinite(focal_mm) and focal_mm > 0):
            raise ValueError(f"focal_mm must be positive, got {focal_mm}")
        if not (math.isfinite(sensor_mm) and sensor_mm > 0):
            raise ValueError(f"sensor_mm must be positive, got {sensor_mm}")
        f = width * focal_mm / sensor_mm
    pp = np.array([width / 2, height / 2] if principal_point is None else principal_point, np.float64)
    if pp.shape != (2,) or not np.all(np.isfinite(pp)):
        raise ValueError(f"principal_point must be a finite (cx, cy) pair in pixels, got {principal_point}")
    cx, cy = pp
    return jnp.array([[f, 0.0, cx], [0.0, f, cy], [0.0, 0.0, 1.0]], jnp.float32)


def look_at(eye, target, up=(0.0, 1.0, 0.0)) -> Float[Array, "4 4"]:
    """OpenCV ``world_to_camera`` (4, 4) for a camera at ``eye`` (3,) looking at ``target`` (3,), mm.

    The camera z axis points from eye to target, image y points along ``-up`` (so world ``up`` is up
    in the image) and x = y x z is image right. Raises ValueError when ``eye == target`` or ``up`` is
    parallel to the view direction (concrete inputs)."""
    eye, target, up = (_float(a, n, (3,)) for a, n in ((eye, "eye"), (target, "target"), (up, "up")))
    fwd = target - eye
    right = jnp.cross(fwd, up)
    if checks.is_concrete(fwd, right):
        if float(jnp.linalg.norm(fwd)) < _DEGENERATE:
            raise ValueError("look_at: eye and target coincide, the view direction is undefined")
        if float(jnp.linalg.norm(right)) < _DEGENERATE * float(jnp.linalg.norm(fwd)) * max(
                float(jnp.linalg.norm(up)), _DEGENERATE):
            raise ValueError("look_at: up is parallel to the view direction (or zero)")
    z = fwd / jnp.linalg.norm(fwd)
    x = right / jnp.linalg.norm(right)
    y = jnp.cross(z, x)                     # = -up projected orthogonal to z: image y points down
    R = jnp.stack([x, y, z])                # rows: camera axes in world coordinates
    t = -R @ eye
    top = jnp.concatenate([R, t[:, None]], axis=1)
    return jnp.concatenate([top, jnp.array([[0.0, 0.0, 0.0, 1.0]], top.dtype)], axis=0)


def camera(width: int, height: int, eye=(0.0, 0.0, _DISTANCE_MM), target=(0.0, 0.0, 0.0),
           up=(0.0, 1.0, 0.0), *, fov_deg: float | None = None, focal_mm: float | None = None,
           sensor_mm: float = 36.0, principal_point=None) -> Camera:
    """A :class:`Camera` at ``eye`` looking at ``target`` (mm); see :func:`intrinsics` and
    :func:`look_at`. With neither ``fov_deg`` nor ``focal_mm`` it uses an 85 mm lens on a 36 mm sensor.
    The default is a frontal portrait camera 700 mm in front of the face."""
    if fov_deg is None and focal_mm is None:
        focal_mm = _FOCAL_MM
    K = intrinsics(width, height, fov_deg=fov_deg, focal_mm=focal_mm, sensor_mm=sensor_mm,
                   principal_point=principal_point)
    return Camera(K, look_at(eye, target, up), int(width), int(height))


# ------------------------------------------------------------------------------------------- projection

def project(points: Float[Array, "n 3"], cam: Camera) -> tuple[Float[Array, "n 2"], Float[Array, " n"],
                                                                Bool[Array, " n"]]:
    """Project world points (n, 3) in mm through ``cam``.

    Returns ``(pixels (n, 2), depth (n,), visible (n,))``: ``pixels`` are (u, v) continuous image
    coordinates (pixel centres at integer + 0.5, see the module docstring), ``depth`` the camera-space z
    in mm, ``visible`` true for points in front of the camera (depth > 0) whose pixel lies inside the
    image, ``0 <= u < width`` and ``0 <= v < height``. Occlusion is *not* considered: a point on the far
    side of the head is "visible" here. Pixels of points at or behind the camera are finite but
    meaningless (a mirrored projection); mask them with ``visible``. Mitsuba also clips points closer
    than the sensor's ``near_clip``."""
    pts = jnp.asarray(points)
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise ValueError(f"points must be an (n, 3) array, got shape {pts.shape}")
    if not jnp.issubdtype(pts.dtype, jnp.floating):
        pts = pts.astype(jnp.float32)
    checks.finite(pts, "points")
    cam = check_camera(cam)
    R, t = cam.world_to_camera[:3, :3], cam.world_to_camera[:3, 3]
    pc = pts @ R.T + t
    z = pc[:, 2]
    # Points on the camera plane would divide by zero: keep the output finite (never NaN) and let
    # `visible` say they are not in view.
    zs = jnp.where(jnp.abs(z) > 1e-12, z, 1e-12)
    h = pc @ cam.K.T
    uv = h[:, :2] / zs[:, None]
    visible = ((z > 0) & (uv[:, 0] >= 0) & (uv[:, 0] < cam.width) & (uv[:, 1] >= 0)
               & (uv[:, 1] < cam.height))
    return uv, z, visible


def check_sees(cam: Camera, points: Float[Array, "n 3"]) -> np.ndarray:
    """Raise ValueError("camera looks away from the subject ...") when none of ``points`` (n, 3), mm, is
    visible in ``cam`` (in front of it and inside the image; occlusion ignored). Returns the (n,) bool
    visibility mask otherwise. The renderer calls this before spending time on an empty image."""
    _, depth, visible = project(points, cam)
    visible = np.asarray(visible)
    if not visible.any():
        n = len(visible)
        where = ("all of them are behind it" if not bool(jnp.any(depth > 0))
                 else f"none falls inside its {int(cam.width)}x{int(cam.height)} image")
        raise ValueError(f"camera looks away from the subject: of {n} points, {where}")
    return visible


# ------------------------------------------------------------------------------------------------- rigs

def _eye(target, distance_mm: float, azimuth_deg: float, elevation_deg: float) -> np.ndarray:
    """A point ``distance_mm`` from ``target`` at the given azimuth (about +y, positive towards +x)
    and elevation (towards +y); (0, 0) is straight in front of the face, on +z."""
    a, e = math.radians(azimuth_deg), math.radians(elevation_deg)
    return np.asarray(target, np.float64) + distance_mm * np.array(
        [math.sin(a) * math.cos(e), math.sin(e), math.cos(a) * math.cos(e)])


def _check_rig_args(distance_mm: float, target) -> np.ndarray:
    if not (math.isfinite(distance_mm) and distance_mm > 0):
        raise ValueError(f"distance_mm must be positive, got {distance_mm}")
    target = np.asarray(target, np.float64)
    if target.shape != (3,) or not np.all(np.isfinite(target)):
        raise ValueError(f"target must be a finite (3,) point, got {target}")
    return target


def orbit(n: int, distance_mm: float = _DISTANCE_MM, *, elevation_deg: float = 0.0,
          span_deg: float = 360.0, width: int = 1024, height: int = 1024, target=(0.0, 0.0, 0.0),
          fov_deg: float | None = None, focal_mm: float | None = None,
          sensor_mm: float = 36.0) -> list[Camera]:
    """``n`` cameras on a horizontal ring around ``target`` (mm), all looking at it, y up.

    With ``span_deg >= 360`` the azimuths are ``360 k / n`` (k = 0..n-1, 0 is frontal); otherwise they
    run evenly from ``-span/2`` to ``+span/2`` inclusive (e.g. ``span_deg=60`` for the +-30 degree range
    in which the thesis's style renders stay realistic). Azimuth turns from +z towards +x."""
    if isinstance(n, bool) or int(n) != n or n < 1:
        raise ValueError(f"n must be a positive integer, got {n!r}")
    target = _check_rig_args(distance_mm, target)
    if not (math.isfinite(elevation_deg) and abs(elevation_deg) < 90):
        raise ValueError(f"elevation_deg must be in (-90, 90), got {elevation_deg}")
    if not (math.isfinite(span_deg) and span_deg >= 0):
        raise ValueError(f"span_deg must be non-negative, got {span_deg}")
    if span_deg >= 360:
        az = [360.0 * k / n for k in range(int(n))]
    else:
        az = list(np.linspace(-span_deg / 2, span_deg / 2, int(n))) if n > 1 else [0.0]
    return [camera(width, height, _eye(target, distance_mm, a, elevation_deg), target, fov_deg=fov_deg,
                   focal_mm=focal_mm, sensor_mm=sensor_mm) for a in az]


def rig(kind: str = "thesis", distance_mm: float = _DISTANCE_MM, *, width: int = 1024, height: int = 1024,
        target=(0.0, 0.0, 0.0), fov_deg: float | None = None, focal_mm: float | None = None,
        sensor_mm: float = 36.0) -> dict[str, Camera]:
    """A named multi-view rig around ``target`` (the face centre, mm), every camera looking at it, y up.

    ``kind``:

    - ``"thesis"``: the static capture rig of thesis Sec. 2.2.1 (Beeler et al. 2010): 12 cameras, four
      stereo pairs of geometry cameras plus one appearance camera in the middle of each pair. The pair
      centres sit at (azimuth, elevation) = left (-40, 0), right (+40, 0), top (0, +25) and bottom
      (0, -20) degrees (azimuth from +z towards +x, so "left" is on the -x side: image-left in a frontal
      view, the subject's right); the two geometry cameras of a pair are +-7.5 degrees apart in azimuth (a ~180 mm
      baseline at 700 mm). The thesis gives no coordinates; these cover the frontal hemisphere the way
      its Fig. 2.1 sketches it. Names: ``"<pair>/geo0"``, ``"<pair>/geo1"`` (-/+ azimuth) and
      ``"<pair>/app"``.
    - ``"geometry"``: the 8 geometry cameras only; ``"appearance"``: the 4 appearance cameras only;
      ``"frontal"``: one camera ``"front"`` on +z.

    All cameras are ``distance_mm`` from ``target`` with the same intrinsics (85 mm on full frame unless
    ``fov_deg`` / ``focal_mm`` is given). Returns an insertion-ordered dict name -> :class:`Camera`."""
    if kind not in RIGS:
        raise ValueError(f"unknown rig kind {kind!r}, expected one of {RIGS}")
    target = _check_rig_args(distance_mm, target)
    views: list[tuple[str, float, float]] = []
    if kind == "frontal":
        views.append(("front", 0.0, 0.0))
    for name, az, el in (_PAIRS if kind != "frontal" else ()):
        if kind in ("thesis", "geometry"):
            views.append((f"{name}/geo0", az - _BASELINE_DEG, el))
            views.append((f"{name}/geo1", az + _BASELINE_DEG, el))
        if kind in ("thesis", "appearance"):
            views.append((f"{name}/app", az, el))
    return {name: camera(width, height, _eye(target, distance_mm, az, el), target, fov_deg=fov_deg,
                         focal_mm=focal_mm, sensor_mm=sensor_mm) for name, az, el in views}


# ---------------------------------------------------------------------------------------------- Mitsuba

# Mitsuba's local camera frame is the OpenCV one turned 180 degrees about z (x left, y up).
_CV_TO_MITSUBA = np.diag([-1.0, -1.0, 1.0, 1.0])
RFILTERS = ("box", "gaussian")
SAMPLERS = ("independent", "stratified", "multijitter", "ldsampler")


def fov_x_deg(cam: Camera) -> float:
    """Horizontal field of view (degrees) across the image width, from ``fx``."""
    fx = float(cam.K[0, 0])
    return math.degrees(2.0 * math.atan(int(cam.width) / (2.0 * fx)))


def to_mitsuba(cam: Camera, spp: int = 16, *, rfilter: str = "box", seed: int = 0,
               sampler: str = "independent", near_clip: float = 1.0, far_clip: float = 1e4,
               pixel_format: str = "rgb", component_format: str = "float32") -> dict:
    """A Mitsuba 3 sensor dict (``perspective`` + ``hdrfilm`` + sampler) that renders exactly what
    :func:`project` predicts: a point lands where ``project`` puts it (tests: centroids of tiny emissive
    markers at 1024^2, 16 spp, agree to about 0.1 px with the independent sampler, 0.04 px stratified).

    ``spp`` samples per pixel (``stratified``/``multijitter`` round it to a square), ``seed`` the
    sampler seed, ``rfilter`` the film's reconstruction filter: ``"box"`` (default; a sample only
    touches its own pixel, so marker centroids agree best and edges stay crisp) or ``"gaussian"``
    (Mitsuba's default, slightly smoother). ``near_clip``/``far_clip`` in mm. Only square pixels without
    skew can be represented (``fx == fy``, ``K[0, 1] == 0``); off-centre principal points become
    ``principal_point_offset_x/y``. Needs the Mitsuba variant set (done here via
    ``facejax.render._mitsuba``)."""
    from facejax.render import _mitsuba

    cam = check_camera(cam)
    if isinstance(spp, bool) or int(spp) != spp or spp < 1:
        raise ValueError(f"spp must be a positive integer, got {spp!r}")
    if rfilter not in RFILTERS:
        raise ValueError(f"rfilter must be one of {RFILTERS}, got {rfilter!r}")
    if sampler not in SAMPLERS:
        raise ValueError(f"sampler must be one of {SAMPLERS}, got {sampler!r}")
    if not (0 < near_clip < far_clip and math.isfinite(far_clip)):
        raise ValueError(f"need 0 < near_clip < far_clip, got {near_clip}, {far_clip}")
    k = np.asarray(cam.K, np.float64)
    width, height = int(cam.width), int(cam.height)
    if abs(k[0, 1]) > 1e-9 * k[0, 0] or abs(k[0, 0] - k[1, 1]) > 1e-6 * k[0, 0]:
        raise ValueError(f"Mitsuba's perspective sensor needs square pixels without skew (fx == fy, "
                         f"skew 0), got fx={k[0, 0]}, fy={k[1, 1]}, skew={k[0, 1]}")
    w2c = np.asarray(cam.world_to_camera, np.float64)
    R, t = w2c[:3, :3], w2c[:3, 3]
    c2w = np.eye(4)
    c2w[:3, :3], c2w[:3, 3] = R.T, -R.T @ t             # exact rigid inverse
    mi = _mitsuba.mi()
    return {
        "type": "perspective",
        "to_world": mi.ScalarTransform4f((c2w @ _CV_TO_MITSUBA).tolist()),
        "fov": fov_x_deg(cam),
        "fov_axis": "x",
        "principal_point_offset_x": 0.5 - k[0, 2] / width,
        "principal_point_offset_y": 0.5 - k[1, 2] / height,
        "near_clip": float(near_clip),
        "far_clip": float(far_clip),
        "film": {"type": "hdrfilm", "width": width, "height": height, "pixel_format": pixel_format,
                 "component_format": component_format, "rfilter": {"type": rfilter}},
        "sampler": {"type": sampler, "sample_count": int(spp), "seed": int(seed)},
    }
