"""Mesh topologies over the UV domain: regular grids and irregular (Poisson-disk + Delaunay) samplings.

Every SynthFaceDB surface is a function of ``uv`` in [0, 1]^2, so a topology is just UV samples plus
triangles, and any two topologies are in exact correspondence through UV. Host-side (numpy/scipy):
topologies are built once and then fed to the jitted surface functions.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
from scipy.spatial import Delaunay

from facejax.data.synthfaces.layout import DOMAIN_MM

__all__ = ["Topology", "grid", "grid_for", "irregular", "RESOLUTIONS"]

# (n_u, n_v) with n_u / n_v matching the metric aspect of the UV domain, so grid cells are square in mm.
RESOLUTIONS = {"5k": (76, 66), "50k": (239, 209), "95k": (329, 289), "500k": (755, 662)}


class Topology(NamedTuple):
    """UV samples ``uv (V, 2) float32`` and counter-clockwise (seen from outside) ``faces (F, 3) int32``."""
    uv: np.ndarray
    faces: np.ndarray


def grid(n_u: int, n_v: int) -> Topology:
    """Regular ``n_u x n_v`` UV grid with two triangles per cell; vertex ``i = j * n_u + k`` for row j."""
    if n_u < 2 or n_v < 2:
        raise ValueError(f"a grid needs at least 2x2 samples, got {n_u}x{n_v}")
    u, v = np.meshgrid(np.linspace(0.0, 1.0, n_u), np.linspace(0.0, 1.0, n_v))
    uv = np.stack([u.ravel(), v.ravel()], -1).astype(np.float32)
    k, j = np.meshgrid(np.arange(n_u - 1), np.arange(n_v - 1))
    a = (j * n_u + k).ravel()
    b, c, d = a + 1, a + n_u, a + n_u + 1
    # u grows to the subject's left (+x) and v upward (+y), so (a, b, d) is counter-clockwise seen from +z.
    faces = np.concatenate([np.stack([a, b, d], -1), np.stack([a, d, c], -1)]).astype(np.int32)
    return Topology(uv, faces)


def grid_for(resolution: str | int) -> Topology:
    """A grid by name (``"5k"``, ``"50k"``, ``"95k"``, ``"500k"``) or by approximate vertex count."""
    if isinstance(resolution, str):
        if resolution not in RESOLUTIONS:
            raise ValueError(f"unknown resolution {resolution!r}; expected one of {sorted(RESOLUTIONS)} or an int")
        return grid(*RESOLUTIONS[resolution])
    aspect = DOMAIN_MM[0] / DOMAIN_MM[1]
    n_v = max(2, int(round(np.sqrt(resolution / aspect))))
    return grid(max(2, int(round(n_v * aspect))), n_v)


def irregular(n_vertices: int, seed: int = 0, *, include_uv: np.ndarray | None = None,
              jitter: float = 0.8) -> Topology:
    """An irregular topology: jittered stratified UV samples (one random point per cell of a grid
    whose cells are square in millimetres) triangulated by Delaunay in millimetres, so it covers the whole domain evenly.

    ``include_uv`` (K, 2) are prepended as the first K vertices (e.g. points shared with another
    topology); the total is then K + n_vertices. Triangles are counter-clockwise like :func:`grid`.
    """
    if n_vertices < 3:
        raise ValueError(f"need at least 3 vertices, got {n_vertices}")
    if not 0.0 <= jitter < 1.0:
        raise ValueError(f"jitter must be in [0, 1), got {jitter}")
    scale = np.asarray(DOMAIN_MM, np.float64)
    rng = np.random.default_rng(seed)
    aspect = scale[0] / scale[1]
    n_v = max(2, int(np.ceil(np.sqrt(n_vertices / aspect))))
    n_u = max(2, int(np.ceil(n_vertices / n_v)))
    cells = rng.permutation(n_u * n_v)[:n_vertices]          # drop surplus cells at random
    cu, cv = cells % n_u, cells // n_u
    # One sample per cell, kept away from the cell border by (1 - jitter) / 2 so samples never coincide;
    # the outer samples are pushed onto the domain border so the mesh spans all of [0, 1]^2.
    u = (cu + 0.5 + jitter * (rng.random(n_vertices) - 0.5)) / n_u
    v = (cv + 0.5 + jitter * (rng.random(n_vertices) - 0.5)) / n_v
    u = np.where(cu == 0, 0.0, np.where(cu == n_u - 1, 1.0, u))
    v = np.where(cv == 0, 0.0, np.where(cv == n_v - 1, 1.0, v))
    pts = np.stack([u, v], -1)
    if include_uv is not None:
        pts = np.concatenate([np.asarray(include_uv, np.float64), pts])
        pts = pts[np.sort(np.unique(np.round(pts * 1e6), axis=0, return_index=True)[1])]   # no duplicates
    tri = Delaunay(pts * scale)
    faces = tri.simplices.astype(np.int32)
    p = pts[faces]
    cross = (p[:, 1, 0] - p[:, 0, 0]) * (p[:, 2, 1] - p[:, 0, 1]) - (p[:, 1, 1] - p[:, 0, 1]) * (p[:, 2, 0] - p[:, 0, 0])
    faces[cross < 0] = faces[cross < 0][:, [0, 2, 1]]
    area = 0.5 * np.abs(cross) * scale[0] * scale[1]
    faces = faces[area > 1e-3 * np.median(area)]              # drop slivers along the straight border
    return Topology(pts.astype(np.float32), faces)
