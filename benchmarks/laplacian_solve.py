"""Laplacian deformation solve: facejax.geometry.sparse (CHOLMOD via cholespy) vs SciPy SuperLU.

System (neutral registration of thesis Sec. 2.2.2, bi-Laplacian form): ``A = L M⁻¹ L + w Σ_h e_h e_hᵀ`` with libigl's
cotangent Laplacian ``L`` (sign flipped to be PSD), Voronoi mass ``M``, and ``--handles`` soft
handle constraints of weight ``w`` on random vertices of a SynthFaceDB face mesh; right-hand side
``B`` (V, 3) (x, y, z). Float64 throughout. Rows, each with ``rel_diff`` = ‖x_ours − x_scipy‖/‖x_scipy‖:

* ``factor_solve``: ``solve(factorize(A), B)`` vs ``splu(A).solve(B)`` (SciPy defaults);
* ``factor_solve_spd``: the same, peer ``splu`` with SPD settings (``permc_spec="MMD_AT_PLUS_A"``,
  no pivoting, symmetric mode), SuperLU's fastest configuration for this kind of matrix;
* ``cached_solve``: a jitted ``solve(factor, B)`` with the cached factor vs a fresh ``spsolve(A, B)``;
* ``cached_solve_splu``: the same, peer ``lu.solve(B)`` with a cached default ``splu`` factor.

Ratios are ours / peer (< 1: ours is faster). Issue 4's targets: ``factor_solve`` ratio <= 1 and
``cached_solve`` ratio <= 0.1.
"""

from __future__ import annotations

import jax
import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from benchmarks import _harness
from facejax.geometry import sparse

NAME = "laplacian_solve"
SIZES = [10_000, 50_000]
QUICK_SIZES = [10_000]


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

    rows = []
    print(f"{'V':>7} {'nnz':>8} {'row':>18} {'ours ms':>9} {'peer ms':>9} {'ratio':>7} {'rel diff':>9}")
    with jax.enable_x64(True):  # scoped: callers (tests) keep their own setting
        for n in sizes:
            A, B = deformation_system(n, handles=args.handles, weight=args.weight)
            B_dev = jax.numpy.asarray(B)
            size_row = {"vertices": A.shape[0], "nnz": int(A.nnz), "handles": args.handles, "rhs": B.shape[1]}
            spd = dict(permc_spec="MMD_AT_PLUS_A", diag_pivot_thresh=0.0, options={"SymmetricMode": True})

            factor = sparse.factorize(A)
            x_ours = np.asarray(sparse.solve(factor, B_dev))
            cached = jax.jit(lambda b: sparse.solve(factor, b))
            lu = spla.splu(A)
            x_ref = spla.spsolve(A, B)

            cases = [
                ("factor_solve", lambda: sparse.solve(sparse.factorize(A), B_dev),
                 "splu+solve", lambda: spla.splu(A).solve(B), x_ours, lu.solve(B)),
                ("factor_solve_spd", lambda: sparse.solve(sparse.factorize(A), B_dev),
                 "splu_spd+solve", lambda: spla.splu(A, **spd).solve(B), x_ours, spla.splu(A, **spd).solve(B)),
                ("cached_solve", lambda: cached(B_dev), "spsolve", lambda: spla.spsolve(A, B),
                 np.asarray(cached(B_dev)), x_ref),
                ("cached_solve_splu", lambda: cached(B_dev), "splu_cached.solve", lambda: lu.solve(B),
                 np.asarray(cached(B_dev)), lu.solve(B)),
            ]
            for name, ours, peer_name, peer, x_a, x_b in cases:
                t_ours = _harness.time_fn(ours, **timing)
                t_peer = _harness.time_fn(peer, **timing)
                rel = float(np.linalg.norm(x_a - x_b) / np.linalg.norm(x_b))
                rows.append(_harness.row(name, size_row, t_ours, peer_name=peer_name, peer_timing=t_peer,
                                         rel_diff=rel))
                print(f"{A.shape[0]:>7} {A.nnz:>8} {name:>18} {t_ours['median_s'] * 1e3:>9.2f} "
                      f"{t_peer['median_s'] * 1e3:>9.2f} {rows[-1]['ratio']:>7.3f} {rel:>9.1e}", flush=True)
    settings = {"sizes": sizes, "handles": args.handles, "weight": args.weight, "repeats": args.repeats,
                "max_seconds": args.max_seconds, "rhs": "(V, 3) float64",
                "system": "L M^-1 L + w S^T S, libigl cotangent L, Voronoi mass M, SynthFaceDB face mesh",
                "targets": {"factor_solve_ratio_max": 1.0, "cached_solve_ratio_max": 0.1}}
    return _harness.write_record(NAME, {"settings": settings, "rows": rows}, args.out)


if __name__ == "__main__":
    main()
