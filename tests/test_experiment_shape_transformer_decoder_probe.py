"""experiments/shape_transformer_decoder_probe.py on the tiny preset (a 12-identity database, 12 steps).

Slow (about 1 min on 2 cores, nearly all compilation of two models): run by `make test-slow`, like the
main Shape Transformer experiment's test; the default suite covers the model and the training loop."""

import json

import numpy as np
import pytest

from experiments import shape_transformer_decoder_probe as probe

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def result(tmp_path_factory):
    out = tmp_path_factory.mktemp("st_probe")
    return out, probe.main(["--preset", "tiny", "--out", str(out), "--no-progress"])


def test_writes_both_runs_and_the_references(result):
    out, r = result
    saved = json.loads((out / "results.json").read_text())
    assert saved["steps"] == 12 and saved["code"] == 16
    for run in ("autoencoder", "decoder_pca_codes"):
        assert np.isfinite(saved[run]["val_mm"]) and saved[run]["val_mm"] > 0
        assert len(saved[run]["loss_by_tenth"]) >= 10 and np.all(np.isfinite(saved[run]["loss_by_tenth"]))
    md = (out / "results.md").read_text()
    assert f"{saved['decoder_pca_codes']['val_mm']:.3f}" in md and "PCA-16 codes" in md


def test_pca_reference_is_an_orthogonal_projection(result):
    """The PCA-16 reference reconstructs the held-out offsets better than the mean shape does, and at
    least as well as a random rank-16 projection of the same centred data (it is the optimal rank-16
    affine model of the training set, so on held-out shapes it should beat a random subspace)."""
    _, r = result
    assert r["pca_reconstruction_mm"] < r["mean_shape_mm"]
    from dataclasses import replace
    from experiments import shape_transformer as E
    cfg = replace(E.Config(), **probe.PRESETS["tiny"])
    data = E.load_data(cfg, progress=False)
    val_off = (data.val_shapes[E._eval_idx(data, cfg)] - data.canonical).reshape(-1, data.canonical.size)
    flat = data.train_offsets.reshape(len(data.train_offsets), -1).astype(np.float64)
    mean = flat.mean(0)
    q, _ = np.linalg.qr(np.random.default_rng(0).normal(size=(flat.shape[1], 16)))
    rand = (val_off - mean) @ q @ q.T + mean
    rand_err = np.linalg.norm((rand - val_off).reshape(len(val_off), -1, 3), axis=-1).mean()
    assert r["pca_reconstruction_mm"] < rand_err
