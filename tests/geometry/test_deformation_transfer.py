"""Deformation transfer (Sumner & Popović 2004): exact cases from the maths, the paper's own system
with free fourth vertices as a reference, anchors, masks, components and bad input.

Tolerances: the solve is a float64 sparse Cholesky of the normal matrix M, whose forward error is
bounded by about cond(M) * eps relative to the solution (backward-stable Cholesky, right-hand side
rounded at eps). ``_tol`` computes cond(M) of the prepared matrix (dense eigenvalues of a 642 x 642
matrix, ~1.4e6 here) and allows 10x that bound, in units of the result's magnitude.
"""

import functools

import numpy as np
import pytest
import trimesh

from facejax.geometry import deformation_transfer as dt

EPS = np.finfo(np.float64).eps


@functools.cache
def _sphere(subdivisions=3):
    s = trimesh.creation.icosphere(subdivisions=subdivisions)
    v, f = np.asarray(s.vertices, np.float64), np.asarray(s.faces, np.int32)
    v.flags.writeable = False
    f.flags.writeable = False
    return v, f


def _target(v):
    """A differently shaped target in correspondence: a bumpy ellipsoid."""
    return v * np.array([1.0, 1.5, 0.7]) + 0.05 * np.sin(5.0 * v[:, [2, 0, 1]])


def _bend(v, amount=0.2):
    """A smooth non-linear, non-rigid deformation of the source."""
    return v + amount * np.sin(3.0 * v[:, [1, 2, 0]]) + 0.1 * amount * v * v[:, [2, 0, 1]]


def _cond(T) -> float:
    ev = np.linalg.eigvalsh(T.matrix.toarray())
    return float(ev[-1] / ev[0])


def _tol(T, x) -> float:
    return 10 * _cond(T) * EPS * float(np.abs(x).max())


def _gradients_4v(rest, deformed, faces):
    """Independent reference: the paper's fourth-vertex frames and Q = Ṽ V⁻¹, one triangle at a time."""
    out = []
    for a, b, c in faces:
        def frame(p):
            e1, e2 = p[b] - p[a], p[c] - p[a]
            n = np.cross(e1, e2)
            return np.column_stack([e1, e2, n / np.sqrt(np.linalg.norm(n))])
        out.append(frame(deformed) @ np.linalg.inv(frame(rest)))
    return np.array(out)


# --------------------------------------------------------------------------------- exact cases


def test_gradient_of_one_triangle_by_hand():
    rest = np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0]])
    deformed = rest * [2.0, 3.0, 1.0] + [5.0, -1.0, 2.0]
    # rest v4 - v1 = (0, 0, 1) / sqrt(1); deformed: e1 x e2 = (0, 0, 6) -> (0, 0, 6 / sqrt 6)
    expected = np.diag([2.0, 3.0, np.sqrt(6.0)])
    q = dt.deformation_gradients(rest, deformed, [[0, 1, 2]])
    assert q.shape == (1, 3, 3)
    np.testing.assert_allclose(q[0], expected, rtol=0, atol=1e-15)
    # a collapsed deformed triangle is allowed: v4 -> v1 (the limit), here Ṽ = [0, e2, 0]
    collapsed = rest.copy()
    collapsed[1] = collapsed[0]
    np.testing.assert_allclose(dt.deformation_gradients(rest, collapsed, [[0, 1, 2]])[0],
                               [[0, 0, 0], [0, 1, 0], [0, 0, 0]], atol=1e-15)


