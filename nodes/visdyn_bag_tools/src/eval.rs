//! Bag replay evaluation: a recorded bag is replayed through the dynamics
//! and policy logic of the nodes (`visdyn_nodes::dynamics::DynamicsNode`,
//! `visdyn_nodes::policy::PolicyNode`, the same sans-io structs the node
//! binaries run), and the results are scored against what the bag recorded:
//!
//! - dynamics: the estimate's rows against the privileged truth of the same
//!   frame (rows by [`visdyn_msgs::privileged::privileged_rows`]), per
//!   projectile slot (nearest first) and for the gate: L2 error of the
//!   relative position (m) and of the whole row;
//! - policy: the replayed action against the recorded
//!   `/visdyn/velocity_target` of the same stamp: L2 error (m/s), cosine.
//!
//! Models and policies are chosen by name ([`dynamics_model`],
//! [`policy`]); the learned ones plug in there later. The privileged
//! pass-through copies the truth, so its error is zero by construction: that
//! is the correct result for it, not a test of a model.

use std::collections::VecDeque;

use visdyn_msgs::truth::LatestTruth;
use visdyn_msgs::{geometry_msgs, msg, privileged, sensor_msgs, topics};
use visdyn_nodes::dynamics::{
    DynamicsError, DynamicsInput, DynamicsModel, DynamicsNode, Estimate, PrivilegedPassthrough,
};
use visdyn_nodes::expert::ExpertConfig;
use visdyn_nodes::policy::{ExpertPolicy, HoverPolicy, Policy, PolicyNode};

use visdyn_bags::dataset::stamp_nanos;
use visdyn_bags::reader::{RawMessage, ReadError};

/// The dynamics models available by name.
pub const DYNAMICS_MODELS: &[&str] = &["passthrough"];
/// The policies available by name.
pub const POLICIES: &[&str] = &["scripted_expert", "hover"];

/// Why an evaluation could not run.
#[derive(Debug, thiserror::Error)]
pub enum EvalError {
    /// No such model or policy.
    #[error("{what} {name:?} is not available (available: {available})")]
    Unknown {
        /// Model or policy.
        what: &'static str,
        /// The name given.
        name: String,
        /// What exists.
        available: String,
    },
    /// The bag could not be read.
    #[error(transparent)]
    Read(#[from] ReadError),
}

/// A boxed dynamics model (the factory's output).
pub struct BoxedModel(pub Box<dyn DynamicsModel>);

impl DynamicsModel for BoxedModel {
    fn id(&self) -> &'static str {
        self.0.id()
    }
    fn needs_truth(&self) -> bool {
        self.0.needs_truth()
    }
    fn estimate(&mut self, input: &DynamicsInput<'_>) -> Result<Estimate, DynamicsError> {
        self.0.estimate(input)
    }
}

/// A dynamics model by name.
pub fn dynamics_model(name: &str, max_projectiles: usize) -> Result<BoxedModel, EvalError> {
    match name {
        "passthrough" => Ok(BoxedModel(Box::new(PrivilegedPassthrough {
            max_projectiles,
        }))),
        other => Err(EvalError::Unknown {
            what: "dynamics model",
            name: other.into(),
            available: DYNAMICS_MODELS.join(", "),
        }),
    }
}

/// A policy by name (`expert` is accepted for `scripted_expert`).
pub fn policy(name: &str) -> Result<Box<dyn Policy>, EvalError> {
    match name {
        "scripted_expert" | "expert" => Ok(Box::new(ExpertPolicy::new(ExpertConfig::default()))),
        "hover" => Ok(Box::new(HoverPolicy)),
        other => Err(EvalError::Unknown {
            what: "policy",
            name: other.into(),
            available: POLICIES.join(", "),
        }),
    }
}

/// One evaluated frame.
#[derive(Debug, Clone, PartialEq)]
pub struct FrameResult {
    /// The frame's stamp, ns.
    pub stamp_nanos: u64,
    /// Episode index.
    pub episode_index: u32,
    /// Per row (P_max projectile slots, then the gate): L2 error of the
    /// relative position, m; `None` where the truth has no projectile.
    pub position_error_m: Vec<Option<f64>>,
    /// Per row: L2 error over the whole row (all 9 features).
    pub row_error: Vec<Option<f64>>,
    /// The replayed policy's action, m/s.
    pub action: Option<[f64; 3]>,
    /// The recorded action of the same stamp, m/s.
    pub recorded: Option<[f64; 3]>,
}

