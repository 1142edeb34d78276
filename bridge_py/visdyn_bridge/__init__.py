"""visdyn's Python side: message types for Cyclone DDS and the DDS helpers
the simulator bridge speaks ROS 2 through (see ARCHITECTURE.md)."""

__version__ = "0.1.0"
