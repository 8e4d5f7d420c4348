"""The demo's pieces on the default face model: faces in the named expressions, the written file and
the tiny landmark MLP (the Mitsuba render sheet is left to ``make demo``)."""

import numpy as np
import pytest

from facejax import demo
from facejax.data.face_models import get_face_model
from facejax.data.synthfaces import EXPRESSIONS
from facejax.synth import datasets


@pytest.fixture(scope="module")
def faces(tmp_path_factory):
    path = tmp_path_factory.mktemp("demo") / "faces.npz"
    return demo.build_faces(None, 2, path=path), path


def test_faces_are_the_default_models_named_expressions(faces):
    f, path = faces
    fm = get_face_model()
    assert f.face_model is fm and fm.name == "ict"
    n_v = len(fm.mesh().uv)
    assert f.verts.shape == (2, 24, n_v, 3) and f.landmarks.shape == (2, 24, 68, 3)
    # each entry is the model's own surface at that identity and expression, evaluated here one by one
    uv = np.concatenate([fm.landmark_uv("ibug68"), fm.mesh().uv[::97]])       # one query per entry
    for i, e in ((0, "neutral"), (1, "jaw_open")):
        k = EXPRESSIONS.index(e)
        direct = np.asarray(fm.surface(f.ident(i), uv, fm.blendweights(e)))
        np.testing.assert_allclose(f.landmarks[i, k], direct[:68], atol=1e-3)
        np.testing.assert_allclose(f.verts[i, k, ::97], direct[68:], atol=1e-3)
    # identity i is the dataset builders' subject i
    np.testing.assert_array_equal(np.asarray(f.ident(1)["shape"]), np.asarray(datasets.subject_identity(1)["shape"]))
    saved = np.load(path)
    assert str(saved["face_model"]) == "ict" and list(saved["expressions"]) == list(EXPRESSIONS)
    np.testing.assert_allclose(saved["landmarks"], f.landmarks, atol=1e-4)
    assert saved["faces"].max() < n_v


def test_landmark_mlp_learns_the_offsets_and_reloads_exactly(faces, tmp_path):
    f, _ = faces
    out = demo._train_landmark_mlp(f, tmp_path / "run", steps=300)
    assert out["steps"] == 300 and out["reload_max_abs_diff"] == 0.0
    # 24 inputs, 24 targets and a 128-wide MLP: 300 Adam steps fit the offsets to a small fraction
    assert out["final_mean_error_mm"] < 0.1 * out["mean_landmark_offset_mm"]


def test_unknown_face_model_is_refused_before_any_work(tmp_path):
    with pytest.raises(ValueError, match="unknown face model"):
        demo.run(tmp_path / "x", face_model="procedural")
    assert not (tmp_path / "x").exists()
