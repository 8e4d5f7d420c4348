"""Geometry fits as optimistix least-squares problems (facejax.geometry.problems).

For each problem: recovery of a planted solution, agreement with the package's fast path on the same
input (rigid.kabsch / umeyama, blendshapes.fit_to_landmarks, laplacian.deform, icp.nonrigid_step),
implicit gradients against central differences (and, where one exists, against the fast path's own
derivative), jit / vmap, and input validation.

Precision: the float64 tests run inside ``jax.enable_x64`` because they check agreement far below
float32's rounding (1e-7 relative): the solvers stop on steps of 1e-8 relative in float64, and a
finite-difference quotient needs the solution to many more digits than the step it divides by.
"""

import textwrap

import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx
import pytest
import scipy.sparse as sp
from hypothesis import given, settings, strategies as st
from scipy.spatial.transform import Rotation

from facejax.geometry import blendshapes as bs
from facejax.geometry import icp, problems as P, rigid
from facejax.geometry import laplacian as lp
from facejax.geometry.mesh import vertex_normals

SETTINGS = settings(max_examples=5, deadline=None)
EPS = np.finfo(np.float64).eps


def random_rotation(rng, max_angle):
    axis = rng.normal(size=3)
    return Rotation.from_rotvec(rng.uniform(0, max_angle) * axis / np.linalg.norm(axis)).as_matrix()


def directional_fd(f, x, d, h):
    """Central difference of scalar ``f`` at ``x`` along ``d`` with step ``h``."""
    return (float(f(x + h * d)) - float(f(x - h * d))) / (2 * h)


# ------------------------------------------------------------------------------- rigid / similarity

def correspondences(rng, n, noise=0.0):
    """Points ~40 mm spread about a centre up to 100 mm from the origin, a rotation up to 2.5 rad (the
    solver starts from the identity), |t| <= 50 mm and a scale in [0.6, 1.6]."""
    src = rng.normal(0, 40, (n, 3)) + rng.uniform(-100, 100, 3)
    R, t, s = random_rotation(rng, 2.5), rng.uniform(-50, 50, 3), float(np.exp(rng.uniform(-0.5, 0.5)))
    return src, R, t, s, noise * rng.normal(size=(n, 3))


@SETTINGS
@given(seed=st.integers(0, 2**31 - 1), with_scale=st.booleans(), weighted=st.booleans())
def test_rigid_and_similarity_recover_a_planted_transform(seed, with_scale, weighted):
    rng = np.random.default_rng(seed)
    src, R0, t0, s0, _ = correspondences(rng, int(rng.integers(4, 40)))
    s0 = s0 if with_scale else 1.0
    w = rng.uniform(0.1, 2.0, len(src)) if weighted else None
    with jax.enable_x64(True):
        fit = P.solve_rigid(src, s0 * src @ R0.T + t0, w, with_scale=with_scale)
    assert bool(fit.converged)
    # Zero residual: Gauss-Newton converges quadratically, so the returned point (its last step below
    # the 1e-8 tolerance) is off by ~(1e-8)^2 plus rounding, eps x |x| (100 mm) / spread (40 mm):
    # 1e-10 rad leaves a wide margin; t carries the rotation error times the centroid's lever arm (150 mm).
    np.testing.assert_allclose(fit.R, R0, atol=1e-10)
    np.testing.assert_allclose(fit.t, t0, atol=1e-10 * 150)
    np.testing.assert_allclose(fit.s, s0, rtol=1e-10)


@SETTINGS
@given(seed=st.integers(0, 2**31 - 1), with_scale=st.booleans())
def test_rigid_and_similarity_agree_with_kabsch_and_umeyama(seed, with_scale):
    rng = np.random.default_rng(seed)
    src, R0, t0, s0, noise = correspondences(rng, 30, noise=1.0)
    dst = s0 * src @ R0.T + t0 + noise
    w = rng.uniform(0.0, 2.0, len(src))
    with jax.enable_x64(True):
        fit = P.solve_rigid(src, dst, w, with_scale=with_scale)
        s, R, t = rigid.umeyama(src, dst, w) if with_scale else (1.0, *rigid.kabsch(src, dst, w))
    assert bool(fit.converged)
    # Both reach the same minimiser; LM stops once a step is below 1e-8 (rad, mm, log-scale) and with
    # 1 mm noise on a 40 mm spread it contracts the error ~40-fold per step near the optimum, so it is
    # within ~1e-9 of it; 1e-8 allows for the damping; t again gains the 150 mm lever arm.
    np.testing.assert_allclose(fit.R, R, atol=1e-8)
    np.testing.assert_allclose(fit.t, t, atol=1e-8 * 150)
    np.testing.assert_allclose(fit.s, s, rtol=1e-8)


