"""Sparse symmetric positive definite (SPD) solves, factorised once and reused from JAX.

Laplacian deformation (thesis Sec. 2.2.2; Sorkine 2005) solves the same normal matrix ``A`` (V×V, e.g.
``L M⁻¹ L + w Sᵀ S``) for many right-hand sides. :func:`factorize` computes a sparse Cholesky
factor of ``A`` on the host (CHOLMOD through ``cvxopt``); :func:`solve` applies it from JAX:

    factor = factorize(A)                      # scipy.sparse (n, n), SPD; host work, not traced
    x = solve(factor, b)                       # b: (n,) or (n, k); jit, grad (reverse mode), vmap
    x = lineax.linear_solve(operator(factor), b, CholmodSolver(factor)).value   # lineax / optimistix

Methods (``factorize(..., method=...)``), measured by ``python -m benchmarks laplacian_solve``:

* ``"cvxopt"`` (the default on CPU): CHOLMOD's supernodal Cholesky from ``cvxopt``'s wheel, which
  bundles SuiteSparse with OpenBLAS. On SynthFaceDB's bi-Laplacian systems it factorises about 5x
  faster than cholespy's CHOLMOD (the same library, but that wheel's BLAS is a reference build) and
  about 3x faster than SPD-tuned SuperLU; its solves cost about 1.2x (10k) to 2x (50k unknowns, 3
  right-hand sides) cholespy's, because cvxopt solves the columns one by one. cvxopt keeps one
  CHOLMOD workspace for the whole process, so its solves are serialised by one lock.
* ``"cholespy"``: ``cholespy.CholeskySolverD``, CHOLMOD as well (the default when cvxopt is not
  installed). Slow to factorise, fastest to solve: for a factor that serves many dozens of solves
  of a large system (about 60 at 50k unknowns, where the factorisation gap is repaid) it wins.
* ``"superlu"``: SciPy's SuperLU with SPD settings (symmetric mode, minimum-degree ordering of
  ``A + Aᵀ``, diagonal pivots). LU solves any nonsingular matrix, so indefiniteness is not detected
  (the symmetry and diagonal checks apply).
* ``"jax"`` (the default when ``jax.default_backend() == "gpu"``): the matrix is kept as CSR arrays
  and every solve calls ``jax.experimental.sparse.linalg.spsolve``, which is cuSOLVER's sparse QR
  on CUDA GPUs (refactorising on every call: no factor reuse) and SciPy's ``spsolve`` on CPU. Enable
  float64 (``jax.enable_x64``) for it: float32 QR of a bi-Laplacian loses most digits. Plain CG is
  not offered: on the 41k-vertex bi-Laplacian it does not converge in 20,000 steps (float32 lineax CG, 90 s).
  This path is exercised on CPU only; no GPU timing or accuracy is claimed. The host methods also
  work on a GPU backend (the right-hand sides make a host round trip).

The host methods run each solve as a ``jax.pure_callback`` into the cached factor, always in float64
on the host (inputs are upcast and the result cast back to ``b``'s dtype). Licences: cvxopt is
GPL-3; CHOLMOD's supernodal module is GPL-2+ in every build. Uninstalling cvxopt makes
``"cholespy"`` the default.

Differentiation: for SPD ``A`` the adjoint of ``x = A⁻¹ b`` is ``b̄ = A⁻¹ x̄`` (one more solve with
the same factor), implemented with ``jax.custom_vjp``. The matrix is a constant: there is no
gradient with respect to ``A``. Forward mode (``jax.jvp``) is not defined for :func:`solve`; the
lineax route supports both modes because lineax differentiates its own solve primitive.
"""

from __future__ import annotations

import threading
from dataclasses import dataclass, field
from functools import partial
from typing import Any

import equinox as eqx
import jax
import jax.flatten_util as jfu
import jax.numpy as jnp
import lineax as lx
import numpy as np
import scipy.sparse as sp
from jax.experimental import sparse as jsparse
from jaxtyping import Array, Float

__all__ = ["HOST_METHODS", "Factor", "factorize", "solve", "solve_host", "operator", "CholmodSolver", "WarmSolver"]

_METHODS = ("auto", "cvxopt", "cholespy", "superlu", "jax")
HOST_METHODS = ("cvxopt", "cholespy", "superlu")  # factorised on the host, solved by callback


