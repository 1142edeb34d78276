//! visdyn's ROS 2 bags: mcap files as rosbag2 writes them, and the tools
//! around them.
//!
//! - [`writer::BagWriter`]: a bag directory (`<bag>/<bag>_N.mcap` +
//!   `metadata.yaml`), profile `ros2`, `ros2msg` schemas, `cdr` messages as on
//!   the wire, chunked with zstd / lz4 / no compression, split by size and/or
//!   duration; explicit [`writer::BagWriter::finish`]. A crash loses at most
//!   the chunk being filled.
//! - [`reader::BagReader`]: a bag directory (with or without
//!   `metadata.yaml`) or a `.mcap`, in log-time order across files, bounded
//!   memory, every complete chunk of a truncated file, typed errors on
//!   corrupt input ([`reader::ReadError`]); [`reader::RawMessage::decode`]
//!   into the `visdyn_msgs` types.
//! - [`dataset::WindowReader`]: training windows of the last N
//!   (image, action) pairs with the newest frame's privileged truth, per
//!   episode, as plain `Vec<u8>` / `Vec<f32>` (no libtorch here).
//! - [`eval::Replay`]: a bag replayed through the dynamics and policy logic
//!   of the nodes, scored against the recorded truth and actions.
//! - [`dds`]: raw CDR samples on DDS for the recorder and player nodes
//!   (`src/bin/recorder_node.rs`, `src/bin/player_node.rs`).
//!
//! See docs/bags.md for formats, parameters and guarantees.

pub mod dataset;
pub mod dds;
pub mod eval;
pub mod metadata;
pub mod qos;
pub mod reader;
pub mod writer;

pub use reader::{BagReader, FileEnd, RawMessage, ReadError, ReaderOptions};
pub use writer::{BagWriter, Compression, TopicInfo, WriteError, WriterOptions};
