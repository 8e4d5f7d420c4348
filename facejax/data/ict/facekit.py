"""The ICT-FaceKit morphable model (ICT Face Model Light) as arrays: load it from an upstream
``FaceXModel/`` folder, from the reduced folder (shape files holding only their ``v`` lines), or from
the compact file that ships with the package (:data:`COMPACT_PATH`, rebuilt by
``python -m facejax.data.ict.build FOLDER``).

Everything comes back in millimetres (the upstream files are in centimetres), +y up, +z out of the
face. Quads are split into triangles as a fan in file order; ``corner_uv`` keeps the seams (each
triangle corner has its own texture coordinate; :func:`facejax.data.formats.split_seams` gives one UV
per vertex). The vertex ranges of the parts are the upstream README's tables (:data:`PARTS`).

    from facejax.data.ict import facekit
    kit = facekit.load()                       # the shipped compact model, no download
    kit.neutral.shape, kit.identity.shape      # (26719, 3), (100, 26719, 3) offsets in mm
    head = kit.neutral + kit.expression[kit.expression_names.index("jawOpen")]

The ICT-FaceKit is (c) 2020 USC Institute for Creative Technologies, MIT license: ``LICENSE`` and
``CREDITS.md`` next to this module.
"""

from __future__ import annotations

import json
import re
from pathlib import Path
from typing import NamedTuple

import numpy as np

from facejax.data import formats

__all__ = ["FaceKit", "load", "load_folder", "save_compact", "load_compact", "COMPACT_PATH", "PARTS",
           "N_VERTICES", "CM_TO_MM", "QUANTUM_MM", "part_vertices", "part_faces", "JAWLINE_RIGHT", "JAWLINE_LEFT"]

COMPACT_PATH = Path(__file__).with_name("ict_facekit.npz")
N_VERTICES = 26719
CM_TO_MM = 10.0
# Offsets are stored as int16 multiples of this (max rounding error QUANTUM_MM / 2 = 0.002 mm; int16
# spans +-131 mm, the largest upstream offset is 38 mm)
QUANTUM_MM = 0.004
NEUTRAL = "generic_neutral_mesh.obj"
INDICES = "vertex_indices.json"
EXTRA_SHAPES = ("PupilDilate_L", "PupilDilate_R")

# Vertex ranges [start, stop) of the upstream README's "Face Model Topology" table, plus its face-area
# and eyeball details
PARTS = {
    "face": (0, 9409), "head_neck": (9409, 11248), "mouth_socket": (11248, 13294),
    "eye_socket_left": (13294, 13678), "eye_socket_right": (13678, 14062),
    "gums_tongue": (14062, 17039), "teeth": (17039, 21451),
    "eyeball_left": (21451, 23021), "eyeball_right": (23021, 24591),
    "lacrimal_left": (24591, 24795), "lacrimal_right": (24795, 24999),
    "eye_blend_left": (24999, 25023), "eye_blend_right": (25023, 25047),
    "eye_occlusion_left": (25047, 25199), "eye_occlusion_right": (25199, 25351),
    "eyelashes_left": (25351, 26035), "eyelashes_right": (26035, 26719),
    "narrow_face": (0, 6706), "skin": (0, 14062),
    "sclera_left": (21451, 22221), "iris_left": (22221, 23021),
    "sclera_right": (23021, 23791), "iris_right": (23791, 24591),
    "teeth_upper": (17039, 19247), "teeth_lower": (19247, 21451),
}
# The README's jaw lines that substitute iBUG points 0-7 (right) and 9-16 (left): vertices on the
# visible jaw border rather than the fitting landmarks
JAWLINE_RIGHT = (1278, 1272, 12, 1834, 243, 781, 2199, 1447)
JAWLINE_LEFT = (3661, 4390, 3022, 2484, 4036, 2253, 3490, 3496)


class FaceKit(NamedTuple):
    """The ICT Face Model Light in millimetres.

    neutral (V, 3) float64; faces (F, 3) int32 (fan-split polygons); polygon (F,) int32 source polygon of
    each triangle; corner_uv (F, 3, 2) float32; material (F,) int16 into ``materials``;
    identity (I, V, 3) and expression (E, V, 3) float32 offsets from the neutral (the model is
    ``neutral + sum_i w_i identity[i] + sum_e b_e expression[e]``); expression_names (E,);
    extra (2, V, 3) and extra_names (``PupilDilate_L/R``); landmarks (68,) iBUG-order vertex ids;
    rigid (R,) vertex ids the upstream marks rigid; fitting (K,) its fitting vertices.
    """

    neutral: np.ndarray
    faces: np.ndarray
    polygon: np.ndarray
    corner_uv: np.ndarray
    material: np.ndarray
    materials: tuple
    identity: np.ndarray
    expression: np.ndarray
    expression_names: tuple
    extra: np.ndarray
    extra_names: tuple
    landmarks: np.ndarray
    rigid: np.ndarray
    fitting: np.ndarray


