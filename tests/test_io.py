"""Checkpoints: exact roundtrip, on-disk format, corruption detection, atomicity, strict templates."""

import dataclasses
import hashlib
import json
import os

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest
import safetensors.numpy

from facejax import atomic, io
from facejax.io import CheckpointError


@dataclasses.dataclass(frozen=True)
class _Inner:
    width: int = 4


@dataclasses.dataclass(frozen=True)
class _Cfg:
    lr: float = 1e-3
    depth: int = 2
    sizes: tuple = (3, 5)
    inner: _Inner = _Inner()


def _params(seed=0):
    r = np.random.RandomState(seed)
    return {
        "enc": {"w": jnp.asarray(r.randn(3, 4), jnp.float32), "b": jnp.asarray(r.randn(4), jnp.float32)},
        "blocks": [{"w": jnp.asarray(r.randn(4, 4), jnp.float32)}, {"w": jnp.asarray(r.randn(4, 2), jnp.float32)}],
        "scale": jnp.asarray(r.randn(), jnp.float32),          # 0-d leaf
        "half": jnp.asarray(r.randn(2), jnp.bfloat16),         # stored as raw bits
        "ids": jnp.arange(3, dtype=jnp.int32),
    }


def _adam_state(params):
    """An adam state with non-trivial moments and count (two real updates; int leaves get zero grads)."""
    opt = optax.adam(1e-2)
    state = opt.init(params)
    grads = jax.tree.map(lambda p: jnp.ones_like(p) if jnp.issubdtype(p.dtype, jnp.floating) else jnp.zeros_like(p),
                         params)
    for _ in range(2):
        _, state = opt.update(grads, state)
    return opt, state


def _assert_trees_equal(a, b):
    assert jax.tree.structure(a) == jax.tree.structure(b)
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)):
        assert np.asarray(x).dtype == np.asarray(y).dtype
        assert np.asarray(x).shape == np.asarray(y).shape
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


def test_roundtrip_exact(tmp_path):
    params = _params()
    _, opt_state = _adam_state(params)
    key = jax.random.fold_in(jax.random.key(7), 3)
    cfg = _Cfg()
    path = io.save_checkpoint(tmp_path / "ck", params=params, opt_state=opt_state, step=42, config=cfg,
                              key=key, metadata={"note": "hi"})
    ck = io.load_checkpoint(path, params_template=params, opt_state_template=opt_state, config=cfg)
    _assert_trees_equal(ck.params, params)
    _assert_trees_equal(ck.opt_state, opt_state)
    assert type(ck.opt_state[0]).__name__ == "ScaleByAdamState"
    assert int(ck.opt_state[0].count) == 2
    assert ck.step == 42
    # Reference built by hand: asdict, with tuples as JSON lists.
    assert ck.config == {"lr": 1e-3, "depth": 2, "sizes": [3, 5], "inner": {"width": 4}}
    assert ck.metadata == {"note": "hi"}
    assert jax.random.key_impl(ck.key) == jax.random.key_impl(key)
    np.testing.assert_array_equal(jax.random.key_data(ck.key), jax.random.key_data(key))
    # The restored key draws the same numbers.
    np.testing.assert_array_equal(jax.random.normal(ck.key, (3,)), jax.random.normal(key, (3,)))


def test_roundtrip_without_template_rebuilds_dicts_and_lists(tmp_path):
    params = _params()
    raw_key = jax.random.PRNGKey(5)  # legacy uint32 key data
    io.save_checkpoint(tmp_path / "ck", params=params, key=raw_key)
    ck = io.load_checkpoint(tmp_path / "ck")
    _assert_trees_equal(ck.params, params)
    assert ck.opt_state is None and ck.config is None and ck.step == 0
    assert ck.key.dtype == jnp.uint32
    np.testing.assert_array_equal(ck.key, raw_key)


