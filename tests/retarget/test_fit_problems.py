"""The retargeting fits as optimistix least-squares problems (facejax.retarget.problems).

For each problem: it recovers a planted solution, agrees with the fast path (patch_fit.fit_frame,
alm.fit_alm) run in float64 on the same input (its squared residuals being the fast path's energy),
its implicit gradient matches central differences, it runs under jit and vmap in float32 (against the
fast path in float32), and bad input raises ValueError. In `make test-slow`: the two structured
lineax solvers against dense algebra.

Precision: as tests/geometry/test_problems.py, the float64 tests run inside ``jax.enable_x64``. The
models are float32 (they are built so); cast to float64 they define the float64 problems exactly.
"""

import jax
import jax.flatten_util
import jax.numpy as jnp
import lineax as lx
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from facejax.data import synthfaces as sf
from facejax.geometry import rigid
from facejax.retarget import alm as am
from facejax.retarget import patch_fit as pf
from facejax.retarget import patches as pt
from facejax.retarget import problems as RP
from facejax.synth.regions import skull_mesh

N_RIG = 16                                  # neutral + 15 expressions; shapes 16.. are held out
EPS = np.finfo(np.float64).eps


@pytest.fixture(scope="module")
def data():
    """One small character (1.5k vertices, 20 patches grown by 2 rings) with its patch model and ALM."""
    top = sf.topology.grid_for(1500)
    ids = sf.sample_identities(jax.random.PRNGKey(3), 1)
    ident = jax.tree.map(lambda a: a[0], ids)
    T = np.asarray(sf.faces_for(ids, top.uv, jnp.eye(24)), np.float64)[0]
    lay = pt.build_patch_layout(T[0], top.faces, 20, 2)
    model = pf.build_patch_blendshape_model(T[:N_RIG], lay)
    alm = am.build_alm(T[:N_RIG], lay, top.faces, skull_mesh(ident, top))
    T.flags.writeable = False
    return dict(T=T, lay=lay, model=model, alm=alm)


def as64(tree):
    return jax.tree.map(lambda a: a.astype(jnp.float64) if jnp.issubdtype(a.dtype, jnp.floating) else a, tree)


def rotation(rng, max_angle):
    axis = rng.normal(size=3)
    return Rotation.from_rotvec(rng.uniform(0, max_angle) * axis / np.linalg.norm(axis)).as_matrix()


def directional_fd(f, x, d, h):
    return (float(f(x + h * d)) - float(f(x - h * d))) / (2 * h)


def held_out_frame(data, rng, k=18):
    """A held-out expression (not in the rig) under a rigid motion: the fit has a real residual."""
    return data["T"][k] @ rotation(rng, 0.3).T + rng.uniform(-20, 20, 3)


# ------------------------------------------------------------------------------------------ patch fit

def planted_patch_frame(data, rng):
    """A frame the model reproduces exactly: the same coefficients a on every patch (so Eq. 4.9's term
    is 0), then a rigid motion. Built from the model's own float32 values (the neutral and the float32
    differences S_i - S_0, which is what build_patch_blendshape_model stores), so the residual is 0 up to
    float64 rounding."""
    S32 = np.asarray(data["T"][:N_RIG], np.float32)
    a = rng.uniform(-0.2, 0.8, N_RIG - 1)
    X = S32[0].astype(np.float64) + np.tensordot(a, (S32[1:] - S32[0]).astype(np.float64), 1)
    R, t = rotation(rng, 0.3), rng.uniform(-20, 20, 3)
    return X @ R.T + t, a, R, t


@pytest.fixture(scope="module")
def exact_system(data):
    with jax.enable_x64(True):
        return pf.prepare_fit(data["model"], lam_reg=0.0, dtype=jnp.float64)


def normal_condition(system):
    """Condition number of the factorised alpha-normal matrix A (dense eigenvalues: n = 300)."""
    ev = np.linalg.eigvalsh(system.factor.matrix.toarray())
    return ev[-1] / ev[0]


