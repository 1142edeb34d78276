//! The typed training configs (TOML, `train/configs/*.toml`), both phases:
//! [`TrainConfig`] (phase 1, `phase1_*.toml`, `smoke.toml`, `bench_ppo.toml`) and
//! [`Phase2Config`] (`phase2_*.toml`); they share [`EnvConfig`], [`DebugConfig`]
//! and the `sim` table.
//!
//! Every table rejects unknown keys (`deny_unknown_fields`) and `validate`
//! checks the values; both errors name the key (`ppo.clip_coef: must be > 0, got -1`).
//! The `sim` table is the simulator's `SimConfig` as plain data; the workers' own
//! `SimConfig.from_dict` validates it before any work starts
//! ([`crate::env_pool::check_sim_config`]). The full config is written into the
//! run folder (`config.toml`) and beside every checkpoint.
//!
//! Options whose experiment is over ([`RETIRED_PHASE1`], [`RETIRED_PHASE2`])
//! are gone; configs written while they existed (run folders,
//! `models/shipped/**`) still parse where they hold the option's neutral value,
//! and any other value is an error naming the key.

use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};
use visdyn_models::{
    CommandFrame, Dinov2Config, DynamicsConfig, Ordering, PatchEncoderConfig, PolicyConfig,
    PolicyVariant,
};

/// Phase 1: PPO (with an optional DAgger warm start) of the policy and its encoders.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TrainConfig {
    /// Name, seed, budget, threads, checkpoints.
    pub run: RunConfig,
    /// The simulator workers.
    pub env: EnvConfig,
    /// PPO's hyperparameters.
    pub ppo: PpoConfig,
    /// The policy variant, its sizes and its image encoder.
    pub model: ModelConfig,
    /// Periodic deterministic evaluation flights ([`crate::rollout`]).
    #[serde(default)]
    pub eval: EvalConfig,
    /// The DAgger warm start before PPO.
    #[serde(default)]
    pub imitation: ImitationConfig,
    /// PPO fine-tuning of a pre-trained (imitation) policy: value warm-up,
    /// regulariser to the policy PPO starts from, actor learning-rate warm-up.
    #[serde(default)]
    pub finetune: FinetuneConfig,
    /// Test hooks.
    #[serde(default)]
    pub debug: DebugConfig,
    /// The simulator's SimConfig (bridge_py/visdyn_bridge/sim/config.py) as a table.
    #[serde(default = "empty_table")]
    pub sim: toml::Table,
}

fn empty_table() -> toml::Table {
    toml::Table::new()
}

/// The run: name, seed, budget, threads, checkpoint cadence.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RunConfig {
    /// Experiment name; the run folder is `runs/<name>` unless `--name` says otherwise.
    pub name: String,
    /// Seed of everything: torch (per iteration: seed, iteration), env i gets seed + i.
    pub seed: u64,
    /// Total env steps (all envs together); the run has total_steps / (num_envs * num_steps) iterations.
    pub total_steps: u64,
    /// libtorch intra-op threads (`tch::set_num_threads`); results are exact for a fixed value.
    #[serde(default = "one")]
    pub torch_threads: i32,
    /// libtorch threads for the PPO update only (the sim workers are idle then);
    /// default: torch_threads. Exact for fixed values too.
    #[serde(default)]
    pub update_threads: Option<i32>,
    /// Write a checkpoint every this many iterations (and at the end).
    #[serde(default = "ten")]
    pub checkpoint_every: u64,
}

/// The simulator workers.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EnvConfig {
    /// Parallel envs (worker processes).
    pub num_envs: usize,
    /// Python interpreter for the workers; empty: `$VIRTUAL_ENV/bin/python`.
    #[serde(default)]
    pub python: String,
    /// Longest wait for one worker step, seconds (a stuck worker is an error, not a hang).
    #[serde(default = "step_timeout")]
    pub step_timeout_s: f64,
    /// Pin worker i to CPU i when there are enough CPUs.
    #[serde(default)]
    pub pin_workers: bool,
    /// Per-episode condition presets (domain randomization): names of
    /// `visdyn_bridge.sim.conditions` presets; empty: the sim config's own conditions.
    #[serde(default)]
    pub conditions: Vec<String>,
    /// Weights of `conditions` (same length; empty: equal weights).
    #[serde(default)]
    pub condition_weights: Vec<f64>,
    /// Multiply rewards by this before PPO (the logged returns are unscaled).
    #[serde(default = "one_f")]
    pub reward_scale: f64,
    /// Fly the training envs' targets through `cmd_vel_node`'s safety layer
    /// (speed clamp, acceleration limit), as the nodes and every evaluation
    /// do, with the policy's own previous target as its `prev_action`
    /// ([`crate::cmd_vel_loop`]). Default: off (the target goes to the
    /// simulator raw, clamped to the speed cap).
    #[serde(default)]
    pub cmd_vel_safety: bool,
}

