"""Identity rigs (:func:`facejax.data.ict.rig.build`) built in worker processes.

A rig's deformation transfer is about 0.25 s of host work per identity on this machine's cores, and
most of it (cholespy's factorisation and its 159-column solve) holds the GIL: two threads build two
rigs no faster than one (``experiments/face_models.py``'s speed figure). Worker processes do overlap,
with each other and with the JAX evaluation in the calling process.

The workers are started with ``spawn`` (JAX in the caller is multithreaded, so ``fork`` is unsafe). As
with any ``spawn`` pool, a script that builds many rigs must keep its top-level work under
``if __name__ == "__main__":``; ``ICTFaceModel(rig_processes=False)`` turns the workers off. A pool is kept
per model source and mechanisms for the life of the process (starting one costs about 4 s: importing
the package and loading the model in each worker).
"""

from __future__ import annotations

import multiprocessing
import os
import threading
import time
import warnings
from collections.abc import Iterator, Sequence
from concurrent.futures import ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool

import numpy as np

__all__ = ["worker_count", "build_all", "start"]

MAX_WORKERS = 4          # each worker holds the model (about 0.3 GB); more than 4 gains little at 0.05 s/rig of JAX work
AHEAD_PER_WORKER = 2     # rigs in flight per worker: keeps every worker busy, bounds memory (23 MB a rig)

_pools: dict = {}
_pools_lock = threading.Lock()
_state: dict = {}        # in a worker: the model data and the mechanisms it builds with


def worker_count() -> int:
    """Worker processes a pool starts: the cores this process may use, at most :data:`MAX_WORKERS`."""
    try:
        cores = len(os.sched_getaffinity(0))
    except AttributeError:       # not on Linux
        cores = os.cpu_count() or 1
    return max(1, min(cores, MAX_WORKERS))


def _init(source, transfer: bool, jaw: bool) -> None:
    from threadpoolctl import threadpool_limits

    from facejax.data.ict import rig

    # one BLAS thread per worker: the workers already fill the cores, and OpenBLAS's idle threads spin
    threadpool_limits(1)

    _state.update(data=rig.model_data(source), transfer=transfer, jaw=jaw)


def _build(shape_weights: np.ndarray) -> tuple:
    from facejax.data.ict import rig

    kit, an, st = _state["data"]
    return tuple(rig.build(kit, an, st, shape_weights, transfer=_state["transfer"], jaw=_state["jaw"]))


def _pid() -> int:
    time.sleep(0.2)      # long enough that each worker of the pool takes one
    return os.getpid()


def start(source, transfer: bool, jaw: bool) -> None:
    """Start the pool for (source, mechanisms) now and wait until every worker has loaded the model (what
    the first :func:`build_all` would otherwise pay). No-op when it is already running."""
    pool, seen = _pool(source, transfer, jaw), set()
    for _ in range(8):
        seen |= {f.result() for f in [pool.submit(_pid) for _ in range(worker_count())]}
        if len(seen) >= worker_count():
            return


def _pool(source, transfer: bool, jaw: bool) -> ProcessPoolExecutor:
    key = (source, transfer, jaw)
    with _pools_lock:
        pool = _pools.get(key)
        if pool is None:
            pool = ProcessPoolExecutor(worker_count(), mp_context=multiprocessing.get_context("spawn"),
                                       initializer=_init, initargs=key)
            _pools[key] = pool
        return pool


def _drop(key) -> None:
    with _pools_lock:
        pool = _pools.pop(key, None)
    if pool is not None:
        pool.shutdown(wait=False, cancel_futures=True)


def build_all(source, transfer: bool, jaw: bool, shape_weights: Sequence[np.ndarray]) -> Iterator[tuple | None]:
    """The rigs of ``shape_weights`` (each (100,) float32), in order, built in worker processes; at most
    :data:`AHEAD_PER_WORKER` per worker in flight. If the workers cannot run (a pool that breaks, as when
    a script without a ``__main__`` guard is re-imported by ``spawn``), warns once and yields None for each
    remaining rig: the caller builds those itself."""
    key = (source, transfer, jaw)
    todo = [np.asarray(w, np.float32) for w in shape_weights]
    try:
        pool = _pool(*key)
        window = AHEAD_PER_WORKER * worker_count()
        ahead = [pool.submit(_build, w) for w in todo[:window]]
    except (BrokenProcessPool, OSError, RuntimeError) as e:
        _warn(key, e)
        yield from (None for _ in todo)
        return
    for i in range(len(todo)):
        try:
            rig = ahead[i].result()
            if i + window < len(todo):
                ahead.append(pool.submit(_build, todo[i + window]))
        except (BrokenProcessPool, OSError, RuntimeError) as e:
            _warn(key, e)
            yield from (None for _ in todo[i:])
            return
        yield rig


def _warn(key, error) -> None:
    _drop(key)
    warnings.warn(f"facejax.data.ict: rig worker processes failed ({type(error).__name__}: {error}); building "
                  f"rigs in this process instead (a script must keep its work under "
                  f"`if __name__ == \"__main__\":` for spawn workers; ICTFaceModel(rig_processes=False) turns them off)",
                  RuntimeWarning, stacklevel=3)
