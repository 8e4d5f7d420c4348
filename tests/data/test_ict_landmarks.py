"""ICT-FaceKit landmark layouts (facejax.data.ict.landmarks): ibug68 as the upstream vertices, studio89 in
SynthFaceDB's order and groups, on the face part's surface, mirror-symmetric, in anatomical order, and still
in order when the face moves."""


import numpy as np
import pytest

from facejax.data.ict import facekit
from facejax.data.ict import landmarks as L
from facejax.data.synthfaces.landmarks import regions as sf_regions
from facejax.geometry import mesh as gmesh

pytestmark = pytest.mark.skipif(not facekit.COMPACT_PATH.is_file(), reason="compact ICT model not present")

FACE_LO, FACE_HI = facekit.PARTS["face"]
RE, LE, NOSE, MOUTH = 11, 33, 55, 67       # first index of each studio89 group after the jaw


@pytest.fixture(scope="module")
def kit():
    return facekit.load()


@pytest.fixture(scope="module")
def s89(kit):
    return L.studio89(kit)


@pytest.fixture(scope="module")
def xyz(kit, s89):
    return L.xyz_of(kit, *s89)


def _mirror_perm():
    """studio89 index -> index of its mirror image (x -> -x)."""
    m = np.arange(89)
    m[:11] = np.arange(10, -1, -1)                                  # jaw
    m[RE:RE + 22], m[LE:LE + 22] = np.arange(LE, LE + 22), np.arange(RE, RE + 22)
    m[NOSE + 5], m[NOSE + 6] = NOSE + 6, NOSE + 5                      # alae
    m[NOSE + 7:NOSE + 12] = np.arange(NOSE + 11, NOSE + 6, -1)          # nostrils
    m[MOUTH:MOUTH + 7] = np.arange(MOUTH + 6, MOUTH - 1, -1)            # outer upper
    m[MOUTH + 7:MOUTH + 12] = np.arange(MOUTH + 11, MOUTH + 6, -1)      # outer lower
    m[MOUTH + 12:MOUTH + 17] = np.arange(MOUTH + 16, MOUTH + 11, -1)    # inner corners and upper
    m[MOUTH + 17:MOUTH + 20] = np.arange(MOUTH + 19, MOUTH + 16, -1)    # inner lower
    assert sorted(m) == list(range(89)) and (m[m] == np.arange(89)).all()
    return m


def _ibug_mirror():
    m = np.arange(68)
    m[0:17] = np.arange(16, -1, -1)
    m[17:27] = np.arange(26, 16, -1)
    m[31:36] = np.arange(35, 30, -1)
    m[[36, 37, 38, 39, 40, 41]], m[[45, 44, 43, 42, 47, 46]] = [45, 44, 43, 42, 47, 46], [36, 37, 38, 39, 40, 41]
    m[48:55] = np.arange(54, 47, -1)
    m[55:60] = np.arange(59, 54, -1)
    m[60:65] = np.arange(64, 59, -1)
    m[65:68] = np.arange(67, 64, -1)
    assert (m[m] == np.arange(68)).all()
    return m


def test_sizes_types_and_weights(kit, s89):
    ib = L.ibug68(kit)
    for p, n in ((ib, 68), (s89, 89)):
        assert p.face_ids.shape == (n,) and p.face_ids.dtype == np.int32
        assert p.bary.shape == (n, 3) and p.bary.dtype == np.float64
        np.testing.assert_allclose(p.bary.sum(1), 1.0, atol=1e-9)
        assert (p.bary >= -1e-9).all()                                  # inside its triangle, not beyond
    assert set(L.LAYOUTS) == {"ibug68", "studio89"}
    np.testing.assert_array_equal(L.layout(kit, "studio89").face_ids, s89.face_ids)
    with pytest.raises(ValueError, match="unknown landmark layout"):
        L.layout(kit, "dlib5")
    with pytest.raises(ValueError, match="unknown pupil"):
        L.studio89(kit, pupil="sclera")


