"""Mesh files and argument checks shared by the Mitsuba scene builders (:mod:`facejax.synth.head`,
:mod:`facejax.synth.ict_head`): binary PLYs named by their content, written once per process into a
temporary folder removed at exit."""

from __future__ import annotations

import atexit
import hashlib
import shutil
import tempfile
from pathlib import Path

import numpy as np

__all__ = ["write_once", "ply", "mesh_shape", "check_rgb", "check_seed"]

_DIR: list[Path] = []


def _folder() -> Path:
    if not _DIR:
        d = Path(tempfile.mkdtemp(prefix="facejax-scene-"))
        atexit.register(shutil.rmtree, d, True)
        _DIR.append(d)
    return _DIR[0]


def write_once(data: bytes, suffix: str) -> str:
    """``data`` in the process's folder under a name from its content (written once, atomically)."""
    path = _folder() / f"{hashlib.sha1(data).hexdigest()[:20]}{suffix}"
    if not path.exists():
        tmp = path.with_suffix(".tmp")
        tmp.write_bytes(data)
        tmp.replace(path)
    return str(path)


def ply(verts, faces, uv=None, normals=None) -> str:
    """A binary PLY (float32 positions, optional normals and UVs; int32 triangles) named by its content,
    so the same mesh is written once per process. Returns its file name."""
    cols = {"x": verts[:, 0], "y": verts[:, 1], "z": verts[:, 2]}
    if normals is not None:
        cols.update(nx=normals[:, 0], ny=normals[:, 1], nz=normals[:, 2])
    if uv is not None:
        cols.update(u=uv[:, 0], v=uv[:, 1])
    vert = np.empty(len(verts), dtype=[(k, "<f4") for k in cols])
    for k, c in cols.items():
        vert[k] = c
    face = np.empty(len(faces), dtype=[("n", "u1"), ("i", "<i4", (3,))])
    face["n"], face["i"] = 3, faces
    header = (f"ply\nformat binary_little_endian 1.0\nelement vertex {len(verts)}\n"
              + "".join(f"property float {k}\n" for k in cols)
              + f"element face {len(faces)}\nproperty list uchar int vertex_indices\nend_header\n").encode()
    return write_once(header + vert.tobytes() + face.tobytes(), ".ply")


def mesh_shape(verts, faces, bsdf: dict, uv=None, normals=None) -> dict:
    """A Mitsuba ``ply`` shape dict of a triangle mesh with material ``bsdf``."""
    v = np.asarray(verts, np.float64)
    if not np.isfinite(v).all():
        raise ValueError("a generated mesh has non-finite vertices (check the identity and blendweights)")
    return {"type": "ply", "filename": ply(v, np.asarray(faces, np.int64), uv, normals), "bsdf": bsdf}


def check_rgb(x, name: str) -> np.ndarray:
    """A scalar or an RGB triple in [0, 1] (linear) as a (3,) float64 array; ValueError otherwise."""
    a = np.asarray(x, np.float64)
    a = np.full(3, float(a)) if a.ndim == 0 else a
    if a.shape != (3,) or not np.isfinite(a).all() or a.min() < 0.0 or a.max() > 1.0:
        raise ValueError(f"{name} must be a scalar or RGB triple in [0, 1] (linear), got {x!r}")
    return a


def check_seed(seed) -> int:
    """A non-negative integer seed; ValueError otherwise."""
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise ValueError(f"seed must be a non-negative integer, got {seed!r}")
    return int(seed)
