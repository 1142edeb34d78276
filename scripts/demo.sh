#!/usr/bin/env bash
# `make demo`: a headless flight of the whole ROS 2 graph
# (ros_ws/src/visdyn_bringup/launch/visdyn_sim.launch.yaml, started by the
# project launcher as `ros2 launch` would start it on a ROS 2 host): the
# PyBullet bridge in lockstep on a seeded course, the Rust dynamics_node,
# policy_node and cmd_vel_node, and the recorder. It prints the scoreboard,
# records the flight as a ROS 2 mcap bag and writes an animated GIF of the
# onboard view beside the top-down trajectory (runs/demo/).
#
# The policy: a shipped vision-only agent (a phase-1 policy on the
# dynamics module's predictions; no privileged input reaches the policy):
# models/shipped/vision on the full task (5 gates, projectiles; in the
# heading frame, read from its policy.json; its scores are the README's
# table), or with VISDYN_DEMO_TASK=reduced
# models/shipped/reduced/rma on the reduced task (one gate, no
# projectiles); without weights the scripted expert; the screen says which. VISDYN_DEMO_POLICY=expert forces
# the expert on the full task. Everything stays on loopback, in a network namespace of
# its own where possible. VISDYN_DEMO_OUT moves the output folder (bench/bench_demo.py).
# VISDYN_DEMO_VIEW=1 watches it live: the graph flies in real time with the
# view node (view:=true) serving Foxglove on ws://127.0.0.1:8765 (docs/view.md;
# no private network namespace then, so the viewer on this machine can reach
# it; DDS stays on loopback by configuration). Either way the flight is also
# written as a Foxglove scene file (runs/demo/scene.mcap, bag_view).
set -euo pipefail
root=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
cd "$root"
scripts/setup.sh
# shellcheck source=scripts/env.sh
source scripts/env.sh
echo "==> building the Rust nodes"
cargo build --workspace --bins --locked --quiet
seed=${VISDYN_DEMO_SEED:-3}
episodes=${VISDYN_DEMO_EPISODES:-1}
out=${VISDYN_DEMO_OUT:-runs/demo}
mkdir -p "$out"
# the previous demo's outputs (bag_view refuses to overwrite a scene file)
rm -rf "$out/bag" "$out/scene.mcap"
# a policy on its dynamics module's estimate: every shipped agent the demo flies
on_module=(objects:=predicted dynamics_model:=learned policy:=learned)
if [ "${VISDYN_DEMO_POLICY:-auto}" = expert ]; then
  policy_args=(policy:=scripted_expert)
  what="the scripted expert (VISDYN_DEMO_POLICY=expert)"
elif [ "${VISDYN_DEMO_TASK:-full}" = full ] && [ -f models/shipped/vision/dynamics.safetensors ]; then
  policy_args=("${on_module[@]}" checkpoint:=models/shipped/vision)
  what="the shipped vision-only agent of the full task (models/shipped/vision, heading frame; its scores: the README's table)"
elif [ -f models/shipped/reduced/rma/dynamics.safetensors ]; then
  policy_args=("${on_module[@]}" checkpoint:=models/shipped/reduced/rma
    gates:=1 projectiles:=false time_limit_s:=8.0)
  what="the shipped vision-only agent of the reduced task (models/shipped/reduced/rma, RMA as written: one gate, no projectiles)"
else
  policy_args=(policy:=scripted_expert)
  what="the scripted expert (no shipped vision-only weights)"
fi
# the frame the graph flies /cmd_vel in: the learned policy's own
frame=world
for a in "${policy_args[@]}"; do
  case $a in checkpoint:=*) frame=$(python scripts/policy_frame.py "${a#checkpoint:=}") ;; esac
done
policy_args+=(command_frame:="$frame")
mode=lockstep
isolate=(scripts/isolated.sh)
view_args=()
if [ "${VISDYN_DEMO_VIEW:-0}" = 1 ]; then
  mode=realtime
  isolate=()
  view_args=(view:=true view_port:="${VISDYN_DEMO_VIEW_PORT:-8765}")
fi
echo "==> demo: visdyn_sim.launch.yaml, PyBullet, $mode, seed $seed, $episodes episode(s)"
echo "    policy: $what"
if [ "${#view_args[@]}" -gt 0 ]; then
  echo "    live view: Foxglove -> Open connection -> Foxglove WebSocket -> ws://127.0.0.1:${VISDYN_DEMO_VIEW_PORT:-8765}"
  echo "    (layout: ros_ws/src/visdyn_bringup/foxglove/visdyn.layout.json)"
fi
ROS_DOMAIN_ID=${ROS_DOMAIN_ID:-42} "${isolate[@]}" python -m visdyn_bridge.launch \
  ros_ws/src/visdyn_bringup/launch/visdyn_sim.launch.yaml seed:="$seed" episodes:="$episodes" \
  mode:="$mode" "${policy_args[@]}" record:=true bag:="$out/bag" \
  scoreboard_path:="$out/scoreboard.json" "${view_args[@]}"
echo
echo "==> the recorded bag"
"$CARGO_TARGET_DIR/debug/bag_info" "$out/bag" | tail -n 15
echo "==> the flight as a GIF"
python scripts/flight_gif.py "$out/bag" "$out/flight.gif" --frame "$frame"
echo "==> the flight as a Foxglove scene file"
"$CARGO_TARGET_DIR/debug/bag_view" "$out/bag" --scene-out "$out/scene.mcap" >/dev/null
echo
echo "demo: flew the ROS 2 graph with $what."
echo "  scoreboard $out/scoreboard.json, bag $out/bag, video $out/flight.gif"
echo "  watch it in Foxglove (docs/view.md): open $out/scene.mcap (File -> Open local file),"
echo "  or replay the bag live: $CARGO_TARGET_DIR/debug/bag_view $out/bag, then connect to ws://127.0.0.1:8765;"
echo "  or fly it live: VISDYN_DEMO_VIEW=1 make demo, and connect while it flies"
