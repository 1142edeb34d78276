#!/usr/bin/env bash
# `make demo`: the most complete headless run of what exists today: the ROS 2
# graph of ros_ws/src/visdyn_bringup/launch/visdyn_sim.launch.yaml, started by
# the project launcher (as `ros2 launch` would on a ROS 2 host), flies seeded
# courses in the PyBullet world in lockstep with the scripted expert as the
# policy, and prints the scoreboard. The learned vision-only policy, the
# recorded bag and the video come with later issues. Everything stays on
# loopback, in a network namespace of its own where possible.
set -euo pipefail
root=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
cd "$root"
scripts/setup.sh
# shellcheck source=scripts/env.sh
source scripts/env.sh
echo "==> building the Rust nodes"
cargo build --workspace --bins --locked --quiet
seed=${VISDYN_DEMO_SEED:-3}
episodes=${VISDYN_DEMO_EPISODES:-2}
echo "==> demo: visdyn_sim.launch.yaml (bridge: PyBullet, lockstep, seed $seed, $episodes episodes;"
echo "    policy_node: scripted expert; dynamics_node: privileged pass-through; cmd_vel_node)"
ROS_DOMAIN_ID=${ROS_DOMAIN_ID:-42} scripts/isolated.sh python -m visdyn_bridge.launch \
  ros_ws/src/visdyn_bringup/launch/visdyn_sim.launch.yaml seed:="$seed" episodes:="$episodes"
echo
echo "demo: flew the ROS 2 graph with the scripted expert."
echo "Not built yet: the learned vision-only policy, the recorded bag and the video."
