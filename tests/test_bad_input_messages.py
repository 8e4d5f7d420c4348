"""Damaged files and bad arguments give an error that names the file or the argument and what was
expected, never a bare KeyError, AttributeError, JSONDecodeError or mmap message; and nothing of the
user's is deleted or replaced on the way."""

from __future__ import annotations

import json
import os
import sys
from pathlib import Path

import numpy as np
import pytest

from facejax import io
from facejax.data.synthfaces import database as sfdb
from facejax.io import CheckpointError

sys.path.insert(0, str(Path(__file__).parent))
import crash_child  # noqa: E402

_LEAKED = ("mmap length", "Expecting value", "Extra data", "object has no attribute", "KeyError")
CFG = sfdb.DatabaseConfig(n_identities=3, n_validation=1, resolution=150, n_performance_subjects=1,
                          n_sequences=2, frames=(2, 3))


def _assert_clear(excinfo, *words):
    msg = str(excinfo.value)
    for w in words:
        assert w in msg, f"{w!r} not in {msg!r}"
    for leak in _LEAKED:
        assert leak not in msg, f"internal message {leak!r} leaked: {msg!r}"


@pytest.fixture
def fake_generator(monkeypatch):
    for name, fn in crash_child.fake_generator().items():
        monkeypatch.setattr(sfdb, name, fn)


@pytest.fixture
def db(fake_generator, tmp_path):
    return sfdb.build_database(CFG, tmp_path / "db", progress=False)


# ----------------------------------------------------------------------------- database


@pytest.mark.parametrize("field, value, expected", [
    ("n_sequences", -3, "integer >= 0"), ("n_identities", 0, "integer >= 1"), ("n_identities", 2.0, "integer"),
    ("n_validation", 3, "[0, n_identities=3)"), ("seed", -1, "integer >= 0"), ("resolution", "7k", "one of"),
    ("frames", (5, 2), "1 <= min <= max"), ("frames", (0, 2), "1 <= min"),
    ("n_performance_subjects", 0, "integer >= 1"), ("store_performance_meshes", "yes", "True or False")])
def test_database_config_checks_every_count_at_the_call(field, value, expected):
    args = {"n_identities": 3, "n_validation": 1, field: value}
    with pytest.raises(ValueError) as e:
        sfdb.DatabaseConfig(**args)
    _assert_clear(e, f"DatabaseConfig.{field}", expected)


def test_database_round_trip_and_verify(db):
    loaded = sfdb.load_database(db, verify=True)
    assert loaded.verts.shape == (3, 24, loaded.uv.shape[0], 3) and loaded.n_sequences == 2
    assert sorted(os.listdir(db)) == sorted(set(sfdb.DATA_FILES) - {"perf_verts.npy"} | {sfdb.MANIFEST})
    assert not [p for p in os.listdir(db.parent) if p.startswith(".")]       # no partial folder left


def test_truncated_array_is_named(db):
    with open(db / "verts.npy", "r+b") as f:
        f.truncate(os.path.getsize(db / "verts.npy") - 100)
    with pytest.raises(ValueError) as e:
        sfdb.load_database(db)
    _assert_clear(e, "verts.npy", "truncated", "manifest says")


def test_flipped_byte_is_caught_by_verify(db):
    data = bytearray((db / "skull.npy").read_bytes())
    data[-5] ^= 0xFF
    (db / "skull.npy").write_bytes(bytes(data))
    sfdb.load_database(db)                                                    # sizes alone cannot see it
    with pytest.raises(ValueError) as e:
        sfdb.load_database(db, verify=True)
    _assert_clear(e, "skull.npy", "sha256")


@pytest.mark.parametrize("text, expected", [
    ('{"generator_version": "x", "conf', "not valid JSON"), ("[1, 2]", "expected a JSON object"),
    ('{"generator_version": 3}', "'generator_version' must be a str")])
def test_malformed_manifest_is_named(db, text, expected):
    (db / "manifest.json").write_text(text)
    with pytest.raises(ValueError) as e:
        sfdb.load_database(db)
    _assert_clear(e, "manifest.json", expected)


