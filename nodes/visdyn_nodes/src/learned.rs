//! The learned models behind the node traits: [`LearnedPolicy`] (a
//! [`Policy`]) and [`LearnedDynamics`] (a [`DynamicsModel`]), loaded from the
//! checkpoint folders the trainer writes (docs/training.md):
//!
//! | file in the folder | what | written by |
//! |---|---|---|
//! | `policy.{json,safetensors}` | the transformer policy (+ its privileged MLP) | phase 1 |
//! | `encoder.{json,safetensors}` | the policy's patch encoder (variants with images) | phase 1 |
//! | `dynamics.{json,safetensors}` | the dynamics module | phase 2 |
//! | `dynamics_encoder.{json,safetensors}` | the image encoder of the dynamics module | phase 2 |
//!
//! A DINOv2 encoder is not copied into checkpoints: pass its weights file
//! (`dinov2_weights`) instead of the patch encoder.
//!
//! The per-frame computation is [`LearnedPolicy::act_frame`] /
//! [`LearnedDynamics::estimate_window`] on plain arrays (rgb8 bytes, the
//! privileged rows of `visdyn_msgs::privileged`, the previous action): the
//! trainer's evaluator calls the same functions on the simulator's arrays,
//! the node calls them on the rows it builds from the messages, so a policy
//! evaluated directly and one flying in the graph run the same code.
//!
//! Tensors are made exactly as the trainer makes them (rgb8 `(1, h, w, 3)` ->
//! `(1, 3, h, w)` float / 255; the frame history of variant B2 starts an
//! episode with its first frame repeated), so the node acts as the policy did
//! in training.

use std::collections::VecDeque;
use std::path::{Path, PathBuf};

use tch::{nn, Device, Kind, Tensor};
use visdyn_models::checkpoint::{self, paths};
use visdyn_models::{
    images_from_rgb8, Anticipation, Checkpoint, CommandFrame, Dinov2, Dinov2Config, Dynamics,
    ObjectTokens, PatchEncoder, Policy as PolicyModel, PolicyInput as ModelInput, PolicyVariant,
};
use visdyn_msgs::privileged::{privileged_rows_in, RowFrame};

use crate::dynamics::{DynamicsError, DynamicsInput, DynamicsModel, Estimate, Predicted};
use crate::policy::{Policy, PolicyError, PolicyInput};

/// Why a checkpoint folder could not be loaded (the message names the file).
#[derive(Debug, thiserror::Error)]
pub enum LoadError {
    /// A file the model needs is not in the folder.
    #[error("{dir}: no {file} (expected {what})")]
    Missing {
        dir: PathBuf,
        file: String,
        what: &'static str,
    },
    /// The model files are there but wrong (shapes, names, values, config).
    #[error("{0}")]
    Model(String),
    /// The parts do not fit together.
    #[error("{dir}: {message}")]
    Mismatch { dir: PathBuf, message: String },
}

fn require(dir: &Path, name: &str, what: &'static str) -> Result<PathBuf, LoadError> {
    let base = dir.join(name);
    let (weights, json) = paths(&base);
    for f in [&weights, &json] {
        if !f.exists() {
            return Err(LoadError::Missing {
                dir: dir.to_path_buf(),
                file: f.file_name().unwrap_or_default().to_string_lossy().into(),
                what,
            });
        }
    }
    Ok(base)
}

fn model_err(e: impl std::fmt::Display) -> LoadError {
    LoadError::Model(e.to_string())
}

/// An image encoder as the trainer uses it: rgb8 -> `(1, tokens, dim)`.
pub enum FrameEncoder {
    /// The trainable patch encoder (trained in phase 1, or phase 2 for B3).
    Patch(Checkpoint<PatchEncoder>),
    /// A frozen ViT through DINOv2's interface: the encoder pretrained here
    /// (`train encoder`) or the published DINOv2 weights.
    Dinov2 { _vs: nn::VarStore, model: Dinov2 },
}

