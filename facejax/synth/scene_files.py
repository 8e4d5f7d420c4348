"""Mesh files, hair materials and argument checks shared by the Mitsuba scene builders
(:mod:`facejax.synth.head`, :mod:`facejax.synth.ict_head`): binary PLYs and curve files named by their
content, written once per process into a temporary folder removed at exit."""

from __future__ import annotations

import atexit
import hashlib
import shutil
import tempfile
from pathlib import Path

import numpy as np

__all__ = ["write_once", "ply", "mesh_shape", "curves_file", "hair_clump_texture", "hair_bsdf", "check_rgb",
           "check_seed"]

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


def curves_file(strands, radii) -> str:
    """Mitsuba's curve text format (one ``x y z r`` line per control point, an empty line between
    curves) for polylines ``strands`` (each (K_i, 3) mm, any lengths) with radii ``radii`` (each (K_i,)),
    written once and named by content. Returns the file name."""
    blocks = ["\n".join(" ".join(f"{x:.4f}" for x in row) for row in np.c_[np.asarray(p), np.asarray(r)])
              for p, r in zip(strands, radii)]
    return write_once(("\n\n".join(blocks) + "\n").encode(), ".txt")


def hair_clump_texture(colour: np.ndarray, seed: int, cols: int = 1024) -> np.ndarray:
    """A (4, cols, 3) texture of strand clumps for a hair shell: per-column brightness variation along u
    (round the head), constant along v (the strands), around ``colour``."""
    rng = np.random.default_rng(seed)
    x = rng.normal(size=cols)
    for width in (2, 5):                                      # smooth a little, wrapping round
        k = np.exp(-0.5 * (np.arange(-3 * width, 3 * width + 1) / width) ** 2)
        x = 0.5 * x + 0.5 * np.convolve(np.concatenate([x[-3 * width:], x, x[:3 * width]]), k / k.sum(), "valid")
    mod = 1.0 + 0.35 * x / np.abs(x).max()
    return np.clip(colour[None, None] * mod[None, :, None], 0.0, 1.0).repeat(4, 0)


def hair_bsdf(colour, beta_n: float = 0.3) -> dict:
    """Mitsuba's ``hair`` BSDF for fibres whose multiply scattered colour is ``colour`` (linear RGB): the
    absorption coefficient (per unit fibre radius) by Chiang et al. 2016's fit, at Mitsuba's default
    azimuthal roughness ``beta_n`` 0.3."""
    c = np.clip(np.asarray(colour, np.float64), 1e-3, 0.999)
    poly = (5.969 - 0.215 * beta_n + 2.532 * beta_n ** 2 - 10.73 * beta_n ** 3 + 5.574 * beta_n ** 4
            + 0.245 * beta_n ** 5)
    return {"type": "hair", "sigma_a": {"type": "rgb", "value": ((np.log(c) / poly) ** 2).tolist()}}
