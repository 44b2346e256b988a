#!/usr/bin/env bash
# Fuzzes the C ABI's three loaders (BFM file, task-encoder file, saved character state) with
# libFuzzer through cargo-fuzz: the targets are in fuzz/ (fuzz/README.md).
#
#   tools/fuzz.sh [--time SECONDS | --runs N] [--parallel] [TARGET ...]
#
# Each target runs for SECONDS (default 60) or N inputs, from the seed corpus that
# `fuzz_seeds` writes (fuzz/seeds/) plus the inputs earlier runs kept (fuzz/corpus/), with a
# 1-second hang limit and a 2 GiB memory limit. AddressSanitizer is on where a nightly
# toolchain is installed (-Zsanitizer needs it); otherwise the targets run uninstrumented for
# memory errors, still catching panics, aborts, hangs and memory blow-ups. --parallel runs the
# targets at the same time (one process each). Exits non-zero on any finding; the input that
# caused it is in fuzz/artifacts/TARGET/, and a fixed one belongs in fuzz/regressions/TARGET/.
set -euo pipefail
cd "$(dirname "$0")/.."

budget=(-max_total_time=60)
parallel=0
targets=()
while [ $# -gt 0 ]; do
  case "$1" in
    --time) budget=(-max_total_time="$2"); shift 2 ;;
    --runs) budget=(-runs="$2"); shift 2 ;;
    --parallel) parallel=1; shift ;;
    -*) echo "unknown option $1" >&2; exit 2 ;;
    *) targets+=("$1"); shift ;;
  esac
done
[ ${#targets[@]} -gt 0 ] || targets=(bfm_file task_encoder_file character_state)

command -v cargo-fuzz >/dev/null || cargo install cargo-fuzz --locked
if rustup run nightly rustc --version >/dev/null 2>&1; then
  toolchain=(+nightly); sanitizer=(--sanitizer address)
else
  echo "no nightly toolchain: fuzzing without AddressSanitizer" >&2
  toolchain=(); sanitizer=(--sanitizer none)
fi
# Debug assertions and overflow checks on (cargo-fuzz's default); 16 codegen units and no debug
# info make the build several minutes shorter.
export CARGO_PROFILE_RELEASE_DEBUG=0
cargo "${toolchain[@]}" fuzz build --features libfuzzer "${sanitizer[@]}" --codegen-units 16
bin="${CARGO_TARGET_DIR:-target}/x86_64-unknown-linux-gnu/release"
# `cargo fuzz build` builds the seed writer too (instrumented, which does not matter to it):
# running it from there saves a second build of the workspace.
if [ -x "$bin/fuzz_seeds" ]; then
  "$bin/fuzz_seeds" fuzz/seeds
else
  cargo run -q -p tasktokens-fuzz --bin fuzz_seeds -- fuzz/seeds
fi

run() {
  local t=$1
  mkdir -p "fuzz/corpus/$t" "fuzz/artifacts/$t"
  local rc=0
  "$bin/$t" -artifact_prefix="fuzz/artifacts/$t/" -timeout=1 -rss_limit_mb=2048 \
    -max_len=131072 -print_final_stats=1 "${budget[@]}" \
    "fuzz/corpus/$t" "fuzz/seeds/$t" >"fuzz/artifacts/$t.log" 2>&1 || rc=$?
  local runs
  runs=$(grep -o 'number_of_executed_units: *[0-9]*' "fuzz/artifacts/$t.log" | grep -o '[0-9]*$' || echo "?")
  echo "$t: $runs inputs, exit $rc (log: fuzz/artifacts/$t.log)"
  if [ $rc -ne 0 ]; then
    grep -E "panicked|ERROR|SUMMARY|Test unit written" "fuzz/artifacts/$t.log" | head -20 >&2
  fi
  return $rc
}

status=0
if [ $parallel = 1 ]; then
  pids=()
  for t in "${targets[@]}"; do run "$t" & pids+=($!); done
  for p in "${pids[@]}"; do wait "$p" || status=1; done
else
  for t in "${targets[@]}"; do run "$t" || status=1; done
fi
exit $status
