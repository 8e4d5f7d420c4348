"""facejax.synth.contour_landmarks.ibug68_2d_labels on real face models: the moved jaw points project onto
the outline of the face in a rendered image.

The "render" is a depth image by ray casting through every pixel centre (256 x 256, the camera module's
conventions: pixel centres at +0.5) of the very mesh the contour is computed on. The outline is every
place where two 4-neighbouring pixel centres disagree about hitting the face, or hit it at depths more
than 8 mm apart (an occluding contour in front of a farther surface, such as the jaw over the neck); it is
located at the midpoint between the two centres, so to within half a pixel. At 256 px the head is about
130 px wide (1.2 mm per pixel).
"""

from __future__ import annotations

import jax
import numpy as np
import pytest
from scipy.spatial import cKDTree

from facejax.data.synthfaces.model import SYNTHFACES
from facejax.geometry import mesh as gmesh
from facejax.geometry import raycast
from facejax.render import camera
from facejax.synth.contour_landmarks import camera_centre_of, ibug68_2d_labels

SIZE = 256
JUMP_MM = 8.0
EDGE_TOL_PX = 1.0


def _camera(yaw_deg: float) -> camera.Camera:
    a = np.radians(yaw_deg)
    return camera.camera(SIZE, SIZE, eye=700.0 * np.array([np.sin(a), 0.0, np.cos(a)]))


def _outline(verts, faces, cam) -> cKDTree:
    """Outline points (pixels) of the ray-cast depth image of the mesh; a KD-tree over them."""
    K, w2c = np.asarray(cam.K, np.float64), np.asarray(cam.world_to_camera, np.float64)
    u, v = np.meshgrid(np.arange(SIZE) + 0.5, np.arange(SIZE) + 0.5)
    rays = np.stack([u.ravel(), v.ravel(), np.ones(SIZE * SIZE)], 1) @ np.linalg.inv(K).T @ w2c[:3, :3]
    centre = camera_centre_of(cam)
    hits = raycast.cast_rays(np.broadcast_to(centre, rays.shape), rays, gmesh.Mesh(verts, faces))
    depth = np.where(hits.hit, hits.distance, np.inf).reshape(SIZE, SIZE)
    pts = []
    for a, b, off in ((depth[:-1], depth[1:], (0.5, 1.0)), (depth[:, :-1], depth[:, 1:], (1.0, 0.5))):
        inf_a, inf_b = np.isinf(a), np.isinf(b)
        jump = np.abs(np.where(inf_a | inf_b, 0.0, a - np.where(inf_b, 0.0, b)))
        r, c = np.nonzero((inf_a != inf_b) | (jump > JUMP_MM))
        pts.append(np.stack([c + off[0], r + off[1]], 1))
    return cKDTree(np.concatenate(pts))


def _pixels(points, cam):
    return np.asarray(camera.project(points, cam)[0], np.float64)


def _grazing_cos(verts, faces, points, centre):
    """cos(angle between the mesh's interpolated vertex normal and the view ray) at surface points."""
    loc = gmesh.locate(points, gmesh.Mesh(verts, faces))
    vn = np.asarray(gmesh.vertex_normals(np.asarray(verts, np.float32), faces), np.float64)
    n = np.einsum("kc,kcd->kd", loc.bary, vn[np.asarray(faces)[loc.face_ids]])
    ray = points - centre
    return np.einsum("ij,ij->i", n, ray) / np.linalg.norm(n, axis=1) / np.linalg.norm(ray, axis=1)


@pytest.fixture(scope="module")
def synthfaces(ident0):
    mesh = SYNTHFACES.mesh()
    return mesh, np.asarray(SYNTHFACES.surface(ident0, mesh.uv), np.float64)


def _check(fm, ident, mesh, verts, yaw_deg):
    cam = _camera(yaw_deg)
    out = ibug68_2d_labels(fm, ident, None, cam)
    surface, contour, moved, occluded = out["surface"], out["contour"], out["moved"], out["occluded"]
    assert surface.shape == contour.shape == (68, 3)
    np.testing.assert_array_equal(contour[17:], surface[17:])
    np.testing.assert_array_equal(contour[:17][~moved], surface[:17][~moved])
    good = moved & ~occluded
    dist = _outline(verts, mesh.faces, cam).query(_pixels(contour[:17], cam))[0]
    raw = _outline(verts, mesh.faces, cam).query(_pixels(surface[:17], cam))[0]
    assert dist[good].max() <= EDGE_TOL_PX, (dist, moved, occluded)
    assert np.abs(_grazing_cos(verts, mesh.faces, contour[:17][moved], camera_centre_of(cam))).max() < 0.02
    return out, dist, raw


def test_synthfaces_yaw_30_jaw_points_on_the_outline(synthfaces, ident0):
    """Camera 30 degrees to the face's left (+x): the far side of the jaw (x < 0) turns away; its points
    move onto the cheek's outline, to within a pixel; the near side has no contour within reach and keeps
    its surface points."""
    mesh, verts = synthfaces
    out, dist, _ = _check(SYNTHFACES, ident0, mesh, verts, 30.0)
    far = out["surface"][:17, 0] < -10.0
    near = out["surface"][:17, 0] > 10.0
    assert out["moved"][far].all() and not out["moved"][near].any()
    assert not out["occluded"].any()


def test_synthfaces_frontal_chin_is_kept(ident0):
    """Seen frontally from eye height, SynthFaceDB's chin and jaw slope down into the neck without turning
    away from the camera (no contour within 30 mm of surface): every jaw point keeps its surface point.
    (The camera centre given as a (3,) point works as a Camera does.)"""
    out = ibug68_2d_labels(SYNTHFACES, ident0, None, camera_centre_of(_camera(0.0)))
    assert not out["moved"].any()
    np.testing.assert_array_equal(out["contour"], out["surface"])


def test_camera_centre_matches_the_eye():
    eye = np.array([120.0, -30.0, 650.0])
    np.testing.assert_allclose(camera_centre_of(camera.camera(64, 64, eye=eye)), eye, atol=1e-3)


@pytest.mark.slow
@pytest.mark.parametrize("yaw_deg", [0.0, 30.0])
def test_ict_jaw_points_on_the_outline(yaw_deg):
    """The ICT head at 0 and 30 degrees: its jaw's lower edge is an occluding contour over the neck even
    frontally, so most jaw points move down onto it (the surface landmarks lie up to ~2.5 px off the
    outline; the contour points within a pixel). At 30 degrees the near side's upper points (11-16) keep
    theirs: the ear's outline, within reach of point 15, is cut off by the turn-back rule (points 8-9 near
    the chin still move onto the jaw's lower edge)."""
    from facejax.data.ict import facekit
    if not facekit.COMPACT_PATH.is_file():
        pytest.skip("compact ICT model not present")
    from facejax.data.ict.model import ICT
    ident = ICT.sample_identity(jax.random.PRNGKey(0))
    mesh = ICT.mesh()
    verts = np.asarray(ICT.surface(ident, mesh.uv), np.float64)
    out, dist, raw = _check(ICT, ident, mesh, verts, yaw_deg)
    assert out["moved"].sum() >= (12 if yaw_deg == 0 else 5)
    if yaw_deg == 0:
        assert raw[out["moved"]].max() > 2.0         # the test has teeth: the surface points are off it
    else:
        assert not out["moved"][11:].any()
        free = ibug68_2d_labels(ICT, ident, None, _camera(yaw_deg), turn_back_deg=np.inf)
        assert free["moved"][15]                     # without the rule: onto the ear
