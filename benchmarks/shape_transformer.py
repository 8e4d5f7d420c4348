"""Shape Transformer speed and memory on this machine (thesis Sec. 3.3.1-3.3.2; the issue's two figures).

    python -m benchmarks shape_transformer            # M = 10k, 100k, 500k; training steps; ~6 min on 2 cores
    python -m benchmarks shape_transformer --quick    # small sizes and a small model, for the test

1. **Decoding 500k points in chunks on 2 CPU cores in under 20 s with peak memory under 4 GB.** One code,
   jitted ``st.decode`` (random-init parameters, default Config C = D = 64) at M canonical query points: the
   vertices of SynthFaceDB's "500k" grid through ``sf.face(sf.mean_identity(), uv)`` (499,810 points, mm),
   randomly permuted; M = 500,000 tops them up with 190 randomly repeated vertices, smaller M takes the first M
   of the permutation. Modes "exact" (chunk sizes 5,000 and 20,000, and unchunked for reference) and
   "independent". Every (M, mode, chunk) runs in a **fresh subprocess** that compiles (timed apart), calls once,
   then times ``--repeats`` steady-state calls (median). Its peak RSS (``VmHWM``) is compared with that of a
   baseline subprocess that does the same set-up (imports, params, queries on the device) but never compiles
   or decodes: ``decode_rss`` = peak - baseline. XLA's compiled memory analysis (temp bytes) is beside it.
2. **One encoder+decoder training step at 5k points jitted under 1 s.** ``facejax.train.make_step`` (jitted
   value_and_grad of ``st.loss`` + clip-by-norm 1.0 + optax Adam) on the 5k grid (5,016 vertices): batch 1 with
   N = M = 5,016, and the experiment's training setting, batch 8 with a 1,024-point dart-throwing encoder set
   (``dart_throw`` returns within 1% of the request) and 1,024 random decoder points. Compilation is timed
   apart; the median is over repeats after two warm-up calls, in this process.

"GB" is 10^9 bytes. The machine's load average (``os.getloadavg``) is recorded before and after each row:
other work shares the two cores, so timings under load are upper bounds.
"""

from __future__ import annotations

import json
import os
import pickle
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from benchmarks import _harness

NAME = "shape_transformer"
ROOT = Path(__file__).resolve().parents[1]
DECODE_S, DECODE_BYTES, STEP_S = 20.0, 4e9, 1.0     # the targets
SIZES, QUICK_SIZES = [10_000, 100_000, 500_000], [1_000, 4_000]
CHUNKS, QUICK_CHUNKS = [5000, 20000], [500]
_MARK = "RESULT "


def main(argv: list[str] | None = None) -> Path:
    p = _harness.parser(NAME, __doc__.splitlines()[0])
    p.add_argument("--sizes", default=None, help="comma-separated decoder point counts M (overrides --quick)")
    p.add_argument("--chunks", default=None, help="comma-separated chunk sizes (overrides --quick)")
    p.add_argument("--width", type=int, default=None, help="token width C = code size D (default 64; quick 16)")
    p.add_argument("--blocks", type=int, default=None, help="XCiT blocks (default 4; quick 1)")
    p.add_argument("--repeats", type=int, default=None, help="timed decode calls (default 5; quick 2)")
    p.add_argument("--train-repeats", type=int, default=None, help="timed training steps (default 10; quick 3)")
    p.add_argument("--no-train", action="store_true", help="skip the training-step rows")
    args = p.parse_args(argv)
    q = args.quick
    sizes = _harness.sizes(args.sizes, SIZES, QUICK_SIZES, q)
    chunks = _harness.sizes(args.chunks, CHUNKS, QUICK_CHUNKS, q)
    width = args.width or (16 if q else 64)
    blocks = args.blocks or (1 if q else 4)
    repeats = args.repeats or (2 if q else 5)
    train_repeats = args.train_repeats or (3 if q else 10)
    load_start = os.getloadavg()

    from facejax.data import synthfaces as sf
    from facejax.models import shape_transformer as st
    # the smallest SynthFaceDB grid with at least max(sizes) vertices (face evaluation at 500k takes seconds)
    grid = next((g for g in ("5k", "50k") if len(sf.topology.grid_for(g).uv) >= max(sizes)), "500k")
    canonical = np.asarray(sf.face(sf.mean_identity(), sf.topology.grid_for(grid).uv), np.float32)
    cfg = st.Config(width=width, code=width, blocks=blocks)
    params = jax.device_get(st.init(jax.random.PRNGKey(0), cfg))   # built once, shared with the workers
    rows = []
    print(f"decode: C = D = {width}, {blocks} blocks, queries from the {grid} grid ({len(canonical)} vertices)")
    print(f"{'M':>8} {'mode':>12} {'chunk':>6} {'compile s':>10} {'median s':>9} {'peak MiB':>9} "
          f"{'base MiB':>9} {'decode MiB':>10} {'XLA temp MiB':>12} {'load':>5}")
    with tempfile.TemporaryDirectory() as tmp:
        points, param_file = Path(tmp) / "canonical.npy", Path(tmp) / "params.pkl"
        np.save(points, canonical)
        param_file.write_bytes(pickle.dumps(params))
        common = ["--points", str(points), "--params", str(param_file), "--width", str(width),
                  "--blocks", str(blocks)]
        for m in sizes:
            base = _worker_run(common + ["--m", str(m), "--baseline"])
            runs = [("exact", c) for c in chunks] + [("exact", None)] + [("independent", c) for c in chunks]
            for mode, chunk in runs:
                if chunk is not None and chunk >= m:
                    continue               # one chunk holds everything: the unchunked row covers it
                load = os.getloadavg()[0]
                w = _worker_run(common + ["--m", str(m), "--mode", mode, "--repeats", str(repeats)]
                                + ([] if chunk is None else ["--chunk", str(chunk)]))
                rows.append(_decode_row(m, mode, chunk, w, base, load))
                r = rows[-1]
                print(f"{m:>8} {mode:>12} {str(chunk):>6} {r['compile_s']:>10.2f} {r['median_s']:>9.3f} "
                      f"{_mib(r['rss']['peak_bytes']):>9.0f} {_mib(r['rss']['baseline_bytes']):>9.0f} "
                      f"{_mib(r['rss']['decode_bytes']):>10.0f} {_mib(r['memory']['temp_bytes']):>12.0f} "
                      f"{load:>5.2f}", flush=True)
    if not args.no_train:
        rows += _train_rows(params, cfg, q, train_repeats)
    settings = {"config": {"width": width, "code": width, "blocks": blocks}, "sizes": sizes, "chunks": chunks,
                "repeats": repeats, "train_repeats": train_repeats, "quick": q,
                "queries": f"sf.face(sf.mean_identity(), grid_for({grid!r}).uv), permuted; repeats past "
                           f"{len(canonical)} vertices",
                "targets": {"decode_s": DECODE_S, "decode_peak_bytes": DECODE_BYTES, "step_s": STEP_S},
                "rss": "VmHWM of a fresh subprocess (peak), of one doing the same set-up without compiling or "
                       "decoding (baseline), and of the decoding one before compiling (setup) and after "
                       "compiling; ru_maxrss is kept for reference only: on Linux it carries the parent's peak "
                       "across fork + exec",
                "memory": "XLA compiled memory analysis of the decode (argument + output + temp - alias bytes)",
                "loadavg_start": load_start, "loadavg_end": os.getloadavg()}
    return _harness.write_record(NAME, {"settings": settings, "rows": rows}, args.out)


