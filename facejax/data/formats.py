"""Host-side (numpy) loaders for real face datasets; the layouts are drawn in docs/formats.md.

Meshes: ``read_mesh``/``write_mesh`` (OBJ, PLY), the COMA and FaceWarehouse folder layouts, and
the DFAUST (HDF5) and MANO (PLY folder) layouts of the Shape Transformer protocols.
Landmarks: iBUG ``.pts`` files and the 300-W and 300-VW layouts. Images and video frames come back
as float32 RGB in [0, 1]. Coordinates are returned as stored: no unit conversion (COMA is in
metres, the library's geometry is in millimetres) and no change of the 1-based ``.pts`` convention;
the exceptions are ``load_dfaust`` and ``load_mano``, which return millimetres (their layouts are
always in metres).
Every malformed input raises ``ValueError`` whose message names the offending path.
"""

from __future__ import annotations

import io
import re
import warnings
from pathlib import Path
from typing import NamedTuple, Optional

import cv2
import numpy as np
import trimesh
from jaxtyping import Float, Int

__all__ = [
    "Mesh", "read_mesh", "write_mesh", "ObjMesh", "read_obj", "split_seams", "load_coma",
    "load_facewarehouse", "load_dfaust", "load_mano",
    "read_pts", "write_pts", "read_image", "read_video", "Sample300W", "load_300w",
    "Video300VW", "load_300vw",
]

FW_EXPRESSIONS = 47  # FaceWarehouse: shape_0 (neutral) .. shape_46
IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png")


class Mesh(NamedTuple):
    """A triangle mesh exactly as stored: vertex ``i`` is the file's ``i``-th vertex.

    verts (V, 3) float32; faces (F, 3) int32; uv (V, 2) float32 or None (None also when an OBJ
    vertex carries several texture coordinates, since one per vertex would need splitting it:
    ``read_obj`` keeps them per corner and ``split_seams`` splits them);
    vertex_colors (V, 3) float32 RGB in [0, 1] (8-bit quantised by trimesh) or None.
    """

    verts: Float[np.ndarray, "v 3"]
    faces: Int[np.ndarray, "f 3"]
    uv: Optional[Float[np.ndarray, "v 2"]] = None
    vertex_colors: Optional[Float[np.ndarray, "v 3"]] = None


# ----------------------------------------------------------------------------------- meshes

def read_mesh(path, *, triangulate: bool = False) -> Mesh:
    """Read an OBJ or PLY triangle mesh without reordering, merging or splitting vertices.

    Returns a ``Mesh`` with verts (V, 3) float32 and faces (F, 3) int32. Polygons with more than
    three corners raise unless ``triangulate=True``, which splits each into a fan
    (p0, pk, pk+1) in file order for OBJ, as trimesh orders them for PLY; vertices are untouched
    either way. Raises ValueError naming ``path`` on NaN/inf coordinates, face
    indices outside [0, V), a file with no faces, an OBJ ``v`` line without 3 to 7 numbers
    (x y z, then an optional w or r g b), a PLY whose data is shorter than its header declares
    (or, for ASCII, has a different number of data lines), or an OBJ whose order trimesh cannot
    keep (faces with ``vt``/``vn`` indices that leave the last vertices unreferenced, which
    trimesh drops). Bytes that are not UTF-8 (a Latin-1 comment) are read as U+FFFD.

    ``uv`` is None for an OBJ whose vertices carry several texture coordinates (a UV seam);
    for those, ``read_obj(path)`` returns the per-corner UVs (and the polygons and materials),
    and ``split_seams(obj.faces, obj.corner_uv)`` gives one UV per (split) vertex.
    """
    path = Path(path)
    if not path.is_file():
        raise ValueError(f"{path}: expected a mesh file, found nothing there")
    kind = path.suffix.lower()
    if kind == ".obj":
        return _read_obj(path, triangulate)
    if kind == ".ply":
        return _read_ply(path, triangulate)
    raise ValueError(f"{path}: expected a .obj or .ply file, found suffix {path.suffix!r}")


def write_mesh(path, verts: Float[np.ndarray, "v 3"], faces: Int[np.ndarray, "f 3"]) -> None:
    """Write verts (V, 3) and triangle faces (F, 3) to ``path`` (.obj text or binary .ply).

    Float32 values round-trip exactly through ``read_mesh`` (OBJ uses 9 significant digits,
    PLY stores float32); the vertex order is kept. Raises ValueError on bad shapes, non-finite
    coordinates or out-of-range faces.
    """
    path = Path(path)
    verts = np.asarray(verts)
    faces = np.asarray(faces)
    if verts.ndim != 2 or verts.shape[1] != 3:
        raise ValueError(f"{path}: expected verts of shape (V, 3), found {verts.shape}")
    if faces.ndim != 2 or faces.shape[1] != 3 or not np.issubdtype(faces.dtype, np.integer):
        raise ValueError(f"{path}: expected integer faces of shape (F, 3), "
                         f"found {faces.dtype} {faces.shape}")
    if len(faces) == 0:
        raise ValueError(f"{path}: expected at least one face, found none")
    verts = verts.astype(np.float32)
    _check_mesh(path, verts, faces)
    kind = path.suffix.lower()
    if kind == ".obj":
        lines = [f"v {x:.9g} {y:.9g} {z:.9g}" for x, y, z in verts.tolist()]
        lines += [f"f {a} {b} {c}" for a, b, c in (faces + 1).tolist()]
        path.write_text("\n".join(lines) + "\n")
    elif kind == ".ply":
        mesh = trimesh.Trimesh(verts, faces, process=False)
        path.write_bytes(mesh.export(file_type="ply", encoding="binary"))
    else:
        raise ValueError(f"{path}: expected a .obj or .ply file, found suffix {path.suffix!r}")


def _check_mesh(path, verts, faces) -> None:
    bad = ~np.isfinite(verts)
    if bad.any():
        first = int(np.argwhere(bad)[0, 0])
        raise ValueError(f"{path}: expected finite vertex coordinates, found {int(bad.sum())} "
                         f"NaN/inf values (first at vertex {first})")
    if faces.size and (faces.min() < 0 or faces.max() >= len(verts)):
        first = int(np.argwhere((faces < 0) | (faces >= len(verts)))[0, 0])
        raise ValueError(f"{path}: expected face indices in [0, {len(verts)}), found "
                         f"{faces[first].tolist()} in face {first}")


def _load_trimesh(path, file_obj=None, **kwargs) -> trimesh.Trimesh:
    try:
        mesh = trimesh.load(str(path) if file_obj is None else file_obj, process=False, **kwargs)
    except Exception as err:  # trimesh raises many types; the caller wants the path
        raise ValueError(f"{path}: could not parse the mesh ({type(err).__name__}: {err})") from err
    if isinstance(mesh, trimesh.Scene):
        # OBJ objects/materials: with maintain_order each part holds the file's vertices (a
        # prefix at worst, caught by the caller's count check) and the faces come from the scan
        mesh = max(mesh.geometry.values(), key=lambda g: len(getattr(g, "vertices", ())),
                   default=None)
    if not isinstance(mesh, trimesh.Trimesh) or len(mesh.faces) == 0:
        raise ValueError(f"{path}: expected a triangle mesh, found no faces")
    return mesh


