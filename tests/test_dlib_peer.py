"""The dlib measuring peer (experiments/dlib_peer.py): NME arithmetic, conversions, and dlib on images
with no face. Tests that run dlib skip with the reason when dlib or its 68-point model is missing; no test
asserts what dlib finds on a face (the repository has no real photograph with ground truth to pin)."""

import ast
from pathlib import Path

import numpy as np
import pytest

from experiments import dlib_peer as dp

needs_dlib = pytest.mark.skipif(not dp.available(), reason=f"dlib peer: {dp.unavailable_reason()}")


def _landmarks(n=1, seed=0):
    """A plausible-looking 68-point set (N, 68, 2), outer eye corners 36 and 45 set 40 px apart."""
    r = np.random.default_rng(seed)
    lm = r.uniform(40.0, 160.0, size=(n, 68, 2))
    lm[:, 36] = (80.0, 90.0)
    lm[:, 45] = (120.0, 90.0)
    return lm


def test_nme_of_a_translated_copy_is_offset_over_inter_ocular():
    gt = _landmarks(3)
    pred = gt + np.array([3.0, 4.0])                          # every point off by 5 px; IOD 40 px
    np.testing.assert_allclose(dp.nme(pred, gt), np.full(3, 5.0 / 40.0), rtol=0, atol=1e-15)


def test_nme_hand_computed_single_point_and_normaliser():
    gt = _landmarks(2)
    gt[1, 45] = (80.0, 150.0)                                 # IOD 60 (vertical) for image 1
    pred = gt.copy()
    pred[0, 10] += (6.0, 8.0)                                 # one point 10 px off: 10 / 68 / 40
    pred[1, 0] += (0.0, -34.0)                                # 34 / 68 / 60
    np.testing.assert_allclose(dp.nme(pred, gt), [10.0 / 68 / 40, 34.0 / 68 / 60], rtol=1e-14)
    np.testing.assert_allclose(dp.nme(pred[0], gt[0]), [10.0 / 68 / 40], rtol=1e-14)   # one (68, 2) set


def test_nme_uses_ground_truth_eye_corners_only():
    gt = _landmarks(1)
    pred = gt.copy()
    pred[0, 36] += (20.0, 0.0)                                # moving pred's corners does not change the scale
    np.testing.assert_allclose(dp.nme(pred, gt), [20.0 / 68 / 40], rtol=1e-14)


def test_nme_nan_rows_and_bad_input():
    gt = _landmarks(2)
    pred = gt + 1.0
    pred[1] = np.nan
    e = dp.nme(pred, gt)
    assert np.isfinite(e[0]) and np.isnan(e[1])
    with pytest.raises(ValueError, match="inter-ocular distance is 0"):
        bad = gt.copy()
        bad[0, 45] = bad[0, 36]
        dp.nme(pred, bad)
    with pytest.raises(ValueError, match=r"\(N, 68, 2\)"):
        dp.nme(pred[:, :67], gt[:, :67])
    with pytest.raises(ValueError, match="NaN"):
        dp.nme(gt, pred)


def test_summary_ignores_not_found_and_nan():
    found = np.array([True, True, False, True, False])
    e = np.array([0.02, 0.04, np.nan, 0.09, 0.5])             # the last is not found: ignored though finite
    s = dp.summary(found, e)
    assert s == {"detection_rate": 0.6, "nme_mean": pytest.approx(0.05), "nme_median": pytest.approx(0.04),
                 "n": 5, "n_found": 3}
    s = dp.summary(np.zeros(2, bool), np.full(2, np.nan))
    assert s["detection_rate"] == 0.0 and np.isnan(s["nme_mean"]) and np.isnan(s["nme_median"])


def test_to_uint8_rgb():
    f = np.array([[[0.0, 0.5, 1.0], [-0.2, 1.7, 0.25]]])
    u = dp.to_uint8_rgb(f)
    assert u.dtype == np.uint8 and u.flags.c_contiguous
    np.testing.assert_array_equal(u, [[[0, 128, 255], [0, 255, 64]]])
    a = np.zeros((4, 6, 3), np.uint8)[:, ::2]                 # non-contiguous uint8 view
    assert dp.to_uint8_rgb(a).flags.c_contiguous
    assert dp.to_uint8_rgb(np.zeros((4, 5))).shape == (4, 5, 3)
    with pytest.raises(ValueError, match="RGBA"):
        dp.to_uint8_rgb(np.zeros((4, 4, 4)))
    with pytest.raises(ValueError, match="NaN"):
        dp.to_uint8_rgb(np.full((2, 2, 3), np.nan))


