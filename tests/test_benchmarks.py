"""The benchmark harness: timing statistics, compiled memory, JSON records and the CLI."""

import json
import subprocess
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import pytest

ROOT = Path(__file__).resolve().parents[1]
# benchmarks/ is a top-level package of the repository, not part of the installed facejax.
sys.path.insert(0, str(ROOT))

from benchmarks import _harness  # noqa: E402
from benchmarks import __main__ as bench_cli  # noqa: E402


def test_time_fn_statistics_and_call_count():
    calls = []

    def fn(x):
        calls.append(1)
        return x * 2.0

    t = _harness.time_fn(fn, jnp.ones(3), warmup=2, repeats=7)
    assert len(calls) == 9  # warm-up calls are made but not timed
    assert t["runs"] == 7 and len(t["times_s"]) == 7
    s = t["spread"]
    assert s["min_s"] <= s["q1_s"] <= t["median_s"] <= s["q3_s"] <= s["max_s"]
    assert s["iqr_s"] == pytest.approx(s["q3_s"] - s["q1_s"])
    assert s["min_s"] == min(t["times_s"]) and s["max_s"] == max(t["times_s"])


def test_time_fn_measures_and_stops_at_budget():
    t = _harness.time_fn(lambda: time.sleep(0.02), warmup=0, repeats=100, max_seconds=0.1)
    assert 3 <= t["runs"] < 100
    assert t["spread"]["min_s"] >= 0.02


def test_time_fn_blocks_on_async_results():
    # A 1500^3 matmul takes milliseconds; without block_until_ready the call returns in microseconds.
    x = jnp.ones((1500, 1500))
    f = jax.jit(lambda x: (x @ x) @ x)
    t = _harness.time_fn(f, x, warmup=1, repeats=3)
    assert t["spread"]["min_s"] > 1e-3


def test_peak_memory_known_sizes():
    x = jnp.ones((100, 10), jnp.float32)
    m = _harness.peak_memory(lambda x: x @ x.T, x)
    assert m["argument_bytes"] == 100 * 10 * 4 and m["output_bytes"] == 100 * 100 * 4
    assert m["total_bytes"] == m["argument_bytes"] + m["output_bytes"] + m["temp_bytes"] - m["alias_bytes"]
    compiled = jax.jit(lambda x: x @ x.T).lower(x).compile()
    assert _harness.peak_memory(compiled) == m


def test_write_record_fields(tmp_path):
    ours = _harness.time_fn(lambda: jnp.zeros(2), repeats=3)
    peer = _harness.time_fn(lambda: jnp.ones(2), repeats=3)
    rows = [_harness.row("tiny", {"n": 2}, ours, peer_name="peer", peer_timing=peer, extra_field=1),
            _harness.row("tiny", {"n": 4}, ours, peer_name="peer", peer_skipped="too big")]
    path = _harness.write_record("tiny", {"settings": {"a": 1}, "rows": rows}, tmp_path)
    assert path == tmp_path / "tiny.json"
    rec = json.loads(path.read_text())
    assert rec["name"] == "tiny" and rec["settings"] == {"a": 1} and "timestamp" in rec
    assert rec["machine"]["cpu_count"] >= 1 and rec["machine"]["jax"] == jax.__version__
    r0, r1 = rec["rows"]
    assert r0["sizes"] == {"n": 2} and r0["runs"] == 3 and r0["extra_field"] == 1
    assert r0["spread"]["min_s"] <= r0["median_s"] <= r0["spread"]["max_s"]
    assert r0["peer"]["name"] == "peer" and r0["ratio"] == pytest.approx(r0["median_s"] / r0["peer"]["median_s"])
    assert r1["peer"] == {"name": "peer", "skipped": "too big"} and "ratio" not in r1
    with pytest.raises(ValueError, match="rows"):
        _harness.write_record("bad", {"settings": {}}, tmp_path)


def test_cli_lists_and_rejects_unknown(capsys):
    assert {"xca_vs_attention", "dense_conv"} <= set(bench_cli.available())
    assert bench_cli.main(["no_such_benchmark"]) == 2


