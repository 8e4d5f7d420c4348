"""Whole scan registration (facejax's four stages) vs trimesh's non-rigid ICP, timed in one process.

Problem (as in ``experiments/registration.py``): a SynthFaceDB subject's neutral on a ``--vertices``
grid template is registered to a simulated scan of the same subject smiling (twice as many
vertices before holes; noise, holes, outliers, random pose), with the 68 landmark positions given.
facejax: :func:`facejax.geometry.registration.register` (stage 1 linear model + rigid, stage 2
Laplacian, 20 point-to-point and 10 point-to-plane ICP solves). Peers: ``trimesh.registration``'s
``nricp_sumner`` and ``nricp_amberg`` with their default steps, from the template rigidly aligned to
the landmarks, on the whole scan. Every call builds its own meshes, matrices and search structures.

Rows: ``register_vs_<peer>`` (ours vs that peer at ``--vertices``; ``ratio`` = ours / peer, < 1:
ours is faster), each with both methods' mean correspondence error over the face region against
the exact ground truth; ``register_large`` (ours alone at ``--large`` vertices). ``cold_first_s`` is
the first call in the process (jit compilation included); ``median_s`` is over ``--repeats`` calls
after it. ``profile``: cProfile of one warm registration, top functions by own time, and
``step_costs``: one correspondence search and one point-to-point / exact point-to-plane / projected
point-to-plane solve, each with a fresh factorisation, at ``--vertices``; ``solver_deviation``: the
default (warm-started CG, projected point-to-plane) against exact solves at every step.
Issue 4's figures: >= 10x faster than nricp_sumner at 10k, lower mean error than both peers, and a
50k-vertex registration in < 30 s.
"""

from __future__ import annotations

import cProfile
import io
import pstats
import time

import numpy as np

from benchmarks import _harness
from experiments import registration as ex

NAME = "registration"
PEERS = ("nricp_sumner", "nricp_amberg")
EXPRESSION = "smile"
TARGETS = {"speedup_vs_nricp_sumner_min": 10.0, "mean_error_below_every_peer": True, "large_seconds_max": 30.0}


def problem(vertices: int, seed: int = 0):
    """(setup, case) for a template of about ``vertices`` vertices and a scan of twice as many."""
    setup = ex.make_setup(vertices, 1, 4, seed, face_model="synthfaces")
    return setup, ex.make_case(setup, 0, EXPRESSION, 2 * vertices, seed)


def mean_error(X, setup, case) -> float:
    """Mean correspondence error (mm) over the face region."""
    return ex.error_stats(X, case, setup)["mean_mm"]


def profile_one(setup, case, top: int = 15) -> dict:
    """cProfile of one (warm) facejax registration: total seconds and the ``top`` functions by own time."""
    prof = cProfile.Profile()
    prof.enable()
    ex.run_facejax(setup, case)
    prof.disable()
    stats = pstats.Stats(prof, stream=io.StringIO())
    rows = []
    for (file, line, fn), (_, ncalls, tottime, cumtime, _) in stats.stats.items():
        rows.append({"function": f"{file.split('site-packages/')[-1].split('/work/main/')[-1]}:{line}({fn})",
                     "ncalls": ncalls, "tottime_s": tottime, "cumtime_s": cumtime})
    rows.sort(key=lambda r: -r["tottime_s"])
    return {"total_s": stats.total_tt, "top_by_own_time": rows[:top]}


def step_costs(setup, case, repeats: int = 3) -> dict:
    """Seconds of one ICP correspondence search and of one point-to-point and one point-to-plane
    non-rigid solve (medians of ``repeats``), from the stage-2 mesh: where stages 3 and 4 spend time."""
    from facejax.geometry import icp, laplacian, mesh

    X = ex.run_facejax(setup, case)[0][1]
    target = icp.make_target(case.scan.verts, case.scan.faces, confidence=case.scan.confidence)   # as run_facejax
    L = laplacian.row_normalized_laplacian(case.template, setup.faces)
    normals = np.asarray(mesh.vertex_normals(X, setup.faces), np.float64)
    match = lambda: icp.match(X, target, normals=normals, valid=setup.template_valid, d_max=3.0, tau_n=0.5)
    m = match()
    solve = lambda p2pl: icp.nonrigid_step(X, m, L, X, point_to_plane=p2pl, landmarks=setup.landmark_index,
                                           landmark_targets=case.landmarks)
    t = lambda f: _harness.time_fn(f, warmup=0, repeats=repeats)["median_s"]
    return {"match_s": t(match), "point_to_point_step_s": t(lambda: solve(False)),
            "point_to_plane_step_s": t(lambda: solve(True)),
            "projected_point_to_plane_step_s": t(lambda: solve("projected"))}


def solver_deviation(setup, case, X_default) -> dict:
    """The default solves (warm-started CG, projected point-to-plane) against exact ones (a fresh
    factorisation per step, the 3V x 3V point-to-plane system): seconds, mean error, and how far the
    final meshes are apart (mm)."""
    import dataclasses

    exact = dataclasses.replace(ex.reg.DEFAULT_SCHEDULE, warm_solver=False, point_to_plane_solve=True)
    stages, seconds = ex.run_facejax(setup, case, exact)
    gap = np.linalg.norm(stages[-1] - X_default, axis=1)
    return {"exact_seconds": seconds, "exact_mean_error_mm": mean_error(stages[-1], setup, case),
            "default_mean_error_mm": mean_error(X_default, setup, case),
            "final_gap_max_mm": float(gap.max()), "final_gap_mean_mm": float(gap.mean())}