def _decode_row(m, mode, chunk, w, base, load):
    rss = {"peak_bytes": w["hwm_bytes"], "baseline_bytes": base["hwm_bytes"],
           "decode_bytes": w["hwm_bytes"] - base["hwm_bytes"], "setup_bytes": w["hwm_setup_bytes"],
           "after_compile_bytes": w["hwm_compile_bytes"], "ru_maxrss_bytes": w["ru_maxrss_bytes"]}
    holds = None
    if (m, mode, chunk, w["width"], w["blocks"]) == (500_000, "exact", 5000, 64, 4):   # the setting
        holds = w["timing"]["median_s"] < DECODE_S and w["hwm_bytes"] < DECODE_BYTES
    return _harness.row("decode", {"points": m, "mode": mode, "chunk": chunk, "width": w["width"],
                                   "blocks": w["blocks"]},
                        w["timing"], compile_s=w["compile_s"], first_call_s=w["first_call_s"],
                        end_to_end_s=w["compile_s"] + w["first_call_s"], rss=rss, memory=w["memory"],
                        finite=w["finite"], loadavg_1min=load, holds=holds)


def _train_rows(params, cfg, quick, repeats) -> list[dict]:
    from facejax import train as tr
    from facejax.data import synthfaces as sf
    from facejax.geometry import resample
    from facejax.models import shape_transformer as st

    uv = sf.topology.grid_for("5k").uv
    n_id = 2 if quick else 8
    # neutral faces of random identities; one sf.face call per identity reuses the eager op cache
    shapes = np.stack([np.asarray(sf.face(sf.sample_identity(k), uv))
                       for k in jax.random.split(jax.random.PRNGKey(0), n_id)])
    canonical, offsets, normaliser = st.prepare_dataset(shapes)
    v = canonical.shape[0]
    params = st.with_normaliser(params, normaliser)
    width, blocks = cfg.width, cfg.blocks
    opt = tr.make_optimizer(tr.TrainConfig(lr=1e-4, clip_norm=1.0))
    step = tr.make_step(st.make_loss_fn(cfg), opt)
    state = tr.init_state(params, opt, jax.random.PRNGKey(1))
    key = jax.random.PRNGKey(2)
    settings = [(2, 256, 256)] if quick else [(1, None, None), (8, 1024, 1024)]
    rows = []
    print(f"train step (clip + Adam): C = D = {width}, {blocks} blocks, {st.n_params(params)} params")
    print(f"{'batch':>5} {'N':>5} {'M':>5} {'compile s':>10} {'median s':>9} {'iqr s':>7} {'load':>5}")
    for bsz, n_enc, n_dec in settings:
        enc = None if n_enc is None else np.sort(resample.dart_throw(canonical, n_enc, seed=0))
        sampler = st.make_sampler(canonical, offsets, bsz, encoder_points=enc, decoder_points=n_dec)
        batch = jax.tree.map(jnp.asarray, sampler(0, jax.random.PRNGKey(3)))
        load = os.getloadavg()[0]
        t0 = time.perf_counter()
        compiled = step.lower(state, batch, key).compile()
        compile_s = time.perf_counter() - t0
        t = _harness.time_fn(compiled, state, batch, key, warmup=2, repeats=repeats)
        _, metrics = compiled(state, batch, key)
        sizes = {"batch": bsz, "encoder_points": int(batch["enc_points"].shape[1]),
                 "decoder_points": int(batch["queries"].shape[1]), "vertices": v, "width": width, "blocks": blocks}
        holds = t["median_s"] < STEP_S if (width, blocks) == (64, 4) else None
        rows.append(_harness.row("train_step", sizes, t, compile_s=compile_s, memory=_harness.peak_memory(compiled),
                                 loss=float(metrics["loss"]), finite=bool(metrics["finite"]),
                                 loadavg_1min=load, loadavg_1min_after=os.getloadavg()[0], holds=holds))
        print(f"{bsz:>5} {sizes['encoder_points']:>5} {sizes['decoder_points']:>5} {compile_s:>10.2f} "
              f"{t['median_s']:>9.3f} {t['spread']['iqr_s']:>7.3f} {load:>5.2f}", flush=True)
    return rows


