//! Topic descriptions: the table itself is generated into [`crate::topics`]
//! from `msgs/topics.toml`.

pub use crate::QosProfileKind;

/// A ROS 2 topic of the system.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct TopicSpec {
    /// The ROS topic name (`/camera/image_raw`).
    pub name: &'static str,
    /// The ROS type name (`sensor_msgs/msg/Image`).
    pub type_name: &'static str,
    /// The QoS profile publishers and subscribers use.
    pub qos: QosProfileKind,
}

impl TopicSpec {
    /// The DDS topic name (ROS topic `/a/b` is DDS topic `rt/a/b`).
    pub fn dds_name(&self) -> String {
        format!("rt{}", self.name)
    }

    /// The topic's `ros2msg` schema text, for bags.
    pub fn schema(&self) -> Option<&'static str> {
        crate::schema_of(self.type_name)
    }
}
