//! `policy_node`: one velocity target per camera frame on
//! `/visdyn/velocity_target`, from the image, the privileged truth (or the
//! dynamics estimate) and the previous action, through a policy.
//!
//! Parameters: `policy` (`scripted_expert`; `hover`, the null policy; or
//! `learned`, a trained policy from the checkpoint folder `checkpoint`),
//! `objects` (learned policies with object tokens: `privileged`, the phase-1
//! policy on the privileged truth, or `predicted`, the vision-only policy on
//! the dynamics module's `/visdyn/dynamics`), `dinov2_weights` (a DINOv2
//! safetensors file when the policy was trained on DINOv2 features),
//! `speed_cap_mps` (the learned policy's output clamp: the cap it was trained
//! with, from its checkpoint; another value is refused at start),
//! `match_timeout_secs` (how long a frame waits for its truth or estimate,
//! wall time, default 0.25 s), `command_frame` (the frame the drone flies
//! `/cmd_vel` in, the bridge's parameter of the same name: `world`, the
//! default, or `heading`; a policy that acts in another frame is refused at
//! start; `hover` flies in either), `torch_threads` (libtorch threads for the
//! model, default 1: see `visdyn_nodes::wiring::torch_threads`), `use_sim_time`.

#[cfg(not(feature = "ros"))]
compile_error!("the node binaries need the `ros` feature (a default one): build them without --no-default-features");

use std::path::PathBuf;

use anyhow::{bail, Context, Result};
use visdyn_msgs::{geometry_msgs, msg, sensor_msgs, topics};
use visdyn_nodes::expert::ExpertConfig;
use visdyn_nodes::learned::{check_speed_cap, LearnedPolicy, ObjectSource};
use visdyn_nodes::policy::{ExpertPolicy, HoverPolicy, Policy, PolicyNode};
use visdyn_ros::runtime::NodeRuntime;

const PARAMS: &[&str] = &[
    "torch_threads",
    "policy",
    "match_timeout_secs",
    "checkpoint",
    "objects",
    "dinov2_weights",
    "speed_cap_mps",
    "command_frame",
];

fn main() -> Result<()> {
    let mut rt = NodeRuntime::start("policy_node", PARAMS)?;
    visdyn_nodes::wiring::torch_threads(&rt)?;
    let policy_name: String = rt.args.param("policy", "scripted_expert".to_string())?;
    let match_timeout: f64 = rt.args.param("match_timeout_secs", 0.25)?;
    let policy: Box<dyn Policy> = match policy_name.as_str() {
        "scripted_expert" => Box::new(ExpertPolicy::new(ExpertConfig::default())),
        "hover" => Box::new(HoverPolicy),
        "learned" => {
            let dir: String = rt.args.param("checkpoint", String::new())?;
            if dir.is_empty() {
                bail!("parameter checkpoint: required with policy:=learned (a checkpoint folder)");
            }
            let objects: String = rt.args.param("objects", "privileged".to_string())?;
            let source = match objects.as_str() {
                "privileged" => ObjectSource::Privileged,
                "predicted" => ObjectSource::Predicted,
                other => bail!("parameter objects: {other:?} (expected privileged or predicted)"),
            };
            let dinov2: String = rt.args.param("dinov2_weights", String::new())?;
            let dinov2 = (!dinov2.is_empty()).then(|| PathBuf::from(dinov2));
            let p = LearnedPolicy::load_trained(dir.as_ref(), source, dinov2.as_deref())
                .with_context(|| format!("policy_node: loading the policy from {dir}"))?;
            let trained = p.trained_speed_cap_mps();
            let cap: f64 = rt.args.param("speed_cap_mps", trained)?;
            check_speed_cap(cap, trained).map_err(anyhow::Error::msg)?;
            Box::new(p)
        }
        other => bail!(
            "parameter policy: {other:?} is not available (available: scripted_expert, hover, learned)"
        ),
    };
    let frame: String = rt.args.param("command_frame", "world".to_string())?;
    if frame != "world" && frame != "heading" {
        bail!("parameter command_frame: {frame:?} (expected world or heading)");
    }
    if policy_name != "hover" && policy.frame() != frame {
        bail!(
            "parameter command_frame: {frame:?}, but policy {} acts in the {} frame \
             (launch with command_frame:={})",
            policy.name(),
            policy.frame(),
            policy.frame()
        );
    }
    let mut node = PolicyNode::new(policy, match_timeout);
    let images = rt.subscription::<sensor_msgs::Image>(&topics::CAMERA_IMAGE)?;
    let truth = visdyn_nodes::wiring::TruthTopics::subscribe_if(&mut rt, node.needs_truth())?;
    let episodes = rt.subscription::<msg::EpisodeEvent>(&topics::EPISODE)?;
    let dynamics = node
        .needs_dynamics()
        .then(|| rt.subscription::<msg::DynamicsEstimate>(&topics::DYNAMICS))
        .transpose()?;
    let target_pub = rt.publisher::<geometry_msgs::TwistStamped>(&topics::VELOCITY_TARGET)?;
    tracing::info!(policy = node.policy_name(), "policy node ready");

    // Waiting for a frame's truth is about messages in transit: wall time.
    let wall = std::time::Instant::now();
    // Per-frame errors logged at most once a second, with what was left out.
    let mut error_log = visdyn_ros::logging::Throttle::per_second();
    while rt.running() {
        if rt.now_secs().is_none() {
            rt.idle(); // sim time: no /clock yet
            continue;
        }
        let now = wall.elapsed().as_secs_f64();
        while let Some(e) = rt.take(&episodes, topics::EPISODE.name) {
            if e.event == msg::EpisodeEvent::RESET {
                // order-independent: the new episode's first frame may be in already
                node.reset_at(visdyn_msgs::time::header_secs(&e.header));
            }
        }
        let (projectiles, gates) = truth.drain(&mut rt);
        projectiles.into_iter().for_each(|p| node.on_projectiles(p));
        gates.into_iter().for_each(|g| node.on_gate(g));
        if let Some(sub) = &dynamics {
            while let Some(d) = rt.take(sub, topics::DYNAMICS.name) {
                node.on_dynamics(d);
            }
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
            Some(Err(e)) => {
                if let Some(left_out) = error_log.hit() {
                    tracing::warn!(left_out, total = error_log.total(), "{e}");
                }
            }
            None => rt.idle(),
        }
    }
    tracing::info!(
        published = node.published,
        failures = node.failures,
        superseded = node.superseded,
        truth_timeouts = node.truth_timeouts,
        "policy node done (superseded: frames replaced by a newer one before it acted)"
    );
    // One JSON line on stdout: the model time per frame, for benchmarks.
    let mut act_ms: Vec<f64> = node.act_secs.iter().map(|s| s * 1e3).collect();
    act_ms.sort_by(f64::total_cmp);
    let pct = |q: f64| {
        let i = ((act_ms.len() as f64 - 1.0) * q).round().max(0.0) as usize;
        act_ms.get(i).copied().unwrap_or(0.0)
    };
    println!(
        "{{\"event\":\"policy_stats\",\"policy\":\"{}\",\"frames\":{},\"superseded\":{},\"act_p50_ms\":{:.4},\"act_p99_ms\":{:.4}}}",
        node.policy_name(),
        act_ms.len(),
        node.superseded,
        pct(0.5),
        pct(0.99)
    );
    rt.stop((images, truth, episodes, dynamics, target_pub));
    Ok(())
}