def test_rigid_batch_under_jit_and_vmap_float32():
    rng = np.random.default_rng(3)
    cases = [correspondences(rng, 20, noise=0.5) for _ in range(4)]
    src = np.stack([c[0] for c in cases]).astype(np.float32)
    dst = np.stack([c[0] @ c[1].T + c[2] + c[4] for c in cases]).astype(np.float32)
    fit = jax.jit(jax.vmap(lambda a, b: P.solve_rigid(a, b)))(src, dst)
    R, t = jax.vmap(rigid.kabsch)(src, dst)
    assert fit.R.shape == (4, 3, 3) and fit.R.dtype == jnp.float32 and bool(jnp.all(fit.converged))
    # float32: residuals of ~150 mm points round at ~1e-5 mm, i.e. ~3e-7 rad on a 40 mm spread, in
    # both solvers; LM's float32 tolerance (1e-4 per step) is met with the error contracted ~80-fold
    # per step (0.5 mm noise), so the two agree to a few 1e-6 rad; 3e-5 allows a ten-fold margin.
    np.testing.assert_allclose(fit.R, R, atol=3e-5)
    np.testing.assert_allclose(fit.t, t, atol=3e-5 * 150)


@pytest.mark.parametrize("with_scale", [False, True])
def test_rigid_implicit_gradient_matches_differences_and_the_closed_form(with_scale):
    rng = np.random.default_rng(11)
    src, R0, t0, s0, noise = correspondences(rng, 25, noise=1.0)
    dst = (s0 if with_scale else 1.0) * src @ R0.T + t0 + noise
    M, b = rng.normal(size=(3, 3)), rng.normal(size=3)

    def f(d, solve):
        s, R, t = solve(d)
        return jnp.sum(R * M) + t @ b / 100 + s

    def iterative(d):
        fit = P.solve_rigid(src, d, with_scale=with_scale, rtol=1e-13, atol=1e-13)
        return fit.s, fit.R, fit.t

    def closed(d):
        return rigid.umeyama(src, d) if with_scale else (1.0, *rigid.kabsch(src, d))

    with jax.enable_x64(True):
        d0 = jnp.asarray(dst)
        g = jax.grad(lambda d: f(d, iterative))(d0)
        # The closed form differentiated through its SVD: an independent derivative of the same argmin.
        np.testing.assert_allclose(g, jax.grad(lambda d: f(d, closed))(d0), rtol=1e-7, atol=1e-9)
        for _ in range(2):
            v = jnp.asarray(rng.normal(size=dst.shape))
            # h = 1e-3 mm: truncation ~h^2 |f'''| / 6 with f''' ~ 1/spread^2 per mm^2 is ~1e-10; the solution is
            # reproducible to ~1e-13, i.e. ~1e-10 in the quotient: rtol 1e-6 is well clear of both.
            fd = directional_fd(lambda d: f(d, iterative), d0, v, 1e-3)
            np.testing.assert_allclose(float(jnp.sum(g * v)), fd, rtol=1e-6, atol=1e-8)


# ------------------------------------------------------------------------------ blendshapes (Eq. 2.1)

def synth_model(seed=0, n_verts=80, n_landmarks=30, n_shapes=8):
    """A small face-like blendshape model (mm): a curved cap of vertices, smooth localised deltas (~8 mm)
    and a 'jaw' delta that turns the lower half about a horizontal axis (coupled with the rigid pose,
    as a real jaw is), seen through ``n_landmarks`` vertices."""
    rng = np.random.default_rng(seed)
    xy = rng.uniform(-60, 60, (n_verts, 2))
    neutral = np.concatenate([xy, 40.0 * (1.0 - (xy ** 2).sum(1, keepdims=True) / 9000.0)], 1)
    deltas = []
    for _ in range(n_shapes - 1):
        fall = np.exp(-((neutral - neutral[rng.integers(n_verts)]) ** 2).sum(1) / (2 * 30.0 ** 2))
        deltas.append(8.0 * fall[:, None] * rng.normal(size=3) / np.sqrt(3))
    jaw = Rotation.from_rotvec([0.2, 0, 0]).as_matrix()
    pivot = np.array([0.0, 0.0, -20.0])
    deltas.append(np.where(neutral[:, 1:2] < 0, (neutral - pivot) @ jaw.T + pivot - neutral, 0.0))
    idx = rng.choice(n_verts, n_landmarks, replace=False).astype(np.int32)
    return neutral, np.stack(deltas), idx


@pytest.fixture(scope="module")
def model():
    neutral, deltas, idx = synth_model()
    for a in (neutral, deltas, idx):
        a.flags.writeable = False
    return neutral, deltas, idx


def plant(model, rng, w, noise=0.0, max_angle=0.8):
    neutral, deltas, idx = model
    R, t = random_rotation(rng, max_angle), rng.uniform(-30, 30, 3)
    X = neutral + np.einsum("b,bvc->vc", w, deltas)
    return X[idx] @ R.T + t + noise * rng.normal(size=(len(idx), 3)), R, t, X @ R.T + t


