//! ROS 2 plumbing shared by visdyn's Rust nodes, on `ros2-client` (RustDDS).
//!
//! What `ros2-client` leaves to the application, done once here:
//! - the domain id from `ROS_DOMAIN_ID` (ros2-client ignores it);
//! - participants restricted to loopback unless the user opts out, so no
//!   DDS traffic leaves the machine by default (`VISDYN_DDS_NETWORK`);
//! - the QoS profiles of `msgs/topics.toml`;
//! - publishers and subscriptions typed by [`visdyn_msgs::RosMessage`], so
//!   the DDS type name always matches the `.msg` type;
//! - logging through `tracing` with RustDDS's per-datagram noise quieted.

pub mod args;
pub mod clock;
pub mod context;
pub mod logging;
pub mod qos;
pub mod runtime;
pub mod sched;
pub mod typed;

pub use context::{domain_id_from_env, make_context, DomainError, NetworkScope};
pub use typed::{create_publisher, create_subscription, create_topic, message_type_name};
