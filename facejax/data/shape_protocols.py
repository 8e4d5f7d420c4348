"""Evaluation protocols of the Shape Transformer on COMA, DFAUST and MANO (thesis Sec. 3.3.2, "Datasets").

A protocol turns a loaded dataset (``facejax.data.formats.load_coma``, ``load_dfaust``,
``load_mano``) into a :class:`ShapeSplit`: train / validation / test meshes in millimetres, their
names and subjects, and the canonical shape the model is built on (thesis Sec. 3.3.2: the mean training
shape for COMA and MANO, the mean training *rest* shape for DFAUST). The metric is the per-vertex
Euclidean distance in mm, summarised over all vertices of all meshes (Table 3.1 style).

Host-side numpy throughout, except :func:`vertex_errors` (jnp, jit friendly), since predictions
come from a JAX model. Splits are deterministic: COMA's is a fixed rule, DFAUST's and MANO's are
drawn from ``numpy.random.default_rng(seed)``.
"""

from __future__ import annotations

import numbers
from pathlib import Path
from typing import NamedTuple, Optional

import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float, Int

from facejax import checks
from facejax.data import formats

__all__ = ["ShapeSplit", "coma_split", "dfaust_split", "mano_split", "load_protocol",
           "mean_canonical", "vertex_errors", "summary", "PROTOCOL_VERTICES"]

# Vertex counts of the published registrations (thesis Sec. 3.3.2), checked by load_protocol by default.
PROTOCOL_VERTICES = {"coma": 5023, "dfaust": formats.DFAUST_VERTICES, "mano": formats.MANO_VERTICES}


class ShapeSplit(NamedTuple):
    """One protocol's data, geometry in millimetres (float32).

    train (N_tr, V, 3), val (N_va, V, 3), test (N_te, V, 3) (``(0, V, 3)`` where the protocol has
    no such split); faces (F, 3) int32; ``<split>_names`` (N,) str name each mesh;
    ``<split>_subjects`` (N,) str its subject. canonical (V, 3): the protocol's canonical shape
    (thesis Sec. 3.3.2). rest (S, V, 3) with rest_subjects (S,) str: the per-subject rest/neutral shape
    where the protocol defines one (COMA, DFAUST), else None.
    """

    train: Float[np.ndarray, "n v 3"]
    val: Float[np.ndarray, "n v 3"]
    test: Float[np.ndarray, "n v 3"]
    faces: Int[np.ndarray, "f 3"]
    train_names: np.ndarray
    val_names: np.ndarray
    test_names: np.ndarray
    train_subjects: np.ndarray
    val_subjects: np.ndarray
    test_subjects: np.ndarray
    canonical: Float[np.ndarray, "v 3"]
    rest: Optional[Float[np.ndarray, "s v 3"]] = None
    rest_subjects: Optional[np.ndarray] = None


# ------------------------------------------------------------------------------------- protocols

def coma_split(data: dict) -> ShapeSplit:
    """The COMA interpolation split of Bouritsas et al. 2019 / Gong et al. 2019 (9:1 train/test).

    ``data``: the dict of ``load_coma`` (verts in metres, as stored; converted to mm here). As in
    the SpiralNet++ code, the files are listed in sorted path order (``sorted(glob('*/*/*.ply'))``,
    independent of the loader's order) and the i-th file is a test mesh iff ``i % 100 < 10``; the
    rest train; there is no validation split. Names are ``<subject>/<expression>/<file stem>``.
    canonical: the mean training shape. rest: each subject's neutral, its first file in that
    order (the first frame of its first sequence, spec 2.6); it may be a test mesh, since it serves
    as a conditioning input, not an evaluation target.
    """
    verts, faces, subjects, paths = _take(data, ("verts", "faces", "subject", "paths"), "coma")
    verts = _shapes(verts, "data['verts']")
    n = len(verts)
    if len(subjects) != n or len(paths) != n:
        raise ValueError(f"data: expected {n} subjects and paths like verts, found "
                         f"{len(subjects)} and {len(paths)}")
    keys = [Path(p).as_posix() for p in paths]
    order = np.array(sorted(range(n), key=keys.__getitem__), np.int64)
    in_test = np.arange(n) % 100 < 10       # by rank in the sorted list
    names = np.array(["/".join(Path(k).with_suffix("").parts[-3:]) for k in keys])
    subjects = np.asarray(subjects).astype(str)
    first = {}
    for i in order:                          # each subject's first file in sorted order
        first.setdefault(subjects[i], i)
    rest_subjects = np.array(sorted(first))
    mm = np.float32(1000.0)                  # COMA is stored in metres
    train, test = (_part(verts[i] * mm, names[i], subjects[i])
                   for i in (order[~in_test], order[in_test]))
    return _assemble(faces, train, _empty(verts), test, canonical=mean_canonical(train[0]),
                     rest=verts[[first[x] for x in rest_subjects]] * mm,
                     rest_subjects=rest_subjects)


