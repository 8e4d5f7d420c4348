"""Linear blendshape model and the Eq. 2.1 rigid + blendweight landmark fit, on SynthFaceDB faces:
exact recovery (float64 and float32), bounds, a brute-force box least-squares reference, KKT optimality
against a naive energy, a nonlinear target, equivariance, jit/vmap and input validation."""

import itertools
import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings, strategies as st
from scipy.spatial.transform import Rotation

from facejax.data import synthfaces as sf
from facejax.data.synthfaces.landmarks import landmark_uv
from facejax.geometry import blendshapes as bs

# STRESS=200 pytest ... runs more hypothesis examples
SETTINGS = settings(max_examples=int(os.environ.get("STRESS", 8)), deadline=None)
B = 23


def make_face():
    """SynthFaceDB basis on the 5k grid: neutral (V, 3), deltas (23, V, 3), ibug68 vertex indices, and
    two truly nonlinear expression combinations (the generator composes operators non-additively)."""
    top = sf.topology.grid_for("5k")
    ident = sf.sample_identity(jax.random.PRNGKey(0))
    combos = np.zeros((2, 24), np.float32)
    combos[0, [sf.INDEX["jaw_open"], sf.INDEX["smile"], sf.INDEX["brows_up"]]] = [0.6, 0.8, 0.5]
    combos[1, [sf.INDEX["kiss"], sf.INDEX["smile"], sf.INDEX["eyes_closed_left"]]] = [0.7, 0.6, 1.0]
    faces = np.asarray(sf.faces_for(jax.tree.map(lambda x: x[None], ident), top.uv,
                                    jnp.concatenate([jnp.eye(24), jnp.asarray(combos)]))[0], np.float64)
    basis = faces[:24]
    uv = np.asarray(top.uv)
    idx = np.argmin(((uv[None] - landmark_uv("ibug68")[:, None]) ** 2).sum(-1), 1).astype(np.int32)
    return {"neutral": basis[0], "deltas": basis[1:] - basis[0], "idx": idx, "combos": faces[24:]}


@pytest.fixture(scope="module")
def face():
    return make_face()


def random_rigid(rng, max_angle=1.0, max_t=50.0):
    rv = rng.standard_normal(3)
    rv *= rng.uniform(0, max_angle) / np.linalg.norm(rv)
    return Rotation.from_rotvec(rv).as_matrix(), rng.uniform(-max_t, max_t, 3)


def naive_model(neutral, deltas, w):
    out = neutral.copy()
    for j in range(len(w)):
        out = out + w[j] * deltas[j]
    return out


def test_evaluate_matches_naive_sum(face):
    w = np.random.default_rng(0).uniform(-0.5, 1.5, B)
    got = bs.evaluate(face["neutral"].astype(np.float32), face["deltas"].astype(np.float32), w.astype(np.float32))
    assert got.shape == face["neutral"].shape and got.dtype == jnp.float32
    ref = naive_model(face["neutral"], face["deltas"], w)
    np.testing.assert_allclose(got, ref, atol=1e-5 * np.abs(ref).max())


@SETTINGS
@given(seed=st.integers(0, 2**31 - 1), at_bounds=st.booleans())
def test_fit_recovers_random_weights_and_rigid_float64(face, seed, at_bounds):
    rng = np.random.default_rng(seed)
    w_true = rng.uniform(0.0, 1.0, B)
    if at_bounds:                                   # some weights exactly on the box: active constraints
        w_true[rng.permutation(B)[:6]] = rng.integers(0, 2, 6)
    R0, t0 = random_rigid(rng)
    X = naive_model(face["neutral"], face["deltas"], w_true)
    target = X[face["idx"]] @ R0.T + t0
    with jax.enable_x64(True):
        # tol: stop on a 1e-10 mm RMS change, not the default 1e-6, to test convergence to the optimum
        r = bs.fit_to_landmarks(target, face["neutral"], face["deltas"], face["idx"], tol=1e-10)
    np.testing.assert_allclose(r.w, w_true, atol=1e-8)          # much tighter than 1e-3
    np.testing.assert_allclose(r.R, R0, atol=1e-10)
    np.testing.assert_allclose(r.t, t0, atol=1e-8)
    np.testing.assert_allclose(r.mesh, X @ R0.T + t0, atol=1e-7)
    assert float(r.residual_mm) < 1e-8 and int(r.steps) <= 50


