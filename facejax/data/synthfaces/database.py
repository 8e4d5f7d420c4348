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
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
from dataclasses import dataclass
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from tqdm.auto import tqdm

from facejax.data import synthfaces as sf
from facejax.data.synthfaces.landmarks import landmark_uv
from facejax.data.synthfaces import performance as perf

__all__ = ["DatabaseConfig", "Database", "build_database", "load_database", "default_database",
           "performance_meshes", "cache_dir"]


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


def _sample_performances(cfg: DatabaseConfig, key):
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


def build_database(config: DatabaseConfig = DatabaseConfig(), out_dir: str | os.PathLike = "synthfacedb",
                   *, progress: bool = True) -> Path:
    """Generate the database described by ``config`` into ``out_dir``; returns the folder."""
    cfg = config
    if cfg.n_identities < 1 or not 0 <= cfg.n_validation < cfg.n_identities:
        raise ValueError(f"need n_identities >= 1 and 0 <= n_validation < n_identities, got {cfg}")
    if not 1 <= cfg.frames[0] <= cfg.frames[1]:
        raise ValueError(f"frames must be (min, max) with 1 <= min <= max, got {cfg.frames}")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    key_id, key_perf, key_split = jax.random.split(jax.random.PRNGKey(cfg.seed), 3)
    idents = sf.sample_identities(key_id, cfg.n_identities)
    top = sf.topology.grid_for(cfg.resolution)
    uv = jnp.asarray(top.uv)
    bs = jnp.eye(sf.N_EXPRESSIONS)
    l68, l89 = jnp.asarray(landmark_uv("ibug68")), jnp.asarray(landmark_uv("studio89"))
    I, E, V = cfg.n_identities, sf.N_EXPRESSIONS, len(top.uv)
    mm = lambda name, shape, dt: np.lib.format.open_memmap(out / name, mode="w+", dtype=dt, shape=shape)
    verts, alb = mm("verts.npy", (I, E, V, 3), np.float32), mm("albedo.npy", (I, E, V, 3), np.float16)
    m68, m89 = mm("landmarks_ibug68.npy", (I, E, 68, 3), np.float32), mm("landmarks_studio89.npy", (I, E, 89, 3), np.float32)
    skull, thick = mm("skull.npy", (I, V, 3), np.float32), mm("thickness.npy", (I, V), np.float32)
    for i in tqdm(range(I), desc="identities", disable=not progress):
        ident = jax.tree.map(lambda x: x[i], idents)
        res = [np.asarray(x) for x in _per_identity(ident, uv, l68, l89, bs)]
        verts[i], alb[i], m68[i], m89[i], skull[i], thick[i] = res
    for a in (verts, alb, m68, m89, skull, thick):
        a.flush()
    np.savez(out / "identities.npz", **{k: np.asarray(v) for k, v in idents.items()})
    np.savez(out / "topology.npz", uv=top.uv, faces=top.faces)
    perfs = _sample_performances(cfg, key_perf)
    np.savez(out / "performances.npz", **perfs)
    if cfg.store_performance_meshes:
        pv = mm("perf_verts.npy", (len(perfs["weights"]), V, 3), np.float32)
        for k in tqdm(range(len(perfs["offsets"]) - 1), desc="performances", disable=not progress):
            a, b = perfs["offsets"][k], perfs["offsets"][k + 1]
            pv[a:b] = _sequence_meshes(jax.tree.map(lambda x: x[perfs["subject"][k]], idents), uv,
                                       perfs["weights"][a:b], perfs["rotvec"][a:b], perfs["translation"][a:b])
        pv.flush()
    order = np.asarray(jax.random.permutation(key_split, I))
    manifest = {"generator_version": sf.GENERATOR_VERSION, "config": dataclasses.asdict(cfg),
                "expressions": list(sf.EXPRESSIONS), "n_vertices": V,
                "validation": sorted(order[: cfg.n_validation].tolist()),
                "train": sorted(order[cfg.n_validation:].tolist()), "units": "mm, linear RGB"}
    (out / "manifest.json").write_text(json.dumps(manifest, indent=1))   # written last: marks completion
    return out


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


def load_database(path: str | os.PathLike) -> Database:
    """Load a database folder written by :func:`build_database` (arrays memory-mapped)."""
    path = Path(path)
    manifest_path = path / "manifest.json"
    if not manifest_path.exists():
        raise ValueError(f"{path} is not a complete SynthFaceDB folder: {manifest_path} is missing "
                         "(an interrupted build writes it last)")
    man = json.loads(manifest_path.read_text())
    if man.get("generator_version") != sf.GENERATOR_VERSION:
        raise ValueError(f"{path} was built by generator {man.get('generator_version')!r}, this is "
                         f"{sf.GENERATOR_VERSION!r}; rebuild it")
    c = dict(man["config"])
    c["frames"] = tuple(c["frames"])
    load = lambda name: np.load(path / name, mmap_mode="r")
    with np.load(path / "identities.npz") as z:
        idents = {k: z[k] for k in z.files}
    with np.load(path / "topology.npz") as z:
        uv, faces = z["uv"], z["faces"]
    with np.load(path / "performances.npz") as z:
        perfs = {k: z[k] for k in z.files}
    verts = load("verts.npy")
    if verts.shape[2] != len(uv):
        raise ValueError(f"{path}: verts.npy has {verts.shape[2]} vertices but topology.npz has {len(uv)}")
    return Database(path, DatabaseConfig(**c), idents, uv, faces, verts, load("albedo.npy"),
                    {"ibug68": load("landmarks_ibug68.npy"), "studio89": load("landmarks_studio89.npy")},
                    load("skull.npy"), load("thickness.npy"), perfs,
                    np.asarray(man["train"]), np.asarray(man["validation"]))


def default_database(config: DatabaseConfig = DatabaseConfig(), *, progress: bool = True) -> Database:
    """The embedded default (224 identities x 24 expressions at ~5k vertices, 100 performances of 20
    subjects), built once into :func:`cache_dir` and loaded from there afterwards."""
    path = cache_dir() / f"synthfacedb-{config.digest()}"
    if not (path / "manifest.json").exists():
        build_database(config, path, progress=progress)
    return load_database(path)
