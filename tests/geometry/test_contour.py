"""Tests for facejax.geometry.contour.jaw_contour on shapes whose occluding contour is known in closed form.

A sphere of radius R seen from a camera at c (|c| = d) has its silhouette where the ray grazes it,
p . (p - c) = 0, i.e. p . c = R^2: the circle in the plane p . c/d = R^2/d of radius R sqrt(1 - R^2/d^2).
A vertical cylinder of radius R seen from (0, y_c, d) has it on the two vertical lines z = R^2/d,
x = +-R sqrt(1 - R^2/d^2), whatever the camera's height. The meshes are fine (edges ~1-2 mm), so the
contour points must match these to about a tenth of a millimetre.
"""

import numpy as np
import pytest
import trimesh

from facejax.geometry.contour import jaw_contour

R, D = 50.0, 700.0
THETA_C = np.degrees(np.arccos(R / D))          # polar angle of the silhouette seen from +z: 85.9 degrees
TOL_MM = 0.15                                   # icosphere-5 edges are ~2.0 mm (chord sagitta ~0.01 mm)


@pytest.fixture(scope="module")
def sphere():
    s = trimesh.creation.icosphere(subdivisions=5, radius=R)
    return np.asarray(s.vertices, np.float64), np.asarray(s.faces, np.int64)


def _on_sphere(theta_deg, phi):
    th = np.radians(theta_deg)
    return R * np.stack([np.sin(th) * np.cos(phi), np.sin(th) * np.sin(phi), np.cos(th) * np.ones_like(phi)], 1)


PHI = np.radians(np.linspace(200.0, 340.0, 17))   # a "jaw": a U of 17 points round the lower half


def _off_cone_mm(p, c):
    """How far (mm, across the ray, at the point's distance) p lies off the sphere's silhouette cone from
    c: the rays at angle arcsin(R/|c|) from the direction to the centre."""
    w = p - c
    cos = np.einsum("ij,j->i", w, -c) / np.linalg.norm(w, axis=1) / np.linalg.norm(c)
    return np.abs(np.arccos(np.clip(cos, -1, 1)) - np.arcsin(R / np.linalg.norm(c))) * np.linalg.norm(w, axis=1)


def _off_plane_mm(p, lm, across, c):
    """Distances (mm) of points p from their section planes: through lm, spanned by lm - c and across."""
    n = np.cross(lm - c, across)
    return np.abs(np.einsum("ij,ij->i", p - lm, n / np.linalg.norm(n, axis=1, keepdims=True)))


def test_sphere_points_near_the_silhouette_move_onto_it(sphere):
    """A U of points at polar angle 75 degrees from a camera on +z: each moves along its meridian (the
    section plane spanned by the view ray and the across-jaw direction contains the camera axis) to the
    silhouette circle, 10.9 degrees = 9.5 mm of arc away."""
    c = np.array([0.0, 0.0, D])
    res = jaw_contour(*sphere, _on_sphere(75.0, PHI), c)
    p = res.points
    assert res.moved.all() and res.facing.all() and not res.occluded.any()
    np.testing.assert_allclose(p, _on_sphere(THETA_C, PHI), atol=TOL_MM)
    np.testing.assert_allclose(np.linalg.norm(p, axis=1), R, atol=0.02)                 # on the surface
    np.testing.assert_allclose(p[:, 2], R * R / D, atol=TOL_MM)                          # silhouette plane
    np.testing.assert_allclose(np.hypot(p[:, 0], p[:, 1]), R * np.sqrt(1 - (R / D) ** 2), atol=TOL_MM)
    assert _off_cone_mm(p, c).max() < 0.03
    cos = np.einsum("ij,ij->i", p / R, p - c) / np.linalg.norm(p - c, axis=1)           # analytic normal
    assert np.abs(cos).max() < 2e-3
    np.testing.assert_allclose(res.arc_mm, np.radians(THETA_C - 75.0) * R, atol=0.1)
    assert len(set(res.direction.tolist())) == 1                                         # all the same way


def test_sphere_landmark_facing_the_camera_is_kept(sphere):
    """At 20 degrees from the camera axis the silhouette is 57.5 mm of arc away: beyond the default reach,
    so the landmarks come back unchanged; with a longer reach the same points do move to the silhouette."""
    c = np.array([0.0, 0.0, D])
    lm = _on_sphere(20.0, PHI)
    res = jaw_contour(*sphere, lm, c)
    assert not res.moved.any() and res.facing.all()
    np.testing.assert_array_equal(res.points, lm)
    np.testing.assert_array_equal(res.arc_mm, 0.0)
    far = jaw_contour(*sphere, lm, c, reach_mm=60.0)
    assert far.moved.all()
    np.testing.assert_allclose(far.points, _on_sphere(THETA_C, PHI), atol=TOL_MM)
    np.testing.assert_allclose(far.arc_mm, np.radians(THETA_C - 20.0) * R, atol=0.2)