def _mib(b):
    return b / 2 ** 20


# --- the decode worker: one fresh process per measurement ----------------------------------------

def _worker_run(args: list[str]) -> dict:
    cmd = [sys.executable, "-m", "benchmarks.shape_transformer", "--worker"] + args
    out = subprocess.run(cmd, cwd=ROOT, check=True, capture_output=True, text=True)
    line = next(ln for ln in reversed(out.stdout.splitlines()) if ln.startswith(_MARK))
    return json.loads(line[len(_MARK):])


def _hwm_bytes() -> int:
    """Peak resident set size of this process so far (Linux VmHWM; ru_maxrss elsewhere)."""
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("VmHWM:"):
                    return int(line.split()[1]) * 1024
    except OSError:
        pass
    return _ru_maxrss_bytes()


def _ru_maxrss_bytes() -> int:
    import resource
    scale = 1 if sys.platform == "darwin" else 1024     # bytes on macOS, kilobytes on Linux
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * scale


def worker(argv: list[str]) -> dict:
    """Set up params and M queries; unless ``--baseline``, compile and time one decode. Prints the result."""
    import argparse

    from facejax.models import shape_transformer as st
    p = argparse.ArgumentParser()
    p.add_argument("--points", required=True)
    p.add_argument("--params", required=True)
    p.add_argument("--m", type=int, required=True)
    p.add_argument("--width", type=int, required=True)
    p.add_argument("--blocks", type=int, required=True)
    p.add_argument("--mode", default="exact")
    p.add_argument("--chunk", type=int, default=None)
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--baseline", action="store_true")
    a = p.parse_args(argv)

    canonical = np.load(a.points)
    v = len(canonical)
    rng = np.random.default_rng(0)
    perm = rng.permutation(v)
    idx = perm[:a.m] if a.m <= v else np.concatenate([perm, rng.choice(v, a.m - v)])
    cfg = st.Config(width=a.width, code=a.width, blocks=a.blocks)
    centre = canonical.mean(0)
    radius = float(np.sqrt(np.mean(np.sum((canonical - centre) ** 2, -1))))
    params = pickle.loads(Path(a.params).read_bytes())
    params = jax.device_put(st.with_normaliser(params, st.Normaliser(centre, radius, 1.0)))
    queries = jnp.asarray(canonical[idx][None])
    z = jax.random.normal(jax.random.PRNGKey(1), (1, cfg.code))
    jax.block_until_ready((params, queries, z))
    res = {"width": a.width, "blocks": a.blocks, "hwm_setup_bytes": _hwm_bytes()}
    if not a.baseline:
        f = jax.jit(lambda prm, z, q: st.decode(prm, cfg, z, q, chunk_size=a.chunk, mode=a.mode))
        t0 = time.perf_counter()
        compiled = f.lower(params, z, queries).compile()
        res["compile_s"] = time.perf_counter() - t0
        res["hwm_compile_bytes"] = _hwm_bytes()
        res["memory"] = _harness.peak_memory(compiled)
        t0 = time.perf_counter()
        out = jax.block_until_ready(compiled(params, z, queries))
        res["first_call_s"] = time.perf_counter() - t0
        res["finite"] = bool(jnp.all(jnp.isfinite(out)))
        del out
        res["timing"] = _harness.time_fn(compiled, params, z, queries, warmup=0, repeats=a.repeats)
    res["hwm_bytes"] = _hwm_bytes()
    res["ru_maxrss_bytes"] = _ru_maxrss_bytes()
    print(_MARK + json.dumps(res), flush=True)
    return res


if __name__ == "__main__":
    if sys.argv[1:2] == ["--worker"]:
        worker(sys.argv[2:])
    else:
        main()
