"""Cameras: Mitsuba renders of emissive markers land where `project` says (the key test), OpenCV's
projectPoints as an independent projection reference, analytic intrinsics, look-at geometry, rigs,
batching, and input validation."""

import math

import cv2
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy import ndimage

from facejax.render import camera as C

# Marker positions (mm): spread over a face-sized region (~160 x 165 mm) at depths from -60 to +80 mm,
# asymmetric so that a mirrored axis or a swapped u/v cannot match by accident.
MARKERS = np.array([[0, 0, 0], [-60, 40, -20], [55, -45, 30], [-40, -70, 50], [70, 60, -40],
                    [20, 95, 10], [-80, -5, 60], [15, -25, 80], [35, 30, -60]], np.float64)
MARKER_RADIUS_MM = 1.0
# A half-pixel convention slip (the usual bug) moves centroids by 0.5 px along an axis; the measured
# error at 16 spp is ~0.1 px (edge-pixel noise), so 0.25 px catches the bug with margin to spare and is
# inside the 0.5 px the renderer needs.
CENTROID_TOL_PX = 0.25


def _eye(target, dist, az_deg, el_deg):
    """Camera centre ``dist`` mm from ``target`` at azimuth (from +z towards +x) and elevation."""
    a, e = math.radians(az_deg), math.radians(el_deg)
    return np.asarray(target, float) + dist * np.array([math.sin(a) * math.cos(e), math.sin(e),
                                                        math.cos(a) * math.cos(e)])


def _marker_scene(mi, cam, spp):
    scene = {"type": "scene", "integrator": {"type": "path", "max_depth": 1},    # emission only
             "sensor": C.to_mitsuba(cam, spp=spp, seed=3)}
    for i, p in enumerate(MARKERS):
        scene[f"marker{i}"] = {"type": "sphere", "center": p.tolist(), "radius": MARKER_RADIUS_MM,
                               "emitter": {"type": "area", "radiance": {"type": "rgb", "value": 1.0}}}
    return mi.load_dict(scene)


def _centroids(img):
    """Intensity-weighted centroids (u, v) of the connected bright blobs, pixel centres at +0.5."""
    intensity = img.sum(-1)
    labels, n = ndimage.label(intensity > 0)
    idx = np.arange(1, n + 1)
    h, w = intensity.shape
    vv, uu = np.mgrid[0:h, 0:w] + 0.5
    mass = ndimage.sum(intensity, labels, idx)
    return np.stack([ndimage.sum(intensity * uu, labels, idx) / mass,
                     ndimage.sum(intensity * vv, labels, idx) / mass], -1)


CASES = {
    # oblique view, centred principal point, square image
    "centred": dict(width=1024, height=1024, eye=_eye((0, 0, 0), 700, 20, 10)),
    # principal point moved right and up by ~10 % of the image
    "off_centre": dict(width=1024, height=1024, eye=_eye((0, 0, 0), 700, -25, -8),
                       principal_point=(512 + 97.3, 512 - 61.7)),
    # landscape image, wider field of view, off-centre principal point
    "non_square": dict(width=1024, height=640, eye=_eye((0, 0, 0), 650, 10, 15),
                       principal_point=(470.2, 355.9), fov_deg=30.0),
}


@pytest.mark.parametrize("case", list(CASES))
def test_mitsuba_markers_land_where_project_says(case):
    from facejax.render import _mitsuba

    mi = _mitsuba.mi()
    kw = dict(CASES[case])
    cam = C.camera(kw.pop("width"), kw.pop("height"), kw.pop("eye"), **kw)
    img = np.asarray(mi.render(_marker_scene(mi, cam, spp=16)))
    assert img.shape == (cam.height, cam.width, 3)
    found = _centroids(img)
    uv, depth, visible = (np.asarray(a) for a in C.project(MARKERS, cam))
    assert visible.all() and (depth > 0).all()
    assert len(found) == len(MARKERS), f"{len(found)} blobs rendered for {len(MARKERS)} markers"
    # Match each rendered blob to its nearest prediction; a one-to-one match is part of the test.
    dist = np.linalg.norm(found[:, None] - uv[None], axis=-1)
    nearest = dist.argmin(1)
    assert len(set(nearest.tolist())) == len(MARKERS)
    err = dist[np.arange(len(found)), nearest]
    print(f"{case}: centroid error max {err.max():.3f} px, mean {err.mean():.3f} px")
    assert err.max() < CENTROID_TOL_PX, err


