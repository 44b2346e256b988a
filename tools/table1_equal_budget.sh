#!/usr/bin/env bash
# Table 1's trained rows at one equal budget per task (docs/RESULTS.md, "Table 1 at an equal
# budget"): Task Tokens (the bundled encoder's recipe for the task), Task Tokens + J.C.,
# fine-tune and PPO from scratch, each seed with a learning curve under the paper's protocol
# (`train --eval-every`), two runs at a time on one thread each. Every run resumes where it
# stopped, so a larger UPDATES continues the runs and their curves. Then each final policy is
# scored as the bundled encoders are (evaluation seed 0, Table 1's episodes; seed 0's Direction
# and Steering runs with the Figure 4 friction and gravity sweeps), and the curves and sweeps are
# drawn.
#
#   tools/table1_equal_budget.sh UPDATES [RUNS_DIR]     # train every run to UPDATES, then score and draw
#   tools/table1_equal_budget.sh train METHOD SEED UPDATES [RUNS_DIR]
#   tools/table1_equal_budget.sh eval METHOD SEED [RUNS_DIR]
#
# METHOD: tt, ttjc, ft, scratch, or tt64 (Task Tokens with a 64,64 encoder, under 2% of fine-tuning's
# trainable parameters). Environment: TASK (direction, steering, reach or strike; default
# direction), SEEDS (default "0 1 2"), METHODS (default "tt ft scratch ttjc"), EVAL_EVERY
# (default 50), EVAL_GAMES (episodes per environment of each curve point, default 2),
# TASKTOKENS (the binary). RUNS_DIR defaults to
# runs/t1dir for Direction, runs/t1TASK otherwise.
# Build first: cargo build --release -p tasktokens-trainer
set -euo pipefail
cd "$(dirname "$0")/.."
T=${TASKTOKENS:-target/release/tasktokens}
TASK=${TASK:-direction}
SEEDS=${SEEDS:-0 1 2}
EVAL_EVERY=${EVAL_EVERY:-50}
EVAL_GAMES=${EVAL_GAMES:-2}
METHODS=${METHODS:-tt ft scratch ttjc}
case $TASK in
  direction) DEFAULT_DIR=runs/t1dir ;;
  steering | reach | strike) DEFAULT_DIR=runs/t1$TASK ;;
  *) echo "TASK must be direction, steering, reach or strike, not $TASK" >&2; exit 2 ;;
esac

# The task's own flags, shared by training and scoring: Direction's prompt turns at 30 deg/s as
# the bundled encoder's did; Table 1 scores Direction and Reach on 2 episodes per environment,
# the others on 4; Direction's ceiling is the student's steady walk.
task_flags() {
  case $TASK in
    direction) echo "--prompt-turn-rate 30" ;;
    *) echo "" ;;
  esac
}
eval_flags() {
  case $TASK in
    direction) echo "--games 2 --top-speed 1.78" ;;
    reach) echo "--games 2" ;;
    *) echo "--games 4 --top-speed 2.9" ;;
  esac
}

train() { # METHOD SEED UPDATES DIR
  local m=$1 seed=$2 updates=$3 dir=$4 extra resume=""
  case $m in
    tt | tt64) [ "$TASK" = direction ] && extra="--token-start imitate --imitate-rounds 20" || extra=""
      [ "$m" = tt64 ] && extra="$extra --encoder-widths 64,64" ;;
    ttjc) extra="--prompt task" ;;
    ft) extra="--method fine-tune --bfm-lr 1e-5" ;;
    scratch) extra="--method from-scratch" ;;
    *) echo "unknown method $m (tt, tt64, ttjc, ft, scratch)" >&2; return 2 ;;
  esac
  [ -f "$dir/$m-s$seed/checkpoint.safetensors" ] && resume=--resume
  # shellcheck disable=SC2046,SC2086
  RAYON_NUM_THREADS=1 "$T" train --bfm models/bfm.safetensors --task "$TASK" \
    --start-pose stand --updates "$updates" --actor-lr 3e-4 --seed "$seed" $(task_flags) \
    --eval-every "$EVAL_EVERY" --eval-envs 64 --eval-games "$EVAL_GAMES" --out "$dir/$m-s$seed" \
    $extra $resume >> "$dir/$m-s$seed.log" 2>&1
}

score() { # METHOD SEED DIR
  local m=$1 seed=$2 dir=$3 d="$3/$1-s$2" policy sweep=""
  case $m in
    tt | tt64) policy="--encoder $d/encoder.safetensors" ;;
    ttjc) policy="--encoder $d/encoder.safetensors --prompt task" ;;
    ft) policy="--encoder $d/encoder.safetensors --finetune-checkpoint $d/checkpoint.safetensors" ;;
    scratch) policy="--mlp-checkpoint $d/checkpoint.safetensors" ;;
    *) echo "unknown method $m (tt, tt64, ttjc, ft, scratch)" >&2; return 2 ;;
  esac
  case $TASK in direction | steering)
    [ "$seed" = 0 ] && sweep="--friction-scale 1.0,0.8,0.6,0.4 --gravity-scale 1.25,1.5" ;;
  esac
  # shellcheck disable=SC2046,SC2086
  RAYON_NUM_THREADS=1 "$T" eval --task "$TASK" --bfm models/bfm.safetensors $policy \
    --num-envs 128 $(eval_flags) --seed 0 $(task_flags) --quality-envs 8 \
    $sweep --json "$d/eval_seed0.json" > "$d/eval_seed0.txt" 2>&1
}

case ${1:-} in
  train) train "$2" "$3" "$4" "${5:-$DEFAULT_DIR}" ;;
  eval) score "$2" "$3" "${4:-$DEFAULT_DIR}" ;;
  '' | -h | --help) sed -n 2,22p "$0"; exit 0 ;;
  *)
    updates=$1 dir=${2:-$DEFAULT_DIR}
    mkdir -p "$dir"
    export -f train score task_flags eval_flags
    export T TASK EVAL_EVERY EVAL_GAMES
    for s in $SEEDS; do for m in $METHODS; do echo "$m $s"; done; done |
      xargs -P 2 -L 1 bash -c 'train "$0" "$1" '"$updates"' '"$dir"
    for s in $SEEDS; do for m in $METHODS; do echo "$m $s"; done; done |
      xargs -P 2 -L 1 bash -c 'score "$0" "$1" '"$dir"
    curves=() sweeps=()
    for m in $METHODS; do
      name=$(case $m in tt) echo "Task Tokens" ;; tt64) echo "Task Tokens, 64,64 encoder" ;; ttjc) echo "Task Tokens + J.C." ;; ft) echo fine-tune ;; scratch) echo "PPO from scratch" ;; esac)
      files=""
      for s in $SEEDS; do files="$files${files:+,}$dir/$m-s$s/curve.jsonl"; done
      curves+=(--curve "$name=$files")
      sweeps+=(--sweep "$name=$dir/$m-s0/eval_seed0.json")
    done
    "$T" plot "${curves[@]}" --out "$dir/curves.png"
    case $TASK in direction | steering) "$T" plot "${sweeps[@]}" --out "$dir/figure4.png" ;; esac
    ;;
esac