def _scan_obj(path, text: str):
    """Independent pass over the `v` and `f` lines: vertex count and each face's corners."""
    n_v, polys, texs, first_polygon = 0, [], [], None
    for lineno, line in enumerate(text.splitlines(), 1):
        if line.startswith(("v ", "v\t")):
            _check_obj_vertex(path, lineno, line)
            n_v += 1
        elif line.startswith(("f ", "f\t")):
            corners = line.split()[1:]
            if len(corners) != 3 and first_polygon is None:
                first_polygon = (lineno, len(corners))
            try:
                refs = [c.split("/") for c in corners]
                v = [int(r[0]) for r in refs]
                t = [int(r[1]) if len(r) > 1 and r[1] else 0 for r in refs]
            except ValueError:
                raise ValueError(f"{path}: line {lineno}: expected integer face indices, "
                                 f"found {line.strip()!r}") from None
            # OBJ is 1-based; negative indices count back from the latest vertex
            polys.append([i - 1 if i > 0 else n_v + i if i < 0 else -1 for i in v])
            texs.append(t)
    return n_v, polys, texs, first_polygon


def _check_obj_vertex(path, lineno: int, line: str) -> None:
    # x y z, then an optional w (4) or r g b (6), or both (7); trimesh would return (V, 2) verts
    # for `v 0 0` and fail without a line number on non-numbers
    words = line.split()[1:]
    if not 3 <= len(words) <= 7:
        raise ValueError(f"{path}: line {lineno}: expected 3 coordinates on a `v` line (then "
                         f"optionally w and/or r g b: 3 to 7 numbers), found {len(words)}: "
                         f"{line.strip()!r}")
    try:
        [float(w) for w in words]
    except ValueError:
        raise ValueError(f"{path}: line {lineno}: expected numbers on a `v` line, found "
                         f"{line.strip()!r}") from None


def _read_obj(path: Path, triangulate: bool) -> Mesh:
    text = path.read_text(errors="replace").replace("\\\n", "")
    n_v, polys, texs, first_polygon = _scan_obj(path, text)
    if first_polygon is not None and not triangulate:
        raise ValueError(f"{path}: expected triangular faces, found a face with "
                         f"{first_polygon[1]} vertices on line {first_polygon[0]}")
    corners = np.fromiter((i for p in polys for i in p), np.int64)
    if corners.size and (corners.min() < 0 or corners.max() >= n_v):
        bad = int(corners[(corners < 0) | (corners >= n_v)][0])
        raise ValueError(f"{path}: expected face indices in [0, {n_v}), found {bad} "
                         "(0-based) in a face")
    # trimesh gets the text decoded here: its own fallback for non-UTF-8 bytes needs
    # charset_normalizer, which is not a dependency
    mesh = _load_trimesh(path, io.BytesIO(text.encode()), file_type="obj", maintain_order=True,
                         group_material=False, skip_materials=True)
    verts = np.asarray(mesh.vertices, np.float32)
    if len(verts) != n_v:
        raise ValueError(f"{path}: expected {n_v} vertices (one per `v` line), trimesh returned "
                         f"{len(verts)}; refusing to return a reordered mesh")
    # faces from the scan: trimesh resolves negative (relative) indices against the file's
    # last vertex rather than the latest one, and splits quads differently from a fan
    faces = np.array([[p[0], p[k], p[k + 1]] for p in polys for k in range(1, len(p) - 1)],
                     np.int32).reshape(-1, 3)
    _check_mesh(path, verts, faces)
    tex = np.fromiter((i for t in texs for i in t), np.int64)
    pairs = np.unique(np.stack([corners, tex], 1), axis=0) if corners.size else np.zeros((0, 2))
    one_uv_per_vertex = tex.size and (tex != 0).all() and len(pairs) == len(np.unique(corners))
    uv = getattr(mesh.visual, "uv", None) if one_uv_per_vertex else None
    return Mesh(verts, faces, _uv(uv, len(verts)), _colors(mesh))


# ------------------------------------------------------------------ OBJ with seams and polygons

class ObjMesh(NamedTuple):
    """An OBJ as stored, with its polygons fanned into triangles and per-corner texture coords.

    verts (V, 3) float32: the file's ``v`` lines in order (nothing merged, dropped or reordered).
    faces (F, 3) int32: each polygon (p0, ..., pn) split into the fan (p0, pk, pk+1), in file
    order. polygon (F,) int32: the polygon each triangle comes from; sizes (P,) int32: the corner
    count of each polygon, so triangles ``polygon == p`` are the ``sizes[p] - 2`` of polygon p.
    corner_uv (F, 3, 2) float32: the ``vt`` (u, v) of each triangle corner, or None when no face
    refers to a ``vt``. material (F,) int16: index into ``materials`` (the names of the ``usemtl``
    lines, in order of first appearance), -1 before any ``usemtl``. group (F,) int16 and
    ``groups`` likewise for the latest ``g`` or ``o`` line (its whole name, so ``g a b`` is the
    group ``"a b"``). A ``usemtl``, ``g`` or ``o`` line without a name sets -1.
    """

    verts: Float[np.ndarray, "v 3"]
    faces: Int[np.ndarray, "f 3"]
    polygon: Int[np.ndarray, " f"]
    sizes: Int[np.ndarray, " p"]
    corner_uv: Optional[Float[np.ndarray, "f 3 2"]]
    material: Int[np.ndarray, " f"]
    materials: tuple
    group: Int[np.ndarray, " f"]
    groups: tuple


