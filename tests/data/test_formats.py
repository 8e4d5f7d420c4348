"""Tests for facejax.data.formats: every loader on tiny files written here in its layout.

Reference files are written by the naive writers below (never by the code under test), and
every malformed case must raise a ValueError naming the offending path.
"""

from __future__ import annotations

import re
import tempfile
import warnings
from pathlib import Path

import cv2
import numpy as np
import pytest
import trimesh
from hypothesis import given, settings
from hypothesis import strategies as st

from facejax.data import formats as F

# Two triangles over four corners of a unit square, plus vertex 4 sitting exactly on vertex 0
# and vertex 5 on vertex 1: trimesh's default processing would merge them.
VERTS = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0], [0, 0, 0], [1, 0, 0]], np.float32)
VERTS[2, 2] = 0.1  # a non-dyadic value, so decimal formatting is exercised
FACES = np.array([[0, 1, 2], [4, 2, 3], [5, 2, 4]], np.int32)


# ------------------------------------------------------------------------ naive writers

def obj_text(verts, faces, extra=""):
    lines = ["v " + " ".join(repr(float(c)) for c in v) for v in verts]
    lines += ["f " + " ".join(str(i + 1) for i in f) for f in faces]
    return "\n".join(lines) + "\n" + extra


def ply_ascii(verts, faces, props=(), extra_cols=None):
    head = ["ply", "format ascii 1.0", "comment written by the test",
            f"element vertex {len(verts)}", "property float x", "property float y",
            "property float z", *[f"property {t} {n}" for t, n in props],
            f"element face {len(faces)}", "property list uchar int vertex_indices", "end_header"]
    rows = []
    for k, v in enumerate(verts):
        cols = [repr(float(c)) for c in v]
        if extra_cols is not None:
            cols += [str(c) for c in extra_cols[k]]
        rows.append(" ".join(cols))
    rows += [" ".join(map(str, [len(f), *f])) for f in faces]
    return "\n".join(head + rows) + "\n"


def ply_binary(verts, faces):
    head = (f"ply\nformat binary_little_endian 1.0\nelement vertex {len(verts)}\n"
            "property float x\nproperty float y\nproperty float z\n"
            f"element face {len(faces)}\nproperty list uchar int vertex_indices\nend_header\n")
    fdata = np.zeros(len(faces), [("n", "u1"), ("i", "<i4", (3,))])
    fdata["n"], fdata["i"] = 3, faces
    return head.encode() + np.asarray(verts, "<f4").tobytes() + fdata.tobytes()


def pts_text(pts, header="version: 1\nn_points:  {n}\n{{\n"):
    return header.format(n=len(pts)) + "".join(f"{x!r} {y!r}\n" for x, y in pts.tolist()) + "}\n"


def raises_with_path(path, match=None):
    """ValueError whose message contains ``path`` (and ``match`` if given)."""
    pattern = re.escape(str(path)) + (f"(.|\n)*{match}" if match else "")
    return pytest.raises(ValueError, match=pattern)


# ------------------------------------------------------------------------------- meshes

def test_premise_trimesh_default_merges_duplicates(tmp_path):
    # guards the duplicate-vertex tests below: without process=False the case would be merged
    path = tmp_path / "m.obj"
    path.write_text(obj_text(VERTS, FACES))
    assert len(trimesh.load(str(path)).vertices) < len(VERTS)


@pytest.mark.parametrize("kind", ["obj", "ply_ascii", "ply_binary"])
def test_read_mesh_keeps_order_and_duplicates(tmp_path, kind):
    path = tmp_path / ("m.obj" if kind == "obj" else "m.ply")
    if kind == "obj":
        path.write_text(obj_text(VERTS, FACES))
    elif kind == "ply_ascii":
        path.write_text(ply_ascii(VERTS, FACES))
    else:
        path.write_bytes(ply_binary(VERTS, FACES))
    mesh = F.read_mesh(path)
    assert mesh.verts.dtype == np.float32 and mesh.faces.dtype == np.int32
    np.testing.assert_array_equal(mesh.verts, VERTS)
    np.testing.assert_array_equal(mesh.faces, FACES)
    assert mesh.uv is None and mesh.vertex_colors is None


