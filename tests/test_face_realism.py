"""The realism experiment (experiments/face_realism.py): per-image sampling, the same draws for both models,
the render cache, labels inside the image, one tiny end-to-end run, and (slow) the default figure.

Tests that render or run dlib skip with the reason when the dlib peer is unavailable; none pins a value the
experiment itself produced."""

import json
from pathlib import Path

import numpy as np
import pytest

from experiments import dlib_peer as dp
from experiments import face_realism as fr

needs_dlib = pytest.mark.skipif(not dp.available(), reason=f"dlib peer: {dp.unavailable_reason()}")


def test_sample_is_a_function_of_seed_and_index_alone():
    a = [fr.sample(3, i) for i in range(20)]
    b = [fr.sample(3, i) for i in reversed(range(20))][::-1]          # another order: the same draws
    assert a == b
    assert fr.sample(3, 7) != fr.sample(4, 7)
    assert len({d.render_seed for d in a}) == len(a)
    k1, k2 = fr.sample(3, 7).key(), fr.sample(3, 7).key()
    np.testing.assert_array_equal(np.asarray(k1), np.asarray(k2))
    assert not np.array_equal(np.asarray(fr.sample(3, 7).key()), np.asarray(fr.sample(3, 8).key()))


def test_draws_follow_the_documented_distribution():
    draws = [fr.sample(0, i) for i in range(400)]
    names = [d.expression for d in draws]
    assert set(names) <= set(fr.EXPRESSIONS)
    assert len(set(names)) > 15                                        # most of the 24 appear
    p_neutral = np.mean([n == "neutral" for n in names])
    assert abs(p_neutral - fr.P_NEUTRAL) < 0.06
    w = np.array([d.weight for d in draws if d.expression != "neutral"])
    assert w.min() >= fr.WEIGHT_RANGE[0] and w.max() <= fr.WEIGHT_RANGE[1]
    assert all(d.weight == 0.0 for d in draws if d.expression == "neutral")
    yaw = np.array([d.yaw_deg for d in draws])
    assert np.abs(yaw).max() <= fr.YAW_DEG and yaw.min() < -25 and yaw.max() > 25
    assert {d.light for d in draws} == {"studio", "outdoor"}
    for d in draws:
        b = d.b24()
        assert b.shape == (24,) and np.count_nonzero(b) == (d.expression != "neutral")
        if d.expression != "neutral":
            assert b[fr.EXPRESSIONS.index(d.expression)] == np.float32(d.weight)


def test_both_models_get_the_same_expression_and_lighting():
    from facejax.data.ict.model import ICT, SYNTHFACES_MAP
    d = next(fr.sample(0, i) for i in range(100) if fr.sample(0, i).expression == "smile")
    np.testing.assert_array_equal(fr.blendweights("synthfaces", d), d.b24())
    b = fr.blendweights("ict", d)
    expect = np.zeros(len(ICT.expressions), np.float32)
    for name, v in SYNTHFACES_MAP["smile"].items():                    # the mapping, by hand
        expect[ICT.expressions.index(name)] = v * d.weight
    np.testing.assert_allclose(b, expect, rtol=1e-6, atol=0)
    neutral = next(fr.sample(0, i) for i in range(100) if fr.sample(0, i).expression == "neutral")
    assert not fr.blendweights("ict", neutral).any() and not fr.blendweights("synthfaces", neutral).any()
    # the lighting depends on the draw only; a turned studio is the studio shifted in azimuth
    e1, e2 = fr.environment(d), fr.environment(d)
    np.testing.assert_array_equal(e1, e2)
    s = next(fr.sample(0, i) for i in range(100) if fr.sample(0, i).light == "studio")
    env = fr.environment(s)
    assert env.shape == (*fr.ENV_SIZE, 3) and np.isfinite(env).all() and env.min() >= 0
    np.testing.assert_allclose(env.sum(), fr.lighting.studio(fr.ENV_SIZE).sum(), rtol=1e-4)


def test_framing_reuses_the_ict_portrait_camera():
    import jax.numpy as jnp

    from facejax.synth import ict_head
    a = fr.camera("ict", 128, 12.5)
    b = ict_head.portrait_camera(128, yaw_deg=12.5)
    np.testing.assert_array_equal(np.asarray(a.K), np.asarray(b.K))
    np.testing.assert_array_equal(np.asarray(a.world_to_camera), np.asarray(b.world_to_camera))
    s = fr.camera("synthfaces", 128, 12.5)
    np.testing.assert_array_equal(np.asarray(s.K), np.asarray(b.K))                  # the same lens
    # both cameras turn round the vertical axis through their target: the same yaw, the same view direction
    fwd = lambda c: np.asarray(jnp.asarray(c.world_to_camera)[2, :3])
    np.testing.assert_allclose(fwd(s), fwd(a), atol=1e-6)


