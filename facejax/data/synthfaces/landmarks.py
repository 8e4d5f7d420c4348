"""Landmarks and contours as fixed UV points, so they exist on every topology, identity and expression.

Two layouts: ``"ibug68"`` (the 300-W order, 0-based) and ``"studio89"`` (an 89-point studio layout in the
spirit of the thesis's in-house set). Each has region groups (subject's right eye = image left, subject's
left eye, nose, mouth): 51 of the 68 and 78 of the 89 points fall in them (thesis Sec. 2.3.3, Fig. 2.11).
"""

from __future__ import annotations

import numpy as np

from facejax.data.synthfaces import layout as L

__all__ = ["LAYOUTS", "landmark_uv", "regions", "contour_uv", "CONTOURS"]


def _lids(fx):
    fx = np.asarray(fx, np.float64)
    return np.asarray(L.lid_upper(fx)), np.asarray(L.lid_lower(fx))


def _lip(fx):
    return np.asarray(L.lip_line(np.asarray(fx, np.float64)))


def _upper_outer(fx):   # outer edge of the upper lip's red part
    fx = np.asarray(fx, np.float64)
    bow = 0.8 * np.exp(-0.5 * ((np.abs(fx) - 5.0) / 3.0) ** 2)
    return _lip(fx) + (8.0 + bow) * (1.0 - (fx / L.MOUTH_HALF_WIDTH) ** 2)


def _lower_outer(fx):
    fx = np.asarray(fx, np.float64)
    return _lip(fx) - 9.0 * (1.0 - (fx / L.MOUTH_HALF_WIDTH) ** 2)


def _jaw(n):
    ang = np.linspace(np.pi, 2 * np.pi, n)
    return 70.0 * np.cos(ang), 78.0 * np.sin(ang)


def _brow(fx_inner, fx_outer, n):
    fx = np.linspace(fx_outer, fx_inner, n)
    return fx, 44.0 + 3.0 * (1.0 - ((np.abs(fx) - 32.0) / 18.0) ** 2)


def _eye6(s):
    """iBUG eye order for the eye on side s (-1 subject's right, +1 left), clockwise in the image."""
    e, hw = L.EYE[0], L.EYE_HALF_WIDTH
    xs = s * np.array([e + hw, e + 0.4 * hw, e - 0.4 * hw, e - hw, e - 0.4 * hw, e + 0.4 * hw])
    if s > 0:   # the subject's left eye starts at its inner corner
        xs = s * np.array([e - hw, e - 0.4 * hw, e + 0.4 * hw, e + hw, e + 0.4 * hw, e - 0.4 * hw])
    up, low = _lids(xs)
    ys = np.array([L.EYE[1], up[1], up[2], L.EYE[1], low[4], low[5]])
    return xs, ys


def _ibug68():
    pts = []
    pts += list(zip(*_jaw(17)))                                          # 0-16 jaw
    pts += list(zip(*_brow(-14.0, -50.0, 5)))                            # 17-21 right brow, outer to inner
    pts += list(zip(*_brow(14.0, 50.0, 5)))[::-1]                        # 22-26 left brow, inner to outer
    pts += [(0.0, 30.0), (0.0, 18.0), (0.0, 6.0), (0.0, -4.0)]           # 27-30 nose bridge
    pts += [(-11.0, -12.0), (-6.0, -14.0), (0.0, -15.0), (6.0, -14.0), (11.0, -12.0)]   # 31-35 nostrils
    for s in (-1, 1):                                                    # 36-41, 42-47 eyes
        pts += list(zip(*_eye6(s)))
    c = L.MOUTH_HALF_WIDTH
    top = np.array([-c, -15.0, -6.0, 0.0, 6.0, 15.0, c])                 # 48-54 outer upper lip
    pts += list(zip(top, np.r_[_lip(-c), _upper_outer(top[1:-1]), _lip(c)]))
    bot = np.array([15.0, 6.0, 0.0, -6.0, -15.0])                        # 55-59 outer lower lip
    pts += list(zip(bot, _lower_outer(bot)))
    ci = c - 4.0
    inner_up = np.array([-8.0, 0.0, 8.0])                                # 60-67 inner lips
    pts += [(-ci, _lip(-ci))] + list(zip(inner_up, _lip(inner_up) + 1.5)) + [(ci, _lip(ci))]
    inner_lo = np.array([8.0, 0.0, -8.0])
    pts += list(zip(inner_lo, _lip(inner_lo) - 1.5))
    return np.array(pts, np.float64)


