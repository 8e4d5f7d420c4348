"""The multi-stage registration on a SynthFaceDB scan with exact ground truth."""

import jax
import jax.numpy as jnp
import dataclasses
import json

import numpy as np
import pytest

from facejax.data import synthfaces as sf
from facejax.data.synthfaces import scan as scan_mod
from facejax.data.synthfaces.landmarks import landmark_uv
from facejax.geometry import icp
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


@pytest.fixture(scope="module")
def registered(setup):
    """The default registration of the setup's scan."""
    neutral, basis, sc, landmarks, gt = setup
    return reg.register(neutral, TOP.faces, sc.verts, sc.faces, landmarks, LM_IDX, basis,
                        template_valid=VALID, scan_valid=sc.confidence > 0.3)


def test_stages_reduce_the_correspondence_error(setup, registered):
    neutral, basis, sc, landmarks, gt = setup
    r = registered
    assert [s.index for s in r.stages] == [1, 2, 3, 4]
    err = [np.linalg.norm(X - gt, axis=1)[VALID].mean() for X in r.stage_verts]
    start = np.linalg.norm(neutral - gt, axis=1)[VALID].mean()          # the scan is rigidly moved away
    assert err[0] < 0.2 * start
    assert err[-1] < err[0] and err[-1] < 0.6, err
    # the scan's mouth/eye/random holes, grazing low-confidence areas and its border remove about a
    # third of the face's correspondences
    assert r.stages[-1].mean_mm < 0.1 and r.stages[-1].valid_correspondences > 0.5 * VALID.sum()
    assert np.abs(r.verts[LM_IDX] - landmarks).max() < 1.0              # landmarks stay met


def test_stage_reports_are_typed_records_in_schedule_order(setup, registered):
    """One frozen StageReport per stage, in run order, with typed fields that agree with the schedule
    and with an independent recomputation from the stage's own mesh."""
    neutral, basis, sc, landmarks, gt = setup
    r, sch = registered, reg.DEFAULT_SCHEDULE
    assert len(r.stages) == len(r.stage_verts) == 2 + len(sch.icp)
    assert all(type(s) is reg.StageReport for s in r.stages)
    assert [s.index for s in r.stages] == list(range(1, len(r.stages) + 1))
    assert [s.kind for s in r.stages] == ["landmark_fit", "laplacian"] + [
        "point_to_plane" if st.point_to_plane else "point_to_point" for st in sch.icp]
    assert [s.name for s in r.stages] == ["linear model + rigid", "landmarks + strong Laplacian",
                                          "point-to-point ICP", "point-to-plane ICP"]
    assert [s.solves for s in r.stages] == [1, 1] + [st.steps for st in sch.icp]
    target = icp.make_target(sc.verts, sc.faces, sc.confidence > 0.3)
    for s in r.stages:
        assert type(s.index) is int and type(s.solves) is int and type(s.matched) is int
        assert type(s.mean_mm) is float and type(s.p95_mm) is float and 0 < s.mean_mm < s.p95_mm
        assert isinstance(s.energy, reg.Energies) and s.scale is None
        assert type(s.energy.landmarks) is float and type(s.energy.laplacian) is float
        # the reported distances are those of this stage's mesh (same search, so equal to rounding)
        X = r.stage_verts[s.index - 1]
        m = icp.match(X, target, valid=VALID, d_max=np.inf, tau_n=-1.0)
        d = m.distance[m.weights > 0]
        assert s.matched == len(d) and 0 < s.matched <= VALID.sum()
        assert s.mean_mm == pytest.approx(d.mean(), rel=1e-12)
        assert s.p95_mm == pytest.approx(np.percentile(d, 95), rel=1e-12)
        assert s.energy.landmarks == pytest.approx(np.sum((X[LM_IDX] - landmarks) ** 2), rel=1e-12)
    first = r.stages[0]
    assert first.energy.laplacian == 0.0 and first.energy.icp is None and first.energy.shape is None
    assert len(first.weights) == len(basis) and all(type(w) is float for w in first.weights)
    assert first.factorizations is None and first.cg_iterations is None and first.valid_correspondences is None
    for s in r.stages[2:]:
        assert type(s.energy.icp) is float and type(s.energy.shape) is float and s.energy.icp > 0
        assert type(s.valid_correspondences) is int and 0 < s.valid_correspondences <= VALID.sum()
        assert type(s.factorizations) is int and s.weights is None
        assert type(s.cg_iterations) is tuple and len(s.cg_iterations) == s.solves
        assert all(type(i) is int for i in s.cg_iterations)
    # the warm solver builds one factor per planned part, and each part starts in exactly one stage
    starts = np.flatnonzero([new for new, _ in reg._factor_plan(sch)])
    bounds = np.cumsum([0] + [st.steps for st in sch.icp])
    assert [s.factorizations for s in r.stages[2:]] == [int(((starts >= a) & (starts < b)).sum())
                                                        for a, b in zip(bounds[:-1], bounds[1:])]
    assert sum(s.factorizations for s in r.stages[2:]) == sch.warm_factorizations
    with pytest.raises(dataclasses.FrozenInstanceError):
        first.index = 2
    saved = json.loads(json.dumps([s.to_dict() for s in r.stages]))
    assert [d["index"] for d in saved] == [1, 2, 3, 4] and saved[0]["energy"]["icp"] is None
    assert saved[0]["weights"] == list(first.weights) and saved[2]["cg_iterations"] == list(r.stages[2].cg_iterations)
    assert saved[-1]["mean_mm"] == r.stages[-1].mean_mm and saved[-1]["energy"]["shape"] == r.stages[-1].energy.shape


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
    assert rigid_only.stages[0].weights is None and len(with_basis.stages[0].weights) == len(basis)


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
    assert [(s.index, s.kind, s.solves) for s in r.stages] == [
        (1, "landmark_fit", 0), (2, "laplacian", 1), (3, "point_to_point", 20), (4, "point_to_plane", 10)]
    # the similarity brings the mean face to this subject's size: a scale near 1, no energy terms yet
    assert type(r.stages[0].scale) is float and 0.8 < r.stages[0].scale < 1.25
    assert r.stages[0].energy is None and r.stages[1].energy is None and r.stages[1].scale is None
    assert isinstance(r.stages[2].energy, reg.Energies)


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