@pytest.mark.parametrize("model", ["synthfaces", "ict"])
def test_labels_lie_inside_the_image_and_the_face_fills_the_documented_fraction(model):
    """At the largest yaws: every label inside the image; the contour jaw differs from the surface jaw,
    more on the far side. Seen from the front the inter-ocular distance spans about 23% of the image
    width (the module docstring's framing, the same for both models), for identities other than those
    the framing was derived from."""
    size = 128
    fm = fr.MODELS[model]
    iods = []
    for k, yaw in enumerate((-fr.YAW_DEG, fr.YAW_DEG, 0.0, 0.0)):
        d = fr.sample(11, k)._replace(yaw_deg=yaw)
        ident = fm.sample_identity(d.key())
        lab = fr.labels(model, ident, fr.blendweights(model, d), fr.camera(model, size, yaw))
        for key in ("surface", "contour"):
            p = lab[key]
            assert p.shape == (68, 2) and np.isfinite(p).all()
            assert (p > 0).all() and (p < size).all(), (yaw, key)
        np.testing.assert_array_equal(lab["surface"][17:], lab["contour"][17:])
        if yaw == 0.0:
            iods.append(np.linalg.norm(lab["contour"][36] - lab["contour"][45]) / size)
            continue
        moved = np.linalg.norm(lab["surface"][:17] - lab["contour"][:17], axis=1) > 1e-9
        # the far side is the subject's right (points 0-7) for a positive yaw (camera towards the subject's left)
        far, near = (slice(0, 8), slice(9, 17)) if yaw > 0 else (slice(9, 17), slice(0, 8))
        assert moved[far].sum() > moved[near].sum(), (yaw, moved)
    assert 0.21 < np.mean(iods) < 0.26, iods


def _fake_item(model, draw, size, spp, irradiance_samples=fr.IRRADIANCE_SAMPLES):
    lm = np.random.default_rng(draw.index).uniform(20, size - 20, (68, 2))
    return {"image": np.full((size, size, 3), draw.index, np.uint8), "surface": lm, "contour": lm + 1,
            "surface_3d": np.zeros((68, 3)), "contour_3d": np.zeros((68, 3)),
            "draw": json.dumps(draw._asdict()), "framing": json.dumps(fr.framing(model)._asdict()), "seconds": 0.5}


def test_cache_resumes_and_redoes_only_what_is_missing_or_stale(tmp_path, monkeypatch):
    made = []

    def fake(model, draw, size, spp, irradiance_samples=fr.IRRADIANCE_SAMPLES):
        made.append((model, draw.index))
        return _fake_item(model, draw, size, spp, irradiance_samples)

    monkeypatch.setattr(fr, "make_image", fake)
    cfg = fr.Config(n=3, size=64, spp=2, seed=5)
    items = fr.ensure_renders(tmp_path, "ict", cfg, progress=False)
    assert made == [("ict", 0), ("ict", 1), ("ict", 2)]
    assert [int(d["image"][0, 0, 0]) for d in items] == [0, 1, 2]
    made.clear()
    again = fr.ensure_renders(tmp_path, "ict", cfg, progress=False)              # all cached
    assert made == []
    for x, y in zip(items, again):
        np.testing.assert_array_equal(x["contour"], y["contour"])
        assert x["draw"] == y["draw"]
    fr.ensure_renders(tmp_path, "ict", cfg._replace(n=5), progress=False)        # a larger run: only the new ones
    assert made == [("ict", 3), ("ict", 4)]
    made.clear()
    fr.cache_path(tmp_path, "ict", cfg, 1).write_bytes(b"truncated")             # unreadable: redone
    p2 = fr.cache_path(tmp_path, "ict", cfg, 2)                                   # stale draw: redone
    z = dict(np.load(p2))
    z["draw"] = np.asarray(json.dumps(fr.sample(99, 2)._asdict()))
    np.savez(p2.with_suffix(""), **z)                                            # np.savez adds .npz
    fr.ensure_renders(tmp_path, "ict", cfg, progress=False)
    assert made == [("ict", 1), ("ict", 2)]
    made.clear()
    fr.ensure_renders(tmp_path, "synthfaces", cfg, progress=False)                # per model
    fr.ensure_renders(tmp_path, "ict", cfg._replace(spp=4), progress=False)        # per render settings
    assert made == [("synthfaces", i) for i in range(3)] + [("ict", i) for i in range(3)]


