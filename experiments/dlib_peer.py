"""dlib as a measuring peer: how "real" a rendered face looks to a landmark detector trained on photographs.

    python -m experiments.dlib_peer docs/images/skin_render.png ...   # faces and landmarks found per file

The peer is dlib's HOG frontal face detector (``dlib.get_frontal_face_detector``) followed by its
68-point iBUG shape predictor (an ensemble of regression trees, Kazemi & Sullivan 2014, trained on
iBUG 300-W photographs), the model file ``shape_predictor_68_face_landmarks.dat`` that the
``face_recognition_models`` package ships. Both are test extras (``pip install -e '.[test]'``:
``dlib-bin``, ``face_recognition_models``); the ``facejax`` package never imports dlib. When either is
missing, :func:`available` is False and :func:`unavailable_reason` says why. The model file can be
given explicitly through the environment variable ``FACEJAX_DLIB_PREDICTOR``.

API:

* :func:`detect_landmarks` ``(images, boxes=None) -> (found (N,) bool, points (N, 68, 2) float64)``,
  NaN rows where no face was found; :func:`detect_faces` lists every box of one image;
  :func:`box_from_landmarks` makes detector-like boxes from ground truth for predictor-only mode.
* :func:`nme` per-image normalised mean error against ground truth (300-W convention: mean point-to-point
  distance over the 68 points divided by the ground truth's outer-eye-corner distance, points 36 and 45
  0-based), and :func:`summary` ``(found, nme) -> {detection_rate, nme_mean, nme_median, n, n_found}``.

Pixel convention. dlib's coordinates are pixel *indices*: the centre of pixel ``(x, y)`` (row ``y``,
column ``x``) is at the integer point ``(x, y)``, and that pixel covers ``[x - 0.5, x + 0.5)``. This is
how the shape predictor reads the image: each feature location is rounded to the nearest integer point
``p`` (``dlib::vector`` float -> integer conversion is ``floor(v + 0.5)``) and sampled as
``img[p.y][p.x]`` (``dlib/image_processing/shape_predictor.h``, ``extract_feature_pixel_values``). Its
output parts are rounded to integers the same way, so dlib landmarks carry a quantisation error of up to
0.5 px per coordinate (about 0.29 px RMS). A ``dlib.rectangle(l, t, r, b)`` is inclusive: it covers
pixels ``l..r`` by ``t..b``. This module converts everything to facejax's camera convention (pixel
centres at integer + 0.5, :mod:`facejax.render.camera`; pixel ``(x, y)`` covers ``[x, x + 1)``), so:

* returned landmarks are dlib's integer points **plus 0.5**; they compare directly with ground-truth
  landmarks projected by :func:`facejax.render.camera.project` (pixel centres at +0.5);
* boxes (given or returned) are ``(x0, y0, x1, y1)`` pixel *edges* in that convention: dlib's
  ``rectangle(l, t, r, b)`` is the box ``(l, t, r + 1, b + 1)``, and a given box becomes
  ``rectangle(round(x0), round(y0), round(x1) - 1, round(y1) - 1)``.

Caveat: what the predictor learned to call "the outer eye corner" is whatever the 300-W annotators
clicked, in the annotation files' convention; a sub-pixel systematic offset between that and a
renderer's exact anatomical landmark is part of what the peer measures, not corrected here.
"""

from __future__ import annotations

import functools
import importlib.util
import os
from collections.abc import Sequence
from pathlib import Path

import numpy as np

N_POINTS = 68
EYE_CORNERS = (36, 45)          # outer eye corners, iBUG-68 0-based: the 300-W inter-ocular normaliser
PIXEL_OFFSET = 0.5              # dlib pixel index -> facejax coordinates (pixel centres at +0.5)
PREDICTOR_ENV = "FACEJAX_DLIB_PREDICTOR"
PREDICTOR_FILE = "shape_predictor_68_face_landmarks.dat"