def test_groups_are_synthfaces_and_partition_each_layout():
    for name, n, inside in (("ibug68", 68, 51), ("studio89", 89, 78)):
        g = L.GROUPS[name]
        ref = sf_regions(name)
        assert set(g) == set(ref) == {"right_eye", "left_eye", "nose", "mouth", "outside"}
        for k in g:
            np.testing.assert_array_equal(g[k], ref[k])
        allidx = np.concatenate(list(g.values()))
        assert sorted(allidx) == list(range(n))                         # disjoint and covering
        assert n - len(g["outside"]) == inside
    g = L.GROUPS["studio89"]
    np.testing.assert_array_equal(g["outside"], np.arange(11))
    np.testing.assert_array_equal(g["right_eye"], np.arange(RE, RE + 22))
    np.testing.assert_array_equal(g["left_eye"], np.arange(LE, LE + 22))
    np.testing.assert_array_equal(g["nose"], np.arange(NOSE, NOSE + 12))
    np.testing.assert_array_equal(g["mouth"], np.arange(MOUTH, MOUTH + 22))


def test_ibug68_is_exactly_the_upstream_vertices(kit):
    ib = L.ibug68(kit)
    corner = ib.bary.argmax(1)
    np.testing.assert_array_equal(ib.bary.max(1), 1.0)
    np.testing.assert_array_equal(kit.faces[ib.face_ids, corner], kit.landmarks)
    np.testing.assert_array_equal(L.xyz_of(kit, *ib), kit.neutral[kit.landmarks])
    # and under an expression too (exactly the vertex, whatever the deformation)
    v = kit.neutral + kit.expression[kit.expression_names.index("jawOpen")]
    np.testing.assert_array_equal(L.xyz_of(kit, *ib, verts=v), v[kit.landmarks])
    np.testing.assert_array_equal(L.uv_of(kit, *ib), kit.corner_uv[ib.face_ids, corner])


def test_studio89_reuses_the_upstream_vertices_where_synthfaces_shares_points(kit, s89, xyz):
    lm = kit.neutral[kit.landmarks]
    same = {0: 0, 5: 8, 10: 16, RE: 17, RE + 6: 21, LE: 26, LE + 6: 22, RE + 7: 39, RE + 13: 36, LE + 7: 42,
            LE + 13: 45, NOSE: 27, NOSE + 4: 30, MOUTH: 48, MOUTH + 6: 54, MOUTH + 12: 60, MOUTH + 16: 64}
    same.update({NOSE + 7 + k: 31 + k for k in range(5)})
    for s, i in same.items():
        np.testing.assert_allclose(xyz[s], lm[i], atol=1e-6, err_msg=f"studio89 {s} vs ibug {i}")


def test_every_point_lies_on_the_face_part(kit, s89, xyz):
    tri = kit.faces[s89.face_ids]
    assert ((tri >= FACE_LO) & (tri < FACE_HI)).all()                  # face-part triangles
    face = facekit.part_faces(kit, "face")
    loc = gmesh.locate(xyz, gmesh.Mesh(kit.neutral[:FACE_HI], face))
    assert loc.distance.max() < 1e-6
    uv = L.uv_of(kit, *s89)
    assert ((uv >= 0) & (uv <= 1)).all()                               # in the face texture's tile


def test_uv_points_name_one_place(kit, s89, xyz):
    """Every face-part triangle whose UV holds a landmark's UV gives the same 3-D point: the UV points
    can stand for the landmarks in a model that looks UV up on the mesh."""
    lo, hi = facekit.PARTS["face"]
    ids = np.flatnonzero(((kit.faces >= lo) & (kit.faces < hi)).all(1))
    uv = kit.corner_uv[ids].astype(np.float64)                         # (T, 3, 2)
    a, b, c = uv[:, 0], uv[:, 1], uv[:, 2]
    det = (b - a)[:, 0] * (c - a)[:, 1] - (b - a)[:, 1] * (c - a)[:, 0]
    ok = np.abs(det) > 1e-14
    for q, p in zip(L.uv_of(kit, *s89), xyz):
        w1 = ((q - a)[:, 0] * (c - a)[:, 1] - (q - a)[:, 1] * (c - a)[:, 0]) / np.where(ok, det, 1)
        w2 = ((b - a)[:, 0] * (q - a)[:, 1] - (b - a)[:, 1] * (q - a)[:, 0]) / np.where(ok, det, 1)
        w = np.stack([1 - w1 - w2, w1, w2], 1)
        inside = ok & (w >= -1e-7).all(1)
        assert inside.any()
        pts = np.einsum("tk,tkd->td", w[inside], kit.neutral[kit.faces[ids[inside]]])
        assert np.abs(pts - p).max() < 1e-3


