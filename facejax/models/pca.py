"""Linear (PCA) shape model: the identity baseline of the SDFM's Fig. 3.4 right (thesis Sec. 3.2.3).

A :class:`PCAModel` is the mean shape and the ``k`` leading principal directions of a set of registered
meshes in full correspondence (millimetres). Shapes are flattened vertex-major, ``(V, 3) -> (3V,)`` as
``x0 y0 z0 x1 ...`` (numpy's C order), so a component row reshapes back to ``(V, 3)``.

Fitting is host-side numpy float64 (one thin SVD of the centred data matrix, which avoids forming the
3V x 3V covariance). :func:`encode`, :func:`decode` and :func:`reconstruct` are jnp and jit friendly (a
``PCAModel`` is a pytree), with arbitrary leading batch axes.

:func:`compare_pca` produces the table of the nonlinear-vs-PCA experiment: validation reconstruction
error per latent size, beside the nonlinear model's error and its relative gain.
"""

from __future__ import annotations

import numbers
from typing import Callable, NamedTuple, Sequence

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from facejax import checks

__all__ = ["PCAModel", "fit_pca", "encode", "decode", "reconstruct", "mean_vertex_error", "compare_pca",
           "PCA_DIMS"]

PCA_DIMS = (4, 8, 16, 32, 64, 128)    # latent sizes for Fig. 3.4 right (our choice)


class PCAModel(NamedTuple):
    """mean (V, 3) mm; components (k, 3V) orthonormal rows, by decreasing variance; stddev (k,) mm: the
    standard deviation of the training data along each component (sample std, ddof = 1), so
    ``stddev**2`` are the explained variances (eigenvalues of the sample covariance)."""
    mean: np.ndarray
    components: np.ndarray
    stddev: np.ndarray


def _as_shapes(x, name: str, n_verts: int | None = None) -> np.ndarray:
    x = np.asarray(x, np.float64)
    if x.ndim != 3 or x.shape[-1] != 3:
        raise ValueError(f"{name} must be (N, V, 3) meshes, got shape {x.shape}")
    if n_verts is not None and x.shape[1] != n_verts:
        raise ValueError(f"{name} has {x.shape[1]} vertices, expected {n_verts}")
    if not np.all(np.isfinite(x)):
        raise ValueError(f"{name} contains NaN or inf")
    return x


def _svd(shapes: np.ndarray, k: int) -> PCAModel:
    N, V, _ = shapes.shape
    mean = shapes.mean(0)
    X = (shapes - mean).reshape(N, 3 * V)
    _, s, vt = np.linalg.svd(X, full_matrices=False)
    comps = vt[:k]
    # SVD signs are arbitrary; make each component's largest-magnitude entry positive so fits repeat.
    flip = np.sign(comps[np.arange(k), np.argmax(np.abs(comps), 1)])
    return PCAModel(mean, comps * flip[:, None], s[:k] / np.sqrt(N - 1))


def fit_pca(shapes: Float[Array, "N V 3"], k: int) -> PCAModel:
    """PCA with ``k`` components of ``shapes`` (N, V, 3) mm, via numpy's SVD of the centred data.

    Needs ``1 <= k <= N - 1`` (N centred samples span at most N - 1 directions) and ``k <= 3V``; raises
    ValueError otherwise, and on bad shapes or non-finite values.
    """
    shapes = _as_shapes(shapes, "shapes")
    N, V, _ = shapes.shape
    if isinstance(k, bool) or not isinstance(k, numbers.Integral):
        raise ValueError(f"k must be an integer, got {k!r}")
    k = int(k)
    if k <= 0:
        raise ValueError(f"k must be >= 1, got {k}")
    if k > N - 1:
        raise ValueError(f"k={k} components need at least k + 1 = {k + 1} training shapes, got N={N}")
    if k > 3 * V:
        raise ValueError(f"k={k} exceeds the dimension 3V={3 * V} of the shapes")
    return _svd(shapes, k)


