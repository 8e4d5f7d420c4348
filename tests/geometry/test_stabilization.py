"""Rigid stabilisation: recovery of known head motion on SynthFaceDB expressions and a performance, the
bias of plain Kabsch, outliers, the skull term, equivariance, agreement with independent float64
reference solvers, and input validation."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.optimize import least_squares, minimize
from scipy.spatial.transform import Rotation

from facejax.data import synthfaces as sf
from facejax.data.synthfaces.performance import apply_rigid, head_motion, performance, rotation_matrix
from facejax.geometry import rigid
from facejax.geometry import stabilization as stab

TOP = sf.topology.grid_for("5k")
UV = jnp.asarray(TOP.uv)
FX, FY = (np.asarray(a) for a in sf.layout.uv_to_face(TOP.uv))
E = sf.N_EXPRESSIONS
JAW_OPEN = sf.INDEX["jaw_open"]


def angle_deg(R):
    """Rotation angles (degrees, float64) of (..., 3, 3) matrices; atan2 form, accurate near 0."""
    R = np.asarray(R, np.float64)
    v = np.stack([R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0], R[..., 1, 0] - R[..., 0, 1]], -1)
    return np.rad2deg(np.arctan2(np.linalg.norm(v, axis=-1) / 2, (np.trace(R, axis1=-2, axis2=-1) - 1) / 2))


def random_motion(seed, n, max_deg=15.0, max_mm=20.0):
    """n rigid motions with angles in [max_deg / 3, max_deg] and translations in [-max_mm, max_mm]^3."""
    rng = np.random.default_rng(seed)
    axis = rng.standard_normal((n, 3))
    axis /= np.linalg.norm(axis, axis=1, keepdims=True)
    rotvec = axis * np.deg2rad(rng.uniform(max_deg / 3, max_deg, n))[:, None]
    return jnp.asarray(rotvec, jnp.float32), jnp.asarray(rng.uniform(-max_mm, max_mm, (n, 3)), jnp.float32)


_apply_rigid = jax.jit(apply_rigid)     # one compile for all the moved copies below


@functools.lru_cache(maxsize=None)
def ident():
    """The identity of every test here (built on first use, not at import: see conftest.py)."""
    return sf.sample_identity(jax.random.PRNGKey(0))


@functools.lru_cache(maxsize=None)
def data():
    """Ground truth: the neutral, the 24 one-hot expressions and a 30-frame keyframe performance (one
    jitted call), the skull, and the same shapes moved by known rigid motions."""
    b_perf = performance(jax.random.PRNGKey(1), 30, "keyframes")
    faces = sf.faces_for(jax.tree.map(lambda a: a[None], ident()), UV, jnp.concatenate([jnp.eye(E), b_perf]))[0]
    X, P = np.asarray(faces[:E]), np.asarray(faces[E:])
    rv, tr = random_motion(0, E)
    rv_p, tr_p = head_motion(jax.random.PRNGKey(2), 30)
    return dict(X=X, ref=X[0], Xm=np.asarray(_apply_rigid(X, rv, tr)), Rm=np.asarray(rotation_matrix(rv)),
                P=P, Pm=np.asarray(_apply_rigid(P, rv_p, tr_p)), Rp=np.asarray(rotation_matrix(rv_p)),
                skull=np.asarray(jax.jit(sf.skull)(ident(), UV)))


@functools.lru_cache(maxsize=None)
def cranium():
    """Skin rigidly attached to the cranium: above the nose base and moved < 0.01 mm by every expression."""
    X = data()["X"]
    mask = (np.linalg.norm(X - X[0], axis=-1).max(0) < 0.01) & (FY > 0)
    assert mask.sum() > 300
    return mask


@functools.lru_cache(maxsize=None)
def default_fit():
    d = data()
    return stab.stabilize(d["Xm"], d["ref"], weights=sf.layout.stable_weights(UV))


def errors(res, Rmove, truth):
    """Per expression: rotation error (deg) of R_est against the inverse of the applied rotation, and the
    worst distance (mm) of the stabilised cranium skin to the un-moved ground truth."""
    rot = angle_deg(np.asarray(res.R, np.float64) @ Rmove)
    mesh = np.linalg.norm(np.asarray(res.stabilized, np.float64) - truth, axis=-1)[:, cranium()].max(1)
    return rot, mesh


# ------------------------------------------------------------------------------------------- weights

def test_stable_weights_regions():
    pts = {"mouth": (0, -35), "chin": (0, -60), "jaw": (60, -40), "cheek": (45, -15), "upper_lid": (32, 33),
           "lower_lid": (30, 27), "brow": (30, 43), "inner_brow": (14, 42), "nose_tip": (0, -3),
           "temple": (100, 50), "side": (-120, 40), "forehead": (0, 80), "nose_bridge": (0, 29),
           "cheekbone": (-58, 14)}
    fx, fy = (np.array([p[k] for p in pts.values()], np.float32) for k in (0, 1))
    w = dict(zip(pts, np.asarray(sf.layout.stable_weights(fx=fx, fy=fy))))
    for name in ("mouth", "chin", "jaw", "cheek", "upper_lid", "lower_lid", "brow", "inner_brow", "nose_tip"):
        assert w[name] == 0.0, name
    assert w["temple"] == pytest.approx(1.0) and w["side"] == pytest.approx(1.0)
    assert w["forehead"] == pytest.approx(0.1) and w["nose_bridge"] == pytest.approx(0.3)
    assert w["cheekbone"] == pytest.approx(0.1)


def test_stable_weights_uv_path_and_linearity():
    w_uv = np.asarray(sf.layout.stable_weights(UV))
    np.testing.assert_array_equal(w_uv, np.asarray(sf.layout.stable_weights(fx=FX, fy=FY)))
    parts = [np.asarray(sf.layout.stable_weights(UV, **{k: float(k == name) for k in
                                                   ("temples", "forehead", "nose_bridge", "cheekbones")}))
             for name in ("temples", "forehead", "nose_bridge", "cheekbones")]
    np.testing.assert_allclose(w_uv, parts[0] + 0.1 * parts[1] + 0.3 * parts[2] + 0.1 * parts[3], rtol=1e-6)
    assert (w_uv >= 0).all() and w_uv.max() <= 1.0 + 1e-6
    # The weighted skin stays on the upper head: nothing below the nose base, and mostly the cranium sides.
    assert w_uv[FY < 5].max() == 0.0
    assert w_uv[np.abs(FX) > 75].sum() > 0.8 * w_uv.sum()


# ------------------------------------------------------------------------------------------ recovery

def test_stabilize_recovers_inverse_motion_of_24_expressions():
    d = data()
    res = default_fit()
    rot, mesh = errors(res, d["Rm"], d["X"])
    assert rot.max() < 0.1, rot          # measured max 0.018 deg (brows_up)
    assert mesh.max() < 0.1, mesh        # measured max 0.019 mm
    # The neutral itself was only moved rigidly, so it comes back exactly (up to float32 rounding).
    np.testing.assert_allclose(res.stabilized[0], d["X"][0], atol=2e-3)
    assert res.R.shape == (E, 3, 3) and res.t.shape == (E, 3) and res.residual_mm.shape == (E,)
    assert res.inlier_weights.shape == (E, UV.shape[0])
    np.testing.assert_allclose(np.asarray(res.R) @ np.swapaxes(np.asarray(res.R), 1, 2),
                               np.broadcast_to(np.eye(3), (E, 3, 3)), atol=1e-5)
    # stabilized really is the transform applied to the input.
    np.testing.assert_allclose(res.stabilized, stab.apply_transforms(res.R, res.t, d["Xm"]), atol=1e-4)


def test_plain_kabsch_is_biased_by_the_lower_face():
    d = data()
    rot, _ = errors(default_fit(), d["Rm"], d["X"])
    R_k = np.stack([np.asarray(rigid.kabsch(x, d["ref"])[0]) for x in d["Xm"][[JAW_OPEN]]])
    rot_kabsch = angle_deg(R_k @ d["Rm"][[JAW_OPEN]])[0]
    assert rot_kabsch > 5 * rot[JAW_OPEN], (rot_kabsch, rot[JAW_OPEN])    # measured 2.8 vs 0.007 deg
    assert rot_kabsch > 1.0


def test_stabilize_sequence_recovers_head_motion_of_a_performance():
    d = data()
    W = sf.layout.stable_weights(UV)
    res = stab.stabilize_sequence(d["Pm"], d["ref"], weights=W, batch_size=10)
    rot, mesh = errors(res, d["Rp"], d["P"])
    assert rot.max() < 0.1 and mesh.max() < 0.1, (rot.max(), mesh.max())


def test_robust_to_five_percent_outlier_vertices():
    d = data()
    rng = np.random.default_rng(7)
    bad = rng.random(d["Xm"].shape[:2]) < 0.05
    off = rng.standard_normal(d["Xm"].shape)
    off *= rng.uniform(5.0, 30.0, bad.shape + (1,)) / np.linalg.norm(off, axis=-1, keepdims=True)
    Xo = np.where(bad[..., None], d["Xm"] + off, d["Xm"]).astype(np.float32)
    res = stab.stabilize(Xo, d["ref"], weights=sf.layout.stable_weights(UV))
    rot = angle_deg(np.asarray(res.R, np.float64) @ d["Rm"])
    mesh = np.linalg.norm(np.asarray(stab.apply_transforms(res.R, res.t, d["Xm"])) - d["X"], axis=-1)
    assert rot.max() < 0.1 and mesh[:, cranium()].max() < 0.1, (rot.max(), mesh[:, cranium()].max())
    # The outliers inside the weighted region are recognised as such.
    W = np.asarray(sf.layout.stable_weights(UV))
    iw = np.asarray(res.inlier_weights)
    stable = bad & (W > 0.5)[None]
    assert iw[stable].max() < 1e-3 * iw[~bad & (W > 0.5)[None]].mean()


@functools.lru_cache(maxsize=None)
def no_consensus_fit():
    d = data()
    return stab.stabilize(d["Xm"], d["ref"], weights=sf.layout.stable_weights(UV), consensus=0)


def test_consensus_pass_reduces_bias_of_sliding_forehead():
    d = data()
    rot1, _ = errors(default_fit(), d["Rm"], d["X"])
    rot0, _ = errors(no_consensus_fit(), d["Rm"], d["X"])
    assert rot1.max() < 0.7 * rot0.max(), (rot1.max(), rot0.max())      # measured 0.018 vs 0.051 deg


# --------------------------------------------------------------------------------------------- skull

def test_skull_term_does_not_hurt_with_uniform_weights():
    d = data()
    rot_plain, mesh_plain = errors(stab.stabilize(d["Xm"], d["ref"]), d["Rm"], d["X"])
    rot_skull, mesh_skull = errors(stab.stabilize(d["Xm"], d["ref"], skull=d["skull"]), d["Rm"], d["X"])
    # SynthFaceDB expressions change the forehead's tissue depth (brows_up: up to 4 mm), so here the term
    # is about neutral (measured 0.0292 vs 0.0273 deg); allow 25% so rounding cannot flip the test.
    assert rot_skull.max() < 1.25 * rot_plain.max() and mesh_skull.max() < 1.25 * mesh_plain.max()
    assert rot_skull.max() < 0.1 and rot_plain.max() < 0.1


def sliding_forehead():
    """24 copies of the neutral whose upper forehead slid 1.5-4.5 mm up over the skull at constant tissue
    depth (the face evaluated at shifted UV), each moved rigidly."""
    shift = np.repeat([1.5, 3.0, 4.5], 8)[:, None] * np.asarray(
        stab._smoothstep(55.0, 65.0, FY) * (1.0 - stab._smoothstep(60.0, 80.0, np.abs(FX))))[None]
    uv = sf.layout.face_to_uv(np.broadcast_to(FX, shift.shape), FY - shift).reshape(-1, 2)
    X = np.asarray(sf.face(ident(), uv)).reshape(E, -1, 3)     # one call: the surface is a function of UV
    rv, tr = random_motion(3, E)
    return X, np.asarray(_apply_rigid(X, rv, tr)), np.asarray(rotation_matrix(rv))


def test_skull_term_lets_skin_slide_over_the_bone():
    d = data()
    X, Xm, Rm = sliding_forehead()
    W = sf.layout.stable_weights(UV, forehead=1.0)     # poor weights: trust the (sliding) forehead fully
    rot_plain = angle_deg(np.asarray(stab.stabilize(Xm, d["ref"], weights=W).R, np.float64) @ Rm)
    res = stab.stabilize(Xm, d["ref"], weights=W, skull=d["skull"], skull_weight=10.0)
    rot_skull = angle_deg(np.asarray(res.R, np.float64) @ Rm)
    assert rot_plain.max() > 1.0                  # the slide looks like a head nod: measured 2.9 deg
    assert rot_skull.max() < 0.1, rot_skull.max()  # measured 0.018 deg
    assert rot_skull.max() < 0.1 * rot_plain.max()


def test_skull_least_squares_matches_scipy_reference():
    """robust=None with a skull minimises sum w |Rx+t-y|^2 + lam sum w tau (n.(Rx+t-s) - h)^2; compare with
    scipy's float64 least squares on that energy, written out here."""
    rng = np.random.default_rng(11)
    V = 200
    y = rng.standard_normal((V, 3)) * np.array([60.0, 80.0, 50.0])
    n = rng.standard_normal((V, 3))
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    h = rng.uniform(3.0, 16.0, V)
    s = y - h[:, None] * n
    w = rng.uniform(0.0, 1.0, V)
    target_h = h + rng.normal(0.0, 0.5, V)           # thickness table differs from the reference's depth
    lam, (lo, hi) = 3.0, (7.0, 14.0)
    u = np.clip((target_h - hi) / (lo - hi), 0, 1)
    tau = u * u * (3 - 2 * u)
    R0 = Rotation.from_rotvec([0.1, -0.2, 0.05]).as_matrix()
    x = (y + rng.normal(0.0, 1.0, y.shape)) @ R0.T + np.array([5.0, -3.0, 8.0])   # non-rigid + moved

    def resid(p):
        q = x @ Rotation.from_rotvec(p[:3]).as_matrix().T + p[3:]
        return np.concatenate([(np.sqrt(w)[:, None] * (q - y)).ravel(),
                               np.sqrt(lam * w * tau) * (np.sum(n * (q - s), 1) - target_h)])

    ref = least_squares(resid, np.zeros(6), xtol=1e-14, ftol=1e-14, gtol=1e-14)
    R_ref = Rotation.from_rotvec(ref.x[:3]).as_matrix()
    res = stab.stabilize(x[None].astype(np.float32), y.astype(np.float32), weights=w.astype(np.float32),
                         skull=s.astype(np.float32), thickness=target_h.astype(np.float32), robust=None,
                         skull_weight=lam, thin_tissue=(lo, hi))
    assert angle_deg(np.asarray(res.R[0], np.float64) @ R_ref.T) < 1e-4     # float32 solve
    np.testing.assert_allclose(res.t[0], ref.x[3:], atol=2e-3)   # ~1e-5 relative to the 100 mm coordinates


