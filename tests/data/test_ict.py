"""The ICT-FaceKit loader, its compact copy and the ICT face model's mechanisms."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from facejax.data.face_model import check_face_model
from facejax.data.ict import anatomy as anat
from facejax.data.ict import facekit
from facejax.data.ict.model import GAIN_SIGMA, ICT, SYNTHFACES_MAP, ICTFaceModel, Mechanisms
from facejax.data.synthfaces.model import SYNTHFACES

SHARED = Path(__file__).resolve().parents[2] / ".." / "shared" / "ict-facekit" / "FaceXModel"
needs_shared = pytest.mark.skipif(not SHARED.is_dir(), reason="the ICT-FaceKit folder ../shared/ict-facekit is absent")
PLAIN = Mechanisms.none()
# float32 positions of ~200 mm carry ~1e-5 mm of rounding per operation; a few hundred operations per vertex
F32_MM = 1e-3


@pytest.fixture(scope="module")
def kit():
    return ICT.data.kit


def _generic():
    return {"shape": jnp.zeros(100), "gain": jnp.zeros(53)}


def _ident(seed):
    return ICT.sample_identity(jax.random.PRNGKey(seed))


# ------------------------------------------------------------------------------------------ loader

@needs_shared
def test_folder_and_compact_agree(kit):
    up = facekit.load_folder(SHARED)
    assert up.neutral.shape == (facekit.N_VERTICES, 3) and len(up.identity) == 100 and len(up.expression) == 53
    assert up.faces.shape == (52220, 3) and up.corner_uv.shape == (52220, 3, 2)   # 25,836 quads + 548 triangles
    meta = json.loads((SHARED / "vertex_indices.json").read_text())
    assert up.expression_names == tuple(meta["expressions"])
    assert np.array_equal(up.landmarks, meta["idx_to_landmark_verts"])
    # centimetres to millimetres: the first vertex of the neutral file is "v 0 -2.48251 11.8387"
    np.testing.assert_allclose(up.neutral[0], [0.0, -24.8251, 118.387], rtol=1e-12)
    # the shipped model: offsets rounded to QUANTUM_MM, so at most half of it (plus float32 rounding)
    bound = facekit.QUANTUM_MM / 2 + 1e-4
    for a, b in ((up.identity, kit.identity), (up.expression, kit.expression), (up.extra, kit.extra)):
        assert np.abs(a - b).max() <= bound
    assert np.array_equal(up.faces, kit.faces) and np.array_equal(up.corner_uv, kit.corner_uv)


def test_compact_round_trip(tmp_path, kit):
    path = facekit.save_compact(kit, tmp_path / "m.npz")
    back = facekit.load_compact(path)
    assert np.abs(back.expression - kit.expression).max() <= facekit.QUANTUM_MM / 2 + 1e-5
    assert back.expression_names == kit.expression_names and np.array_equal(back.faces, kit.faces)
    assert facekit.COMPACT_PATH.stat().st_size < 30e6


def test_loader_errors(tmp_path):
    with pytest.raises(ValueError, match="not an ICT FaceXModel folder"):
        facekit.load_folder(tmp_path)
    with pytest.raises(ValueError, match="no compact ICT model"):
        facekit.load_compact(tmp_path / "missing.npz")
    (tmp_path / "bad.npz").write_bytes(b"not a zip")
    with pytest.raises(ValueError, match="not a compact ICT model"):
        facekit.load(tmp_path / "bad.npz")
    with pytest.raises(ValueError, match="expected an ICT FaceXModel folder"):
        facekit.load(tmp_path / "nothing.obj")


@needs_shared
@pytest.mark.parametrize("damage, message", [("short", "expected 26719 vertices"), ("nan", "NaN")])
def test_loader_rejects_bad_shape_files(tmp_path, damage, message):
    for name in ("generic_neutral_mesh.obj", "vertex_indices.json"):
        shutil.copy(SHARED / name, tmp_path / name)
    lines = (SHARED / "identity000.obj").read_text().splitlines()
    if damage == "short":
        lines = lines[:-1]
    else:
        lines[5] = "v nan 0 0"
    (tmp_path / "identity000.obj").write_text("\n".join(lines) + "\n")
    with pytest.raises(ValueError, match=message):
        facekit.load_folder(tmp_path)


# ----------------------------------------------------------------------------------- the interface

def test_interface_and_blendweights():
    check_face_model(ICT)
    assert len(ICT.expressions) == 53 and ICT.blendweights("jawOpen")[ICT.expressions.index("jawOpen")] == 1.0
    smile = ICT.blendweights("smile")
    assert smile[ICT.expressions.index("mouthSmile_L")] == 1.0 and smile[ICT.expressions.index("mouthSmile_R")] == 1.0
    assert set(SYNTHFACES_MAP) == set(SYNTHFACES.expressions)
    b24 = np.eye(24, dtype=np.float32)
    np.testing.assert_array_equal(np.asarray(ICT.from_synthfaces(b24))[SYNTHFACES.expressions.index("kiss")],
                                  ICT.blendweights("mouthPucker"))
    with pytest.raises(ValueError, match="unknown expression"):
        ICT.blendweights("grin")
    with pytest.raises(ValueError, match="blendweights"):
        ICT.head(_generic(), jnp.zeros(24))
    with pytest.raises(ValueError, match="identity weights"):
        ICT.head({"shape": jnp.zeros(10), "gain": jnp.zeros(53)})
    with pytest.raises(ValueError, match="unknown region"):
        ICT.region("ears", ICT.mesh().uv)
    with pytest.raises(ValueError, match="unknown landmark layout"):
        ICT.landmark_uv("dlib5")
    with pytest.raises(ValueError, match="vertices must be"):
        ICT.mesh(3)


def test_uv_queries_return_the_model_vertices(kit):
    ident, b = _ident(1), ICT.blendweights("smile")
    head = np.asarray(ICT.head(ident, b))
    mesh = ICT.mesh()
    np.testing.assert_allclose(np.asarray(ICT.surface(ident, mesh.uv, b)), head[: len(mesh.uv)], atol=F32_MM)
    np.testing.assert_allclose(np.asarray(ICT.surface(ident, ICT.landmark_uv(), b)), head[kit.landmarks], atol=F32_MM)
    from facejax.data.ict import landmarks
    fid, bary = landmarks.studio89(kit)
    np.testing.assert_allclose(np.asarray(ICT.surface(ident, ICT.landmark_uv("studio89"), b)),
                               np.einsum("kc,kcd->kd", bary, head[kit.faces[fid]]), atol=F32_MM)
    assert ICT.region("face", mesh.uv).sum() == facekit.PARTS["face"][1]


def test_resampled_meshes_lie_on_the_surface(kit):
    from facejax.geometry import mesh as gmesh
    m = ICT.mesh(5000)
    assert abs(len(m.uv) - 5000) < 400
    pts = np.asarray(ICT.surface(_generic(), m.uv))
    skin = gmesh.surface_index(gmesh.Mesh(kit.neutral, ICT.mesh().faces))
    assert gmesh.locate(pts, skin).distance.max() < F32_MM


# ------------------------------------------------------------------------------------ mechanisms

def test_plain_model_is_the_linear_upstream_model(kit):
    fm = ICTFaceModel(mechanisms=PLAIN)
    ident = _ident(2)
    neutral = kit.neutral + np.tensordot(np.asarray(ident["shape"]), kit.identity, 1)
    b = np.random.default_rng(0).uniform(0, 1, 53).astype(np.float32)
    np.testing.assert_allclose(np.asarray(fm.head(ident, b)), neutral + np.tensordot(b, kit.expression, 1), atol=F32_MM)


def test_transfer_reproduces_the_generic_shapes_and_adapts_to_identities(kit):
    fm = ICTFaceModel(mechanisms=Mechanisms(jaw=False, eyes=False, lips=False, correctives=False, gains=False))
    skin = slice(0, facekit.PARTS["skin"][1])
    e = ICT.expressions.index("mouthSmile_L")
    b = fm.blendweights("mouthSmile_L")
    # onto the generic neutral itself, deformation transfer gives back the upstream shape
    np.testing.assert_allclose(np.asarray(fm.head(_generic(), b))[skin], (kit.neutral + kit.expression[e])[skin],
                               atol=0.01)
    # onto other identities the same shape moves differently; without transfer it would be the same offset
    d = [np.asarray(fm.head(_ident(s), b) - fm.head(_ident(s)))[skin] for s in (3, 4)]
    assert np.linalg.norm(d[0] - kit.expression[e][skin], axis=1).max() > 0.3
    assert np.linalg.norm(d[0] - d[1]) / np.linalg.norm(d[0]) > 0.05


def test_jaw_moves_the_lower_teeth_rigidly_and_not_the_upper(kit):
    an = ICT.data.anatomy
    ident = _ident(5)
    lower, upper = facekit.part_vertices("teeth_lower"), facekit.part_vertices("teeth_upper")
    rest = np.asarray(ICT.head(ident))
    for b in (0.5 * ICT.blendweights("jawOpen"), ICT.blendweights("jawOpen") + 0.7 * ICT.blendweights("jawLeft")
              + ICT.blendweights("mouthSmile_R")):
        x = np.asarray(ICT.head(ident, b))
        r, t = anat.rigid_fit(rest[lower], x[lower])
        assert np.abs(rest[lower] @ r.T + t - x[lower]).max() < F32_MM
        assert np.abs(x[upper] - rest[upper]).max() < F32_MM
    # half a jawOpen turns the jaw half as far: the exponential of half the twist
    full = np.linalg.norm(an.jaw_twists[0, :3])
    x = np.asarray(ICT.head(ident, 0.5 * ICT.blendweights("jawOpen")))
    r, _ = anat.rigid_fit(rest[lower], x[lower])
    assert np.arccos((np.trace(r) - 1) / 2) == pytest.approx(0.5 * full * np.exp(GAIN_SIGMA * float(
        ident["gain"][ICT.expressions.index("jawOpen")])), rel=1e-3)


def test_eyes_turn_about_their_centres():
    ident = _generic()
    an = ICT.data.anatomy
    rest = np.asarray(ICT.head(ident))
    x = np.asarray(ICT.head(ident, ICT.blendweights("eyeLookUp_L")))
    left, right = an.eyeball[0], an.eyeball[1]
    c = an.eye_centre[0]
    np.testing.assert_allclose(np.linalg.norm(x[left] - c, axis=1), np.linalg.norm(rest[left] - c, axis=1), atol=F32_MM)
    r, t = anat.rigid_fit(rest[left], x[left])
    assert np.degrees(np.arccos((np.trace(r) - 1) / 2)) == pytest.approx(anat.GAZE_DEG["Up"], abs=0.01)
    np.testing.assert_allclose(r @ c + t, c, atol=F32_MM)                    # the centre stays put
    iris = facekit.part_vertices("iris_left")
    assert x[iris].mean(0)[1] > rest[iris].mean(0)[1] + 1.0                 # it looks up, not down
    assert np.abs(x[right] - rest[right]).max() < F32_MM


def test_lips_do_not_pass_through_each_other():
    an = ICT.data.anatomy
    up, lo = an.lip_pairs[:, 0], an.lip_pairs[:, 1]
    ident = _ident(6)
    rest = np.asarray(ICT.head(ident))
    allowed = np.minimum(rest[up, 1] - rest[lo, 1], 0.0)
    b = ICT.blendweights("mouthClose") + ICT.blendweights("mouthShrugLower")
    without = np.asarray(ICTFaceModel(mechanisms=Mechanisms(lips=False)).head(ident, b))
    assert (allowed - (without[up, 1] - without[lo, 1])).max() > 5.0          # the linear sum crosses by mm
    x = np.asarray(ICT.head(ident, b))
    assert (allowed - (x[up, 1] - x[lo, 1])).max() < 0.05
    np.testing.assert_allclose(np.asarray(ICT.head(ident, jnp.zeros(53))), rest)


def test_correctives_saturate_sums_but_keep_single_shapes():
    fm_off = ICTFaceModel(mechanisms=Mechanisms(correctives=False))
    ident = _ident(7)
    one = ICT.blendweights("mouthSmile_L")
    np.testing.assert_allclose(np.asarray(ICT.head(ident, one)), np.asarray(fm_off.head(ident, one)), atol=F32_MM)
    both = one + ICT.blendweights("mouthLeft") + ICT.blendweights("mouthStretch_L")
    rest = np.asarray(ICT.head(ident))
    on, off = np.asarray(ICT.head(ident, both)) - rest, np.asarray(fm_off.head(ident, both)) - rest
    assert np.linalg.norm(on, axis=1).max() < np.linalg.norm(off, axis=1).max()


def test_albedo_at_uv_points():
    ident = _ident(8)
    mesh = ICT.mesh()
    col = np.asarray(ICT.albedo(ident, mesh.uv))
    assert col.shape == (len(mesh.uv), 3) and col.min() >= 0.0 and col.max() <= 1.0
    lips = np.asarray(ICT.fields.lip)[: len(mesh.uv)] > 0.9
    cheeks = np.asarray(ICT.fields.cheek)[: len(mesh.uv)] > 0.9
    redness = col[:, 0] / col.sum(1)          # red chromaticity: lips are redder, and darker, than cheeks
    assert redness[lips].mean() > redness[cheeks].mean()


def test_composition_is_the_symmetric_product_of_local_rotations():
    only = ICTFaceModel(mechanisms=Mechanisms(jaw=False, eyes=False, lips=False, correctives=False, gains=False))
    plain = ICTFaceModel(mechanisms=Mechanisms(jaw=False, eyes=False, lips=False, correctives=False, gains=False,
                                               compose=False))
    ident = _ident(9)
    k, l = ICT.expressions.index("mouthPucker"), ICT.expressions.index("mouthRollLower")
    b = np.zeros(53, np.float32)
    b[k], b[l] = 0.8, 0.6
    got = np.asarray(only.head(ident, b)) - np.asarray(plain.head(ident, b))
    turn = ICT.data.anatomy.turn
    offsets = np.asarray(only.rig(ident).offsets)
    n = turn.shape[1]
    want = 0.5 * b[k] * b[l] * (np.einsum("sij,sj->si", turn[k], offsets[l, :n]) + np.einsum("sij,sj->si", turn[l], offsets[k, :n]))
    np.testing.assert_allclose(got[:n], want, atol=F32_MM)
    assert np.abs(want).max() > 1.0                     # the pucker turns with the rolled lip by millimetres
    assert np.abs(got[n:]).max() == 0.0
    one = np.zeros(53, np.float32)
    one[k] = 1.0
    np.testing.assert_allclose(np.asarray(only.head(ident, one)), np.asarray(plain.head(ident, one)), atol=F32_MM)


# ------------------------------------------------------------------------------------ stable weights

def test_stable_weights_sit_on_skin_the_expressions_barely_move():
    uv = ICT.mesh().uv                                     # the skin vertices themselves
    n = len(uv)
    ident = _ident(12)            # not the generic head the weights are measured on; every mechanism on
    head = jax.jit(lambda b: ICT.head(ident, b)[:n])
    rest = np.asarray(head(jnp.zeros(53)))
    # each vertex's motion: the mean over SynthFaceDB's 23 expressions (ICT shapes through its map)
    motion = np.mean([np.linalg.norm(np.asarray(head(ICT.blendweights(e))) - rest, axis=1)
                      for e in SYNTHFACES.expressions[1:]], 0)
    outer = ICT.region("skin", uv)                         # the skin outside the sockets
    excluded = ICT.region("eyes", uv) | ICT.region("mouth", uv) | ICT.region("mandible", uv)
    rng = np.random.default_rng(0)
    for kw in ({}, dict(forehead=0.0, nose_bridge=0.0, cheekbones=0.0)):
        w = np.asarray(ICT.stable_weights(uv, **kw), np.float64)
        assert w.shape == (n,) and w.min() >= 0.0 and w.max() > 0.5
        assert np.all(w[excluded | ~outer] == 0.0)
        weighted = (w * motion).sum() / w.sum()
        # the same weights dealt at random over the outer skin: the weighted motion beats all 200 deals
        # (p < 0.005 by chance), by the spread of the deals
        wo = w[outer]
        deals = np.array([(rng.permutation(wo) * motion[outer]).sum() / wo.sum() for _ in range(200)])
        assert weighted < deals.min() - 3 * deals.std(), (kw, weighted, deals.min(), deals.std())
    # the keywords weigh four fixed terms linearly
    parts = {k: np.asarray(ICT.stable_weights(uv, **{j: float(j == k) for j in
                                                     ("temples", "forehead", "nose_bridge", "cheekbones")}))
             for k in ("temples", "forehead", "nose_bridge", "cheekbones")}
    assert all(p.max() > 0.5 for p in parts.values())
    np.testing.assert_allclose(np.asarray(ICT.stable_weights(uv, temples=2.0, forehead=0.5, nose_bridge=0.0,
                                                             cheekbones=1.0)),
                               2.0 * parts["temples"] + 0.5 * parts["forehead"] + parts["cheekbones"], atol=1e-6)
    for bad in (-1.0, float("nan"), True, "1"):
        with pytest.raises(ValueError, match="forehead must be a finite number"):
            ICT.stable_weights(uv, forehead=bad)
    with pytest.raises(ValueError, match="uv must have shape"):
        ICT.stable_weights(uv[:, 0])
