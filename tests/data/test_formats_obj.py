"""Tests for facejax.data.formats.read_obj and split_seams on small OBJ texts written here.

Every expected value is written out by hand below (never computed by the code under test), and
every malformed case must raise a ValueError naming the offending path (and line).
"""

from __future__ import annotations

import re

import numpy as np
import pytest

from facejax.data import formats as F


def raises_with_path(path, match=None):
    """ValueError whose message contains ``path`` (and ``match`` if given)."""
    pattern = re.escape(str(path)) + (f"(.|\n)*{match}" if match else "")
    return pytest.raises(ValueError, match=pattern)


# ------------------------------------------------------------------------ the cube

# a unit cube: 8 corners, then (optionally) a 9th vertex that no face uses
CUBE_V = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0],
                   [0, 0, 1], [1, 0, 1], [1, 1, 1], [0, 1, 1]], np.float32)
# vt 1..15; vt 15 has the same value as vt 11, so split_seams must merge them
CUBE_VT = np.array([[0, 0], [0.25, 0], [0.25, 1], [0, 1], [0.5, 0], [0.5, 1], [0.75, 0],
                    [0.75, 1], [1, 0], [1, 1], [0.1, 0.6], [0.2, 0.6], [0.2, 0.7], [0.1, 0.7],
                    [0.1, 0.6]], np.float32)
# 5 quads (the sides and the top) and the bottom as 2 triangles. Vertex 1 takes vt 1 (front)
# and vt 9 (left): the seam of the side band; vertex 5 likewise vt 4 and vt 10.
CUBE_FACES = """\
f 1/1 2/2 6/3 5/4
usemtl side
g band
f 2/2 3/5 7/6 6/3
f 3/5 4/7 8/8 7/6
f 4/7 1/9 5/10 8/8
usemtl cap
o lid
f 5/11 6/12 7/13 8/14
usemtl side
f 1/11 4/14 3/13
f 1/15 3/13 2/12
"""


def cube_text(unused_vertex=True):
    lines = ["# a cube", "mtllib cube.mtl"]
    lines += ["v " + " ".join(repr(float(c)) for c in v) for v in CUBE_V]
    if unused_vertex:
        lines += ["v 9 9 9"]
    lines += ["vt " + " ".join(repr(float(c)) for c in t) for t in CUBE_VT]
    return "\n".join(lines) + "\n" + CUBE_FACES


# by hand: the fans (p0, pk, pk+1) of the polygons above, 0-based
CUBE_TRIS = [[0, 1, 5], [0, 5, 4], [1, 2, 6], [1, 6, 5], [2, 3, 7], [2, 7, 6],
             [3, 0, 4], [3, 4, 7], [4, 5, 6], [4, 6, 7], [0, 3, 2], [0, 2, 1]]
CUBE_TRI_VT = [[1, 2, 3], [1, 3, 4], [2, 5, 6], [2, 6, 3], [5, 7, 8], [5, 8, 6],
               [7, 9, 10], [7, 10, 8], [11, 12, 13], [11, 13, 14], [11, 14, 13], [15, 13, 12]]


def test_read_obj_cube_with_quads_seam_and_materials(tmp_path):
    path = tmp_path / "cube.obj"
    path.write_text(cube_text())
    obj = F.read_obj(path)
    assert obj.verts.dtype == np.float32 and obj.verts.shape == (9, 3)
    np.testing.assert_array_equal(obj.verts[:8], CUBE_V)
    np.testing.assert_array_equal(obj.verts[8], [9, 9, 9])  # unused, still there
    assert obj.faces.dtype == np.int32
    np.testing.assert_array_equal(obj.faces, CUBE_TRIS)
    assert obj.polygon.dtype == np.int32 and obj.sizes.dtype == np.int32
    np.testing.assert_array_equal(obj.polygon, [0, 0, 1, 1, 2, 2, 3, 3, 4, 4, 5, 6])
    np.testing.assert_array_equal(obj.sizes, [4, 4, 4, 4, 4, 3, 3])
    assert obj.corner_uv.dtype == np.float32 and obj.corner_uv.shape == (12, 3, 2)
    np.testing.assert_array_equal(obj.corner_uv, CUBE_VT[np.array(CUBE_TRI_VT) - 1])
    np.testing.assert_array_equal(obj.corner_uv[6, 1], [1, 0])   # vertex 1 across the seam
    np.testing.assert_array_equal(obj.corner_uv[0, 0], [0, 0])   # vertex 1 on the front
    np.testing.assert_array_equal(obj.corner_uv[11, 0], np.float32([0.1, 0.6]))
    assert obj.materials == ("side", "cap")
    assert obj.material.dtype == np.int16
    np.testing.assert_array_equal(obj.material, [-1, -1, 0, 0, 0, 0, 0, 0, 1, 1, 0, 0])
    assert obj.groups == ("band", "lid")
    np.testing.assert_array_equal(obj.group, [-1, -1, 0, 0, 0, 0, 0, 0, 1, 1, 1, 1])