def test_read_obj_negative_indices_and_unused_vertex(tmp_path):
    path = tmp_path / "m.obj"
    # vertex 3 is referenced by no face and must survive; -1 is the latest vertex so far
    path.write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nf -3 -2 -1\nv 7 7 7\n")
    mesh = F.read_mesh(path)
    np.testing.assert_array_equal(mesh.verts[3], [7, 7, 7])
    np.testing.assert_array_equal(mesh.faces, [[0, 1, 2]])


@pytest.mark.parametrize("materials", ["", "usemtl x\n"])
def test_read_obj_several_objects(tmp_path, materials):
    path = tmp_path / "two.obj"
    path.write_text(f"o a\nv 0 0 0\nv 1 0 0\nv 0 1 0\n{materials}f 1 2 3\no b\nv 0 0 1\n"
                    f"{materials.replace('x', 'y')}f 1 2 4\n")
    mesh = F.read_mesh(path)
    np.testing.assert_array_equal(mesh.verts, [[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]])
    np.testing.assert_array_equal(mesh.faces, [[0, 1, 2], [0, 1, 3]])


def test_obj_uv_and_colors(tmp_path):
    uv = np.array([[0.1, 0.2], [0.3, 0.4], [0.5, 0.6], [0.7, 0.8]], np.float32)
    path = tmp_path / "uv.obj"
    path.write_text("v 0 0 0\nv 1 0 0\nv 1 1 0\nv 0 1 0\n"
                    + "".join(f"vt {u!r} {v!r}\n" for u, v in uv.tolist())
                    + "f 1/1 2/2 3/3\nf 1/1 3/3 4/4\n")
    mesh = F.read_mesh(path)
    np.testing.assert_array_equal(mesh.uv, uv)
    # a seam: vertex 2 (index 1) takes vt 2 in one face, vt 5 in the other
    seam = tmp_path / "seam.obj"
    seam.write_text("v 0 0 0\nv 1 0 0\nv 1 1 0\nv 0 1 0\n"
                    "vt 0 0\nvt 1 0\nvt 1 1\nvt 0 1\nvt 0.5 0.5\n"
                    "f 1/1 2/2 3/3\nf 2/5 4/4 3/3\n")
    mesh = F.read_mesh(seam)
    assert mesh.uv is None and len(mesh.verts) == 4
    np.testing.assert_array_equal(mesh.faces, [[0, 1, 2], [1, 3, 2]])
    colored = tmp_path / "c.obj"
    colored.write_text("v 0 0 0 1 0 0\nv 1 0 0 0 1 0\nv 0 1 0 0 0 1\nf 1 2 3\n")
    np.testing.assert_array_equal(F.read_mesh(colored).vertex_colors, np.eye(3))


def test_ply_uv_and_colors(tmp_path):
    rgb = np.array([[10, 20, 30], [40, 50, 60], [70, 80, 90], [0, 128, 255], [1, 2, 3],
                    [4, 5, 6]])
    path = tmp_path / "c.ply"
    path.write_text(ply_ascii(VERTS, FACES, [("uchar", c) for c in ("red", "green", "blue")],
                              rgb))
    mesh = F.read_mesh(path)
    np.testing.assert_allclose(mesh.vertex_colors, rgb / 255.0, rtol=1e-6)
    np.testing.assert_array_equal(mesh.verts, VERTS)
    uv = np.arange(1, 15, dtype=np.float32).reshape(7, 2) / 16  # dyadic: exact in text
    verts = np.vstack([VERTS, [[5, 5, 5]]])  # the last vertex is in no face
    path = tmp_path / "uv.ply"
    path.write_text(ply_ascii(verts, FACES, [("float", "texture_u"), ("float", "texture_v")],
                              uv.tolist()))
    mesh = F.read_mesh(path)
    np.testing.assert_array_equal(mesh.uv, uv)
    np.testing.assert_array_equal(mesh.verts, verts)  # fix_texture would have split these


def _random_mesh(data):
    n = data.draw(st.integers(3, 12))
    coords = st.floats(-1e4, 1e4, width=32, allow_subnormal=False) | st.sampled_from(
        [0.0, -0.0, 1e-7, 3.3333333e-5, 123.456, 1e6])
    verts = np.array(data.draw(st.lists(st.tuples(coords, coords, coords), min_size=n,
                                        max_size=n)), np.float32)
    dup = data.draw(st.integers(0, n - 1))
    verts[-1] = verts[dup]  # always at least one duplicate position
    faces = np.array(data.draw(st.lists(st.tuples(*[st.integers(0, n - 1)] * 3), min_size=1,
                                        max_size=10)), np.int32)
    return verts, faces


