//! Direct evaluation of a learned agent: the node logic the graph runs,
//! without the graph.
//!
//! Per frame, exactly what the lockstep graph computes (ARCHITECTURE.md, "The
//! graph today"), on the simulator's arrays instead of messages:
//!
//! - `dynamics_node` (vision-only variants): [`LearnedDynamics::estimate_window`]
//!   over the last N (frame tokens, previous target) pairs of the episode;
//! - `policy_node`: [`LearnedPolicy::act_frame`] with the privileged rows (the
//!   privileged policy), the estimate (vision-only, B3) or neither (B1, B2), and
//!   the previous velocity *target* (what `PolicyNode` keeps);
//! - `cmd_vel_node`: [`CmdVelSafety`] with the default limits (those of
//!   `visdyn.params.yaml`: speed clamp, acceleration limit), the target commanded
//!   at its frame's time, reset at every episode start.
//!
//! The functions are the nodes' own (`visdyn_nodes::learned`, `::cmd_vel`); what
//! differs is the transport and where the privileged rows come from (the
//! simulator's float32 rows here, rows built from the messages there).
//! `tests/test_evaluation_learned.py` flies the same seeds both ways and compares.
//!
//! Output: one JSON line per episode (the evaluation harness's episode record:
//! variant, condition, seed, outcome, gates, hits, times), in seed order.

use std::path::Path;
use std::time::Duration;

use serde::Serialize;
use tch::Tensor;
use visdyn_msgs::geometry_msgs::{Twist, TwistStamped, Vector3};
use visdyn_msgs::std_msgs::Header;
use visdyn_nodes::cmd_vel::{CmdVelConfig, CmdVelSafety};
use visdyn_nodes::learned::{Frame, LearnedDynamics, LearnedPolicy, ObjectSource};

use crate::env_pool::{default_python, EnvPool, EpisodeStats, PoolSpec};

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
    fn new(variant: &str, e: &EpisodeStats) -> Self {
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
            source: "direct: the nodes' logic (learned models + cmd_vel safety) on EnvPool".into(),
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
}

struct EnvState {
    policy: LearnedPolicy,
    safety: CmdVelSafety,
    window: Vec<(Tensor, [f32; 3])>,
    prev_target: [f32; 3],
    step: u64,
}

fn twist(a: [f32; 3], t_secs: f64) -> TwistStamped {
    TwistStamped {
        header: Header {
            stamp: visdyn_ros::clock::time_from_secs(t_secs),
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

/// What one env saw and did at one control step (for [`evaluate_observed`]).
pub struct StepView<'a> {
    pub env: usize,
    /// The episode's seed and the step in it (0 = the first frame).
    pub seed: i64,
    pub step: u64,
    /// The simulator's privileged rows and mask (the truth, whatever the variant flies on).
    pub rows: &'a [f32],
    pub mask: &'a [f32],
    /// The dynamics module's estimate (tokens, presence) where the variant has one.
    pub estimate: Option<&'a (Vec<f32>, Vec<f32>)>,
    /// The velocity target the policy chose.
    pub target: [f32; 3],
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
        LearnedPolicy::load(spec.agent, variant.source(), spec.dinov2_weights, 3.0)
            .map_err(|e| anyhow::anyhow!("{}: {e}", spec.agent.display()))
    };
    let first = load_policy()?;
    let p_max = first.p_max();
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
        sim_config: spec.sim.clone(),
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
    let mut states: Vec<EnvState> = Vec::with_capacity(n);
    let mut policies = vec![first];
    for _ in 1..n {
        policies.push(load_policy()?);
    }
    for policy in policies {
        states.push(EnvState {
            policy,
            safety: CmdVelSafety::new(CmdVelConfig::default())?,
            window: Vec::new(),
            prev_target: [0.0; 3],
            step: 0,
        });
    }
    let mut active = vec![false; n];
    let mut next = 0u64;
    for (i, a) in active.iter_mut().enumerate() {
        if next < spec.episodes {
            pool.reset_one(i, spec.first_seed + next)?;
            next += 1;
            *a = true;
        }
    }
    let history = dynamics.as_ref().map_or(1, |d| d.history_frames());
    let dt = 1.0 / 30.0;
    let mut records = Vec::new();
    while active.iter().any(|&a| a) {
        let obs = pool.observations();
        let (h, w) = (obs.image.size()[1] as usize, obs.image.size()[2] as usize);
        let mut commands = vec![[0f32; 3]; n];
        for (i, st) in states.iter_mut().enumerate() {
            if !active[i] {
                continue;
            }
            let image = Vec::<u8>::try_from(&obs.image.get(i as i64).contiguous().view(-1))?;
            let rows = Vec::<f32>::try_from(&obs.privileged.get(i as i64).contiguous())?;
            let mask = Vec::<f32>::try_from(&obs.mask.get(i as i64).contiguous())?;
            let estimate = match &dynamics {
                Some(d) => {
                    let tokens = d.encode(&image, h, w).map_err(anyhow::Error::msg)?;
                    st.window.push((tokens, st.prev_target));
                    if st.window.len() > history {
                        drop(st.window.remove(0));
                    }
                    Some(d.estimate_window(&st.window).map_err(anyhow::Error::msg)?)
                }
                None => None,
            };
            let target = st
                .policy
                .act_frame(&Frame {
                    image: &image,
                    height: h,
                    width: w,
                    privileged: Some((&rows, &mask)),
                    predicted: estimate.as_ref().map(|(t, p)| (t.as_slice(), p.as_slice())),
                    prev_action: st.prev_target,
                })
                .map_err(anyhow::Error::msg)?;
            let t = st.step as f64 * dt;
            st.safety
                .on_target(&twist(target, t), t)
                .map_err(|e| anyhow::anyhow!("{e}"))?;
            let (cmd, _) = st.safety.tick(t);
            commands[i] = [
                cmd.linear.x as f32,
                cmd.linear.y as f32,
                cmd.linear.z as f32,
            ];
            observe(&StepView {
                env: i,
                seed: pool.cursors()[i].episode_seed,
                step: st.step,
                rows: &rows,
                mask: &mask,
                estimate: estimate.as_ref(),
                target,
            })?;
            st.prev_target = target;
            st.step += 1;
        }
        let res = pool.step_active(&active, &commands)?;
        for (i, r) in res.into_iter().enumerate() {
            if let Some((_, _, _, Some(stats))) = r {
                records.push(EpisodeRecord::new(spec.variant, &stats));
                let st = &mut states[i];
                st.policy.reset_history();
                st.safety.reset();
                st.window.clear();
                st.prev_target = [0.0; 3];
                st.step = 0;
                if next < spec.episodes {
                    pool.reset_one(i, spec.first_seed + next)?;
                    next += 1;
                } else {
                    active[i] = false;
                }
            }
        }
    }
    pool.close();
    records.sort_by_key(|r| r.seed);
    Ok(records)
}
