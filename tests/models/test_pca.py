"""Tests of the PCA identity baseline (facejax.models.pca, thesis Fig. 3.4 right) against numpy references."""

import jax
import numpy as np
import pytest

from facejax.models import pca

V = 30


def linear_family(rng, n, k, scale=5.0):
    """n meshes (n, V, 3) from an exactly k-dimensional affine family: mean + coeffs @ basis."""
    mean = rng.normal(size=(V, 3)) * 50
    basis = rng.normal(size=(k, 3 * V))
    coeffs = rng.normal(size=(n, k)) * scale
    return mean, basis, (mean.ravel() + coeffs @ basis).reshape(n, V, 3)


def lstsq_projection(x, mean, directions):
    """Reference: orthogonal projection of x (M, V, 3) onto mean + span(directions (k, 3V)), by lstsq."""
    d = (x - mean).reshape(len(x), -1)
    c = np.linalg.lstsq(directions.T, d.T, rcond=None)[0]
    return mean + (directions.T @ c).T.reshape(x.shape)


def test_exact_on_k_dimensional_family():
    rng = np.random.default_rng(0)
    _, basis, X = linear_family(rng, 21, 4)
    train, new = X[:20], X[20:]
    model = pca.fit_pca(train, 4)
    assert model.mean.shape == (V, 3) and model.components.shape == (4, 3 * V) and model.stddev.shape == (4,)
    # A sample of the family that the model never saw is reproduced (float32 jnp: ~1e-5 of ~100 mm).
    np.testing.assert_allclose(pca.reconstruct(model, new), new, atol=2e-3)
    # The components span exactly the family's directions: projecting the basis onto them loses nothing.
    P = model.components.T @ model.components
    np.testing.assert_allclose(basis @ P, basis, atol=1e-9)
    # A fifth component explains (numerically) nothing.
    assert pca.fit_pca(train, 5).stddev[4] < 1e-9 * model.stddev[0]


def test_orthonormal_and_explained_variance_match_covariance_eigendecomposition():
    rng = np.random.default_rng(1)
    X = rng.normal(size=(25, V, 3)) * rng.uniform(0.5, 3.0, size=(V, 3))
    k = 10
    model = pca.fit_pca(X, k)
    np.testing.assert_allclose(model.components @ model.components.T, np.eye(k), atol=1e-12)
    cov = np.cov(X.reshape(25, -1), rowvar=False)             # (3V, 3V), ddof = 1
    evals, evecs = np.linalg.eigh(cov)
    evals, evecs = evals[::-1][:k], evecs[:, ::-1][:, :k]
    np.testing.assert_allclose(model.stddev ** 2, evals, rtol=1e-10)
    # Same directions up to sign (distinct eigenvalues of random data).
    np.testing.assert_allclose(np.abs(np.sum(model.components * evecs.T, 1)), 1.0, atol=1e-8)
    np.testing.assert_allclose(model.mean, X.mean(0), atol=1e-12)
    assert np.all(np.diff(model.stddev) <= 0)


def test_encode_decode_match_lstsq_projection_and_batch():
    rng = np.random.default_rng(2)
    X = rng.normal(size=(30, V, 3)) * 4 + 20
    model = pca.fit_pca(X[:24], 6)
    val = X[24:]
    np.testing.assert_allclose(pca.reconstruct(model, val), lstsq_projection(val, model.mean, model.components),
                               atol=1e-4)
    c = pca.encode(model, val)
    assert c.shape == (6, 6)
    np.testing.assert_allclose(c, (val - model.mean).reshape(6, -1) @ model.components.T, atol=1e-4)
    np.testing.assert_allclose(pca.encode(model, model.mean), np.zeros(6), atol=1e-4)
    # Arbitrary leading axes; decode of unit coefficients is mean + component; jittable.
    assert pca.encode(model, val.reshape(2, 3, V, 3)).shape == (2, 3, 6)
    np.testing.assert_allclose(pca.decode(model, np.eye(6)[2]), model.mean + model.components[2].reshape(V, 3),
                               atol=1e-4)
    np.testing.assert_allclose(jax.jit(pca.reconstruct)(model, val), pca.reconstruct(model, val), atol=1e-5)


def test_errors_decrease_with_k_on_random_data():
    rng = np.random.default_rng(3)
    # Correlated random data: a random mixing of independent directions with decaying scales.
    latent = rng.normal(size=(40, 3 * V)) * np.geomspace(10, 0.1, 3 * V)
    X = (latent @ np.linalg.qr(rng.normal(size=(3 * V, 3 * V)))[0]).reshape(40, V, 3)
    train, val = X[:32], X[32:]
    ks = (1, 2, 3, 4, 6, 8, 11, 16, 22, 28, 31)    # a spread of sizes keeps the per-shape compiles few
    errs = np.array([pca.mean_vertex_error(pca.reconstruct(pca.fit_pca(train, k), X), X) for k in ks])
    train_err, val_err = errs[:, :32].mean(1), errs[:, 32:].mean(1)
    assert np.all(np.diff(val_err) < 0), val_err
    assert np.all(np.diff(train_err) < 0), train_err
    assert train_err[-1] < 1e-4 * train_err[0]     # N - 1 components reproduce the N training shapes


