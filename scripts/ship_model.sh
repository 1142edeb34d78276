#!/usr/bin/env bash
# Copies a finished run's agent into the repository: the weights of its latest
# checkpoint (policy.*, encoder.*, dynamics.*, dynamics_encoder.*: what
# policy_node, dynamics_node and `train evaluate` load) plus the run's config,
# metrics, evaluation rows and curves.
#
#   scripts/ship_model.sh RUN_DIR DEST [CHECKPOINT]
#   scripts/ship_model.sh runs/phase1_privileged_heading models/shipped/privileged imitation-final
#   scripts/ship_model.sh runs/phase2_vision_tolerant1c models/shipped/vision
#   (the recipe of every shipped agent: docs/training.md)
#
# CHECKPOINT: a folder name under RUN_DIR/checkpoints (default: the latest).
#
# Every agent gets provenance.json: the trainer's record of the checkpoint (the
# run, the checkpoint, imitation and PPO iterations and env steps in its
# weights, through the runs it started from), with "shipped" added.
# A phase-1 run gives phase1_{config.toml,metrics.csv,eval.csv} and curves.png;
# a phase-2 run gives phase2_{config.toml,metrics.csv,eval.csv}, plus its
# policy's phase-1 files when policy.checkpoint is in a run folder. Optimizer
# state and trainer state are not shipped (resume from the run folder).
set -euo pipefail
[ $# -eq 2 ] || [ $# -eq 3 ] || { sed -n 2,20p "$0"; exit 2; }
run=$1 dest=$2
if [ $# -eq 3 ]; then
  latest="$run/checkpoints/$3"
else
  latest="$run/checkpoints/$(cat "$run/checkpoints/latest" 2>/dev/null)" || true
fi
[ -f "$latest/policy.safetensors" ] || { echo "ship_model: $latest is not a checkpoint with a policy" >&2; exit 2; }
[ -f "$latest/provenance.json" ] || { echo "ship_model: $latest has no provenance.json (a checkpoint of an older trainer: retrain it)" >&2; exit 2; }
if [ -f "$latest/dynamics.safetensors" ]; then phase=phase2; else phase=phase1; fi
mkdir -p "$dest"
rm -f "$dest"/*.safetensors "$dest"/*.json
for part in policy encoder dynamics dynamics_encoder; do
  for ext in json safetensors; do
    [ -f "$latest/$part.$ext" ] && cp "$latest/$part.$ext" "$dest/"
  done
done
cp "$run/config.toml" "$dest/${phase}_config.toml"
# where the weights came from (written by the trainer with the checkpoint),
# plus what was shipped from where
python3 - "$latest/provenance.json" "$dest/provenance.json" "$latest" <<'PY'
import json, sys
p = json.load(open(sys.argv[1]))
p["shipped"] = {"checkpoint_dir": sys.argv[3]}
open(sys.argv[2], "w").write(json.dumps(p, indent=2) + "\n")
PY
for f in metrics.csv eval.csv; do
  [ -f "$run/$f" ] && cp "$run/$f" "$dest/${phase}_$f"
done
[ -f "$run/curves.png" ] && cp "$run/curves.png" "$dest/curves.png"
if [ "$phase" = phase2 ]; then
  # the policy's own training files, when it came from a run folder
  # (policy.checkpoint = "runs/NAME/checkpoints/CK"): phase1_*, curves.png
  ck=$(python3 -c 'import sys, tomllib; print(tomllib.load(open(sys.argv[1], "rb"))["policy"]["checkpoint"])' "$run/config.toml")
  p1=$(dirname "$(dirname "$ck")")
  if [ "$(basename "$(dirname "$ck")")" = checkpoints ] && [ -f "$p1/config.toml" ]; then
    cp "$p1/config.toml" "$dest/phase1_config.toml"
    for f in metrics.csv eval.csv; do
      [ -f "$p1/$f" ] && cp "$p1/$f" "$dest/phase1_$f"
    done
    [ -f "$p1/curves.png" ] && cp "$p1/curves.png" "$dest/curves.png"
  fi
fi
echo "ship_model: $latest -> $dest ($(du -sh "$dest" | cut -f1))"