def dfaust_split(data: dict, seed: int = 0) -> ShapeSplit:
    """The DFAUST sequence split: 103 train / 13 validation / 13 test sequences (Zhou et al. 2020).

    ``data``: the dict of ``load_dfaust`` (per-sequence (T, V, 3) mm). Zhou et al.'s list is not
    published in the thesis, so the split is drawn: sort the S sequence names, permute them with
    ``numpy.random.default_rng(seed).permutation(S)``, and take the first ``S - 2h`` as training,
    the next ``h`` validation and the last ``h`` test, ``h = max(1, floor(S / 10 + 1/2))``. For
    the 129 published sequences this is 103 / 13 / 13; fewer sequences keep the 80/10/10
    proportions with at least one per split (needs S >= 3). Every frame of a sequence goes to its
    split, sequences in name order, frames in time order; frame names are ``<name>.<t:06d>``
    (t 0-based). rest: per subject with a training sequence, the first frame of its first (by
    name) training sequence; canonical: the mean of those rest shapes (thesis Sec. 3.3.2). Subjects with
    no training sequence have no rest shape.
    """
    seqs, faces, subjects, seq_names = _take(data, ("verts", "faces", "subject", "name"), "dfaust")
    s = len(seqs)
    if len(subjects) != s or len(seq_names) != s:
        raise ValueError(f"data: expected {s} subjects and names like verts, found "
                         f"{len(subjects)} and {len(seq_names)}")
    if s < 3:
        raise ValueError(f"data: expected at least 3 sequences (one per split), found {s}")
    seq_names = np.asarray(seq_names).astype(str)
    if len(set(seq_names)) != s:
        raise ValueError("data['name']: expected unique sequence names, found duplicates")
    seqs = [_shapes(x, f"data['verts'][{k}]") for k, x in enumerate(seqs)]
    n_v = seqs[0].shape[1]
    for k, x in enumerate(seqs):
        if x.shape[1] != n_v or len(x) == 0:
            raise ValueError(f"data['verts'][{k}] ({seq_names[k]}): expected (T >= 1, {n_v}, 3) "
                             f"like the first sequence, found {x.shape}")
    held = max(1, int(np.floor(s / 10 + 0.5)))
    ranked = np.argsort(seq_names, kind="stable")[
        np.random.default_rng(_seed(seed)).permutation(s)]
    subjects = np.asarray(subjects).astype(str)
    parts = []
    for seq in (ranked[:s - 2 * held], ranked[s - 2 * held:s - held], ranked[s - held:]):
        seq = seq[np.argsort(seq_names[seq], kind="stable")]     # name order within a split
        parts.append((seq, _part(np.concatenate([seqs[k] for k in seq]),
                                 np.array([f"{seq_names[k]}.{t:06d}" for k in seq
                                           for t in range(len(seqs[k]))]),
                                 np.repeat(subjects[seq], [len(seqs[k]) for k in seq]))))
    first = {}
    for k in parts[0][0]:                    # training sequences in name order
        first.setdefault(subjects[k], seqs[k][0])
    rest_subjects = np.array(sorted(first))
    rest = np.stack([first[x] for x in rest_subjects])
    return _assemble(faces, *(p for _, p in parts), canonical=mean_canonical(rest), rest=rest,
                     rest_subjects=rest_subjects)


