# All projectiles in flight at one control step (privileged truth).
# header.frame_id is the world frame ("world").

std_msgs/Header header

# P_max: the capacity of the policy's privileged input. At most this many
# projectiles are listed; the policy pads the rest with a mask.
uint32 max_projectiles

# Projectiles in flight, nearest first.
Projectile[] projectiles