def test_patch_fit_recovers_a_planted_fit(data, exact_system):
    model = data["model"]
    rng = np.random.default_rng(1)
    X, a, R0, t0 = planted_patch_frame(data, rng)
    with jax.enable_x64(True):
        fit = RP.solve_patch_fit(model, exact_system, X)
    assert bool(fit.converged)
    # Zero residual: Gauss-Newton converges quadratically, so past its last step (< 1e-8) what remains is
    # rounding, eps x |X| (150 mm) x the Jacobian's condition (sqrt of A's; the rigid unknowns are
    # about as well determined as the coefficients); 100x that is the tolerance. t adds a 100 mm lever arm.
    tol = 100 * EPS * 150 * np.sqrt(normal_condition(exact_system))
    np.testing.assert_allclose(fit.alpha, np.broadcast_to(a, fit.alpha.shape), atol=tol)
    np.testing.assert_allclose(fit.R, R0, atol=tol)
    np.testing.assert_allclose(fit.t, t0, atol=100 * tol)
    assert float(fit.fit_rms_mm) < tol * 100


def test_patch_fit_agrees_with_fit_frame(data):
    """The same minimiser as the fast path, both in float64 (a float64 system and model, so fit_frame's
    precomputed solves carry no float32 rounding), with gamma != 1 and a real residual."""
    model = data["model"]
    rng = np.random.default_rng(2)
    X = held_out_frame(data, rng)
    with jax.enable_x64(True):
        system = pf.prepare_fit(model, rng.uniform(0.5, 1.0, N_RIG - 1), dtype=jnp.float64)
        fit = RP.solve_patch_fit(model, system, X)
        fast = pf.fit_frame(as64(model), system, jnp.asarray(X), n_alt=10)
    assert bool(fit.converged)
    # Gauss-Newton stops after a step below 1e-8 (per coefficient, rad, mm) and each of its steps contracts
    # the error (here to well under half), so it is within 1e-8 of the minimiser; fit_frame's joint
    # rounds contract the error ~1e-3-fold each (its docstring), so 10 rounds reach float64 rounding.
    # t carries the rotation error times the ~100 mm lever arm of the frame's centroid.
    np.testing.assert_allclose(fit.alpha, fast.alpha, atol=2e-8)
    np.testing.assert_allclose(fit.R, fast.R, atol=2e-8)
    np.testing.assert_allclose(fit.t, fast.t, atol=2e-8 * 100)
    # The problem's energy (its squared residuals) is fit_frame's E_PBS (patch_energy): at the minimiser
    # the energy is flat to second order, so they agree far more closely than the unknowns.
    np.testing.assert_allclose(float(fit.energy), float(fast.energy), rtol=1e-12)


def test_patch_fit_implicit_gradient_matches_central_differences(data):
    model = data["model"]
    rng = np.random.default_rng(3)
    X = held_out_frame(data, rng)
    a, M, b = rng.normal(size=(20, N_RIG - 1)), rng.normal(size=(3, 3)), rng.normal(size=3)
    with jax.enable_x64(True):
        system = pf.prepare_fit(model, dtype=jnp.float64)

        def f(x):
            fit = RP.solve_patch_fit(model, system, x, rtol=1e-13, atol=1e-13)
            return jnp.sum(fit.alpha * a) + jnp.sum(fit.R * M) + fit.t @ b / 100

        value_and_grad = jax.jit(jax.value_and_grad(f))            # one compilation for both
        x0 = jnp.asarray(X)
        g = value_and_grad(x0)[1]
        f = lambda x: value_and_grad(x)[0]
        for _ in range(2):
            v = jnp.asarray(rng.normal(size=X.shape))
            # h = 1e-2 mm: truncation h^2 |f'''| / 6 is ~1e-9 of |g| |v| (the fit is nearly linear in the
            # frame over millimetres), and f is reproducible to ~1e-12 (steps below 1e-13), ~1e-10 in
            # the quotient: 1e-6 of the scale |g| |v| is clear of both.
            scale = float(jnp.linalg.norm(g) * jnp.linalg.norm(v))
            np.testing.assert_allclose(float(jnp.sum(g * v)), directional_fd(f, x0, v, 1e-2), rtol=1e-6,
                                       atol=1e-6 * scale)