def test_sphere_hidden_landmark_moves_forward_to_the_silhouette(sphere):
    """Points beyond the silhouette (polar 100 degrees, back-facing and hidden) move the other way, back
    onto it; the occlusion flag says the input points were hidden, the results are not."""
    c = np.array([0.0, 0.0, D])
    lm = _on_sphere(100.0, PHI)
    res = jaw_contour(*sphere, lm, c)
    assert res.moved.all() and not res.facing.any() and not res.occluded.any()
    np.testing.assert_allclose(res.points, _on_sphere(THETA_C, PHI), atol=TOL_MM)
    np.testing.assert_allclose(res.arc_mm, np.radians(100.0 - THETA_C) * R, atol=0.1)
    front = jaw_contour(*sphere, _on_sphere(75.0, PHI), c)
    assert (res.direction == -front.direction).all()
    assert jaw_contour(*sphere, lm, c, reach_mm=5.0).occluded.all()     # kept: behind the sphere


def test_sphere_yawed_camera_moves_the_far_side_and_keeps_the_near_side(sphere):
    """Camera turned 30 degrees towards +x, a U at polar angle 65 degrees: its far side (x < 0, up to 93
    degrees off the view axis: the first four points are hidden) lies close to the silhouette and moves
    onto it, the hidden points forwards and the visible ones outwards; arcs grow towards the near side, whose
    points (down to 38 degrees off the axis) are out of reach and kept. Moved points satisfy the analytic
    silhouette p . c = R^2 (their section planes miss the sphere's centre here, so they are not at one
    polar angle), and each lies in its section plane."""
    yaw = np.radians(30.0)
    c = D * np.array([np.sin(yaw), 0.0, np.cos(yaw)])
    lm = _on_sphere(65.0, PHI)
    res = jaw_contour(*sphere, lm, c)
    x = lm[:, 0]
    np.testing.assert_array_equal(res.facing, np.arange(17) >= 4)
    np.testing.assert_array_equal(res.moved, np.arange(17) < 12)      # x < 22 mm moves, x > 24 mm is kept
    np.testing.assert_array_equal(res.points[~res.moved], lm[~res.moved])
    p = res.points[res.moved]
    # on the silhouette cone (what the image sees; faces sit ~0.01 mm inside the sphere) and on the circle
    # p . c = R^2 (looser: along the grazing ray a chord error moves the point the most)
    assert _off_cone_mm(p, c).max() < 0.03
    np.testing.assert_allclose(p @ c / D, R * R / D, atol=0.25)
    np.testing.assert_allclose(np.linalg.norm(p, axis=1), R, atol=0.02)
    assert not res.occluded.any()
    front = res.moved & res.facing
    assert (np.diff(res.arc_mm[front]) > 0).all() and (np.diff(res.arc_mm[:4]) < 0).all()
    assert len(set(res.direction[front])) == 1 and (res.direction[:4] == -res.direction[front][0]).all()
    # the section plane is spanned by the view ray and the across-jaw direction, which for a U at constant
    # polar angle is the meridian direction e_theta
    th, ph = np.radians(65.0), PHI[res.moved]
    e_theta = np.stack([np.cos(th) * np.cos(ph), np.cos(th) * np.sin(ph), -np.sin(th) * np.ones_like(ph)], 1)
    assert _off_plane_mm(p, lm[res.moved], e_theta, c).max() < 0.05


def _extrusion(radius, half_height=100.0, n_theta=720, n_y=61):
    """A vertical tube (axis y) with cross-section r = radius(theta) (theta from +z towards +x),
    open at both ends, faces counter-clockwise seen from outside."""
    th = np.linspace(0, 2 * np.pi, n_theta, endpoint=False)
    y = np.linspace(-half_height, half_height, n_y)
    T, Y = np.meshgrid(th, y)                                   # (n_y, n_theta)
    r = radius(T)
    v = np.stack([r * np.sin(T), Y, r * np.cos(T)], -1).reshape(-1, 3)
    idx = np.arange(n_y * n_theta).reshape(n_y, n_theta)
    a, b = idx[:-1], np.roll(idx[:-1], -1, axis=1)
    c, d = idx[1:], np.roll(idx[1:], -1, axis=1)
    f = np.concatenate([np.stack([a, b, d], -1).reshape(-1, 3), np.stack([a, d, c], -1).reshape(-1, 3)])
    return v, f