def test_box_from_landmarks_is_the_documented_square():
    lm = _landmarks(2)
    b = dp.box_from_landmarks(lm)
    assert b.shape == (2, 4)
    np.testing.assert_allclose(b[:, 2] - b[:, 0], b[:, 3] - b[:, 1])
    side = 1.05 * (lm.max(axis=1) - lm.min(axis=1)).max(axis=1)
    np.testing.assert_allclose(b[:, 2] - b[:, 0], side)
    np.testing.assert_allclose((b[:, 0] + b[:, 2]) / 2, (lm.min(axis=1)[:, 0] + lm.max(axis=1)[:, 0]) / 2)
    np.testing.assert_allclose((b[:, 1] + b[:, 3]) / 2, (lm.min(axis=1)[:, 1] + lm.max(axis=1)[:, 1]) / 2 - 0.1 * side)
    nan = lm.copy()
    nan[1, 3] = np.nan
    assert np.isfinite(dp.box_from_landmarks(nan)[0]).all() and np.isnan(dp.box_from_landmarks(nan)[1]).all()


def test_facejax_package_never_imports_dlib():
    root = Path(__file__).resolve().parents[1] / "facejax"
    for path in root.rglob("*.py"):
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            names = ([a.name for a in node.names] if isinstance(node, ast.Import)
                     else [node.module or ""] if isinstance(node, ast.ImportFrom) else [])
            assert not any(n.split(".")[0] in ("dlib", "face_recognition_models") for n in names), path


@needs_dlib
@pytest.mark.parametrize("dtype", ["float", "uint8"])
def test_blank_grey_image_has_no_face(dtype):
    img = np.full((240, 320, 3), 0.5)
    if dtype == "uint8":
        img = np.full((240, 320, 3), 128, np.uint8)
    found, pts, boxes = dp.detect_landmarks(np.stack([img, img]), return_boxes=True)
    assert found.shape == (2,) and not found.any()
    assert pts.shape == (2, 68, 2) and pts.dtype == np.float64 and np.isnan(pts).all()
    assert np.isnan(boxes).all()
    b, s = dp.detect_faces(img)
    assert b.shape == (0, 4) and s.shape == (0,)


@needs_dlib
def test_predictor_only_mode_pixel_convention():
    """Given boxes skip the detector. On a uniform image every feature is equal, so the predictor's shape is
    the same in box-normalised coordinates: an integer shift of the box shifts every point by exactly that,
    points sit on half-integers (dlib's integer pixel indices + 0.5), and the box round-trips."""
    img = np.full((300, 300, 3), 0.5)
    boxes = np.array([[60.0, 50.0, 200.0, 190.0], [67.0, 45.0, 207.0, 185.0], [np.nan] * 4])
    found, pts, used = dp.detect_landmarks([img, img, img], boxes=boxes, return_boxes=True)
    np.testing.assert_array_equal(found, [True, True, False])
    np.testing.assert_array_equal(used[:2], boxes[:2])
    assert np.isnan(pts[2]).all() and np.isnan(used[2]).all()
    np.testing.assert_array_equal(pts[1] - pts[0], np.broadcast_to([7.0, -5.0], (68, 2)))
    np.testing.assert_array_equal(pts[:2] - 0.5, np.round(pts[:2] - 0.5))
    inside = (pts[:2] >= boxes[:2, None, :2] - 20) & (pts[:2] <= boxes[:2, None, 2:] + 20)
    assert inside.all()
    with pytest.raises(ValueError, match=r"\(N, 4\)"):
        dp.detect_landmarks([img], boxes=boxes)


@needs_dlib
def test_images_as_batch_single_and_list_of_sizes():
    found, pts = dp.detect_landmarks(np.zeros((64, 80, 3)))            # one image -> N = 1
    assert found.shape == (1,) and pts.shape == (1, 68, 2)
    found, pts = dp.detect_landmarks([np.zeros((64, 80, 3)), np.zeros((50, 50, 3), np.uint8)])
    assert found.shape == (2,) and pts.shape == (2, 68, 2)
