"""The two-step retarget (issue 6): seconds per frame over a 100-frame performance at 95k vertices.

Problem: two SynthFaceDB identities on the ``--resolution`` grid (95k by default), rigs of the first
20 expressions, a layout of ``--patches`` patches sampled in UV (shared by both characters) grown by
6 rings, and a ``--frames``-frame
"dialogue" performance of the source with residual head motion (up to 5 degrees / 5 mm) and 0.1 mm
noise. Ground truth: the target identity under the same blendweights.

Rows (each one call of :func:`facejax.retarget.pipeline.retarget` on the whole performance, after a
warm-up call on a few frames that compiles everything; frames batched in the patch fit, the ALM
fitted frame by frame):

- ``two_step``: patch fit + transfer + ALM fit + stitch with the default stopping rule (at most 20
  LM steps; relative decrease 1e-6 or no patch vertex moving more than 1e-3 mm);
- ``two_step_thesis_rule``: the same with the thesis's rule alone (at most 20 LM steps, relative
  decrease 1e-6), with ``deviation_mm``: how far ``two_step``'s meshes are from these (mean, max);
- ``local_only``: patch fit + transfer + blend, no ALM.

Each row has ``per_frame_s`` and the mean / 95th-percentile error against ground truth (mm).
``setup_s``: :func:`~facejax.retarget.pipeline.prepare` (layout, models, factorisation, skull rays,
ALM). Issue 6's figure: at most 1 s per frame for the whole two-step retarget at 95k vertices,
20 shapes and 400 patches on 2 CPU cores.
"""

from __future__ import annotations

import time

import jax
import jax.numpy as jnp
import numpy as np

from benchmarks import _harness
from facejax.data import synthfaces as sf
from facejax.data.synthfaces import performance as perf
from facejax.retarget import evaluation, pipeline
from facejax.synth.regions import skull_mesh

NAME = "retargeting"
TARGET_SECONDS_PER_FRAME = 1.0
N_RIG = 20


def problem(resolution: str, frames: int, seed: int = 0):
    """Rigs S, T (20, V, 3), faces, target skull, source frames (F, V, 3) and ground truth (F, V, 3)."""
    top = sf.topology.grid_for(resolution)
    ids = sf.sample_identities(jax.random.PRNGKey(seed), 2)
    rigs = np.asarray(sf.faces_for(ids, top.uv, jnp.eye(sf.N_EXPRESSIONS)[:N_RIG]), np.float32)
    key = jax.random.PRNGKey(seed + 1)
    b = perf.performance(key, frames, "dialogue")
    both = np.asarray(sf.faces_for(ids, top.uv, b), np.float32)                   # (2, F, V, 3)
    rot, trans = perf.head_motion(jax.random.fold_in(key, 1), frames, max_rotation_deg=5.0,
                                            max_translation_mm=5.0)
    src = np.asarray(perf.apply_rigid(jnp.asarray(both[0]), rot, trans))
    src = src + np.random.default_rng(seed).normal(0.0, 0.1, src.shape).astype(np.float32)
    skull = skull_mesh(jax.tree.map(lambda a: a[1], ids), top)
    return rigs[0], rigs[1], top, skull, src, both[1]


def main(argv: list[str] | None = None):
    p = _harness.parser(NAME, __doc__)
    p.add_argument("--resolution", default=None, help="grid: 5k, 50k or 95k (default 95k, 5k with --quick)")
    p.add_argument("--patches", type=int, default=None)
    p.add_argument("--frames", type=int, default=None)
    args = p.parse_args(argv)
    res = args.resolution or ("5k" if args.quick else "95k")
    n_patches = args.patches or (100 if args.quick else 400)
    frames = args.frames or (10 if args.quick else 100)
    S, T, top, skull, X, truth = problem(res, frames)
    t0 = time.perf_counter()
    rt = pipeline.prepare(S, T, top.faces, skull=skull, uv=top.uv, n_patches=n_patches, overlap_rings=6)
    setup_s = time.perf_counter() - t0
    sizes = {"vertices": int(S.shape[1]), "shapes": N_RIG, "patches": int(rt.layout.n_patches), "frames": frames,
             "overlap_rings": 6, "max_patch": int(rt.layout.index.shape[1])}
    print(f"{sizes}: setup {setup_s:.1f} s", flush=True)
    variants = [("two_step", dict(use_alm=True)), ("two_step_thesis_rule", dict(use_alm=True, xtol_mm=0.0)),
                ("local_only", dict(use_alm=False))]
    rows, outs = [], {}
    for name, kw in variants:
        jax.block_until_ready(pipeline.retarget(rt, X[:17], **kw))             # compile (batches of 16)
        t0 = time.perf_counter()
        out = jax.block_until_ready(pipeline.retarget(rt, X, **kw))
        total = time.perf_counter() - t0
        outs[name] = out
        err = np.asarray(evaluation.per_vertex_error(out, truth))
        per_frame = total / frames
        r = _harness.row(name, sizes, {"median_s": total, "runs": 1, "times_s": [total]}, per_frame_s=per_frame,
                         mean_error_mm=float(err.mean()), p95_error_mm=float(np.percentile(err, 95)), **kw,
                         meets_target=bool(per_frame <= TARGET_SECONDS_PER_FRAME) if kw.get("use_alm") else None)
        if name == "two_step_thesis_rule":
            dev = np.asarray(evaluation.per_vertex_error(outs["two_step"], out))
            r["deviation_mm"] = {"mean": float(dev.mean()), "max": float(dev.max())}
            print(f"two_step vs thesis rule: mean {dev.mean():.5f} mm, max {dev.max():.4f} mm", flush=True)
        rows.append(r)
        print(f"{name}: {per_frame:.3f} s/frame ({total:.1f} s for {frames}), error mean {err.mean():.3f} mm, "
              f"p95 {np.percentile(err, 95):.3f} mm", flush=True)
    neutral = np.asarray(evaluation.per_vertex_error(np.broadcast_to(T[0], truth.shape), truth))
    print(f"target neutral (no retarget): error mean {neutral.mean():.3f} mm", flush=True)
    return _harness.write_record(NAME, {"settings": {"target_seconds_per_frame": TARGET_SECONDS_PER_FRAME,
                                                     "resolution": res, "setup_s": setup_s,
                                                     "neutral_error_mm": float(neutral.mean())},
                                        "rows": rows}, args.out)


if __name__ == "__main__":
    main()
