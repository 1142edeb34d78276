#!/usr/bin/env bash
# Copies a finished run's agent into the repository: the weights of its latest
# checkpoint (policy.*, encoder.*, dynamics.*, dynamics_encoder.*: what
# policy_node, dynamics_node and `train evaluate` load) plus the run's config,
# metrics, evaluation rows and curves.
#
#   scripts/ship_model.sh RUN_DIR DEST [CHECKPOINT]
#   scripts/ship_model.sh runs/phase1_privileged models/shipped/privileged
#   scripts/ship_model.sh runs/phase2_vision models/shipped/vision
#   scripts/ship_model.sh runs/phase1_b2 models/shipped/b2 imitation-final
#
# CHECKPOINT: a folder name under RUN_DIR/checkpoints (default: the latest).
#
# A phase-1 run gives phase1_{config.toml,metrics.csv,eval.csv} and curves.png;
# a phase-2 run gives phase2_{config.toml,metrics.csv,eval.csv}. Optimizer
# state and trainer state are not shipped (resume from the run folder).
set -euo pipefail
[ $# -eq 2 ] || [ $# -eq 3 ] || { sed -n 2,16p "$0"; exit 2; }
run=$1 dest=$2
if [ $# -eq 3 ]; then
  latest="$run/checkpoints/$3"
else
  latest="$run/checkpoints/$(cat "$run/checkpoints/latest" 2>/dev/null)" || true
fi
[ -f "$latest/policy.safetensors" ] || { echo "ship_model: $latest is not a checkpoint with a policy" >&2; exit 2; }
if [ -f "$latest/dynamics.safetensors" ]; then phase=phase2; else phase=phase1; fi
mkdir -p "$dest"
rm -f "$dest"/*.safetensors "$dest"/*.json
for part in policy encoder dynamics dynamics_encoder; do
  for ext in json safetensors; do
    [ -f "$latest/$part.$ext" ] && cp "$latest/$part.$ext" "$dest/"
  done
done
cp "$run/config.toml" "$dest/${phase}_config.toml"
for f in metrics.csv eval.csv; do
  [ -f "$run/$f" ] && cp "$run/$f" "$dest/${phase}_$f"
done
[ -f "$run/curves.png" ] && cp "$run/curves.png" "$dest/curves.png"
echo "ship_model: $latest -> $dest ($(du -sh "$dest" | cut -f1))"
