"""A face database from any face model, in the layout of SynthFaceDB's
(:class:`facejax.data.synthfaces.database.Database`), so that the experiments written against that layout
(the SDFM's, the Shape Transformer's) run on the ICT-FaceKit model unchanged.

:func:`face_model_database` draws the same things from the same seed as
:func:`facejax.data.synthfaces.database.build_database` (identities, a train / validation split,
SynthFaceDB's blendweight performances with head motion) and evaluates them with the face model:

- **Expressions, neutral first** (:func:`facejax.data.face_model.neutral_first`): the layout's statics
  start with the neutral, as the SDFM assumes. The ICT model's 53 shapes get one prepended; the
  database's blendweights ``w`` (..., 1 + E) are then the model's ``w[..., 1:]``
  (:func:`facejax.data.face_model.model_weights`).
- **Performances** are SynthFaceDB's animations mapped through the model's ``from_synthfaces``
  (:func:`facejax.synth.training_data.performance_weights`), stored as database weights with a zero
  neutral entry, like SynthFaceDB's.
- **Arrays:** ``verts`` / ``albedo`` (I, 1 + E, V, 3) (albedo float16), ``landmarks["ibug68"]``
  (I, 1 + E, 68, 3) at the model's landmark UV points; ``skull`` and ``thickness`` are None (no
  experiment that uses this layout reads them).

SynthFaceDB itself is returned as its embedded default database
(:func:`facejax.data.synthfaces.database.default_database`), bit for bit. A build is kept in
:func:`facejax.data.synthfaces.database.cache_dir` under a digest of the model, its version, the config
and the mesh, and loaded from there afterwards.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import pickle
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from tqdm.auto import tqdm

from facejax.data.face_model import model_weights, neutral_first, prepared
from facejax.data.face_models import get_face_model
from facejax.data.synthfaces import database as sdb
from facejax.synth import training_data

__all__ = ["face_model_database", "database_surfaces"]


def database_surfaces(face_model, ident, uv, w) -> np.ndarray:
    """One identity's surfaces (T, V, 3) mm at database blendweights ``w`` (T, 1 + E); no head motion."""
    return training_data.surfaces(face_model, ident, uv, model_weights(face_model, w))


def _digest(fm, cfg: sdb.DatabaseConfig, mesh) -> str:
    h = hashlib.sha256(json.dumps({"model": fm.name, "version": fm.version, "config": dataclasses.asdict(cfg)},
                                  sort_keys=True).encode())
    h.update(np.ascontiguousarray(mesh.uv, np.float32).tobytes())
    h.update(np.ascontiguousarray(mesh.faces, np.int32).tobytes())
    return h.hexdigest()[:12]


def face_model_database(face_model=None, config: sdb.DatabaseConfig = sdb.DatabaseConfig(), *,
                        vertices=5000, progress: bool = True, cache: bool = True) -> sdb.Database:
    """The database of ``face_model`` (a name or a face model; None: the default, ICT) for ``config``
    (its ``resolution`` and ``store_performance_meshes`` apply to SynthFaceDB only) on the model's mesh
    ``face_model.mesh(vertices)`` (ICT: 5,000 skin vertices by default, like SynthFaceDB's 5k grid).
    ``cache``: keep the build on disk and reuse it. See the module docstring for the layout."""
    fm = get_face_model(face_model)
    if fm.name == "synthfaces":
        return sdb.default_database(config, progress=progress)
    mesh = fm.mesh(vertices)
    path = sdb.cache_dir() / f"{fm.name}db-{_digest(fm, config, mesh)}" / "database.pkl"
    if cache and path.exists():
        return sdb.Database(path.parent, config, **pickle.loads(path.read_bytes()))
    arrays = _build(fm, config, mesh, progress)
    if cache:
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_suffix(f".tmp{os.getpid()}")
        tmp.write_bytes(pickle.dumps(arrays, protocol=pickle.HIGHEST_PROTOCOL))
        os.replace(tmp, path)                     # a reader sees the whole file or none
    return sdb.Database(path.parent if cache else None, config, **arrays)


def _build(fm, cfg: sdb.DatabaseConfig, mesh, progress: bool) -> dict:
    key_id, key_perf, key_split = jax.random.split(jax.random.PRNGKey(cfg.seed), 3)   # as build_database
    idents = jax.tree.map(np.asarray, training_data.sample_identities(fm, key_id, cfg.n_identities))
    order = np.asarray(jax.random.permutation(key_split, cfg.n_identities))
    perfs = sdb.sample_performances(cfg, key_perf)
    b24 = perfs["weights"]
    to_model = training_data.synthfaces_mapping(fm)
    n_db, n_e = len(neutral_first(fm)), len(fm.expressions)
    pw = np.asarray(to_model(b24), np.float32)
    perfs["weights"] = pw if n_db == n_e else np.concatenate([np.zeros((len(pw), 1), np.float32), pw], 1)

    uv = np.asarray(mesh.uv, np.float32)
    lm_uv = np.asarray(fm.landmark_uv("ibug68"), np.float32)
    at = jnp.asarray(np.concatenate([uv, lm_uv]))            # one surface evaluation for both
    bs = model_weights(fm, np.eye(n_db, dtype=np.float32))   # (1 + E, E): the neutral row is zero
    albedo_fn = jax.jit(jax.vmap(fm.albedo, in_axes=(None, None, 0)))
    I, V = cfg.n_identities, len(uv)
    verts = np.zeros((I, n_db, V, 3), np.float32)
    lms = np.zeros((I, n_db, len(lm_uv), 3), np.float32)
    albedo = np.zeros((I, n_db, V, 3), np.float16)
    one = [jax.tree.map(lambda a: a[i], idents) for i in range(I)]
    for i, _ in enumerate(tqdm(prepared(fm, one), total=I, desc=f"{fm.name} database", disable=not progress)):
        s = training_data.surfaces(fm, one[i], at, bs)
        verts[i], lms[i] = s[:, :V], s[:, V:]
        albedo[i] = np.asarray(albedo_fn(one[i], jnp.asarray(uv), jnp.asarray(bs)))
    return dict(identities=idents, uv=uv, faces=np.asarray(mesh.faces, np.int32), verts=verts, albedo=albedo,
                landmarks={"ibug68": lms}, skull=None, thickness=None, performances=perfs,
                train=np.sort(order[cfg.n_validation:]).astype(np.int64),
                validation=np.sort(order[: cfg.n_validation]).astype(np.int64))
