//! The one rollout: every episode the trainer flies deterministically goes
//! through [`fly`], on the nodes' own logic, so the training curves, phase 2's
//! on-policy data and `train evaluate` (the README table) measure the same
//! controller.
//!
//! Per frame and env, exactly what the lockstep graph computes (ARCHITECTURE.md,
//! "The graph today"), on the simulator's arrays instead of messages:
//!
//! - `dynamics_node` (agents that fly on predictions):
//!   [`LearnedDynamics::estimate_window`] over the last N (frame tokens,
//!   previous target) pairs of the episode;
//! - `policy_node`: [`LearnedPolicy::act_frame`] with the privileged rows
//!   ([`ObjectSource::Privileged`]), the estimate ([`ObjectSource::Predicted`])
//!   or neither (B1, B2), and the previous velocity *target* (what `PolicyNode`
//!   keeps);
//! - `cmd_vel_node`: [`CmdVelSafety`] with the default limits (those of
//!   `visdyn.params.yaml`: speed clamp, acceleration limit), the target
//!   commanded at its frame's time, reset at every episode start.
//!
//! The functions are the nodes' own (`visdyn_nodes::learned`, `::cmd_vel`); what
//! differs is the transport and where the privileged rows come from (the
//! simulator's float32 rows here, rows built from the messages there).
//! PPO's stochastic rollouts (phase 1's batches) are not flights of this kind:
//! they sample the policy's Gaussian and live in [`crate::phase1`].

use tch::{Device, Tensor};
use visdyn_models::{Checkpoint, Dinov2, Dynamics, PatchEncoder};
use visdyn_nodes::cmd_vel::{CmdVelConfig, CmdVelSafety};
use visdyn_nodes::learned::{Frame, FrameEncoder, LearnedDynamics, LearnedPolicy, ObjectSource};
use visdyn_nodes::policy::Policy as _;

use crate::agent::{Agent, Encoder};
use crate::env_pool::{EnvPool, EpisodeStats};
use crate::evaluate::twist;

/// The control period, s (the simulator's 30 Hz steps).
pub(crate) const DT_SECS: f64 = 1.0 / 30.0;

/// The models of a flight: one policy per env (each keeps its episode's frame
/// history) and the dynamics module where the agent flies on its estimate.
pub struct Models {
    pub policies: Vec<LearnedPolicy>,
    pub dynamics: Option<LearnedDynamics>,
}

impl Models {
    /// A trainer's agent as the nodes would load it, `num_envs` times (copies
    /// of the weights: the flight does not touch what trains on).
    pub fn from_agent(
        agent: &Agent,
        source: ObjectSource,
        speed_cap_mps: f32,
        num_envs: usize,
    ) -> anyhow::Result<Self> {
        let policies = (0..num_envs)
            .map(|_| {
                let encoder = match &agent.encoder {
                    Encoder::None => None,
                    Encoder::Patch(e) => Some(FrameEncoder::Patch(e.snapshot(Device::Cpu)?)),
                    Encoder::Dinov2(e) => Some(frozen_copy(e)?),
                };
                LearnedPolicy::new(
                    agent.policy.snapshot(Device::Cpu)?,
                    encoder,
                    source,
                    Some(speed_cap_mps),
                )
                .map_err(anyhow::Error::msg)
            })
            .collect::<anyhow::Result<Vec<_>>>()?;
        Ok(Self {
            policies,
            dynamics: None,
        })
    }

    /// With a dynamics module (copied) and its image encoder: `encoder`, or
    /// the policy's own (its patch encoder or its frozen ViT).
    pub fn with_dynamics(
        mut self,
        dynamics: &Checkpoint<Dynamics>,
        encoder: Option<&Checkpoint<PatchEncoder>>,
        agent: &Agent,
    ) -> anyhow::Result<Self> {
        let encoder = match (encoder, &agent.encoder) {
            (Some(e), _) => FrameEncoder::Patch(e.snapshot(Device::Cpu)?),
            (None, Encoder::Patch(e)) => FrameEncoder::Patch(e.snapshot(Device::Cpu)?),
            (None, Encoder::Dinov2(e)) => frozen_copy(e)?,
            (None, Encoder::None) => {
                anyhow::bail!("the dynamics module needs an image encoder: the policy has none")
            }
        };
        self.dynamics = Some(
            LearnedDynamics::new(dynamics.snapshot(Device::Cpu)?, encoder)
                .map_err(anyhow::Error::msg)?,
        );
        Ok(self)
    }
}

/// A frozen copy of the agent's ViT for a flight.
fn frozen_copy(e: &Checkpoint<Dinov2>) -> anyhow::Result<FrameEncoder> {
    let mut copy = e.snapshot(Device::Cpu)?;
    copy.vs.freeze();
    Ok(FrameEncoder::Dinov2 {
        _vs: copy.vs,
        model: copy.model,
    })
}

