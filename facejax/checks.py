"""Shared argument checks for the public boundaries of facejax: concrete or traced, finite, integer
range, point sets, last-axis length, PRNG keys.

Every check raises ``ValueError`` saying what was expected and what was found, with the argument's
``name`` first, so messages read ``"<name> must ..."``.

Under ``jit``, ``grad`` or ``vmap`` an array argument is a tracer whose values are unknown while the
function is traced. Shape, dtype and type checks run there as anywhere (shapes are static). Checks of
*values* (finiteness) need a concrete array: they run on concrete inputs, including concrete arrays
closed over inside a trace, and are skipped on tracers, so jitted code keeps working; each docstring
says which. :func:`finite` can instead check a traced array at run time with ``equinox.error_if``
(``traced="error"``, the way optimistix reports a failed solve). Static arguments that must be known
while tracing (integer counts, host-side arrays) are refused when traced, with a message saying so.

This is a bottom-layer module: it imports numpy, jax and equinox only, never the rest of facejax.
"""

from __future__ import annotations

import numbers

import jax
import jax.numpy as jnp
import numpy as np

__all__ = ["is_concrete", "concrete", "require_concrete", "finite", "integer", "points", "last_axis",
           "prng_key"]

# Rows of at most this many entries are printed in full by :func:`finite`.
_SHOW_ROW = 8


# ------------------------------------------------------------------------------------ concrete or traced

def is_concrete(*xs) -> bool:
    """True when none of ``xs`` is a JAX tracer, i.e. their values can be read now (numpy arrays,
    Python scalars, concrete ``jax.Array``s, including ones closed over inside a trace). Any object
    is accepted; never raises; runs under jit (where a traced argument gives False)."""
    return not any(isinstance(x, jax.core.Tracer) for x in xs)


def concrete(x) -> np.ndarray | None:
    """``x`` as a numpy array, or None when it is a tracer (its value unknown at trace time). Runs under
    jit; raises only what ``np.asarray`` raises for an object that is not array-like."""
    if isinstance(x, jax.core.Tracer):
        return None
    return np.asarray(x)


def require_concrete(x, name: str, why: str) -> np.ndarray:
    """``x`` as a numpy array; raises ValueError ``"<name> must be a concrete array (<why>), got a traced
    value"`` when it is a tracer. For host-side arguments (topology, layouts built with numpy/scipy):
    such a function cannot be traced with ``x`` as a traced argument; pass ``x`` as a constant or call
    it outside jit."""
    if isinstance(x, jax.core.Tracer):
        raise ValueError(f"{name} must be a concrete array ({why}), got a traced value")
    return np.asarray(x)


# ------------------------------------------------------------------------------------------- finite

def finite(x, name: str, *, what: str | None = None, traced: str = "skip"):
    """Check that every entry of array-like ``x`` (any shape, numeric or bool dtype) is finite; returns
    ``x`` unchanged (or, see ``traced``, wrapped).

    Raises ValueError for a non-numeric dtype (``"<name> must hold numbers, ..."``) or for NaN / inf:
    ``"<name> must be finite, got NaN or inf in <what> <i>"``, where ``i`` is the first index along
    axis 0 holding one and ``what`` names that axis (e.g. ``"frame"``, ``"point"``; default
    ``"entry"`` for 1-D and ``"row"`` for 2-D ``x``). A short row of 2-D ``x`` is printed after a
    colon; for 3-D and up the full index of the first bad entry is given (alone when ``what`` is None).

    Under jit: ``traced="skip"`` (default) returns a traced ``x`` unchecked, so jitted code paths keep
    working. ``traced="error"`` returns ``equinox.error_if(x, ...)`` instead: running the compiled
    function then fails (``jax.errors.JaxRuntimeError`` carrying the message; equinox's
    ``EQX_ON_ERROR`` setting applies) when the traced ``x`` holds NaN or inf. Use the returned array,
    or the check is dead code. Concrete ``x`` is checked at once in both modes, also inside a trace.
    """
    if traced not in ("skip", "error"):
        raise ValueError(f"traced must be 'skip' or 'error', got {traced!r}")
    if isinstance(x, jax.core.Tracer):
        if traced == "skip":
            return x
        import equinox as eqx                 # only here: importing it costs ~0.4 s

        return eqx.error_if(x, ~jnp.all(jnp.isfinite(x)), f"{name} must be finite, got NaN or inf")
    if isinstance(x, jax.Array) and jnp.issubdtype(x.dtype, jnp.number):
        # Reduce on the device first, so the common all-finite case moves one bool, not the array. Inside
        # a trace even a concrete array gives a traced result: fall through to numpy then.
        ok = jnp.all(jnp.isfinite(x))
        if not isinstance(ok, jax.core.Tracer) and bool(ok):
            return x
    a = np.asarray(x)
    if not (jnp.issubdtype(a.dtype, jnp.number) or a.dtype == np.bool_):
        raise ValueError(f"{name} must hold numbers, got dtype {a.dtype}")
    bad = ~np.isfinite(a)
    if not bad.any():
        return x
    if a.ndim == 0:
        raise ValueError(f"{name} must be finite, got NaN or inf ({a.item()})")
    idx = [int(i) for i in np.argwhere(bad)[0]]
    if what is None and a.ndim > 2:
        raise ValueError(f"{name} must be finite, got NaN or inf at index {idx}")
    msg = f"{name} must be finite, got NaN or inf in {what or ('entry' if a.ndim == 1 else 'row')} {idx[0]}"
    if a.ndim == 2 and a.shape[1] <= _SHOW_ROW:
        msg += f": {a[idx[0]].tolist()}"
    elif a.ndim > 2:
        msg += f" (first at index {idx})"
    raise ValueError(msg)


