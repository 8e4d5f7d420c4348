"""The bone surface under the ICT skin: tissue depths, the offset, and the mandible riding on the jaw."""

from __future__ import annotations

import jax
import numpy as np
import pytest

from facejax.data.ict import facekit
from facejax.data.ict import landmarks as ict_landmarks
from facejax.data.ict import skull
from facejax.data.ict.model import ICT
from facejax.geometry import rigid
from facejax.synth.regions import skull_mesh

N_SKIN = facekit.PARTS["skin"][1]


@pytest.fixture(scope="module")
def ident():
    return ICT.sample_identity(jax.random.PRNGKey(11))


@pytest.fixture(scope="module")
def at_vertices(ident):
    uv = ICT.mesh().uv
    jaw = ICT.blendweights("jawOpen")
    return {"skin": np.asarray(ICT.surface(ident, uv), np.float64), "bone": np.asarray(ICT.skull(ident, uv), np.float64),
            "bone_open": np.asarray(ICT.skull(ident, uv, jaw), np.float64),
            "head": np.asarray(ICT.head(ident), np.float64), "head_open": np.asarray(ICT.head(ident, jaw), np.float64)}


def test_depths_are_weighted_means_of_the_nearby_anchors():
    kit = ICT.data.kit
    lm = ict_landmarks.xyz_of(kit, *ict_landmarks.layout(kit, "ibug68"))
    t = skull.tissue_depth(kit.neutral[:N_SKIN], lm)
    pos = np.stack([lm[list(ids)].mean(0) for ids, _ in skull.ANCHORS])
    depth = np.array([d for _, d in skull.ANCHORS])
    x = kit.neutral[:N_SKIN]
    # a normalised weighted mean lies within the range of what it averages: the anchors whose weight is
    # not negligible (within 3 sigma) and the baseline (scalp or neck core)
    near = np.linalg.norm(x[:, None] - pos[None], axis=-1) < 3 * skull.SIGMA_MM
    lo = np.minimum(np.where(near, depth, np.inf).min(1), skull.SCALP_MM)
    hi = np.maximum(np.where(near, depth, -np.inf).max(1), skull.NECK_MM)
    assert (t >= np.maximum(lo, skull.MIN_MM) - 1e-6).all() and (t <= hi + 1e-6).all()   # rounding only
    # the tabulated contrasts survive the blending: thin over the nasal bones, deep at the cheeks
    nasal, cheek = t[lm_vertex(x, lm[28])], t[lm_vertex(x, (lm[3] + lm[48]) / 2)]
    assert nasal < 6.0 and cheek > 13.0, (nasal, cheek)
    with pytest.raises(ValueError, match="landmarks"):
        skull.tissue_depth(x, lm[:60])


def lm_vertex(x, p):
    return int(np.argmin(np.linalg.norm(x - p, axis=1)))


def test_neutral_bone_is_the_skin_moved_inward_by_the_depth(at_vertices):
    skin, bone = at_vertices["skin"], at_vertices["bone"]
    gap = np.linalg.norm(skin - bone, axis=1)
    np.testing.assert_allclose(gap, ICT.tissue_depth, atol=2e-3)        # unit normals; float32 evaluation
    # inward: the offset points against the skin's outward normals (the ICT faces wind outward)
    n = skull.vertex_normals(skin, ICT.mesh().faces)
    assert (np.einsum("vc,vc->v", skin - bone, n) > 0.99 * gap).all()
    sockets = np.arange(N_SKIN) >= facekit.PARTS["mouth_socket"][0]
    assert np.all(ICT.tissue_depth[sockets] == skull.MIN_MM)


def test_mandible_turns_with_the_jaw_and_the_cranium_stays(at_vertices):
    bone, bone_open = at_vertices["bone"], at_vertices["bone_open"]
    mand = ICT.region("mandible", ICT.mesh().uv)
    assert mand.sum() > 200 and (~mand).sum() > 5000
    np.testing.assert_array_equal(bone_open[~mand], bone[~mand])
    # the jaw's rigid motion, measured independently on the lower teeth (rigid on the jaw in ICT.head)
    teeth = facekit.part_vertices("teeth_lower")
    r, t = (np.asarray(a, np.float64) for a in rigid.kabsch(at_vertices["head"][teeth], at_vertices["head_open"][teeth]))
    fit_rms = np.sqrt(np.mean(np.sum((at_vertices["head"][teeth] @ r.T + t - at_vertices["head_open"][teeth]) ** 2, 1)))
    moved = np.linalg.norm(bone_open[mand] - bone[mand], axis=1)
    assert moved.mean() > 5.0                                      # the jaw really opened
    err = np.linalg.norm(bone[mand] @ r.T + t - bone_open[mand], axis=1)
    # the teeth also carry the jaw shape's small residual offsets, so the fit is as good as its rms allows
    assert err.max() < 3 * fit_rms + 0.05, (err.max(), fit_rms)


def test_skull_mesh_and_bad_input(ident):
    mesh = ICT.mesh(3000)
    verts, faces = skull_mesh(ident, mesh, ICT)
    assert verts.shape == (len(mesh.uv), 3) and 0 < len(faces) < len(mesh.faces)
    assert ICT.has_skull
    with pytest.raises(ValueError, match="blendweights"):
        ICT.skull(ident, mesh.uv, np.zeros(5))
