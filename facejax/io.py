"""Checkpoints: pytrees in safetensors, everything else in JSON, written atomically.

On-disk layout. One checkpoint is one directory::

    step_00000120/
      tensors.safetensors   every array leaf, keyed "params/enc/blocks/0/w", "opt_state/1/0/mu/enc/...",
                            "ema_params/..." (path keys from ``jax.tree_util.tree_flatten_with_path``)
      meta.json             format + version, step, config (dict), PRNG key data, user metadata,
                            sha256 and byte size of tensors.safetensors, shape/dtype of every key

The directory is built under a hidden temporary name in the same parent, each file fsynced, then
published with :func:`facejax.atomic.publish_dir`: a free name is renamed onto, an existing
checkpoint is swapped out atomically, so the path holds the old checkpoint or the new one at every
instant, also when the writer is killed. Leftovers of killed writers (hidden ``.step_*.tmp-*``
folders) are deleted by the next save, load or listing of that path. A save never replaces what
is not a checkpoint (a file, or a folder holding anything else): it raises ``CheckpointError``.
Every load checks the sha256 of the tensors unless told ``verify=False``. A run directory holds
``step_XXXXXXXX`` checkpoints; see ``save_step``, ``list_checkpoints`` and ``latest_checkpoint``.

Trees are stored as flat leaves, independent of their treedef: optax states (NamedTuples, tuples)
are restored exactly by passing a template tree (e.g. ``optimizer.init(params)``, or
``jax.eval_shape`` of it); without a template, dicts and lists are rebuilt and NamedTuple fields
become dict keys. Loading never returns a partial tree: every key of the template must be in
the file with the same shape and dtype, and the file must hold no key the template lacks.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import os
import re
import shutil
import warnings
from pathlib import Path
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import ml_dtypes
import numpy as np
import safetensors.numpy

from facejax import atomic

__all__ = [
    "jsonable",
    "CheckpointError", "Checkpoint", "save_checkpoint", "load_checkpoint", "verify_checkpoint", "read_metadata",
    "save_params", "load_params", "checkpoint_path", "list_checkpoints", "latest_checkpoint",
    "save_step", "flatten_tree", "config_to_dict", "first_config_difference",
]

FORMAT = "facejax-checkpoint"
FORMAT_VERSION = 1
TENSORS_FILE = "tensors.safetensors"
META_FILE = "meta.json"
_STEP_DIR = re.compile(r"^step_(\d+)$")
_LEFTOVER_STEP = re.compile(r"^\.(step_\d+)\.(?:tmp|old)-")
_TREES = ("params", "opt_state", "ema_params")
# safetensors' numpy reader cannot decode these; they travel as raw bits of the same width.
_BITS_ONLY = {"bfloat16": np.uint16, "float8_e4m3fn": np.uint8, "float8_e5m2": np.uint8}
_MISSING = "<missing>"
_PLAIN_NAME = re.compile(r"[A-Za-z0-9_.-]+")
PARAMS_FORMAT = "facejax-params"


class CheckpointError(ValueError):
    """A checkpoint is missing, truncated, corrupt, or does not match what the caller expects."""


class Checkpoint(NamedTuple):
    """What ``load_checkpoint`` returns. ``config`` is the stored config as a plain dict."""
    params: Any
    opt_state: Any
    step: int
    config: dict | None
    key: Any
    metadata: dict
    ema_params: Any = None


# ----------------------------------------------------------------------------- trees <-> flat


def _key_str(entry) -> tuple[str, str]:
    """(segment, kind) for one path entry; kind 'd' dict, 's' sequence, 'a' attribute."""
    if isinstance(entry, jax.tree_util.DictKey):
        seg, kind = str(entry.key), "d"
    elif isinstance(entry, jax.tree_util.SequenceKey):
        seg, kind = str(entry.idx), "s"
    elif isinstance(entry, jax.tree_util.GetAttrKey):
        seg, kind = entry.name, "a"
    elif isinstance(entry, jax.tree_util.FlattenedIndexKey):
        seg, kind = str(entry.key), "s"
    else:
        raise ValueError(f"unsupported pytree path entry {entry!r}")
    if not seg or "/" in seg:
        raise ValueError(f"pytree key {seg!r} cannot be stored: keys must be non-empty and contain no '/'")
    return seg, kind


def _paths(tree, prefix: str) -> tuple[list[tuple[str, str, Any]], Any]:
    """[(flat_key, kinds, leaf)] in flatten order, and the treedef."""
    flat, treedef = jax.tree_util.tree_flatten_with_path(tree)
    out = []
    for path, leaf in flat:
        segs = [_key_str(e) for e in path]
        key = "/".join([prefix] + [s for s, _ in segs])
        out.append((key, "".join(k for _, k in segs), leaf))
    return out, treedef


def _to_numpy(key: str, leaf) -> np.ndarray:
    if isinstance(leaf, jax.Array) and jax.dtypes.issubdtype(leaf.dtype, jax.dtypes.prng_key):
        raise ValueError(f"{key}: PRNG key leaves are not stored in trees; pass the key as key=")
    a = np.asarray(leaf)
    # not np.ascontiguousarray: it turns 0-d arrays into shape (1,)
    return a if a.flags.c_contiguous else a.copy(order="C")


def _flatten(tree, prefix: str) -> tuple[dict[str, np.ndarray], dict[str, str]]:
    entries, _ = _paths(tree, prefix)
    flat, kinds = {}, {}
    for key, kind, leaf in entries:
        if key in flat:
            raise ValueError(f"two leaves flatten to the same key {key!r}")
        flat[key], kinds[key] = _to_numpy(key, leaf), kind
    return flat, kinds


def flatten_tree(tree, prefix: str) -> dict[str, np.ndarray]:
    """Flatten a pytree to ``{"prefix/a/b/0/c": array}`` (numpy, flatten order)."""
    return _flatten(tree, prefix)[0]


def _unflatten(items: list[tuple[list[str], str, Any]]):
    """Rebuild nested dicts/lists from (segments, kinds, value); attribute fields become dict keys.
    A level becomes a list only when all its entries are sequence indices 0..n-1."""
    if len(items) == 1 and not items[0][0]:
        return items[0][2]
    groups: dict[str, list] = {}
    is_seq = True
    for segs, kinds, value in items:
        groups.setdefault(segs[0], []).append((segs[1:], kinds[1:], value))
        is_seq = is_seq and kinds[0] == "s"
    children = {k: _unflatten(v) for k, v in groups.items()}
    if is_seq and sorted(children) == sorted(str(i) for i in range(len(children))):
        return [children[str(i)] for i in range(len(children))]
    return children


def _template_dtype(leaf) -> np.dtype:
    return np.dtype(leaf.dtype) if hasattr(leaf, "dtype") else np.asarray(leaf).dtype


def _restore(name: str, tensors: dict, meta_entries: dict, template, path: Path):
    prefix = name
    keys = [k for k in tensors if k == prefix or k.startswith(prefix + "/")]
    if template is None:
        if not keys:
            return None
        items = [(k.split("/")[1:], meta_entries[k]["kinds"], jnp.asarray(tensors[k])) for k in keys]
        return _unflatten(items)
    entries, treedef = _paths(template, prefix)
    leaves = []
    for key, _, tleaf in entries:
        if key not in tensors:
            raise CheckpointError(f"{path}: template key {key!r} is not in the checkpoint "
                                  f"(expected shape {tuple(np.shape(tleaf))})")
        arr = tensors[key]
        tshape, tdtype = tuple(np.shape(tleaf)), _template_dtype(tleaf)
        if arr.shape != tshape:
            raise CheckpointError(f"{path}: shape mismatch at {key!r}: checkpoint has {arr.shape}, "
                                  f"template has {tshape}")
        if arr.dtype != tdtype:
            raise CheckpointError(f"{path}: dtype mismatch at {key!r}: checkpoint has {arr.dtype}, "
                                  f"template has {tdtype}")
        leaves.append(jnp.asarray(arr))
    wanted = {k for k, _, _ in entries}
    extra = [k for k in keys if k not in wanted]
    if extra:
        raise CheckpointError(f"{path}: checkpoint key {extra[0]!r} (shape {tensors[extra[0]].shape}) "
                              f"is not in the template ({len(extra)} extra key(s))")
    return jax.tree_util.tree_unflatten(treedef, leaves)


# ----------------------------------------------------------------------------- configs and keys


def config_to_dict(config) -> dict | None:
    """A dataclass (via ``dataclasses.asdict``) or mapping as a JSON-normalised dict (tuples -> lists)."""
    if config is None:
        return None
    if dataclasses.is_dataclass(config) and not isinstance(config, type):
        config = dataclasses.asdict(config)
    if not isinstance(config, dict):
        raise ValueError(f"config must be a dataclass instance or a dict, got {type(config).__name__}")
    try:
        return json.loads(json.dumps(config))
    except TypeError as e:
        raise ValueError(f"config is not JSON-serialisable: {e}") from None


def _flat_config(d, prefix=""):
    out = {}
    for k, v in d.items():
        name = f"{prefix}{k}"
        if isinstance(v, dict):
            out.update(_flat_config(v, name + "."))
        else:
            out[name] = v
    return out


def first_config_difference(a, b, *, ignore=()) -> tuple[str, Any, Any] | None:
    """First field (dotted for nested configs) where configs ``a`` and ``b`` differ, with both values;
    None when equal. Fields named in ``ignore`` are skipped; a field absent on one side reads '<missing>'."""
    fa, fb = _flat_config(config_to_dict(a) or {}), _flat_config(config_to_dict(b) or {})
    for name in list(fa) + [k for k in fb if k not in fa]:
        if name in ignore:
            continue
        va, vb = fa.get(name, _MISSING), fb.get(name, _MISSING)
        if va != vb:
            return name, va, vb
    return None


def _key_to_json(key):
    if key is None:
        return None
    key = jnp.asarray(key) if not isinstance(key, jax.Array) else key
    if jax.dtypes.issubdtype(key.dtype, jax.dtypes.prng_key):
        data = np.asarray(jax.random.key_data(key))
        impl = str(jax.random.key_impl(key))
    else:
        data, impl = np.asarray(key), None
    if data.dtype != np.uint32:
        raise ValueError(f"key must be a PRNG key or uint32 key data, got dtype {data.dtype}")
    return {"impl": impl, "shape": list(data.shape), "data": data.ravel().tolist()}


def _key_from_json(d):
    if d is None:
        return None
    data = jnp.asarray(np.asarray(d["data"], np.uint32).reshape(d["shape"]))
    return jax.random.wrap_key_data(data, impl=d["impl"]) if d["impl"] else data


# ----------------------------------------------------------------------------- atomic files


def _checkpoint_like(path: Path) -> bool:
    """Whether the existing ``path`` may be replaced by a save: an empty folder, or one holding
    nothing but a checkpoint's two files with metadata of this format (even a corrupt one)."""
    if path.is_symlink() or not path.is_dir():
        return False
    names = set(os.listdir(path))
    if not names:
        return True
    if not names <= {TENSORS_FILE, META_FILE} or META_FILE not in names:
        return False
    head = (path / META_FILE).read_bytes()[:4096]
    return f'"format": "{FORMAT}"'.encode() in head