def test_matches_the_papers_system_with_free_fourth_vertices():
    # Reference: the paper's least squares with the deformed target's fourth vertices as extra
    # unknowns (V + F per coordinate), T_j = [x2-x1, x3-x1, x4-x1] V_j⁻¹, solved densely; one anchor.
    v, f = _sphere(1)
    tgt, d = _target(v), _bend(v)
    Q = _gradients_4v(v, d, f)
    nv, nf = len(v), len(f)
    A = np.zeros((9 * nf, 3 * (nv + nf)))                     # unknowns: [x (V, 3); x4 (F, 3)] raveled
    c = np.zeros(9 * nf)
    for j, (a, b, cc) in enumerate(f):
        e1, e2 = tgt[b] - tgt[a], tgt[cc] - tgt[a]
        n = np.cross(e1, e2)
        Vi = np.linalg.inv(np.column_stack([e1, e2, n / np.sqrt(np.linalg.norm(n))]))
        for dd in range(3):
            for s in range(3):
                r = 9 * j + 3 * dd + s
                for corner, coef in ((b, Vi[0, s]), (cc, Vi[1, s]), (nv + j, Vi[2, s])):
                    A[r, 3 * corner + dd] += coef
                A[r, 3 * a + dd] -= Vi[0, s] + Vi[1, s] + Vi[2, s]
                c[r] = Q[j, dd, s]
    anchor = 5
    pin = np.zeros((3, A.shape[1]))
    pin[[0, 1, 2], [3 * anchor, 3 * anchor + 1, 3 * anchor + 2]] = 1.0
    goal = tgt[anchor] + (d - v)[anchor]
    x = np.linalg.lstsq(np.vstack([A, pin]), np.r_[c, goal], rcond=None)[0][:3 * nv].reshape(nv, 3)
    out = dt.transfer(v, d, tgt, f, anchors=[anchor])
    np.testing.assert_allclose(out, x, rtol=0, atol=1e-10)
    np.testing.assert_allclose(out[anchor], goal, rtol=0, atol=1e-12)   # one anchor lands exactly


def test_target_equal_to_source_reproduces_the_source():
    v, f = _sphere()
    d = np.stack([_bend(v, a) for a in (0.05, 0.2, 0.4)])
    T = dt.prepare(v, f)
    out = T(v, d)
    assert out.shape == d.shape and out.dtype == np.float64
    np.testing.assert_allclose(out, d, rtol=0, atol=_tol(T, d))
    single = T(v, d[1])
    assert single.shape == v.shape
    # a pose alone = the same pose in a stack (up to the rounding of a one- vs a many-column solve)
    np.testing.assert_allclose(single, out[1], rtol=0, atol=1e-13)
    np.testing.assert_array_equal(dt.transfer(v, d, v, f), out)


@pytest.mark.parametrize("anchors", [None, "one", "region"])
def test_scale_and_translation_of_the_target(anchors):
    # target = s * source + t: x = s * source_deformed + t has T_j = Q_j, so it is the solution when
    # the anchors agree with it, i.e. when they do not move in the source (here: a fixed lower cap)
    v, f = _sphere()
    s, t = 2.5, np.array([1.0, -3.0, 0.5])
    ramp = np.clip((v[:, 2] + 0.3) / 0.8, 0.0, 1.0) ** 2      # 0 on the cap z < -0.3
    d = v + ramp[:, None] * (_bend(v) - v)
    fixed = np.flatnonzero(ramp == 0)
    assert len(fixed) > 10 and np.linalg.norm(d - v, axis=1)[ramp > 0].min() > 0
    a = {None: None, "one": fixed[:1], "region": fixed}[anchors]
    T = dt.prepare(s * v + t, f, anchors=a)
    expected = s * d + t
    np.testing.assert_allclose(T(v, d), expected, rtol=0, atol=_tol(T, expected))


def test_pure_translation_of_the_source_translates_the_target():
    v, f = _sphere()
    tgt, t = _target(v), np.array([0.3, -2.0, 7.0])
    T = dt.prepare(tgt, f)
    np.testing.assert_allclose(T(v, v + t), tgt + t, rtol=0, atol=_tol(T, tgt + t))