@dataclass(frozen=True, eq=False)  # eq=False: hashed by identity, so it can be a static jit argument
class Factor:
    """A factorised SPD matrix: what :func:`solve` needs, plus the matrix itself.

    ``n``: size; ``dtype``: the dtype ``A`` was given in (the factor itself is float64);
    ``method``: one of ``"cvxopt"``, ``"cholespy"``, ``"superlu"``, ``"jax"``; ``matrix``: float64 CSR copy of the symmetrised ``A``
    (for validation, matrix-vector products and fallbacks). The host solver is private.
    """

    n: int
    dtype: np.dtype
    method: str
    matrix: sp.csr_matrix = field(repr=False)
    _host: Any = field(default=None, repr=False)  # an object with solve(b, x) (x written in place)
    _lock: threading.Lock = field(default_factory=threading.Lock, repr=False)  # one workspace per lock


def factorize(A, *, method: str = "auto", sym_rtol: float | None = None, check: bool = True) -> Factor:
    """Factorise a sparse SPD matrix ``A`` (n, n) once for repeated :func:`solve` calls.

    ``A`` is a scipy.sparse matrix/array (or a dense 2-D array). Checked, raising ``ValueError``:
    square and non-empty; real; all stored entries finite; symmetric, ``max|A - Aᵀ| <= sym_rtol *
    max|A|`` (default 1e-10 for float64, 1e-5 for float32, i.e. ~100 ulp; CHOLMOD reads only the
    lower triangle, so an asymmetric matrix would otherwise be solved silently as a different one;
    within tolerance ``A`` is replaced by ``(A + Aᵀ)/2``); a strictly positive diagonal (necessary
    for SPD). The CHOLMOD methods then reject a non-positive pivot (cholespy's C library prints its
    "not positive definite" warning), and with ``check=True`` one probe solve of a random vector
    ``r`` must be finite with relative residual ``‖Ax - r‖∞ / (‖A‖∞ ‖x‖∞ + ‖r‖∞) <= 1e-8`` and a
    condition estimate ``‖A‖∞ ‖x‖∞ / ‖r‖∞`` (a lower bound) at most 1e14: a singular positive
    semi-definite matrix can pass the pivot test on rounding, and is caught here. The ``"jax"``
    method stops after the diagonal test.
    """
    if method not in _METHODS:
        raise ValueError(f"method must be one of {_METHODS}, got {method!r}")
    if method == "auto":
        method = "jax" if jax.default_backend() == "gpu" else "cvxopt" if _has_cvxopt() else "cholespy"
    A = A if sp.issparse(A) else _dense_to_sparse(A)
    if A.ndim != 2 or A.shape[0] != A.shape[1] or A.shape[0] == 0:
        raise ValueError(f"factorize needs a non-empty square matrix, got shape {A.shape}")
    if not (np.issubdtype(A.dtype, np.floating) or np.issubdtype(A.dtype, np.integer)):
        raise ValueError(f"factorize needs a real matrix, got dtype {A.dtype}")
    in_dtype = np.dtype(A.dtype) if np.issubdtype(A.dtype, np.floating) else np.dtype(np.float64)
    n = A.shape[0]
    A = sp.csr_matrix(A, dtype=np.float64)
    A.sum_duplicates()
    if not np.all(np.isfinite(A.data)):
        bad = int(np.sum(~np.isfinite(A.data)))
        raise ValueError(f"factorize needs finite entries, found {bad} non-finite stored entries")
    scale = float(np.abs(A.data).max()) if A.nnz else 0.0
    asym = float(abs(A - A.T).max()) if A.nnz else 0.0
    if sym_rtol is None:
        sym_rtol = 1e-5 if in_dtype.itemsize <= 4 else 1e-10
    if asym > sym_rtol * scale:
        raise ValueError(f"factorize needs a symmetric matrix: max|A - A^T| = {asym:.3g} exceeds "
                         f"sym_rtol * max|A| = {sym_rtol:.3g} * {scale:.3g}")
    if asym > 0:
        A = ((A + A.T) * 0.5).tocsr()
    diag = A.diagonal()
    if not np.all(diag > 0):
        i = int(np.argmin(diag > 0))
        raise ValueError(f"factorize needs a positive definite matrix, but diagonal entry A[{i},{i}] = "
                         f"{diag[i]:.3g} is not positive")
    A.sort_indices()  # canonical CSR: operator() builds a sorted BCOO from it
    host = _HOST_FACTORS[method](A) if method in HOST_METHODS else None
    # cvxopt's CHOLMOD workspace is one per process: all its factors share one lock
    lock = _CVXOPT_LOCK if method == "cvxopt" else threading.Lock()
    factor = Factor(n=n, dtype=in_dtype, method=method, matrix=A, _host=host, _lock=lock)
    if check and method in HOST_METHODS:
        _probe(factor)
    return factor


