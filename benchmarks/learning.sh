#!/usr/bin/env bash
# Learning curves (benchmarks/results/learning.md), by default on `close` at the quick start's budget: one training
# run per (config, seed), two side by side at one thread each, 4 checkpoints; then success on held-out env seeds
# (evaluation seed 1 = env seeds 100000-100019) and the curve figure from held-out demos (seeds 10000+).
# TASK, DEMOS, HELDOUT, STEPS, N_DEMOS, HOLD (collect --hold), SAMPLE_CACHE_MB, OUT, PLOT override the
# defaults.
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
HOLD=${HOLD:-0}
INCOM=.venv/bin/incom
export OMP_NUM_THREADS=1
mkdir -p "$OUT"
[ -d "$DEMOS" ] || $INCOM collect --task "$TASK" --episodes "$N_DEMOS" --out "$DEMOS" --workers 2 --hold "$HOLD"
[ -d "$HELDOUT" ] || $INCOM collect --task "$TASK" --episodes 10 --seed 10000 --out "$HELDOUT" --workers 2 \
  --hold "$HOLD"

config_args() {  # a name for each measured variant of today's tiny preset (benchmarks/results/learning.md)
  case "$1" in
    tiny) echo "" ;;  # the tiny preset as it is
    intent_adaln) echo "--set intent_token=true" ;;  # adaLN vector = proprio + h_t (the preset before issue 20)
    velocity) echo "--set flow_prediction=velocity" ;;  # the paper's v-prediction instead of x-prediction
    no_pos) echo "--set token_positions=false" ;;  # perception tokens without their 3D position
    pts) echo "--set points.min_z=0.05 --set points.sampler=voxel" ;;  # ground removed, one point per 2 cm voxel
    fps_shift) echo "--set points.min_z=0.05 --set points.sampler=fps --set image_shift=4" ;;  # + DrQ shift
    near) echo "--set points.min_z=0.05 --set points.sampler=fps --set image_shift=4 --set points.near_levels=2" ;;
    near_rel) echo "$(config_args near) --set points.near_relative=true" ;;  # near tokens placed from the gripper
    mlp) echo "--policy mlp" ;;
    act) echo "--policy act" ;;
    dp) echo "--policy dp" ;;
    *) echo "unknown config $1" >&2; exit 2 ;;
  esac
}

train() {  # config seed
  local run="$OUT/$1_s$2" resume=""
  [ -d "$run/checkpoints" ] && resume="--resume"
  [ -f "$run/checkpoints/$(printf step_%07d "$STEPS")/policy/config.json" ] && return 0
  # shellcheck disable=SC2046
  $INCOM train --data "$DEMOS" --preset tiny --out "$run" --steps "$STEPS" --batch-size 16 --lr 3e-4 --warmup 100 \
    --save-every $((STEPS / 4)) --keep 10 --num-workers 0 --threads 1 --seed "$2" \
    --sample-cache-mb "${SAMPLE_CACHE_MB:-1024}" $(config_args "$1") $resume \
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
# Success from the evaluation above (the last checkpoint of each run), held-out MSE from every checkpoint.
$INCOM plot learning-curve "${curves[@]}" --heldout "$HELDOUT" --samples 256 \
  --evals "eval/${TASK}_seed1.json" --out "${PLOT:-docs/plots/learning_curve_$TASK.png}" \
  --json "$OUT/learning_curve_$TASK.json"