def _check_model(model: PCAModel) -> tuple[int, int]:
    k, d = np.shape(model.components)
    V = np.shape(model.mean)[0]
    if np.shape(model.mean) != (V, 3) or d != 3 * V or np.shape(model.stddev) != (k,):
        raise ValueError(f"inconsistent PCAModel: mean {np.shape(model.mean)}, components "
                         f"{np.shape(model.components)}, stddev {np.shape(model.stddev)}")
    return k, V


def _meshes_and_model(model: PCAModel, shapes):
    _, V = _check_model(model)
    x = jnp.asarray(shapes)
    if x.ndim < 2 or x.shape[-2:] != (V, 3):
        raise ValueError(f"shapes must be (..., {V}, 3), got shape {x.shape}")
    if not jnp.issubdtype(x.dtype, jnp.floating):
        x = x.astype(jnp.float32)
    checks.finite(x, "shapes")
    return x, jnp.asarray(model.mean, x.dtype), jnp.asarray(model.components, x.dtype)


# The kernels are jitted so that an eager call compiles once per shape instead of once per op, which
# would dominate a compare_pca sweep over latent sizes.
@jax.jit
def _encode(x, mean, comps):
    return (x - mean).reshape(x.shape[:-2] + (-1,)) @ comps.T


@jax.jit
def _decode(c, mean, comps):
    return mean + (c @ comps).reshape(c.shape[:-1] + mean.shape)


@jax.jit
def _reconstruct(x, mean, comps):
    return _decode(_encode(x, mean, comps), mean, comps)


def encode(model: PCAModel, shapes: Float[Array, "... V 3"]) -> Float[Array, "... k"]:
    """Coefficients ``c = C (x - mean)`` (..., k) of meshes (..., V, 3) mm (C = components)."""
    return _encode(*_meshes_and_model(model, shapes))


def decode(model: PCAModel, coeffs: Float[Array, "... k"]) -> Float[Array, "... V 3"]:
    """Meshes ``mean + C^T c`` (..., V, 3) mm of coefficients (..., k)."""
    k, _ = _check_model(model)
    c = jnp.asarray(coeffs)
    if c.ndim < 1 or c.shape[-1] != k:
        raise ValueError(f"coeffs must have a last axis of length k={k}, got shape {c.shape}")
    if not jnp.issubdtype(c.dtype, jnp.floating):
        c = c.astype(jnp.float32)
    checks.finite(c, "coeffs")
    return _decode(c, jnp.asarray(model.mean, c.dtype), jnp.asarray(model.components, c.dtype))


def reconstruct(model: PCAModel, shapes: Float[Array, "... V 3"]) -> Float[Array, "... V 3"]:
    """Orthogonal projection of meshes (..., V, 3) onto the model's affine subspace (best L2 fit)."""
    return _reconstruct(*_meshes_and_model(model, shapes))


def mean_vertex_error(a: Float[Array, "... V 3"], b: Float[Array, "... V 3"],
                      vertex_mask: Float[Array, "V"] | None = None) -> Float[Array, "..."]:
    """Mean per-vertex Euclidean distance (mm) between corresponding meshes a, b (..., V, 3): one value per
    mesh (shape ``...``; a scalar for single meshes). ``vertex_mask`` (V,) bool or 0/1: average only over
    the selected vertices (e.g. FaceWarehouse's front-face vertices)."""
    a, b = jnp.asarray(a), jnp.asarray(b)
    if a.shape != b.shape or a.ndim < 2 or a.shape[-1] != 3:
        raise ValueError(f"a and b must have the same shape (..., V, 3), got {a.shape} and {b.shape}")
    d = a - b
    if not jnp.issubdtype(d.dtype, jnp.floating):
        d = d.astype(jnp.float32)
    checks.finite(d, "a - b")
    dist = jnp.sqrt(jnp.sum(d * d, -1))
    if vertex_mask is None:
        return jnp.mean(dist, -1)
    m = jnp.asarray(vertex_mask)
    if m.shape != (a.shape[-2],):
        raise ValueError(f"vertex_mask must have shape ({a.shape[-2]},), got {m.shape}")
    if checks.is_concrete(m) and not bool(jnp.any(m)):
        raise ValueError("vertex_mask selects no vertex")
    m = m.astype(dist.dtype)
    return jnp.sum(dist * m, -1) / jnp.sum(m)