# ------------------------------------------------------------------------------------------ integer

def integer(x, name: str, lo: int | None = 0, hi: int | None = None) -> int:
    """``x`` as a Python int after checking it is an integer in ``[lo, hi]`` (either bound None = open).

    Accepts Python ints and numpy integer scalars (``numbers.Integral``); rejects ``bool`` (a bool is
    not a count), floats, even integral ones (``2.0``), and arrays. Raises ValueError ``"<name> must be
    an integer >= lo, got ..."`` (or ``in [lo, hi]``, ``<= hi``). Meant for static arguments (counts,
    sizes, seeds): a traced value is refused with a message saying to pass it statically, so under jit
    the argument must be static (``static_argnums``) or closed over.
    """
    if isinstance(x, jax.core.Tracer):
        raise ValueError(f"{name} must be a concrete integer, got a traced value (pass it as a static argument)")
    ok = isinstance(x, numbers.Integral) and not isinstance(x, bool)
    ok = ok and (lo is None or x >= lo) and (hi is None or x <= hi)
    if not ok:
        rng = ("" if lo is None and hi is None else f" >= {lo}" if hi is None else f" <= {hi}" if lo is None
               else f" in [{lo}, {hi}]")
        raise ValueError(f"{name} must be an integer{rng}, got {x!r}")
    return int(x)


# ------------------------------------------------------------------------------------------- points

def points(x, name: str, n: int | None = None, dim: int = 3, *, lead: int | None = 0):
    """A non-empty set of ``dim``-D points: ``(N, dim)`` for ``lead=0``, ``(B, N, dim)`` for ``lead=1``,
    any leading axes ``(..., N, dim)`` for ``lead=None``; with ``n`` given, ``N`` must equal ``n``.

    Returns a floating array of the same kind as ``x``: a ``jax.Array`` (or tracer) stays one, anything
    else becomes a numpy array; floating dtypes are kept, integer ones become float32. Raises ValueError
    for a wrong shape (``"<name> must be an (N, 3) array of points, got shape ..."``), a wrong point
    count (``"<name> must have <n> points, got ..."``), an empty set (``"... is an empty point set"``),
    a dtype that is neither integer nor floating (bool, complex, object), or NaN / inf (via
    :func:`finite`, concrete values only: skipped under jit, where shapes and dtypes are still checked).
    """
    if not isinstance(x, (jax.Array, jax.core.Tracer)):
        x = np.asarray(x)
    shape = tuple(x.shape)
    spec = ("..., " if lead is None else "B, " * lead) + f"{'N' if n is None else n}, {dim}"
    if len(shape) < 2 or (lead is not None and len(shape) != lead + 2) or shape[-1] != dim:
        raise ValueError(f"{name} must be an ({spec}) array of points, got shape {shape}")
    if n is not None and shape[-2] != n:
        raise ValueError(f"{name} must have {n} points, got {shape[-2]} (shape {shape})")
    if x.size == 0:
        raise ValueError(f"{name} is an empty point set, got shape {shape}")
    if jnp.issubdtype(x.dtype, jnp.integer):
        x = x.astype(np.float32)
    elif not jnp.issubdtype(x.dtype, jnp.floating):
        raise ValueError(f"{name} must be a real (integer or floating) array, got dtype {x.dtype}")
    return finite(x, name, what="point" if len(shape) == 2 else None)


# ---------------------------------------------------------------------------------------- last axis

def last_axis(x, name: str, n: int, *, dtype=jnp.float32):
    """``x`` (..., n), at least 1-D, as a jnp array of ``dtype`` (float32 by default, the dtype of model
    parameters), checked finite.

    Raises ValueError ``"<name> must have a last axis of length <n>, got shape ..."`` or, for NaN / inf,
    as :func:`finite`. Under jit the shape is checked and the finiteness check is skipped.
    """
    x = jnp.asarray(x, dtype)
    if x.ndim < 1 or x.shape[-1] != n:
        raise ValueError(f"{name} must have a last axis of length {n}, got shape {x.shape}")
    return finite(x, name)


# ------------------------------------------------------------------------------------------ PRNG key

def prng_key(key, name: str = "key"):
    """Check that ``key`` is exactly one PRNG key: a typed key of shape ``()`` (``jax.random.key(i)``)
    or a raw uint32 key of shape ``(2,)`` (``jax.random.PRNGKey(i)``); returns it unchanged. A batch of
    keys, an int seed or anything else raises ValueError naming the type, shape and dtype found. Only
    the shape and dtype are read, so this runs under jit on traced keys too."""
    dtype, shape = getattr(key, "dtype", None), getattr(key, "shape", None)
    if dtype is not None and jax.dtypes.issubdtype(dtype, jax.dtypes.prng_key):
        ok = shape == ()
    else:
        ok = dtype is not None and np.dtype(dtype) == np.uint32 and shape == (2,)
    if not ok:
        raise ValueError(f"{name} must be one PRNG key (jax.random.key(i) or jax.random.PRNGKey(i)), got "
                         f"{type(key).__name__} with shape {shape} and dtype {dtype}")
    return key
