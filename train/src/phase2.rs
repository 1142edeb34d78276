//! Phase 2: the dynamics module (RMA's adaptation module), read top to bottom.
//!
//! The phase-1 policy and its privileged MLP are frozen. The dynamics module
//! learns to predict the privileged *tokens* (the MLP's output, not the raw
//! numbers) from the last N (image, previous action) pairs, with the matched
//! loss of `visdyn_models::dynamics`. Data:
//!
//! - offline: windows from mcap bags recorded by the graph flying the phase-1
//!   policy (`visdyn_bags::dataset::WindowReader`, bounded: a seeded reservoir of
//!   `data.max_offline_windows`); episodes whose seed is a multiple of
//!   `data.heldout_every` are held out for evaluation;
//! - on-policy (as RMA does): every round the drone flies `data.onpolicy_steps`
//!   env steps on the module's *own* predictions (the policy sees predicted
//!   tokens), and every visited window is labelled with the true tokens.
//!   Each round trains on the offline windows plus that round's on-policy
//!   windows, so a round depends only on the weights at its start: the
//!   checkpoint at a round's end holds all the state there is, and `--resume`
//!   gives exactly what an unbroken run gives. The flights are
//!   [`crate::rollout`]'s, the nodes' logic: a window pairs each frame with the
//!   previous velocity target, as the dynamics node's window does.
//!
//! Evaluation (every `eval.every` rounds and at the end): the normalized MSE
//! (squared error / the variance of the true tokens, gate and projectile
//! tokens, projectiles matched as in the loss) on the held-out bag episodes,
//! and on `eval.episodes` fixed-seed episodes flown on the module's
//! predictions (the same rollout), with their success rate: the vision-only
//! policy's score.
//!
//! A phase-2 checkpoint folder is a complete vision-only agent: the frozen
//! `policy.*` and `encoder.*` of phase 1 plus `dynamics.*` and
//! `dynamics_encoder.*` (the folder `policy_node` and `dynamics_node` load,
//! `visdyn_nodes::learned`).

use std::collections::VecDeque;
use std::path::{Path, PathBuf};
use std::sync::atomic::Ordering as AtomicOrdering;
use std::time::Instant;

use anyhow::Context;
use serde::{Deserialize, Serialize};
use tch::{Device, Kind, Tensor};
use visdyn_bags::dataset::{DatasetOptions, WindowReader};
use visdyn_models::dynamics::permutation_matrices;
use visdyn_models::{images_from_hwc_u8, Checkpoint, Dynamics, DynamicsConfig, PatchEncoder};
use visdyn_nodes::learned::ObjectSource;

use crate::agent::{Agent, Encoder};
pub use crate::config::Phase2Config;
use crate::config::TrainConfig;
use crate::env_pool::{check_sim_config, EnvPool, EpisodeStats};
use crate::phase1::{iteration_seed, load_weights, pool_spec, speed_cap, RunOptions};
use crate::ppo::{optimizer_step, Adam};
use crate::rollout::{Ablation, Budget, Models, StepView};
use crate::run::{
    checkpoint_tmp, ensure_finite, fmt_f, latest_checkpoint, open_run, progress_bar,
    publish_checkpoint, Csv, Provenance,
};

/// The phase-1 checkpoint folder `policy.checkpoint` names (a run folder: its latest).
pub fn policy_checkpoint(path: &Path) -> anyhow::Result<PathBuf> {
    if path.join("policy.safetensors").exists() {
        return Ok(path.to_path_buf());
    }
    latest_checkpoint(path)?.with_context(|| {
        format!(
            "{}: neither a phase-1 checkpoint folder (policy.safetensors) nor a run with a checkpoint",
            path.display()
        )
    })
}

// ---- small deterministic PRNG for the reservoir (independent of torch) ----------------
struct SplitMix64(u64);

impl SplitMix64 {
    fn next(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }
}

/// One training window: N frames (the encoder's representation), the actions
/// before each frame, which frames are real, and the newest frame's truth.
struct Windows {
    /// `(count, N, ...rep)`
    frames: Tensor,
    /// `(count, N, 3)`
    actions: Tensor,
    /// `(count, N)` 1 = a real frame
    valid: Tensor,
    /// `(count, rows, 9)`
    rows: Tensor,
    /// `(count, rows)`
    mask: Tensor,
}

impl Windows {
    fn len(&self) -> i64 {
        self.rows.size()[0]
    }

    fn cat(parts: &[&Windows]) -> Option<Windows> {
        let parts: Vec<&&Windows> = parts.iter().filter(|w| w.len() > 0).collect();
        if parts.is_empty() {
            return None;
        }
        let c = |f: fn(&Windows) -> &Tensor| {
            Tensor::cat(&parts.iter().map(|w| f(w)).collect::<Vec<_>>(), 0)
        };
        Some(Windows {
            frames: c(|w| &w.frames),
            actions: c(|w| &w.actions),
            valid: c(|w| &w.valid),
            rows: c(|w| &w.rows),
            mask: c(|w| &w.mask),
        })
    }

    fn select(&self, idx: &Tensor) -> Windows {
        Windows {
            frames: self.frames.index_select(0, idx),
            actions: self.actions.index_select(0, idx),
            valid: self.valid.index_select(0, idx),
            rows: self.rows.index_select(0, idx),
            mask: self.mask.index_select(0, idx),
        }
    }
}

/// Lists of per-window tensors, stacked at the end.
#[derive(Default)]
struct WindowsBuilder {
    frames: Vec<Tensor>,
    actions: Vec<Tensor>,
    valid: Vec<Tensor>,
    rows: Vec<Tensor>,
    mask: Vec<Tensor>,
}

