//! The safety layer between the policy and the drone (`cmd_vel_node`).
//!
//! Input: `/visdyn/velocity_target` (TwistStamped, linear velocity in the
//! world frame, m/s). Output: `/cmd_vel` (Twist, same frame) at the control
//! rate. On every tick the command is:
//! - **hover** (zero velocity) when no target arrived yet, when the latest
//!   target is older than `target_timeout_secs` (by its header stamp, or by
//!   its arrival when unstamped), or when a target was not finite (it is
//!   dropped and counted, never forwarded);
//! - otherwise the target, clamped to `max_speed_mps` (horizontal norm) and
//!   `max_vertical_speed_mps`, and rate-limited so the commanded velocity
//!   changes by at most `max_accel_mps2 * dt` per tick.
//!
//! Hover goes through the same acceleration limit, so a stale input brakes
//! the drone instead of stopping it dead.

use visdyn_msgs::geometry_msgs::{Twist, TwistStamped, Vector3};
use visdyn_msgs::limits::SPEED_CAP_MPS;

/// Limits of the safety layer (ROS parameters of `cmd_vel_node`). The speed
/// limits default to the system's one speed cap ([`SPEED_CAP_MPS`],
/// `msgs/topics.toml` `[limits]`), the simulated drone's own (docs/sim.md).
#[derive(Debug, Clone, PartialEq)]
pub struct CmdVelConfig {
    /// Largest horizontal speed commanded, m/s.
    pub max_speed_mps: f64,
    /// Largest vertical speed commanded, m/s.
    pub max_vertical_speed_mps: f64,
    /// Largest change of the commanded velocity, m/s^2.
    pub max_accel_mps2: f64,
    /// A target older than this is stale: hover, s.
    pub target_timeout_secs: f64,
    /// Rate of `/cmd_vel`, Hz.
    pub rate_hz: f64,
}

impl Default for CmdVelConfig {
    fn default() -> Self {
        Self {
            max_speed_mps: SPEED_CAP_MPS,
            max_vertical_speed_mps: SPEED_CAP_MPS,
            max_accel_mps2: 15.0,
            target_timeout_secs: 0.1,
            rate_hz: 30.0,
        }
    }
}

/// A configuration value that cannot work.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("cmd_vel_node parameter {name}: {reason} (got {value})")]
pub struct ConfigError {
    /// The parameter.
    pub name: &'static str,
    /// Its value.
    pub value: f64,
    /// Why it is refused.
    pub reason: &'static str,
}

impl CmdVelConfig {
    /// Checks every limit is finite and positive.
    pub fn validate(&self) -> Result<(), ConfigError> {
        for (name, value) in [
            ("max_speed_mps", self.max_speed_mps),
            ("max_vertical_speed_mps", self.max_vertical_speed_mps),
            ("max_accel_mps2", self.max_accel_mps2),
            ("target_timeout_secs", self.target_timeout_secs),
            ("rate_hz", self.rate_hz),
        ] {
            if !(value.is_finite() && value > 0.0) {
                return Err(ConfigError {
                    name,
                    value,
                    reason: "must be finite and > 0",
                });
            }
        }
        Ok(())
    }
}

/// Why the layer commands what it commands.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum CmdVelState {
    /// Following the (clamped) target.
    Tracking,
    /// No target yet.
    HoverNoTarget,
    /// The latest target is older than the timeout.
    HoverStale,
}

/// Counters for logs and tests.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct CmdVelStats {
    /// Targets taken.
    pub accepted: u64,
    /// Targets dropped because a value was NaN or infinite.
    pub rejected_non_finite: u64,
    /// Ticks on which the target was clamped (speed or acceleration).
    pub clamped: u64,
    /// Ticks spent hovering.
    pub hover_ticks: u64,
}

/// A target that was refused.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum TargetRejected {
    /// A component was NaN or infinite.
    #[error("velocity target has a non-finite component {0:?}: dropped")]
    NonFinite([f64; 3]),
}

