# The dynamics module's estimate of the privileged embedding, made from the
# last window_length (observation, action) pairs. At inference it replaces
# the MLP-encoded privileged tokens in the policy.

std_msgs/Header header

# Number of (observation, action) pairs the estimate was made from.
uint32 window_length

# Tokens: token_count rows of token_dim values, row-major, i.e.
# tokens has token_count * token_dim entries. Rows 0..P_max-1 are the
# projectile tokens, row P_max the target-gate token.
uint32 token_count
uint32 token_dim
float32[] tokens

# Per token, the predicted probability that the slot is occupied (1 for the
# gate token), token_count entries.
float32[] token_presence

# Time the model took for this estimate, ms.
float32 inference_ms

# Which model made it: a checkpoint id, or "passthrough" for the
# privileged-truth pass-through used in graph tests.
string model_id

# Anticipation (issue 27), from the module's anticipation heads; both arrays
# are empty when it has none. The horizons of the predictions, s, increasing.
float32[] horizons_s

# Per token row: its object's position relative to the drone now (x, y, z),
# then at each horizon (the object at t + h minus the drone at t + h), all in
# the frame of the privileged rows at this frame's time (the heading frame for
# the shipped agents), m: token_count * (1 + len(horizons_s)) * 3 values.
float32[] predicted_positions
