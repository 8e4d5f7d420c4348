"""Sparse SPD solves (facejax.geometry.sparse): SciPy references, jit/vmap, gradients, lineax, validation."""

import json
import sys
from pathlib import Path

import hypothesis.extra.numpy as hnp
import igl
import jax
import jax.numpy as jnp
import lineax as lx
import numpy as np
import optimistix as optx
import pytest
import scipy.sparse as sp
import scipy.sparse.linalg as spla
from hypothesis import given, settings
from hypothesis import strategies as st
from jax.test_util import check_grads

from facejax.data import synthfaces as sf
from facejax.geometry import sparse

ROOT = Path(__file__).resolve().parents[2]


def _rel(x, ref):
    return float(np.linalg.norm(np.asarray(x, np.float64) - ref) / np.linalg.norm(ref))


@pytest.fixture(scope="module")
def system():
    """Bi-Laplacian + 200 soft handles on a 5k-vertex SynthFaceDB face: (A csc, factor, B (V, 3))."""
    top = sf.topology.grid_for(5000)
    v = np.asarray(sf.face(sf.sample_identity(jax.random.PRNGKey(0)), top.uv), np.float64)
    f = np.asarray(top.faces, np.int64)
    lap = -igl.cotmatrix(v, f)
    mass = igl.massmatrix(v, f, igl.MASSMATRIX_TYPE_VORONOI)
    rng = np.random.default_rng(0)
    idx = rng.choice(len(v), 200, replace=False)
    sel = sp.csr_matrix((np.ones(200), (np.arange(200), idx)), shape=(200, len(v)))
    A = (lap @ sp.diags(1.0 / mass.diagonal()) @ lap + 100.0 * (sel.T @ sel)).tocsc()
    return A, sparse.factorize(A), v + rng.normal(size=v.shape)


def _small_spd(n=12, seed=0):
    rng = np.random.default_rng(seed)
    m = sp.random(n, n, density=0.3, random_state=seed) + sp.eye(n)
    return (m @ m.T + sp.eye(n)).tocsr(), rng


def test_factor_metadata(system):
    A, factor, _ = system
    assert factor.n == A.shape[0] and factor.dtype == np.float64 and factor.method == "cvxopt"
    M = factor.matrix  # float64 copy, symmetrised exactly: (A + Aᵀ)/2
    assert abs(M - M.T).max() == 0 and abs(M - A).max() <= 1e-15 * abs(A).max()
    assert hash(factor) == hash(factor)  # usable as a static jit argument


def test_solve_matches_spsolve_float64(system):
    A, factor, B = system
    with jax.enable_x64(True):
        x = sparse.solve(factor, B)
        assert x.shape == B.shape and x.dtype == jnp.float64
        assert _rel(x, spla.spsolve(A, B)) < 1e-8
        x1 = sparse.solve(factor, B[:, 1])
        assert x1.shape == (A.shape[0],) and _rel(x1, spla.spsolve(A, B[:, 1])) < 1e-8


def test_solve_float32(system):
    A, factor, B = system
    b32 = B.astype(np.float32)
    x = sparse.solve(factor, b32)
    assert x.dtype == jnp.float32
    # The host solve runs in float64; the only float32 error is rounding the result (~6e-8).
    assert _rel(x, spla.spsolve(A, b32.astype(np.float64))) < 1e-6
    # A float32 matrix is upcast to float64 before factorising: same answer as SciPy on the upcast.
    A32 = A.astype(np.float32)
    f32 = sparse.factorize(A32)
    assert f32.dtype == np.float32
    with jax.enable_x64(True):
        assert _rel(sparse.solve(f32, B), spla.spsolve(A32.astype(np.float64), B)) < 1e-8


def test_many_right_hand_sides_equal_column_solves(system):
    A, factor, _ = system
    rhs = np.random.default_rng(1).standard_normal((A.shape[0], 7))
    with jax.enable_x64(True):
        x = sparse.solve(factor, rhs)
        cols = np.stack([np.asarray(sparse.solve(factor, rhs[:, j])) for j in range(7)], axis=1)
        np.testing.assert_allclose(x, cols, rtol=1e-12, atol=1e-12 * np.abs(cols).max())
        assert _rel(x, spla.spsolve(A, rhs)) < 1e-8
        assert sparse.solve(factor, rhs[:, :0]).shape == (A.shape[0], 0)


