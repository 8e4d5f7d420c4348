"""Evaluation helpers of the retargeting protocols (thesis Sec. 4.2.4): leave-out splits of a rig,
per-vertex errors in mm, their summaries and heat-map colours, and the shape selection of the
shape-count study (thesis Fig. 4.15).

Host-side (numpy) except :func:`per_vertex_error`, which is JAX and jit friendly.
"""

from __future__ import annotations

import numbers
from collections.abc import Sequence

import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float, Int

from facejax import checks

__all__ = ["leave_out_split", "per_vertex_error", "error_summary", "error_heatmap_colors",
           "select_shapes_by_deformation"]


def _check_shapes(x, name: str, n: int | None = None) -> np.ndarray:
    a = np.asarray(x)
    if a.ndim != 3 or a.shape[2] != 3 or a.shape[0] < 1 or (n is not None and a.shape[0] != n):
        want = f"({n if n is not None else 'N'}, V, 3)"
        raise ValueError(f"{name} must have shape {want}, got {a.shape}")
    checks.finite(a, name, what="shape")
    return a.astype(np.float64)


# ------------------------------------------------------------------------------------------- splits

def leave_out_split(n_shapes: int = 20, n_out: int = 4, seed: int = 0) -> tuple[Int[np.ndarray, "n_train"],
                                                                              Int[np.ndarray, "n_out"]]:
    """Protocol A's split of a rig of ``n_shapes`` shapes (index 0 = neutral): ``n_out`` expressions are
    held out from both characters and the models are built from the rest (thesis: 20 -> 16 + 4).

    Returns ``(train_idx, val_idx)``, ascending int64 arrays that partition ``0..n_shapes-1``. The neutral
    is always in train (every model is built relative to it) and train keeps at least one expression,
    so ``1 <= n_out <= n_shapes - 2``. The held-out set is a uniform random subset of ``1..n_shapes-1``,
    deterministic for ``seed`` (numpy's default generator).
    """
    n_shapes = checks.integer(n_shapes, "n_shapes", 3)
    n_out = checks.integer(n_out, "n_out", 1, n_shapes - 2)
    seed = checks.integer(seed, "seed", 0)
    val = np.sort(np.random.default_rng(seed).choice(np.arange(1, n_shapes), n_out, replace=False))
    train = np.setdiff1d(np.arange(n_shapes), val)
    return train.astype(np.int64), val.astype(np.int64)


# ------------------------------------------------------------------------------------------- errors

def per_vertex_error(A: Float[Array, "... V 3"], B: Float[Array, "... V 3"]) -> Float[Array, "... V"]:
    """Euclidean distance between corresponding vertices of ``A`` and ``B`` (same shape ``(..., V, 3)``,
    mm): ``(..., V)`` in mm. Jit friendly; the finiteness check runs only on concrete inputs."""
    A, B = jnp.asarray(A), jnp.asarray(B)
    if A.shape != B.shape or A.ndim < 2 or A.shape[-1] != 3:
        raise ValueError(f"A and B must have the same shape (..., V, 3), got {A.shape} and {B.shape}")
    d = A - B
    checks.finite(d, "A and B")
    if not jnp.issubdtype(d.dtype, jnp.floating):
        d = d.astype(jnp.float32)
    return jnp.sqrt(jnp.sum(d * d, -1))


def _check_err(err, name: str = "err") -> np.ndarray:
    e = np.asarray(err)
    if e.ndim < 1 or e.size == 0:
        raise ValueError(f"{name} must be a non-empty (..., V) array, got shape {e.shape}")
    checks.finite(e, name)
    if e.min() < 0:
        raise ValueError(f"{name} holds distances and must be >= 0, got a minimum of {e.min():.4g}")
    return e.astype(np.float64)


