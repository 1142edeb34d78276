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
//!   gives exactly what an unbroken run gives. With `data.onpolicy_keep` > 0
//!   the on-policy windows of every round are aggregated instead (DAgger's
//!   aggregation, as phase 1's imitation does): a seeded reservoir of at most
//!   that many; each round's windows are saved in `onpolicy/` of the run
//!   folder and `--resume` replays them into the reservoir, so it stays exact.
//!
//! Evaluation (every `eval.every` rounds and at the end): the normalized MSE
//! (squared error / the variance of the true tokens, gate and projectile
//! tokens, projectiles matched as in the loss) on the held-out bag episodes,
//! and on `eval.episodes` fixed-seed episodes flown on the module's
//! predictions, with their success rate: the vision-only policy's score.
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
use visdyn_models::{
    images_from_hwc_u8, Checkpoint, Dynamics, DynamicsConfig, ObjectTokens, Ordering, PatchEncoder,
    PolicyInput,
};

use crate::agent::{Agent, Encoder};
use crate::config::{ConfigError, DebugConfig, EnvConfig, TrainConfig};
use crate::env_pool::{check_sim_config, EnvPool};
use crate::phase1::{iteration_seed, load_weights, pool_spec, speed_cap, RunOptions};
use crate::ppo::{optimizer_step, Adam};
use crate::run::{checkpoint_tmp, fmt_f, latest_checkpoint, publish_checkpoint, write_atomic, Csv};