def test_split_seams_on_the_cube(tmp_path):
    path = tmp_path / "cube.obj"
    path.write_text(cube_text())
    obj = F.read_obj(path)
    faces, uv, vertex_of = F.split_seams(obj.faces, obj.corner_uv)
    assert faces.dtype == np.int32 and uv.dtype == np.float32 and vertex_of.dtype == np.int32
    # by hand, per vertex (0-based), its distinct UVs in order of first use; vertex 8 is in no
    # face and is left out; vt 15 equals vt 11, so vertex 0 has 3 UVs, not 4
    uses = {0: [1, 9, 11], 1: [2, 12], 2: [5, 13], 3: [7, 14], 4: [4, 10, 11], 5: [3, 12],
            6: [6, 13], 7: [8, 14]}
    assert len(uv) == len(vertex_of) == 18
    np.testing.assert_array_equal(vertex_of, [v for v, ts in uses.items() for _ in ts])
    np.testing.assert_array_equal(uv, CUBE_VT[[t - 1 for ts in uses.values() for t in ts]])
    # the split mesh reproduces every corner exactly, and maps back to the original vertices
    np.testing.assert_array_equal(uv[faces], CUBE_VT[np.array(CUBE_TRI_VT) - 1])
    np.testing.assert_array_equal(vertex_of[faces], CUBE_TRIS)
    np.testing.assert_array_equal(obj.verts[vertex_of][faces], CUBE_V[np.array(CUBE_TRIS)])
    # corners 0 of triangles 10 and 11 (vt 11 and vt 15) share one split vertex
    assert faces[10, 0] == faces[11, 0] == 2


def test_split_seams_without_seams_is_the_identity():
    faces = np.array([[0, 1, 2], [0, 2, 3]], np.int32)
    uv = np.array([[0, 0], [1, 0], [1, 1], [0, 1]], np.float32)
    corner_uv = uv[faces]
    corner_uv[1, 0, 0] = -0.0  # -0.0 == 0.0: the same UV
    out_faces, out_uv, vertex_of = F.split_seams(faces, corner_uv)
    np.testing.assert_array_equal(out_faces, [[0, 1, 2], [0, 2, 3]])
    np.testing.assert_array_equal(out_uv, [[0, 0], [1, 0], [1, 1], [0, 1]])
    np.testing.assert_array_equal(vertex_of, [0, 1, 2, 3])


def test_split_seams_rejects_bad_input():
    faces = np.array([[0, 1, 2]], np.int32)
    with pytest.raises(ValueError, match="corner_uv of shape"):
        F.split_seams(faces, np.zeros((1, 3, 3), np.float32))
    with pytest.raises(ValueError, match="faces of shape"):
        F.split_seams(faces.astype(np.float32), np.zeros((1, 3, 2), np.float32))
    with pytest.raises(ValueError, match="finite"):
        F.split_seams(faces, np.full((1, 3, 2), np.nan, np.float32))
    with pytest.raises(ValueError, match="non-negative"):
        F.split_seams(-faces, np.zeros((1, 3, 2), np.float32))


# ------------------------------------------------------------- indices and corner layouts

