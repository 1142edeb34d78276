//! Topics, publishers and subscriptions typed by the generated messages, so
//! the DDS type name on the wire always matches the `.msg` type.

use ros2_client::{MessageTypeName, Name, Node, Publisher, Subscription};
use rustdds::Topic;
use visdyn_msgs::{topic::TopicSpec, RosMessage};

use crate::qos::qos_profile;

/// A topic, publisher or subscription that could not be made.
#[derive(Debug, thiserror::Error)]
pub enum TopicError {
    /// The topic name is not a valid ROS 2 name.
    #[error("bad topic name {name:?}: {reason}")]
    BadName {
        /// The name.
        name: String,
        /// Why, from ros2-client.
        reason: String,
    },
    /// The Rust type does not match the topic's type in the topic table.
    #[error("topic {topic} carries {expected}, not {given}")]
    WrongType {
        /// The topic name.
        topic: &'static str,
        /// The type in the topic table.
        expected: &'static str,
        /// The Rust type's ROS name.
        given: &'static str,
    },
    /// ros2-client refused.
    #[error("cannot create {what} for {topic}: {reason}")]
    Create {
        /// Topic, publisher or subscription.
        what: &'static str,
        /// The topic name.
        topic: String,
        /// ros2-client's reason.
        reason: String,
    },
}

/// The `ros2-client` type name of a message type.
pub fn message_type_name<M: RosMessage>() -> MessageTypeName {
    MessageTypeName::new(M::package_name(), M::short_name())
}

/// Splits `/a/b/c` into ros2-client's (namespace `/a/b`, base `c`).
fn ros_name(full: &str) -> Result<Name, TopicError> {
    let (ns, base) = match full.rfind('/') {
        Some(0) => ("/", &full[1..]),
        Some(i) => (&full[..i], &full[i + 1..]),
        None => ("", full),
    };
    Name::new(ns, base).map_err(|e| TopicError::BadName {
        name: full.to_string(),
        reason: format!("{e:?}"),
    })
}

/// Creates the topic `name` of message type `M` with the QoS of `spec`.
/// `name` may differ from `spec.name` (a remap).
pub fn create_topic<M: RosMessage>(
    node: &mut Node,
    spec: &TopicSpec,
    name: &str,
) -> Result<Topic, TopicError> {
    if spec.type_name != M::TYPE_NAME {
        return Err(TopicError::WrongType {
            topic: spec.name,
            expected: spec.type_name,
            given: M::TYPE_NAME,
        });
    }
    node.create_topic(
        &ros_name(name)?,
        message_type_name::<M>(),
        &qos_profile(spec.qos),
    )
    .map_err(|e| TopicError::Create {
        what: "topic",
        topic: name.to_string(),
        reason: format!("{e:?}"),
    })
}

/// A publisher of `M` on `name` with the QoS of `spec`.
pub fn create_publisher<M: RosMessage>(
    node: &mut Node,
    spec: &TopicSpec,
    name: &str,
) -> Result<Publisher<M>, TopicError> {
    let topic = create_topic::<M>(node, spec, name)?;
    node.create_publisher::<M>(&topic, Some(qos_profile(spec.qos)))
        .map_err(|e| TopicError::Create {
            what: "publisher",
            topic: name.to_string(),
            reason: format!("{e:?}"),
        })
}

/// A subscription to `M` on `name` with the QoS of `spec`.
pub fn create_subscription<M: RosMessage + 'static>(
    node: &mut Node,
    spec: &TopicSpec,
    name: &str,
) -> Result<Subscription<M>, TopicError> {
    let topic = create_topic::<M>(node, spec, name)?;
    node.create_subscription::<M>(&topic, Some(qos_profile(spec.qos)))
        .map_err(|e| TopicError::Create {
            what: "subscription",
            topic: name.to_string(),
            reason: format!("{e:?}"),
        })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn topic_names_split_into_namespace_and_base() {
        assert!(ros_name("/camera/image_raw").is_ok());
        assert!(ros_name("/cmd_vel").is_ok());
        assert!(ros_name("/bad name").is_err());
    }

    #[test]
    fn type_names_come_from_the_msg_type() {
        let n = message_type_name::<visdyn_msgs::geometry_msgs::Twist>();
        assert_eq!(n.dds_msg_type(), "geometry_msgs::msg::dds_::Twist_");
    }
}
