"""SDFM training time on the embedded default database (issue 7): the validation curve against wall clock.

    python -m benchmarks sdfm_training                 # 30,000 steps, ~30 min on 2 cores
    python -m benchmarks sdfm_training --quick         # a small database, a few hundred steps

The model is the thesis's (n_id 32, n_exp 256, XYZRGB, Adam 5e-4 at a constant rate, batch 32) on the
training set of ``experiments/sdfm.py`` (every expression of the 200 training identities with albedo,
plus every 10th frame of the training performances). Every ``--eval-every`` steps the mean vertex error
(mm) of the 24 validation identities in all 24 expressions is recorded with the training wall clock so
far (compilation included, the evaluations themselves excluded). "Final" is the mean of the last three
evaluations; the record gives the first time the curve came within 10% of it. Issue 7 asks for that in
under 20 minutes on 2 CPU cores; the run is longer than that so the final value is not the 20-minute
value by construction.
"""

from __future__ import annotations

import sys
from dataclasses import replace
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))   # experiments/ is a top-level package

from benchmarks import _harness  # noqa: E402
from experiments import sdfm as ex  # noqa: E402
from facejax.models import sdfm  # noqa: E402

TARGET_S = 20 * 60
WITHIN = 0.10


def within_time(evals: list[dict], within: float = WITHIN, tail: int = 3) -> tuple[float, float | None]:
    """(final, first train_seconds at which val_mm <= (1 + within) * final); final = mean of the last
    ``tail`` evaluations."""
    if not evals:
        raise ValueError("no evaluations recorded")
    final = float(np.mean([e["val_mm"] for e in evals[-tail:]]))
    hit = next((e["train_seconds"] for e in evals if e["val_mm"] <= (1.0 + within) * final), None)
    return final, hit


def main(argv=None) -> Path:
    ap = _harness.parser("sdfm_training", __doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=None)
    ap.add_argument("--eval-every", type=int, default=None)
    args = ap.parse_args(argv)
    preset = ex.PRESETS["quick"] if args.quick else ex.PRESETS["default"]
    cfg = replace(ex.Config(**preset), schedule="constant", figures=False)
    steps = args.steps or (200 if args.quick else 30000)
    every = args.eval_every or (50 if args.quick else 1000)
    cfg = replace(cfg, steps=steps)
    data = ex.load_data(cfg, progress=False)
    mcfg = sdfm.Config()
    _, history, evals, seconds = ex.train_model(data, mcfg, cfg, progress=False, eval_every=every)
    curve = [{"step": e["step"], "train_seconds": e["eval"]["train_seconds"], "val_mm": e["eval"]["val_mm"]}
             for e in evals]
    final, hit = within_time(curve)
    row = _harness.row("sdfm_train_to_10pct", {"vertices": int(data.db.uv.shape[0]),
                                               "samples": int(data.dataset.b.shape[0]), "steps": steps},
                       final_val_mm=final, seconds_to_within_10pct=hit, total_seconds=seconds,
                       holds=hit is not None and hit < TARGET_S)
    record = {"rows": [row], "settings": {"model": "n_id 32, n_exp 256, XYZRGB", "lr": cfg.lr,
                                          "schedule": cfg.schedule, "batch": cfg.batch, "eval_every": every,
                                          "target_seconds": TARGET_S, "within": WITHIN, "quick": args.quick},
              "curve": curve, "loss": [{"step": h["step"], "loss": h["loss"]} for h in history]}
    return _harness.write_record("sdfm_training", record, args.out)


if __name__ == "__main__":
    main()