def error_summary(err: Float[np.ndarray, "... V"], regions: Int[np.ndarray, "V"] | None = None,
                  region_names: Sequence[str] | None = None) -> dict:
    """Summary of per-vertex errors ``err (..., V)`` (mm; any leading frame axes).

    Returns a JSON-friendly dict of floats in mm: ``"mean"``, ``"p95"`` (95th percentile, numpy's
    linear interpolation) and ``"max"``, each over all vertices and frames; with ``regions (V,)``
    (int labels >= 0, e.g. :func:`facejax.data.synthfaces.layout.regions`) also ``"regions"``: the mean
    error over the vertices of each label that occurs (all frames), keyed by ``region_names[label]``
    (e.g. ``synthfaces.layout.REGIONS``) or by ``str(label)``, in ascending label order.
    """
    e = _check_err(err)
    out = {"mean": float(e.mean()), "p95": float(np.percentile(e, 95)), "max": float(e.max())}
    if regions is None:
        if region_names is not None:
            raise ValueError("region_names needs regions (V,) labels")
        return out
    r = np.asarray(regions)
    V = e.shape[-1]
    if r.shape != (V,) or not np.issubdtype(r.dtype, np.integer):
        raise ValueError(f"regions must be ({V},) integer labels, got shape {r.shape} and dtype {r.dtype}")
    if r.min() < 0:
        raise ValueError(f"region labels must be >= 0, got {r.min()}")
    if region_names is not None:
        names = list(region_names)
        if r.max() >= len(names):
            raise ValueError(f"region label {r.max()} has no name: region_names has {len(names)} entries")
    else:
        names = None
    per_vertex = e.reshape(-1, V).mean(0)            # every vertex has the same number of frames
    out["regions"] = {(names[k] if names else str(k)): float(per_vertex[r == k].mean()) for k in np.unique(r)}
    return out


def _srgb_to_linear(c: np.ndarray) -> np.ndarray:
    """The sRGB EOTF (decoding), the inverse of :func:`facejax.render.preview.to_srgb`."""
    c = np.clip(c, 0.0, 1.0)
    return np.where(c <= 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4)


def error_heatmap_colors(err: Float[np.ndarray, "V"], vmax_mm: float, cmap: str = "magma", *,
                         srgb: bool = False) -> Float[np.ndarray, "V 3"]:
    """Per-vertex heat-map colours (V, 3) float64 in [0, 1] for errors ``err (V,)`` (mm, >= 0).

    The error maps linearly from 0 mm (bottom of the colour map) to ``vmax_mm`` (top); larger errors
    are clipped to the top colour. ``cmap``: a matplotlib colour map name ("magma" default, "viridis",
    ...; perceptually uniform maps read best). Matplotlib's colours are sRGB-encoded; by default they
    are returned decoded to **linear** RGB (the library's colour convention), so that, used as the
    albedo of :func:`facejax.render.preview.render` and encoded back with ``preview.to_srgb``, the
    image shows the colour map's own colours (as in ``experiments/registration.py``'s heat maps).
    ``srgb=True`` returns the colour map's sRGB values for direct display (e.g. a matplotlib plot).
    """
    import matplotlib

    e = _check_err(err)
    if e.ndim != 1:
        raise ValueError(f"err must be (V,), got shape {e.shape}")
    if not isinstance(vmax_mm, numbers.Real) or isinstance(vmax_mm, bool) or not np.isfinite(vmax_mm) or vmax_mm <= 0:
        raise ValueError(f"vmax_mm must be a finite number > 0, got {vmax_mm!r}")
    try:
        cm = matplotlib.colormaps[cmap]
    except (KeyError, TypeError):
        raise ValueError(f"cmap must be a matplotlib colour map name, got {cmap!r}") from None
    rgb = np.asarray(cm(np.clip(e / vmax_mm, 0.0, 1.0)), np.float64)[:, :3]
    return rgb if srgb else _srgb_to_linear(rgb)


# ---------------------------------------------------------------------------------- shape selection

def select_shapes_by_deformation(S: Float[np.ndarray, "N V 3"], budget: int,
                                 T: Float[np.ndarray, "N V_T 3"] | None = None) -> Int[np.ndarray, "budget"]:
    """The shapes to keep in a rig of ``budget`` shapes (the 20/15/10/5 study of thesis Fig. 4.15).

    Shapes ``1..N-1`` of ``S (N, V, 3)`` (mm, index 0 = neutral, all in one canonical frame) are ranked
    by their displacement energy ``sum_v ||S_i(v) - S_0(v)||^2`` (mm^2), plus the same for the target
    shapes ``T (N, V_T, 3)`` when given, so that the most overall facial deformation stays in the rig.
    Returns the neutral and the ``budget - 1`` highest-ranked shapes as ascending int64 indices
    (ties go to the lower index). ``1 <= budget <= N``.
    """
    S = _check_shapes(S, "S")
    N = S.shape[0]
    budget = checks.integer(budget, "budget", 1, N)
    energy = np.sum((S[1:] - S[:1]) ** 2, (1, 2))
    if T is not None:
        T = _check_shapes(T, "T", N)
        # Summed raw, not normalised: a character with larger motion counts more (our reading).
        energy = energy + np.sum((T[1:] - T[:1]) ** 2, (1, 2))
    keep = 1 + np.argsort(-energy, kind="stable")[:budget - 1]
    return np.sort(np.r_[0, keep]).astype(np.int64)