def read_obj(path) -> ObjMesh:
    """Read an OBJ with its polygons and per-corner texture coordinates (UV seams kept).

    Vertices are exactly the file's ``v`` lines; faces are fanned as ``read_mesh(path,
    triangulate=True)`` fans them (the two agree on the files ``read_mesh`` accepts). Face
    corners may be ``v``, ``v/vt``, ``v//vn`` or ``v/vt/vn``, with 1-based or negative
    (relative: -1 is the latest ``v``/``vt`` so far) indices; normals, lines, points, smoothing
    groups and ``mtllib`` are ignored, and a ``#`` on a ``v``, ``vt`` or ``f`` line starts a
    comment. Use ``split_seams`` for one UV per vertex. Parsed with numpy, without trimesh.

    Raises ValueError naming ``path`` (and the line, where there is one) for a missing file,
    a ``v`` line without 3 to 7 numbers, a ``vt`` line without 2 or 3 numbers, NaN/inf in the
    x y z of a ``v`` or the u v of a ``vt``, face indices that are not integers or point to no
    ``v``/``vt`` line, a face with fewer than 3 corners, a file where some face corners carry a
    ``vt`` and others do not, and a file with no faces.
    """
    path = Path(path)
    if not path.is_file():
        raise ValueError(f"{path}: expected an OBJ file, found nothing there")
    lines, numbers = _obj_lines(path.read_text(errors="replace"))
    s = _obj_statements(lines)
    lineno = (lambda row: row + 1) if numbers is None else numbers.__getitem__
    verts = _obj_numbers(path, s.v_rows, s.v_text, "v", 3, 7, lines, lineno)
    uv = _obj_numbers(path, s.t_rows, s.t_text, "vt", 2, 3, lines, lineno)
    if not s.f_rows:
        raise ValueError(f"{path}: expected faces (`f` lines), found none")
    sizes, v_raw, t_raw = _obj_corners(path, s.f_rows, s.f_text, lines, lineno)
    small = np.flatnonzero(sizes < 3)
    if small.size:
        row = s.f_rows[small[0]]
        raise ValueError(f"{path}: line {lineno(row)}: expected a face with at least 3 corners, "
                         f"found {sizes[small[0]]}: {lines[row].strip()!r}")
    face_line = np.repeat(np.arange(len(sizes)), sizes)  # the `f` line of each corner
    v_idx = _obj_resolve(path, v_raw, np.repeat(s.f_nv, sizes), len(verts), "v", face_line,
                         s.f_rows, lines, lineno)
    # fan (p0, pk, pk+1): polygon p gives sizes[p] - 2 triangles, k = 1 .. sizes[p] - 2
    n_tri = sizes - 2
    polygon = np.repeat(np.arange(len(sizes), dtype=np.int32), n_tri)
    start = np.cumsum(sizes) - sizes  # first corner of each polygon
    k = np.arange(len(polygon)) - np.repeat(np.cumsum(n_tri) - n_tri, n_tri) + 1
    p0 = start[polygon]
    corners = np.stack([p0, p0 + k, p0 + k + 1], axis=1)
    faces = v_idx[corners].astype(np.int32)
    corner_uv = None
    if t_raw is not None:
        t_idx = _obj_resolve(path, t_raw, np.repeat(s.f_nt, sizes), len(uv), "vt", face_line,
                             s.f_rows, lines, lineno)
        corner_uv = uv[t_idx[corners]].astype(np.float32)
    material = _obj_labels(path, s.f_mat, s.materials, "materials")[polygon]
    group = _obj_labels(path, s.f_grp, s.groups, "groups")[polygon]
    return ObjMesh(verts.astype(np.float32), faces, polygon, sizes.astype(np.int32),
                   corner_uv, material, tuple(s.materials), group, tuple(s.groups))


def split_seams(faces: Int[np.ndarray, "f 3"], corner_uv: Float[np.ndarray, "f 3 2"]):
    """Split vertices along UV seams: one new vertex per distinct (vertex, uv) pair.

    Returns ``(faces_split (F, 3) int32, uv (V', 2) float32, vertex_of (V',) int32)`` with
    ``uv[faces_split] == corner_uv`` and ``vertex_of[faces_split] == faces``, so
    ``verts[vertex_of]`` are the positions of the split vertices. UVs are the same when their
    float32 values are equal (0.0 and -0.0 are one UV). Split vertices are ordered by original
    vertex, then by first use in ``faces``: a mesh without seams whose every vertex is in a face
    comes back unchanged (``vertex_of == arange(V)``). Vertices that no face references are left
    out (there is no UV to give them), so V' can be below V even without seams.
    """
    faces = np.asarray(faces)
    corner_uv = np.asarray(corner_uv)
    if faces.ndim != 2 or faces.shape[1] != 3 or not np.issubdtype(faces.dtype, np.integer):
        raise ValueError(f"expected integer faces of shape (F, 3), found {faces.dtype} "
                         f"{faces.shape}")
    if corner_uv.shape != (len(faces), 3, 2):
        raise ValueError(f"expected corner_uv of shape ({len(faces)}, 3, 2), found "
                         f"{corner_uv.shape}")
    if faces.size and faces.min() < 0:
        raise ValueError(f"expected non-negative face indices, found {int(faces.min())}")
    uv = corner_uv.reshape(-1, 2).astype(np.float32) + np.float32(0)  # -0.0 -> 0.0
    if not np.isfinite(uv).all():
        raise ValueError("expected finite corner_uv, found NaN/inf")
    bits = uv.view(np.uint32).astype(np.uint64)
    _, uv_id = np.unique((bits[:, 0] << np.uint64(32)) | bits[:, 1], return_inverse=True)
    vertex = faces.reshape(-1).astype(np.int64)
    key = vertex * (int(uv_id.max(initial=0)) + 1) + uv_id.reshape(-1)
    _, first, inverse = np.unique(key, return_index=True, return_inverse=True)
    order = np.lexsort((first, vertex[first]))  # by vertex, then first use
    rank = np.empty_like(order)
    rank[order] = np.arange(len(order))
    faces_split = rank[inverse.reshape(-1)].reshape(-1, 3).astype(np.int32)
    keep = first[order]
    return faces_split, uv[keep], vertex[keep].astype(np.int32)


class _ObjStatements(NamedTuple):
    v_rows: list   # row (index into the lines) of each `v` line, and its text after `v`
    v_text: list
    t_rows: list   # the same for `vt`
    t_text: list
    f_rows: list   # the same for `f`, with the `v` and `vt` counts so far (relative indices)
    f_text: list
    f_nv: list
    f_nt: list
    f_mat: list    # the material and group of each `f` line (-1: none)
    f_grp: list
    materials: list
    groups: list


def _obj_lines(text: str):
    """Lines of ``text`` with backslash continuations merged, and each one's line number
    (None when no line was merged: then row i is line i + 1)."""
    lines = text.splitlines()
    if "\\" not in text or not any(line.endswith("\\") for line in lines):
        return lines, None
    merged, numbers, pending, first = [], [], "", None
    for number, line in enumerate(lines, 1):
        if line.endswith("\\"):
            pending += line[:-1]
            first = number if first is None else first
            continue
        merged.append(pending + line)
        numbers.append(number if first is None else first)
        pending, first = "", None
    if first is not None:
        merged.append(pending)
        numbers.append(first)
    return merged, numbers


def _obj_statements(lines) -> _ObjStatements:
    s = _ObjStatements(*([] for _ in _ObjStatements._fields))
    group_names = (s.groups, {})  # one namespace for groups and objects
    names = {"usemtl": (s.materials, {}), "g": group_names, "o": group_names}
    mat = grp = -1
    for row, line in enumerate(lines):
        words = line.split(None, 1)
        if not words:
            continue
        key = words[0]
        rest = words[1] if len(words) > 1 else ""
        if key in ("v", "vt", "f") and "#" in rest:
            rest = rest.split("#", 1)[0]
        if key == "v":
            s.v_rows.append(row)
            s.v_text.append(rest)
        elif key == "vt":
            s.t_rows.append(row)
            s.t_text.append(rest)
        elif key == "f":
            s.f_rows.append(row)
            s.f_text.append(rest)
            s.f_nv.append(len(s.v_rows))
            s.f_nt.append(len(s.t_rows))
            s.f_mat.append(mat)
            s.f_grp.append(grp)
        elif key in names:
            known, ids = names[key]
            name = rest.strip()
            if name and name not in ids:
                ids[name] = len(known)
                known.append(name)
            index = ids[name] if name else -1
            if key == "usemtl":
                mat = index
            else:
                grp = index
    return s


def _parse_numbers(text: str, dtype):
    """Whitespace-separated numbers of ``text``, or None where numpy cannot read them all."""
    with warnings.catch_warnings():
        warnings.simplefilter("error", DeprecationWarning)  # numpy < 2.3 only warned
        try:
            return np.fromstring(text, dtype=dtype, sep=" ")
        except (ValueError, DeprecationWarning):
            return None