def mano_split(data: dict, n_val: int = 70, seed: int = 0) -> ShapeSplit:
    """The MANO protocol: ``n_val`` random shapes held out for validation, the rest train.

    ``data``: the dict of ``load_mano`` (verts (N, V, 3) mm, by default the 777 right hands).
    Validation = the first ``n_val`` of ``numpy.random.default_rng(seed).permutation(N)``; each
    split keeps the loader's (name) order; no test split; 1 <= n_val <= N - 1. canonical: the
    mean training shape; no rest shapes.
    """
    verts, faces, names, subjects = _take(data, ("verts", "faces", "name", "subject"), "mano")
    verts = _shapes(verts, "data['verts']")
    n = len(verts)
    if len(names) != n or len(subjects) != n:
        raise ValueError(f"data: expected {n} names and subjects like verts, found {len(names)} "
                         f"and {len(subjects)}")
    if isinstance(n_val, bool) or not isinstance(n_val, numbers.Integral) or not 1 <= n_val < n:
        raise ValueError(f"n_val: expected an integer in [1, {n - 1}] for {n} shapes, found "
                         f"{n_val!r}")
    val = np.sort(np.random.default_rng(_seed(seed)).permutation(n)[:n_val])
    names, subjects = np.asarray(names).astype(str), np.asarray(subjects).astype(str)
    train, val = (_part(verts[i], names[i], subjects[i])
                  for i in (np.setdiff1d(np.arange(n), val), val))
    return _assemble(faces, train, val, _empty(verts), canonical=mean_canonical(train[0]))


def load_protocol(name: str, path, *, n_vertices: Optional[int] = None, **split_kwargs) -> ShapeSplit:
    """Load a dataset from ``path`` in its published layout and apply its protocol.

    ``name``: ``"coma"`` (``load_coma`` + :func:`coma_split`), ``"dfaust"`` (``load_dfaust`` +
    :func:`dfaust_split`) or ``"mano"`` (``load_mano`` right hands + :func:`mano_split`).
    ``n_vertices``: the vertex count to require, default the published one
    (:data:`PROTOCOL_VERTICES`: 5023, 6890, 778). ``split_kwargs`` go to the split function
    (``seed``, ``n_val``).
    """
    if name not in PROTOCOL_VERTICES:
        raise ValueError(f"name: expected one of {sorted(PROTOCOL_VERTICES)}, found {name!r}")
    n_v = PROTOCOL_VERTICES[name] if n_vertices is None else int(n_vertices)
    if name == "coma":
        data = formats.load_coma(path)
        if data["verts"].shape[1] != n_v:
            raise ValueError(f"{data['paths'][0]}: expected {n_v} vertices, found "
                             f"{data['verts'].shape[1]}")
        return coma_split(data, **split_kwargs)
    if name == "dfaust":
        return dfaust_split(formats.load_dfaust(path, n_vertices=n_v), **split_kwargs)
    return mano_split(formats.load_mano(path, n_vertices=n_v), **split_kwargs)


# ---------------------------------------------------------------------------------------- shapes

def mean_canonical(shapes: Float[np.ndarray, "n v 3"]) -> Float[np.ndarray, "v 3"]:
    """The mean shape (V, 3) float32 mm of ``shapes`` (N, V, 3) mm, accumulated in float64."""
    shapes = _shapes(shapes, "shapes")
    if len(shapes) == 0:
        raise ValueError("shapes: expected at least one shape, found none")
    return shapes.mean(0, dtype=np.float64).astype(np.float32)


# --------------------------------------------------------------------------------------- metric

