#!/usr/bin/env bash
# `make demo`: the most complete headless run of what exists today.
# Today that is the ROS 2 wire check: a Rust ros2-client node and a Python
# Cyclone DDS node exchange camera images and velocity commands on loopback
# and find each other in the ROS graph. The demo flight with the shipped
# policy, its scoreboard and its recorded bag come with later issues
# (world, graph, models, bags); this script says what it ran.
set -euo pipefail
root=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
cd "$root"
scripts/setup.sh
# shellcheck source=scripts/env.sh
source scripts/env.sh
echo "==> building the Rust nodes"
cargo build --workspace --bins --locked --quiet
echo "==> demo: ROS 2 wire check (Rust ros2-client <-> Python Cyclone DDS, loopback only)"
scripts/isolated.sh python -m visdyn_bridge.wire_check \
  --probe "$CARGO_TARGET_DIR/debug/visdyn_wire_probe" --domain "${ROS_DOMAIN_ID:-42}"
echo
echo "demo: ran the ROS 2 wire check. Not yet built: the simulated flight, the"
echo "policy, the scoreboard and the recorded bag (open issues: world, graph,"
echo "models, bags, training, experiment)."
