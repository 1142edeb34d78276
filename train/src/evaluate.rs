//! `train evaluate`: a learned agent folder flown directly, on the nodes' own
//! logic without the graph ([`crate::rollout`], the same flight the trainer's
//! evaluations make). `tests/test_evaluation_learned.py` flies the same seeds
//! this way and through the graph and compares.
//!
//! Output: one JSON line per episode (the evaluation harness's episode record:
//! variant, condition, seed, outcome, gates, hits, times), in seed order.

use std::path::Path;
use std::time::Duration;

use serde::Serialize;
use visdyn_msgs::geometry_msgs::{Twist, TwistStamped, Vector3};
use visdyn_msgs::std_msgs::Header;
use visdyn_nodes::learned::{LearnedDynamics, LearnedPolicy, ObjectSource};

use crate::env_pool::{default_python, EnvPool, EpisodeStats, PoolSpec};
pub use crate::rollout::{Ablation, Slots, StepView};
use crate::rollout::{Budget, Models};

/// The variants the harness knows, and how each flies.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Variant {
    /// Phase-1 policy on the privileged truth.
    Privileged,
    /// The proposed method: the policy on the dynamics module's estimate.
    Vision,
    /// B1 / B2: images only.
    Images,
    /// B3: predicted tokens, no image to the policy.
    B3,
}

impl Variant {
    pub fn parse(name: &str) -> anyhow::Result<Self> {
        Ok(match name {
            "privileged" => Self::Privileged,
            "vision" => Self::Vision,
            "b1" | "b2" => Self::Images,
            "b3" => Self::B3,
            other => anyhow::bail!("variant {other:?}: expected privileged, vision, b1, b2 or b3"),
        })
    }

    fn source(self) -> ObjectSource {
        match self {
            Self::Privileged | Self::Images => ObjectSource::Privileged,
            Self::Vision | Self::B3 => ObjectSource::Predicted,
        }
    }

    fn uses_dynamics(self) -> bool {
        matches!(self, Self::Vision | Self::B3)
    }
}

/// One episode, as the harness reads it.
#[derive(Debug, Clone, Serialize)]
pub struct EpisodeRecord {
    pub variant: String,
    pub condition: String,
    pub seed: i64,
    pub outcome: String,
    pub gates_passed: i32,
    pub gate_count: i32,
    pub hits: i32,
    pub time_s: f64,
    pub mean_time_between_gates_s: Option<f64>,
    pub source: String,
}

impl EpisodeRecord {
    fn new(variant: &str, e: &EpisodeStats, frame: visdyn_models::CommandFrame) -> Self {
        Self {
            variant: variant.into(),
            condition: e.condition.clone(),
            seed: e.seed,
            outcome: e.outcome.clone(),
            gates_passed: e.gates_passed,
            gate_count: e.gate_count,
            hits: e.hits,
            time_s: e.time_s,
            mean_time_between_gates_s: e.mean_time_between_gates_s,
            source: format!(
                "direct: the nodes' logic (learned models + cmd_vel safety) on EnvPool, {} frame",
                frame.name()
            ),
        }
    }
}

/// What to fly.
#[derive(Debug, Clone)]
pub struct EvalSpec<'a> {
    pub agent: &'a Path,
    pub variant: &'a str,
    pub condition: &'a str,
    pub first_seed: u64,
    pub episodes: u64,
    pub num_envs: usize,
    /// The SimConfig as data (`{}`: the full task's defaults).
    pub sim: serde_json::Value,
    pub dinov2_weights: Option<&'a Path>,
    /// Ablation: object slots given the truth or hidden ([`Ablation::none`]: as the variant flies).
    pub ablation: Ablation,
}

/// `sim` (a SimConfig as data) with `control.command_frame` = the policy's
/// frame, so that its actions and rows mean what they meant in training; a
/// `sim` that names another frame is refused.
pub fn sim_in_frame(
    sim: &serde_json::Value,
    frame: visdyn_models::CommandFrame,
) -> anyhow::Result<serde_json::Value> {
    let mut out = sim.clone();
    let root = out
        .as_object_mut()
        .ok_or_else(|| anyhow::anyhow!("the sim config must be a JSON object, got {sim}"))?;
    let control = root
        .entry("control")
        .or_insert_with(|| serde_json::json!({}))
        .as_object_mut()
        .ok_or_else(|| anyhow::anyhow!("sim.control must be an object"))?;
    match control.get("command_frame").and_then(|v| v.as_str()) {
        Some(f) if f != frame.name() => anyhow::bail!(
            "sim.control.command_frame = {f:?}, but the policy acts in the {} frame",
            frame.name()
        ),
        _ => {
            control.insert("command_frame".into(), frame.name().into());
        }
    }
    Ok(out)
}

