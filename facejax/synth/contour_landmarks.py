"""Annotator-style 2-D landmark labels from a face model: the iBUG-68 jaw line on the occluding contour.

A face model's landmarks are fixed surface points (``face_model.surface(ident, landmark_uv("ibug68"), b)``).
Manual annotators of iBUG-68 mark the jaw line (points 0-16) on the visible outline of the jaw and cheek
instead, which moves with the view. :func:`ibug68_2d_labels` gives both: the surface points and a
``contour`` set whose points 0-16 are moved onto the occluding contour seen from the camera by
:func:`facejax.geometry.contour.jaw_contour` (points 17-67 stay the surface points). Both are 3-D (mm);
project them with the same camera (:func:`facejax.render.camera.project`) for 2-D labels.
"""

from __future__ import annotations

import numpy as np

from facejax.data.face_model import FaceModel, check_face_model
from facejax.geometry import contour as _contour
from facejax.render import camera as _camera

__all__ = ["ibug68_2d_labels", "camera_centre_of"]


def camera_centre_of(cam: _camera.Camera) -> np.ndarray:
    """The optical centre (3,) float64 mm in world coordinates of a :class:`~facejax.render.camera.Camera`:
    ``-R^T t`` of its ``world_to_camera``."""
    w2c = np.asarray(_camera.check_camera(cam).world_to_camera, np.float64)
    return -w2c[:3, :3].T @ w2c[:3, 3]


def ibug68_2d_labels(face_model: FaceModel, ident, b, camera_centre, *,
                     vertices=None, reach_mm: float = 30.0, turn_back_deg: float = 10.0,
                     occlusion_tol_mm: float = 5.0) -> dict:
    """iBUG-68 points of ``ident`` (an identity of ``face_model``, e.g.
    :data:`facejax.data.synthfaces.model.SYNTHFACES`) under blendweights ``b`` (None: neutral) for a camera at
    ``camera_centre`` ((3,) world mm, or a :class:`~facejax.render.camera.Camera`).

    Returns a dict of numpy float64 / bool arrays:

    - ``surface`` (68, 3): the exact 3-D landmarks, ``face_model.surface(ident, landmark_uv("ibug68"), b)``;
    - ``contour`` (68, 3): ``surface`` with points 0-16 replaced by
      :func:`facejax.geometry.contour.jaw_contour` on the mesh ``face_model.mesh(vertices)`` (where a point
      is kept it equals its surface point exactly);
    - ``moved`` (17,), ``occluded`` (17,), ``arc_mm`` (17,): per jaw point, as
      :class:`facejax.geometry.contour.JawContour` reports them.

    ``reach_mm``, ``turn_back_deg`` and ``occlusion_tol_mm`` go to ``jaw_contour``."""
    fm = check_face_model(face_model)
    if "ibug68" not in fm.landmark_layouts:
        raise ValueError(f"face model {fm.name!r} has no ibug68 layout (it has {fm.landmark_layouts})")
    c = (camera_centre_of(camera_centre) if isinstance(camera_centre, _camera.Camera)
         else np.asarray(camera_centre, np.float64))
    mesh = fm.mesh(vertices)
    verts = np.asarray(fm.surface(ident, mesh.uv, b), np.float64)
    surface = np.asarray(fm.surface(ident, fm.landmark_uv("ibug68"), b), np.float64)
    if surface.shape != (68, 3):
        raise ValueError(f"face model {fm.name!r} gave ibug68 landmarks of shape {surface.shape}, "
                         "expected (68, 3)")
    jaw = _contour.jaw_contour(verts, mesh.faces, surface[:_contour.N_JAW], c, reach_mm=reach_mm,
                               turn_back_deg=turn_back_deg, occlusion_tol_mm=occlusion_tol_mm)
    contour = surface.copy()
    contour[:_contour.N_JAW] = jaw.points
    return {"surface": surface, "contour": contour, "moved": jaw.moved, "occluded": jaw.occluded,
            "arc_mm": jaw.arc_mm}