def test_on_disk_format(tmp_path):
    """The tensor file is plain safetensors with '/'-joined path keys; meta.json hashes it."""
    params = {"a": {"w": jnp.ones((2, 3))}, "l": [jnp.zeros(2)]}
    path = io.save_checkpoint(tmp_path / "ck", params=params, step=3)
    assert sorted(os.listdir(path)) == ["meta.json", "tensors.safetensors"]
    raw = safetensors.numpy.load_file(str(path / "tensors.safetensors"))
    assert sorted(raw) == ["params/a/w", "params/l/0"]
    np.testing.assert_array_equal(raw["params/a/w"], np.ones((2, 3), np.float32))
    meta = json.loads((path / "meta.json").read_text())
    blob = (path / "tensors.safetensors").read_bytes()
    assert meta["tensors"]["sha256"] == hashlib.sha256(blob).hexdigest()
    assert meta["tensors"]["bytes"] == len(blob)
    assert meta["entries"]["params/a/w"]["shape"] == [2, 3]
    assert meta["entries"]["params/a/w"]["dtype"] == "float32"
    assert meta["step"] == 3 and meta["version"] == io.FORMAT_VERSION


def _tiny(v):
    return {"w": jnp.full((4, 4), float(v)), "b": jnp.full((4,), float(v))}


