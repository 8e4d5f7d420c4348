"""ICT rigs built in worker processes (facejax.data.ict.rig_workers) are the rigs built in process."""

from concurrent.futures.process import BrokenProcessPool

import jax
import numpy as np
import pytest

from facejax.data.ict import model as ict_model
from facejax.data.ict import rig as _rig
from facejax.data.ict import rig_workers
from facejax.synth.training_data import sample_identities, surfaces_of_all


def _weights(n, seed):
    return list(np.random.default_rng(seed).standard_normal((n, 100)).astype(np.float32))


def test_workers_build_the_in_process_rigs_in_order():
    w = _weights(3, 41)
    kit, an, st = ict_model.ICT.data.kit, ict_model.ICT.data.anatomy, ict_model.ICT.data.static
    got = list(rig_workers.build_all(None, True, True, w))
    assert len(got) == 3 and all(g is not None for g in got)
    for wi, g in zip(w, got):
        want = _rig.build(kit, an, st, wi)
        for a, b in zip(g, want):
            # the same code on the same data; a worker's BLAS runs on one thread, which may round the
            # float32 identity sum differently: a few float32 ulps of the largest value
            np.testing.assert_allclose(a, b, rtol=0, atol=16 * np.finfo(np.float32).eps * np.abs(b).max())


@pytest.mark.slow       # two models' rigs and surfaces (about 20 s); the rigs themselves are compared above
def test_prepare_many_through_processes_gives_the_same_surfaces(monkeypatch):
    monkeypatch.setattr(ict_model, "PROCESS_MIN_IDENTITIES", 2)
    monkeypatch.setattr(rig_workers, "worker_count", lambda: 2)
    idents = sample_identities(ict_model.ICT, jax.random.PRNGKey(43), 3)
    uv = ict_model.ICT.mesh(300).uv
    bs = np.stack([ict_model.ICT.blendweights(e) for e in ("smile", "jawOpen")])
    fresh = ict_model.ICTFaceModel()                       # an empty cache: every rig comes from a worker
    got = surfaces_of_all(fresh, idents, uv, bs)
    assert not fresh._ready                                # every worker rig went into the cache
    want = surfaces_of_all(ict_model.ICTFaceModel(rig_processes=False), idents, uv, bs)
    # rigs equal to a few ulps (above), carried through the surface's float32 arithmetic
    np.testing.assert_allclose(got, want, rtol=0, atol=64 * np.finfo(np.float32).eps * np.abs(want).max())


def test_a_broken_pool_warns_and_the_model_builds_its_rigs_itself(monkeypatch):
    monkeypatch.setattr(ict_model, "PROCESS_MIN_IDENTITIES", 2)
    monkeypatch.setattr(rig_workers, "worker_count", lambda: 2)

    def broken(*_):
        raise BrokenProcessPool("a worker died")
    monkeypatch.setattr(rig_workers, "_pool", broken)
    idents = [jax.tree.map(lambda a: np.asarray(a)[i], sample_identities(ict_model.ICT, jax.random.PRNGKey(44), 2))
              for i in range(2)]
    fresh = ict_model.ICTFaceModel()
    with pytest.warns(RuntimeWarning, match="rig worker processes failed"):
        assert len(list(fresh.prepare_many(idents))) == 2
    assert fresh._host_rig.cache_info().currsize == 2