def test_project_matches_opencv():
    """Independent reference: cv2.projectPoints, whose pixel centres are on integers (hence -0.5)."""
    cam = C.camera(800, 600, _eye((5, -3, 2), 640, -33, 21), target=(5, -3, 2), fov_deg=35,
                   principal_point=(377.25, 321.5))
    rng = np.random.default_rng(0)
    pts = rng.uniform(-80, 80, (50, 3))
    w2c = np.asarray(cam.world_to_camera, np.float64)
    k = np.asarray(cam.K, np.float64).copy()
    k[:2, 2] -= 0.5
    rvec, _ = cv2.Rodrigues(w2c[:3, :3])
    ref, _ = cv2.projectPoints(pts, rvec, w2c[:3, 3], k, None)
    uv, depth, _ = C.project(pts, cam)
    # float32 projection of ~1e3 px coordinates: 1e-3 px is ~10x the float32 rounding
    np.testing.assert_allclose(np.asarray(uv), ref[:, 0] + 0.5, atol=1e-3)
    np.testing.assert_allclose(np.asarray(depth), pts @ w2c[2, :3] + w2c[2, 3], rtol=1e-5, atol=1e-3)


def test_intrinsics_analytic():
    K = np.asarray(C.intrinsics(100, 60, fov_deg=90.0))
    np.testing.assert_allclose(K, [[50, 0, 50], [0, 50, 30], [0, 0, 1]], rtol=1e-6)
    K = np.asarray(C.intrinsics(1024, 768, focal_mm=85.0, sensor_mm=36.0, principal_point=(500, 400)))
    np.testing.assert_allclose(K, [[1024 * 85 / 36, 0, 500], [0, 1024 * 85 / 36, 400], [0, 0, 1]],
                               rtol=1e-6)
    cam = C.Camera(C.intrinsics(640, 480, fov_deg=50.0), jnp.eye(4), 640, 480)
    assert C.fov_x_deg(cam) == pytest.approx(50.0, rel=1e-6)


def test_look_at_round_trip():
    eye, target = np.array([120.0, 80.0, 600.0]), np.array([3.0, -7.0, 11.0])
    w2c = np.asarray(C.look_at(eye, target), np.float64)
    R, t = w2c[:3, :3], w2c[:3, 3]
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-6)
    assert np.linalg.det(R) == pytest.approx(1.0, abs=1e-6)
    np.testing.assert_allclose(R @ eye + t, 0.0, atol=1e-3)                   # eye -> camera origin
    tc = R @ target + t                                                       # target -> optical axis
    np.testing.assert_allclose(tc[:2], 0.0, atol=1e-3)
    assert tc[2] == pytest.approx(np.linalg.norm(target - eye), rel=1e-6)
    # The target projects onto the principal point; world up is up (smaller v) in the image.
    cam = C.Camera(C.intrinsics(400, 300, fov_deg=40, principal_point=(190.0, 160.0)), w2c, 400, 300)
    uv, _, vis = C.project(np.array([target, target + [0, 10, 0]]), cam)
    uv = np.asarray(uv)
    np.testing.assert_allclose(uv[0], [190.0, 160.0], atol=1e-3)
    assert uv[1, 1] < uv[0, 1] and bool(vis.all())


def test_frontal_camera_axes_follow_opencv():
    """Looking at the face from +z: world +x is image right, world +y image up, depth = distance - z."""
    cam = C.camera(512, 512, eye=(0, 0, 700), fov_deg=30)
    uv, depth, _ = C.project(np.array([[0, 0, 0], [50, 0, 0], [0, 50, 0], [0, 0, 100]], float), cam)
    uv, depth = np.asarray(uv), np.asarray(depth)
    f = 256 / math.tan(math.radians(15))
    np.testing.assert_allclose(uv[1], [256 + f * 50 / 700, 256], atol=1e-3)
    np.testing.assert_allclose(uv[2], [256, 256 - f * 50 / 700], atol=1e-3)
    np.testing.assert_allclose(depth, [700, 700, 700, 600], rtol=1e-6)


def test_points_behind_or_outside_are_not_visible():
    cam = C.camera(256, 256, eye=(0, 0, 700), fov_deg=30)
    pts = np.array([[0, 0, 0], [0, 0, 900], [10, 5, 1400], [0, 0, 700], [400, 0, 0], [0, -400, 0]], float)
    uv, depth, vis = C.project(pts, cam)
    np.testing.assert_array_equal(np.asarray(vis), [True, False, False, False, False, False])
    np.testing.assert_allclose(np.asarray(depth)[:4], [700, -200, -700, 0], atol=1e-3)
    assert np.isfinite(np.asarray(uv)).all()          # a point on the camera plane gives no NaN


