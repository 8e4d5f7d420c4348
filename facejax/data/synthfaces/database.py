"""Build, save and load a SynthFaceDB database: identities x expressions with every ground truth.

On disk (one folder)::

    manifest.json          generator version, config (with the seed), expression names, vertex count,
                           train/validation splits, units
    identities.npz         the identity parameters (leading axis = identity)
    topology.npz           uv (V, 2), faces (F, 3): the mesh all static shapes share
    verts.npy              (I, E, V, 3) float32 mm
    albedo.npy             (I, E, V, 3) float16 linear RGB
    landmarks_ibug68.npy   (I, E, 68, 3) float32 mm;  landmarks_studio89.npy (I, E, 89, 3)
    skull.npy, thickness.npy   (I, V, 3) mm and (I, V) mm
    performances.npz       weights (sum T, 24), rotvec/translation (sum T, 3), offsets, subject, kind
    perf_verts.npy         (sum T, V, 3) float32, only with ``store_performance_meshes=True``

Performance meshes are otherwise regenerated on demand by :func:`performance_meshes`; the generator is
deterministic, so they are exact either way. Arrays are memory-mapped on load.

**Crash safety.** A build writes into a hidden sibling ``.NAME.partial`` and, once every file and
the manifest (with each file's size and sha256) are there, publishes it onto ``NAME`` atomically
(:func:`facejax.atomic.publish_dir`). So ``NAME`` only ever holds a complete database, the old one
or the new one, whatever moment a build is killed at; rerunning the same build resumes the partial
folder at the next identity (and performance sequence) and ends byte-identical to an uninterrupted
build. A folder holding another database is replaced only with ``overwrite=True``, and one holding
anything else never.
"""

from __future__ import annotations

import dataclasses
import fcntl
import hashlib
import io as _bytes_io
import json
import os
import shutil
from dataclasses import dataclass
from pathlib import Path
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from tqdm.auto import tqdm

from facejax import atomic
from facejax.data import synthfaces as sf
from facejax.data.synthfaces.landmarks import landmark_uv
from facejax.data.synthfaces import performance as perf

__all__ = ["DatabaseConfig", "Database", "build_database", "load_database", "default_database", "sample_performances",
           "performance_meshes", "cache_dir", "DATA_FILES", "MANIFEST"]


@dataclass(frozen=True)
class DatabaseConfig:
    """What to generate. The default is the embedded default database of the thesis's size."""
    n_identities: int = 224
    resolution: str = "5k"
    seed: int = 0
    n_validation: int = 24
    n_performance_subjects: int = 20
    n_sequences: int = 100
    frames: tuple[int, int] = (100, 600)
    store_performance_meshes: bool = False

    def __post_init__(self):
        def check(name, ok, expected):
            if not ok:
                raise ValueError(f"DatabaseConfig.{name} must be {expected}, got {getattr(self, name)!r}")

        is_int = lambda x: isinstance(x, (int, np.integer)) and not isinstance(x, (bool, np.bool_))
        check("n_identities", is_int(self.n_identities) and self.n_identities >= 1, "an integer >= 1")
        r = self.resolution
        check("resolution", r in sf.topology.RESOLUTIONS if isinstance(r, str) else is_int(r) and r >= 4,
              f"one of {sorted(sf.topology.RESOLUTIONS)} or an integer vertex count >= 4")
        check("seed", is_int(self.seed) and self.seed >= 0, "an integer >= 0")
        check("n_validation", is_int(self.n_validation) and 0 <= self.n_validation < self.n_identities,
              f"an integer in [0, n_identities={self.n_identities})")
        check("n_performance_subjects", is_int(self.n_performance_subjects) and self.n_performance_subjects >= 1,
              "an integer >= 1")
        check("n_sequences", is_int(self.n_sequences) and self.n_sequences >= 0, "an integer >= 0")
        f = self.frames
        check("frames", isinstance(f, (tuple, list)) and len(f) == 2 and all(map(is_int, f)) and 1 <= f[0] <= f[1],
              "(min, max) frame counts with 1 <= min <= max")
        object.__setattr__(self, "frames", (int(f[0]), int(f[1])))
        check("store_performance_meshes", isinstance(self.store_performance_meshes, bool), "True or False")

    def digest(self) -> str:
        text = json.dumps(dataclasses.asdict(self), sort_keys=True) + sf.GENERATOR_VERSION
        return hashlib.sha256(text.encode()).hexdigest()[:12]


