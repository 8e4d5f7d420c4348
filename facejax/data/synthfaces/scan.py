"""Simulated stereo scans of a SynthFaceDB face, with exact ground truth.

A scan is the face sampled on its own irregular topology, with what a multi-view stereo rig gets wrong:
Gaussian noise along the surface normal, holes where stereo fails (the inner mouth, the eye apertures
and random disk-shaped patches), a few gross outliers, per-vertex confidence, and an unknown rigid
pose. Every scan vertex keeps its ground-truth UV, so ``face(ident, scan.uv_gt, b)`` is its exact
clean position in the face frame.

Topology surgery is host-side numpy (the vertex count after cutting holes is data dependent); the
surface comes from the jitted generator, evaluated once per topology size.
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float
from scipy.spatial import cKDTree

from facejax import checks
from facejax.data import synthfaces as _sf
from facejax.data.synthfaces import layout as L
from facejax.data.synthfaces import topology as _topology
from facejax.data.synthfaces.expressions import N_EXPRESSIONS
from facejax.data.synthfaces.performance import rotation_matrix
from facejax.geometry.mesh import vertex_normals

__all__ = ["Scan", "scan", "in_feature_holes", "MOUTH_HOLE_HALF_HEIGHT", "BOUNDARY_FALLOFF_MM",
           "OUTLIER_CONFIDENCE"]

MOUTH_HOLE_HALF_HEIGHT = 2.5   # mm either side of the lip line: the crevice that goes into the mouth
BOUNDARY_FALLOFF_MM = 4.0      # confidence recovers over this distance from a hole or the mesh border
OUTLIER_CONFIDENCE = 0.1       # outliers keep at most this fraction of their confidence


class Scan(NamedTuple):
    """A simulated scan (numpy arrays; Vs vertices, Fs triangles).

    - ``verts`` (Vs, 3) float32 mm in the scan frame: ``(clean + noise * n) @ R.T + t``, plus an offset
      for outliers, where ``clean = face(ident, uv_gt, b)`` and ``n`` the clean surface's unit normal;
    - ``faces`` (Fs, 3) int32, counter-clockwise seen from outside; every vertex is used;
    - ``uv_gt`` (Vs, 2) float32: the true UV of every vertex;
    - ``normals`` (Vs, 3) float32: ``n`` (area-weighted vertex normals of the clean scan mesh, the
      direction the noise acts along) rotated into the scan frame;
    - ``confidence`` (Vs,) float32 in [0, 1]: a view factor (the view is +z in the face frame; a
      smoothstep of the clean normal's z from 0 at 0.1 to 1 at 0.7, so grazing views score low) times a
      boundary factor (0.25 on a hole or mesh boundary, rising by a smoothstep to 1 at a 3-D distance of
      ``BOUNDARY_FALLOFF_MM`` from the nearest boundary vertex), times ``OUTLIER_CONFIDENCE`` for outliers;
    - ``is_outlier`` (Vs,) bool;
    - ``R`` (3, 3), ``t`` (3,) float32 mm: the face-to-scan rigid transform;
    - ``noise`` (Vs,) float32 mm: the normal offset applied to each vertex.
    """
    verts: np.ndarray
    faces: np.ndarray
    uv_gt: np.ndarray
    normals: np.ndarray
    confidence: np.ndarray
    is_outlier: np.ndarray
    R: np.ndarray
    t: np.ndarray
    noise: np.ndarray


# The generator jitted once per topology size; looked up on the package at trace time so this module
# imports cleanly even while the package is still initialising.
_face = jax.jit(lambda ident, uv, b: _sf.face(ident, uv, b))


@functools.lru_cache(maxsize=8)
def _cached_topology(n_vertices: int, seed: int) -> _topology.Topology:
    # Poisson-disk sampling dominates a scan's cost (seconds), and topologies are pure functions of
    # (n_vertices, seed). Callers must not modify the cached arrays; scan() only indexes them.
    return _topology.irregular(n_vertices, seed)


def in_feature_holes(fx, fy) -> np.ndarray:
    """Boolean mask of canonical points ``(fx, fy)`` (any shape, mm) where stereo always fails: the
    inner mouth (within ``MOUTH_HOLE_HALF_HEIGHT`` of the lip line, inside the mouth width) and the eye
    apertures (between the lid lines, inside the eye width)."""
    fx, fy = np.asarray(fx, np.float32), np.asarray(fy, np.float32)
    mouth = (np.abs(fx) < L.MOUTH_HALF_WIDTH) & (np.abs(fy - np.asarray(L.lip_line(fx))) < MOUTH_HOLE_HALF_HEIGHT)
    eye = (np.abs(np.abs(fx) - L.EYE[0]) < L.EYE_HALF_WIDTH) & (fy < np.asarray(L.lid_upper(fx))) & \
        (fy > np.asarray(L.lid_lower(fx)))
    return mouth | eye


def _in_disks(fx, fy, centres, radii):
    if len(radii) == 0:
        return np.zeros(np.shape(fx), bool)
    d2 = (fx[..., None] - centres[:, 0]) ** 2 + (fy[..., None] - centres[:, 1]) ** 2
    return np.any(d2 < radii ** 2, -1)


def _random_disks(key, hole_fraction, n_holes):
    """Disk centres (n, 2) and radii (n,) in canonical mm, together covering about ``hole_fraction`` of
    the domain (less where they overlap), each inside the domain."""
    k_n, k_area, k_pos = jax.random.split(key, 3)
    n = int(jax.random.randint(k_n, (), n_holes[0], n_holes[1] + 1))
    if n == 0 or hole_fraction == 0.0:
        return np.zeros((0, 2)), np.zeros(0)
    area = hole_fraction * L.DOMAIN_MM[0] * L.DOMAIN_MM[1] * np.asarray(jax.random.dirichlet(k_area, jnp.full(n, 2.0)))
    radii = np.sqrt(area / np.pi)
    lo = np.stack([-L.FX_MAX + radii, L.FY_MIN + radii], -1)
    hi = np.stack([L.FX_MAX - radii, L.FY_MAX - radii], -1)
    centres = lo + (hi - lo) * np.asarray(jax.random.uniform(k_pos, (n, 2)), np.float64)
    return centres, radii


def _boundary_vertices(faces: np.ndarray, n_vertices: int) -> np.ndarray:
    """Mask of vertices on an edge used by exactly one triangle."""
    edges = np.sort(faces[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2), axis=1)
    uniq, count = np.unique(edges, axis=0, return_counts=True)
    mask = np.zeros(n_vertices, bool)
    mask[uniq[count == 1].ravel()] = True
    return mask


def _smoothstep(e0, e1, x):
    s = np.clip((x - e0) / (e1 - e0), 0.0, 1.0)
    return s * s * (3.0 - 2.0 * s)


def _check_range(name, value, lo, hi, kind="a number"):
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)) or \
            not np.isfinite(value) or not lo <= value <= hi:
        raise ValueError(f"{name} must be {kind} in [{lo}, {hi}], got {value!r}")


def _check_pair(name, value, lo, integer):
    ok = isinstance(value, (tuple, list)) and len(value) == 2
    ok = ok and all(not isinstance(v, bool) and isinstance(v, (int, np.integer) if integer else
                                                           (int, float, np.integer, np.floating)) for v in value)
    ok = ok and all(np.isfinite(v) and v >= lo for v in value) and value[0] <= value[1]
    if not ok:
        raise ValueError(f"{name} must be a pair (lo, hi) of {'ints' if integer else 'numbers'} with "
                         f"{lo} <= lo <= hi, got {value!r}")


def scan(key, ident: dict, b: Float[Array, "24"], *, n_vertices: int = 20000, noise_mm: float = 0.1,
         hole_fraction: float = 0.03, n_holes: tuple[int, int] = (2, 6), outlier_fraction: float = 0.002,
         outlier_mm: tuple[float, float] = (3.0, 15.0), max_rotation_deg: float = 15.0,
         max_translation_mm: float = 20.0, seed: int | None = None) -> Scan:
    """Simulate a stereo scan of identity ``ident`` (one identity) under blendweights ``b`` (24,).

    - ``n_vertices``: vertices of the irregular topology before holes are cut (the scan keeps fewer);
      ``seed`` picks that topology (``None``: derived from ``key``);
    - ``noise_mm``: standard deviation of the Gaussian offset along the normal (mm);
    - ``hole_fraction``, ``n_holes``: random disk holes, ``randint(lo, hi)`` of them (inclusive) whose
      areas sum to ``hole_fraction`` of the UV domain's area (overlaps cover less); the mouth and eye
      holes (:func:`in_feature_holes`) are always cut. A triangle goes with its vertices, and also when
      its centroid or an edge midpoint falls in a hole (so coarse meshes do not bridge the mouth);
      vertices left in no triangle are dropped;
    - ``outlier_fraction``: ``round(outlier_fraction * Vs)`` vertices are moved by a random direction
      times a uniform length in ``outlier_mm`` (mm), flagged in ``is_outlier`` with low confidence;
    - ``max_rotation_deg``, ``max_translation_mm``: the pose: uniform random axis, angle uniform in
      [0, max]; translation uniform in [-max, max] per axis.

    Deterministic for ``key``. Returns a :class:`Scan` of numpy arrays. Host-side (not jittable).
    """
    checks.prng_key(key)
    if not isinstance(ident, dict) or "head_width" not in ident:
        raise ValueError(f"ident must be an identity dict from sample_identity, got {type(ident).__name__}")
    if np.ndim(ident["head_width"]) != 0:
        raise ValueError(f"ident must be one identity (scalar parameters), got head_width of shape "
                         f"{np.shape(ident['head_width'])}; index a batch first")
    b = np.asarray(b, np.float32)
    if b.shape != (N_EXPRESSIONS,) or not np.all(np.isfinite(b)):
        raise ValueError(f"b must be finite blendweights of shape ({N_EXPRESSIONS},), got shape {b.shape}")
    if isinstance(n_vertices, bool) or not isinstance(n_vertices, (int, np.integer)) or n_vertices < 100:
        raise ValueError(f"n_vertices must be an int >= 100, got {n_vertices!r}")
    _check_range("noise_mm", noise_mm, 0.0, 10.0)
    _check_range("hole_fraction", hole_fraction, 0.0, 0.5)
    _check_pair("n_holes", n_holes, 0, integer=True)
    _check_range("outlier_fraction", outlier_fraction, 0.0, 0.5)
    _check_pair("outlier_mm", outlier_mm, 0.0, integer=False)
    _check_range("max_rotation_deg", max_rotation_deg, 0.0, 180.0)
    _check_range("max_translation_mm", max_translation_mm, 0.0, 1e4)
    if seed is not None and (isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0):
        raise ValueError(f"seed must be None or an int >= 0, got {seed!r}")

    k_seed, k_holes, k_noise, k_pick, k_dir, k_len, k_axis, k_angle, k_t = jax.random.split(key, 9)
    if seed is None:
        seed = int(jax.random.randint(k_seed, (), 0, 2 ** 31 - 1))
    top = _cached_topology(int(n_vertices), int(seed))

    # Holes: drop vertices inside, triangles touching them or straddling a hole, then unused vertices.
    centres, radii = _random_disks(k_holes, float(hole_fraction), tuple(n_holes))

    def in_holes(fx, fy):
        return in_feature_holes(fx, fy) | _in_disks(fx, fy, centres, radii)

    fx, fy = L.uv_to_face(top.uv.astype(np.float64))
    corners = np.stack([fx[top.faces], fy[top.faces]], -1)                      # (F, 3, 2)
    probes = np.concatenate([corners, 0.5 * (corners + np.roll(corners, -1, axis=1)),
                             corners.mean(1, keepdims=True)], 1)                # (F, 7, 2)
    faces = top.faces[~in_holes(probes[..., 0], probes[..., 1]).any(1)]
    if len(faces) == 0:
        raise ValueError("the holes removed the whole surface; lower hole_fraction")
    used = np.unique(faces)
    remap = np.full(len(top.uv), -1, np.int64)
    remap[used] = np.arange(len(used))
    faces = remap[faces].astype(np.int32)
    uv = top.uv[used]

    # Surface on the full topology (one compiled size per n_vertices), then the kept vertices.
    clean = np.asarray(_face(ident, jnp.asarray(top.uv), jnp.asarray(b)), np.float64)[used]
    normals = np.asarray(vertex_normals(jnp.asarray(clean, jnp.float32), jnp.asarray(faces)), np.float64)
    n_scan = len(used)
    noise = noise_mm * np.asarray(jax.random.normal(k_noise, (n_scan,)), np.float64)
    points = clean + noise[:, None] * normals

    n_out = int(round(outlier_fraction * n_scan))
    is_outlier = np.zeros(n_scan, bool)
    if n_out:
        idx = np.asarray(jax.random.choice(k_pick, n_scan, (n_out,), replace=False))
        direction = np.asarray(jax.random.normal(k_dir, (n_out, 3)), np.float64)
        direction /= np.linalg.norm(direction, axis=1, keepdims=True)
        length = np.asarray(jax.random.uniform(k_len, (n_out,), minval=outlier_mm[0], maxval=outlier_mm[1]))
        points[idx] += direction * length[:, None]
        is_outlier[idx] = True

    # Confidence: stereo matching degrades toward grazing views and next to missing surface.
    view = _smoothstep(0.1, 0.7, normals[:, 2])
    boundary = _boundary_vertices(faces, n_scan)
    dist = cKDTree(clean[boundary]).query(clean)[0] if boundary.any() else np.full(n_scan, np.inf)
    confidence = view * (0.25 + 0.75 * _smoothstep(0.0, BOUNDARY_FALLOFF_MM, dist))
    confidence = np.where(is_outlier, OUTLIER_CONFIDENCE * confidence, confidence)

    axis = np.asarray(jax.random.normal(k_axis, (3,)), np.float64)
    angle = np.deg2rad(max_rotation_deg) * float(jax.random.uniform(k_angle))
    rotvec = axis / max(np.linalg.norm(axis), 1e-12) * angle
    R = np.asarray(rotation_matrix(jnp.asarray(rotvec, jnp.float32)), np.float32)
    t = np.asarray(jax.random.uniform(k_t, (3,), minval=-max_translation_mm, maxval=max_translation_mm), np.float32)
    r64 = R.astype(np.float64)
    return Scan(verts=(points @ r64.T + t).astype(np.float32), faces=faces, uv_gt=uv.astype(np.float32),
                normals=(normals @ r64.T).astype(np.float32), confidence=confidence.astype(np.float32),
                is_outlier=is_outlier, R=R, t=t, noise=noise.astype(np.float32))
