"""The face models the package ships, by name: what ``face_model=`` accepts across :mod:`facejax.synth`,
``facejax demo --face-model`` and the experiments.

- ``"ict"`` (the default, :data:`DEFAULT_FACE_MODEL`): :data:`facejax.data.ict.model.ICT`, the ICT-FaceKit
  model built from light-stage scans, with anatomy on top of its linear shapes (``docs/ict.md``);
- ``"synthfaces"``: :data:`facejax.data.synthfaces.model.SYNTHFACES`, the procedural model
  (``docs/synthfaces.md``).

Any other object with the members of :class:`facejax.data.face_model.FaceModel` works too.
"""

from __future__ import annotations

from typing import Any

from facejax.data.face_model import check_face_model

__all__ = ["get_face_model", "FACE_MODELS", "DEFAULT_FACE_MODEL"]

FACE_MODELS = ("ict", "synthfaces")
DEFAULT_FACE_MODEL = "ict"


def get_face_model(face_model=None) -> Any:
    """A face model from what a user passes as ``face_model=``: None (the default,
    :data:`DEFAULT_FACE_MODEL`: the ICT-FaceKit model), a name of :data:`FACE_MODELS` (``"ict"``:
    :data:`facejax.data.ict.model.ICT`; ``"synthfaces"``: :data:`facejax.data.synthfaces.model.SYNTHFACES`),
    or a face model object, checked (:func:`check_face_model`) and returned as is."""
    if face_model is None:
        face_model = DEFAULT_FACE_MODEL
    if isinstance(face_model, str):
        # imported here: each model loads its data on import, and only the one asked for is needed
        if face_model == "ict":
            from facejax.data.ict.model import ICT
            return ICT
        if face_model == "synthfaces":
            from facejax.data.synthfaces.model import SYNTHFACES
            return SYNTHFACES
        raise ValueError(f"unknown face model {face_model!r}; the package ships {FACE_MODELS} "
                         "(or pass a face model object)")
    return check_face_model(face_model)
