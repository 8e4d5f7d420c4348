"""Simulated stereo scans of any face model (:class:`facejax.data.face_model.FaceModel`), with exact ground
truth: SynthFaceDB's scanner (:func:`facejax.data.synthfaces.scan.scan`) through the face-model interface
only.

The scan's topology is ``face_model.mesh(n_vertices)`` (the model's own resampling of its surface), its
positions ``face_model.surface``; on them, what a multi-view stereo rig gets wrong: Gaussian noise along
the surface normal, holes where stereo fails (the named regions -- by default the eye apertures and the
mouth -- and random disks in 3-D around random surface points), a few gross outliers, per-vertex
confidence and an unknown rigid pose. Every scan vertex keeps its ground-truth UV, so
``face_model.surface(ident, scan.uv_gt, b)`` is its exact clean position in the model frame.

Topology surgery is host-side numpy (the vertex count after cutting holes is data dependent); the surface
is evaluated once on the whole mesh, by a function jitted once per model.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
from scipy.spatial import cKDTree

from facejax import checks
from facejax.data.face_model import FaceModel, check_face_model
from facejax.data.synthfaces.performance import rotation_matrix
from facejax.data.synthfaces.scan import BOUNDARY_FALLOFF_MM, OUTLIER_CONFIDENCE, Scan
from facejax.geometry.mesh import boundary_vertices, vertex_normals

__all__ = ["Scan", "scan", "DEFAULT_HOLES"]

DEFAULT_HOLES = ("eyes", "mouth")    # where stereo always fails: the eye apertures and the inner mouth


@functools.lru_cache(maxsize=8)
def _surface_fn(fm, neutral: bool):
    if neutral:
        return jax.jit(lambda ident, uv: fm.surface(ident, uv))
    return jax.jit(lambda ident, uv, b: fm.surface(ident, uv, b))


# Normals of the kept triangles on the whole vertex set, the cut triangles degenerate (0, 0, 0), which
# add nothing: one compiled shape per mesh, whatever the holes left.
_normals = jax.jit(vertex_normals)


def _smoothstep(e0, e1, x):
    s = np.clip((x - e0) / (e1 - e0), 0.0, 1.0)
    return s * s * (3.0 - 2.0 * s)


def _check_range(name, value, lo, hi):
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)) or \
            not np.isfinite(value) or not lo <= value <= hi:
        raise ValueError(f"{name} must be a number in [{lo}, {hi}], got {value!r}")


def _check_pair(name, value, lo, integer):
    kinds = (int, np.integer) if integer else (int, float, np.integer, np.floating)
    ok = isinstance(value, (tuple, list)) and len(value) == 2
    ok = ok and all(not isinstance(v, bool) and isinstance(v, kinds) for v in value)
    ok = ok and all(np.isfinite(v) and v >= lo for v in value) and value[0] <= value[1]
    if not ok:
        raise ValueError(f"{name} must be a pair (lo, hi) of {'ints' if integer else 'numbers'} with "
                         f"{lo} <= lo <= hi, got {value!r}")


def _check_ident(fm, ident, key):
    """``ident`` must have the structure and leaf shapes of one ``fm.sample_identity`` draw."""
    want = jax.eval_shape(fm.sample_identity, key)
    got_def, want_def = jax.tree.structure(ident), jax.tree.structure(want)
    if got_def != want_def:
        raise ValueError(f"ident must be an identity of face model {fm.name!r} (from its sample_identity), "
                         f"got the structure {got_def}")
    for g, w in zip(jax.tree.leaves(ident), jax.tree.leaves(want)):
        if np.shape(g) != w.shape:
            raise ValueError(f"ident must be one identity of face model {fm.name!r}: a leaf has shape "
                             f"{np.shape(g)} where sample_identity gives {w.shape}; index a batch first")


def _regions(fm, names, what):
    if isinstance(names, str) or not isinstance(names, (tuple, list)) or \
            not all(isinstance(n, str) for n in names):
        raise ValueError(f"{what} must be a tuple of region names, got {names!r}")
    unknown = [n for n in names if n not in fm.regions]
    if unknown:
        raise ValueError(f"face model {fm.name!r} has no regions {unknown} (it has {fm.regions}); "
                         f"choose others for {what}")
    return tuple(names)


def _in_any(fm, names, uv) -> np.ndarray:
    mask = np.zeros(len(uv), bool)
    for n in names:
        mask |= np.asarray(fm.region(n, uv), bool).reshape(len(uv))
    return mask


def scan(face_model: FaceModel, key, ident, b=None, *, n_vertices: int = 20000, noise_mm: float = 0.1,
         holes: tuple[str, ...] = DEFAULT_HOLES, hole_fraction: float = 0.03, n_holes: tuple[int, int] = (2, 6),
         outlier_fraction: float = 0.002, outlier_mm: tuple[float, float] = (3.0, 15.0),
         max_rotation_deg: float = 15.0, max_translation_mm: float = 20.0, region: str | None = None) -> Scan:
    """Simulate a stereo scan of one identity ``ident`` of ``face_model`` under blendweights ``b`` (E,)
    (None: the neutral).

    - ``n_vertices``: passed to ``face_model.mesh`` for the scan's topology before holes are cut (the scan
      keeps fewer vertices); ``region``: optionally keep only that named region (``"face"``: no back of
      the head);
    - ``noise_mm``: standard deviation of the Gaussian offset along the clean scan mesh's unit normal (mm);
    - ``holes``: region names (``face_model.region``) that are always cut; ``hole_fraction``, ``n_holes``:
      ``randint(lo, hi)`` (inclusive) random disks, each the points within a 3-D radius of a random
      vertex outside the named holes, with areas ``pi r^2`` summing to ``hole_fraction`` of the mesh's
      clean surface area (overlaps and curvature make the cut area differ). A triangle goes with its
      vertices, and also when its centroid or an edge midpoint falls in a hole (so coarse meshes do not
      bridge the mouth); vertices left in no triangle are dropped;
    - ``outlier_fraction``: ``round(outlier_fraction * Vs)`` vertices are moved by a random direction
      times a uniform length in ``outlier_mm`` (mm), flagged in ``is_outlier``, their confidence scaled by
      ``OUTLIER_CONFIDENCE``;
    - confidence as SynthFaceDB's scanner: a view factor (view along +z of the model frame) times a
      boundary factor rising from 0.25 to 1 within ``BOUNDARY_FALLOFF_MM`` (3-D) of the scan's border;
    - ``max_rotation_deg``, ``max_translation_mm``: the pose: uniform random axis, angle uniform in
      [0, max]; translation uniform in [-max, max] per axis.

    Returns a :class:`facejax.data.synthfaces.scan.Scan` of numpy arrays: ``verts = (clean + noise * n)
    @ R.T + t`` (plus the outliers' offsets), with ``clean = face_model.surface(ident, uv_gt, b)``,
    ``normals = n @ R.T``. Deterministic for ``key``. Host-side (not jittable).
    """
    fm = check_face_model(face_model)
    checks.prng_key(key)
    _check_ident(fm, ident, key)
    n_e = len(fm.expressions)
    if b is not None:
        b = np.asarray(b, np.float32)
        if b.shape != (n_e,) or not np.all(np.isfinite(b)):
            raise ValueError(f"b must be None or finite blendweights of shape ({n_e},) over face model "
                             f"{fm.name!r}'s expressions, got shape {b.shape}")
    if isinstance(n_vertices, bool) or not isinstance(n_vertices, (int, np.integer)) or n_vertices < 100:
        raise ValueError(f"n_vertices must be an int >= 100, got {n_vertices!r}")
    holes = _regions(fm, holes, "holes")
    if region is not None:
        _regions(fm, (region,), "region")
    _check_range("noise_mm", noise_mm, 0.0, 10.0)
    _check_range("hole_fraction", hole_fraction, 0.0, 0.5)
    _check_pair("n_holes", n_holes, 0, integer=True)
    _check_range("outlier_fraction", outlier_fraction, 0.0, 0.5)
    _check_pair("outlier_mm", outlier_mm, 0.0, integer=False)
    _check_range("max_rotation_deg", max_rotation_deg, 0.0, 180.0)
    _check_range("max_translation_mm", max_translation_mm, 0.0, 1e4)

    # host draws (the sizes are data dependent: jax.random would compile per size)
    rng = np.random.default_rng(np.asarray(jax.random.randint(key, (4,), 0, 2 ** 31 - 1)))
    mesh = fm.mesh(int(n_vertices))
    uv = np.asarray(mesh.uv, np.float32)
    faces = np.asarray(mesh.faces, np.int64)
    ident = jax.tree.map(np.asarray, ident)
    if b is None:
        full = np.asarray(_surface_fn(fm, True)(ident, jnp.asarray(uv)), np.float64)
    else:
        full = np.asarray(_surface_fn(fm, False)(ident, jnp.asarray(uv), jnp.asarray(b)), np.float64)

    # Named holes and the kept region, at the corners, edge midpoints and centroid of every triangle.
    corners_uv = uv[faces].astype(np.float64)                                        # (F, 3, 2)
    probes_uv = np.concatenate([0.5 * (corners_uv + np.roll(corners_uv, -1, axis=1)),
                                corners_uv.mean(1, keepdims=True)], 1)             # (F, 4, 2)
    flat = probes_uv.reshape(-1, 2).astype(np.float32)
    cut_v = _in_any(fm, holes, uv)
    cut_f = cut_v[faces].any(1) | _in_any(fm, holes, flat).reshape(-1, 4).any(1)
    if region is not None:
        outside = ~_in_any(fm, (region,), uv)
        cut_v |= outside
        cut_f |= outside[faces].any(1)

    # Random disks in 3-D around random vertices outside the named holes, on the clean surface.
    n = int(rng.integers(n_holes[0], n_holes[1] + 1))
    candidates = np.flatnonzero(~cut_v)
    if n and hole_fraction > 0.0 and len(candidates):
        live = full[faces[~cut_f]]
        area = 0.5 * np.linalg.norm(np.cross(live[:, 1] - live[:, 0], live[:, 2] - live[:, 0]), axis=1).sum()
        radii = np.sqrt(hole_fraction * area * rng.dirichlet(np.full(n, 2.0)) / np.pi)
        centres = full[rng.choice(candidates, n)]
        corners = full[faces]                                                      # (F, 3, 3)
        probes = np.concatenate([corners, 0.5 * (corners + np.roll(corners, -1, axis=1)),
                                 corners.mean(1, keepdims=True)], 1)               # (F, 7, 3)
        in_disk = np.zeros(probes.shape[:2], bool)
        for c, r in zip(centres, radii):
            in_disk |= np.sum((probes - c) ** 2, -1) < r * r
        cut_f |= in_disk.any(1)

    kept = faces[~cut_f]
    if len(kept) == 0:
        raise ValueError("the holes removed the whole surface; lower hole_fraction or cut fewer regions")
    normals = np.asarray(_normals(jnp.asarray(full, jnp.float32), jnp.asarray(np.where(cut_f[:, None], 0, faces),
                                                                                jnp.int32)), np.float64)
    used = np.unique(kept)
    remap = np.full(len(uv), -1, np.int64)
    remap[used] = np.arange(len(used))
    faces = remap[kept].astype(np.int32)
    uv = uv[used]
    clean, normals = full[used], normals[used]
    n_scan = len(used)
    noise = noise_mm * rng.standard_normal(n_scan)
    points = clean + noise[:, None] * normals

    n_out = int(round(outlier_fraction * n_scan))
    is_outlier = np.zeros(n_scan, bool)
    if n_out:
        idx = rng.choice(n_scan, n_out, replace=False)
        direction = rng.standard_normal((n_out, 3))
        direction /= np.linalg.norm(direction, axis=1, keepdims=True)
        length = rng.uniform(outlier_mm[0], outlier_mm[1], n_out)
        points[idx] += direction * length[:, None]
        is_outlier[idx] = True

    # Confidence: stereo matching degrades toward grazing views and next to missing surface.
    view = _smoothstep(0.1, 0.7, normals[:, 2])
    border = boundary_vertices(faces)
    dist = cKDTree(clean[border]).query(clean)[0] if len(border) else np.full(n_scan, np.inf)
    confidence = view * (0.25 + 0.75 * _smoothstep(0.0, BOUNDARY_FALLOFF_MM, dist))
    confidence = np.where(is_outlier, OUTLIER_CONFIDENCE * confidence, confidence)

    axis = rng.standard_normal(3)
    angle = np.deg2rad(max_rotation_deg) * rng.uniform()
    rotvec = axis / max(np.linalg.norm(axis), 1e-12) * angle
    R = np.asarray(rotation_matrix(jnp.asarray(rotvec, jnp.float32)), np.float32)
    t = rng.uniform(-max_translation_mm, max_translation_mm, 3).astype(np.float32)
    r64 = R.astype(np.float64)
    return Scan(verts=(points @ r64.T + t).astype(np.float32), faces=faces, uv_gt=uv.astype(np.float32),
                normals=(normals @ r64.T).astype(np.float32), confidence=confidence.astype(np.float32),
                is_outlier=is_outlier, R=R, t=t, noise=noise.astype(np.float32))