/// PPO hyperparameters (CleanRL ppo_continuous_action.py names and meanings).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PpoConfig {
    /// Adam learning rate.
    pub learning_rate: f64,
    /// Anneal the learning rate linearly to 0 over the run.
    pub anneal_lr: bool,
    /// Steps per env per rollout.
    pub num_steps: usize,
    /// Discount.
    pub gamma: f64,
    /// GAE lambda.
    pub gae_lambda: f64,
    /// Minibatches per epoch.
    pub num_minibatches: usize,
    /// Epochs over each rollout.
    pub update_epochs: usize,
    /// Normalize advantages per minibatch.
    pub norm_adv: bool,
    /// Surrogate clipping coefficient.
    pub clip_coef: f64,
    /// Clip the value loss (CleanRL's clip_vloss).
    pub clip_vloss: bool,
    /// Entropy bonus coefficient.
    pub ent_coef: f64,
    /// Value loss coefficient.
    pub vf_coef: f64,
    /// Gradient norm clip.
    pub max_grad_norm: f64,
    /// Stop the epochs early when approx_kl exceeds this (none: never).
    #[serde(default)]
    pub target_kl: Option<f64>,
    /// Adam epsilon (CleanRL: 1e-5).
    #[serde(default = "adam_eps")]
    pub adam_eps: f64,
    /// Overlap each PPO update with the next iteration's rollout: the rollout
    /// flies a copy of the policy from before the update, so the batch it
    /// collects is one update behind the policy that learns from it (lag 1),
    /// and that update uses the decoupled PPO objective (Hilton et al. 2022):
    /// the clip is around the policy at the update's start, the samples
    /// weighted by its probability over the rollout policy's. Iterations that
    /// end in a checkpoint, the imitation iterations and the switch do not
    /// overlap (a resumed run repeats the unbroken one). Off: CleanRL's PPO,
    /// every batch on-policy.
    #[serde(default)]
    pub overlap: bool,
}

/// The models: policy variant and sizes, vision encoder.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ModelConfig {
    /// `full` (phase 1 method), `b1_current_image`, `b2_image_history`, `b3_no_image`.
    pub variant: PolicyVariant,
    /// Policy sizes (default: visdyn_models' defaults for the variant); `variant` wins.
    #[serde(default)]
    pub policy: Option<PolicyConfig>,
    /// The trainable patch encoder (the default image encoder).
    #[serde(default)]
    pub patch_encoder: Option<PatchEncoderConfig>,
    /// Frozen DINOv2 weights (safetensors); set: DINOv2 instead of the patch encoder,
    /// tokens computed once per frame and stored in the rollout buffer.
    #[serde(default)]
    pub dinov2_weights: Option<PathBuf>,
    /// DINOv2 architecture (default ViT-S/14, token_pool 2).
    #[serde(default)]
    pub dinov2: Option<Dinov2Config>,
    /// Start a new run from these weights (a phase-1 checkpoint folder with the same
    /// variant and sizes: `policy.*`, `encoder.*`), e.g. the reduced task's policy as
    /// a curriculum; names and shapes are checked. Ignored on `--resume` (the run's
    /// own checkpoint wins).
    #[serde(default)]
    pub init_from: Option<PathBuf>,
    /// Parts kept as they are (not trained): `"encoder"` (the trainable patch
    /// encoder) and / or `"privileged"` (the policy's privileged MLP). With
    /// `init_from` and `imitation.token_noise`, the policy's transformer learns
    /// to fly on noisy object tokens while the token space stays the one a
    /// phase-2 module of the `init_from` policy already predicts. Default: none.
    #[serde(default)]
    pub freeze: Vec<String>,
    /// Future-position tokens (issue 27, item 6;
    /// `visdyn_models::PolicyConfig::future_horizons_s`): the horizons, s, at
    /// which the policy sees each object row's relative position extrapolated
    /// from its privileged row. A run from `init_from` without them starts
    /// their projection fresh. Default: none.
    #[serde(default)]
    pub future_horizons_s: Vec<f64>,
}

/// Periodic evaluation on fixed seeds: the policy flown as the nodes fly it
/// ([`crate::rollout`]: the mean action, `cmd_vel` safety), `eval.csv`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EvalConfig {
    /// Evaluate every this many iterations (0: never; the last iteration always when > 0).
    pub every: u64,
    /// Episodes per evaluation (seeds seed, seed + 1, ...).
    pub episodes: u64,
    /// First evaluation seed (keep it away from the training seeds).
    pub seed: u64,
}

impl Default for EvalConfig {
    fn default() -> Self {
        Self {
            every: 10,
            episodes: 10,
            seed: 1_000_000,
        }
    }
}

/// Imitation warm start (DAgger): the first `iterations` iterations of phase 1 fly a
/// mixture of the policy and the scripted expert (the expert's action with
/// probability beta, annealed linearly from `beta_start` to 0) and fit the policy's
/// mean to the expert's action on every visited observation (plus the value head
/// to the returns); PPO takes over after. 0 iterations: pure PPO.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ImitationConfig {
    /// DAgger iterations before PPO (0: none).
    #[serde(default)]
    pub iterations: u64,
    /// The expert's share of the flown actions at the first iteration.
    #[serde(default = "half")]
    pub beta_start: f64,
    /// Adam learning rate of the imitation iterations.
    #[serde(default = "imitation_lr")]
    pub learning_rate: f64,
    /// Anneal it linearly to a tenth over the imitation iterations (each update sees
    /// only the newest batch; a falling rate keeps what earlier batches taught).
    #[serde(default = "yes")]
    pub anneal_lr: bool,
    /// Epochs over each batch (default: ppo.update_epochs); with `aggregate`, the
    /// update draws epochs x ppo.num_minibatches minibatches from the whole data set.
    #[serde(default)]
    pub epochs: Option<usize>,
    /// DAgger's aggregation: train on every labelled observation so far (kept in
    /// memory and in `imitation_data.bin` of the run folder), not just the newest
    /// batch.
    #[serde(default = "yes")]
    pub aggregate: bool,
    /// `nll` (default): maximize the policy Gaussian's log-likelihood of the expert's
    /// action, which fits the mean and sets `log_std` to the remaining error (so PPO
    /// starts exploring at the scale of what it has not learned); `mse`: fit the mean
    /// only, `log_std` stays at its initial value.
    #[serde(default)]
    pub loss: ImitationLoss,
    /// Gaussian noise on the privileged MLP's object tokens during the imitation
    /// iterations (the student's rollout actions and the imitation loss), of this
    /// many times each token's own RMS (`agent::noisy_object_tokens`): a policy
    /// that learns to fly with an imperfect estimate of its object tokens, the size
    /// of error the phase-2 module leaves. 0 (default): none; evaluation and PPO
    /// iterations always see the clean tokens.
    #[serde(default)]
    pub token_noise: f64,
    /// Correlation of that noise from one env step to the next in the student's
    /// rollouts (`agent::NoiseProcess`, an AR(1) per env, restarted at every
    /// episode and every iteration; 30 Hz steps: 0.97 lasts about 1 s), like the
    /// phase-2 module's errors, which persist over many steps. The update's noise
    /// stays independent (the same N(0, 1) per token either way). 0 (default):
    /// independent per step; in [0, 1).
    #[serde(default)]
    pub token_noise_corr: f64,
}

