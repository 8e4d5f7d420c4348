"""Tests for facejax.geometry.raycast.cast_rays against a naive Möller-Trumbore over every triangle
(written here in numpy), plus misses, distance limits, edges and corners, parallel and grazing rays,
and bad input."""

import numpy as np
import pytest
import trimesh

from facejax.geometry import mesh as M
from facejax.geometry import raycast as rc

# Distances are compared at 1e-9 mm: both sides solve the same 3 x 3 system in float64 on meshes of
# radius <= 50 mm, so they differ by about eps (2e-16) x 50 mm x 1 / |cos incidence|; 1e-9 leaves room
# for incidences down to ~1e-5 rad, far more grazing than any random ray here.
TOL_MM = 1e-9


def _two_spheres():
    """A 50 mm sphere with a 15 mm sphere inside it, off centre: rays from outside cross up to 4 surfaces."""
    a = trimesh.creation.icosphere(subdivisions=2, radius=50.0)
    b = trimesh.creation.icosphere(subdivisions=1, radius=15.0)
    v = np.concatenate([a.vertices, b.vertices + [10.0, -5.0, 3.0]])
    f = np.concatenate([a.faces, b.faces + len(a.vertices)])
    return np.asarray(v, np.float64), np.asarray(f, np.int64)


def _naive(o, d, v, f, max_t=np.inf):
    """Two-sided Möller-Trumbore of every ray (R, 3) against every triangle: (R, F) distances along the
    unit direction, inf where the ray misses the triangle, has t <= 0 or t >= max_t."""
    d = d / np.linalg.norm(d, axis=1, keepdims=True)
    a, b, c = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
    e1, e2 = b - a, c - a                                             # (F, 3)
    p = np.cross(d[:, None], e2[None])                                # (R, F, 3)
    det = np.einsum("fi,rfi->rf", e1, p)
    with np.errstate(divide="ignore", invalid="ignore"):
        s = o[:, None] - a[None]
        u = np.einsum("rfi,rfi->rf", s, p) / det
        q = np.cross(s, e1[None])
        w = np.einsum("ri,rfi->rf", d, q) / det
        t = np.einsum("fi,rfi->rf", e2, q) / det
    ok = (det != 0) & (u >= 0) & (w >= 0) & (u + w <= 1) & (t > 0) & (t < max_t)
    return np.where(ok, t, np.inf)


def _check_against_naive(o, d, v, f, hits, max_t=np.inf):
    T = _naive(o, d, v, f, max_t)
    best = T.min(1)
    ref_hit = np.isfinite(best)
    np.testing.assert_array_equal(hits.hit, ref_hit)
    np.testing.assert_allclose(hits.distance[ref_hit], best[ref_hit], rtol=0, atol=TOL_MM)
    assert np.isinf(hits.distance[~ref_hit]).all() and (hits.face_ids[~ref_hit] == -1).all()
    assert (hits.bary[~ref_hit] == 0).all()
    # the face: the reference's where exactly one triangle is nearest (a ray through an edge or corner
    # may get any of the faces there), and in every case a face that the ray hits at that distance
    with np.errstate(invalid="ignore"):                                # inf - inf on misses
        unique = (np.abs(T - best[:, None]) <= TOL_MM).sum(1) == 1
    assert (hits.face_ids[unique & ref_hit] == T[unique & ref_hit].argmin(1)).all()
    h = np.flatnonzero(ref_hit)
    np.testing.assert_allclose(T[h, hits.face_ids[h]], best[h], rtol=0, atol=TOL_MM)
    # barycentrics: non-negative, sum to 1, and put the point where the ray is at that distance
    assert (hits.bary >= 0).all()
    np.testing.assert_allclose(hits.bary[h].sum(1), 1.0, rtol=0, atol=1e-12)
    corners = v[f[hits.face_ids[h]]]                                  # (H, 3, 3)
    unit = d[h] / np.linalg.norm(d[h], axis=1, keepdims=True)
    np.testing.assert_allclose(np.einsum("hc,hci->hi", hits.bary[h], corners),
                               o[h] + hits.distance[h, None] * unit, rtol=0, atol=TOL_MM)
    return ref_hit


