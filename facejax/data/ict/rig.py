"""One identity's rig: the ICT model's expression shapes and anatomy moved onto an identity's neutral.

Host-side (numpy, with one sparse factorisation per identity for deformation transfer); the model
(:mod:`facejax.data.ict.model`) calls :func:`build` through ``jax.pure_callback`` and caches the result
per identity, so everything downstream is JAX.

- **Deformation transfer** (mechanism (a); :func:`facejax.geometry.deformation_transfer.transfer`): each
  expression's per-triangle deformation gradients on the generic skin are imposed on the identity's
  skin, so a smile on a narrow face is not the wide face's smile pasted on. Parts that hang off the
  skin (eyelashes, eye occlusion, lacrimal fluid, eye blend, the gums and tongue) take the skin's change
  at their nearest skin vertex. Off: every identity shares the generic offsets (a linear blendshape model).
- **Jaw** (mechanism (b)): the four jaw shapes' twists are moved to the identity's condyles (the pivot
  shifts with the identity's lower teeth). Vertices rigid on the jaw or the skull lose their linear
  offsets (the model moves them rigidly); each jaw shape's skin offset keeps only the residual its jaw
  weight does not explain.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from facejax.data.ict import anatomy as anat
from facejax.data.ict.facekit import FaceKit, load, load_turns, part_faces, part_vertices
from facejax.geometry import deformation_transfer as dt
from facejax.geometry import mesh as gmesh

__all__ = ["Rig", "build", "model_data", "rigid_motion", "STATIC_MM", "CARRIED_PARTS"]

STATIC_MM = 0.01     # vertices no generic shape moves more than this anchor the deformation transfer
CARRIED_PARTS = ("gums_tongue", "lacrimal_left", "lacrimal_right", "eye_blend_left", "eye_blend_right",
                 "eye_occlusion_left", "eye_occlusion_right", "eyelashes_left", "eyelashes_right")


class Rig(NamedTuple):
    """neutral (V, 3) float32 mm; offsets (E, V, 3) float32; jaw_twists (4, 6) float32 about this
    identity's condyles; eye_centre (2, 3) float32; lengths (E, V) float32: ``|offsets|``, each shape's
    reach at each vertex (the correctives')."""
    neutral: np.ndarray
    offsets: np.ndarray
    jaw_twists: np.ndarray
    eye_centre: np.ndarray
    lengths: np.ndarray


def _hat(w: np.ndarray) -> np.ndarray:
    return np.array([[0.0, -w[2], w[1]], [w[2], 0.0, -w[0]], [-w[1], w[0], 0.0]])


def rigid_motion(twist: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(R, t) of the SE(3) exponential of a twist (omega, v) (6,) (numpy; the model has a JAX twin)."""
    w, v = np.asarray(twist[:3], np.float64), np.asarray(twist[3:], np.float64)
    theta = np.linalg.norm(w)
    if theta < 1e-12:
        return np.eye(3), v
    wh = _hat(w)
    a, b, c = np.sin(theta) / theta, (1 - np.cos(theta)) / theta**2, (theta - np.sin(theta)) / theta**3
    return np.eye(3) + a * wh + b * wh @ wh, (np.eye(3) + b * wh + c * wh @ wh) @ v


class _Static(NamedTuple):
    skin: np.ndarray            # skin vertex ids
    skin_faces: np.ndarray      # skin triangles (global ids)
    anchors: np.ndarray         # skin vertices no shape moves
    carried: np.ndarray         # vertex ids of parts carried by the skin
    carrier: np.ndarray         # nearest skin vertex of each carried vertex
    gradients: dt.StackedGradients  # the generic shapes' deformation gradients on the skin, laid out
    transfer: dt.Transfer       # the generic skin prepared for deformation transfer (each identity retargets it)


def static(kit: FaceKit) -> _Static:
    """Identity-independent index sets used by :func:`build` (computed once per model)."""
    skin = part_vertices("skin")
    moves = np.abs(kit.expression[:, skin]).max(axis=(0, 2))
    anchors = skin[moves < STATIC_MM]
    carried = np.concatenate([part_vertices(p) for p in CARRIED_PARTS])
    sk = gmesh.surface_index(gmesh.Mesh(kit.neutral, part_faces(kit, "skin")))
    loc = gmesh.locate(kit.neutral[carried], sk)
    corner = part_faces(kit, "skin")[loc.face_ids, np.argmax(loc.bary, 1)]
    faces = part_faces(kit, "skin")
    q = dt.deformation_gradients(kit.neutral[skin], kit.neutral[skin] + kit.expression[:, skin], faces)
    transfer = dt.prepare(kit.neutral[skin], faces, anchors=anchors)
    if len(transfer.solved) != len(skin):
        raise ValueError("every ICT skin vertex must lie in a skin triangle (build() writes the solve over the "
                         "whole skin range)")
    return _Static(skin, faces, anchors, carried, corner.astype(np.int32), dt.stack_gradients(q), transfer)


def model_data(source=None) -> tuple[FaceKit, anat.Anatomy, _Static]:
    """What :func:`build` needs of a model source (None: the shipped compact model; see
    :func:`facejax.data.ict.facekit.load`): the kit, its fitted anatomy and the static index sets."""
    kit = load(source)
    return kit, anat.fit(kit, load_turns(source)), static(kit)


def build(kit: FaceKit, an: anat.Anatomy, st: _Static, shape_weights: np.ndarray, *, transfer: bool = True,
          jaw: bool = True) -> Rig:
    """The rig of the identity ``neutral + sum_i shape_weights[i] identity[i]``."""
    w = np.asarray(shape_weights, np.float32)
    # a vector-matrix product: np.tensordot makes it a (1, 100) matrix product, several times slower
    neutral = kit.neutral + (w @ kit.identity.reshape(len(w), -1)).reshape(-1, 3)
    if transfer:
        # the skin is the vertex range [0, 14062), all of it in the solve (static() checks): slices, not
        # gathers. The generic shapes' gradients and the skin's solve layout are made once per model (st):
        # per identity only the matrix values are recomputed and factorised
        n_skin = len(st.skin)
        solve = st.transfer.retarget(neutral[:n_skin])
        held = np.broadcast_to(neutral[st.anchors], (len(kit.expression), len(st.anchors), 3))   # no shape moves them
        # (S, E, 3), the solve's own memory order: the subtraction runs contiguous, one transposed write
        moved = solve.from_gradients(st.gradients, held).transpose(1, 0, 2)
        offsets = np.empty_like(kit.expression)
        offsets[:, n_skin:] = kit.expression[:, n_skin:]
        offsets[:, :n_skin] = (moved - neutral[:n_skin, None]).transpose(1, 0, 2)
        # the parts carried by the skin take their carrier's change
        offsets[:, st.carried] += offsets[:, st.carrier] - kit.expression[:, st.carrier]
    else:
        offsets = kit.expression.copy()
    twists = an.jaw_twists.copy()
    if jaw:
        # the condyles move with the identity's lower teeth (their mean identity offset)
        shift = (neutral - kit.neutral)[an.on_jaw].mean(0)
        for k in range(len(twists)):
            twists[k, 3:] -= np.cross(twists[k, :3], shift)
        for k, name in enumerate(anat.JAW_SHAPES):
            r, t = rigid_motion(twists[k])
            u = neutral @ r.T + t - neutral
            e = kit.expression_names.index(name)
            offsets[e] -= an.jaw_weight[:, None] * u
        offsets[:, an.on_jaw | an.on_skull] = 0.0
    centre = an.eye_centre + np.stack([(neutral - kit.neutral)[m].mean(0) for m in an.eyeball])
    # (np.linalg.norm's sum over the length-3 axis is about 8x slower than the three terms)
    lengths = np.sqrt(offsets[..., 0] ** 2 + offsets[..., 1] ** 2 + offsets[..., 2] ** 2)
    return Rig(neutral.astype(np.float32), offsets.astype(np.float32, copy=False), twists.astype(np.float32),
               centre.astype(np.float32), lengths)

