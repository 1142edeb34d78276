# An episode event from the simulator: reset, gate passed, hit, crash, done.

uint8 RESET=0
uint8 GATE_PASSED=1
uint8 HIT=2
uint8 CRASH=3
uint8 DONE=4

std_msgs/Header header

# One of the constants above.
uint8 event

# Episode identity: the seed that reproduces it and its index in a run.
uint64 episode_seed
uint32 episode_index

# Control step within the episode at which the event happened.
uint32 step

# For GATE_PASSED the gate just passed; otherwise the current target gate.
uint32 gate_index

# Running totals within the episode.
uint32 gates_passed
uint32 hits

# Condition preset the episode runs under ("nominal", "wind", ...).
string condition

# For DONE: "success", "crash", "hit", "out_of_bounds" or "timeout";
# empty for other events.
string outcome

# Free text for people (for example what was hit).
string detail
