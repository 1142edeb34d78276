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

/// A `/clock` message forward of the current time by more than this, s, is
/// refused: one control step of the simulator is 1/30 s, an episode reset
/// keeps /clock monotonic, so only a forged or broken clock jumps that far.
pub const MAX_CLOCK_JUMP_SECS: f64 = 5.0;
/// The writer the clock follows is replaced by another only after it has
/// been silent this long, s (wall time): a restarted simulator, not a second
/// publisher beside a live one.
pub const CLOCK_SOURCE_SILENCE_SECS: f64 = 0.5;

/// What [`NodeClock::on_clock_from`] did with a `/clock` message.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum ClockVerdict {
    /// Taken: time moves forward (or stays) on the followed writer's timeline.
    Accepted,
    /// Taken from a new writer after the followed one went silent (a
    /// restarted simulation: time may start again).
    SourceChanged { from_secs: f64, to_secs: f64 },
    /// Refused: the followed writer's time went backwards.
    Backwards { now_secs: f64, got_secs: f64 },
    /// Refused: more than [`MAX_CLOCK_JUMP_SECS`] ahead.
    FarAhead { now_secs: f64, got_secs: f64 },
    /// Refused: another writer while the followed one is alive.
    SecondPublisher { got_secs: f64 },
}

impl ClockVerdict {
    /// Whether the message was taken.
    pub fn taken(&self) -> bool {
        matches!(self, Self::Accepted | Self::SourceChanged { .. })
    }
}

/// Wall time or simulated time (`use_sim_time`).
#[derive(Debug, Clone, Default)]
pub struct NodeClock {
    use_sim_time: bool,
    latest_sim: Option<Time>,
    /// The writer followed (its GUID) and when it was last heard (wall, s).
    source: Option<([u8; 16], f64)>,
    /// A jump of the followed writer that keeps going: (wall time of its
    /// first message, its latest time). Taken once it has gone on for
    /// [`CLOCK_SOURCE_SILENCE_SECS`] with nothing on the old timeline (a
    /// looping bag, a restarted timeline), never from one message.
    rewind: Option<(f64, f64)>,
    /// `/clock` messages refused (backwards, far ahead, second publisher).
    pub refused: u64,
}

