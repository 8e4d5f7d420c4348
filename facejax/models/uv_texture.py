"""Per-vertex attributes to UV textures, and the image metrics of the albedo super-resolution (thesis
Sec. 3.2.1-3.2.2).

UV convention (the OBJ / OpenGL one of :func:`facejax.geometry.texture.sample_texture` and
:func:`facejax.data.synthfaces.albedo.albedo_texture`): a ``res x res`` texture's texel ``[i, j]`` has its
centre at ``u = (j + 0.5) / res``, ``v = 1 - (i + 0.5) / res`` - row 0 is the top of the UV square
(v near 1). In "pixel" coordinates ``x = u res - 0.5`` (column), ``y = (1 - v) res - 0.5`` (row) texel
centres sit at integers.

Host-side numpy / OpenCV: rasterisation builds training data once; it is not differentiated.
"""

from __future__ import annotations

import cv2
import numpy as np
from jaxtyping import Array, Float, Int

from facejax.nn import upsample as _upsample

__all__ = ["rasterise_uv", "upsample", "low_res_input", "psnr", "ssim"]

# Candidate (triangle, texel) pairs handled at once: bounds memory at ~100 MB whatever the mesh.
_CHUNK = 1 << 21
# Barycentric tolerance: texel centres on a shared edge (to round-off) count as inside.
_EPS = 1e-9


def _check_mesh(values, uv, faces):
    values = np.asarray(values)
    uv = np.asarray(uv, np.float64)
    faces = np.asarray(faces)
    if values.ndim != 2 or len(values) < 1:
        raise ValueError(f"values must be (V, C) per-vertex attributes, got shape {values.shape}")
    if uv.shape != (len(values), 2):
        raise ValueError(f"uv must be (V, 2) = ({len(values)}, 2) like values, got shape {uv.shape}")
    if faces.ndim != 2 or faces.shape[1] != 3 or not np.issubdtype(faces.dtype, np.integer):
        raise ValueError(f"faces must be (F, 3) integer vertex indices, got {faces.shape} {faces.dtype}")
    if faces.size and (faces.min() < 0 or faces.max() >= len(values)):
        raise ValueError(f"faces index vertices 0..{len(values) - 1}, found range {faces.min()}..{faces.max()}")
    if not (np.isfinite(uv).all() and np.isfinite(values).all()):
        raise ValueError("uv and values must be finite (found NaN or inf)")
    return values, uv, faces.astype(np.int64)


def rasterise_uv(values: Float[np.ndarray, "V C"], uv: Float[np.ndarray, "V 2"], faces: Int[np.ndarray, "F 3"],
                 res: int) -> tuple[Float[np.ndarray, "res res C"], np.ndarray]:
    """Rasterise per-vertex ``values`` (V, C) over the UV triangles ``faces`` (F, 3) of ``uv`` (V, 2) into a
    ``res x res`` texture (our rasterisation).

    Each texel centre inside a UV triangle (boundary included) gets the barycentric interpolation of the
    triangle's vertex values; texels outside every triangle are 0. Returns ``(texture (res, res, C)
    float32, mask (res, res) bool)``, mask True on covered texels (the chart mask). UVs outside [0, 1]^2
    are clipped away; degenerate (zero-area) UV triangles cover nothing; where UV triangles overlap
    the one with the highest index wins. Vectorised over (triangle, texel-in-its-bounding-box) pairs:
    a 50k-vertex grid takes ~0.06 s at 256^2 and ~0.5 s at 1024^2 on 2 cores.
    """
    values, uv, faces = _check_mesh(values, uv, faces)
    if isinstance(res, bool) or not isinstance(res, (int, np.integer)) or res < 1:
        raise ValueError(f"res must be a positive int, got {res!r}")
    res = int(res)
    C = values.shape[1]
    tex = np.zeros((res * res, C), np.float32)
    mask = np.zeros(res * res, bool)
    if not len(faces):
        return tex.reshape(res, res, C), mask.reshape(res, res)
    p = np.stack([uv[:, 0] * res - 0.5, (1.0 - uv[:, 1]) * res - 0.5], -1)[faces]      # (F, 3, 2) pixels
    # Twice the signed area; barycentrics below divide by it, so either winding works.
    e1, e2 = p[:, 1] - p[:, 0], p[:, 2] - p[:, 0]
    area2 = e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0]
    lo = np.clip(np.ceil(p.min(1) - 1e-7), 0, res).astype(np.int64)                    # (F, 2) x, y
    hi = np.clip(np.floor(p.max(1) + 1e-7), -1, res - 1).astype(np.int64)
    w, h = np.maximum(hi - lo + 1, 0).T
    count = np.where(np.abs(area2) > 1e-12, w * h, 0)
    keep = np.flatnonzero(count)
    # Chunks of whole triangles holding about _CHUNK candidate texels each.
    group = (np.cumsum(count[keep]) - 1) // _CHUNK
    for t in np.split(keep, np.flatnonzero(np.diff(group)) + 1):
        n = count[t]
        tri = np.repeat(t, n)
        k = np.arange(n.sum()) - np.repeat(np.cumsum(n) - n, n)                        # index within box
        x = lo[tri, 0] + k % w[tri]
        y = lo[tri, 1] + k // w[tri]
        dx, dy = x - p[tri, 0, 0], y - p[tri, 0, 1]
        l1 = (dx * e2[tri, 1] - dy * e2[tri, 0]) / area2[tri]
        l2 = (e1[tri, 0] * dy - e1[tri, 1] * dx) / area2[tri]
        l0 = 1.0 - l1 - l2
        inside = (l0 >= -_EPS) & (l1 >= -_EPS) & (l2 >= -_EPS)
        idx = (y * res + x)[inside]
        # A texel claimed twice (on a shared edge, or under overlapping triangles) keeps its last claim:
        # the first occurrence in the reversed list (tri ascends, so the highest triangle index wins).
        idx, last = np.unique(idx[::-1], return_index=True)
        sel = np.flatnonzero(inside)[::-1][last]
        lam = np.stack([l0[sel], l1[sel], l2[sel]], -1)
        tex[idx] = np.einsum("nk,nkc->nc", lam, values[faces[tri[sel]]].astype(np.float64))
        mask[idx] = True
    return tex.reshape(res, res, C), mask.reshape(res, res)