impl FrameEncoder {
    /// `dir/name.{json,safetensors}`: a `patch_encoder` or a `dinov2` checkpoint
    /// (the kind its JSON names). `dinov2_weights`: a weights file in any of
    /// DINOv2's published layouts instead, with the architecture of
    /// `dir/name.json` when that is a `dinov2` one, ViT-S/14 otherwise.
    pub fn load(dir: &Path, name: &str, dinov2_weights: Option<&Path>) -> Result<Self, LoadError> {
        let base = dir.join(name);
        if let Some(w) = dinov2_weights {
            let config = match checkpoint::kind_of(&base) {
                Ok(kind) if kind == "dinov2" => {
                    checkpoint::read_config::<Dinov2>(&paths(&base).1).map_err(model_err)?
                }
                _ => Dinov2Config::vit_small_14(),
            };
            let (vs, model) = Dinov2::load(w, &config, Device::Cpu).map_err(model_err)?;
            return Ok(Self::Dinov2 { _vs: vs, model });
        }
        let base = require(dir, name, "the image encoder checkpoint")?;
        match checkpoint::kind_of(&base).map_err(model_err)?.as_str() {
            "dinov2" => {
                let mut c = Checkpoint::<Dinov2>::load(&base, Device::Cpu).map_err(model_err)?;
                c.vs.freeze();
                Ok(Self::Dinov2 {
                    _vs: c.vs,
                    model: c.model,
                })
            }
            _ => Ok(Self::Patch(
                Checkpoint::<PatchEncoder>::load(&base, Device::Cpu).map_err(model_err)?,
            )),
        }
    }

    /// The patch-token grid (rows, columns) it makes of a frame.
    pub fn grid(&self) -> [i64; 2] {
        match self {
            Self::Patch(e) => {
                let c = e.model.config();
                [c.image_height / c.patch_size, c.image_width / c.patch_size]
            }
            Self::Dinov2 { model, .. } => {
                let c = model.config();
                let g = c.grid() / c.token_pool;
                [g, g]
            }
        }
    }

    /// Token width.
    pub fn dim(&self) -> i64 {
        match self {
            Self::Patch(e) => e.model.config().dim,
            Self::Dinov2 { model, .. } => model.config().hidden_size,
        }
    }

    /// The image size the encoder takes (`None`: any, DINOv2 resizes).
    pub fn image_size(&self) -> Option<(usize, usize)> {
        match self {
            Self::Patch(e) => {
                let c = e.model.config();
                Some((c.image_height as usize, c.image_width as usize))
            }
            Self::Dinov2 { .. } => None,
        }
    }

    /// One rgb8 frame -> `(1, tokens, dim)`, without gradients.
    pub fn encode(&self, rgb8: &[u8], height: usize, width: usize) -> Result<Tensor, String> {
        if let Some((h, w)) = self.image_size() {
            if (h, w) != (height, width) {
                return Err(format!(
                    "image is {height}x{width}, the encoder takes {h}x{w}"
                ));
            }
        }
        let x = images_from_rgb8(rgb8, height as i64, width as i64).map_err(|e| e.to_string())?;
        tch::no_grad(|| match self {
            Self::Patch(e) => Ok(e.model.forward_unchecked(&x)),
            Self::Dinov2 { model, .. } => model.patch_tokens(&x).map_err(|e| e.to_string()),
        })
    }
}

/// "the encoder makes 4x4 patch tokens (16 x 96); the policy was trained on 8x8 (64 x 96)".
fn grid_mismatch(who: &str, e: &FrameEncoder, trained: Option<[i64; 2]>, dim: i64) -> String {
    let [r, c] = e.grid();
    let [tr, tc] = trained.unwrap_or_default();
    format!(
        "the encoder makes {r}x{c} patch tokens ({} x {}); the {who} was trained on {tr}x{tc} ({} x {dim})",
        r * c,
        e.dim(),
        tr * tc
    )
}

/// Where the policy's object tokens come from.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ObjectSource {
    /// Phase 1 / the privileged policy: the privileged truth, encoded by the
    /// policy's own MLP.
    Privileged,
    /// The vision-only policy: the dynamics module's estimate (`/visdyn/dynamics`).
    Predicted,
}

/// One frame's inputs on plain arrays.
#[derive(Debug, Clone, Copy)]
pub struct Frame<'a> {
    /// rgb8, `height * width * 3` bytes.
    pub image: &'a [u8],
    pub height: usize,
    pub width: usize,
    /// `(P_max + 1) * 9` privileged rows and `P_max + 1` mask (ObjectSource::Privileged).
    pub privileged: Option<(&'a [f32], &'a [f32])>,
    /// `(P_max + 1) * d_model` predicted tokens and `P_max + 1` presence (ObjectSource::Predicted).
    pub predicted: Option<(&'a [f32], &'a [f32])>,
    /// For a policy with future tokens flown on predicted tokens: the
    /// anticipation heads' horizons, s, and their positions in the
    /// [`Predicted::positions`] layout (`(P_max + 1) * (1 + H) * 3`; the
    /// estimate's `horizons_s` / `predicted_positions`). Must match the
    /// policy's `future_horizons_s` ([`futures_for`]).
    pub futures: Option<(&'a [f32], &'a [f32])>,
    /// The previous (clamped) velocity target, m/s.
    pub prev_action: [f32; 3],
}

