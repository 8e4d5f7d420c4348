"""Geometry fits two ways (issue 22): the optimistix problems of :mod:`facejax.geometry.problems` and
:mod:`facejax.retarget.problems` vs the hand-written fast paths, in one process, on the same inputs.

Every row times the optimistix path (``median_s``) against the fast path (``peer``), ratio =
optimistix / fast, and gives ``iterations`` (optimistix's ``num_steps``; the fast path's own count,
or ``"closed form"``), the solutions' difference (``max_abs_mm``: largest position difference;
for blendshapes also ``max_weight_diff``, for the retargeting fits see below) and ``verdict``:
``"within 1.5x"`` when ratio <= 1.5 (the issue's rule: the optimistix path then becomes the only
one), else ``"fast path stays"``.
``first_call_s``: each path's first, untimed call (compilation included), whose result is compared.

Cases (SynthFaceDB, float64 throughout; the geometry fits on one identity's neutral and smile, 68
landmark vertices):

* ``rigid`` / ``similarity``: ``jit(solve_rigid)`` vs ``jit(kabsch)`` / ``jit(umeyama)``, from the
  neutral to the smile turned 0.4 rad, moved (and for similarity scaled 1.1) with 0.5 mm noise, on
  the 68 landmarks and on the whole mesh (10k, 50k points);
* ``blendshapes``: ``jit(solve_blendshapes)`` vs ``jit(fit_to_landmarks)``, 53 shapes (ICT's count:
  smile and jaw-open deltas plus 51 synthetic smooth bumps, as the tests' model), weights in [0, 1]
  with most on the lower bound, reg = 0.01 L, 68 noisy landmarks, 10k-vertex mesh (the fast path's ``tol``
  tightened from its default: see :func:`blendshape_cases`);
* ``laplacian_soft`` / ``laplacian_hard``: Laplacian deformation pulling the 68 landmark vertices to
  the smile (soft handles, weight 100, Laplacian weight 100, registration stage 2's), ``_hard`` with
  the mesh rim as hard handles; ``solve_laplacian`` vs ``laplacian.apply`` / ``deform``;
* ``icp_point_to_point`` / ``icp_point_to_plane``: one non-rigid ICP step towards the smile (0.3 mm
  noise, 10% of the matches rejected, landmarks); ``solve_icp_step`` vs ``icp.nonrigid_step``;
* ``patch_fit`` / ``alm``: the retargeting fits of :mod:`facejax.retarget.problems` on what
  :func:`facejax.retarget.pipeline.prepare` builds for two SynthFaceDB identities (rigs of the first
  20 expressions and patches grown by 6 rings, as ``benchmarks/retargeting.py``), the models cast to
  float64; the frame: the source's ``frown`` (not in the rig) turned 0.4 rad and moved, with 0.1 mm
  noise; the 50k grid with 100 patches (``--quick``: 5k; 400 patches, the retargeting benchmark's,
  cost too much: see :data:`RETARGET`). ``patch_fit``: ``jit(solve_patch_fit)`` vs
  ``jit(patch_fit.fit_frame)`` with its default 5 rounds (see :func:`patch_fit_cases`),
  ``max_coeff_diff``: the coefficients' difference, ``max_abs_mm``: the fitted patches'
  ``R X_p + t``. ``alm``: ``jit(solve_alm)`` vs ``jit(alm.fit_alm)`` on the patch targets the pipeline
  makes of that frame (patch fit, transfer, target patches), the fast path stopped by the thesis rule
  alone at a relative decrease of 1e-10 (see :func:`alm_cases`); ``energy`` of both,
  ``energy_rel_gap`` (fast minus optimistix, relative), ``max_abs_mm`` of the patches and
  ``max_stitched_mm`` of the stitched meshes.

The sparse fits come in two modes (``sizes["mode"]``). ``cached``: the solve with a prepared system,
both jitted, with the one-off setup timed apart (once) in ``setup`` (optimistix: ``laplacian_system``
/ ``icp_system``; fast: ``laplacian.prepare`` / the factorisation ``nonrigid_step`` does); the ICP
fast path has no cached form of its own, so its cached solve is the one CHOLMOD solve
``nonrigid_step`` ends with. ``fresh``: the one-shot call from raw inputs, as a caller with a new
matrix pays it (for the optimistix path that includes compiling its solve again: the factor is a
static argument of the jitted solve). ``--quick``: the smallest sizes, and the cached mode only (the
fresh rows, compiling on every call, would double its time).

A new fit is one more case builder in :data:`CASES`: a function ``(quick) -> iterable of Case``.
"""