def landmark_condition(model, c):
    """Condition number of Eq. 2.1's Jacobian at the neutral pose: columns d r / d w_j (the deltas at the
    landmarks), small rotations and translations, rows scaled by sqrt(c)."""
    neutral, deltas, idx = model
    centred = neutral[idx] - neutral[idx].mean(0)
    J = np.concatenate([deltas[:, idx].reshape(len(deltas), -1).T,
                        np.stack([np.cross(e, centred).ravel() for e in np.eye(3)], 1),
                        np.tile(np.eye(3), (len(idx), 1))], 1) * np.repeat(np.sqrt(c), 3)[:, None]
    s = np.linalg.svd(J, compute_uv=False)
    return s[0] / s[-1]


def energy(model, target, w, R, t, reg, c):
    """Eq. 2.1 written out: sum_i c_i |target_i - (R X(w)_l(i) + t)|^2 + reg |w|^2."""
    neutral, deltas, idx = model
    X = neutral[idx] + np.einsum("b,blc->lc", np.asarray(w), deltas[:, idx])
    r = X @ np.asarray(R).T + np.asarray(t) - target
    return float(np.sum(c * np.sum(r * r, 1)) + reg * np.sum(np.asarray(w) ** 2))


@SETTINGS
@given(seed=st.integers(0, 2**31 - 1), at_bounds=st.booleans())
def test_blendshapes_recover_planted_weights_and_pose(model, seed, at_bounds):
    rng = np.random.default_rng(seed)
    B = model[1].shape[0]
    w_true = rng.uniform(0.05, 0.95, B)
    if at_bounds:                                   # weights exactly on the box: an active set to find
        w_true[rng.permutation(B)[:3]] = rng.integers(0, 2, 3)
    target, R0, t0, mesh = plant(model, rng, w_true)
    with jax.enable_x64(True):
        fit = P.solve_blendshapes(target, *model)
    assert bool(fit.converged)
    # Zero residual, quadratic convergence below the 1e-8 step tolerance: what remains is rounding,
    # eps x |points| (100 mm) x the Jacobian's condition (~200 for this model), ~5e-12 in the weights
    # and rad (t: x 60 mm lever arm); 100x that is the tolerance. (A planted weight on a bound is a
    # degenerate optimum, zero gradient there, so it may end fixed on the bound or free next to it.)
    tol = 100 * EPS * 100 * landmark_condition(model, np.ones(len(model[2])))
    np.testing.assert_allclose(fit.w, w_true, atol=tol)
    np.testing.assert_allclose(fit.R, R0, atol=tol)
    np.testing.assert_allclose(fit.t, t0, atol=60 * tol)
    np.testing.assert_allclose(fit.mesh, mesh, atol=100 * tol)
    assert np.all((np.asarray(fit.w) >= 0) & (np.asarray(fit.w) <= 1))


@SETTINGS
@given(seed=st.integers(0, 2**31 - 1), reg=st.sampled_from([0.0, 0.5]), weighted=st.booleans())
def test_blendshapes_agree_with_fit_to_landmarks(model, seed, reg, weighted):
    rng = np.random.default_rng(seed)
    B, L = model[1].shape[0], len(model[2])
    w_plant = rng.uniform(-0.3, 1.3, B)              # some outside the box: the optimum has active bounds
    target, *_ = plant(model, rng, w_plant, noise=0.5)
    c = rng.uniform(0.2, 1.5, L) if weighted else np.ones(L)
    kw = dict(weights=c if weighted else None, reg=reg)
    with jax.enable_x64(True):
        fit = P.solve_blendshapes(target, *model, **kw)
        ref = bs.fit_to_landmarks(target, *model, tol=1e-12, **kw)
    assert bool(fit.converged)
    e_fit = energy(model, target, fit.w, fit.R, fit.t, reg, c)
    e_ref = energy(model, target, ref.w, ref.R, ref.t, reg, c)
    # Same minimiser of the same energy. LM stops once its steps are below 1e-8 (weights, rad, mm), the
    # fast path once the RMS changes by less than 1e-12 mm; a stopping point's distance to the optimum is
    # at most that step tolerance times the Jacobian's condition (scaled by sqrt(c)), in the weights
    # and in rad; t adds the 60 mm lever arm of the landmarks. At the optimum the energy is flat to
    # second order, so it agrees far more closely: 1e-8 relative.
    tol = 1e-8 * landmark_condition(model, c)
    assert e_fit <= e_ref * (1 + 1e-8)
    np.testing.assert_allclose(fit.w, ref.w, atol=tol)
    np.testing.assert_allclose(fit.R, ref.R, atol=tol)
    np.testing.assert_allclose(fit.t, ref.t, atol=60 * tol)
    np.testing.assert_allclose(fit.residual_mm, ref.residual_mm, rtol=1e-8)
    # the active set: exactly the fast path's weights on a bound
    on_bound = lambda w: (np.asarray(w) == 0) | (np.asarray(w) == 1)
    np.testing.assert_array_equal(on_bound(fit.w), on_bound(ref.w))