def test_patch_fit_batch_under_jit_and_vmap_float32(data):
    model = data["model"]
    rng = np.random.default_rng(4)
    frames = np.stack([held_out_frame(data, rng, k) for k in (17, 20)]).astype(np.float32)
    system = pf.prepare_fit(model)
    fit = jax.jit(jax.vmap(lambda x: RP.solve_patch_fit(model, system, x)))(frames)
    fast = pf.fit_patch_blendshapes(model, frames, system=system)
    assert fit.alpha.shape == (2, 20, N_RIG - 1) and fit.alpha.dtype == jnp.float32
    assert bool(jnp.all(fit.converged))
    # float32: frames of ~150 mm carry ~1e-5 mm rounding; the fast path's coefficients reach a float32
    # floor of about 1e-4 (its docstring), the problem's Gauss-Newton stops on steps below 1e-4: 3e-4
    # covers both. Rotations: 1e-5 mm over the ~60 mm spread of the face is ~2e-7 rad, plus the
    # 1e-4 steps; t again the lever arm.
    np.testing.assert_allclose(fit.alpha, fast.alpha, atol=3e-4)
    np.testing.assert_allclose(fit.R, fast.R, atol=1e-4)
    np.testing.assert_allclose(fit.t, fast.t, atol=1e-2)
    np.testing.assert_allclose(fit.energy, fast.energy, rtol=1e-4)


# ~10-15 s of compilation on 2 cores: `make test-slow` (the default tests solve through the same solver)
@pytest.mark.slow
def test_patch_schur_solver_is_the_dense_solve(data):
    """lineax.Normal(PatchSchurSolver) on the patch fit's Jacobian solves the least-squares problem as a
    dense lstsq of the materialised Jacobian does (float64: eps x cond(J) apart)."""
    model = data["model"]
    rng = np.random.default_rng(5)
    X = held_out_frame(data, rng)
    with jax.enable_x64(True):
        system = pf.prepare_fit(model, dtype=jnp.float64)

        @jax.jit
        def compute(X, alpha, rotvec):
            args = RP.patch_fit_args(model, system, X)
            y = RP.patch_fit_init(args, alpha)._replace(rotvec=rotvec)
            f, lin = jax.linearize(lambda u: RP.patch_fit_residuals(u, args), y)
            op = lx.FunctionLinearOperator(lin, jax.eval_shape(lambda: y))
            x = lx.linear_solve(op, f, lx.Normal(RP.PatchSchurSolver(system.factor))).value
            flat = lambda tree: jax.flatten_util.ravel_pytree(tree)[0]
            return flat(x), lx.materialise(op).as_matrix(), flat(f)

        x, J, b = (np.asarray(a) for a in compute(X, rng.normal(0, 0.3, system.gamma.shape), rng.normal(0, 0.05, 3)))
    ref = np.linalg.lstsq(J, b, rcond=None)[0]
    s = np.linalg.svd(J, compute_uv=False)
    np.testing.assert_allclose(x, ref, atol=100 * EPS * s[0] / s[-1] * np.abs(ref).max())


# ------------------------------------------------------------------------------------------------ ALM

def rig_targets(data, coeffs):
    """Patch targets from the character's patch model at coefficients (P, N-1), as step 1 gives them."""
    return np.asarray(pf.evaluate_patches(data["model"], np.asarray(coeffs, np.float32)), np.float64)


def disagreeing_coeffs(data, seed):
    """A transferred expression combination whose patches disagree a little (a real residual)."""
    rng = np.random.default_rng(seed)
    c = np.zeros((data["lay"].n_patches, N_RIG - 1))
    c[:, [0, 1, 9]] = [0.5, 0.6, 0.4]
    return c + rng.normal(0, 0.1, c.shape)


@pytest.fixture(scope="module")
def solve64(data):
    """The float64 ALM solve at tight tolerances, jitted once for the tests that call it (call it under
    ``jax.enable_x64``)."""
    return jax.jit(lambda y: RP.solve_alm(data["alm"], y, rtol=1e-12, atol=1e-12))