def test_solve_inside_jit(system):
    A, factor, B = system
    ref = spla.spsolve(A, B)
    with jax.enable_x64(True):
        f = jax.jit(lambda b: 2.0 * sparse.solve(factor, b))
        assert _rel(f(B) / 2.0, ref) < 1e-8
        g = jax.jit(sparse.solve, static_argnums=0)
        assert _rel(g(factor, B), ref) < 1e-8
        assert g(factor, B[:, :0]).shape == (A.shape[0], 0)
    x32 = jax.jit(lambda b: sparse.solve(factor, b))(B.astype(np.float32))
    assert x32.dtype == jnp.float32 and _rel(x32, spla.spsolve(A, B.astype(np.float32).astype(np.float64))) < 1e-6


def test_solve_under_vmap(system):
    A, factor, B = system
    n = A.shape[0]
    batch = np.random.default_rng(2).standard_normal((4, n, 3))
    ref = np.stack([spla.spsolve(A, bb) for bb in batch])
    with jax.enable_x64(True):
        x = jax.jit(jax.vmap(lambda bb: sparse.solve(factor, bb)))(batch)
        assert x.shape == (4, n, 3) and _rel(x, ref) < 1e-8
        xv = jax.vmap(lambda bb: sparse.solve(factor, bb))(batch[:, :, 0])  # (B, n) of vectors
        assert _rel(xv, ref[:, :, 0]) < 1e-8
        xa = jax.vmap(lambda bb: sparse.solve(factor, bb), in_axes=1, out_axes=1)(batch.transpose(1, 0, 2))
        assert _rel(xa, ref.transpose(1, 0, 2)) < 1e-8
        nested = jax.vmap(jax.vmap(lambda bb: sparse.solve(factor, bb)))(batch.reshape(2, 2, n, 3))
        assert _rel(nested, ref.reshape(2, 2, n, 3)) < 1e-8


def test_gradient_finite_differences():
    A, rng = _small_spd()
    factor = sparse.factorize(A)
    with jax.enable_x64(True):
        b = jnp.asarray(rng.standard_normal((12, 2)))
        w = jnp.asarray(rng.standard_normal((12, 2)))
        check_grads(lambda b: jnp.sum(jnp.sin(sparse.solve(factor, b)) * w), (b,), order=1, modes=["rev"])
        check_grads(lambda b: sparse.solve(factor, b), (b[:, 0],), order=1, modes=["rev"])


def test_vjp_is_adjoint_solve(system):
    A, factor, B = system
    c = np.random.default_rng(3).standard_normal(B.shape)
    with jax.enable_x64(True):
        x, vjp = jax.vjp(lambda b: sparse.solve(factor, b), jnp.asarray(B))
        (b_bar,) = vjp(jnp.asarray(c))
        # For symmetric A the cotangent is A^-1 c, and <A^-1 b, c> = <b, A^-1 c>.
        assert _rel(b_bar, spla.spsolve(A, c)) < 1e-8
        np.testing.assert_allclose(np.sum(x * c), np.sum(B * b_bar), rtol=1e-9)


def test_gradient_of_scalar_parameter_through_jitted_loss(system):
    A, factor, B = system
    rng = np.random.default_rng(4)
    b0, b1, target = (rng.standard_normal(B.shape) for _ in range(3))

    def loss(theta):
        return jnp.sum((sparse.solve(factor, b0 + theta * b1) - target) ** 2)

    with jax.enable_x64(True):
        theta = 0.3
        g = jax.jit(jax.grad(loss))(theta)
        # Analytic: d/dθ ‖A⁻¹(b0 + θ b1) − t‖² = 2 (x − t) · A⁻¹ b1, with SciPy solves.
        x = spla.spsolve(A, b0 + theta * b1)
        analytic = 2.0 * np.sum((x - target) * spla.spsolve(A, b1))
        np.testing.assert_allclose(g, analytic, rtol=1e-8)
        h = 1e-3  # the loss is quadratic in θ: the central difference is exact up to rounding
        np.testing.assert_allclose(g, (loss(theta + h) - loss(theta - h)) / (2 * h), rtol=1e-6)