@pytest.mark.slow          # 10-30 s of compilation on 2 cores: `make test-slow`
def test_blendshapes_batch_under_jit_and_vmap_float32(model):
    rng = np.random.default_rng(2)
    B = model[1].shape[0]
    w_true = rng.uniform(0.1, 0.9, (3, B))
    w_true[1, :2] = [0.0, 1.0]
    planted = [plant(model, rng, w, max_angle=0.5) for w in w_true]
    targets = np.stack([p[0] for p in planted]).astype(np.float32)
    neutral, deltas, idx = model
    n32, d32 = neutral.astype(np.float32), deltas.astype(np.float32)
    fit = jax.jit(jax.vmap(lambda p: P.solve_blendshapes(p, n32, d32, idx)))(targets)
    assert fit.w.shape == (3, B) and fit.mesh.shape == (3,) + neutral.shape and fit.w.dtype == jnp.float32
    assert bool(jnp.all(fit.converged))
    # float32 targets carry ~1e-5 mm rounding, which this model's condition (~10 per mm of landmark
    # motion per unit weight, 8 mm deltas) turns into ~1e-5 in the weights; 1e-4 is a ten-fold margin.
    np.testing.assert_allclose(fit.w, w_true, atol=1e-4)
    for k, (_, R, t, _) in enumerate(planted):
        np.testing.assert_allclose(fit.R[k], R, atol=1e-5)
        np.testing.assert_allclose(fit.t[k], t, atol=1e-3)


@pytest.mark.slow          # 10-30 s of compilation on 2 cores: `make test-slow`
def test_blendshapes_implicit_gradient_matches_central_differences(model):
    rng = np.random.default_rng(4)
    B = model[1].shape[0]
    w_plant = rng.uniform(0.1, 0.9, B)
    w_plant[2] = -0.4                               # its optimum is on the bound: derivative 0
    target, *_ = plant(model, rng, w_plant, noise=0.5)
    a, b = rng.normal(size=B), rng.normal(size=3)

    def solve(tg):
        fit = P.solve_blendshapes(tg, *model, reg=0.1, rtol=1e-13, atol=1e-13)
        return fit.w, fit.R, fit.t

    def f(tg):
        w, R, t = solve(tg)
        return w @ a + jnp.sum(R[0]) + t @ b / 10

    with jax.enable_x64(True):
        tg = jnp.asarray(target)
        (w, R, t), pullback = jax.vjp(solve, tg)          # one linearisation, two cotangents
        assert float(w[2]) == 0.0
        g, = pullback((jnp.asarray(a), jnp.zeros((3, 3)).at[0].set(1.0), jnp.asarray(b) / 10))
        np.testing.assert_array_equal(pullback((jnp.zeros(B).at[2].set(1.0), jnp.zeros((3, 3)), jnp.zeros(3)))[0], 0.0)
        for _ in range(2):
            v = jnp.asarray(rng.normal(size=target.shape))
            # h = 0.03 mm keeps the active set; truncation, h^2 |f'''| / 6, is ~1e-9 of |g| |v| here (1.5e-8
            # measured at h = 0.1), and f is reproducible to ~1e-9 (LM's last steps), ~3e-8 in the quotient:
            # 1e-6 of the scale |g| |v| is clear of both (g . v itself may nearly cancel).
            scale = float(jnp.linalg.norm(g) * jnp.linalg.norm(v))
            np.testing.assert_allclose(float(jnp.sum(g * v)), directional_fd(f, tg, v, 3e-2), rtol=1e-6,
                                       atol=1e-6 * scale)


def test_blendshape_residuals_are_the_eq_2_1_energy(model):
    """The residual route (optimistix called directly): the squared residuals equal the energy
    written out, and bounded_weights maps onto the box."""
    rng = np.random.default_rng(5)
    target, *_ = plant(model, rng, rng.uniform(0, 1, model[1].shape[0]), noise=1.0)
    c = rng.uniform(0.5, 2.0, len(target))
    with jax.enable_x64(True):
        args = P.landmarks(target, *model, weights=c, reg=0.3)
        y = P.blendshape_init(args)._replace(z=jnp.asarray(rng.normal(0, 3, model[1].shape[0])),
                                             rotvec=jnp.asarray(rng.normal(0, 0.1, 3)))
        w, R, t = P.blendshape_fit(y, args)
        r = P.blendshape_residuals(y, args)
        np.testing.assert_allclose(sum(float(jnp.sum(x * x)) for x in r), energy(model, target, w, R, t, 0.3, c),
                                   rtol=1e-12)
        z = jnp.linspace(-40, 40, 9)
        lo, hi = jnp.array([0.0, -1, -jnp.inf, -jnp.inf] * 2 + [0.0]), jnp.array([1.0, jnp.inf, 2, jnp.inf] * 2 + [1.0])
        wb = P.bounded_weights(z, lo, hi)
        assert bool(jnp.all((wb >= lo) & (wb <= hi)))
        np.testing.assert_allclose(wb[3], z[3])                                   # unbounded: identity
        sol = optx.least_squares(P.blendshape_residuals, optx.LevenbergMarquardt(1e-8, 1e-8), P.blendshape_init(args),
                                 args=args, throw=False)
        assert np.all(np.isfinite(np.asarray(P.blendshape_fit(sol.value, args)[0])))


# ------------------------------------------------------------------------------ sparse linear problems

