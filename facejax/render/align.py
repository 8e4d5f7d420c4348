"""FFHQ-style face alignment (thesis Sec. 5.3.3; Karras et al. 2019, ``NVlabs/ffhq-dataset``).

The FFHQ crop is the square ``quad`` built from the eye centres and mouth corners of the 68 iBUG
landmarks, mapped onto the output square. The transform is a similarity (rotation, uniform scale,
translation) stored as a (3, 3) homogeneous matrix ``T`` acting on column vectors ``(x, y, 1)``.

Pixel convention: OpenCV's, pixel centres at integer coordinates (x right, y down). The FFHQ script
passes ``quad + 0.5`` to PIL's QUAD transform, whose coordinates put pixel centres at +0.5 and which sends
the quad's corners to the corners of the output *area*; in integer-centre coordinates that is:
``quad[0] = c - x - y -> (-1/2, -1/2)``, ``quad[1] = c - x + y -> (-1/2, S - 1/2)``,
``quad[2] = c + x + y -> (S - 1/2, S - 1/2)``, ``quad[3] = c + x - y -> (S - 1/2, -1/2)``.
(FFHQ's intermediate shrink/pad/4x-supersample steps only change how pixels are resampled.)

Everything here is host-side numpy + OpenCV: alignment runs once per frame or sequence, outside jit.
"""

from __future__ import annotations

import cv2
import numpy as np
from jaxtyping import Float

__all__ = ["ffhq_quad", "ffhq_transform", "warp_points", "invert", "warp_image", "unwarp_image"]

_INTERPOLATION = {"linear": cv2.INTER_LINEAR, "nearest": cv2.INTER_NEAREST, "cubic": cv2.INTER_CUBIC}
# dtypes cv2.warpAffine handles natively (int64 is silently truncated to int32, bool is refused).
_CV_DTYPES = (np.uint8, np.int8, np.uint16, np.int16, np.float32, np.float64)


def _check_landmarks(landmarks) -> np.ndarray:
    lm = np.asarray(landmarks, np.float64)
    if lm.ndim != 2 or lm.shape[1] != 2:
        raise ValueError(f"landmarks must have shape (68, 2) (x, y pixels), got {lm.shape}")
    if lm.shape[0] != 68:
        raise ValueError(f"FFHQ alignment needs the 68 iBUG landmarks (eyes 36-47, mouth corners 48 and 54); "
                         f"got {lm.shape[0]} points")
    if not np.all(np.isfinite(lm)):
        raise ValueError("landmarks contain NaN or infinite values")
    return lm


def _check_transform(transform) -> np.ndarray:
    t = np.asarray(transform, np.float64)
    if t.shape != (3, 3):
        raise ValueError(f"transform must be a (3, 3) homogeneous matrix, got shape {t.shape}")
    if not np.all(np.isfinite(t)):
        raise ValueError("transform contains NaN or infinite values")
    if not np.allclose(t[2], [0.0, 0.0, 1.0]):
        raise ValueError(f"transform must be affine (last row 0 0 1), got last row {t[2].tolist()}")
    if abs(np.linalg.det(t[:2, :2])) < 1e-12:
        raise ValueError("transform is singular")
    return t


def _check_size(output_size) -> int:
    if not isinstance(output_size, (int, np.integer)) or isinstance(output_size, bool) or output_size < 1:
        raise ValueError(f"output_size must be a positive integer, got {output_size!r}")
    return int(output_size)


def ffhq_quad(landmarks68: Float[np.ndarray, "68 2"]) -> Float[np.ndarray, "4 2"]:
    """The FFHQ crop quad ``(4, 2)`` (corners c-x-y, c-x+y, c+x+y, c+x-y, in image pixels) of 68 landmarks."""
    lm = _check_landmarks(landmarks68)
    eye_l, eye_r = lm[36:42].mean(0), lm[42:48].mean(0)
    eye_avg, e2e = (eye_l + eye_r) / 2, eye_r - eye_l
    mouth_avg = (lm[48] + lm[54]) / 2
    e2m = mouth_avg - eye_avg
    # x: the crop's horizontal half-axis, the eye line blended with the eye-mouth line turned by 90 deg.
    x = e2e - e2m[::-1] * np.array([-1.0, 1.0])
    norm = np.hypot(*x)
    if norm < 1e-9 * max(1.0, np.abs(lm).max()):
        raise ValueError("degenerate landmarks: eye centres and mouth corners give no crop direction")
    x = x / norm * max(2.0 * np.hypot(*e2e), 1.8 * np.hypot(*e2m))
    y = x[::-1] * np.array([-1.0, 1.0])
    c = eye_avg + 0.1 * e2m
    return np.stack([c - x - y, c - x + y, c + x + y, c + x - y])


