"""experiments/registration.py (tiny preset) and benchmarks/registration.py (--quick)."""

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from experiments import registration as ex

ROOT = Path(__file__).resolve().parents[1]
METHODS = ("rigid", "stage1", "stage2", "stage3", "stage4")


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


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    out = tmp_path_factory.mktemp("registration_tiny")
    res = ex.main(["--preset", "tiny", "--out", str(out)])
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
        per = [r["methods"][m]["mean_mm"] for r in saved["per_registration"]]
        assert s["mean_mm"] == pytest.approx(np.mean(per), rel=1e-9)
    assert saved["summary"]["stage4"]["seconds_median"] > 0 and saved["facejax_cold_first_s"] > 0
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