@settings(max_examples=25, deadline=None)
@given(st.data(), st.sampled_from([".obj", ".ply"]))
def test_write_read_round_trip_is_exact(data, suffix):
    verts, faces = _random_mesh(data)
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / f"m{suffix}"
        F.write_mesh(path, verts, faces)
        mesh = F.read_mesh(path)
    np.testing.assert_array_equal(mesh.verts, verts)
    np.testing.assert_array_equal(mesh.faces, faces)


def test_written_obj_is_readable_by_trimesh_too(tmp_path):
    path = tmp_path / "m.obj"
    F.write_mesh(path, VERTS, FACES)
    other = trimesh.load(str(path), process=False, maintain_order=True)
    np.testing.assert_array_equal(np.asarray(other.vertices, np.float32), VERTS)
    np.testing.assert_array_equal(other.faces, FACES)


@pytest.mark.parametrize("suffix", [".obj", ".ply"])
@pytest.mark.parametrize("bad,match", [("nan", "finite"), ("inf", "finite"),
                                       ("index", r"\[0, 6\)"), ("negative", r"\[0, 6\)")])
def test_read_mesh_rejects_bad_values(tmp_path, suffix, bad, match):
    verts, faces = VERTS.copy(), FACES.copy()
    if bad in ("nan", "inf"):
        verts[3, 1] = float(bad)
    elif bad == "index":
        faces[1, 2] = 6
    elif suffix == ".ply":
        faces[1, 2] = -1
    else:  # OBJ index 0 is invalid (1-based); written as "0" after the +1 below
        faces[1, 2] = -1
    path = tmp_path / f"bad{suffix}"
    if suffix == ".obj":
        path.write_text(obj_text(verts, faces))
    else:
        path.write_text(ply_ascii(verts, faces))
    with raises_with_path(path, match):
        F.read_mesh(path)


@pytest.mark.parametrize("suffix", [".obj", ".ply"])
def test_read_mesh_polygons(tmp_path, suffix):
    square = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]], np.float32)
    path = tmp_path / f"quad{suffix}"
    if suffix == ".obj":
        path.write_text(obj_text(square, [[0, 1, 2, 3]]))
    else:
        path.write_text(ply_ascii(square, [[0, 1, 2, 3]]))
    with raises_with_path(path, "triangular"):
        F.read_mesh(path)
    mesh = F.read_mesh(path, triangulate=True)
    np.testing.assert_array_equal(mesh.verts, square)
    assert mesh.faces.shape == (2, 3)
    # the two triangles tile the unit square: total area 1, every corner used
    tri = mesh.verts[mesh.faces]
    area = 0.5 * np.abs(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])[:, 2]).sum()
    assert area == pytest.approx(1.0, rel=1e-6)
    assert set(mesh.faces.ravel()) == {0, 1, 2, 3}


def test_read_mesh_other_errors(tmp_path):
    missing = tmp_path / "nope.obj"
    with raises_with_path(missing):
        F.read_mesh(missing)
    cases = [
        ("m.stl", "solid x\nendsolid x\n", "obj or .ply"),
        ("points.obj", "v 0 0 0\nv 1 0 0\nv 0 1 0\n", "no faces"),
        ("text.obj", "v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 x\n", "line 4"),
        # trimesh drops the unreferenced last vertex here
        ("dropped.obj", "v 0 0 0\nv 1 0 0\nv 0 1 0\nv 5 5 5\nvt 0 0\nf 1/1 2/1 3/1\n", "expected 4 vertices"),
        ("bad.ply", "hello\n", "PLY"),
    ]
    for name, text, message in cases:
        path = tmp_path / name
        path.write_text(text)
        with raises_with_path(path, message):
            F.read_mesh(path)


@pytest.mark.parametrize("line,match", [
    ("v 0 0", r"line 2: expected 3 coordinates on a `v` line.*found 2"),
    ("v 7", r"line 2: expected 3 coordinates on a `v` line.*found 1"),
    ("v 0 0 0 1 0 0 0 1", r"line 2: expected 3 coordinates on a `v` line.*found 8"),
    ("v 0 x 0", r"line 2: expected numbers on a `v` line, found 'v 0 x 0'"),
])
def test_read_obj_rejects_malformed_vertex_lines(tmp_path, line, match):
    # before the fix "v 0 0" lines came back as (V, 2) vertices
    path = tmp_path / "short.obj"
    path.write_text(f"v 0 0 0\n{line}\nv 0 1 0\nf 1 2 3\n")
    with raises_with_path(path, match):
        F.read_mesh(path)