/// The future tokens' input of a policy trained for `horizons_s`, from an
/// estimate's anticipation `(heads_horizons_s, positions)` in the
/// [`Predicted::positions`] layout: per row, the horizons' positions without
/// the present one, `rows * 3H` values. Refused, naming both, when the heads
/// predict other horizons, and when the sizes disagree.
pub fn futures_for(
    horizons_s: &[f64],
    heads_horizons_s: &[f32],
    positions: &[f32],
    rows: usize,
) -> Result<Vec<f32>, String> {
    let heads: Vec<f64> = heads_horizons_s.iter().map(|&h| f64::from(h)).collect();
    check_future_horizons(horizons_s, &heads)?;
    let h = horizons_s.len();
    let width = (1 + h) * 3;
    if positions.len() != rows * width {
        return Err(format!(
            "predicted positions: {} values, expected {rows} rows x (1 + {h}) x 3 = {}",
            positions.len(),
            rows * width
        ));
    }
    if !positions.iter().all(|v| v.is_finite()) {
        return Err("predicted positions: not finite".into());
    }
    Ok(positions
        .chunks(width)
        .flat_map(|row| row[3..].iter().copied())
        .collect())
}

/// A policy trained for future tokens at `horizons_s` against the horizons
/// of the anticipation heads that would feed it (the wire carries them as
/// f32: equal to 1e-4 s); refused, naming both (empty heads: none).
pub fn check_future_horizons(horizons_s: &[f64], heads_s: &[f64]) -> Result<(), String> {
    let same = horizons_s.len() == heads_s.len()
        && horizons_s
            .iter()
            .zip(heads_s)
            .all(|(a, b)| (a - b).abs() < 1e-4);
    if same {
        Ok(())
    } else {
        Err(format!(
            "the policy takes future tokens at {horizons_s:?} s; the anticipation heads \
             predict {heads_s:?} s (none: no anticipation.* beside the module)"
        ))
    }
}

/// `policy_node`'s `speed_cap_mps` parameter (it defaults to the cap the
/// policy was trained with) against that cap: a policy flies with the clamp it
/// was trained with, so another value is refused, naming both.
pub fn check_speed_cap(param_mps: f64, trained_mps: f64) -> Result<(), String> {
    if !(param_mps.is_finite() && param_mps > 0.0) {
        return Err(format!(
            "parameter speed_cap_mps: must be finite and > 0, got {param_mps}"
        ));
    }
    if (param_mps - trained_mps).abs() > 1e-9 {
        return Err(format!(
            "parameter speed_cap_mps: {param_mps} m/s, but the policy was trained with \
             {trained_mps} m/s (its checkpoint's config.speed_cap_mps); leave it unset"
        ));
    }
    Ok(())
}

/// The rows' frame ([`privileged_rows_in`]) of a policy acting in `frame`.
pub fn row_frame(frame: CommandFrame) -> RowFrame {
    match frame {
        CommandFrame::World => RowFrame::World,
        CommandFrame::Heading => RowFrame::Heading,
    }
}

/// The transformer policy of a checkpoint folder, acting deterministically
/// (the Gaussian's mean, clamped to the speed cap as in training).
pub struct LearnedPolicy {
    name: &'static str,
    policy: Checkpoint<PolicyModel>,
    encoder: Option<FrameEncoder>,
    source: ObjectSource,
    /// Image tokens of the last frames (B2), oldest first.
    history: VecDeque<Tensor>,
    frames: usize,
    p_max: usize,
    speed_cap_mps: f32,
}

impl LearnedPolicy {
    /// Loads `dir/policy.*` (+ `dir/encoder.*`, or DINOv2 from `dinov2_weights`, for
    /// the variants with images), its actions clamped to the speed cap it was
    /// trained with (the checkpoint's `config.speed_cap_mps`).
    pub fn load_trained(
        dir: &Path,
        source: ObjectSource,
        dinov2_weights: Option<&Path>,
    ) -> Result<Self, LoadError> {
        Self::load_with(dir, source, dinov2_weights, None)
    }

    /// As [`Self::load_trained`] with another clamp, `speed_cap_mps` (tests).
    pub fn load(
        dir: &Path,
        source: ObjectSource,
        dinov2_weights: Option<&Path>,
        speed_cap_mps: f32,
    ) -> Result<Self, LoadError> {
        Self::load_with(dir, source, dinov2_weights, Some(speed_cap_mps))
    }