def test_manifest_with_a_bad_config_is_named(db):
    man = json.loads((db / "manifest.json").read_text())
    man["config"]["n_sequences"] = -3
    (db / "manifest.json").write_text(json.dumps(man))
    with pytest.raises(ValueError) as e:
        sfdb.load_database(db)
    _assert_clear(e, "manifest.json", "'config'", "n_sequences")


def test_corrupt_npz_is_named(db):
    (db / "identities.npz").write_bytes(b"PK\x03\x04 not really a zip")
    with pytest.raises(ValueError) as e:
        sfdb.load_database(db)
    _assert_clear(e, "identities.npz")


def test_build_never_replaces_what_is_not_a_database(fake_generator, tmp_path):
    user = tmp_path / "mine"
    (user / "sub").mkdir(parents=True)
    (user / "notes.txt").write_text("months of notes")
    (user / "sub" / "data.bin").write_bytes(b"\x00\x01")
    with pytest.raises(ValueError) as e:
        sfdb.build_database(CFG, user, progress=False, overwrite=True)
    _assert_clear(e, str(user), "not a SynthFaceDB database")
    assert (user / "notes.txt").read_text() == "months of notes" and (user / "sub" / "data.bin").exists()
    (tmp_path / "file").write_text("x")
    with pytest.raises(ValueError, match="is not a folder"):
        sfdb.build_database(CFG, tmp_path / "file", progress=False)
    assert (tmp_path / "file").read_text() == "x"


def test_build_over_another_database_needs_overwrite(db):
    before = (db / "verts.npy").read_bytes()
    other = sfdb.DatabaseConfig(n_identities=3, n_validation=1, resolution=150, n_performance_subjects=1,
                                n_sequences=2, frames=(2, 3), seed=4)
    with pytest.raises(ValueError) as e:
        sfdb.build_database(other, db, progress=False)
    _assert_clear(e, "overwrite=True")
    assert (db / "verts.npy").read_bytes() == before
    assert sfdb.build_database(CFG, db, progress=False) == db                 # this database: kept as it is
    sfdb.build_database(other, db, progress=False, overwrite=True)
    assert sfdb.load_database(db).config.seed == 4


# ----------------------------------------------------------------------------- checkpoints


def test_save_refuses_a_folder_that_is_not_a_checkpoint(tmp_path):
    user = tmp_path / "ck"
    (user / "sub").mkdir(parents=True)
    (user / "notes.txt").write_text("keep me")
    (user / "sub" / "data.bin").write_bytes(b"\x01")
    with pytest.raises(CheckpointError) as e:
        io.save_checkpoint(user, params=crash_child.params(0))
    _assert_clear(e, str(user), "not a facejax checkpoint", "refusing")
    assert (user / "notes.txt").read_text() == "keep me" and (user / "sub" / "data.bin").read_bytes() == b"\x01"
    f = tmp_path / "afile"
    f.write_text("mine")
    with pytest.raises(CheckpointError) as e:
        io.save_checkpoint(f, params=crash_child.params(0))
    _assert_clear(e, "afile", "is a file")
    assert f.read_text() == "mine"
    assert sorted(os.listdir(tmp_path)) == ["afile", "ck"]                   # no hidden copies either
    empty = tmp_path / "empty"
    empty.mkdir()
    io.save_checkpoint(empty, params=crash_child.params(0))                  # an empty folder holds nothing


def _mutate(meta: dict, path: str, value) -> dict:
    keys = path.split(".")
    node = meta
    for k in keys[:-1]:
        node = node[k]
    if value is _DELETE:
        del node[keys[-1]]
    else:
        node[keys[-1]] = value
    return meta


_DELETE = object()


