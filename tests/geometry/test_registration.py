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


def test_a_point_cloud_scan_registers_like_the_mesh(setup, registered):
    """The scan's vertices and normals alone (no triangles) register about as well as the mesh: the
    point-to-plane stage matches the planes through the nearest points, so only the scan's sampling
    (about 2 mm between vertices at 6k) separates the two."""
    neutral, basis, sc, landmarks, gt = setup
    # a cloud has no border to find: the caller masks it (here the scanner's confidence, at most 0.25 on
    # borders, already does); holes are left to the side-offset test (icp.CLOUD_REACH)
    keep = sc.confidence > 0.3
    keep[reg._mesh.boundary_vertices(np.asarray(sc.faces))] = False
    cloud = reg.register(neutral, TOP.faces, sc.verts, None, landmarks, LM_IDX, basis, template_valid=VALID,
                         scan_valid=keep, scan_normals=sc.normals)
    err = lambda X: np.linalg.norm(X - gt, axis=1)[VALID].mean()
    assert err(cloud.verts) < 1.5 * err(registered.verts) + 0.05, (err(cloud.verts), err(registered.verts))
    assert err(cloud.verts) < 0.2 * err(cloud.stage_verts[0]) + 0.3
    with pytest.raises(ValueError, match="needs its unit normals"):
        reg.register(neutral, TOP.faces, sc.verts, None, landmarks, LM_IDX)
    with pytest.raises(ValueError, match="normals are taken from a target mesh"):
        reg.register(neutral, TOP.faces, sc.verts, sc.faces, landmarks, LM_IDX, scan_normals=sc.normals)
    with pytest.raises(ValueError, match="normal 5 is zero"):
        bad = np.array(sc.normals); bad[5] = 0.0
        reg.register(neutral, TOP.faces, sc.verts, None, landmarks, LM_IDX, scan_normals=bad)


def test_stage_two_never_ends_farther_from_the_scan_than_its_start(setup, registered):
    """Landmarks off the scan's surface (the jaw line 25 mm in front of it: points from another
    convention or a bad detector) drag a whole Laplacian step off the scan; stage 2 then keeps only the
    part of its step that does not end farther than stage 1, and reports how much."""
    neutral, basis, sc, landmarks, gt = setup
    assert registered.stages[1].kept == 1.0 and registered.stages[1].mean_mm < registered.stages[0].mean_mm
    ahead = np.asarray(sc.R, np.float64) @ np.array([0.0, 0.0, 25.0])    # the face frame's front, in the scan
    other = landmarks.copy()
    other[:17] += ahead
    r = reg.register(neutral, TOP.faces, sc.verts, sc.faces, other, LM_IDX, None, template_valid=VALID,
                     scan_valid=sc.confidence > 0.3, stage2_no_farther=True)
    trusting = reg.register(neutral, TOP.faces, sc.verts, sc.faces, other, LM_IDX, None, template_valid=VALID,
                            scan_valid=sc.confidence > 0.3)             # register's default: the whole step
    assert trusting.stages[1].kept == 1.0
    whole = reg._lap.apply_host(reg._lap.prepare(r.stage_verts[0], TOP.faces, handles=LM_IDX, handle_weight=100.0,
                                                 laplacian_weight=100.0,
                                                 laplacian=reg._lap.row_normalized_laplacian(neutral, TOP.faces)),
                                r.stage_verts[0], handle_targets=other)
    target = icp.make_target(sc.verts, sc.faces, sc.confidence > 0.3)
    m = icp.match(whole, target, valid=VALID, d_max=np.inf, tau_n=-1.0)
    assert m.distance[m.weights > 0].mean() > r.stages[0].mean_mm          # the whole step ends farther
    assert r.stages[1].kept < 1.0 and r.stages[1].mean_mm <= r.stages[0].mean_mm
    a = r.stages[1].kept
    np.testing.assert_allclose(r.stage_verts[1], r.stage_verts[0] + a * (whole - r.stage_verts[0]), atol=1e-6)
    np.testing.assert_allclose(trusting.stage_verts[1], whole, atol=1e-6)


