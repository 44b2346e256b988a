#!/usr/bin/env bash
# Makes the bundled models in models/ with the project's own commands (the budgets of the files
# committed; docs/RESULTS.md, "Bundled models", has the measured outcome). Long (about 5 hours
# on 2 cores): run it in the background. Each step resumes where a killed run stopped (rerun the
# script).
#
# The committed files were made by these commands over several commits (the first three gait
# stages ran with earlier versions of the gait code; RESULTS.md names them): a rerun follows the
# same recipe but is not bit-identical.
#
#   tools/bundle_models.sh [RUNS_DIR]
set -euo pipefail
cd "$(dirname "$0")/.."
RUNS=${1:-runs/bundle}
TT="cargo run --release -p tasktokens-trainer --"
mkdir -p "$RUNS" models
resume_if() { [ -f "$1" ] && echo --resume || true; }

# 1. A plain expert: PPO of an MLP on random stand / walk-and-face goals (563 updates x 4,096
#    steps). It balances and turns but does not walk.
$TT pretrain expert --out "$RUNS/expert" --updates 563 --seed 1 $(resume_if "$RUNS/expert/checkpoint.safetensors")

# 2. The walking expert, grown from it: a residual on the procedural reference gait, with the
#    virtual assistant lowered stage by stage (updates in all, assist strength).
for stage in 215:0 394:0 693:0 950:1.0 1200:0.6 1450:0.3 1700:0.1 2000:0 3300:0; do
  $TT pretrain expert --task goals-gait --init-actor "$RUNS/expert/checkpoint.safetensors" --seed 1 \
    --out "$RUNS/gait" --updates "${stage%%:*}" --assist "${stage##*:}" \
    $(resume_if "$RUNS/gait/checkpoint.safetensors")
done

# 3. DAgger distillation of the walking expert into the compact masked-token BFM.
$TT pretrain distill --expert "$RUNS/gait/checkpoint.safetensors" --out "$RUNS/bfm" \
  --iterations "${DISTILL_ITERATIONS:-400}" --num-envs 64 --horizon 32 --minibatch 256 --epochs 1.0 \
  --seed 0 $(resume_if "$RUNS/bfm/distill_state.safetensors")
cp "$RUNS/bfm/bfm.safetensors" models/bfm.safetensors

# 4. One Task Tokens encoder per task through the frozen BFM (the token starts at the task's
#    mean prompt token, the default).
for task in steering reach strike long_jump; do
  $TT train --bfm models/bfm.safetensors --task "$task" --num-envs 32 --horizon 32 \
    --minibatch 512 --epochs 2 --updates "${TT_UPDATES:-50}" --encoder-widths 256,256 --critic-widths 512,512,512 --actor-lr 1e-3 --seed 0 \
    --out "$RUNS/tt-$task" $(resume_if "$RUNS/tt-$task/checkpoint.safetensors")
  cp "$RUNS/tt-$task/encoder.safetensors" "models/$task.safetensors"
done
# Direction's encoder: the token first imitates the Direction prompt, then PPO at the defaults
# for millions of steps (the committed file stopped at the update its metadata names; about
# 1,200 steps/s here).
$TT train --bfm models/bfm.safetensors --task direction --token-start imitate --imitate-rounds 20 \
  --updates "${DIRECTION_UPDATES:-4000}" --actor-lr 3e-4 --seed 0 \
  --out "$RUNS/tt-direction" $(resume_if "$RUNS/tt-direction/checkpoint.safetensors")
cp "$RUNS/tt-direction/encoder.safetensors" models/direction.safetensors
