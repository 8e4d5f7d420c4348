"""FFHQ alignment (facejax.render.align): closed-form eye positions, a literal re-implementation of the
ffhq-dataset quad with PIL's QUAD warp as the reference resampler, equivariance, and warp round trips."""

import cv2
import numpy as np
import pytest

from facejax.render import align as A


def _face(cx=200.0, eye_y=180.0, half_eye_dist=30.0, mouth_y=250.0, half_mouth=25.0, rng=None):
    """A synthetic upright 68-point layout: eye contours around (cx -/+ d, eye_y), mouth corners at
    (cx -/+ half_mouth, mouth_y); the other points are filler the alignment must ignore."""
    rng = np.random.default_rng(0) if rng is None else rng
    lm = rng.uniform(100, 300, size=(68, 2))
    t = np.linspace(0, 2 * np.pi, 6, endpoint=False)
    ring = np.stack([9 * np.cos(t), 4 * np.sin(t)], -1)            # symmetric about its centre
    lm[36:42] = ring + [cx - half_eye_dist, eye_y]
    lm[42:48] = ring + [cx + half_eye_dist, eye_y]
    lm[48] = [cx - half_mouth, mouth_y]
    lm[54] = [cx + half_mouth, mouth_y]
    return lm


def _similarity(angle_deg, scale, shift, about=(0.0, 0.0)):
    """p -> scale * Rot(angle) (p - about) + about + shift."""
    a = np.deg2rad(angle_deg)
    t = np.eye(3)
    t[:2, :2] = scale * np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])
    t[:2, 2] = np.asarray(about) + shift - t[:2, :2] @ about
    return t


def _reference_quad(lm):
    """The quad of NVlabs/ffhq-dataset's recreate_aligned_images, written out as in that script."""
    eye_left = np.mean(lm[36:42], axis=0)
    eye_right = np.mean(lm[42:48], axis=0)
    eye_avg = (eye_left + eye_right) * 0.5
    eye_to_eye = eye_right - eye_left
    mouth_avg = (lm[48] + lm[54]) * 0.5
    eye_to_mouth = mouth_avg - eye_avg
    x = eye_to_eye - np.flipud(eye_to_mouth) * [-1, 1]
    x /= np.hypot(*x)
    x *= max(np.hypot(*eye_to_eye) * 2.0, np.hypot(*eye_to_mouth) * 1.8)
    y = np.flipud(x) * [-1, 1]
    c = eye_avg + eye_to_mouth * 0.1
    return np.stack([c - x - y, c - x + y, c + x + y, c + x - y])


@pytest.mark.parametrize("d,m,size", [(30.0, 70.0, 1024), (40.0, 60.0, 1024), (35.0, 65.0, 256)])
def test_eyes_land_where_the_ffhq_formula_puts_them(d, m, size):
    # Upright symmetric face: e2e = (2d, 0), e2m = (0, m), so x = (2d + m, 0) rescaled to
    # half-width h = max(4d, 1.8m), centre c = eye_avg + (0, 0.1m), scale size / 2h, and the crop centre
    # goes to ((size - 1) / 2, (size - 1) / 2).
    lm = _face(half_eye_dist=d, eye_y=180.0, mouth_y=180.0 + m)
    t = A.ffhq_transform(lm, size)
    s = size / (2 * max(4 * d, 1.8 * m))
    mid = (size - 1) / 2
    eyes = A.warp_points(np.stack([lm[36:42].mean(0), lm[42:48].mean(0)]), t)
    np.testing.assert_allclose(eyes, [[mid - s * d, mid - s * 0.1 * m], [mid + s * d, mid - s * 0.1 * m]], atol=1e-9)
    mouth = A.warp_points(lm[[48, 54]], t)
    np.testing.assert_allclose(mouth, [[mid - s * 25.0, mid + s * 0.9 * m], [mid + s * 25.0, mid + s * 0.9 * m]],
                               atol=1e-9)