from __future__ import annotations

import functools
import os
import time
from typing import Any, Callable, Iterable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx

from benchmarks import _harness

NAME = "geometry_problems"
POINTS, QUICK_POINTS = [68, 10_000, 50_000], [68]
MESHES, QUICK_MESHES = [10_000, 50_000], [10_000]
N_SHAPES = 53
RULE = 1.5          # issue 22: within 1.5x of the fast path, the optimistix path becomes the only one
# the solvers' float64 default (problems._tolerances), recorded for the benchmark's test
RTOL = ATOL = 1e-8
FAST_TOL = 1e-8     # fit_to_landmarks' stopping tolerance (mm of RMS change), see blendshape_cases
# (grid, patches) of the retargeting fits (benchmarks/retargeting: 95k, 400); at 50k, 400 patches make one
# optimistix ALM solve about a minute on 2 (busy) cores and the ALM case 5 minutes; 100 patches: 18 s, 2.3 minutes
RETARGET, QUICK_RETARGET = ("50k", 100), ("5k", 100)
PATCH_ROUNDS = 5                                       # fit_frame's default rounds, see patch_fit_cases
ALM_FAST_RTOL, ALM_FAST_MAX_ITERS = 1e-10, 500         # fit_alm's stopping rule, see alm_cases


class Path(NamedTuple):
    """One way to solve a case. ``setup()`` (None: nothing to prepare) is the one-off work, e.g. a
    factorisation and the jitted solve around it, timed apart and once, as it is one-off;
    ``run(prepared)``, timed, is the solve that reuses what it returned."""
    name: str
    run: Callable[[Any], Any]
    setup: Callable[[], Any] | None = None


class Case(NamedTuple):
    """A fit on one input: the optimistix and fast paths, and ``compare(opt_result, fast_result)``
    giving the row's ``iterations`` and solution differences; ``scale_mm``: the size the positions'
    error scales with (a rigid fit's lever arm, a mesh's extent), for tolerances."""
    name: str
    sizes: dict
    optimistix: Path
    fast: Path
    compare: Callable[[Any, Any], dict]
    scale_mm: float


# --------------------------------------------------------------------------------------------- data

@functools.lru_cache(maxsize=2)
def face(n_vertices: int):
    """(faces (F, 3), neutral, smile, jaw_open (V, 3) float64 mm, landmark vertices (68,)) of one
    SynthFaceDB identity on the grid of about ``n_vertices``; cached: the cases share it."""
    from facejax.data import synthfaces as sf
    from facejax.data.synthfaces.landmarks import landmark_uv

    top = sf.topology.grid_for(n_vertices)
    ident = jax.tree.map(lambda a: a[None], sf.sample_identity(jax.random.PRNGKey(0)))
    b = jnp.stack([jnp.zeros(sf.N_EXPRESSIONS), sf.one_hot("smile"), sf.one_hot("jaw_open")])
    neutral, smile, jaw = np.asarray(sf.faces_for(ident, top.uv, b)[0], np.float64)
    lm_uv = np.asarray(landmark_uv("ibug68"))
    idx = np.argmin(((top.uv[None] - lm_uv[:, None]) ** 2).sum(-1), axis=1)     # nearest in UV, as registration
    return np.asarray(top.faces), neutral, smile, jaw, idx


