"""Tests for facejax.data.shape_protocols: the COMA, DFAUST and MANO splits and the mm metric.

Fake datasets are written in each published layout (trimesh for PLY, h5py for DFAUST); the
expected splits are worked out in the tests from the stated rules (file listing by ``sorted``
glob, index sets by hand) and every mesh carries its own index in its coordinates, so a mesh in
the wrong split or with the wrong units is caught by value.
"""

from __future__ import annotations

import math
import statistics

import h5py
import numpy as np
import pytest
import trimesh

from facejax.data import formats as F
from facejax.data import shape_protocols as P
from facejax.models.pca import mean_vertex_error

V = 6
FACES = np.array([[0, 1, 2], [2, 3, 4], [4, 5, 0]], np.int32)
BASE = np.arange(V * 3, dtype=np.float64).reshape(V, 3) * 1e-3     # metres


def write_ply(path, verts):
    path.parent.mkdir(parents=True, exist_ok=True)
    mesh = trimesh.Trimesh(np.asarray(verts, np.float32), FACES, process=False)
    path.write_bytes(mesh.export(file_type="ply", encoding="binary"))


# ------------------------------------------------------------------------------------------ COMA

# 250 files. "mouth-up" sorts before "mouth" as a path ('-' < '/') but after it as a folder name,
# so the split must follow the sorted path list, not the loader's folder order.
COMA_LAYOUT = [("FaceTalk_B", "bareteeth", 120), ("FaceTalk_A", "mouth", 60),
               ("FaceTalk_A", "mouth-up", 70)]


@pytest.fixture(scope="module")
def coma(tmp_path_factory):
    root = tmp_path_factory.mktemp("coma")
    value = {}
    k = 0
    for subject, expression, frames in COMA_LAYOUT:
        for frame in range(1, frames + 1):
            rel = f"{subject}/{expression}/{expression}.{frame:06d}.ply"
            value[rel] = BASE + k * 1e-3       # each file offset by its own id (metres)
            write_ply(root / rel, value[rel])
            k += 1
    return root, value


def test_coma_split_rule_on_250_files(coma):
    root, value = coma
    listing = sorted(str(p.relative_to(root)) for p in root.glob("*/*/*.ply"))
    assert len(listing) == 250
    assert listing[0].startswith("FaceTalk_A/mouth-up/")         # the ordering trap is live
    test_idx = set(range(0, 10)) | set(range(100, 110)) | set(range(200, 210))
    split = P.coma_split(F.load_coma(root))
    expect_test = [listing[i][:-4] for i in sorted(test_idx)]
    expect_train = [listing[i][:-4] for i in range(250) if i not in test_idx]
    assert list(split.test_names) == expect_test
    assert list(split.train_names) == expect_train
    assert split.train.shape == (220, V, 3) and split.test.shape == (30, V, 3)
    assert split.val.shape == (0, V, 3) and len(split.val_names) == 0
    ref_test = np.stack([value[n + ".ply"] * 1000.0 for n in expect_test])   # mm
    ref_train = np.stack([value[n + ".ply"] * 1000.0 for n in expect_train])
    np.testing.assert_allclose(split.test, ref_test, rtol=1e-6, atol=1e-4)
    np.testing.assert_allclose(split.train, ref_train, rtol=1e-6, atol=1e-4)
    assert list(split.test_subjects) == [n.split("/")[0] for n in expect_test]
    np.testing.assert_allclose(split.canonical, ref_train.mean(0), rtol=1e-6, atol=1e-4)
    # per-subject neutral: the subject's first file in the sorted list
    assert list(split.rest_subjects) == ["FaceTalk_A", "FaceTalk_B"]
    np.testing.assert_allclose(split.rest[0], value["FaceTalk_A/mouth-up/mouth-up.000001.ply"]
                               * 1000.0, rtol=1e-6, atol=1e-4)
    np.testing.assert_allclose(split.rest[1], value["FaceTalk_B/bareteeth/bareteeth.000001.ply"]
                               * 1000.0, rtol=1e-6, atol=1e-4)
    np.testing.assert_array_equal(split.faces, FACES)


