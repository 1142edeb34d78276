//! `dynamics_node`: keeps the last N (image, action) pairs and publishes
//! `/visdyn/dynamics` for every frame through a dynamics model.
//!
//! Parameters: `model` (`passthrough`: copies the frame's privileged truth,
//! for graph tests; `learned`: the trained module of the checkpoint folder
//! `checkpoint`, with `dinov2_weights` when it was trained on DINOv2
//! features), `window_length` (N, default 4; a learned module uses its own N
//! and P_max), `max_projectiles` (P_max, default 3),
//! `match_timeout_secs` (wall time a frame waits for its truth, default
//! 0.25 s), `torch_threads` (libtorch threads for the model, default 1: see
//! `visdyn_nodes::wiring::torch_threads`), `use_sim_time`.

#[cfg(not(feature = "ros"))]
compile_error!("the node binaries need the `ros` feature (a default one): build them without --no-default-features");

use std::path::PathBuf;

use anyhow::{bail, Context, Result};
use visdyn_msgs::{geometry_msgs, msg, sensor_msgs, topics};
use visdyn_nodes::dynamics::{DynamicsModel, DynamicsNode, PrivilegedPassthrough};
use visdyn_nodes::learned::LearnedDynamics;
use visdyn_ros::runtime::NodeRuntime;

const PARAMS: &[&str] = &[
    "torch_threads",
    "model",
    "window_length",
    "max_projectiles",
    "match_timeout_secs",
    "checkpoint",
    "dinov2_weights",
];

fn main() -> Result<()> {
    let mut rt = NodeRuntime::start("dynamics_node", PARAMS)?;
    visdyn_nodes::wiring::torch_threads(&rt)?;
    let model: String = rt.args.param("model", "passthrough".to_string())?;
    let mut window = rt.args.param("window_length", 4u64)? as usize;
    let p_max = rt.args.param("max_projectiles", 3u64)? as usize;
    let timeout: f64 = rt.args.param("match_timeout_secs", 0.25)?;
    let model: Box<dyn DynamicsModel> = match model.as_str() {
        "passthrough" => Box::new(PrivilegedPassthrough {
            max_projectiles: p_max,
        }),
        "learned" => {
            let dir: String = rt.args.param("checkpoint", String::new())?;
            if dir.is_empty() {
                bail!("parameter checkpoint: required with model:=learned (a checkpoint folder)");
            }
            let dinov2: String = rt.args.param("dinov2_weights", String::new())?;
            let dinov2 = (!dinov2.is_empty()).then(|| PathBuf::from(dinov2));
            let m = LearnedDynamics::load(dir.as_ref(), dinov2.as_deref())
                .with_context(|| format!("dynamics_node: loading the module from {dir}"))?;
            window = m.history_frames();
            Box::new(m)
        }
        other => {
            bail!("parameter model: {other:?} is not available (available: passthrough, learned)")
        }
    };
    let mut node = DynamicsNode::new(model, window, timeout);
    let images = rt.subscription::<sensor_msgs::Image>(&topics::CAMERA_IMAGE)?;
    let targets = rt.subscription::<geometry_msgs::TwistStamped>(&topics::VELOCITY_TARGET)?;
    let truth = visdyn_nodes::wiring::TruthTopics::subscribe_if(&mut rt, node.needs_truth())?;
    let episodes = rt.subscription::<msg::EpisodeEvent>(&topics::EPISODE)?;
    let out = rt.publisher::<msg::DynamicsEstimate>(&topics::DYNAMICS)?;
    let wall = std::time::Instant::now();

    // Per-frame errors logged at most once a second, with what was left out.
    let mut error_log = visdyn_ros::logging::Throttle::per_second();
    while rt.running() {
        if rt.now_secs().is_none() {
            rt.idle();
            continue;
        }
        let now = wall.elapsed().as_secs_f64();
        while let Some(e) = rt.take(&episodes, topics::EPISODE.name) {
            if e.event == msg::EpisodeEvent::RESET {
                // order-independent: the new episode's first frame may be in already
                node.reset_at(visdyn_msgs::time::header_secs(&e.header));
            }
        }
        while let Some(t) = rt.take(&targets, topics::VELOCITY_TARGET.name) {
            node.on_action(&t);
        }
        let (projectiles, gates) = truth.drain(&mut rt);
        projectiles.into_iter().for_each(|p| node.on_projectiles(p));
        gates.into_iter().for_each(|g| node.on_gate(g));
        while let Some(img) = rt.take(&images, topics::CAMERA_IMAGE.name) {
            node.on_image(img, now);
        }
        match node.poll(now) {
            Some(Ok(est)) => {
                if let Err(e) = out.publish(est) {
                    tracing::warn!("/visdyn/dynamics publish failed: {e:?}");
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
        superseded = node.superseded,
        action_timeouts = node.action_timeouts,
        "dynamics node done (superseded: frames replaced by a newer one before their estimate)"
    );
    rt.stop((images, targets, truth, episodes, out));
    Ok(())
}