def test_lineax_linear_solve(system):
    A, factor, B = system
    ref = spla.spsolve(A, B)
    with jax.enable_x64(True):
        op, solver = sparse.operator(factor), sparse.CholmodSolver(factor)
        sol = lx.linear_solve(op, jnp.asarray(B[:, 0]), solver)
        assert sol.result == lx.RESULTS.successful and _rel(sol.value, ref[:, 0]) < 1e-8
        xs = jax.vmap(lambda b: lx.linear_solve(op, b, solver).value)(jnp.asarray(B.T))
        assert _rel(xs.T, ref) < 1e-8
        # Forward mode goes through lineax's own JVP (solve() itself defines only the VJP).
        _, tangent = jax.jvp(lambda b: lx.linear_solve(op, b, solver).value, (jnp.asarray(B[:, 0]),),
                             (jnp.asarray(B[:, 1]),))
        assert _rel(tangent, ref[:, 1]) < 1e-8
        np.testing.assert_allclose(op.mv(jnp.asarray(ref[:, 2])), B[:, 2], rtol=1e-8, atol=1e-8 * np.abs(B).max())


def test_lineax_normal_equations_in_optimistix():
    # Linear least squares min ‖J x − y‖² with a tall J: Gauss-Newton with lx.Normal over the
    # factorised normal matrix JᵀJ; one step reaches numpy's lstsq solution.
    rng = np.random.default_rng(5)
    J = rng.standard_normal((30, 8))
    y = rng.standard_normal(30)
    factor = sparse.factorize(sp.csr_matrix(J.T @ J))
    with jax.enable_x64(True):
        solver = optx.GaussNewton(rtol=1e-10, atol=1e-10, linear_solver=lx.Normal(sparse.CholmodSolver(factor)))
        sol = optx.least_squares(lambda x, _: jnp.asarray(J) @ x - jnp.asarray(y), solver, jnp.zeros(8))
        np.testing.assert_allclose(sol.value, np.linalg.lstsq(J, y, rcond=None)[0], rtol=1e-9, atol=1e-12)


def test_jax_method_on_cpu():
    # The GPU path (jax.experimental.sparse spsolve) falls back to SciPy on CPU; check its plumbing.
    A, rng = _small_spd()
    factor = sparse.factorize(A, method="jax")
    assert factor.method == "jax"
    with jax.enable_x64(True):
        b = rng.standard_normal((3, 12, 2))
        ref = np.stack([np.linalg.solve(A.toarray(), bb) for bb in b])
        np.testing.assert_allclose(sparse.solve(factor, b[0]), ref[0], rtol=1e-10)
        np.testing.assert_allclose(jax.jit(jax.vmap(lambda bb: sparse.solve(factor, bb)))(b), ref, rtol=1e-10)
        g = jax.grad(lambda bb: jnp.sum(sparse.solve(factor, bb) ** 2))(jnp.asarray(b[0, :, 0]))
        np.testing.assert_allclose(g, 2 * np.linalg.solve(A.toarray(), ref[0, :, 0]), rtol=1e-10)


def _path_laplacian(n):  # symmetric, positive diagonal, exactly singular (constant null vector)
    return sp.diags([-np.ones(n - 1), np.r_[1.0, 2.0 * np.ones(n - 2), 1.0], -np.ones(n - 1)], [-1, 0, 1])


@pytest.mark.parametrize("matrix, message", [
    (sp.random(4, 5, density=0.5, random_state=0), "square"),
    (sp.csr_matrix((0, 0)), "square"),
    (sp.csr_matrix(np.array([[2.0, 1.0], [0.0, 2.0]])), "symmetric"),
    (sp.csr_matrix(np.array([[2.0, np.nan], [np.nan, 2.0]])), "finite"),
    (sp.csr_matrix(np.array([[1.0, 0.0], [0.0, -1.0]])), "diagonal"),
    (sp.csr_matrix(np.array([[1.0, 2.0], [2.0, 1.0]])), "positive definite"),  # indefinite, diag > 0
    (_path_laplacian(10), "positive definite"),
    (np.ones(3), "2-D"),
    (sp.csr_matrix(np.eye(2) * (1 + 1j)), "real"),
])
def test_factorize_rejects_bad_matrices(matrix, message):
    with pytest.raises(ValueError, match=message):
        sparse.factorize(matrix)


@pytest.mark.parametrize("method", sparse.HOST_METHODS)
def test_a_numerically_singular_matrix_is_rejected_although_its_pivots_are_positive(method):
    # diagonal: every pivot is exact and positive, but the condition number is 1e17 (float64 keeps no digit)
    A = sp.diags([1.0, 1.0, 1e-17]).tocsr()
    with pytest.raises(ValueError, match="numerically singular"):
        sparse.factorize(A, method=method)
    assert sparse.factorize(sp.diags([1.0, 1.0, 1e-12]).tocsr(), method=method).n == 3   # 1e12: still solvable


