"""Geometry fits two ways (issue 22): the optimistix problems of :mod:`facejax.geometry.problems` vs
the hand-written fast paths, in one process, on the same inputs.

Every row times the optimistix path (``median_s``) against the fast path (``peer``), ratio =
optimistix / fast, and gives ``iterations`` (optimistix's ``num_steps``; the fast path's own count,
or ``"closed form"``), the solutions' difference (``max_abs_mm``: largest position difference, and
for blendshapes ``max_weight_diff``) and ``verdict``: ``"within 1.5x"`` when ratio <= 1.5 (the
issue's rule: the optimistix path then becomes the only one), else ``"fast path stays"``.
``first_call_s``: each path's first, untimed call (compilation included), whose result is compared.

Cases (SynthFaceDB, float64 throughout; one identity's neutral and smile, 68 landmark vertices):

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
  noise, 10% of the matches rejected, landmarks); ``solve_icp_step`` vs ``icp.nonrigid_step``.

The sparse fits come in two modes (``sizes["mode"]``). ``cached``: the solve with a prepared system,
both jitted, with the one-off setup timed apart (once) in ``setup`` (optimistix: ``laplacian_system``
/ ``icp_system``; fast: ``laplacian.prepare`` / the factorisation ``nonrigid_step`` does); the ICP
fast path has no cached form of its own, so its cached solve is the one CHOLMOD solve
``nonrigid_step`` ends with. ``fresh``: the one-shot call from raw inputs, as a caller with a new
matrix pays it (for the optimistix path that includes compiling its solve again: the factor is a
static argument of the jitted solve). ``--quick``: the smallest sizes, and the cached mode only (the
fresh rows, compiling on every call, would double its time).

A new fit (e.g. issue 22's patch and ALM fits of ``facejax.retarget.problems``) is one more case
builder in :data:`CASES`: a function ``(quick) -> iterable of Case``.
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


# Builders of the cases, in order; issue 22's patch fit and ALM fit (facejax.retarget.problems) join here.
CASES: list[Callable[[bool], Iterable[Case]]] = [rigid_cases, blendshape_cases, laplacian_cases, icp_cases]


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
    diff = f"{r['max_abs_mm']:.1e}" + (f" w {r['max_weight_diff']:.1e}" if "max_weight_diff" in r else "")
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
                "shapes": N_SHAPES, "data": "SynthFaceDB identity PRNGKey(0), neutral -> smile",
                # XLA's CPU thread pool on an oversubscribed machine slows the many small ops of the
                # optimistix loops far more than the fast paths: keep the load with the numbers
                "loadavg_start": load_start, "loadavg_end": os.getloadavg(),
                "xla_flags": os.environ.get("XLA_FLAGS", "")}
    return _harness.write_record(NAME, {"settings": settings, "rows": rows}, args.out)


if __name__ == "__main__":
    main()
