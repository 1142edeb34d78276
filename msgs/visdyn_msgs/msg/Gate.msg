# The target gate: the next gate the drone must pass (privileged truth).
# header.frame_id is the world frame ("world").

std_msgs/Header header

# Index of this gate in the course (0-based) and the number of gates.
uint32 gate_index
uint32 gate_count

# True once every gate has been passed; pose then holds the last gate.
bool course_complete

# Gate centre and orientation in the world frame. The gate's +x axis is the
# direction of passage (the normal of its opening).
geometry_msgs/Pose pose

# Gate centre minus drone position, world-frame axes, m.
geometry_msgs/Vector3 relative_position

# Gate velocity minus drone velocity, world-frame axes, m/s (the gate is
# static, so this is minus the drone's velocity).
geometry_msgs/Vector3 relative_velocity

# Gate yaw minus drone yaw, wrapped to [-pi, pi), rad.
float64 relative_yaw

# Norm of relative_position, m.
float64 distance

# Size of the opening, m.
float64 opening_width
float64 opening_height