def test_quad_matches_the_ffhq_script_and_maps_to_the_output_square():
    rng = np.random.default_rng(1)
    lm = A.warp_points(_face(rng=rng) + rng.normal(0, 2, (68, 2)), _similarity(17.0, 1.3, [40.0, -10.0]))
    np.testing.assert_allclose(A.ffhq_quad(lm), _reference_quad(lm), atol=1e-10)
    t = A.ffhq_transform(lm, 512)
    corners = [[-0.5, -0.5], [-0.5, 511.5], [511.5, 511.5], [511.5, -0.5]]  # pixel-area corners
    np.testing.assert_allclose(A.warp_points(_reference_quad(lm), t), corners, atol=1e-9)


def test_warp_image_matches_pil_quad_transform_of_the_ffhq_script():
    PIL = pytest.importorskip("PIL.Image")
    rng = np.random.default_rng(2)
    img = cv2.GaussianBlur(rng.random((360, 420)).astype(np.float32), (0, 0), 4.0)
    img = (img - img.min()) / np.ptp(img)
    lm = A.warp_points(_face(cx=210, eye_y=170), _similarity(-12.0, 1.0, [0.0, 0.0], about=(210, 180)))
    size = 192
    quad = _reference_quad(lm)
    ref = np.asarray(PIL.fromarray(img, mode="F").transform((size, size), PIL.QUAD, tuple((quad + 0.5).flatten()),
                                                             PIL.BILINEAR))
    ours = A.warp_image(img, A.ffhq_transform(lm, size), size)
    inner = (slice(4, -4), slice(4, -4))
    # cv2 quantises sample positions to 1/32 px; on this smooth image that is well under 1% of the range.
    np.testing.assert_allclose(ours[inner], ref[inner], atol=5e-3)


def test_alignment_is_equivariant_to_similarities():
    rng = np.random.default_rng(3)
    lm = _face(rng=rng) + rng.normal(0, 3, (68, 2))
    aligned = A.warp_points(lm, A.ffhq_transform(lm))
    for angle, scale, shift in [(37.0, 1.7, [55.0, -20.0]), (-80.0, 0.4, [300.0, 12.5]), (180.0, 3.0, [0.0, 0.0])]:
        s = _similarity(angle, scale, shift)
        moved = lm @ s[:2, :2].T + s[:2, 2]
        np.testing.assert_allclose(A.warp_points(moved, A.ffhq_transform(moved)), aligned, atol=1e-6)
        np.testing.assert_allclose(A.ffhq_transform(moved) @ s, A.ffhq_transform(lm), atol=1e-9)


def test_transform_is_a_similarity_and_invert_is_exact():
    lm = A.warp_points(_face(), _similarity(23.0, 0.8, [5.0, 7.0]))
    t = A.ffhq_transform(lm, 1024)
    r = t[:2, :2] / np.sqrt(abs(np.linalg.det(t[:2, :2])))
    np.testing.assert_allclose(r @ r.T, np.eye(2), atol=1e-12)      # rotation times a uniform scale
    assert np.linalg.det(r) > 0                                     # no mirroring
    np.testing.assert_allclose(A.invert(t) @ t, np.eye(3), atol=1e-12)
    np.testing.assert_allclose(t @ A.invert(t), np.eye(3), atol=1e-9)
    np.testing.assert_allclose(A.invert(t), np.linalg.inv(t), atol=1e-12)
    p = np.random.default_rng(4).uniform(0, 400, (20, 2))
    np.testing.assert_allclose(A.warp_points(A.warp_points(p, t), A.invert(t)), p, atol=1e-9)


@pytest.mark.parametrize("interpolation", ["linear", "nearest"])
def test_a_drawn_dot_moves_to_warp_points_of_its_centre(interpolation):
    img = np.zeros((300, 400), np.float32)
    centre = (230, 140)
    cv2.circle(img, centre, 9, 1.0, thickness=-1)
    lm = A.warp_points(_face(cx=200, eye_y=150, half_eye_dist=25, mouth_y=205), _similarity(25.0, 1.0, [0, 0], about=(200, 170)))
    t = A.ffhq_transform(lm, 512)                                   # about 1.8x magnification, rotated
    out = A.warp_image(img, t, 512, interpolation=interpolation)
    ys, xs = np.mgrid[:512, :512]
    centroid = np.array([(out * xs).sum(), (out * ys).sum()]) / out.sum()
    expected = A.warp_points(np.array([centre], float), t)[0]
    assert np.linalg.norm(centroid - expected) < 0.5
    assert 0.5 < out.sum() / (img.sum() * np.linalg.det(t[:2, :2])) < 1.5    # the dot did not vanish