def _write_checkpoint_dir(final: Path, files: dict[str, bytes]) -> None:
    """Build ``final`` under a hidden temporary sibling, then publish it (see :mod:`facejax.atomic`)."""
    final.parent.mkdir(parents=True, exist_ok=True)
    atomic.recover(final)
    if final.exists() or final.is_symlink():
        if not _checkpoint_like(final):
            what = "a file" if final.is_file() else "a folder that is not a facejax checkpoint"
            raise CheckpointError(f"{final} exists and is {what}; refusing to replace it "
                                  "(save to a new path, or move it away yourself)")
    tmp = atomic.temp_sibling(final)
    tmp.mkdir()
    try:
        for name, data in files.items():
            with open(tmp / name, "wb") as f:
                f.write(data)
                f.flush()
                os.fsync(f.fileno())
        atomic.publish_dir(tmp, final)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


def _recover_quietly(path: Path) -> None:
    """Readers repair a crashed writer's leftovers when they can; a read-only folder is fine."""
    try:
        atomic.recover(path)
    except OSError:
        pass


def _encode(flat: dict[str, np.ndarray]) -> tuple[bytes, dict]:
    stored, entries = {}, {}
    for k, a in flat.items():
        entries[k] = {"shape": list(a.shape), "dtype": a.dtype.name}
        stored[k] = a.view(_BITS_ONLY[a.dtype.name]) if a.dtype.name in _BITS_ONLY else a
    return safetensors.numpy.save(stored), entries