impl WindowsBuilder {
    fn push(&mut self, frames: Tensor, actions: Tensor, valid: Tensor, rows: Tensor, mask: Tensor) {
        self.frames.push(frames);
        self.actions.push(actions);
        self.valid.push(valid);
        self.rows.push(rows);
        self.mask.push(mask);
    }

    fn replace(&mut self, k: usize, w: (Tensor, Tensor, Tensor, Tensor, Tensor)) {
        self.frames[k] = w.0;
        self.actions[k] = w.1;
        self.valid[k] = w.2;
        self.rows[k] = w.3;
        self.mask[k] = w.4;
    }

    fn len(&self) -> usize {
        self.rows.len()
    }

    fn build(self) -> Windows {
        if self.rows.is_empty() {
            let z = Tensor::zeros([0], (Kind::Float, Device::Cpu));
            return Windows {
                frames: z.shallow_clone(),
                actions: z.shallow_clone(),
                valid: z.shallow_clone(),
                rows: z.shallow_clone(),
                mask: z,
            };
        }
        Windows {
            frames: Tensor::stack(&self.frames, 0),
            actions: Tensor::stack(&self.actions, 0),
            valid: Tensor::stack(&self.valid, 0),
            rows: Tensor::stack(&self.rows, 0),
            mask: Tensor::stack(&self.mask, 0),
        }
    }
}

/// The image side of the module: which encoder turns stored frames into tokens.
enum DynEncoder {
    /// The frozen policy encoder (frames stored as the agent's frame reps).
    Policy,
    /// A trainable patch encoder (frames stored as rgb8).
    Trainable(Box<Checkpoint<PatchEncoder>>),
}

impl DynEncoder {
    fn trainable(&self) -> Option<&Checkpoint<PatchEncoder>> {
        match self {
            Self::Trainable(e) => Some(e),
            Self::Policy => None,
        }
    }
}

struct Model<'a> {
    agent: &'a Agent,
    encoder: DynEncoder,
    dynamics: Checkpoint<Dynamics>,
}

impl Model<'_> {
    /// rgb8 `(n, h, w, 3)` -> what a window stores per frame.
    fn frame_rep(&self, images: &Tensor) -> Tensor {
        match &self.encoder {
            DynEncoder::Policy => self
                .agent
                .frame_rep(images)
                .expect("the policy has an image encoder (checked at start)"),
            DynEncoder::Trainable(_) => images.shallow_clone(),
        }
    }

    /// `(b, N, ...rep)` -> image tokens `(b, N, tokens, dim)`.
    fn image_tokens(&self, frames: &Tensor) -> Tensor {
        match &self.encoder {
            DynEncoder::Policy => tch::no_grad(|| self.agent.image_tokens(frames)),
            DynEncoder::Trainable(e) => {
                let s = frames.size(); // (b, N, h, w, 3)
                let flat = frames.reshape([s[0] * s[1], s[2], s[3], s[4]]);
                let x = images_from_hwc_u8(&flat).expect("rgb8 frames");
                let t = e.model.forward_unchecked(&x);
                let ts = t.size();
                t.reshape([s[0], s[1], ts[1], ts[2]])
            }
        }
    }

    /// The true tokens of windows: the frozen privileged MLP on their rows.
    fn target_tokens(&self, rows: &Tensor) -> Tensor {
        let enc = self
            .agent
            .policy
            .model
            .privileged_encoder()
            .expect("a policy with object tokens (checked at start)");
        tch::no_grad(|| enc.forward_unchecked(rows))
    }

    fn forward(&self, w: &Windows) -> visdyn_models::DynamicsOutput {
        let tokens = self.image_tokens(&w.frames);
        self.dynamics
            .model
            .forward_unchecked(&tokens, &w.actions, Some(&w.valid))
    }

    fn parameters(&self) -> Vec<(String, Tensor)> {
        let mut out: Vec<(String, Tensor)> = self
            .dynamics
            .vs
            .variables()
            .into_iter()
            .map(|(k, v)| (format!("dynamics/{k}"), v))
            .collect();
        if let DynEncoder::Trainable(e) = &self.encoder {
            out.extend(
                e.vs.variables()
                    .into_iter()
                    .map(|(k, v)| (format!("dynamics_encoder/{k}"), v)),
            );
        }
        out.sort_by(|a, b| a.0.cmp(&b.0));
        out
    }
}

/// Normalized MSE of predicted tokens, the projectile queries matched to the
/// present slots as in the loss (`sum sq. error / sum sq. deviation from the mean
/// true token`), over the gate, the projectiles and both.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct Nmse {
    pub all: f64,
    pub gate: f64,
    pub projectiles: f64,
    /// Presence of the matched projectile queries right (share of slots).
    pub presence_accuracy: f64,
}

/// Sums for [`Nmse`] over batches.
#[derive(Debug, Clone, Copy, Default)]
struct NmseSums {
    gate_err: f64,
    proj_err: f64,
    presence_right: f64,
    presence_total: f64,
}