def test_pure_rotation_of_the_source_rotates_every_target_triangle():
    v, f = _sphere()
    tgt = _target(v)
    R = trimesh.transformations.rotation_matrix(0.9, [1.0, 2.0, -0.5])[:3, :3]
    T = dt.prepare(tgt, f)
    out = T(v, v @ R.T)
    tol = _tol(T, out)
    q = _gradients_4v(tgt, out, f)                         # (F, 3, 3), independent of the module
    assert np.abs(q - R).max() < 10 * tol                  # gradients ~ 1/edge (~0.1) times position error
    # so the result is R * target up to a translation (fixed by the least-moving vertex)
    shift = out - tgt @ R.T
    np.testing.assert_allclose(shift, np.broadcast_to(shift[0], shift.shape), rtol=0, atol=tol)


def test_linear_in_gradients_and_anchor_targets():
    # The solve is linear in (Q, anchor targets) for fixed rest frames and explicit anchors. (From
    # meshes it is not: the fourth vertex e1 x e2 / sqrt|e1 x e2| is non-linear, and automatic
    # anchors pick the least-moving vertex per pose.)
    v, f = _sphere()
    tgt = _target(v)
    T = dt.prepare(tgt, f, anchors=[0, 100, 400])
    Q1, Q2 = T.gradients(v, _bend(v)), T.gradients(v, _bend(v, -0.3) @ np.diag([1.0, 1.2, 0.9]))
    rng = np.random.default_rng(0)
    p1, p2 = tgt[T.anchors] + rng.normal(0, 0.1, (3, 3)), tgt[T.anchors] + rng.normal(0, 0.1, (3, 3))
    al, be = 0.3, -1.7
    r1, r2 = T.from_gradients(Q1, p1), T.from_gradients(Q2, p2)
    blend = T.from_gradients(al * Q1 + be * Q2, al * p1 + be * p2)
    np.testing.assert_allclose(blend, al * r1 + be * r2, rtol=0, atol=_tol(T, blend))
    # and from_gradients is what __call__ solves, with anchor targets rest + source displacement
    d = _bend(v)
    np.testing.assert_allclose(T.from_gradients(Q1, tgt[T.anchors] + (d - v)[T.anchors])[0], T(v, d),
                               rtol=0, atol=1e-12)


@pytest.mark.parametrize("anchors", [None, [0, 100, 400]])
def test_retarget_equals_a_fresh_preparation(anchors):
    # one mesh prepared on many rest shapes (the ICT model's identities): the connectivity work is
    # reused, the values are not, so the result is a fresh prepare's up to summation order
    v, f = _sphere()
    mask = v[f].mean(1)[:, 2] > -0.5
    tgt, d = _target(v), _bend(v)
    base = dt.prepare(v, f, anchors=anchors, anchor_weight=50.0, mask=mask)
    T, R = dt.prepare(tgt, f, anchors=anchors, anchor_weight=50.0, mask=mask), base.retarget(tgt)
    assert abs(R.matrix - T.matrix).max() <= 1e-14 * abs(T.matrix).max() and R.weight == pytest.approx(T.weight)
    np.testing.assert_array_equal(R.solved, T.solved)
    np.testing.assert_array_equal(R.components, T.components)
    np.testing.assert_allclose(R(v, d), T(v, d), rtol=0, atol=_tol(T, d))
    np.testing.assert_allclose(base(v, d), dt.prepare(v, f, anchors=anchors, anchor_weight=50.0, mask=mask)(v, d),
                               rtol=0, atol=0)                       # the base is unchanged
    with pytest.raises(ValueError, match="target_rest must have 642 points"):
        base.retarget(tgt[:-1])
    flat = tgt.copy()
    flat[f[0][0]] = flat[f[0][1]]
    with pytest.raises(ValueError, match=r"target_rest has \d+ zero-area triangle"):
        base.retarget(flat)


# ------------------------------------------------------------------------------------ anchors


def test_one_anchor_per_component_makes_the_weight_irrelevant():
    v, f = _sphere()
    tgt, d = _target(v), _bend(v)
    lo, hi = dt.transfer(v, d, tgt, f, anchors=[7], anchor_weight=1.0), dt.transfer(v, d, tgt, f, anchors=[7],
                                                                                     anchor_weight=1e6)
    np.testing.assert_allclose(lo, hi, rtol=0, atol=1e-9)
    np.testing.assert_allclose(lo[7], tgt[7] + (d - v)[7], rtol=0, atol=1e-12)


