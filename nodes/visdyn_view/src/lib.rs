//! visdyn's live view: the graph's topics (or a recorded bag) served to
//! Foxglove over its WebSocket protocol (`foxglove` SDK), loopback by
//! default. Not in the loop: it only reads, and a slow or vanished viewer
//! costs the graph nothing (per-viewer queues drop the oldest messages).
//!
//! - [`scene`]: the state and the 3D scene (sans-io);
//! - [`view`]: the Foxglove channels, fed one CDR message at a time;
//! - [`bind`]: where the server may listen;
//! - [`decoder`]: the dynamics module's estimate in metres (a probe `train tracks` writes).
//!
//! Binaries: `view_node` (a ROS 2 node: DDS in, WebSocket out) and
//! `bag_view` (a bag served live at its recorded pace, or written as an MCAP
//! scene file for the Foxglove app to open).

pub mod bind;
pub mod decoder;
pub mod scene;
pub mod view;
