#!/usr/bin/env bash
# Diagnostic ablations of the object tokens (train evaluate --oracle / --hide)
# on the validation seeds (seeds.toml; never the table's test block): which
# part of the dynamics module's estimate limits the vision-only agent. Usage:
#   scripts/ablation.sh [WEIGHTS] [OUT_DIR] [CONDITION] [EPISODES] [SEED0]
#   scripts/ablation.sh                                        # the shipped agents, nominal
#   scripts/ablation.sh models/shipped runs/ablation lighting
# WEIGHTS holds privileged/ and vision/ agent folders. Writes
# OUT_DIR/<condition>-<row>.jsonl per row (kept when there: delete to refly)
# and OUT_DIR/summary.csv + summary.md (python -m visdyn_bridge.ablation).
set -euo pipefail
cd "$(dirname "$0")/.."
source scripts/env.sh
weights=${1:-models/shipped}
out=${2:-runs/ablation}
condition=${3:-nominal}
episodes=${4:-100}
seed0=${5:-5000}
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
row privileged "$weights/privileged" privileged
row privileged-hide-projectiles "$weights/privileged" privileged --hide projectiles
row vision "$weights/vision" vision
row vision-oracle-gate "$weights/vision" vision --oracle gate
row vision-oracle-projectiles "$weights/vision" vision --oracle projectiles
row vision-oracle-gate-hide-projectiles "$weights/vision" vision --oracle gate --hide projectiles
row vision-hide-projectiles "$weights/vision" vision --hide projectiles
python -m visdyn_bridge.ablation "$out" --reference "$condition-vision"