@SETTINGS
@given(seed=st.integers(0, 2**31 - 1))
def test_fit_reproduces_random_vertex_landmarks_float64(face, seed):
    """Random vertices as landmarks: blendshapes that barely move them are not identifiable, so check
    what is: the rigid transform, a zero residual, and the model at the landmarks."""
    rng = np.random.default_rng(seed)
    idx = rng.choice(len(face["neutral"]), 68, replace=False).astype(np.int32)   # same jit cache entry
    w_true = rng.uniform(0.0, 1.0, B)
    R0, t0 = random_rigid(rng)
    X = naive_model(face["neutral"], face["deltas"], w_true)
    with jax.enable_x64(True):
        r = bs.fit_to_landmarks(X[idx] @ R0.T + t0, face["neutral"], face["deltas"], idx, tol=1e-10)
    np.testing.assert_allclose(r.R, R0, atol=1e-8)
    np.testing.assert_allclose(r.t, t0, atol=1e-6)
    np.testing.assert_allclose(r.mesh[idx], X[idx] @ R0.T + t0, atol=1e-7)
    assert float(r.residual_mm) < 1e-7
    assert np.all((np.asarray(r.w) >= 0) & (np.asarray(r.w) <= 1))


def test_fit_float32_under_jit_and_vmap(face):
    rng = np.random.default_rng(1)
    neutral, deltas = face["neutral"].astype(np.float32), face["deltas"].astype(np.float32)
    w_true = rng.uniform(0.05, 0.95, (2, B))
    rig = [random_rigid(rng) for _ in range(2)]
    targets = np.stack([naive_model(face["neutral"], face["deltas"], w)[face["idx"]] @ R.T + t
                        for w, (R, t) in zip(w_true, rig)]).astype(np.float32)
    fit = jax.jit(jax.vmap(lambda p: bs.fit_to_landmarks(p, neutral, deltas, face["idx"])))
    r = fit(targets)
    assert r.w.shape == (2, B) and r.mesh.shape == (2,) + neutral.shape and r.w.dtype == jnp.float32
    # float32 targets carry ~1e-5 mm rounding; the landmark design's condition number (~100, smallest
    # singular value ~1 mm per unit weight) turns that into ~1e-5..1e-4 in the weights.
    np.testing.assert_allclose(r.w, w_true, atol=2e-4)
    for k, (R, t) in enumerate(rig):
        np.testing.assert_allclose(r.R[k], R, atol=1e-5)
        np.testing.assert_allclose(r.t[k], t, atol=1e-3)              # |t| up to 50 mm, |points| ~100 mm
    assert np.all(np.asarray(r.residual_mm) < 1e-3)


def brute_force_box_lstsq(A, b, lo, hi):
    """Every assignment of each variable to lower bound, upper bound or free; keep the best feasible."""
    best, best_f = None, np.inf
    for pattern in itertools.product((0, 1, 2), repeat=A.shape[1]):
        pattern = np.array(pattern)
        x = np.where(pattern == 0, lo, hi).astype(float)
        free = pattern == 2
        if not np.all(np.isfinite(x[~free])):
            continue
        if free.any():
            x[free] = np.linalg.lstsq(A[:, free], b - A[:, ~free] @ x[~free], rcond=None)[0]
        if np.all(x >= lo - 1e-12) and np.all(x <= hi + 1e-12):
            f = np.sum((A @ x - b) ** 2)
            if f < best_f:
                best, best_f = x, f
    return best, best_f


@pytest.mark.parametrize("seed", range(8))
def test_box_lstsq_matches_brute_force(seed):
    """Badly scaled columns; over- and under-determined; rank deficient; consistent targets with the
    optimum on a bound (zero gradient there: the degenerate case); one-sided and infinite bounds."""
    rng = np.random.default_rng(seed)
    A = rng.standard_normal(([9, 4, 12][seed % 3], 5)) @ np.diag(10.0 ** rng.uniform(-3, 1, 5))
    if seed % 4 == 1:
        A[:, 4] = A[:, 3]
    lo, hi = np.full(5, -0.5), np.full(5, 0.5)
    if seed % 2:
        hi[0], lo[1] = np.inf, -np.inf
    x_true = np.clip(rng.uniform(-1, 1, 5), lo, hi)
    b = A @ x_true if seed % 4 == 0 else rng.standard_normal(len(A)) * 3
    with jax.enable_x64(True):
        x = bs._box_lstsq(jnp.asarray(A), jnp.asarray(b), jnp.asarray(lo), jnp.asarray(hi),
                          jnp.asarray(rng.uniform(-1, 1, 5)), 40)
    x = np.asarray(x)
    ref, f_ref = brute_force_box_lstsq(A, b, lo, hi)
    assert np.all(x >= lo) and np.all(x <= hi)
    # objective, not x: with rank deficiency the minimiser is not unique
    np.testing.assert_allclose(np.sum((A @ x - b) ** 2), f_ref, atol=1e-10 * (1 + f_ref), rtol=1e-9)
    if np.linalg.matrix_rank(A) == 5:
        np.testing.assert_allclose(x, ref, atol=1e-8)