/// Squared errors of one batch: pred `(b, rows, d)`, logits `(b, p)`, target `(b, rows, d)`,
/// mask `(b, rows)`; returns (gate error, projectile error, presence right, presence total)
/// with the projectile queries assigned to the slots by the best permutation.
pub fn matched_errors(
    pred: &Tensor,
    logits: &Tensor,
    target: &Tensor,
    mask: &Tensor,
) -> (f64, f64, f64, f64) {
    let rows = target.size()[1];
    let p = rows - 1;
    let gate_err = (pred.select(1, p) - target.select(1, p))
        .square()
        .sum(Kind::Double)
        .double_value(&[]);
    let pq = pred.narrow(1, 0, p); // (b, p, d) queries
    let ts = target.narrow(1, 0, p); // (b, p, d) slots
    let present = mask.narrow(1, 0, p); // (b, p)
                                        // cost[b, i, j] = |query i - slot j|^2 * present j
    let cost = (pq.unsqueeze(2) - ts.unsqueeze(1))
        .square()
        .sum_dim_intlist([-1i64].as_slice(), false, Kind::Float)
        * present.unsqueeze(1);
    let perms = permutation_matrices(p); // (k, p, p)
    let per = Tensor::einsum("bij,kij->bk", &[&cost, &perms], None::<i64>); // (b, k)
    let (best, best_k) = per.min_dim(1, false);
    let proj_err = best.sum(Kind::Double).double_value(&[]);
    // presence: query i predicted present iff its logit > 0; assigned slot's truth
    let assign = perms.index_select(0, &best_k); // (b, p, p)
    let slot_present = assign.matmul(&present.unsqueeze(2)).squeeze_dim(2); // (b, p) per query
    let predicted = logits.gt(0.0).to_kind(Kind::Float);
    let right = predicted
        .eq_tensor(&slot_present)
        .to_kind(Kind::Double)
        .sum(Kind::Double)
        .double_value(&[]);
    let total = (predicted.size()[0] * predicted.size()[1]) as f64;
    (gate_err, proj_err, right, total)
}

impl NmseSums {
    fn add(&mut self, pred: &visdyn_models::DynamicsOutput, target: &Tensor, mask: &Tensor) {
        let (ge, pe, right, total) =
            matched_errors(&pred.tokens, &pred.presence_logits, target, mask);
        self.gate_err += ge;
        self.proj_err += pe;
        self.presence_right += right;
        self.presence_total += total;
    }
}

/// nMSE of the module on `windows` (batches of `batch`), no gradients.
fn nmse(model: &Model<'_>, windows: &Windows, batch: i64) -> Option<Nmse> {
    let n = windows.len();
    if n == 0 {
        return None;
    }
    let mut sums = NmseSums::default();
    // the per-dimension means of the true tokens, for the denominators
    let mut gate_mean: Option<Tensor> = None;
    let mut proj_mean: Option<Tensor> = None;
    let mut proj_count = 0.0;
    let targets: Vec<(Tensor, Tensor)> = (0..n)
        .step_by(batch as usize)
        .map(|s| {
            let idx = Tensor::arange_start(s, (s + batch).min(n), (Kind::Int64, Device::Cpu));
            let w = windows.select(&idx);
            (model.target_tokens(&w.rows), w.mask)
        })
        .collect();
    for (t, m) in &targets {
        let rows = t.size()[1];
        let p = rows - 1;
        let g = t.select(1, p).to_kind(Kind::Double).sum_dim_intlist(
            [0i64].as_slice(),
            false,
            Kind::Double,
        );
        gate_mean = Some(match gate_mean {
            Some(a) => a + g,
            None => g,
        });
        let present = m.narrow(1, 0, p).to_kind(Kind::Double).unsqueeze(2);
        let s = (t.narrow(1, 0, p).to_kind(Kind::Double) * &present).sum_dim_intlist(
            [0i64, 1].as_slice(),
            false,
            Kind::Double,
        );
        proj_count += present.sum(Kind::Double).double_value(&[]);
        proj_mean = Some(match proj_mean {
            Some(a) => a + s,
            None => s,
        });
    }
    let gate_mean = gate_mean? / n as f64;
    let proj_mean = proj_mean.map(|s| s / proj_count.max(1.0));
    let mut gate_dev = 0.0;
    let mut proj_dev = 0.0;
    for (k, s) in (0..n).step_by(batch as usize).enumerate() {
        let idx = Tensor::arange_start(s, (s + batch).min(n), (Kind::Int64, Device::Cpu));
        let w = windows.select(&idx);
        let out = tch::no_grad(|| model.forward(&w));
        let (t, m) = &targets[k];
        sums.add(&out, t, m);
        let rows = t.size()[1];
        let p = rows - 1;
        gate_dev += (t.select(1, p).to_kind(Kind::Double) - &gate_mean)
            .square()
            .sum(Kind::Double)
            .double_value(&[]);
        if let Some(pm) = &proj_mean {
            let present = m.narrow(1, 0, p).to_kind(Kind::Double).unsqueeze(2);
            proj_dev += ((t.narrow(1, 0, p).to_kind(Kind::Double) - pm) * &present)
                .square()
                .sum(Kind::Double)
                .double_value(&[]);
        }
    }
    let ratio = |e: f64, d: f64| if d > 0.0 { e / d } else { f64::NAN };
    Some(Nmse {
        all: ratio(sums.gate_err + sums.proj_err, gate_dev + proj_dev),
        gate: ratio(sums.gate_err, gate_dev),
        projectiles: ratio(sums.proj_err, proj_dev),
        presence_accuracy: ratio(sums.presence_right, sums.presence_total),
    })
}

// ---- data -------------------------------------------------------------------------------

