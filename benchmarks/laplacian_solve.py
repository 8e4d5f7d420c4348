"""Laplacian deformation solve: facejax.geometry.sparse against every sparse SPD solver found here.

System (neutral registration of thesis Sec. 2.2.2, bi-Laplacian form): ``A = L M⁻¹ L + w Σ_h e_h e_hᵀ`` with libigl's
cotangent Laplacian ``L`` (sign flipped to be PSD), Voronoi mass ``M``, and ``--handles`` soft
handle constraints of weight ``w`` on random vertices of a SynthFaceDB face mesh; right-hand side
``B`` (V, 3) (x, y, z). Float64 throughout.

Ours is ``solve(factorize(A), B)`` with the default method, checks included (symmetry, diagonal, a
probe solve). The peers are called directly, without checks:

* ``splu``: SciPy's SuperLU with its defaults;
* ``splu_spd``: SuperLU with SPD settings (``permc_spec="MMD_AT_PLUS_A"``, no pivoting, symmetric
  mode), its fastest configuration for this kind of matrix;
* ``cholespy``: CHOLMOD from cholespy's wheel (reference BLAS);
* ``pypardiso`` (Intel MKL's PARDISO, SPD mode) and ``qdldl`` (the LDLᵀ of OSQP), only where
  installed (neither is a dependency: ``pip install pypardiso qdldl`` to include them). Each runs in
  a fresh subprocess, because MKL interposes its BLAS on every library in a process (measured: with
  MKL loaded, cvxopt's CHOLMOD factorises 6x slower).

Rows (ratio = ours / peer; < 1: ours is faster; ``rel_diff`` = ‖x_ours − x_peer‖/‖x_peer‖):

* ``factor_solve`` (peer ``splu``), ``factor_solve_spd`` (peer ``splu_spd``),
  ``factor_solve_cholespy``, ``factor_solve_pypardiso``, ``factor_solve_qdldl``;
* ``factor_solve_best_peer``: against the fastest peer of that size (its name in the row);
* ``factor_solve_method_<m>``: ``solve(factorize(A, method=m), B)`` for every host method of
  :mod:`facejax.geometry.sparse`, against the default (so ``factorize`` can be seen to pick the best);
* ``cached_solve``: a jitted ``solve(factor, B)`` with the cached factor vs a fresh ``spsolve(A, B)``;
* ``cached_solve_splu`` / ``cached_solve_cholespy``: the same against a cached peer factor.

Issue 22's targets at 50k vertices: ``factor_solve_best_peer`` ratio <= 1 and ``cached_solve`` ratio <= 0.1.
"""

from __future__ import annotations

import importlib.util
import json
import subprocess
import sys
import tempfile
from pathlib import Path

import jax
import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from benchmarks import _harness
from facejax.geometry import sparse

NAME = "laplacian_solve"
SIZES = [10_000, 50_000]
QUICK_SIZES = [10_000]
_SPD = dict(permc_spec="MMD_AT_PLUS_A", diag_pivot_thresh=0.0, options={"SymmetricMode": True})
_ROOT = Path(__file__).resolve().parents[1]


def deformation_system(n_vertices: int, *, handles: int = 200, weight: float = 100.0, seed: int = 0):
    """(A (V, V) CSC float64, B (V, 3) float64) for a SynthFaceDB mesh of about ``n_vertices``."""
    import igl

    from facejax.data import synthfaces as sf

    top = sf.topology.grid_for(n_vertices)
    v = np.asarray(sf.face(sf.sample_identity(jax.random.PRNGKey(seed)), top.uv), np.float64)
    f = np.asarray(top.faces, np.int64)
    lap = -igl.cotmatrix(v, f)
    mass = igl.massmatrix(v, f, igl.MASSMATRIX_TYPE_VORONOI)
    rng = np.random.default_rng(seed)
    idx = rng.choice(len(v), size=min(handles, len(v)), replace=False)
    sel = sp.csr_matrix((np.ones(len(idx)), (np.arange(len(idx)), idx)), shape=(len(idx), len(v)))
    A = (lap @ sp.diags(1.0 / mass.diagonal()) @ lap + weight * (sel.T @ sel)).tocsc()
    return A, v + rng.normal(scale=1.0, size=v.shape)


