"""experiments/shape_transformer.py end to end on the tiny preset (a 12-identity database, a 30-step model).

Slow (about 4 min on 2 cores, mostly compiling four baselines, two Shape Transformers and every section):
run by `make test-slow`. The default suite covers the model, the applications and the protocol runner."""

import json
from dataclasses import replace

import numpy as np
import pytest

from experiments import shape_transformer as exp
from facejax.models import shape_transformer as st
from facejax.models import shape_transformer_apps as apps


pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    out = tmp_path_factory.mktemp("st")
    cfg = exp.Config(**exp.PRESETS["tiny"], face_model="synthfaces")      # ICT: test_..._ict.py
    res = exp.run(cfg, out, progress=False)
    return cfg, out, res


def test_writes_tables_figures_and_json(run):
    cfg, out, res = run
    for f in ("results.json", "results.md", "st_topologies.png", "st_applications.png", "st_curves.png",
              "params_st.pkl", "baselines.pkl"):
        assert (out / f).exists(), f
    assert json.loads((out / "results.json").read_text())["reconstruction"]["n_shapes"] == cfg.eval_shapes
    md = (out / "results.md").read_text()
    assert "Topology independence" in md and "0.768" in md


def check_pca_against_an_independent_svd(res, data, cfg):
    """The PCA column against a float64 SVD of the training shapes (the library's is float32: well inside
    1e-3 relative at these sizes); the learned models' columns finite. Shared with the ICT tests."""
    train = data.canonical + data.train_offsets
    flat = train.reshape(len(train), -1).astype(np.float64)
    mean = flat.mean(0)
    _, _, vt = np.linalg.svd(flat - mean, full_matrices=False)
    basis = vt[:cfg.width]
    gt = data.val_shapes[exp._eval_idx(data, cfg)].reshape(-1, flat.shape[1]).astype(np.float64)
    rec = (gt - mean) @ basis.T @ basis + mean
    err = np.linalg.norm((rec - gt).reshape(len(gt), -1, 3), axis=-1).mean()
    np.testing.assert_allclose(res["reconstruction"][f"pca_{cfg.width}"]["mean"], err, rtol=1e-3)
    for name in ("mlp_autoencoder", "implicit_mlp", "spiralnet", "shape_transformer"):
        assert np.isfinite(res["reconstruction"][name]["mean"])


def test_pca_baseline_matches_an_independent_svd(run):
    cfg, out, res = run
    check_pca_against_an_independent_svd(res, exp.load_data(cfg, progress=False), cfg)


def test_training_topology_error_matches_the_library_reconstruction(run):
    cfg, out, res = run
    data = exp.load_data(cfg, progress=False)
    import pickle
    rec = pickle.loads((out / "params_st.pkl").read_bytes())
    mcfg = st.Config(**rec["config"])
    idx = exp._eval_idx(data, cfg)[:cfg.topology_shapes]
    errs = [np.linalg.norm(np.asarray(apps.reconstruct(rec["params"], mcfg, data.canonical, data.val_shapes[k]))
                           - data.val_shapes[k], axis=-1).mean() for k in idx]
    top = res["topology"]
    np.testing.assert_allclose(top["training_topology_5k"]["mean"], np.mean(errs), rtol=1e-4)
    for name, v in top.items():
        if isinstance(v, dict) and name != "training_topology_5k":
            assert v["vertices"] != data.canonical.shape[0] and np.isfinite(v["mean"])
            np.testing.assert_allclose(v["ratio"], v["mean"] / top["training_topology_5k"]["mean"], rtol=1e-6)


def test_sections_report_every_setting(run):
    cfg, out, res = run
    v = res["vertices"]
    assert set(res["context"]) == {"50", "100", "250", "500", "1000", "2500", str(v)}
    assert set(res["radius"]) - {"k"} == {"10", "20", "35", "50", "75", "100", "150", "200"}
    assert res["radius"]["k"] >= 16
    assert {"random_100", "markers_160"} <= set(res["sparse"])
    assert res["completion"] and all(c["vertices_removed"] >= 10 for c in res["completion"].values())
    assert set(res["projection"]) == {"global", "per_region", "per_vertex", "encoder_only"}


def test_disentangled_section_and_its_delta_transfer_baseline(run):
    cfg, out, res = run
    d = res["disentangled"]
    assert d["identities"] == cfg.topology_shapes and d["train"]["steps"] == cfg.disentangled_steps
    data = exp.load_data(cfg, progress=False)
    db = data.db
    train = np.asarray(db.verts[db.train], np.float64).mean(0)          # mean identity, (24, V, 3)
    errs = []
    for i in np.asarray(db.validation)[:d["identities"]]:
        v = np.asarray(db.verts[i], np.float64)
        pred = v[0] + train[1:] - train[0]
        errs.append(np.linalg.norm(pred - v[1:], axis=-1).mean())
    np.testing.assert_allclose(d["static_expressions"]["delta_transfer"], np.mean(errs), rtol=1e-3)
    assert np.isfinite(d["static_expressions"]["shape_transformer"])
    assert np.isfinite(d["expression_mixes"]["shape_transformer"])