/// PPO fine-tuning of the policy PPO starts from (the end of this run's
/// imitation iterations, or `model.init_from`): the recipe the field uses to
/// keep RL from undoing what imitation taught (docs/training.md, "Fine-tuning").
/// Counted in PPO iterations (iteration 1 is the first after imitation).
///
/// 1. `value_warmup_iterations`: only the value head (`policy/critic.*`)
///    trains, the actor is frozen (PIRLNav's critic-only phase: the first
///    policy-gradient steps then see a value that fits the policy's returns);
/// 2. `actor_lr_warmup_iterations`: then the actor's parts join, their
///    learning rate ramped linearly from 0 to the schedule's;
/// 3. throughout: `+ kl_coef(j) * KL(pi || pi_ref)`, pi_ref the frozen policy
///    PPO started from (kept in the run folder, `reference/`), the coefficient
///    linear from `kl_coef` to `kl_coef_end` over `kl_anneal_iterations`
///    after the warm-up (Wolczyk et al. 2024: forgetting is the failure of
///    fine-tuning; a KL to the pre-trained policy keeps it);
/// 4. `init_log_std`: the policy's exploration noise set to this at PPO's
///    start (imitation's NLL leaves it at the remaining error).
///
/// All zero / none (the default): plain PPO.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FinetuneConfig {
    #[serde(default)]
    pub value_warmup_iterations: u64,
    #[serde(default)]
    pub actor_lr_warmup_iterations: u64,
    #[serde(default)]
    pub kl_coef: f64,
    /// Default: `kl_coef` (constant).
    #[serde(default)]
    pub kl_coef_end: Option<f64>,
    /// 0: constant `kl_coef`.
    #[serde(default)]
    pub kl_anneal_iterations: u64,
    #[serde(default)]
    pub init_log_std: Option<f64>,
    /// The A-RMA step: an agent folder with a dynamics module (`dynamics.*`,
    /// `dynamics_encoder.*`, a phase-2 checkpoint or a shipped vision agent)
    /// whose estimate replaces the privileged MLP's tokens in the rollouts
    /// and the update (`train/src/in_loop.rs`); the module is frozen, the
    /// start is `model.init_from` with `model.freeze` holding `privileged`.
    #[serde(default)]
    pub dynamics: Option<PathBuf>,
}

/// What [`FinetuneConfig`] says for PPO iteration `j` (1-based).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FinetunePhase {
    /// Only the value head trains.
    pub critic_only: bool,
    /// The actor's learning rate as a fraction of the schedule's.
    pub actor_lr_frac: f64,
    /// The coefficient of KL(pi || pi_ref).
    pub kl_coef: f64,
}

impl FinetuneConfig {
    /// Any of its parts is on (the run keeps a reference policy).
    pub fn active(&self) -> bool {
        self.uses_reference()
            || self.value_warmup_iterations > 0
            || self.init_log_std.is_some()
            || self.actor_lr_warmup_iterations > 0
    }

    pub fn uses_reference(&self) -> bool {
        self.kl_coef > 0.0 || self.kl_coef_end.is_some_and(|k| k > 0.0)
    }

    pub fn phase(&self, j: u64) -> FinetunePhase {
        let w = self.value_warmup_iterations;
        let critic_only = j <= w;
        let after = j.saturating_sub(w); // 1.. after the warm-up
        let actor_lr_frac = if critic_only {
            0.0
        } else if self.actor_lr_warmup_iterations > 0 {
            (after as f64 / self.actor_lr_warmup_iterations as f64).min(1.0)
        } else {
            1.0
        };
        let end = self.kl_coef_end.unwrap_or(self.kl_coef);
        let kl_coef = if critic_only {
            self.kl_coef
        } else if self.kl_anneal_iterations == 0 {
            end
        } else {
            let f = ((after - 1) as f64 / self.kl_anneal_iterations as f64).min(1.0);
            self.kl_coef + (end - self.kl_coef) * f
        };
        FinetunePhase {
            critic_only,
            actor_lr_frac,
            kl_coef,
        }
    }
}

/// The imitation loss's policy term (see [`ImitationConfig::loss`]).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum ImitationLoss {
    /// The Gaussian's negative log-likelihood of the expert's action.
    #[default]
    Nll,
    /// The squared error of the mean.
    Mse,
}

impl Default for ImitationConfig {
    fn default() -> Self {
        Self {
            iterations: 0,
            beta_start: half(),
            learning_rate: imitation_lr(),
            anneal_lr: true,
            epochs: None,
            aggregate: true,
            loss: ImitationLoss::Nll,
            token_noise: 0.0,
            token_noise_corr: 0.0,
        }
    }
}

fn yes() -> bool {
    true
}
fn half() -> f64 {
    0.5
}
fn imitation_lr() -> f64 {
    1e-3
}

/// Debug knobs (documented in docs/training.md), both phases.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DebugConfig {
    /// Make the loss NaN at this iteration (tests the NaN stop).
    #[serde(default)]
    pub inject_nan_at_iteration: Option<u64>,
}