def test_truncated_tensor_file_detected_and_previous_checkpoint_loads(tmp_path):
    run = tmp_path / "run"
    io.save_step(run, 1, params=_tiny(1))
    p2 = io.save_step(run, 2, params=_tiny(2))
    tfile = p2 / "tensors.safetensors"
    blob = tfile.read_bytes()
    tfile.write_bytes(blob[: len(blob) // 2])  # a writer killed half way
    with pytest.raises(CheckpointError, match=r"tensors\.safetensors.*truncated"):
        io.load_checkpoint(p2)
    with pytest.warns(UserWarning, match="skipping unreadable checkpoint"):
        latest = io.latest_checkpoint(run)
    assert latest == io.checkpoint_path(run, 1)
    ck = io.load_checkpoint(latest, params_template=_tiny(0))
    _assert_trees_equal(ck.params, _tiny(1))
    assert ck.step == 1


def test_flipped_byte_detected_by_hash(tmp_path):
    path = io.save_checkpoint(tmp_path / "ck", params=_tiny(1))
    tfile = path / "tensors.safetensors"
    blob = bytearray(tfile.read_bytes())
    blob[-3] ^= 0xFF  # same size, one float's bits changed
    tfile.write_bytes(bytes(blob))
    with pytest.raises(CheckpointError, match=r"tensors\.safetensors: corrupt: sha256"):
        io.load_checkpoint(path)
    with pytest.raises(CheckpointError, match="sha256"):
        io.verify_checkpoint(path)


def test_missing_or_corrupt_metadata(tmp_path):
    with pytest.raises(CheckpointError, match="meta.json is missing"):
        io.load_checkpoint(tmp_path / "nothing")
    path = io.save_checkpoint(tmp_path / "ck", params=_tiny(1))
    (path / "meta.json").write_text('{"format": "facejax-checkpoint", "vers')
    with pytest.raises(CheckpointError, match="meta.json: corrupt metadata"):
        io.load_checkpoint(path)


def test_partial_temp_dir_of_killed_writer_is_ignored(tmp_path):
    run = tmp_path / "run"
    io.save_step(run, 1, params=_tiny(1))
    # What a writer killed before its rename leaves behind.
    tmp = run / ".step_00000002.tmp-dead"
    tmp.mkdir()
    (tmp / "tensors.safetensors").write_bytes(b"\x08\x00\x00")
    assert [s for s, _ in io.list_checkpoints(run)] == [1]
    assert io.latest_checkpoint(run) == io.checkpoint_path(run, 1)


def _boom(*args, **kwargs):
    raise OSError("simulated crash while publishing")


def test_crash_during_save_keeps_previous_and_leaves_no_final(tmp_path, monkeypatch):
    run = tmp_path / "run"
    p1 = io.save_step(run, 1, params=_tiny(1))
    before = sorted(os.listdir(run))
    for name in ("replace", "rename"):          # every way a save publishes its folder fails
        monkeypatch.setattr(os, name, _boom)
    monkeypatch.setattr(atomic, "_exchange", _boom)
    with pytest.raises(OSError, match="simulated crash"):
        io.save_step(run, 2, params=_tiny(2))
    # Overwriting an existing checkpoint that crashes must not damage it either.
    with pytest.raises(OSError, match="simulated crash"):
        io.save_checkpoint(p1, params=_tiny(9))
    monkeypatch.undo()
    assert not io.checkpoint_path(run, 2).exists()
    assert sorted(os.listdir(run)) == before  # temporaries cleaned up
    assert io.latest_checkpoint(run) == p1
    _assert_trees_equal(io.load_checkpoint(p1, params_template=_tiny(0)).params, _tiny(1))


def test_overwrite_replaces_whole_checkpoint(tmp_path):
    path = io.save_checkpoint(tmp_path / "ck", params=_tiny(1), step=1)
    io.save_checkpoint(path, params={"other": jnp.zeros(2)}, step=5)
    ck = io.load_checkpoint(path)
    assert ck.step == 5 and list(ck.params) == ["other"]
    assert sorted(os.listdir(tmp_path)) == ["ck"]


def test_save_params_crash_keeps_previous_file(tmp_path, monkeypatch):
    f = tmp_path / "p.safetensors"
    io.save_params(f, _tiny(1))
    monkeypatch.setattr(os, "replace", _boom)
    with pytest.raises(OSError):
        io.save_params(f, _tiny(2))
    monkeypatch.undo()
    assert os.listdir(tmp_path) == ["p.safetensors"]
    _assert_trees_equal(io.load_params(f, _tiny(0)), _tiny(1))


def test_template_shape_mismatch_names_first_key(tmp_path):
    params = _params()
    path = io.save_checkpoint(tmp_path / "ck", params=params)
    bad = dict(params)
    # Two mismatches; dicts flatten in sorted key order, so 'blocks/1/w' comes before 'enc/w'.
    bad["enc"] = {"w": jnp.zeros((3, 5)), "b": params["enc"]["b"]}
    bad["blocks"] = [params["blocks"][0], {"w": jnp.zeros((4, 3))}]
    with pytest.raises(CheckpointError, match=r"'params/blocks/1/w'.*\(4, 2\).*\(4, 3\)"):
        io.load_checkpoint(path, params_template=bad)


def test_template_dtype_missing_and_extra_keys(tmp_path):
    params = {"a": jnp.zeros(3), "b": jnp.zeros(2)}
    path = io.save_checkpoint(tmp_path / "ck", params=params)
    with pytest.raises(CheckpointError, match=r"dtype mismatch at 'params/a'.*float32.*int32"):
        io.load_checkpoint(path, params_template={"a": jnp.zeros(3, jnp.int32), "b": jnp.zeros(2)})
    with pytest.raises(CheckpointError, match=r"'params/c' is not in the checkpoint"):
        io.load_checkpoint(path, params_template={**params, "c": jnp.zeros(1)})
    with pytest.raises(CheckpointError, match=r"checkpoint key 'params/b'.*not in the template"):
        io.load_checkpoint(path, params_template={"a": jnp.zeros(3)})
    # ShapeDtypeStruct templates work (no arrays needed to restore).
    ck = io.load_checkpoint(path, params_template=jax.eval_shape(lambda: params))
    _assert_trees_equal(ck.params, params)


def test_opt_state_template_mismatch_names_key(tmp_path):
    params = {"w": jnp.zeros((2, 2))}
    io.save_checkpoint(tmp_path / "ck", params=params, opt_state=optax.adam(1e-3).init(params))
    other = optax.adam(1e-3).init({"w": jnp.zeros((2, 3))})
    with pytest.raises(CheckpointError, match=r"'opt_state/0/mu/w'.*\(2, 2\).*\(2, 3\)"):
        io.load_checkpoint(tmp_path / "ck", opt_state_template=other)


def test_config_mismatch_names_field(tmp_path):
    path = io.save_checkpoint(tmp_path / "ck", params=_tiny(1), config=_Cfg())
    with pytest.raises(CheckpointError, match=r"config field 'depth'.*checkpoint has 2.*caller has 3"):
        io.load_checkpoint(path, config=_Cfg(depth=3))
    with pytest.raises(CheckpointError, match=r"config field 'inner\.width'.*4.*8"):
        io.load_checkpoint(path, config=_Cfg(inner=_Inner(width=8)))
    assert io.load_checkpoint(path, config=_Cfg()).config["depth"] == 2


def test_first_config_difference():
    assert io.first_config_difference({"a": 1, "b": 2}, {"a": 1, "b": 2}) is None
    assert io.first_config_difference({"a": 1, "b": 2}, {"a": 1, "b": 3}) == ("b", 2, 3)
    assert io.first_config_difference({"a": 1}, {"a": 1, "z": 0}) == ("z", "<missing>", 0)
    assert io.first_config_difference({"a": 1, "b": 2}, {"a": 5, "b": 3}, ignore=("a",)) == ("b", 2, 3)


def test_save_step_keeps_last_n(tmp_path):
    run = tmp_path / "run"
    for s in (5, 10, 15, 20, 25):
        io.save_step(run, s, params=_tiny(s), keep=3)
    assert [s for s, _ in io.list_checkpoints(run)] == [15, 20, 25]
    assert sorted(os.listdir(run)) == ["step_00000015", "step_00000020", "step_00000025"]
    assert io.latest_checkpoint(run) == io.checkpoint_path(run, 25)
    assert io.latest_checkpoint(tmp_path / "empty") is None


def test_save_params_roundtrip_and_template(tmp_path):
    params = {"enc": {"w": jnp.ones((2, 3))}, "blocks": [{"w": jnp.zeros(4)}, {"w": jnp.full(2, 3.0)}]}
    f = io.save_params(tmp_path / "p.safetensors", params)
    _assert_trees_equal(io.load_params(f), params)
    _assert_trees_equal(io.load_params(f, template=params), params)
    raw = safetensors.numpy.load_file(str(f))
    assert sorted(raw) == ["blocks/0/w", "blocks/1/w", "enc/w"]
    with pytest.raises(CheckpointError, match=r"'params/enc/w'.*\(2, 3\).*\(3, 3\)"):
        io.load_params(f, template={**params, "enc": {"w": jnp.ones((3, 3))}})
    f.write_bytes(f.read_bytes()[:-5])
    with pytest.raises(CheckpointError, match="p.safetensors"):
        io.load_params(f)


def test_invalid_inputs(tmp_path):
    with pytest.raises(ValueError, match="contain no '/'"):
        io.save_checkpoint(tmp_path / "ck", params={"a/b": jnp.zeros(1)})
    with pytest.raises(ValueError, match="non-negative"):
        io.save_checkpoint(tmp_path / "ck", params={"a": jnp.zeros(1)}, step=-1)
    with pytest.raises(ValueError, match="JSON"):
        io.save_checkpoint(tmp_path / "ck", params={"a": jnp.zeros(1)}, config={"f": object()})
    assert not (tmp_path / "ck").exists()


def test_jsonable_converts_arrays_scalars_and_keys():
    import json
    doc = {1: np.float32(0.5), "a": (np.arange(3), jnp.ones(2)), "b": [np.int64(4), {"c": np.bool_(True)}]}
    out = io.jsonable(doc)
    assert json.loads(json.dumps(out)) == {"1": 0.5, "a": [[0, 1, 2], [1.0, 1.0]], "b": [4, {"c": True}]}