def compare_pca(train_neutrals: Float[Array, "N V 3"], val_neutrals: Float[Array, "M V 3"],
                dims: Sequence[int] = PCA_DIMS,
                nonlinear: Callable[[int], Float[Array, "M V 3"] | None] | None = None) -> list[dict]:
    """Nonlinear vs PCA identity models (Fig. 3.4 right, thesis Sec. 3.2.3): one row per latent size in ``dims``.

    PCA with k components is fitted on ``train_neutrals`` (N, V, 3) mm and reconstructs (projects) the
    held-out ``val_neutrals`` (M, V, 3). ``nonlinear(k)`` (optional) returns the nonlinear model's
    reconstructions (M, V, 3) mm of the same validation shapes at latent size k (e.g. an identity VAE with
    n_id = k decoded with the neutral one-hot), or None where it has none.

    Each row: ``dim``; ``pca_available`` (False when k > N - 1: N shapes span only N - 1 directions, so
    the size is reported as unavailable rather than silently clipped); ``pca_mm``: mean over the M shapes
    of the mean per-vertex error, None when unavailable; ``nonlinear_mm`` (or None); ``gain`` = 1 -
    nonlinear_mm / pca_mm (positive: the nonlinear model is better), None unless both exist.
    """
    train = _as_shapes(train_neutrals, "train_neutrals")
    N, V, _ = train.shape
    val = _as_shapes(val_neutrals, "val_neutrals", V)
    if N < 2:
        raise ValueError(f"need at least 2 training neutrals, got {N}")
    if val.shape[0] == 0:
        raise ValueError("val_neutrals is empty")
    dims = list(dims)
    if not dims or any(isinstance(k, bool) or not isinstance(k, numbers.Integral) or k <= 0 for k in dims):
        raise ValueError(f"dims must be a non-empty sequence of positive integers, got {dims}")
    if nonlinear is not None and not callable(nonlinear):
        raise ValueError(f"nonlinear must be a callable dim -> (M, V, 3) or None, got {type(nonlinear).__name__}")
    k_max = min(max(dims), N - 1, 3 * V)
    full = _svd(train, k_max)      # one SVD; each k takes the leading k of its nested components
    rows = []
    for k in dims:
        k = int(k)
        row = {"dim": k, "pca_available": k <= k_max, "pca_mm": None, "nonlinear_mm": None, "gain": None}
        if row["pca_available"]:
            model = PCAModel(full.mean, full.components[:k], full.stddev[:k])
            row["pca_mm"] = float(jnp.mean(mean_vertex_error(reconstruct(model, val), val)))
        if nonlinear is not None:
            pred = nonlinear(k)
            if pred is not None:
                pred = np.asarray(pred, np.float64)
                if pred.shape != val.shape:
                    raise ValueError(f"nonlinear({k}) must return {val.shape} reconstructions, got {pred.shape}")
                if not np.all(np.isfinite(pred)):
                    raise ValueError(f"nonlinear({k}) returned NaN or inf")
                row["nonlinear_mm"] = float(jnp.mean(mean_vertex_error(pred, val)))
        if row["pca_mm"] is not None and row["nonlinear_mm"] is not None and row["pca_mm"] > 0:
            row["gain"] = 1.0 - row["nonlinear_mm"] / row["pca_mm"]
        rows.append(row)
    return rows