def test_xca_vs_attention_cli_tiny(tmp_path):
    # --sizes keeps this a few seconds; a 0.0001 GiB budget (107 kB) admits the 64-token attention
    # matrix (64 kB) and skips the 256-token one (1 MiB), exercising both paths.
    cmd = [sys.executable, "-m", "benchmarks", "xca_vs_attention", "--sizes", "64,256", "--dim", "32",
           "--budget-gib", "0.0001", "--repeats", "3", "--out", str(tmp_path)]
    subprocess.run(cmd, cwd=ROOT, check=True, capture_output=True, timeout=120)
    rec = json.loads((tmp_path / "xca_vs_attention.json").read_text())
    small, big = rec["rows"]
    assert small["sizes"]["tokens"] == 64 and big["sizes"]["tokens"] == 256
    assert small["spread"]["min_s"] <= small["median_s"] <= small["spread"]["max_s"]
    assert small["peer"]["name"] == "attention" and small["peer"]["median_s"] > 0
    # XCA needs no (heads, N, N) matrix: less memory than attention even at 64 tokens
    assert small["memory"]["total_bytes"] < small["peer_memory"]["total_bytes"]
    assert "exceeds" in big["peer"]["skipped"] and big["median_s"] > 0


@pytest.mark.slow   # about 75 s; the harness itself is covered by the tests above
def test_shape_transformer_cli_quick(tmp_path):
    # --quick: a 1-block, 16-wide model, M = 1000 and 4000 decoder points (chunks of 500), one small
    # training step; every decode runs in its own subprocess, so this takes a while on 2 loaded cores.
    cmd = [sys.executable, "-m", "benchmarks", "shape_transformer", "--quick", "--out", str(tmp_path)]
    subprocess.run(cmd, cwd=ROOT, check=True, capture_output=True, timeout=300)
    rec = json.loads((tmp_path / "shape_transformer.json").read_text())
    dec = {(r["sizes"]["points"], r["sizes"]["mode"], r["sizes"]["chunk"]): r
           for r in rec["rows"] if r["name"] == "decode"}
    assert set(dec) == {(m, mode, c) for m in (1000, 4000)
                        for mode, c in (("exact", 500), ("exact", None), ("independent", 500))}
    for r in dec.values():
        assert r["finite"] and r["compile_s"] > 0 and r["runs"] == 2
        assert r["spread"]["min_s"] <= r["median_s"] <= r["spread"]["max_s"]
        # compiling and decoding allocate beyond the set-up: the fresh process peaks above the baseline
        assert r["rss"]["peak_bytes"] > r["rss"]["baseline_bytes"] > 0
        assert r["rss"]["decode_bytes"] == r["rss"]["peak_bytes"] - r["rss"]["baseline_bytes"]
    temp = {k: r["memory"]["temp_bytes"] for k, r in dec.items()}
    # XCA has no (M, M) matrix: unchunked scratch is linear in M (4x the points, 4x the bytes, within 10%) ...
    assert temp[4000, "exact", None] == pytest.approx(4 * temp[1000, "exact", None], rel=0.1)
    # ... and chunks of 500 bound it below the unchunked scratch at 4000 points
    assert temp[4000, "exact", 500] < temp[4000, "exact", None]
    (step,) = [r for r in rec["rows"] if r["name"] == "train_step"]
    assert step["sizes"]["batch"] == 2 and step["sizes"]["decoder_points"] == 256
    assert abs(step["sizes"]["encoder_points"] - 256) <= 3      # dart throwing: within 1% of the request
    assert step["finite"] and step["loss"] > 0 and step["median_s"] > 0 and step["compile_s"] > 0
    assert step["holds"] is None                                # the 1 s target is for C = 64 only
    assert len(rec["settings"]["loadavg_start"]) == 3


