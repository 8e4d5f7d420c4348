"""Fitting the SDFM to geometry by optimising its codes (thesis Sec. 3.2.3, Fig. 3.5c).

Three entry points, all geometry-only (the albedo channels of an XYZRGB model are decoded but not
fitted):

* :func:`fit_codes` - a mesh in the model's topology (a registered scan or a tracked frame, (V, 3) mm):
  Adam on the identity and/or expression code, minimising the mean squared vertex distance plus an
  optional N(0, I) prior on the codes.
* :func:`optimize_expression_code` - the thesis's "optimum found in expression latent space": the
  identity code is held fixed and only z_exp moves, starting from the code of the fitted blendweights.
* :func:`fit_scan` - a raw scan (an unordered point cloud, mm, in any rigid pose): ICP-style
  alternation of closest-point matches, a rigid alignment of the scan onto the model (Kabsch) and
  :func:`fit_codes` on the matched points.

Optimisation runs in one jitted ``lax.scan`` per call; the loss is in the model's normalised units
(mm / sigma_geo), so learning rates transfer between datasets.
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax
import scipy.spatial
from jaxtyping import Array, Float

from facejax import checks
from facejax.geometry import rigid
from facejax.models import sdfm

__all__ = ["CodeFit", "fit_codes", "optimize_expression_code", "ScanFit", "fit_scan"]


class CodeFit(NamedTuple):
    """``z_id`` (n_id,), ``z_exp`` (n_exp,); ``vertices`` (V, 3) mm and ``albedo`` (V, 3) or None decoded from
    them; ``error_mm`` (steps + 1,) the weighted mean vertex distance (mm) before each step and after the
    last."""
    z_id: Array
    z_exp: Array
    vertices: Array
    albedo: Array | None
    error_mm: Array


@functools.partial(jax.jit, static_argnames=("cfg", "steps", "fit_identity", "fit_expression"))
def _adam_fit(params, cfg, mean, sigma, target, w, z_id, z_exp, lr, prior, *, steps, fit_identity, fit_expression):
    opt = optax.adam(lr)
    free = {"id": z_id if fit_identity else None, "exp": z_exp if fit_expression else None}
    free = {k: v for k, v in free.items() if v is not None}
    goal = (target - mean) / sigma

    def codes(f):
        return f.get("id", z_id), f.get("exp", z_exp)

    def objective(f):
        zi, ze = codes(f)
        d = sdfm.decode(params, cfg, zi, ze)[..., :3]
        sq = jnp.sum((d - goal) ** 2, -1)
        err_mm = sigma * jnp.sum(w * jnp.sqrt(sq + 1e-12)) / jnp.sum(w)
        reg = sum(jnp.sum(v ** 2) for v in f.values())
        return jnp.sum(w * sq) / jnp.sum(w) + prior * reg, err_mm

    def step(carry, _):
        f, s = carry
        (_, err), g = jax.value_and_grad(objective, has_aux=True)(f)
        upd, s = opt.update(g, s, f)
        return (optax.apply_updates(f, upd), s), err

    (free, _), errs = jax.lax.scan(step, (free, opt.init(free)), None, length=steps)
    last = objective(free)[1]
    zi, ze = codes(free)
    return zi, ze, jnp.concatenate([errs, last[None]])


def _check_target(params, cfg, norm, target, name="target"):
    V = sdfm.n_vertices(params, cfg)
    target = np.asarray(target, np.float64)
    if target.shape != (V, 3):
        raise ValueError(f"{name} must be ({V}, 3) mm in the model's topology, got shape {target.shape}")
    if not np.all(np.isfinite(target)):
        raise ValueError(f"{name} contains NaN or inf")
    if norm.mean_neutral.shape != (V, 3):
        raise ValueError(f"the normaliser has {norm.mean_neutral.shape[0]} vertices but the model has {V}")
    return jnp.asarray(target, jnp.float32)


def fit_codes(params: dict, cfg: sdfm.Config, norm: sdfm.Normaliser, target: Float[Array, "V 3"], *,
              z_id: Float[Array, "n_id"] | None = None, b_init: Float[Array, "nb"] | None = None,
              z_exp: Float[Array, "n_exp"] | None = None, fit_identity: bool = True, fit_expression: bool = True,
              weights: Float[Array, "V"] | None = None, steps: int = 500, lr: float = 1e-2,
              prior: float = 0.0) -> CodeFit:
    """Optimise the codes so that the decoded geometry matches ``target`` (V, 3) mm.

    Starting point: ``z_id`` (default the prior mean 0) and ``z_exp`` (default mu_exp of ``b_init``, itself
    defaulting to the neutral e_0). ``weights`` (V,) >= 0 weight the vertices (0 = ignore: holes, a face
    mask). Minimises mean_w |decode - target|^2 / sigma_geo^2 + prior (|z_id|^2 + |z_exp|^2) over the free
    codes with ``steps`` Adam steps at ``lr``.
    """
    target = _check_target(params, cfg, norm, target)
    if steps < 0 or not lr > 0 or prior < 0:
        raise ValueError(f"need steps >= 0, lr > 0 and prior >= 0, got {steps}, {lr}, {prior}")
    if not (fit_identity or fit_expression):
        raise ValueError("nothing to fit: fit_identity and fit_expression are both False")
    V = target.shape[0]
    w = jnp.ones(V) if weights is None else jnp.asarray(weights, jnp.float32)
    if w.shape != (V,) or not bool(jnp.all(jnp.isfinite(w))) or bool(jnp.any(w < 0)) or not float(w.sum()) > 0:
        raise ValueError(f"weights must be ({V},), finite, >= 0 and not all 0")
    zi = jnp.zeros(cfg.n_id) if z_id is None else checks.last_axis(z_id, "z_id", cfg.n_id)
    if z_exp is None:
        b0 = jnp.eye(cfg.n_blend)[0] if b_init is None else b_init
        z_exp = sdfm.encode_expression(params, cfg, b0)[0]
    ze = checks.last_axis(z_exp, "z_exp", cfg.n_exp)
    zi, ze, errs = _adam_fit(params, cfg, jnp.asarray(norm.mean_neutral), float(norm.sigma_geo), target, w, zi, ze,
                             float(lr), float(prior), steps=int(steps), fit_identity=fit_identity,
                             fit_expression=fit_expression)
    verts, alb = sdfm.from_displacements(norm, sdfm.decode(params, cfg, zi, ze))
    return CodeFit(zi, ze, verts, alb, errs)


def optimize_expression_code(params: dict, cfg: sdfm.Config, norm: sdfm.Normaliser, target: Float[Array, "V 3"],
                             z_id: Float[Array, "n_id"], init_b: Float[Array, "nb"], *, steps: int = 500,
                             lr: float = 1e-2, weights=None) -> CodeFit:
    """Best expression code for ``target`` (V, 3) mm at a fixed identity ``z_id``, starting from
    mu_exp(``init_b``) (thesis Fig. 3.5c: beyond what the fitted blendweights reach)."""
    return fit_codes(params, cfg, norm, target, z_id=z_id, b_init=init_b, fit_identity=False, steps=steps,
                     lr=lr, weights=weights)


class ScanFit(NamedTuple):
    """:func:`fit_scan` result: ``fit`` the last :class:`CodeFit` (model frame); ``R`` (3, 3), ``t`` (3,)
    map the model frame onto the scan (``rigid.apply(R, t, fit.vertices)`` lies on the scan);
    ``error_mm`` (n_outer,) mean distance of matched pairs after each round."""
    fit: CodeFit
    R: np.ndarray
    t: np.ndarray
    error_mm: np.ndarray


def fit_scan(params: dict, cfg: sdfm.Config, norm: sdfm.Normaliser, points: Float[Array, "P 3"], *,
             n_outer: int = 8, steps: int = 100, lr: float = 1e-2, max_distance_mm: float = 10.0,
             prior: float = 1e-3, rigid_init: tuple | None = None) -> ScanFit:
    """Fit identity and expression codes (and a rigid pose) to an unregistered scan ``points`` (P, 3) mm.

    Each of ``n_outer`` rounds: match every model vertex to its closest scan point (pairs farther than
    ``max_distance_mm`` get weight 0: holes, outliers), rigidly align the scan to the model on the
    matches (Kabsch), then run :func:`fit_codes` for ``steps`` steps on the matched points, warm-started
    from the previous round. ``rigid_init`` (R, t) maps the model frame onto the scan (default identity:
    the scan is already roughly in the canonical frame).
    """
    pts = np.asarray(points, np.float64)
    if pts.ndim != 2 or pts.shape[1] != 3 or pts.shape[0] < 3:
        raise ValueError(f"points must be (P >= 3, 3) mm, got shape {pts.shape}")
    if not np.all(np.isfinite(pts)):
        raise ValueError("points contains NaN or inf")
    if n_outer <= 0 or not max_distance_mm > 0:
        raise ValueError(f"need n_outer > 0 and max_distance_mm > 0, got {n_outer}, {max_distance_mm}")
    R, t = (np.eye(3), np.zeros(3)) if rigid_init is None else (np.asarray(rigid_init[0], np.float64),
                                                                  np.asarray(rigid_init[1], np.float64))
    tree = scipy.spatial.cKDTree(pts)
    verts = np.asarray(norm.mean_neutral, np.float64)
    zi, ze, fit, errs = None, None, None, []
    for _ in range(n_outer):
        dist, idx = tree.query(np.asarray(rigid.apply(R, t, verts)))
        w = (dist < max_distance_mm).astype(np.float64)
        if w.sum() < 3:
            raise ValueError(f"fewer than 3 model vertices lie within {max_distance_mm} mm of the scan; "
                             "pass rigid_init to place the model near it")
        # Scan -> model rigid map on the matches, then express the matched points in the model frame.
        Rs, ts = (np.asarray(a, np.float64) for a in rigid.kabsch(pts[idx], verts, w))
        matched = np.asarray(rigid.apply(Rs, ts, pts[idx]), np.float64)
        R, t = rigid.invert(Rs, ts)
        R, t = np.asarray(R, np.float64), np.asarray(t, np.float64)
        fit = fit_codes(params, cfg, norm, matched, z_id=zi, z_exp=ze, weights=w, steps=steps, lr=lr, prior=prior)
        zi, ze = fit.z_id, fit.z_exp
        verts = np.asarray(fit.vertices, np.float64)
        errs.append(float(np.sum(w * np.linalg.norm(verts - matched, axis=-1)) / w.sum()))
    return ScanFit(fit, R, t, np.array(errs))