# ----------------------------------------------------------------------------- independent references

def rho(d, loss, c):
    if loss == "huber":
        return np.where(d <= c, 0.5 * d * d, c * d - 0.5 * c * c)
    return 0.5 * d * d / (1.0 + d * d / (c * c))


def check_is_minimiser(res_R, res_t, x, y, w, loss, c, p0):
    """scipy's BFGS on sum_i w_i rho(|R x_i + t - y_i|) (float64, written here), started from the true
    motion p0, must land on the solver's transform, and the solver's energy must not be higher."""
    def energy(p):
        q = x @ Rotation.from_rotvec(p[:3]).as_matrix().T + p[3:]
        return np.sum(w * rho(np.linalg.norm(q - y, axis=1), loss, c))

    ref = minimize(energy, p0, method="BFGS", options={"gtol": 1e-8})
    R_ref = Rotation.from_rotvec(ref.x[:3]).as_matrix()
    assert angle_deg(np.asarray(res_R, np.float64) @ R_ref.T) < 1e-3          # float32 vs float64 solver
    np.testing.assert_allclose(res_t, ref.x[3:], atol=1e-2)
    p_ours = np.concatenate([Rotation.from_matrix(np.asarray(res_R, np.float64)).as_rotvec(), res_t])
    assert energy(p_ours) <= ref.fun * (1 + 1e-5) + 1e-9