/// Offline windows from the bags: (train reservoir, held-out).
fn offline_windows(
    cfg: &Phase2Config,
    model: &Model<'_>,
    n: usize,
    p_max: usize,
    image_size: (usize, usize),
) -> anyhow::Result<(Windows, Windows, u64)> {
    let mut train = WindowsBuilder::default();
    let mut held = WindowsBuilder::default();
    if cfg.data.bags.is_empty() {
        return Ok((train.build(), held.build(), 0));
    }
    let reader = WindowReader::new(
        cfg.data.bags.clone(),
        DatasetOptions {
            window_len: n,
            max_projectiles: p_max,
            pad_start: true,
            // the labels in the frozen policy's frame
            frame: visdyn_nodes::learned::row_frame(model.agent.policy.model.config().frame),
        },
    );
    let mut rng = SplitMix64(cfg.run.seed ^ 0x0FF1_1E5E);
    let mut seen = 0u64;
    for w in reader {
        let w = w?;
        anyhow::ensure!(
            (w.height, w.width) == image_size,
            "{}: {}x{} images, the policy takes {}x{}",
            w.bag.display(),
            w.height,
            w.width,
            image_size.0,
            image_size.1
        );
        let images =
            Tensor::from_slice(&w.images).view([n as i64, w.height as i64, w.width as i64, 3]);
        let frames = tch::no_grad(|| model.frame_rep(&images));
        let actions = Tensor::from_slice(&w.actions).view([n as i64, 3]);
        let pad = n - w.frames_valid;
        let valid: Vec<f32> = (0..n).map(|i| if i < pad { 0.0 } else { 1.0 }).collect();
        let rec = (
            frames,
            actions,
            Tensor::from_slice(&valid),
            Tensor::from_slice(&w.privileged).view([p_max as i64 + 1, 9]),
            Tensor::from_slice(&w.mask),
        );
        let heldout = cfg.data.heldout_every > 0 && w.episode_seed % cfg.data.heldout_every == 0;
        if heldout {
            if held.len() < cfg.data.max_heldout_windows {
                held.push(rec.0, rec.1, rec.2, rec.3, rec.4);
            }
            continue;
        }
        seen += 1;
        if train.len() < cfg.data.max_offline_windows {
            train.push(rec.0, rec.1, rec.2, rec.3, rec.4);
        } else {
            // reservoir: keep each of the `seen` windows with equal probability
            let k = (rng.next() % seen) as usize;
            if k < cfg.data.max_offline_windows {
                train.replace(k, rec);
            }
        }
    }
    Ok((train.build(), held.build(), seen))
}

/// Per-env window of the last N (frame rep, previous velocity target).
#[derive(Default)]
struct EnvWindow {
    frames: VecDeque<(Tensor, [f32; 3])>,
}

impl EnvWindow {
    fn push(&mut self, rep: Tensor, prev_action: [f32; 3], n: usize) {
        self.frames.push_back((rep, prev_action));
        while self.frames.len() > n {
            self.frames.pop_front();
        }
    }

    /// `(N, ...rep)`, `(N, 3)`, `(N,)`: padded at the front at an episode's start.
    fn tensors(&self, n: usize) -> (Tensor, Tensor, Tensor) {
        let pad = n - self.frames.len();
        let first = &self.frames[0].0;
        let mut reps: Vec<Tensor> = (0..pad).map(|_| first.zeros_like()).collect();
        reps.extend(self.frames.iter().map(|(r, _)| r.shallow_clone()));
        let mut actions = vec![0f32; 3 * pad];
        for (_, a) in &self.frames {
            actions.extend_from_slice(a);
        }
        let valid: Vec<f32> = (0..n).map(|i| if i < pad { 0.0 } else { 1.0 }).collect();
        (
            Tensor::stack(&reps, 0),
            Tensor::from_slice(&actions).view([n as i64, 3]),
            Tensor::from_slice(&valid),
        )
    }
}

/// What flying on the predictions gave.
#[derive(Debug, Default, Clone)]
pub struct FlightStats {
    pub episodes: u64,
    pub successes: u64,
    pub gates_passed: u64,
    pub hits: u64,
}

impl FlightStats {
    pub fn success_rate(&self) -> Option<f64> {
        (self.episodes > 0).then(|| self.successes as f64 / self.episodes as f64)
    }

    fn of(episodes: &[EpisodeStats]) -> Self {
        let mut s = Self::default();
        for e in episodes {
            s.episodes += 1;
            s.successes += u64::from(e.outcome == "success");
            s.gates_passed += e.gates_passed as u64;
            s.hits += e.hits as u64;
        }
        s
    }
}

/// Flies `budget` with the frozen policy on the module's predictions, as the
/// nodes fly it ([`crate::rollout`]); returns every visited window (the
/// frames as the module's encoder stores them, each paired with the previous
/// velocity target as the dynamics node pairs them), labelled with the
/// simulator's truth.
fn fly(
    model: &Model<'_>,
    p1: &TrainConfig,
    pool: &mut EnvPool,
    budget: Budget,
) -> anyhow::Result<(Windows, FlightStats)> {
    let n = pool.num_envs();
    let n_frames = model.dynamics.model.config().history_frames as usize;
    let models = Models::from_agent(model.agent, ObjectSource::Predicted, speed_cap(p1), n)?
        .with_dynamics(&model.dynamics, model.encoder.trainable(), model.agent)?;
    let mut out = WindowsBuilder::default();
    let mut windows: Vec<EnvWindow> = (0..n).map(|_| EnvWindow::default()).collect();
    let mut label = |v: &StepView<'_>| -> anyhow::Result<()> {
        let w = &mut windows[v.env];
        if v.step == 0 {
            w.frames.clear();
        }
        let image = Tensor::from_slice(v.image).view([1, v.height as i64, v.width as i64, 3]);
        let rep = tch::no_grad(|| model.frame_rep(&image)).squeeze_dim(0);
        w.push(rep, v.prev_target, n_frames);
        let (frames, actions, valid) = w.tensors(n_frames);
        out.push(
            frames,
            actions,
            valid,
            Tensor::from_slice(v.rows).view([-1, 9]),
            Tensor::from_slice(v.mask),
        );
        Ok(())
    };
    let episodes = crate::rollout::fly(pool, models, budget, Ablation::none(), &mut label)?;
    Ok((out.build(), FlightStats::of(&episodes)))
}

// ---- the run ----------------------------------------------------------------------------

