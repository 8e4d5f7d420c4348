"""Timing, memory and JSON-record helpers shared by the benchmarks.

A benchmark times its function and its peer in the same process (so their ratio survives a noisy
machine) with :func:`time_fn`, measures compiled memory with :func:`peak_memory`, and writes one
record per benchmark file with :func:`write_record`:

    {"name", "timestamp", "machine": machine_info(), "rows": [row, ...], ...settings}

A row holds ``name``, ``sizes`` (dict), ``median_s``, ``spread`` ({q1_s, q3_s, iqr_s, min_s, max_s}),
``runs``, ``times_s``; where a peer exists ``peer`` ({name, median_s, spread, runs}) and
``ratio`` = median_s / peer median_s (< 1: ours is faster). A side that was not run carries
``skipped`` (the reason) in the row or in ``peer``.
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import platform
import statistics
import time
from pathlib import Path

import jax
import numpy as np

__all__ = ["time_fn", "peak_memory", "available_memory_bytes", "machine_info", "write_record", "row", "parser",
           "RESULTS_DIR"]

RESULTS_DIR = Path(__file__).resolve().parent / "results"


def time_fn(fn, *args, warmup: int = 2, repeats: int = 10, max_seconds: float | None = None) -> dict:
    """Wall-clock seconds of ``fn(*args)``, blocking on its (pytree) result every call.

    ``warmup`` untimed calls first (compilation, caches), then ``repeats`` timed calls; with
    ``max_seconds`` the timed loop stops early once that much time is spent and at least 3 runs
    are done, so slow sizes stay affordable. Returns ``{"median_s", "spread": {"q1_s", "q3_s",
    "iqr_s", "min_s", "max_s"}, "runs", "times_s"}``.
    """
    if repeats < 1 or warmup < 0:
        raise ValueError(f"need repeats >= 1 and warmup >= 0, got repeats={repeats}, warmup={warmup}")
    for _ in range(warmup):
        jax.block_until_ready(fn(*args))
    times: list[float] = []
    start = time.perf_counter()
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn(*args))
        times.append(time.perf_counter() - t0)
        if max_seconds is not None and len(times) >= 3 and time.perf_counter() - start > max_seconds:
            break
    q1, q3 = (float(q) for q in np.percentile(times, [25, 75]))
    return {"median_s": statistics.median(times),
            "spread": {"q1_s": q1, "q3_s": q3, "iqr_s": q3 - q1, "min_s": min(times), "max_s": max(times)},
            "runs": len(times), "times_s": times}


def peak_memory(fn, *args) -> dict | None:
    """Memory of ``jax.jit(fn)`` compiled for ``args``, from XLA's memory analysis, without running it.

    ``fn`` may also be an already compiled executable (``jax.jit(f).lower(*args).compile()``), so a
    benchmark can time and measure one compilation. ``total_bytes`` = argument + output + temp -
    alias bytes: the buffers the executable needs live at its peak (temp is XLA's scratch, e.g. an
    attention matrix; alias subtracts donated inputs counted as both argument and output). It is a
    static buffer-assignment figure, not a measured RSS, and excludes the compiled code. Returns
    ``None`` where the backend gives no analysis.
    """
    compiled = fn if isinstance(fn, jax.stages.Compiled) else jax.jit(fn).lower(*args).compile()
    stats = compiled.memory_analysis()
    if stats is None:
        return None
    out = {"argument_bytes": int(stats.argument_size_in_bytes), "output_bytes": int(stats.output_size_in_bytes),
           "temp_bytes": int(stats.temp_size_in_bytes), "alias_bytes": int(stats.alias_size_in_bytes)}
    out["total_bytes"] = out["argument_bytes"] + out["output_bytes"] + out["temp_bytes"] - out["alias_bytes"]
    return out


def available_memory_bytes() -> int | None:
    """Physical memory currently available to this process's machine (Linux), or ``None``."""
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except OSError:
        pass
    return None


def machine_info() -> dict:
    """Platform, CPU count, Python/JAX versions and JAX devices of this process."""
    return {"platform": platform.platform(), "machine": platform.machine(), "processor": platform.processor(),
            "cpu_count": os.cpu_count(), "python": platform.python_version(), "jax": jax.__version__,
            "backend": jax.default_backend(), "devices": [str(d) for d in jax.devices()]}


def row(name: str, sizes: dict, timing: dict | None = None, *, peer_name: str | None = None,
        peer_timing: dict | None = None, peer_skipped: str | None = None, skipped: str | None = None,
        **extra) -> dict:
    """One result row from :func:`time_fn` outputs; ``extra`` keys (e.g. memory, GFLOP/s) are kept.

    ``skipped`` / ``peer_skipped`` give the reason a side was not run.
    """
    r = {"name": name, "sizes": dict(sizes)}
    if skipped is not None:
        r["skipped"] = skipped
    if timing is not None:
        r.update(timing)
    if peer_name is not None:
        r["peer"] = {"name": peer_name}
        if peer_skipped is not None:
            r["peer"]["skipped"] = peer_skipped
        if peer_timing is not None:
            r["peer"].update({k: peer_timing[k] for k in ("median_s", "spread", "runs")})
            if timing is not None:
                r["ratio"] = timing["median_s"] / peer_timing["median_s"]
    r.update(extra)
    return r


def write_record(name: str, record: list[dict] | dict, out_dir: str | os.PathLike | None = None) -> Path:
    """Write ``{"name", "timestamp", "machine", "rows", ...}`` to ``OUT_DIR/NAME.json`` (default
    ``benchmarks/results``) and return the path. ``record`` is the list of rows, or a dict holding
    ``"rows"`` and any further fields (e.g. settings)."""
    body = {"rows": list(record)} if isinstance(record, list) else dict(record)
    if "rows" not in body:
        raise ValueError(f"record must be a list of rows or a dict with 'rows', got keys {sorted(body)}")
    out = Path(out_dir) if out_dir is not None else RESULTS_DIR
    out.mkdir(parents=True, exist_ok=True)
    full = {"name": name, "timestamp": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
            "machine": machine_info(), **body}
    path = out / f"{name}.json"
    path.write_text(json.dumps(full, indent=2) + "\n")
    return path


def parser(name: str, description: str) -> argparse.ArgumentParser:
    """Argument parser with the options every benchmark takes: ``--quick`` and ``--out DIR``."""
    p = argparse.ArgumentParser(prog=f"python -m benchmarks {name}", description=description)
    p.add_argument("--quick", action="store_true", help="small sizes only, for a fast check")
    p.add_argument("--out", default=None, help=f"output folder for {name}.json (default {RESULTS_DIR})")
    return p


def sizes(arg: str | None, full, quick, is_quick: bool) -> list[int]:
    """Problem sizes: the comma-separated ``--sizes`` value if given, else the quick or full list."""
    return [int(x) for x in arg.split(",")] if arg else list(quick if is_quick else full)
