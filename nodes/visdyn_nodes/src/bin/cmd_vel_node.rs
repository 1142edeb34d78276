//! `cmd_vel_node`: the safety layer. Subscribes `/visdyn/velocity_target`,
//! publishes `/cmd_vel`: clamped in speed and acceleration, hover when the
//! target is stale or not finite (see `visdyn_nodes::cmd_vel`).
//!
//! Publishing: at once for every accepted target (no added latency), and on
//! its own at `rate_hz` when no target came for a period. Under
//! `use_sim_time` (lockstep) the node publishes on its own only to hover
//! after a target went stale, so each simulator step sees exactly the
//! command made for its frame.
//!
//! Parameters: `max_speed_mps`, `max_vertical_speed_mps`, `max_accel_mps2`,
//! `target_timeout_secs`, `rate_hz`, `use_sim_time`.

#[cfg(not(feature = "ros"))]
compile_error!("the node binaries need the `ros` feature (a default one): build them without --no-default-features");

use anyhow::Result;
use visdyn_msgs::{geometry_msgs, msg, topics};
use visdyn_nodes::cmd_vel::{CmdVelConfig, CmdVelSafety, CmdVelState};
use visdyn_ros::runtime::NodeRuntime;

const PARAMS: &[&str] = &[
    "max_speed_mps",
    "max_vertical_speed_mps",
    "max_accel_mps2",
    "target_timeout_secs",
    "rate_hz",
];

fn main() -> Result<()> {
    let mut rt = NodeRuntime::start("cmd_vel_node", PARAMS)?;
    let d = CmdVelConfig::default();
    let config = CmdVelConfig {
        max_speed_mps: rt.args.param("max_speed_mps", d.max_speed_mps)?,
        max_vertical_speed_mps: rt
            .args
            .param("max_vertical_speed_mps", d.max_vertical_speed_mps)?,
        max_accel_mps2: rt.args.param("max_accel_mps2", d.max_accel_mps2)?,
        target_timeout_secs: rt
            .args
            .param("target_timeout_secs", d.target_timeout_secs)?,
        rate_hz: rt.args.param("rate_hz", d.rate_hz)?,
    };
    let mut safety = CmdVelSafety::new(config)?;
    let period = 1.0 / safety.config().rate_hz;
    let targets = rt.subscription::<geometry_msgs::TwistStamped>(&topics::VELOCITY_TARGET)?;
    let episodes = rt.subscription::<msg::EpisodeEvent>(&topics::EPISODE)?;
    let cmd_pub = rt.publisher::<geometry_msgs::Twist>(&topics::CMD_VEL)?;
    let sim = rt.clock.uses_sim_time();
    let mut last_publish: Option<f64> = None;
    let mut last_state = None;
    let mut warned_time_base = false;

    // Rejected targets (NaN, stale, out of order) logged at most once a second.
    let mut rejected_log = visdyn_ros::logging::Throttle::per_second();
    while rt.running() {
        let Some(now) = rt.now_secs() else {
            rt.idle(); // sim time: no /clock yet
            continue;
        };
        while let Some(e) = rt.take(&episodes, topics::EPISODE.name) {
            if e.event == msg::EpisodeEvent::RESET {
                // a new episode starts from rest (unless its first target came first)
                safety.reset_at(visdyn_msgs::time::time_secs(&e.header.stamp));
                last_publish = None;
            }
        }
        // A target is commanded at the time it is for (its stamp), so the
        // rate limit does not depend on whether /clock or the target arrived
        // first: lockstep runs stay deterministic.
        let mut publish_at: Option<f64> = None;
        while let Some(target) = rt.take(&targets, topics::VELOCITY_TARGET.name) {
            match safety.on_target(&target, now) {
                Ok(valid_at) => {
                    if !sim && (now - valid_at).abs() > 3600.0 && !warned_time_base {
                        warned_time_base = true;
                        tracing::warn!(
                            stamp_secs = valid_at,
                            now_secs = now,
                            "targets are stamped in another time base (they look stale): \
                             run with use_sim_time:=true when a simulator publishes /clock"
                        );
                    }
                    publish_at = Some(now.max(valid_at));
                }
                Err(e) => {
                    if let Some(left_out) = rejected_log.hit() {
                        tracing::warn!(left_out, total = rejected_log.total(), "{e}");
                    }
                }
            }
        }
        let due = last_publish.is_none_or(|t| now - t >= period || now < t);
        // Lockstep (sim time): the bridge advances one step per command, so
        // the node speaks on its own only when a target it had went stale
        // (a dead policy); before the first target the bridge's own timeout
        // hovers.
        let tick_at = match publish_at {
            Some(t) => Some(t),
            None if due && (!sim || safety.state_at(now) == CmdVelState::HoverStale) => Some(now),
            None => None,
        };
        if let Some(t) = tick_at {
            let (cmd, state) = safety.tick(t);
            if let Err(e) = cmd_pub.publish(cmd) {
                tracing::warn!("/cmd_vel publish failed: {e:?}");
            }
            last_publish = Some(now);
            if last_state != Some(state) {
                tracing::info!(?state, "command state");
                last_state = Some(state);
            }
        }
        rt.idle();
    }
    let stats = safety.stats();
    tracing::info!(?stats, "cmd_vel_node done");
    rt.stop((targets, episodes, cmd_pub));
    Ok(())
}