def pose(seed: int):
    """A rotation of 0.4 rad about a random axis and a translation (mm), float64."""
    from facejax.geometry import rigid

    rng = np.random.default_rng(seed)
    axis = rng.normal(size=3)
    return np.asarray(rigid.rotvec_to_matrix(jnp.asarray(0.4 * axis / np.linalg.norm(axis)))), rng.uniform(-20, 20, 3)


def max_abs(a, b) -> float:
    return float(np.abs(np.asarray(a) - np.asarray(b)).max())


def synthetic_shapes(neutral, seed: int = 0, n_bumps: int = N_SHAPES - 2):
    """``n_bumps`` smooth localised deltas (B, V, 3): Gaussian falloff (20 mm) around random vertices,
    an 8 mm peak in a random direction (as tests/geometry/test_problems.synth_model)."""
    rng = np.random.default_rng(seed)
    centres = neutral[rng.integers(len(neutral), size=n_bumps)]
    fall = np.exp(-((neutral[None] - centres[:, None]) ** 2).sum(-1) / (2 * 20.0 ** 2))
    d = rng.normal(size=(n_bumps, 3))
    return 8.0 * fall[..., None] * (d / np.linalg.norm(d, axis=1, keepdims=True))[:, None]


def as64(tree):
    """A pytree's float leaves in float64 (index and mask arrays kept)."""
    return jax.tree.map(lambda a: a.astype(jnp.float64) if jnp.issubdtype(a.dtype, jnp.floating) else a, tree)


class Retarget(NamedTuple):
    """The retargeting fits' inputs, float64: the ``source`` / ``target`` patch models, the patch-fit
    ``system``, the target's ``alm`` and one source ``frame (V, 3)`` mm."""
    source: Any
    target: Any
    system: Any
    alm: Any
    frame: np.ndarray


@functools.lru_cache(maxsize=1)
def retarget_setup(resolution: str, n_patches: int) -> Retarget:
    """:func:`facejax.retarget.pipeline.prepare` for two SynthFaceDB identities as in
    ``benchmarks/retargeting.py`` (rigs of the first N_RIG expressions, 6 overlap rings), its models
    cast to float64, and a source frame of an expression the rig lacks; cached: both retargeting
    cases share it."""
    from benchmarks.retargeting import N_RIG
    from facejax.data import synthfaces as sf
    from facejax.retarget import patch_fit as pf
    from facejax.retarget import pipeline
    from facejax.synth.regions import skull_mesh

    top = sf.topology.grid_for(resolution)
    ids = sf.sample_identities(jax.random.PRNGKey(0), 2)
    b = jnp.concatenate([jnp.eye(sf.N_EXPRESSIONS)[:N_RIG], sf.one_hot("frown")[None]])     # frown: index 22
    shapes = np.asarray(sf.faces_for(ids, top.uv, b), np.float32)                           # (2, N_RIG + 1, V, 3)
    skull = skull_mesh(jax.tree.map(lambda a: a[1], ids), top)
    rt = pipeline.prepare(shapes[0, :N_RIG], shapes[1, :N_RIG], top.faces, skull=skull, uv=top.uv,
                          n_patches=n_patches, overlap_rings=6)
    # prepare's system again in float64 (same gamma and weights): its precomputed solves then carry no
    # float32 rounding, so fit_frame converges to the float64 minimiser (see prepare_fit)
    lam_fit, lam_reg, lam_o = (float(x) for x in rt.system.lam)
    system = pf.prepare_fit(rt.source, rt.system.gamma, lam_fit=lam_fit, lam_reg=lam_reg, lam_o=lam_o,
                            dtype=jnp.float64)
    R, t = pose(3)
    noise = np.random.default_rng(3).normal(0, 0.1, shapes.shape[2:])       # as benchmarks/retargeting
    frame = shapes[0, N_RIG].astype(np.float64) @ R.T + t + noise
    return Retarget(as64(rt.source), as64(rt.target), system, as64(rt.alm), frame)


