"""synth.training_data.performance_weights: SynthFaceDB's performances on any face model with a
``from_synthfaces`` mapping, and the SDFM / landmark builders' performance frames through it."""

import jax
import numpy as np
import pytest

from facejax.data.synthfaces.model import SYNTHFACES
from facejax.data.synthfaces.performance import performance
from facejax.models import sdfm
from facejax.synth.training_data import landmark_data, performance_weights, sdfm_dataset


def _ict():
    from facejax.data.ict import facekit
    if not facekit.COMPACT_PATH.is_file():
        pytest.skip("compact ICT model not present")
    from facejax.data.ict.model import ICT
    return ICT


class Renamed:
    """SynthFaceDB under other expression names and without a from_synthfaces mapping."""

    expressions = tuple(f"e{i}" for i in range(24))
    name = "renamed"

    def __getattr__(self, name):
        return getattr(SYNTHFACES, name)


class BadMap(Renamed):
    """A mapping that returns the wrong width."""

    def from_synthfaces(self, b24):
        return np.asarray(b24)[..., :5]


@pytest.mark.parametrize("kind", ["dialogue", "keyframes"])
def test_synthfaces_performance_unchanged(kind):
    key = jax.random.PRNGKey(3)
    got = performance_weights(SYNTHFACES, key, 17, kind)
    np.testing.assert_array_equal(got, np.asarray(performance(key, 17, kind)))
    assert got.shape == (17, 24)


def test_ict_performance_is_the_mapped_synthfaces_one():
    ict = _ict()
    key = jax.random.PRNGKey(5)
    got = performance_weights(ict, key, 12, "dialogue")
    want = np.asarray(ict.from_synthfaces(performance(key, 12, "dialogue")))
    assert got.shape == (12, len(ict.expressions)) == (12, 53)
    np.testing.assert_array_equal(got, want)


def test_model_without_mapping_raises():
    with pytest.raises(ValueError, match="from_synthfaces"):
        performance_weights(Renamed(), jax.random.PRNGKey(0), 4, "dialogue")
    with pytest.raises(ValueError, match="from_synthfaces"):
        sdfm_dataset(jax.random.PRNGKey(0), SYNTHFACES.mesh(64).uv, 2, n_frames=3, albedo=False,
                     face_model=Renamed())
    with pytest.raises(ValueError, match=r"expected finite \(\.\.\., 24\)"):
        performance_weights(BadMap(), jax.random.PRNGKey(0), 4, "dialogue")


def test_ict_sdfm_and_landmark_data_with_performance_frames():
    """Two ICT identities in the neutral and all 53 shapes plus 3 performance frames each: the frames are
    the model's surfaces under the mapped weights, and the SDFM's blendweights have the model's width plus
    the neutral in front. The landmark set's performance samples carry the mapped weights its targets
    were made with, behind the neutral's affine weight."""
    ict = _ict()
    uv = ict.mesh(500).uv
    key = jax.random.PRNGKey(1)
    ds, idents = sdfm_dataset(key, uv, 2, n_frames=3, kind="dialogue", albedo=False, face_model=ict)
    n_e = len(ict.expressions)
    nb = n_e + 1                     # ICT's shapes with the neutral first (the SDFM's convention)
    assert ds.b.shape == (2 * nb + 2 * 3, nb)
    assert ds.target.shape == (2 * nb + 6, len(uv), 3)
    # the first static of each identity is its neutral (the identity encoder's input), not browDown_L
    ident0 = jax.tree.map(lambda a: np.asarray(a)[0], idents)
    np.testing.assert_allclose(ds.normaliser.mean_neutral + ds.normaliser.sigma_geo * ds.identity_inputs[0],
                               np.asarray(jax.jit(ict.surface)(ident0, uv)), atol=1e-3)
    np.testing.assert_array_equal(ds.subject[-6:], [0, 0, 0, 1, 1, 1])
    assert np.all(np.isfinite(ds.target))
    # the last frame is identity 1's surface under the mapped performance (as sdfm_dataset draws it)
    k_perf = jax.random.split(key)[1]
    p = performance_weights(ict, jax.random.split(k_perf, 2)[1], 3, "dialogue")
    ident = jax.tree.map(lambda a: np.asarray(a)[1], idents)
    want = np.asarray(jax.jit(ict.surface)(ident, uv, p[-1]))
    norm = ds.normaliser
    got = norm.mean_neutral + norm.sigma_geo * ds.target[-1]
    np.testing.assert_allclose(got, want, atol=1e-3)

    # landmark data on the same identities (their rigs are cached): 1 random sample + 3 frames each
    cfg = sdfm.Config(n_blend=nb, albedo=False)
    lm = landmark_data(key, idents, uv, norm, cfg, 1, n_perf_frames=3, max_active=3, max_rotation_deg=0.0,
                       max_translation_mm=0.0, scale_jitter=0.0, face_model=ict)
    assert lm.b.shape == (8, nb) and lm.target.shape == (8, len(uv), 3)
    np.testing.assert_allclose(lm.b.sum(1), 1.0, atol=1e-6)                # affine, neutral included
    k_lm = jax.random.split(jax.random.fold_in(key, 1), 2)[1]        # identity 1's, as landmark_data draws it
    p24 = np.asarray(performance(k_lm, 3, "dialogue"), np.float64)
    p24[:, 0] = 1.0 - p24[:, 1:].sum(1)
    np.testing.assert_allclose(lm.b[-3:, 1:], np.asarray(ict.from_synthfaces(p24)), atol=1e-6)
    # ICT has no neutral entry: SynthFaceDB's neutral weight goes to the prepended neutral, not browDown_L
    np.testing.assert_allclose(lm.b[-3:, 1:], performance_weights(ict, k_lm, 3, "dialogue"), atol=1e-6)
    want = np.asarray(jax.jit(ict.surface)(ident, uv, lm.b[-1, 1:]))
    np.testing.assert_allclose(norm.mean_neutral + norm.sigma_geo * lm.target[-1], want, atol=1e-3)
