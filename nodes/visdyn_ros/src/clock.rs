//! The node's clock: wall time, or simulated time from a standard `/clock`.
//!
//! ros2-client 0.12.1's own sim time subscribes to `/clock` with the type
//! `builtin_interfaces/Time`, while ROS 2 publishes `rosgraph_msgs/msg/Clock`
//! (see ros2-wire.md), so it never hears a standard clock. visdyn's nodes keep
//! simulated time here instead, fed by their own subscription of the standard
//! type (`topics::CLOCK`).

use std::time::{SystemTime, UNIX_EPOCH};

use visdyn_msgs::{builtin_interfaces::Time, rosgraph_msgs};

// The stamp arithmetic lives in the message crate (no DDS needed for it).
pub use visdyn_msgs::time::{time_from_secs, time_secs};

/// Wall time or simulated time (`use_sim_time`).
#[derive(Debug, Clone, Default)]
pub struct NodeClock {
    use_sim_time: bool,
    latest_sim: Option<Time>,
}

impl NodeClock {
    /// A clock; with `use_sim_time` it reads the latest `/clock` message.
    pub fn new(use_sim_time: bool) -> Self {
        Self {
            use_sim_time,
            latest_sim: None,
        }
    }

    /// Whether this clock follows `/clock`.
    pub fn uses_sim_time(&self) -> bool {
        self.use_sim_time
    }

    /// Takes a `/clock` message (ignored unless `use_sim_time`). Time may
    /// jump backwards (a simulator reset, a looping bag): the newest wins.
    pub fn on_clock(&mut self, msg: &rosgraph_msgs::Clock) {
        if self.use_sim_time {
            self.latest_sim = Some(msg.clock.clone());
        }
    }

    /// Now: wall time, or the latest simulated time; `None` while a
    /// sim-time node has not heard `/clock` yet (ROS 2 reports zero then).
    pub fn now(&self) -> Option<Time> {
        if self.use_sim_time {
            self.latest_sim.clone()
        } else {
            let d = SystemTime::now()
                .duration_since(UNIX_EPOCH)
                .unwrap_or_default();
            Some(Time {
                sec: d.as_secs().min(i32::MAX as u64) as i32,
                nanosec: d.subsec_nanos(),
            })
        }
    }

    /// Now in seconds (see [`NodeClock::now`]).
    pub fn now_secs(&self) -> Option<f64> {
        self.now().map(|t| time_secs(&t))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_sim_time_clock_follows_clock_messages_and_waits_for_the_first() {
        let mut c = NodeClock::new(true);
        assert_eq!(c.now(), None);
        c.on_clock(&rosgraph_msgs::Clock {
            clock: Time {
                sec: 3,
                nanosec: 250_000_000,
            },
        });
        assert_eq!(c.now_secs(), Some(3.25));
        c.on_clock(&rosgraph_msgs::Clock {
            clock: Time { sec: 1, nanosec: 0 },
        });
        assert_eq!(c.now_secs(), Some(1.0), "a reset moves time back");
    }

    #[test]
    fn a_wall_clock_ignores_clock_messages() {
        let mut c = NodeClock::new(false);
        c.on_clock(&rosgraph_msgs::Clock {
            clock: Time { sec: 3, nanosec: 0 },
        });
        assert!(c.now_secs().unwrap() > 1.7e9);
    }

    #[test]
    fn seconds_convert_to_time_and_back() {
        for s in [0.0, 1.5, 12.345678901, 1e6 + 0.999999999] {
            let t = time_from_secs(s);
            assert!(t.nanosec < 1_000_000_000);
            assert!((time_secs(&t) - s).abs() < 1e-9, "{s}");
        }
        assert_eq!(time_from_secs(f64::NAN), Time { sec: 0, nanosec: 0 });
        assert_eq!(time_from_secs(-4.0), Time { sec: 0, nanosec: 0 });
    }
}
