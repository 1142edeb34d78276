//! rosbag2's `metadata.yaml` (version 9), written by the bag writer at
//! finish and read by the bag reader to find a bag's files.

use serde::{Deserialize, Serialize};

use crate::qos::OfferedQos;

/// The metadata version written (rosbag2 Jazzy).
pub const METADATA_VERSION: u32 = 9;

/// The file: `{ rosbag2_bagfile_information: ... }`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct MetadataFile {
    /// The bag's information.
    pub rosbag2_bagfile_information: BagInfo,
}

/// Nanoseconds.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct Nanos {
    /// Nanoseconds.
    pub nanoseconds: u64,
}

/// Nanoseconds since the epoch.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct Since {
    /// Nanoseconds since the epoch.
    pub nanoseconds_since_epoch: u64,
}

/// One topic's metadata.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TopicMetadata {
    /// ROS topic name.
    pub name: String,
    /// ROS type name `pkg/msg/T`.
    #[serde(rename = "type")]
    pub type_name: String,
    /// `cdr`.
    pub serialization_format: String,
    /// The QoS the publishers offered.
    #[serde(default)]
    pub offered_qos_profiles: Vec<OfferedQos>,
    /// RIHS01 hash of the type description; empty: not computed here.
    #[serde(default)]
    pub type_description_hash: String,
}

/// A topic and its message count.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TopicWithCount {
    /// The topic.
    pub topic_metadata: TopicMetadata,
    /// Messages recorded on it.
    pub message_count: u64,
}

/// One file of the bag.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FileInfo {
    /// Relative path (`<bag>_0.mcap`).
    pub path: String,
    /// First message's log time.
    pub starting_time: Since,
    /// Last minus first log time.
    pub duration: Nanos,
    /// Messages in the file.
    pub message_count: u64,
}

/// `rosbag2_bagfile_information`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct BagInfo {
    /// [`METADATA_VERSION`].
    pub version: u32,
    /// `mcap`.
    pub storage_identifier: String,
    /// The files, in order.
    pub relative_file_paths: Vec<String>,
    /// Last minus first log time over the bag.
    pub duration: Nanos,
    /// First log time.
    pub starting_time: Since,
    /// Messages in the bag.
    pub message_count: u64,
    /// Per topic.
    pub topics_with_message_count: Vec<TopicWithCount>,
    /// Empty: compression is mcap's chunk compression (rosbag2's "storage" compression).
    #[serde(default)]
    pub compression_format: String,
    /// Empty, as above.
    #[serde(default)]
    pub compression_mode: String,
    /// Per file.
    #[serde(default)]
    pub files: Vec<FileInfo>,
    /// Free key/values.
    #[serde(default)]
    pub custom_data: Option<std::collections::BTreeMap<String, String>>,
    /// The ROS distribution the bag claims.
    #[serde(default)]
    pub ros_distro: String,
}
