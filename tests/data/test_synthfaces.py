"""SynthFaceDB generator: topology independence, speed, nonlinearity, identity specificity, semantics."""

import time

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from facejax.data import synthfaces as sf
from facejax.data.synthfaces import landmarks as lm_mod  # noqa: F401  (module, not the function)
from facejax.data.synthfaces.landmarks import landmark_uv, regions, contour_uv, CONTOURS
from facejax.geometry.mesh import vertex_normals
from experiments import synthfaces_figures as figs

GRID = sf.topology.grid_for("5k")


@pytest.fixture(scope="module")
def idents():
    return sf.sample_identities(jax.random.PRNGKey(7), 6)


def _one(idents, i):
    return jax.tree.map(lambda x: x[i], idents)


def test_grid_resolutions_and_faces_are_valid():
    for name, target in (("5k", 5000), ("50k", 50000), ("95k", 95000)):
        top = sf.topology.grid_for(name)
        assert abs(len(top.uv) - target) / target < 0.01
        assert top.faces.min() == 0 and top.faces.max() == len(top.uv) - 1
    n_u, n_v = sf.topology.RESOLUTIONS["500k"]
    assert abs(n_u * n_v - 500_000) / 500_000 < 0.01
    with pytest.raises(ValueError, match="unknown resolution"):
        sf.topology.grid_for("7k")


def test_same_face_on_grid_and_irregular_topology_agrees_at_shared_uv(idents):
    res = figs.topology_independence()
    assert res["max_mm"] <= 1e-4


def test_irregular_topology_is_a_valid_triangulation():
    top = sf.topology.irregular(3000, seed=2)
    assert len(top.uv) == 3000 and top.faces.max() < 3000
    assert len(np.unique(top.faces)) == 3000                    # every vertex is used
    hist, *_ = np.histogram2d(top.uv[:, 0], top.uv[:, 1], bins=8, range=[[0, 1], [0, 1]])
    assert hist.min() > 0.6 * hist.mean()                       # covers the domain evenly
    # every triangle counter-clockwise in UV, like the grid
    p = top.uv[top.faces].astype(np.float64)
    cross = (p[:, 1, 0] - p[:, 0, 0]) * (p[:, 2, 1] - p[:, 0, 1]) - (p[:, 1, 1] - p[:, 0, 1]) * (p[:, 2, 0] - p[:, 0, 0])
    assert (cross > 0).all()


# covered fast: test_combinations_are_not_additive (nonlinearity), test_same_face_on_grid_... (topology)
@pytest.mark.slow
def test_linear_blendshapes_cannot_reproduce_combinations():
    res = figs.nonlinearity(3, 40)
    # Exact self-reproduction on another topology, so the residual below is the model's, not noise.
    assert res["self_reproduction_max_mm"] < 1e-4
    # The best linear fit leaves millimetre errors where the face moves most (mouth, jaw).
    assert res["avg_max_mm"] > 2.0
    assert res["avg_mean_mm"] > 100 * res["self_reproduction_max_mm"]


# covered fast: test_expression_semantics_with_landmarks (chin drops > 15 mm, lips part > 10 mm, lid closes)
@pytest.mark.slow
def test_expression_magnitudes_are_anatomically_plausible():
    """The scale the nonlinearity residual is read against: a full jaw opening drops the chin by a few
    centimetres and moves the face most; eyelids travel about an eye opening (~10 mm)."""
    res = figs.expression_magnitudes(2)
    assert set(res) == set(sf.EXPRESSIONS[1:])
    assert max(res, key=lambda k: res[k]["face_mean_mm"]) == "jaw_open"
    assert 20.0 < res["jaw_open"]["max_mm"] < 45.0
    assert 7.0 < res["eyes_closed_left"]["max_mm"] < 16.0 and 7.0 < res["eyes_closed_right"]["max_mm"] < 16.0
    assert all(0 < v["face_mean_mm"] < v["max_mm"] for v in res.values())


def test_identity_specificity_every_expression():
    res = figs.identity_specificity(8)
    assert res["mean"] >= 0.2
    assert min(res["per_expression"].values()) >= 0.15   # 8 identities is a small sample: see results.md


def test_neutral_weight_and_zero_weights_are_the_neutral(idents):
    ident = _one(idents, 0)
    neutral = sf.face(ident, GRID.uv)
    assert np.allclose(sf.face(ident, GRID.uv, jnp.zeros(24)), neutral, atol=1e-5)
    assert np.allclose(sf.face(ident, GRID.uv, sf.one_hot("neutral")), neutral, atol=1e-5)