def test_huber_fit_is_the_minimiser_of_the_robust_energy():
    rng = np.random.default_rng(5)
    V = 400
    y = rng.standard_normal((V, 3)) * 50.0
    x = y + rng.normal(0.0, 0.3, y.shape)
    moving = rng.random(V) < 0.3
    x[moving] += rng.normal(0.0, 4.0, (moving.sum(), 3))        # "expression" motion on 30% of the points
    w = rng.uniform(0.2, 1.0, V)
    R0, t0 = Rotation.from_rotvec([0.15, 0.1, -0.2]).as_matrix(), np.array([10.0, 0.0, -5.0])
    xm = x @ R0.T + t0
    res = stab.stabilize(xm[None].astype(np.float32), y.astype(np.float32), weights=w.astype(np.float32),
                         robust="huber", consensus=0)
    p0 = np.concatenate([Rotation.from_matrix(R0.T).as_rotvec(), -R0.T @ t0])
    check_is_minimiser(res.R[0], np.asarray(res.t[0], np.float64), xm, y, w, "huber", 1.0, p0)


def test_geman_mcclure_fit_is_the_minimiser_of_the_robust_energy():
    """consensus=0, jaw_open with the stable weights: the fit minimises the Geman-McClure energy."""
    d = data()
    res = no_consensus_fit()
    w = np.asarray(sf.layout.stable_weights(UV), np.float64)
    Rm = d["Rm"][JAW_OPEN].astype(np.float64)
    x = d["Xm"][JAW_OPEN].astype(np.float64)
    t_true = np.mean(d["X"][0][cranium()] - x[cranium()] @ Rm, axis=0)   # true inverse motion as the start
    p0 = np.concatenate([Rotation.from_matrix(Rm.T).as_rotvec(), t_true])
    check_is_minimiser(res.R[JAW_OPEN], np.asarray(res.t[JAW_OPEN], np.float64), x,
                       d["ref"].astype(np.float64), w, "geman_mcclure", 1.0, p0)