def test_image_border_is_half_open():
    """u in [0, W): the left/top edge is inside, the right/bottom edge is outside."""
    cam = C.Camera(jnp.array([[100.0, 0, 50], [0, 100.0, 40], [0, 0, 1]]), jnp.eye(4), 100, 80)
    pts = np.array([[-0.5, 0, 1], [0.5, 0, 1], [0, -0.4, 1], [0, 0.4, 1]])     # u = 0, 100; v = 0, 80
    uv, _, vis = C.project(pts, cam)
    np.testing.assert_allclose(np.asarray(uv), [[0, 40], [100, 40], [50, 0], [50, 80]], atol=1e-5)
    np.testing.assert_array_equal(np.asarray(vis), [True, False, True, False])


def test_thesis_rig_sees_the_face():
    cams = C.rig("thesis", distance_mm=700.0)
    assert len(cams) == 12
    assert sum(n.endswith("/app") for n in cams) == 4 and sum("/geo" in n for n in cams) == 8
    face = np.random.default_rng(1).uniform([-75, -110, -60], [75, 110, 90], (200, 3))   # head-sized
    for name, cam in cams.items():
        R, t = np.asarray(cam.world_to_camera[:3, :3], np.float64), np.asarray(cam.world_to_camera[:3, 3])
        centre = -R.T @ t
        assert np.linalg.norm(centre) == pytest.approx(700.0, rel=1e-5), name
        assert centre[2] > 0, f"{name} is not in the frontal hemisphere"
        uv, depth, vis = C.project(np.zeros((1, 3)), cam)
        assert bool(vis[0]) and float(depth[0]) == pytest.approx(700.0, rel=1e-5)
        np.testing.assert_allclose(np.asarray(uv[0]), [512, 512], atol=1e-2)   # origin on the axis
        assert C.check_sees(cam, face).all(), f"{name} crops the head"
    # Each stereo pair: its two geometry cameras flank the appearance camera, 15 degrees apart.
    for pair in ("left", "right", "top", "bottom"):
        c = [np.asarray(-cams[f"{pair}/{k}"].world_to_camera[:3, :3].T @ cams[f"{pair}/{k}"].world_to_camera[:3, 3])
             for k in ("geo0", "app", "geo1")]
        ang = math.degrees(math.acos(np.dot(c[0], c[2]) / 700.0 ** 2))
        assert ang == pytest.approx(15.0 * math.cos(math.radians(dict(top=25, bottom=-20).get(pair, 0))),
                                    abs=0.1)
        np.testing.assert_allclose(np.linalg.norm(c[0] - c[1]), np.linalg.norm(c[2] - c[1]), rtol=1e-5)
    assert len(C.rig("geometry")) == 8 and len(C.rig("appearance")) == 4 and len(C.rig("frontal")) == 1


def test_orbit_ring():
    cams = C.orbit(6, distance_mm=500.0, elevation_deg=10.0)
    centres = np.array([-np.asarray(c.world_to_camera[:3, :3]).T @ np.asarray(c.world_to_camera[:3, 3])
                        for c in cams])
    np.testing.assert_allclose(centres[:, 1], 500 * math.sin(math.radians(10)), atol=1e-3)
    np.testing.assert_allclose(np.linalg.norm(centres, axis=1), 500.0, rtol=1e-5)
    az = np.degrees(np.arctan2(centres[:, 0], centres[:, 2]))
    np.testing.assert_allclose(np.mod(np.diff(az), 360), 60.0, atol=1e-3)
    for cam in cams:
        assert bool(C.project(np.zeros((1, 3)), cam)[2][0])
    az = [math.degrees(math.atan2(*np.asarray(-c.world_to_camera[:3, :3].T @ c.world_to_camera[:3, 3])[[0, 2]]))
          for c in C.orbit(3, span_deg=60.0)]
    np.testing.assert_allclose(az, [-30, 0, 30], atol=1e-3)


def test_project_batches_and_jits():
    cams = list(C.rig("appearance", width=320, height=240).values())
    stacked = jax.tree.map(lambda *a: jnp.stack([jnp.asarray(x) for x in a]), *cams)
    pts = jnp.asarray(np.random.default_rng(2).uniform(-50, 50, (7, 3)), jnp.float32)
    uv_b, depth_b, vis_b = jax.jit(jax.vmap(C.project, in_axes=(None, 0)))(pts, stacked)
    assert uv_b.shape == (4, 7, 2) and vis_b.shape == (4, 7)
    for i, cam in enumerate(cams):
        uv, depth, vis = C.project(pts, cam)
        np.testing.assert_allclose(uv_b[i], uv, rtol=1e-5, atol=1e-3)
        np.testing.assert_array_equal(vis_b[i], vis)
    batch = jnp.stack([pts, pts + 1.0])
    uv_p = jax.vmap(C.project, in_axes=(0, None))(batch, cams[0])[0]
    np.testing.assert_allclose(uv_p[1], C.project(pts + 1.0, cams[0])[0], rtol=1e-5, atol=1e-3)


