"""experiments/shape_transformer_protocols.py end to end on tiny fake COMA, DFAUST and MANO folders.

Each fake dataset is written in its published layout (trimesh PLY, h5py HDF5) in metres: a 42-vertex
curved patch deformed by a Gaussian bump at a random place (nonlinear in its parameters, so PCA cannot
represent it exactly) plus a smooth bend, about 10 mm. The references are worked out here from what was
written: the protocol's split by its stated rule, the canonical shape, and PCA by numpy's SVD.
"""

from __future__ import annotations

import json
import pickle

import h5py
import jax
import numpy as np
import pytest
import trimesh
from jax.experimental.compilation_cache import compilation_cache

from experiments import shape_transformer_protocols as ex
from facejax.data import formats as F

# covered fast: tests/data/test_shape_protocols.py (the splits, the mm metric), test_train.py (resuming)
pytestmark = pytest.mark.slow

NX, NY = 6, 7
V = NX * NY
WIDTH = 16
STEPS = 6
_gx, _gy = np.meshgrid(np.linspace(-0.05, 0.05, NX), np.linspace(-0.06, 0.06, NY), indexing="ij")
GRID = np.stack([_gx.ravel(), _gy.ravel(), 0.02 * np.cos(_gx.ravel() * 20)], -1)     # metres
FACES = np.array([f for i in range(NX - 1) for j in range(NY - 1)
                  for f in ([i * NY + j, (i + 1) * NY + j, i * NY + j + 1],
                            [(i + 1) * NY + j, (i + 1) * NY + j + 1, i * NY + j + 1])], np.int32)


@pytest.fixture(scope="module", autouse=True)
def shared_compilations(tmp_path_factory):
    """A persistent compilation cache for this module: the three datasets share V, batch and width, so
    their training steps and evaluations compile to the same programs, and only the first run pays for
    XLA (~30 s on 2 busy cores, most of this file's time). The previous settings are restored."""
    names = ("jax_compilation_cache_dir", "jax_persistent_cache_min_compile_time_secs",
             "jax_persistent_cache_min_entry_size_bytes")
    old = {n: getattr(jax.config, n) for n in names}
    for n, v in zip(names, (str(tmp_path_factory.mktemp("xla_cache")), 0.0, 0)):
        jax.config.update(n, v)
    compilation_cache.reset_cache()
    yield
    for n, v in old.items():
        jax.config.update(n, v)
    compilation_cache.reset_cache()


def shape(seed: int) -> np.ndarray:
    """(V, 3) metres: the patch, a random bump (5-15 mm, along z) and a random bend (up to 5 mm)."""
    rng = np.random.default_rng(seed)
    centre = rng.uniform([-0.04, -0.05], [0.04, 0.05])
    bump = rng.uniform(0.005, 0.015) * np.exp(-np.sum((GRID[:, :2] - centre) ** 2, -1) / 0.02 ** 2)
    bend = rng.uniform(-1, 1) * 2.0 * GRID[:, 0] ** 2 + rng.uniform(-0.005, 0.005) * GRID[:, 1] / 0.06
    out = GRID.copy()
    out[:, 2] += bump + bend
    out[:, 0] += 0.1 * bend
    return out


def write_ply(path, verts):
    path.parent.mkdir(parents=True, exist_ok=True)
    mesh = trimesh.Trimesh(np.asarray(verts, np.float32), FACES, process=False)
    path.write_bytes(mesh.export(file_type="ply", encoding="binary"))


def run(dataset, root, out, *extra):
    return ex.main(["--dataset", dataset, "--path", str(root), "--out", str(out), "--steps", str(STEPS),
                    "--batch", "2", "--width", str(WIDTH), "--n-vertices", str(V), "--lr", "1e-3",
                    "--eval-batch", "4", "--no-progress", *extra])