def test_anchor_weight_is_scale_free_and_holds_conflicting_anchors():
    v, f = _sphere()
    tgt, d = _target(v), _bend(v)
    anc = np.random.default_rng(1).choice(len(v), 12, replace=False)
    out = dt.transfer(v, d, tgt, f, anchors=anc)
    # relative weight: scaling every mesh by s scales the result by s (and translating translates)
    s, t = 40.0, np.array([3.0, 1.0, -2.0])
    np.testing.assert_allclose(dt.transfer(s * v + t, s * d + t, s * tgt + t, f, anchors=anc), s * out + t,
                               rtol=0, atol=1e-8 * s)
    # these anchors disagree with the gradients; at the default weight each ends within 1% of its
    # disagreement (the documented ~0.1%, with margin), and a 100x smaller weight lets them drift more
    goal = tgt[anc] + (d - v)[anc]
    free = dt.transfer(v, d, tgt, f, anchors=anc[:1])
    conflict = np.linalg.norm(free[anc[1:]] - goal[1:], axis=1)
    dev = np.linalg.norm(out[anc[1:]] - goal[1:], axis=1)
    soft = np.linalg.norm(dt.transfer(v, d, tgt, f, anchors=anc, anchor_weight=10.0)[anc[1:]] - goal[1:], axis=1)
    assert conflict.min() > 1e-3 and (dev / conflict).max() < 1e-2 and (soft > dev).all()


def test_components_need_anchors_or_are_pinned_automatically():
    v, f = _sphere(2)
    v2 = np.concatenate([v, v + [3.0, 0, 0]])
    f2 = np.concatenate([f, f + len(v)])
    d2 = np.concatenate([_bend(v), _bend(v, -0.3) + [3.0, 0, 0]])
    with pytest.raises(ValueError, match=r"1 of the 2 connected components .*no anchor.*162 vertices"):
        dt.prepare(v2, f2, anchors=[0])
    T = dt.prepare(v2, f2)                                 # each component pinned at its least-moving vertex
    np.testing.assert_allclose(T(v2, d2), d2, rtol=0, atol=_tol(T, d2))
    T2 = dt.prepare(v2, f2, anchors=[0, len(v) + 3])
    np.testing.assert_allclose(T2(v2, d2), d2, rtol=0, atol=_tol(T2, d2))


def test_automatic_anchor_is_the_least_moving_vertex():
    v, f = _sphere()
    tgt = _target(v)
    d = _bend(v) - _bend(v)[17] + v[17]                    # vertex 17 alone does not move
    motion = np.linalg.norm(d - v, axis=1)
    assert motion[17] < 1e-15 and np.delete(motion, 17).min() > 1e-4
    out = dt.transfer(v, d, tgt, f)
    np.testing.assert_allclose(out[17], tgt[17], rtol=0, atol=1e-12)
    np.testing.assert_allclose(out, dt.transfer(v, d, tgt, f, anchors=[17]), rtol=0, atol=1e-9)


# ---------------------------------------------------------------------- mask and loose vertices


def test_unreferenced_vertices_follow_the_source_displacement():
    v, f = _sphere()
    extra = np.array([[5.0, 5.0, 5.0], [-4.0, 0.0, 1.0]])
    vs = np.concatenate([v, extra])
    tgt = np.concatenate([_target(v), extra * 2.0])
    d = np.concatenate([_bend(v), extra + [[1.0, 2.0, 3.0], [0.0, -1.0, 0.0]]])
    T = dt.prepare(tgt, f)
    assert len(T.solved) == len(v) and (T.components[len(v):] == -1).all()
    out = T(vs, d)
    np.testing.assert_array_equal(out[len(v):], tgt[len(v):] + (d - vs)[len(v):])
    np.testing.assert_allclose(out[:len(v)], dt.transfer(v, d[:len(v)], tgt[:len(v)], f), rtol=0, atol=1e-12)


