#!/usr/bin/env bash
# Learning curves (benchmarks/results/learning.md), by default on `close` at the quick start's budget: one training
# run per (config, seed), two side by side at one thread each, 4 checkpoints; then success on held-out env seeds
# (evaluation seed 1 = env seeds 100000-100019) and the curve figure from held-out demos (seeds 10000+).
# TASK, DEMOS, HELDOUT, STEPS, N_DEMOS, OUT, PLOT override the defaults.
# Usage: bash benchmarks/learning.sh CONFIG SEED [CONFIG SEED ...]; CONFIG is one of the names below.
# Resumable: a finished run, evaluation or curve point is not redone.
set -euo pipefail
cd "$(dirname "$0")/.."
TASK=${TASK:-close}
OUT=${OUT:-runs/exp}
DEMOS=${DEMOS:-runs/demos/$TASK}
HELDOUT=${HELDOUT:-runs/demos/${TASK}_heldout}
STEPS=${STEPS:-1200}
N_DEMOS=${N_DEMOS:-30}
INCOM=.venv/bin/incom
export OMP_NUM_THREADS=1
[ -d "$DEMOS" ] || $INCOM collect --task "$TASK" --episodes "$N_DEMOS" --out "$DEMOS" --workers 2
[ -d "$HELDOUT" ] || $INCOM collect --task "$TASK" --episodes 10 --seed 10000 --out "$HELDOUT" --workers 2

config_args() {  # the tiny preset before session 6 = paper_cond: no adaLN, 1 flow draw, 96 voxel tokens a level
  case "$1" in
    paper_cond) echo "--set adaln=false --set flow_samples=1 --set points.max_tokens=96" ;;  # c by cross-attention
    ada4) echo "--set points.max_tokens=96" ;;  # + adaLN conditioning, 4 flow draws per observation
    ada4_hist) echo "--set points.max_tokens=96 --set history_tokens=true" ;;  # + the raw history in c
    ada4_tok32) echo "" ;;  # + 32 voxel tokens a level: today's tiny preset
    ada4_tok32_lr1e-3) echo "--lr 1e-3" ;;
    mlp) echo "--policy mlp" ;;
    *) echo "unknown config $1" >&2; exit 2 ;;
  esac
}

train() {  # config seed
  local run="$OUT/$1_s$2" resume=""
  [ -d "$run/checkpoints" ] && resume="--resume"
  [ -f "$run/checkpoints/$(printf step_%07d "$STEPS")/policy/config.json" ] && return 0
  # shellcheck disable=SC2046
  $INCOM train --data "$DEMOS" --preset tiny --out "$run" --steps "$STEPS" --batch-size 16 --lr 3e-4 --warmup 100 \
    --save-every $((STEPS / 4)) --keep 10 --num-workers 0 --seed "$2" --set flow_temperature=0 $(config_args "$1") $resume \
    > "$run.log" 2>&1
}

pids=() runs=()
declare -A groups
while [ $# -ge 2 ]; do
  train "$1" "$2" & pids+=($!)
  runs+=("$1_s$2")
  groups[$1]="${groups[$1]:+${groups[$1]},}$OUT/$1_s$2"
  shift 2
  if [ ${#pids[@]} -ge 2 ]; then wait "${pids[@]}"; pids=(); fi
done
[ ${#pids[@]} -gt 0 ] && wait "${pids[@]}"

for r in "${runs[@]}"; do
  [ -f "$OUT/$r/eval/${TASK}_seed1.json" ] && continue
  $INCOM eval --run "$OUT/$r" --task "$TASK" --episodes 20 --seeds 1 --execute 4 --workers 2 \
    --out "$OUT/$r/eval/${TASK}_seed1.json"
done

curves=()
for c in "${!groups[@]}"; do curves+=(--curve "$c=${groups[$c]}"); done
$INCOM plot learning-curve "${curves[@]}" --heldout "$HELDOUT" --samples 256 \
  --out "${PLOT:-docs/plots/learning_curve_$TASK.png}" --json "$OUT/learning_curve_$TASK.json"