def _cholespy_factor(A):
    from cholespy import CholeskySolverD, MatrixType

    return CholeskySolverD(A.shape[0], A.indptr, A.indices, A.data, MatrixType.CSC)


def _cholespy_solve(chol, B):
    x = np.zeros_like(B)
    chol.solve(np.ascontiguousarray(B), x)
    return x


def _external_factor_solve(name: str):
    """factor + solve for the optional peers (run inside :func:`_external_main`'s subprocess)."""
    if name == "pypardiso":
        import pypardiso

        def run(A, B):
            upper = sp.triu(A).tocsr()   # PARDISO's SPD mode (mtype 2) reads the upper triangle
            solver = pypardiso.PyPardisoSolver(mtype=2)
            solver.factorize(upper)
            return solver.solve(upper, B)
        return run
    if name == "qdldl":
        import qdldl

        def run(A, B):
            solver = qdldl.Solver(sp.triu(A).tocsc())
            return np.stack([solver.solve(B[:, j]) for j in range(B.shape[1])], axis=1)
        return run
    raise ValueError(f"unknown external peer {name!r}")


def _external_main(name: str, system: str, timing: str) -> None:
    """Entry point of the subprocess: time one optional peer on the saved system, print JSON."""
    data = np.load(system)
    A = sp.csc_matrix((data["data"], data["indices"], data["indptr"]), shape=tuple(data["shape"]))
    run = _external_factor_solve(name)
    x = run(A, data["B"])
    t = _harness.time_fn(lambda: run(A, data["B"]), **json.loads(timing))
    np.save(system + f".{name}.npy", x)
    print(json.dumps(t))


def _external(name: str, A, B, timing: dict, tmp: Path):
    """(timing, x) of an optional peer timed in a fresh process, or (None, reason) if it is not installed."""
    if importlib.util.find_spec(name) is None:
        return None, f"{name} not installed (pip install {name})"
    path = tmp / "system.npz"
    np.savez(path, data=A.data, indices=A.indices, indptr=A.indptr, shape=np.array(A.shape), B=B)
    code = (f"from benchmarks.laplacian_solve import _external_main; "
            f"_external_main({name!r}, {str(path)!r}, {json.dumps(json.dumps(timing))})")
    out = subprocess.run([sys.executable, "-c", code], cwd=_ROOT, capture_output=True, text=True, check=True)
    return json.loads(out.stdout.strip().splitlines()[-1]), np.load(str(path) + f".{name}.npy")