def test_the_capture_range_reaches_what_stage_two_leaves(setup):
    """A scan region 14 mm out (a swelling over one cheek, beyond stage 3's starting d_max of 10 mm,
    with no landmark on it) is pulled in when the capture range widens to what stage 2 leaves; with the
    schedule's range alone more of it stays off the scan, and the reports' ``unmatched`` say so."""
    neutral, basis, sc, landmarks, gt = setup
    face = (np.asarray(sc.verts) - np.asarray(sc.t)) @ np.asarray(sc.R)          # scan back in the face frame
    fx, fy = sf.layout.uv_to_face(np.asarray(sc.uv_gt))
    bump = 16.0 * np.exp(-((fx - 40.0) ** 2 + (fy - 20.0) ** 2) / (2 * 14.0 ** 2))
    moved = face + bump[:, None] * np.asarray(sc.normals) @ np.asarray(sc.R)      # along the clean normal
    verts = moved @ np.asarray(sc.R).T + np.asarray(sc.t)
    kw = dict(template_valid=VALID, scan_valid=sc.confidence > 0.3)
    wide = reg.register(neutral, TOP.faces, verts, sc.faces, landmarks, LM_IDX, None, **kw)
    fixed = reg.register(neutral, TOP.faces, verts, sc.faces, landmarks, LM_IDX, None,
                         schedule=dataclasses.replace(reg.DEFAULT_SCHEDULE, capture_quantile=None), **kw)
    target = icp.make_target(verts, sc.faces, sc.confidence > 0.3)
    worst = lambda X: (lambda m: m.distance[m.weights > 0].max())(icp.match(X, target, valid=VALID, d_max=np.inf,
                                                                            tau_n=-1.0))
    assert worst(wide.stage_verts[1]) > 12.0                 # stage 2 leaves the swelling out of stage 3's reach
    np.testing.assert_array_equal(wide.stage_verts[1], fixed.stage_verts[1])
    # measured 2.6 mm against 6.6, 4 vertices unmatched against 7
    assert worst(wide.verts) < 0.5 * worst(fixed.verts), (worst(wide.verts), worst(fixed.verts))
    assert 0 < wide.stages[-1].unmatched < fixed.stages[-1].unmatched
    assert registered_unmatched_is_counted(fixed, target)
    with pytest.raises(ValueError, match="capture_quantile"):
        reg.register(neutral, TOP.faces, verts, sc.faces, landmarks, LM_IDX,
                     schedule=dataclasses.replace(reg.DEFAULT_SCHEDULE, capture_quantile=1.5), **kw)


def registered_unmatched_is_counted(r, target) -> bool:
    """``unmatched`` of the last stage, recomputed: valid closest point, rejected by its last capture."""
    st = reg.DEFAULT_SCHEDULE.icp[-1]
    X = r.verts
    m = icp.match(X, target, valid=VALID, d_max=np.inf, tau_n=-1.0)
    n = np.asarray(reg._mesh.vertex_normals(X, TOP.faces), np.float64)
    cap = icp.match(X, target, normals=n, valid=VALID, d_max=st.d_max[1], tau_n=st.tau_n)
    return r.stages[-1].unmatched == int(((m.weights > 0) & ~(cap.weights > 0)).sum())


def test_scan_confidence_as_weights_reaches_surface_a_cutoff_leaves_unmatched(setup):
    """A scan region seen only at low confidence (0.2 over a swelling 16 mm out over one cheek, as the
    simulated scanner gives grazing surface such as the underside of an open jaw) takes no match under
    a cut-off at 0.3, so the registration leaves it where stage 2 put it; with the confidence as match
    weights it is pulled onto the scan, weakly weighted, and the rest of the face registers as before."""
    neutral, basis, sc, landmarks, gt = setup
    face = (np.asarray(sc.verts) - np.asarray(sc.t)) @ np.asarray(sc.R)
    fx, fy = sf.layout.uv_to_face(np.asarray(sc.uv_gt))
    bump = 16.0 * np.exp(-((fx - 40.0) ** 2 + (fy - 20.0) ** 2) / (2 * 14.0 ** 2))
    verts = (face + bump[:, None] * np.asarray(sc.normals) @ np.asarray(sc.R)) @ np.asarray(sc.R).T + np.asarray(sc.t)
    conf = np.where(bump > 1.0, 0.2, np.asarray(sc.confidence, np.float64))
    cut = reg.register(neutral, TOP.faces, verts, sc.faces, landmarks, LM_IDX, None, template_valid=VALID,
                       scan_valid=conf > 0.3)
    weighted = reg.register(neutral, TOP.faces, verts, sc.faces, landmarks, LM_IDX, None, template_valid=VALID,
                            scan_confidence=conf)
    surface = icp.make_target(verts, sc.faces)                        # the whole scan, every vertex valid
    dist = lambda X: icp.match(X, surface, valid=VALID, d_max=np.inf, tau_n=-1.0)
    top = np.asarray(sf.layout.uv_to_face(TOP.uv))
    over = VALID & (16.0 * np.exp(-((top[0] - 40.0) ** 2 + (top[1] - 20.0) ** 2) / (2 * 14.0 ** 2)) > 4.0)
    # over surface the scan has (a closest point off its border and its holes' borders)
    seen = lambda m: np.where(m.weights > 0, m.distance, np.nan)[over]
    d_cut, d_w = seen(dist(cut.verts)), seen(dist(weighted.verts))
    assert np.nanmedian(d_cut) > 3.0                                  # the cut-off leaves the swelling off the scan
    assert np.nanmedian(d_w) < 0.1 * np.nanmedian(d_cut), (np.nanmedian(d_w), np.nanmedian(d_cut))
    # measured: three quarters of the 26 within 0.01 mm with weights (the rest stay 3-10 mm off),
    # none within 3 mm under the cut-off
    near = lambda d: float(np.mean(d[np.isfinite(d)] < 0.5))
    assert near(d_w) > 0.6 and near(d_cut) < 0.2, (near(d_w), near(d_cut))
    rest = VALID & ~over & (np.hypot(top[0] - 40.0, top[1] - 20.0) > 60.0)
    err = lambda X: np.linalg.norm(X - gt, axis=1)[rest].mean()       # far from the swelling: the scan is the truth
    assert err(weighted.verts) < 1.1 * err(cut.verts) + 0.02, (err(weighted.verts), err(cut.verts))