def upsample(texture: Float[Array, "b h w c"], factor: int = 4) -> Float[Array, "b fh fw c"]:
    """Bilinear upscale of a UV texture by an integer ``factor`` (4: 256^2 -> 1024^2, thesis Sec. 3.2.1).

    Half-pixel-centre sampling (PyTorch ``align_corners=False``), via :func:`facejax.nn.upsample.bilinear`.
    """
    if not isinstance(factor, int) or factor < 1:
        raise ValueError(f"factor must be a positive int, got {factor!r}")
    return _upsample.bilinear(texture, factor)


def low_res_input(per_vertex_albedo: Float[np.ndarray, "V 3"], uv: Float[np.ndarray, "V 2"],
                  faces: Int[np.ndarray, "F 3"], res_low: int = 256, factor: int = 4
                  ) -> tuple[Float[np.ndarray, "H W 3"], np.ndarray]:
    """The SR generator's input (thesis Sec. 3.2.1): per-vertex albedo (V, 3) rasterised into a
    ``res_low`` UV map, then bilinearly upscaled by ``factor`` (:func:`upsample`) to
    ``A_up`` (H, W, 3) float32 with H = W = res_low * factor; and the low-resolution chart mask
    (res_low, res_low) bool. Texels outside the charts are 0 before the upscale, so A_up darkens
    within about one low-res texel of a chart border."""
    values = np.asarray(per_vertex_albedo)
    if values.ndim != 2 or values.shape[1] != 3:
        raise ValueError(f"per_vertex_albedo must be (V, 3), got shape {values.shape}")
    low, mask = rasterise_uv(values, uv, faces, res_low)
    a_up = np.asarray(upsample(low[None], factor))[0]
    return a_up, mask


def _check_pair(a, b, mask):
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    if a.shape != b.shape or a.ndim not in (2, 3):
        raise ValueError(f"a and b must be images of one shape (H, W) or (H, W, C), got {a.shape} and {b.shape}")
    if not (np.isfinite(a).all() and np.isfinite(b).all()):
        raise ValueError("images must be finite (found NaN or inf)")
    if a.ndim == 2:
        a, b = a[..., None], b[..., None]
    if mask is not None:
        mask = np.asarray(mask)
        if mask.ndim == 3 and mask.shape[-1] == 1:
            mask = mask[..., 0]
        if mask.shape != a.shape[:2]:
            raise ValueError(f"mask must be (H, W) = {a.shape[:2]}, got shape {mask.shape}")
        mask = mask.astype(bool)
        if not mask.any():
            raise ValueError("mask selects no pixels")
    return a, b, mask


def psnr(a: Float[np.ndarray, "H W C"], b: Float[np.ndarray, "H W C"], mask: np.ndarray | None = None,
         data_range: float = 1.0) -> float:
    """Peak signal-to-noise ratio ``10 log10(data_range^2 / MSE)`` in dB of images (H, W) or (H, W, C);
    with ``mask`` (H, W) the MSE averages only the masked-in pixels (all channels). Identical images
    give ``inf`` (OpenCV's ``cv2.PSNR`` caps that case at ~361 dB instead)."""
    a, b, mask = _check_pair(a, b, mask)
    d2 = (a - b) ** 2
    mse = float(d2[mask].mean() if mask is not None else d2.mean())
    return float("inf") if mse == 0.0 else float(10.0 * np.log10(data_range ** 2 / mse))


def ssim(a: Float[np.ndarray, "H W C"], b: Float[np.ndarray, "H W C"], mask: np.ndarray | None = None,
         data_range: float = 1.0) -> float:
    """Structural similarity (Wang et al. 2004) of images (H, W) or (H, W, C): 11 x 11 Gaussian window,
    sigma 1.5, K1 = 0.01, K2 = 0.03, the SSIM map averaged over pixels and channels (as OpenCV's
    ``cv2.quality.QualitySSIM``, which assumes an 8-bit range). Borders reflect (OpenCV's default).

    With ``mask`` (H, W), both images are multiplied by it first (content outside the charts cannot
    leak into windows that straddle a chart border) and the map is averaged over masked-in pixels only.
    """
    a, b, mask = _check_pair(a, b, mask)
    if mask is not None:
        a, b = a * mask[..., None], b * mask[..., None]
    c1, c2 = (0.01 * data_range) ** 2, (0.03 * data_range) ** 2
    blur = lambda x: cv2.GaussianBlur(x, (11, 11), 1.5)
    maps = []
    for c in range(a.shape[2]):
        x, y = a[..., c], b[..., c]
        mx, my = blur(x), blur(y)
        vx, vy, cxy = blur(x * x) - mx * mx, blur(y * y) - my * my, blur(x * y) - mx * my
        maps.append((2 * mx * my + c1) * (2 * cxy + c2) / ((mx * mx + my * my + c1) * (vx + vy + c2)))
    m = np.stack(maps, -1)
    return float(m[mask].mean() if mask is not None else m.mean())
