"""experiments/retargeting.py: its error helpers against hand-computed values, and a tiny run (2 sources x
1 target on a 2,000-vertex grid) checked against SynthFaceDB's exact answers.

Budget: nearly all the time is JAX compilation (the generator, the skull, the ALM and the patch fit for
each rig size), so the performance protocol is exercised on the leave-out's 16-shape training rig,
which shares those compilations, instead of a second, 20-shape rig."""

import json
from dataclasses import replace

import numpy as np
import pytest

from experiments import retargeting as ex

ALL = ex.METHODS + (ex.REFERENCE,)


# ------------------------------------------------------------------------------------- helpers, exact

def test_cross_source_spread_and_jitter_exact_values():
    rng = np.random.default_rng(0)
    Y = rng.normal(size=(3, 50, 3))
    region = np.arange(50) < 30
    shift = np.array([0.6, 0.0, 0.8]) * 2.5                    # a 2.5 mm translation
    # two sources agree up to a translation: the spread is its length; one source has no spread
    assert ex.cross_source_spread([Y, Y + shift], region) == pytest.approx(2.5, rel=1e-12)
    assert ex.cross_source_spread([Y, Y + shift, Y + 2 * shift], region) == pytest.approx(
        (2.5 + 5.0 + 2.5) / 3, rel=1e-12)
    assert ex.cross_source_spread([Y], region) is None
    # an error field linear in time has no jitter; e_t = c t^2 has second difference 2c every frame
    G = rng.normal(size=(6, 50, 3))
    d = rng.normal(size=(50, 3))
    t = np.arange(6, dtype=float)[:, None, None]
    assert ex.jitter(G + t * d, G, region) == pytest.approx(0.0, abs=1e-12)
    assert ex.jitter(G + t ** 2 * d, G, region) == pytest.approx(2 * np.linalg.norm(d[region], axis=1).mean(),
                                                                 rel=1e-12)


def test_region_errors_and_ratio():
    rng = np.random.default_rng(1)
    G = rng.normal(size=(2, 40, 3)).astype(np.float32)
    dist = rng.uniform(0.0, 3.0, (2, 40)).astype(np.float32)
    Y = G + dist[..., None] * np.array([0.0, 0.6, 0.8], np.float32)       # unit direction: |Y - G| = dist
    region = np.arange(40) % 3 == 0
    np.testing.assert_allclose(ex.region_errors(Y, G, region), dist[:, region], rtol=1e-5, atol=1e-6)
    summary = {"ours": {"mean": 0.4}, "global": {"mean": 1.0}, "deformation": {"mean": 0.5}, "delta": {"mean": 0.8}}
    r = ex.ratio_to_best_baseline(summary)
    assert r["best_baseline"] == "deformation" and r["ratio"] == pytest.approx(0.8)


def test_rigs_regions_and_meshes_of_both_face_models():
    """Every model's rig is SynthFaceDB's first 20 expressions by name, neutral first; the region columns
    are the ones the model has inside its error region; ICT's mesh is its outer skin (no sockets)."""
    from facejax.data.face_models import get_face_model
    sf, ict = get_face_model("synthfaces"), get_face_model("ict")
    np.testing.assert_array_equal(ex.rig_weights(sf), np.eye(24, dtype=np.float32)[:ex.RIG])
    w = ex.rig_weights(ict)
    assert w.shape == (ex.RIG, len(ict.expressions)) and not w[0].any()          # the neutral: no ICT shape
    np.testing.assert_array_equal(w[ex.RIG_EXPRESSIONS.index("kiss")], ict.blendweights("mouthPucker"))
    # the performances map through the same table: a one-hot SynthFaceDB frame is that rig shape
    np.testing.assert_array_equal(np.asarray(ict.from_synthfaces(np.eye(24, dtype=np.float32)[:ex.RIG])), w)
    m = sf.mesh(2000)
    assert ex._labels(sf, m.uv, sf.region("face", m.uv))[1] == ex.REGIONS
    m = ex.character_mesh(ict, 2000)
    assert abs(len(m.uv) - 2000) < 200 and ict.region("skin", m.uv).all()
    region = ict.region(ex.ERROR_REGION["ict"], m.uv)
    labels, names = ex._labels(ict, m.uv, region)
    assert names == ("skin", "eyes") and (labels[region] == 1).any()            # no brows; the socket cut away
    with pytest.raises(ValueError, match="face_model must be one of"):
        ex.make_data(ex.Config(face_model="flame"))