/// The phase-2 config (TOML, `train/configs/phase2_*.toml`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Phase2Config {
    pub run: Phase2Run,
    /// The frozen phase-1 policy.
    pub policy: PolicySource,
    pub data: DataConfig,
    /// The simulator workers of the on-policy episodes.
    pub env: EnvConfig,
    #[serde(default)]
    pub dynamics: DynamicsSection,
    pub optim: OptimConfig,
    #[serde(default)]
    pub eval: Phase2Eval,
    #[serde(default)]
    pub debug: DebugConfig,
    /// The simulator's SimConfig of the on-policy episodes (empty: the phase-1
    /// run's own `sim` table).
    #[serde(default)]
    pub sim: toml::Table,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Phase2Run {
    /// Experiment name; the run folder is `runs/<name>` unless `--name` says otherwise.
    pub name: String,
    /// Seed of everything (torch per round: (seed, round); on-policy episodes per round).
    pub seed: u64,
    /// Rounds of (on-policy collection, updates).
    pub rounds: u64,
    /// libtorch intra-op threads.
    #[serde(default = "one_i32")]
    pub torch_threads: i32,
    /// A checkpoint every this many rounds (and at the end).
    #[serde(default = "one_u64")]
    pub checkpoint_every: u64,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PolicySource {
    /// A phase-1 checkpoint folder, or a phase-1 run folder (its latest checkpoint).
    pub checkpoint: PathBuf,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DataConfig {
    /// Bag folders (or .mcap files) recorded from phase-1 rollouts.
    #[serde(default)]
    pub bags: Vec<PathBuf>,
    /// Episodes with `seed % heldout_every == 0` are held out (0: none).
    #[serde(default = "five")]
    pub heldout_every: u64,
    /// The most offline training windows kept (a seeded reservoir sample).
    #[serde(default = "max_offline")]
    pub max_offline_windows: usize,
    /// The most held-out windows kept for evaluation.
    #[serde(default = "max_heldout")]
    pub max_heldout_windows: usize,
    /// On-policy env steps per round (all envs together), flown on the predictions.
    pub onpolicy_steps: usize,
    /// DAgger's aggregation for the on-policy windows: at most this many are kept
    /// across rounds (a seeded reservoir over every round's windows, each round's
    /// saved in the run folder's `onpolicy/` for `--resume`); 0 (default): each
    /// round trains on its own on-policy windows only.
    #[serde(default)]
    pub onpolicy_keep: usize,
    /// Photometric jitter of the training windows' images, strength `s` in
    /// [0, 1): per window one brightness gain and one contrast factor drawn from
    /// [1 - s, 1 + s] and a colour tint per channel from [1 - s/2, 1 + s/2], the
    /// same for the window's N frames (an episode's light does not flicker).
    /// Only the updates see it, never the flights or the held-out nMSE. Needs
    /// the frames stored as images (a patch encoder, the policy's or a trainable
    /// one; not DINOv2 features). 0 (default): off.
    #[serde(default)]
    pub photometric: f64,
}

/// The dynamics module: sizes (`image_dim`, `token_dim`, `p_max` come from the policy)
/// and which image encoder it reads.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DynamicsSection {
    /// N: the (image, action) pairs of a window.
    #[serde(default = "four")]
    pub history_frames: i64,
    #[serde(default = "sixty_four")]
    pub d_model: i64,
    #[serde(default = "two")]
    pub num_encoder_layers: i64,
    #[serde(default = "two")]
    pub num_decoder_layers: i64,
    #[serde(default = "four")]
    pub num_heads: i64,
    #[serde(default = "four")]
    pub mlp_ratio: i64,
    #[serde(default = "matched")]
    pub ordering: Ordering,
    #[serde(default = "one_f64")]
    pub presence_weight: f64,
    /// Weight of the gate token's error in the loss (the projectile queries' mean: 1).
    #[serde(default = "one_f64")]
    pub gate_weight: f64,
    /// Give the module a learned position embedding of its own for the image
    /// tokens (`DynamicsConfig::image_tokens` = the encoder's token count); off
    /// by default, as for the modules trained before it existed.
    #[serde(default)]
    pub patch_positions: bool,
    /// `policy`: the phase-1 policy's own (frozen) image encoder; `trainable`: a new
    /// patch encoder trained with the module (B3 has no image encoder of its own).
    #[serde(default = "policy_encoder")]
    pub encoder: String,
    /// Warm start: the trainable weights (`dynamics.*`, and `dynamics_encoder.*`
    /// when trainable) of this phase-2 checkpoint folder, or run folder (its
    /// latest), instead of a fresh init. Shapes must match; the optimizer starts
    /// fresh. Ignored on `--resume` (the run's own checkpoint wins).
    #[serde(default)]
    pub init: Option<PathBuf>,
    /// With `encoder = "trainable"`: start the module's patch encoder from this
    /// agent folder's `encoder.*` (a phase-1 checkpoint or a shipped agent, e.g.
    /// the full method's policy; the patch config must match) instead of a fresh
    /// init; it trains on from there. Ignored on `--resume`, and overridden by
    /// `init`.
    #[serde(default)]
    pub encoder_init: Option<PathBuf>,
}

impl Default for DynamicsSection {
    fn default() -> Self {
        toml::from_str("").expect("defaults")
    }
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct OptimConfig {
    /// Adam learning rate.
    pub learning_rate: f64,
    /// Windows per update.
    pub batch_size: usize,
    /// Updates per round.
    pub updates_per_round: usize,
    /// Gradient norm clip.
    #[serde(default = "one_f64")]
    pub max_grad_norm: f64,
    #[serde(default = "adam_eps")]
    pub adam_eps: f64,
    /// Anneal the learning rate linearly over the rounds, from `learning_rate`
    /// at round 1 to a tenth of it at `run.rounds` (a function of the round, so
    /// `--resume` keeps it; `--rounds` on resume stretches what is left).
    #[serde(default)]
    pub anneal_lr: bool,
}

impl OptimConfig {
    /// The learning rate of `round` (1-based) of a run of `rounds`.
    pub fn learning_rate_at(&self, round: u64, rounds: u64) -> f64 {
        if !self.anneal_lr || rounds <= 1 {
            return self.learning_rate;
        }
        let frac = (round.saturating_sub(1)) as f64 / (rounds - 1) as f64;
        self.learning_rate * (1.0 - 0.9 * frac.min(1.0))
    }
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Phase2Eval {
    /// Evaluate every this many rounds (0: only at the end).
    pub every: u64,
    /// Episodes flown on the predictions (seeds seed, seed + 1, ...).
    pub episodes: u64,
    /// First evaluation seed (away from the training seeds).
    pub seed: u64,
}

impl Default for Phase2Eval {
    fn default() -> Self {
        Self {
            every: 5,
            episodes: 10,
            seed: 2_000_000,
        }
    }
}

fn one_i32() -> i32 {
    1
}
fn one_u64() -> u64 {
    1
}
fn one_f64() -> f64 {
    1.0
}
fn two() -> i64 {
    2
}
fn four() -> i64 {
    4
}
fn five() -> u64 {
    5
}
fn sixty_four() -> i64 {
    64
}
fn max_offline() -> usize {
    20_000
}
fn max_heldout() -> usize {
    2_000
}
fn matched() -> Ordering {
    Ordering::Matched
}
fn policy_encoder() -> String {
    "policy".into()
}
fn adam_eps() -> f64 {
    1e-8
}

fn err(key: &str, message: impl Into<String>) -> ConfigError {
    ConfigError {
        key: key.into(),
        message: message.into(),
    }
}

impl Phase2Config {
    /// Parses TOML (unknown keys are errors naming the key) and validates.
    pub fn from_toml(text: &str, origin: &str) -> anyhow::Result<Self> {
        crate::config::parse_toml(text, origin, Self::validate)
    }

    pub fn load(path: &Path) -> anyhow::Result<Self> {
        crate::config::load_toml(path, Self::validate)
    }

    pub fn to_toml(&self) -> String {
        toml::to_string_pretty(self).expect("a Phase2Config serializes")
    }

    /// Checks the values whose range is wrong; the error names the key.
    pub fn validate(&self) -> Result<(), ConfigError> {
        let r = &self.run;
        if r.name.is_empty() || r.name.contains('/') {
            return Err(err("run.name", "must be a non-empty name without '/'"));
        }
        if r.rounds < 1 {
            return Err(err("run.rounds", "must be >= 1"));
        }
        if r.torch_threads < 1 {
            return Err(err("run.torch_threads", "must be >= 1"));
        }
        if r.checkpoint_every < 1 {
            return Err(err("run.checkpoint_every", "must be >= 1"));
        }
        if !self.policy.checkpoint.exists() {
            return Err(err(
                "policy.checkpoint",
                format!("{} does not exist", self.policy.checkpoint.display()),
            ));
        }
        for (i, b) in self.data.bags.iter().enumerate() {
            if !b.exists() {
                return Err(err(
                    &format!("data.bags[{i}]"),
                    format!("{} does not exist", b.display()),
                ));
            }
        }
        if self.data.onpolicy_keep > 0 && self.data.onpolicy_steps == 0 {
            return Err(err(
                "data.onpolicy_keep",
                "keeps on-policy windows across rounds: needs data.onpolicy_steps > 0",
            ));
        }
        if !(self.data.photometric.is_finite() && (0.0..1.0).contains(&self.data.photometric)) {
            return Err(err(
                "data.photometric",
                format!(
                    "{} is not a jitter strength in [0, 1)",
                    self.data.photometric
                ),
            ));
        }
        if self.data.onpolicy_steps == 0 && self.data.bags.is_empty() {
            return Err(err(
                "data",
                "no data: give bags, or onpolicy_steps > 0, or both",
            ));
        }
        if self.env.num_envs < 1 {
            return Err(err("env.num_envs", "must be >= 1"));
        }
        let o = &self.optim;
        for (k, v) in [
            ("optim.learning_rate", o.learning_rate),
            ("optim.max_grad_norm", o.max_grad_norm),
            ("optim.adam_eps", o.adam_eps),
        ] {
            if !(v.is_finite() && v > 0.0) {
                return Err(err(k, format!("must be finite and > 0, got {v}")));
            }
        }
        if o.batch_size < 1 {
            return Err(err("optim.batch_size", "must be >= 1"));
        }
        if o.updates_per_round < 1 {
            return Err(err("optim.updates_per_round", "must be >= 1"));
        }
        if let Some(init) = &self.dynamics.init {
            if !init.exists() {
                return Err(err(
                    "dynamics.init",
                    format!("{} does not exist", init.display()),
                ));
            }
        }
        if let Some(dir) = &self.dynamics.encoder_init {
            if self.dynamics.encoder != "trainable" {
                return Err(err(
                    "dynamics.encoder_init",
                    format!(
                        "needs dynamics.encoder = \"trainable\", got {:?}",
                        self.dynamics.encoder
                    ),
                ));
            }
            if !dir.join("encoder.safetensors").exists() {
                return Err(err(
                    "dynamics.encoder_init",
                    format!("{} holds no encoder.safetensors", dir.display()),
                ));
            }
        }
        if !["policy", "trainable"].contains(&self.dynamics.encoder.as_str()) {
            return Err(err(
                "dynamics.encoder",
                format!(
                    "must be \"policy\" or \"trainable\", got {:?}",
                    self.dynamics.encoder
                ),
            ));
        }
        // the module's own checks (heads divide d_model, ...), named as config keys
        let probe = DynamicsConfig {
            history_frames: self.dynamics.history_frames,
            image_dim: 1,
            d_model: self.dynamics.d_model,
            num_encoder_layers: self.dynamics.num_encoder_layers,
            num_decoder_layers: self.dynamics.num_decoder_layers,
            num_heads: self.dynamics.num_heads,
            mlp_ratio: self.dynamics.mlp_ratio,
            action_dim: 3,
            p_max: 3,
            token_dim: 1,
            ordering: self.dynamics.ordering,
            presence_weight: self.dynamics.presence_weight,
            gate_weight: self.dynamics.gate_weight,
            image_tokens: 0,
        };
        probe.validate().map_err(|e| err(&e.field, e.message))?;
        Ok(())
    }
}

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

const WINDOW_FIELDS: [&str; 5] = ["frames", "actions", "valid", "rows", "mask"];

impl Windows {
    fn shallow_clone(&self) -> Windows {
        Windows {
            frames: self.frames.shallow_clone(),
            actions: self.actions.shallow_clone(),
            valid: self.valid.shallow_clone(),
            rows: self.rows.shallow_clone(),
            mask: self.mask.shallow_clone(),
        }
    }

    fn fields(&self) -> [&Tensor; 5] {
        [
            &self.frames,
            &self.actions,
            &self.valid,
            &self.rows,
            &self.mask,
        ]
    }

    fn save(&self, path: &Path) -> anyhow::Result<()> {
        let tmp = path.with_extension("tmp-write");
        let named: Vec<(&str, &Tensor)> =
            WINDOW_FIELDS.iter().copied().zip(self.fields()).collect();
        Tensor::write_safetensors(&named, &tmp)?;
        std::fs::File::open(&tmp)?.sync_all()?;
        std::fs::rename(&tmp, path)?;
        Ok(())
    }

    fn load(path: &Path) -> anyhow::Result<Windows> {
        let mut map: std::collections::HashMap<String, Tensor> = Tensor::read_safetensors(path)
            .with_context(|| format!("{}: on-policy windows", path.display()))?
            .into_iter()
            .collect();
        let mut take = |k: &str| {
            map.remove(k)
                .with_context(|| format!("{}: no tensor {k}", path.display()))
        };
        Ok(Windows {
            frames: take("frames")?,
            actions: take("actions")?,
            valid: take("valid")?,
            rows: take("rows")?,
            mask: take("mask")?,
        })
    }
}

/// `data.photometric`: rgb8 windows `(b, N, h, w, 3)` with one random
/// brightness gain, contrast factor (about the window's mean) and per-channel
/// tint per window, the same for its N frames; frames that are not real
/// (`valid` 0, the padding before an episode's first) stay zero. Draws from
/// libtorch's generator, which each round seeds, so runs and resumes repeat.
fn photometric_jitter(frames: &Tensor, valid: &Tensor, strength: f64) -> Tensor {
    let b = frames.size()[0];
    let opts = (Kind::Float, frames.device());
    let factor = |channels: i64, spread: f64| {
        Tensor::rand([b, 1, 1, 1, channels], opts) * (2.0 * spread) + (1.0 - spread)
    };
    let (gain, contrast, tint) = (
        factor(1, strength),
        factor(1, strength),
        factor(3, strength / 2.0),
    );
    let x = frames.to_kind(Kind::Float);
    let real = valid.to_kind(Kind::Float).reshape([b, -1, 1, 1, 1]);
    let n = (real.sum_dim_intlist([1i64].as_slice(), true, Kind::Float)
        * (frames.size()[2] * frames.size()[3] * 3) as f64)
        .clamp_min(1.0);
    let mean = (&x * &real).sum_dim_intlist([1i64, 2, 3, 4].as_slice(), true, Kind::Float) / n;
    let y = ((&x - &mean) * contrast + &mean) * gain * tint * real;
    y.clamp(0.0, 255.0).round().to_kind(Kind::Uint8)
}

/// The on-policy windows kept across rounds (`data.onpolicy_keep`): a
/// reservoir sample of every window flown so far, each kept with equal
/// probability, decided by a seeded generator in the windows' order, so that
/// replaying the saved rounds rebuilds it exactly.
struct OnPolicyReservoir {
    keep: usize,
    seen: u64,
    rng: SplitMix64,
    data: Option<Windows>,
}

impl OnPolicyReservoir {
    fn new(keep: usize, seed: u64) -> Self {
        Self {
            keep,
            seen: 0,
            rng: SplitMix64(seed ^ 0x0A66_0E6A_7E00_0001),
            data: None,
        }
    }

    fn len(&self) -> i64 {
        self.data.as_ref().map_or(0, Windows::len)
    }

    /// Offers a round's windows, one after the other.
    fn add(&mut self, w: &Windows) {
        let mut len = self.len() as usize;
        let mut append = Vec::new();
        let mut replace = std::collections::BTreeMap::new(); // slot -> window (last wins)
        for i in 0..w.len() {
            self.seen += 1;
            if len < self.keep {
                append.push(i);
                len += 1;
            } else {
                let k = (self.rng.next() % self.seen) as usize;
                if k < self.keep {
                    replace.insert(k as i64, i);
                }
            }
        }
        if !append.is_empty() {
            let new = w.select(&Tensor::from_slice(&append));
            self.data = match self.data.take() {
                None => Some(new),
                Some(old) => Windows::cat(&[&old, &new]),
            };
        }
        if !replace.is_empty() {
            let slots: Vec<i64> = replace.keys().copied().collect();
            let src: Vec<i64> = replace.values().copied().collect();
            let (slots, src) = (Tensor::from_slice(&slots), Tensor::from_slice(&src));
            let new = w.select(&src);
            let d = self.data.as_mut().expect("a full reservoir has data");
            for (dst, from) in [
                (&mut d.frames, &new.frames),
                (&mut d.actions, &new.actions),
                (&mut d.valid, &new.valid),
                (&mut d.rows, &new.rows),
                (&mut d.mask, &new.mask),
            ] {
                let _ = dst.index_copy_(0, &slots, from);
            }
        }
    }
}

fn onpolicy_path(run_dir: &Path, round: u64) -> PathBuf {
    run_dir
        .join("onpolicy")
        .join(format!("round-{round:06}.safetensors"))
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

/// Per-env window of the last N (frame rep, previous action).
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
}

fn to_vec_f32(t: &Tensor) -> Vec<f32> {
    let t = t.to_kind(Kind::Float).contiguous().view(-1);
    Vec::<f32>::try_from(&t).expect("float tensor")
}

/// The policy's mean action with the module's predicted tokens (no gradients).
fn act_on_predictions(
    model: &Model<'_>,
    w: &Windows,
    obs_image: &Tensor,
    prev: &Tensor,
    cap: f64,
) -> Tensor {
    tch::no_grad(|| {
        let out = model.forward(w);
        let agent = model.agent;
        let img = agent
            .frame_rep(obs_image)
            .map(|r| agent.image_tokens(&r.unsqueeze(1)));
        let input = PolicyInput {
            prev_action: prev,
            image_tokens: img.as_ref(),
            objects: Some(ObjectTokens::Predicted {
                tokens: &out.tokens,
                mask: &out.mask,
            }),
        };
        agent
            .policy
            .model
            .forward_unchecked(&input)
            .mean
            .clamp(-cap, cap)
    })
}

/// Flies `steps` env steps (or `episodes` whole episodes when `episodes` is set,
/// seeds `first_seed..`) on the module's predictions; returns the labelled windows.
fn fly(
    model: &Model<'_>,
    pool: &mut EnvPool,
    n_frames: usize,
    cap: f64,
    first_seed: u64,
    budget: Budget,
) -> anyhow::Result<(Windows, FlightStats)> {
    let n = pool.num_envs();
    let mut out = WindowsBuilder::default();
    let mut stats = FlightStats::default();
    let mut active = vec![true; n];
    let mut next_seed = first_seed;
    let obs0 = match budget {
        Budget::Steps(_) => pool.reset(first_seed)?,
        Budget::Episodes(k) => {
            for (i, a) in active.iter_mut().enumerate() {
                *a = (i as u64) < k;
                if *a {
                    pool.reset_one(i, next_seed)?;
                    next_seed += 1;
                }
            }
            pool.observations()
        }
    };
    let mut obs = obs0;
    let mut windows: Vec<EnvWindow> = (0..n)
        .map(|_| EnvWindow {
            frames: VecDeque::new(),
        })
        .collect();
    let mut steps = 0usize;
    loop {
        if let Budget::Steps(s) = budget {
            if steps >= s {
                break;
            }
        }
        if !active.iter().any(|&a| a) {
            break;
        }
        let reps = tch::no_grad(|| model.frame_rep(&obs.image));
        let prev = to_vec_f32(&obs.prev_action);
        let mut batch = WindowsBuilder::default();
        for i in 0..n {
            windows[i].push(
                reps.get(i as i64),
                [prev[3 * i], prev[3 * i + 1], prev[3 * i + 2]],
                n_frames,
            );
            let (f, a, v) = windows[i].tensors(n_frames);
            let rows = obs.privileged.get(i as i64).view([-1, 9]);
            batch.push(f, a, v, rows, obs.mask.get(i as i64));
        }
        let batch = batch.build();
        let actions = act_on_predictions(model, &batch, &obs.image, &obs.prev_action, cap);
        for (i, _) in active.iter().enumerate().filter(|(_, &a)| a) {
            {
                let idx = Tensor::from_slice(&[i as i64]);
                let one = batch.select(&idx);
                out.push(
                    one.frames.squeeze_dim(0),
                    one.actions.squeeze_dim(0),
                    one.valid.squeeze_dim(0),
                    one.rows.squeeze_dim(0),
                    one.mask.squeeze_dim(0),
                );
            }
        }
        let a = to_vec_f32(&actions);
        let sent: Vec<[f32; 3]> = a.chunks(3).map(|c| [c[0], c[1], c[2]]).collect();
        match budget {
            Budget::Steps(_) => {
                let res = pool.step(&sent)?;
                steps += n;
                for e in &res.episodes {
                    stats.episodes += 1;
                    stats.successes += u64::from(e.outcome == "success");
                    stats.gates_passed += e.gates_passed as u64;
                    stats.hits += e.hits as u64;
                    windows[e.env_index].frames.clear();
                }
                obs = res.obs;
            }
            Budget::Episodes(k) => {
                let res = pool.step_active(&active, &sent)?;
                for (i, r) in res.into_iter().enumerate() {
                    if let Some((_, _, _, Some(e))) = r {
                        stats.episodes += 1;
                        stats.successes += u64::from(e.outcome == "success");
                        stats.gates_passed += e.gates_passed as u64;
                        stats.hits += e.hits as u64;
                        windows[i].frames.clear();
                        if next_seed < first_seed + k {
                            pool.reset_one(i, next_seed)?;
                            next_seed += 1;
                        } else {
                            active[i] = false;
                        }
                    }
                }
                obs = pool.observations();
            }
        }
    }
    Ok((out.build(), stats))
}

#[derive(Debug, Clone, Copy)]
enum Budget {
    Steps(usize),
    Episodes(u64),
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
    let cap = f64::from(speed_cap(&p1));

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
    let encoder = match cfg.dynamics.encoder.as_str() {
        "policy" => {
            anyhow::ensure!(
                !matches!(agent.encoder, Encoder::None),
                "dynamics.encoder = \"policy\": the {} policy has no image encoder; use \"trainable\"",
                pc.variant.name()
            );
            anyhow::ensure!(
                cfg.data.photometric == 0.0 || matches!(agent.encoder, Encoder::Patch(_)),
                "data.photometric jitters images: the policy's encoder stores DINOv2 features, \
                 not images (use dynamics.encoder = \"trainable\", or photometric = 0)"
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
    let image_dim = match &encoder {
        DynEncoder::Policy => pc.image_dim,
        DynEncoder::Trainable(e) => e.model.config().dim,
    };
    let image_tokens = match (&encoder, &agent.encoder) {
        _ if !cfg.dynamics.patch_positions => 0,
        (DynEncoder::Trainable(e), _) => e.model.config().num_tokens(),
        (DynEncoder::Policy, Encoder::Patch(e)) => e.model.config().num_tokens(),
        (DynEncoder::Policy, Encoder::Dinov2 { model, .. }) => model.config().num_tokens(),
        (DynEncoder::Policy, Encoder::None) => unreachable!("refused above"),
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
        gate_weight: cfg.dynamics.gate_weight,
        image_tokens,
    };
    let model = Model {
        agent: &agent,
        encoder,
        dynamics: Checkpoint::<Dynamics>::new(&dcfg, Device::Cpu)?,
    };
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
    if opts.resume {
        let ck = latest_checkpoint(run_dir)?
            .with_context(|| format!("--resume {}: no checkpoint yet", run_dir.display()))?;
        let state: Phase2State = serde_json::from_slice(&std::fs::read(ck.join("state.json"))?)
            .with_context(|| format!("{}/state.json", ck.display()))?;
        anyhow::ensure!(
            state.format == STATE_FORMAT && state.version == 1,
            "{}: not a visdyn-train phase-2 checkpoint v1",
            ck.display()
        );
        load_params(&named, &ck.join("trainable.safetensors"))?;
        adam.load_moments(&named, &ck.join("optimizer.safetensors"))?;
        adam.step = state.adam_step;
        round0 = state.round;
        updates = state.updates;
        env_steps = state.env_steps;
        wall_before = state.wall_s;
        for (name, len) in &state.csv_bytes {
            Csv::truncate(&run_dir.join(name), *len)?;
        }
    } else {
        anyhow::ensure!(
            latest_checkpoint(run_dir)?.is_none(),
            "{} already holds a run; use --resume or another --name",
            run_dir.display()
        );
        if let Some(init) = &cfg.dynamics.init {
            let ck = match latest_checkpoint(init)? {
                Some(ck) => ck,
                None => init.clone(),
            };
            init_params(&named, &ck)
                .with_context(|| format!("dynamics.init = {}", init.display()))?;
        }
        std::fs::create_dir_all(run_dir.join("checkpoints"))?;
        for f in ["metrics.csv", "eval.csv"] {
            let _ = std::fs::remove_file(run_dir.join(f));
        }
        write_atomic(&run_dir.join("config.toml"), cfg.to_toml().as_bytes())?;
    }
    let mut metrics = Csv::open(&run_dir.join("metrics.csv"), &METRICS_COLUMNS)?;
    let mut eval_csv = Csv::open(&run_dir.join("eval.csv"), &EVAL_COLUMNS)?;
    // ---- on-policy windows kept across rounds: replay the saved rounds -------
    let mut reservoir = (cfg.data.onpolicy_keep > 0)
        .then(|| OnPolicyReservoir::new(cfg.data.onpolicy_keep, cfg.run.seed));
    if let Some(res) = reservoir.as_mut() {
        std::fs::create_dir_all(run_dir.join("onpolicy"))?;
        for r in 1..=round0 {
            res.add(&Windows::load(&onpolicy_path(run_dir, r)).with_context(|| {
                format!("--resume: the on-policy windows of round {r} (data.onpolicy_keep)")
            })?);
        }
    }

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

    let bar = if opts.progress {
        let b = indicatif::ProgressBar::new(cfg.run.rounds);
        b.set_style(
            indicatif::ProgressStyle::with_template(
                "{elapsed_precise} [{bar:30}] round {pos}/{len} {msg} ETA {eta}",
            )
            .expect("template")
            .progress_chars("=> "),
        );
        b.set_position(round0);
        b
    } else {
        indicatif::ProgressBar::hidden()
    };
    let start = Instant::now();
    let mut summary = Phase2Summary {
        rounds: round0,
        last_eval: None,
        stopped_early: false,
        wall_s: 0.0,
    };
    let batch = cfg.optim.batch_size as i64;

    for round in (round0 + 1)..=cfg.run.rounds {
        tch::manual_seed(iteration_seed(cfg.run.seed, round));
        let round_start = Instant::now();
        // ---- on-policy windows: fly on the module's own predictions ---------
        let (onpolicy, flight) = match (&mut pool, cfg.data.onpolicy_steps) {
            (Some(pool), s) if s > 0 => {
                let first_seed = cfg.run.seed.wrapping_add(round.wrapping_mul(1_000_003));
                fly(&model, pool, n_frames, cap, first_seed, Budget::Steps(s))?
            }
            _ => (WindowsBuilder::default().build(), FlightStats::default()),
        };
        env_steps += cfg.data.onpolicy_steps as u64;
        let collect_s = round_start.elapsed().as_secs_f64();
        let onpolicy = match reservoir.as_mut() {
            Some(res) => {
                onpolicy.save(&onpolicy_path(run_dir, round))?;
                res.add(&onpolicy);
                res.data
                    .as_ref()
                    .map(Windows::shallow_clone)
                    .unwrap_or_else(|| WindowsBuilder::default().build())
            }
            None => onpolicy,
        };
        let data = Windows::cat(&[&offline, &onpolicy]).context("no training windows")?;
        // ---- updates -------------------------------------------------------
        let lr = cfg.optim.learning_rate_at(round, cfg.run.rounds);
        let mut loss_sum = 0.0;
        let mut grad_sum = 0.0;
        for u in 0..cfg.optim.updates_per_round {
            let idx = Tensor::randint(
                data.len(),
                [batch.min(data.len())],
                (Kind::Int64, Device::Cpu),
            );
            let mut w = data.select(&idx);
            if cfg.data.photometric > 0.0 {
                w.frames = photometric_jitter(&w.frames, &w.valid, cfg.data.photometric);
            }
            let out = model.forward(&w);
            let target = model.target_tokens(&w.rows);
            let mut loss = model.dynamics.model.loss(&out, &target, &w.mask)?;
            if cfg.debug.inject_nan_at_iteration == Some(round) && u == 0 {
                loss *= f64::NAN;
            }
            let value = loss.double_value(&[]);
            if !value.is_finite() {
                anyhow::bail!(
                    "non-finite dynamics loss ({value}) at round {round}, update {u}; the run \
                     stopped before this update, the last checkpoint in {} is kept",
                    run_dir.join("checkpoints").display()
                );
            }
            grad_sum += optimizer_step(&params, &mut adam, &loss, cfg.optim.max_grad_norm, lr);
            loss_sum += value;
            updates += 1;
        }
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
            let bags = nmse(&model, &heldout, batch);
            let (eps_nmse, stats) = match (&mut pool, cfg.eval.episodes) {
                (Some(pool), k) if k > 0 => {
                    let (w, s) = fly(
                        &model,
                        pool,
                        n_frames,
                        cap,
                        cfg.eval.seed,
                        Budget::Episodes(k),
                    )?;
                    (nmse(&model, &w, batch), s)
                }
                _ => (None, FlightStats::default()),
            };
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
    if let Encoder::Patch(e) = &model.agent.encoder {
        e.save(&tmp.join("encoder"))?;
    }
    model.dynamics.save(&tmp.join("dynamics"))?;
    match &model.encoder {
        DynEncoder::Trainable(e) => e.save(&tmp.join("dynamics_encoder"))?,
        DynEncoder::Policy => {
            if let Encoder::Patch(e) = &model.agent.encoder {
                e.save(&tmp.join("dynamics_encoder"))?;
            }
        }
    }
    let trainable: Vec<(String, Tensor)> = named
        .iter()
        .map(|(k, t)| (k.clone(), t.shallow_clone()))
        .collect();
    Tensor::write_safetensors(&trainable, tmp.join("trainable.safetensors"))?;
    adam.write_moments(named, &tmp.join("optimizer.safetensors"))?;
    std::fs::write(tmp.join("state.json"), serde_json::to_vec_pretty(state)?)?;
    std::fs::write(tmp.join("config.toml"), cfg.to_toml())?;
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
    fn photometric_jitter_is_one_transform_per_window_and_keeps_padding_black() {
        tch::manual_seed(0);
        // 3 windows of 3 frames 4x4; window k's frames are all the same image,
        // the first frame of window 2 is padding
        let img = (Tensor::arange(48, (Kind::Float, Device::Cpu)) * 5.0).reshape([1, 1, 4, 4, 3]);
        let frames = img.repeat([3, 3, 1, 1, 1]).to_kind(Kind::Uint8);
        let valid = Tensor::from_slice(&[1i64, 1, 1, 1, 1, 1, 0, 1, 1]).reshape([3, 3]);
        let frames = &frames * valid.reshape([3, 3, 1, 1, 1]).to_kind(Kind::Uint8);

        // strength 0: the images as they were
        assert!(photometric_jitter(&frames, &valid, 0.0).equal(&frames));

        let out = photometric_jitter(&frames, &valid, 0.5);
        assert_eq!(out.size(), frames.size());
        assert_eq!(out.kind(), Kind::Uint8);
        // within a window, every real frame gets the same transform
        for k in 0..3 {
            let w = out.get(k);
            assert!(w.get(1).equal(&w.get(2)), "window {k}'s frames differ");
        }
        assert!(out.get(0).get(0).equal(&out.get(0).get(1)));
        // the padding frame stays black; the real frames moved
        assert_eq!(out.get(2).get(0).abs().sum(Kind::Int64).int64_value(&[]), 0);
        for k in 0..3 {
            assert!(
                !out.get(k).get(1).equal(&frames.get(k).get(1)),
                "window {k} unchanged"
            );
        }
        // windows get different draws (the same image, other pixels)
        assert!(!out.get(0).get(1).equal(&out.get(1).get(1)));
        // and the draws repeat under the same seed
        tch::manual_seed(0);
        let _ = photometric_jitter(&frames, &valid, 0.0);
        assert!(photometric_jitter(&frames, &valid, 0.5).equal(&out));
    }

    /// Windows whose every field carries the window's number `i`.
    fn numbered(range: std::ops::Range<i64>) -> Windows {
        let ids = Tensor::arange_start(range.start, range.end, (Kind::Float, Device::Cpu));
        let n = range.end - range.start;
        Windows {
            frames: ids.view([n, 1, 1]).repeat([1, 2, 3]),
            actions: ids.view([n, 1, 1]).repeat([1, 2, 3]),
            valid: ids.view([n, 1]).repeat([1, 2]),
            rows: ids.view([n, 1, 1]).repeat([1, 2, 9]),
            mask: ids.view([n, 1]).repeat([1, 2]),
        }
    }

    #[test]
    fn the_onpolicy_reservoir_is_algorithm_r_in_the_windows_order_across_batches() {
        // the reference: one window at a time, the same generator
        let (keep, seed) = (5usize, 7u64);
        let mut rng = OnPolicyReservoir::new(keep, seed).rng;
        let mut slots: Vec<i64> = Vec::new();
        for (seen, i) in (0..40i64).enumerate() {
            if slots.len() < keep {
                slots.push(i);
            } else {
                let k = (rng.next() % (seen as u64 + 1)) as usize;
                if k < keep {
                    slots[k] = i;
                }
            }
        }
        // batches of uneven size, one filling the reservoir part way through
        let mut res = OnPolicyReservoir::new(keep, seed);
        for r in [0..3, 3..11, 11..12, 12..40] {
            res.add(&numbered(r));
        }
        let d = res.data.as_ref().unwrap();
        assert_eq!(res.seen, 40);
        for (name, t) in WINDOW_FIELDS.iter().zip(d.fields()) {
            let first = t.reshape([keep as i64, -1]).select(1, 0);
            assert_eq!(
                Vec::<f32>::try_from(&first).unwrap(),
                slots.iter().map(|&i| i as f32).collect::<Vec<_>>(),
                "{name}"
            );
            // every element of a window is that window's
            let flat = t.reshape([keep as i64, -1]);
            assert!(
                bool::try_from(flat.eq_tensor(&first.unsqueeze(1)).all()).unwrap(),
                "{name}"
            );
        }
        assert!(
            slots.iter().any(|&i| i >= 12),
            "the reservoir took later windows too"
        );
    }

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

    #[test]
    fn the_committed_phase2_configs_have_only_known_keys() {
        // (their paths exist once phase 1 and the rollouts are done, so parse only)
        let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("configs");
        for name in [
            "phase2_vision.toml",
            "phase2_vision_ft.toml",
            "phase2_vision_heading.toml",
            "phase2_b3.toml",
            "phase2_reduced.toml",
        ] {
            let text = std::fs::read_to_string(dir.join(name)).unwrap();
            let cfg: Phase2Config = toml::from_str(&text).unwrap_or_else(|e| panic!("{name}: {e}"));
            assert!(!cfg.data.bags.is_empty(), "{name}: trains from bags");
        }
    }

    #[test]
    fn a_config_with_an_unknown_key_or_an_impossible_value_names_the_key() {
        let dir = std::env::temp_dir();
        let base = format!(
            "[run]\nname = \"x\"\nseed = 1\nrounds = 2\n[policy]\ncheckpoint = \"{}\"\n\
             [data]\nonpolicy_steps = 10\n[env]\nnum_envs = 1\n\
             [optim]\nlearning_rate = 0.001\nbatch_size = 4\nupdates_per_round = 1\n",
            dir.display()
        );
        Phase2Config::from_toml(&base, "t").unwrap();
        let e = Phase2Config::from_toml(&format!("{base}colour = 1\n"), "t").unwrap_err();
        assert!(e.to_string().contains("colour"), "{e}");
        let e =
            Phase2Config::from_toml(&base.replace("rounds = 2", "rounds = 0"), "t").unwrap_err();
        assert!(e.to_string().contains("run.rounds"), "{e}");
        let e = Phase2Config::from_toml(&format!("{base}[dynamics]\nnum_heads = 5\n"), "t")
            .unwrap_err();
        assert!(e.to_string().contains("num_heads"), "{e}");
        let e = Phase2Config::from_toml(&format!("{base}[dynamics]\nencoder = \"dino\"\n"), "t")
            .unwrap_err();
        assert!(e.to_string().contains("dynamics.encoder"), "{e}");
        let e = Phase2Config::from_toml(
            &base.replace(&dir.display().to_string(), "/nonexistent/ck"),
            "t",
        )
        .unwrap_err();
        assert!(e.to_string().contains("policy.checkpoint"), "{e}");
        let e = Phase2Config::from_toml(
            &format!("{base}[dynamics]\ninit = \"/nonexistent/run\"\n"),
            "t",
        )
        .unwrap_err();
        assert!(e.to_string().contains("dynamics.init"), "{e}");
        // encoder_init: only for a trainable encoder, and the folder must hold one
        let e = Phase2Config::from_toml(
            &format!("{base}[dynamics]\nencoder_init = \"{}\"\n", dir.display()),
            "t",
        )
        .unwrap_err();
        assert!(e.to_string().contains("dynamics.encoder_init"), "{e}");
        let e = Phase2Config::from_toml(
            &format!("{base}[dynamics]\nencoder = \"trainable\"\nencoder_init = \"/nonexistent/agent\"\n"),
            "t",
        )
        .unwrap_err();
        assert!(e.to_string().contains("encoder.safetensors"), "{e}");
        let e = Phase2Config::from_toml(&format!("{base}anneal_lr = \"yes\"\n"), "t").unwrap_err();
        assert!(e.to_string().contains("anneal_lr"), "{e}");
    }
}