def _decode(blob: bytes, entries: dict, where: Path) -> dict[str, np.ndarray]:
    try:
        raw = safetensors.numpy.load(blob)
    except Exception as e:  # the parser's own exception types vary between versions
        raise CheckpointError(f"{where}: cannot parse safetensors data: {e}") from None
    if set(raw) != set(entries):
        missing = sorted(set(entries) - set(raw)) or sorted(set(raw) - set(entries))
        raise CheckpointError(f"{where}: tensor keys disagree with the metadata (e.g. {missing[0]!r})")
    out = {}
    for k, a in raw.items():
        name = entries[k]["dtype"]
        out[k] = a.view(getattr(ml_dtypes, name)) if name in _BITS_ONLY else a
    return out


# ----------------------------------------------------------------------------- checkpoints


def save_checkpoint(path, *, params, opt_state=None, step: int = 0, config=None, key=None,
                    metadata: dict | None = None, ema_params=None) -> Path:
    """Write one checkpoint directory at ``path`` atomically (replacing one already there).

    params / opt_state / ema_params: pytrees of arrays (any shapes; leaves stored as-is).
    config: a dataclass or dict, stored as a dict. key: a typed PRNG key or uint32 key data.
    metadata: JSON-serialisable dict. Returns the checkpoint path.
    """
    path = Path(path)
    if int(step) != step or step < 0:
        raise ValueError(f"step must be a non-negative integer, got {step!r}")
    flat, kinds = {}, {}
    for name, tree in zip(_TREES, (params, opt_state, ema_params)):
        if tree is not None:
            f, k = _flatten(tree, name)
            flat.update(f)
            kinds.update(k)
    blob, entries = _encode(flat)
    for k in entries:
        entries[k]["kinds"] = kinds[k]
    meta = {
        "format": FORMAT, "version": FORMAT_VERSION, "step": int(step),
        "config": config_to_dict(config), "key": _key_to_json(key), "metadata": metadata or {},
        "trees": [n for n, t in zip(_TREES, (params, opt_state, ema_params)) if t is not None],
        "tensors": {"file": TENSORS_FILE, "sha256": hashlib.sha256(blob).hexdigest(), "bytes": len(blob)},
        "entries": entries,
    }
    try:
        meta_bytes = json.dumps(meta, indent=1).encode()
    except TypeError as e:
        raise ValueError(f"metadata is not JSON-serialisable: {e}") from None
    _write_checkpoint_dir(path, {TENSORS_FILE: blob, META_FILE: meta_bytes})
    return path