def naive_energy(w, rotvec, t, R, target, neutral, deltas, idx, c, reg):
    """Eq. 2.1 plus the ridge, written directly. The rotation is perturbed as (I + [rotvec]x) R, which has
    the same first derivative at rotvec = 0 as exp([rotvec]x) R (gradients are only taken there)."""
    x, y, z = rotvec
    skew = jnp.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])
    Rp = (jnp.eye(3) + skew) @ R
    X = neutral[idx] + jnp.einsum("b,blc->lc", w, deltas[:, idx])
    r = target - (X @ Rp.T + t)
    return jnp.sum(c * jnp.sum(r * r, -1)) + reg * jnp.sum(w * w)


@pytest.mark.parametrize("combo, reg, weighted", [(0, 0.0, False), (0, 0.7, True), (1, 5.0, False)])
def test_fit_satisfies_kkt_of_eq_2_1_on_nonlinear_targets(face, combo, reg, weighted):
    """On a truly nonlinear SynthFaceDB expression: a small, nonzero residual; the energy gradient vanishes
    in the rigid directions and in free weights and points outwards at active bounds."""
    rng = np.random.default_rng(combo)
    R0, t0 = random_rigid(rng)
    target = face["combos"][combo][face["idx"]] @ R0.T + t0
    c = rng.uniform(0.5, 2.0, 68) if weighted else np.ones(68)
    with jax.enable_x64(True):
        r = bs.fit_to_landmarks(target, face["neutral"], face["deltas"], face["idx"], weights=c, reg=reg,
                                tol=1e-12, max_steps=200)
        args = (r.R, target, face["neutral"], face["deltas"], face["idx"], c, reg)
        gw, grot, gt = jax.grad(naive_energy, argnums=(0, 1, 2))(r.w, jnp.zeros(3), r.t, *args)
        rigid_only = bs.fit_to_landmarks(target, face["neutral"], face["deltas"], face["idx"], weights=c,
                                         bounds=(0.0, 0.0))
        scale = np.abs(np.asarray(jax.grad(naive_energy)(jnp.zeros(B), jnp.zeros(3), r.t, *args))).max()
    w, gw = np.asarray(r.w), np.asarray(gw)
    assert np.all((w >= 0) & (w <= 1))
    free = (w > 1e-9) & (w < 1 - 1e-9)
    np.testing.assert_allclose(gw[free], 0.0, atol=1e-7 * scale)
    assert np.all(gw[w <= 1e-9] >= -1e-7 * scale) and np.all(gw[w >= 1 - 1e-9] <= 1e-7 * scale)
    np.testing.assert_allclose(grot, 0.0, atol=1e-7 * scale)
    np.testing.assert_allclose(gt, 0.0, atol=1e-7 * scale)
    # nonlinear target: the linear model cannot match it exactly, but does far better than rigid alone
    assert 1e-3 < float(r.residual_mm) < 0.5 * float(rigid_only.residual_mm)
    assert float(r.residual_mm) < 2.0
    np.testing.assert_allclose(rigid_only.w, 0.0)


@SETTINGS
@given(seed=st.integers(0, 2**31 - 1), combo=st.sampled_from([0, 1]))
def test_fit_is_equivariant_to_rigid_motion_of_the_target(face, seed, combo):
    rng = np.random.default_rng(seed)
    target = face["combos"][combo][face["idx"]] + rng.standard_normal((68, 3)) * 0.2
    R1, t1 = random_rigid(rng, max_angle=np.pi, max_t=200.0)
    c = rng.uniform(0.5, 2.0, 68)
    with jax.enable_x64(True):
        a = bs.fit_to_landmarks(target, face["neutral"], face["deltas"], face["idx"], weights=c, reg=0.5)
        b = bs.fit_to_landmarks(target @ R1.T + t1, face["neutral"], face["deltas"], face["idx"], weights=c,
                                reg=0.5)
    np.testing.assert_allclose(b.w, a.w, atol=1e-6)
    np.testing.assert_allclose(b.R, R1 @ np.asarray(a.R), atol=1e-8)
    np.testing.assert_allclose(b.t, R1 @ np.asarray(a.t) + t1, atol=1e-6)
    np.testing.assert_allclose(b.mesh, np.asarray(a.mesh) @ R1.T + t1, atol=1e-5)
    np.testing.assert_allclose(b.residual_mm, a.residual_mm, rtol=1e-6)