@pytest.mark.parametrize("extra", ["1", "0.2 0.4 0.6", "1 0.2 0.4 0.6"])
def test_read_obj_accepts_w_and_colors_after_xyz(tmp_path, extra):
    path = tmp_path / "extra.obj"
    path.write_text("".join(f"v {x} {y} {z} {extra}\n" for x, y, z in VERTS.tolist())
                    + "".join(f"f {a} {b} {c}\n" for a, b, c in (FACES + 1).tolist()))
    mesh = F.read_mesh(path)
    np.testing.assert_array_equal(mesh.verts, VERTS)
    np.testing.assert_array_equal(mesh.faces, FACES)


def test_read_obj_with_latin1_bytes(tmp_path):
    # a Latin-1 e-acute (0xE9) is not UTF-8; trimesh's own fallback needs charset_normalizer
    path = tmp_path / "latin1.obj"
    body = obj_text(VERTS, FACES).encode()
    path.write_bytes(b"# caf\xe9 scan\no visage_\xe9\ng groupe_\xe9\n" + body)
    with pytest.raises(UnicodeDecodeError):
        path.read_bytes().decode("utf-8")  # premise: the file really is not UTF-8
    mesh = F.read_mesh(path)
    np.testing.assert_array_equal(mesh.verts, VERTS)
    np.testing.assert_array_equal(mesh.faces, FACES)


def ply_header_counts(data: bytes, n_verts: int, n_faces: int) -> bytes:
    """``data`` with the header's vertex and face counts replaced."""
    head, sep, body = data.partition(b"end_header\n")
    head = re.sub(rb"element vertex \d+", b"element vertex %d" % n_verts, head)
    head = re.sub(rb"element face \d+", b"element face %d" % n_faces, head)
    return head + sep + body


@pytest.mark.parametrize("case", ["cut_after_verts", "cut_in_faces", "cut_one_byte",
                                  "more_verts", "more_faces"])
def test_read_binary_ply_truncated(tmp_path, case):
    src = tmp_path / "src.ply"
    F.write_mesh(src, VERTS, FACES)
    data = src.read_bytes()
    start = data.index(b"end_header\n") + len(b"end_header\n")
    n_v, n_f = len(VERTS), len(FACES)
    # binary layout (independent of the reader): 3 float32 per vertex, uchar 3 + 3 int32 per face
    assert len(data) - start == n_v * 12 + n_f * 13  # premise: write_mesh's layout
    data = {"cut_after_verts": data[:start + n_v * 12],  # was "found no faces"
            "cut_in_faces": data[:start + n_v * 12 + 20],
            "cut_one_byte": data[:-1],
            "more_verts": ply_header_counts(data, n_v + 4, n_f),
            "more_faces": ply_header_counts(data, n_v, n_f + 1)}[case]
    if case == "more_verts":
        n_v += 4
    if case == "more_faces":
        n_f += 1
    path = tmp_path / "cut.ply"
    path.write_bytes(data)
    # an edited count can change the header's length
    need, found = n_v * 12 + n_f * 13, len(data.partition(b"end_header\n")[2])
    with raises_with_path(path, re.escape(
            f"header declares {n_v} vertices and {n_f} faces, which need at least {need} bytes "
            f"of data; the file has {found}: truncated")):
        F.read_mesh(path)


@pytest.mark.parametrize("case", ["cut_after_verts", "cut_in_faces", "more_verts",
                                  "more_faces", "fewer_faces"])