def test_head_is_about_150mm_wide_in_the_canonical_frame(idents):
    for i in range(3):
        p = np.asarray(sf.face(_one(idents, i), GRID.uv))
        width = p[:, 0].max() - p[:, 0].min()
        assert 125 < width < 175
        nose = np.asarray(sf.landmarks(_one(idents, i)))[30]
        assert nose[2] == pytest.approx(p[:, 2].max(), abs=3.0)   # the nose tip is the front-most point


def test_normals_point_outward_even_for_extreme_expressions(idents):
    ident = _one(idents, 1)
    faces = jnp.asarray(GRID.faces)
    for b in (jnp.zeros(24), jnp.ones(24).at[0].set(0.0), sf.one_hot("jaw_open") * 1.3):
        p = sf.face(ident, GRID.uv, b)
        n = np.asarray(vertex_normals(p, faces))
        fx, fy = sf.layout.uv_to_face(GRID.uv)
        # the mouth's inside legitimately faces away from the viewer once the lips part
        front = (np.abs(fx) < 50) & (fy > -70) & (fy < 70) & (np.abs(fy - sf.layout.MOUTH_Y) > 8)
        assert (n[front, 2] > 0).mean() > 0.97


def test_weights_outside_unit_range_degrade_gracefully(idents):
    ident = _one(idents, 2)
    neutral = np.asarray(sf.face(ident, GRID.uv))
    for name in ("jaw_open", "smile", "eyes_closed_left"):
        big = np.asarray(sf.face(ident, GRID.uv, sf.one_hot(name) * 1.3))
        huge = np.asarray(sf.face(ident, GRID.uv, sf.one_hot(name) * 50.0))
        neg = np.asarray(sf.face(ident, GRID.uv, sf.one_hot(name) * -50.0))
        ten = np.asarray(sf.face(ident, GRID.uv, sf.one_hot(name) * 10.0))
        one = np.abs(np.asarray(sf.face(ident, GRID.uv, sf.one_hot(name))) - neutral).max()
        assert np.isfinite(huge).all() and np.isfinite(neg).all()
        assert np.abs(huge - ten).max() < 1e-2                    # saturated: no further motion
        assert np.abs(huge - neutral).max() < 1.6 * one           # bounded near the weight-1 pose
        assert np.abs(neg - neutral).max() < np.abs(big - neutral).max()


def test_expression_semantics_with_landmarks(idents):
    ident = _one(idents, 3)
    lm0 = np.asarray(sf.landmarks(ident))
    smile = np.asarray(sf.landmarks(ident, sf.one_hot("smile")))
    assert smile[48, 1] > lm0[48, 1] + 3 and smile[54, 1] > lm0[54, 1] + 3       # corners rise
    jaw = np.asarray(sf.landmarks(ident, sf.one_hot("jaw_open")))
    assert jaw[66, 1] - jaw[62, 1] < lm0[66, 1] - lm0[62, 1] - 10                  # lips part > 10 mm
    assert jaw[8, 1] < lm0[8, 1] - 15                                            # chin drops
    closed = np.asarray(sf.landmarks(ident, sf.one_hot("eyes_closed_left")))
    gap0 = np.linalg.norm(lm0[44] - lm0[46])
    assert np.linalg.norm(closed[44] - closed[46]) < 0.3 * gap0                  # left lid closes
    assert np.linalg.norm(closed[37] - closed[41]) == pytest.approx(np.linalg.norm(lm0[37] - lm0[41]), abs=0.2)
    brows = np.asarray(sf.landmarks(ident, sf.one_hot("brows_up")))
    assert (brows[17:27, 1] > lm0[17:27, 1] + 2).all()
    left = np.asarray(sf.landmarks(ident, sf.one_hot("mouth_left")))
    assert left[51, 0] > lm0[51, 0] + 3                                          # toward +x (subject's left)


def test_combinations_are_not_additive(idents):
    ident = _one(idents, 4)
    n = sf.face(ident, GRID.uv)
    a, b = sf.one_hot("jaw_open"), sf.one_hot("compress")
    both = sf.face(ident, GRID.uv, a + b) - n
    summed = (sf.face(ident, GRID.uv, a) - n) + (sf.face(ident, GRID.uv, b) - n)
    assert np.linalg.norm(np.asarray(both - summed), axis=-1).max() > 5.0