def solve(factor: Factor, b: Float[Array, "n *k"]) -> Float[Array, "n *k"]:
    """x = A⁻¹ b for the factorised ``A``; ``b`` is (n,) or (n, k) (k right-hand sides at once).

    Returns an array of ``b``'s shape and dtype. Works under ``jit`` and ``vmap`` (vmapped
    right-hand sides are folded into one multi-column host solve) and under reverse-mode
    differentiation with respect to ``b`` (``b̄ = A⁻¹ x̄``). Non-finite ``b`` gives non-finite ``x``
    (values are not inspected, so that ``solve`` stays traceable).
    """
    if not isinstance(factor, Factor):
        raise ValueError(f"solve needs a Factor from factorize, got {type(factor).__name__}")
    b = jnp.asarray(b)
    if b.ndim not in (1, 2) or b.shape[0] != factor.n:
        raise ValueError(f"solve needs b of shape ({factor.n},) or ({factor.n}, k), got {b.shape}")
    if not jnp.issubdtype(b.dtype, jnp.floating):
        raise ValueError(f"solve needs a real floating b, got dtype {b.dtype}")
    b2 = b[:, None] if b.ndim == 1 else b
    if factor.method in HOST_METHODS and not isinstance(b, jax.core.Tracer):
        # Eager call (nothing traces it): solve directly, skipping a per-factor callback compile.
        x = jnp.asarray(_host_solve(factor, np.asarray(b2)))
    else:
        x = _solve(factor, b2)
    return x[:, 0] if b.ndim == 1 else x


def solve_host(factor: Factor, b: np.ndarray) -> np.ndarray:
    """x = A⁻¹ b on the host for numpy ``b`` (n,) or (n, k), float64: no JAX dispatch (host loops)."""
    b = np.asarray(b, np.float64)
    if b.ndim not in (1, 2) or b.shape[0] != factor.n:
        raise ValueError(f"solve_host needs b of shape ({factor.n},) or ({factor.n}, k), got {b.shape}")
    x = _host_solve(factor, b[:, None] if b.ndim == 1 else b)
    return x[:, 0] if b.ndim == 1 else x