def grid_mesh(n=14, size=100.0):
    """A curved n x n vertex sheet (mm): a 15 mm bump on a saddle, two triangles per quad."""
    u, v = np.meshgrid(np.linspace(-0.5, 0.5, n), np.linspace(-0.5, 0.5, n), indexing="ij")
    x, y = size * u, size * v
    z = 15.0 * np.exp(-(x ** 2 + y ** 2) / 900.0) + 0.005 * x * y
    verts = np.stack([x, y, z], -1).reshape(-1, 3)
    k = np.arange(n * n).reshape(n, n)
    a, b, c, d = k[:-1, :-1].ravel(), k[1:, :-1].ravel(), k[1:, 1:].ravel(), k[:-1, 1:].ravel()
    return verts, np.concatenate([np.stack([a, b, c], 1), np.stack([a, c, d], 1)]).astype(np.int32)


@pytest.fixture(scope="module")
def grid():
    verts, faces = grid_mesh()
    verts.flags.writeable = False
    return verts, faces


def smooth_field(rng, verts, amplitude=5.0):
    """A smooth displacement (V, 3): a few random low-frequency sinusoids, ~``amplitude`` mm."""
    out = np.zeros_like(verts)
    for _ in range(3):
        k = rng.normal(0, 1 / 40.0, 3)
        out += amplitude / 3 * np.sin(verts @ k + rng.uniform(0, 2 * np.pi))[:, None] * rng.normal(size=3)
    return out


def cond_tolerance(A, scale):
    """Error bound of a direct SPD solve in float64: 100 eps x cond(A) x |solution| (dense eigenvalues:
    the test systems are small)."""
    ev = np.linalg.eigvalsh(A.toarray())
    return 100 * EPS * ev[-1] / ev[0] * scale


def laplacian_case(grid, kind):
    verts, faces = grid
    n = len(verts)
    rng = np.random.default_rng({"soft": 0, "hard": 1, "full": 2}[kind])
    kw = dict(handles=rng.choice(n, 12, replace=False), handle_weight=10.0)
    if kind in ("hard", "full"):
        kw["hard_handles"] = rng.choice(np.setdiff1d(np.arange(n), kw["handles"]), 4, replace=False)
    if kind == "full":
        bary = rng.dirichlet(np.ones(3), 6)
        kw.update(contours=lp.selection_matrix(faces, rng.choice(len(faces), 6, replace=False), bary, n),
                  contour_weight=5.0, shape_weights=rng.uniform(0, 0.05, n), laplacian_weight=2.0)
    return kw


def consistent_targets(kw, X):
    """Targets of the constraints in ``kw`` that positions X (V, 3) satisfy exactly."""
    t = dict(handle_targets=X[kw["handles"]])
    if "hard_handles" in kw:
        t["hard_targets"] = X[kw["hard_handles"]]
    if "contours" in kw:
        t["contour_targets"] = kw["contours"] @ X
    return t


@pytest.fixture(scope="module")
def full_system(grid):
    kw = laplacian_case(grid, "full")
    with jax.enable_x64(True):
        return kw, P.laplacian_system(*grid, dtype=jnp.float64, **kw)


def normal_matrix(system):
    """The factorised normal matrix of a Laplacian system (over its free vertices)."""
    return system.deformer.factor.matrix


@SETTINGS
@given(seed=st.integers(0, 2**31 - 1))
def test_laplacian_recovers_a_planted_surface(grid, full_system, seed):
    kw, system = full_system
    rng = np.random.default_rng(seed)
    verts = grid[0]
    X = verts + smooth_field(rng, verts)
    # The row-normalised L annihilates translations, so a shifted reference has the same differential
    # coordinates: X is then the zero-residual minimiser while the solve starts from the reference.
    reference = X + rng.uniform(-20, 20, 3)
    with jax.enable_x64(True):
        fit = P.solve_laplacian(system, reference, shape_targets=X, **consistent_targets(kw, X))
    assert bool(fit.converged)
    np.testing.assert_allclose(fit.verts, X, atol=cond_tolerance(normal_matrix(system), 150.0))
    np.testing.assert_array_equal(fit.verts[kw["hard_handles"]], X[kw["hard_handles"]])   # eliminated: exact


@pytest.mark.parametrize("kind", ["soft", "hard", "full"])
def test_laplacian_agrees_with_deform(grid, kind):
    verts, faces = grid
    kw = laplacian_case(grid, kind)
    rng = np.random.default_rng(7)
    targets = consistent_targets(kw, verts + rng.normal(0, 3.0, verts.shape))   # conflicting targets
    with jax.enable_x64(True):
        system = P.laplacian_system(verts, faces, dtype=jnp.float64, **kw)
        fit = P.solve_laplacian(system, verts, **targets)
        ref = lp.deform(verts, faces, reference=jnp.asarray(verts), **kw, **targets)
    assert bool(fit.converged)
    # Both solve the same SPD system with direct factorisations; they differ by rounding of the
    # right-hand sides: eps x cond x |X|.
    np.testing.assert_allclose(fit.verts, ref, atol=cond_tolerance(normal_matrix(system), 150.0))