def test_mean_vertex_error_hand_values():
    a = np.zeros((2, 4, 3))
    b = np.zeros((2, 4, 3))
    b[0, :, :2] = [3.0, 4.0]                 # every vertex 5 mm away
    b[1, 0] = [0.0, 0.0, 8.0]                # one vertex 8 mm away, others 0
    np.testing.assert_allclose(pca.mean_vertex_error(a, b), [5.0, 2.0])
    np.testing.assert_allclose(pca.mean_vertex_error(a[1], b[1]), 2.0)
    np.testing.assert_allclose(pca.mean_vertex_error(a, b, np.array([True, False, False, False])), [5.0, 8.0])
    np.testing.assert_allclose(pca.mean_vertex_error(a, b, np.array([0, 1, 1, 1])), [5.0, 0.0])


def test_compare_pca_table():
    rng = np.random.default_rng(4)
    X = rng.normal(size=(14, V, 3)) * 3
    train, val = X[:9], X[9:]                            # N = 9 -> at most 8 components
    offsets = {2: 0.5, 8: 1.25}

    def nonlinear(k):
        # every vertex displaced by offsets[k] mm along x: error exactly offsets[k]
        return None if k not in offsets else val + np.array([offsets[k], 0.0, 0.0])

    table = pca.compare_pca(train, val, dims=(2, 4, 8, 16), nonlinear=nonlinear)
    assert [r["dim"] for r in table] == [2, 4, 8, 16]
    assert [r["pca_available"] for r in table] == [True, True, True, False]
    for r in table[:3]:
        mean = train.mean(0)
        ref = lstsq_projection(val, mean, np.linalg.svd((train - mean).reshape(9, -1))[2][:r["dim"]])
        want = np.mean(np.linalg.norm(ref - val, axis=-1))
        assert r["pca_mm"] == pytest.approx(want, rel=1e-5)
    assert table[3]["pca_mm"] is None and table[3]["gain"] is None and table[3]["nonlinear_mm"] is None
    assert table[0]["nonlinear_mm"] == pytest.approx(0.5, rel=1e-6)
    assert table[0]["gain"] == pytest.approx(1 - 0.5 / table[0]["pca_mm"], rel=1e-6)
    assert table[1]["nonlinear_mm"] is None and table[1]["gain"] is None
    assert table[2]["gain"] == pytest.approx(1 - 1.25 / table[2]["pca_mm"], rel=1e-6)
    # Default dims with 9 training shapes: only 4 and 8 are available.
    assert [r["pca_available"] for r in pca.compare_pca(train, val)] == [True, True, False, False, False, False]


def test_value_errors():
    X = np.random.default_rng(5).normal(size=(6, V, 3))
    with pytest.raises(ValueError, match="k must be >= 1"):
        pca.fit_pca(X, 0)
    with pytest.raises(ValueError, match="at least k \\+ 1 = 7"):
        pca.fit_pca(X, 6)
    with pytest.raises(ValueError, match="integer"):
        pca.fit_pca(X, 2.0)
    with pytest.raises(ValueError, match="exceeds the dimension"):
        pca.fit_pca(np.random.default_rng(0).normal(size=(12, 2, 3)), 7)
    with pytest.raises(ValueError, match=r"\(N, V, 3\)"):
        pca.fit_pca(X[0], 2)
    bad = X.copy()
    bad[2, 3, 1] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        pca.fit_pca(bad, 2)
    model = pca.fit_pca(X, 3)
    with pytest.raises(ValueError, match="vertices|shapes must be"):
        pca.encode(model, X[:, :5])
    with pytest.raises(ValueError, match="k=3"):
        pca.decode(model, np.zeros(4))
    with pytest.raises(ValueError, match="same shape"):
        pca.mean_vertex_error(X[0], X[1, :5])
    with pytest.raises(ValueError, match="selects no vertex"):
        pca.mean_vertex_error(X[0], X[1], np.zeros(V, bool))
    with pytest.raises(ValueError, match="vertices"):
        pca.compare_pca(X, X[:2, :5])
    with pytest.raises(ValueError, match="dims"):
        pca.compare_pca(X, X[:2], dims=(0, 4))
    with pytest.raises(ValueError, match="dims"):
        pca.compare_pca(X, X[:2], dims=())
    with pytest.raises(ValueError, match=r"nonlinear\(2\) must return"):
        pca.compare_pca(X, X[:2], dims=(2,), nonlinear=lambda k: X[:3])