def main(argv: list[str] | None = None):
    p = _harness.parser(NAME, __doc__)
    p.add_argument("--sizes", default=None, help="comma-separated vertex counts (overrides --quick)")
    p.add_argument("--handles", type=int, default=200)
    p.add_argument("--weight", type=float, default=100.0, help="soft handle weight w")
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--max-seconds", type=float, default=15.0, help="timing budget per function and size")
    args = p.parse_args(argv)
    sizes = _harness.sizes(args.sizes, SIZES, QUICK_SIZES, args.quick)
    timing = dict(repeats=args.repeats, max_seconds=args.max_seconds, warmup=1)

    def rel(a, b):
        return float(np.linalg.norm(np.asarray(a) - b) / np.linalg.norm(b))

    rows = []
    print(f"{'V':>7} {'nnz':>8} {'row':>26} {'ours ms':>9} {'peer ms':>9} {'ratio':>7} {'rel diff':>9}")

    def add(name, size_row, t_ours, peer_name, t_peer, x_ours, x_peer, skipped=None):
        r = _harness.row(name, size_row, t_ours, peer_name=peer_name, peer_timing=t_peer, peer_skipped=skipped,
                         **({} if skipped else {"rel_diff": rel(x_ours, x_peer)}))
        rows.append(r)
        peer_ms = f"{t_peer['median_s'] * 1e3:>9.2f}" if t_peer else f"{'-':>9}"
        ratio = f"{r['ratio']:>7.3f} {r['rel_diff']:>9.1e}" if t_peer else f"  ({skipped})"
        print(f"{size_row['vertices']:>7} {size_row['nnz']:>8} {name:>26} {t_ours['median_s'] * 1e3:>9.2f} "
              f"{peer_ms} {ratio}", flush=True)

    with jax.enable_x64(True), tempfile.TemporaryDirectory() as tmp:  # x64 scoped: callers keep theirs
        for n in sizes:
            A, B = deformation_system(n, handles=args.handles, weight=args.weight)
            B_dev = jax.numpy.asarray(B)
            size_row = {"vertices": A.shape[0], "nnz": int(A.nnz), "handles": args.handles, "rhs": B.shape[1]}

            factor = sparse.factorize(A)
            ours = lambda: sparse.solve(sparse.factorize(A), B_dev)
            x_ours = np.asarray(ours())
            t_ours = _harness.time_fn(ours, **timing)
            size_row["method"] = factor.method

            peers = {"splu": lambda: spla.splu(A).solve(B), "splu_spd": lambda: spla.splu(A, **_SPD).solve(B),
                     "cholespy": lambda: _cholespy_solve(_cholespy_factor(A), B)}
            measured = {}
            for peer, fn in peers.items():
                measured[peer] = (_harness.time_fn(fn, **timing), fn())
            for peer in ("pypardiso", "qdldl"):
                t, x = _external(peer, A, B, timing, Path(tmp))
                measured[peer] = (t, x)
            for peer, (t, x) in measured.items():
                row_name = {"splu": "factor_solve", "splu_spd": "factor_solve_spd"}.get(peer, f"factor_solve_{peer}")
                add(row_name, size_row, t_ours, peer, t, x_ours, x if t else None, skipped=None if t else x)
            best = min((p for p in measured if measured[p][0]), key=lambda p: measured[p][0]["median_s"])
            add("factor_solve_best_peer", size_row, t_ours, best, measured[best][0], x_ours, measured[best][1])

            for method in sparse.HOST_METHODS:
                fn = lambda m=method: sparse.solve(sparse.factorize(A, method=m), B_dev)
                add(f"factor_solve_method_{method}", size_row, _harness.time_fn(fn, **timing), factor.method,
                    t_ours, np.asarray(fn()), x_ours)

            cached = jax.jit(lambda b: sparse.solve(factor, b))
            x_cached = np.asarray(cached(B_dev))
            t_cached = _harness.time_fn(lambda: cached(B_dev), **timing)
            lu, chol = spla.splu(A), _cholespy_factor(A)
            for name, peer, fn in [("cached_solve", "spsolve", lambda: spla.spsolve(A, B)),
                                   ("cached_solve_splu", "splu_cached.solve", lambda: lu.solve(B)),
                                   ("cached_solve_cholespy", "cholespy_cached.solve", lambda: _cholespy_solve(chol, B))]:
                add(name, size_row, t_cached, peer, _harness.time_fn(fn, **timing), x_cached, fn())
    settings = {"sizes": sizes, "handles": args.handles, "weight": args.weight, "repeats": args.repeats,
                "max_seconds": args.max_seconds, "rhs": "(V, 3) float64",
                "system": "L M^-1 L + w S^T S, libigl cotangent L, Voronoi mass M, SynthFaceDB face mesh",
                "targets": {"factor_solve_best_peer_ratio_max": 1.0, "cached_solve_ratio_max": 0.1}}
    return _harness.write_record(NAME, {"settings": settings, "rows": rows}, args.out)


if __name__ == "__main__":
    main()