    fn load_with(
        dir: &Path,
        source: ObjectSource,
        dinov2_weights: Option<&Path>,
        speed_cap_mps: Option<f32>,
    ) -> Result<Self, LoadError> {
        let base = require(dir, "policy", "the policy checkpoint (phase 1)")?;
        let policy = Checkpoint::<PolicyModel>::load(&base, Device::Cpu).map_err(model_err)?;
        let encoder = if policy.model.config().image_frames() > 0 {
            Some(FrameEncoder::load(dir, "encoder", dinov2_weights)?)
        } else {
            None
        };
        Self::new(policy, encoder, source, speed_cap_mps).map_err(|message| LoadError::Mismatch {
            dir: dir.to_path_buf(),
            message,
        })
    }

    /// The policy from models in memory (the trainer's evaluation flights fly
    /// copies of the weights they train); `encoder` is needed exactly for the
    /// variants with images. The error says which parts do not fit together.
    /// `speed_cap_mps`: the clamp of its actions; `None`, the cap it was
    /// trained with (the checkpoint's `config.speed_cap_mps`).
    pub fn new(
        policy: Checkpoint<PolicyModel>,
        encoder: Option<FrameEncoder>,
        source: ObjectSource,
        speed_cap_mps: Option<f32>,
    ) -> Result<Self, String> {
        let cfg = policy.model.config().clone();
        let frames = cfg.image_frames() as usize;
        match (&encoder, frames > 0) {
            (Some(e), true) if e.dim() != cfg.image_dim => {
                return Err(format!(
                    "the encoder makes {}-wide tokens, the policy takes image_dim {}",
                    e.dim(),
                    cfg.image_dim
                ))
            }
            (Some(e), true) if cfg.image_grid.is_some_and(|g| g != e.grid()) => {
                return Err(grid_mismatch("policy", e, cfg.image_grid, cfg.image_dim))
            }
            (None, true) => {
                return Err(format!(
                    "variant {} takes images: it needs an image encoder",
                    cfg.variant.name()
                ))
            }
            (Some(_), false) => {
                return Err(format!(
                    "variant {} takes no images: it has no image encoder",
                    cfg.variant.name()
                ))
            }
            _ => {}
        }
        if !cfg.uses_objects() && source == ObjectSource::Predicted {
            return Err(format!(
                "variant {} takes no object tokens, so it cannot fly on predictions",
                cfg.variant.name()
            ));
        }
        let name = match (cfg.variant, source) {
            (PolicyVariant::Full, ObjectSource::Privileged) => "learned_privileged",
            (PolicyVariant::Full, ObjectSource::Predicted) => "learned_vision",
            (PolicyVariant::B3NoImage, ObjectSource::Privileged) => "learned_b3_privileged",
            (PolicyVariant::B3NoImage, ObjectSource::Predicted) => "learned_b3",
            (PolicyVariant::B1CurrentImage, _) => "learned_b1",
            (PolicyVariant::B2ImageHistory, _) => "learned_b2",
        };
        Ok(Self {
            name,
            p_max: cfg.privileged.p_max as usize,
            frames,
            policy,
            encoder,
            source,
            history: VecDeque::new(),
            speed_cap_mps: speed_cap_mps.unwrap_or(cfg.speed_cap_mps as f32),
        })
    }

    /// The speed cap the policy was trained with, m/s (its checkpoint's
    /// `config.speed_cap_mps`; 3 m/s for checkpoints older than the field).
    pub fn trained_speed_cap_mps(&self) -> f64 {
        self.policy.model.config().speed_cap_mps
    }

    /// The clamp its actions get, m/s.
    pub fn speed_cap_mps(&self) -> f64 {
        f64::from(self.speed_cap_mps)
    }

    /// Where it takes its object tokens from.
    pub fn source(&self) -> ObjectSource {
        self.source
    }

    /// The frame of its action and of its privileged rows (the policy
    /// checkpoint's `frame`; world for checkpoints older than it).
    pub fn frame(&self) -> CommandFrame {
        self.policy.model.config().frame
    }

    /// The rows' frame for [`privileged_rows_in`].
    pub fn row_frame(&self) -> RowFrame {
        row_frame(self.frame())
    }

    /// The horizons, s, of its future tokens (empty: none; issue 27, item 6).
    pub fn future_horizons_s(&self) -> &[f64] {
        &self.policy.model.config().future_horizons_s
    }

    /// Whether it needs the anticipation heads' positions with its estimates
    /// ([`Frame::futures`]): future tokens, flown on predicted tokens.
    pub fn needs_futures(&self) -> bool {
        self.source == ObjectSource::Predicted && !self.future_horizons_s().is_empty()
    }