def test_laplacian_one_gauss_newton_step_is_exact(grid, full_system):
    """Through the residual route: the first Gauss-Newton step (one solve with the factor) already lands
    on the fast path's solution; the solver then needs two more steps to certify it."""
    kw, system = full_system
    rng = np.random.default_rng(8)
    verts = grid[0]
    targets = consistent_targets(kw, verts + rng.normal(0, 3.0, verts.shape))
    with jax.enable_x64(True):
        tg = P.laplacian_targets(system, verts, **targets)
        args = (system.operators, tg)
        y0 = jnp.asarray(verts)[system.operators.free]
        one = optx.least_squares(P.laplacian_residuals, P.laplacian_solver(system), y0, args=args, max_steps=2,
                                 throw=False)       # step 1 evaluates y0, step 2 evaluates y0 + the GN step
        ref = lp.apply(system.deformer, jnp.asarray(verts), **{k: jnp.asarray(v) for k, v in targets.items()})
        full = P.solve_laplacian(system, verts, **targets)
    tol = cond_tolerance(normal_matrix(system), 150.0)
    np.testing.assert_allclose(P.laplacian_positions(one.value, args), ref, atol=tol)
    assert int(full.steps) <= 3


def test_laplacian_implicit_gradient_matches_differences_and_the_fast_path(grid, full_system):
    kw, system = full_system
    rng = np.random.default_rng(9)
    verts = grid[0]
    moved = verts + rng.normal(0, 3.0, verts.shape)
    targets = {k: jnp.asarray(v) for k, v in consistent_targets(kw, moved).items()}
    M = jnp.asarray(rng.normal(size=verts.shape))

    def f(handle, hard, reference, solve):
        return jnp.sum(solve(handle, hard, reference) * M)

    def iterative(handle, hard, reference):
        t = dict(targets, handle_targets=handle, hard_targets=hard)
        return P.solve_laplacian(system, reference, **t).verts

    def fast(handle, hard, reference):       # laplacian.apply: the factor's own custom_vjp
        t = dict(targets, handle_targets=handle, hard_targets=hard)
        return lp.apply(system.deformer, reference, **t)

    with jax.enable_x64(True):
        x = (targets["handle_targets"], targets["hard_targets"], jnp.asarray(verts))
        g = jax.grad(f, argnums=(0, 1, 2))(*x, iterative)
        g_fast = jax.grad(f, argnums=(0, 1, 2))(*x, fast)
        for a, b in zip(g, g_fast):
            np.testing.assert_allclose(a, b, rtol=1e-9, atol=1e-9 * float(jnp.abs(b).max()))
        # f is linear in the targets: a central difference is exact but for rounding, eps |f| / h ~ 1e-11
        # with h = 1 mm, while the solves themselves carry eps x cond ~ 1e-10 relative.
        for k in range(3):
            v = jnp.asarray(rng.normal(size=x[k].shape))
            fk = lambda z: f(*(z if i == k else x[i] for i in range(3)), iterative)
            np.testing.assert_allclose(float(jnp.sum(g[k] * v)), directional_fd(fk, x[k], v, 1.0), rtol=1e-7)


def test_cholmod_solver_acts_on_the_columns_of_an_n_by_k_unknown():
    """The lineax solver of the Laplacian problems: a V x V factor applied to (V, 3) unknowns is
    A (x) I_3 (one 3-column solve), through lineax.Normal as Gauss-Newton uses it; a size that is
    neither n nor (n, k) is refused."""
    import lineax as lx
    from facejax.geometry import sparse
    rng = np.random.default_rng(14)
    J = sp.random(40, 12, density=0.4, random_state=1) + sp.eye(40, 12)
    factor = sparse.factorize((J.T @ J).tocsr())
    b = rng.normal(size=(40, 3))
    with jax.enable_x64(True):
        Jj = jnp.asarray(J.toarray())
        op = lx.FunctionLinearOperator(lambda x: Jj @ x, jax.ShapeDtypeStruct((12, 3), jnp.float64))
        x = lx.linear_solve(op, jnp.asarray(b), lx.Normal(sparse.CholmodSolver(factor))).value
        np.testing.assert_allclose(x, np.linalg.lstsq(J.toarray(), b, rcond=None)[0], rtol=1e-9, atol=1e-12)
        bad = lx.FunctionLinearOperator(lambda x: x, jax.ShapeDtypeStruct((3, 12), jnp.float64))
        with pytest.raises(ValueError, match="CholmodSolver factor is 12x12"):
            lx.linear_solve(bad, jnp.zeros((3, 12)), sparse.CholmodSolver(factor))


# --------------------------------------------------------------------------------------- ICP step