def pca_reference(train, shapes, k):
    """Table 3.1 statistics of a k-component PCA (numpy SVD of the centred training data) on ``shapes``."""
    train, shapes = np.asarray(train, np.float64), np.asarray(shapes, np.float64)
    mean = train.mean(0)
    _, _, vt = np.linalg.svd((train - mean).reshape(len(train), -1), full_matrices=False)
    c = vt[:k]
    x = (shapes - mean).reshape(len(shapes), -1)
    rec = mean + (x @ c.T @ c).reshape(shapes.shape)
    e = np.linalg.norm(rec - shapes, axis=-1).ravel()
    return {"mean": e.mean(), "std": e.std(ddof=1), "median": np.sort(e)[(e.size - 1) // 2]}


def check_common(res, out, train_mm, evals, canonical_mm):
    """Files, PCA against the SVD reference, mm-scale errors, the normaliser of the cached model."""
    assert (out / "results.json").exists() and (out / "params.pkl").exists()
    assert json.loads((out / "results.json").read_text())["errors"] == res["errors"]
    md = (out / "results.md").read_text()
    assert "| split | shapes | ours mean ± std" in md and f"{res['model']['n_params']:,} parameters" in md
    assert any(p.name.startswith("step_") for p in (out / "run").iterdir())      # checkpoints to resume from
    k = min(WIDTH, len(train_mm) - 1)
    assert res["pca_components"] == k
    for name, gt in evals.items():
        e = res["errors"][name]
        assert e["n_shapes"] == len(gt)
        ref = pca_reference(train_mm, gt, k)
        for stat in ("mean", "std", "median"):
            # float32 projection of coordinates of ~50 mm: ~1e-5 mm rounding per vertex
            assert e["pca"][stat] == pytest.approx(ref[stat], rel=1e-3, abs=1e-3), (name, stat)
        # millimetres: the fake deformations are ~10 mm, so errors in metres (~1e-2) or after a x1000
        # slip (~1e4) fall outside the band below
        scale = np.linalg.norm(gt - canonical_mm, axis=-1).mean()
        ours = e["shape_transformer"]
        assert all(np.isfinite(ours[s]) for s in ("mean", "std", "median"))
        assert 0.05 * scale < ours["mean"] < 5 * scale
    assert 0.01 < res["errors"]["train"]["pca"]["mean"] < 10.0    # the bump is not linear: PCA misses some
    norm = pickle.loads((out / "params.pkl").read_bytes())["params"]["norm"]
    c = np.asarray(canonical_mm, np.float64)
    np.testing.assert_allclose(norm["centre"], c.mean(0), rtol=1e-5, atol=1e-4)
    np.testing.assert_allclose(float(norm["radius"]), np.sqrt(np.mean(np.sum((c - c.mean(0)) ** 2, -1))),
                               rtol=1e-5)
    np.testing.assert_allclose(float(norm["offset_scale"]), np.sqrt(np.mean((train_mm - c) ** 2)), rtol=1e-4)
    assert res["model"]["width"] == res["model"]["code"] == WIDTH and res["model"]["steps"] == STEPS
    assert res["model"]["train_seconds"] > 0 and res["model"]["n_params"] > 0


def test_coma(tmp_path):
    root = tmp_path / "coma"
    value = {}
    k = 0
    for subject in ("FaceTalk_B", "FaceTalk_A"):
        for expression, frames in (("mouth_up", 8), ("bareteeth", 7)):
            for frame in range(1, frames + 1):
                rel = f"{subject}/{expression}/{expression}.{frame:06d}.ply"
                value[rel] = shape(k)
                write_ply(root / rel, value[rel])
                k += 1
    res = run("coma", root, tmp_path / "out")
    listing = sorted(str(p.relative_to(root)) for p in root.glob("*/*/*.ply"))
    test = [r for i, r in enumerate(listing) if i % 100 < 10]         # the SpiralNet++ rule
    train = [r for i, r in enumerate(listing) if i % 100 >= 10]
    assert res["split_sizes"] == {"train": 20, "val": 0, "test": 10}
    assert set(res["errors"]) == {"train", "test"}
    train_mm = np.stack([value[r] for r in train]) * 1000.0
    test_mm = np.stack([value[r] for r in test]) * 1000.0
    check_common(res, tmp_path / "out", train_mm, {"train": train_mm, "test": test_mm}, train_mm.mean(0))
    assert res["thesis"]["test"] == {"mean": 0.413, "std": 0.313, "median": 0.323}
    assert "0.413 ± 0.313" in (tmp_path / "out" / "results.md").read_text()


def test_dfaust(tmp_path):
    root = tmp_path / "dfaust"
    root.mkdir()
    seqs = {}
    with h5py.File(root / "registrations_m.hdf5", "w") as m, h5py.File(root / "registrations_f.hdf5", "w") as f:
        for h5 in (m, f):
            h5.create_dataset("faces", data=FACES)
        for k in range(10):
            subject = ("50002", "50004", "50007")[k % 3]
            name = f"{subject}_move_{k:02d}"
            frames = 2 + k % 3
            seqs[name] = np.stack([shape(100 * k + t) for t in range(frames)])              # (T, V, 3) m
            (f if subject == "50004" else m).create_dataset(name, data=seqs[name].transpose(1, 2, 0))
    res = run("dfaust", root, tmp_path / "out")
    names = sorted(seqs)
    perm = [names[i] for i in np.random.default_rng(0).permutation(len(names))]   # the documented rule
    parts = [sorted(perm[:8]), sorted(perm[8:9]), sorted(perm[9:])]
    frames = [np.concatenate([seqs[n] for n in p]) * 1000.0 for p in parts]
    assert res["split_sizes"] == {"train": len(frames[0]), "val": len(frames[1]), "test": len(frames[2]),
                                  "sequences": {"train": 8, "val": 1, "test": 1}}
    rest = {}
    for n in parts[0]:                                                  # first training sequence per subject
        rest.setdefault(n.split("_")[0], seqs[n][0] * 1000.0)
    canonical = np.mean([rest[s] for s in sorted(rest)], 0)
    # the rest-shape mean differs from the mean of all training frames, so the check below can tell them apart
    assert np.abs(canonical - frames[0].mean(0)).max() > 0.5
    check_common(res, tmp_path / "out", frames[0], dict(zip(("train", "val", "test"), frames)), canonical)
    assert res["thesis"]["train"]["mean"] == 4.58 and res["thesis"]["val"]["mean"] == 5.31


def test_mano_and_reuse(tmp_path):
    folder = tmp_path / "mano" / F.MANO_FOLDER
    value = {}
    for i in range(24):
        value[f"{i:02d}_01r"] = shape(1000 + i)
        write_ply(folder / f"{i:02d}_01r.ply", value[f"{i:02d}_01r"])
    for i in range(3):
        write_ply(folder / f"{i:02d}_01l.ply", shape(2000 + i) * [-1, 1, 1])   # left hands: not used
    out = tmp_path / "out"
    res = run("mano", tmp_path / "mano", out, "--n-val", "4", "--seed", "3")
    names = sorted(value)
    val = sorted(np.random.default_rng(3).permutation(24)[:4])           # the documented rule
    train_mm = np.stack([value[n] for i, n in enumerate(names) if i not in val]) * 1000.0
    val_mm = np.stack([value[names[i]] for i in val]) * 1000.0
    assert res["split_sizes"] == {"train": 20, "val": 4, "test": 0}
    assert set(res["errors"]) == {"train", "val"}
    check_common(res, out, train_mm, {"train": train_mm, "val": val_mm}, train_mm.mean(0))
    assert res["thesis"]["val"]["mean"] == 2.657
    # --reuse loads the cached model: no training (same seconds), the same errors
    again = run("mano", tmp_path / "mano", out, "--n-val", "4", "--seed", "3", "--reuse", "--train-shapes", "5")
    assert again["model"]["train_seconds"] == res["model"]["train_seconds"]
    assert again["errors"]["val"] == res["errors"]["val"] and again["errors"]["train"]["n_shapes"] == 5
    # without --reuse (and a longer run) training resumes from the checkpoint of the first run in OUT/run
    longer = run("mano", tmp_path / "mano", out, "--n-val", "4", "--seed", "3", "--steps", str(STEPS + 2))
    assert longer["model"]["steps"] == STEPS + 2
    logged = [json.loads(line)["step"] for line in (out / "run" / "metrics.jsonl").read_text().splitlines()]
    assert logged == list(range(1, STEPS + 3))                   # steps 1..6 once, then only 7 and 8
    with pytest.raises(ValueError, match="drop --reuse"):
        run("mano", tmp_path / "mano", out, "--n-val", "4", "--seed", "3", "--reuse", "--width", "8")
