"""A bone surface under the ICT skin: the skin pushed inward along its normals by a soft-tissue depth.

The ICT-FaceKit has no skull, but the anatomical constraints of retargeting (:mod:`facejax.retarget.alm`)
and the skull-driven parts of the pipeline need one. As SynthFaceDB does
(:func:`facejax.data.synthfaces.surface.skull`), the bone under a skin point is that point moved
inward along the skin's normal by the soft tissue's depth there. The depths are facial soft-tissue
thicknesses of adults as forensic craniofacial studies tabulate them (rounded means over sexes and
ages, e.g. De Greef et al. 2006, Forensic Sci. Int. 159S): a few millimetres over the forehead, the
nasion and the nasal bones, 10-13 mm at the lips and the chin, 15-20 mm over the cheeks and the
masseters. The nose's cartilage and the lips count as soft tissue, so the bone lies deep behind them.

:data:`ANCHORS` places those depths at ICT's 68 landmark vertices (iBUG-68 order) and at midpoints of
landmark pairs for the cheeks; :func:`tissue_depth` spreads them over every skin vertex of the generic
neutral with normalised Gaussian weights, falling back to the scalp's depth far from the face and to a
deeper neck core below the jaw. The result is a fixed per-vertex field (the same for every identity,
in millimetres); :class:`facejax.data.ict.model.ICTFaceModel.skull` applies it to each identity's own
neutral skin and moves the mandible with the jaw.
"""

from __future__ import annotations

import numpy as np

__all__ = ["ANCHORS", "tissue_depth", "vertex_normals", "SCALP_MM", "NECK_MM", "SIGMA_MM", "MIN_MM"]

SCALP_MM = 5.5          # forehead and scalp, far from every anchor
NECK_MM = 15.0          # below the jaw: the skull stands for the neck's core there
SIGMA_MM = 8.0          # spread of an anchor's depth over the skin (wider blurs the nose into the cheeks)
MIN_MM = 2.0            # no thinner than this anywhere

# (landmark ids whose mean position is the anchor, depth mm)
ANCHORS: tuple[tuple[tuple[int, ...], float], ...] = (
    ((0,), 11.0), ((16,), 11.0),                 # in front of the ear (supraglenoid)
    ((2,), 15.0), ((14,), 15.0),                 # ramus
    ((4,), 16.0), ((12,), 16.0),                 # below the second molar
    ((6,), 12.0), ((10,), 12.0),
    ((8,), 8.0),                                 # menton
    ((17,), 7.0), ((26,), 7.0), ((19,), 6.0), ((24,), 6.0), ((21,), 5.5), ((22,), 5.5),   # supraorbital
    ((27,), 6.5),                                # nasion
    ((28,), 3.5), ((29,), 3.0),                  # over the nasal bones
    ((30,), 22.0),                               # nose tip: cartilage, the aperture lies deep behind it
    ((31,), 13.0), ((35,), 13.0), ((33,), 15.0),  # alae, subnasale
    ((36,), 8.0), ((45,), 8.0), ((39,), 9.0), ((42,), 9.0),   # eye corners: the orbit rim
    ((37, 38, 40, 41), 10.0), ((43, 44, 46, 47), 10.0),      # the lids over the eyeballs
    ((48,), 13.0), ((54,), 13.0),                # mouth corners
    ((50, 51, 52), 12.0), ((56, 57, 58), 13.0),  # upper and lower lip
    ((1, 36), 9.0), ((15, 45), 9.0),             # lateral orbit, zygomatic
    ((2, 31), 15.0), ((14, 35), 15.0),           # inferior malar (the cheeks)
    ((3, 48), 18.0), ((13, 54), 18.0),           # mid-masseter
    ((7, 57), 11.0), ((9, 57), 11.0),            # the chin's sides (mental eminence)
)


def vertex_normals(verts: np.ndarray, faces: np.ndarray, xp=np):
    """Area-weighted unit vertex normals (V, 3) of a mesh; ``xp`` is numpy or jax.numpy."""
    a, b, c = (verts[faces[:, k]] for k in range(3))
    fn = xp.cross(b - a, c - a)
    n = xp.zeros_like(verts)
    if xp is np:
        for k in range(3):
            np.add.at(n, faces[:, k], fn)
    else:
        for k in range(3):
            n = n.at[faces[:, k]].add(fn)
    return n / xp.maximum(xp.linalg.norm(n, axis=-1, keepdims=True), 1e-12)


def tissue_depth(neutral: np.ndarray, landmarks: np.ndarray) -> np.ndarray:
    """Soft-tissue depth (V,) mm at each vertex of a skin ``neutral`` (V, 3) mm whose 68 landmark
    positions (iBUG-68) are ``landmarks`` (68, 3): :data:`ANCHORS` spread with Gaussian weights of
    :data:`SIGMA_MM`, blended towards :data:`SCALP_MM` far from the face (a fixed baseline weight)
    and :data:`NECK_MM` below the jaw (a smooth step 0-25 mm below the menton's height behind the
    chin), at least :data:`MIN_MM`."""
    x = np.asarray(neutral, np.float64)
    lm = np.asarray(landmarks, np.float64)
    if x.ndim != 2 or x.shape[1] != 3 or lm.shape != (68, 3):
        raise ValueError(f"need neutral (V, 3) and landmarks (68, 3), got {x.shape} and {lm.shape}")
    pos = np.stack([lm[list(ids)].mean(0) for ids, _ in ANCHORS])                 # (A, 3)
    depth = np.array([d for _, d in ANCHORS])
    w = np.exp(-0.5 * (np.linalg.norm(x[:, None] - pos[None], axis=-1) / SIGMA_MM) ** 2)   # (V, A)
    # below the jaw line: from the menton's height down, and behind the chin
    drop = np.clip((lm[8, 1] - x[:, 1]) / 25.0, 0.0, 1.0)
    base = SCALP_MM + (NECK_MM - SCALP_MM) * drop ** 2 * (3 - 2 * drop)
    w0 = np.exp(-2.0)                              # the baseline's weight: it wins ~2 sigma from anchors
    t = (w @ depth + w0 * base) / (w.sum(1) + w0)
    return np.maximum(t, MIN_MM)
