"""experiments/sdfm.py on a tiny SynthFaceDB (600 vertices, 10 identities) and on a fake FaceWarehouse
folder: the harness's baseline columns are checked against independent computations from the generator,
and the FaceWarehouse protocol runs end to end from the command line."""

import json
import sys
from dataclasses import replace
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from experiments import sdfm as ex
from facejax.data import synthfaces as sf
from facejax.data.synthfaces import database as sdb

sys.path.insert(0, str(Path(__file__).resolve().parent))
from models.test_facewarehouse import TESTERS, fake_identities  # noqa: E402

TINY = ex.Config(face_model="synthfaces", database=sdb.DatabaseConfig(n_identities=10, n_validation=3, resolution=600,
                                             n_performance_subjects=3, n_sequences=6, frames=(20, 30)),
                 steps=40, dims=(4,), frame_stride=5, eval_frames=3, code_steps=10, retarget_targets=1,
                 landmark_steps=20, landmark_samples=8, sr_identities=2, sr_res=64, sr_steps=3, sr_mesh=600)


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    mp = pytest.MonkeyPatch()
    mp.setenv("FACEJAX_CACHE", str(tmp_path_factory.mktemp("cache")))
    out = tmp_path_factory.mktemp("sdfm")
    res = ex.run(TINY, out, progress=False)
    data = ex.load_data(TINY, progress=False)
    yield res, out, data
    mp.undo()


@pytest.mark.slow   # the module's end-to-end run (about 3 min): make test-slow
def test_outputs_written(run):
    res, out, _ = run
    assert json.loads((out / "results.json").read_text())["vertices"] == res["vertices"]
    md = (out / "results.md").read_text()
    for head in ("(a) held-out identities", "(b) held-out performance frames", "(c) retargeting", "(d) extrapolation",
                 "(e) landmark-driven capture", "(f) albedo super-resolution"):
        assert head in md
    sr = res["albedo_sr"]["scores"]
    assert set(sr) == {"bilinear", "sr_l1_perceptual", "sr_l1_perceptual_adversarial"}
    assert all(0 < v["face_box"]["ssim"] <= 1 and v["face_box"]["psnr_db"] > 10 for v in sr.values())
    for png in ("identities.png", "expression_strip.png", "retarget_strip.png", "pca.png", "extrapolation.png",
                "albedo_sr.png"):
        assert (out / png).stat().st_size > 1000


@pytest.mark.slow   # the module's end-to-end run (about 3 min): make test-slow
def test_pca_column_matches_an_svd(run):
    res, _, data = run
    db = data.db
    tr = np.asarray(db.verts[data.train, 0], np.float64)
    va = np.asarray(db.verts[data.val, 0], np.float64)
    m = tr.mean(0)
    _, _, vt = np.linalg.svd((tr - m).reshape(len(tr), -1), full_matrices=False)
    y = (va - m).reshape(len(va), -1)
    rec = (y @ vt[:4].T) @ vt[:4]
    want = np.linalg.norm((y - rec).reshape(va.shape), axis=-1).mean()
    row = next(r for r in res["pca"]["table"] if r["dim"] == 4)
    assert row["pca_mm"] == pytest.approx(want, rel=1e-4)
    assert row["nonlinear_mm"] > 0 and row["gain"] == pytest.approx(1 - row["nonlinear_mm"] / row["pca_mm"])


@pytest.mark.slow   # the module's end-to-end run (about 3 min): make test-slow
def test_linear_and_transfer_baselines_match_the_generator(run):
    """(b)'s linear column: an unconstrained delta-blendshape least-squares fit (the affine fit in another
    form); (c)'s delta transfer and target-neutral rows: recomputed from the generator's truth."""
    res, _, data = run
    db = data.db
    lin, delta, neutral = [], [], []
    t = data.val[0]
    for k, s in data.heldout:
        w = db.sequence(k)["weights"]
        idx = np.linspace(0, len(w) - 1, min(TINY.eval_frames, len(w))).round().astype(int)
        one = lambda i: jax.tree.map(lambda a: jnp.asarray(a[i])[None], db.identities)   # noqa: E731
        X = np.asarray(sf.faces_for(one(s), jnp.asarray(db.uv), jnp.asarray(w[idx])))[0].astype(np.float64)
        G = np.asarray(sf.faces_for(one(t), jnp.asarray(db.uv), jnp.asarray(w[idx])))[0].astype(np.float64)
        S = np.asarray(db.verts[s], np.float64)
        D = (S[1:] - S[0]).reshape(len(S) - 1, -1).T
        for x, g in zip(X, G):
            c = np.linalg.lstsq(D, (x - S[0]).ravel(), rcond=None)[0]
            lin.append(np.linalg.norm((D @ c).reshape(-1, 3) + S[0] - x, axis=-1).mean())
            T0 = np.asarray(db.verts[t, 0], np.float64)
            delta.append(np.linalg.norm(T0 + x - S[0] - g, axis=-1).mean())
            neutral.append(np.linalg.norm(T0 - g, axis=-1).mean())
    assert res["dynamic"]["linear"]["mean_mm"] == pytest.approx(np.mean(lin), rel=1e-3, abs=1e-4)
    assert res["retarget"]["delta_transfer"]["mean_mm"] == pytest.approx(np.mean(delta), rel=1e-3)
    assert res["retarget"]["target_neutral"]["mean_mm"] == pytest.approx(np.mean(neutral), rel=1e-3)


@pytest.mark.slow   # the module's end-to-end run (about 3 min): make test-slow
def test_extrapolation_linear_column_is_exact_inside_the_rig(run):
    """At weights 0 and 1 the identity's own linear blendshapes are the truth (error 0); beyond, the
    generator saturates (soft clip) and the linear model does not."""
    res, _, _ = run
    for e, s in res["extrapolation"]["sweep"].items():
        w = np.asarray(s["weights"])
        lin = np.asarray(s["linear"])
        assert lin[np.isclose(w, 0.0)][0] < 1e-3 and lin[np.isclose(w, 1.0)][0] < 1e-3, e
        assert lin[np.isclose(w, 2.0)][0] > 0.05, e


def test_facewarehouse_cli_on_a_fake_folder(tmp_path):
    from facejax.data import formats
    verts, faces = fake_identities()
    root = tmp_path / "fw"
    for i, t in enumerate(TESTERS):
        folder = root / f"Tester_{t}" / "Blendshape"
        folder.mkdir(parents=True)
        for j in range(47):
            formats.write_mesh(folder / f"shape_{j}.obj", verts[i, j], faces)
    out = tmp_path / "out"
    res = ex.main(["--dataset", "facewarehouse", "--path", str(root), "--steps", "150", "--n-train", "6",
                   "--out", str(out)])
    assert (out / "results.md").exists() and res["n_train"] == 6
    order = np.argsort(TESTERS)
    test = verts[order][6:]
    # doing nothing useful: every test mesh predicted by the mean training mesh of its expression
    mean_expr = verts[order][:6].mean(0)
    base = np.mean([np.linalg.norm(mean_expr - m, axis=-1).mean() for m in test])
    assert res["facewarehouse"]["meshes"] == 2 * 47
    assert res["facewarehouse"]["mean_mm"] < base