@pytest.fixture(scope="module")
def icp_data(grid):
    """Matches on a displaced, noisy copy of the sheet (weights in [0, 1], a fifth rejected), a
    row-normalised Laplacian, six landmarks and a shape mask on a third of the vertices."""
    verts, faces = grid
    rng = np.random.default_rng(10)
    n = len(verts)
    scan = verts + np.array([0.0, 0.0, 3.0]) + smooth_field(rng, verts, 2.0)
    normals = np.asarray(vertex_normals(scan, faces), np.float64)
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)      # unit in float64 (computed in float32)
    w = rng.uniform(0, 1, n) * (rng.random(n) > 0.2)
    matches = icp.Matches(scan + rng.normal(0, 0.3, scan.shape), normals, w, np.zeros(n))
    kw = dict(w_icp=2.0, w_laplacian=0.5, landmarks=rng.choice(n, 6, replace=False), w_landmarks=5.0,
              shape_mask=rng.random(n) < 0.3, w_shape=0.3)
    return matches, lp.row_normalized_laplacian(verts, faces), kw


@pytest.fixture(scope="module")
def icp_systems(icp_data):
    matches, L, kw = icp_data
    with jax.enable_x64(True):
        return {plane: P.icp_system(matches, L, point_to_plane=plane, dtype=jnp.float64, **kw)
                for plane in (False, True)}


def icp_normal_matrix(system):
    return system.factor.matrix


@SETTINGS
@given(seed=st.integers(0, 2**31 - 1), plane=st.booleans())
def test_icp_step_recovers_planted_positions(grid, icp_data, icp_systems, seed, plane):
    """Through the residual route, with the cached system: targets consistent with planted positions X
    (matches at X, for point-to-plane slid anywhere along the target's tangent planes)."""
    matches, L, kw = icp_data
    system = icp_systems[plane]
    rng = np.random.default_rng(seed)
    verts = grid[0]
    X = verts + smooth_field(rng, verts)
    points = X.copy()
    if plane:
        slide = rng.normal(0, 3.0, X.shape)
        n = matches.normals
        points += slide - n * np.sum(slide * n, 1, keepdims=True)
    with jax.enable_x64(True):
        tg = P.icp_targets(system, points, X + rng.uniform(-20, 20, 3), landmark_targets=X[kw["landmarks"]],
                           shape_targets=X)
        sol = optx.least_squares(P.icp_residuals, P.icp_solver(system), jnp.asarray(verts),
                                 args=(system.operators, tg), adjoint=P.icp_adjoint(system))
    np.testing.assert_allclose(sol.value, X, atol=cond_tolerance(icp_normal_matrix(system), 150.0))


@pytest.mark.parametrize("plane", [False, True])
def test_icp_step_agrees_with_nonrigid_step(grid, icp_data, plane):
    matches, L, kw = icp_data
    verts = grid[0]
    rng = np.random.default_rng(12)
    kw = dict(kw, landmark_targets=verts[kw["landmarks"]] + 1.0, shape_targets=verts - 0.5)
    reference = verts + rng.normal(0, 0.5, verts.shape)
    with jax.enable_x64(True):
        fit = P.solve_icp_step(verts, matches, L, reference, point_to_plane=plane, dtype=jnp.float64, **kw)
    ref = icp.nonrigid_step(verts, matches, L, reference, point_to_plane=plane, **kw)
    assert bool(fit.converged)
    sysm = P.icp_system(matches, L, point_to_plane=plane, **{k: kw[k] for k in
                        ("w_icp", "w_laplacian", "landmarks", "w_landmarks", "shape_mask", "w_shape")})
    np.testing.assert_allclose(fit.verts, ref, atol=cond_tolerance(icp_normal_matrix(sysm), 150.0))


@pytest.mark.parametrize("plane", [False, True])
def test_icp_implicit_gradient_matches_central_differences(grid, icp_data, icp_systems, plane):
    matches, L, kw = icp_data
    system = icp_systems[plane]
    verts = grid[0]
    rng = np.random.default_rng(13)
    M = jnp.asarray(rng.normal(size=verts.shape))
    with jax.enable_x64(True):
        def f(points, reference):
            tg = P.icp_targets(system, points, reference, landmark_targets=verts[kw["landmarks"]],
                               shape_targets=verts)
            sol = optx.least_squares(P.icp_residuals, P.icp_solver(system), reference,
                                     args=(system.operators, tg), adjoint=P.icp_adjoint(system))
            return jnp.sum(sol.value * M)

        x = (jnp.asarray(matches.points), jnp.asarray(verts))
        g = jax.grad(f, argnums=(0, 1))(*x)
        # zero weight: a rejected match has no influence
        rejected = np.asarray(matches.weights) == 0
        np.testing.assert_array_equal(np.asarray(g[0])[rejected], 0.0)
        for k in range(2):
            v = jnp.asarray(rng.normal(size=verts.shape))
            fk = lambda z: f(*(z if i == k else x[i] for i in range(2)))
            # linear in the data: the central difference is exact but for rounding (see the Laplacian test)
            np.testing.assert_allclose(float(jnp.sum(g[k] * v)), directional_fd(fk, x[k], v, 1.0), rtol=1e-7)


# ------------------------------------------------------------------------------------ bad inputs