def test_zero_weight_landmarks_and_unbounded_weights(face):
    rng = np.random.default_rng(3)
    w_true = rng.uniform(-0.5, 1.5, B)                # outside [0, 1]: needs bounds=None
    R0, t0 = random_rigid(rng)
    X = naive_model(face["neutral"], face["deltas"], w_true)
    target = X[face["idx"]] @ R0.T + t0
    c = np.ones(68)
    c[:10] = 0.0
    target[:10] += 500.0                               # garbage on the zero-weight landmarks
    with jax.enable_x64(True):
        free = bs.fit_to_landmarks(target, face["neutral"], face["deltas"], face["idx"], weights=c, bounds=None)
        boxed = bs.fit_to_landmarks(target, face["neutral"], face["deltas"], face["idx"], weights=c)
    np.testing.assert_allclose(free.w, w_true, atol=1e-8)
    np.testing.assert_allclose(free.R, R0, atol=1e-10)
    assert float(free.residual_mm) < 1e-8
    assert np.all((np.asarray(boxed.w) >= 0) & (np.asarray(boxed.w) <= 1)) and float(boxed.residual_mm) > 1e-3


def test_ridge_shrinks_weights(face):
    X = naive_model(face["neutral"], face["deltas"], np.full(B, 0.5))
    norms = []
    with jax.enable_x64(True):
        for reg in (0.0, 10.0, 1e3, 1e7):
            r = bs.fit_to_landmarks(X[face["idx"]], face["neutral"], face["deltas"], face["idx"], reg=reg)
            norms.append(float(jnp.linalg.norm(r.w)))
    np.testing.assert_allclose(norms[0], 0.5 * np.sqrt(B), rtol=1e-8)
    assert norms[0] > norms[1] > norms[2] > norms[3] and norms[3] < 1e-2


def test_invalid_inputs_raise(face):
    n, d, idx = face["neutral"], face["deltas"], face["idx"]
    p = n[idx]
    fit = bs.fit_to_landmarks
    cases = [
        (lambda: fit(np.where(np.arange(p.size).reshape(p.shape) == 7, np.nan, p), n, d, idx), "target must be finite"),
        (lambda: fit(p, n, d, np.where(np.arange(68) == 3, len(n), idx)), r"landmark_index must lie in \[0, 5016\)"),
        (lambda: fit(p, n, d, np.where(np.arange(68) == 3, -1, idx)), "must lie in"),
        (lambda: fit(p, n, d, idx.astype(np.float32)), "integer"),
        (lambda: fit(p, n, d, idx[:60]), r"\(68,\) integer"),
        (lambda: fit(p, n[:-1], d, idx), "vertices but neutral has"),
        (lambda: fit(p, n, d[:, :, :2], idx), r"\(B, V, 3\)"),
        (lambda: fit(p, n, d[:0], idx), "at least one blendshape"),
        (lambda: fit(p, n, np.where(np.arange(d.size).reshape(d.shape) == 11, np.inf, d), idx),
         "deltas must be finite"),
        (lambda: fit(p[:, :2], n, d, idx), r"\(L, 3\)"),
        (lambda: fit(p, n, d, idx, weights=np.zeros(68)), "positive weight"),
        (lambda: fit(p, n, d, idx, weights=np.zeros(0)), r"shape \(68,\)"),
        (lambda: fit(p, n, d, idx, weights=-np.ones(68)), "non-negative"),
        (lambda: fit(p[:2], n, d, idx[:2]), "at least 3"),
        (lambda: fit(p, n, d, idx, bounds=(1.0, 0.0)), "lo <= hi"),
        (lambda: fit(p, n, d, idx, bounds=(0.0,)), "pair"),
        (lambda: fit(p, n, d, idx, reg=-1.0), "reg"),
        (lambda: fit(p, n, d, idx, max_steps=0), "max_steps"),
        (lambda: fit(p, n, d, idx, init=(np.eye(3), np.zeros(2))), r"R \(3, 3\)"),
        (lambda: bs.evaluate(n, d, np.zeros(B + 1)), r"\(23,\)"),
    ]
    for call, match in cases:
        with pytest.raises(ValueError, match=match):
            call()
