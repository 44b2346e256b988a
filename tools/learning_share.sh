#!/usr/bin/env bash
# How much of Task Tokens training's wall time goes to learning (issue: < 20% at the defaults),
# with the hand-written passes (frozen BFM, encoder, critic, losses) and with candle's autograd,
# in one run: at the defaults (1 epoch), with 2 epochs, and at the first defaults (6 epochs,
# 512-wide encoder and critic). Also prints the mean approximate KL per update.
#
#   tools/learning_share.sh [UPDATES] [BFM]     (defaults: 6 updates, models/bfm.safetensors)
set -euo pipefail
cd "$(dirname "$0")/.."
UPDATES=${1:-6}
BFM=${2:-models/bfm.safetensors}
cargo build --release -q -p tasktokens-trainer
OUT=$(mktemp -d)
printf '%-16s %-9s %9s %9s %7s %9s\n' settings pass rollout_s learn_s share mean_kl
for cfg in "defaults:" "2-epochs:--epochs 2" "first:--epochs 6 --encoder-widths 512,512,512 --critic-widths 512,512,512"; do
  name=${cfg%%:*}
  read -r -a args <<<"${cfg#*:}"
  for pass in hand autograd; do
    extra=(); [ "$pass" = autograd ] && extra=(--autograd)
    target/release/tasktokens train --bfm "$BFM" --task direction --updates "$UPDATES" --seed 0 \
      --out "$OUT/$name-$pass" "${args[@]}" "${extra[@]}" >/dev/null 2>&1
    # Skip the first update (warm-up) and sum the rest from the per-update log.
    awk -v n="$name" -v p="$pass" -F'[:,]' '
      NR > 1 { for (i = 1; i < NF; i++) { if ($i ~ /"rollout_seconds"/) r += $(i+1); if ($i ~ /"learn_seconds"/) l += $(i+1); if ($i ~ /"approx_kl"/) { k += $(i+1); c++ } } }
      END { printf "%-16s %-9s %9.2f %9.2f %6.1f%% %9.1e\n", n, p, r, l, 100 * l / (r + l), k / c }' \
      "$OUT/$name-$pass/log.jsonl"
  done
done
rm -rf "$OUT"