/// The velocity target as the `cmd_vel_node` receives it (for [`crate::rollout`]).
pub(crate) fn twist(a: [f32; 3], t_secs: f64) -> TwistStamped {
    TwistStamped {
        header: Header {
            stamp: visdyn_msgs::time::time_from_secs(t_secs),
            frame_id: "world".into(),
        },
        twist: Twist {
            linear: Vector3 {
                x: f64::from(a[0]),
                y: f64::from(a[1]),
                z: f64::from(a[2]),
            },
            angular: Vector3::default(),
        },
    }
}

/// Flies `spec.episodes` seeded episodes (seeds first_seed..) and returns their records.
pub fn evaluate(spec: &EvalSpec<'_>) -> anyhow::Result<Vec<EpisodeRecord>> {
    evaluate_observed(spec, &mut |_| Ok(()))
}

/// [`evaluate`], calling `observe` at every control step of every env.
pub fn evaluate_observed(
    spec: &EvalSpec<'_>,
    observe: &mut dyn FnMut(&StepView<'_>) -> anyhow::Result<()>,
) -> anyhow::Result<Vec<EpisodeRecord>> {
    let variant = Variant::parse(spec.variant)?;
    let load_policy = || {
        LearnedPolicy::load_trained(spec.agent, variant.source(), spec.dinov2_weights)
            .map_err(|e| anyhow::anyhow!("{}: {e}", spec.agent.display()))
    };
    let first = load_policy()?;
    let p_max = first.p_max();
    spec.ablation
        .check(variant.uses_dynamics(), first.uses_objects())?;
    let frame = first.frame();
    let sim = sim_in_frame(&spec.sim, frame)?;
    let dynamics = if variant.uses_dynamics() {
        Some(
            LearnedDynamics::load(spec.agent, spec.dinov2_weights)
                .map_err(|e| anyhow::anyhow!("{}: {e}", spec.agent.display()))?,
        )
    } else {
        None
    };
    let n = spec.num_envs.max(1).min(spec.episodes.max(1) as usize);
    let mut pool = EnvPool::new(PoolSpec {
        num_envs: n,
        sim_config: sim,
        height: 64,
        width: 64,
        p_max,
        conditions: vec![(spec.condition.to_string(), 1.0)],
        python: default_python(),
        step_timeout: Duration::from_secs(60),
        start_timeout: Duration::from_secs(120),
        pin_workers: false,
        expert_labels: false,
    })?;
    let mut policies = vec![first];
    for _ in 1..n {
        policies.push(load_policy()?);
    }
    let episodes = crate::rollout::fly(
        &mut pool,
        Models { policies, dynamics },
        Budget::Episodes {
            first_seed: spec.first_seed,
            count: spec.episodes,
        },
        spec.ablation,
        observe,
    )?;
    pool.close();
    let tag = spec.ablation.tag();
    let mut records: Vec<EpisodeRecord> = episodes
        .iter()
        .map(|stats| {
            let mut record = EpisodeRecord::new(spec.variant, stats, frame);
            if !tag.is_empty() {
                record.source = format!("{} [ablation: {tag}]", record.source);
            }
            record
        })
        .collect();
    records.sort_by_key(|r| r.seed);
    Ok(records)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_sim_flies_in_the_policys_frame() {
        use visdyn_models::CommandFrame;
        let s = sim_in_frame(&serde_json::json!({}), CommandFrame::Heading).unwrap();
        assert_eq!(s["control"]["command_frame"], "heading");
        let given = serde_json::json!({"control": {"yaw_mode": "velocity"}, "seed": 1});
        let s = sim_in_frame(&given, CommandFrame::World).unwrap();
        assert_eq!(s["control"]["command_frame"], "world");
        assert_eq!(s["control"]["yaw_mode"], "velocity");
        let clash = serde_json::json!({"control": {"command_frame": "world"}});
        let e = sim_in_frame(&clash, CommandFrame::Heading).unwrap_err();
        assert!(e.to_string().contains("command_frame"), "{e}");
        assert!(sim_in_frame(&serde_json::json!([1]), CommandFrame::World).is_err());
    }
}