#[derive(Debug, Clone)]
struct Target {
    velocity: [f64; 3],
    /// When the target was valid: its stamp, or its arrival when unstamped, s.
    valid_at_secs: f64,
}

/// The safety layer's state.
#[derive(Debug, Clone)]
pub struct CmdVelSafety {
    config: CmdVelConfig,
    target: Option<Target>,
    last_command: [f64; 3],
    last_tick_secs: Option<f64>,
    stats: CmdVelStats,
}

impl CmdVelSafety {
    /// A safety layer with validated limits.
    pub fn new(config: CmdVelConfig) -> Result<Self, ConfigError> {
        config.validate()?;
        Ok(Self {
            config,
            target: None,
            last_command: [0.0; 3],
            last_tick_secs: None,
            stats: CmdVelStats::default(),
        })
    }

    /// The limits in force.
    pub fn config(&self) -> &CmdVelConfig {
        &self.config
    }

    /// Counters so far.
    pub fn stats(&self) -> CmdVelStats {
        self.stats
    }

    /// Takes a velocity target that arrived at `now_secs`; returns the time
    /// it is valid for (its stamp, or `now_secs` when unstamped). A
    /// non-finite one is dropped (the previous target keeps ageing towards
    /// hover).
    pub fn on_target(&mut self, msg: &TwistStamped, now_secs: f64) -> Result<f64, TargetRejected> {
        let v = [msg.twist.linear.x, msg.twist.linear.y, msg.twist.linear.z];
        if v.iter().any(|c| !c.is_finite()) {
            self.stats.rejected_non_finite += 1;
            return Err(TargetRejected::NonFinite(v));
        }
        let stamp = visdyn_msgs::time::time_secs(&msg.header.stamp);
        let unstamped = msg.header.stamp.sec == 0 && msg.header.stamp.nanosec == 0;
        let valid_at_secs = if unstamped { now_secs } else { stamp };
        self.target = Some(Target {
            velocity: v,
            valid_at_secs,
        });
        self.stats.accepted += 1;
        Ok(valid_at_secs)
    }

    /// Starts over, as at power-up: no target, the drone at rest. Called for
    /// a new episode, so every episode is commanded the same way whatever
    /// came before.
    pub fn reset(&mut self) {
        self.target = None;
        self.last_command = [0.0; 3];
        self.last_tick_secs = None;
    }

    /// Goes on from a command already being flown, as after a restart that
    /// kept the vehicle moving (a resumed training run replays its episodes
    /// up to the last command it sent): no target, the next tick limits the
    /// change from `last_command` over one period.
    pub fn resume_from(&mut self, last_command: [f64; 3]) {
        self.target = None;
        self.last_command = last_command;
        self.last_tick_secs = None;
    }

    /// A new episode that started at `start_secs` (its RESET's stamp): starts
    /// over, unless the new episode's first target (stamped exactly then) came
    /// before its RESET and was commanded already (the topics are not ordered
    /// with each other).
    pub fn reset_at(&mut self, start_secs: f64) {
        if !self
            .last_tick_secs
            .is_some_and(|t| (t - start_secs).abs() < 1e-6)
        {
            self.reset();
        }
    }

    /// What [`CmdVelSafety::tick`] would do at `now_secs`, without doing it.
    pub fn state_at(&self, now_secs: f64) -> CmdVelState {
        match &self.target {
            None => CmdVelState::HoverNoTarget,
            Some(t) if now_secs - t.valid_at_secs > self.config.target_timeout_secs => {
                CmdVelState::HoverStale
            }
            Some(_) => CmdVelState::Tracking,
        }
    }

