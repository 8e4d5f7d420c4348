"""experiments.face_models on small samples and seeds the experiment does not use."""

import jax
import pytest

from experiments import face_models as F
from facejax.data.ict.model import ICT
from facejax.data.synthfaces.model import SYNTHFACES


def test_ict_identities_are_more_diverse_than_synthfaces():
    # 40 neutrals, seed 11: the experiment (200 neutrals, seed 2026) measured 19 against 10; with 40
    # samples at most 39 components exist, and SynthFaceDB's 9-10 leave room for ICT's margin of 3
    key = jax.random.PRNGKey(11)
    sf, ict = F.pcs_for_variance(SYNTHFACES, key, 40), F.pcs_for_variance(ICT, key, 40)
    assert ict >= sf + 3, (sf, ict)


def test_random_combinations_follow_the_recipe():
    import numpy as np
    combos = F.random_combinations(ICT, np.random.default_rng(3), 50)
    active = (combos > 0).sum(1)
    assert active.min() >= 2 and active.max() <= 5
    assert combos[combos > 0].min() >= 0.3 and combos.max() <= 1.0