# ------------------------------------------------------------------------------------- a tiny run

TINY = ex.Config(face_model="synthfaces", resolution=2000, sources=2, targets=1, patches=20, rings=2, perf_frames=4,
                 perf_kind="keyframes", ablations=(), figure_px=160)


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    """run() without protocol B, then protocol B on the first target's 16 training shapes."""
    out = tmp_path_factory.mktemp("retargeting_tiny")
    res = ex.run(TINY, out, performances=False)
    data = ex.make_data(TINY)
    train, _ = ex.ev.leave_out_split(ex.RIG, TINY.n_out, TINY.seed)
    rig16 = data._replace(S=data.S[:, train], T=data.T[:, train])
    layout = ex._layout(data, TINY, TINY.patches, TINY.rings)
    pb = ex.run_performances(rig16, TINY, layout, [0, 1], [0])
    pb["ratio"] = ex.ratio_to_best_baseline(pb["summary"])
    return out, res, pb, (data, train, layout)


# covered fast: tests/retarget/ (test_pipeline.py, test_alm.py, test_patch_fit.py, test_evaluation.py) and the
# helper tests above
@pytest.mark.slow
def test_tiny_run_tables_and_files(tiny):
    out, res, pb, _ = tiny
    saved = json.loads((out / "results.json").read_text())
    assert saved["config"]["sources"] == 2 and saved["config"]["patches_actual"] <= 20
    assert "performances" not in saved
    for summary in (saved["leave_out"]["summary"], pb["summary"]):
        assert set(summary) == set(ALL)
        for m in ALL:
            s = summary[m]
            assert np.isfinite([s["mean"], s["p95"], s["max"]]).all(), (m, s)
            assert 0 <= s["mean"] <= s["max"] and s["p95"] <= s["max"]
            assert set(s["regions"]) <= set(ex.REGIONS) and "skin" in s["regions"]
    lo = saved["leave_out"]
    # one split per target: 2 pairs, each with the 4 held-out expressions; cross-source spread exists
    assert len(lo["pairs"]) == 2 and all(len(p["held_out"]) == TINY.n_out for p in lo["pairs"])
    assert all(np.isfinite(lo["spread"][m]) for m in ex.METHODS) and lo["spread"][ex.REFERENCE] == 0.0
    # the pooled mean is the mean of the (equal-sized) per-pair means
    for m in ALL:
        assert lo["summary"][m]["mean"] == pytest.approx(np.mean([p[m] for p in lo["pairs"]]), rel=1e-5)
    r = lo["ratio"]
    assert r["ratio"] == pytest.approx(lo["summary"]["ours"]["mean"] / min(lo["summary"][b]["mean"]
                                                                          for b in ex.BASELINES))
    assert len(pb["pairs"]) == 2 and all(np.isfinite(pb["summary"][m]["jitter"]) for m in ALL)
    # the Markdown: one row per method in each protocol's table, one per held-out expression
    md = (out / "results.md").read_text()
    assert "### (b)" not in md
    a = md.split("### (a)")[1]
    b = ex.tables({**res, "performances": pb}).split("### (b)")[1].split("###")[0]
    for m in ALL:
        assert a.split("Per held-out")[0].count(f"| {ex.LABELS[m]} |") == 1 and b.count(f"| {ex.LABELS[m]} |") == 1
    for name in lo["per_expression"]:
        assert f"| {name} | 2 |" in a                           # both sources hold out the target's split
    import matplotlib.image as mpimg
    for name in ("heatmap.png", "strip.png"):
        img = mpimg.imread(out / name)
        assert img.ndim == 3 and img.shape[1] > 3 * img.shape[0]                 # panels side by side
        assert len(np.unique((img[..., :3] * 255).astype(np.uint8).reshape(-1, 3), axis=0)) > 200