@dataclass(frozen=True)
class Database:
    """A loaded database; array fields as documented in this module's docstring."""
    path: Path
    config: DatabaseConfig
    identities: dict
    uv: np.ndarray
    faces: np.ndarray
    verts: np.ndarray
    albedo: np.ndarray
    landmarks: dict
    skull: np.ndarray
    thickness: np.ndarray
    performances: dict
    train: np.ndarray
    validation: np.ndarray

    @property
    def n_sequences(self) -> int:
        return len(self.performances["offsets"]) - 1

    def sequence(self, k: int) -> dict:
        """Blendweights (T, 24), head motion and subject of performance ``k``."""
        a, b = self.performances["offsets"][k], self.performances["offsets"][k + 1]
        return {"weights": self.performances["weights"][a:b], "rotvec": self.performances["rotvec"][a:b],
                "translation": self.performances["translation"][a:b],
                "subject": int(self.performances["subject"][k]), "kind": str(self.performances["kind"][k])}


def cache_dir() -> Path:
    """Where :func:`default_database` keeps its build: ``$FACEJAX_CACHE`` or ``~/.cache/facejax``."""
    return Path(os.environ.get("FACEJAX_CACHE", Path.home() / ".cache" / "facejax"))


def _chunks(n, size):
    return [(i, min(i + size, n)) for i in range(0, n, size)]


@jax.jit
def _per_identity(ident, uv, lm68, lm89, bs):
    nt = sf.surface.neutral(ident, uv)
    r = sf.rig(ident)
    deform = lambda q, b: sf.expressions.deform(ident, q, b, r)
    n68, n89 = sf.surface.neutral(ident, lm68), sf.surface.neutral(ident, lm89)
    verts = jax.vmap(lambda b: deform(nt, b))(bs)
    alb = jax.vmap(lambda b: sf.albedo(ident, uv, b))(bs)
    l68 = jax.vmap(lambda b: deform(n68, b))(bs)
    l89 = jax.vmap(lambda b: deform(n89, b))(bs)
    return verts, alb, l68, l89, sf.surface.skull(ident, uv), sf.skin_thickness(ident, uv)


def sample_performances(cfg: DatabaseConfig, key):
    """The performances of ``cfg`` drawn from ``key`` (blendweights over the 24 expressions, head motion,
    offsets, subjects, kinds), as :func:`build_database` stores them; other face models' databases draw
    the same (:mod:`facejax.synth.face_database`)."""
    subjects = np.arange(min(cfg.n_performance_subjects, cfg.n_identities))
    rng = np.random.default_rng(cfg.seed + 1)
    weights, rot, trans, offsets, subj, kinds = [], [], [], [0], [], []
    keys = jax.random.split(key, max(cfg.n_sequences, 1))
    for k in range(cfg.n_sequences):
        n = int(rng.integers(cfg.frames[0], cfg.frames[1] + 1))
        kind = perf.KINDS[k % len(perf.KINDS)]
        kw, kh = jax.random.split(keys[k])
        weights.append(np.asarray(perf.performance(kw, n, kind), np.float32))
        rv, tr = perf.head_motion(kh, n)
        rot.append(np.asarray(rv, np.float32))
        trans.append(np.asarray(tr, np.float32))
        offsets.append(offsets[-1] + n)
        subj.append(int(subjects[k % len(subjects)]))
        kinds.append(kind)
    cat = lambda xs, w: np.concatenate(xs) if xs else np.zeros((0, w), np.float32)
    return {"weights": cat(weights, sf.N_EXPRESSIONS), "rotvec": cat(rot, 3), "translation": cat(trans, 3),
            "offsets": np.asarray(offsets, np.int64), "subject": np.asarray(subj, np.int64),
            "kind": np.asarray(kinds, dtype="U16")}