fn one() -> i32 {
    1
}
fn one_f() -> f64 {
    1.0
}
fn ten() -> u64 {
    10
}
fn step_timeout() -> f64 {
    60.0
}
fn adam_eps() -> f64 {
    1e-5
}

/// A config error naming the key.
#[derive(Debug, thiserror::Error)]
#[error("config `{key}`: {message}")]
pub struct ConfigError {
    pub key: String,
    pub message: String,
}

fn err(key: &str, message: impl Into<String>) -> ConfigError {
    ConfigError {
        key: key.into(),
        message: message.into(),
    }
}

/// An option whose experiment is over: its key and the neutral value (the one
/// every shipped config holds, which does what the code without it does).
#[derive(Debug, Clone, Copy)]
pub struct Retired {
    pub key: &'static str,
    pub neutral: Neutral,
}

/// A retired option's neutral value.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Neutral {
    Float(f64),
    Int(i64),
    Bool(bool),
}

impl Neutral {
    fn matches(self, v: &toml::Value) -> bool {
        match (self, v) {
            (Self::Float(x), toml::Value::Float(y)) => x == *y,
            (Self::Float(x), toml::Value::Integer(y)) => x == *y as f64,
            (Self::Int(x), toml::Value::Integer(y)) => x == *y,
            (Self::Bool(x), toml::Value::Boolean(y)) => x == *y,
            _ => false,
        }
    }

    fn show(self) -> String {
        match self {
            Self::Float(x) => format!("{x:?}"),
            Self::Int(x) => x.to_string(),
            Self::Bool(x) => x.to_string(),
        }
    }
}

/// Phase 1's retired options: the imitation loss's weight of the expert's
/// dodge steps.
pub const RETIRED_PHASE1: &[Retired] = &[Retired {
    key: "imitation.dodge_weight",
    neutral: Neutral::Float(1.0),
}];

/// Phase 2's retired options: the photometric jitter of the training images,
/// DAgger's aggregation of the on-policy windows across rounds, the gate
/// token's loss weight and the module's own patch position embedding.
pub const RETIRED_PHASE2: &[Retired] = &[
    Retired {
        key: "data.photometric",
        neutral: Neutral::Float(0.0),
    },
    Retired {
        key: "data.onpolicy_keep",
        neutral: Neutral::Int(0),
    },
    Retired {
        key: "dynamics.gate_weight",
        neutral: Neutral::Float(1.0),
    },
    Retired {
        key: "dynamics.patch_positions",
        neutral: Neutral::Bool(false),
    },
];

/// Removes the `retired` keys that hold their neutral value from `table`;
/// returns whether it removed any. Another value is an error naming the key.
fn strip_retired(table: &mut toml::Table, retired: &[Retired]) -> Result<bool, ConfigError> {
    let mut removed = false;
    for r in retired {
        let (section, key) = r.key.split_once('.').expect("section.key");
        let Some(t) = table.get_mut(section).and_then(|v| v.as_table_mut()) else {
            continue;
        };
        let Some(v) = t.get(key) else { continue };
        if !r.neutral.matches(v) {
            return Err(err(
                r.key,
                format!(
                    "{v} is not accepted: the option is retired (its experiment is over and no \
                     shipped config uses it); only its neutral value {} still parses, for \
                     configs written before",
                    r.neutral.show()
                ),
            ));
        }
        t.remove(key);
        removed = true;
    }
    Ok(removed)
}

/// A TOML config file: parsed (unknown keys are errors naming the key; the
/// `retired` keys only at their neutral value), then validated; every error is
/// prefixed with where the text came from.
pub fn parse_toml<T: serde::de::DeserializeOwned>(
    text: &str,
    origin: &str,
    retired: &[Retired],
    validate: impl Fn(&T) -> Result<(), ConfigError>,
) -> anyhow::Result<T> {
    let syntax = |e: &dyn std::fmt::Display| anyhow::anyhow!("{origin}: {}", e.to_string().trim());
    let mut table: toml::Table = toml::from_str(text).map_err(|e| syntax(&e))?;
    let cfg: T = if strip_retired(&mut table, retired).map_err(|e| syntax(&e))? {
        // an old file: parse what is left (the errors' lines are of that text)
        let rest = toml::to_string(&table).expect("a TOML table serializes");
        toml::from_str(&rest).map_err(|e| syntax(&e))?
    } else {
        toml::from_str(text).map_err(|e| syntax(&e))?
    };
    validate(&cfg).map_err(|e| anyhow::anyhow!("{origin}: {e}"))?;
    Ok(cfg)
}

/// [`parse_toml`] on a file.
pub fn load_toml<T: serde::de::DeserializeOwned>(
    path: &Path,
    retired: &[Retired],
    validate: impl Fn(&T) -> Result<(), ConfigError>,
) -> anyhow::Result<T> {
    let text =
        std::fs::read_to_string(path).map_err(|e| anyhow::anyhow!("{}: {e}", path.display()))?;
    parse_toml(&text, &path.display().to_string(), retired, validate)
}

impl TrainConfig {
    /// Parses TOML text (unknown keys are errors naming the key) and validates.
    pub fn from_toml(text: &str, origin: &str) -> anyhow::Result<Self> {
        parse_toml(text, origin, RETIRED_PHASE1, Self::validate)
    }

    pub fn load(path: &Path) -> anyhow::Result<Self> {
        load_toml(path, RETIRED_PHASE1, Self::validate)
    }

    pub fn to_toml(&self) -> String {
        toml::to_string_pretty(self).expect("a TrainConfig serializes")
    }

    pub fn batch_size(&self) -> usize {
        self.env.num_envs * self.ppo.num_steps
    }

    pub fn minibatch_size(&self) -> usize {
        self.batch_size() / self.ppo.num_minibatches
    }

    pub fn num_iterations(&self) -> u64 {
        self.run.total_steps / self.batch_size() as u64
    }