def test_read_ascii_ply_truncated(tmp_path, case):
    n_v, n_f = len(VERTS), len(FACES)
    lines = ply_ascii(VERTS, FACES).splitlines(keepends=True)
    start = lines.index("end_header\n") + 1
    data = "".join(lines).encode()
    data = {"cut_after_verts": "".join(lines[:start + n_v]).encode(),  # was "found no faces"
            "cut_in_faces": "".join(lines[:start + n_v + 1]).encode(),
            "more_verts": ply_header_counts(data, n_v + 1, n_f),
            "more_faces": ply_header_counts(data, n_v, n_f + 2),
            "fewer_faces": ply_header_counts(data, n_v, n_f - 1)}[case]  # was silently dropped
    found = len(data.split(b"end_header\n")[1].splitlines())
    n_v, n_f = {"more_verts": (n_v + 1, n_f), "more_faces": (n_v, n_f + 2),
                "fewer_faces": (n_v, n_f - 1)}.get(case, (n_v, n_f))
    path = tmp_path / "cut.ply"
    path.write_bytes(data)
    with raises_with_path(path, re.escape(
            f"header declares {n_v} vertices and {n_f} faces, which need {n_v + n_f} data lines; "
            f"the file has {found}: ")):
        F.read_mesh(path)


def test_write_mesh_validates(tmp_path):
    path = tmp_path / "out.obj"
    with raises_with_path(path, "finite"):
        F.write_mesh(path, np.where(VERTS == 1, np.nan, VERTS), FACES)
    with raises_with_path(path, r"\[0, 6\)"):
        F.write_mesh(path, VERTS, FACES + 1)
    with raises_with_path(path, r"\(V, 3\)"):
        F.write_mesh(path, VERTS[:, :2], FACES)
    with raises_with_path(path, r"\(F, 3\)"):
        F.write_mesh(path, VERTS, FACES.astype(np.float32))
    assert not path.exists()


# --------------------------------------------------------------------------------- COMA

def coma_verts(s, e, f):
    """A distinct mesh per (subject, expression, frame), so any mix-up shows."""
    return VERTS + np.float32(100 * s + 10 * e + 0.5 * f)


def make_coma(root, subjects=("FaceTalk_170725_00137_TA", "FaceTalk_170728_03272_TA"),
              expressions=("bareteeth", "cheeks_in"), frames=(1, 2, 10)):
    for s, subject in enumerate(subjects):
        for e, expression in enumerate(expressions):
            folder = root / subject / expression
            folder.mkdir(parents=True)
            for f in frames:
                text = ply_ascii(coma_verts(s, e, f), FACES)
                (folder / f"{expression}.{f:06d}.ply").write_text(text)
    return subjects, expressions, frames


def test_load_coma(tmp_path):
    subjects, expressions, frames = make_coma(tmp_path)
    data = F.load_coma(tmp_path)
    n = len(subjects) * len(expressions) * len(frames)
    assert data["verts"].shape == (n, 6, 3) and data["verts"].dtype == np.float32
    np.testing.assert_array_equal(data["faces"], FACES)
    k = 0
    for s, subject in enumerate(subjects):
        for e, expression in enumerate(expressions):
            for f in frames:
                np.testing.assert_array_equal(data["verts"][k], coma_verts(s, e, f))
                assert (data["subject"][k], data["expression"][k], data["frame"][k]) == (
                    subject, expression, f)
                assert data["paths"][k].name == f"{expression}.{f:06d}.ply"
                k += 1
    some = F.load_coma(tmp_path, subjects=subjects[1], expressions=["cheeks_in"])  # str ok
    assert list(some["frame"]) == list(frames)
    np.testing.assert_array_equal(some["verts"][2], coma_verts(1, 1, 10))


def test_load_coma_errors(tmp_path):
    subjects, expressions, _ = make_coma(tmp_path)
    with raises_with_path(tmp_path / "FaceTalk_nobody", "subject"):
        F.load_coma(tmp_path, subjects=["FaceTalk_nobody"])
    with raises_with_path(tmp_path / subjects[0] / "high_smile", "expression"):
        F.load_coma(tmp_path, expressions=["high_smile"])
    # one frame with an extra vertex: the error names that file
    odd = tmp_path / subjects[1] / expressions[0] / f"{expressions[0]}.000002.ply"
    odd.write_text(ply_ascii(np.vstack([VERTS, VERTS[:1]]), FACES))
    with raises_with_path(odd, "expected 6 vertices"):
        F.load_coma(tmp_path)
    odd.write_text(ply_ascii(VERTS, FACES[::-1]))
    with raises_with_path(odd, "same faces"):
        F.load_coma(tmp_path)
    odd.write_text(ply_ascii(np.full_like(VERTS, np.nan), FACES))
    with raises_with_path(odd, "finite"):
        F.load_coma(tmp_path)
    odd.unlink()
    stray = tmp_path / subjects[0] / expressions[0] / "notes.ply"
    stray.write_text(ply_ascii(VERTS, FACES))
    with raises_with_path(stray, "<seq>"):
        F.load_coma(tmp_path)
    with raises_with_path(tmp_path / "absent"):
        F.load_coma(tmp_path / "absent")