def _studio89():
    pts, groups = [], {"right_eye": [], "left_eye": [], "nose": [], "mouth": [], "outside": []}

    def add(group, xy):
        for p in xy:
            groups[group].append(len(pts))
            pts.append(p)
    add("outside", list(zip(*_jaw(11))))
    for s, name in ((-1, "right_eye"), (1, "left_eye")):
        add(name, list(zip(*_brow(s * 14.0, s * 50.0, 7))))
        xs = s * (L.EYE[0] + L.EYE_HALF_WIDTH * np.linspace(-1, 1, 7))
        up, low = _lids(xs)
        add(name, list(zip(xs, up)))                                    # upper lid, corner to corner
        add(name, list(zip(xs[1:-1], low[1:-1])))                        # lower lid
        add(name, [(s * L.EYE[0], L.EYE[1])])                            # pupil
        add(name, [(s * (L.EYE[0] - 5.0), _lids(s * (L.EYE[0] - 5.0))[0] + 4.0),
                   (s * (L.EYE[0] + 5.0), _lids(s * (L.EYE[0] + 5.0))[0] + 4.0)])   # lid crease
    add("nose", [(0.0, 30.0), (0.0, 20.0), (0.0, 10.0), (0.0, 0.0), (0.0, -4.0), (-14.0, -9.0), (14.0, -9.0),
                 (-11.0, -12.0), (-6.0, -14.0), (0.0, -15.0), (6.0, -14.0), (11.0, -12.0)])
    c = L.MOUTH_HALF_WIDTH
    top = np.linspace(-c, c, 7)
    add("mouth", list(zip(top, np.r_[_lip(-c), _upper_outer(top[1:-1]), _lip(c)])))
    bot = np.linspace(c, -c, 7)[1:-1]
    add("mouth", list(zip(bot, _lower_outer(bot))))
    inner = np.array([-12.0, 0.0, 12.0, -6.0])
    add("mouth", [(-(c - 4.0), _lip(c - 4.0))] + list(zip(inner[:3], _lip(inner[:3]) + 1.5)) + [(c - 4.0, _lip(c - 4.0))])
    add("mouth", list(zip(inner[:3][::-1], _lip(inner[:3]) - 1.5)))
    add("mouth", [(0.0, -24.0), (0.0, -50.0)])                            # philtrum, mentolabial sulcus
    return np.array(pts, np.float64), {k: np.array(v) for k, v in groups.items()}


_IBUG_GROUPS = {
    "right_eye": np.r_[17:22, 36:42], "left_eye": np.r_[22:27, 42:48], "nose": np.r_[27:36],
    "mouth": np.r_[48:68], "outside": np.r_[0:17],
}
_S89, _S89_GROUPS = _studio89()
LAYOUTS = {"ibug68": (_ibug68(), _IBUG_GROUPS), "studio89": (_S89, _S89_GROUPS)}


def _layout(name):
    if name not in LAYOUTS:
        raise ValueError(f"unknown landmark layout {name!r}; expected one of {sorted(LAYOUTS)}")
    return LAYOUTS[name]


def landmark_uv(layout: str = "ibug68") -> np.ndarray:
    """(N, 2) float32 UV of the layout's landmarks (N = 68 or 89)."""
    fxy = _layout(layout)[0]
    return L.face_to_uv(fxy[:, 0], fxy[:, 1])


def regions(layout: str = "ibug68") -> dict:
    """Index arrays per region: ``right_eye``, ``left_eye``, ``nose``, ``mouth`` and ``outside``."""
    return dict(_layout(layout)[1])


def _contours(n):
    t = np.linspace(0.0, 1.0, n)
    c = L.MOUTH_HALF_WIDTH
    out = {}
    x = np.linspace(-c, c, n)
    out["lips_outer_upper"] = (x, _upper_outer(x))
    out["lips_outer_lower"] = (x, _lower_outer(x))
    xi = np.linspace(-(c - 4.0), c - 4.0, n)
    out["lips_inner_upper"] = (xi, _lip(xi) + 1.5)
    out["lips_inner_lower"] = (xi, _lip(xi) - 1.5)
    for s, side in ((1, "left"), (-1, "right")):
        xe = s * (L.EYE[0] + L.EYE_HALF_WIDTH * np.linspace(-1, 1, n))
        up, low = _lids(xe)
        out[f"eyelid_upper_{side}"] = (xe, up)
        out[f"eyelid_lower_{side}"] = (xe, low)
        out[f"brow_{side}"] = _brow(s * 14.0, s * 50.0, n)
    out["jaw_line"] = _jaw(n)
    # Masking contour: a closed loop around the registered face region (forehead, temples, jaw line).
    ang = 2 * np.pi * t
    out["mask"] = (78.0 * np.cos(ang), np.where(np.sin(ang) > 0, 10.0 + 70.0 * np.sin(ang), 10.0 + 90.0 * np.sin(ang)))
    return out


CONTOURS = tuple(_contours(4))


def contour_uv(name: str, n: int = 64) -> np.ndarray:
    """(n, 2) float32 UV polyline of a registration contour (see :data:`CONTOURS`)."""
    cs = _contours(n)
    if name not in cs:
        raise ValueError(f"unknown contour {name!r}; expected one of {CONTOURS}")
    fx, fy = cs[name]
    return L.face_to_uv(fx, fy)