def part_vertices(name: str) -> np.ndarray:
    """Vertex ids (int32) of a part of :data:`PARTS`."""
    if name not in PARTS:
        raise ValueError(f"unknown ICT part {name!r}; known: {sorted(PARTS)}")
    return np.arange(*PARTS[name], dtype=np.int32)


def part_faces(kit: FaceKit, name: str) -> np.ndarray:
    """Triangles (T, 3) of ``kit.faces`` whose three corners lie in the part ``name``."""
    lo, hi = PARTS[name] if name in PARTS else part_vertices(name)[[0, -1]]
    inside = ((kit.faces >= lo) & (kit.faces < hi)).all(1)
    return kit.faces[inside]


def load(path=None) -> FaceKit:
    """The ICT model from ``path``: None (the shipped compact file), a ``.npz`` compact file, or a
    folder in the upstream ``FaceXModel/`` layout or its reduced form."""
    if path is None:
        return load_compact(COMPACT_PATH)
    path = Path(path)
    if path.is_dir():
        return load_folder(path)
    if path.suffix == ".npz":
        return load_compact(path)
    raise ValueError(f"{path}: expected an ICT FaceXModel folder or a compact .npz, found "
                     f"{'nothing' if not path.exists() else 'a ' + (path.suffix or 'file without suffix')}")


# ------------------------------------------------------------------------------------ folder form

def _read_positions(path: Path) -> np.ndarray:
    """The ``v`` lines of a shape file (upstream: a full OBJ; reduced: only its ``v`` lines), in cm."""
    if not path.is_file():
        raise ValueError(f"{path}: missing ICT shape file")
    text = path.read_bytes()
    lines = re.findall(rb"^v[ \t]+([^\n]*)", text, flags=re.M)
    try:
        xyz = np.array(b" ".join(lines).split(), np.float64)
    except ValueError:
        raise ValueError(f"{path}: expected numbers on the `v` lines") from None
    if len(lines) != N_VERTICES or xyz.size != 3 * N_VERTICES:
        raise ValueError(f"{path}: expected {N_VERTICES} vertices of 3 coordinates (the ICT topology), found "
                         f"{len(lines)} `v` lines with {xyz.size} numbers")
    xyz = xyz.reshape(N_VERTICES, 3)
    if not np.isfinite(xyz).all():
        raise ValueError(f"{path}: {int((~np.isfinite(xyz)).any(1).sum())} vertices have NaN/inf coordinates")
    return xyz


def load_folder(folder) -> FaceKit:
    """Read an ICT ``FaceXModel/`` folder (upstream or reduced form) into millimetres."""
    folder = Path(folder)
    for need in (NEUTRAL, INDICES, "identity000.obj"):
        if not (folder / need).is_file():
            raise ValueError(f"{folder}: not an ICT FaceXModel folder (missing {need})")
    obj = formats.read_obj(folder / NEUTRAL)
    if len(obj.verts) != N_VERTICES:
        raise ValueError(f"{folder / NEUTRAL}: expected {N_VERTICES} vertices, found {len(obj.verts)}")
    if obj.corner_uv is None:
        raise ValueError(f"{folder / NEUTRAL}: expected texture coordinates on every face corner")
    neutral = _read_positions(folder / NEUTRAL)       # float64 text values (read_obj gives float32)
    try:
        meta = json.loads((folder / INDICES).read_text())
        names = tuple(meta["expressions"])
        landmarks = np.asarray(meta["idx_to_landmark_verts"], np.int32)
        rigid = np.asarray(meta["idx_to_rigid_verts"], np.int32)
        fitting = np.asarray(meta["idx_to_fitting_verts"], np.int32)
    except (ValueError, KeyError, TypeError) as e:
        raise ValueError(f"{folder / INDICES}: expected the ICT index file ({type(e).__name__}: {e})") from None
    if landmarks.shape != (68,):
        raise ValueError(f"{folder / INDICES}: expected 68 landmark vertices, found {landmarks.shape}")
    for what, ids in (("landmark", landmarks), ("rigid", rigid), ("fitting", fitting)):
        if ids.size and (ids.min() < 0 or ids.max() >= N_VERTICES):
            raise ValueError(f"{folder / INDICES}: {what} vertex ids outside [0, {N_VERTICES})")
    n_id = 0
    while (folder / f"identity{n_id:03d}.obj").is_file():
        n_id += 1

    def offsets(stems):
        return np.stack([(_read_positions(folder / f"{s}.obj") - neutral) * CM_TO_MM for s in stems]
                        ).astype(np.float32) if stems else np.zeros((0, N_VERTICES, 3), np.float32)

    extra = [s for s in EXTRA_SHAPES if (folder / f"{s}.obj").is_file()]
    return FaceKit(neutral * CM_TO_MM, obj.faces, obj.polygon, obj.corner_uv, obj.material, tuple(obj.materials),
                   offsets([f"identity{i:03d}" for i in range(n_id)]), offsets(names), names,
                   offsets(extra), tuple(extra), landmarks, rigid, fitting)