def test_probe_solve_catches_a_wrong_factor(monkeypatch):
    class Wrong:  # stands in for a factor that returns garbage (here: x = b, the identity's solve)
        def solve(self, b, x):
            x[...] = b

    monkeypatch.setitem(sparse._HOST_FACTORS, "cvxopt", lambda A: Wrong())
    A, _ = _small_spd()
    with pytest.raises(ValueError, match="probe"):
        sparse.factorize(A)
    assert sparse.factorize(sp.eye(4)).n == 4  # for A = I the identity solve is right: the probe passes
    sparse.factorize(A, check=False)  # and check=False skips it


def test_factorize_rejects_bad_method():
    with pytest.raises(ValueError, match="method"):
        sparse.factorize(sp.eye(3), method="cg")


def test_solve_rejects_bad_right_hand_sides(system):
    _, factor, _ = system
    n = factor.n
    for b, message in [(np.zeros(n + 1), "shape"), (np.zeros((n, 2, 2)), "shape"), (np.zeros((2, n)), "shape"),
                       (np.zeros(n, np.int32), "floating")]:
        with pytest.raises(ValueError, match=message):
            sparse.solve(factor, b)
    with pytest.raises(ValueError, match="Factor"):
        sparse.solve(np.eye(3), np.zeros(3))
    with pytest.raises(ValueError, match="operator"):
        lx.linear_solve(lx.MatrixLinearOperator(jnp.eye(3)), jnp.zeros(3), sparse.CholmodSolver(factor))


@settings(max_examples=30, deadline=None)
@given(n=st.integers(1, 8), data=st.data())
def test_random_spd_property(n, data):
    elems = st.floats(-3, 3, allow_nan=False, width=64)
    m = data.draw(hnp.arrays(np.float64, (n, n), elements=elems))
    b = data.draw(hnp.arrays(np.float64, (n, 2), elements=elems))
    A = m @ m.T + n * np.eye(n)  # SPD, eigenvalues >= n: well conditioned
    factor = sparse.factorize(sp.csr_matrix(A))
    with jax.enable_x64(True):
        x = np.asarray(sparse.solve(factor, b))
    ref = np.linalg.solve(A, b)
    np.testing.assert_allclose(x, ref, rtol=1e-8, atol=1e-8 * max(np.abs(ref).max(), 1e-300))


# covered fast: test_solve_matches_spsolve_float64 and the other solve tests here; the harness by test_benchmarks.py
@pytest.mark.slow
def test_benchmark_main_tiny(tmp_path):
    sys.path.insert(0, str(ROOT))  # benchmarks/ is a top-level package of the repository
    from benchmarks import laplacian_solve

    argv = ["--sizes", "2000", "--repeats", "3", "--max-seconds", "1", "--out", str(tmp_path)]
    path = laplacian_solve.main(argv)
    rec = json.loads(Path(path).read_text())
    assert rec["name"] == "laplacian_solve" and rec["settings"]["sizes"] == [2000]
    rows = {r["name"]: r for r in rec["rows"]}
    methods = {f"factor_solve_method_{m}" for m in sparse.HOST_METHODS}
    assert set(rows) == {"factor_solve", "factor_solve_spd", "factor_solve_cholespy", "factor_solve_pypardiso",
                         "factor_solve_qdldl", "factor_solve_best_peer", "cached_solve", "cached_solve_splu",
                         "cached_solve_cholespy"} | methods
    for r in rows.values():
        assert r["sizes"]["vertices"] > 1900 and r["sizes"]["rhs"] == 3
        if "skipped" in r["peer"]:     # an optional peer that is not installed
            assert r["name"] in ("factor_solve_pypardiso", "factor_solve_qdldl") and "ratio" not in r
            continue
        assert r["rel_diff"] < 1e-8 and r["ratio"] == pytest.approx(r["median_s"] / r["peer"]["median_s"])
    timed = [r for r in rows.values() if r["name"].startswith("factor_solve_") and "ratio" in r
             and not r["name"].startswith(("factor_solve_best", "factor_solve_method"))]
    best = rows["factor_solve_best_peer"]
    assert best["peer"]["median_s"] == min(r["peer"]["median_s"] for r in timed + [rows["factor_solve"]])
    # A cached factor solve is >10x faster than a fresh SciPy factor-and-solve even at 2k vertices;
    # ratio < 1 leaves a wide margin for a loaded machine.
    assert rows["cached_solve"]["peer"]["name"] == "spsolve" and rows["cached_solve"]["ratio"] < 1