# ------------------------------------------------------------------------ FaceWarehouse

# a 3x2 grid of vertices in four triangles
GRID = np.array([[x, y, 0] for y in range(2) for x in range(3)], np.float32)
GRID_FACES = np.array([[0, 1, 4], [0, 4, 3], [1, 2, 5], [1, 5, 4]], np.int32)


def fw_verts(i, j):
    return GRID + np.float32(1000 * i + j / 8)


def make_facewarehouse(root, testers=(1, 2, 3)):
    for i in testers:
        folder = root / f"Tester_{i}" / "Blendshape"
        folder.mkdir(parents=True)
        for j in range(47):
            (folder / f"shape_{j}.obj").write_text(obj_text(fw_verts(i, j), GRID_FACES))


def test_load_facewarehouse(tmp_path):
    make_facewarehouse(tmp_path)
    data = F.load_facewarehouse(tmp_path)
    assert data["verts"].shape == (3, 47, 6, 3)
    np.testing.assert_array_equal(data["tester"], [1, 2, 3])
    np.testing.assert_array_equal(data["faces"], GRID_FACES)
    for a, i in enumerate([1, 2, 3]):
        for j in range(47):
            np.testing.assert_array_equal(data["verts"][a, j], fw_verts(i, j))
    some = F.load_facewarehouse(tmp_path, testers=[3, 1])
    np.testing.assert_array_equal(some["tester"], [3, 1])
    np.testing.assert_array_equal(some["verts"][0, 46], fw_verts(3, 46))


def test_load_facewarehouse_errors(tmp_path):
    make_facewarehouse(tmp_path, testers=(1, 2))
    gone = tmp_path / "Tester_2" / "Blendshape" / "shape_46.obj"
    gone.unlink()
    with raises_with_path(gone, ""):
        F.load_facewarehouse(tmp_path)
    with raises_with_path(tmp_path / "Tester_7" / "Blendshape" / "shape_0.obj"):
        F.load_facewarehouse(tmp_path, testers=[7])
    gone.write_text(obj_text(np.vstack([fw_verts(2, 46), GRID[:1]]), GRID_FACES))
    first = tmp_path / "Tester_1" / "Blendshape" / "shape_0.obj"
    with raises_with_path(gone, "expected 6 vertices like " + re.escape(str(first)) + ".*7"):
        F.load_facewarehouse(tmp_path)
    with raises_with_path(tmp_path / "empty", ""):
        F.load_facewarehouse(tmp_path / "empty")


# ----------------------------------------------------------------------------- .pts

LANDMARKS = (np.arange(136, dtype=np.float32).reshape(68, 2) * 1.37 + 1).astype(np.float32)


def test_read_pts_ibug_file(tmp_path):
    path = tmp_path / "a.pts"
    path.write_text(pts_text(LANDMARKS))
    pts = F.read_pts(path)
    assert pts.dtype == np.float32
    np.testing.assert_array_equal(pts, LANDMARKS)  # kept 1-based, as stored
    crlf = tmp_path / "crlf.pts"
    crlf.write_bytes(pts_text(LANDMARKS[:3]).replace("\n", "\r\n").encode() + b"\r\n")
    np.testing.assert_array_equal(F.read_pts(crlf), LANDMARKS[:3])


@settings(max_examples=25, deadline=None)
@given(st.lists(st.tuples(*[st.floats(-1e5, 1e5, width=32)] * 2), min_size=1, max_size=70))
def test_pts_round_trip_is_exact(points):
    pts = np.array(points, np.float32)
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "p.pts"
        F.write_pts(path, pts)
        lines = path.read_text().splitlines()
        back = F.read_pts(path)
    assert lines[:3] == ["version: 1", f"n_points:  {len(pts)}", "{"] and lines[-1] == "}"
    np.testing.assert_array_equal(back, pts)