def test_mask_drops_triangles_from_the_energy():
    v, f = _sphere()
    mask = v[f].mean(1)[:, 2] > -0.2
    inside = np.unique(f[mask])
    outside = np.setdiff1d(np.arange(len(v)), inside)       # in no masked triangle
    whole = np.flatnonzero(np.isin(f, outside).all(1))
    assert len(whole) > 0
    tgt = v.copy()
    tgt[outside] = 0.3 * tgt[outside] + 0.2                  # the target differs only off the mask ...
    tgt[f[whole[0]]] = tgt[f[whole[0]][0]]                   # ... where one triangle is even collapsed
    d = _bend(v)
    with pytest.raises(ValueError, match=r"target_rest has \d+ zero-area triangle\(s\).*mask="):
        dt.prepare(tgt, f)
    T = dt.prepare(tgt, f, mask=mask)
    np.testing.assert_array_equal(T.solved, inside)
    out = T(v, d)
    np.testing.assert_allclose(out[inside], d[inside], rtol=0, atol=_tol(T, d))   # on the mask: target = source
    np.testing.assert_array_equal(out[outside], tgt[outside] + (d - v)[outside])


# ---------------------------------------------------------------------------------- bad input


def test_bad_input_raises_clear_errors():
    v, f = _sphere(1)
    d = _bend(v)
    with pytest.raises(ValueError, match="source_deformed must have 42 points"):
        dt.transfer(v, d[:-1], v, f)
    with pytest.raises(ValueError, match="target_rest must be an"):
        dt.transfer(v, d, v[:, :2], f)
    with pytest.raises(ValueError, match="source_rest must have 42 points"):
        dt.prepare(v, f)(v[:-2], d[:-2])
    with pytest.raises(ValueError, match=r"\(K, 42, 3\) stack"):
        dt.transfer(v, d[None, None], v, f)
    bad = d.copy()
    bad[3, 1] = np.nan
    with pytest.raises(ValueError, match="source_deformed must be finite"):
        dt.transfer(v, bad, v, f)
    with pytest.raises(ValueError, match="target_rest must be finite"):
        dt.transfer(v, d, bad, f)
    flat = v.copy()
    a, b = f[0][:2]
    flat[a] = flat[b]                                        # collapses the two triangles on edge (a, b)
    with pytest.raises(ValueError, match=r"target_rest has 2 zero-area triangle\(s\)"):
        dt.transfer(v, d, flat, f)
    with pytest.raises(ValueError, match=r"source_rest has 2 zero-area triangle\(s\)"):
        dt.transfer(flat, d, v, f)
    with pytest.raises(ValueError, match="outside the valid range"):
        dt.transfer(v, d, v, f + 1)
    with pytest.raises(ValueError, match=r"mask must be a \(80,\) bool"):
        dt.transfer(v, d, v, f, mask=np.ones(79, bool))
    with pytest.raises(ValueError, match="mask selects no triangle"):
        dt.transfer(v, d, v, f, mask=np.zeros(80, bool))
    with pytest.raises(ValueError, match=r"anchors must be vertex indices in \[0, 42\)"):
        dt.transfer(v, d, v, f, anchors=[42])
    with pytest.raises(ValueError, match="anchors must be a non-empty 1-D integer"):
        dt.transfer(v, d, v, f, anchors=[0.5])
    for w in (0.0, -1.0, np.inf, "big"):
        with pytest.raises(ValueError, match="anchor_weight must be a finite number > 0"):
            dt.transfer(v, d, v, f, anchor_weight=w)
    T = dt.prepare(v, f, anchors=[0])
    with pytest.raises(ValueError, match=r"Q must be \(K, 80, 3, 3\)"):
        T.from_gradients(np.zeros((2, 79, 3, 3)))
    with pytest.raises(ValueError, match=r"anchor_targets must be \(1, 1, 3\)"):
        T.from_gradients(np.zeros((80, 3, 3)), np.zeros((2, 3)))