def vertex_errors(pred: Float[Array, "n v 3"], gt: Float[Array, "n v 3"]) -> Float[Array, "n v"]:
    """Per-vertex Euclidean distances (N, V) mm between corresponding meshes ``pred`` and ``gt``
    (N, V, 3) mm (any leading axes work). Jit friendly; finiteness is checked on concrete inputs.

    (``facejax.models.pca.mean_vertex_error`` averages over vertices already; the Table 3.1
    statistics need the unreduced distances.)
    """
    pred, gt = jnp.asarray(pred), jnp.asarray(gt)
    if pred.shape != gt.shape or pred.ndim < 2 or pred.shape[-1] != 3:
        raise ValueError(f"pred and gt: expected the same shape (N, V, 3), found {pred.shape} "
                         f"and {gt.shape}")
    d = pred - gt
    if not jnp.issubdtype(d.dtype, jnp.floating):
        d = d.astype(jnp.float32)
    checks.finite(d, "pred and gt")
    return jnp.sqrt(jnp.sum(d * d, -1))


def summary(errors) -> dict:
    """``{"mean", "std", "median"}`` (floats, mm) over all entries of ``errors`` (N, V) mm, i.e.
    over all vertices of all meshes, as Table 3.1 / the SpiralNet++ evaluation computes them:
    ``std`` is the sample standard deviation (ddof = 1, torch's ``Tensor.std``) and ``median``
    the lower middle value for an even count (torch's ``Tensor.median``); both differ from the
    numpy defaults only negligibly at millions of vertices. Needs at least 2 finite values >= 0.
    """
    e = np.asarray(errors, np.float64).ravel()
    if e.size < 2:
        raise ValueError(f"errors: expected at least 2 values, found {e.size}")
    if not np.isfinite(e).all():
        raise ValueError("errors: expected finite values, found NaN/inf")
    if e.min() < 0:
        raise ValueError(f"errors: expected distances >= 0, found {e.min()}")
    k = (e.size - 1) // 2
    return {"mean": float(e.mean()), "std": float(e.std(ddof=1)),
            "median": float(np.partition(e, k)[k])}


# -------------------------------------------------------------------------------------- helpers

def _take(data, keys, what: str):
    if not isinstance(data, dict):
        raise ValueError(f"data: expected the dict of load_{what}, found {type(data).__name__}")
    absent = [k for k in keys if k not in data]
    if absent:
        raise ValueError(f"data: expected the keys {list(keys)} of load_{what}, missing {absent}")
    return [data[k] for k in keys]


def _shapes(x, name: str) -> np.ndarray:
    x = np.asarray(x, np.float32)
    if x.ndim != 3 or x.shape[-1] != 3:
        raise ValueError(f"{name}: expected shapes (N, V, 3), found {x.shape}")
    if not np.isfinite(x).all():
        raise ValueError(f"{name}: expected finite coordinates, found NaN/inf")
    return x


def _seed(seed) -> int:
    if isinstance(seed, bool) or not isinstance(seed, numbers.Integral) or seed < 0:
        raise ValueError(f"seed: expected an integer >= 0, found {seed!r}")
    return int(seed)


def _part(verts, names, subjects) -> tuple:
    return verts.astype(np.float32, copy=False), names, subjects


def _empty(verts) -> tuple:
    return np.zeros((0,) + verts.shape[1:], np.float32), np.array([], str), np.array([], str)


def _assemble(faces, train, val, test, *, canonical, rest=None, rest_subjects=None) -> ShapeSplit:
    """A ShapeSplit of (verts, names, subjects) triples, after checking faces against V."""
    n_v = train[0].shape[1]
    faces = np.asarray(faces)
    if faces.ndim != 2 or faces.shape[1] != 3 or len(faces) == 0:
        raise ValueError(f"data['faces']: expected (F, 3) faces, found {faces.shape}")
    if faces.min() < 0 or faces.max() >= n_v:
        raise ValueError(f"data['faces']: expected indices in [0, {n_v}), found "
                         f"[{faces.min()}, {faces.max()}]")
    return ShapeSplit(train[0], val[0], test[0], faces.astype(np.int32),
                      train[1], val[1], test[1], train[2], val[2], test[2],
                      canonical, rest, rest_subjects)