# ---------------------------------------------------------------------------------------- cases

def rigid_cases(quick: bool) -> Iterable[Case]:
    from facejax.geometry import problems as P
    from facejax.geometry import rigid

    for n in QUICK_POINTS if quick else POINTS:
        _, neutral, smile, _, idx = face(max(n, MESHES[0]))
        pick = idx if n == len(idx) else slice(None)
        rng = np.random.default_rng(n)
        R, t = pose(n)
        src = jnp.asarray(neutral[pick])
        scale_mm = float(np.linalg.norm(neutral[pick] - neutral[pick].mean(0), axis=1).max())   # lever arm
        for with_scale, closed in ((False, rigid.kabsch), (True, rigid.umeyama)):
            dst = jnp.asarray((1.1 if with_scale else 1.0) * smile[pick] @ R.T + t + rng.normal(0, 0.5, src.shape))
            opt = jax.jit(functools.partial(P.solve_rigid, with_scale=with_scale))
            fast = jax.jit(closed)

            def compare(o, f, with_scale=with_scale, src=src):
                s_f, R_f, t_f = f if with_scale else (1.0, *f)
                return {"iterations": {"optimistix": int(o.steps), "fast": "closed form"},
                        "converged": bool(o.converged),
                        "max_abs_mm": max_abs(o.s * src @ o.R.T + o.t, s_f * src @ R_f.T + t_f)}

            yield Case("similarity" if with_scale else "rigid", {"points": src.shape[0]},
                       Path("solve_rigid", lambda _, o=opt, d=dst: o(src, d)),
                       Path(closed.__name__, lambda _, f=fast, d=dst: f(src, d)), compare, scale_mm)


def blendshape_cases(quick: bool) -> Iterable[Case]:
    from facejax.geometry import blendshapes as bs
    from facejax.geometry import problems as P

    _, neutral, smile, jaw, idx = face(MESHES[0])
    deltas = np.concatenate([np.stack([smile - neutral, jaw - neutral]), synthetic_shapes(neutral)])
    rng = np.random.default_rng(1)
    w = np.where(rng.random(N_SHAPES) < 0.2, rng.uniform(0.2, 0.9, N_SHAPES), 0.0)    # most on the bound
    R, t = pose(1)
    target = jnp.asarray((neutral + np.tensordot(w, deltas, 1))[idx] @ R.T + t + rng.normal(0, 0.5, (len(idx), 3)))
    reg = 0.01 * len(idx)                        # fit_to_landmarks' suggestion for real data
    model = (jnp.asarray(neutral), jnp.asarray(deltas), jnp.asarray(idx))
    opt = jax.jit(lambda tg: P.solve_blendshapes(tg, *model, reg=reg))
    # tol: stop once the RMS changes by < 1e-8 mm (the default 1e-6 stops a round earlier here, with the
    # weights ~5e-7 off), so that both paths reach the optimum to about the optimistix tolerance
    fast = jax.jit(lambda tg: bs.fit_to_landmarks(tg, *model, reg=reg, tol=FAST_TOL))

    def compare(o, f):
        return {"iterations": {"optimistix": int(o.steps), "fast": int(f.steps)}, "converged": bool(o.converged),
                "max_abs_mm": max_abs(o.mesh, f.mesh), "max_weight_diff": max_abs(o.w, f.w),
                "weights_on_bound": int(np.sum(np.asarray(o.w) == 0))}

    yield Case("blendshapes", {"landmarks": len(idx), "shapes": N_SHAPES, "vertices": len(neutral),
                               "fast_tol": FAST_TOL},
               Path("solve_blendshapes", lambda _: opt(target)), Path("fit_to_landmarks", lambda _: fast(target)),
               compare, float(np.abs(neutral).max()))


def linear_compare(o, f) -> dict:
    return {"iterations": {"optimistix": int(o.steps), "fast": 1}, "converged": bool(o.converged),
            "max_abs_mm": max_abs(o.verts, f)}