def test_alm_recovers_a_planted_shape(data, solve64):
    """Targets: the model's shape 5 on every patch. Its planted fit (each patch U_p + D_p,5 Kabsch-aligned
    onto its target, weight 1 on shape 5) zeroes the data, anatomy and overlap residuals (up to the
    float32 rounding of the models), so only the ridge, lam_w |w|^2 = 1e-3 per patch, separates it from
    the minimiser."""
    alm = data["alm"]
    P, K = alm.gram.shape[:2]
    w = np.zeros((P, K))
    w[:, 4] = 1.0
    Y = rig_targets(data, w)
    with jax.enable_x64(True):
        alm64 = as64(alm)
        m = alm64.layout.mask.astype(jnp.float64)
        moved = alm64.rest + jnp.einsum("pkcm,pm->pkc", alm64.basis, jnp.asarray(w))
        _, Q, tc = jax.vmap(lambda a, b, c: rigid.weighted_procrustes(a, b, c, False))(moved, jnp.asarray(Y), m)
        planted = am.ALMParams(Q, tc - jnp.einsum("pij,pj->pi", Q, alm64.centre), jnp.asarray(w))
        e_planted = float(am.alm_energy(alm64, planted, jnp.asarray(Y)))
        fit = solve64(Y)
        X, X_planted = am.evaluate_alm(alm64, fit.params), am.evaluate_alm(alm64, planted)
        e_fit = float(fit.energy)
    assert bool(fit.converged)
    assert e_fit <= e_planted
    assert e_planted < 1.1 * float(alm.lam[3]) * P                  # the ridge: ~all of the planted energy
    # Near the minimiser X*, E(y) - E* >= lam_d sum |X(y) - X*|^2 to second order (the data term's share
    # of the Gauss-Newton matrix; the other terms and the curvature of the tiny residuals only add), so
    # the planted point's energy excess bounds its distance in positions; 2x covers the second order.
    bound = np.sqrt(2 * (e_planted - e_fit) / float(alm.lam[0]))
    assert np.abs(np.asarray(X - X_planted)).max() <= bound
    # the rotations follow: the points of a patch spread over >= 10 mm, so |dQ| <~ |dX| / 10 mm
    np.testing.assert_allclose(fit.params.Q, planted.Q, atol=bound / 10)


def test_alm_agrees_with_fit_alm(data, solve64):
    """The same minimiser as the fast path's block-Jacobi Levenberg-Marquardt, both in float64 (a float64
    ALM). The fast path converges linearly (it drops the coupling between patches), so it is run with
    the thesis rule alone, a relative energy decrease below rtol = 1e-10 per step, and compared in
    energy; its distance in positions is bounded by the energy it has left."""
    alm = data["alm"]
    # fit_alm casts the targets to float32: give both the same float32-rounded targets
    Y = rig_targets(data, disagreeing_coeffs(data, 8)).astype(np.float32).astype(np.float64)
    with jax.enable_x64(True):
        fit = solve64(Y)
        fast = am.fit_alm(as64(alm), Y, max_iters=500, rtol=1e-10, xtol_mm=0.0)
        X, X_fast = am.evaluate_alm(as64(alm), fit.params), am.evaluate_alm(as64(alm), fast.params)
        e, e_fast = float(fit.energy), float(fast.energy)
        e_direct = float(am.alm_energy(as64(alm), fit.params, jnp.asarray(Y)))
    assert bool(fit.converged) and int(fast.iterations) < 500
    # the squared residuals are E_ALM: the same sums of squares in another order (float64 rounding)
    np.testing.assert_allclose(e, e_direct, rtol=1e-12)
    # The problem's result is the minimiser to 1e-12 steps, where the energy is flat to second order: the
    # fast path gets no lower beyond rounding (eps x the sum of the terms, 1e3 eps x E).
    assert e <= e_fast * (1 + 1e3 * EPS)
    # The fast path's gap to the minimiser, the sum of its remaining decreases (each below rtol E at the
    # stop and shrinking by a contraction rho per step), is at most rtol E rho / (1 - rho): 100 rtol E
    # allows rho up to 0.99.
    gap = e_fast - e
    assert gap <= 100 * 1e-10 * e
    # positions as in the planted test: lam_d |X_fast - X*|^2 <= gap, 2x for the second order
    assert np.abs(np.asarray(X_fast - X)).max() <= np.sqrt(2 * max(gap, 0.0) / float(alm.lam[0])) + 1e-9