    /// The policy config: the given sizes (or the defaults) for `model.variant`, with
    /// `image_dim` from the encoder and P_max from the sim config.
    pub fn policy_config(&self) -> PolicyConfig {
        let mut p = self
            .model
            .policy
            .clone()
            .unwrap_or_else(|| PolicyConfig::for_variant(self.model.variant));
        p.variant = self.model.variant;
        p.image_dim = match &self.model.dinov2_weights {
            Some(_) => self.dinov2_config().hidden_size,
            None => self.patch_config().dim,
        };
        p.image_grid = (p.image_frames() > 0).then(|| self.image_grid());
        p.privileged.p_max = self.p_max() as i64;
        if !self.model.future_horizons_s.is_empty() {
            p.future_horizons_s = self.model.future_horizons_s.clone();
        }
        p.frame = self.command_frame();
        p.speed_cap_mps = f64::from(crate::phase1::speed_cap(self)); // carried in the checkpoint
        p
    }

    /// The sim config's `control.command_frame` (default world; the workers
    /// refuse any other name before a run starts).
    pub fn command_frame(&self) -> CommandFrame {
        match self
            .sim_get(&["control", "command_frame"])
            .and_then(|v| v.as_str())
        {
            Some("heading") => CommandFrame::Heading,
            _ => CommandFrame::World,
        }
    }

    pub fn patch_config(&self) -> PatchEncoderConfig {
        let mut c = self.model.patch_encoder.clone().unwrap_or_default();
        let (h, w) = self.image_size();
        c.image_height = h as i64;
        c.image_width = w as i64;
        c
    }

    /// The frozen ViT's architecture: the `dinov2` checkpoint JSON beside
    /// `model.dinov2_weights` when there is one (the encoder pretrained here,
    /// `train encoder`), else `model.dinov2`, else ViT-S/14 pooled by 2 (the
    /// published weights). [`Self::validate`] refuses a `model.dinov2` that
    /// disagrees with the JSON.
    pub fn dinov2_config(&self) -> Dinov2Config {
        if let Some(c) = self.dinov2_weights_config().and_then(|r| r.ok()) {
            return c;
        }
        self.model.dinov2.clone().unwrap_or(Dinov2Config {
            token_pool: 2,
            ..Dinov2Config::vit_small_14()
        })
    }

    /// The config of the visdyn checkpoint `model.dinov2_weights` belongs to
    /// (`None`: a plain weights file, no JSON beside it).
    fn dinov2_weights_config(&self) -> Option<anyhow::Result<Dinov2Config>> {
        let w = self.model.dinov2_weights.as_ref()?;
        let json = w.with_extension("json");
        json.exists().then(|| {
            visdyn_models::checkpoint::read_config::<visdyn_models::Dinov2>(&json)
                .map_err(anyhow::Error::from)
        })
    }

    /// The patch-token grid (rows, columns) the image encoder makes.
    pub fn image_grid(&self) -> [i64; 2] {
        match &self.model.dinov2_weights {
            Some(_) => {
                let c = self.dinov2_config();
                let g = c.grid() / c.token_pool;
                [g, g]
            }
            None => {
                let c = self.patch_config();
                [c.image_height / c.patch_size, c.image_width / c.patch_size]
            }
        }
    }

    fn sim_get(&self, path: &[&str]) -> Option<&toml::Value> {
        let mut t = &self.sim;
        for (k, key) in path.iter().enumerate() {
            let v = t.get(*key)?;
            if k + 1 == path.len() {
                return Some(v);
            }
            t = v.as_table()?;
        }
        None
    }

    /// (height, width) of the camera (the sim config's, default 64 x 64).
    pub fn image_size(&self) -> (usize, usize) {
        let get = |k| {
            self.sim_get(&["camera", k])
                .and_then(|v| v.as_integer())
                .unwrap_or(64) as usize
        };
        (get("height"), get("width"))
    }

    /// P_max = the sim config's `projectiles.max_in_flight` (default 3).
    pub fn p_max(&self) -> usize {
        self.sim_get(&["projectiles", "max_in_flight"])
            .and_then(|v| v.as_integer())
            .unwrap_or(3) as usize
    }

    /// The sim table as JSON (what the workers get).
    pub fn sim_json(&self) -> serde_json::Value {
        serde_json::to_value(&self.sim).expect("a TOML table is JSON")
    }

