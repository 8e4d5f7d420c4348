"""experiments/registration.py (its helpers, the ICT set-up, the tiny preset on both face models) and
benchmarks/registration.py (--quick)."""

import json
import subprocess
import sys
from pathlib import Path

import jax
import numpy as np
import pytest

from experiments import registration as ex
from facejax.data.synthfaces import scan as sf_scan

ROOT = Path(__file__).resolve().parents[1]
METHODS = ("rigid", "stage1", "stage2", "stage3", "stage4", "nobasis_stage2", "nobasis_stage4")


def _flat_setup(n=6):
    """A flat n x n grid in the z = 0 plane (counter-clockwise triangles, normals +z)."""
    x, y = np.meshgrid(np.arange(n, dtype=float), np.arange(n, dtype=float))
    P = np.stack([x.ravel(), y.ravel(), np.zeros(n * n)], 1)
    i = (np.arange(n - 1)[:, None] * n + np.arange(n - 1)[None]).ravel()
    faces = np.concatenate([np.stack([i, i + 1, i + n + 1], 1), np.stack([i, i + n + 1, i + n], 1)])
    region = np.ones(n * n, bool)
    setup = ex.Setup(faces, P[:, :2], region, region, np.arange(3), None, None, None)
    return setup, P


def test_error_stats_exact_values():
    setup, gt = _flat_setup()
    case = ex.Case(gt, None, gt[:3], gt)
    rng = np.random.default_rng(0)
    d = rng.uniform(0.0, 2.0, len(gt))
    X = gt + d[:, None] * np.array([0.6, 0.0, 0.8])       # unit direction: |X_j - gt_j| = d_j
    s = ex.error_stats(X, case, setup)
    assert s["mean_mm"] == pytest.approx(d.mean(), rel=1e-12)
    assert s["median_mm"] == pytest.approx(np.median(d), rel=1e-12)
    assert s["p95_mm"] == pytest.approx(np.percentile(d, 95), rel=1e-12)
    assert s["flipped_triangles"] == 0
    # swapping x and y mirrors the grid: every triangle turns over
    assert ex.flipped_triangles(gt[:, [1, 0, 2]], gt, setup.faces, setup.region) == len(setup.faces)
    # only triangles whose three vertices are in the region count
    half = gt[:, 0] < 2.5
    inside = half[setup.faces].all(1).sum()
    assert 0 < inside < len(setup.faces)
    assert ex.flipped_triangles(gt[:, [1, 0, 2]], gt, setup.faces, half) == inside


def test_rigid_start_recovers_a_rigid_motion():
    setup, gt = _flat_setup()
    gt = gt + np.c_[np.zeros((len(gt), 2)), 0.3 * np.sin(gt[:, 0])]   # not planar, so the fit is unique
    c, s = np.cos(0.4), np.sin(0.4)
    R = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    moved = gt @ R.T + np.array([5.0, -2.0, 1.0])
    setup = setup._replace(landmark_index=np.array([0, 5, 17, 30, 35]))
    case = ex.Case(gt, None, moved[setup.landmark_index], moved)
    # float32 Kabsch inside: mm-scale points agree to ~1e-5 mm
    np.testing.assert_allclose(ex.rigid_start(setup, case), moved, atol=1e-4)


def _flat_scan(n=9):
    """A flat n x n grid scan (1 mm spacing, z = 0) with no outliers: (Scan, vertex positions)."""
    setup, P = _flat_setup(n)
    faces = setup.faces
    z = np.zeros(len(P), np.float32)
    scan = sf_scan.Scan(P.astype(np.float32), faces.astype(np.int32), P[:, :2].astype(np.float32), None,
                        np.ones_like(z), np.zeros(len(P), bool), np.eye(3, dtype=np.float32), np.zeros(3, np.float32), z)
    return scan, P


def test_scan_gap_measures_a_known_gap_inside_the_scan():
    scan, P = _flat_scan()
    X = P.copy()
    X[40, 2] += 3.0                       # the centre vertex 3 mm off the plane: its closest point is below it
    X[0] += np.array([-10.0, -10.0, 0.0])  # beyond the scan's corner: closest point on the border, not counted
    everything = np.ones(len(X), bool)
    assert ex.scan_gap(X, ex.gap_target(scan), everything) == pytest.approx(3.0, abs=1e-9)
    # only the region's vertices count
    assert ex.scan_gap(X, ex.gap_target(scan), np.arange(len(X)) != 40) == pytest.approx(0.0, abs=1e-9)
    # an outlier is no surface: the spike it raises leaves the true surface under it farther from the
    # scan, and vertices closest to the spike are not counted
    spike = scan._replace(verts=scan.verts.copy(), is_outlier=np.arange(len(P)) == 30)
    spike.verts[30, 2] = 5.0
    assert ex.scan_gap(P, ex.gap_target(spike), everything) == pytest.approx(0.0, abs=1e-9)
    as_surface = spike._replace(is_outlier=np.zeros(len(P), bool))
    assert ex.scan_gap(P, ex.gap_target(as_surface), everything) > 0.5     # about 5 / sqrt(26) mm


