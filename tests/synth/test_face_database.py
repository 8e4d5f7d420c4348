"""facejax.synth.face_database: a small ICT database checked against the face model evaluated directly,
against SynthFaceDB's own database for the shared draws (split, performances), and its cache."""

import jax
import numpy as np
import pytest

from facejax.data.face_model import model_weights, neutral_first
from facejax.data.synthfaces import database as sdb
from facejax.synth import face_database as fdb

CFG = sdb.DatabaseConfig(n_identities=5, n_validation=2, resolution=600, n_performance_subjects=2,
                         n_sequences=3, frames=(6, 9))


@pytest.fixture(scope="module")
def ict():
    from facejax.data.ict.model import ICT
    return ICT


@pytest.fixture(scope="module")
def db(ict, tmp_path_factory):
    mp = pytest.MonkeyPatch()
    mp.setenv("FACEJAX_CACHE", str(tmp_path_factory.mktemp("cache")))
    yield fdb.face_model_database(ict, CFG, vertices=600, progress=False)
    mp.undo()


def _one(db, i):
    return jax.tree.map(lambda a: np.asarray(a)[i], db.identities)


def test_statics_are_the_model_neutral_first(ict, db):
    names = neutral_first(ict)
    assert names[0] == "neutral" and names[1:] == ict.expressions
    assert db.verts.shape == (5, 1 + len(ict.expressions), len(db.uv), 3)
    ident = _one(db, 3)
    np.testing.assert_allclose(db.verts[3, 0], np.asarray(ict.surface(ident, db.uv)), atol=1e-4)
    j = names.index("jawOpen")
    np.testing.assert_allclose(db.verts[3, j], np.asarray(ict.surface(ident, db.uv, ict.blendweights("jawOpen"))),
                               atol=1e-4)
    assert np.linalg.norm(db.verts[3, j] - db.verts[3, 0], axis=-1).max() > 5.0   # a jaw that opens
    lm = np.asarray(ict.surface(ident, ict.landmark_uv("ibug68"), ict.blendweights("jawOpen")))
    np.testing.assert_allclose(db.landmarks["ibug68"][3, j], lm, atol=1e-4)
    alb = np.asarray(ict.albedo(ident, db.uv, ict.blendweights("jawOpen")))
    np.testing.assert_allclose(db.albedo[3, j].astype(np.float32), alb, atol=2e-3)   # float16 storage


def test_split_and_performances_are_synthfacedbs_draws(ict, db):
    """The same seed draws the same split and animations as build_database (without building one)."""
    key_id, key_perf, key_split = jax.random.split(jax.random.PRNGKey(CFG.seed), 3)
    order = np.asarray(jax.random.permutation(key_split, CFG.n_identities))
    assert db.validation.tolist() == sorted(order[:2].tolist())
    assert sorted(db.train.tolist() + db.validation.tolist()) == list(range(5))
    perfs = sdb.sample_performances(CFG, key_perf)
    w = db.performances["weights"]
    assert w.shape == (len(perfs["weights"]), 1 + len(ict.expressions))
    assert np.all(w[:, 0] == 0.0)
    np.testing.assert_allclose(w[:, 1:], np.asarray(ict.from_synthfaces(perfs["weights"])), atol=1e-6)
    np.testing.assert_array_equal(db.performances["subject"], perfs["subject"])
    seq = db.sequence(1)
    ident = _one(db, seq["subject"])
    frames = fdb.database_surfaces(ict, ident, db.uv, seq["weights"][:2])
    np.testing.assert_allclose(frames[1], np.asarray(ict.surface(ident, db.uv, seq["weights"][1, 1:])), atol=1e-4)


def test_cache_returns_the_same_database(ict, db):
    again = fdb.face_model_database(ict, CFG, vertices=600, progress=False)
    assert again.path == db.path and (db.path / "database.pkl").exists()
    np.testing.assert_array_equal(again.verts, db.verts)


def test_weights_of_the_wrong_width_are_refused(ict):
    with pytest.raises(ValueError, match="last axis of 54"):
        model_weights(ict, np.zeros((2, 53)))


def test_synthfaces_keeps_its_own_expressions():
    from facejax.data.synthfaces.model import SYNTHFACES
    assert neutral_first(SYNTHFACES) == tuple(SYNTHFACES.expressions)
    w = np.eye(24)[:2]
    np.testing.assert_array_equal(model_weights(SYNTHFACES, w), w)   # its neutral entry is its own