@pytest.mark.slow   # four to six minutes; the problems' agreement with the fast paths is tests/*/test_problems.py's
def test_geometry_problems_cli_quick(tmp_path):
    # --quick: 68 points / landmarks and the 10k-vertex mesh, the sparse fits with a cached system
    # only, the retargeting fits on the 5k grid with 100 patches, one timed call per path after the
    # compiling one: 5.4 minutes on 2 cores at a load of 3-4, a minute of it making the SynthFaceDB faces
    # and the retargeting models, another the ALM case (the generous timeout is for a loaded machine).
    cmd = [sys.executable, "-m", "benchmarks", "geometry_problems", "--quick", "--repeats", "1",
           "--out", str(tmp_path)]
    subprocess.run(cmd, cwd=ROOT, check=True, capture_output=True, timeout=600)
    rec = json.loads((tmp_path / "geometry_problems.json").read_text())
    s, rows = rec["settings"], rec["rows"]
    assert s["quick"] and s["points"] == [68] and s["meshes"] == [10_000]
    assert s["retarget"] == {"grid": "5k", "patches": 100}
    linear = {"laplacian_soft", "laplacian_hard", "icp_point_to_point", "icp_point_to_plane"}
    assert sorted((r["name"], r["sizes"].get("mode", "")) for r in rows) == sorted(
        [("rigid", ""), ("similarity", ""), ("blendshapes", ""), ("patch_fit", ""), ("alm", "")]
        + [(n, "cached") for n in linear])
    # LM and Gauss-Newton stop once a step is below atol + rtol |y| per entry; the distance left to
    # the optimum is at most that step over (1 - contraction), and 100 allows a contraction of 0.99
    # per step. Positions gain the lever arm (rotation errors) or are themselves that large (mesh
    # extent): scale_mm. The fast paths are closed forms, direct solves, or (fit_to_landmarks, run to
    # tol 1e-8 mm) within ~1e-7 of the optimal weights on this problem, so they add less than that.
    step = 100 * (s["atol"] + s["rtol"])
    for r in rows:
        assert r["runs"] == 1 and r["median_s"] > 0 and r["peer"]["median_s"] > 0
        assert r["first_call_s"]["optimistix"] > 0 and r["first_call_s"]["fast"] > 0
        assert r["ratio"] == pytest.approx(r["median_s"] / r["peer"]["median_s"])
        assert r["verdict"] == ("within 1.5x" if r["ratio"] <= 1.5 else "fast path stays")
        assert r["converged"], r["name"]
        it = r["iterations"]
        assert it["optimistix"] >= 1 and (it["fast"] == "closed form" or it["fast"] >= 1)
        if r["name"] != "alm":                    # the ALM's fast path converges linearly: below
            assert r["max_abs_mm"] <= step * (1 + r["scale_mm"]), (r["name"], r["sizes"], r["max_abs_mm"])
        if r["name"] in linear:
            assert it["optimistix"] <= 3          # linear residuals: the first Gauss-Newton step is exact
            assert r["setup"]["optimistix"]["seconds"] > 0 and r["setup"]["fast"]["seconds"] > 0
        else:
            assert "setup" not in r
    (bs,) = [r for r in rows if r["name"] == "blendshapes"]
    assert bs["sizes"]["shapes"] == 53 and bs["sizes"]["landmarks"] == 68
    assert bs["max_weight_diff"] <= step and bs["weights_on_bound"] > 0
    # The patch fit: Gauss-Newton's coefficients as above, their step bound atol + rtol |alpha| scaled by
    # their size; fit_frame's 5 rounds reach float64 rounding (patch_fit_cases).
    (patch,) = [r for r in rows if r["name"] == "patch_fit"]
    assert patch["sizes"]["shapes"] == 20
    assert patch["max_coeff_diff"] <= step * (1 + patch["max_abs_coeff"])
    # The ALM: fit_alm stopped on its rule, not the cap, once a step lowered E by less than rtol E; its
    # remaining decreases, shrinking by a contraction rho per step, sum to at most rtol E rho / (1 - rho):
    # 100 rtol E allows rho up to 0.99. Gauss-Newton's own excess is second order in its last step
    # (< 1e-8), far below that.
    (alm,) = [r for r in rows if r["name"] == "alm"]
    rule = alm["fast_rule"]
    assert alm["sizes"]["shapes"] == 20
    assert rule["xtol_mm"] == 0 and alm["iterations"]["fast"] < rule["max_iters"]
    assert abs(alm["energy_rel_gap"]) <= 100 * rule["rtol"]
    # Near the minimiser X*, lam_d sum |X - X*|^2 <= 2 (E - E*) (the data term's share of the Gauss-Newton
    # matrix, 2x for the second order, as tests/retarget/test_fit_problems.py): each path is within
    # sqrt(2 * 100 rtol E / lam_d) of X*. A stitched vertex is a weighted mean of its patches' positions.
    bound = 2 * (2 * 100 * rule["rtol"] * alm["energy"]["optimistix"] / alm["lam_d"]) ** 0.5
    assert alm["max_abs_mm"] <= bound, (alm["max_abs_mm"], bound)
    assert alm["max_stitched_mm"] <= alm["max_abs_mm"] * (1 + 1e-9) + 1e-12