def test_alm_implicit_gradient_matches_central_differences(data, solve64):
    """Of the retarget's output, the stitched mesh, and of the patch rotations, with respect to the
    patch targets. (Not of the weights themselves: those of shapes that barely move a patch are
    resolved only as far as the motion they cause, see alm_solver.)"""
    alm = data["alm"]
    rng = np.random.default_rng(9)
    Y = rig_targets(data, disagreeing_coeffs(data, 9))
    M, A = rng.normal(size=data["T"][0].shape), rng.normal(size=alm.gram.shape[:1] + (3, 3))

    def objective(p):
        return jnp.sum(am.stitch(alm, p) * M) + 100 * jnp.sum(p.Q * A)

    with jax.enable_x64(True):
        y0 = jnp.asarray(Y)
        g = jax.jit(jax.grad(lambda y: objective(RP.solve_alm(alm, y, rtol=1e-12, atol=1e-12).params)))(y0)
        mask = np.broadcast_to(np.asarray(alm.layout.mask)[..., None], Y.shape)
        np.testing.assert_array_equal(np.asarray(g)[~mask], 0.0)             # padding is ignored
        v = jnp.asarray(rng.normal(size=Y.shape) * mask)
        # h = 1e-2 mm: truncation, h^2 |f'''| / 6, is far below 1e-6 of |g| |v| (the fit is smooth on the
        # scale of millimetres), and f is reproducible to ~1e-11 (steps below 1e-12), ~1e-9 in the
        # quotient: 1e-6 of the scale |g| |v| is clear of both.
        fd = directional_fd(lambda y: objective(solve64(y).params), y0, v, 1e-2)
        scale = float(jnp.linalg.norm(g) * jnp.linalg.norm(v))
        np.testing.assert_allclose(float(jnp.sum(g * v)), fd, rtol=1e-6, atol=1e-6 * scale)


def test_alm_batch_under_jit_and_vmap_float32(data):
    alm = data["alm"]
    Ys = np.stack([rig_targets(data, disagreeing_coeffs(data, s)) for s in (10, 11)]).astype(np.float32)
    fits = jax.jit(jax.vmap(lambda y: RP.solve_alm(alm, y)))(Ys)
    assert fits.params.w.shape == (2,) + alm.gram.shape[:2] and fits.params.w.dtype == jnp.float32
    assert bool(jnp.all(fits.converged))
    fast = am.fit_alm(alm, Ys)
    X = np.asarray(jax.vmap(lambda p: am.evaluate_alm(alm, p))(fits.params))
    X_fast = np.asarray(jax.vmap(lambda p: am.evaluate_alm(alm, p))(fast.params))
    for k in range(2):
        e, e_fast = float(fits.energy[k]), float(fast.energy[k])
        # float32: the problem, converged to 1e-4 steps, is the better minimiser (the fast path stops on
        # a relative decrease of 1e-6 per step or steps under 1e-3 mm, with a linear tail left) up to
        # the rounding of an energy of 1e4 float32 terms, ~1e-6 relative: 1e-5 is the margin.
        assert e <= e_fast * (1 + 1e-5)
        # and the fast path's excess bounds its distance in positions, as in the float64 tests
        assert np.abs(X[k] - X_fast[k]).max() <= np.sqrt(2 * (e_fast - e + 1e-5 * e) / float(alm.lam[0]))


def _norm(tree):
    return float(jnp.linalg.norm(jax.flatten_util.ravel_pytree(tree)[0]))