pub const METRICS_COLUMNS: [&str; 12] = [
    "round",
    "updates",
    "charts/learning_rate",
    "losses/dynamics_loss",
    "losses/grad_norm",
    "charts/onpolicy_success_rate",
    "charts/onpolicy_episodes",
    "charts/windows_offline",
    "charts/windows_onpolicy",
    "charts/env_steps",
    "charts/sps",
    "time/wall_s",
];
pub const EVAL_COLUMNS: [&str; 12] = [
    "round",
    "nmse_heldout_bags",
    "nmse_gate_heldout_bags",
    "nmse_projectiles_heldout_bags",
    "nmse_heldout_episodes",
    "nmse_gate_heldout_episodes",
    "nmse_projectiles_heldout_episodes",
    "presence_accuracy_heldout_episodes",
    "success_rate_predicted",
    "gates_passed_mean",
    "hits_mean",
    "time/eval_s",
];
const KEEP_CHECKPOINTS: usize = 3;
pub const STATE_FORMAT: &str = "visdyn-train/phase2-checkpoint";

/// Counters of a phase-2 checkpoint (`state.json`).
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Phase2State {
    pub format: String,
    pub version: u32,
    pub round: u64,
    pub updates: u64,
    pub env_steps: u64,
    pub adam_step: i64,
    pub csv_bytes: std::collections::BTreeMap<String, u64>,
    pub wall_s: f64,
}

/// What a finished phase-2 run reports.
#[derive(Debug, Clone)]
pub struct Phase2Summary {
    pub rounds: u64,
    pub last_eval: Option<(Option<Nmse>, Option<Nmse>, FlightStats)>,
    pub stopped_early: bool,
    pub wall_s: f64,
}

/// The phase-1 config beside a checkpoint: `config.toml` in a checkpoint
/// folder, `phase1_config.toml` in a shipped agent folder (`models/shipped/*`).
pub fn phase1_config_path(ck: &Path) -> PathBuf {
    let shipped = ck.join("phase1_config.toml");
    if !ck.join("config.toml").exists() && shipped.exists() {
        shipped
    } else {
        ck.join("config.toml")
    }
}

/// The phase-1 run's config with phase 2's sim table (when it has one).
fn phase1_config(ck: &Path, cfg: &Phase2Config) -> anyhow::Result<TrainConfig> {
    let mut p1 = TrainConfig::load(&phase1_config_path(ck))
        .with_context(|| format!("the phase-1 config beside {}", ck.display()))?;
    if !cfg.sim.is_empty() {
        p1.sim = cfg.sim.clone();
    }
    p1.env = cfg.env.clone();
    Ok(p1)
}

/// The dynamics module for the frozen `agent` (sizes from `dynamics`, `p_max`
/// and `token_dim` from the policy) and its image encoder: the policy's own,
/// or a trainable patch encoder (fresh, or from `dynamics.encoder_init`).
fn build_module<'a>(
    cfg: &Phase2Config,
    p1: &TrainConfig,
    agent: &'a Agent,
) -> anyhow::Result<Model<'a>> {
    let pc = agent.policy.model.config().clone();
    let encoder = match cfg.dynamics.encoder.as_str() {
        "policy" => {
            anyhow::ensure!(
                !matches!(agent.encoder, Encoder::None),
                "dynamics.encoder = \"policy\": the {} policy has no image encoder; use \"trainable\"",
                pc.variant.name()
            );
            DynEncoder::Policy
        }
        _ => DynEncoder::Trainable(Box::new(match &cfg.dynamics.encoder_init {
            Some(dir) => {
                let e = Checkpoint::<PatchEncoder>::load(&dir.join("encoder"), Device::Cpu)
                    .with_context(|| format!("dynamics.encoder_init = {}", dir.display()))?;
                anyhow::ensure!(
                    e.model.config() == &p1.patch_config(),
                    "dynamics.encoder_init = {}: its patch encoder ({:?}) is not the one this \
                     run's images need ({:?})",
                    dir.display(),
                    e.model.config(),
                    p1.patch_config()
                );
                e
            }
            None => Checkpoint::<PatchEncoder>::new(&p1.patch_config(), Device::Cpu)?,
        })),
    };
    let (image_dim, image_grid) = match &encoder {
        DynEncoder::Policy => (pc.image_dim, pc.image_grid),
        DynEncoder::Trainable(e) => {
            let c = e.model.config();
            (
                c.dim,
                Some([c.image_height / c.patch_size, c.image_width / c.patch_size]),
            )
        }
    };
    let dcfg = DynamicsConfig {
        history_frames: cfg.dynamics.history_frames,
        image_dim,
        d_model: cfg.dynamics.d_model,
        num_encoder_layers: cfg.dynamics.num_encoder_layers,
        num_decoder_layers: cfg.dynamics.num_decoder_layers,
        num_heads: cfg.dynamics.num_heads,
        mlp_ratio: cfg.dynamics.mlp_ratio,
        action_dim: 3,
        p_max: pc.privileged.p_max,
        token_dim: pc.d_model,
        ordering: cfg.dynamics.ordering,
        presence_weight: cfg.dynamics.presence_weight,
        image_grid,
    };
    let model = Model {
        agent,
        encoder,
        dynamics: Checkpoint::<Dynamics>::new(&dcfg, Device::Cpu)?,
    };
    Ok(model)
}