    /// Checks every value that has a wrong range; the error names the key.
    pub fn validate(&self) -> Result<(), ConfigError> {
        let r = &self.run;
        if r.name.is_empty() || r.name.contains('/') {
            return Err(err("run.name", "must be a non-empty name without '/'"));
        }
        if r.torch_threads < 1 {
            return Err(err(
                "run.torch_threads",
                format!("must be >= 1, got {}", r.torch_threads),
            ));
        }
        if r.update_threads.is_some_and(|t| t < 1) {
            return Err(err("run.update_threads", "must be >= 1"));
        }
        if r.checkpoint_every < 1 {
            return Err(err("run.checkpoint_every", "must be >= 1"));
        }
        let e = &self.env;
        if e.num_envs < 1 {
            return Err(err(
                "env.num_envs",
                format!("must be >= 1, got {}", e.num_envs),
            ));
        }
        if e.step_timeout_s.is_nan() || e.step_timeout_s <= 0.0 {
            return Err(err("env.step_timeout_s", "must be > 0"));
        }
        if !e.condition_weights.is_empty() && e.condition_weights.len() != e.conditions.len() {
            return Err(err(
                "env.condition_weights",
                format!(
                    "has {} weights for {} conditions",
                    e.condition_weights.len(),
                    e.conditions.len()
                ),
            ));
        }
        if e.condition_weights
            .iter()
            .any(|w| !(w.is_finite() && *w >= 0.0))
            || (!e.condition_weights.is_empty() && e.condition_weights.iter().sum::<f64>() <= 0.0)
        {
            return Err(err(
                "env.condition_weights",
                "must be finite, >= 0, not all 0",
            ));
        }
        for c in &e.conditions {
            if !["nominal", "wind", "lighting", "scenery"].contains(&c.as_str()) {
                return Err(err(
                    "env.conditions",
                    format!("unknown preset {c:?} (nominal, wind, lighting, scenery)"),
                ));
            }
        }
        if !(e.reward_scale.is_finite() && e.reward_scale > 0.0) {
            return Err(err("env.reward_scale", "must be finite and > 0"));
        }
        let p = &self.ppo;
        let pos = |k: &str, v: f64| {
            if v.is_finite() && v > 0.0 {
                Ok(())
            } else {
                Err(err(k, format!("must be finite and > 0, got {v}")))
            }
        };
        pos("ppo.learning_rate", p.learning_rate)?;
        pos("ppo.clip_coef", p.clip_coef)?;
        pos("ppo.max_grad_norm", p.max_grad_norm)?;
        pos("ppo.adam_eps", p.adam_eps)?;
        for (k, v) in [("ppo.gamma", p.gamma), ("ppo.gae_lambda", p.gae_lambda)] {
            if !(0.0..=1.0).contains(&v) {
                return Err(err(k, format!("must be in [0, 1], got {v}")));
            }
        }
        for (k, v) in [("ppo.ent_coef", p.ent_coef), ("ppo.vf_coef", p.vf_coef)] {
            if !(v.is_finite() && v >= 0.0) {
                return Err(err(k, format!("must be finite and >= 0, got {v}")));
            }
        }
        if p.num_steps < 1 {
            return Err(err("ppo.num_steps", "must be >= 1"));
        }
        if p.update_epochs < 1 {
            return Err(err("ppo.update_epochs", "must be >= 1"));
        }
        if p.num_minibatches < 1 || !self.batch_size().is_multiple_of(p.num_minibatches) {
            return Err(err(
                "ppo.num_minibatches",
                format!(
                    "must be >= 1 and divide the batch (num_envs * num_steps = {}), got {}",
                    self.batch_size(),
                    p.num_minibatches
                ),
            ));
        }
        if let Some(k) = p.target_kl {
            pos("ppo.target_kl", k)?;
        }
        if self.num_iterations() < 1 {
            return Err(err(
                "run.total_steps",
                format!(
                    "must be at least one batch (num_envs * num_steps = {}), got {}",
                    self.batch_size(),
                    r.total_steps
                ),
            ));
        }
        let m = &self.model;
        for (i, part) in m.freeze.iter().enumerate() {
            let ok = match part.as_str() {
                "encoder" => m.dinov2_weights.is_none() && self.policy_config().image_frames() > 0,
                "privileged" => self.policy_config().uses_objects(),
                _ => {
                    return Err(err(
                        "model.freeze",
                        format!("unknown part {part:?} (\"encoder\", \"privileged\")"),
                    ))
                }
            };
            if !ok {
                return Err(err(
                    "model.freeze",
                    format!(
                        "the {} policy has no trainable {part} to freeze",
                        m.variant.name()
                    ),
                ));
            }
            if m.freeze[..i].contains(part) {
                return Err(err("model.freeze", format!("{part:?} named twice")));
            }
        }
        if let Some(d) = &m.init_from {
            if !d.join("policy.safetensors").exists() {
                return Err(err(
                    "model.init_from",
                    format!("{} holds no policy.safetensors", d.display()),
                ));
            }
            // a policy trained on another patch grid is refused before any work
            let json = d.join("policy.json");
            if let Ok(pc) = visdyn_models::checkpoint::read_config::<visdyn_models::Policy>(&json) {
                // its frame, variant and object rows must be this run's env's
                let mine = self.policy_config();
                let mismatch = if pc.variant != mine.variant {
                    Some(format!(
                        "is a {} policy; this run trains {}",
                        pc.variant.name(),
                        mine.variant.name()
                    ))
                } else if pc.frame != mine.frame {
                    Some(format!(
                        "acts in the {} frame; this run's env (sim.control.command_frame) \
                         is {}",
                        pc.frame.name(),
                        mine.frame.name()
                    ))
                } else if pc.uses_objects() && pc.privileged.p_max != mine.privileged.p_max {
                    Some(format!(
                        "reads {} projectile rows; this run's env gives {}",
                        pc.privileged.p_max, mine.privileged.p_max
                    ))
                } else {
                    None
                };
                if let Some(m) = mismatch {
                    return Err(err("model.init_from", format!("{} {m}", json.display())));
                }
                let ours = self.image_grid();
                if pc.image_frames() > 0 && pc.image_grid.is_some_and(|g| g != ours) {
                    let [r, c] = pc.image_grid.unwrap_or_default();
                    return Err(err(
                        "model.init_from",
                        format!(
                            "{} was trained on {r}x{c} patch tokens ({} x {}); this run's encoder makes {}x{} ({} x {})",
                            json.display(),
                            r * c,
                            pc.image_dim,
                            ours[0],
                            ours[1],
                            ours[0] * ours[1],
                            self.policy_config().image_dim
                        ),
                    ));
                }
            }
        }
        if let Some(w) = &m.dinov2_weights {
            if !w.exists() {
                return Err(err(
                    "model.dinov2_weights",
                    format!("{} does not exist", w.display()),
                ));
            }
            match (self.dinov2_weights_config(), &m.dinov2) {
                (Some(Err(e)), _) => return Err(err("model.dinov2_weights", format!("{e:#}"))),
                (Some(Ok(file)), Some(given)) if &file != given => {
                    return Err(err(
                        "model.dinov2",
                        format!(
                            "disagrees with the checkpoint {} (its grid {}x{} of {} wide, \
                             the table's {}x{} of {}); leave the table out for a visdyn checkpoint",
                            w.with_extension("json").display(),
                            file.grid() / file.token_pool,
                            file.grid() / file.token_pool,
                            file.hidden_size,
                            given.grid() / given.token_pool,
                            given.grid() / given.token_pool,
                            given.hidden_size
                        ),
                    ))
                }
                _ => {}
            }
        }
        let pc = self.policy_config();
        pc.validate().map_err(|e| {
            let key = match e.field.as_str() {
                "policy.future_horizons_s" if !m.future_horizons_s.is_empty() => {
                    "model.future_horizons_s".to_string()
                }
                f => format!("model.{f}"),
            };
            err(&key, e.message)
        })?;
        if m.dinov2_weights.is_none() {
            self.patch_config()
                .validate()
                .map_err(|e| err(&format!("model.{}", e.field), e.message))?;
        } else {
            self.dinov2_config()
                .validate()
                .map_err(|e| err(&format!("model.{}", e.field), e.message))?;
        }
        let im = &self.imitation;
        if !(0.0..=1.0).contains(&im.beta_start) {
            return Err(err(
                "imitation.beta_start",
                format!("must be in [0, 1], got {}", im.beta_start),
            ));
        }
        if im.iterations > 0 {
            pos("imitation.learning_rate", im.learning_rate)?;
        }
        if im.epochs == Some(0) {
            return Err(err("imitation.epochs", "must be >= 1"));
        }
        if !(im.token_noise.is_finite() && im.token_noise >= 0.0) {
            return Err(err(
                "imitation.token_noise",
                format!("must be a finite number >= 0, got {}", im.token_noise),
            ));
        }
        if !(im.token_noise_corr.is_finite() && (0.0..1.0).contains(&im.token_noise_corr)) {
            return Err(err(
                "imitation.token_noise_corr",
                format!("must be in [0, 1), got {}", im.token_noise_corr),
            ));
        }
        if im.token_noise_corr > 0.0 && im.token_noise == 0.0 {
            return Err(err(
                "imitation.token_noise_corr",
                "has nothing to correlate without imitation.token_noise > 0",
            ));
        }
        if im.token_noise > 0.0 && !self.policy_config().uses_objects() {
            return Err(err(
                "imitation.token_noise",
                "the variant takes no object tokens to put noise on",
            ));
        }
        if im.iterations >= self.num_iterations() {
            return Err(err(
                "imitation.iterations",
                format!(
                    "must leave PPO iterations: the run has {} iterations, got {}",
                    self.num_iterations(),
                    im.iterations
                ),
            ));
        }
        if self.eval.every > 0 && self.eval.episodes < 1 {
            return Err(err("eval.episodes", "must be >= 1 when eval.every > 0"));
        }
        self.validate_finetune()
    }