def test_warm_solver_follows_a_drifting_sequence_of_systems(system):
    """Nearby systems (the weights of an ICP schedule drifting) are solved by CG on an old factor to
    the requested residual reduction, and refactorised only when CG stalls."""
    A, _, B = system
    n = A.shape[0]
    rng = np.random.default_rng(1)
    solver = sparse.WarmSolver(rtol=1e-6, max_iterations=30)
    d0 = A.diagonal().mean()
    x = np.zeros((n, 3))
    for k in range(8):
        Ak = (0.9 ** k * A + sp.diags(0.01 * d0 * rng.uniform(0.5, 1.0, n))).tocsr()
        bk = Ak @ (B + 0.1 * k)
        r0 = np.linalg.norm(bk - Ak @ x, axis=0)
        x = solver(Ak, bk, x)
        assert (np.linalg.norm(bk - Ak @ x, axis=0) <= 1e-6 * r0 * (1 + 1e-6)).all()
        assert _rel(x, spla.spsolve(Ak.tocsc(), bk)) < 1e-6
    assert solver.iterations[0] == -1                      # the first call has nothing to warm-start from
    # warm CG does the work: at most one refactorisation, and at least 6 of the 8 calls solved without
    # one (0 CG steps: the step along the previous call's step already met the tolerance)
    assert solver.factorizations <= 2 and sum(i >= 0 for i in solver.iterations) >= 6
    assert solver.factorizations == sum(i == -1 for i in solver.iterations)


def _warm_solver_on(A_old, A, b, x0, rtol=1e-6):
    """A WarmSolver whose factor is ``A_old``'s, run once on ``A x = b`` from ``x0``: (x, CG steps)."""
    solver = sparse.WarmSolver(rtol=rtol, max_iterations=200)
    solver(A_old, np.zeros(A.shape[0]))
    x = solver(A, b, x0)
    return x, solver.iterations[-1]


def test_block_cg_takes_no_more_steps_than_separate_cgs_and_survives_dependent_columns(system):
    """The columns share A, so block CG searches all their directions at once: it needs fewer steps
    than the slowest column alone, and it still solves every column when two are equal (a
    singular block) or one starts at its exact solution (a zero residual)."""
    A, _, B = system
    n = A.shape[0]
    rng = np.random.default_rng(3)
    A_new = (A + sp.diags(0.05 * A.diagonal().mean() * rng.uniform(0.0, 1.0, n))).tocsr()
    exact = spla.spsolve(A_new.tocsc(), B)
    x0 = exact + rng.normal(0.0, 1.0, exact.shape)
    x, steps = _warm_solver_on(A, A_new, A_new @ exact, x0)
    single = [_warm_solver_on(A, A_new, A_new @ exact[:, j], x0[:, j])[1] for j in range(3)]
    # never more in exact arithmetic; here clearly fewer (measured 46 against 62, 62, 62)
    assert 0 < steps < max(single), (steps, single)
    assert _rel(x, exact) < 1e-5
    # columns 0 and 1 equal; column 2 already solved exactly
    b = A_new @ exact[:, [0, 0, 2]]
    start = np.stack([x0[:, 0], x0[:, 0], exact[:, 2]], axis=1)
    x, steps = _warm_solver_on(A, A_new, b, start)
    assert steps > 0 and np.isfinite(x).all()
    for j in range(3):
        assert _rel(x[:, j], exact[:, [0, 0, 2][j]]) < 1e-5


