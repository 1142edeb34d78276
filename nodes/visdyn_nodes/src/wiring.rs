//! What the node binaries share of their ROS 2 wiring (feature `ros`).

use anyhow::Result;
use ros2_client::Subscription;
use visdyn_msgs::{msg, topics};
use visdyn_ros::runtime::NodeRuntime;

/// The privileged topics (`/visdyn/projectiles`, `/visdyn/target_gate`),
/// subscribed only for a node whose model reads them (the expert, the
/// privileged policy, the pass-through module): a vision-only graph does not
/// even subscribe, so nothing published there can reach it.
pub struct TruthTopics {
    subs: Option<(Subscription<msg::ProjectileArray>, Subscription<msg::Gate>)>,
}

impl TruthTopics {
    /// Subscribes when `needed`, else holds nothing.
    pub fn subscribe_if(rt: &mut NodeRuntime, needed: bool) -> Result<Self> {
        let subs = if needed {
            Some((
                rt.subscription::<msg::ProjectileArray>(&topics::PROJECTILES)?,
                rt.subscription::<msg::Gate>(&topics::TARGET_GATE)?,
            ))
        } else {
            None
        };
        Ok(Self { subs })
    }

    /// Every valid message waiting (none when not subscribed).
    pub fn drain(&self, rt: &mut NodeRuntime) -> (Vec<msg::ProjectileArray>, Vec<msg::Gate>) {
        let (mut ps, mut gs) = (Vec::new(), Vec::new());
        if let Some((projectiles, gates)) = &self.subs {
            while let Some(p) = rt.take(projectiles, topics::PROJECTILES.name) {
                ps.push(p);
            }
            while let Some(g) = rt.take(gates, topics::TARGET_GATE.name) {
                gs.push(g);
            }
        }
        (ps, gs)
    }
}

/// libtorch's intra-op threads for a node's model (`torch_threads`): one by
/// default. A node shares a small machine with the simulator and the other
/// model node; with libtorch's default (a thread per core) each inference
/// fights the others for every core, and on 2 cores the vision graph's
/// act time went from p50 3.2 / p99 4.7 ms with one thread to 6.9 / 31.7 ms
/// (research/0029, `make bench-latency`).
#[cfg(feature = "learned")]
pub fn torch_threads(rt: &NodeRuntime) -> Result<()> {
    let n: u64 = rt.args.param("torch_threads", 1u64)?;
    if n == 0 || n > 256 {
        anyhow::bail!("parameter torch_threads: must be in 1..=256, got {n}");
    }
    tch::set_num_threads(n as i32);
    Ok(())
}
