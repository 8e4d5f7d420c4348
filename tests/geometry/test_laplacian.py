"""Laplacian deformation: exact recovery, constraint satisfaction, invariances and gradients."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.sparse as sp
import scipy.sparse.linalg as spla
from hypothesis import given, settings, strategies as st

from facejax.data import synthfaces as sf
from facejax.geometry import laplacian as lp

TOP = sf.topology.grid_for(1200)
N = len(TOP.uv)


@pytest.fixture(scope="module")
def rest(ident0):
    """The neutral face of identity 0 on the 1200-vertex grid (float64, read-only: shared by the tests)."""
    a = np.asarray(sf.face(ident0, TOP.uv), np.float64)
    a.flags.writeable = False
    return a


def test_row_normalized_laplacian_properties(rest):
    L = lp.row_normalized_laplacian(rest, TOP.faces)
    assert np.allclose(L.diagonal(), 1.0)
    assert np.allclose(np.asarray(L.sum(axis=1)).ravel(), 0.0, atol=1e-12)   # annihilates translations
    off = L - sp.diags(L.diagonal())
    assert off.data.max() < 0                                                  # clamped: no negative weights
    U = lp.row_normalized_laplacian(rest, TOP.faces, kind="uniform")
    interior = np.asarray((abs(U) > 0).sum(axis=1)).ravel() == 7               # 6 neighbours on the grid
    assert np.allclose(U[interior].tocoo().data[U[interior].tocoo().data < 0], -1 / 6)


def test_matches_a_direct_scipy_solve_of_the_same_energy(rest):
    rng = np.random.default_rng(1)
    h = rng.choice(N, 40, replace=False)
    targets = rest[h] + rng.normal(0, 2.0, (40, 3))
    shape_w = rng.uniform(0, 0.5, N)
    d = lp.prepare(rest, TOP.faces, handles=h, handle_weight=10.0, shape_weights=shape_w)
    with jax.enable_x64(True):
        x = np.asarray(lp.apply(d, jnp.asarray(rest), handle_targets=jnp.asarray(targets)))
    # naive reference: stack every weighted residual and solve the normal equations with scipy
    L = lp.row_normalized_laplacian(rest, TOP.faces)
    S = sp.csr_matrix((np.ones(40), (np.arange(40), h)), shape=(40, N))
    A = L.T @ L + 10.0 * S.T @ S + sp.diags(shape_w)
    b = L.T @ (L @ rest) + 10.0 * S.T @ targets + shape_w[:, None] * rest
    ref = spla.spsolve(A.tocsc(), b)
    assert np.abs(x - ref).max() < 1e-8
    # the host path solves the same system
    host = lp.apply_host(d, rest, handle_targets=targets)
    assert isinstance(host, np.ndarray) and np.abs(host - ref).max() < 1e-8


def test_host_apply_matches_the_jax_apply_with_hard_handles_and_contours(rest):
    rng = np.random.default_rng(7)
    h = rng.choice(N, 20, replace=False)
    hard = rng.choice(np.setdiff1d(np.arange(N), h), 6, replace=False)
    path = np.argsort(rest[:, 0])[:: N // 12][:8]
    sel = lp.vertex_path_selection(rest, path, 10)
    d = lp.prepare(rest, TOP.faces, handles=h, hard_handles=hard, contours=sel, shape_weights=np.full(N, 0.1))
    kw = dict(handle_targets=rest[h] + 1.0, hard_targets=rest[hard] - 0.5, contour_targets=sel @ rest + 0.3,
              shape_targets=rest + 0.2)
    with jax.enable_x64(True):
        x = np.asarray(lp.apply(d, jnp.asarray(rest), **{k: jnp.asarray(v) for k, v in kw.items()}))
    host = lp.apply_host(d, rest, **kw)
    assert np.abs(host - x).max() < 1e-9
    np.testing.assert_array_equal(host[hard], kw["hard_targets"])
    with pytest.raises(ValueError, match="handle_targets"):
        lp.apply_host(d, rest, handle_targets=np.zeros((3, 3)))


@settings(max_examples=10, deadline=None)
@given(st.integers(0, 10_000))
def test_constraints_at_rest_return_the_input(rest, seed):
    rng = np.random.default_rng(seed)
    h = rng.choice(N, 30, replace=False)
    hard = rng.choice(np.setdiff1d(np.arange(N), h), 5, replace=False)
    d = lp.prepare(rest, TOP.faces, handles=h, hard_handles=hard)
    with jax.enable_x64(True):
        x = lp.apply(d, jnp.asarray(rest), handle_targets=jnp.asarray(rest[h]), hard_targets=jnp.asarray(rest[hard]))
    assert np.abs(np.asarray(x) - rest).max() < 1e-8


def test_hard_handles_are_met_exactly_and_soft_ones_closely(rest):
    rng = np.random.default_rng(2)
    hard = rng.choice(N, 20, replace=False)
    soft = rng.choice(np.setdiff1d(np.arange(N), hard), 20, replace=False)
    moved = rest + np.array([0.0, -5.0, 3.0])
    d = lp.prepare(rest, TOP.faces, handles=soft, handle_weight=1e4, hard_handles=hard)
    with jax.enable_x64(True):
        x = np.asarray(lp.apply(d, jnp.asarray(rest), handle_targets=jnp.asarray(moved[soft]),
                                hard_targets=jnp.asarray(moved[hard])))
    assert np.abs(x[hard] - moved[hard]).max() < 1e-12
    assert np.abs(x - moved).max() < 1e-6      # a translation keeps the Laplacian energy at zero


def test_rigid_equivariance(rest):
    rng = np.random.default_rng(3)
    h = rng.choice(N, 50, replace=False)
    targets = rest[h] + rng.normal(0, 3.0, (50, 3))
    q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    R = q * np.sign(np.linalg.det(q))
    t = rng.normal(0, 20, 3)
    with jax.enable_x64(True):
        x = np.asarray(lp.deform(rest, TOP.faces, handles=h, handle_targets=jnp.asarray(targets),
                                 reference=jnp.asarray(rest)))
        xr = np.asarray(lp.deform(rest @ R.T + t, TOP.faces, handles=h, handle_targets=jnp.asarray(targets @ R.T + t),
                                  reference=jnp.asarray(rest @ R.T + t)))
    assert np.abs(xr - (x @ R.T + t)).max() < 1e-7


def test_contour_constraints_pull_a_vertex_path_onto_a_polyline(rest):
    path = np.arange(10, 30)                      # a row of the grid
    sel = lp.vertex_path_selection(rest, path, 25)
    assert np.allclose(np.asarray(sel.sum(axis=1)).ravel(), 1.0)
    target_line = lp.resample_polyline(rest[path] + np.array([0.0, 4.0, 0.0]), 25)
    d = lp.prepare(rest, TOP.faces, contours=sel, contour_weight=1e3)
    with jax.enable_x64(True):
        x = np.asarray(lp.apply(d, jnp.asarray(rest), contour_targets=jnp.asarray(target_line)))
    assert np.abs(sel @ x - target_line).max() < 0.05
    assert np.abs(x[path, 1] - rest[path, 1] - 4.0).max() < 0.1


def test_jit_and_gradient_match_finite_differences(rest):
    rng = np.random.default_rng(4)
    h = rng.choice(N, 12, replace=False)
    d = lp.prepare(rest, TOP.faces, handles=h)
    w = rng.normal(size=(N, 3))
    with jax.enable_x64(True):
        ref = jnp.asarray(rest)
        f = jax.jit(lambda t, r: jnp.sum(jnp.asarray(w) * lp.apply(d, r, handle_targets=t)))
        t0 = jnp.asarray(rest[h] + rng.normal(0, 1, (12, 3)))
        g = jax.grad(f)(t0, ref)
        e = np.zeros((12, 3)); e[3, 1] = 1e-4
        fd = (f(t0 + e, ref) - f(t0 - e, ref)) / 2e-4
        assert abs(float(g[3, 1]) - float(fd)) < 1e-6 * max(1.0, abs(float(fd)))


def test_bad_inputs_raise(rest):
    with pytest.raises(ValueError, match="indices must be in"):
        lp.prepare(rest, TOP.faces, handles=[N + 3])
    d = lp.prepare(rest, TOP.faces, handles=[0, 1])
    with pytest.raises(ValueError, match=r"handle_targets must be \(2, 3\)"):
        lp.apply(d, jnp.asarray(rest), handle_targets=jnp.zeros((3, 3)))
    bad = rest.copy(); bad[5] = np.nan
    with pytest.raises(ValueError):
        lp.prepare(bad, TOP.faces, handles=[0])
    with pytest.raises(ValueError, match="distinct"):
        lp.prepare(rest, TOP.faces, hard_handles=[1, 1])


@pytest.mark.parametrize("bad", [np.nan, np.inf])
def test_non_finite_targets_raise_naming_argument_and_row(bad, rest):
    # before the check every returned vertex was NaN
    h = np.array([3, 40, 77])
    d = lp.prepare(rest, TOP.faces, handles=h, hard_handles=[5])
    targets = rest[h].copy(); targets[1, 2] = bad
    match = r"handle_targets must be finite, got .* in row 1"
    with pytest.raises(ValueError, match=match):
        lp.apply(d, jnp.asarray(rest), handle_targets=jnp.asarray(targets))
    with pytest.raises(ValueError, match=match):
        lp.apply_host(d, rest, handle_targets=targets)
    with pytest.raises(ValueError, match=match):
        lp.deform(rest, TOP.faces, handles=h, handle_targets=targets)
    hard = rest[[5]].copy(); hard[0, 0] = bad
    with pytest.raises(ValueError, match="hard_targets must be finite, got .* in row 0"):
        lp.apply_host(d, rest, handle_targets=rest[h], hard_targets=hard)
    ref = rest.copy(); ref[9, 1] = bad
    with pytest.raises(ValueError, match="reference must be finite, got .* in row 9"):
        lp.apply(d, jnp.asarray(ref), handle_targets=jnp.asarray(rest[h]))
    with pytest.raises(ValueError, match="shape_targets must be finite, got .* in row 9"):
        lp.apply_host(d, rest, handle_targets=rest[h], shape_targets=ref)


def test_finiteness_check_leaves_jit_working(rest):
    h = np.array([3, 40, 77])
    d = lp.prepare(rest, TOP.faces, handles=h)
    with jax.enable_x64(True):
        f = jax.jit(lambda t, r: lp.apply(d, r, handle_targets=t))
        x = np.asarray(f(jnp.asarray(rest[h] + 1.0), jnp.asarray(rest)))
    # same float64 solve as the host path: the bound of the host/JAX comparison above
    assert np.abs(x - lp.apply_host(d, rest, handle_targets=rest[h] + 1.0)).max() < 1e-9