def laplacian_cases(quick: bool) -> Iterable[Case]:
    from facejax.geometry import laplacian as lp
    from facejax.geometry import mesh
    from facejax.geometry import problems as P

    for n in QUICK_MESHES if quick else MESHES:
        faces, neutral, smile, _, idx = face(n)
        ref = jnp.asarray(neutral)
        for kind in ("soft", "hard"):
            rim = mesh.boundary_vertices(faces) if kind == "hard" else None
            kw = dict(handles=idx, handle_weight=100.0, laplacian_weight=100.0, hard_handles=rim)
            targets = {"handle_targets": jnp.asarray(smile[idx])}
            if rim is not None:
                targets["hard_targets"] = jnp.asarray(neutral[rim])
            sizes = {"vertices": len(neutral), "handles": len(idx), "hard": 0 if rim is None else len(rim)}
            scale = float(np.abs(neutral).max())
            run = lambda solve, tg=targets: solve(ref, **tg)
            yield Case(f"laplacian_{kind}", {**sizes, "mode": "cached"},
                       Path("solve_laplacian", run, lambda kw=kw: jax.jit(functools.partial(
                           P.solve_laplacian, P.laplacian_system(neutral, faces, **kw)))),
                       Path("laplacian.apply", run, lambda kw=kw: jax.jit(functools.partial(
                           lp.apply, lp.prepare(neutral, faces, **kw)))),
                       linear_compare, scale)
            if quick:
                continue
            yield Case(f"laplacian_{kind}", {**sizes, "mode": "fresh"},
                       Path("laplacian_system+solve_laplacian", lambda _, kw=kw, tg=targets: P.solve_laplacian(
                           P.laplacian_system(neutral, faces, **kw), ref, **tg)),
                       Path("laplacian.deform", lambda _, kw=kw, tg=targets: lp.deform(
                           neutral, faces, reference=ref, **kw, **tg)),
                       linear_compare, scale)


def icp_solve(system):
    """jit((y0, points, reference, landmark_targets) -> LinearFit): a prepared ICP step by the
    residual route, as the tests call it (``solve_icp_step`` builds its system: no cached form)."""
    from facejax.geometry import problems as P

    solver, adjoint = P.icp_solver(system), P.icp_adjoint(system)

    @jax.jit
    def run(y0, points, reference, landmark_targets):
        tg = P.icp_targets(system, points, reference, landmark_targets=landmark_targets)
        sol = optx.least_squares(P.icp_residuals, solver, y0, args=(system.operators, tg), adjoint=adjoint,
                                 throw=False)
        return P.LinearFit(sol.value, sol.stats["num_steps"], sol.result == optx.RESULTS.successful)
    return run


def normal_rhs(system, targets) -> np.ndarray:
    """``b`` of an ICP step's normal equations ``A y = b``: ``J^T (-r(0))``, minus the gradient of
    ``|r(y)|^2 / 2`` at y = 0 (the residuals are linear); raveled for point-to-plane, the factor's layout."""
    from facejax.geometry import problems as P

    def energy(y):
        return 0.5 * sum(jnp.sum(r * r) for r in P.icp_residuals(y, (system.operators, targets)).values())

    b = -np.asarray(jax.grad(energy)(jnp.zeros((system.n_verts, 3))))
    return b.reshape(-1) if system.operators.normals is not None else b