class WarmSolver:
    """Solves a sequence of nearby SPD systems ``A_k x = b_k`` (host, numpy), e.g. the steps of
    non-rigid ICP, whose matrices change only through weights.

    Each call runs preconditioned conjugate gradients (block CG over the columns of ``b``)
    preconditioned by the Cholesky factor of an earlier matrix of the sequence, starting from ``x0``
    (e.g. the previous iterate), until ``‖b - A x‖ <= rtol ‖b - A x0‖`` per column: the residual is
    measured against the step still to be taken, not against ``‖b‖``, which for positions mostly
    measures the positions themselves. Before CG, the step is first taken along the previous call's
    step ``x - x0`` (the error minimised in the A-norm over its span, one product with ``A``):
    consecutive steps of a converging iteration point the same way, so CG starts closer, while the
    stopping rule stays relative to ``x0`` (in registration: about 20% fewer CG steps;
    ``recycle=False`` turns this off).
    When CG has not converged after ``max_iterations`` steps,
    the current ``A`` is factorised instead and solved directly; that factor preconditions the
    following calls. A caller that knows where the sequence is going can do better: ``reset()`` and
    pass ``preconditioner`` (the matrix to factorise instead of ``A``), e.g. the system at the middle
    of a stretch of the weight schedule, so that one factor serves the whole stretch (registration
    plans its factors this way, :class:`facejax.geometry.registration.Schedule`). A factorisation
    costs about as much as 40-50 CG steps at 10k unknowns (each step is one solve with the factor
    and one product with ``A``), so ``max_iterations`` about 10 keeps both cheap. ``factorizations``
    and ``iterations`` (per call; -1 = direct solve) record what happened. In registration (rtol
    1e-2) the final meshes are within 0.01 mm on average of those from exact solves at every step
    (``benchmarks/registration.py``, ``solver_deviation``).
    """

    def __init__(self, *, rtol: float = 1e-2, max_iterations: int = 10, recycle: bool = True):
        if not (rtol > 0 and max_iterations >= 0):
            raise ValueError(f"need rtol > 0 and max_iterations >= 0, got {rtol}, {max_iterations}")
        self.rtol, self.max_iterations, self.recycle = rtol, max_iterations, bool(recycle)
        self.factor: Factor | None = None
        self.factorizations = 0
        self.iterations: list[int] = []
        self._last_step: np.ndarray | None = None

    def __call__(self, A, b, x0=None, preconditioner=None) -> np.ndarray:
        """Solve ``A x = b`` from ``x0``. ``preconditioner``: optional callable returning the matrix
        to factorise when a new factor is needed (default ``A`` itself): a matrix of the sequence
        chosen to be close to the coming ones, e.g. at the middle of a weight schedule."""
        A = sp.csr_matrix(A, dtype=np.float64)
        b = np.asarray(b, np.float64)
        if b.ndim not in (1, 2) or b.shape[0] != A.shape[0] or A.shape[0] != A.shape[1]:
            raise ValueError(f"WarmSolver needs square A (n, n) and b (n,) or (n, k), got {A.shape} and {b.shape}")
        b2 = b[:, None] if b.ndim == 1 else b
        x0 = np.zeros_like(b2) if x0 is None else np.asarray(x0, np.float64).reshape(b2.shape)
        x = self._solve(A, b2, x0, preconditioner)
        self._last_step = x - x0 if self.recycle else None
        return x[:, 0] if b.ndim == 1 else x

    def _solve(self, A, b, x0, preconditioner):
        if self.factor is not None and self.factor.n == A.shape[0] and (x := self._cg(A, b, x0)) is not None:
            return x
        if preconditioner is not None:
            M = sp.csr_matrix(preconditioner(), dtype=np.float64)
            if M.shape != A.shape:
                raise ValueError(f"preconditioner() must return a {A.shape} matrix, got {M.shape}")
            self.factor = factorize(M, check=False)
            self.factorizations += 1
            if (x := self._cg(A, b, x0)) is not None:
                return x
        self.factor = factorize(A, check=False)
        self.factorizations += 1
        self.iterations.append(-1)
        return _host_solve(self.factor, b)

    def _cg(self, A, b, x0):
        """Block PCG on the current factor, from ``x0`` along the last step: x, or None if not converged."""
        last = self._last_step if self._last_step is not None and self._last_step.shape == b.shape else None
        x, it = _pcg(A, b, x0, self.factor, self.rtol, self.max_iterations, last)
        if x is not None:
            self.iterations.append(it)
        return x

    def reset(self) -> None:
        """Drop the current factor: the next call factorises (its ``preconditioner`` or ``A``)."""
        self.factor = None


def _pcg(A, b, x, factor, rtol, max_iterations, direction=None):
    """Block PCG from ``x`` (O'Leary 1980): (x, iterations), or (None, max_iterations) if not converged.

    The columns of ``b`` share ``A`` (x, y, z of a V x V system), so one search direction per column
    is kept and each step minimises the A-norm error of every column over the span of all of them:
    in exact arithmetic never more steps than separate CGs, for the same cost per step (one solve
    with the factor and one product with ``A``, each on all columns at once). In registration it
    takes about 10% fewer steps than column-wise CG (``benchmarks/registration.py``).
    ``direction`` (n, k): first minimise the error over its span (a Galerkin step); the stopping rule
    stays relative to the residual at the given ``x``."""
    x = np.array(x, np.float64, order="C")
    r = np.ascontiguousarray(b - A @ x)
    norms2 = lambda u: np.einsum("ij,ij->j", u, u)
    rr = norms2(r)
    # relative to the starting residual: x0 is a good guess (the previous iterate), and ||b|| mostly
    # measures the positions themselves, not the step still to be solved
    stop2 = np.maximum(rtol * rtol * rr, 1e-28 * norms2(b))
    if direction is not None:
        Ad = A @ direction
        step = _small_solve(direction.T @ Ad, direction.T @ r)
        x += direction @ step
        r -= Ad @ step
        rr = norms2(r)
    z, p, zr_old = np.zeros_like(r), None, None
    with factor._lock:   # one solver workspace; direct calls skip _host_solve's copies
        for it in range(max_iterations + 1):
            if np.all(rr <= stop2):
                return x, it
            if it == max_iterations:
                break
            factor._host.solve(r, z)
            zr = z.T @ r                                   # (k, k) symmetric positive semi-definite
            p = z.copy() if p is None else z + p @ _small_solve(zr_old, zr)
            zr_old = zr
            q = A @ p
            step = _small_solve(p.T @ q, zr)
            x += p @ step
            r -= q @ step
            rr = norms2(r)
    return None, max_iterations


