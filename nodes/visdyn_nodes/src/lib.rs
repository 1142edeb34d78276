//! visdyn's Rust ROS 2 nodes as plain "sans-io" logic: each node is a struct
//! with `on_<input>(&mut self, msg, now)` methods that return what to
//! publish, unit-tested without DDS. The binaries in `src/bin/` only wire a
//! context, a node struct, the spinner and the streams.

pub mod cmd_vel;
pub mod dynamics;
pub mod expert;
#[cfg(feature = "learned")]
pub mod learned;
pub mod policy;
#[cfg(feature = "ros")]
pub mod wiring;
