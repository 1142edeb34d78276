//! QoS in rosbag2's form: the `offered_qos_profiles` of a topic, as the YAML
//! text in the mcap channel metadata and as the list in `metadata.yaml`
//! (version 9 spelling: `history: keep_last`, `reliability: best_effort`...).

use serde::{Deserialize, Serialize};
use visdyn_msgs::QosProfileKind;

/// rosbag2's "infinite" duration (`RMW_DURATION_INFINITE`), as it writes it.
pub const INFINITE: QosTime = QosTime {
    sec: 9_223_372_036,
    nsec: 854_775_807,
};

/// A duration in a QoS profile.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct QosTime {
    /// Seconds.
    pub sec: i64,
    /// Nanoseconds.
    pub nsec: i64,
}

/// One offered QoS profile, field for field as rosbag2 writes it.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct OfferedQos {
    /// `keep_last` or `keep_all`.
    pub history: String,
    /// History depth.
    pub depth: u32,
    /// `reliable` or `best_effort`.
    pub reliability: String,
    /// `volatile` or `transient_local`.
    pub durability: String,
    /// Deadline.
    pub deadline: QosTime,
    /// Lifespan.
    pub lifespan: QosTime,
    /// `automatic`.
    pub liveliness: String,
    /// Liveliness lease.
    pub liveliness_lease_duration: QosTime,
    /// Always false here.
    pub avoid_ros_namespace_conventions: bool,
}

impl OfferedQos {
    /// The profile of one of the system's QoS kinds.
    pub fn of(kind: QosProfileKind) -> Self {
        Self {
            history: "keep_last".into(),
            depth: kind.depth() as u32,
            reliability: if kind.is_reliable() {
                "reliable"
            } else {
                "best_effort"
            }
            .into(),
            durability: if kind.is_transient_local() {
                "transient_local"
            } else {
                "volatile"
            }
            .into(),
            deadline: INFINITE,
            lifespan: INFINITE,
            liveliness: "automatic".into(),
            liveliness_lease_duration: INFINITE,
            avoid_ros_namespace_conventions: false,
        }
    }

    /// Back to the system's kind with the same reliability, durability and
    /// depth, if there is one.
    pub fn kind(&self) -> Option<QosProfileKind> {
        [
            QosProfileKind::SensorData,
            QosProfileKind::Reliable,
            QosProfileKind::Events,
            QosProfileKind::Clock,
        ]
        .into_iter()
        .find(|k| {
            let o = Self::of(*k);
            o.reliability == self.reliability
                && o.durability == self.durability
                && o.depth == self.depth
        })
    }
}

/// The YAML text of a list of profiles (the mcap channel metadata value).
pub fn profiles_yaml(profiles: &[OfferedQos]) -> String {
    serde_yaml::to_string(profiles).unwrap_or_default()
}

/// Parses the YAML text of the mcap channel metadata.
pub fn parse_profiles_yaml(text: &str) -> Option<Vec<OfferedQos>> {
    serde_yaml::from_str(text).ok()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_kind_round_trips_through_the_yaml() {
        for k in [
            QosProfileKind::SensorData,
            QosProfileKind::Reliable,
            QosProfileKind::Events,
            QosProfileKind::Clock,
        ] {
            let text = profiles_yaml(&[OfferedQos::of(k)]);
            assert!(text.contains("history: keep_last"), "{text}");
            let back = parse_profiles_yaml(&text).unwrap();
            assert_eq!(back[0].kind(), Some(k));
        }
    }
}
