"""Retargeting baselines (facejax.retarget.baselines, thesis Sec. 4.2.4) on SynthFaceDB.

The exact retarget of a source frame with blendweights b is the target identity evaluated with the
same b, so errors are measured against it. Checks: deformation transfer against a naive
least-squares reference written from the paper's definition, its neutral and same-identity exact
cases; the global rig's exact recovery of model shapes, its ridge solution and the fixed point of its
alternation against numpy/scipy references; every baseline beating the target neutral on held-out
expression combinations; rigid invariance; input validation."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.optimize import least_squares
from scipy.spatial.transform import Rotation

from facejax.data import synthfaces as sf
from facejax.retarget import baselines as rb

N_RIG = 20          # thesis Sec. 4.2.3: N <= 20 shapes per character; the rig is the first 20 expressions
IN_RIG = [          # held-out combinations of rig shapes (the rigs hold single expressions only)
    {"smile": 0.6, "jaw_open": 0.5, "brows_up": 0.4},
    {"kiss": 0.7, "eyes_closed_left": 1.0},
    {"mouth_left": 0.5, "cheek_puff": 0.5, "sneer": 0.6},
]
OUT_OF_RIG = [      # also uses expressions outside the rig (frown, eyes_wide, upper_lip_raise): reported only
    {"frown": 0.8, "eyes_wide": 0.6},
    {"upper_lip_raise": 0.7, "smile": 0.4, "brows_down": 0.5},
]


def _combo(d):
    b = np.zeros(sf.N_EXPRESSIONS, np.float32)
    for name, v in d.items():
        b[sf.INDEX[name]] = v
    return b


def _rigid(seed, angle=0.3, shift=20.0):
    rng = np.random.default_rng(seed)
    rv = rng.standard_normal(3)
    return Rotation.from_rotvec(angle * rv / np.linalg.norm(rv)).as_matrix(), rng.uniform(-shift, shift, 3)


@pytest.fixture(scope="module")
def data():
    """Source and target identities on the 5k grid: rigs S, T (20, V, 3) and held-out frames X (source)
    and Y (exact target answers), (5, V, 3), the first three combinations of rig shapes."""
    top = sf.topology.grid_for("5k")
    idents = jax.tree.map(lambda a, b: jnp.stack([a, b]), sf.sample_identity(jax.random.PRNGKey(1)),
                          sf.sample_identity(jax.random.PRNGKey(2)))
    bs = np.concatenate([np.eye(sf.N_EXPRESSIONS, dtype=np.float32)[:N_RIG],
                         np.stack([_combo(d) for d in IN_RIG + OUT_OF_RIG])])
    shapes = np.asarray(sf.faces_for(idents, top.uv, bs))
    w = np.asarray(sf.layout.stable_weights(top.uv, forehead=0.0, nose_bridge=0.0, cheekbones=0.0))
    return {"S": shapes[0, :N_RIG], "T": shapes[1, :N_RIG], "X": shapes[0, N_RIG:], "Y": shapes[1, N_RIG:],
            "faces": top.faces, "w": w}


@pytest.fixture(scope="module")
def dt(data):
    return rb.prepare_deformation_transfer(data["S"][0], data["T"][0], data["faces"])


def _mean_err(a, b):
    return np.linalg.norm(np.asarray(a, np.float64) - b, axis=-1).mean(-1)


# ------------------------------------------------------------------------------ deformation transfer

def _naive_dt(S0, T0, faces, X):
    """Sumner & Popović 2004 from the definition: per triangle, S_j = Ṽ V⁻¹ from the source and
    T_j = [x2-x1, x3-x1, x4-x1] (V^T)⁻¹ from the unknowns; minimise Σ_j |S_j - T_j|²_F over all target
    vertices but vertex 0 (held at T0[0]) and a free fourth vertex per triangle, with scipy."""
    def frame(v, f):
        e1, e2 = v[f[1]] - v[f[0]], v[f[2]] - v[f[0]]
        n = np.cross(e1, e2)
        return np.stack([e1, e2, n / np.sqrt(np.linalg.norm(n))], 1)

    grads = [frame(X, f) @ np.linalg.inv(frame(S0, f)) for f in faces]
    inv_t = [np.linalg.inv(frame(T0, f)) for f in faces]
    nv, nf = len(T0), len(faces)

    def residual(p):
        x = np.concatenate([T0[:1], p[:3 * (nv - 1)].reshape(-1, 3)])
        x4 = p[3 * (nv - 1):].reshape(nf, 3)
        out = []
        for j, f in enumerate(faces):
            D = np.stack([x[f[1]] - x[f[0]], x[f[2]] - x[f[0]], x4[j] - x[f[0]]], 1)
            out.append((grads[j] - D @ inv_t[j]).ravel())
        return np.concatenate(out)

    x4_0 = np.stack([T0[f[0]] + frame(T0, f)[:, 2] for f in faces])
    p0 = np.concatenate([T0[1:].ravel(), x4_0.ravel()])
    sol = least_squares(residual, p0, method="lm", xtol=1e-14, ftol=1e-14, gtol=1e-14)
    return np.concatenate([T0[:1], sol.x[:3 * (nv - 1)].reshape(-1, 3)])


def test_deformation_transfer_matches_naive_reference_on_a_small_mesh():
    top = sf.topology.grid(4, 3)
    rng = np.random.default_rng(0)
    S0 = np.concatenate([10.0 * top.uv, rng.normal(0, 1.0, (len(top.uv), 1))], 1)
    T0 = S0 * [1.3, 0.8, 1.1] + rng.normal(0, 0.5, S0.shape)           # another "identity"
    X = S0 + rng.normal(0, 0.8, S0.shape)                               # a deformed source frame
    got = rb.deformation_transfer(S0, T0, top.faces, X, rigid=False)
    ref = _naive_dt(S0, T0, top.faces, X)
    # float32 pipeline against a float64 reference, on coordinates of ~10
    np.testing.assert_allclose(np.asarray(got), ref, atol=2e-4)
    assert np.abs(ref - T0).max() > 0.5                                # the reference really deforms


def test_deformation_transfer_of_source_neutral_returns_target_neutral(data, dt):
    out = rb.apply_deformation_transfer(dt, data["S"][0])
    np.testing.assert_allclose(np.asarray(out), data["T"][0], atol=1e-4)
    # the same with the stable region softly anchored instead of one pinned vertex
    out = rb.deformation_transfer(data["S"][0], data["T"][0], data["faces"], data["S"][0],
                                  anchor_weights=data["w"], rigid_weights=data["w"])
    np.testing.assert_allclose(np.asarray(out), data["T"][0], atol=1e-4)


def test_deformation_transfer_onto_the_same_identity_is_exact(data):
    S0, X = data["S"][0], data["X"]
    same = rb.prepare_deformation_transfer(S0, S0, data["faces"])
    out = np.asarray(rb.apply_deformation_transfer(same, X, rigid=False))
    # exact up to the translation the method leaves free: vertex 0 is pinned to the neutral
    exact = X - X[:, :1] + S0[:1]
    assert np.abs(X - S0).max() > 10.0
    np.testing.assert_allclose(out, exact, atol=2e-4)


def test_deformation_transfer_survives_a_collapsed_frame_triangle(data, dt):
    X = data["X"][0].copy()
    f = data["faces"][100]
    X[f[1]] = X[f[2]] = X[f[0]]                                         # triangles around it collapse
    assert np.isfinite(np.asarray(rb.apply_deformation_transfer(dt, X, rigid=False))).all()


# ------------------------------------------------------------------------------ global blendshapes

def test_global_retarget_of_source_model_shapes_returns_target_shapes(data):
    S, T = data["S"], data["T"]
    out = rb.global_blendshape_retarget(S, T, S, lam_reg=0.0, rigid=False)   # every rig shape as a sequence
    np.testing.assert_allclose(np.asarray(out), T, atol=2e-3)               # float32, |T| ~ 150 mm
    # with the rigid alternation, from a moved frame: converges to the same exact answer
    R, t = _rigid(0)
    out = rb.global_blendshape_retarget(S, T, S[[2, 7, 17]] @ R.T + t, lam_reg=0.0, rigid_weights=data["w"],
                                        n_alt=200, tol=0.0)
    np.testing.assert_allclose(np.asarray(out), T[[2, 7, 17]], atol=5e-3)


def test_global_fit_matches_ridge_and_alternation_references(data):
    S, X = data["S"].astype(np.float64), data["X"][0].astype(np.float64)
    B = (S[1:] - S[0]).reshape(N_RIG - 1, -1).T
    lam = 35.0
    model = rb.build_global_blendshapes(data["S"], lam)
    # rigid=False: the ridge normal equations, solved in float64
    fit = rb.global_blendshape_fit(model, data["X"][0], rigid=False)
    ref = np.linalg.solve(B.T @ B + lam * np.eye(N_RIG - 1), B.T @ (X - S[0]).ravel())
    np.testing.assert_allclose(np.asarray(fit.alpha), ref, atol=2e-4)
    # rigid=True from a moved frame: the result must be a fixed point of both block steps
    Rm, tm = _rigid(1)
    Xm = X @ Rm.T + tm
    fit = rb.global_blendshape_fit(model, Xm.astype(np.float32), rigid_weights=data["w"], n_alt=200, tol=0.0)
    R, t = np.asarray(fit.R, np.float64), np.asarray(fit.t, np.float64)
    Y = (Xm - t) @ R
    ref = np.linalg.solve(B.T @ B + lam * np.eye(N_RIG - 1), B.T @ (Y - S[0]).ravel())
    np.testing.assert_allclose(np.asarray(fit.alpha), ref, atol=2e-4)
    M = S[0] + (B @ ref).reshape(-1, 3)
    rot, _ = Rotation.align_vectors(Xm - Xm.mean(0), M - M.mean(0))      # scipy Kabsch of the model shape
    assert np.degrees((rot.inv() * Rotation.from_matrix(R)).magnitude()) < 0.005
    # the solved motion undoes the applied one (the fit's own tilt is small on this frame)
    assert np.degrees(Rotation.from_matrix(R @ Rm.T).magnitude()) < 0.2
    energy = np.sum((M @ R.T + t - Xm) ** 2) + lam * ref @ ref
    np.testing.assert_allclose(float(fit.energy), energy, rtol=1e-3)


# ------------------------------------------------------------------------------ all three

def _all(data, dt, X, rigid=True):
    w = data["w"]
    return {"global": rb.global_blendshape_retarget(data["S"], data["T"], X, rigid=rigid, rigid_weights=w),
            "deformation": rb.apply_deformation_transfer(dt, X, rigid=rigid, rigid_weights=w),
            "delta": rb.delta_transfer(data["S"][0], data["T"][0], X, rigid=rigid, rigid_weights=w)}


def test_each_baseline_beats_the_target_neutral_on_held_out_combinations(data, dt):
    R, t = _rigid(2)
    X = data["X"] @ R.T + t                          # leftover head motion, as from a capture system
    errs = {k: _mean_err(v, data["Y"]) for k, v in _all(data, dt, X).items()}
    errs["target neutral"] = _mean_err(data["T"][0][None], data["Y"])
    print("\nmean per-vertex error (mm) against the exact retarget, 5k vertices:")
    print(f"{'method':16s}" + "".join(f"{'+'.join(d):>34s}" for d in IN_RIG + OUT_OF_RIG))
    for k, e in errs.items():
        print(f"{k:16s}" + "".join(f"{x:34.4f}" for x in e))
    n = len(IN_RIG)
    for k in ("global", "deformation", "delta"):
        assert np.all(errs[k][:n] < 0.7 * errs["target neutral"][:n]), k


U32 = np.finfo(np.float32).eps / 2       # float32 unit roundoff 2^-24 = 6.0e-8: one rounding's relative error


def _invariance_tolerances(data, X, Xm):
    """Error estimates (mm) for |retarget(Xm) - retarget(X)|, Xm a rigid motion of X, every method in
    float32; each of the two runs rounds on its own, hence the factors 2. u = 2^-24 (U32).

    Values are rounded at c = max |coordinate| (the moved frame: 192 mm). A sum of n float32 terms is
    off by about sqrt(n) u Σ|term|, in whatever order a processor adds them (the probabilistic rounding
    bound, Higham & Mary 2019; the worst case n u is far beyond what rounding does): the order is what
    differs between machines (vector widths, reduction order), so the estimates hold for any of them.

    delta, deformation: each output coordinate passes through ~6 roundings of values <= c (x - t, the
    3-term product with R, - S0, + T0); deformation transfer through ~6 more (d = x - S0, the edge
    differences, the product with V⁻¹, Aᵀc; its solve is float64 and returns a consistent displacement
    error unchanged). Both remove the motion with one Kabsch fit over the n_w = 720 vertices of
    rigid_weights: its weighted sums are off by sqrt(n_w) u c per point, which tilts the fit by that
    over r_min = 28 mm, the weighted vertices' spread about their long axis (the root of the two
    smaller covariance eigenvalues: the temples are two patches on one line across the head; this is
    the fit's condition), and moves a vertex L = 221 mm from their centroid by L / r_min times as much.
    Together 2 u c (6 [12] + sqrt(n_w) L / r_min): 5.0e-3 [5.2e-3] mm (measured: 1e-4).

    global: α (N-1) is a fixed point of the joint least squares in (α, rotation, translation), so its
    error is that of the linearised joint solve α = P y, P the α-rows of the ridge pseudo-inverse of
    [B, rotation fields of S0, translations] (its conditioning is in P). The fit forms it from sums over
    the V = 5,016 vertices of P_b,v · x_c,v (x_c: the centred frame), so |δα_b| <= 2 sqrt(V) u
    Σ_v |P_b,v| |x_c,v| (Cauchy-Schwarz per vertex: the same for any rotation of the frame), ~1.2e-3,
    plus 2 tol for the alternation's stopping rule (it stops once no coefficient moves by tol = 1e-5
    in a round; rounds contract by about half, 14 rounds from 0.3 to 1e-5, so it stops within ~tol of
    the fixed point). The output T0 + Σ_b α_b ΔT_b moves by δα_b |ΔT_b| summed in quadrature over b
    (independent sums), plus its own rounding 2 (2 + sqrt(N-1)) u c: 0.041 mm (measured: 3.2e-3 here
    and on the machine of the issue; at most 4.0e-3 over 30 random motions). It is the largest because
    the fit's moments hold whole coordinates (x_c ~ 100 mm) where α needs their small expression part.
    """
    c = max(np.abs(X).max(), np.abs(Xm).max())
    S, T = data["S"].astype(np.float64), data["T"].astype(np.float64)
    nb, V = S.shape[0] - 1, S.shape[1]
    # Kabsch geometry of the rigid weights on the source neutral
    w = data["w"].astype(np.float64)
    mu = w @ S[0] / w.sum()
    lam = np.linalg.eigvalsh(((S[0] - mu) * w[:, None]).T @ (S[0] - mu) / w.sum())     # ascending
    r_min, L = np.sqrt(lam[0] + lam[1]), np.linalg.norm(S[0] - mu, axis=1).max()
    rigid_fit = np.sqrt((w > 0).sum()) * L / r_min
    # the global fit's joint solve, linearised at the neutral
    S0c = S[0] - S[0].mean(0)
    A = np.concatenate([(S[1:] - S[0]).reshape(nb, -1).T,                            # expression basis
                        np.cross(np.eye(3)[:, None], S0c).reshape(3, -1).T,           # rotations
                        np.tile(np.eye(3), (V, 1))], 1)                               # translations
    P = np.linalg.solve(A.T @ A + np.diag([35.0] * nb + [0.0] * 6), A.T)[:nb]        # lam_reg = 35
    P_v = np.linalg.norm(P.reshape(nb, V, 3), axis=2)                                 # (N-1, V)
    x_c = np.linalg.norm(X - X.mean(-2, keepdims=True), axis=-1)                      # (frames, V)
    d_alpha = 2 * np.sqrt(V) * U32 * (x_c @ P_v.T) + 2 * 1e-5                         # (frames, N-1)
    dT = np.abs(T[1:] - T[0]).reshape(nb, -1)                                         # (N-1, 3V)
    glob = np.sqrt(d_alpha ** 2 @ dT ** 2).max() + 2 * (2 + np.sqrt(nb)) * U32 * c
    return {"delta": 2 * U32 * c * (6 + rigid_fit), "deformation": 2 * U32 * c * (12 + rigid_fit),
            "global": glob}


def test_rigid_invariance(data, dt):
    X = data["X"][:2]
    R, t = _rigid(3, angle=0.5, shift=50.0)
    Xm = X @ R.T + t
    a, b = _all(data, dt, X), _all(data, dt, Xm)
    tol = _invariance_tolerances(data, X, Xm)
    print("\nrigid invariance: max |moved - unmoved| (mm) against its float32 error estimate")
    for k in a:
        err = np.abs(np.asarray(b[k], np.float64) - np.asarray(a[k])).max()
        print(f"{k:12s} {err:.2e}  estimate {tol[k]:.2e}")
        # the estimate must stay well below a real invariance bug (0.1 mm, e.g. a leftover rotation)
        assert tol[k] < 0.1 / 2, (k, tol[k])
        np.testing.assert_allclose(np.asarray(b[k]), np.asarray(a[k]), rtol=0, atol=tol[k], err_msg=k)
    # without rigid removal the moved frame gives a different (wrong) answer
    moved = rb.delta_transfer(data["S"][0], data["T"][0], Xm, rigid=False)
    assert np.abs(np.asarray(moved) - np.asarray(a["delta"])).max() > 10.0


def test_delta_transfer_is_the_vertex_delta(data):
    X = data["X"][:2]
    out = rb.delta_transfer(data["S"][0], data["T"][0], X, rigid=False)
    np.testing.assert_allclose(np.asarray(out), data["T"][0] + (X - data["S"][0]), atol=1e-4)


# ------------------------------------------------------------------------------ validation

def test_bad_inputs_raise(data, dt):
    S, T, X, f, w = data["S"], data["T"], data["X"][0], data["faces"], data["w"]
    nan = X.copy()
    nan[7, 1] = np.nan
    seq = np.stack([X, nan])
    with pytest.raises(ValueError, match="same number of corresponding shapes"):
        rb.global_blendshape_retarget(S, T[:-1], X)
    with pytest.raises(ValueError, match="vertices"):
        rb.global_blendshape_retarget(S, T, X[:-1])
    with pytest.raises(ValueError, match="N >= 2"):
        rb.build_global_blendshapes(S[:1])
    with pytest.raises(ValueError, match="linearly dependent"):
        rb.build_global_blendshapes(np.concatenate([S, S[3:4]]), 0.0)
    with pytest.raises(ValueError, match="lam_reg"):
        rb.build_global_blendshapes(S, -1.0)
    with pytest.raises(ValueError, match="same vertex count"):
        rb.prepare_deformation_transfer(S[0], T[0][:-1], f[:10])
    with pytest.raises(ValueError, match="vertex correspondence"):
        rb.delta_transfer(S[0], T[0][:-1], X)
    with pytest.raises(ValueError, match="vertices"):
        rb.apply_deformation_transfer(dt, X[:-1])
    for call in (lambda x: rb.global_blendshape_retarget(S, T, x), lambda x: rb.apply_deformation_transfer(dt, x),
                 lambda x: rb.delta_transfer(S[0], T[0], x)):
        with pytest.raises(ValueError, match="finite"):
            call(nan)
        with pytest.raises(ValueError, match="NaN or inf in frame 1"):
            call(seq)
    bad = S[0].copy()
    bad[f[0, 2]] = bad[f[0, 0]]
    with pytest.raises(ValueError, match="source neutral S0: face .* zero area"):
        rb.prepare_deformation_transfer(bad, T[0], f)
    with pytest.raises(ValueError, match="target neutral T0: face .* zero area"):
        rb.prepare_deformation_transfer(S[0], bad, f)
    with pytest.raises(ValueError, match="outside the valid range"):
        rb.prepare_deformation_transfer(S[0], T[0], np.where(f == 5, len(S[0]), f))
    with pytest.raises(ValueError, match="weights"):
        rb.delta_transfer(S[0], T[0], X, rigid_weights=np.zeros_like(w))
    with pytest.raises(ValueError, match="weights"):
        rb.apply_deformation_transfer(dt, X, rigid_weights=w[:-1])
    with pytest.raises(ValueError, match="anchor_weights"):
        rb.prepare_deformation_transfer(S[0], T[0], f, anchor_weights=-w)
    with pytest.raises(ValueError, match="rigid must be a bool"):
        rb.delta_transfer(S[0], T[0], X, rigid=1)
    with pytest.raises(ValueError, match="n_alt"):
        rb.global_blendshape_fit(rb.build_global_blendshapes(S), X, n_alt=0)
