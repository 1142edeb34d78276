//! visdyn's ROS 2 messages: plain wire structs, CDR encoding with typed
//! errors, `ros2msg` schema texts and the topic table.
//!
//! The `.msg` files are the single source of truth. `msgs/codegen/gen_msgs.py`
//! turns them into [`generated`] (re-exported here by package:
//! [`visdyn_msgs::msg`](crate::visdyn_msgs), [`geometry_msgs`], ...), and into
//! the matching Cyclone DDS types of `bridge_py`; `gen_msgs.py --check` (run
//! by the test suite) proves the committed code matches the `.msg` files.
//!
//! The structs serialize with serde into XCDR1 (plain CDR), the encoding
//! ROS 2 uses on the wire and in bags, so they work directly with
//! `ros2-client` publishers and subscriptions. [`cdr::decode`] is the
//! checked entry point for bytes from outside: it never panics and returns
//! a [`cdr::DecodeError`] that says what is wrong.
//!
//! This crate has no DDS and no libtorch dependency: bags, tools and tests use
//! it without either.

pub mod cdr;
mod generated;
pub mod privileged;
mod semantics;
pub mod time;
pub mod topic;
pub mod truth;
mod validate;

pub use generated::*;
pub use semantics::image_bytes_per_pixel;
pub use validate::ValidationError;

/// One field of a message as its `.msg` file declares it.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct FieldInfo {
    /// Field name, as in the `.msg` file.
    pub name: &'static str,
    /// Field type, as in the `.msg` file (`float64[36]`, `geometry_msgs/Point`, `uint8[]`).
    pub ros_type: &'static str,
}

/// What every generated message type provides.
pub trait RosMessage:
    serde::Serialize + serde::de::DeserializeOwned + Clone + PartialEq + std::fmt::Debug + Default
{
    /// The ROS type name, `pkg/msg/Type`.
    const TYPE_NAME: &'static str;
    /// The type's own `.msg` text, verbatim.
    const MSG_TEXT: &'static str;
    /// The `ros2msg` schema text as rosbag2 writes it into bags: the `.msg`
    /// text followed by every dependency's text, each after a line of 80 `=`
    /// and a `MSG: pkg/msg/Type` line.
    const SCHEMA: &'static str;
    /// The fields in declaration order.
    const FIELDS: &'static [FieldInfo];

    /// Checks what the type system cannot: bounds from the `.msg` file and
    /// the meaning of the fields (an image's data length agrees with its
    /// height and step, say). Nested messages are checked too.
    fn validate(&self) -> Result<(), ValidationError>;

    /// The ROS package name (`geometry_msgs`).
    fn package_name() -> &'static str {
        Self::TYPE_NAME.split('/').next().unwrap_or_default()
    }

    /// The bare type name (`Twist`).
    fn short_name() -> &'static str {
        Self::TYPE_NAME.rsplit('/').next().unwrap_or_default()
    }

    /// The DDS type name ROS 2 uses on the wire (`geometry_msgs::msg::dds_::Twist_`).
    fn dds_type_name() -> String {
        format!(
            "{}::msg::dds_::{}_",
            Self::package_name(),
            Self::short_name()
        )
    }
}

/// The visdyn interface package, under the path ROS 2 users expect
/// (`visdyn_msgs::msg::Gate`).
pub mod msg {
    pub use crate::visdyn_msgs::*;
}