def _small_solve(M, R):
    """``M⁺ R`` for a small symmetric positive semi-definite ``M``: the pseudo-inverse keeps block CG
    going when columns become dependent or one has converged exactly (a zero row and column)."""
    return np.linalg.pinv(M, rcond=1e-12, hermitian=True) @ R


def operator(factor: Factor, dtype=None) -> lx.FunctionLinearOperator:
    """The factorised matrix as a lineax operator on (n,) vectors (BCOO matrix-vector product).

    Tagged symmetric and positive semi-definite. ``dtype`` defaults to JAX's default float
    (float64 under ``jax.enable_x64``). Pair it with :class:`CholmodSolver` in ``lineax.linear_solve``.
    """
    dtype = jnp.dtype(dtype) if dtype is not None else jnp.result_type(float)
    coo = factor.matrix.tocoo()
    mat = jsparse.BCOO((jnp.asarray(coo.data, dtype), jnp.asarray(np.stack([coo.row, coo.col], 1), jnp.int32)),
                       shape=coo.shape, indices_sorted=True, unique_indices=True)
    return lx.FunctionLinearOperator(lambda x: mat @ x, jax.ShapeDtypeStruct((factor.n,), dtype),
                                     (lx.symmetric_tag, lx.positive_semidefinite_tag))


class CholmodSolver(lx.AbstractLinearSolver):
    """A lineax solver that applies a precomputed :class:`Factor` (see :func:`solve`).

    The operator passed to ``lineax.linear_solve`` must represent the factorised matrix (e.g.
    :func:`operator`); only its size is checked, its values are not read. lineax then provides
    forward- and reverse-mode derivatives with respect to ``b`` and vmap. For least squares with a
    tall operator J whose normal matrix ``JᵀJ`` was factorised, use ``lineax.Normal(CholmodSolver(f))``.

    Two layouts of the unknowns are accepted: any pytree with ``n`` entries in all (raveled, the
    factor is the whole matrix), or a single ``(n, k)`` array, for which the operator stands for
    ``A ⊗ I_k``, the factorised ``A`` acting on each of the k columns (e.g. the x, y, z columns of
    (V, 3) positions sharing one V x V Laplacian system): one k-column solve.
    """

    factor: Factor = eqx.field(static=True)

    def _columns(self, structure) -> bool:
        """True when ``structure`` is a single (n, k) array: solve column by column."""
        leaves = jax.tree.leaves(structure)
        return len(leaves) == 1 and len(leaves[0].shape) == 2 and leaves[0].shape[0] == self.factor.n

    def init(self, operator: lx.AbstractLinearOperator, options: dict[str, Any]):
        n = self.factor.n
        square = operator.in_size() == operator.out_size()
        if not square or not (operator.in_size() == n or self._columns(operator.in_structure())):
            raise ValueError(f"CholmodSolver factor is {n}x{n}, operator is "
                             f"{operator.out_size()}x{operator.in_size()} (expected {n}x{n}, or {n}k x {n}k "
                             f"on a single ({n}, k) array)")
        return None

    def compute(self, state, vector, options):
        flat, unflatten = jfu.ravel_pytree(vector)
        if flat.shape[0] != self.factor.n and self._columns(vector):
            leaf, = jax.tree.leaves(vector)
            return jax.tree.unflatten(jax.tree.structure(vector), [solve(self.factor, leaf)]), \
                lx.RESULTS.successful, {}
        return unflatten(solve(self.factor, flat)), lx.RESULTS.successful, {}

    def transpose(self, state, options):
        return state, options  # symmetric

    def conj(self, state, options):
        return state, options  # real

    def assume_full_rank(self):
        return True


# --- internals -------------------------------------------------------------------------------