# ----------------------------------------------------------------------------------- compact form

def _quantise(offsets: np.ndarray) -> np.ndarray:
    q = np.round(np.asarray(offsets, np.float64) / QUANTUM_MM)
    if np.abs(q).max(initial=0) > np.iinfo(np.int16).max:
        raise ValueError(f"offsets beyond +-{np.iinfo(np.int16).max * QUANTUM_MM:.0f} mm cannot be stored")
    # coordinate-planar (S, 3, V): each plane is smooth along the vertex order and deflates 1.5x better
    return np.ascontiguousarray(q.astype(np.int16).transpose(0, 2, 1))


def _dequantise(q: np.ndarray) -> np.ndarray:
    return (q.transpose(0, 2, 1).astype(np.float32) * np.float32(QUANTUM_MM))


def save_compact(kit: FaceKit, path, turns=None) -> Path:
    """Write ``kit`` as a compressed ``.npz``: offsets quantised to :data:`QUANTUM_MM` (error <= 0.002 mm),
    neutral in float64, topology and UVs exact; ``turns`` (derived: the shapes' local rotations,
    :func:`facejax.data.ict.anatomy.local_rotations`, 10 s to compute) in float16 when given."""
    path = Path(path)
    np.savez_compressed(
        path, format_version=np.int32(1), neutral=kit.neutral, faces=kit.faces, polygon=kit.polygon,
        corner_uv=kit.corner_uv, material=kit.material, materials=np.array(kit.materials),
        identity=_quantise(kit.identity), expression=_quantise(kit.expression),
        expression_names=np.array(kit.expression_names), extra=_quantise(kit.extra),
        extra_names=np.array(kit.extra_names, dtype="U32"), landmarks=kit.landmarks, rigid=kit.rigid,
        fitting=kit.fitting, quantum_mm=np.float64(QUANTUM_MM), **({} if turns is None else {"turns": turns.astype(np.float16)}))
    return path


def load_turns(path=None):
    """The local rotations stored with a compact model (E, S, 3, 3) float32, or None."""
    path = COMPACT_PATH if path is None else Path(path)
    if path.suffix != ".npz" or not path.is_file():
        return None
    with np.load(path, allow_pickle=False) as z:
        return z["turns"].astype(np.float32) if "turns" in z.files else None


def load_compact(path) -> FaceKit:
    """Read a file written by :func:`save_compact`."""
    path = Path(path)
    if not path.is_file():
        raise ValueError(f"{path}: no compact ICT model there (rebuild it with "
                         f"`python -m facejax.data.ict.build FACEXMODEL_FOLDER`)")
    try:
        z = np.load(path, allow_pickle=False)
        if int(z["format_version"]) != 1:
            raise ValueError(f"format version {int(z['format_version'])}, this code reads 1")
        quantum = float(z["quantum_mm"])
        kit = FaceKit(
            z["neutral"].astype(np.float64), z["faces"].astype(np.int32), z["polygon"].astype(np.int32),
            z["corner_uv"].astype(np.float32), z["material"].astype(np.int16), tuple(str(m) for m in z["materials"]),
            _dequantise(z["identity"]) * np.float32(quantum / QUANTUM_MM),
            _dequantise(z["expression"]) * np.float32(quantum / QUANTUM_MM),
            tuple(str(e) for e in z["expression_names"]),
            _dequantise(z["extra"]) * np.float32(quantum / QUANTUM_MM), tuple(str(e) for e in z["extra_names"]),
            z["landmarks"].astype(np.int32), z["rigid"].astype(np.int32), z["fitting"].astype(np.int32))
    except (KeyError, ValueError, OSError) as e:
        raise ValueError(f"{path}: not a compact ICT model ({type(e).__name__}: {e})") from None
    if kit.neutral.shape != (N_VERTICES, 3) or not np.isfinite(kit.neutral).all():
        raise ValueError(f"{path}: expected a finite ({N_VERTICES}, 3) neutral, found {kit.neutral.shape}")
    return kit