def icp_cases(quick: bool) -> Iterable[Case]:
    from facejax.geometry import icp, laplacian as lp, mesh, sparse
    from facejax.geometry import problems as P

    for n in QUICK_MESHES if quick else MESHES:
        faces, neutral, smile, _, idx = face(n)
        rng = np.random.default_rng(2)
        V = len(neutral)
        normals = np.array(mesh.vertex_normals(smile, faces), np.float64)
        normals /= np.linalg.norm(normals, axis=1, keepdims=True)
        matches = icp.Matches(smile + rng.normal(0, 0.3, smile.shape), normals,
                              rng.uniform(0.5, 1.0, V) * (rng.random(V) > 0.1), np.zeros(V))
        L = lp.row_normalized_laplacian(neutral, faces)
        kw = dict(w_icp=1.0, w_laplacian=10.0, landmarks=idx, w_landmarks=10.0)
        X, lm = neutral, smile[idx]
        data = tuple(jnp.asarray(a) for a in (X, matches.points, X, lm))
        for plane in (False, True):
            # nonrigid_step ends with solve_host(factorize(A), b): its cached part is that one host solve,
            # with the matrix A and right-hand side b of this step
            system = P.icp_system(matches, L, point_to_plane=plane, factor_method="jax", **kw)   # no host factor
            A, b = system.factor.matrix, normal_rhs(system, P.icp_targets(system, matches.points, X,
                                                                            landmark_targets=lm))
            del system
            name = "icp_point_to_plane" if plane else "icp_point_to_point"
            sizes = {"vertices": V, "unknowns": 3 * V if plane else V}
            scale = float(np.abs(smile).max())
            yield Case(name, {**sizes, "mode": "cached"},
                       Path("icp_system+least_squares", lambda solve: solve(*data),
                            lambda p=plane: icp_solve(P.icp_system(matches, L, point_to_plane=p, **kw))),
                       Path("nonrigid_step's solve_host", lambda f, b=b: sparse.solve_host(f, b).reshape(V, 3),
                            lambda A=A: sparse.factorize(A, check=False)),
                       linear_compare, scale)
            if quick:
                continue
            step = dict(landmark_targets=lm, point_to_plane=plane, **kw)
            yield Case(name, {**sizes, "mode": "fresh"},
                       Path("solve_icp_step", lambda _, s=step: P.solve_icp_step(X, matches, L, X, **s)),
                       Path("nonrigid_step", lambda _, s=step: icp.nonrigid_step(X, matches, L, X, **s)),
                       linear_compare, scale)


def patch_fit_cases(quick: bool) -> Iterable[Case]:
    from facejax.retarget import patch_fit as pf
    from facejax.retarget import problems as RP

    d = retarget_setup(*(QUICK_RETARGET if quick else RETARGET))
    model, system, X = d.source, d.system, jnp.asarray(d.frame)
    opt = jax.jit(RP.solve_patch_fit)
    # fit_frame's default rounds, as the pipeline runs it: its joint rounds contract the error ~1e-3-fold
    # each, so 5 reach float64 rounding (on the --quick case 3 leave 3e-10 in the coefficients, 5 7e-13)
    fast = jax.jit(functools.partial(pf.fit_frame, n_alt=PATCH_ROUNDS))
    mask = np.asarray(model.layout.mask)[..., None]

    def patches(fit):                           # the fitted patches R X_p + t (P, K, 3), 0 on padding
        Z = np.asarray(pf.evaluate_patches(model, system.gamma * fit.alpha))
        return (Z @ np.asarray(fit.R).T + np.asarray(fit.t)) * mask

    def compare(o, f):
        return {"iterations": {"optimistix": int(o.steps), "fast": PATCH_ROUNDS}, "converged": bool(o.converged),
                "max_abs_mm": max_abs(patches(o), patches(f)), "max_coeff_diff": max_abs(o.alpha, f.alpha),
                "max_abs_coeff": float(np.abs(np.asarray(o.alpha)).max())}

    # what a position error scales with: the rotation's lever arm, twice (in R X_p and in t = c - R c_model),
    # plus the most a vertex moves per unit of every coefficient
    scale = 2 * float(np.abs(np.asarray(model.neutral)).max()) + float(np.abs(np.asarray(model.deltas)).sum(1).max())
    sizes = {"vertices": X.shape[0], "patches": system.gamma.shape[0], "shapes": model.n_shapes}
    yield Case("patch_fit", sizes, Path("solve_patch_fit", lambda _: opt(model, system, X)),
               Path("fit_frame", lambda _: fast(model, system, X)), compare, scale)


