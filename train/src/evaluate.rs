//! Direct evaluation of a learned agent: the node logic the graph runs,
//! without the graph.
//!
//! Per frame, exactly what the lockstep graph computes (ARCHITECTURE.md, "The
//! graph today"), on the simulator's arrays instead of messages:
//!
//! - `dynamics_node` (vision-only variants): [`LearnedDynamics::estimate_window`]
//!   over the last N (frame tokens, previous target) pairs of the episode, its
//!   gate token through the node's [`GateSmoother`] (`gate_smoothing`, off by
//!   default);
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
use visdyn_nodes::learned::{Frame, GateSmoother, LearnedDynamics, LearnedPolicy, ObjectSource};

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
    /// The dynamics node's `gate_smoothing` ([`GateSmoother`]; 1: off).
    pub gate_smoothing: f32,
}

/// The object slots of the policy's input: the `P_max` projectile slots and the
/// target-gate slot (the last row).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Slots {
    Gate,
    Projectiles,
}

impl Slots {
    pub fn parse(name: &str) -> anyhow::Result<Self> {
        Ok(match name {
            "gate" => Self::Gate,
            "projectiles" => Self::Projectiles,
            other => anyhow::bail!("slots {other:?}: expected gate or projectiles"),
        })
    }

    fn contains(self, row: usize, p_max: usize) -> bool {
        match self {
            Self::Gate => row == p_max,
            Self::Projectiles => row < p_max,
        }
    }
}

/// A diagnostic ablation of the object tokens (not a variant of the method):
/// which part of the dynamics module's estimate limits the vision-only agent.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct Ablation {
    /// Predicted variants (vision, b3): these slots get the true tokens (the
    /// policy's privileged MLP on the simulator's rows) and the true mask
    /// instead of the module's estimate.
    pub oracle: Option<Slots>,
    /// Any variant with object tokens: these slots are masked absent.
    pub hide: Option<Slots>,
}

impl Ablation {
    pub fn none() -> Self {
        Self::default()
    }

    /// The record's tag: "" without an ablation, else e.g. "oracle=gate".
    pub fn tag(&self) -> String {
        let name = |s: Slots| match s {
            Slots::Gate => "gate",
            Slots::Projectiles => "projectiles",
        };
        let mut parts = Vec::new();
        if let Some(s) = self.oracle {
            parts.push(format!("oracle={}", name(s)));
        }
        if let Some(s) = self.hide {
            parts.push(format!("hide={}", name(s)));
        }
        parts.join(",")
    }

    fn check(&self, variant: Variant, uses_objects: bool) -> anyhow::Result<()> {
        if self.oracle.is_some() && !variant.uses_dynamics() {
            anyhow::bail!("an oracle ablation needs a variant with a dynamics module (vision, b3)");
        }
        if self.hide.is_some() && !uses_objects {
            anyhow::bail!(
                "a hide ablation needs a policy with object tokens (privileged, vision, b3)"
            );
        }
        if self.oracle.is_some() && self.oracle == self.hide {
            anyhow::bail!("the same slots cannot be both oracle and hidden");
        }
        Ok(())
    }

