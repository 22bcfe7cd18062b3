#!/usr/bin/env bash
# Paper-preset latency on a CUDA device, fp32 and bf16, side by side (not part of CI).
# Usage: bash benchmarks/gpu_latency.sh [extra args for `incom bench latency`]
set -euo pipefail
cd "$(dirname "$0")/.."
out=benchmarks/results
mkdir -p "$out"
for dtype in float32 bfloat16; do
  .venv/bin/incom bench latency --preset paper --device cuda --dtype "$dtype" \
    --policies incom dspv2 act dp wbvima --repeats 50 --cuda-graph --json "$out/gpu_latency_$dtype.json" "$@"
done