def test_coma_split_ignores_input_order(coma):
    root, _ = coma
    data = F.load_coma(root)
    perm = np.random.default_rng(3).permutation(len(data["paths"]))
    shuffled = {"verts": data["verts"][perm], "faces": data["faces"],
                "subject": data["subject"][perm], "paths": [data["paths"][i] for i in perm]}
    a, b = P.coma_split(data), P.coma_split(shuffled)
    assert list(a.test_names) == list(b.test_names)
    np.testing.assert_array_equal(a.train, b.train)


def test_coma_split_bad_input():
    with pytest.raises(ValueError, match="missing"):
        P.coma_split({"verts": np.zeros((2, V, 3))})
    with pytest.raises(ValueError, match="expected 2 subjects and paths"):
        P.coma_split({"verts": np.zeros((2, V, 3)), "faces": FACES, "subject": ["a"],
                      "paths": ["a/b/c.000001.ply", "a/b/c.000002.ply"]})
    with pytest.raises(ValueError, match="finite"):
        P.coma_split({"verts": np.full((1, V, 3), np.nan), "faces": FACES, "subject": ["a"],
                      "paths": ["a/b/c.000001.ply"]})


# ---------------------------------------------------------------------------------------- DFAUST

def dfaust_data(n_seq, subjects=("50002", "50004", "50007"), frames=3):
    """A load_dfaust-like dict; frame t of sequence k is BASE*1000 + 100 k + t (mm)."""
    names = [f"{subjects[k % len(subjects)]}_move_{k:03d}" for k in range(n_seq)]
    verts = [np.stack([BASE * 1000 + 100 * k + t for t in range(frames)]).astype(np.float32)
             for k in range(n_seq)]
    order = np.random.default_rng(5).permutation(n_seq)     # the dict need not be sorted
    return {"verts": [verts[k] for k in order], "faces": FACES,
            "subject": np.array([n.split("_")[0] for n in names])[order],
            "name": np.array(names)[order]}


def sequences_of(frame_names):
    return sorted({n.rsplit(".", 1)[0] for n in frame_names})


@pytest.mark.parametrize("n_seq, counts", [(129, (103, 13, 13)), (10, (8, 1, 1)),
                                           (3, (1, 1, 1)), (25, (19, 3, 3))])
def test_dfaust_split_counts_and_rule(n_seq, counts):
    data = dfaust_data(n_seq)
    split = P.dfaust_split(data, seed=7)
    parts = [sequences_of(n) for n in (split.train_names, split.val_names, split.test_names)]
    assert tuple(map(len, parts)) == counts
    names = sorted(data["name"])
    assert sorted(parts[0] + parts[1] + parts[2]) == names          # disjoint and complete
    # the documented rule, applied by hand: permute the sorted names with the seed
    perm = [names[i] for i in np.random.default_rng(7).permutation(n_seq)]
    a, b = counts[0], counts[0] + counts[1]
    assert parts == [sorted(perm[:a]), sorted(perm[a:b]), sorted(perm[b:])]
    assert split.train.shape == (3 * counts[0], V, 3)


def test_dfaust_split_frames_rest_and_canonical():
    data = dfaust_data(10)
    split = P.dfaust_split(data, seed=1)
    for verts, names, subjects in ((split.train, split.train_names, split.train_subjects),
                                   (split.test, split.test_names, split.test_subjects)):
        for x, name, subject in zip(verts, names, subjects):
            seq, t = name.rsplit(".", 1)
            k = int(seq.rsplit("_", 1)[1])
            np.testing.assert_allclose(x, BASE * 1000 + 100 * k + int(t), rtol=1e-6)
            assert subject == seq.split("_")[0]
    train_seqs = sequences_of(split.train_names)
    rest = {}
    for seq in train_seqs:                                  # name order
        rest.setdefault(seq.split("_")[0], int(seq.rsplit("_", 1)[1]))
    assert list(split.rest_subjects) == sorted(rest)
    ref_rest = np.stack([BASE * 1000 + 100 * rest[s] for s in sorted(rest)])   # frame t = 0
    np.testing.assert_allclose(split.rest, ref_rest, rtol=1e-6)
    np.testing.assert_allclose(split.canonical, ref_rest.mean(0), rtol=1e-6)