impl NodeClock {
    /// A clock; with `use_sim_time` it reads the latest `/clock` message.
    pub fn new(use_sim_time: bool) -> Self {
        Self {
            use_sim_time,
            latest_sim: None,
            source: None,
            rewind: None,
            refused: 0,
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

    /// Takes a `/clock` message from writer `source` (its GUID) heard at
    /// `wall_secs` (monotonic wall time), guarded: the clock follows one
    /// writer; its time may not go backwards nor jump more than
    /// [`MAX_CLOCK_JUMP_SECS`] ahead; another writer is followed only once
    /// the followed one has been silent [`CLOCK_SOURCE_SILENCE_SECS`] (a
    /// restarted simulator; its time may start again). Refusals are counted
    /// in [`NodeClock::refused`]; the caller logs them.
    pub fn on_clock_from(
        &mut self,
        msg: &rosgraph_msgs::Clock,
        source: [u8; 16],
        wall_secs: f64,
    ) -> ClockVerdict {
        if !self.use_sim_time {
            return ClockVerdict::Accepted;
        }
        let got = time_secs(&msg.clock);
        let verdict = match (self.source, self.now_secs()) {
            (Some((followed, _)), Some(now)) if followed == source => {
                let jumped = got < now || got - now > MAX_CLOCK_JUMP_SECS;
                let persists = match self.rewind {
                    Some((since, last)) => {
                        jumped
                            && got >= last
                            && got - last <= MAX_CLOCK_JUMP_SECS
                            && wall_secs - since >= CLOCK_SOURCE_SILENCE_SECS
                    }
                    None => false,
                };
                if jumped {
                    let since = match self.rewind {
                        Some((since, last)) if got >= last && got - last <= MAX_CLOCK_JUMP_SECS => {
                            since
                        }
                        _ => wall_secs,
                    };
                    self.rewind = Some((since, got));
                } else {
                    self.rewind = None;
                }
                if persists {
                    self.rewind = None;
                    ClockVerdict::SourceChanged {
                        from_secs: now,
                        to_secs: got,
                    }
                } else if got < now {
                    ClockVerdict::Backwards {
                        now_secs: now,
                        got_secs: got,
                    }
                } else if got - now > MAX_CLOCK_JUMP_SECS {
                    ClockVerdict::FarAhead {
                        now_secs: now,
                        got_secs: got,
                    }
                } else {
                    ClockVerdict::Accepted
                }
            }
            (Some((_, heard)), Some(now)) => {
                if wall_secs - heard >= CLOCK_SOURCE_SILENCE_SECS {
                    ClockVerdict::SourceChanged {
                        from_secs: now,
                        to_secs: got,
                    }
                } else {
                    ClockVerdict::SecondPublisher { got_secs: got }
                }
            }
            _ => ClockVerdict::Accepted,
        };
        if let ClockVerdict::SourceChanged { .. } = verdict {
            self.rewind = None;
        }
        if verdict.taken() {
            self.latest_sim = Some(msg.clock.clone());
            self.source = Some((source, wall_secs));
        } else {
            self.refused += 1;
            if let Some((followed, _)) = self.source {
                if followed == source {
                    // the followed writer is alive, whatever it said
                    self.source = Some((followed, wall_secs));
                }
            }
        }
        verdict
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

    fn clock(sec: i32, nanosec: u32) -> rosgraph_msgs::Clock {
        rosgraph_msgs::Clock {
            clock: Time { sec, nanosec },
        }
    }

    #[test]
    fn a_guarded_clock_follows_one_writer_and_refuses_jumps_and_intruders() {
        let (sim, intruder, restarted) = ([1u8; 16], [2u8; 16], [3u8; 16]);
        let mut c = NodeClock::new(true);
        assert!(c.on_clock_from(&clock(10, 0), sim, 0.0).taken());
        assert!(c.on_clock_from(&clock(10, 33_000_000), sim, 0.03).taken());
        // a forged clock beside the live simulator: refused, time unchanged
        let v = c.on_clock_from(&clock(500, 0), intruder, 0.05);
        assert_eq!(v, ClockVerdict::SecondPublisher { got_secs: 500.0 });
        let t = |sec, nanosec| Some(time_secs(&Time { sec, nanosec }));
        assert_eq!(c.now_secs(), t(10, 33_000_000));
        // the simulator's own clock may not go back nor leap ahead
        assert!(matches!(
            c.on_clock_from(&clock(3, 0), sim, 0.06),
            ClockVerdict::Backwards { .. }
        ));
        assert!(matches!(
            c.on_clock_from(&clock(16, 0), sim, 0.07),
            ClockVerdict::FarAhead { .. }
        ));
        assert!(c.on_clock_from(&clock(10, 66_000_000), sim, 0.08).taken());
        assert_eq!(c.refused, 3);
        // the intruder, still while the simulator was heard recently: refused
        assert!(!c.on_clock_from(&clock(0, 0), intruder, 0.5).taken());
        // the simulator stops; a restarted one (new writer) takes over, from zero
        let v = c.on_clock_from(&clock(0, 33_000_000), restarted, 0.08 + 0.6);
        assert_eq!(
            v,
            ClockVerdict::SourceChanged {
                from_secs: t(10, 66_000_000).unwrap(),
                to_secs: t(0, 33_000_000).unwrap()
            }
        );
        assert_eq!(c.now_secs(), t(0, 33_000_000));
    }

    #[test]
    fn a_rewind_that_goes_on_is_followed_a_single_one_is_not() {
        let sim = [1u8; 16];
        let mut c = NodeClock::new(true);
        c.on_clock_from(&clock(100, 0), sim, 0.0);
        // one message back in time between normal ones: refused, forgotten
        assert!(!c.on_clock_from(&clock(1, 0), sim, 0.01).taken());
        assert!(c.on_clock_from(&clock(100, 10_000_000), sim, 0.02).taken());
        // a looping bag: the writer starts again and keeps going
        let mut taken_at = None;
        for k in 0..40u32 {
            let wall = 0.03 + f64::from(k) * 0.02;
            let v = c.on_clock_from(&clock(0, k * 20_000_000), sim, wall);
            if v.taken() {
                taken_at = Some(wall);
                assert!(matches!(v, ClockVerdict::SourceChanged { .. }), "{v:?}");
                break;
            }
        }
        let at = taken_at.expect("the rewound timeline is followed");
        assert!((0.5..0.6).contains(&(at - 0.03)), "after {at} s");
        assert!(c.now_secs().unwrap() < 1.0);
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