impl FrameResult {
    /// L2 distance between replayed and recorded action, m/s.
    pub fn action_l2(&self) -> Option<f64> {
        let (a, r) = (self.action?, self.recorded?);
        Some(
            a.iter()
                .zip(r)
                .map(|(x, y)| (x - y) * (x - y))
                .sum::<f64>()
                .sqrt(),
        )
    }

    /// Cosine between replayed and recorded action; 1 when both are zero,
    /// 0 when only one is.
    pub fn action_cosine(&self) -> Option<f64> {
        let (a, r) = (self.action?, self.recorded?);
        let na = a.iter().map(|x| x * x).sum::<f64>().sqrt();
        let nr = r.iter().map(|x| x * x).sum::<f64>().sqrt();
        Some(match (na < 1e-9, nr < 1e-9) {
            (true, true) => 1.0,
            (true, false) | (false, true) => 0.0,
            _ => a.iter().zip(r).map(|(x, y)| x * y).sum::<f64>() / (na * nr),
        })
    }
}

/// The replay: feed messages in bag order, then read the results.
pub struct Replay {
    dynamics: DynamicsNode<BoxedModel>,
    policy: PolicyNode<Box<dyn Policy>>,
    truth: LatestTruth,
    max_projectiles: usize,
    episode: u32,
    awaiting_record: VecDeque<FrameResult>,
    /// Frames evaluated, in order.
    pub frames: Vec<FrameResult>,
    /// Estimates the model could not make.
    pub dynamics_failures: u64,
}

/// Frames kept waiting for their recorded action (it comes right after the frame).
const MAX_AWAITING: usize = 64;

impl Replay {
    /// A replay with the given model and policy, window N, P_max.
    pub fn new(
        model: BoxedModel,
        policy: Box<dyn Policy>,
        window_len: usize,
        max_projectiles: usize,
    ) -> Self {
        Self {
            dynamics: DynamicsNode::new(model, window_len, 0.0),
            policy: PolicyNode::new(policy, 0.0),
            truth: LatestTruth::default(),
            max_projectiles,
            episode: 0,
            awaiting_record: VecDeque::new(),
            frames: Vec::new(),
            dynamics_failures: 0,
        }
    }

    /// One message of the bag.
    pub fn on_message(&mut self, m: &RawMessage) -> Result<(), EvalError> {
        let topic = m.topic();
        if topic == topics::EPISODE.name {
            let e: msg::EpisodeEvent = m.decode()?;
            if e.event == msg::EpisodeEvent::RESET {
                self.dynamics.reset();
                self.policy.reset();
                self.truth.clear();
                self.episode = e.episode_index;
            }
        } else if topic == topics::PROJECTILES.name {
            let p: msg::ProjectileArray = m.decode()?;
            self.truth.on_projectiles(p.clone());
            self.dynamics.on_projectiles(p.clone());
            self.policy.on_projectiles(p);
        } else if topic == topics::TARGET_GATE.name {
            let g: msg::Gate = m.decode()?;
            self.truth.on_gate(g.clone());
            self.dynamics.on_gate(g.clone());
            self.policy.on_gate(g);
        } else if topic == topics::VELOCITY_TARGET.name {
            let t: geometry_msgs::TwistStamped = m.decode()?;
            // The recorded action: the dynamics window takes it, as in the graph.
            self.dynamics.on_action(&t);
            let stamp = stamp_nanos(&t.header.stamp);
            let v = &t.twist.linear;
            if let Some(f) = self
                .awaiting_record
                .iter_mut()
                .find(|f| f.stamp_nanos == stamp)
            {
                f.recorded = Some([v.x, v.y, v.z]);
            }
        } else if topic == topics::CAMERA_IMAGE.name {
            let img: sensor_msgs::Image = m.decode()?;
            self.on_image(img);
        }
        while self.awaiting_record.len() > MAX_AWAITING
            || self
                .awaiting_record
                .front()
                .is_some_and(|f| f.recorded.is_some())
        {
            if let Some(f) = self.awaiting_record.pop_front() {
                self.frames.push(f);
            }
        }
        Ok(())
    }