    /// The command for `now_secs`, and why. Time going backwards (a new
    /// simulation) starts the layer over. Every tick is a command sent: the
    /// rate limit counts from the last one.
    pub fn tick(&mut self, now_secs: f64) -> (Twist, CmdVelState) {
        if self.last_tick_secs.is_some_and(|t| now_secs < t) {
            self.reset();
        }
        let state = self.state_at(now_secs);
        let wanted = match (&self.target, state) {
            (Some(t), CmdVelState::Tracking) => t.velocity,
            _ => [0.0; 3],
        };
        if state != CmdVelState::Tracking {
            self.stats.hover_ticks += 1;
        }
        let limited = self.clamp_speed(wanted);
        let period = 1.0 / self.config.rate_hz;
        let dt = match self.last_tick_secs {
            // Never more than one period of change; a tick within a microsecond
            // of a period after the last is one period (stamps are rounded to
            // ns, so the same step reads 1/30 s +- 1 ns from different clocks).
            Some(prev) if now_secs - prev < period - 1e-6 => now_secs - prev,
            _ => period,
        };
        let command = self.limit_accel(limited, dt);
        if command != wanted {
            self.stats.clamped += u64::from(state == CmdVelState::Tracking);
        }
        self.last_command = command;
        self.last_tick_secs = Some(now_secs);
        let twist = Twist {
            linear: Vector3 {
                x: command[0],
                y: command[1],
                z: command[2],
            },
            angular: Vector3::default(),
        };
        (twist, state)
    }

    fn clamp_speed(&self, v: [f64; 3]) -> [f64; 3] {
        let horizontal = v[0].hypot(v[1]);
        let scale = if horizontal > self.config.max_speed_mps {
            self.config.max_speed_mps / horizontal
        } else {
            1.0
        };
        let vz_max = self.config.max_vertical_speed_mps;
        [v[0] * scale, v[1] * scale, v[2].clamp(-vz_max, vz_max)]
    }

