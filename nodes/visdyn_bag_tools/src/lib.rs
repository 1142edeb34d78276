//! visdyn's bag tools: what sits above the bag format (`visdyn-bags`) and
//! needs DDS or the nodes' logic.
//!
//! - [`dds`]: raw CDR samples on DDS for the recorder and player nodes
//!   (`src/bin/recorder_node.rs`, `src/bin/player_node.rs`).
//! - [`eval::Replay`]: a bag replayed through the dynamics and policy logic
//!   of the nodes, scored against the recorded truth and actions
//!   (`src/bin/bag_eval.rs`).
//! - [`predictions::PredictionScorer`]: the module's anticipated positions
//!   as the bag recorded them, against the bag's truth (`bag_eval
//!   --predictions`).
//!
//! See docs/bags.md for formats, parameters and guarantees.

pub mod dds;
pub mod eval;
pub mod predictions;
