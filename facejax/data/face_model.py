"""The face-model interface: what ``facejax.synth``, the experiments and the training-data builders
need from a face model, and nothing more.

A face model is any object with the attributes and methods of :class:`FaceModel` (a
``typing.Protocol``: no base class to inherit). The package ships two, by name in
:mod:`facejax.data.face_models` (the ICT-FaceKit model, the default, and SynthFaceDB,
:data:`facejax.data.synthfaces.model.SYNTHFACES`); bring your own by writing a small class with these
members, and pass it as ``face_model=`` to :mod:`facejax.synth`. Nothing in ``geometry``, ``render``,
``retarget`` or ``models`` knows about face models: they take meshes, masks and weights.

Conventions, shared by every implementation:

- **Identities** are pytrees (typically dicts of arrays) from :meth:`FaceModel.sample_identity`; batched
  identities carry a leading axis on every leaf.
- **Blendweights** ``b`` are vectors over :attr:`FaceModel.expressions` (a one-hot vector is one
  expression at full strength; :meth:`FaceModel.blendweights`); ``b=None`` is the neutral.
- **Surfaces are functions of UV.** ``uv`` (V, 2) points in the model's UV layout (:attr:`uv_domain`)
  address the surface; any two meshes over the same UV layout are in correspondence through UV. A model
  built on one fixed mesh answers UV queries by barycentric interpolation on it.
- **Units** are millimetres for geometry and linear RGB in [0, 1] for albedo.
- **Optional** ``prepare(ident)``: host work for one identity that later calls reuse (the ICT model's
  deformation transfer fills its cache). Builders that loop over identities call it ahead, on worker
  threads (:func:`prepared`); a model without it is evaluated as is.
- **Optional** ``prepare_many(idents) -> Iterator``: the same for a list of identities, yielding once per
  identity, in order, when its work is done; a model that parallelises its own host work better than
  threads can (the ICT model uses worker processes) has one, and :func:`prepared` prefers it.
- **Neutral first, for the models.** The SDFM's affine blendweights and one-hot statics start with the
  neutral. A model whose :attr:`expressions` do not start with ``"neutral"`` (the ICT model's 53 shapes)
  gets one prepended in that space: :func:`neutral_first` names its entries, and :func:`model_weights`
  maps such weights (..., 1 + E) back to the model's (..., E) (the neutral entry carries no shape, as
  SynthFaceDB's own neutral entry does). For SynthFaceDB both are the identity.
- **Optional** ``from_synthfaces(b24) -> (..., E)``: SynthFaceDB's 24 expression weights as the model's own
  (the ICT model has one); :func:`facejax.synth.training_data.performance_weights` plays SynthFaceDB's
  performances on a model through it.
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from concurrent.futures import ThreadPoolExecutor
from typing import Any, NamedTuple, Protocol, runtime_checkable

import numpy as np

__all__ = ["FaceModel", "Mesh", "check_face_model", "neutral_first", "model_weights", "NEUTRAL", "prepared", "prepared_on_threads", "PREPARE_AHEAD", "texel_uv", "on_texels", "LANDMARK_LAYOUTS", "REQUIRED_REGIONS"]

LANDMARK_LAYOUTS = ("ibug68", "studio89")    # the 68-point iBUG layout and the thesis's 89-point studio layout
REQUIRED_REGIONS = ("face", "skin")           # every model names at least these
PREPARE_AHEAD = 2                             # identities a model's ``prepare`` works on ahead, on threads
NEUTRAL = "neutral"


class Mesh(NamedTuple):
    """A triangle mesh over a face model's UV layout: ``uv`` (V, 2) float32 samples and
    counter-clockwise (seen from outside) ``faces`` (F, 3) int32."""
    uv: np.ndarray
    faces: np.ndarray


@runtime_checkable
class FaceModel(Protocol):
    """A parametric face: identities x blendweights -> surface, landmarks, regions, albedo, skull.

    Attributes:
        name: short identifier recorded in dataset settings (``"synthfaces"``).
        version: generator version recorded next to data made from the model.
        expressions: names of the blendweight entries, in order.
        landmark_layouts: the layouts :meth:`landmark_uv` knows (a subset of :data:`LANDMARK_LAYOUTS`).
        regions: region names :meth:`region` knows (at least :data:`REQUIRED_REGIONS`).
        uv_domain: ``((u_min, v_min), (u_max, v_max))`` of the UV layout.
        has_skull: whether :meth:`skull` exists for this model.
    """

    name: str
    version: str
    expressions: tuple[str, ...]
    landmark_layouts: tuple[str, ...]
    regions: tuple[str, ...]
    uv_domain: tuple[tuple[float, float], tuple[float, float]]
    has_skull: bool

    def sample_identity(self, key) -> Any:
        """A random identity (pytree) for a ``jax.random`` key; deterministic for the key."""

    def blendweights(self, expression: str) -> np.ndarray:
        """The blendweight vector (E,) of one named expression at full strength."""

    def mesh(self, vertices: Any = None) -> Mesh:
        """A mesh over the UV layout; ``vertices`` selects a resolution the model offers (None: its
        default)."""

    def surface(self, ident, uv, b=None) -> np.ndarray:
        """Points (V, 3) mm of ``ident``'s face under blendweights ``b`` (E,) at UV points ``uv`` (V, 2)."""

    def landmark_uv(self, layout: str = "ibug68") -> np.ndarray:
        """UV points (N, 2) of a landmark layout: landmarks are fixed points of the UV layout, so
        ``surface(ident, landmark_uv(layout), b)`` are the exact 3-D landmarks."""

    def region(self, name: str, uv) -> np.ndarray:
        """Boolean mask (V,) of the UV points ``uv`` (V, 2) inside a named region."""

    def albedo(self, ident, uv, b=None) -> np.ndarray:
        """Diffuse albedo (V, 3), linear RGB in [0, 1], at UV points ``uv``."""

    def skull(self, ident, uv, b=None) -> np.ndarray:
        """Bone surface (V, 3) mm under the skin at UV points ``uv`` (the mandible follows ``b``);
        raises ``NotImplementedError`` when :attr:`has_skull` is False."""