    /// Whether the variant takes object tokens at all (B1, B2 do not).
    pub fn uses_objects(&self) -> bool {
        self.policy.model.config().uses_objects()
    }

    /// P_max of the policy.
    pub fn p_max(&self) -> usize {
        self.p_max
    }

    /// The policy's privileged MLP on one frame's rows: the tokens the dynamics
    /// module learns to predict, `(P_max + 1) * d_model` values (rows of absent
    /// slots are encoded too; the mask says which are real).
    pub fn privileged_tokens(&self, rows: &[f32], mask: &[f32]) -> Result<Vec<f32>, String> {
        let enc = self
            .policy
            .model
            .privileged_encoder()
            .ok_or("this policy variant has no privileged encoder")?;
        let n = self.p_max as i64 + 1;
        if rows.len() as i64 != n * 9 || mask.len() as i64 != n {
            return Err(format!(
                "privileged rows: {} values and {} mask entries, expected {} and {n}",
                rows.len(),
                mask.len(),
                n * 9
            ));
        }
        let f = Tensor::from_slice(rows).view([1, n, 9]);
        let m = Tensor::from_slice(mask).view([1, n]);
        let t = tch::no_grad(|| enc.forward(&f, &m)).map_err(|e| e.to_string())?;
        Vec::<f32>::try_from(&t.to_kind(Kind::Float).contiguous().view([-1]))
            .map_err(|e| e.to_string())
    }

    /// A new episode: the frame history starts again.
    pub fn reset_history(&mut self) {
        self.history.clear();
    }

    /// The velocity target for one frame (world ENU, m/s, clamped to the cap).
    pub fn act_frame(&mut self, frame: &Frame<'_>) -> Result<[f32; 3], String> {
        let rows = self.p_max as i64 + 1;
        let image_tokens = match &self.encoder {
            Some(enc) => {
                let t = enc.encode(frame.image, frame.height, frame.width)?; // (1, tokens, dim)
                if self.history.is_empty() {
                    // an episode's first frame fills the whole history (as in training)
                    self.history = std::iter::repeat_with(|| t.shallow_clone())
                        .take(self.frames)
                        .collect();
                } else {
                    self.history.pop_front();
                    self.history.push_back(t);
                }
                let frames: Vec<Tensor> = self.history.iter().map(|t| t.unsqueeze(1)).collect();
                Some(Tensor::cat(&frames, 1)) // (1, frames, tokens, dim)
            }
            None => None,
        };
        let prev = Tensor::from_slice(&frame.prev_action).view([1, 3]);
        let (features, mask) = if !self.uses_objects() {
            (None, None)
        } else {
            let (values, mask, width, what) = match self.source {
                ObjectSource::Privileged => {
                    let (r, m) = frame
                        .privileged
                        .ok_or("no privileged truth for this frame")?;
                    (r, m, 9, "privileged rows")
                }
                ObjectSource::Predicted => {
                    let (t, m) = frame
                        .predicted
                        .ok_or("no dynamics estimate for this frame")?;
                    let d = self.policy.model.config().d_model;
                    (t, m, d, "predicted tokens")
                }
            };
            if values.len() as i64 != rows * width || mask.len() as i64 != rows {
                return Err(format!(
                    "{what}: {} values and {} mask entries, expected {} and {rows}",
                    values.len(),
                    mask.len(),
                    rows * width
                ));
            }
            if !values.iter().chain(mask).all(|v| v.is_finite()) {
                return Err(format!("{what}: not finite"));
            }
            let binary: Vec<f32> = mask
                .iter()
                .map(|&p| if p > 0.5 { 1.0 } else { 0.0 })
                .collect();
            (
                Some(Tensor::from_slice(values).view([1, rows, width])),
                Some(Tensor::from_slice(&binary).view([1, rows])),
            )
        };
        let objects = match (&features, &mask, self.source) {
            (Some(f), Some(m), ObjectSource::Privileged) => Some(ObjectTokens::Privileged {
                features: f,
                mask: m,
            }),
            (Some(t), Some(m), ObjectSource::Predicted) => {
                Some(ObjectTokens::Predicted { tokens: t, mask: m })
            }
            _ => None,
        };
        let futures = match (self.needs_futures(), frame.futures) {
            (false, _) => None,
            (true, None) => {
                return Err(format!(
                    "this policy takes future tokens at {:?} s: the estimate carries no \
                     anticipation (the agent's dynamics module needs anticipation.* heads)",
                    self.future_horizons_s()
                ))
            }
            (true, Some((hz, pos))) => {
                let f = futures_for(self.future_horizons_s(), hz, pos, rows as usize)?;
                let h = self.future_horizons_s().len() as i64;
                Some(Tensor::from_slice(&f).view([1, rows, 3 * h]))
            }
        };
        let input = ModelInput {
            prev_action: &prev,
            image_tokens: image_tokens.as_ref(),
            objects,
            futures: futures.as_ref(),
        };
        let out = tch::no_grad(|| self.policy.model.forward(&input)).map_err(|e| e.to_string())?;
        let cap = f64::from(self.speed_cap_mps);
        let mean = out.mean.clamp(-cap, cap).to_kind(Kind::Float).view([-1]);
        let v = Vec::<f32>::try_from(&mean).map_err(|e| e.to_string())?;
        Ok([v[0], v[1], v[2]])
    }
}