def test_left_right_mirror_symmetry(kit, s89, xyz):
    # the neutral is mirror-symmetric (to 0.06 mm), so the layout must be too
    m = _mirror_perm()
    err = np.linalg.norm(xyz * [-1, 1, 1] - xyz[m], axis=1)
    assert err.max() < 0.1, (err.argmax(), err.max())
    # the groups swap: right eye <-> left eye, the others map onto themselves
    g = L.GROUPS["studio89"]
    np.testing.assert_array_equal(np.sort(m[g["right_eye"]]), g["left_eye"])
    for k in ("nose", "mouth", "outside"):
        np.testing.assert_array_equal(np.sort(m[g[k]]), g[k])
    assert (xyz[g["right_eye"], 0] < 0).all() and (xyz[g["left_eye"], 0] > 0).all()
    mid = [5, NOSE, NOSE + 1, NOSE + 2, NOSE + 3, NOSE + 4, NOSE + 9, MOUTH + 3, MOUTH + 9, MOUTH + 14,
           MOUTH + 18, MOUTH + 20, MOUTH + 21]
    np.testing.assert_array_equal(m[mid], mid)
    assert np.abs(xyz[mid, 0]).max() < 1e-3
    ib = L.xyz_of(kit, *L.ibug68(kit))
    assert np.linalg.norm(ib * [-1, 1, 1] - ib[_ibug_mirror()], axis=1).max() < 0.1


def _eye(xyz, base):
    return {"brow": xyz[base:base + 7], "upper": xyz[base + 7:base + 14], "lower": xyz[base + 14:base + 19],
            "pupil": xyz[base + 19], "crease": xyz[base + 20:base + 22]}


def test_anatomical_order(xyz):
    for base, s in ((RE, -1), (LE, 1)):
        e = _eye(xyz, base)
        up, low = e["upper"], e["lower"]
        # corners first and last, inner to outer, evenly in x
        assert (np.diff(s * up[:, 0]) > 0).all() and (np.diff(s * low[:, 0]) > 0).all()
        np.testing.assert_allclose(up[1:-1, 0], low[:, 0], atol=1e-9)   # lower lid at the upper lid's x
        gap = up[1:-1, 1] - low[:, 1]
        assert (gap > 2.0).all() and gap[2] > 8.0                       # open eye, widest in the middle
        assert e["brow"][:, 1].min() > up[:, 1].max() + 8.0             # brows above the eye
        assert (np.diff(s * e["brow"][:, 0]) < 0).all()                 # brow outer to inner
        # lid crease: above the upper lid, well below the brow
        for c in e["crease"]:
            lid_y = np.interp(s * c[0], s * up[:, 0], up[:, 1])
            assert lid_y + 1.5 < c[1] < lid_y + 8.0
        p = e["pupil"]
        assert low[:, 1].min() < p[1] <= up[:, 1].max() + 1e-6
    jaw = xyz[:11]
    mouth = xyz[MOUTH:MOUTH + 22]
    assert (jaw[3:8, 1] < mouth[:, 1].min()).all()                      # jaw below the mouth
    assert np.argmin(jaw[:, 1]) == 5 and (np.diff(jaw[:, 0]) > 0).all()
    outer_up, outer_low = mouth[0:7], mouth[7:12]
    inner_up, inner_low = mouth[12:17], mouth[17:20]
    assert (np.diff(outer_up[:, 0]) > 0).all() and (np.diff(outer_low[:, 0]) < 0).all()
    assert (np.diff(inner_up[:, 0]) > 0).all() and (np.diff(inner_low[:, 0]) < 0).all()
    ou = lambda x: np.interp(x, outer_up[:, 0], outer_up[:, 1])
    ol_pts = np.r_[outer_up[[0]], outer_low[::-1], outer_up[[-1]]]
    ol = lambda x: np.interp(x, ol_pts[:, 0], ol_pts[:, 1])
    for p in np.r_[inner_up[1:-1], inner_low]:                          # inner lips between the outer ones
        assert ol(p[0]) + 3.0 < p[1] < ou(p[0]) - 3.0
    il = lambda x: np.interp(x, inner_low[::-1, 0], inner_low[::-1, 1])
    for p in inner_up[1:-1]:
        assert p[1] >= il(p[0]) - 0.1                                   # closed mouth: lips in contact
    nose = xyz[NOSE:NOSE + 12]
    assert (np.diff(nose[:5, 1]) < 0).all()                             # bridge top to tip
    assert nose[4, 2] == nose[:, 2].max()                               # the tip is the front-most
    philtrum, sulcus = mouth[20], mouth[21]
    assert outer_up[3, 1] < philtrum[1] < nose[9, 1]                    # between the lip and the nose base
    assert jaw[5, 1] < sulcus[1] < outer_low[2, 1]                      # between the chin and the lower lip
    assert sulcus[2] < outer_low[2, 2] - 3.0                            # a groove behind the lower lip
    ala = nose[5:7]
    assert (np.abs(ala[:, 0]) > np.abs(nose[7:12, 0]).max()).all()      # wider than the nostrils
    assert (ala[:, 1] > nose[7:12, 1].max()).all() and (ala[:, 1] < nose[4, 1]).all()