def main(argv: list[str] | None = None):
    p = _harness.parser(NAME, __doc__)
    p.add_argument("--vertices", type=int, default=None, help="template vertices (default 10000; --quick 2500)")
    p.add_argument("--large", type=int, default=None, help="vertices of the ours-only row (default 50000; "
                   "--quick and 0 skip it)")
    p.add_argument("--repeats", type=int, default=None, help="timed calls per method (default 3; --quick 1)")
    p.add_argument("--peers", default=None, help=f"comma-separated subset of {','.join(PEERS)} "
                   "(default both; --quick nricp_sumner)")
    p.add_argument("--no-profile", action="store_true", help="skip the cProfile of one registration "
                   "(--quick always skips it)")
    args = p.parse_args(argv)
    quick = args.quick
    V = args.vertices or (2500 if quick else 10000)
    large = args.large if args.large is not None else (0 if quick else 50000)
    repeats = args.repeats or (1 if quick else 3)
    peers = tuple(args.peers.split(",")) if args.peers else (("nricp_sumner",) if quick else PEERS)
    if set(peers) - set(PEERS):
        raise ValueError(f"--peers must be a subset of {PEERS}, got {peers}")
    skipped = ex.baselines_available()

    setup, case = problem(V)
    sizes = {"template_vertices": len(setup.uv), "scan_vertices": len(case.scan.verts)}
    t0 = time.perf_counter()
    X_ours = ex.run_facejax(setup, case)[0][-1]
    cold = time.perf_counter() - t0
    # warm-up=0: the cold call above was the warm-up; trimesh compiles nothing and rebuilds all per call
    ours = _harness.time_fn(lambda: ex.run_facejax(setup, case)[0][-1], warmup=0, repeats=repeats)
    err_ours = mean_error(X_ours, setup, case)
    print(f"facejax {sizes}: cold {cold:.2f} s, median {ours['median_s']:.2f} s, mean error {err_ours:.3f} mm",
          flush=True)
    rows = []
    for peer in peers:
        extra = {"cold_first_s": cold, "mean_error_mm": err_ours}
        if skipped:
            rows.append(_harness.row(f"register_vs_{peer}", sizes, ours, peer_name=peer, peer_skipped=skipped, **extra))
            print(f"{peer}: skipped ({skipped})", flush=True)
            continue
        X_peer = ex.run_baseline(peer, setup, case)[0]
        t_peer = _harness.time_fn(lambda: ex.run_baseline(peer, setup, case)[0], warmup=0, repeats=repeats)
        r = _harness.row(f"register_vs_{peer}", sizes, ours, peer_name=peer, peer_timing=t_peer, **extra)
        r["peer"]["mean_error_mm"] = mean_error(X_peer, setup, case)
        r["speedup"] = 1.0 / r["ratio"]
        rows.append(r)
        print(f"{peer}: median {t_peer['median_s']:.2f} s, mean error {r['peer']['mean_error_mm']:.3f} mm; "
              f"ours / peer = {r['ratio']:.2f} (speed-up {r['speedup']:.2f}x)", flush=True)
    profile = None if args.no_profile or quick else profile_one(setup, case)
    if profile:
        print(f"cProfile, one warm registration: {profile['total_s']:.2f} s; top by own time:")
        for f in profile["top_by_own_time"][:8]:
            print(f"  {f['tottime_s']:7.2f} s  {f['ncalls']:4d} calls  {f['function']}")
    steps = None if args.no_profile or quick else step_costs(setup, case)
    if steps:
        print("one step: " + ", ".join(f"{k} {v:.3f}" for k, v in steps.items()), flush=True)
    deviation = None if quick else solver_deviation(setup, case, X_ours)
    if deviation:
        print("exact solves: " + ", ".join(f"{k} {v:.4g}" for k, v in deviation.items()), flush=True)
    del setup, case
    if large:
        setup, case = problem(large)
        sz = {"template_vertices": len(setup.uv), "scan_vertices": len(case.scan.verts)}
        t0 = time.perf_counter()
        X = ex.run_facejax(setup, case)[0][-1]
        cold_large = time.perf_counter() - t0
        t_large = _harness.time_fn(lambda: ex.run_facejax(setup, case)[0][-1], warmup=0, repeats=1)
        rows.append(_harness.row("register_large", sz, t_large, cold_first_s=cold_large,
                                 mean_error_mm=mean_error(X, setup, case)))
        print(f"facejax {sz}: cold {cold_large:.1f} s, warm {t_large['median_s']:.1f} s, "
              f"mean error {rows[-1]['mean_error_mm']:.3f} mm", flush=True)

    verdict = {}
    by_peer = {r["peer"]["name"]: r for r in rows if "peer" in r and "ratio" in r}
    if "nricp_sumner" in by_peer:
        verdict["speedup_vs_nricp_sumner"] = by_peer["nricp_sumner"]["speedup"]
        verdict["meets_speedup"] = by_peer["nricp_sumner"]["speedup"] >= TARGETS["speedup_vs_nricp_sumner_min"]
    if by_peer:
        verdict["meets_error"] = all(err_ours < r["peer"]["mean_error_mm"] for r in by_peer.values())
    if large:
        verdict["meets_large"] = rows[-1]["median_s"] < TARGETS["large_seconds_max"]
    print("verdict:", verdict)
    settings = {"vertices": V, "large": large, "repeats": repeats, "peers": list(peers), "expression": EXPRESSION,
                "quick": quick, "targets": TARGETS, "verdict": verdict,
                "scan": "SynthFaceDB scan, 2x template vertices before holes, default noise/holes/outliers/pose",
                "error": "mean |X - gt| over the template's face region (|fx| < 70, -90 < fy < 80 mm)"}
    record = {"settings": settings, "rows": rows, "solver_deviation": deviation}
    if profile:
        record["profile"] = {**profile, "step_costs": steps}
    return _harness.write_record(NAME, record, args.out)


if __name__ == "__main__":
    main()
