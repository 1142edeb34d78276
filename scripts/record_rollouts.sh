#!/usr/bin/env bash
# Phase-2 data (docs/training.md): the whole graph flies a phase-1
# policy on the privileged truth in lockstep (PyBullet, seeded) while
# recorder_node records every topic; one bag per condition preset.
#
#   scripts/record_rollouts.sh CHECKPOINT OUT_DIR [EPISODES] [SEED] [CONDITIONS] [launch args...]
#   scripts/record_rollouts.sh runs/phase1_privileged runs/rollouts/phase1_privileged 20 100
#   scripts/record_rollouts.sh runs/phase1_reduced runs/rollouts/reduced 20 100 nominal \
#       gates:=1 projectiles:=false time_limit_s:=8.0
#
# CHECKPOINT: a phase-1 checkpoint folder or run folder (its latest checkpoint).
# The graph flies /cmd_vel in the policy's frame (policy.json "frame": world,
# or heading; command_frame:=...).
# Bags: OUT_DIR/<condition>_seed<SEED>/ with EPISODES episodes, seeds SEED...
set -euo pipefail
root=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
cd "$root"
[ $# -ge 2 ] || { sed -n 2,14p "$0"; exit 2; }
ck=$1 out=$2 episodes=${3:-20} seed=${4:-100} conditions=${5:-nominal,wind,lighting,scenery}
shift $(( $# < 5 ? $# : 5 ))
extra=("$@")
if [ ! -f "$ck/policy.safetensors" ]; then
  [ -f "$ck/checkpoints/latest" ] || { echo "record_rollouts: $ck is no checkpoint or run folder" >&2; exit 2; }
  ck="$ck/checkpoints/$(cat "$ck/checkpoints/latest")"
fi
scripts/setup.sh >/dev/null
# shellcheck source=scripts/env.sh
source scripts/env.sh
cargo build --workspace --bins --locked --quiet
mkdir -p "$out"
frame=$(python scripts/policy_frame.py "$ck")
IFS=, read -r -a conds <<<"$conditions"
for c in "${conds[@]}"; do
  bag="$out/${c}_seed${seed}"
  rm -rf "$bag"
  echo "==> $bag: $episodes episodes of $ck under $c"
  ROS_DOMAIN_ID=${ROS_DOMAIN_ID:-43} scripts/isolated.sh python -m visdyn_bridge.launch \
    ros_ws/src/visdyn_bringup/launch/visdyn_sim.launch.yaml \
    policy:=learned checkpoint:="$ck" objects:=privileged command_frame:="$frame" \
    seed:="$seed" episodes:="$episodes" condition:="$c" record:=true bag:="$bag" \
    scoreboard_path:="$bag.scoreboard.json" "${extra[@]}" | grep -E "^success|^\[launch\] done"
done
