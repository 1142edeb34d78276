# The human baseline (docs/human_baseline.md): a person flies the seeded
# courses in real time from the onboard camera through the teleop window;
# cmd_vel_node is the same safety layer the policy has; every run is recorded
# as a bag and each finished episode appended to the pilot's run log.
# `ros2 launch visdyn_bringup visdyn_teleop.launch.yaml pilot:=alice` on a
# ROS 2 host; `python -m visdyn_bridge.launch <this file> pilot:=alice` here.
launch:
- arg: {name: pilot, default: "anonymous"}
# The table's test block (seeds.toml); practise on the validation block (seed:=5000).
- arg: {name: seed, default: "7500000"}
- arg: {name: episodes, default: "20"}
- arg: {name: condition, default: "nominal"}
- arg: {name: realtime_factor, default: "1.0"}
- arg: {name: input, default: "auto"}
- arg: {name: run_dir, default: "runs/human"}
- arg: {name: script_path, default: ""}
- arg: {name: fake_world, default: "false"}
# The yaw rule (docs/sim.md): command (default), velocity or fixed; the oracle
# face_gate only as the named ablation (ablation:=oracle_yaw).
- arg: {name: yaw_mode, default: "command"}
- arg: {name: ablation, default: ""}
# view:=true serves the graph to Foxglove (view_node, ws://127.0.0.1:view_port;
# docs/view.md); loopback only.
- arg: {name: view, default: "false"}
- arg: {name: view_port, default: "8765"}

- node:
    pkg: visdyn_nodes
    exec: cmd_vel_node
    name: cmd_vel_node
    respawn: "true"
    respawn_delay: 0.5
    param:
    - {from: "$(find-pkg-share visdyn_bringup)/config/visdyn.params.yaml"}
    - {name: use_sim_time, value: true}

- node:
    pkg: visdyn_view
    exec: view_node
    name: view_node
    if: "$(var view)"
    output: screen
    param:
    - {name: use_sim_time, value: true}
    - {name: port, value: "$(var view_port)"}

- node:
    pkg: visdyn_bag_tools
    exec: recorder_node
    name: recorder_node
    param:
    - {name: use_sim_time, value: true}
    - {name: output, value: "$(var run_dir)/bags/$(var pilot)_$(var condition)_seed$(var seed)_x$(var realtime_factor)"}

- node:
    pkg: visdyn_bridge
    exec: teleop
    name: teleop
    output: screen
    param:
    - {name: pilot, value: "$(var pilot)"}
    - {name: input, value: "$(var input)"}
    - {name: realtime_factor, value: "$(var realtime_factor)"}
    - {name: run_log_path, value: "$(var run_dir)/$(var pilot).jsonl"}
    - {name: script_path, value: "$(var script_path)"}
    - {name: episodes, value: "$(var episodes)"}

# The flight ends when the bridge has run its episodes; then the whole graph ends.
- node:
    pkg: visdyn_bridge
    exec: bridge_node
    name: visdyn_bridge
    on_exit: shutdown
    output: screen
    param:
    - {name: mode, value: realtime}
    - {name: realtime_factor, value: "$(var realtime_factor)"}
    - {name: seed, value: "$(var seed)"}
    - {name: episodes, value: "$(var episodes)"}
    - {name: condition, value: "$(var condition)"}
    - {name: fake_world, value: "$(var fake_world)"}
    - {name: yaw_mode, value: "$(var yaw_mode)"}
    - {name: ablation, value: "$(var ablation)"}