def _outward(v, f):
    n = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    return (np.einsum("ij,ij->i", n[:, [0, 2]], v[f[:, 0]][:, [0, 2]]) > 0).all()


def test_cylinder_contour_with_a_camera_above():
    """A vertical line of points on a cylinder, 70 degrees round from the camera, and a camera 60 mm above
    the cylinder's middle: the section planes are tilted (they contain the view ray, which is not
    horizontal), yet every point ends on the silhouette line z = R^2/d, x = -R sqrt(1 - R^2/d^2)."""
    rad = 40.0
    v, f = _extrusion(lambda t: np.full_like(t, rad))
    assert _outward(v, f)
    a = np.radians(-70.0)
    y = np.linspace(60.0, -60.0, 17)
    lm = np.stack([rad * np.sin(a) * np.ones_like(y), y, rad * np.cos(a) * np.ones_like(y)], 1)
    c = np.array([0.0, 60.0, D])
    res = jaw_contour(v, f, lm, c)
    assert res.moved.all() and res.facing.all()
    p = res.points
    np.testing.assert_allclose(p[:, 2], rad * rad / D, atol=0.05)
    np.testing.assert_allclose(p[:, 0], -rad * np.sqrt(1 - (rad / D) ** 2), atol=0.05)
    # arcs: round the circle from 70 degrees to arccos(R/d) = 86.7 degrees, longer on tilted planes
    flat = np.radians(np.degrees(np.arccos(rad / D)) - 70.0) * rad
    assert (res.arc_mm >= flat - 0.05).all() and (res.arc_mm < 1.2 * flat).all()
    # the section plane contains the view ray: the contour point projects onto the image line through the
    # landmark's pixel, i.e. p - c, lm - c and the across direction (horizontal here) are coplanar
    across = np.broadcast_to([np.cos(a), 0.0, -np.sin(a)], p.shape)
    assert _off_plane_mm(p, lm, across, c).max() < 0.05


def test_turning_back_stops_the_walk():
    """A cylinder with a ridge (an "ear": a 6 mm Gaussian bump of the radius) between the landmarks and the
    silhouette. The walk round towards the silhouette first climbs the ridge, turning towards the camera:
    by default it stops there and the landmarks are kept; with turn_back_deg=inf it goes on to the ridge's
    own outline, which is not the jaw's (short of the smooth silhouette, and off the cylinder)."""
    rad = 40.0
    ridge = lambda t: rad + 6.0 * np.exp(-0.5 * ((t - np.radians(-80.0)) / np.radians(3.0)) ** 2)  # noqa: E731
    v, f = _extrusion(lambda t: ridge(np.where(t > np.pi, t - 2 * np.pi, t)))
    assert _outward(v, f)
    a = np.radians(-60.0)
    y = np.linspace(40.0, -40.0, 17)
    lm = np.stack([rad * np.sin(a) * np.ones_like(y), y, rad * np.cos(a) * np.ones_like(y)], 1)
    c = np.array([0.0, 0.0, D])
    kept = jaw_contour(v, f, lm, c)
    assert not kept.moved.any()
    free = jaw_contour(v, f, lm, c, turn_back_deg=np.inf)
    assert free.moved.all()
    assert (np.hypot(free.points[:, 0], free.points[:, 2]) > rad + 1.0).all()        # on the ridge
    # without the ridge the same landmarks reach the smooth silhouette
    v0, f0 = _extrusion(lambda t: np.full_like(t, rad))
    assert jaw_contour(v0, f0, lm, c).moved.all()


@pytest.mark.parametrize("kw, match", [
    (dict(landmarks=np.zeros((1, 3))), "landmarks must have shape"),
    (dict(camera_centre=np.array([0.0, np.nan, 1.0])), "camera_centre"),
    (dict(reach_mm=-1.0), "reach_mm"),
    (dict(turn_back_deg=-1.0), "turn_back_deg"),
])
def test_bad_input(sphere, kw, match):
    args = dict(landmarks=_on_sphere(75.0, PHI[:3]), camera_centre=np.array([0.0, 0.0, D]))
    args.update(kw)
    with pytest.raises(ValueError, match=match):
        jaw_contour(*sphere, args.pop("landmarks"), args.pop("camera_centre"), **args)