def test_dfaust_split_subject_without_training_sequence():
    # 3 sequences, 3 subjects: exactly one subject has a training sequence
    split = P.dfaust_split(dfaust_data(3), seed=0)
    assert len(split.rest_subjects) == 1
    assert split.rest_subjects[0] == split.train_subjects[0]
    np.testing.assert_allclose(split.canonical, split.train[0])


def test_dfaust_split_deterministic_per_seed():
    data = dfaust_data(40)
    a, b, c = (P.dfaust_split(data, seed=s) for s in (3, 3, 4))
    assert list(a.val_names) == list(b.val_names) and list(a.test_names) == list(b.test_names)
    assert sequences_of(a.val_names) != sequences_of(c.val_names)


def test_dfaust_split_bad_input():
    with pytest.raises(ValueError, match="at least 3 sequences"):
        P.dfaust_split(dfaust_data(2))
    data = dfaust_data(4)
    data["verts"][2] = np.zeros((2, V + 1, 3), np.float32)
    with pytest.raises(ValueError, match=r"data\['verts'\]\[2\]"):
        P.dfaust_split(data)
    with pytest.raises(ValueError, match="seed"):
        P.dfaust_split(dfaust_data(4), seed=-1)
    data = dfaust_data(4)
    data["name"][1] = data["name"][0]
    with pytest.raises(ValueError, match="unique"):
        P.dfaust_split(data)


# ------------------------------------------------------------------------------------------ MANO

def mano_data(n):
    return {"verts": np.stack([BASE * 1000 + i for i in range(n)]).astype(np.float32),
            "faces": FACES, "name": np.array([f"{i:02d}_01r" for i in range(n)]),
            "subject": np.array([f"{i:02d}" for i in range(n)])}


def test_mano_split_holds_out_n_val():
    split = P.mano_split(mano_data(20), n_val=5, seed=2)
    val = sorted(np.random.default_rng(2).permutation(20)[:5])     # the documented rule
    assert list(split.val_names) == [f"{i:02d}_01r" for i in val]
    assert list(split.train_names) == [f"{i:02d}_01r" for i in range(20) if i not in val]
    assert split.test.shape == (0, V, 3) and split.rest is None
    np.testing.assert_allclose(split.val[:, 0, 0], np.array(val, float) + BASE[0, 0] * 1000)
    train = [i for i in range(20) if i not in val]
    np.testing.assert_allclose(split.canonical, BASE * 1000 + np.mean(train), rtol=1e-6)
    again = P.mano_split(mano_data(20), n_val=5, seed=2)
    assert list(again.val_names) == list(split.val_names)
    assert list(P.mano_split(mano_data(20), n_val=5, seed=3).val_names) != list(split.val_names)


@pytest.mark.parametrize("n_val", [0, 20, 70, 2.5, True])
def test_mano_split_bad_n_val(n_val):
    with pytest.raises(ValueError, match=r"n_val: expected an integer in \[1, 19\]"):
        P.mano_split(mano_data(20), n_val=n_val)


# -------------------------------------------------------------------------------- load_protocol