def _obj_numbers(path, rows, texts, key, lo, hi, lines, lineno):
    """(N, lo) float64: the first ``lo`` numbers of each line, checked for count and finiteness."""
    counts = np.fromiter((len(t.split()) for t in texts), np.int64, len(texts))
    wrong = np.flatnonzero((counts < lo) | (counts > hi))
    if wrong.size:
        row = rows[wrong[0]]
        what = ("3 coordinates on a `v` line (then optionally w and/or r g b: 3 to 7 numbers)"
                if key == "v" else "2 or 3 numbers on a `vt` line (u v, then optionally w)")
        raise ValueError(f"{path}: line {lineno(row)}: expected {what}, found "
                         f"{counts[wrong[0]]}: {lines[row].strip()!r}")
    flat = _parse_numbers(" ".join(texts), np.float64)
    if flat is None or flat.size != counts.sum():
        for row, text in zip(rows, texts):
            try:
                [float(w) for w in text.split()]
            except ValueError:
                raise ValueError(f"{path}: line {lineno(row)}: expected numbers on a `{key}` "
                                 f"line, found {lines[row].strip()!r}") from None
        flat = np.array([float(w) for t in texts for w in t.split()], np.float64)
    start = np.cumsum(counts) - counts
    values = flat[start[:, None] + np.arange(lo)].reshape(-1, lo)
    bad = np.flatnonzero(~np.isfinite(values).all(axis=1))
    if bad.size:
        row = rows[bad[0]]
        what = "x y z" if key == "v" else "u v"
        raise ValueError(f"{path}: line {lineno(row)}: expected finite {what} on a `{key}` line, "
                         f"found {lines[row].strip()!r} ({bad.size} such lines in all)")
    return values


def _obj_corners(path, rows, texts, lines, lineno):
    """Corner counts (P,) and the raw 1-based/negative ``v`` and ``vt`` index of each corner
    (``vt`` None when no corner has one)."""
    sizes = np.fromiter((len(t.split()) for t in texts), np.int64, len(texts))
    joined = " ".join(texts)
    n = int(sizes.sum())
    slashes = set(map(str.count, joined.split(), ["/"] * n))
    # one layout for every corner: read all indices at once (else, and on any error, go slowly)
    fast = None
    if slashes == {0}:
        fast = _parse_numbers(joined, np.int64), 1, False
    elif slashes == {1}:
        fast = _parse_numbers(joined.replace("/", " "), np.int64), 2, True
    elif slashes == {2} and joined.count("//") == n:
        fast = _parse_numbers(joined.replace("//", " "), np.int64), 2, False
    elif slashes == {2} and "//" not in joined:
        fast = _parse_numbers(joined.replace("/", " "), np.int64), 3, True
    if fast is not None and fast[0] is not None and fast[0].size == n * fast[1]:
        values, width, has_vt = fast
        values = values.reshape(n, width)
        return sizes, values[:, 0], values[:, 1] if has_vt else None
    v_raw, t_raw, has_t = [], [], []
    for row, text in zip(rows, texts):
        for corner in text.split():
            refs = corner.split("/")
            try:
                if len(refs) > 3 or not refs[0]:
                    raise ValueError
                v_raw.append(int(refs[0]))
                t = refs[1] if len(refs) > 1 else ""
                t_raw.append(int(t) if t else 0)
                if len(refs) > 2 and refs[2]:
                    int(refs[2])
            except ValueError:
                raise ValueError(f"{path}: line {lineno(row)}: expected face corners v, v/vt, "
                                 f"v//vn or v/vt/vn with integer indices, found {corner!r} in "
                                 f"{lines[row].strip()!r}") from None
            has_t.append(bool(t))
    has_t = np.array(has_t, bool)
    if not has_t.any():
        return sizes, np.array(v_raw, np.int64), None
    if not has_t.all():
        row = rows[int(np.repeat(np.arange(len(sizes)), sizes)[np.argmin(has_t)])]
        raise ValueError(f"{path}: line {lineno(row)}: expected a `vt` index on every face corner "
                         f"(the file has some), found a corner without one: "
                         f"{lines[row].strip()!r}")
    return sizes, np.array(v_raw, np.int64), np.array(t_raw, np.int64)


def _obj_resolve(path, raw, so_far, total, key, face_line, rows, lines, lineno):
    """0-based indices from 1-based (or negative: relative to the ``so_far`` latest) ones."""
    index = np.where(raw > 0, raw - 1, np.where(raw < 0, so_far + raw, -1))
    bad = np.flatnonzero((index < 0) | (index >= total))
    if bad.size:
        row = rows[face_line[bad[0]]]
        raise ValueError(f"{path}: line {lineno(row)}: expected `{key}` indices referring to one "
                         f"of the {total} `{key}` lines (1 to {total}, or -1 back to "
                         f"-{int(so_far[bad[0]])} for those so far), found {int(raw[bad[0]])} in "
                         f"{lines[row].strip()!r}")
    return index


def _obj_labels(path, labels, names, what) -> np.ndarray:
    if len(names) > np.iinfo(np.int16).max:
        raise ValueError(f"{path}: expected at most {np.iinfo(np.int16).max} {what}, found "
                         f"{len(names)}")
    return np.array(labels, np.int16)


_PLY_SIZES = {"char": 1, "int8": 1, "uchar": 1, "uint8": 1, "short": 2, "int16": 2, "ushort": 2,
              "uint16": 2, "int": 4, "int32": 4, "uint": 4, "uint32": 4, "float": 4,
              "float32": 4, "double": 8, "float64": 8}


class _PlyHeader(NamedTuple):
    fmt: str                          # "ascii", "binary_little_endian" or "binary_big_endian"
    counts: dict                      # element name -> declared count, in file order
    row_bytes: dict                   # element name -> minimum bytes per binary row
    vertex_props: list                # names of the vertex element's properties
    data_start: int                   # byte offset just past end_header


def _ply_header(path: Path) -> _PlyHeader:
    with path.open("rb") as f:
        if f.readline().strip() != b"ply":
            raise ValueError(f"{path}: expected a PLY file starting with 'ply', found otherwise")
        fmt, counts, row_bytes, vertex_props, element = None, {}, {}, [], None
        for raw in iter(f.readline, b""):
            words = raw.decode("ascii", "replace").split()
            if words[:1] == ["end_header"]:
                return _PlyHeader(fmt, counts, row_bytes, vertex_props, f.tell())
            if words[:1] == ["format"] and len(words) > 1:
                fmt = words[1]
            elif words[:1] == ["element"] and len(words) == 3 and words[2].isdigit():
                element = words[1]
                counts[element], row_bytes[element] = int(words[2]), 0
            elif words[:1] == ["property"] and element is not None:
                if element == "vertex":
                    vertex_props.append(words[-1])
                # a list holds its count, then (at least) 3 corners for a face's indices
                # and, as far as the header tells, nothing for any other list
                sizes = [_PLY_SIZES.get(w, 0) for w in words[1:-1]]
                if words[1:2] == ["list"] and len(sizes) == 3:
                    corners = 3 if words[-1] in ("vertex_indices", "vertex_index") else 0
                    sizes = [sizes[1], corners * sizes[2]]
                row_bytes[element] += sum(sizes)
    raise ValueError(f"{path}: expected a PLY header ending in 'end_header', found none")