def predictor_path() -> Path | None:
    """The 68-point model file: ``$FACEJAX_DLIB_PREDICTOR``, else the one in ``face_recognition_models``.

    The package is located without importing it (its ``__init__`` imports the deprecated
    ``pkg_resources``, which new setuptools no longer ships); None when neither is there.
    """
    env = os.environ.get(PREDICTOR_ENV)
    if env:
        return Path(env)
    spec = importlib.util.find_spec("face_recognition_models")
    if spec is None or not spec.submodule_search_locations:
        return None
    for loc in spec.submodule_search_locations:
        p = Path(loc) / "models" / PREDICTOR_FILE
        if p.is_file():
            return p
    return None


@functools.cache
def unavailable_reason() -> str | None:
    """Why the peer cannot run here (a sentence), or None when it can."""
    if importlib.util.find_spec("dlib") is None:
        return "dlib is not installed (pip install dlib-bin, or the test extra: pip install -e '.[test]')"
    p = predictor_path()
    if p is None:
        return ("the 68-point shape predictor is missing: pip install face_recognition_models, or set "
                f"{PREDICTOR_ENV} to a {PREDICTOR_FILE}")
    if not p.is_file():
        return f"{PREDICTOR_ENV}={p} is not a file"
    try:
        _models()
    except Exception as e:  # noqa: BLE001 -- any failure to load is a reason not to run
        return f"dlib failed to load ({type(e).__name__}: {e})"
    return None


def available() -> bool:
    """True when dlib and the 68-point model load; else see :func:`unavailable_reason`."""
    return unavailable_reason() is None


@functools.cache
def _models():
    import dlib  # the only place dlib is imported
    p = predictor_path()
    if p is None or not p.is_file():
        raise FileNotFoundError(f"no {PREDICTOR_FILE} (pip install face_recognition_models, or set {PREDICTOR_ENV})")
    return dlib, dlib.get_frontal_face_detector(), dlib.shape_predictor(str(p))


def _require():
    reason = unavailable_reason()
    if reason is not None:
        raise RuntimeError(f"the dlib peer is unavailable: {reason}")
    return _models()


def to_uint8_rgb(image) -> np.ndarray:
    """An (H, W, 3) RGB image as the C-contiguous uint8 array dlib wants.

    uint8 passes through; float (or other numeric) input is read as intensities in [0, 1], clipped,
    scaled by 255 and rounded to nearest. Grey (H, W) is repeated to 3 channels; RGBA is refused
    (composite it over a background first: dlib has no notion of alpha).
    """
    a = np.asarray(image)
    if a.ndim == 2:
        a = np.repeat(a[..., None], 3, axis=-1)
    if a.ndim != 3 or a.shape[-1] != 3:
        raise ValueError(f"an image must be RGB (H, W, 3) or grey (H, W), got shape {a.shape}"
                         + (" (composite RGBA over a background first)" if a.ndim == 3 and a.shape[-1] == 4 else ""))
    if a.shape[0] < 1 or a.shape[1] < 1:
        raise ValueError(f"an image must have at least one pixel, got shape {a.shape}")
    if a.dtype != np.uint8:
        if a.dtype == bool or not np.issubdtype(a.dtype, np.number):
            raise ValueError(f"an image must be uint8 or float in [0, 1], got dtype {a.dtype}")
        f = a.astype(np.float64)
        if not np.all(np.isfinite(f)):
            raise ValueError("a float image has NaN or infinite values")
        a = np.rint(np.clip(f, 0.0, 1.0) * 255.0).astype(np.uint8)
    return np.ascontiguousarray(a)


def _as_list(images) -> list:
    """A batch (N, H, W, 3), a single (H, W, 3) image, or a sequence of images of any sizes -> a list."""
    if isinstance(images, np.ndarray) or hasattr(images, "__array__") and not isinstance(images, Sequence):
        a = np.asarray(images)
        if a.ndim == 4:
            return list(a)
        if a.ndim == 3 and a.shape[-1] == 3:
            return [a]
        raise ValueError(f"images must be (N, H, W, 3), (H, W, 3) or a sequence of images, got shape {a.shape}")
    return list(images)


def _box_from_rect(r) -> np.ndarray:
    return np.array([r.left(), r.top(), r.right() + 1, r.bottom() + 1], dtype=np.float64)