def test_peer_cases_are_a_subset_with_the_figure_case():
    assert ex.peer_cases(10, None, 4, 0) == set(range(10)) == ex.peer_cases(10, 12, 4, 0)
    assert ex.peer_cases(10, 0, 4, 0) == set()
    sub = ex.peer_cases(10, 3, 4, 0)
    assert len(sub) == 3 and 4 in sub and sub <= set(range(10)) and sub == ex.peer_cases(10, 3, 4, 0)


def test_versus_compares_on_the_cases_both_ran():
    def row(ours, peer):
        m = {"stage4": {"mean_mm": ours[0], "seconds": ours[1]}}
        if peer:
            m["nricp_sumner"] = {"mean_mm": peer[0], "seconds": peer[1]}
        return {"methods": m}

    rows = [row((0.2, 1.0), (1.0, 20.0)), row((0.4, 3.0), (2.0, 40.0)), row((9.0, 9.0), None)]
    v = ex.versus(rows)
    assert v["stage4"]["cases"] == 2 and "nobasis_stage4" not in v
    assert v["stage4"]["error_ratio"] == pytest.approx(0.3 / 1.5)
    assert v["stage4"]["speed_ratio"] == pytest.approx(30.0 / 2.0)


@pytest.fixture(scope="module")
def ict():
    """The ICT set-up at about 3,000 template vertices (2 subjects, 2 basis identities) and one case."""
    setup = ex.make_setup(3000, 2, 2, face_model="ict")
    return setup, ex.make_case(setup, 1, "smile", 6000)


def test_ict_setup_is_consistent(ict):
    setup, _ = ict
    fm = setup.face_model
    V = len(setup.uv)
    assert abs(V - 3000) < 150                # about the vertices asked for, after the sockets are cut
    assert setup.shapes.shape == (2, len(ex.EXPRESSIONS), V, 3)
    assert setup.basis.shape == (len(fm.expressions), V, 3) and setup.region_name == "narrow_face"
    assert fm.region("skin", setup.uv).all()  # no mouth or eye socket in the template
    holes = fm.region("eyes", setup.uv) | fm.region("mouth", setup.uv)
    assert not (setup.template_valid & holes).any()
    assert (setup.region & ~holes <= setup.template_valid).all() and setup.region.sum() > 200
    # the basis is the model's own shapes: jawOpen drops the chin (iBUG point 8) by centimetres
    chin = setup.landmark_index[8]
    assert setup.basis[fm.expressions.index("jawOpen"), chin, 1] < -5.0


def test_ict_landmark_vertices_lie_on_the_landmarks(ict):
    from facejax.geometry import mesh as gmesh

    setup, _ = ict
    fm = setup.face_model
    X = setup.shapes[0, 0]
    lm = np.asarray(fm.surface(jax.tree.map(lambda a: a[0], setup.idents), fm.landmark_uv("ibug68")), np.float64)
    # A point on a triangle is within (longest edge) / sqrt(3) of a corner; a landmark off the coarse
    # template (the lids at 3k vertices) adds its distance to it. The vertex nearest in UV breaks this
    # around the eyes (up to 12 mm away, the other lid).
    loc = gmesh.locate(lm, gmesh.Mesh(X, setup.faces))
    tri = X[setup.faces[loc.face_ids]]
    longest = np.linalg.norm(tri - np.roll(tri, 1, axis=1), axis=2).max(1)
    d = np.linalg.norm(X[setup.landmark_index] - lm, axis=1)
    assert (d <= loc.distance + longest / np.sqrt(3)).all(), d - loc.distance - longest / np.sqrt(3)


def test_ict_ground_truth_is_the_surface_in_the_scan_frame(ict):
    setup, case = ict
    fm = setup.face_model
    ident = jax.tree.map(lambda a: a[1], setup.idents)
    face = np.asarray(fm.surface(ident, setup.uv, fm.blendweights("smile")), np.float64)
    R, t = np.asarray(case.scan.R, np.float64), np.asarray(case.scan.t, np.float64)
    np.testing.assert_allclose(case.gt, face @ R.T + t, atol=1e-3)      # float32 surfaces
    np.testing.assert_allclose(case.landmarks, case.gt[setup.landmark_index])
    np.testing.assert_allclose(case.template, setup.shapes[1, 0])
    # and it lies on the scan: the median of |N(0, 0.1 mm)| is 0.067 mm, plus the 6k-vertex scan's chords
    # (the pose applied the other way round, R instead of R.T, puts it 7 mm away)
    d = ex.icp.match(case.gt, ex.gap_target(case.scan), valid=setup.region, d_max=np.inf, tau_n=-1.0)
    assert np.median(d.distance[d.weights > 0]) < 0.15


@pytest.fixture(scope="module", params=("ict", "synthfaces"))
def tiny(request, tmp_path_factory):
    out = tmp_path_factory.mktemp(f"registration_tiny_{request.param}")
    res = ex.main(["--preset", "tiny", "--face-model", request.param, "--out", str(out)])
    return out, res