    /// `[finetune]`: every coefficient finite and >= 0, every warm-up and
    /// schedule inside the run's PPO iterations, a reference to regularise to.
    fn validate_finetune(&self) -> Result<(), ConfigError> {
        let f = &self.finetune;
        let ppo_iterations =
            self.num_iterations() - self.imitation.iterations.min(self.num_iterations());
        for (k, v) in [
            ("finetune.kl_coef", Some(f.kl_coef)),
            ("finetune.kl_coef_end", f.kl_coef_end),
        ] {
            if let Some(v) = v {
                if !(v.is_finite() && v >= 0.0) {
                    return Err(err(k, format!("must be a finite number >= 0, got {v}")));
                }
            }
        }
        if let Some(s) = f.init_log_std {
            if !(s.is_finite() && (-10.0..=2.0).contains(&s)) {
                return Err(err(
                    "finetune.init_log_std",
                    format!("must be a finite log standard deviation in [-10, 2], got {s}"),
                ));
            }
        }
        if f.value_warmup_iterations >= ppo_iterations && f.value_warmup_iterations > 0 {
            return Err(err(
                "finetune.value_warmup_iterations",
                format!(
                    "must be shorter than the run's {ppo_iterations} PPO iterations (the actor \
                     would never train), got {}",
                    f.value_warmup_iterations
                ),
            ));
        }
        let after = ppo_iterations - f.value_warmup_iterations.min(ppo_iterations);
        for (k, v) in [
            (
                "finetune.actor_lr_warmup_iterations",
                f.actor_lr_warmup_iterations,
            ),
            ("finetune.kl_anneal_iterations", f.kl_anneal_iterations),
        ] {
            if v > after {
                return Err(err(
                    k,
                    format!(
                        "must fit in the {after} PPO iterations after the value warm-up, got {v}"
                    ),
                ));
            }
        }
        if f.kl_anneal_iterations > 0 && f.kl_coef_end.is_none() {
            return Err(err(
                "finetune.kl_anneal_iterations",
                "anneals towards finetune.kl_coef_end, which is not set",
            ));
        }
        if let Some(d) = &f.dynamics {
            let why = if self.env.cmd_vel_safety {
                Some(
                    "cannot run with env.cmd_vel_safety yet (the module's windows are \
                     rebuilt on --resume from the limited commands, not the targets)"
                        .into(),
                )
            } else if !d.join("dynamics.safetensors").exists() {
                Some(format!("{} holds no dynamics.safetensors", d.display()))
            } else if !self.policy_config().uses_objects() {
                Some(format!(
                    "the {} policy takes no object tokens to estimate",
                    self.model.variant.name()
                ))
            } else if self.model.init_from.is_none() || self.imitation.iterations > 0 {
                Some(
                    "fine-tunes the policy its module was trained for: needs model.init_from \
                     and no imitation iterations"
                        .into(),
                )
            } else if !self.model.freeze.iter().any(|p| p == "privileged") {
                Some(
                    "the module predicts the privileged MLP's tokens: model.freeze must hold \
                     \"privileged\""
                        .into(),
                )
            } else if !self.model.future_horizons_s.is_empty() {
                Some(
                    "flies on the module's tokens, which carry no future positions: drop \
                     model.future_horizons_s (the fine-tune in the loop has no anticipation heads)"
                        .into(),
                )
            } else {
                None
            };
            if let Some(why) = why {
                return Err(err("finetune.dynamics", why));
            }
        }
        let has_start = self.imitation.iterations > 0 || self.model.init_from.is_some();
        if (f.uses_reference() || f.value_warmup_iterations > 0 || f.init_log_std.is_some())
            && !has_start
        {
            return Err(err(
                "finetune",
                "fine-tunes a pre-trained policy: needs imitation.iterations > 0 or \
                 model.init_from",
            ));
        }
        Ok(())
    }
}

