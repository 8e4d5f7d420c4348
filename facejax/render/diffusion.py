"""Subsurface scattering of skin as heat diffusion on the mesh surface (d'Eon et al. 2007).

d'Eon, Luebke & Enderton 2007 ("Efficient Rendering of Human Skin"; used in thesis Sec. 5.3.3) model the
diffuse subsurface transport of skin as a blur of the irradiance with a per-channel sum of six
Gaussians ``G(v, r) = exp(-r² / 2v) / (2πv)`` (variances ``v_i`` in mm², RGB weights ``w_i``
summing to 1 per channel; :data:`DEON_SKIN_PROFILE`), with the albedo split into a pre- and a
post-scatter factor (``mix = 0.5``: ``sqrt(A)`` before and after)::

    E' = E ⊙ A^mix,    D = Σ_i w_i ⊙ Blur_{v_i}(E'),    out = A^(1 - mix) ⊙ D

``out`` is the diffuse radiosity leaving the skin (irradiance units); the exit radiance (d'Eon
et al. 2007) is ``out / π · (1 - F(n·v))``.

**On the surface, not in texture space.** The thesis blurs an irradiance *texture*, which needs
per-texel stretch maps to turn millimetres into texels, and leaks or breaks across UV seams. Here the
irradiance lives on the mesh vertices and each Gaussian is a heat-kernel step: a 2-D Gaussian of
variance ``v`` per axis is the heat kernel of ``u_t = Δu`` at time ``t = v / 2``. With the libigl
cotangent stiffness ``C = -cotmatrix`` (symmetric positive semi-definite) and the diagonal Voronoi
mass matrix ``M``, each sub-step is backward (implicit) Euler::

    (M + dt C) u_next = M u

It is unconditionally stable, needs no UVs, seams or stretch maps, works on any topology SynthFaceDB
(or a scan) produces, measures distance along the surface in millimetres, and conserves the
mass-weighted energy ``Σ M u`` exactly: the columns of ``C`` sum to zero, so
``1ᵀ M u_next = 1ᵀ (M + dt C) u_next = 1ᵀ M u``. The blurs are incremental,
``G(v_i) = G(v_{i-1}) ⊛ G(v_i - v_{i-1})``, each increment split into ``substeps`` equal implicit
steps. One step is a heavy-tailed kernel, ``(1 + dt k²)⁻¹`` in frequency; a few bring it close to the
Gaussian ``exp(-t k²)``. On a regular plane, one Gaussian applied to an impulse with 1 / 4 / 16 steps
has L1 error 0.42 / 0.14 / 0.04 against the analytic kernel, a shadow edge deviates from the erf
profile by at most 0.062 / 0.017 / 0.004, and the second moment is 2v in every case.

Gaussians whose standard deviation is well below the mesh's mean edge length
(``sqrt(v) < identity_below × mean edge``, default 0.25) act as the identity: such a kernel keeps
about 90% or more of a vertex's energy inside its own cell, and skipping it saves a factorisation
(the texture-space version likewise uses the unblurred ``E'`` for Gaussian 1). The blur chain then
starts at the first active Gaussian, so every active one still gets its full variance.

**Cost.** :func:`prepare` builds ``C`` and ``M`` and computes one sparse Cholesky factorisation
(CHOLMOD through :mod:`facejax.geometry.sparse`) per distinct time step, i.e. at most one per
Gaussian; :func:`apply` is then ``substeps`` triangular-solve pairs with 3 right-hand sides per active
Gaussian. Prepare once per mesh (pose): the operator depends on the geometry, not on the lighting.
Measured on a 50k-vertex SynthFaceDB face (mean edge 1.36 mm, so Gaussians 3-6 are active), 2 CPU
cores: prepare 1.5 s (0.34 s per factorisation), apply 0.10 s (0.40 s with ``substeps=16``).
All of this is host-side numpy / scipy (float64), not traced by JAX.

Caveat: obtuse triangles give negative cotangent weights, so the discrete scheme has no exact
maximum principle and the output can dip slightly below zero next to very sharp features. Isolated
unit impulses on SynthFaceDB faces (5k and 50k vertices) give minima of -0.5% of the input peak and
under 0.1% of the energy in negative values; shadow edges gave none. The output is not clamped,
because clamping would break the exact energy balance.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
from jaxtyping import Float, Int

from facejax.geometry import mesh as _mesh
from facejax.geometry import sparse as _sparse

__all__ = ["DiffusionProfile", "DEON_SKIN_PROFILE", "SkinDiffusion", "prepare", "apply", "diffuse"]


class DiffusionProfile(NamedTuple):
    """A sum-of-Gaussians diffusion profile: ``variances (K,)`` mm², strictly increasing and positive;
    ``weights (K, 3)`` non-negative RGB weights (each column sums to 1 for an energy-conserving profile)."""

    variances: Float[np.ndarray, "K"]
    weights: Float[np.ndarray, "K 3"]


# d'Eon et al. 2007, three-layer skin fit (their sum of six Gaussians).
DEON_SKIN_PROFILE = DiffusionProfile(
    variances=np.array([0.0064, 0.0484, 0.187, 0.567, 1.99, 7.41]),
    weights=np.array([[0.233, 0.455, 0.649],
                      [0.100, 0.336, 0.344],
                      [0.118, 0.198, 0.000],
                      [0.113, 0.007, 0.007],
                      [0.358, 0.004, 0.000],
                      [0.078, 0.000, 0.000]]),
)
for _a in DEON_SKIN_PROFILE:
    _a.setflags(write=False)   # a shared module constant: no caller may edit it in place


class SkinDiffusion(NamedTuple):
    """A mesh prepared for :func:`apply` (host data; build with :func:`prepare`).

    ``mass (V,)``: Voronoi vertex areas, mm². ``variances (K,)``: the profile's variances times
    ``scale``, mm². ``weights (K, 3)``. ``steps``: per Gaussian, ``None`` (identity, sub-resolution)
    or ``(factor, n)``: ``n`` implicit steps with the factor of ``M + dt C`` that take the blur from
    the previous active Gaussian to this one. ``mean_edge``: mean edge length, mm.
    """

    mass: Float[np.ndarray, "V"]
    variances: Float[np.ndarray, "K"]
    weights: Float[np.ndarray, "K 3"]
    steps: tuple
    mean_edge: float


def _check_profile(profile) -> tuple[np.ndarray, np.ndarray]:
    var = np.asarray(profile[0], np.float64)
    w = np.asarray(profile[1], np.float64)
    if var.ndim != 1 or len(var) == 0 or w.shape != (len(var), 3):
        raise ValueError(f"profile needs variances (K,) and weights (K, 3), got {var.shape} and {w.shape}")
    if not (np.all(np.isfinite(var)) and np.all(np.isfinite(w))):
        raise ValueError("profile variances and weights must be finite")
    if np.any(var <= 0) or np.any(np.diff(var) <= 0):
        raise ValueError(f"profile variances must be positive and strictly increasing, got {var.tolist()}")
    if np.any(w < 0):
        raise ValueError("profile weights must be non-negative")
    return var, w


def prepare(verts: Float[np.ndarray, "V 3"], faces: Int[np.ndarray, "F 3"],
            profile: DiffusionProfile = DEON_SKIN_PROFILE, substeps: int = 4, scale: float = 1.0, *,
            identity_below: float = 0.25) -> SkinDiffusion:
    """Prepare the surface diffusion operator of a mesh ``verts (V, 3)`` mm, ``faces (F, 3)``.

    ``profile``: variances (K,) mm² and weights (K, 3) (default :data:`DEON_SKIN_PROFILE`).
    ``substeps``: implicit Euler steps per Gaussian increment (>= 1). ``scale`` (> 0) multiplies
    every variance (thicker / thinner skin, or a unit change). A Gaussian with
    ``sqrt(scale · v) < identity_below · mean edge length`` is treated as the identity (set
    ``identity_below=0`` to blur every Gaussian). Every vertex must belong to a face.
    Raises ``ValueError`` for a degenerate mesh (via :func:`facejax.geometry.mesh.validate`) or
    bad parameters. Cost: one sparse factorisation per distinct time step.
    """
    mesh = _mesh.validate(np.asarray(verts, np.float64), faces)
    v, f = np.asarray(mesh.verts, np.float64), mesh.faces
    var, w = _check_profile(profile)
    if not (isinstance(substeps, (int, np.integer)) and substeps >= 1):
        raise ValueError(f"substeps must be an integer >= 1, got {substeps!r}")
    if not (np.isfinite(scale) and scale > 0):
        raise ValueError(f"scale must be a finite positive number, got {scale!r}")
    if not (np.isfinite(identity_below) and identity_below >= 0):
        raise ValueError(f"identity_below must be finite and >= 0, got {identity_below!r}")
    used = np.zeros(len(v), bool)
    used[f.ravel()] = True
    if not used.all():
        raise ValueError(f"vertex {int(np.argmin(used))} is not used by any face; remove unreferenced vertices")

    stiffness = -_mesh.cotangent_laplacian(v, f)   # C, PSD; rows and columns sum to zero
    mass = _mesh.mass_matrix(v, f, "voronoi")
    e = _mesh.edges(f)
    mean_edge = float(np.linalg.norm(v[e[:, 0]] - v[e[:, 1]], axis=1).mean())

    var = var * scale
    factors: dict[float, _sparse.Factor] = {}   # one factorisation per distinct dt
    steps, t_prev = [], 0.0
    for vi in var:
        if np.sqrt(vi) < identity_below * mean_edge:
            steps.append(None)
            continue
        dt = (vi / 2.0 - t_prev) / substeps   # heat time t = v / 2 for a 2-D Gaussian of variance v
        if dt not in factors:
            factors[dt] = _sparse.factorize((mass + dt * stiffness).tocsr(), check=False)
        steps.append((factors[dt], int(substeps)))
        t_prev = vi / 2.0
    return SkinDiffusion(mass=np.asarray(mass.diagonal()), variances=var, weights=w, steps=tuple(steps),
                         mean_edge=mean_edge)


def _check_rgb(name: str, x, n: int, upper: float | None) -> np.ndarray:
    a = np.asarray(x, np.float64)
    if a.shape != (n, 3):
        raise ValueError(f"{name} must have shape ({n}, 3), got {a.shape}")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{name} has non-finite values (NaN or inf) at vertex {int(np.argmin(np.isfinite(a).all(1)))}")
    if np.any(a < 0) or (upper is not None and np.any(a > upper)):
        rng = "[0, inf)" if upper is None else f"[0, {upper}]"
        raise ValueError(f"{name} must lie in {rng}, found values in [{a.min():.4g}, {a.max():.4g}]")
    return a


def apply(prepared: SkinDiffusion, irradiance: Float[np.ndarray, "V 3"],
          albedo: Float[np.ndarray, "V 3"] | None = None, mix: float = 0.5) -> Float[np.ndarray, "V 3"]:
    """Diffuse radiosity (V, 3) float64 leaving the skin, from per-vertex ``irradiance (V, 3)``.

    ``irradiance``: linear RGB, finite, >= 0. ``albedo``: (V, 3) in [0, 1], or None for 1 (pure
    blur). ``mix`` in [0, 1]: the share of the albedo applied before scattering
    (``E' = E ⊙ A^mix``, ``out = A^(1-mix) ⊙ Σ_i w_i ⊙ Blur_{v_i}(E')``). With a constant albedo,
    ``Σ M out = Σ M E A`` exactly (up to the solver's round-off) for a profile whose weights sum to 1.
    """
    if not isinstance(prepared, SkinDiffusion):
        raise ValueError(f"apply needs a SkinDiffusion from prepare, got {type(prepared).__name__}")
    n = len(prepared.mass)
    e = _check_rgb("irradiance", irradiance, n, None)
    a = None if albedo is None else _check_rgb("albedo", albedo, n, 1.0)
    if not (np.isfinite(mix) and 0.0 <= mix <= 1.0):
        raise ValueError(f"mix must lie in [0, 1], got {mix!r}")

    u = e if a is None else e * a ** mix
    out = np.zeros_like(u)
    m = prepared.mass[:, None]
    for w_i, step in zip(prepared.weights, prepared.steps):
        if step is not None:
            factor, n_steps = step
            for _ in range(n_steps):
                u = _sparse.solve_host(factor, m * u)   # (M + dt C) u_next = M u
        out += w_i * u
    return out if a is None else out * a ** (1.0 - mix)


def diffuse(verts: Float[np.ndarray, "V 3"], faces: Int[np.ndarray, "F 3"], irradiance: Float[np.ndarray, "V 3"],
            albedo: Float[np.ndarray, "V 3"] | None = None, *, mix: float = 0.5,
            profile: DiffusionProfile = DEON_SKIN_PROFILE, substeps: int = 4, scale: float = 1.0,
            identity_below: float = 0.25) -> Float[np.ndarray, "V 3"]:
    """One-shot :func:`prepare` + :func:`apply`; see both for shapes, units and checks."""
    prepared = prepare(verts, faces, profile, substeps, scale, identity_below=identity_below)
    return apply(prepared, irradiance, albedo, mix)
