"""Triangle-mesh helpers shared across the package (pure JAX).

Meshes are ``verts (V, 3) float32`` and ``faces (F, 3) int32``.
"""

from __future__ import annotations

import jax.numpy as jnp
from jaxtyping import Array, Float, Int

__all__ = ["face_normals", "vertex_normals"]


def face_normals(verts: Float[Array, "V 3"], faces: Int[Array, "F 3"], *, normalize: bool = True
                 ) -> Float[Array, "F 3"]:
    """Per-face normals (counter-clockwise winding is front); area-weighted when ``normalize=False``."""
    a, b, c = verts[faces[:, 0]], verts[faces[:, 1]], verts[faces[:, 2]]
    n = jnp.cross(b - a, c - a)
    if normalize:
        n = n / jnp.maximum(jnp.linalg.norm(n, axis=-1, keepdims=True), 1e-12)
    return n


def vertex_normals(verts: Float[Array, "V 3"], faces: Int[Array, "F 3"]) -> Float[Array, "V 3"]:
    """Area-weighted vertex normals, unit length (zero-area neighbourhoods give a zero vector)."""
    fn = face_normals(verts, faces, normalize=False)
    n = jnp.zeros_like(verts)
    for k in range(3):
        n = n.at[faces[:, k]].add(fn)
    return n / jnp.maximum(jnp.linalg.norm(n, axis=-1, keepdims=True), 1e-12)
