//! `policy_node`: one velocity target per camera frame on
//! `/visdyn/velocity_target`, from the image, the privileged truth (or the
//! dynamics estimate) and the previous action, through a policy.
//!
//! Parameters: `policy` (`scripted_expert`, or `hover`, the null policy;
//! the learned policies come with training), `match_timeout_secs` (how long a frame waits for its truth,
//! wall time, default 0.25 s), `use_sim_time`.

use anyhow::{bail, Result};
use visdyn_msgs::{geometry_msgs, msg, sensor_msgs, topics};
use visdyn_nodes::expert::ExpertConfig;
use visdyn_nodes::policy::{ExpertPolicy, HoverPolicy, Policy, PolicyNode};
use visdyn_ros::runtime::NodeRuntime;

const PARAMS: &[&str] = &["policy", "match_timeout_secs"];

fn main() -> Result<()> {
    let mut rt = NodeRuntime::start("policy_node", PARAMS)?;
    let policy_name: String = rt.args.param("policy", "scripted_expert".to_string())?;
    let match_timeout: f64 = rt.args.param("match_timeout_secs", 0.25)?;
    let policy: Box<dyn Policy> = match policy_name.as_str() {
        "scripted_expert" => Box::new(ExpertPolicy::new(ExpertConfig::default())),
        "hover" => Box::new(HoverPolicy),
        other => bail!(
            "parameter policy: {other:?} is not available (available: scripted_expert, hover)"
        ),
    };
    let mut node = PolicyNode::new(policy, match_timeout);
    let images = rt.subscription::<sensor_msgs::Image>(&topics::CAMERA_IMAGE)?;
    let projectiles = rt.subscription::<msg::ProjectileArray>(&topics::PROJECTILES)?;
    let gates = rt.subscription::<msg::Gate>(&topics::TARGET_GATE)?;
    let episodes = rt.subscription::<msg::EpisodeEvent>(&topics::EPISODE)?;
    let target_pub = rt.publisher::<geometry_msgs::TwistStamped>(&topics::VELOCITY_TARGET)?;
    tracing::info!(policy = node.policy_name(), "policy node ready");

    // Waiting for a frame's truth is about messages in transit: wall time.
    let wall = std::time::Instant::now();
    while rt.running() {
        if rt.now_secs().is_none() {
            rt.idle(); // sim time: no /clock yet
            continue;
        }
        let now = wall.elapsed().as_secs_f64();
        while let Some(e) = rt.take(&episodes, topics::EPISODE.name) {
            if e.event == msg::EpisodeEvent::RESET {
                node.reset();
            }
        }
        while let Some(p) = rt.take(&projectiles, topics::PROJECTILES.name) {
            node.on_projectiles(p);
        }
        while let Some(g) = rt.take(&gates, topics::TARGET_GATE.name) {
            node.on_gate(g);
        }
        while let Some(img) = rt.take(&images, topics::CAMERA_IMAGE.name) {
            node.on_image(img, now);
        }
        match node.poll(now) {
            Some(Ok(target)) => {
                if let Err(e) = target_pub.publish(target) {
                    tracing::warn!("velocity target publish failed: {e:?}");
                }
            }
            Some(Err(e)) => tracing::warn!("{e}"),
            None => rt.idle(),
        }
    }
    tracing::info!(
        published = node.published,
        failures = node.failures,
        "policy node done"
    );
    // One JSON line on stdout: the model time per frame, for benchmarks.
    let mut act_ms: Vec<f64> = node.act_secs.iter().map(|s| s * 1e3).collect();
    act_ms.sort_by(f64::total_cmp);
    let pct = |q: f64| {
        let i = ((act_ms.len() as f64 - 1.0) * q).round().max(0.0) as usize;
        act_ms.get(i).copied().unwrap_or(0.0)
    };
    println!(
        "{{\"event\":\"policy_stats\",\"policy\":\"{}\",\"frames\":{},\"act_p50_ms\":{:.4},\"act_p99_ms\":{:.4}}}",
        node.policy_name(),
        act_ms.len(),
        pct(0.5),
        pct(0.99)
    );
    rt.stop();
    Ok(())
}
