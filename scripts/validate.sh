#!/usr/bin/env bash
# Flies a vision-only agent on the validation seeds (5000.., seeds.toml: away
# from the results table's test block and from training's) under every condition
# preset, for comparing phase-2 modules without selecting on the table. Usage:
#   scripts/validate.sh NAME AGENT [OUT_DIR] [EPISODES] [SEED0] [VARIANT]
#   scripts/validate.sh shipped models/shipped/vision
#   scripts/validate.sh round10 runs/phase2_vision_tolerant1c/checkpoints/iter-000010
# Writes OUT_DIR/<condition>/<condition>-NAME.jsonl (kept when there: delete
# to refly) and, per condition, summary.md / summary.csv with the paired gate
# and hit-rate differences to the row `<condition>-shipped` when it is there
# (`<condition>-$VALIDATE_REFERENCE` when that is set, e.g. a fine-tune's
# start; python -m visdyn_bridge.ablation).
set -euo pipefail
cd "$(dirname "$0")/.."
source scripts/env.sh
name=${1:?usage: scripts/validate.sh NAME AGENT [OUT_DIR] [EPISODES] [SEED0] [VARIANT]}
agent=${2:?usage: scripts/validate.sh NAME AGENT [OUT_DIR] [EPISODES] [SEED0] [VARIANT]}
out=${3:-runs/validation}
episodes=${4:-100}
seed0=${5:-5000}
variant=${6:-vision}
[[ -d "$agent" ]] || { echo "validate: no agent folder $agent" >&2; exit 2; }
cargo build --release --locked -p visdyn-train --bin train >/dev/null
exe="$CARGO_TARGET_DIR/release/train"
for condition in nominal wind lighting scenery; do
  dir="$out/$condition"
  file="$dir/$condition-$name.jsonl"
  mkdir -p "$dir"
  if [[ -s "$file" ]]; then
    echo "validate: $file exists, kept"
  else
    echo "validate: $name under $condition ($episodes episodes from seed $seed0)"
    "$exe" evaluate --agent "$agent" --variant "$variant" --condition "$condition" \
      --episodes "$episodes" --seed0 "$seed0" --num-envs 2 --out "$file.tmp"
    mv "$file.tmp" "$file"
  fi
  ref=()
  ref_name=${VALIDATE_REFERENCE:-shipped}
  [[ -s "$dir/$condition-$ref_name.jsonl" ]] && ref=(--reference "$condition-$ref_name")
  python -m visdyn_bridge.ablation "$dir" "${ref[@]}"
done