# covered fast: tests/geometry/test_registration.py (test_stages_reduce_the_correspondence_error, ...) and the
# helper tests above
@pytest.mark.slow
def test_tiny_preset_outputs(tiny):
    out, res = tiny
    saved = json.loads((out / "results.json").read_text())
    assert saved["preset"] == "tiny" and saved["seed"] == 0
    p = ex.PRESETS["tiny"]
    assert len(saved["per_registration"]) == p["identities"] * len(p["expressions"])
    methods = METHODS + (ex.BASELINES if saved["baselines"]["run"] else ())
    assert set(saved["summary"]) == set(methods)
    for m in methods:
        s = saved["summary"][m]
        assert s["median_mm"] <= s["p95_mm"]
        # the summary is the average of the per-registration numbers
        per = [r["methods"][m]["mean_mm"] for r in saved["per_registration"] if m in r["methods"]]
        assert s["registrations"] == len(per) and s["mean_mm"] == pytest.approx(np.mean(per), rel=1e-9)
    assert saved["summary"]["stage4"]["seconds_median"] > 0 and saved["facejax_cold_first_s"] > 0
    assert saved["config"]["error_region"] == ("narrow_face" if saved["config"]["face_model"] == "ict" else "face")
    md = (out / "results.md").read_text()
    for m in methods:
        assert ex.LABELS[m] in md


@pytest.mark.slow     # the tiny preset: see test_tiny_preset_outputs
def test_tiny_preset_claims(tiny):
    _, res = tiny
    s = res["summary"]
    # the template starts far away (the scan's random pose); every stage is a large step closer
    assert s["stage1"]["mean_mm"] < 0.3 * s["rigid"]["mean_mm"]
    for r in res["per_registration"]:
        assert r["methods"]["stage4"]["mean_mm"] < r["methods"]["stage1"]["mean_mm"], r
    assert s["stage4"]["mean_mm"] < 0.6 and s["stage4"]["flipped_triangles"] == 0
    # the generic basis is worth having: without it stage 1 is rigid and the rest starts farther away
    assert s["stage4"]["mean_mm"] < s["nobasis_stage4"]["mean_mm"]
    if res["baselines"]["run"]:         # issue 4: lower mean correspondence error than both baselines
        for b in ex.BASELINES:
            assert s["stage4"]["mean_mm"] < s[b]["mean_mm"], (b, s)
    else:
        pytest.skip(f"baselines not run: {res['baselines']['skipped']}")


@pytest.mark.slow     # the tiny preset: see test_tiny_preset_outputs
def test_tiny_preset_heatmap(tiny):
    import matplotlib.image as mpimg

    out, res = tiny
    assert res["heatmap"]["file"] == "heatmap.png"
    img = mpimg.imread(out / "heatmap.png")
    assert img.ndim == 3 and img.shape[0] > 300 and img.shape[1] > 500
    # the panels are coloured by error: many distinct colours, not a blank or single-colour image
    assert len(np.unique((img[..., :3] * 255).astype(np.uint8).reshape(-1, 3), axis=0)) > 500
    lo, hi = res["heatmap"]["colour_range_mm"]
    assert 0 < lo < hi


@pytest.mark.slow(reason="about 30 s on 2 cores, nearly all JAX compilation of the SynthFaceDB generator "
                         "and scan simulator in a fresh process; the budget for this file is under 90 s")
def test_benchmark_quick(tmp_path):
    subprocess.run([sys.executable, "-m", "benchmarks", "registration", "--quick", "--out", str(tmp_path)],
                   cwd=ROOT, check=True, capture_output=True, timeout=300)
    rec = json.loads((tmp_path / "registration.json").read_text())
    assert rec["settings"]["quick"] and rec["settings"]["peers"] == ["nricp_sumner"]
    (row,) = rec["rows"]
    assert row["sizes"]["template_vertices"] < 3000 and row["runs"] == 1 and row["cold_first_s"] > 0
    if "skipped" in row["peer"]:
        pytest.skip(row["peer"]["skipped"])
    assert row["ratio"] == pytest.approx(row["median_s"] / row["peer"]["median_s"])
    assert row["mean_error_mm"] < row["peer"]["mean_error_mm"]


def test_excess_gap_counts_only_what_the_registration_adds():
    scan, P = _flat_scan()
    truth = P.copy()
    truth[40, 2] += 1.5                   # the truth itself 1.5 mm off the scan there (noise, a chord)
    X = truth.copy()
    X[40, 2] += 2.0                       # the registration 2 mm farther still
    X[10, 2] -= 0.5                       # and 0.5 mm below the scan elsewhere
    everything = np.ones(len(X), bool)
    target = ex.gap_target(scan)
    assert ex.scan_gap(X, target, everything) == pytest.approx(3.5, abs=1e-9)
    assert ex.excess_gap(X, truth, target, everything) == pytest.approx(2.0, abs=1e-9)
    assert ex.excess_gap(truth, truth, target, everything) == pytest.approx(0.0, abs=1e-12)
