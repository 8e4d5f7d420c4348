"""Tests for the DFAUST and MANO loaders of facejax.data.formats, on tiny files in their layouts.

The files are written here with h5py and trimesh directly (not with the code under test); the
references are the written arrays, transposed and scaled by hand (metres -> millimetres).
"""

from __future__ import annotations

import h5py
import numpy as np
import pytest
import trimesh

from facejax.data import formats as F

V = 10
FACES = np.array([[0, 1, 2], [2, 3, 4], [4, 5, 6], [6, 7, 8], [8, 9, 0], [1, 3, 5]], np.int32)
# (file, dataset name, frames): subject ids, sequence names with '_' in them, both files
DFAUST_SEQS = [("m", "50002_chicken_wings", 4), ("m", "50002_punching", 2),
               ("m", "50007_chicken_wings", 3), ("f", "50004_one_leg_jump", 5),
               ("f", "50020_chicken_wings", 1)]


def write_dfaust(root, seqs=DFAUST_SEQS, faces=FACES, n_verts=None, extra=None):
    """Write registrations_{m,f}.hdf5 with (V, 3, T) metres per sequence; returns the arrays."""
    rng = np.random.default_rng(0)
    arrays = {}
    files = {"m": h5py.File(root / "registrations_m.hdf5", "w"),
             "f": h5py.File(root / "registrations_f.hdf5", "w")}
    for side, h5 in files.items():
        h5.create_dataset("faces", data=faces)
    for side, key, frames in seqs:
        nv = (n_verts or {}).get(key, V)
        arrays[key] = rng.uniform(-1.0, 1.0, (nv, 3, frames))   # metres, float64 as in the file
        files[side].create_dataset(key, data=arrays[key])
    for side, (key, data) in (extra or {}).items():
        files[side].create_dataset(key, data=data)
    for h5 in files.values():
        h5.close()
    return arrays


def mm_frames(array):
    """(V, 3, T) metres -> (T, V, 3) millimetres, by explicit indexing."""
    v, _, t = array.shape
    out = np.empty((t, v, 3))
    for k in range(t):
        for i in range(v):
            out[k, i] = array[i, :, k] * 1000.0
    return out


# ------------------------------------------------------------------------------------- DFAUST

def test_dfaust_loads_every_sequence_in_mm(tmp_path):
    arrays = write_dfaust(tmp_path)
    data = F.load_dfaust(tmp_path, n_vertices=V)
    names = sorted(arrays)
    assert list(data["name"]) == names
    assert list(data["subject"]) == [n.split("_")[0] for n in names]
    assert dict(zip(data["name"], data["sequence"])) == {
        "50002_chicken_wings": "chicken_wings", "50002_punching": "punching",
        "50004_one_leg_jump": "one_leg_jump", "50007_chicken_wings": "chicken_wings",
        "50020_chicken_wings": "chicken_wings"}
    assert [p.name for p in data["paths"]] == [
        "registrations_m.hdf5", "registrations_m.hdf5", "registrations_f.hdf5",
        "registrations_m.hdf5", "registrations_f.hdf5"]
    np.testing.assert_array_equal(data["faces"], FACES)
    assert data["faces"].dtype == np.int32
    for name, verts in zip(names, data["verts"]):
        assert verts.dtype == np.float32 and verts.shape == (arrays[name].shape[2], V, 3)
        # float32 storage of values up to 1000 mm: ~6e-8 relative rounding
        np.testing.assert_allclose(verts, mm_frames(arrays[name]), rtol=1e-6, atol=1e-4)


def test_dfaust_filters(tmp_path):
    write_dfaust(tmp_path)
    data = F.load_dfaust(tmp_path, subjects=[50002, "50020"], n_vertices=V)
    assert list(data["name"]) == ["50002_chicken_wings", "50002_punching", "50020_chicken_wings"]
    data = F.load_dfaust(tmp_path, sequences="chicken_wings", n_vertices=V)
    assert list(data["name"]) == ["50002_chicken_wings", "50007_chicken_wings",
                                  "50020_chicken_wings"]
    data = F.load_dfaust(tmp_path, subjects="50002", sequences=["punching"], n_vertices=V)
    assert list(data["name"]) == ["50002_punching"] and len(data["verts"]) == 1


def test_dfaust_missing_file_subject_sequence(tmp_path):
    write_dfaust(tmp_path)
    (tmp_path / "registrations_f.hdf5").unlink()
    with pytest.raises(ValueError, match="registrations_f.hdf5"):
        F.load_dfaust(tmp_path, n_vertices=V)
    # with explicit subjects the file present is enough ...
    data = F.load_dfaust(tmp_path, subjects=["50007"], n_vertices=V)
    assert list(data["name"]) == ["50007_chicken_wings"]
    # ... unless a subject lives only in the missing one
    with pytest.raises(ValueError, match="50004"):
        F.load_dfaust(tmp_path, subjects=["50004"], n_vertices=V)
    with pytest.raises(ValueError, match="jumping_jacks"):
        F.load_dfaust(tmp_path, subjects=["50002"], sequences=["jumping_jacks"], n_vertices=V)
    with pytest.raises(ValueError, match=r"sequences \['one_leg_jump'\] of the chosen subjects"):
        F.load_dfaust(tmp_path, subjects=["50002"], sequences=["one_leg_jump"], n_vertices=V)
    with pytest.raises(ValueError, match="expected a dataset folder"):
        F.load_dfaust(tmp_path / "nowhere")
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(ValueError, match="registrations_m.hdf5"):
        F.load_dfaust(empty)