def ffhq_transform(landmarks68: Float[np.ndarray, "68 2"], output_size: int = 1024) -> Float[np.ndarray, "3 3"]:
    """Similarity ``(3, 3)`` mapping image pixels to pixels of the ``output_size``-square FFHQ crop.

    ``landmarks68`` are the 68 iBUG points in image pixels ``(x, y)``; only the eyes (36-47) and the mouth
    corners (48, 54) are used. For a fixed camera and head pose, pass mean landmarks to get one transform
    for a whole sequence (our choice).
    """
    s_out = _check_size(output_size)
    quad = ffhq_quad(landmarks68)
    c = quad.mean(0)
    ax = (quad[3] - quad[0]) / 2                      # x: the crop's right half-axis
    half = np.hypot(*ax)
    rot = np.array([[ax[0], ax[1]], [-ax[1], ax[0]]]) / half     # rows: the crop's x and y directions
    scale = s_out / (2 * half)
    t = np.eye(3)
    t[:2, :2] = scale * rot
    t[:2, 2] = (s_out - 1) / 2 - scale * rot @ c       # centre -> the centre of the output square
    return t


def warp_points(points: Float[np.ndarray, "n 2"], transform: Float[np.ndarray, "3 3"]) -> Float[np.ndarray, "n 2"]:
    """Apply the affine ``transform (3, 3)`` to pixel coordinates ``points (N, 2)``."""
    t = _check_transform(transform)
    p = np.asarray(points, np.float64)
    if p.ndim != 2 or p.shape[1] != 2:
        raise ValueError(f"points must have shape (N, 2), got {p.shape}")
    if not np.all(np.isfinite(p)):
        raise ValueError("points contain NaN or infinite values")
    return p @ t[:2, :2].T + t[:2, 2]


def invert(transform: Float[np.ndarray, "3 3"]) -> Float[np.ndarray, "3 3"]:
    """Inverse of an affine ``transform (3, 3)`` (closed form, exact last row)."""
    t = _check_transform(transform)
    a_inv = np.linalg.inv(t[:2, :2])
    out = np.eye(3)
    out[:2, :2] = a_inv
    out[:2, 2] = -a_inv @ t[:2, 2]
    return out


def _warp(image, transform: np.ndarray, size_wh: tuple[int, int], interpolation: str, border_value) -> np.ndarray:
    img = np.asarray(image)
    if img.ndim not in (2, 3) or img.shape[0] < 1 or img.shape[1] < 1:
        raise ValueError(f"image must be (H, W) or (H, W, C), got shape {img.shape}")
    if interpolation not in _INTERPOLATION:
        raise ValueError(f"interpolation must be one of {sorted(_INTERPOLATION)}, got {interpolation!r}")
    if img.dtype.kind == "f" and not np.all(np.isfinite(img)):
        raise ValueError("image contains NaN or infinite values")
    dtype = img.dtype
    if dtype not in _CV_DTYPES:
        if interpolation != "nearest":
            raise ValueError(f"{dtype} images (masks, labels) can only be warped with interpolation='nearest'; "
                             "convert to float for smooth resampling")
        # Nearest only copies values, so float64 carries bools and integers up to 2**53 exactly.
        img = img.astype(np.float64)
    flags = _INTERPOLATION[interpolation]
    out = cv2.warpAffine(np.ascontiguousarray(img), transform[:2], size_wh, flags=flags,
                         borderMode=cv2.BORDER_CONSTANT, borderValue=(float(border_value),) * 4)
    if img.ndim == 3 and out.ndim == 2:               # OpenCV drops a trailing axis of length 1
        out = out[..., None]
    return out.astype(dtype) if out.dtype != dtype else out


def warp_image(image: np.ndarray, transform: Float[np.ndarray, "3 3"], output_size: int = 1024,
               interpolation: str = "linear", border_value: float = 0.0) -> np.ndarray:
    """Resample ``image (H, W[, C])`` into the ``(output_size, output_size[, C])`` frame of ``transform``.

    ``transform`` maps source pixels to output pixels (e.g. :func:`ffhq_transform`). Use
    ``interpolation="nearest"`` for masks and label images (bool and integer dtypes require it); "linear"
    and "cubic" for images. Pixels that come from outside the source get ``border_value``. Uses
    ``cv2.warpAffine`` (its sub-pixel positions are quantised to 1/32 pixel). Plain point sampling: when
    shrinking by much more than 2x, blur or downsample the source first to avoid aliasing.
    """
    s = _check_size(output_size)
    return _warp(image, _check_transform(transform), (s, s), interpolation, border_value)


def unwarp_image(aligned: np.ndarray, transform: Float[np.ndarray, "3 3"], image_shape,
                 interpolation: str = "linear", border_value: float = 0.0) -> np.ndarray:
    """Map an aligned crop ``(S, S[, C])`` back into the original frame of ``image_shape = (H, W[, ...])``,
    for compositing: the inverse of :func:`warp_image` with the same ``transform``.

    Pixels outside the crop get ``border_value``; warp a mask of ones the same way to know which.
    """
    shape = tuple(image_shape)
    if len(shape) < 2 or any(int(v) != v or v < 1 for v in shape[:2]):
        raise ValueError(f"image_shape must start with two positive integers (H, W), got {image_shape!r}")
    h, w = int(shape[0]), int(shape[1])
    return _warp(aligned, invert(transform), (w, h), interpolation, border_value)