# The files of a database folder; a folder holding only these may be replaced with overwrite=True.
DATA_FILES = ("identities.npz", "topology.npz", "verts.npy", "albedo.npy", "landmarks_ibug68.npy",
              "landmarks_studio89.npy", "skull.npy", "thickness.npy", "performances.npz", "perf_verts.npy")
MANIFEST = "manifest.json"
_STATE = ".build.json"          # inside the partial folder only: the config and how far it got


def _file_record(path: Path) -> dict:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 22), b""):
            h.update(block)
    return {"bytes": path.stat().st_size, "sha256": h.hexdigest()}


def _npz_bytes(arrays: dict) -> bytes:
    buf = _bytes_io.BytesIO()
    np.savez(buf, **arrays)
    return buf.getvalue()


def _config_json(cfg: DatabaseConfig) -> dict:
    return json.loads(json.dumps(dataclasses.asdict(cfg)))


def _read_manifest(path: Path) -> dict:
    """The manifest of a database folder, with the fields a loader needs checked."""
    mpath = path / MANIFEST
    try:
        man = json.loads(mpath.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise ValueError(f"{mpath}: not valid JSON ({e}); the folder is not a usable SynthFaceDB database") from None
    except OSError as e:
        raise ValueError(f"{mpath}: cannot read it ({e.strerror})") from None
    if not isinstance(man, dict):
        raise ValueError(f"{mpath}: expected a JSON object, found {type(man).__name__}")
    for key, kind in (("generator_version", str), ("config", dict), ("n_vertices", int), ("train", list),
                      ("validation", list), ("expressions", list)):
        if not isinstance(man.get(key), kind):
            raise ValueError(f"{mpath}: field {key!r} must be a {kind.__name__}, found {man.get(key)!r}"[:300])
    if "files" in man and not (isinstance(man["files"], dict) and all(
            isinstance(r, dict) and isinstance(r.get("bytes"), int) and isinstance(r.get("sha256"), str)
            for r in man["files"].values())):
        raise ValueError(f"{mpath}: field 'files' must map file names to {{bytes, sha256}}")
    return man


class _Inputs(NamedTuple):
    identities: dict
    topology: sf.topology.Topology
    uv: jnp.ndarray
    blendweights: jnp.ndarray
    lm68_uv: jnp.ndarray
    lm89_uv: jnp.ndarray
    performances: dict
    order: np.ndarray              # identity permutation: the first n_validation are held out


def _inputs(cfg: DatabaseConfig) -> _Inputs:
    """Everything drawn from the seed before any mesh is generated."""
    key_id, key_perf, key_split = jax.random.split(jax.random.PRNGKey(cfg.seed), 3)
    top = sf.topology.grid_for(cfg.resolution)
    return _Inputs(sf.sample_identities(key_id, cfg.n_identities), top, jnp.asarray(top.uv),
                   jnp.eye(sf.N_EXPRESSIONS), jnp.asarray(landmark_uv("ibug68")),
                   jnp.asarray(landmark_uv("studio89")), sample_performances(cfg, key_perf),
                   np.asarray(jax.random.permutation(key_split, cfg.n_identities)))


def _folder_state(out: Path, cfg: DatabaseConfig) -> str:
    """What ``out`` holds: "free", "same" (this database, complete), "other" (another database, or
    an unfinished build of the old kind), or raise when it holds anything else."""
    if not out.exists() and not out.is_symlink():
        return "free"
    if out.is_symlink() or not out.is_dir():
        raise ValueError(f"{out} exists and is not a folder; refusing to build a database over it")
    names = set(os.listdir(out))
    if not names:
        return "free"
    foreign = sorted(names - set(DATA_FILES) - {MANIFEST, _STATE})
    if foreign:
        raise ValueError(f"{out} holds files that are not a SynthFaceDB database (e.g. {foreign[0]!r}); "
                         "refusing to replace it: build into another folder")
    if MANIFEST in names:
        try:
            man = _read_manifest(out)
        except ValueError:
            return "other"
        if man["generator_version"] == sf.GENERATOR_VERSION and man["config"] == _config_json(cfg) \
                and "files" in man:
            return "same"
    return "other"


def _lock(folder: Path) -> int:
    """An exclusive lock on ``folder`` (released when the process ends, killed or not)."""
    fd = os.open(folder, os.O_RDONLY)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        os.close(fd)
        raise ValueError(f"another process is building into {folder}; wait for it to finish") from None
    return fd


def _clear(folder: Path) -> None:
    for p in folder.iterdir():
        shutil.rmtree(p) if p.is_dir() and not p.is_symlink() else p.unlink()


def build_database(config: DatabaseConfig = DatabaseConfig(), out_dir: str | os.PathLike = "synthfacedb",
                   *, progress: bool = True, overwrite: bool = False) -> Path:
    """Generate the database described by ``config`` into ``out_dir``; returns the folder.

    Crash-safe and resumable (module docstring): a killed build leaves ``out_dir`` as it was, and
    the same call again continues where it stopped. A folder that already holds this database is
    returned as it is; one holding another database raises unless ``overwrite=True``; a file or a
    folder with other content always raises ``ValueError``.
    """
    if not isinstance(config, DatabaseConfig):
        raise ValueError(f"config must be a DatabaseConfig, got {type(config).__name__}")
    out = Path(out_dir)
    out.parent.mkdir(parents=True, exist_ok=True)
    atomic.recover(out)
    state = _folder_state(out, config)
    if state == "same":
        return out
    if state == "other" and not overwrite:
        raise ValueError(f"{out} holds another SynthFaceDB database (or an unfinished one); pass "
                         "overwrite=True to replace it, or build into another folder")
    partial = out.parent / f".{out.name}.partial"
    partial.mkdir(exist_ok=True)
    fd = _lock(partial)
    try:
        _build_into(partial, config, progress)
        atomic.publish_dir(partial, out)
    finally:
        os.close(fd)
    return out


def _build_into(part: Path, cfg: DatabaseConfig, progress: bool) -> None:
    """Fill the partial folder ``part``, resuming what a killed build of the same config left."""
    want = {"generator_version": sf.GENERATOR_VERSION, "config": _config_json(cfg)}
    for p in part.iterdir():                       # temporaries of a killed write: ours, private
        if p.name not in DATA_FILES + (MANIFEST, _STATE):
            shutil.rmtree(p) if p.is_dir() and not p.is_symlink() else p.unlink()
    st = {}
    if (part / _STATE).exists():
        try:
            st = json.loads((part / _STATE).read_text())
        except (json.JSONDecodeError, UnicodeDecodeError):
            st = {}
    if _folder_state(part, cfg) == "same":          # the manifest is written last: finished, not published
        (part / _STATE).unlink(missing_ok=True)
        return
    resume = isinstance(st, dict) and {k: st.get(k) for k in want} == want
    if not resume:
        _clear(part)                               # nothing, or a build of another config
    inp = _inputs(cfg)
    idents, top, perfs = inp.identities, inp.topology, inp.performances
    uv, bs, l68, l89 = inp.uv, inp.blendweights, inp.lm68_uv, inp.lm89_uv
    I, E, V = cfg.n_identities, sf.N_EXPRESSIONS, len(top.uv)
    specs = {"verts.npy": ((I, E, V, 3), np.float32), "albedo.npy": ((I, E, V, 3), np.float16),
             "landmarks_ibug68.npy": ((I, E, 68, 3), np.float32),
             "landmarks_studio89.npy": ((I, E, 89, 3), np.float32),
             "skull.npy": ((I, V, 3), np.float32), "thickness.npy": ((I, V), np.float32)}
    if cfg.store_performance_meshes:
        specs["perf_verts.npy"] = ((len(perfs["weights"]), V, 3), np.float32)
    if resume:
        arrays = {n: np.load(part / n, mmap_mode="r+") for n in specs}
    else:
        arrays = {n: np.lib.format.open_memmap(part / n, mode="w+", dtype=dt, shape=shape)
                  for n, (shape, dt) in specs.items()}
        st = {**want, "identities": 0, "sequences": 0}
        atomic.write_file(part / _STATE, json.dumps(st).encode())

    def record(**done):
        for a in arrays.values():
            a.flush()
        st.update(done)
        atomic.write_file(part / _STATE, json.dumps(st).encode())

    names = ("verts.npy", "albedo.npy", "landmarks_ibug68.npy", "landmarks_studio89.npy", "skull.npy",
             "thickness.npy")
    for i in tqdm(range(st["identities"], I), desc="identities", disable=not progress,
                  initial=st["identities"], total=I):
        ident = jax.tree.map(lambda x: x[i], idents)
        for name, x in zip(names, _per_identity(ident, uv, l68, l89, bs)):
            arrays[name][i] = np.asarray(x)
        record(identities=i + 1)
    if cfg.store_performance_meshes:
        pv = arrays["perf_verts.npy"]
        n_seq = len(perfs["offsets"]) - 1
        for k in tqdm(range(st["sequences"], n_seq), desc="performances", disable=not progress,
                      initial=st["sequences"], total=n_seq):
            a, b = perfs["offsets"][k], perfs["offsets"][k + 1]
            pv[a:b] = _sequence_meshes(jax.tree.map(lambda x: x[perfs["subject"][k]], idents), uv,
                                       perfs["weights"][a:b], perfs["rotvec"][a:b], perfs["translation"][a:b])
            record(sequences=k + 1)
    del arrays
    atomic.write_file(part / "identities.npz", _npz_bytes({k: np.asarray(v) for k, v in idents.items()}))
    atomic.write_file(part / "topology.npz", _npz_bytes({"uv": top.uv, "faces": top.faces}))
    atomic.write_file(part / "performances.npz", _npz_bytes(perfs))
    order = inp.order
    files = {n: _file_record(part / n) for n in DATA_FILES if (part / n).exists()}
    manifest = {"generator_version": sf.GENERATOR_VERSION, "config": dataclasses.asdict(cfg),
                "expressions": list(sf.EXPRESSIONS), "n_vertices": V,
                "validation": sorted(order[: cfg.n_validation].tolist()),
                "train": sorted(order[cfg.n_validation:].tolist()), "units": "mm, linear RGB",
                "files": files}
    atomic.write_file(part / MANIFEST, json.dumps(manifest, indent=1).encode())
    (part / _STATE).unlink()                       # the published folder holds only the database


@jax.jit
def _sequence_meshes_jit(ident, uv, weights, rotvec, translation):
    nt = sf.surface.neutral(ident, uv)
    r = sf.rig(ident)
    def frame(b, rv, t):
        return perf.apply_rigid(sf.expressions.deform(ident, nt, b, r), rv, t)
    return jax.lax.map(lambda a: frame(*a), (weights, rotvec, translation))


def _sequence_meshes(ident, uv, weights, rotvec, translation):
    return np.asarray(_sequence_meshes_jit(ident, uv, jnp.asarray(weights), jnp.asarray(rotvec), jnp.asarray(translation)))


def performance_meshes(db: Database, k: int, *, rigid: bool = True) -> np.ndarray:
    """(T, V, 3) mm meshes of performance ``k``: stored ones when the database has them, else
    regenerated exactly. ``rigid=False`` leaves out the head motion."""
    if not 0 <= k < db.n_sequences:
        raise ValueError(f"performance index must be in [0, {db.n_sequences}), got {k}")
    seq = db.sequence(k)
    stored = db.path / "perf_verts.npy"
    if rigid and stored.exists():
        a, b = db.performances["offsets"][k], db.performances["offsets"][k + 1]
        return np.load(stored, mmap_mode="r")[a:b]
    ident = jax.tree.map(lambda x: jnp.asarray(x[seq["subject"]]), db.identities)
    rv, tr = seq["rotvec"], seq["translation"]
    if not rigid:
        rv, tr = np.zeros_like(rv), np.zeros_like(tr)
    return _sequence_meshes(ident, jnp.asarray(db.uv), seq["weights"], rv, tr)


def _load_array(path: Path, name: str, shape: tuple, record: dict | None, verify: bool):
    """Memory-map ``name``, checking its size (and sha256 when ``verify``) against the manifest's
    record and its shape against the config; every failure names the file."""
    f = path / name
    if not f.is_file():
        raise ValueError(f"{f}: missing from the database folder")
    if record is not None:
        size = f.stat().st_size
        if size != record["bytes"]:
            raise ValueError(f"{f}: truncated or overwritten: the manifest says {record['bytes']} bytes, "
                             f"the file has {size}")
        if verify and _file_record(f)["sha256"] != record["sha256"]:
            raise ValueError(f"{f}: corrupt: its sha256 differs from the manifest's")
    try:
        a = np.load(f, mmap_mode="r") if name.endswith(".npy") else np.load(f)
        if name.endswith(".npz"):
            with a:
                a = {k: a[k] for k in a.files}
    except (ValueError, OSError, EOFError) as e:
        raise ValueError(f"{f}: not a readable numpy file ({e})") from None
    if shape is not None and a.shape != shape:
        raise ValueError(f"{f}: expected shape {shape} from the manifest's config, found {a.shape}")
    return a


def load_database(path: str | os.PathLike, *, verify: bool = False) -> Database:
    """Load a database folder written by :func:`build_database` (arrays memory-mapped).

    Checks the manifest, and every file's size against it and its shape against the config;
    ``verify=True`` also checks every file's sha256 (reads everything once). Raises ``ValueError``
    naming the file and what is wrong with it."""
    path = Path(path)
    try:
        atomic.recover(path)
    except OSError:
        pass                                       # read-only: nothing to repair from here
    manifest_path = path / MANIFEST
    if not manifest_path.exists():
        raise ValueError(f"{path} is not a complete SynthFaceDB folder: {manifest_path} is missing")
    man = _read_manifest(path)
    if man["generator_version"] != sf.GENERATOR_VERSION:
        raise ValueError(f"{path} was built by generator {man['generator_version']!r}, this is "
                         f"{sf.GENERATOR_VERSION!r}; rebuild it")
    try:
        cfg = DatabaseConfig(**man["config"])
    except (TypeError, ValueError) as e:
        raise ValueError(f"{manifest_path}: field 'config' is not a valid DatabaseConfig ({e})") from None
    files = man.get("files", {})
    I, E, V = cfg.n_identities, sf.N_EXPRESSIONS, man["n_vertices"]
    load = lambda name, shape=None: _load_array(path, name, shape, files.get(name), verify)
    idents = load("identities.npz")
    top = load("topology.npz")
    perfs = load("performances.npz")
    for name, z, keys in (("topology.npz", top, ("uv", "faces")),
                          ("performances.npz", perfs, ("weights", "rotvec", "translation", "offsets", "subject", "kind"))):
        missing = [k for k in keys if k not in z]
        if missing:
            raise ValueError(f"{path / name}: expected arrays {list(keys)}, {missing[0]!r} is missing")
    uv, faces = top["uv"], top["faces"]
    if uv.shape != (V, 2):
        raise ValueError(f"{path / 'topology.npz'}: uv has shape {uv.shape}, the manifest says {V} vertices")
    if cfg.store_performance_meshes:
        load("perf_verts.npy", (len(perfs["weights"]), V, 3))
    train, val = (np.asarray(man[k], np.int64) for k in ("train", "validation"))
    if len(train) + len(val) != I or (len(train) and not 0 <= train.min() <= train.max() < I):
        raise ValueError(f"{manifest_path}: train/validation splits do not partition the {I} identities")
    return Database(path, cfg, idents, uv, faces, load("verts.npy", (I, E, V, 3)), load("albedo.npy", (I, E, V, 3)),
                    {"ibug68": load("landmarks_ibug68.npy", (I, E, 68, 3)),
                     "studio89": load("landmarks_studio89.npy", (I, E, 89, 3))},
                    load("skull.npy", (I, V, 3)), load("thickness.npy", (I, V)), perfs, train, val)


def default_database(config: DatabaseConfig = DatabaseConfig(), *, progress: bool = True) -> Database:
    """The embedded default (224 identities x 24 expressions at ~5k vertices, 100 performances of 20
    subjects), built once into :func:`cache_dir` and loaded from there afterwards."""
    path = cache_dir() / f"synthfacedb-{config.digest()}"
    if not (path / MANIFEST).exists():
        build_database(config, path, progress=progress)
    return load_database(path)