def detect_faces(image, upsample: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """Every frontal face the HOG detector finds in one image: boxes (K, 4) and scores (K,).

    Boxes are ``(x0, y0, x1, y1)`` pixel edges (pixel centres at +0.5, see the module docstring);
    ``upsample`` is the number of 2x upsamplings before detection (1 finds faces down to about
    40 x 40 px, 0 to about 80 x 80). Scores are the detector's SVM margins (threshold 0).
    """
    _, detector, _ = _require()
    rects, scores, _ = detector.run(to_uint8_rgb(image), int(upsample), 0.0)
    boxes = np.array([_box_from_rect(r) for r in rects], dtype=np.float64).reshape(-1, 4)
    return boxes, np.asarray(scores, dtype=np.float64).reshape(-1)


def detect_landmarks(images, boxes=None, upsample: int = 1, return_boxes: bool = False):
    """dlib's 68 landmarks for each image: ``(found (N,) bool, points (N, 68, 2) float64)``.

    ``images``: a batch (N, H, W, 3), one (H, W, 3) image (N = 1) or a sequence of images of any sizes;
    float RGB in [0, 1] or uint8 (see :func:`to_uint8_rgb`). Each is searched with the frontal face
    detector (``upsample`` times 2x upsampled, default 1); of several faces the largest box is taken;
    the shape predictor then places the 68 points in it. ``points`` are ``(x, y)`` pixels with pixel
    centres at +0.5 (dlib's integer points + 0.5, so on a grid of half-integers), NaN where
    ``found`` is False.

    ``boxes`` (N, 4) ``(x0, y0, x1, y1)`` pixel edges skips the detector (predictor-only mode): the
    predictor starts from the given box, e.g. one made from ground-truth landmarks when the detector
    rejects a render, which measures the landmarks' plausibility apart from detectability. The
    predictor was trained on detector boxes, so a box should be placed like one (a square about the
    size of the points' extent that cuts the chin; :func:`box_from_landmarks` makes one). A row with any NaN
    means "no face" (found False). With ``return_boxes`` the boxes used (N, 4) (NaN where none) come
    third.
    """
    dlib, detector, predictor = _require()
    ims = _as_list(images)
    n = len(ims)
    if boxes is not None:
        boxes = np.asarray(boxes, dtype=np.float64)
        if boxes.shape != (n, 4):
            raise ValueError(f"boxes must be (N, 4) = ({n}, 4) (x0, y0, x1, y1), got shape {boxes.shape}")
    found = np.zeros(n, dtype=bool)
    points = np.full((n, N_POINTS, 2), np.nan)
    used = np.full((n, 4), np.nan)
    for i, im in enumerate(ims):
        img = to_uint8_rgb(im)
        if boxes is None:
            rects = detector(img, int(upsample))
            if len(rects) == 0:
                continue
            rect = max(rects, key=lambda r: r.width() * r.height())
        else:
            b = boxes[i]
            if not np.all(np.isfinite(b)):
                continue
            x0, y0, x1, y1 = (int(np.rint(v)) for v in b)
            if x1 <= x0 or y1 <= y0:
                raise ValueError(f"box {i} {b.tolist()} is empty (need x1 > x0 and y1 > y0)")
            rect = dlib.rectangle(x0, y0, x1 - 1, y1 - 1)
        shape = predictor(img, rect)
        points[i] = [(shape.part(k).x + PIXEL_OFFSET, shape.part(k).y + PIXEL_OFFSET) for k in range(N_POINTS)]
        used[i] = _box_from_rect(rect)
        found[i] = True
    return (found, points, used) if return_boxes else (found, points)


def box_from_landmarks(landmarks) -> np.ndarray:
    """A detector-like square box (N, 4) ``(x0, y0, x1, y1)`` from 68-point landmarks (N, 68, 2).

    A heuristic for predictor-only mode: a square of side 1.05 x the larger extent of the points,
    centred horizontally on them and 0.1 side above their bounding-box centre (dlib's box cuts the
    chin). Fitted to the frontal detector's own boxes and the predictor's points on the 148 faces it
    finds in ``docs/images`` (side / extent 1.05 +- 0.10, vertical offset -0.10 +- 0.03 side, horizontal
    0.02 +- 0.05). Rows with NaN give NaN boxes.
    """
    lm = np.asarray(landmarks, dtype=np.float64)
    if lm.ndim != 3 or lm.shape[1:] != (N_POINTS, 2):
        raise ValueError(f"landmarks must be (N, {N_POINTS}, 2), got shape {lm.shape}")
    lo, hi = lm.min(axis=1), lm.max(axis=1)
    side = 1.05 * np.maximum(hi[:, 0] - lo[:, 0], hi[:, 1] - lo[:, 1])
    cx = 0.5 * (lo[:, 0] + hi[:, 0])
    cy = 0.5 * (lo[:, 1] + hi[:, 1]) - 0.1 * side
    return np.stack([cx - side / 2, cy - side / 2, cx + side / 2, cy + side / 2], axis=-1)


def nme(pred, gt) -> np.ndarray:
    """Per-image normalised mean error (N,): mean over the 68 points of ``|pred - gt|`` / inter-ocular.

    The inter-ocular distance is the 300-W one: between the ground truth's outer eye corners, iBUG-68
    points 36 and 45 (0-based). ``pred`` and ``gt`` are (N, 68, 2) (or one (68, 2) set) in the same
    pixel convention; a row of ``pred`` with NaN (not found) gives NaN. Multiply by 100 for the
    percentages that papers quote.
    """
    p = np.asarray(pred, dtype=np.float64)
    g = np.asarray(gt, dtype=np.float64)
    if p.ndim == 2:
        p = p[None]
    if g.ndim == 2:
        g = g[None]
    if p.shape[1:] != (N_POINTS, 2) or g.shape[1:] != (N_POINTS, 2) or p.shape[0] != g.shape[0]:
        raise ValueError(f"pred and gt must both be (N, {N_POINTS}, 2), got {p.shape} and {g.shape}")
    if not np.all(np.isfinite(g)):
        raise ValueError("gt has NaN or infinite landmarks")
    iod = np.linalg.norm(g[:, EYE_CORNERS[0]] - g[:, EYE_CORNERS[1]], axis=-1)
    if np.any(iod <= 0):
        raise ValueError(f"gt rows {np.flatnonzero(iod <= 0).tolist()} have coincident outer eye corners "
                         "(points 36 and 45): the inter-ocular distance is 0")
    return np.linalg.norm(p - g, axis=-1).mean(axis=-1) / iod


def summary(found, nme_values) -> dict:
    """``{detection_rate, nme_mean, nme_median, n, n_found}`` over N images.

    ``detection_rate`` = fraction of ``found``; the NME statistics are over found images with a finite
    NME only (NaN when there are none).
    """
    f = np.asarray(found, dtype=bool).reshape(-1)
    e = np.asarray(nme_values, dtype=np.float64).reshape(-1)
    if f.shape != e.shape:
        raise ValueError(f"found and nme must have the same length, got {f.shape} and {e.shape}")
    ok = e[f & np.isfinite(e)]
    return {"detection_rate": float(f.mean()) if f.size else float("nan"),
            "nme_mean": float(ok.mean()) if ok.size else float("nan"),
            "nme_median": float(np.median(ok)) if ok.size else float("nan"),
            "n": int(f.size), "n_found": int(f.sum())}


def _load_png(path, background: float = 1.0) -> np.ndarray:
    """A float RGB image in [0, 1]; RGBA is composited over a grey ``background``."""
    from PIL import Image
    im = np.asarray(Image.open(path).convert("RGBA"), dtype=np.float64) / 255.0
    rgb, alpha = im[..., :3], im[..., 3:]
    return rgb * alpha + background * (1.0 - alpha)


def main(argv=None) -> None:
    import argparse
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("images", nargs="+", help="image files (RGBA composited over white)")
    ap.add_argument("--upsample", type=int, default=1)
    args = ap.parse_args(argv)
    if not available():
        raise SystemExit(f"dlib peer unavailable: {unavailable_reason()}")
    for path in args.images:
        img = _load_png(path)
        boxes, scores = detect_faces(img, args.upsample)
        sizes = ", ".join(f"{b[2] - b[0]:.0f}px@{s:+.2f}" for b, s in zip(boxes, scores))
        print(f"{path}: {img.shape[1]}x{img.shape[0]}, {len(boxes)} face(s) {sizes}")


if __name__ == "__main__":
    main()