def test_recycling_the_previous_step_saves_cg_steps_and_keeps_the_tolerance(system):
    """A converging iteration (solutions approaching x* along a fixed direction, as ICP's iterates do)
    with slowly drifting matrices: starting each solve along the previous step needs fewer CG steps,
    and every solve still meets ``‖b - A x‖ <= rtol ‖b - A x0‖`` against the same ``x0``."""
    A, _, B = system
    n = A.shape[0]
    rng = np.random.default_rng(4)
    d0 = A.diagonal().mean()
    mats = [(A + sp.diags(0.02 * d0 * (1 + 0.1 * k) * rng.uniform(0.5, 1.0, n))).tocsr() for k in range(8)]
    star, e = B, rng.normal(0.0, 5.0, B.shape)
    steps = {}
    for recycle in (False, True):
        solver = sparse.WarmSolver(rtol=1e-4, max_iterations=100, recycle=recycle)
        solver(A, np.zeros(n))                               # factor A; the systems below differ from it
        x = star + e
        for k, Ak in enumerate(mats):
            bk = Ak @ (star + 0.5 ** (k + 1) * e)
            r0 = np.linalg.norm(bk - Ak @ x, axis=0)
            x = solver(Ak, bk, x)
            assert (np.linalg.norm(bk - Ak @ x, axis=0) <= 1e-4 * r0 * (1 + 1e-9)).all()
        steps[recycle] = sum(solver.iterations[2:])          # from the third call: a step to recycle
    assert steps[True] < 0.5 * steps[False], steps          # measured: 41 against 196


def test_warm_solver_refactorises_when_the_system_changes_too_much(system):
    A, _, B = system
    solver = sparse.WarmSolver(rtol=1e-8, max_iterations=3)
    solver(A, B)
    far = (1e-4 * A + sp.eye(A.shape[0])).tocsr()          # a very different matrix: CG cannot finish in 3
    x = solver(far, B)
    assert solver.iterations == [-1, -1] and _rel(x, spla.spsolve(far.tocsc(), B)) < 1e-8


def test_warm_solver_rejects_bad_shapes(system):
    A, _, B = system
    with pytest.raises(ValueError, match="square"):
        sparse.WarmSolver()(A, B[:-1])
    with pytest.raises(ValueError, match="rtol"):
        sparse.WarmSolver(rtol=0.0)


def test_warm_solver_factorises_the_given_preconditioner_and_still_solves_a(system):
    """After ``reset`` the next call factorises ``preconditioner()`` (not A), then CG on that factor
    solves A itself to the requested residual reduction: only the speed depends on the preconditioner."""
    A, _, B = system
    n = A.shape[0]
    solver = sparse.WarmSolver(rtol=1e-8, max_iterations=60)
    near = (1.2 * A).tocsr()      # not A: CG on its factor needs (few) iterations
    calls = []
    x = solver(A, B, preconditioner=lambda: calls.append(1) or near)
    assert calls == [1] and solver.factorizations == 1
    assert solver.iterations[0] > 0                        # solved by CG on the other matrix's factor ...
    assert _rel(x, spla.spsolve(A.tocsc(), B)) < 1e-6      # ... to A's solution
    solver(A, B, preconditioner=lambda: calls.append(1) or near)
    assert calls == [1]                                     # the factor is kept while CG converges
    solver.reset()
    solver(A, B, preconditioner=lambda: calls.append(1) or near)
    assert calls == [1, 1] and solver.factorizations == 2
    with pytest.raises(ValueError, match="preconditioner"):
        sparse.WarmSolver()(A, B, preconditioner=lambda: sp.eye(n + 1))


@pytest.mark.parametrize("method", ["cholespy", "superlu"])
def test_every_host_method_solves_like_the_default_in_jit_vmap_and_grad(system, method):
    A, factor, B = system
    other = sparse.factorize(A, method=method)
    assert other.method == method and factor.method != method
    with jax.enable_x64(True):
        ref = spla.spsolve(A, B)
        for f in (factor, other):
            assert _rel(sparse.solve(f, B), ref) < 1e-8
            assert _rel(sparse.solve_host(f, B), ref) < 1e-8
            batch = np.stack([B, 2 * B])
            assert _rel(jax.jit(jax.vmap(lambda bb: sparse.solve(f, bb)))(batch), np.stack([ref, 2 * ref])) < 1e-8
            g = jax.grad(lambda bb: jnp.sum(sparse.solve(f, bb) ** 2))(jnp.asarray(B[:, 0]))
            assert _rel(g, 2 * spla.spsolve(A, ref[:, 0])) < 1e-8
    with pytest.raises(ValueError, match="positive definite"):
        sparse.factorize(_path_laplacian(10), method=method)     # exactly singular
    if method == "cholespy":   # a Cholesky detects indefiniteness; LU does not (documented)
        with pytest.raises(ValueError, match="positive definite"):  # indefinite with a positive diagonal
            sparse.factorize(sp.csr_matrix(np.array([[1.0, 2.0], [2.0, 1.0]])), method=method)