    /// Applies the ablation to one frame's privileged `mask` (privileged variant)
    /// or estimate `(tokens, presence)` (predicted variants; `truth` = the true
    /// tokens), in place.
    fn apply(
        &self,
        p_max: usize,
        d_model: usize,
        mask: &mut [f32],
        estimate: Option<&mut (Vec<f32>, Vec<f32>)>,
        truth: Option<&[f32]>,
    ) {
        match estimate {
            Some((tokens, presence)) => {
                for row in 0..=p_max {
                    if let (Some(s), Some(t)) = (self.oracle, truth) {
                        if s.contains(row, p_max) {
                            let r = row * d_model..(row + 1) * d_model;
                            tokens[r.clone()].copy_from_slice(&t[r]);
                            presence[row] = mask[row];
                        }
                    }
                    if self.hide.is_some_and(|s| s.contains(row, p_max)) {
                        presence[row] = 0.0;
                    }
                }
            }
            None => {
                for (row, m) in mask.iter_mut().enumerate() {
                    if self.hide.is_some_and(|s| s.contains(row, p_max)) {
                        *m = 0.0;
                    }
                }
            }
        }
    }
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

struct EnvState {
    policy: LearnedPolicy,
    safety: CmdVelSafety,
    window: Vec<(Tensor, [f32; 3])>,
    gate: GateSmoother,
    prev_target: [f32; 3],
    step: u64,
}

fn twist(a: [f32; 3], t_secs: f64) -> TwistStamped {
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
        LearnedPolicy::load_trained(spec.agent, variant.source(), spec.dinov2_weights)
            .map_err(|e| anyhow::anyhow!("{}: {e}", spec.agent.display()))
    };
    let first = load_policy()?;
    let p_max = first.p_max();
    spec.ablation.check(variant, first.uses_objects())?;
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
            gate: GateSmoother::new(spec.gate_smoothing).map_err(anyhow::Error::msg)?,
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
            let true_mask = Vec::<f32>::try_from(&obs.mask.get(i as i64).contiguous())?;
            let mut mask = true_mask.clone();
            let mut estimate = match &dynamics {
                Some(d) => {
                    let tokens = d.encode(&image, h, w).map_err(anyhow::Error::msg)?;
                    st.window.push((tokens, st.prev_target));
                    if st.window.len() > history {
                        drop(st.window.remove(0));
                    }
                    let (mut tokens, presence) =
                        d.estimate_window(&st.window).map_err(anyhow::Error::msg)?;
                    st.gate.apply(&mut tokens, d.token_dim());
                    Some((tokens, presence))
                }
                None => None,
            };
            if spec.ablation != Ablation::none() {
                let truth = match spec.ablation.oracle {
                    Some(_) => Some(
                        st.policy
                            .privileged_tokens(&rows, &true_mask)
                            .map_err(anyhow::Error::msg)?,
                    ),
                    None => None,
                };
                let d_model = truth.as_ref().map_or(0, |t| t.len() / (p_max + 1));
                spec.ablation.apply(
                    p_max,
                    d_model,
                    &mut mask,
                    estimate.as_mut(),
                    truth.as_deref(),
                );
            }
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
                mask: &true_mask,
                estimate: estimate.as_ref(),
                target,
            })?;
            st.prev_target = target;
            st.step += 1;
        }
        let res = pool.step_active(&active, &commands)?;
        for (i, r) in res.into_iter().enumerate() {
            if let Some((_, _, _, Some(stats))) = r {
                let mut record = EpisodeRecord::new(spec.variant, &stats, frame);
                let tag = spec.ablation.tag();
                if !tag.is_empty() {
                    record.source = format!("{} [ablation: {tag}]", record.source);
                }
                if spec.gate_smoothing < 1.0 {
                    record.source =
                        format!("{} [gate_smoothing {}]", record.source, spec.gate_smoothing);
                }
                records.push(record);
                let st = &mut states[i];
                st.policy.reset_history();
                st.safety.reset();
                st.window.clear();
                st.gate.reset();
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

#[cfg(test)]
mod tests {
    use super::*;

    const P: usize = 2; // projectile slots 0, 1; the gate is slot 2
    const D: usize = 3;

    fn estimate() -> (Vec<f32>, Vec<f32>) {
        (
            (0..(P + 1) * D).map(|v| v as f32).collect(),
            vec![0.9, 0.2, 0.8],
        )
    }

    #[test]
    fn oracle_gate_replaces_only_the_gate_slot() {
        let a = Ablation {
            oracle: Some(Slots::Gate),
            hide: None,
        };
        let truth: Vec<f32> = (0..(P + 1) * D).map(|v| -(v as f32)).collect();
        let mut mask = vec![1.0, 0.0, 1.0];
        let mut est = estimate();
        a.apply(P, D, &mut mask, Some(&mut est), Some(&truth));
        assert_eq!(&est.0[..P * D], &estimate().0[..P * D]);
        assert_eq!(&est.0[P * D..], &truth[P * D..]);
        assert_eq!(est.1, vec![0.9, 0.2, 1.0]);
        assert_eq!(mask, vec![1.0, 0.0, 1.0], "the truth mask is not changed");
    }

    #[test]
    fn oracle_projectiles_takes_their_tokens_and_mask() {
        let a = Ablation {
            oracle: Some(Slots::Projectiles),
            hide: Some(Slots::Gate),
        };
        let truth: Vec<f32> = vec![7.0; (P + 1) * D];
        let mut mask = vec![0.0, 1.0, 1.0];
        let mut est = estimate();
        a.apply(P, D, &mut mask, Some(&mut est), Some(&truth));
        assert_eq!(&est.0[..P * D], &truth[..P * D]);
        assert_eq!(&est.0[P * D..], &estimate().0[P * D..]);
        assert_eq!(est.1, vec![0.0, 1.0, 0.0], "projectiles true, gate hidden");
        assert_eq!(a.tag(), "oracle=projectiles,hide=gate");
    }

    #[test]
    fn hide_on_the_privileged_mask() {
        let a = Ablation {
            oracle: None,
            hide: Some(Slots::Projectiles),
        };
        let mut mask = vec![1.0, 1.0, 1.0];
        a.apply(P, D, &mut mask, None, None);
        assert_eq!(mask, vec![0.0, 0.0, 1.0]);
        assert_eq!(Ablation::none().tag(), "");
    }

    #[test]
    fn the_sim_flies_in_the_policys_frame() {
        use visdyn_models::CommandFrame;
        let s = sim_in_frame(&serde_json::json!({}), CommandFrame::Heading).unwrap();
        assert_eq!(s["control"]["command_frame"], "heading");
        let given = serde_json::json!({"control": {"yaw_mode": "face_gate"}, "seed": 1});
        let s = sim_in_frame(&given, CommandFrame::World).unwrap();
        assert_eq!(s["control"]["command_frame"], "world");
        assert_eq!(s["control"]["yaw_mode"], "face_gate");
        let clash = serde_json::json!({"control": {"command_frame": "world"}});
        let e = sim_in_frame(&clash, CommandFrame::Heading).unwrap_err();
        assert!(e.to_string().contains("command_frame"), "{e}");
        assert!(sim_in_frame(&serde_json::json!([1]), CommandFrame::World).is_err());
    }

    #[test]
    fn ablations_that_do_not_fit_the_variant_are_refused() {
        let oracle = Ablation {
            oracle: Some(Slots::Gate),
            hide: None,
        };
        let err = oracle.check(Variant::Privileged, true).unwrap_err();
        assert!(err.to_string().contains("dynamics module"), "{err}");
        assert!(oracle.check(Variant::Vision, true).is_ok());
        let hide = Ablation {
            oracle: None,
            hide: Some(Slots::Gate),
        };
        assert!(hide.check(Variant::Images, false).is_err());
        let both = Ablation {
            oracle: Some(Slots::Gate),
            hide: Some(Slots::Gate),
        };
        assert!(both.check(Variant::Vision, true).is_err());
        assert!(Slots::parse("gates").is_err());
        assert_eq!(Slots::parse("projectiles").unwrap(), Slots::Projectiles);
    }
}
