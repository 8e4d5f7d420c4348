"""experiments/shape_transformer.py on the ICT-FaceKit model, tiny preset (a 12-identity ICT database, 54
shapes each): the reconstruction table, the topology section and disentangled retargeting, no figures. The
baseline columns are recomputed here independently of the experiment's code; the topology section's
ground truth (the face model at other UV points) is checked against the database's own vertices.
SynthFaceDB's end-to-end run is tests/test_experiment_shape_transformer.py. Slow (minutes: compiling two
Shape Transformers and four baselines), so run by `make test-slow`; the budget test is quick."""

import json
import pickle
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from experiments import shape_transformer as exp
from facejax.models import shape_transformer as st
from facejax.models import shape_transformer_apps as apps

sys.path.insert(0, str(Path(__file__).resolve().parent))
from test_experiment_shape_transformer import check_pca_against_an_independent_svd  # noqa: E402

SECTIONS = ["reconstruction", "topology", "disentangled"]
slow = pytest.mark.slow


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    mp = pytest.MonkeyPatch()
    mp.setenv("FACEJAX_CACHE", str(tmp_path_factory.mktemp("cache")))    # the tiny database, not ~/.cache's
    out = tmp_path_factory.mktemp("st_ict")
    cfg = replace(exp.Config(**exp.PRESETS["tiny"]), face_model="ict", figures=False)
    res = exp.run(cfg, out, progress=False, sections=SECTIONS)
    yield cfg, out, res, exp.load_data(cfg, progress=False)
    mp.undo()


@slow
def test_results_say_ict_and_its_54_shapes(run):
    cfg, out, res, data = run
    saved = json.loads((out / "results.json").read_text())
    assert saved["face_model"] == "ict" and saved["expressions"] == 54
    assert data.db.verts.shape[1] == 54 and data.train_b.shape[1] == 54
    assert saved["training_shapes"] == len(data.db.train) * 54
    assert "ICT-FaceKit" in (out / "results.md").read_text()
    assert set(saved["stage_seconds"]) >= {"load_data", "train_st", "reconstruction_with_baselines", "topology"}


@slow
def test_pca_baseline_matches_an_independent_svd(run):
    cfg, out, res, data = run
    check_pca_against_an_independent_svd(res, data, cfg)


@slow
def test_topologies_are_the_models_meshes_and_the_training_error_is_the_librarys(run):
    cfg, out, res, data = run
    top = res["topology"]
    rec = pickle.loads((out / "params_st.pkl").read_bytes())
    mcfg = st.Config(**rec["config"])
    idx = exp._eval_idx(data, cfg)[:cfg.topology_shapes]
    errs = [np.linalg.norm(np.asarray(apps.reconstruct(rec["params"], mcfg, data.canonical, data.val_shapes[k]))
                           - data.val_shapes[k], axis=-1).mean() for k in idx]
    np.testing.assert_allclose(top["training_topology_5k"]["mean"], np.mean(errs), rtol=1e-4)
    for name, spec in exp.MESH_TOPOLOGIES_TINY.items():
        assert top[name]["vertices"] == len(data.fm.mesh(spec).uv)
        np.testing.assert_allclose(top[name]["ratio"], top[name]["mean"] / top["training_topology_5k"]["mean"],
                                   rtol=1e-6)
        # a point of the surface lies within a triangle of the decimated training mesh: its 3-D embedding
        # is off by less than the longest training edge (a wrong identity or UV mix-up is off by cm)
        v = np.asarray(data.db.verts[data.db.train[0], 0], np.float64)
        f = np.asarray(data.db.faces)
        longest = np.linalg.norm(v[f] - v[np.roll(f, 1, 1)], axis=-1).max()
        assert top[name]["embedding_residual_max"] < longest
        assert top[name]["embedding_residual_mean"] < 0.25 * longest


@slow
def test_ground_truth_at_the_training_uvs_is_the_database_and_embeds_onto_itself(run):
    cfg, out, res, data = run
    k = int(exp._eval_idx(data, cfg)[0])
    gt = exp.surfaces(data, data.val_ids[k], data.db.uv, exp._val_b(data, k))[0]
    # the database stores the same model evaluation: equal up to float32 rounding of mm coordinates
    np.testing.assert_allclose(gt, data.val_shapes[k], atol=1e-3)
    emb, residual = exp.embed_topology(data, data.db.uv)
    assert residual["embedding_residual_max"] < 1e-3
    np.testing.assert_allclose(np.asarray(exp.resample.embedded_points(emb, data.canonical)), data.canonical,
                               atol=1e-3)


@slow
def test_disentangled_delta_transfer_baseline_recomputed(run):
    cfg, out, res, data = run
    d = res["disentangled"]
    db = data.db
    assert d["identities"] == cfg.topology_shapes and d["train"]["steps"] == cfg.disentangled_steps
    train = np.asarray(db.verts[db.train], np.float64).mean(0)          # mean identity, (54, V, 3)
    errs = []
    for i in np.asarray(db.validation)[:d["identities"]]:
        v = np.asarray(db.verts[i], np.float64)
        errs.append(np.linalg.norm(v[0] + train[1:] - train[0] - v[1:], axis=-1).mean())
    np.testing.assert_allclose(d["static_expressions"]["delta_transfer"], np.mean(errs), rtol=1e-3)
    assert np.isfinite(d["static_expressions"]["shape_transformer"])
    assert np.isfinite(d["expression_mixes"]["shape_transformer"])


def test_budget_scales_every_training_run_and_refuses_nonsense():
    cfg = exp.Config(**exp.PRESETS["cpu"])
    half = exp.scale_budget(cfg, 0.5)
    for k in ("steps", "baseline_steps", "disentangled_steps"):
        assert getattr(half, k) == round(getattr(cfg, k) / 2), k
    assert half.implicit_fit_steps == cfg.implicit_fit_steps and half.projection_steps == cfg.projection_steps
    for bad in (0.0, -1.0, float("nan")):
        with pytest.raises(ValueError, match="budget"):
            exp.scale_budget(cfg, bad)


def test_gpu_script_refuses_a_machine_without_a_gpu(tmp_path):
    """The single-GPU script checks for a GPU before any work (on a GPU machine it would run 12 minutes)."""
    import os
    import subprocess
    import sys

    import jax
    if jax.default_backend() == "gpu":
        pytest.skip("a GPU is present: the script would run the whole experiment")
    root = Path(__file__).resolve().parents[1]
    r = subprocess.run([str(root / "experiments/gpu/shape_transformer_ict.sh"), str(tmp_path / "out")],
                       capture_output=True, text=True, env={**os.environ, "PY": sys.executable}, timeout=120)
    assert r.returncode != 0 and "not on a GPU" in r.stderr
    assert not (tmp_path / "out").exists()
