//! The QoS profiles of `msgs/topics.toml` as `ros2-client` profiles.

use std::time::Duration;

use ros2_client::qos::{Durability, History, QosProfile, Reliability, WhenFull};
use visdyn_msgs::QosProfileKind;

/// How long a reliable writer may block when its history is full.
const MAX_BLOCKING: Duration = Duration::from_millis(100);

/// The `ros2-client` QoS for one of the system's profiles.
pub fn qos_profile(kind: QosProfileKind) -> QosProfile {
    let reliability = if kind.is_reliable() {
        Reliability::Reliable {
            when_full: WhenFull::Wait(MAX_BLOCKING),
        }
    } else {
        Reliability::BestEffort
    };
    let durability = if kind.is_transient_local() {
        Durability::TransientLocal
    } else {
        Durability::Volatile
    };
    QosProfile::subscription_default()
        .reliability(reliability)
        .durability(durability)
        .history(History::KeepLast {
            depth: kind.depth(),
        })
}
