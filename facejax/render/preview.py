"""A fast software preview renderer for meshes: shaded, z-buffered splats of barycentric samples.

For contact sheets and quick looks only (host-side numpy, ~0.1 s per 200^2 image); photoreal
rendering goes through Mitsuba. Camera: pinhole on the +z axis looking down -z, y up.
"""

from __future__ import annotations

import numpy as np

__all__ = ["render", "to_srgb", "grid_image"]


def to_srgb(linear: np.ndarray) -> np.ndarray:
    """Linear RGB in [0, 1] -> sRGB-encoded, clipped."""
    x = np.clip(linear, 0.0, 1.0)
    return np.where(x <= 0.0031308, 12.92 * x, 1.055 * np.power(x, 1 / 2.4) - 0.055)


def _vertex_normals(v, f):
    fn = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    n = np.zeros_like(v)
    for k in range(3):
        np.add.at(n, f[:, k], fn)
    return n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)


def render(verts, faces, albedo=None, *, size: int = 192, distance: float = 700.0, fov_deg: float = 24.0,
           center=(0.0, -15.0, 0.0), yaw_deg: float = 0.0, light=(0.4, 0.5, 1.0),
           background=(1.0, 1.0, 1.0)) -> np.ndarray:
    """Render ``verts (V, 3)``, ``faces (F, 3)``, optional per-vertex linear ``albedo (V, 3)`` to a
    (size, size, 3) linear-RGB float image with Lambert shading from a directional ``light`` plus ambient.
    ``yaw_deg`` turns the head about y before rendering."""
    v = np.asarray(verts, np.float64) - np.asarray(center)
    f = np.asarray(faces, np.int64)
    if v.ndim != 2 or v.shape[1] != 3 or f.ndim != 2 or f.shape[1] != 3:
        raise ValueError(f"expected verts (V, 3) and faces (F, 3), got {v.shape} and {f.shape}")
    a = np.deg2rad(yaw_deg)
    rot = np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])
    v = v @ rot.T
    n = _vertex_normals(v, f)
    col = np.full((len(v), 3), 0.7) if albedo is None else np.asarray(albedo, np.float64)
    ld = np.asarray(light, np.float64)
    ld = ld / np.linalg.norm(ld)
    shade = 0.25 + 0.85 * np.clip(n @ ld, 0.0, None)
    rgb_v = col * shade[:, None]
    focal = 0.5 * size / np.tan(np.deg2rad(fov_deg) / 2)
    depth = distance - v[:, 2]
    px = np.stack([focal * v[:, 0] / depth + size / 2, size / 2 - focal * v[:, 1] / depth], -1)
    front = np.cross(np.c_[px[f[:, 1]] - px[f[:, 0]], np.zeros(len(f))],
                     np.c_[px[f[:, 2]] - px[f[:, 0]], np.zeros(len(f))])[:, 2] < 0   # image y is flipped
    f = f[front]
    # Enough barycentric samples per triangle to cover its pixels: triangles are binned by their longest
    # projected edge, so stretched triangles (an opening mouth) get as many samples as they need.
    edge = np.max(np.stack([np.linalg.norm(px[f[:, i]] - px[f[:, (i + 1) % 3]], axis=1) for i in range(3)]), 0)
    levels = np.clip(np.ceil(edge * 1.5), 1, 64).astype(int)
    levels = 2 ** np.ceil(np.log2(levels)).astype(int)
    sp, sz, sc = [], [], []
    for k in np.unique(levels):
        fk = f[levels == k]
        i, j = np.meshgrid(np.arange(k + 1), np.arange(k + 1))
        keep = (i + j) <= k
        bary = np.stack([i[keep], j[keep], k - i[keep] - j[keep]], -1) / k        # (S, 3)
        sp.append(np.einsum("sk,fkd->fsd", bary, px[fk]).reshape(-1, 2))
        sz.append(np.einsum("sk,fk->fs", bary, depth[fk]).reshape(-1))
        sc.append(np.einsum("sk,fkd->fsd", bary, rgb_v[fk]).reshape(-1, 3))
    sp, sz, sc = np.concatenate(sp), np.concatenate(sz), np.concatenate(sc)
    ix = np.floor(sp).astype(np.int64)
    ok = (ix[:, 0] >= 0) & (ix[:, 0] < size) & (ix[:, 1] >= 0) & (ix[:, 1] < size)
    ix, sz, sc = ix[ok], sz[ok], sc[ok]
    order = np.argsort(-sz)            # far first, so the nearest sample is written last and wins
    img = np.empty((size, size, 3))
    img[:] = background
    img[ix[order, 1], ix[order, 0]] = sc[order]
    return img


def grid_image(images, rows: int, cols: int, pad: int = 2, background=1.0) -> np.ndarray:
    """Tile equally sized (H, W, 3) images into one image, row-major."""
    h, w, c = images[0].shape
    out = np.full((rows * (h + pad) + pad, cols * (w + pad) + pad, c), background, dtype=np.float64)
    for idx, im in enumerate(images):
        r, q = divmod(idx, cols)
        out[pad + r * (h + pad): pad + r * (h + pad) + h, pad + q * (w + pad): pad + q * (w + pad) + w] = im
    return out
