#!/usr/bin/env bash
# Diagnostic ablations of the object tokens (train evaluate --oracle / --hide)
# on the evaluation table's seeds: which part of the dynamics module's
# estimate limits the vision-only agent. Usage:
#   scripts/ablation.sh [OUT_DIR] [CONDITION] [EPISODES] [SEED0]
# Writes OUT_DIR/<name>.jsonl per row and OUT_DIR/summary.csv + summary.md
# (python -m visdyn_bridge.ablation).
set -euo pipefail
cd "$(dirname "$0")/.."
source scripts/env.sh
out=${1:-results/ablation}
condition=${2:-nominal}
episodes=${3:-100}
seed0=${4:-1000}
mkdir -p "$out"
cargo build --release --locked -p visdyn-train --bin train >/dev/null
exe="$CARGO_TARGET_DIR/release/train"
row() { # name agent variant [flags...]
  local name=$1 agent=$2 variant=$3
  shift 3
  if [[ -s "$out/$condition-$name.jsonl" ]]; then
    echo "ablation: $condition-$name exists, kept"
    return
  fi
  echo "ablation: $condition-$name ($variant $*)"
  "$exe" evaluate --agent "$agent" --variant "$variant" --condition "$condition" \
    --episodes "$episodes" --seed0 "$seed0" --num-envs 2 "$@" \
    --out "$out/$condition-$name.jsonl.tmp"
  mv "$out/$condition-$name.jsonl.tmp" "$out/$condition-$name.jsonl"
}
row privileged models/shipped/privileged privileged
row privileged-hide-projectiles models/shipped/privileged privileged --hide projectiles
row vision models/shipped/vision vision
row vision-oracle-gate models/shipped/vision vision --oracle gate
row vision-oracle-projectiles models/shipped/vision vision --oracle projectiles
row vision-oracle-gate-hide-projectiles models/shipped/vision vision --oracle gate --hide projectiles
row vision-hide-projectiles models/shipped/vision vision --hide projectiles