def test_load_protocol_from_files(tmp_path, coma):
    coma_root, _ = coma
    split = P.load_protocol("coma", coma_root, n_vertices=V)
    assert split.train.shape == (220, V, 3)
    with pytest.raises(ValueError, match="expected 5023 vertices, found 6"):
        P.load_protocol("coma", coma_root)

    with h5py.File(tmp_path / "registrations_m.hdf5", "w") as m, \
            h5py.File(tmp_path / "registrations_f.hdf5", "w") as f:
        for h5 in (m, f):
            h5.create_dataset("faces", data=FACES)
        for k in range(10):
            h5 = m if k % 2 else f
            h5.create_dataset(f"5000{k % 3}_move_{k}", data=np.full((V, 3, 2), k * 1e-3))
    split = P.load_protocol("dfaust", tmp_path, n_vertices=V, seed=0)
    assert tuple(len(sequences_of(n)) for n in (split.train_names, split.val_names,
                                                split.test_names)) == (8, 1, 1)
    np.testing.assert_allclose(split.train[0], np.full((V, 3), 1.0 * int(
        split.train_names[0].split(".")[0].rsplit("_", 1)[1])), rtol=1e-6)       # 1e-3 m = 1 mm
    with pytest.raises(ValueError, match="expected 6890 vertices"):
        P.load_protocol("dfaust", tmp_path)

    hands = tmp_path / F.MANO_FOLDER
    for i in range(6):
        write_ply(hands / f"{i:02d}_01r.ply", BASE + i * 1e-3)
    write_ply(hands / "00_01l.ply", BASE)
    split = P.load_protocol("mano", tmp_path, n_vertices=V, n_val=2)
    assert len(split.train) == 4 and len(split.val) == 2
    assert all(n.endswith("r") for n in list(split.train_names) + list(split.val_names))
    with pytest.raises(ValueError, match="n_val"):
        P.load_protocol("mano", tmp_path, n_vertices=V)         # 70 of 6 shapes
    with pytest.raises(ValueError, match="name: expected one of"):
        P.load_protocol("faust", tmp_path)


# ---------------------------------------------------------------------------------------- metric

def test_vertex_errors_against_brute_force():
    rng = np.random.default_rng(0)
    pred, gt = rng.normal(size=(2, 4, 7, 3)) * 10
    err = np.asarray(P.vertex_errors(pred, gt))
    assert err.shape == (4, 7)
    for n in range(4):
        for v in range(7):
            assert err[n, v] == pytest.approx(math.dist(pred[n, v], gt[n, v]), rel=1e-6)
    # the per-mesh mean agrees with the PCA module's independent implementation
    np.testing.assert_allclose(err.mean(1), mean_vertex_error(pred, gt), rtol=1e-5)
    # 3-4-5 triangle: an exact value
    assert float(P.vertex_errors(np.array([[[3.0, 4.0, 0.0]]]), np.zeros((1, 1, 3)))[0, 0]) == 5.0


def test_vertex_errors_bad_input():
    with pytest.raises(ValueError, match="same shape"):
        P.vertex_errors(np.zeros((2, 3, 3)), np.zeros((2, 4, 3)))
    with pytest.raises(ValueError, match="finite"):
        P.vertex_errors(np.full((1, 2, 3), np.nan), np.zeros((1, 2, 3)))


def test_summary_matches_spiralnet_statistics():
    e = np.array([[0.5, 4.0, 1.0], [2.0, 3.0, 9.0]])
    s = P.summary(e)
    flat = sorted(e.ravel())
    assert s["mean"] == pytest.approx(statistics.fmean(flat))
    assert s["std"] == pytest.approx(statistics.stdev(flat))     # sample std, as torch's .std()
    assert s["median"] == 2.0                                     # lower middle, as torch's .median()
    assert P.summary([1.0, 2.0, 7.0])["median"] == 2.0
    for bad, message in (([1.0], "at least 2"), ([1.0, np.nan], "finite"), ([1.0, -1.0], ">= 0")):
        with pytest.raises(ValueError, match=message):
            P.summary(bad)


def test_mean_canonical():
    shapes = np.stack([BASE, BASE + 2, BASE + 4])
    np.testing.assert_allclose(P.mean_canonical(shapes), BASE + 2, rtol=1e-6)
    with pytest.raises(ValueError, match="at least one"):
        P.mean_canonical(np.zeros((0, V, 3)))
    with pytest.raises(ValueError, match=r"\(N, V, 3\)"):
        P.mean_canonical(np.zeros((V, 3)))