# ~10-15 s of compilation on 2 cores: `make test-slow` (the default tests solve through the same solver)
@pytest.mark.slow
def test_alm_block_solver_preconditions_with_the_exact_blocks(data):
    """The colored probing gives the exact diagonal blocks (no two patches of a color share a vertex:
    checked), and lineax.Normal(ALMBlockSolver) solves the normal equations of the Jacobian."""
    alm, lay = data["alm"], data["lay"]
    colors = RP.block_colors(lay)
    idx, mask = np.asarray(lay.index), np.asarray(lay.mask)
    verts = [set(idx[p][mask[p]]) for p in range(lay.n_patches)]
    for p in range(lay.n_patches):
        for q in range(p):
            assert colors[p] != colors[q] or not verts[p] & verts[q]
    Y = rig_targets(data, disagreeing_coeffs(data, 12))
    P, K = alm.gram.shape[:2]
    probe = (0, P // 2, P - 1)

    @jax.jit
    def compute(Y):
        args = RP.alm_args(alm, Y)
        y = RP.alm_init(args)
        f, lin = jax.linearize(lambda u: RP.alm_residuals(u, args), y)

        def column(p, j):             # the Jacobian's own column j of patch p
            e = jnp.zeros((P, 6 + K)).at[p, j].set(1.0)
            return jax.flatten_util.ravel_pytree(lin(RP.ALMUnknowns(e[:, :3], e[:, 3:6], e[:, 6:])))[0]

        columns = jnp.stack([jax.vmap(lambda j: column(p, j))(jnp.arange(6 + K)) for p in probe])
        J = lx.FunctionLinearOperator(lin, jax.eval_shape(lambda: y))
        x = lx.linear_solve(J, f, lx.Normal(RP.ALMBlockSolver(colors))).value
        c = J.T.mv(f)
        return RP.alm_blocks(args, y, colors), columns, jax.tree.map(lambda u, v: u - v, J.T.mv(J.mv(x)), c), c

    with jax.enable_x64(True):
        blocks, columns, r, c = compute(Y)
        rel = _norm(r) / _norm(c)
    for p, Jp in zip(probe, np.asarray(columns)):
        dense = Jp @ Jp.T
        # both are sums of products of the same float64 columns, in another order
        np.testing.assert_allclose(blocks[p], dense, rtol=1e-10, atol=1e-12 * np.abs(dense).max())
    # CG stops at 1e-10 of |c| in its recursively updated residual; the true residual drifts from it by
    # rounding only (eps x the growth of the iterates): 1e-9 leaves a ten-fold margin.
    assert rel <= 1e-9


# ------------------------------------------------------------------------------------------ bad input

@pytest.fixture(scope="module")
def bad(data):
    X = np.array(data["T"][3])
    nan = X.copy()
    nan[10, 1] = np.nan
    Y = rig_targets(data, np.zeros((20, N_RIG - 1)))
    Ynan = Y.copy()
    Ynan[2, 0, 1] = np.inf
    other = pf.build_patch_blendshape_model(data["T"][:N_RIG - 1], data["lay"])
    return dict(model=data["model"], alm=data["alm"], system=pf.prepare_fit(data["model"]), X=X, nan=nan, Y=Y,
                Ynan=Ynan, other=other, T=data["T"])


BAD = {
    "patch: frame shape": (lambda b: RP.solve_patch_fit(b["model"], b["system"], b["X"][:-1]), r"X_src must be"),
    "patch: frame batch": (lambda b: RP.patch_fit_args(b["model"], b["system"], b["X"][None]), "vmap"),
    "patch: NaN frame": (lambda b: RP.solve_patch_fit(b["model"], b["system"], b["nan"]), "X_src must be finite"),
    "patch: other model": (lambda b: RP.patch_fit_args(b["other"], b["system"], b["X"]), "prepared for"),
    "patch: not a system": (lambda b: RP.patch_fit_args(b["model"], None, b["X"]), "PatchFitSystem"),
    "patch: rotation": (lambda b: RP.patch_fit_args(b["model"], b["system"], b["X"], rotation=2 * np.eye(3)),
                        "orthonormal"),
    "patch: mirror": (lambda b: RP.patch_fit_args(b["model"], b["system"], b["X"], rotation=-np.eye(3)), "det"),
    "patch: init shape": (lambda b: RP.solve_patch_fit(b["model"], b["system"], b["X"], init=np.zeros(3)),
                          "alpha must be"),
    "patch: max_steps": (lambda b: RP.solve_patch_fit(b["model"], b["system"], b["X"], max_steps=0), "max_steps"),
    "patch: negative rtol": (lambda b: RP.solve_patch_fit(b["model"], b["system"], b["X"], rtol=-1.0), "rtol"),
    "patch: negative weight": (lambda b: pf.prepare_fit(b["model"], lam_o=-1.0), "lam_o"),
    "patch: int dtype": (lambda b: RP.patch_fit_args(b["model"], b["system"], b["X"], dtype=jnp.int32), "dtype"),
    "alm: target shape": (lambda b: RP.solve_alm(b["alm"], b["Y"][:, :10]), "patch_targets must be"),
    "alm: inf target": (lambda b: RP.solve_alm(b["alm"], b["Ynan"]), "patch_targets must be finite"),
    "alm: not an ALM": (lambda b: RP.alm_args(b["model"], b["Y"]), "ALM"),
    "alm: rotations shape": (lambda b: RP.alm_args(b["alm"], b["Y"], rotation=np.eye(3)), "rotation must be"),
    "alm: not rotations": (lambda b: RP.alm_args(b["alm"], b["Y"], rotation=np.zeros((20, 3, 3))), "orthonormal"),
    "alm: negative atol": (lambda b: RP.solve_alm(b["alm"], b["Y"], atol=-1e-3), "atol"),
    "alm: negative weight": (lambda b: am.build_alm(b["T"][:2], b["alm"].layout, None, None, lam_w=-1.0),
                             "lam_w"),
}


@pytest.mark.parametrize("case", list(BAD))
def test_bad_inputs_raise_value_errors(bad, case):
    call, message = BAD[case]
    with pytest.raises(ValueError, match=message):
        call(bad)
