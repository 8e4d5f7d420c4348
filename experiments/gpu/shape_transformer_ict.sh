#!/usr/bin/env bash
# The Shape Transformer experiment on the ICT-FaceKit model on one GPU, in at most 12 minutes
# (issue 21 item 5): trains, evaluates and writes the same results.json / results.md / figures as the
# CPU run (python -m experiments.shape_transformer), with the "gpu" preset.
#
#     experiments/gpu/shape_transformer_ict.sh [OUT] [extra experiment flags, e.g. --budget 0.5]
#
# Needs a JAX with CUDA (pip install -U "jax[cuda12]") and refuses to run on anything but a GPU. The
# preset's size is an estimate made without a GPU (docs/shape_transformer.md, "On one GPU"); the run
# records its per-stage seconds (results.json: stage_seconds, train.seconds_per_step), so a first run
# tells how to rescale the next with --budget. A hard limit stops it at 12 minutes whatever the estimate.
set -euo pipefail
cd "$(dirname "$0")/../.."
PY=${PY:-python}
OUT=${1:-out/experiments/st_ict_gpu}
shift || true
LIMIT_S=${LIMIT_S:-720}

"$PY" - <<'PY'
import sys
import jax
devs = jax.devices()
print(f"JAX {jax.__version__}, backend {jax.default_backend()}, devices {devs}")
if jax.default_backend() != "gpu":
    sys.exit("not on a GPU (jax.devices() has none): install jax[cuda12] on a CUDA machine, or run the CPU "
             "experiment: python -m experiments.shape_transformer --preset cpu")
print(f"on the GPU: {devs[0].device_kind}")
PY

# the database (224 ICT identities x 54 shapes, ~1.1 GB) is built on the first run and cached in
# ~/.cache/facejax; it is part of the 12 minutes then
exec timeout --signal=TERM --kill-after=15 "$LIMIT_S" \
    "$PY" -m experiments.shape_transformer --face-model ict --preset gpu --out "$OUT" "$@"
