#!/usr/bin/env bash
# Makes the bundled models in models/ with the project's own commands (the budgets of the files
# committed; docs/RESULTS.md, "Bundled models", has the measured outcome). Long: run it in the
# background. Each step resumes where a killed run stopped (rerun the script).
#
#   tools/bundle_models.sh [RUNS_DIR]
set -euo pipefail
cd "$(dirname "$0")/.."
RUNS=${1:-runs/bundle}
TT="cargo run --release -p tasktokens-trainer --"
mkdir -p "$RUNS" models

# 1. Expert: PPO of an MLP on random stand / walk-and-face goals (563 updates x 4,096 steps).
resume=(); [ -f "$RUNS/expert/checkpoint.safetensors" ] && resume=(--resume)
$TT pretrain expert --out "$RUNS/expert" --updates 563 --seed 1 "${resume[@]}"

# 2. DAgger distillation into the compact masked-token BFM.
resume=(); [ -f "$RUNS/bfm/distill_state.safetensors" ] && resume=(--resume)
$TT pretrain distill --expert "$RUNS/expert/checkpoint.safetensors" --out "$RUNS/bfm" \
  --iterations "${DISTILL_ITERATIONS:-399}" --num-envs 64 --horizon 32 --minibatch 256 --epochs 1.0 \
  --seed 0 "${resume[@]}"
cp "$RUNS/bfm/bfm.safetensors" models/bfm.safetensors

# 3. One Task Tokens encoder per task through the frozen BFM.
for task in direction steering reach strike long_jump; do
  resume=(); [ -f "$RUNS/tt-$task/checkpoint.safetensors" ] && resume=(--resume)
  $TT train --bfm models/bfm.safetensors --task "$task" --num-envs 32 --horizon 32 \
    --minibatch 512 --epochs 2 --updates "${TT_UPDATES:-50}" --encoder-widths 256,256 --critic-widths 512,512,512 --actor-lr 1e-3 --seed 0 --token-start random \
    --out "$RUNS/tt-$task" "${resume[@]}"
  cp "$RUNS/tt-$task/encoder.safetensors" "models/$task.safetensors"
done