def test_inner_and_jaw_nme_by_hand():
    gt = np.random.default_rng(0).uniform(30, 90, (2, 68, 2))
    gt[:, 36], gt[:, 45] = (40.0, 50.0), (80.0, 50.0)                             # IOD 40
    pred = gt.copy()
    pred[0, 5] += (0.0, 17.0)                                                     # a jaw point 17 px off
    pred[1, 30] += (12.0, 16.0)                                                   # an inner point 20 px off
    np.testing.assert_allclose(fr.nme_points(pred, gt, fr.JAW), [17 / 17 / 40, 0.0], atol=1e-15)
    np.testing.assert_allclose(fr.nme_points(pred, gt, fr.INNER), [0.0, 20 / 51 / 40], atol=1e-15)
    np.testing.assert_allclose(fr.nme_points(pred, gt), [17 / 68 / 40, 20 / 68 / 40], atol=1e-15)
    pred[1] = np.nan
    assert np.isnan(fr.nme_points(pred, gt, fr.INNER)[1])


def test_cli_rejects_bad_arguments(tmp_path):
    for argv in (["--n", "0"], ["--spp", "0"], ["--size", "8"]):
        with pytest.raises(SystemExit):
            fr.main(argv + ["--out", str(tmp_path)])
    for models in (("flame",), ()):
        with pytest.raises(ValueError, match="models must be"):
            fr.run(tmp_path, models=models, cfg=fr.Config(n=1))
    assert list(tmp_path.iterdir()) == []


def _check_results(res: dict, models) -> None:
    assert set(res) >= {"config", "models", "wall_seconds"}
    assert list(res["models"]) == list(models)
    for m in models:
        r = res["models"][m]
        assert set(r) == set(fr.RESULT_KEYS)
        assert 0.0 <= r["detection_rate"] <= 1.0 and r["n"] == res["config"]["n"]
        for mode in ("detector", "predictor"):
            assert set(r[mode]) == set(fr.NME_KEYS)
            for k in fr.NME_KEYS:
                assert set(r[mode][k]) == {"mean", "median"}
        assert set(r["framing"]) == {"iod_px", "iod_fraction", "face_width_px", "face_width_fraction",
                                     "distance_mm"}


@needs_dlib
def test_tiny_end_to_end_run_writes_results_table_and_figure(tmp_path, monkeypatch):
    """Two ICT renders at 128 px, 2 spp (the SynthFaceDB path is the same code; its first render compiles
    for a minute on 2 cores, so the default figure's slow test covers it)."""
    cfg = fr.Config(n=2, size=128, spp=2, seed=1)
    res = fr.run(tmp_path, models=("ict",), cfg=cfg, progress=False)
    _check_results(res, ("ict",))
    on_disk = json.loads((tmp_path / "results.json").read_text())
    assert on_disk["models"] == json.loads(json.dumps(res["models"]))
    md = (tmp_path / "results.md").read_text()
    assert "| | ict |" in md and "detection rate" in md
    assert (tmp_path / "face_realism.png").stat().st_size > 10_000
    r = res["models"]["ict"]
    assert r["predictor"]["contour"]["mean"] == r["predictor"]["contour"]["mean"]   # predictor mode: not NaN
    # the rerun renders nothing: every image comes from the cache
    monkeypatch.setattr(fr, "make_image", lambda *a, **k: pytest.fail("rendered again"))
    again = fr.run(tmp_path, models=("ict",), cfg=cfg, progress=False)
    assert json.dumps(again["models"]) == json.dumps(res["models"])


@pytest.mark.slow
@needs_dlib
def test_default_figure_ict_looks_more_real_than_synthfaces():
    """The full default run (``python -m experiments.face_realism``; about an hour on 2 cores, reusing the
    cache of an earlier run in out/experiments/face_realism): dlib places the points closer to the contour
    labels on the ICT heads than on SynthFaceDB's."""
    out = Path(__file__).resolve().parents[1] / "out" / "experiments" / "face_realism"
    res = fr.main(["--out", str(out), "--no-progress"])
    _check_results(res, ("synthfaces", "ict"))
    sfdb, ict = res["models"]["synthfaces"], res["models"]["ict"]
    assert ict["detector"]["contour"]["mean"] < sfdb["detector"]["contour"]["mean"]