impl Policy for LearnedPolicy {
    fn name(&self) -> &'static str {
        self.name
    }

    fn frame(&self) -> &'static str {
        LearnedPolicy::frame(self).name()
    }

    fn needs_truth(&self) -> bool {
        self.uses_objects() && self.source == ObjectSource::Privileged
    }

    fn needs_dynamics(&self) -> bool {
        self.uses_objects() && self.source == ObjectSource::Predicted
    }

    fn reset(&mut self) {
        self.reset_history();
    }

    fn act(&mut self, input: &PolicyInput<'_>) -> Result<[f64; 3], PolicyError> {
        let name = self.name;
        let model = |message: String| PolicyError::Model {
            policy: name,
            message,
        };
        let img = input.image;
        if img.encoding != "rgb8" {
            return Err(model(format!(
                "image encoding {:?}, expected rgb8",
                img.encoding
            )));
        }
        let rows = match (self.needs_truth(), input.projectiles, input.gate) {
            (true, Some(p), Some(g)) => {
                Some(privileged_rows_in(p, g, self.p_max, self.row_frame()))
            }
            (true, _, _) => {
                return Err(PolicyError::MissingInput {
                    policy: name,
                    input: "/visdyn/projectiles + /visdyn/target_gate",
                })
            }
            (false, _, _) => None,
        };
        let predicted = match (self.needs_dynamics(), input.dynamics) {
            (true, Some(d)) => Some((d.tokens.as_slice(), d.token_presence.as_slice())),
            (true, None) => {
                return Err(PolicyError::MissingInput {
                    policy: name,
                    input: "/visdyn/dynamics",
                })
            }
            (false, _) => None,
        };
        let frame = Frame {
            image: &img.data,
            height: img.height as usize,
            width: img.width as usize,
            privileged: rows
                .as_ref()
                .map(|r| (r.rows.as_slice(), r.mask.as_slice())),
            predicted,
            futures: input
                .dynamics
                .filter(|d| !d.horizons_s.is_empty())
                .map(|d| (d.horizons_s.as_slice(), d.predicted_positions.as_slice())),
            prev_action: input.prev_action.map(|v| v as f32),
        };
        let a = self.act_frame(&frame).map_err(model)?;
        Ok(a.map(f64::from))
    }
}

/// One estimate of [`LearnedDynamics::estimate_window_full`].
#[derive(Debug, Clone)]
pub struct WindowEstimate {
    /// `(P_max + 1) * token_dim`: projectile slots, then the gate.
    pub tokens: Vec<f32>,
    /// `P_max + 1` presence probabilities (the gate's is 1).
    pub presence: Vec<f32>,
    /// `(P_max + 1) * d_model`: the decoder's query outputs.
    pub queries: Vec<f32>,
}

/// The dynamics module of a checkpoint folder (`dynamics.*` + `dynamics_encoder.*`).
pub struct LearnedDynamics {
    dynamics: Checkpoint<Dynamics>,
    encoder: FrameEncoder,
    /// Anticipation heads on the decoder queries (`anticipation.*` in the
    /// folder, from `train anticipation`), when there are any.
    anticipation: Option<Checkpoint<Anticipation>>,
    /// Image tokens of the frames of the window, by header stamp (ns), oldest first.
    cache: VecDeque<(i64, Tensor)>,
}

