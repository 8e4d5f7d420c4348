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