/// A round's `optim.updates_per_round` Adam steps on random minibatches of
/// `data`; the sums of their losses and gradient norms.
fn update_round(
    cfg: &Phase2Config,
    model: &Model<'_>,
    data: &Windows,
    round: u64,
    run_dir: &Path,
    step: &mut dyn FnMut(&Tensor) -> f64,
) -> anyhow::Result<(f64, f64)> {
    let batch = cfg.optim.batch_size as i64;
    let mut loss_sum = 0.0;
    let mut grad_sum = 0.0;
    for u in 0..cfg.optim.updates_per_round {
        let idx = Tensor::randint(
            data.len(),
            [batch.min(data.len())],
            (Kind::Int64, Device::Cpu),
        );
        let w = data.select(&idx);
        let out = model.forward(&w);
        let target = model.target_tokens(&w.rows);
        let mut loss = model.dynamics.model.loss(&out, &target, &w.mask)?;
        if cfg.debug.inject_nan_at_iteration == Some(round) && u == 0 {
            loss *= f64::NAN;
        }
        let value = loss.double_value(&[]);
        ensure_finite(
            value,
            "dynamics loss",
            &format!("round {round}, update {u}"),
            run_dir,
        )?;
        grad_sum += step(&loss);
        loss_sum += value;
    }
    Ok((loss_sum, grad_sum))
}

/// The evaluation of a round: the nMSE on the held-out bag windows, and on
/// `eval.episodes` fixed-seed episodes flown on the module's predictions
/// (with what those flights gave).
fn evaluate_round(
    cfg: &Phase2Config,
    p1: &TrainConfig,
    model: &Model<'_>,
    heldout: &Windows,
    pool: Option<&mut EnvPool>,
) -> anyhow::Result<(Option<Nmse>, Option<Nmse>, FlightStats)> {
    let batch = cfg.optim.batch_size as i64;
    let bags = nmse(model, heldout, batch);
    let (episodes, stats) = match pool {
        Some(pool) if cfg.eval.episodes > 0 => {
            let budget = Budget::Episodes {
                first_seed: cfg.eval.seed,
                count: cfg.eval.episodes,
            };
            let (w, s) = fly(model, p1, pool, budget)?;
            (nmse(model, &w, batch), s)
        }
        _ => (None, FlightStats::default()),
    };
    Ok((bags, episodes, stats))
}