@pytest.mark.parametrize("text,match", [
    ("n_points: 2\n{\n1 2\n3 4\n}\n", "header"),
    ("version: 1\nn_points: two\n{\n1 2\n3 4\n}\n", "header"),
    ("version: 1\nn_points: 2\n1 2\n3 4\n}\n", "header"),
    ("version: 1\nn_points: 3\n{\n1 2\n3 4\n}\n", "expected 3 points"),
    ("version: 1\nn_points: 2\n{\n1 2\n3 x\n}\n", "line 5"),
    ("version: 1\nn_points: 2\n{\n1 2\n3 4 5\n}\n", "line 5"),
    ("version: 1\nn_points: 2\n{\n1 2\n3 4\n", "closing"),
    ("version: 1\nn_points: 2\n{\n1 nan\n3 4\n}\n", "finite"),
    ("", "header"),
])
def test_read_pts_malformed(tmp_path, text, match):
    path = tmp_path / "bad.pts"
    path.write_text(text)
    with raises_with_path(path, match):
        F.read_pts(path)


def test_pts_count_and_write_checks(tmp_path):
    path = tmp_path / "five.pts"
    path.write_text(pts_text(LANDMARKS[:5]))
    with raises_with_path(path, "expected 68 points"):
        F.read_pts(path, n_points=68)
    with raises_with_path(tmp_path / "missing.pts"):
        F.read_pts(tmp_path / "missing.pts")
    with raises_with_path(tmp_path / "w.pts", "finite"):
        F.write_pts(tmp_path / "w.pts", np.array([[1, np.inf]]))
    with raises_with_path(tmp_path / "w.pts", r"\(N, 2\)"):
        F.write_pts(tmp_path / "w.pts", np.zeros((4, 3)))


# -------------------------------------------------------------------------------- 300-W

def bgr_image(seed):
    return np.random.default_rng(seed).integers(0, 256, (64, 64, 3), dtype=np.uint8)


def make_300w(root):
    layout = {"afw": ["134212_1.jpg", "134212_2.jpg"], "helen/trainset": ["100032540_1.jpg"],
              "helen/testset": ["2968560214_1.jpg"], "300W/01_Indoor": ["indoor_001.png"],
              "ibug": ["image_003_1.jpg"]}
    expected = {}
    for k, (subset, names) in enumerate(sorted(layout.items())):
        (root / subset).mkdir(parents=True)
        for n, name in enumerate(names):
            image = root / subset / name
            assert cv2.imwrite(str(image), bgr_image(10 * k + n))
            pts = LANDMARKS + k + n / 4
            (image.with_suffix(".pts")).write_text(pts_text(pts))
            expected[image] = (subset, pts)
    return expected


def test_load_300w(tmp_path):
    expected = make_300w(tmp_path)
    samples = F.load_300w(tmp_path)
    assert len(samples) == len(expected)
    assert [s.subset for s in samples] == sorted(s for s, _ in expected.values())
    for s in samples:
        subset, pts = expected[s.image_path]
        assert s.subset == subset and s.landmarks.shape == (68, 2)
        np.testing.assert_array_equal(s.landmarks, pts)
    helen = F.load_300w(tmp_path, subsets=["helen"])
    assert sorted(s.image_path.name for s in helen) == ["100032540_1.jpg", "2968560214_1.jpg"]
    assert {s.subset for s in helen} == {"helen"}


def test_read_image_is_rgb_in_unit_range(tmp_path):
    path = tmp_path / "x.png"
    bgr = bgr_image(7)
    cv2.imwrite(str(path), bgr)  # PNG is lossless: exact comparison
    image = F.read_image(path)
    assert image.shape == (64, 64, 3) and image.dtype == np.float32
    np.testing.assert_allclose(image, bgr[..., ::-1] / 255.0, rtol=1e-6)
    with raises_with_path(tmp_path / "none.png"):
        F.read_image(tmp_path / "none.png")


def test_load_300w_unpaired(tmp_path):
    expected = make_300w(tmp_path)
    lonely = tmp_path / "afw" / "lonely.jpg"
    cv2.imwrite(str(lonely), bgr_image(99))
    orphan = tmp_path / "ibug" / "orphan.pts"
    orphan.write_text(pts_text(LANDMARKS))
    with raises_with_path(tmp_path, "2 unpaired") as err:
        F.load_300w(tmp_path)
    assert str(lonely) in str(err.value) and str(orphan) in str(err.value)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        samples = F.load_300w(tmp_path, strict=False)
    assert len(caught) == 1 and "skipped 2" in str(caught[0].message)
    assert len(samples) == len(expected)
    with raises_with_path(tmp_path / "lfpw" / "trainset", "subset"):
        F.load_300w(tmp_path, subsets=["lfpw/trainset"])
    short = tmp_path / "afw" / "134212_1.pts"
    short.write_text(pts_text(LANDMARKS[:5]))
    with raises_with_path(short, "expected 68 points"):
        F.load_300w(tmp_path, strict=False)


