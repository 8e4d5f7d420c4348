"""The multi-stage registration on a SynthFaceDB scan with exact ground truth."""

import jax
import jax.numpy as jnp
import dataclasses

import numpy as np
import pytest

from facejax.data import synthfaces as sf
from facejax.data.synthfaces import scan as scan_mod
from facejax.data.synthfaces.landmarks import landmark_uv
from facejax.geometry import registration as reg

TOP = sf.topology.grid_for(1500)
IDS = sf.sample_identities(jax.random.PRNGKey(0), 5)
IDENT = jax.tree.map(lambda x: x[0], IDS)
FX, FY = sf.layout.uv_to_face(TOP.uv)
VALID = (np.abs(FX) < 75) & (FY > -95) & (FY < 85)
LM_IDX = np.argmin(((TOP.uv[None] - landmark_uv("ibug68")[:, None]) ** 2).sum(-1), axis=1)


@pytest.fixture(scope="module")
def setup():
    others = np.asarray(sf.faces_for(jax.tree.map(lambda x: x[1:], IDS), TOP.uv, jnp.eye(24)))
    basis = (others[:, 1:] - others[:, :1]).mean(0)            # a generic basis: other people's deltas
    neutral = np.asarray(sf.face(IDENT, TOP.uv), np.float64)
    b = 0.8 * sf.one_hot("smile") + 0.5 * sf.one_hot("jaw_open")
    sc = scan_mod.scan(jax.random.PRNGKey(3), IDENT, b, n_vertices=6000)
    to_scan = lambda p: np.asarray(p) @ np.asarray(sc.R, np.float64).T + np.asarray(sc.t, np.float64)
    landmarks = to_scan(sf.face(IDENT, TOP.uv[LM_IDX], b))
    gt = to_scan(sf.face(IDENT, TOP.uv, b))
    return neutral, basis, sc, landmarks, gt


def test_stages_reduce_the_correspondence_error(setup):
    neutral, basis, sc, landmarks, gt = setup
    r = reg.register(neutral, TOP.faces, sc.verts, sc.faces, landmarks, LM_IDX, basis,
                     template_valid=VALID, scan_valid=sc.confidence > 0.3)
    assert [s["name"][0] for s in r.stages] == ["1", "2", "3", "4"]
    err = [np.linalg.norm(X - gt, axis=1)[VALID].mean() for X in r.stage_verts]
    start = np.linalg.norm(neutral - gt, axis=1)[VALID].mean()          # the scan is rigidly moved away
    assert err[0] < 0.2 * start
    assert err[-1] < err[0] and err[-1] < 0.6, err
    # the scan's mouth/eye/random holes, grazing low-confidence areas and its border remove about a
    # third of the face's correspondences
    assert r.stages[-1]["mean_mm"] < 0.1 and r.stages[-1]["valid_correspondences"] > 0.5 * VALID.sum()
    assert np.abs(r.verts[LM_IDX] - landmarks).max() < 1.0              # landmarks stay met


def test_the_linear_model_stage_helps_and_subject_batch_runs(setup):
    neutral, basis, sc, landmarks, gt = setup
    scans = [(sc.verts, sc.faces, sc.confidence > 0.3)]
    rigid_only = reg.register_subject(neutral, TOP.faces, scans, [landmarks], LM_IDX, None,
                                      template_valid=VALID, progress=False)[0]
    with_basis = reg.register_subject(neutral, TOP.faces, scans, [landmarks], LM_IDX, basis,
                                      template_valid=VALID, progress=False)[0]
    err = lambda r: np.linalg.norm(r.verts - gt, axis=1)[VALID].mean()
    start = np.linalg.norm(neutral - gt, axis=1)[VALID].mean()
    assert err(with_basis) < err(rigid_only) < 0.1 * start