def read_metadata(path) -> dict:
    """The checkpoint's metadata (meta.json), format- and structure-checked; tensors are not read."""
    path = Path(path)
    _recover_quietly(path)
    meta_path = path / META_FILE
    if not meta_path.is_file():
        hint = " (a file, not a checkpoint folder)" if path.is_file() else ""
        raise CheckpointError(f"{path}: not a checkpoint ({META_FILE} is missing){hint}")
    try:
        meta = json.loads(meta_path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise CheckpointError(f"{meta_path}: corrupt metadata ({e})") from None
    if not isinstance(meta, dict):
        raise CheckpointError(f"{meta_path}: expected a JSON object, found {type(meta).__name__}")
    if meta.get("format") != FORMAT:
        raise CheckpointError(f"{meta_path}: format is {meta.get('format')!r}, expected {FORMAT!r}")
    if not _is_int(meta.get("version")) or meta["version"] > FORMAT_VERSION:
        raise CheckpointError(f"{meta_path}: format version {meta.get('version')!r} is newer than "
                              f"this reader ({FORMAT_VERSION})")
    _check_meta(meta, meta_path)
    return meta


def _is_int(x) -> bool:
    return isinstance(x, int) and not isinstance(x, bool)


def _check_meta(meta: dict, where: Path) -> None:
    """Every field ``load_checkpoint`` reads has the type and form ``save_checkpoint`` writes."""
    def bad(field, expected, found):
        raise CheckpointError(f"{where}: field {field!r} must be {expected}, found {found!r}"[:400])

    if not _is_int(meta.get("step")) or meta["step"] < 0:
        bad("step", "a non-negative integer", meta.get("step"))
    for field in ("config", "metadata"):
        v = meta.get(field, _MISSING)
        if not (isinstance(v, dict) or (field == "config" and v is None)):
            bad(field, "an object" + (" or null" if field == "config" else ""), v)
    key = meta.get("key", _MISSING)
    if key is not None:
        if not (isinstance(key, dict) and isinstance(key.get("shape"), list)
                and all(_is_int(d) and d >= 0 for d in key["shape"]) and isinstance(key.get("data"), list)
                and all(_is_int(d) and 0 <= d < 2 ** 32 for d in key["data"])
                and len(key["data"]) == math.prod(key["shape"])
                and (key.get("impl") is None or isinstance(key.get("impl"), str))):
            bad("key", "null or {impl, shape, data} with uint32 data of that shape", key)
    trees = meta.get("trees")
    if not (isinstance(trees, list) and all(t in _TREES for t in trees) and len(set(trees)) == len(trees)):
        bad("trees", f"a list of distinct names from {list(_TREES)}", trees)
    t = meta.get("tensors")
    if not (isinstance(t, dict) and isinstance(t.get("file"), str) and _PLAIN_NAME.fullmatch(t["file"])
            and isinstance(t.get("sha256"), str) and re.fullmatch(r"[0-9a-f]{64}", t["sha256"])
            and _is_int(t.get("bytes")) and t["bytes"] >= 0):
        bad("tensors", "{file: a plain file name, sha256: 64 hex digits, bytes: an integer >= 0}", t)
    entries = meta.get("entries")
    if not isinstance(entries, dict):
        bad("entries", "an object mapping tensor keys to {shape, dtype, kinds}", entries)
    for k, e in entries.items():
        segs = k.split("/")
        if segs[0] not in trees:
            bad(f"entries.{k}", f"a key under one of the stored trees {trees}", k)
        if not (isinstance(e, dict) and isinstance(e.get("shape"), list)
                and all(_is_int(d) and d >= 0 for d in e["shape"]) and isinstance(e.get("dtype"), str)
                and isinstance(e.get("kinds"), str) and len(e["kinds"]) == len(segs) - 1
                and set(e["kinds"]) <= set("dsa")):
            bad(f"entries.{k}", "{shape: [ints], dtype: a name, kinds: one of d/s/a per key segment}", e)


def _read_tensors(path: Path, meta: dict, verify: bool = True) -> bytes:
    tpath = path / meta["tensors"]["file"]
    if not tpath.is_file():
        raise CheckpointError(f"{tpath}: tensor file is missing")
    blob = tpath.read_bytes()
    want = meta["tensors"]["bytes"]
    if len(blob) != want:
        raise CheckpointError(f"{tpath}: truncated or padded: expected {want} bytes, found {len(blob)}")
    if verify:
        digest = hashlib.sha256(blob).hexdigest()
        if digest != meta["tensors"]["sha256"]:
            raise CheckpointError(f"{tpath}: corrupt: sha256 is {digest}, metadata says {meta['tensors']['sha256']}")
    return blob


def verify_checkpoint(path) -> dict:
    """Check metadata, tensor-file size and sha256 without decoding arrays; returns the metadata."""
    path = Path(path)
    meta = read_metadata(path)
    _read_tensors(path, meta)
    return meta


def load_checkpoint(path, *, params_template=None, opt_state_template=None, config=None,
                    ema_params_template=None, verify: bool = True) -> Checkpoint:
    """Load a checkpoint written by ``save_checkpoint``.

    Templates (pytrees of arrays or ``jax.ShapeDtypeStruct``) fix the structure, and every key must
    match in shape and dtype with nothing extra; without one, dicts/lists are rebuilt. The EMA tree
    defaults to ``params_template``. When ``config`` is given it must equal the stored config.
    ``verify=False`` skips the sha256 of the tensor file (its size is always checked).
    Raises ``CheckpointError`` naming the file and the first problem.
    """
    path = Path(path)
    meta = read_metadata(path)
    if config is not None:
        diff = first_config_difference(config, meta["config"] or {})
        if diff is not None:
            field, given, stored = diff
            raise CheckpointError(f"{path}: config field {field!r} differs: checkpoint has {stored!r}, "
                                  f"caller has {given!r}")
    tensors = _decode(_read_tensors(path, meta, verify), meta["entries"], path / meta["tensors"]["file"])
    if ema_params_template is None:
        ema_params_template = params_template
    trees = {}
    for name, template in zip(_TREES, (params_template, opt_state_template, ema_params_template)):
        if name not in meta["trees"]:
            if template is not None and name != "ema_params":
                raise CheckpointError(f"{path}: checkpoint holds no {name}, but a template was given")
            trees[name] = None
        else:
            trees[name] = _restore(name, tensors, meta["entries"], template, path)
    return Checkpoint(params=trees["params"], opt_state=trees["opt_state"], step=meta["step"],
                      config=meta["config"], key=_key_from_json(meta["key"]),
                      metadata=meta["metadata"], ema_params=trees["ema_params"])


def _digest(flat: dict[str, np.ndarray]) -> str:
    """sha256 over the keys, dtypes, shapes and bytes of a flat tree, independent of file layout."""
    h = hashlib.sha256()
    for k in sorted(flat):
        a = np.ascontiguousarray(flat[k])
        h.update(f"{k}\0{a.dtype.str}\0{a.shape}\0".encode())
        h.update(a.tobytes())
    return h.hexdigest()


def _safetensors_header(blob: bytes) -> dict | None:
    """The JSON header of a safetensors blob, or None when it is not one."""
    if len(blob) < 8:
        return None
    n = int.from_bytes(blob[:8], "little")
    try:
        header = json.loads(blob[8:8 + n]) if 8 + n <= len(blob) else None
    except (json.JSONDecodeError, UnicodeDecodeError):
        return None
    return header if isinstance(header, dict) else None


def save_params(path, params) -> Path:
    """Write params alone as one safetensors file (keys ``a/b/0/c``, no prefix), atomically, with a
    sha256 of the arrays in its metadata. Refuses to replace anything but a safetensors file."""
    path = Path(path)
    if path.is_dir() or (path.exists() and _safetensors_header(path.read_bytes()) is None):
        raise CheckpointError(f"{path} exists and is not a safetensors file; refusing to replace it")
    flat = {k.split("/", 1)[1]: v for k, v in flatten_tree(params, "p").items()}
    if any(a.dtype.name in _BITS_ONLY for a in flat.values()):
        raise ValueError("save_params stores plain safetensors; use save_checkpoint for bfloat16/float8")
    blob = safetensors.numpy.save(flat, metadata={"format": PARAMS_FORMAT, "sha256": _digest(flat)})
    atomic.recover(path)
    atomic.write_file(path, blob)
    return path


def load_params(path, template=None, *, verify: bool = True):
    """Read a params-only safetensors file: nested dicts (all-digit keys -> lists) without a
    template, or the template's structure with every key, shape and dtype checked. Files written
    by :func:`save_params` carry a sha256 of their arrays, checked unless ``verify=False``; other
    safetensors files have none to check."""
    path = Path(path)
    try:
        blob = path.read_bytes()
    except FileNotFoundError:
        raise CheckpointError(f"{path}: file is missing") from None
    except IsADirectoryError:
        raise CheckpointError(f"{path}: is a folder, expected a safetensors file") from None
    try:
        raw = safetensors.numpy.load(blob)
    except Exception as e:
        raise CheckpointError(f"{path}: cannot parse safetensors data (truncated or corrupt?): {e}") from None
    meta = (_safetensors_header(blob) or {}).get("__metadata__") or {}
    if verify and isinstance(meta, dict) and meta.get("format") == PARAMS_FORMAT:
        digest = _digest(raw)
        if digest != meta.get("sha256"):
            raise CheckpointError(f"{path}: corrupt: sha256 of the arrays is {digest}, the file says "
                                  f"{meta.get('sha256')!r}")
    tensors = {f"params/{k}": v for k, v in raw.items()}
    entries = {k: {"kinds": "".join("s" if s.isdigit() else "d" for s in k.split("/")[1:])} for k in tensors}
    return _restore("params", tensors, entries, template, path)


# ----------------------------------------------------------------------------- run directories


def checkpoint_path(run_dir, step: int) -> Path:
    """``run_dir/step_XXXXXXXX`` (zero-padded so names sort by step)."""
    return Path(run_dir) / f"step_{int(step):08d}"


def list_checkpoints(run_dir) -> list[tuple[int, Path]]:
    """Complete checkpoints in ``run_dir`` (those with metadata), oldest first; hidden temps ignored.
    Leftovers of crashed saves are repaired first (:func:`facejax.atomic.recover`)."""
    run_dir = Path(run_dir)
    if not run_dir.is_dir():
        return []
    for name in {m.group(1) for p in run_dir.iterdir() if (m := _LEFTOVER_STEP.match(p.name))}:
        _recover_quietly(run_dir / name)
    found = []
    for p in run_dir.iterdir():
        m = _STEP_DIR.match(p.name)
        if m and p.is_dir() and (p / META_FILE).is_file():
            found.append((int(m.group(1)), p))
    return sorted(found)


def latest_checkpoint(run_dir, *, verify: bool = True) -> Path | None:
    """The newest checkpoint in ``run_dir`` that passes ``verify_checkpoint`` (a warning names each
    corrupt one skipped), or None when there is none."""
    for _, p in reversed(list_checkpoints(run_dir)):
        if not verify:
            return p
        try:
            verify_checkpoint(p)
            return p
        except CheckpointError as e:
            warnings.warn(f"skipping unreadable checkpoint: {e}", stacklevel=2)
    return None


def save_step(run_dir, step: int, *, params, opt_state=None, config=None, key=None,
              metadata: dict | None = None, ema_params=None, keep: int | None = 3) -> Path:
    """Save ``run_dir/step_XXXXXXXX`` and delete all but the newest ``keep`` checkpoints
    (``keep=None`` keeps all). The new checkpoint is complete before any old one is removed."""
    if keep is not None and keep < 1:
        raise ValueError(f"keep must be >= 1 or None, got {keep}")
    path = save_checkpoint(checkpoint_path(run_dir, step), params=params, opt_state=opt_state, step=step,
                           config=config, key=key, metadata=metadata, ema_params=ema_params)
    if keep is not None:
        for _, old in list_checkpoints(run_dir)[:-keep]:
            if old == path:
                continue
            # Hide first, so a crash mid-delete never leaves a half-removed checkpoint visible;
            # the hidden name is a leftover that the next listing deletes.
            trash = atomic.temp_sibling(old)
            os.replace(old, trash)
            shutil.rmtree(trash, ignore_errors=True)
    return path


def jsonable(x):
    """``x`` with numpy / JAX arrays and scalars turned into lists and Python numbers, mapping keys into
    strings and tuples into lists, recursively, so ``json.dumps`` accepts it (NaN stays NaN)."""
    if isinstance(x, dict) or hasattr(x, "items"):
        return {str(k): jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [jsonable(v) for v in x]
    if isinstance(x, (np.ndarray, jax.Array)):
        return np.asarray(x).tolist()
    if isinstance(x, np.generic):
        return x.item()
    return x
