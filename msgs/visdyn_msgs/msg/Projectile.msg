# One projectile in flight: privileged truth from the simulator.
# World frame is ENU (REP 103); units are SI (m, m/s).

# Identifier, unique within an episode (launch order).
uint32 projectile_id

# Position of the projectile centre in the world frame, m.
geometry_msgs/Point position

# Velocity of the projectile in the world frame, m/s.
geometry_msgs/Vector3 velocity

# Projectile centre minus drone position, world-frame axes, m.
geometry_msgs/Vector3 relative_position

# Projectile velocity minus drone velocity, world-frame axes, m/s.
geometry_msgs/Vector3 relative_velocity

# Norm of relative_position, m.
float64 distance

# Sphere radius, m.
float64 radius