def test_planned_warm_solves_match_exact_solves(setup, registered):
    """The default warm solver (two planned factors, CG in between) ends within a small distance of
    factorising every step exactly, and uses only the planned factorisations."""
    neutral, basis, sc, landmarks, gt = setup
    kw = dict(template_valid=VALID, scan_valid=sc.confidence > 0.3)
    warm = registered
    exact = reg.register(neutral, TOP.faces, sc.verts, sc.faces, landmarks, LM_IDX, basis,
                         schedule=dataclasses.replace(reg.DEFAULT_SCHEDULE, warm_solver=False), **kw)
    assert sum(s.factorizations for s in warm.stages[2:]) == reg.DEFAULT_SCHEDULE.warm_factorizations
    assert all(i > 0 for s in warm.stages[2:] for i in s.cg_iterations)
    assert all(s.factorizations is None and s.cg_iterations is None for s in exact.stages)
    gap = np.linalg.norm(warm.verts - exact.verts, axis=1)
    assert gap.mean() < 0.02 and np.percentile(gap, 99) < 0.2, (gap.mean(), np.percentile(gap, 99))


def test_units_are_checked_and_other_units_give_the_same_registration(setup, registered):
    """The schedule works in millimetres: the same data in centimetres registers to the same result
    (in centimetres) with units="cm", and without it is refused with the units it looks like."""
    neutral, basis, sc, landmarks, gt = setup
    cm = dict(template_valid=VALID, scan_valid=sc.confidence > 0.3)
    with pytest.raises(ValueError, match="units='cm'"):
        reg.register(neutral / 10, TOP.faces, sc.verts / 10, sc.faces, landmarks / 10, LM_IDX, basis / 10, **cm)
    with pytest.raises(ValueError, match="units='m'"):
        reg.register_neutral(neutral, TOP.faces, sc.verts / 1000, sc.faces, landmarks / 1000, LM_IDX)
    with pytest.raises(ValueError, match="units must be one of"):
        reg.register(neutral, TOP.faces, sc.verts, sc.faces, landmarks, LM_IDX, units="inch")
    r = reg.register(neutral / 10, TOP.faces, sc.verts / 10, sc.faces, landmarks / 10, LM_IDX, basis / 10,
                     units="cm", **cm)
    # the same arithmetic up to rounding of the scaled inputs (float64 in, float32 inside stage 1)
    np.testing.assert_allclose(r.verts * 10, registered.verts, atol=1e-3)
    assert [s.mean_mm for s in r.stages] == pytest.approx([s.mean_mm for s in registered.stages], abs=1e-4)