/// How much to fly.
#[derive(Debug, Clone, Copy)]
pub enum Budget {
    /// Whole episodes, seeds `first_seed`, `first_seed + 1`, ... (evaluation).
    Episodes { first_seed: u64, count: u64 },
    /// `steps` env steps (all envs together), env i starting at seed
    /// `first_seed + i` and going on with its next episodes (data collection).
    Steps { first_seed: u64, steps: usize },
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

    /// Refuses an ablation the agent cannot take (`uses_dynamics`: it flies
    /// on a dynamics module's estimate; `uses_objects`: its policy takes
    /// object tokens).
    pub fn check(&self, uses_dynamics: bool, uses_objects: bool) -> anyhow::Result<()> {
        if self.oracle.is_some() && !uses_dynamics {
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

/// What one env saw and did at one control step (for the `observe` of [`fly`]).
pub struct StepView<'a> {
    pub env: usize,
    /// The episode's seed and the step in it (0 = the first frame).
    pub seed: i64,
    pub step: u64,
    /// The frame, rgb8 `height * width * 3`.
    pub image: &'a [u8],
    pub height: usize,
    pub width: usize,
    /// The simulator's privileged rows and mask (the truth, whatever the agent flies on).
    pub rows: &'a [f32],
    pub mask: &'a [f32],
    /// The dynamics module's estimate (tokens, presence) where the agent has one.
    pub estimate: Option<&'a (Vec<f32>, Vec<f32>)>,
    /// Its decoder's query outputs, `(P_max + 1) * d_model` (anticipation heads' input).
    pub queries: Option<&'a [f32]>,
    /// This frame's image tokens as the module reads them, `(1, tokens, image_dim)`
    /// (the tensor the window holds; an observer that wants numbers converts it).
    pub image_tokens: Option<&'a Tensor>,
    /// `World.track_row` of this frame (ids and world positions: labels for
    /// anticipation; never reaches a pilot).
    pub track: &'a [f32],
    /// The previous velocity target: the action the dynamics window pairs with
    /// this frame, and the policy's previous action (zero at an episode's start).
    pub prev_target: [f32; 3],
    /// The velocity target the policy chose.
    pub target: [f32; 3],
}

/// The three nodes' state for one env.
struct Drone {
    policy: LearnedPolicy,
    safety: CmdVelSafety,
    window: Vec<(Tensor, [f32; 3])>,
    prev_target: [f32; 3],
    /// The anticipation heads' positions of this step's estimate, for a
    /// policy with future tokens.
    futures: Option<visdyn_nodes::dynamics::Predicted>,
    step: u64,
}

impl Drone {
    /// A new episode: every node starts again.
    fn reset(&mut self) {
        self.policy.reset_history();
        self.safety.reset();
        self.window.clear();
        self.prev_target = [0.0; 3];
        self.futures = None;
        self.step = 0;
    }
}

/// Flies `budget` on `pool` (one policy of `models` per env), calling
/// `observe` at every control step of every env; returns the episodes that
/// ended, in the order they ended.
pub fn fly(
    pool: &mut EnvPool,
    models: Models,
    budget: Budget,
    ablation: Ablation,
    observe: &mut dyn FnMut(&StepView<'_>) -> anyhow::Result<()>,
) -> anyhow::Result<Vec<EpisodeStats>> {
    let n = pool.num_envs();
    anyhow::ensure!(
        models.policies.len() == n,
        "{} policies for {n} envs",
        models.policies.len()
    );
    let dynamics = models.dynamics;
    let p_max = models.policies[0].p_max();
    let mut drones = Vec::with_capacity(n);
    for policy in models.policies {
        anyhow::ensure!(
            (policy.source() == ObjectSource::Predicted) == dynamics.is_some(),
            "a policy flies on predictions exactly when the flight has a dynamics module"
        );
        if let (true, Some(d)) = (policy.needs_futures(), dynamics.as_ref()) {
            visdyn_nodes::learned::check_future_horizons(
                policy.future_horizons_s(),
                &d.horizons_s(),
            )
            .map_err(anyhow::Error::msg)?;
        }
        drones.push(Drone {
            policy,
            safety: CmdVelSafety::new(CmdVelConfig::default())?,
            window: Vec::new(),
            prev_target: [0.0; 3],
            futures: None,
            step: 0,
        });
    }
    let mut active = vec![false; n];
    let mut next = 0u64;
    let (first_seed, episodes, steps) = match budget {
        Budget::Episodes { first_seed, count } => {
            for (i, a) in active.iter_mut().enumerate() {
                if next < count {
                    pool.reset_one(i, first_seed + next)?;
                    next += 1;
                    *a = true;
                }
            }
            (first_seed, count, None)
        }
        Budget::Steps { first_seed, steps } => {
            pool.reset(first_seed)?;
            active.fill(true);
            (first_seed, 0, Some(steps))
        }
    };
    let history = dynamics.as_ref().map_or(1, |d| d.history_frames());
    let mut ended = Vec::new();
    let mut steps_done = 0usize;
    while active.iter().any(|&a| a) && steps.is_none_or(|s| steps_done < s) {
        let obs = pool.observations();
        let (h, w) = (obs.image.size()[1] as usize, obs.image.size()[2] as usize);
        let mut commands = vec![[0f32; 3]; n];
        for (i, st) in drones.iter_mut().enumerate() {
            if !active[i] {
                continue;
            }
            let image = Vec::<u8>::try_from(&obs.image.get(i as i64).contiguous().view(-1))?;
            let rows = Vec::<f32>::try_from(&obs.privileged.get(i as i64).contiguous())?;
            let true_mask = Vec::<f32>::try_from(&obs.mask.get(i as i64).contiguous())?;
            let mut mask = true_mask.clone();
            let mut queries = None;
            let mut image_tokens = None;
            let mut estimate = match &dynamics {
                Some(d) => {
                    let tokens = d.encode(&image, h, w).map_err(anyhow::Error::msg)?;
                    image_tokens = Some(tokens.shallow_clone());
                    st.window.push((tokens, st.prev_target));
                    if st.window.len() > history {
                        drop(st.window.remove(0));
                    }
                    let e = d
                        .estimate_window_full(&st.window)
                        .map_err(anyhow::Error::msg)?;
                    if st.policy.needs_futures() {
                        // the heads read the queries and the window's newest action
                        st.futures = d
                            .anticipate(&e.queries, st.prev_target)
                            .map_err(anyhow::Error::msg)?;
                    }
                    queries = Some(e.queries);
                    Some((e.tokens, e.presence))
                }
                None => None,
            };
            if ablation != Ablation::none() {
                let truth = match ablation.oracle {
                    Some(_) => Some(
                        st.policy
                            .privileged_tokens(&rows, &true_mask)
                            .map_err(anyhow::Error::msg)?,
                    ),
                    None => None,
                };
                let d_model = truth.as_ref().map_or(0, |t| t.len() / (p_max + 1));
                ablation.apply(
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
                    // the truth only to a policy that reads it (the privileged
                    // variant), as policy_node does: none reaches a vision agent
                    privileged: st.policy.needs_truth().then_some((&rows, &mask)),
                    predicted: estimate.as_ref().map(|(t, p)| (t.as_slice(), p.as_slice())),
                    futures: st
                        .futures
                        .as_ref()
                        .map(|f| (f.horizons_s.as_slice(), f.positions.as_slice())),
                    prev_action: st.prev_target,
                })
                .map_err(anyhow::Error::msg)?;
            let t = st.step as f64 * DT_SECS;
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
                image: &image,
                height: h,
                width: w,
                rows: &rows,
                mask: &true_mask,
                estimate: estimate.as_ref(),
                queries: queries.as_deref(),
                image_tokens: image_tokens.as_ref(),
                track: &pool.track_row(i),
                prev_target: st.prev_target,
                target,
            })?;
            st.prev_target = target;
            st.step += 1;
        }
        let res = pool.step_active(&active, &commands)?;
        steps_done += active.iter().filter(|&&a| a).count();
        for (i, r) in res.into_iter().enumerate() {
            if let Some((_, _, _, Some(stats))) = r {
                ended.push(stats);
                drones[i].reset();
                // data collection flies on (the worker has started the env's
                // next episode); evaluation starts the next seed or stops
                if steps.is_none() {
                    if next < episodes {
                        pool.reset_one(i, first_seed + next)?;
                        next += 1;
                    } else {
                        active[i] = false;
                    }
                }
            }
        }
    }
    Ok(ended)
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
    fn ablations_that_do_not_fit_the_agent_are_refused() {
        let oracle = Ablation {
            oracle: Some(Slots::Gate),
            hide: None,
        };
        let err = oracle.check(false, true).unwrap_err();
        assert!(err.to_string().contains("dynamics module"), "{err}");
        assert!(oracle.check(true, true).is_ok());
        let hide = Ablation {
            oracle: None,
            hide: Some(Slots::Gate),
        };
        assert!(hide.check(false, false).is_err());
        let both = Ablation {
            oracle: Some(Slots::Gate),
            hide: Some(Slots::Gate),
        };
        assert!(both.check(true, true).is_err());
        assert!(Slots::parse("gates").is_err());
        assert_eq!(Slots::parse("projectiles").unwrap(), Slots::Projectiles);
    }
}
