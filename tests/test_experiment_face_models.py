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


def test_shapes_overlap_when_two_shapes_move_one_vertex_over_a_millimetre():
    import numpy as np
    basis = np.zeros((3, 4, 3))
    basis[0, 0, 0] = 2.0          # shape 0 moves vertex 0 by 2 mm
    basis[1, 0, 1] = 1.5          # shape 1 moves vertex 0 too, by 1.5 mm
    basis[2, 3, 2] = 5.0          # shape 2 moves vertex 3 only
    w = np.array([[1.0, 1.0, 0.0],     # 0 and 1 share vertex 0
                  [1.0, 0.0, 1.0],     # separate vertices
                  [1.0, 0.5, 0.0],     # shape 1 at half weight moves vertex 0 by 0.75 mm: not over 1 mm
                  [0.0, 1.0, 1.0]])
    np.testing.assert_array_equal(F.shapes_overlap(basis, w), [True, False, False, False])