    fn on_image(&mut self, img: sensor_msgs::Image) {
        let stamp = stamp_nanos(&img.header.stamp);
        let secs = stamp as f64 * 1e-9;
        let rows = self
            .truth
            .for_frame(secs)
            .map(|(p, g)| privileged::privileged_rows(p, g, self.max_projectiles));
        // Replay time: everything of the frame is in, so act now (timeouts 0).
        self.dynamics.on_image(img.clone(), 0.0);
        let n_rows = self.max_projectiles + 1;
        let mut position_error_m = vec![None; n_rows];
        let mut row_error = vec![None; n_rows];
        match self.dynamics.poll(0.0) {
            Some(Ok(est)) => {
                if let Some(truth) = &rows {
                    let dim = privileged::ROW_FEATURES;
                    for r in 0..n_rows {
                        if truth.mask[r] == 0.0 {
                            continue;
                        }
                        let t = &truth.rows[r * dim..(r + 1) * dim];
                        let Some(e) = est.tokens.get(r * dim..(r + 1) * dim) else {
                            continue;
                        };
                        let l2 = |k: usize| {
                            (0..k)
                                .map(|i| (e[i] as f64 - t[i] as f64).powi(2))
                                .sum::<f64>()
                                .sqrt()
                        };
                        position_error_m[r] = Some(l2(3));
                        row_error[r] = Some(l2(dim));
                    }
                }
                self.policy.on_dynamics(est);
            }
            Some(Err(e)) => {
                self.dynamics_failures += 1;
                tracing::debug!("dynamics: {e}");
            }
            None => self.dynamics_failures += 1,
        }
        self.policy.on_image(img, 0.0);
        let action = match self.policy.poll(0.0) {
            Some(Ok(t)) => Some([t.twist.linear.x, t.twist.linear.y, t.twist.linear.z]),
            _ => None,
        };
        self.awaiting_record.push_back(FrameResult {
            stamp_nanos: stamp,
            episode_index: self.episode,
            position_error_m,
            row_error,
            action,
            recorded: None,
        });
    }

    /// The end of the bag.
    pub fn finish(&mut self) {
        self.frames.extend(self.awaiting_record.drain(..));
    }

    /// Aggregates.
    pub fn summary(&self) -> Summary {
        let n_rows = self.max_projectiles + 1;
        let mut per_row = Vec::new();
        for r in 0..n_rows {
            let v: Vec<f64> = self
                .frames
                .iter()
                .filter_map(|f| f.position_error_m.get(r).copied().flatten())
                .collect();
            per_row.push(Stats::of(v));
        }
        let all_pos: Vec<f64> = self
            .frames
            .iter()
            .flat_map(|f| f.position_error_m.iter().flatten().copied())
            .collect();
        let l2: Vec<f64> = self.frames.iter().filter_map(|f| f.action_l2()).collect();
        let cos: Vec<f64> = self
            .frames
            .iter()
            .filter_map(|f| f.action_cosine())
            .collect();
        let exact = self
            .frames
            .iter()
            .filter(|f| f.action.is_some() && f.action == f.recorded)
            .count();
        Summary {
            frames: self.frames.len(),
            frames_compared: l2.len(),
            dynamics_failures: self.dynamics_failures,
            position_error_m: Stats::of(all_pos),
            position_error_per_row_m: per_row,
            action_l2_mps: Stats::of(l2),
            action_cosine: Stats::of(cos),
            actions_identical: exact,
        }
    }
}

/// Mean, p95, max of a sample (0 when empty, with `count` 0).
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct Stats {
    /// Values.
    pub count: usize,
    /// Mean.
    pub mean: f64,
    /// 95th percentile (nearest rank).
    pub p95: f64,
    /// Maximum.
    pub max: f64,
}

impl Stats {
    /// Of a sample.
    pub fn of(mut v: Vec<f64>) -> Self {
        if v.is_empty() {
            return Self {
                count: 0,
                mean: 0.0,
                p95: 0.0,
                max: 0.0,
            };
        }
        v.sort_by(|a, b| a.total_cmp(b));
        let n = v.len();
        let rank = ((0.95 * n as f64).ceil() as usize).clamp(1, n) - 1;
        Self {
            count: n,
            mean: v.iter().sum::<f64>() / n as f64,
            p95: v[rank],
            max: v[n - 1],
        }
    }
}

/// What `bag_eval` reports.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct Summary {
    /// Frames replayed.
    pub frames: usize,
    /// Frames with both a replayed and a recorded action.
    pub frames_compared: usize,
    /// Frames the model gave no estimate for.
    pub dynamics_failures: u64,
    /// Dynamics: relative-position error over all present rows, m.
    pub position_error_m: Stats,
    /// Per row (projectile slots nearest first, then the gate), m.
    pub position_error_per_row_m: Vec<Stats>,
    /// Policy: L2 between replayed and recorded actions, m/s.
    pub action_l2_mps: Stats,
    /// Policy: cosine between replayed and recorded actions.
    pub action_cosine: Stats,
    /// Frames where the replayed action equals the recorded one exactly.
    pub actions_identical: usize,
}