impl LearnedDynamics {
    /// Loads the dynamics module and its encoder from `dir`.
    pub fn load(dir: &Path, dinov2_weights: Option<&Path>) -> Result<Self, LoadError> {
        let base = require(dir, "dynamics", "the dynamics module checkpoint (phase 2)")?;
        let dynamics = Checkpoint::<Dynamics>::load(&base, Device::Cpu).map_err(model_err)?;
        let encoder = FrameEncoder::load(dir, "dynamics_encoder", dinov2_weights)?;
        let mismatch = |message| LoadError::Mismatch {
            dir: dir.to_path_buf(),
            message,
        };
        let mut module = Self::new(dynamics, encoder).map_err(mismatch)?;
        let (_, json) = paths(&dir.join("anticipation"));
        if json.exists() {
            let base = require(dir, "anticipation", "the anticipation heads")?;
            let head = Checkpoint::<Anticipation>::load(&base, Device::Cpu).map_err(model_err)?;
            module = module.with_anticipation(head).map_err(mismatch)?;
        }
        Ok(module)
    }

    /// The module with anticipation heads (the error says why they do not fit).
    pub fn with_anticipation(mut self, head: Checkpoint<Anticipation>) -> Result<Self, String> {
        let (h, d) = (head.model.config(), self.dynamics.model.config());
        if h.d_model != d.d_model || h.p_max != d.p_max || h.action_dim != d.action_dim {
            return Err(format!(
                "the anticipation heads read d_model {}, p_max {}, action_dim {}; the module has \
                 d_model {}, p_max {}, action_dim {}",
                h.d_model, h.p_max, h.action_dim, d.d_model, d.p_max, d.action_dim
            ));
        }
        self.anticipation = Some(head);
        Ok(self)
    }

    /// The anticipation heads' horizons, s (empty without heads).
    pub fn horizons_s(&self) -> Vec<f64> {
        self.anticipation
            .as_ref()
            .map(|h| h.model.config().horizons_s.clone())
            .unwrap_or_default()
    }

    /// Where each token row's object is now and at each horizon
    /// ([`Predicted::positions`]), from an estimate's decoder queries and the
    /// newest action of its window; `None` without heads.
    pub fn anticipate(
        &self,
        queries: &[f32],
        last_action: [f32; 3],
    ) -> Result<Option<Predicted>, String> {
        let Some(head) = &self.anticipation else {
            return Ok(None);
        };
        let c = head.model.config();
        let q = c.p_max + 1;
        let x = Tensor::from_slice(queries).view([1, q, c.d_model]);
        let a = Tensor::from_slice(&last_action).view([1, 3]);
        let out = tch::no_grad(|| head.model.forward(&x, &a)).map_err(|e| e.to_string())?;
        let out = Vec::<f32>::try_from(&out.contiguous().view([-1])).map_err(|e| e.to_string())?;
        let width = c.out_width() as usize;
        let hz = c.horizons_s.len();
        let mut positions = Vec::with_capacity(q as usize * (1 + hz) * 3);
        for row in out.chunks(width) {
            positions.extend_from_slice(&row[0..3]);
            for k in 0..hz {
                let o = visdyn_models::anticipation::STATE_WIDTH as usize + 3 * k;
                positions.extend_from_slice(&row[o..o + 3]);
            }
        }
        Ok(Some(Predicted {
            horizons_s: c.horizons_s.iter().map(|&h| h as f32).collect(),
            positions,
        }))
    }

    /// The module from models in memory (the trainer's flights on the module it
    /// trains); the error says why the parts do not fit together.
    pub fn new(dynamics: Checkpoint<Dynamics>, encoder: FrameEncoder) -> Result<Self, String> {
        let c = dynamics.model.config();
        if c.image_grid.is_some_and(|g| g != encoder.grid()) {
            return Err(grid_mismatch(
                "dynamics module",
                &encoder,
                c.image_grid,
                c.image_dim,
            ));
        }
        if encoder.dim() != dynamics.model.config().image_dim {
            return Err(format!(
                "the dynamics encoder makes {}-wide tokens, the module takes image_dim {}",
                encoder.dim(),
                dynamics.model.config().image_dim
            ));
        }
        Ok(Self {
            dynamics,
            encoder,
            anticipation: None,
            cache: VecDeque::new(),
        })
    }

    /// N: the pairs the module looks at.
    pub fn history_frames(&self) -> usize {
        self.dynamics.model.config().history_frames as usize
    }

    /// Width of the predicted tokens (the policy's d_model).
    pub fn token_dim(&self) -> usize {
        self.dynamics.model.config().token_dim as usize
    }

    /// The estimate from the last pairs (oldest first; at most N used, fewer at an
    /// episode's start: the missing older frames are masked out, as in training).
    /// `frames` are (rgb8, height, width, the action before the frame);
    /// returns `(P_max + 1) * token_dim` tokens and `P_max + 1` presence
    /// probabilities (the gate's is 1).
    pub fn estimate_window(
        &self,
        frames: &[(Tensor, [f32; 3])],
    ) -> Result<(Vec<f32>, Vec<f32>), String> {
        let e = self.estimate_window_full(frames)?;
        Ok((e.tokens, e.presence))
    }