def _check_ply_length(path: Path, header: _PlyHeader) -> None:
    """Raise on data shorter than the header declares (trimesh would drop the missing faces or
    fail with no path): binary by bytes, a lower bound; ASCII by lines, one per element."""
    plural = {"vertex": "vertices"}
    declared = " and ".join(f"{n} {plural.get(name, name + 's')}"
                            for name, n in header.counts.items())
    if header.fmt == "ascii":
        with path.open("rb") as f:
            f.seek(header.data_start)
            found = sum(1 for line in f if line.strip())
        need = sum(header.counts.values())
        if found != need:
            problem = ("truncated, or the header is wrong" if found < need else
                       "the header is wrong, or the file has trailing data")
            raise ValueError(f"{path}: header declares {declared}, which need {need} data lines; "
                             f"the file has {found}: {problem}")
        return
    need = sum(header.counts[name] * header.row_bytes[name] for name in header.counts)
    found = path.stat().st_size - header.data_start
    if found < need:
        raise ValueError(f"{path}: header declares {declared}, which need at least {need} bytes "
                         f"of data; the file has {found}: truncated, or the header is wrong")


def _read_ply(path: Path, triangulate: bool) -> Mesh:
    header = _ply_header(path)
    counts = header.counts
    _check_ply_length(path, header)
    # fix_texture=False: trimesh would otherwise split vertices along UV seams
    mesh = _load_trimesh(path, file_type="ply", fix_texture=False)
    verts = np.asarray(mesh.vertices, np.float32)
    faces = np.asarray(mesh.faces, np.int32)
    if len(verts) != counts.get("vertex"):
        raise ValueError(f"{path}: expected {counts.get('vertex')} vertices (from the header), "
                         f"trimesh returned {len(verts)}")
    if len(faces) != counts.get("face") and not triangulate:
        raise ValueError(f"{path}: expected triangular faces, found polygons: the header "
                         f"declares {counts.get('face')} faces, they split into {len(faces)} "
                         "triangles")
    _check_mesh(path, verts, faces)
    return Mesh(verts, faces, _ply_uv(mesh, header.vertex_props, len(verts)), _colors(mesh))


def _ply_uv(mesh, vertex_props, n_verts):
    """Per-vertex UV straight from the vertex element: trimesh's own copy goes through the faces
    and leaves unreferenced vertices at zero."""
    names = next(((u, v) for u, v in (("texture_u", "texture_v"), ("u", "v"), ("s", "t"))
                  if {u, v} <= set(vertex_props)), None)
    if names is None:
        return None
    try:
        data = mesh.metadata["_ply_raw"]["vertex"]["data"]
        uv = np.stack([np.ravel(data[names[0]]), np.ravel(data[names[1]])], axis=-1)
    except (KeyError, ValueError, TypeError):  # trimesh internals changed: fall back to its uv
        uv = getattr(mesh.visual, "uv", None)
    return _uv(uv, n_verts)


def _uv(uv, n_verts):
    if uv is None or np.shape(uv) != (n_verts, 2):
        return None
    return np.asarray(uv, np.float32)


def _colors(mesh):
    if mesh.visual.kind != "vertex":
        return None
    return np.asarray(mesh.visual.vertex_colors[:, :3], np.float32) / 255.0


# ------------------------------------------------------------------------- mesh datasets

def _names(wanted) -> list[str]:
    # a bare string would otherwise be iterated character by character
    return [wanted] if isinstance(wanted, str) else [str(w) for w in wanted]


def _subdirs(folder: Path) -> list[str]:
    return sorted(p.name for p in folder.iterdir() if p.is_dir())


def _pick(folder: Path, wanted, what: str) -> list[str]:
    """Sorted sub-folder names of ``folder``, or ``wanted`` after checking each exists."""
    if wanted is None:
        names = _subdirs(folder)
        if not names:
            raise ValueError(f"{folder}: expected {what} folders, found none")
        return names
    names = _names(wanted)
    for name in names:
        if not (folder / name).is_dir():
            raise ValueError(f"{folder / name}: expected a {what} folder, found nothing there")
    return names


def _root(root) -> Path:
    root = Path(root)
    if not root.is_dir():
        raise ValueError(f"{root}: expected a dataset folder, found nothing there")
    return root


def _same_topology(ref_path, ref: Mesh, path, mesh: Mesh) -> None:
    if len(mesh.verts) != len(ref.verts):
        raise ValueError(f"{path}: expected {len(ref.verts)} vertices like {ref_path}, found "
                         f"{len(mesh.verts)}")
    if not np.array_equal(mesh.faces, ref.faces):
        raise ValueError(f"{path}: expected the same faces as {ref_path}, found different ones "
                         f"({len(mesh.faces)} vs {len(ref.faces)} faces)")


_COMA_FRAME = re.compile(r"^(?P<seq>.+)\.(?P<frame>\d+)\.ply$", re.IGNORECASE)


def load_coma(root, subjects=None, expressions=None) -> dict:
    """Load COMA (Ranjan et al. 2018): ``root/<subject>/<expression>/<seq>.<frame:06d>.ply``.

    ``subjects``/``expressions``: names to keep (default: every folder; a requested one missing
    under any chosen subject raises). Frames are ordered by subject, expression, frame number.
    Returns ``{"verts": (N, V, 3) float32 (metres, as stored), "faces": (F, 3) int32,
    "subject": (N,) str, "expression": (N,) str, "frame": (N,) int32, "paths": list of N}``.
    All meshes must share V and the faces; otherwise ValueError names the first offending file.
    """
    root = _root(root)
    items = []
    for subject in _pick(root, subjects, "subject"):
        for expression in _pick(root / subject, expressions, "expression"):
            folder = root / subject / expression
            found = []
            for path in folder.iterdir():
                if path.suffix.lower() != ".ply":
                    continue
                match = _COMA_FRAME.match(path.name)
                if match is None:
                    raise ValueError(f"{path}: expected a name <seq>.<frame:06d>.ply, found "
                                     f"{path.name}")
                found.append((int(match["frame"]), path))
            if not found:
                raise ValueError(f"{folder}: expected <seq>.<frame:06d>.ply files, found none")
            items += [(subject, expression, frame, p) for frame, p in sorted(found)]
    ref_path, ref = items[0][3], read_mesh(items[0][3])
    verts = np.empty((len(items),) + ref.verts.shape, np.float32)
    for n, (_, _, _, path) in enumerate(items):
        mesh = ref if n == 0 else read_mesh(path)
        _same_topology(ref_path, ref, path, mesh)
        verts[n] = mesh.verts
    return {"verts": verts, "faces": ref.faces,
            "subject": np.array([i[0] for i in items]),
            "expression": np.array([i[1] for i in items]),
            "frame": np.array([i[2] for i in items], np.int32),
            "paths": [i[3] for i in items]}


