#!/usr/bin/env bash
# Makes the bundled models in models/ with the project's own commands (docs/RESULTS.md, "Our own
# BFM, bundled models and the demo", has the measured outcome). Long (hours on 2 cores): run it in
# the background. Each step resumes where a killed run stopped (rerun the script).
#
# The BFM is the motion student `trainer/assets/students/track_student8.safetensors`: a
# MaskedMimic-style student distilled (DAgger, `tasktokens pretrain distill`) from tracking
# experts on the bundled motion-capture clips, over several sessions whose commands, flags and
# checkpoints are in `trainer/assets/students/README.md` and `trainer/assets/experts/README.md`
# (`docs/RESULTS.md`, "The motion student"). This script copies it and trains one Task Tokens
# encoder per task through it, frozen. The committed encoders stopped at the update their
# metadata names (`tasktokens` writes the command and the update into each file; they ran with
# `--bfm` on a copy of the same file, `runs/bundle2/bfm.safetensors`, and were stopped and resumed
# with `--resume`); a rerun follows the same recipe but is not bit-identical.
#
# The first bundled BFM, distilled from an expert on a procedural gait, was made by the recipe
# in docs/journal/bundled-bfm.md.
#
#   tools/bundle_models.sh [RUNS_DIR]
set -euo pipefail
cd "$(dirname "$0")/.."
RUNS=${1:-runs/bundle}
TT="cargo run --release -p tasktokens-trainer --"
mkdir -p "$RUNS" models
resume_if() { [ -f "$1" ] && echo --resume || true; }

# 1. The BFM: the motion student (walks, runs, turns, kicks from full-body prompts, stands
#    under an empty prompt; it has seen the standing pose, never the T-pose, so every encoder
#    trains from `--start-pose stand`).
cp trainer/assets/students/track_student8.safetensors models/bfm.safetensors
#    The pose its characters start from in an engine (`tt_bfm_standing_pose`; outside the
#    content hash, so the encoders below are the same with or without it).
$TT pretrain standing-pose models/bfm.safetensors

# 2. One Task Tokens encoder per task through the frozen BFM. Direction's token first imitates
#    Direction's prompt (the pelvis heading and velocity, turning at most 30 degrees per second
#    of look-ahead), the others start at the task's mean prompt token (the default).
train() {
  local task=$1 updates=$2
  shift 2
  $TT train --bfm models/bfm.safetensors --task "$task" --start-pose stand --updates "$updates" \
    --actor-lr 3e-4 --seed 0 --out "$RUNS/tt-$task" "$@" \
    $(resume_if "$RUNS/tt-$task/checkpoint.safetensors")
  cp "$RUNS/tt-$task/encoder.safetensors" "models/$task.safetensors"
}
train direction "${DIRECTION_UPDATES:-8000}" --prompt-turn-rate 30 --token-start imitate --imitate-rounds 20
train steering "${STEERING_UPDATES:-4000}"
train reach "${REACH_UPDATES:-4000}"
train strike "${TT_UPDATES:-200}"
train long_jump "${TT_UPDATES:-200}"