def alm_cases(quick: bool) -> Iterable[Case]:
    from facejax.retarget import alm as am
    from facejax.retarget import patch_fit as pf
    from facejax.retarget import problems as RP

    d = retarget_setup(*(QUICK_RETARGET if quick else RETARGET))
    # the frame's patch targets as pipeline.retarget makes them: patch fit, transfer, target patches
    fit = pf.fit_patch_blendshapes(d.source, d.frame, system=d.system)
    Y = pf.evaluate_patches(d.target, pf.transfer_coefficients(fit.alpha, d.system.gamma))
    Y = jnp.asarray(np.asarray(Y, np.float32), jnp.float64)     # fit_alm casts them to float32: both get those
    alm, layout = d.alm, d.alm.layout
    # solve_alm colors the layout on the host, so the layout is a constant; the other arrays (hundreds
    # of MB at 50k vertices) are arguments rather than constants in the compiled program
    opt = jax.jit(lambda a, y: RP.solve_alm(a._replace(layout=layout), y))
    # The thesis rule alone at a tight rtol: the pipeline's stop (a relative decrease of 1e-6, or no vertex
    # moving 1e-3 mm) leaves the linearly converging fast path short of the minimiser (on the --quick case
    # after 17 steps by 3e-5 of the energy and 0.01 mm; rtol 1e-10 takes 93 steps).
    fast = jax.jit(functools.partial(am.fit_alm, max_iters=ALM_FAST_MAX_ITERS, rtol=ALM_FAST_RTOL, xtol_mm=0.0,
                                     check=False))
    rest = alm._replace(layout=None)

    def compare(o, f):
        e, e_fast = float(o.energy), float(f.energy)
        return {"iterations": {"optimistix": int(o.steps), "fast": int(f.iterations)}, "converged": bool(o.converged),
                "energy": {"optimistix": e, "fast": e_fast}, "energy_rel_gap": (e_fast - e) / e,
                "max_abs_mm": max_abs(am.evaluate_alm(alm, o.params), am.evaluate_alm(alm, f.params)),
                "max_stitched_mm": max_abs(am.stitch(alm, o.params), am.stitch(alm, f.params)),
                "lam_d": float(alm.lam[0]),
                "fast_rule": {"rtol": ALM_FAST_RTOL, "max_iters": ALM_FAST_MAX_ITERS, "xtol_mm": 0.0}}

    sizes = {"vertices": layout.n_verts, "patches": Y.shape[0], "shapes": alm.n_components + 1}
    yield Case("alm", sizes, Path("solve_alm", lambda _: opt(rest, Y)), Path("fit_alm", lambda _: fast(alm, Y)),
               compare, float(np.abs(np.asarray(Y)).max()))


# Builders of the cases, in order.
CASES: list[Callable[[bool], Iterable[Case]]] = [rigid_cases, blendshape_cases, laplacian_cases, icp_cases,
                                                 patch_fit_cases, alm_cases]


# ------------------------------------------------------------------------------------------ runner

def measure(case: Case, timing: dict) -> dict:
    """Set up, call once, then time both paths of ``case`` and compare their solutions: one row."""
    paths = {"optimistix": case.optimistix, "fast": case.fast}
    setup, first, out, runs = {}, {}, {}, {}
    for side, p in paths.items():
        t0 = time.perf_counter()
        prepared = None if p.setup is None else p.setup()
        setup[side] = {"name": p.name, "seconds": time.perf_counter() - t0}
        runs[side] = functools.partial(p.run, prepared)
        t0 = time.perf_counter()
        out[side] = jax.block_until_ready(runs[side]())    # compiles: the warm-up, and the solution compared
        first[side] = time.perf_counter() - t0
    t_opt, t_fast = (_harness.time_fn(runs[side], warmup=0, **timing) for side in paths)
    extra = case.compare(out["optimistix"], out["fast"])
    if case.optimistix.setup is not None:
        extra["setup"] = setup
    r = _harness.row(case.name, case.sizes, t_opt, peer_name=case.fast.name, peer_timing=t_fast,
                     optimistix=case.optimistix.name, first_call_s=first, scale_mm=case.scale_mm, **extra)
    r["verdict"] = f"within {RULE}x" if r["ratio"] <= RULE else "fast path stays"
    return r


