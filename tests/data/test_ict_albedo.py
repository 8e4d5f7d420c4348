"""The ICT head's procedural albedo: fields placed on ICT's own anatomy, SynthFaceDB-like parameters,
colours that read as a face (lips red, brows dark, mouth inside dark) and expression redness where
the expression acts."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from facejax.data.ict import albedo as ia
from facejax.data.ict import facekit


@pytest.fixture(scope="module")
def kit():
    return facekit.load()


@pytest.fixture(scope="module")
def f(kit):
    return ia.fields(kit)


@pytest.fixture(scope="module")
def skin_ids():
    return facekit.part_vertices("skin")


@pytest.fixture(scope="module")
def fs(f, skin_ids):
    return f.take(skin_ids)


def _nearest(kit, f, xy, part="face"):
    """Vertex of ``part`` nearest in face-xy to ``xy`` among the front-most (largest z) candidates."""
    ids = facekit.part_vertices(part)
    d = np.linalg.norm(f.xy[ids] - np.asarray(xy), axis=1)
    close = ids[d < d.min() + 1.0]
    return close[np.argmax(kit.neutral[close, 2])]


def _b(kit, **weights):
    b = np.zeros(len(kit.expression_names), np.float32)
    for name, w in weights.items():
        b[kit.expression_names.index(name)] = w
    return jnp.asarray(b)


def _luma(c):
    return c @ np.array([0.2126, 0.7152, 0.0722])


def test_expression_names_match_the_model(kit):
    assert ia.EXPRESSION_NAMES == kit.expression_names


def test_fields_shapes_ranges_and_zero_off_the_skin(kit, f):
    n = facekit.N_VERTICES
    assert f.xy.shape == (n, 2)
    lo, hi = facekit.PARTS["skin"]
    for name, a in f._asdict().items():
        assert a.dtype == np.float32 and np.isfinite(a).all(), name
        if name == "xy":
            continue
        assert a.shape == (n,), name
        assert a.min() >= 0.0 and a.max() <= 1.0, name
        if name not in ("iris", "pupil", "tongue"):
            assert not a[hi:].any(), f"{name} is nonzero off the skin"
    # origin between the inner eye corners, +x the subject's left (landmark 42 is the left eye's inner corner)
    np.testing.assert_allclose(0.5 * (f.xy[kit.landmarks[39]] + f.xy[kit.landmarks[42]]), 0.0, atol=1e-4)
    assert f.xy[kit.landmarks[42], 0] > 0 > f.xy[kit.landmarks[39], 0]
    assert f.xy[kit.landmarks[19], 1] > f.xy[kit.landmarks[37], 1] > f.xy[kit.landmarks[30], 1] > f.xy[kit.landmarks[57], 1]


def test_fields_sit_on_the_anatomy(kit, f):
    lm, xy = kit.landmarks, f.xy
    # the red of the lips: midway between the outer and inner contour, upper and lower lip
    for outer, inner in ((51, 62), (57, 66), (50, 61), (56, 65)):
        v = _nearest(kit, f, 0.5 * (xy[lm[outer]] + xy[lm[inner]]))
        assert f.lip[v] > 0.9 and f.brow[v] == 0
    # skin 4 mm outside the outline is not lip: above the cupid's bow, below the lower lip, past the corners
    for point in (xy[lm[51]] + [0, 4], xy[lm[57]] - [0, 4], xy[lm[48]] - [4, 0], xy[lm[54]] + [4, 0]):
        assert f.lip[_nearest(kit, f, point)] < 0.05
    # brows: just below the upper-edge landmarks over the eyes, not on the lids or the forehead above
    for k in (19, 20, 23, 24):
        assert f.brow[_nearest(kit, f, xy[lm[k]] - [0, 3])] > 0.8
        assert f.brow[_nearest(kit, f, xy[lm[k]] + [0, 6])] < 0.05
    for k in (37, 38, 43, 44, 30, 33):
        assert f.brow[lm[k]] < 0.01
    # the brow tapers: thinner at the tail than at the head
    def thickness(k):
        x0, y0 = xy[lm[k]]
        column = [f.brow[_nearest(kit, f, (x0, y0 - d))] > 0.5 for d in np.arange(0.0, 14.0, 0.5)]
        return 0.5 * sum(column)
    assert thickness(17) < thickness(20) and thickness(26) < thickness(23)
    # the mouth's inside: the socket is dark, the lip seam too, the outer lip is not
    assert (f.mouth_inside[slice(*facekit.PARTS["mouth_socket"])] == 1).all()
    assert f.mouth_inside[lm[62]] > 0.5 and f.mouth_inside[lm[66]] > 0.5
    assert f.mouth_inside[_nearest(kit, f, 0.5 * (xy[lm[51]] + xy[lm[62]]))] < 0.05
    # blobs at their features, left/right by x
    assert f.nose_tip[lm[30]] > 0.95 and f.nose_tip[lm[8]] < 0.01
    cheek_peak = np.argmax(f.cheek * (f.xy[:, 0] > 0))
    assert xy[lm[35], 0] < xy[cheek_peak, 0] < xy[lm[16], 0] and xy[lm[57], 1] < xy[cheek_peak, 1] < xy[lm[46], 1]
    assert f.left[cheek_peak] > 0.99 and f.left[np.argmax(f.cheek * (f.xy[:, 0] < 0))] < 0.01
    assert f.glabella[_nearest(kit, f, 0.5 * (xy[lm[21]] + xy[lm[22]]))] > 0.8
    assert f.forehead[_nearest(kit, f, (0.0, xy[lm[17:27], 1].max() + 25))] > 0.95
    assert f.forehead[lm[30]] == 0 and f.forehead[lm[19]] < 0.01
    assert f.perioral[lm[48]] > 0.5 and f.perioral[lm[19]] < 0.01


def test_scalp_covers_the_top_and_back_of_the_head_not_the_face(kit, f):
    v = kit.neutral
    head = np.arange(*facekit.PARTS["head_neck"])
    assert f.scalp[head[np.argmax(v[head, 1])]] == 1                         # crown
    back = head[(np.abs(f.xy[head, 0]) < 10) & (np.abs(f.xy[head, 1] - 40) < 10)]
    assert len(back) and (f.scalp[back] == 1).all()                            # back of the skull
    nape = head[(np.abs(f.xy[head, 0]) < 10) & (f.xy[head, 1] < -110) & (v[head, 2] < v[kit.landmarks[8], 2] - 60)]
    assert len(nape) and (f.scalp[nape] == 0).all()                            # back of the neck
    face_ids = kit.landmarks[17:68]
    assert (f.scalp[face_ids] == 0).all()
    assert f.scalp[_nearest(kit, f, (0.0, f.xy[kit.landmarks[19], 1] + 20))] == 0    # lower forehead
    ear = facekit.part_vertices("face")[np.abs(f.xy[:9409, 0]) > 84]
    assert len(ear) and f.scalp[ear].max() < 0.05                               # the ears stick out below the hair
    # where hair grows there are no freckles or moles, and the back of the head has none either
    assert f.front[back].max() == 0


def test_eyes_and_tongue_fields(kit, f):
    for side in ("left", "right"):
        ball = facekit.part_vertices(f"eyeball_{side}")
        iris_part = facekit.part_vertices(f"iris_{side}")
        front = ball[np.argmax(kit.neutral[ball, 2])]
        assert f.pupil[front] == 1 and f.iris[front] == 1
        disc = iris_part[f.iris[iris_part] > 0.5]
        pupil = iris_part[f.pupil[iris_part] > 0.5]
        centre = kit.neutral[ball].mean(0)
        # a forward-facing disc ~11 mm across (as SynthFaceDB's iris), the pupil ~4.4 mm, sclera round it
        assert kit.neutral[disc, 2].min() > centre[2] + 8
        assert 2 * ia.IRIS_MM - 1.5 < np.ptp(kit.neutral[disc, 0]) < 2 * ia.IRIS_MM + 1.5
        assert 2 * ia.PUPIL_MM - 1.5 < np.ptp(kit.neutral[pupil, 0]) < 2 * ia.PUPIL_MM + 1.0
        assert ((f.iris[ball] == 0) & (kit.neutral[ball, 2] > centre[2] + 8)).any()
    gums = facekit.part_vertices("gums_tongue")
    tongue = f.tongue[gums] > 0
    assert 200 < tongue.sum() < 0.5 * len(gums)
    lower = kit.neutral[facekit.part_vertices("teeth_lower")]
    t = kit.neutral[gums[tongue]]
    assert abs(t[:, 0].mean()) < 2 and np.ptp(t[:, 0]) < np.ptp(lower[:, 0])       # inside the lower arch


def test_mark_boxes_cover_the_ict_face(kit, f):
    lm, xy = kit.landmarks, f.xy
    (x0, y0), (x1, y1) = ia.FRECKLE_BOX
    for point in (xy[lm[30]], xy[np.argmax(f.cheek)]):
        assert x0 < point[0] < x1 and y0 < point[1] < y1
    assert y1 > xy[lm[17:27], 1].max() and xy[lm[57], 1] < y0 < xy[lm[33], 1]
    (mx0, my0), (mx1, my1) = ia.MOLE_BOX
    assert mx0 <= x0 and mx1 >= x1 and my0 < xy[lm[8], 1] and my1 > y1


def test_sample_params_deterministic_shapes_and_ranges():
    a = ia.sample_params(jax.random.PRNGKey(3))
    b = ia.sample_params(jax.random.PRNGKey(3))
    c = ia.sample_params(jax.random.PRNGKey(4))
    assert a.keys() == b.keys()
    for k in a:
        np.testing.assert_array_equal(a[k], b[k])
    assert any(not np.array_equal(a[k], c[k]) for k in a)
    assert a["freckle_xy"].shape == (ia.N_FRECKLES, 2) and a["freckle_r"].shape == (ia.N_FRECKLES,)
    assert a["mole_xy"].shape == (ia.N_MOLES, 2) and a["mole_r"].shape == (ia.N_MOLES,)
    many = jax.vmap(ia.sample_params)(jax.random.split(jax.random.PRNGKey(0), 512))
    for name in ("skin_tone", "redness", "freckles", "iris"):
        assert many[name].min() >= 0 and many[name].max() <= 1
    assert many["lip_tint"].min() >= 0.5 and many["lip_tint"].max() <= 1.5
    assert many["brow_darkness"].min() >= 0.5 and many["brow_darkness"].max() <= 0.95
    # SynthFaceDB's distributions: skin tone mean 0.5, sd 0.3 * 0.6; freckles mean ~0.3
    assert abs(float(many["skin_tone"].mean()) - 0.5) < 0.03
    assert abs(float(many["skin_tone"].std()) - 0.18) < 0.03
    assert 0.2 < float(many["freckles"].mean()) < 0.4
    (x0, y0), (x1, y1) = ia.FRECKLE_BOX
    fxy = np.asarray(many["freckle_xy"]).reshape(-1, 2)
    assert fxy[:, 0].min() >= x0 and fxy[:, 0].max() <= x1 and fxy[:, 1].min() >= y0 and fxy[:, 1].max() <= y1
    empty = float((many["mole_r"] == 0).mean())
    assert 0.4 < empty < 0.6


def test_albedo_range_shape_and_reads_as_a_face(kit, f, fs, skin_ids):
    keys = jax.random.split(jax.random.PRNGKey(11), 64)
    params = jax.vmap(ia.sample_params)(keys)
    cols = np.asarray(jax.jit(jax.vmap(lambda p: ia.albedo(p, fs)))(params))
    assert cols.shape == (64, len(skin_ids), 3)
    assert np.isfinite(cols).all() and cols.min() >= 0 and cols.max() <= 1
    fk = fs._asdict()
    lips = (fk["lip"] > 0.95) & (fk["mouth_inside"] < 0.05)
    cheeks = fk["cheek"] > 0.7
    brows = fk["brow"] > 0.8
    forehead = fk["forehead"] > 0.9
    socket = np.isin(skin_ids, facekit.part_vertices("mouth_socket"))
    assert lips.sum() > 50 and cheeks.sum() > 30 and brows.sum() > 40 and forehead.sum() > 200
    rg = cols[..., 0] - cols[..., 1]
    assert (rg[:, lips].mean(1) > rg[:, cheeks].mean(1)).all()                   # lips redder than cheeks
    luma = _luma(cols)
    assert (luma[:, brows].mean(1) < 0.7 * luma[:, forehead].mean(1)).all()      # brows darker
    assert (luma[:, socket].mean(1) < 0.3 * luma[:, cheeks].mean(1)).all()       # the mouth inside is dark
    # skin tones spread from light to dark like SynthFaceDB's
    tone = np.asarray(params["skin_tone"])
    order = np.argsort(tone)
    assert luma[order[-1], forehead].mean() < 0.6 * luma[order[0], forehead].mean()


def test_smile_flushes_the_cheeks_not_the_forehead(kit, fs):
    p = ia.sample_params(jax.random.PRNGKey(5))
    neutral = np.asarray(ia.albedo(p, fs))
    smile = np.asarray(ia.albedo(p, fs, _b(kit, mouthSmile_L=1.0, mouthSmile_R=1.0)))
    rg = lambda c: c[:, 0] - c[:, 1]   # noqa: E731
    cheeks, forehead = fs.cheek > 0.7, fs.forehead > 0.9
    assert (rg(smile)[cheeks] - rg(neutral)[cheeks]).min() > 0.02
    np.testing.assert_allclose(smile[forehead], neutral[forehead], atol=1e-4)
    # one side smiles: its cheek flushes, the other barely
    left_only = np.asarray(ia.albedo(p, fs, _b(kit, mouthSmile_L=1.0)))
    gain = rg(left_only) - rg(neutral)
    left, right = cheeks & (fs.left > 0.9), cheeks & (fs.left < 0.1)
    assert gain[left].mean() > 0.02 and gain[right].max() < 0.1 * gain[left].mean()
    # the other drivers act where they should
    for names, where, elsewhere in ((dict(browInnerUp_L=1.0, browInnerUp_R=1.0), fs.forehead > 0.9, cheeks),
                                    (dict(browDown_L=1.0, browDown_R=1.0), fs.glabella > 0.8, fs.perioral > 0.9),
                                    (dict(mouthPress_L=1.0, mouthPress_R=1.0), fs.perioral > 0.8, forehead),
                                    (dict(mouthRollLower=1.0, mouthRollUpper=1.0), fs.perioral > 0.8, forehead),
                                    (dict(cheekPuff_L=1.0, cheekPuff_R=1.0), cheeks, forehead)):
        moved = np.asarray(ia.albedo(p, fs, _b(kit, **names)))
        assert (rg(moved) - rg(neutral))[where].mean() > 0.01, names
        assert np.abs(moved - neutral)[elsewhere].max() < 2e-3, names
    # a zero b is the neutral
    np.testing.assert_allclose(np.asarray(ia.albedo(p, fs, jnp.zeros(53))), neutral, atol=1e-6)


def test_albedo_jits_and_vmaps_over_keys(fs):
    keys = jax.random.split(jax.random.PRNGKey(2), 3)
    b = jnp.zeros(53).at[ia.EXPRESSION_NAMES.index("mouthSmile_L")].set(0.7)
    fn = jax.jit(lambda k, b: ia.albedo(ia.sample_params(k), fs, b))
    batched = np.asarray(jax.vmap(fn, in_axes=(0, None))(keys, b))
    assert batched.shape == (3, len(fs.lip), 3)
    for i in range(3):
        eager = np.asarray(ia.albedo(ia.sample_params(keys[i]), fs, b))
        np.testing.assert_allclose(batched[i], eager, atol=1e-5)
    assert not np.allclose(batched[0], batched[1])
    # determinism: the same key gives the same albedo
    np.testing.assert_array_equal(np.asarray(fn(keys[0], b)), np.asarray(fn(keys[0], b)))


def test_albedo_at_a_subset_of_points_is_the_same_as_at_all(fs):
    p = ia.sample_params(jax.random.PRNGKey(8))
    ids = np.array([0, 17, 5000, 9000, 12000])
    np.testing.assert_allclose(np.asarray(ia.albedo(p, fs.take(ids))), np.asarray(ia.albedo(p, fs))[ids], atol=1e-6)


def test_bad_blendweights_raise(fs):
    p = ia.sample_params(jax.random.PRNGKey(0))
    with pytest.raises(ValueError, match=r"\(53,\) blendweights"):
        ia.albedo(p, fs, jnp.zeros(24))


def test_vertex_albedo_paints_the_parts(kit, f):
    p = ia.sample_params(jax.random.PRNGKey(9))
    col = np.asarray(ia.vertex_albedo(p, f))
    assert col.shape == (facekit.N_VERTICES, 3) and col.min() >= 0 and col.max() <= 1
    skin = facekit.part_vertices("skin")
    np.testing.assert_allclose(col[skin], np.asarray(ia.albedo(p, f.take(skin))), atol=1e-6)
    teeth = facekit.part_vertices("teeth")
    np.testing.assert_allclose(col[teeth], np.broadcast_to(ia.PART_ALBEDO["teeth"], (len(teeth), 3)), atol=1e-6)
    lashes = facekit.part_vertices("eyelashes_left")
    assert _luma(col[lashes]).max() < 0.05
    ball = facekit.part_vertices("eyeball_left")
    iris_ring = ball[(f.iris[ball] == 1) & (f.pupil[ball] == 0)]
    white = ball[f.iris[ball] == 0]
    np.testing.assert_allclose(col[iris_ring], np.broadcast_to(np.asarray(ia.iris_colour(p)), (len(iris_ring), 3)), atol=1e-6)
    np.testing.assert_allclose(col[white], np.broadcast_to(ia.PART_ALBEDO["sclera"], (len(white), 3)), atol=1e-6)
    assert _luma(col[ball[f.pupil[ball] == 1]]).max() < 0.02
    gums = facekit.part_vertices("gums_tongue")
    tongue = gums[f.tongue[gums] == 1]
    np.testing.assert_allclose(col[tongue], np.broadcast_to(ia.PART_ALBEDO["tongue"], (len(tongue), 3)), atol=1e-6)
    with pytest.raises(ValueError, match="all 26719 vertices"):
        ia.vertex_albedo(p, f.take(skin))


def test_part_albedos_are_colours():
    need = {"sclera", "iris", "teeth", "gums", "tongue", "lacrimal_fluid", "eye_occlusion", "eyelashes"}
    assert need <= set(ia.PART_ALBEDO)
    for name, c in ia.PART_ALBEDO.items():
        assert len(c) == 3 and all(0.0 <= x <= 1.0 for x in c), name
    assert _luma(np.array(ia.PART_ALBEDO["teeth"])) > 0.5 and _luma(np.array(ia.PART_ALBEDO["sclera"])) > 0.5
    np.testing.assert_allclose(ia.PART_ALBEDO["iris"], np.asarray(ia.iris_colour({"iris": 0.5})), atol=1e-6)
