"""Region masks and anatomy meshes of a face model, in the forms the general layers take.

``geometry``, ``retarget`` and ``render`` know no face model: they take vertex masks, weights and
meshes. These helpers turn a face model (:class:`facejax.data.face_model.FaceModel`) into those.
"""

from __future__ import annotations

import numpy as np

from facejax.data.face_model import FaceModel, check_face_model
from facejax.data.synthfaces.model import SYNTHFACES

__all__ = ["region_masks", "skull_mesh"]


def region_masks(mesh, face_model: FaceModel = SYNTHFACES) -> dict[str, np.ndarray]:
    """Every named region of the face model as a (V,) bool vertex mask of ``mesh`` (``uv`` (V, 2))."""
    fm = check_face_model(face_model)
    return {name: fm.region(name, mesh.uv) for name in fm.regions}


def skull_mesh(ident, mesh, face_model: FaceModel = SYNTHFACES) -> tuple[np.ndarray, np.ndarray]:
    """The cranium of an identity as a mesh ``(verts (V, 3) mm, faces (G, 3))`` on ``mesh``'s topology:
    the face model's skull without the mandible (faces with a vertex in the ``"mandible"`` region are
    dropped): the thesis's anatomical constraints (:mod:`facejax.retarget.alm`) use the skull, not the
    jaw. Takes ``mesh.uv`` (V, 2) and ``mesh.faces`` (F, 3)."""
    fm = check_face_model(face_model)
    if not fm.has_skull:
        raise ValueError(f"face model {fm.name!r} has no skull")
    if "mandible" not in fm.regions:
        raise ValueError(f"face model {fm.name!r} names no 'mandible' region to cut from the skull")
    verts = np.asarray(fm.skull(ident, mesh.uv))
    mandible = np.asarray(fm.region("mandible", mesh.uv), bool)
    faces = np.asarray(mesh.faces)
    return verts, faces[~mandible[faces].any(1)]
