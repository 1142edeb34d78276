# Parameters of visdyn's Rust nodes (ROS 2 params file).
cmd_vel_node:
  ros__parameters:
    # max_speed_mps, max_vertical_speed_mps: unset, so the system's speed cap
    # (msgs/topics.toml [limits], what the policies were trained with)
    max_accel_mps2: 15.0
    target_timeout_secs: 0.1
    rate_hz: 30.0
policy_node:
  ros__parameters:
    policy: scripted_expert
    match_timeout_secs: 0.25
dynamics_node:
  ros__parameters:
    model: passthrough
    window_length: 4
    max_projectiles: 3
    match_timeout_secs: 0.25