@pytest.mark.slow     # the tiny run: see test_tiny_run_tables_and_files
def test_tiny_run_against_exact_answers(tiny):
    _, res, pb, _ = tiny
    lo = res["leave_out"]
    # ours on training shapes (with noise and rigid motion): near the target shapes, far below doing nothing
    assert lo["training"]["ours"] < 0.3 and lo["training"]["ours"] < 0.25 * lo["training"]["neutral"]
    # the source noise (0.1 mm per coordinate) passes straight through delta transfer: for noise n
    # symmetric and independent of the rest a, E|a + n| >= E|n| = 0.1 * E|N(0, I_3)| = 0.16 mm; the
    # patch fit averages it away, so ours copies far less frame-to-frame jitter (the thesis's point that
    # delta transfer copies the source's detail)
    assert pb["summary"]["delta"]["mean"] > 0.14
    assert pb["summary"]["ours"]["jitter"] < 0.5 * pb["summary"]["delta"]["jitter"]


@pytest.mark.slow     # the tiny run: see test_tiny_run_tables_and_files
def test_training_shape_is_exact_without_regularisers(tiny):
    """lam_o = 0 and a vanishing ridge: the source patch fit of a training shape is exact (Eq. 4.10 at lam_o = 0),
    whatever its rigid motion, and the retarget lands close to the target's shape (not exactly: where a
    patch barely moves, or shapes nearly coincide on it, the source fit does not pin the coefficients
    the target needs). References: SynthFaceDB's shapes, independent of the run's numbers."""
    *_, (data, train, layout) = tiny
    src = ex.source_models(data.S[0, train], layout, lam_reg=1e-4, lam_o=0.0)
    tgt = ex.target_models(data.T[0, train], layout, data.faces, ex.skull(data, "target", 0))
    shapes = train[[2, 9]]                                     # two training expressions, with rigid motion
    X, clean = ex.leave_out_frames(data, replace(TINY, noise_mm=0.0), 0, shapes)
    fit = ex.source_fit(src, X, clean, data.rigid_weights, data.region)
    # float32 coordinates of ~100 mm resolve ~1e-3 mm
    assert fit["recon_mm"] < 1e-3 and fit["fit_rms_mm"] < 1e-2 and fit["disagreement_mm"] < 1e-2, fit
    # the thesis weights regularise: the same fit is then no longer exact
    thesis = ex.source_fit(ex.source_models(data.S[0, train], layout), X, clean, data.rigid_weights, data.region)
    assert thesis["recon_mm"] > 10 * fit["recon_mm"] + 0.01, thesis
    Y, _ = ex.retarget_methods(src, tgt, None, X, data.rigid_weights, ("ours_local", "ours", "delta"))
    err = {m: ex.region_errors(Y[m], data.T[0, shapes], data.region).mean() for m in Y}
    assert err["ours_local"] < 0.05 and err["ours"] < 0.1, err   # the ALM adds its own fit residual
    assert err["ours_local"] < 0.2 * err["delta"], err


@pytest.mark.slow     # the tiny run: see test_tiny_run_tables_and_files
def test_target_rig_fit_is_a_best_case(tiny):
    """The target retargeted onto itself from its held-out shapes (a perfect source: no noise, no
    motion, no source/target mismatch) does better than the actual retargets from other sources, and
    its rig explains most of the held-out motion (far below doing nothing)."""
    out, res, _, _ = tiny
    lo = res["leave_out"]
    f = lo["target_rig_fit"]
    assert set(f["per_expression"]) == set(lo["per_expression"])
    assert f["thesis"]["ours_local"] < lo["summary"]["ours_local"]["mean"]
    assert f["thesis"]["ours"] < lo["summary"]["ours"]["mean"]
    assert 0 < f["least_squares"] < 0.8 * lo["summary"][ex.REFERENCE]["mean"]
    assert f"{f['least_squares']:.3f} mm as plain per-patch least squares" in (out / "results.md").read_text()