def test_dfaust_vertex_counts(tmp_path):
    write_dfaust(tmp_path)
    with pytest.raises(ValueError, match="expected 6890 vertices, found 10"):
        F.load_dfaust(tmp_path)   # the published default
    assert len(F.load_dfaust(tmp_path, n_vertices=None)["verts"]) == 5
    other = tmp_path / "other"
    other.mkdir()
    write_dfaust(other, n_verts={"50007_chicken_wings": V + 1})
    with pytest.raises(ValueError, match="50007_chicken_wings: expected 10 vertices like "
                                          "50002_chicken_wings, found 11"):
        F.load_dfaust(other, n_vertices=None)
    with pytest.raises(ValueError, match="50007_chicken_wings: expected 10 vertices, found 11"):
        F.load_dfaust(other, n_vertices=V)


@pytest.mark.parametrize("bad, message", [
    ({"m": ("50002_bad_shape", np.zeros((V, 4, 2)))}, r"50002_bad_shape: expected a \(V, 3, T\)"),
    ({"f": ("50004_no_frames", np.zeros((V, 3, 0)))}, "50004_no_frames: expected a"),
    ({"m": ("garbage", np.zeros((V, 3, 1)))}, "found 'garbage'"),
    ({"f": ("50020_nan", np.full((V, 3, 2), np.nan))}, "50020_nan: expected finite"),
])
def test_dfaust_malformed_datasets(tmp_path, bad, message):
    write_dfaust(tmp_path, extra=bad)
    with pytest.raises(ValueError, match=message):
        F.load_dfaust(tmp_path, n_vertices=V)


def test_dfaust_faces_checked(tmp_path):
    write_dfaust(tmp_path)
    with h5py.File(tmp_path / "registrations_f.hdf5", "r+") as h5:
        del h5["faces"]
        h5.create_dataset("faces", data=FACES[::-1])
    with pytest.raises(ValueError, match="registrations_f.hdf5: expected the same faces"):
        F.load_dfaust(tmp_path, n_vertices=V)
    other = tmp_path / "other"
    other.mkdir()
    write_dfaust(other, faces=FACES + 1)          # index 10 on 10 vertices
    with pytest.raises(ValueError, match=r"expected face indices in \[0, 10\), found 10"):
        F.load_dfaust(other, n_vertices=V)


# --------------------------------------------------------------------------------------- MANO

MANO_NAMES = ["01_01r", "01_01l", "01_02r", "02_01r", "02_01l", "10_15r"]


def write_mano(folder, names=MANO_NAMES, n_verts=None):
    """One binary PLY (metres, float32) per name via trimesh; returns {name: verts}."""
    folder.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(1)
    out = {}
    for name in names:
        nv = (n_verts or {}).get(name, V)
        verts = rng.uniform(-0.1, 0.1, (nv, 3)).astype(np.float32)
        mesh = trimesh.Trimesh(verts, FACES, process=False)
        (folder / f"{name}.ply").write_bytes(mesh.export(file_type="ply", encoding="binary"))
        out[name] = verts
    return out


def test_mano_right_hands_in_mm(tmp_path):
    folder = tmp_path / F.MANO_FOLDER
    written = write_mano(folder)
    (folder / "readme.txt").write_text("not a mesh")     # other files are ignored
    for root in (tmp_path, folder):                       # the folder or its parent
        data = F.load_mano(root, n_vertices=V)
        assert list(data["name"]) == ["01_01r", "01_02r", "02_01r", "10_15r"]
        assert list(data["subject"]) == ["01", "01", "02", "10"]
        assert set(data["hand"]) == {"r"}
        assert data["verts"].shape == (4, V, 3) and data["verts"].dtype == np.float32
        ref = np.stack([written[n].astype(np.float64) * 1000.0 for n in data["name"]])
        np.testing.assert_allclose(data["verts"], ref, rtol=1e-6, atol=1e-5)
        np.testing.assert_array_equal(data["faces"], FACES)
        assert [p.stem for p in data["paths"]] == list(data["name"])


def test_mano_hands_option(tmp_path):
    write_mano(tmp_path / F.MANO_FOLDER)
    left = F.load_mano(tmp_path, hands="left", n_vertices=V)
    assert list(left["name"]) == ["01_01l", "02_01l"] and list(left["hand"]) == ["l", "l"]
    both = F.load_mano(tmp_path, hands="both", n_vertices=V)
    assert list(both["name"]) == sorted(MANO_NAMES) and len(both["verts"]) == 6
    with pytest.raises(ValueError, match="hands: expected one of"):
        F.load_mano(tmp_path, hands="r")


def test_mano_errors(tmp_path):
    folder = tmp_path / F.MANO_FOLDER
    folder.mkdir()
    with pytest.raises(ValueError, match="found none"):
        F.load_mano(tmp_path, n_vertices=V)               # empty folder
    write_mano(folder, names=["01_01l"])
    with pytest.raises(ValueError, match="right hands, found none"):
        F.load_mano(tmp_path, n_vertices=V)
    write_mano(folder, names=["01_01r"])
    with pytest.raises(ValueError, match="01_01r.ply: expected 778 vertices, found 10"):
        F.load_mano(tmp_path)                             # the published default
    write_mano(folder, names=["02_01r"], n_verts={"02_01r": V + 2})
    with pytest.raises(ValueError, match="02_01r.ply: expected 10 vertices like"):
        F.load_mano(tmp_path, n_vertices=None)
    (folder / "02_01r.ply").unlink()
    write_mano(folder, names=["scan"])
    with pytest.raises(ValueError, match=r"scan.ply: expected a name <subject>_<pose><r\|l>.ply"):
        F.load_mano(tmp_path, n_vertices=V)
    with pytest.raises(ValueError, match="expected a dataset folder"):
        F.load_mano(tmp_path / "nowhere")