def load_facewarehouse(root, testers=None, *, triangulate: bool = False) -> dict:
    """Load FaceWarehouse (Cao et al. 2014): ``root/Tester_<i>/Blendshape/shape_<j>.obj``.

    ``testers``: tester numbers i (1..150) to load, default every ``Tester_<i>`` folder;
    j runs over 0..46 (``shape_0`` is neutral). ``triangulate`` is passed to ``read_mesh``.
    Returns ``{"verts": (I, 47, V, 3) float32, "faces": (F, 3) int32, "tester": (I,) int32}``.
    Raises ValueError listing the missing files, or naming both files when two disagree in
    vertex count or faces.
    """
    root = _root(root)
    if testers is None:
        testers = sorted(int(p.name[7:]) for p in root.glob("Tester_*")
                         if p.is_dir() and p.name[7:].isdigit())
        if not testers:
            raise ValueError(f"{root}: expected Tester_<i> folders, found none")
    testers = [int(t) for t in testers]
    paths = [[root / f"Tester_{t}" / "Blendshape" / f"shape_{j}.obj"
              for j in range(FW_EXPRESSIONS)] for t in testers]
    missing = [p for row in paths for p in row if not p.is_file()]
    if missing:
        listed = "\n  ".join(map(str, missing[:10]))
        more = f"\n  ... and {len(missing) - 10} more" if len(missing) > 10 else ""
        raise ValueError(f"{root}: expected FaceWarehouse files, {len(missing)} missing:"
                         f"\n  {listed}{more}")
    ref_path = paths[0][0]
    ref = read_mesh(ref_path, triangulate=triangulate)
    verts = np.empty((len(testers), FW_EXPRESSIONS) + ref.verts.shape, np.float32)
    for i, row in enumerate(paths):
        for j, path in enumerate(row):
            mesh = ref if (i, j) == (0, 0) else read_mesh(path, triangulate=triangulate)
            _same_topology(ref_path, ref, path, mesh)
            verts[i, j] = mesh.verts
    return {"verts": verts, "faces": ref.faces, "tester": np.array(testers, np.int32)}


DFAUST_FILES = ("registrations_m.hdf5", "registrations_f.hdf5")
DFAUST_VERTICES = 6890  # the SMPL topology of the DFAUST registrations
_DFAUST_KEY = re.compile(r"^(?P<subject>\d+)_(?P<sequence>.+)$")


def load_dfaust(root, subjects=None, sequences=None, *,
                n_vertices: Optional[int] = DFAUST_VERTICES) -> dict:
    """Load the DFAUST registrations (Bogo et al. 2017): ``root/registrations_{m,f}.hdf5``.

    Layout: each HDF5 file (males ``_m``, females ``_f``) holds one dataset per sequence, named
    ``<subject id>_<sequence>`` (``50002_chicken_wings``; the sequence name may contain ``_``),
    of shape (V, 3, T) float in metres (V = 6890), and a ``faces`` dataset (F, 3) (F = 13776).
    ``subjects``: ids to keep (str or int, e.g. ``50002``); ``sequences``: sequence names to
    keep (``"chicken_wings"``); default all. Both files must exist unless ``subjects`` is given,
    in which case the present ones are searched. ``n_vertices``: the V every sequence must have
    (None: any V, the same for all).
    Returns ``{"verts": list of S arrays (T_s, V, 3) float32 in millimetres (converted from the
    stored metres), "faces": (F, 3) int32, "subject": (S,) str, "sequence": (S,) str,
    "name": (S,) str (the dataset names), "paths": list of S files}``, sorted by name. Raises
    ValueError naming the file (and dataset) on a missing file, subject or sequence, a bad
    shape or vertex count, NaN/inf, or faces that differ between the files.
    """
    import h5py  # optional at import time: only DFAUST needs it

    root = _root(root)
    files = [root / name for name in DFAUST_FILES]
    missing = [f for f in files if not f.is_file()]
    if len(missing) == len(files) or (subjects is None and missing):
        raise ValueError(f"{missing[0]}: expected the DFAUST registrations file, found nothing "
                         "there")
    files = [f for f in files if f not in missing]
    wanted_subjects = None if subjects is None else set(_names(subjects))
    wanted_sequences = None if sequences is None else set(_names(sequences))
    items, faces, faces_path = {}, None, None
    seen_subjects, seen_sequences = set(), set()   # before the sequence filter / of kept subjects
    for path in files:
        with h5py.File(path, "r") as h5:
            if "faces" not in h5:
                raise ValueError(f"{path}: expected a 'faces' dataset, found only "
                                 f"{sorted(h5.keys())[:5]}")
            f = _dfaust_faces(path, h5["faces"][()])
            if faces is None:
                faces, faces_path = f, path
            elif not np.array_equal(f, faces):
                raise ValueError(f"{path}: expected the same faces as {faces_path}, found "
                                 f"different ones ({len(f)} vs {len(faces)} faces)")
            for key in h5.keys():
                if key == "faces":
                    continue
                match = _DFAUST_KEY.match(key)
                if match is None:
                    raise ValueError(f"{path}: expected datasets named <subject id>_<sequence>, "
                                     f"found {key!r}")
                if wanted_subjects is not None and match["subject"] not in wanted_subjects:
                    continue
                seen_subjects.add(match["subject"])
                seen_sequences.add(match["sequence"])
                if wanted_sequences is not None and match["sequence"] not in wanted_sequences:
                    continue
                if key in items:
                    raise ValueError(f"{path}: expected each sequence once, found {key!r} also "
                                     f"in {items[key][2]}")
                items[key] = (match["subject"], match["sequence"], path,
                              _dfaust_sequence(path, key, h5[key][()], n_vertices))
    for what, wanted, seen in (("subjects", wanted_subjects, seen_subjects),
                               ("sequences", wanted_sequences, seen_sequences)):
        absent = sorted((wanted or set()) - seen)
        if absent:
            among = "" if what == "subjects" or subjects is None else " of the chosen subjects"
            raise ValueError(f"{root}: expected {what} {absent}{among} in "
                             f"{[f.name for f in files]}, found none")
    if not items:
        raise ValueError(f"{root}: expected DFAUST sequences in {[f.name for f in files]}, "
                         "found none")
    names = sorted(items)
    n_v = items[names[0]][3].shape[1]
    for key in names:
        if items[key][3].shape[1] != n_v:
            raise ValueError(f"{items[key][2]}: {key}: expected {n_v} vertices like {names[0]}, "
                             f"found {items[key][3].shape[1]}")
    if faces.max() >= n_v:
        raise ValueError(f"{faces_path}: expected face indices in [0, {n_v}), found "
                         f"{int(faces.max())}")
    return {"verts": [items[k][3] for k in names], "faces": faces,
            "subject": np.array([items[k][0] for k in names]),
            "sequence": np.array([items[k][1] for k in names]),
            "name": np.array(names), "paths": [items[k][2] for k in names]}