def test_random_rays_match_the_naive_reference():
    v, f = _two_spheres()
    rng = np.random.default_rng(0)
    o = np.concatenate([rng.normal(0, 1, (300, 3)) * 80.0,            # mostly outside, some inside
                        rng.uniform(-5, 5, (100, 3)) + [10.0, -5.0, 3.0]])   # inside the small sphere
    aim = rng.normal(0, 20, o.shape)
    d = aim - o + rng.normal(0, 1, o.shape)                           # roughly at the spheres, some miss
    d[::7] = rng.normal(0, 1, (len(d[::7]), 3))                       # and some anywhere
    hits = rc.cast_rays(o, d, M.Mesh(v, f))
    ref_hit = _check_against_naive(o, d, v, f, hits)
    assert 0.3 < ref_hit.mean() < 0.95                                # both hits and misses are tested
    assert hits.hit.dtype == bool and hits.face_ids.dtype == np.int32
    assert hits.distance.dtype == np.float64 and hits.bary.shape == (len(o), 3)
    # a distance limit keeps only the hits before it (and finds the same ones)
    short = rc.cast_rays(o, d, M.Mesh(v, f), max_distance=60.0)
    _check_against_naive(o, d, v, f, short, max_t=60.0)
    assert short.hit.sum() < hits.hit.sum()


def test_prebuilt_index_and_direction_length_do_not_change_the_result():
    v, f = _two_spheres()
    rng = np.random.default_rng(1)
    o = rng.normal(0, 1, (50, 3)) * 80.0
    d = -o + rng.normal(0, 5, o.shape)
    ref = rc.cast_rays(o, d, M.Mesh(v, f))
    index = M.surface_index(M.Mesh(v, f))
    for got in (rc.cast_rays(o, d, index), rc.cast_rays(o, 7.5 * d, index), rc.cast_rays(o, 1e-3 * d, index)):
        np.testing.assert_array_equal(got.hit, ref.hit)
        np.testing.assert_array_equal(got.face_ids, ref.face_ids)
        np.testing.assert_allclose(got.distance, ref.distance, rtol=1e-13)   # mm, not units of |d|
        np.testing.assert_allclose(got.bary, ref.bary, atol=1e-13)


def _square():
    """The square [0, 10]^2 in the z = 0 plane, two triangles sharing the diagonal (0,0)-(10,10)."""
    v = np.array([[0, 0, 0], [10, 0, 0], [10, 10, 0], [0, 10, 0]], np.float64)
    f = np.array([[0, 1, 2], [0, 2, 3]], np.int64)
    return v, f


def test_misses_distance_limits_back_faces_and_the_origin():
    v, f = _square()
    mesh = M.Mesh(v, f)
    o = np.array([[3, 1, -10], [3, 1, -10], [3, 1, 10], [30, 1, -10], [3, 1, 0], [3, 1, 10], [3, 1, -1e-9]])
    d = np.array([[0, 0, 1], [0, 0, -1], [0, 0, -1], [0, 0, 1], [0, 0, 1], [0, 0, 1], [0, 0, 1]], np.float64)
    got = rc.cast_rays(o, d, mesh)
    # up through the front; away from it; down onto the back (faces are two-sided); beside the square;
    # from a point on it (distance 0 does not count); away from its back; from just under it
    assert got.hit.tolist() == [True, False, True, False, False, False, True]
    np.testing.assert_allclose(got.distance[[0, 2, 6]], [10.0, 10.0, 1e-9], rtol=1e-12)
    assert got.face_ids[0] == 0 and got.face_ids[2] == 0
    np.testing.assert_allclose(got.bary[0], [0.7, 0.2, 0.1], atol=1e-12)
    _check_against_naive(o.astype(float), d, v, f, got)
    # the limit is strict: a hit exactly at max_distance is a miss, just inside it a hit
    assert not rc.cast_rays(o[:1], d[:1], mesh, max_distance=10.0).hit[0]
    assert rc.cast_rays(o[:1], d[:1], mesh, max_distance=10.0 + 1e-9).hit[0]
    assert not rc.cast_rays(o[:1], d[:1], mesh, max_distance=5.0).hit[0]