    fn limit_accel(&self, v: [f64; 3], dt: f64) -> [f64; 3] {
        let d = [
            v[0] - self.last_command[0],
            v[1] - self.last_command[1],
            v[2] - self.last_command[2],
        ];
        let norm = (d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt();
        let max_step = self.config.max_accel_mps2 * dt;
        if norm <= max_step {
            return v;
        }
        let s = max_step / norm;
        [
            self.last_command[0] + d[0] * s,
            self.last_command[1] + d[1] * s,
            self.last_command[2] + d[2] * s,
        ]
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;
    use visdyn_msgs::time::time_from_secs;

    fn target(v: [f64; 3], stamp_secs: f64) -> TwistStamped {
        let mut t = TwistStamped::default();
        t.header.stamp = time_from_secs(stamp_secs);
        t.twist.linear = Vector3 {
            x: v[0],
            y: v[1],
            z: v[2],
        };
        t
    }

    fn lin(t: &Twist) -> [f64; 3] {
        [t.linear.x, t.linear.y, t.linear.z]
    }

    fn layer() -> CmdVelSafety {
        CmdVelSafety::new(CmdVelConfig {
            max_accel_mps2: 1e9, // no rate limit unless a test wants one
            ..Default::default()
        })
        .unwrap()
    }

    #[test]
    fn resuming_from_a_command_limits_the_next_change_from_it() {
        let cfg = CmdVelConfig::default(); // 15 m/s^2 at 30 Hz: 0.5 m/s per tick
        let mut flown = CmdVelSafety::new(cfg.clone()).unwrap();
        let mut resumed = CmdVelSafety::new(cfg).unwrap();
        let mut last = [0.0; 3];
        for k in 0..6 {
            let t = k as f64 / 30.0;
            flown.on_target(&target([2.0, -1.0, 0.5], t), t).unwrap();
            last = lin(&flown.tick(t).0);
        }
        resumed.resume_from(last);
        let t = 6.0 / 30.0;
        for s in [&mut flown, &mut resumed] {
            s.on_target(&target([-2.0, 0.0, 0.0], t), t).unwrap();
        }
        let (a, b) = (lin(&flown.tick(t).0), lin(&resumed.tick(t).0));
        assert_eq!(a, b);
        let step: f64 = (0..3).map(|i| (a[i] - last[i]).powi(2)).sum::<f64>().sqrt();
        assert!((step - 0.5).abs() < 1e-9, "one period's change, got {step}");
        // and a resumed layer with no target hovers, as a fresh one does
        resumed.resume_from(last);
        assert_eq!(resumed.tick(1.0).1, CmdVelState::HoverNoTarget);
    }

    #[test]
    fn without_a_target_the_drone_hovers() {
        let mut s = layer();
        let (cmd, state) = s.tick(10.0);
        assert_eq!(lin(&cmd), [0.0; 3]);
        assert_eq!(state, CmdVelState::HoverNoTarget);
    }

    #[test]
    fn a_fresh_target_within_limits_passes_unchanged() {
        let mut s = layer();
        s.on_target(&target([1.0, -0.5, 0.25], 10.0), 10.0).unwrap();
        let (cmd, state) = s.tick(10.05);
        assert_eq!(lin(&cmd), [1.0, -0.5, 0.25]);
        assert_eq!(state, CmdVelState::Tracking);
    }

    #[test]
    fn a_target_older_than_the_timeout_makes_the_drone_hover() {
        let mut s = layer();
        s.on_target(&target([1.0, 0.0, 0.0], 10.0), 10.0).unwrap();
        assert_eq!(s.tick(10.1).1, CmdVelState::Tracking);
        let (cmd, state) = s.tick(10.1001);
        assert_eq!(state, CmdVelState::HoverStale);
        assert_eq!(lin(&cmd), [0.0; 3]);
    }

    #[test]
    fn staleness_counts_from_the_stamp_not_the_arrival() {
        let mut s = layer();
        s.on_target(&target([1.0, 0.0, 0.0], 9.0), 10.0).unwrap(); // a second old on arrival
        assert_eq!(s.tick(10.0).1, CmdVelState::HoverStale);
    }

    #[test]
    fn an_unstamped_target_ages_from_its_arrival() {
        let mut s = layer();
        let mut t = target([1.0, 0.0, 0.0], 0.0);
        t.header.stamp = Default::default();
        s.on_target(&t, 50.0).unwrap();
        assert_eq!(s.tick(50.05).1, CmdVelState::Tracking);
        assert_eq!(s.tick(50.2).1, CmdVelState::HoverStale);
    }

    #[test]
    fn non_finite_targets_are_dropped_and_never_commanded() {
        let mut s = layer();
        s.on_target(&target([0.5, 0.0, 0.0], 1.0), 1.0).unwrap();
        for bad in [
            [f64::NAN, 0.0, 0.0],
            [0.0, f64::INFINITY, 0.0],
            [0.0, 0.0, f64::NEG_INFINITY],
        ] {
            assert!(s.on_target(&target(bad, 1.01), 1.01).is_err());
        }
        let (cmd, _) = s.tick(1.02);
        assert_eq!(lin(&cmd), [0.5, 0.0, 0.0], "the last good target is kept");
        assert_eq!(s.stats().rejected_non_finite, 3);
        let (cmd, state) = s.tick(1.5);
        assert_eq!((lin(&cmd), state), ([0.0; 3], CmdVelState::HoverStale));
    }

    #[test]
    fn speed_is_clamped_preserving_the_horizontal_direction() {
        let mut s = layer();
        s.on_target(&target([30.0, 40.0, -9.0], 1.0), 1.0).unwrap();
        let (cmd, _) = s.tick(1.0);
        let v = lin(&cmd);
        assert!((v[0].hypot(v[1]) - 3.0).abs() < 1e-12);
        assert!((v[1] / v[0] - 40.0 / 30.0).abs() < 1e-12);
        assert_eq!(v[2], -3.0);
        assert_eq!(s.stats().clamped, 1);
    }

    #[test]
    fn acceleration_is_limited_per_tick_and_hover_brakes_smoothly() {
        let mut s = CmdVelSafety::new(CmdVelConfig {
            max_accel_mps2: 3.0,
            ..Default::default()
        })
        .unwrap();
        s.on_target(&target([2.0, 0.0, 0.0], 0.0), 0.0).unwrap();
        let (cmd, _) = s.tick(0.0);
        assert!(
            (cmd.linear.x - 0.1).abs() < 1e-12,
            "3 m/s^2 over 1/30 s: {}",
            cmd.linear.x
        );
        let mut t = 0.0;
        for _ in 0..29 {
            t += 1.0 / 30.0;
            s.on_target(&target([2.0, 0.0, 0.0], t), t).unwrap();
            s.tick(t);
        }
        let (cmd, _) = s.tick(t);
        assert!(
            (cmd.linear.x - 2.0).abs() < 1e-9,
            "reached after 2/3 s: {}",
            cmd.linear.x
        );
        // The target goes stale: hover is approached at the same limit.
        let (cmd, state) = s.tick(t + 1.0 / 30.0 + 0.2);
        assert_eq!(state, CmdVelState::HoverStale);
        assert!((cmd.linear.x - 1.9).abs() < 1e-9, "{}", cmd.linear.x);
    }

    #[test]
    fn time_going_backwards_or_a_reset_starts_the_layer_over() {
        let mut s = CmdVelSafety::new(CmdVelConfig {
            max_accel_mps2: 3.0,
            ..Default::default()
        })
        .unwrap();
        for i in 0..40 {
            let t = 100.0 + f64::from(i) / 30.0;
            s.on_target(&target([2.0, 0.0, 0.0], t), t).unwrap();
            s.tick(t);
        }
        // A new simulation starts at t = 0: the first command is as from rest.
        s.on_target(&target([2.0, 0.0, 0.0], 0.0), 0.0).unwrap();
        let (cmd, state) = s.tick(0.0);
        assert_eq!(state, CmdVelState::HoverNoTarget, "the old target is gone");
        assert_eq!(lin(&cmd), [0.0; 3]);
        s.on_target(&target([2.0, 0.0, 0.0], 0.0), 0.0).unwrap();
        s.reset();
        s.on_target(&target([2.0, 0.0, 0.0], 0.0), 0.0).unwrap();
        let (cmd, _) = s.tick(0.0);
        assert!((cmd.linear.x - 0.1).abs() < 1e-12, "{}", cmd.linear.x);
    }

    #[test]
    fn invalid_limits_are_refused_naming_the_parameter() {
        let err = CmdVelSafety::new(CmdVelConfig {
            target_timeout_secs: 0.0,
            ..Default::default()
        })
        .unwrap_err();
        assert_eq!(err.name, "target_timeout_secs");
        assert!(CmdVelSafety::new(CmdVelConfig {
            max_speed_mps: f64::NAN,
            ..Default::default()
        })
        .is_err());
    }

    proptest! {
        #[test]
        fn no_input_sequence_makes_a_command_exceed_the_limits_or_go_non_finite(
            inputs in proptest::collection::vec((proptest::array::uniform3(proptest::num::f64::ANY), 0.0f64..0.3), 1..60)
        ) {
            let mut s = CmdVelSafety::new(CmdVelConfig::default()).unwrap();
            let mut now = 0.0;
            let mut prev = [0.0f64; 3];
            for (v, dt) in inputs {
                now += dt;
                let _ = s.on_target(&target(v, now), now);
                let (cmd, _) = s.tick(now);
                let c = lin(&cmd);
                prop_assert!(c.iter().all(|x| x.is_finite()));
                prop_assert!(c[0].hypot(c[1]) <= 3.0 + 1e-9);
                prop_assert!(c[2].abs() <= 3.0 + 1e-9);
                let step = ((c[0]-prev[0]).powi(2) + (c[1]-prev[1]).powi(2) + (c[2]-prev[2]).powi(2)).sqrt();
                prop_assert!(step <= 15.0 / 30.0 + 1e-9);
                prev = c;
            }
        }
    }
}