// ---- phase 2 ------------------------------------------------------------------------

/// Phase 2: the dynamics module for a frozen phase-1 policy (`train/configs/phase2_*.toml`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Phase2Config {
    /// Name, seed, rounds, threads, checkpoints.
    pub run: Phase2Run,
    /// The frozen phase-1 policy.
    pub policy: PolicySource,
    /// The training windows: bags and on-policy flights.
    pub data: DataConfig,
    /// The simulator workers of the on-policy episodes.
    pub env: EnvConfig,
    /// The module's sizes, loss and image encoder.
    #[serde(default)]
    pub dynamics: DynamicsSection,
    /// Adam and the updates per round.
    pub optim: OptimConfig,
    /// Held-out nMSE and flights on the predictions.
    #[serde(default)]
    pub eval: Phase2Eval,
    /// Test hooks.
    #[serde(default)]
    pub debug: DebugConfig,
    /// The simulator's SimConfig of the on-policy episodes (empty: the phase-1
    /// run's own `sim` table).
    #[serde(default)]
    pub sim: toml::Table,
}

/// Phase 2's run: name, seed, rounds, threads, checkpoint cadence.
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

/// Where the frozen policy comes from.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PolicySource {
    /// A phase-1 checkpoint folder, or a phase-1 run folder (its latest checkpoint).
    pub checkpoint: PathBuf,
}

/// Phase 2's training windows.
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
    /// On-policy env steps per round (all envs together), flown on the module's
    /// own predictions through [`crate::rollout`]; each round trains on the
    /// offline windows plus that round's on-policy windows.
    pub onpolicy_steps: usize,
}

/// The dynamics module: sizes (`image_dim`, `token_dim`, `p_max` come from the policy)
/// and which image encoder it reads.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DynamicsSection {
    /// N: the (image, action) pairs of a window.
    #[serde(default = "four")]
    pub history_frames: i64,
    /// Transformer width.
    #[serde(default = "sixty_four")]
    pub d_model: i64,
    /// Self-attention blocks over the (image, action) memory.
    #[serde(default = "two")]
    pub num_encoder_layers: i64,
    /// Decoder blocks of the P_max + 1 queries.
    #[serde(default = "two")]
    pub num_decoder_layers: i64,
    /// Attention heads (divide d_model).
    #[serde(default = "four")]
    pub num_heads: i64,
    /// MLP width / d_model.
    #[serde(default = "four")]
    pub mlp_ratio: i64,
    /// Queries to target slots: `matched` (the best permutation) or `canonical`.
    #[serde(default = "matched")]
    pub ordering: Ordering,
    /// Weight of the presence (binary cross-entropy) term of the loss.
    #[serde(default = "one_f64")]
    pub presence_weight: f64,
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

/// Phase 2's optimizer.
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
    /// Adam epsilon.
    #[serde(default = "adam_eps_phase2")]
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

/// Phase 2's evaluation (every `every` rounds and at the end).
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
fn adam_eps_phase2() -> f64 {
    1e-8
}

impl Phase2Config {
    /// Parses TOML (unknown keys are errors naming the key) and validates.
    pub fn from_toml(text: &str, origin: &str) -> anyhow::Result<Self> {
        parse_toml(text, origin, RETIRED_PHASE2, Self::validate)
    }

    pub fn load(path: &Path) -> anyhow::Result<Self> {
        load_toml(path, RETIRED_PHASE2, Self::validate)
    }

    pub fn to_toml(&self) -> String {
        toml::to_string_pretty(self).expect("a Phase2Config serializes")
    }

    /// [`Self::validate_values`] and [`Self::check_paths`]; the error names the key.
    pub fn validate(&self) -> Result<(), ConfigError> {
        self.validate_values()?;
        self.check_paths()
    }

    /// Checks that the folders and files the config names exist.
    pub fn check_paths(&self) -> Result<(), ConfigError> {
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
        if let Some(init) = &self.dynamics.init {
            if !init.exists() {
                return Err(err(
                    "dynamics.init",
                    format!("{} does not exist", init.display()),
                ));
            }
        }
        if let Some(dir) = &self.dynamics.encoder_init {
            if !dir.join("encoder.safetensors").exists() {
                return Err(err(
                    "dynamics.encoder_init",
                    format!("{} holds no encoder.safetensors", dir.display()),
                ));
            }
        }
        Ok(())
    }

    /// Checks the values whose range is wrong (not the paths: a committed
    /// config names run folders that exist once the runs before it are done).
    pub fn validate_values(&self) -> Result<(), ConfigError> {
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
        if self.dynamics.encoder_init.is_some() && self.dynamics.encoder != "trainable" {
            return Err(err(
                "dynamics.encoder_init",
                format!(
                    "needs dynamics.encoder = \"trainable\", got {:?}",
                    self.dynamics.encoder
                ),
            ));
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
            image_grid: None,
        };
        probe.validate().map_err(|e| err(&e.field, e.message))?;
        Ok(())
    }
}