def _dfaust_faces(path, faces) -> np.ndarray:
    faces = np.asarray(faces)
    if faces.ndim != 2 or faces.shape[1] != 3 or len(faces) == 0:
        raise ValueError(f"{path}: expected faces of shape (F, 3), found {faces.shape}")
    if not np.issubdtype(faces.dtype, np.integer):
        if not (np.isfinite(faces).all() and np.array_equal(faces, np.round(faces))):
            raise ValueError(f"{path}: expected integer face indices, found {faces.dtype} "
                             "values that are not whole numbers")
    if faces.min() < 0:
        raise ValueError(f"{path}: expected face indices >= 0, found {faces.min()}")
    return faces.astype(np.int32)


def _dfaust_sequence(path, key, data, n_vertices) -> np.ndarray:
    data = np.asarray(data)
    if data.ndim != 3 or data.shape[1] != 3 or data.shape[2] == 0:
        raise ValueError(f"{path}: {key}: expected a (V, 3, T) array with T >= 1, found "
                         f"{data.shape}")
    if n_vertices is not None and data.shape[0] != n_vertices:
        raise ValueError(f"{path}: {key}: expected {n_vertices} vertices, found {data.shape[0]}")
    if not np.isfinite(data).all():
        raise ValueError(f"{path}: {key}: expected finite coordinates, found NaN/inf")
    # (V, 3, T) metres -> (T, V, 3) millimetres
    return np.ascontiguousarray(np.moveaxis(data, 2, 0) * 1000.0, dtype=np.float32)


MANO_FOLDER = "handsOnly_REGISTRATIONS_r_lm___POSES"
MANO_VERTICES = 778
_MANO_NAME = re.compile(r"^(?P<subject>[^_]+)_(?P<pose>.+?)(?P<hand>[lr])\.ply$", re.IGNORECASE)
_MANO_HANDS = {"right": ("r",), "left": ("l",), "both": ("l", "r")}


def load_mano(root, hands: str = "right", *, n_vertices: Optional[int] = MANO_VERTICES) -> dict:
    """Load the MANO registered hands (Romero et al. 2017) from the MANO website's
    ``handsOnly_REGISTRATIONS_r_lm___POSES/`` folder (``root`` is that folder or holds it).

    Layout: one PLY mesh per registration, named ``<subject>_<pose><hand>.ply`` with hand ``r``
    or ``l`` (``01_01r.ply``), V = 778 vertices in metres. ``hands``: ``"right"`` (default;
    the thesis trains on the 777 right hands), ``"left"`` or ``"both"`` (needs identical faces
    on both sides). ``n_vertices``: the V every mesh must have (None: any V, the same for all).
    Returns ``{"verts": (N, V, 3) float32 in millimetres (converted from metres), "faces":
    (F, 3) int32, "name": (N,) str (file stems), "subject": (N,) str, "hand": (N,) str "r"/"l",
    "paths": list of N}``, sorted by name. Raises ValueError naming the file on a name outside
    the pattern, a wrong vertex count, different faces, or a folder with no chosen hand.
    """
    root = _root(root)
    folder = root / MANO_FOLDER if (root / MANO_FOLDER).is_dir() else root
    if hands not in _MANO_HANDS:
        raise ValueError(f"hands: expected one of {sorted(_MANO_HANDS)}, found {hands!r}")
    items = []
    for path in folder.iterdir():
        if path.suffix.lower() != ".ply":
            continue
        match = _MANO_NAME.match(path.name)
        if match is None:
            raise ValueError(f"{path}: expected a name <subject>_<pose><r|l>.ply, found "
                             f"{path.name}")
        if match["hand"].lower() in _MANO_HANDS[hands]:
            items.append((path.stem, match["subject"], match["hand"].lower(), path))
    if not items:
        raise ValueError(f"{folder}: expected <subject>_<pose><r|l>.ply files of {hands} hands, "
                         "found none")
    items.sort()
    ref_path, ref = items[0][3], read_mesh(items[0][3])
    if n_vertices is not None and len(ref.verts) != n_vertices:
        raise ValueError(f"{ref_path}: expected {n_vertices} vertices, found {len(ref.verts)}")
    verts = np.empty((len(items),) + ref.verts.shape, np.float32)
    for n, (_, _, _, path) in enumerate(items):
        mesh = ref if n == 0 else read_mesh(path)
        _same_topology(ref_path, ref, path, mesh)
        verts[n] = mesh.verts.astype(np.float64) * 1000.0  # metres -> millimetres
    return {"verts": verts, "faces": ref.faces,
            "name": np.array([i[0] for i in items]), "subject": np.array([i[1] for i in items]),
            "hand": np.array([i[2] for i in items]), "paths": [i[3] for i in items]}


# ------------------------------------------------------------------------------ landmarks

def read_pts(path, n_points: Optional[int] = None) -> Float[np.ndarray, "n 2"]:
    """Read an iBUG ``.pts`` file into (N, 2) float32 (x, y).

    Coordinates are kept as stored. The iBUG convention is 1-based pixel positions (the centre
    of the top-left pixel is (1, 1)); subtract 1 for 0-based pixel-centre coordinates. With
    ``n_points`` the count must match. Raises ValueError on a malformed header, a point count
    disagreeing with ``n_points:`` (or ``n_points``) and non-numeric or short rows.
    """
    path = Path(path)
    if not path.is_file():
        raise ValueError(f"{path}: expected a .pts file, found nothing there")
    lines = [(k, s.strip()) for k, s in enumerate(path.read_text(errors="replace").splitlines(), 1)
             if s.strip()]
    head = [s for _, s in lines[:3]]
    count = re.fullmatch(r"n_points:\s*(\d+)", head[1]) if len(head) > 1 else None
    if len(head) < 3 or not head[0].startswith("version:") or count is None or head[2] != "{":
        raise ValueError(f"{path}: expected a header 'version: 1', 'n_points: N', '{{', found "
                         f"{head!r}")
    if lines[-1][1] != "}":
        raise ValueError(f"{path}: expected a closing '}}', found {lines[-1][1]!r} on line "
                         f"{lines[-1][0]}")
    rows = lines[3:-1]
    declared = int(count[1])
    if len(rows) != declared or (n_points is not None and declared != n_points):
        expected = declared if n_points is None else n_points
        raise ValueError(f"{path}: expected {expected} points, found {len(rows)} rows "
                         f"(header says {declared})")
    pts = np.empty((len(rows), 2), np.float32)
    for n, (lineno, row) in enumerate(rows):
        try:
            x, y = (float(w) for w in row.split())
        except ValueError:
            raise ValueError(f"{path}: line {lineno}: expected two numbers 'x y', found "
                             f"{row!r}") from None
        pts[n] = x, y
    if not np.isfinite(pts).all():
        raise ValueError(f"{path}: expected finite coordinates, found NaN/inf")
    return pts


def write_pts(path, pts: Float[np.ndarray, "n 2"]) -> None:
    """Write (N, 2) points as an iBUG ``.pts`` file, coordinates as given (1-based by convention).

    Values are written in the shortest form that reads back to the same float32.
    """
    pts = np.asarray(pts, np.float32)
    if pts.ndim != 2 or pts.shape[1] != 2:
        raise ValueError(f"{path}: expected points of shape (N, 2), found {pts.shape}")
    if not np.isfinite(pts).all():
        raise ValueError(f"{path}: expected finite points, found NaN/inf")
    rows = [f"{_shortest(x)} {_shortest(y)}" for x, y in pts]
    Path(path).write_text("version: 1\nn_points:  %d\n{\n%s}\n"
                          % (len(pts), "".join(r + "\n" for r in rows)))