_MEMBERS = ("name", "version", "expressions", "landmark_layouts", "regions", "uv_domain", "has_skull",
            "sample_identity", "blendweights", "mesh", "surface", "landmark_uv", "region", "albedo", "skull")


def prepared(fm, idents: Sequence) -> Iterator[None]:
    """Yield once per identity of ``idents`` (unbatched, in order) when ``fm``'s optional host work for it
    is done, so that the caller evaluates identity i while later ones are prepared: the model's
    ``prepare_many`` when it has one, else its ``prepare`` on threads (:func:`prepared_on_threads`), else
    nothing to wait for."""
    many = getattr(fm, "prepare_many", None)
    if many is not None:
        yield from many(idents)
        return
    prepare = getattr(fm, "prepare", None)
    if prepare is None:
        yield from (None for _ in idents)
        return
    yield from prepared_on_threads(prepare, idents)


def prepared_on_threads(prepare, idents: Sequence) -> Iterator[None]:
    """``prepare(ident)`` for each identity on :data:`PREPARE_AHEAD` threads working ahead, yielding once
    per identity, in order, when its call has returned."""
    with ThreadPoolExecutor(PREPARE_AHEAD) as pool:
        ahead = [pool.submit(prepare, i) for i in idents[:PREPARE_AHEAD]]
        for i in range(len(idents)):
            ahead[i].result()
            if i + PREPARE_AHEAD < len(idents):
                ahead.append(pool.submit(prepare, idents[i + PREPARE_AHEAD]))
            yield


def check_face_model(fm) -> Any:
    """``fm`` if it has every member of :class:`FaceModel` with sensible values; else ValueError naming
    what is missing. Called by :mod:`facejax.synth` at its public entry points."""
    missing = [m for m in _MEMBERS if not hasattr(fm, m)]
    if missing:
        raise ValueError(f"{type(fm).__name__} is not a face model: it lacks {missing} "
                         f"(see facejax.data.face_model.FaceModel)")
    if not (isinstance(fm.expressions, tuple) and fm.expressions and all(isinstance(e, str) for e in fm.expressions)
            and len(set(fm.expressions)) == len(fm.expressions)):
        raise ValueError(f"face model {fm.name!r}: expressions must be a non-empty tuple of distinct names, "
                         f"got {fm.expressions!r}")
    bad = [r for r in REQUIRED_REGIONS if r not in fm.regions]
    if bad:
        raise ValueError(f"face model {fm.name!r} must name the regions {REQUIRED_REGIONS}; lacks {bad}")
    unknown = [lay for lay in fm.landmark_layouts if lay not in LANDMARK_LAYOUTS]
    if unknown:
        raise ValueError(f"face model {fm.name!r}: unknown landmark layouts {unknown}; known: {LANDMARK_LAYOUTS}")
    return fm


def neutral_first(fm) -> tuple[str, ...]:
    """``fm``'s expression names with ``"neutral"`` prepended unless it is first (see the module docstring)."""
    names = tuple(fm.expressions)
    return names if names[:1] == (NEUTRAL,) else (NEUTRAL,) + names


def model_weights(fm, w) -> np.ndarray:
    """Blendweights ``w`` (..., len(neutral_first(fm))) over :func:`neutral_first` as ``fm``'s own (..., E)
    float32: the neutral entry dropped where it was prepended, unchanged otherwise."""
    w = np.asarray(w, np.float32)
    n_first, n_e = len(neutral_first(fm)), len(fm.expressions)
    if w.shape[-1:] != (n_first,):
        raise ValueError(f"neutral-first blendweights must have a last axis of {n_first} "
                         f"({fm.name!r}'s expressions, neutral first), got shape {w.shape}")
    return w if n_first == n_e else w[..., 1:]


def texel_uv(res: int) -> np.ndarray:
    """UV centres (res * res, 2) float32 of a ``res x res`` texture, row-major. Convention (OBJ / OpenGL,
    as :func:`facejax.geometry.texture.sample_texture`): texel ``[i, j]`` has its centre at
    ``u = (j + 0.5) / res``, ``v = 1 - (i + 0.5) / res``, so row 0 is the top of the UV square."""
    if isinstance(res, bool) or not isinstance(res, (int, np.integer)) or res < 1:
        raise ValueError(f"res must be a positive int, got {res!r}")
    c = (np.arange(int(res)) + 0.5) / int(res)
    u, v = np.meshgrid(c, 1.0 - c)                       # row i -> v = 1 - (i + 0.5) / res
    return np.stack([u.ravel(), v.ravel()], -1).astype(np.float32)


def on_texels(fn, res: int, chunk: int = 1 << 18) -> np.ndarray:
    """``fn(uv (n, 2)) -> (n, C)`` evaluated at the texel centres of a ``res x res`` texture (:func:`texel_uv`):
    (res, res, C) numpy. Points go in zero-padded chunks of one shape (at most ``chunk`` points), so a
    jitted ``fn`` compiles once and its temporaries stay bounded."""
    uv = texel_uv(res)
    n = len(uv)
    chunk = min(n, chunk)
    uv = np.concatenate([uv, np.full(((-n) % chunk, 2), 0.5, np.float32)])
    out = np.concatenate([np.asarray(fn(uv[s:s + chunk])) for s in range(0, len(uv), chunk)])
    return out[:n].reshape(int(res), int(res), -1)