def test_read_obj_negative_indices(tmp_path):
    path = tmp_path / "neg.obj"
    # -1 is the latest v (vt) so far, not the file's last one
    path.write_text("v 0 0 0\nv 1 0 0\nvt 0 0\nvt 0.5 0\nv 1 1 0\nvt 0.5 0.5\n"
                    "f -3/-3 -2/-2 -1/-1\n"
                    "v 0 1 0\nvt 0 0.5\nv 5 5 5\nvt 0.25 0.25\n"
                    "f 1/1 -4/-4 -3/-3 -2/-2\n")
    obj = F.read_obj(path)
    np.testing.assert_array_equal(obj.faces, [[0, 1, 2], [0, 1, 2], [0, 2, 3]])
    np.testing.assert_array_equal(obj.sizes, [3, 4])
    np.testing.assert_array_equal(obj.polygon, [0, 1, 1])
    np.testing.assert_array_equal(obj.corner_uv, np.float32(
        [[[0, 0], [0.5, 0], [0.5, 0.5]], [[0, 0], [0.5, 0], [0.5, 0.5]],
         [[0, 0], [0.5, 0.5], [0, 0.5]]]))
    assert obj.materials == () and (obj.material == -1).all()
    assert obj.groups == () and (obj.group == -1).all()


@pytest.mark.parametrize("corners,uv", [
    ("1 2 3 4", False), ("1/1 2/2 3/3 4/4", True), ("1//1 2//1 3//1 4//1", False),
    ("1/1/1 2/2/1 3/3/1 4/4/1", True),
    ("1/1/1 2/2 3/3/1 4/4", True),   # mixed layouts, each corner with a vt
    ("1//1 2 3/ 4//1", False),       # mixed layouts, none with a vt
])
def test_read_obj_corner_layouts(tmp_path, corners, uv):
    path = tmp_path / "quad.obj"
    path.write_text("v 0 0 0\nv 1 0 0\nv 1 1 0\nv 0 1 0\nvt 0 0\nvt 1 0\nvt 1 1\nvt 0 1\n"
                    f"vn 0 0 1\nf {corners}\n")
    obj = F.read_obj(path)
    np.testing.assert_array_equal(obj.faces, [[0, 1, 2], [0, 2, 3]])
    np.testing.assert_array_equal(obj.sizes, [4])
    if uv:
        np.testing.assert_array_equal(obj.corner_uv, [[[0, 0], [1, 0], [1, 1]],
                                                      [[0, 0], [1, 1], [0, 1]]])
    else:
        assert obj.corner_uv is None


def test_read_obj_polygons_comments_and_continuations(tmp_path):
    path = tmp_path / "poly.obj"
    path.write_text("v 0 0 0\nv 1 0 0 # a comment\nv 2 1 0\nv 1 2 0\n\tv 0 1 0\nvt 0 0 0\n"
                    "f 1 2 3 4 \\\n5\nf 5 4 3  # triangle\n")
    obj = F.read_obj(path)
    np.testing.assert_array_equal(obj.faces, [[0, 1, 2], [0, 2, 3], [0, 3, 4], [4, 3, 2]])
    np.testing.assert_array_equal(obj.polygon, [0, 0, 0, 1])
    np.testing.assert_array_equal(obj.sizes, [5, 3])
    # an error after a continuation names the right line
    path.write_text("v 0 0 0\nv 1 0 0\nf 1 2 \\\n3\nv 1 1\n")
    with raises_with_path(path, "line 5"):
        F.read_obj(path)


# --------------------------------------------------------------------------------- errors

