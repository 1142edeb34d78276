# The visdyn graph in simulation: the bridge (PyBullet world) and the Rust
# nodes. `ros2 launch visdyn_bringup visdyn_sim.launch.yaml seed:=3` on a
# ROS 2 host; `python -m visdyn_bridge.launch` runs the same file here.
# The bridge is the clock: every other node runs with use_sim_time.
launch:
- arg: {name: seed, default: "0"}
- arg: {name: episodes, default: "1"}
- arg: {name: mode, default: "lockstep"}
- arg: {name: fake_world, default: "false"}
- arg: {name: condition, default: "nominal"}
- arg: {name: scoreboard_path, default: ""}
# The policy: scripted_expert, hover, or learned (a checkpoint folder; objects
# privileged = the phase-1 policy, predicted = the vision-only policy on
# dynamics_model learned).
- arg: {name: policy, default: "scripted_expert"}
- arg: {name: checkpoint, default: ""}
- arg: {name: objects, default: "privileged"}
- arg: {name: dynamics_model, default: "passthrough"}
# record:=true records every topic into the bag folder `bag`.
- arg: {name: record, default: "false"}
- arg: {name: bag, default: "runs/bags/visdyn_sim"}
# view:=true serves the graph to Foxglove (view_node, ws://127.0.0.1:view_port;
# docs/view.md); loopback only.
- arg: {name: view, default: "false"}
- arg: {name: view_port, default: "8765"}
- arg: {name: gates, default: "5"}
- arg: {name: time_limit_s, default: "20.0"}
- arg: {name: projectiles, default: "true"}
# The frame /cmd_vel is flown in (the policy's: world, or heading for
# policies trained with sim.control.command_frame = "heading").
- arg: {name: command_frame, default: "world"}
# The yaw rule (docs/sim.md): command (default), velocity or fixed; the oracle
# face_gate only as the named ablation (ablation:=oracle_yaw).
- arg: {name: yaw_mode, default: "command"}
- arg: {name: ablation, default: ""}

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
    if: "$(var record)"
    param:
    - {name: use_sim_time, value: true}
    - {name: output, value: "$(var bag)"}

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
    pkg: visdyn_nodes
    exec: dynamics_node
    name: dynamics_node
    respawn: "true"
    respawn_delay: 0.5
    param:
    - {from: "$(find-pkg-share visdyn_bringup)/config/visdyn.params.yaml"}
    - {name: use_sim_time, value: true}
    - {name: model, value: "$(var dynamics_model)"}
    - {name: checkpoint, value: "$(var checkpoint)"}

- node:
    pkg: visdyn_nodes
    exec: policy_node
    name: policy_node
    respawn: "true"
    respawn_delay: 0.5
    param:
    - {from: "$(find-pkg-share visdyn_bringup)/config/visdyn.params.yaml"}
    - {name: use_sim_time, value: true}
    - {name: policy, value: "$(var policy)"}
    - {name: checkpoint, value: "$(var checkpoint)"}
    - {name: objects, value: "$(var objects)"}
    - {name: command_frame, value: "$(var command_frame)"}

# When the bridge ends (its episodes are flown), the whole graph ends.
- node:
    pkg: visdyn_bridge
    exec: bridge_node
    name: visdyn_bridge
    on_exit: shutdown
    output: screen
    param:
    - {name: seed, value: "$(var seed)"}
    - {name: episodes, value: "$(var episodes)"}
    - {name: mode, value: "$(var mode)"}
    - {name: fake_world, value: "$(var fake_world)"}
    - {name: yaw_mode, value: "$(var yaw_mode)"}
    - {name: ablation, value: "$(var ablation)"}
    - {name: condition, value: "$(var condition)"}
    - {name: scoreboard_path, value: "$(var scoreboard_path)"}
    - {name: lockstep_timeout_s, value: 2.0}
    - {name: gates, value: "$(var gates)"}
    - {name: time_limit_s, value: "$(var time_limit_s)"}
    - {name: projectiles, value: "$(var projectiles)"}
    - {name: command_frame, value: "$(var command_frame)"}