def test_layout_follows_the_face_when_it_moves(kit, s89, xyz):
    """The points are skin points: under jawOpen the inner lips part (the upper contact line stays on the
    upper lip), under eyeBlink the lid points close on their own side only."""
    e = lambda name: kit.neutral + kit.expression[kit.expression_names.index(name)]
    op = L.xyz_of(kit, *s89, verts=e("jawOpen"))
    up, low = op[MOUTH + 13:MOUTH + 16], op[MOUTH + 17:MOUTH + 20][::-1]
    assert (up[:, 1] - low[:, 1] > 10.0).all()
    np.testing.assert_allclose(op[MOUTH + 13:MOUTH + 16], xyz[MOUTH + 13:MOUTH + 16], atol=6.0)
    assert op[5, 1] < xyz[5, 1] - 10.0                                  # the chin drops
    for name, base, other in (("eyeBlink_L", LE, RE), ("eyeBlink_R", RE, LE)):
        bl = L.xyz_of(kit, *s89, verts=e(name))
        gap = bl[base + 8:base + 13, 1] - bl[base + 14:base + 19, 1]
        assert np.abs(gap).max() < 2.0, (name, gap)                     # closed
        np.testing.assert_allclose(bl[other:other + 22], xyz[other:other + 22], atol=0.05)   # the other eye stays


def test_iris_pupil(kit, s89, xyz):
    ir = L.studio89(kit, pupil="iris")
    pup = [RE + 19, LE + 19]
    others = np.setdiff1d(np.arange(89), pup)
    np.testing.assert_array_equal(ir.face_ids[others], s89.face_ids[others])
    for side, i in zip(("right", "left"), pup):
        lo, hi = facekit.PARTS[f"iris_{side}"]
        assert ((kit.faces[ir.face_ids[i]] >= lo) & (kit.faces[ir.face_ids[i]] < hi)).all()
    p = L.xyz_of(kit, *ir)[pup]
    np.testing.assert_allclose(p[0] * [-1, 1, 1], p[1], atol=0.05)
    for q, base in zip(p, (RE, LE)):
        e = _eye(xyz, base)
        up, low = e["upper"], e["lower"]
        x0, x1 = sorted((up[0, 0], up[-1, 0]))
        assert x0 + 8 < q[0] < x1 - 8                                  # inside the opening, seen from the front
        assert low[2, 1] + 2 < q[1] < up[3, 1] - 2
        assert q[2] > kit.neutral[slice(*facekit.PARTS[f"eyeball_{'right' if base == RE else 'left'}"]), 2].max() - 3


def test_deterministic_and_cached(kit, s89):
    # speed is a benchmark's business: here only that a rebuild gives the same points and a second
    # call is served from the cache (no new entry) as a copy
    L._CACHE.clear()
    a = L.studio89(kit)
    n_cached = len(L._CACHE)
    assert n_cached >= 1
    np.testing.assert_array_equal(a.face_ids, s89.face_ids)
    np.testing.assert_array_equal(a.bary, s89.bary)
    a.bary[:] = 0                                                      # a copy: the cache stays intact
    b = L.studio89(kit)
    assert len(L._CACHE) == n_cached
    np.testing.assert_array_equal(b.bary, s89.bary)