/// Trains phase 2 as `cfg` says into `opts.run_dir` (new, or resumed from its last
/// checkpoint). A non-finite loss stops the run; the last good checkpoint stays.
pub fn train(cfg: &Phase2Config, opts: &RunOptions) -> anyhow::Result<Phase2Summary> {
    // ---- config check, before any work --------------------------------------
    cfg.validate()?;
    let ck1 = policy_checkpoint(&cfg.policy.checkpoint)?;
    let p1 = phase1_config(&ck1, cfg)?;
    let spec = pool_spec(&p1, cfg.env.num_envs);
    check_sim_config(&spec.python, &p1.sim_json())?;
    let run_dir = &opts.run_dir;

    // ---- seeding ------------------------------------------------------------
    tch::set_num_threads(cfg.run.torch_threads);
    tch::manual_seed(cfg.run.seed as i64);

    // ---- the frozen phase-1 agent -------------------------------------------
    let agent = Agent::new(&p1, Device::Cpu)?;
    load_weights(&agent, &ck1)?;
    let pc = agent.policy.model.config().clone();
    anyhow::ensure!(
        pc.uses_objects(),
        "{}: variant {} takes no object tokens: phase 2 has nothing to predict for it",
        ck1.display(),
        pc.variant.name()
    );
    let model = build_module(cfg, &p1, &agent)?;
    let dcfg = model.dynamics.model.config().clone();
    let n_frames = dcfg.history_frames as usize;
    let p_max = dcfg.p_max as usize;

    // ---- run folder ---------------------------------------------------------
    let named = model.parameters();
    let params: Vec<Tensor> = named.iter().map(|(_, t)| t.shallow_clone()).collect();
    let mut adam = Adam::new(&params, cfg.optim.adam_eps);
    let mut round0 = 0u64;
    let mut updates = 0u64;
    let mut env_steps = 0u64;
    let mut wall_before = 0.0;
    if let Some(ck) = open_run(
        run_dir,
        opts.resume,
        &cfg.to_toml(),
        &["metrics.csv", "eval.csv"],
    )? {
        let state: Phase2State = serde_json::from_slice(&std::fs::read(ck.join("state.json"))?)
            .with_context(|| format!("{}/state.json", ck.display()))?;
        anyhow::ensure!(
            state.format == STATE_FORMAT && state.version == 1,
            "{}: not a visdyn-train phase-2 checkpoint v1",
            ck.display()
        );
        load_params(&named, &ck.join("trainable.safetensors"))?;
        adam.load_moments(&named, &ck.join("optimizer.safetensors"))?;
        adam.restore_step(state.adam_step);
        round0 = state.round;
        updates = state.updates;
        env_steps = state.env_steps;
        wall_before = state.wall_s;
        for (name, len) in &state.csv_bytes {
            Csv::truncate(&run_dir.join(name), *len)?;
        }
    } else if let Some(init) = &cfg.dynamics.init {
        let ck = match latest_checkpoint(init)? {
            Some(ck) => ck,
            None => init.clone(),
        };
        init_params(&named, &ck).with_context(|| format!("dynamics.init = {}", init.display()))?;
    }
    let mut metrics = Csv::open(&run_dir.join("metrics.csv"), &METRICS_COLUMNS)?;
    let mut eval_csv = Csv::open(&run_dir.join("eval.csv"), &EVAL_COLUMNS)?;

    // ---- data: offline windows (deterministic, rebuilt on resume) ----------
    let (offline, heldout, offline_seen) =
        offline_windows(cfg, &model, n_frames, p_max, p1.image_size())?;
    if opts.log_every > 0 {
        eprintln!(
            "phase2: {} offline training windows (reservoir of {offline_seen}), {} held out",
            offline.len(),
            heldout.len()
        );
    }
    let mut pool = (cfg.data.onpolicy_steps > 0 || cfg.eval.episodes > 0)
        .then(|| EnvPool::new(spec.clone()))
        .transpose()?;

    let bar = progress_bar(
        opts.progress,
        cfg.run.rounds,
        round0,
        "{elapsed_precise} [{bar:30}] round {pos}/{len} {msg} ETA {eta}",
    );
    let start = Instant::now();
    let mut summary = Phase2Summary {
        rounds: round0,
        last_eval: None,
        stopped_early: false,
        wall_s: 0.0,
    };

    for round in (round0 + 1)..=cfg.run.rounds {
        tch::manual_seed(iteration_seed(cfg.run.seed, round));
        let round_start = Instant::now();
        // ---- on-policy windows: fly on the module's own predictions ---------
        let (onpolicy, flight) = match (&mut pool, cfg.data.onpolicy_steps) {
            (Some(pool), s) if s > 0 => {
                let first_seed = cfg.run.seed.wrapping_add(round.wrapping_mul(1_000_003));
                fly(
                    &model,
                    &p1,
                    pool,
                    Budget::Steps {
                        first_seed,
                        steps: s,
                    },
                )?
            }
            _ => (WindowsBuilder::default().build(), FlightStats::default()),
        };
        env_steps += cfg.data.onpolicy_steps as u64;
        let collect_s = round_start.elapsed().as_secs_f64();
        let data = Windows::cat(&[&offline, &onpolicy]).context("no training windows")?;
        // ---- updates -------------------------------------------------------
        let lr = cfg.optim.learning_rate_at(round, cfg.run.rounds);
        let mut step =
            |loss: &Tensor| optimizer_step(&params, &mut adam, loss, cfg.optim.max_grad_norm, lr);
        let (loss_sum, grad_sum) = update_round(cfg, &model, &data, round, run_dir, &mut step)?;
        updates += cfg.optim.updates_per_round as u64;
        let u = cfg.optim.updates_per_round as f64;
        let wall = wall_before + start.elapsed().as_secs_f64();
        metrics.row(&[
            round.to_string(),
            updates.to_string(),
            format!("{lr}"),
            format!("{}", loss_sum / u),
            format!("{}", grad_sum / u),
            fmt_f(flight.success_rate()),
            flight.episodes.to_string(),
            offline.len().to_string(),
            onpolicy.len().to_string(),
            env_steps.to_string(),
            format!(
                "{:.1}",
                cfg.data.onpolicy_steps as f64 / collect_s.max(1e-9)
            ),
            format!("{wall:.1}"),
        ])?;
        bar.set_position(round);
        bar.set_message(format!("loss {:.4}", loss_sum / u));

        // ---- evaluation ----------------------------------------------------
        let last = round == cfg.run.rounds;
        let stop = opts.stop.load(AtomicOrdering::SeqCst);
        if last || (cfg.eval.every > 0 && round % cfg.eval.every == 0) {
            let t = Instant::now();
            let (bags, eps_nmse, stats) =
                evaluate_round(cfg, &p1, &model, &heldout, pool.as_mut())?;
            let f = |x: Option<f64>| fmt_f(x.filter(|v| v.is_finite()));
            let e = stats.episodes.max(1) as f64;
            eval_csv.row(&[
                round.to_string(),
                f(bags.map(|n| n.all)),
                f(bags.map(|n| n.gate)),
                f(bags.map(|n| n.projectiles)),
                f(eps_nmse.map(|n| n.all)),
                f(eps_nmse.map(|n| n.gate)),
                f(eps_nmse.map(|n| n.projectiles)),
                f(eps_nmse.map(|n| n.presence_accuracy)),
                fmt_f(stats.success_rate()),
                format!("{}", stats.gates_passed as f64 / e),
                format!("{}", stats.hits as f64 / e),
                format!("{:.1}", t.elapsed().as_secs_f64()),
            ])?;
            if opts.log_every > 0 {
                eprintln!(
                    "phase2 round {round}: loss {:.4}, nMSE held-out bags {}, held-out episodes {}, success on predictions {}",
                    loss_sum / u,
                    f(bags.map(|n| n.all)),
                    f(eps_nmse.map(|n| n.all)),
                    fmt_f(stats.success_rate())
                );
            }
            summary.last_eval = Some((bags, eps_nmse, stats));
        }

        // ---- checkpoint ----------------------------------------------------
        if round % cfg.run.checkpoint_every == 0 || last || stop {
            let mut csv_bytes = std::collections::BTreeMap::new();
            csv_bytes.insert("metrics.csv".to_string(), metrics.flush()?);
            csv_bytes.insert("eval.csv".to_string(), eval_csv.flush()?);
            let state = Phase2State {
                format: STATE_FORMAT.into(),
                version: 1,
                round,
                updates,
                env_steps,
                adam_step: adam.step,
                csv_bytes,
                wall_s: wall_before + start.elapsed().as_secs_f64(),
            };
            save_checkpoint(cfg, run_dir, &model, &named, &adam, &state)?;
        }
        summary.rounds = round;
        if stop && !last {
            bar.abandon();
            eprintln!(
                "stopped at round {round} (checkpoint written); continue with --resume {}",
                run_dir.display()
            );
            summary.stopped_early = true;
            break;
        }
    }
    bar.finish_and_clear();
    if let Some(p) = &mut pool {
        p.close();
    }
    summary.wall_s = wall_before + start.elapsed().as_secs_f64();
    Ok(summary)
}

