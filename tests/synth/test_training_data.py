"""synth.training_data's identity loop and a face model's optional ``prepare`` hook."""

import threading

import jax
import numpy as np

from facejax.data.synthfaces.model import SYNTHFACES
from facejax.synth.training_data import sample_identities, surfaces, surfaces_of_all


class Prepared:
    """SynthFaceDB with a ``prepare`` hook that records which identities it was handed, and on what thread."""

    def __init__(self):
        self.seen, self.threads = [], set()

    def __getattr__(self, name):
        return getattr(SYNTHFACES, name)

    def prepare(self, ident):
        self.seen.append(float(np.asarray(ident["skin_tone"])))
        self.threads.add(threading.get_ident())


def test_prepare_runs_once_per_identity_off_the_main_thread_and_changes_nothing():
    fm = Prepared()
    idents = sample_identities(SYNTHFACES, jax.random.PRNGKey(4), 5)
    uv = SYNTHFACES.mesh(64).uv
    bs = np.stack([SYNTHFACES.blendweights(e) for e in ("smile", "jaw_open")])
    got = surfaces_of_all(fm, idents, uv, bs)
    # identity by identity, in order (one compiled function for both: the same model object)
    want = np.stack([surfaces(fm, jax.tree.map(lambda a: a[i], idents), uv, bs) for i in range(5)])
    np.testing.assert_array_equal(got, want)
    assert sorted(fm.seen) == sorted(np.asarray(idents["skin_tone"]).tolist())
    assert threading.get_ident() not in fm.threads


def test_frontal_landmarks_follow_the_pinhole_as_the_camera_moves_back():
    """Moving the frontal camera from 700 to 1400 mm shrinks each landmark's offset from the image centre
    by (700 - z) / (1400 - z), z its depth (a pinhole on the optical axis); a bad distance is an error."""
    import pytest
    from facejax.synth.training_data import frontal_landmarks, landmarks_fn
    ident = jax.tree.map(lambda a: np.asarray(a)[0], sample_identities(SYNTHFACES, jax.random.PRNGKey(4), 1))
    b = np.zeros((2, len(SYNTHFACES.expressions)), np.float32)
    b[1, SYNTHFACES.expressions.index("jaw_open")] = 1.0
    near = frontal_landmarks(ident, b, 512, camera_distance_mm=700.0)
    far = frontal_landmarks(ident, b, 512, camera_distance_mm=1400.0)
    z = np.asarray(landmarks_fn(SYNTHFACES)(ident, b))[..., 2]                    # (2, 68) mm
    centre = 256.0
    np.testing.assert_allclose(far - centre, (near - centre) * ((700.0 - z) / (1400.0 - z))[..., None],
                               rtol=1e-4, atol=1e-3)
    with pytest.raises(ValueError, match="camera_distance_mm"):
        frontal_landmarks(ident, b, 512, camera_distance_mm=-5.0)