def test_robust_none_without_skull_is_weighted_kabsch():
    rng = np.random.default_rng(2)
    y = rng.standard_normal((300, 3)) * 40.0
    X = np.stack([y + rng.normal(0, 2.0, y.shape) for _ in range(3)]) @ Rotation.from_rotvec(
        [0.2, 0.0, 0.1]).as_matrix().T + 7.0
    w = rng.uniform(0, 1, 300)
    res = stab.stabilize(X.astype(np.float32), y.astype(np.float32), weights=w.astype(np.float32), robust=None)
    for e in range(3):                                 # naive weighted Kabsch (SVD of the covariance)
        mx, my = w @ X[e] / w.sum(), w @ y / w.sum()
        U, _, Vt = np.linalg.svd(((y - my) * w[:, None]).T @ (X[e] - mx))
        D = np.diag([1, 1, np.sign(np.linalg.det(U @ Vt))])
        R = U @ D @ Vt
        np.testing.assert_allclose(res.R[e], R, atol=2e-6)
        np.testing.assert_allclose(res.t[e], my - R @ mx, atol=1e-4)


def test_rigid_copies_are_recovered_exactly_in_float64():
    """Rigidly moved copies of a mesh must coincide after stabilisation."""
    ref = np.asarray(data()["ref"], np.float64)[::7]
    rv, tr = random_motion(9, 4)
    with jax.enable_x64(True):
        X = np.asarray(apply_rigid(jnp.asarray(ref), jnp.asarray(rv, jnp.float64), jnp.asarray(tr, jnp.float64)))
        res = stab.stabilize(X, ref)
        assert res.R.dtype == jnp.float64
        np.testing.assert_allclose(res.stabilized, np.broadcast_to(ref, X.shape), atol=1e-8)