@pytest.fixture(scope="module")
def bad(grid, model, icp_data):
    """Inputs for the bad-input cases: points, a blendshape model, a mesh, matches and a small system."""
    src = np.random.default_rng(0).normal(0, 40, (10, 3))
    nan = src.copy()
    nan[3, 1] = np.nan
    verts, faces = grid
    matches, L, _ = icp_data
    return dict(src=src, nan=nan, model=model, target=model[0][model[2]], verts=verts, faces=faces,
                matches=matches, L=L, n=len(verts), system=P.laplacian_system(verts, faces, handles=[0, 5]))


BAD = {
    "rigid: 2-D points": (lambda b: P.solve_rigid(b["src"][:, :2], b["src"]), r"\(n, 3\)"),
    "rigid: point counts": (lambda b: P.solve_rigid(b["src"], b["src"][:5]), "same number of points"),
    "rigid: NaN": (lambda b: P.solve_rigid(b["src"], b["nan"]), "finite"),
    "rigid: negative weights": (lambda b: P.solve_rigid(b["src"], b["src"], -np.ones(10)), "non-negative"),
    "rigid: collinear": (lambda b: P.solve_rigid(np.outer(np.arange(10.0), [1, 2, 3]), b["src"]), "collinear"),
    "rigid: rotation shape": (lambda b: P.correspondences(b["src"], b["src"], rotation=np.eye(2)),
                              r"\(3, 3\) rotation"),
    "rigid: not a rotation": (lambda b: P.correspondences(b["src"], b["src"], rotation=2 * np.eye(3)), "orthonormal"),
    "rigid: max_steps": (lambda b: P.solve_rigid(b["src"], b["src"], max_steps=0), "max_steps"),
    "rigid: with_scale": (lambda b: P.solve_rigid(b["src"], b["src"], with_scale=np.bool_(True)), "with_scale"),
    "blendshapes: deltas shape": (lambda b: P.solve_blendshapes(b["target"], b["model"][0], b["model"][1][:, :, :2],
                                                                b["model"][2]), r"\(B, V, 3\)"),
    "blendshapes: index range": (lambda b: P.solve_blendshapes(b["target"], *b["model"][:2], b["model"][2] + 1000),
                                 "landmark_index must lie"),
    "blendshapes: index count": (lambda b: P.solve_blendshapes(b["target"], *b["model"][:2], b["model"][2][:-1]),
                                 "landmark_index must be"),
    "blendshapes: bounds": (lambda b: P.solve_blendshapes(b["target"], *b["model"], bounds=(1.0, 0.0)), "lo <= hi"),
    "blendshapes: reg": (lambda b: P.solve_blendshapes(b["target"], *b["model"], reg=-1.0), "reg"),
    "blendshapes: init weights": (lambda b: P.solve_blendshapes(b["target"], *b["model"], init_weights=np.zeros(3)),
                                  "weights must have"),
    "blendshapes: max_rounds": (lambda b: P.solve_blendshapes(b["target"], *b["model"], max_rounds=-1), "max_rounds"),
    "laplacian: handle index": (lambda b: P.laplacian_system(b["verts"], b["faces"], handles=[b["n"]]),
                                "handle indices"),
    "laplacian: handle weight": (lambda b: P.laplacian_system(b["verts"], b["faces"], handles=[0], handle_weight=-1.0),
                                 "handle_weight"),
    "laplacian: missing targets": (lambda b: P.laplacian_targets(b["system"], b["verts"]),
                                   "handle_targets must be given"),
    "laplacian: reference shape": (lambda b: P.laplacian_targets(b["system"], b["verts"][:-1],
                                                                 handle_targets=b["verts"][:2]), "reference must be"),
    "laplacian: NaN target": (lambda b: P.laplacian_targets(b["system"], b["verts"], handle_targets=b["nan"][2:4]),
                              "handle_targets must be finite"),
    "icp: negative weights": (lambda b: P.icp_system(b["matches"]._replace(weights=-b["matches"].weights), b["L"]),
                              "weights"),
    "icp: landmark index": (lambda b: P.icp_system(b["matches"], b["L"], landmarks=[b["n"]]), "landmark indices"),
    "icp: projected": (lambda b: P.icp_system(b["matches"], b["L"], point_to_plane="projected"), "point_to_plane"),
    "icp: laplacian size": (lambda b: P.icp_system(b["matches"], b["L"][:10, :10]), "must agree"),
    "icp: singular": (lambda b: P.icp_system(b["matches"]._replace(weights=np.zeros(b["n"])), b["L"]),
                      "positive definite"),
    "icp: missing landmark targets": (lambda b: P.icp_targets(P.icp_system(b["matches"], b["L"], landmarks=[1, 2]),
                                                              b["matches"].points, b["verts"]),
                                      "landmark_targets must be given"),
}


@pytest.mark.parametrize("case", list(BAD))
def test_bad_inputs_raise_value_errors(bad, case):
    call, message = BAD[case]
    with pytest.raises(ValueError, match=message):
        call(bad)


def test_module_example_runs():
    doc = P.__doc__.split("Example (runnable)::", 1)[1]
    exec(compile(textwrap.dedent(doc.strip("\n")), "problems example", "exec"), {})