@pytest.mark.parametrize("text,match", [
    ("v 0 0 0\nv 1 0 0\nv 0 1 0\nvt 0 0\nvt 1 0\nf 1/1 2/2 3/3\n", r"line 6: .*`vt` ind.*3"),
    ("v 0 0 0\nv 1 0 0\nv 0 1 0\nvt 0 0\nvt 1 0\nf 1/1 2/2 3/0\n", r"line 6: .*`vt` ind.*0"),
    ("v 0 0 0\nv 1 0 0\nv 0 1 0\nvt 0 0\nf 1/1 2/-1 3/-2\n", r"line 5: .*`vt` ind.*-2"),
    ("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 4\n", r"line 4: .*`v` ind.*4"),
    ("v 0 0 0\nv 1 0 0\nf 1 2 -3\nv 0 1 0\n", r"line 3: .*`v` ind.*-3"),
    ("v 0 0 0\nv 1 0 0\nv 0 1 0\nvt 0\nf 1 2 3\n", r"line 4: expected 2 or 3 numbers .*found 1"),
    ("v 0 0 0\nv 1 0 0\nv 0 1 0\nvt 0 0 0 0\nf 1 2 3\n", r"line 4: expected 2 or 3 .*found 4"),
    ("v 0 0 0\nv 1 0 0\nv 0 1 0\nvt\nf 1 2 3\n", r"line 4: expected 2 or 3 .*found 0"),
    ("v 0 0 0\nv 1 0 0\nv 0 1 0\nvt 0 x\nf 1 2 3\n", r"line 4: expected numbers on a `vt`"),
    ("v 0 0 0\nv 1 0 0\nv 0 1 0\nvt 0.5 inf\nf 1/1 2/1 3/1\n", r"line 4: expected finite u v"),
    ("v 0 0 0\nv 1 nan 0\nv 0 1 0\nf 1 2 3\n", r"line 2: expected finite x y z"),
    ("v 0 0 0\nv 1 0 0\nv 0 1 0\nv 0 -inf 0\nf 1 2 3\n", r"line 4: expected finite x y z"),
    ("v 0 0 0\nv 1 0\nv 0 1 0\nf 1 2 3\n", r"line 2: expected 3 coordinates"),
    ("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2\n", r"line 4: expected a face with at least 3 corners"),
    ("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\nf\n", r"line 5: expected a face with at least 3"),
    ("v 0 0 0\nv 1 0 0\nv 0 1 0\n", "expected faces"),
    ("v 0 0 0\nv 1 0 0\nv 0 1 0\nvt 0 0\nf 1/1 2/1 3/1\nf 3 2 1\n",
     r"line 6: expected a `vt` index on every face corner"),
    ("v 0 0 0\nv 1 0 0\nv 0 1 0\nvt 0 0\nf 1/1 2 3/1\n", r"line 5: expected a `vt` index"),
    ("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 x\n", r"line 4: expected face corners"),
    ("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3.0\n", r"line 4: expected face corners"),
    ("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2/1/1/1 3\n", r"line 4: expected face corners"),
])
def test_read_obj_errors_name_path_and_line(tmp_path, text, match):
    path = tmp_path / "bad.obj"
    path.write_text(text)
    with raises_with_path(path, match):
        F.read_obj(path)


def test_read_obj_missing_file(tmp_path):
    missing = tmp_path / "nope.obj"
    with raises_with_path(missing, "found nothing there"):
        F.read_obj(missing)


# ------------------------------------------------------------------ agreement with read_mesh

# trimesh's texture code warns on the cube's vt (inside read_mesh, not read_obj)
@pytest.mark.filterwarnings("ignore::RuntimeWarning")
def test_read_obj_agrees_with_read_mesh(tmp_path):
    path = tmp_path / "cube.obj"
    path.write_text(cube_text(unused_vertex=False))
    mesh = F.read_mesh(path, triangulate=True)
    obj = F.read_obj(path)
    np.testing.assert_array_equal(mesh.verts, CUBE_V)  # premise: read_mesh accepts it as is
    np.testing.assert_array_equal(obj.verts, mesh.verts)
    np.testing.assert_array_equal(obj.faces, mesh.faces)
    assert mesh.uv is None  # the seam: read_mesh has no per-vertex UV to give
    # polygons, negative indices and two objects, no vt
    other = tmp_path / "mixed.obj"
    other.write_text("o a\nv 0 0 0\nv 1 0 0\nv 1 1 0\nv 0 1 0\nf 1 2 3 4\n"
                     "o b\nv 0 0 1\nv 1 0 1\nf -1 -2 -3 -4 -5\nf 1 5 6\n")
    mesh = F.read_mesh(other, triangulate=True)
    obj = F.read_obj(other)
    np.testing.assert_array_equal(obj.faces, [[0, 1, 2], [0, 2, 3], [5, 4, 3], [5, 3, 2],
                                              [5, 2, 1], [0, 4, 5]])
    np.testing.assert_array_equal(obj.faces, mesh.faces)
    np.testing.assert_array_equal(obj.verts, mesh.verts)
    assert obj.groups == ("a", "b")
    np.testing.assert_array_equal(obj.group, [0, 0, 1, 1, 1, 1])