def _dense_to_sparse(A) -> sp.csr_matrix:
    a = np.asarray(A)
    if a.ndim != 2:
        raise ValueError(f"factorize needs a 2-D matrix, got an array of shape {a.shape}")
    return sp.csr_matrix(a)


def _cholespy(A: sp.csr_matrix):
    from cholespy import CholeskySolverD, MatrixType

    low = sp.tril(A).tocoo()  # CHOLMOD reads only the lower triangle
    try:
        return CholeskySolverD(A.shape[0], np.ascontiguousarray(low.row, np.int32),
                               np.ascontiguousarray(low.col, np.int32),
                               np.ascontiguousarray(low.data, np.float64), MatrixType.COO)
    except (ValueError, RuntimeError) as e:  # cholespy raises ValueError on a non-positive pivot
        raise ValueError(f"factorize needs a positive definite matrix; CHOLMOD failed: {e}") from e


_CVXOPT_LOCK = threading.Lock()


def _has_cvxopt() -> bool:
    import importlib.util

    return importlib.util.find_spec("cvxopt") is not None


class _Cvxopt:
    """CHOLMOD (supernodal, OpenBLAS) from cvxopt behind the ``solve(b, x)`` interface."""

    def __init__(self, A: sp.csr_matrix):
        import cvxopt
        from cvxopt import cholmod

        self._cvxopt = cvxopt           # kept: solve runs once per CG step in WarmSolver's loop
        low = sp.tril(A, format="csc")  # CHOLMOD reads only the lower triangle
        low.sort_indices()
        # column-sorted triplets as cvxopt matrices (buffer copies): cvxopt's own storage order, about
        # half the time of building it from numpy arrays in COO order at 50k unknowns
        cols = np.repeat(np.arange(A.shape[0], dtype=np.int64), np.diff(low.indptr))
        M = cvxopt.spmatrix(cvxopt.matrix(low.data), cvxopt.matrix(low.indices.astype(np.int64)),
                            cvxopt.matrix(cols), A.shape)
        with _CVXOPT_LOCK:
            try:
                self._factor = cholmod.symbolic(M)
                cholmod.numeric(M, self._factor)
            except ArithmeticError as e:  # cvxopt's "not positive definite"; its argument is the column
                raise ValueError(f"factorize needs a positive definite matrix; CHOLMOD (cvxopt) met a non-positive "
                                 f"pivot at column {e}") from e

    def solve(self, b: np.ndarray, x: np.ndarray) -> None:
        X = self._cvxopt.matrix(b)          # a column-major copy, solved in place
        self._cvxopt.cholmod.solve(self._factor, X)
        x[...] = np.asarray(X)


class _SuperLU:
    """SuperLU behind cholespy's ``solve(b, x)`` interface (x written in place)."""

    def __init__(self, A: sp.csr_matrix):
        import scipy.sparse.linalg as spla

        try:
            self._lu = spla.splu(A.tocsc(), permc_spec="MMD_AT_PLUS_A", diag_pivot_thresh=0.0,
                                 options={"SymmetricMode": True})
        except RuntimeError as e:   # "Factor is exactly singular"
            raise ValueError(f"factorize needs a positive definite matrix; SuperLU failed: {e}") from e

    def solve(self, b: np.ndarray, x: np.ndarray) -> None:
        x[...] = self._lu.solve(b)


_HOST_FACTORS = {"cvxopt": _Cvxopt, "cholespy": _cholespy, "superlu": _SuperLU}


_SINGULAR = 1e14   # condition estimate past which fewer than 2 digits of a float64 solve are right


def _probe(factor: Factor) -> None:
    r = np.random.default_rng(0).standard_normal(factor.n)
    x = _host_solve(factor, r[:, None])[:, 0]
    A = factor.matrix
    # max-norms: no BLAS calls (numpy's threaded dot costs more here than the probe solve itself)
    norm_A, norm_x, norm_r = abs(A).sum(axis=1).max(), np.abs(x).max(), np.abs(r).max()
    res = np.abs(A @ x - r).max()
    scale = norm_A * norm_x + norm_r
    if not (np.all(np.isfinite(x)) and res <= 1e-8 * scale):
        raise ValueError(f"factorize: the factor fails a probe solve (relative residual {res / scale:.3g} "
                         f"> 1e-8); the matrix is likely singular or not positive definite")
    # A singular PSD matrix can pass the pivot test on rounding (a pivot of about eps ||A||), and then
    # x = A^-1 r is huge: ||A|| ||x|| / ||r|| is a lower bound on the condition number.
    if norm_A * norm_x > _SINGULAR * norm_r:
        raise ValueError(f"factorize needs a positive definite matrix, but it is numerically singular (condition "
                         f"number at least {norm_A * norm_x / norm_r:.2g} > {_SINGULAR:.0g}); e.g. a Laplacian "
                         f"with no handle or weight that fixes its null space")