def test_round_trip_matches_inside_the_crop():
    rng = np.random.default_rng(5)
    img = cv2.GaussianBlur(rng.random((240, 320, 3)).astype(np.float32), (0, 0), 5.0)
    img = (img - img.min()) / np.ptp(img)
    lm = A.warp_points(_face(cx=160, eye_y=110, half_eye_dist=22, mouth_y=160), _similarity(-15.0, 1.0, [0, 0], about=(160, 130)))
    t = A.ffhq_transform(lm, 256)
    aligned = A.warp_image(img, t, 256)
    back = A.unwarp_image(aligned, t, img.shape)
    inside = A.unwarp_image(np.ones((256, 256), np.float32), t, img.shape, interpolation="nearest")
    inside[:3], inside[-3:], inside[:, :3], inside[:, -3:] = 0, 0, 0, 0   # and away from the image's
    inside = cv2.erode(inside, np.ones((5, 5), np.uint8)) > 0.5    # away from the crop's border
    assert back.shape == img.shape and inside.mean() > 0.2
    # Two bilinear resamplings of a smooth image: a small blur, nothing more.
    np.testing.assert_allclose(back[inside], img[inside], atol=0.01)
    assert np.all(back[~(A.unwarp_image(np.ones((256, 256), np.float32), t, img.shape) > 0)] == 0)


def test_masks_and_labels_keep_their_values_and_dtypes():
    labels = np.zeros((120, 160), np.int64)
    labels[30:90, 40:120] = 2 ** 40 + 3                             # more than int32 holds
    labels[50:70, 70:90] = 7
    mask = labels > 0
    lm = _face(cx=80, eye_y=50, half_eye_dist=15, mouth_y=85)
    t = A.ffhq_transform(lm, 128)
    out = A.warp_image(labels, t, 128, interpolation="nearest")
    assert out.dtype == np.int64 and set(np.unique(out)) <= {0, 7, 2 ** 40 + 3} and (out == 7).any()
    m = A.warp_image(mask, t, 128, interpolation="nearest")
    assert m.dtype == bool and m.any()
    one_channel = A.warp_image(np.ones((120, 160, 1), np.float32), t, 128)
    assert one_channel.shape == (128, 128, 1)
    many = A.warp_image(np.ones((120, 160, 19), np.float32), t, 128)
    assert many.shape == (128, 128, 19)


def test_bad_input_raises():
    lm = _face()
    t = A.ffhq_transform(lm, 64)
    with pytest.raises(ValueError, match="68"):
        A.ffhq_transform(np.zeros((89, 2)))
    with pytest.raises(ValueError, match="68"):
        A.ffhq_transform(np.zeros((68, 3)))
    cases = [
        lambda: A.ffhq_transform(np.where(np.arange(68)[:, None] == 40, np.nan, lm)),
        lambda: A.ffhq_transform(np.zeros((68, 2))),                 # degenerate: no crop direction
        lambda: A.ffhq_transform(lm, 0),
        lambda: A.ffhq_transform(lm, 10.5),
        lambda: A.warp_points(np.zeros((5, 3)), t),
        lambda: A.warp_points(np.zeros((5, 2)), np.eye(2)),
        lambda: A.warp_points(np.zeros((5, 2)), np.diag([1.0, 1.0, 2.0])),   # not affine
        lambda: A.invert(np.diag([1.0, 0.0, 1.0])),                   # singular
        lambda: A.warp_image(np.zeros((4, 4, 4, 4)), t, 64),
        lambda: A.warp_image(np.zeros((40, 40)), t, 64, interpolation="area"),
        lambda: A.warp_image(np.zeros((40, 40), bool), t, 64),        # masks need nearest
        lambda: A.warp_image(np.full((40, 40), np.nan, np.float32), t, 64),
        lambda: A.unwarp_image(np.zeros((64, 64)), t, (0, 10)),
    ]
    for k, case in enumerate(cases):
        with pytest.raises(ValueError):
            case()
            pytest.fail(f"case {k} did not raise")