# ------------------------------------------------------------------------------- 300-VW

COLOURS = np.array([[255, 0, 0], [0, 255, 0], [0, 0, 255], [255, 255, 0], [0, 255, 255],
                    [128, 128, 128]], np.uint8)  # RGB, one per frame


def make_300vw(root, vid="001", annotated=(1, 2, 3, 4, 5, 6)):
    folder = root / vid
    (folder / "annot").mkdir(parents=True)
    writer = cv2.VideoWriter(str(folder / "vid.avi"), cv2.VideoWriter_fourcc(*"MJPG"), 25,
                             (64, 64))
    assert writer.isOpened()
    for rgb in COLOURS:
        writer.write(np.broadcast_to(rgb[::-1], (64, 64, 3)).copy())
    writer.release()
    for t in annotated:
        (folder / "annot" / f"{t:06d}.pts").write_text(pts_text(LANDMARKS + t))


def test_load_300vw(tmp_path):
    make_300vw(tmp_path, "001")
    make_300vw(tmp_path, "002", annotated=(2, 5))
    data = F.load_300vw(tmp_path)
    assert list(data) == ["001", "002"]
    assert data["001"].frames is None
    np.testing.assert_array_equal(data["001"].frame_number, np.arange(1, 7))
    np.testing.assert_array_equal(data["002"].landmarks, np.stack([LANDMARKS + 2, LANDMARKS + 5]))
    video = F.load_300vw(tmp_path, videos=[2], read_frames=True)["002"]
    assert video.frames.shape == (2, 64, 64, 3) and video.frames.dtype == np.float32
    # frame k of the file names is the k-th frame of the video (0-based position k - 1);
    # MJPEG is lossy, so compare mean colours with a loose tolerance
    np.testing.assert_allclose(video.frames.mean(axis=(1, 2)), COLOURS[[1, 4]] / 255.0,
                               atol=0.04)


def test_read_video_positions(tmp_path):
    make_300vw(tmp_path)
    frames = F.read_video(tmp_path / "001" / "vid.avi")
    assert frames.shape == (6, 64, 64, 3)
    np.testing.assert_allclose(frames.mean(axis=(1, 2)), COLOURS / 255.0, atol=0.04)  # MJPEG
    picked = F.read_video(tmp_path / "001" / "vid.avi", [5, 0, 5])
    np.testing.assert_array_equal(picked, frames[[5, 0, 5]])


def test_load_300vw_errors(tmp_path):
    make_300vw(tmp_path, "001", annotated=(1, 7))  # 7 annotations need 7 frames; there are 6
    video = tmp_path / "001" / "vid.avi"
    with raises_with_path(video, "only 6 frames"):
        F.load_300vw(tmp_path, read_frames=True)
    video.unlink()
    assert len(F.load_300vw(tmp_path)["001"].frame_number) == 2  # frames not needed
    with raises_with_path(video, "video"):
        F.load_300vw(tmp_path, read_frames=True)
    with raises_with_path(tmp_path / "009" / "annot"):
        F.load_300vw(tmp_path, videos=["009"])
    stray = tmp_path / "001" / "annot" / "frame1.pts"
    stray.write_text(pts_text(LANDMARKS))
    with raises_with_path(stray, "<frame:06d>"):
        F.load_300vw(tmp_path)
    with raises_with_path(tmp_path / "nothing.avi"):
        F.read_video(tmp_path / "nothing.avi")


# --------------------------------------------------------------------------------- docs

def test_docs_examples_run(tmp_path, monkeypatch):
    doc = Path(__file__).resolve().parents[2] / "docs" / "formats.md"
    blocks = re.findall(r"```python\n(.*?)```", doc.read_text(), re.S)
    assert blocks
    monkeypatch.chdir(tmp_path)
    for block in blocks:
        exec(compile(block, str(doc), "exec"), {})