fn save_checkpoint(
    cfg: &Phase2Config,
    run_dir: &Path,
    model: &Model<'_>,
    named: &[(String, Tensor)],
    adam: &Adam,
    state: &Phase2State,
) -> anyhow::Result<()> {
    let (tmp, final_dir) = checkpoint_tmp(run_dir, state.round)?;
    // a complete vision-only agent: the frozen phase-1 parts, then phase 2's
    model.agent.policy.save(&tmp.join("policy"))?;
    // the policy's image encoder, patch encoder or frozen ViT (a phase-2
    // checkpoint is an agent folder: policy_node and dynamics_node load it)
    let policy_encoder = |name: &str| -> anyhow::Result<()> {
        match &model.agent.encoder {
            Encoder::Patch(e) => e.save(&tmp.join(name))?,
            Encoder::Dinov2(e) => e.save(&tmp.join(name))?,
            Encoder::None => {}
        }
        Ok(())
    };
    policy_encoder("encoder")?;
    model.dynamics.save(&tmp.join("dynamics"))?;
    match &model.encoder {
        DynEncoder::Trainable(e) => e.save(&tmp.join("dynamics_encoder"))?,
        DynEncoder::Policy => policy_encoder("dynamics_encoder")?,
    }
    let trainable: Vec<(String, Tensor)> = named
        .iter()
        .map(|(k, t)| (k.clone(), t.shallow_clone()))
        .collect();
    Tensor::write_safetensors(&trainable, tmp.join("trainable.safetensors"))?;
    adam.write_moments(named, &tmp.join("optimizer.safetensors"))?;
    std::fs::write(tmp.join("state.json"), serde_json::to_vec_pretty(state)?)?;
    std::fs::write(tmp.join("config.toml"), cfg.to_toml())?;
    // where the agent's parts came from: its frozen policy's training, then
    // these rounds
    let ck1 = policy_checkpoint(&cfg.policy.checkpoint)?;
    let mut p =
        Provenance::starting_from("phase2", run_dir, state.round, cfg.run.seed, Some(&ck1))?;
    p.phase2_rounds = Some(state.round);
    p.write(&tmp)?;
    publish_checkpoint(&tmp, &final_dir, KEEP_CHECKPOINTS)?;
    Ok(())
}

/// `dynamics.init`'s weights from a phase-2 checkpoint (`trainable.safetensors`)
/// or, where there is none, from an agent folder as `scripts/ship_model.sh`
/// writes it (`dynamics.safetensors`, and `dynamics_encoder.safetensors` for a
/// trainable encoder: the same tensors under the models crate's names).
fn init_params(named: &[(String, Tensor)], ck: &Path) -> anyhow::Result<()> {
    let trainable = ck.join("trainable.safetensors");
    if trainable.exists() || !ck.join("dynamics.safetensors").exists() {
        return load_params(named, &trainable);
    }
    let mut file = std::collections::HashMap::new();
    for part in ["dynamics", "dynamics_encoder"] {
        let path = ck.join(format!("{part}.safetensors"));
        let wanted = named
            .iter()
            .any(|(n, _)| n.starts_with(&format!("{part}/")));
        if wanted {
            for (k, t) in Tensor::read_safetensors(&path)
                .with_context(|| format!("{}: the agent's {part} weights", path.display()))?
            {
                file.insert(format!("{part}/{k}"), t);
            }
        }
    }
    copy_params(named, &file, &ck.join("dynamics.safetensors"))
}

fn load_params(named: &[(String, Tensor)], path: &Path) -> anyhow::Result<()> {
    let file: std::collections::HashMap<String, Tensor> =
        Tensor::read_safetensors(path)?.into_iter().collect();
    copy_params(named, &file, path)
}

fn copy_params(
    named: &[(String, Tensor)],
    file: &std::collections::HashMap<String, Tensor>,
    path: &Path,
) -> anyhow::Result<()> {
    tch::no_grad(|| -> anyhow::Result<()> {
        for (name, p) in named {
            let t = file
                .get(name)
                .with_context(|| format!("{}: no tensor {name}", path.display()))?;
            anyhow::ensure!(
                t.size() == p.size(),
                "{}: {name} has shape {:?}, the parameter {:?}",
                path.display(),
                t.size(),
                p.size()
            );
            let mut p = p.shallow_clone();
            p.copy_(t);
        }
        Ok(())
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_matched_error_is_zero_for_a_perfect_prediction_in_any_query_order() {
        // target: 3 projectile slots (2 present) + gate, d = 2
        let target =
            Tensor::from_slice(&[1.0f32, 2.0, 3.0, 4.0, 0.0, 0.0, 9.0, 9.0]).view([1, 4, 2]);
        let mask = Tensor::from_slice(&[1.0f32, 1.0, 0.0, 1.0]).view([1, 4]);
        // queries in another order: q0 -> slot 1, q1 -> slot 2 (absent), q2 -> slot 0
        let pred = Tensor::from_slice(&[3.0f32, 4.0, 7.0, 7.0, 1.0, 2.0, 9.0, 9.0]).view([1, 4, 2]);
        let logits = Tensor::from_slice(&[5.0f32, -5.0, 5.0]).view([1, 3]);
        let (g, p, right, total) = matched_errors(&pred, &logits, &target, &mask);
        assert_eq!((g, p), (0.0, 0.0));
        assert_eq!((right, total), (3.0, 3.0), "presence right for every query");
        // a wrong gate and an absent query predicted present count
        let bad = Tensor::from_slice(&[3.0f32, 4.0, 7.0, 7.0, 1.0, 2.0, 8.0, 9.0]).view([1, 4, 2]);
        let logits = Tensor::from_slice(&[5.0f32, 5.0, 5.0]).view([1, 3]);
        let (g, p, right, _) = matched_errors(&bad, &logits, &target, &mask);
        assert_eq!((g, p, right), (1.0, 0.0, 2.0));
    }
}