def test_edges_and_corners_hit_one_of_their_faces():
    v, f = _square()
    # through the shared diagonal, two corners, the rim (from below), the rim (from above)
    o = np.array([[5, 5, -4], [0, 0, -4], [10, 10, -4], [5, 0, -4], [0, 5, 4]], np.float64)
    d = np.tile([0.0, 0.0, 1.0], (len(o), 1)) * np.array([[1], [1], [1], [1], [-1]])
    got = rc.cast_rays(o, d, M.Mesh(v, f))
    assert got.hit.all()
    np.testing.assert_allclose(got.distance, 4.0, rtol=1e-12)
    assert (got.bary.min(1) <= 1e-12).all()                           # the point is on the face's border
    _check_against_naive(o, d, v, f, got)


def test_parallel_and_grazing_rays():
    v, f = _square()
    mesh = M.Mesh(v, f)
    # in the plane of the square and parallel to it above: no hit (a face is not hit edge-on)
    o = np.array([[-5, 3, 0], [-5, 3, 1], [3, -5, 0]], np.float64)
    d = np.array([[1, 0, 0], [1, 0, 0], [0.3, 1, 0]], np.float64)
    assert not rc.cast_rays(o, d, mesh).hit.any()
    # grazing: descending at 1e-3 rad towards the square, hitting it 5 mm past its edge
    angle = 1e-3
    o = np.array([[-5.0, 4.0, 10.0 * np.sin(angle)]])
    d = np.array([[np.cos(angle), 0.0, -np.sin(angle)]])
    got = rc.cast_rays(o, d, mesh)
    assert got.hit[0] and got.face_ids[0] in (0, 1)
    np.testing.assert_allclose(got.distance[0], 10.0, rtol=0, atol=TOL_MM)   # it descends 10 mm along d
    np.testing.assert_allclose(o[0] + got.distance[0] * d[0], [10 * np.cos(angle) - 5.0, 4.0, 0.0], atol=TOL_MM)
    _check_against_naive(o, d, v, f, got)


def test_no_rays_and_bad_input():
    v, f = _square()
    mesh = M.Mesh(v, f)
    empty = rc.cast_rays(np.zeros((0, 3)), np.zeros((0, 3)), mesh)
    assert empty.hit.shape == (0,) and empty.bary.shape == (0, 3)
    o, d = np.zeros((2, 3)), np.ones((2, 3))
    cases = [
        ((np.zeros((2, 2)), d, mesh, {}), "origins must have shape"),
        ((o, np.ones(3), mesh, {}), "directions must have shape"),
        ((o, np.ones((3, 3)), mesh, {}), "same number of rays"),
        ((np.array([[0, 0, np.nan], [0, 0, 0]]), d, mesh, {}), "origins must be finite"),
        ((o, np.array([[1.0, 0, 0], [0, 0, 0]]), mesh, {}), "ray 1 has a zero direction"),
        ((o.astype(complex), d, mesh, {}), "real numbers"),
        ((o, d, mesh, {"max_distance": 0.0}), "max_distance"),
        ((o, d, mesh, {"max_distance": np.nan}), "max_distance"),
        ((o, d, (v, f), {}), "Mesh or a SurfaceIndex"),
    ]
    for (a, b, target, kw), match in cases:
        with pytest.raises(ValueError, match=match):
            rc.cast_rays(a, b, target, **kw)