# ------------------------------------------------------------------------------------------ equivariance

def test_moving_the_reference_moves_the_result():
    """Stabilising into a moved reference (skin and skull) gives the moved canonical frame:
    R' = G R, t' = G t + g and stabilized' = G stabilized + g."""
    d = data()
    W = sf.layout.stable_weights(UV)
    G = Rotation.from_rotvec([0.1, -0.25, 0.2]).as_matrix()
    g = np.array([12.0, -30.0, 4.0])
    move = lambda p: (p @ G.T + g).astype(np.float32)
    base = default_fit()
    moved = stab.stabilize(d["Xm"], move(d["ref"]), weights=W)
    # Both are float32 iterative solves from different starting frames: agree to ~1e-5 relative.
    np.testing.assert_allclose(moved.stabilized, move(np.asarray(base.stabilized, np.float64)), atol=2e-3)
    assert angle_deg(np.asarray(moved.R, np.float64) @ np.swapaxes(G @ np.asarray(base.R, np.float64), 1, 2)
                     ).max() < 1e-3
    np.testing.assert_allclose(moved.t, np.asarray(base.t) @ G.T + g, atol=2e-3)


def test_apply_transforms_matches_per_frame_rigid_apply():
    rng = np.random.default_rng(4)
    R = Rotation.random(3, random_state=4).as_matrix().astype(np.float32)
    t = rng.normal(0, 10, (3, 3)).astype(np.float32)
    pts = rng.normal(0, 50, (3, 2, 5, 3)).astype(np.float32)
    out = np.asarray(stab.apply_transforms(R, t, pts))
    for e in range(3):
        np.testing.assert_allclose(out[e], np.asarray(rigid.apply(R[e], t[e], pts[e])), rtol=1e-5, atol=1e-4)