def test_to_mitsuba_sensor_dict():
    cam = C.camera(640, 480, eye=(0, 0, 700), fov_deg=40.0, principal_point=(300.0, 264.0))
    d = C.to_mitsuba(cam, spp=8, rfilter="gaussian", seed=5)
    assert d["type"] == "perspective" and d["fov_axis"] == "x"
    assert d["fov"] == pytest.approx(40.0, rel=1e-5)
    assert d["principal_point_offset_x"] == pytest.approx(0.5 - 300 / 640)
    assert d["principal_point_offset_y"] == pytest.approx(0.5 - 264 / 480)
    assert (d["film"]["width"], d["film"]["height"], d["film"]["rfilter"]["type"]) == (640, 480, "gaussian")
    assert (d["sampler"]["sample_count"], d["sampler"]["seed"]) == (8, 5)
    # Mitsuba's local frame: looks down +z, +x is image-left, +y image-up (checked by the render test);
    # for this frontal camera that is world -z, -x and +y, with the origin at the eye.
    m = np.array(d["to_world"].matrix, np.float64)
    np.testing.assert_allclose(m[:3, :3], np.diag([-1.0, 1.0, -1.0]), atol=1e-6)
    np.testing.assert_allclose(m[:3, 3], [0, 0, 700], atol=1e-3)


def test_check_sees_rejects_a_camera_looking_away():
    face = np.random.default_rng(3).uniform(-70, 70, (100, 3))
    away = C.camera(256, 256, eye=(0, 0, 700), target=(0, 0, 1400))
    with pytest.raises(ValueError, match="camera looks away from the subject.*behind"):
        C.check_sees(away, face)
    aside = C.camera(256, 256, eye=(0, 0, 700), target=(600, 0, 700))      # face 90 degrees off-axis
    with pytest.raises(ValueError, match="camera looks away from the subject"):
        C.check_sees(aside, face)
    assert C.check_sees(C.camera(256, 256), face).all()


def test_bad_inputs_raise():
    cam = C.camera(64, 64)
    with pytest.raises(ValueError, match="points must be an"):
        C.project(np.zeros((5, 2)), cam)
    with pytest.raises(ValueError, match="finite"):
        C.project(np.array([[0.0, np.nan, 0.0]]), cam)
    with pytest.raises(ValueError, match="focal lengths must be positive"):
        C.project(np.zeros((1, 3)), cam._replace(K=cam.K.at[0, 0].set(-10.0)))
    with pytest.raises(ValueError, match="finite"):
        C.project(np.zeros((1, 3)), cam._replace(K=cam.K.at[1, 2].set(np.nan)))
    with pytest.raises(ValueError, match="shape"):
        C.project(np.zeros((1, 3)), cam._replace(world_to_camera=jnp.eye(3)))
    with pytest.raises(ValueError, match="rigid"):
        C.project(np.zeros((1, 3)), cam._replace(world_to_camera=jnp.diag(jnp.array([2.0, 1, 1, 1]))))
    with pytest.raises(ValueError, match="positive integer"):
        C.project(np.zeros((1, 3)), cam._replace(width=0))
    with pytest.raises(ValueError, match="exactly one"):
        C.intrinsics(64, 64)
    with pytest.raises(ValueError, match="exactly one"):
        C.intrinsics(64, 64, fov_deg=30, focal_mm=50)
    with pytest.raises(ValueError, match="fov_deg"):
        C.intrinsics(64, 64, fov_deg=180)
    with pytest.raises(ValueError, match="principal_point"):
        C.intrinsics(64, 64, fov_deg=30, principal_point=(1.0, np.nan))
    with pytest.raises(ValueError, match="focal_mm must be positive"):
        C.intrinsics(64, 64, focal_mm=0.0)
    with pytest.raises(ValueError, match="coincide"):
        C.look_at((1, 2, 3), (1, 2, 3))
    with pytest.raises(ValueError, match="parallel"):
        C.look_at((0, 500, 0), (0, 0, 0))
    with pytest.raises(ValueError, match="unknown rig"):
        C.rig("dome")
    with pytest.raises(ValueError, match="distance_mm"):
        C.orbit(4, distance_mm=-1.0)
    with pytest.raises(ValueError, match="square pixels"):
        C.to_mitsuba(cam._replace(K=cam.K.at[1, 1].mul(1.1)))
    with pytest.raises(ValueError, match="spp"):
        C.to_mitsuba(cam, spp=0)