@pytest.mark.parametrize("field, value, named", [
    ("step", "12", "'step'"), ("step", -1, "'step'"), ("config", [1], "'config'"), ("metadata", None, "'metadata'"),
    ("key", {"impl": None, "shape": [2], "data": [1]}, "'key'"), ("trees", "params", "'trees'"),
    ("trees", ["weights"], "'trees'"), ("tensors", _DELETE, "'tensors'"), ("tensors.sha256", "abc", "'tensors'"),
    ("tensors.bytes", "9", "'tensors'"), ("tensors.file", "../x", "'tensors'"), ("entries", [], "'entries'"),
    ("entries.params/enc/w.kinds", "d", "'entries.params/enc/w'"), ("entries.params/enc/w", 5, "'entries.params/enc/w'")])
def test_meta_json_with_the_wrong_structure_is_named(tmp_path, field, value, named):
    path = io.save_checkpoint(tmp_path / "ck", params=crash_child.params(0), key=np.zeros(2, np.uint32))
    meta = json.loads((path / "meta.json").read_text())
    (path / "meta.json").write_text(json.dumps(_mutate(meta, field, value)))
    with pytest.raises(CheckpointError) as e:
        io.load_checkpoint(path)
    _assert_clear(e, "meta.json", named, "must be")


def test_checksums_on_every_load_path_with_an_opt_out(tmp_path):
    params = crash_child.params(0)
    ck = io.save_checkpoint(tmp_path / "ck", params=params)
    blob = bytearray((ck / "tensors.safetensors").read_bytes())
    blob[-3] ^= 0x01
    (ck / "tensors.safetensors").write_bytes(bytes(blob))
    with pytest.raises(CheckpointError) as e:
        io.load_checkpoint(ck)
    _assert_clear(e, "tensors.safetensors", "sha256")
    assert io.load_checkpoint(ck, verify=False).step == 0                     # opted out: loads

    f = io.save_params(tmp_path / "p.safetensors", params)
    blob = bytearray(f.read_bytes())
    blob[-3] ^= 0x01                                                          # a flipped bit in the last array
    f.write_bytes(bytes(blob))
    with pytest.raises(CheckpointError) as e:
        io.load_params(f)
    _assert_clear(e, "p.safetensors", "sha256")
    got = io.flatten_tree(io.load_params(f, verify=False), "p")              # opted out: loads the flipped data
    want = io.flatten_tree(params, "p")
    assert any(not np.array_equal(np.asarray(got[k]), want[k]) for k in want)


def test_save_params_refuses_to_replace_other_files(tmp_path):
    f = tmp_path / "notes.safetensors"
    f.write_text("not tensors")
    with pytest.raises(CheckpointError) as e:
        io.save_params(f, crash_child.params(0))
    _assert_clear(e, "notes.safetensors", "not a safetensors file")
    assert f.read_text() == "not tensors"
    (tmp_path / "d").mkdir()
    with pytest.raises(CheckpointError):
        io.save_params(tmp_path / "d", crash_child.params(0))


def test_demo_clears_only_its_own_training_run(tmp_path):
    from facejax import demo
    run = tmp_path / "run"
    io.save_step(run, 3, params=crash_child.params(0))
    (run / "metrics.jsonl").write_text('{"step": 3}\n')
    demo._clear_demo_run(run)
    assert list(run.iterdir()) == []
    io.save_step(run, 3, params=crash_child.params(0))
    (run / "thesis.tex").write_text("mine")
    with pytest.raises(ValueError) as e:
        demo._clear_demo_run(run)
    _assert_clear(e, "thesis.tex", "refusing")
    assert (run / "thesis.tex").read_text() == "mine" and io.list_checkpoints(run)


def test_a_second_build_into_the_same_folder_at_once_is_refused(fake_generator, tmp_path):
    partial = tmp_path / ".db.partial"
    partial.mkdir()
    fd = sfdb._lock(partial)                     # what a running build holds (flock: one per open file)
    try:
        with pytest.raises(ValueError) as e:
            sfdb.build_database(CFG, tmp_path / "db", progress=False)
        _assert_clear(e, "another process is building")
    finally:
        os.close(fd)
    sfdb.build_database(CFG, tmp_path / "db", progress=False)                # free again: builds
    sfdb.load_database(tmp_path / "db", verify=True)