# ---------------------------------------------------------------------------------------------- errors

def _small():
    rng = np.random.default_rng(0)
    y = rng.standard_normal((20, 3)).astype(np.float32) * 30
    return np.stack([y, y + 1]), y


@pytest.mark.parametrize("kwargs, match", [
    (dict(expressions=np.zeros((20, 3))), "expressions must be an"),
    (dict(expressions=np.zeros((0, 20, 3))), "E >= 1"),
    (dict(reference=np.zeros((19, 3))), "reference must be"),
    (dict(expressions=np.full((2, 20, 3), np.nan)), "expressions must be finite"),
    (dict(weights=np.ones(19)), "weights must have shape"),
    (dict(weights=-np.ones(20)), "non-negative"),
    (dict(weights=np.r_[1.0, 1.0, np.zeros(18)]), "at least 3"),
    (dict(weights=np.r_[np.ones(3), np.zeros(17)], reference="collinear"), "collinear"),
    (dict(robust="cauchy"), "robust must be one of"),
    (dict(scale=0.0), "scale must be"),
    (dict(scale=float("nan")), "scale must be"),
    (dict(skull_weight=-1.0), "skull_weight"),
    (dict(consensus=-1), "consensus"),
    (dict(consensus=1.5), "consensus"),
    (dict(iterations=0), "iterations"),
    (dict(thickness=np.ones(20)), "thickness needs a skull"),
    (dict(skull=np.zeros((19, 3))), "skull must be"),
    (dict(skull="same"), "coincides"),
    (dict(skull="offset", thickness=np.ones(19)), "thickness must have shape"),
    (dict(skull="offset", thickness=-np.ones(20)), "thickness must be >= 0"),
    (dict(skull="offset", thin_tissue=(10.0, 5.0)), "thin_tissue"),
    (dict(skull="offset", thin_tissue=3.0), "thin_tissue"),
])
def test_stabilize_rejects_bad_inputs(kwargs, match):
    X, y = _small()
    kwargs = dict(kwargs)
    if isinstance(kwargs.get("reference"), str):
        y = y.copy()
        y[:3] = [[0, 0, 0], [1, 1, 1], [2, 2, 2]]
        kwargs.pop("reference")
    if isinstance(kwargs.get("skull"), str):
        kwargs["skull"] = y if kwargs["skull"] == "same" else y - 5.0
    args = dict(expressions=X, reference=y)
    args.update({k: kwargs.pop(k) for k in ("expressions", "reference") if k in kwargs})
    with pytest.raises(ValueError, match=match):
        stab.stabilize(args["expressions"], args["reference"], **kwargs)


def test_other_entry_points_reject_bad_inputs():
    X, y = _small()
    with pytest.raises(ValueError, match="batch_size"):
        stab.stabilize_sequence(X, y, batch_size=0)
    with pytest.raises(ValueError, match="frames must be"):
        stab.stabilize_sequence(X[0], y)
    with pytest.raises(ValueError, match="expected R"):
        stab.apply_transforms(np.eye(3), np.zeros(3), X)
    with pytest.raises(ValueError, match="points must be"):
        stab.apply_transforms(np.eye(3)[None], np.zeros((1, 3)), X)
    with pytest.raises(ValueError, match="either uv or fx/fy"):
        sf.layout.stable_weights(UV, fx=FX, fy=FY)
    with pytest.raises(ValueError, match="give uv"):
        sf.layout.stable_weights(fx=FX)
    with pytest.raises(ValueError, match="uv must be"):
        sf.layout.stable_weights(np.zeros((5, 3)))
    with pytest.raises(ValueError, match="fx and fy"):
        sf.layout.stable_weights(fx=FX, fy=FY[:-1])
    with pytest.raises(ValueError, match="forehead"):
        sf.layout.stable_weights(UV, forehead=-1.0)