def _host_solve(factor: Factor, b: np.ndarray) -> np.ndarray:
    """Host solve of ``b`` (*batch, n, k); batch dims come from vmap ("expand_dims")."""
    n, lead, k = factor.n, b.shape[:-2], b.shape[-1]
    # writable C-order float64 (cholespy rejects read-only, JAX-owned, buffers; it only reads b): copied
    # only when b is not already so, which saves a host caller's large right-hand sides a copy
    rhs = np.require(np.moveaxis(b, -2, 0).reshape(n, -1), np.float64, ["C_CONTIGUOUS", "WRITEABLE"])
    x = np.zeros_like(rhs)
    if rhs.size:
        with factor._lock:
            factor._host.solve(rhs, x)
    return np.moveaxis(x.reshape((n, *lead, k)), 0, -2).astype(b.dtype, copy=False)


def _host_solve_bits(factor: Factor, bits) -> np.ndarray:
    """:func:`_host_solve` on float64 data carried as uint32 pairs (*batch, n, k, 2)."""
    b = np.ascontiguousarray(bits, np.uint32).view(np.float64)[..., 0]
    x = np.ascontiguousarray(_host_solve(factor, b), np.float64)
    return x.view(np.uint32).reshape(*x.shape, 2)


def _apply(factor: Factor, b: Float[Array, "n k"]) -> Float[Array, "n k"]:
    if factor.method in HOST_METHODS and b.dtype == jnp.float64:
        # JAX converts callback operands and results to the callback thread's default dtypes, which
        # a scoped `jax.enable_x64` does not reach (float64 would be rounded to float32): ship the
        # float64 bits as uint32 pairs both ways.
        out = jax.ShapeDtypeStruct((*b.shape, 2), jnp.uint32)
        bits = jax.pure_callback(partial(_host_solve_bits, factor), out, jax.lax.bitcast_convert_type(b, jnp.uint32),
                                 vmap_method="expand_dims")
        return jax.lax.bitcast_convert_type(bits, jnp.float64)
    if factor.method in HOST_METHODS:
        return jax.pure_callback(partial(_host_solve, factor), jax.ShapeDtypeStruct(b.shape, b.dtype), b,
                                 vmap_method="expand_dims")
    csr = factor.matrix
    return _spsolve_columns(jnp.asarray(csr.data, b.dtype), jnp.asarray(csr.indices, jnp.int32),
                            jnp.asarray(csr.indptr, jnp.int32), b)


@partial(jax.custom_vjp, nondiff_argnums=(0,))
def _solve(factor: Factor, b):
    return _apply(factor, b)


def _solve_fwd(factor, b):
    return _apply(factor, b), None


def _solve_bwd(factor, _, x_bar):
    return (_apply(factor, x_bar),)  # A symmetric: A^-T x̄ = A^-1 x̄


_solve.defvjp(_solve_fwd, _solve_bwd)


@jax.custom_batching.custom_vmap
def _spsolve_columns(data, indices, indptr, b):
    # spsolve takes one right-hand side and has no vmap rule: loop over columns.
    cols = jax.lax.map(lambda c: jsparse.linalg.spsolve(data, indices, indptr, c), b.T)
    return cols.T


@_spsolve_columns.def_vmap
def _spsolve_columns_vmap(axis_size, in_batched, data, indices, indptr, b):
    if any(in_batched[:3]):
        raise ValueError("solve: the matrix cannot be batched, only the right-hand sides")
    if not in_batched[3]:
        return _spsolve_columns(data, indices, indptr, b), False
    batch, n, k = b.shape  # fold the vmapped axis into extra columns
    x = _spsolve_columns(data, indices, indptr, jnp.moveaxis(b, 0, 1).reshape(n, batch * k))
    return jnp.moveaxis(x.reshape(n, batch, k), 1, 0), True