def _shortest(value: np.float32) -> str:
    return np.format_float_positional(value, unique=True, trim="0")


def read_image(path) -> Float[np.ndarray, "h w 3"]:
    """Read an image with OpenCV as (H, W, 3) float32 RGB in [0, 1] (8-bit sources, /255)."""
    image = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if image is None:
        raise ValueError(f"{path}: expected a readable image, OpenCV could not read it")
    return cv2.cvtColor(image, cv2.COLOR_BGR2RGB).astype(np.float32) / 255.0


def read_video(path, positions=None) -> Float[np.ndarray, "t h w 3"]:
    """Read frames of a video with ``cv2.VideoCapture`` as (T, H, W, 3) float32 RGB in [0, 1].

    ``positions``: 0-based frame positions to keep (any order, returned in that order; default
    all). Decodes sequentially, since seeking is unreliable in many codecs. Raises ValueError
    if the file cannot be opened or ends before the last requested position.
    """
    cap = cv2.VideoCapture(str(path))
    if not cap.isOpened():
        raise ValueError(f"{path}: expected a readable video, OpenCV could not open it")
    wanted = None if positions is None else [int(p) for p in positions]
    if wanted and min(wanted) < 0:
        raise ValueError(f"{path}: expected frame positions >= 0, found {min(wanted)}")
    last = None if wanted is None else max(wanted, default=-1)
    keep, frames, position = set(wanted or ()), {}, 0
    try:
        while last is None or position <= last:
            ok, frame = cap.read()
            if not ok:
                break
            if wanted is None or position in keep:
                frames[position] = cv2.cvtColor(frame, cv2.COLOR_BGR2RGB)
            position += 1
    finally:
        cap.release()
    if wanted is None:
        wanted = list(range(position))
    if last is not None and last >= position:
        raise ValueError(f"{path}: expected a frame at position {last}, the video has only "
                         f"{position} frames")
    if not wanted:
        raise ValueError(f"{path}: expected at least one frame, found none")
    return np.stack([frames[p] for p in wanted]).astype(np.float32) / 255.0


class Sample300W(NamedTuple):
    """One 300-W face: image path, landmarks (68, 2) float32 as stored (1-based), subset name."""

    image_path: Path
    landmarks: Float[np.ndarray, "68 2"]
    subset: str


def load_300w(root, subsets=None, *, strict: bool = True) -> list[Sample300W]:
    """Load 300-W: subset folders (``afw``, ``helen/trainset``, ``300W/01_Indoor`` ...) of images
    (.jpg/.jpeg/.png) each beside a 68-point ``.pts`` of the same stem.

    ``subsets``: folder paths relative to ``root``, searched recursively and labelled as given;
    default every folder holding such files, labelled by its relative path. Images are not
    decoded (use ``read_image``). An image without ``.pts`` or the reverse raises, or with
    ``strict=False`` is skipped with one warning giving the count. Sorted by subset, then path.
    """
    root = _root(root)
    if subsets is None:
        groups = {}
        for f in root.rglob("*"):
            groups.setdefault(f.parent.relative_to(root).as_posix(), []).append(f)
    else:
        groups = {}
        for s in _names(subsets):
            folder = root / s
            if not folder.is_dir():
                raise ValueError(f"{folder}: expected a 300-W subset folder, found nothing there")
            groups[s] = list(folder.rglob("*"))
    samples, unpaired = [], []
    for subset, files in sorted(groups.items()):
        images, pts = {}, {}
        for f in files:
            key = (f.parent, f.stem)
            if f.suffix.lower() == ".pts":
                pts[key] = f
            elif f.suffix.lower() in IMAGE_SUFFIXES:
                if key in images:
                    raise ValueError(f"{f}: expected one image per stem, found also "
                                     f"{images[key]}")
                images[key] = f
        unpaired += [images[k] for k in images.keys() - pts.keys()]
        unpaired += [pts[k] for k in pts.keys() - images.keys()]
        samples += [Sample300W(images[k], read_pts(pts[k], 68), subset)
                    for k in sorted(images.keys() & pts.keys())]
    if unpaired:
        unpaired.sort()
        if strict:
            listed = "\n  ".join(map(str, unpaired[:10]))
            raise ValueError(f"{root}: expected every image beside a .pts of the same stem, "
                             f"found {len(unpaired)} unpaired files:\n  {listed}")
        warnings.warn(f"load_300w: skipped {len(unpaired)} unpaired files under {root} "
                      f"(first: {unpaired[0]})", stacklevel=2)
    if not samples:
        raise ValueError(f"{root}: expected image/.pts pairs, found none")
    return samples


class Video300VW(NamedTuple):
    """One 300-VW video: landmarks (T, 68, 2) float32 as stored; frame_number (T,) int32 as in
    the file names (1-based: ``000001.pts`` annotates the first frame of vid.avi); frames
    (T, H, W, 3) float32 RGB in [0, 1], or None unless requested."""

    landmarks: Float[np.ndarray, "t 68 2"]
    frame_number: Int[np.ndarray, " t"]
    frames: Optional[Float[np.ndarray, "t h w 3"]] = None


def load_300vw(root, videos=None, read_frames: bool = False) -> dict[str, Video300VW]:
    """Load 300-VW: ``root/<id>/vid.avi`` and ``root/<id>/annot/<frame:06d>.pts``.

    ``videos``: ids to load (strings like ``"001"``; ints are zero-padded to 3 digits), default
    every folder with an ``annot`` folder. With ``read_frames`` the annotated frames are decoded
    with OpenCV (float32: about 3.7 MB per 640x480 frame). Returns ``{id: Video300VW}``.
    """
    root = _root(root)
    if videos is None:
        ids = [n for n in _subdirs(root) if (root / n / "annot").is_dir()]
        if not ids:
            raise ValueError(f"{root}: expected <id>/annot folders, found none")
    else:
        videos = [videos] if isinstance(videos, (str, int)) else videos
        ids = [f"{v:03d}" if isinstance(v, int) else str(v) for v in videos]
    out = {}
    for vid in ids:
        annot = root / vid / "annot"
        if not annot.is_dir():
            raise ValueError(f"{annot}: expected a 300-VW annotation folder, found nothing there")
        files = sorted(annot.glob("*.pts"))
        for f in files:
            if not f.stem.isdigit():
                raise ValueError(f"{f}: expected a name <frame:06d>.pts, found {f.name}")
        if not files:
            raise ValueError(f"{annot}: expected <frame:06d>.pts files, found none")
        files.sort(key=lambda f: int(f.stem))
        number = np.array([int(f.stem) for f in files], np.int32)
        if number.min() < 1:
            raise ValueError(f"{annot}: expected 1-based frame numbers, found {number.min()}")
        landmarks = np.stack([read_pts(f, 68) for f in files])
        frames = None
        if read_frames:
            video = root / vid / "vid.avi"
            if not video.is_file():
                raise ValueError(f"{video}: expected the video file, found nothing there")
            frames = read_video(video, number - 1)
        out[vid] = Video300VW(landmarks, number, frames)
    return out
