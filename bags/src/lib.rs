//! visdyn's ROS 2 bag format: mcap files as rosbag2 writes them. This crate
//! depends on the messages and mcap only (no DDS, no node logic, no
//! libtorch; `scripts/check-deps.sh`): the trainer reads bags through it.
//! The recorder, the player and the replay evaluation are in
//! `visdyn_bag_tools`.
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
//!
//! See docs/bags.md for formats, parameters and guarantees.

pub mod dataset;
pub mod metadata;
pub mod qos;
pub mod reader;
pub mod writer;

pub use reader::{BagReader, FileEnd, RawMessage, ReadError, ReaderOptions};
pub use writer::{BagWriter, Compression, TopicInfo, WriteError, WriterOptions};
