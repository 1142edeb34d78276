#!/usr/bin/env bash
# `make demo`: the most complete headless run of what exists today: the ROS 2
# graph flies a seeded course in the PyBullet world, in lockstep, with the
# scripted expert as the policy (the learned vision-only policy, the
# recorded bag and the video come with later issues), and prints the
# scoreboard. Everything stays on loopback, in a network namespace of its own
# where possible.
set -euo pipefail
root=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
cd "$root"
scripts/setup.sh
# shellcheck source=scripts/env.sh
source scripts/env.sh
echo "==> building the Rust nodes"
cargo build --workspace --bins --locked --quiet
exec scripts/isolated.sh bash -c '
  set -euo pipefail
  export ROS_DOMAIN_ID=${ROS_DOMAIN_ID:-42}
  bin="$CARGO_TARGET_DIR/debug"
  logs=$(mktemp -d)
  "$bin/cmd_vel_node" --ros-args -p use_sim_time:=true 2>"$logs/cmd_vel_node.log" &
  cmd=$!
  "$bin/policy_node" --ros-args -p use_sim_time:=true 2>"$logs/policy_node.log" &
  pol=$!
  trap "kill $cmd $pol 2>/dev/null; wait $cmd $pol 2>/dev/null || true" EXIT
  seed=${VISDYN_DEMO_SEED:-3}
  echo "==> demo: bridge_node (PyBullet, lockstep, seed $seed) + policy_node (scripted expert) + cmd_vel_node"
  python -m visdyn_bridge.bridge_node --ros-args -p seed:=$seed -p episodes:=${VISDYN_DEMO_EPISODES:-2} \
    -p lockstep_timeout_s:=2.0 -p scoreboard_path:="$logs/scoreboard.json"
  echo
  echo "demo: flew the ROS 2 graph with the scripted expert (node logs: $logs)."
  echo "Not built yet: the learned vision-only policy, the recorded bag and the video."
'