def print_row(r: dict) -> None:
    ms = lambda s: f"{s * 1e3:.3g}"
    size = ",".join(f"{k}={v}" for k, v in r["sizes"].items() if k != "mode")
    setup = r.get("setup")
    setup_txt = f"{ms(setup['optimistix']['seconds'])}/{ms(setup['fast']['seconds'])}" if setup else "-"
    first = f"{r['first_call_s']['optimistix']:.2g}/{r['first_call_s']['fast']:.2g}"
    it = r["iterations"]
    tags = {"max_weight_diff": "w", "max_coeff_diff": "a", "energy_rel_gap": "dE"}     # the other differences
    diff = f"{r['max_abs_mm']:.1e}" + "".join(f" {tag} {r[k]:.1e}" for k, tag in tags.items() if k in r)
    print(f"{r['name']:<19} {size:<34} {r['sizes'].get('mode', '-'):<6} "
          f"{ms(r['median_s']):>8} ±{ms(r['spread']['iqr_s']):<6} {ms(r['peer']['median_s']):>8} "
          f"±{ms(r['peer']['spread']['iqr_s']):<6} {r['ratio']:>7.2f} {setup_txt:>13} {first:>10} "
          f"{it['optimistix']:>4}/{it['fast']!s:<11} {diff:<17} {r['verdict']}", flush=True)


def main(argv: list[str] | None = None):
    p = _harness.parser(NAME, __doc__)
    p.add_argument("--repeats", type=int, default=None, help="timed calls per path and case (default 5; --quick 2)")
    p.add_argument("--max-seconds", type=float, default=None,
                   help="timing budget per path and case, at least 3 calls (default 10; --quick 1)")
    args = p.parse_args(argv)
    repeats = args.repeats or (2 if args.quick else 5)
    max_seconds = args.max_seconds or (1.0 if args.quick else 10.0)
    timing = dict(repeats=repeats, max_seconds=max_seconds)
    print(f"{'fit':<19} {'sizes':<34} {'mode':<6} {'optx ms':>8} {'(IQR)':<7} {'fast ms':>8} {'(IQR)':<7} "
          f"{'ratio':>7} {'setup ms o/f':>13} {'1st s o/f':>10} {'iters o/f':<16} {'max diff mm':<17} verdict")
    rows, load_start = [], os.getloadavg()
    with jax.enable_x64(True):   # scoped, as laplacian_solve: callers (tests) keep their own setting
        for build in CASES:
            for case in build(args.quick):
                rows.append(measure(case, timing))
                print_row(rows[-1])
    settings = {"quick": args.quick, "repeats": repeats, "max_seconds": max_seconds,
                "warmup": "one untimed call per path, whose result is compared (first_call_s)",
                "dtype": "float64", "rtol": RTOL, "atol": ATOL, "rule": f"ratio <= {RULE}: within {RULE}x",
                "points": QUICK_POINTS if args.quick else POINTS, "meshes": QUICK_MESHES if args.quick else MESHES,
                "retarget": dict(zip(("grid", "patches"), QUICK_RETARGET if args.quick else RETARGET)),
                "shapes": N_SHAPES, "data": "SynthFaceDB identity PRNGKey(0), neutral -> smile",
                # XLA's CPU thread pool on an oversubscribed machine slows the many small ops of the
                # optimistix loops far more than the fast paths: keep the load with the numbers
                "loadavg_start": load_start, "loadavg_end": os.getloadavg(),
                "xla_flags": os.environ.get("XLA_FLAGS", "")}
    return _harness.write_record(NAME, {"settings": settings, "rows": rows}, args.out)


if __name__ == "__main__":
    main()
