"""The ICT model's anatomy, fitted once from the generic shapes: the jaw as rigid motions about the
condyles, the parts that ride on the jaw or the skull, the eyeballs as spheres, the eyelids' clearance
over them. Identity-independent and host-side (numpy); :mod:`facejax.data.ict.rig` moves it onto each
identity and :mod:`facejax.data.ict.model` applies it.

What the upstream shapes say, and what is modelled on top of them:

- ``jawOpen`` turns the lower teeth 25.3 deg as a rigid body (Procrustes residual 0.18 mm); ``jawLeft``,
  ``jawRight`` and ``jawForward`` are rigid too (residuals <= 0.01 mm). Each becomes a twist (a screw
  motion, :func:`twist_of`) so any blend of the four is the exponential of the blended twists: a rotation
  about the condyle axis, not the straight-line motion of a linear blendshape.
- Of the gums and tongue, 1690 vertices follow the lower teeth under ``jawOpen`` to 1 mm and 1287 stay
  within 0.3 mm: the first ride on the jaw (with the lower teeth), the second on the skull (with the upper
  teeth), which no expression moves.
- The skin's jaw weight ``w`` is the least-squares share of each vertex's ``jawOpen`` offset explained
  by the jaw's rigid motion, clipped to [0, 1]; what ``w`` does not explain stays a linear residual.
- The lips (mechanism (d)): skin within :data:`_LIP_REACH_MM` of the mouth opening, split into the upper
  and the lower lip by the inner lip corners (iBUG 60 and 64); each upper-lip vertex is paired with the
  lower-lip vertex nearest it in (x, z) at rest. A pair whose upper vertex ends below its lower one has
  passed through: :func:`facejax.data.ict.model` pushes both apart to contact.
- No upstream shape moves the eyeballs (``eyeLook*`` moves only the lids): the gaze rotation of the
  eyeballs about their centres (a sphere fitted to each sclera) is ours, at :data:`GAZE_DEG` degrees for
  a full-strength ``eyeLook*`` shape.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from facejax.data.ict.facekit import FaceKit, part_faces, part_vertices

__all__ = ["Anatomy", "fit", "twist_of", "rigid_fit", "JAW_SHAPES", "GAZE_DEG", "EYES"]

JAW_SHAPES = ("jawOpen", "jawLeft", "jawRight", "jawForward")
EYES = ("left", "right")          # the subject's left eye has x > 0
# Gaze of a full-strength eyeLook shape, in degrees: the ICT shapes move the lids only, so this is a
# modelling choice, inside the human oculomotor range (about 45 deg horizontally, 30-45 vertically)
GAZE_DEG = {"Up": 25.0, "Down": 30.0, "In": 30.0, "Out": 35.0}
_FOLLOW_MM, _STATIC_MM = 1.0, 0.3      # gum/tongue vertices within this of the jaw's motion / of rest
_LID_REACH_MM = 4.0                    # skin within this of an eyeball's sphere slides over it
_LIP_REACH_MM = 8.0                    # skin within this of the mouth opening takes part in lip contact
_TURN_CAP_DEG = 90.0                   # largest local rotation the multiplicative corrective uses
_LIP_SPREAD_MM = 2.5                   # a contact correction spreads over the lip with this Gaussian width


class Anatomy(NamedTuple):
    """Identity-independent anatomy of the generic ICT head (mm).

    jaw_twists (4, 6): (omega, v) twists of :data:`JAW_SHAPES` (``exp`` of ``b_k * twist_k`` summed is
    the jaw's rigid motion); jaw_pivot (3,): the condyle midpoint the ``jawOpen`` axis passes through;
    on_jaw (V,) bool: rigid on the mandible (lower teeth, lower gums, tongue); on_skull (V,) bool: rigid
    on the skull (upper teeth, upper gums); jaw_weight (V,) float in [0, 1] for the skin (1 on the jaw
    parts, 0 elsewhere); eye_centre (2, 3), eye_radius (2,): spheres of the left, right sclera;
    eyeball (2, V) bool; lid (2, V) bool: skin that slides over each eyeball; gaze (2, 53, 2) (yaw,
    pitch) radians per expression for each eye; lip_pairs (P, 2) (upper, lower) vertex ids;
    lip_vertices (C,) the lip vertices in contact handling, lip_side (C,) +1 upper / -1 lower,
    lip_spread (C, C) row-normalised Gaussian weights (same lip only) that spread a correction;
    turn (53, S, 3, 3) float32: each shape's local rotation ``R - I`` at each skin vertex.
    """

    jaw_twists: np.ndarray
    jaw_pivot: np.ndarray
    on_jaw: np.ndarray
    on_skull: np.ndarray
    jaw_weight: np.ndarray
    eye_centre: np.ndarray
    eye_radius: np.ndarray
    eyeball: np.ndarray
    lid: np.ndarray
    gaze: np.ndarray
    lip_pairs: np.ndarray
    lip_vertices: np.ndarray
    lip_side: np.ndarray
    lip_spread: np.ndarray
    turn: np.ndarray


def rigid_fit(a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Least-squares rotation ``R`` and translation ``t`` with ``a @ R.T + t ~ b`` (Kabsch)."""
    ca, cb = a.mean(0), b.mean(0)
    u, _, vt = np.linalg.svd((a - ca).T @ (b - cb))
    d = np.sign(np.linalg.det(vt.T @ u.T))
    r = vt.T @ np.diag([1.0, 1.0, d]) @ u.T
    return r, cb - r @ ca


def twist_of(r: np.ndarray, t: np.ndarray) -> np.ndarray:
    """The twist (omega, v) (6,) whose exponential is the rigid motion ``x -> R x + t`` (SE(3) log)."""
    cos = np.clip((np.trace(r) - 1.0) / 2.0, -1.0, 1.0)
    theta = np.arccos(cos)
    if theta < 1e-9:
        return np.concatenate([np.zeros(3), t])
    w_hat = (r - r.T) * (theta / (2.0 * np.sin(theta)))
    omega = np.array([w_hat[2, 1], w_hat[0, 2], w_hat[1, 0]])
    # V^-1 of the SE(3) exponential: t = V v with V = I + (1 - cos)/theta^2 W + (theta - sin)/theta^3 W^2
    v_mat = (np.eye(3) + (1.0 - cos) / theta**2 * w_hat + (theta - np.sin(theta)) / theta**3 * (w_hat @ w_hat))
    return np.concatenate([omega, np.linalg.solve(v_mat, t)])


def _sphere(p: np.ndarray) -> tuple[np.ndarray, float]:
    a = np.c_[2.0 * p, np.ones(len(p))]
    sol = np.linalg.lstsq(a, (p**2).sum(1), rcond=None)[0]
    return sol[:3], float(np.sqrt(sol[3] + sol[:3] @ sol[:3]))


def fit(kit: FaceKit, turns=None) -> Anatomy:
    """Fit the anatomy of the generic head from ``kit``'s neutral and expression shapes (``turns``: the
    shapes' local rotations if already known, e.g. stored with the compact model)."""
    names, x, n_v = kit.expression_names, kit.neutral, len(kit.neutral)
    missing = [s for s in JAW_SHAPES if s not in names]
    if missing:
        raise ValueError(f"the ICT model lacks the jaw shapes {missing}")
    lower = part_vertices("teeth_lower")
    open_off = kit.expression[names.index("jawOpen")].astype(np.float64)
    twists = []
    for s in JAW_SHAPES:
        r, t = rigid_fit(x[lower], x[lower] + kit.expression[names.index(s)][lower])
        twists.append(twist_of(r, t))
    twists = np.array(twists)
    r_open, t_open = rigid_fit(x[lower], x[lower] + open_off[lower])
    # the pivot: the point of the jawOpen axis nearest the lower teeth's centroid ((I - R) p = t on the axis)
    omega = twists[0, :3] / np.linalg.norm(twists[0, :3])
    p0 = np.linalg.lstsq(np.eye(3) - r_open, t_open, rcond=None)[0]
    c = x[lower].mean(0)
    pivot = p0 + omega * ((c - p0) @ omega)
    moved = x @ r_open.T + t_open - x
    gums = part_vertices("gums_tongue")
    follow = np.linalg.norm(moved[gums] - open_off[gums], axis=1) < _FOLLOW_MM
    static = np.linalg.norm(open_off[gums], axis=1) < _STATIC_MM
    on_jaw = np.zeros(n_v, bool)
    on_jaw[lower] = True
    on_jaw[gums[follow]] = True
    on_skull = np.zeros(n_v, bool)
    on_skull[part_vertices("teeth_upper")] = True
    on_skull[gums[static & ~follow]] = True
    skin = part_vertices("skin")
    w = np.zeros(n_v)
    u = moved[skin]
    w[skin] = np.clip((open_off[skin] * u).sum(1) / np.maximum((u * u).sum(1), 1e-12), 0.0, 1.0)
    w[on_jaw] = 1.0
    centres, radii, eyeball, lid = [], [], np.zeros((2, n_v), bool), np.zeros((2, n_v), bool)
    for k, side in enumerate(EYES):
        c_e, r_e = _sphere(x[part_vertices(f"sclera_{side}")])
        centres.append(c_e)
        radii.append(r_e)
        eyeball[k, part_vertices(f"eyeball_{side}")] = True
        d = np.linalg.norm(x[skin] - c_e, axis=1)
        lid[k, skin[d < r_e + _LID_REACH_MM]] = True
    gaze = np.zeros((2, len(names), 2))
    for k, side in enumerate(EYES):
        suffix = "_L" if side == "left" else "_R"
        # +yaw turns the gaze toward +x; the subject's left eye looks out toward +x
        out_sign = 1.0 if side == "left" else -1.0
        for direction, deg in GAZE_DEG.items():
            name = f"eyeLook{direction}{suffix}"
            if name not in names:
                continue
            rad = np.radians(deg)
            yaw_pitch = {"Up": (0.0, rad), "Down": (0.0, -rad), "Out": (out_sign * rad, 0.0),
                         "In": (-out_sign * rad, 0.0)}[direction]
            gaze[k, names.index(name)] = yaw_pitch
    pairs, lip_v, side, spread = _lips(kit)
    return Anatomy(twists, pivot, on_jaw, on_skull, w, np.array(centres), np.array(radii), eyeball, lid, gaze,
                   pairs, lip_v, side, spread,
                   local_rotations(kit) if turns is None else turns)


def local_rotations(kit: FaceKit) -> np.ndarray:
    """Each expression's rotation of the skin around each skin vertex, as ``R - I`` (E, S, 3, 3) float32:
    the Kabsch rotation of the vertex's one-ring edges from the neutral to the shape, its angle capped
    at :data:`_TURN_CAP_DEG` (folded one-rings in the sockets give meaningless large ones).
    Identity-independent (taken on the generic head); 745k 3x3 SVDs, so about 10 s: the compact model
    stores the result (:func:`facejax.data.ict.facekit.save_compact`)."""
    import scipy.sparse as sp

    from facejax.geometry import mesh as gmesh
    n_skin = int(part_vertices("skin")[-1]) + 1
    edges = gmesh.edges(part_faces(kit, "skin"))
    a, b = np.concatenate([edges[:, 0], edges[:, 1]]), np.concatenate([edges[:, 1], edges[:, 0]])
    gather = sp.csr_matrix((np.ones(len(a)), (a, np.arange(len(a)))), shape=(n_skin, len(a)))
    x = kit.neutral[:n_skin]
    e0 = x[b] - x[a]
    cap = np.radians(_TURN_CAP_DEG)
    out = np.zeros((len(kit.expression), n_skin, 3, 3), np.float32)
    for k, off in enumerate(kit.expression):
        e1 = e0 + (off[b] - off[a])
        h = (gather @ (e0[:, :, None] * e1[:, None, :]).reshape(-1, 9)).reshape(n_skin, 3, 3)
        u, _, vt = np.linalg.svd(h)
        vt[np.linalg.det(u @ vt) < 0, 2] *= -1.0           # a proper rotation
        r = np.swapaxes(vt, 1, 2) @ np.swapaxes(u, 1, 2)
        theta = np.arccos(np.clip((np.trace(r, axis1=1, axis2=2) - 1.0) / 2.0, -1.0, 1.0))
        axis = np.stack([r[:, 2, 1] - r[:, 1, 2], r[:, 0, 2] - r[:, 2, 0], r[:, 1, 0] - r[:, 0, 1]], -1)
        axis /= np.maximum(np.linalg.norm(axis, axis=-1, keepdims=True), 1e-12)
        kx = np.zeros((n_skin, 3, 3))
        kx[:, 0, 1], kx[:, 0, 2], kx[:, 1, 2] = -axis[:, 2], axis[:, 1], -axis[:, 0]
        kx[:, 1, 0], kx[:, 2, 0], kx[:, 2, 1] = axis[:, 2], -axis[:, 1], axis[:, 0]
        th = np.minimum(theta, cap)[:, None, None]
        out[k] = np.sin(th) * kx + (1.0 - np.cos(th)) * (kx @ kx)                       # Rodrigues: R - I
    return out


def _lips(kit: FaceKit):
    """Lip contact pairs: see the module docstring."""
    from facejax.geometry import mesh as gmesh
    x = kit.neutral
    loops = gmesh.boundary_loops(part_faces(kit, "face"))
    inner = x[kit.landmarks[[62, 66]]].mean(0)
    loop = min(loops, key=lambda lp: np.linalg.norm(x[lp].mean(0) - inner))       # the mouth opening
    corners = [int(np.argmin(np.linalg.norm(x[loop] - x[kit.landmarks[i]], axis=1))) for i in (60, 64)]
    a, b = sorted(corners)
    half = np.zeros(len(loop), int)
    half[a:b + 1] = 1
    # the half holding the upper inner lip point (62) is the upper lip
    upper_half = half[int(np.argmin(np.linalg.norm(x[loop] - x[kit.landmarks[62]], axis=1)))]
    loop_side = np.where(half == upper_half, 1, -1)
    cand = np.arange(facekit_skin_end(kit))
    d = np.linalg.norm(x[cand, None] - x[loop][None], axis=2)
    near = d.min(1) < _LIP_REACH_MM
    cand = cand[near]
    side = loop_side[np.argmin(d[near], axis=1)]
    up, lo = cand[side > 0], cand[side < 0]
    dxz = np.linalg.norm((x[up][:, None] - x[lo][None])[..., [0, 2]], axis=2)
    pairs = np.stack([up, lo[np.argmin(dxz, axis=1)]], 1).astype(np.int32)
    r = np.linalg.norm(x[cand][:, None] - x[cand][None], axis=2)
    spread = np.exp(-0.5 * (r / _LIP_SPREAD_MM) ** 2) * (side[:, None] == side[None])
    spread /= spread.sum(1, keepdims=True)
    return pairs, cand.astype(np.int32), side.astype(np.float32), spread.astype(np.float32)


def facekit_skin_end(kit: FaceKit) -> int:
    return int(part_vertices("skin")[-1]) + 1

