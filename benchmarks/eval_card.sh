#!/usr/bin/env bash
# The model card's accuracy figures: network alone, unseen procedural families, crop 70 %,
# TO and AO, with and without noise, each also per held-out family (--by-category).
# Usage: benchmarks/eval_card.sh [CHECKPOINT] [OUT_DIR]
set -euo pipefail
checkpoint=${1:-}
out=${2:-runs/card}
mkdir -p "$out"
args=(--data "${ROPNET_DATA:-data/procedural}" --unseen --batch-size 16 --by-category)
[ -n "$checkpoint" ] && args+=(--checkpoint "$checkpoint")
for sym in TO AO; do
  for noise in noise clean; do
    extra=()
    [ "$noise" = noise ] && extra=(--noise)
    echo "== $sym, $noise"
    ropnet-eval "${args[@]}" --symmetric "$sym" "${extra[@]}" --json "$out/${sym}_${noise}.json"
  done
done