def test_landmark_layouts_and_regions():
    for name, n, inside in (("ibug68", 68, 51), ("studio89", 89, 78)):
        uv = landmark_uv(name)
        assert uv.shape == (n, 2) and (uv > 0).all() and (uv < 1).all()
        g = regions(name)
        idx = np.concatenate([g[k] for k in ("right_eye", "left_eye", "nose", "mouth")])
        assert len(idx) == inside and len(np.unique(np.r_[idx, g["outside"]])) == n
    fx, _ = sf.layout.uv_to_face(landmark_uv("ibug68"))
    assert (fx[36:42] < 0).all() and (fx[42:48] > 0).all()      # iBUG 36-41 is the subject's right eye
    for c in CONTOURS:
        assert contour_uv(c, 32).shape == (32, 2)


def test_landmarks_on_a_mesh_match_the_surface(idents):
    ident = _one(idents, 0)
    dense = sf.topology.grid_for("95k")
    verts = np.asarray(sf.face(ident, dense.uv))
    lms = np.asarray(sf.landmarks(ident))
    nearest = np.min(np.linalg.norm(verts[None] - lms[:, None], axis=-1), axis=1)
    assert nearest.max() < 1.5      # within a 95k grid cell (about 0.85 mm)


def test_albedo_is_plausible(idents):
    ident = _one(idents, 0)
    a0 = np.asarray(sf.albedo(ident, GRID.uv))
    assert a0.shape == (len(GRID.uv), 3) and (a0 >= 0).all() and (a0 <= 1).all()
    fx, fy = sf.layout.uv_to_face(GRID.uv)
    lips = (np.abs(fx) < 10) & (np.abs(fy + 41) < 2)
    cheek = (np.abs(np.abs(fx) - 40) < 5) & (np.abs(fy + 5) < 5)
    ratio = lambda m, a: (a[m, 0] / a[m, 1]).mean()
    assert ratio(lips, a0) > ratio(cheek, a0) * 1.1                # lips are redder than skin
    a1 = np.asarray(sf.albedo(ident, GRID.uv, sf.one_hot("smile")))
    assert ratio(cheek, a1) > ratio(cheek, a0)                     # smiling flushes the cheeks


def test_skull_lies_under_the_skin_by_the_thickness(idents):
    ident = _one(idents, 0)
    skin = np.asarray(sf.face(ident, GRID.uv))
    bone = np.asarray(sf.skull(ident, GRID.uv))
    t = np.asarray(sf.skin_thickness(ident, GRID.uv))
    assert np.allclose(np.linalg.norm(skin - bone, axis=1), t, atol=1e-3)
    fx, fy = sf.layout.uv_to_face(GRID.uv)
    forehead = (np.abs(fx) < 25) & (np.abs(fy - 65) < 8)
    cheeks = (np.abs(np.abs(fx) - 45) < 8) & (np.abs(fy + 15) < 8)
    bridge = (np.abs(fx) < 3) & (np.abs(fy - 22) < 4)
    assert t[bridge].mean() < t[forehead].mean() < t[cheeks].mean()
    assert 2.0 <= t[bridge].mean() < 5.0 and t[cheeks].mean() > 15.0
    # the mandible moves with the jaw, the cranium does not
    moved = np.asarray(sf.skull(ident, GRID.uv, sf.one_hot("jaw_open")))
    cranium = (fy > 20) | (np.abs(fx) > 130)
    chin = (fy < -60) & (fy > -85) & (np.abs(fx) < 20)
    motion = np.linalg.norm(moved - bone, axis=1)
    assert motion[cranium].max() < 1e-4
    # rigid: distances between mandible points are preserved
    mand = np.where(motion > 1e-3)[0][::50]
    dist = lambda q: np.linalg.norm(q[mand][:, None] - q[mand][None], axis=-1)
    assert np.abs(dist(moved) - dist(bone)).max() < 1e-3
    assert motion[chin].min() > 5


def test_identities_are_deterministic_and_distinct():
    a = sf.sample_identity(jax.random.PRNGKey(3))
    b = sf.sample_identity(jax.random.PRNGKey(3))
    c = sf.sample_identity(jax.random.PRNGKey(4))
    assert all(np.array_equal(a[k], b[k]) for k in a)
    pa, pc = sf.face(a, GRID.uv), sf.face(c, GRID.uv)
    assert np.abs(np.asarray(pa - pc)).max() > 5.0


def test_bad_inputs_raise():
    ident = sf.sample_identity(jax.random.PRNGKey(0))
    with pytest.raises(ValueError, match="last axis of 24"):
        sf.face(ident, GRID.uv, jnp.zeros(23))
    with pytest.raises(ValueError, match=r"\(V, 2\)"):
        sf.face(ident, GRID.uv[:, :1])
    with pytest.raises(ValueError, match="unknown expression"):
        sf.one_hot("wink")
