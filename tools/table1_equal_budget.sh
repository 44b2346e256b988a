#!/usr/bin/env bash
# Table 1's trained rows on Direction at one equal budget (docs/RESULTS.md, "Table 1 at an equal
# budget"): Task Tokens (the bundled encoder's recipe), Task Tokens + J.C., fine-tune and PPO
# from scratch, seeds 0-2, each with a learning curve under the paper's protocol
# (`train --eval-every`), two runs at a time on one thread each. Every run resumes where it
# stopped, so a larger UPDATES continues the runs and their curves. Then each final policy is
# scored as the bundled encoders are (128 x 2 episodes, evaluation seed 0; seed 0's runs with the
# Figure 4 friction and gravity sweeps), and the curves and sweeps are drawn.
#
#   tools/table1_equal_budget.sh UPDATES [RUNS_DIR]     # train every run to UPDATES, then score and draw
#   tools/table1_equal_budget.sh train METHOD SEED UPDATES [RUNS_DIR]
#   tools/table1_equal_budget.sh eval METHOD SEED [RUNS_DIR]
#
# METHOD: tt, ttjc, ft or scratch. Build first: cargo build --release -p tasktokens-trainer
set -euo pipefail
cd "$(dirname "$0")/.."
T=${TASKTOKENS:-target/release/tasktokens}
METHODS="tt ft scratch ttjc"

train() { # METHOD SEED UPDATES DIR
  local m=$1 seed=$2 updates=$3 dir=$4 extra resume=""
  case $m in
    tt) extra="--token-start imitate --imitate-rounds 20" ;;
    ttjc) extra="--prompt task" ;;
    ft) extra="--method fine-tune --bfm-lr 1e-5" ;;
    scratch) extra="--method from-scratch" ;;
    *) echo "unknown method $m (tt, ttjc, ft, scratch)" >&2; return 2 ;;
  esac
  [ -f "$dir/$m-s$seed/checkpoint.safetensors" ] && resume=--resume
  # shellcheck disable=SC2086
  RAYON_NUM_THREADS=1 "$T" train --bfm models/bfm.safetensors --task direction \
    --start-pose stand --updates "$updates" --actor-lr 3e-4 --seed "$seed" --prompt-turn-rate 30 \
    --eval-every 50 --eval-envs 64 --eval-games 2 --out "$dir/$m-s$seed" $extra $resume \
    >> "$dir/$m-s$seed.log" 2>&1
}

score() { # METHOD SEED DIR
  local m=$1 seed=$2 dir=$3 d="$3/$1-s$2" policy sweep=""
  case $m in
    tt) policy="--encoder $d/encoder.safetensors" ;;
    ttjc) policy="--encoder $d/encoder.safetensors --prompt task" ;;
    ft) policy="--encoder $d/encoder.safetensors --finetune-checkpoint $d/checkpoint.safetensors" ;;
    scratch) policy="--mlp-checkpoint $d/checkpoint.safetensors" ;;
    *) echo "unknown method $m (tt, ttjc, ft, scratch)" >&2; return 2 ;;
  esac
  [ "$seed" = 0 ] && sweep="--friction-scale 1.0,0.8,0.6,0.4 --gravity-scale 1.25,1.5"
  # shellcheck disable=SC2086
  RAYON_NUM_THREADS=1 "$T" eval --task direction --bfm models/bfm.safetensors $policy \
    --num-envs 128 --games 2 --seed 0 --top-speed 1.78 --prompt-turn-rate 30 --quality-envs 8 \
    $sweep --json "$d/eval_seed0.json" > "$d/eval_seed0.txt" 2>&1
}

case ${1:-} in
  train) train "$2" "$3" "$4" "${5:-runs/t1dir}" ;;
  eval) score "$2" "$3" "${4:-runs/t1dir}" ;;
  ''|-h|--help) sed -n 2,15p "$0"; exit 0 ;;
  *)
    updates=$1 dir=${2:-runs/t1dir}
    mkdir -p "$dir"
    export -f train score
    export T
    for s in 0 1 2; do for m in $METHODS; do echo "$m $s"; done; done |
      xargs -P 2 -L 1 bash -c 'train "$0" "$1" '"$updates"' '"$dir"
    for s in 0 1 2; do for m in $METHODS; do echo "$m $s"; done; done |
      xargs -P 2 -L 1 bash -c 'score "$0" "$1" '"$dir"
    curves=() sweeps=()
    for m in $METHODS; do
      name=$(case $m in tt) echo "Task Tokens" ;; ttjc) echo "Task Tokens + J.C." ;; ft) echo fine-tune ;; scratch) echo "PPO from scratch" ;; esac)
      curves+=(--curve "$name=$dir/$m-s0/curve.jsonl,$dir/$m-s1/curve.jsonl,$dir/$m-s2/curve.jsonl")
      sweeps+=(--sweep "$name=$dir/$m-s0/eval_seed0.json")
    done
    "$T" plot "${curves[@]}" --out "$dir/curves.png"
    "$T" plot "${sweeps[@]}" --out "$dir/figure4.png"
    ;;
esac
