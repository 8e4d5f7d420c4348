"""SynthFaceDB behind the face-model interface (:class:`facejax.data.face_model.FaceModel`).

:data:`SYNTHFACES` is the object ``facejax.synth`` takes by default. It adds nothing to the functions
of :mod:`facejax.data.synthfaces`; it names them the way every face model does::

    import jax
    from facejax.data.synthfaces.model import SYNTHFACES as fm
    mesh = fm.mesh("5k")                                        # uv (V, 2), faces (F, 3)
    ident = fm.sample_identity(jax.random.PRNGKey(0))
    verts = fm.surface(ident, mesh.uv, fm.blendweights("smile"))  # (V, 3) mm
    face = fm.region("face", mesh.uv)                           # (V,) bool
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from facejax.data import synthfaces as sf
from facejax.data.synthfaces import expressions, layout, topology
from facejax.data.synthfaces.landmarks import LAYOUTS, landmark_uv

__all__ = ["SynthFaceDB", "SYNTHFACES", "REGIONS"]

# Region name -> UV mask. "skin" is everything outside the brows, the eye openings and the lip seam.
REGIONS = ("face", "skin", "brows", "eyes", "mouth", "mandible")


def _region(name: str, uv) -> np.ndarray:
    if name == "face":
        return layout.face_region(uv)
    if name == "mandible":                     # the bone the jaw skinning moves more than half-way, as sf.skull
        fx, fy = layout.uv_to_face(np.asarray(uv))
        return np.asarray(expressions.jaw_weight(fx, fy)) > 0.5
    kinds = layout.regions(uv)                 # index into layout.REGIONS: skin, brows, eyes, inner_mouth
    return kinds == ("skin", "brows", "eyes", "mouth").index(name)


@dataclass(frozen=True)
class SynthFaceDB:
    """The procedural SynthFaceDB as a face model. Identities are :func:`sf.sample_identity` dicts,
    blendweights are over :data:`sf.EXPRESSIONS` (24), meshes are its UV grids or samplings."""

    name: str = "synthfaces"
    version: str = sf.GENERATOR_VERSION
    expressions: tuple[str, ...] = tuple(sf.EXPRESSIONS)
    landmark_layouts: tuple[str, ...] = tuple(LAYOUTS)
    regions: tuple[str, ...] = REGIONS
    uv_domain: tuple = ((0.0, 0.0), (1.0, 1.0))
    has_skull: bool = True

    def sample_identity(self, key) -> dict:
        return sf.sample_identity(key)

    def blendweights(self, expression: str) -> np.ndarray:
        if expression not in sf.INDEX:
            raise ValueError(f"unknown expression {expression!r}; SynthFaceDB has {sf.EXPRESSIONS}")
        return np.asarray(sf.one_hot(expression))

    def mesh(self, vertices=None) -> topology.Topology:
        """``vertices``: a grid name of :data:`topology.RESOLUTIONS` (default ``"5k"``), a vertex count
        >= 4 (the nearest square-celled grid), or a :class:`topology.Topology`, returned as given."""
        if vertices is None:
            return topology.grid_for("5k")
        if isinstance(vertices, topology.Topology):
            return vertices
        if isinstance(vertices, str) or (isinstance(vertices, (int, np.integer)) and not isinstance(vertices, bool)
                                         and vertices >= 4):
            return topology.grid_for(vertices)
        raise ValueError(f"vertices must be a grid name {sorted(topology.RESOLUTIONS)}, a vertex count >= 4 or a "
                         f"Topology, got {vertices!r}")

    def surface(self, ident, uv, b=None):
        return sf.face(ident, uv, b)

    def landmark_uv(self, layout: str = "ibug68") -> np.ndarray:
        return landmark_uv(layout)

    def region(self, name: str, uv) -> np.ndarray:
        if name not in REGIONS:
            raise ValueError(f"unknown region {name!r}; SynthFaceDB has {REGIONS}")
        return np.asarray(_region(name, uv), bool)

    def albedo(self, ident, uv, b=None):
        return sf.albedo(ident, uv, b)

    def skull(self, ident, uv, b=None):
        return sf.skull(ident, uv, b)

    def stable_weights(self, uv, **kw):
        """Rigid-stabilisation weights (V,) toward stable skin: :func:`layout.stable_weights`."""
        return layout.stable_weights(uv, **kw)


SYNTHFACES = SynthFaceDB()