    /// [`Self::estimate_window`] with the decoder's query outputs (what
    /// anticipation heads read).
    pub fn estimate_window_full(
        &self,
        frames: &[(Tensor, [f32; 3])],
    ) -> Result<WindowEstimate, String> {
        let n = self.history_frames();
        let used = &frames[frames.len().saturating_sub(n)..];
        if used.is_empty() {
            return Err("no frames".into());
        }
        let pad = n - used.len();
        let first = &used[0].0; // (1, tokens, dim)
        let mut tokens: Vec<Tensor> = (0..pad).map(|_| first.zeros_like()).collect();
        tokens.extend(used.iter().map(|(t, _)| t.shallow_clone()));
        let mut actions: Vec<f32> = vec![0.0; 3 * pad];
        for (_, a) in used {
            actions.extend_from_slice(a);
        }
        let valid: Vec<f32> = (0..n).map(|i| if i < pad { 0.0 } else { 1.0 }).collect();
        let image_tokens = Tensor::stack(&tokens, 1); // (1, n, tokens, dim)
        let actions = Tensor::from_slice(&actions).view([1, n as i64, 3]);
        let mask = Tensor::from_slice(&valid).view([1, n as i64]);
        let out = tch::no_grad(|| {
            self.dynamics
                .model
                .forward(&image_tokens, &actions, Some(&mask))
        })
        .map_err(|e| e.to_string())?;
        let presence = Tensor::cat(
            &[
                out.presence_logits.sigmoid(),
                Tensor::ones([1, 1], (Kind::Float, Device::Cpu)),
            ],
            1,
        );
        let to_vec =
            |t: &Tensor| Vec::<f32>::try_from(&t.to_kind(Kind::Float).contiguous().view([-1]));
        Ok(WindowEstimate {
            tokens: to_vec(&out.tokens).map_err(|e| e.to_string())?,
            presence: to_vec(&presence).map_err(|e| e.to_string())?,
            queries: to_vec(&out.queries).map_err(|e| e.to_string())?,
        })
    }

    /// One frame's image tokens (for [`Self::estimate_window`]).
    pub fn encode(&self, rgb8: &[u8], height: usize, width: usize) -> Result<Tensor, String> {
        self.encoder.encode(rgb8, height, width)
    }
}

fn stamp_nanos(h: &visdyn_msgs::std_msgs::Header) -> i64 {
    i64::from(h.stamp.sec) * 1_000_000_000 + i64::from(h.stamp.nanosec)
}

impl DynamicsModel for LearnedDynamics {
    fn id(&self) -> &'static str {
        "learned"
    }

    fn needs_truth(&self) -> bool {
        false
    }

    fn estimate(&mut self, input: &DynamicsInput<'_>) -> Result<Estimate, DynamicsError> {
        let failed = |message: String| DynamicsError::Model {
            model: "learned",
            message,
        };
        let n = self.history_frames();
        let window: Vec<_> = input.window.iter().collect();
        let used = &window[window.len().saturating_sub(n)..];
        // Keep the tokens of the frames still in the window; encode the new ones.
        let keep: Vec<i64> = used.iter().map(|p| stamp_nanos(&p.image.header)).collect();
        self.cache.retain(|(s, _)| keep.contains(s));
        let mut frames = Vec::with_capacity(used.len());
        for p in used {
            let s = stamp_nanos(&p.image.header);
            let tokens = match self.cache.iter().find(|(k, _)| *k == s) {
                Some((_, t)) => t.shallow_clone(),
                None => {
                    let img = &p.image;
                    if img.encoding != "rgb8" {
                        return Err(failed(format!(
                            "image encoding {:?}, expected rgb8",
                            img.encoding
                        )));
                    }
                    let t = self
                        .encoder
                        .encode(&img.data, img.height as usize, img.width as usize)
                        .map_err(failed)?;
                    self.cache.push_back((s, t.shallow_clone()));
                    t
                }
            };
            frames.push((tokens, p.action.map(|v| v as f32)));
        }
        let e = self.estimate_window_full(&frames).map_err(failed)?;
        let last_action = frames.last().map_or([0.0; 3], |(_, a)| *a);
        let predicted = self.anticipate(&e.queries, last_action).map_err(failed)?;
        Ok(Estimate {
            tokens: e.tokens,
            presence: e.presence,
            dim: self.token_dim(),
            predicted,
        })
    }
}