def test_neutral_registration_with_contours():
    sc = scan_mod.scan(jax.random.PRNGKey(4), IDENT, jnp.zeros(24), n_vertices=6000)
    to_scan = lambda p: np.asarray(p) @ np.asarray(sc.R, np.float64).T + np.asarray(sc.t, np.float64)
    mean_face = np.asarray(sf.face(sf.mean_identity(), TOP.uv), np.float64)   # a generic template
    landmarks = to_scan(sf.face(IDENT, TOP.uv[LM_IDX]))
    path = LM_IDX[48:55]                                                    # upper outer lip
    contour = to_scan(sf.face(IDENT, TOP.uv[path]))
    r = reg.register_neutral(mean_face, TOP.faces, sc.verts, sc.faces, landmarks, LM_IDX,
                             contours=[(path, contour)], template_valid=VALID, scan_valid=sc.confidence > 0.3)
    gt = to_scan(sf.face(IDENT, TOP.uv))
    err = [np.linalg.norm(X - gt, axis=1)[VALID].mean() for X in r.stage_verts]
    assert err[-1] < 0.5 * err[0], err


def test_bad_inputs_raise(setup):
    neutral, basis, sc, landmarks, gt = setup
    bad = landmarks.copy(); bad[3] = np.nan
    with pytest.raises(ValueError, match="landmark 3 is not finite"):
        reg.register(neutral, TOP.faces, sc.verts, sc.faces, bad, LM_IDX)
    with pytest.raises(ValueError, match="landmark indices"):
        reg.register(neutral, TOP.faces, sc.verts, sc.faces, landmarks, LM_IDX + len(neutral))
    with pytest.raises(ValueError, match="basis must be"):
        reg.register(neutral, TOP.faces, sc.verts, sc.faces, landmarks, LM_IDX, basis[:, :10])
    with pytest.raises(ValueError, match="template_valid"):
        reg.register(neutral, TOP.faces, sc.verts, sc.faces, landmarks, LM_IDX, template_valid=np.zeros(len(neutral), bool))
    with pytest.raises(ValueError, match="no valid vertex"):
        reg.register(neutral, TOP.faces, sc.verts, sc.faces, landmarks, LM_IDX, scan_valid=np.zeros(len(sc.verts), bool))


def test_factor_plan_splits_the_laplacian_weight_range():
    """Each part of the plan spans an equal share of log(w_laplacian), is contiguous, and its factor
    sits at the geometric middle of its steps' weights."""
    sch = reg.DEFAULT_SCHEDULE
    w = np.array([[st.at(k)["w_laplacian"], st.at(k)["w_shape"]] for st in sch.icp for k in range(st.steps)])
    for n in (1, 2, 3):
        plan = reg._factor_plan(dataclasses.replace(sch, warm_factorizations=n))
        assert len(plan) == len(w) and plan[0][0]
        starts = np.flatnonzero([p[0] for p in plan])
        assert len(starts) == n
        for a, b in zip(starts, list(starts[1:]) + [len(w)]):
            seg = w[a:b]
            assert all(plan[i][1] == plan[a][1] for i in range(a, b))
            np.testing.assert_allclose(plan[a][1], np.sqrt(seg.max(0) * seg.min(0)))
            assert np.log(seg[:, 0].max() / seg[:, 0].min()) <= np.log(w[:, 0].max() / w[:, 0].min()) / n + 1e-9
    with pytest.raises(ValueError, match="warm_factorizations"):
        reg._factor_plan(dataclasses.replace(sch, warm_factorizations=0))


def test_planned_warm_solves_match_exact_solves(setup):
    """The default warm solver (two planned factors, CG in between) ends within a small distance of
    factorising every step exactly, and uses only the planned factorisations."""
    neutral, basis, sc, landmarks, gt = setup
    kw = dict(template_valid=VALID, scan_valid=sc.confidence > 0.3)
    warm = reg.register(neutral, TOP.faces, sc.verts, sc.faces, landmarks, LM_IDX, basis, **kw)
    exact = reg.register(neutral, TOP.faces, sc.verts, sc.faces, landmarks, LM_IDX, basis,
                         schedule=dataclasses.replace(reg.DEFAULT_SCHEDULE, warm_solver=False), **kw)
    assert sum(s["factorizations"] for s in warm.stages[2:]) == reg.DEFAULT_SCHEDULE.warm_factorizations
    assert all(i > 0 for s in warm.stages[2:] for i in s["cg_iterations"])
    gap = np.linalg.norm(warm.verts - exact.verts, axis=1)
    assert gap.mean() < 0.02 and np.percentile(gap, 99) < 0.2, (gap.mean(), np.percentile(gap, 99))
