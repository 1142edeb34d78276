//! Serde configs of every model, with validation that names the offending field.
//!
//! The JSON written beside each checkpoint is exactly one of these (see
//! [`crate::checkpoint`]); unknown fields are rejected. The defaults are the CPU
//! defaults of the project (docs/models.md); `models/parity/gen_parity.py` holds the
//! same defaults for the PyTorch reference.

use serde::{Deserialize, Serialize};

use crate::error::ConfigError;

type Check = Result<(), ConfigError>;

fn positive(field: &str, value: i64) -> Check {
    if value <= 0 {
        return Err(ConfigError::new(field, format!("must be > 0, got {value}")));
    }
    Ok(())
}

fn heads_divide(prefix: &str, dim: i64, heads: i64, dim_name: &str) -> Check {
    positive(&format!("{prefix}.num_heads"), heads)?;
    if dim % heads != 0 {
        return Err(ConfigError::new(
            format!("{prefix}.num_heads"),
            format!("must divide {dim_name} ({dim}), got {heads}"),
        ));
    }
    Ok(())
}

/// The small trainable patch encoder (the CPU default vision encoder): a two-layer
/// conv stem turning a `(3, image_height, image_width)` image into
/// `(image_height / patch_size) * (image_width / patch_size)` tokens of `dim`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PatchEncoderConfig {
    /// Input image height, pixels (the simulator's camera: 64).
    pub image_height: i64,
    /// Input image width, pixels (the simulator's camera: 64).
    pub image_width: i64,
    /// Pixels per token side; even (conv1 has stride 2, conv2 stride patch_size / 2).
    pub patch_size: i64,
    /// Channels of the first conv layer.
    pub stem_channels: i64,
    /// Token width.
    pub dim: i64,
}

impl Default for PatchEncoderConfig {
    fn default() -> Self {
        Self {
            image_height: 64,
            image_width: 64,
            patch_size: 8,
            stem_channels: 32,
            dim: 64,
        }
    }
}

impl PatchEncoderConfig {
    /// Tokens per image.
    pub fn num_tokens(&self) -> i64 {
        (self.image_height / self.patch_size) * (self.image_width / self.patch_size)
    }

    pub fn validate(&self) -> Check {
        let f = "patch_encoder";
        positive(&format!("{f}.patch_size"), self.patch_size)?;
        if self.patch_size % 2 != 0 {
            return Err(ConfigError::new(
                format!("{f}.patch_size"),
                format!("must be even, got {}", self.patch_size),
            ));
        }
        for (name, v) in [
            ("image_height", self.image_height),
            ("image_width", self.image_width),
        ] {
            positive(&format!("{f}.{name}"), v)?;
            if v % self.patch_size != 0 {
                return Err(ConfigError::new(
                    format!("{f}.{name}"),
                    format!(
                        "must be a multiple of patch_size ({}), got {v}",
                        self.patch_size
                    ),
                ));
            }
        }
        positive(&format!("{f}.stem_channels"), self.stem_channels)?;
        positive(&format!("{f}.dim"), self.dim)
    }
}

/// DINOv2 (Hugging Face `Dinov2Config` names where they exist). ViT-S/14 by default.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Dinov2Config {
    /// Token width: 384 (ViT-S/14), 768 (ViT-B/14).
    pub hidden_size: i64,
    pub num_hidden_layers: i64,
    pub num_attention_heads: i64,
    pub mlp_ratio: i64,
    pub patch_size: i64,
    /// Image size the position embeddings were trained at (518 for the published
    /// weights: a 37 x 37 grid); other sizes interpolate them (bicubic).
    pub pretrained_image_size: i64,
    /// Side the input images are resized to (a multiple of patch_size).
    pub image_size: i64,
    pub layer_norm_eps: f64,
    /// Average-pool the patch-token grid by this factor (1: all tokens).
    pub token_pool: i64,
}

impl Default for Dinov2Config {
    fn default() -> Self {
        Self::vit_small_14()
    }
}

impl Dinov2Config {
    /// ViT-S/14 (facebook/dinov2-small, `dinov2_vits14`): 22.1 M parameters.
    pub fn vit_small_14() -> Self {
        Self {
            hidden_size: 384,
            num_hidden_layers: 12,
            num_attention_heads: 6,
            mlp_ratio: 4,
            patch_size: 14,
            pretrained_image_size: 518,
            image_size: 224,
            layer_norm_eps: 1e-6,
            token_pool: 1,
        }
    }

    /// ViT-B/14 (facebook/dinov2-base, `dinov2_vitb14`): 86.6 M parameters.
    pub fn vit_base_14() -> Self {
        Self {
            hidden_size: 768,
            num_attention_heads: 12,
            ..Self::vit_small_14()
        }
    }

    /// Patch-grid side after resizing (before pooling).
    pub fn grid(&self) -> i64 {
        self.image_size / self.patch_size
    }

    /// Tokens per image after pooling.
    pub fn num_tokens(&self) -> i64 {
        let g = self.grid() / self.token_pool;
        g * g
    }

    pub fn validate(&self) -> Check {
        let f = "dinov2";
        positive(&format!("{f}.hidden_size"), self.hidden_size)?;
        positive(&format!("{f}.num_hidden_layers"), self.num_hidden_layers)?;
        heads_divide(f, self.hidden_size, self.num_attention_heads, "hidden_size")?;
        positive(&format!("{f}.mlp_ratio"), self.mlp_ratio)?;
        positive(&format!("{f}.patch_size"), self.patch_size)?;
        for (name, v) in [
            ("pretrained_image_size", self.pretrained_image_size),
            ("image_size", self.image_size),
        ] {
            positive(&format!("{f}.{name}"), v)?;
            if v % self.patch_size != 0 {
                return Err(ConfigError::new(
                    format!("{f}.{name}"),
                    format!(
                        "must be a multiple of patch_size ({}), got {v}",
                        self.patch_size
                    ),
                ));
            }
        }
        if !(self.layer_norm_eps > 0.0 && self.layer_norm_eps < 1.0) {
            return Err(ConfigError::new(
                format!("{f}.layer_norm_eps"),
                format!("must be in (0, 1), got {}", self.layer_norm_eps),
            ));
        }
        positive(&format!("{f}.token_pool"), self.token_pool)?;
        if self.grid() % self.token_pool != 0 {
            return Err(ConfigError::new(
                format!("{f}.token_pool"),
                format!(
                    "must divide the patch grid ({}), got {}",
                    self.grid(),
                    self.token_pool
                ),
            ));
        }
        Ok(())
    }
}

/// The privileged encoder: one MLP shared by every row of the simulator's privileged
/// observation (P_max projectile rows, nearest first, then the target-gate row).
///
/// Row layout (bridge_py/visdyn_bridge/sim/world.py, `TOKEN_WIDTH = 9`): 0-2 relative
/// position (world ENU, m), 3-5 relative velocity (m/s; for the gate: minus the drone's
/// velocity), 6 distance (m), 7-8 gate yaw as (cos, sin) (0 for projectiles).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PrivilegedConfig {
    /// P_max: projectile slots (the simulator's `projectiles.max_in_flight`).
    pub p_max: i64,
    /// Features per row (the simulator's `TOKEN_WIDTH`).
    pub row_features: i64,
    /// Hidden width of the MLP.
    pub hidden: i64,
    /// Output token width (= the policy's d_model).
    pub token_dim: i64,
}

impl Default for PrivilegedConfig {
    fn default() -> Self {
        Self {
            p_max: 3,
            row_features: 9,
            hidden: 64,
            token_dim: 64,
        }
    }
}

impl PrivilegedConfig {
    /// Rows per sample: P_max projectiles + the gate.
    pub fn rows(&self) -> i64 {
        self.p_max + 1
    }

    pub fn validate(&self) -> Check {
        let f = "privileged";
        positive(&format!("{f}.p_max"), self.p_max)?;
        positive(&format!("{f}.row_features"), self.row_features)?;
        positive(&format!("{f}.hidden"), self.hidden)?;
        positive(&format!("{f}.token_dim"), self.token_dim)
    }
}

/// Which tokens the policy sees: the proposed method and the three baselines.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum PolicyVariant {
    /// Proposed: current image + privileged (phase 1) or predicted (phase 2) tokens +
    /// previous action.
    Full,
    /// B1: current image + previous action.
    B1CurrentImage,
    /// B2: the last `history_frames` images + previous action.
    B2ImageHistory,
    /// B3: privileged / predicted tokens + previous action, no image.
    B3NoImage,
}

impl PolicyVariant {
    pub const ALL: [PolicyVariant; 4] = [
        Self::Full,
        Self::B1CurrentImage,
        Self::B2ImageHistory,
        Self::B3NoImage,
    ];

    /// The snake_case name used in configs and file names.
    pub fn name(self) -> &'static str {
        match self {
            Self::Full => "full",
            Self::B1CurrentImage => "b1_current_image",
            Self::B2ImageHistory => "b2_image_history",
            Self::B3NoImage => "b3_no_image",
        }
    }
}

/// The frame of the policy's action and of its privileged rows (the
/// simulator's `control.command_frame`).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum CommandFrame {
    /// World ENU (x east, y north, z up).
    #[default]
    World,
    /// The drone's yaw frame: x forward along the heading, y left, z up (FLU
    /// without roll and pitch); what the body-fixed camera observes.
    Heading,
}

impl CommandFrame {
    /// The name in configs (`world`, `heading`), also the `frame_id` the policy
    /// node stamps its velocity target with.
    pub fn name(self) -> &'static str {
        match self {
            Self::World => "world",
            Self::Heading => "heading",
        }
    }

    pub fn parse(name: &str) -> Result<Self, ConfigError> {
        match name {
            "world" => Ok(Self::World),
            "heading" => Ok(Self::Heading),
            other => Err(ConfigError::new(
                "command_frame",
                format!("expected world or heading, got {other:?}"),
            )),
        }
    }
}

/// The transformer policy.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PolicyConfig {
    pub variant: PolicyVariant,
    /// The frame of the action (vx, vy, vz) and of the privileged rows; checkpoints
    /// without it are world-frame ones.
    #[serde(default)]
    pub frame: CommandFrame,
    /// Images in the input of variant B2 (the others use one or none).
    pub history_frames: i64,
    /// Width of the incoming image tokens (the vision encoder's dim).
    pub image_dim: i64,
    pub d_model: i64,
    pub num_layers: i64,
    pub num_heads: i64,
    /// MLP hidden width = mlp_ratio * d_model.
    pub mlp_ratio: i64,
    /// Action width: (vx, vy, vz), m/s, in `frame`.
    pub action_dim: i64,
    /// Initial log standard deviation of the Gaussian (state-independent parameter).
    pub log_std_init: f64,
    /// The privileged encoder (used by `full` and `b3_no_image`).
    pub privileged: PrivilegedConfig,
    /// The speed cap the policy was trained with, m/s (the sim config's
    /// `control.speed_cap_mps`): its actions are clamped to it when it flies.
    /// Checkpoints written before the field existed load with
    /// [`SPEED_CAP_BEFORE_FIELD_MPS`], the cap every one of them was trained with.
    #[serde(default = "speed_cap_before_field")]
    pub speed_cap_mps: f64,
    /// The patch-token grid (rows, columns) of the image encoder it was trained
    /// with: a loader refuses an encoder with another grid. Absent in
    /// checkpoints written before the field (and for B3, which has no images).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub image_grid: Option<[i64; 2]>,
    /// Future-position tokens (issue 27, item 6): per object row, where it will
    /// be relative to the drone at each of these horizons, s (increasing, at
    /// most [`MAX_FUTURE_HORIZONS`]), as one extra token of type `FUTURE`. From
    /// privileged rows the policy extrapolates them itself (ballistic, the
    /// drone holding its velocity); with predicted tokens they are an input
    /// (the dynamics module's anticipation heads). Empty (the default, and
    /// every checkpoint written before the field): no such tokens.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub future_horizons_s: Vec<f64>,
}

/// Most horizons a policy's future tokens may have.
pub const MAX_FUTURE_HORIZONS: usize = 8;

/// The speed cap of the policy checkpoints written before
/// `PolicyConfig::speed_cap_mps` existed: all were trained with the
/// simulator's default then, 3 m/s. (A fact about those files, not the
/// current default, which is `visdyn_msgs::limits::SPEED_CAP_MPS`; the trainer
/// writes the cap it trained with into every new checkpoint.)
pub const SPEED_CAP_BEFORE_FIELD_MPS: f64 = 3.0;

fn speed_cap_before_field() -> f64 {
    SPEED_CAP_BEFORE_FIELD_MPS
}

impl Default for PolicyConfig {
    fn default() -> Self {
        Self {
            variant: PolicyVariant::Full,
            frame: CommandFrame::World,
            history_frames: 4,
            image_dim: 64,
            d_model: 64,
            num_layers: 2,
            num_heads: 4,
            mlp_ratio: 4,
            action_dim: 3,
            log_std_init: -0.5,
            privileged: PrivilegedConfig::default(),
            speed_cap_mps: SPEED_CAP_BEFORE_FIELD_MPS,
            image_grid: None,
            future_horizons_s: Vec::new(),
        }
    }
}

impl PolicyConfig {
    /// The default config of `variant`.
    pub fn for_variant(variant: PolicyVariant) -> Self {
        Self {
            variant,
            ..Self::default()
        }
    }

    /// Images per sample in the input (0 for B3).
    pub fn image_frames(&self) -> i64 {
        match self.variant {
            PolicyVariant::Full | PolicyVariant::B1CurrentImage => 1,
            PolicyVariant::B2ImageHistory => self.history_frames,
            PolicyVariant::B3NoImage => 0,
        }
    }

    /// Whether the policy takes privileged or predicted object tokens.
    pub fn uses_objects(&self) -> bool {
        matches!(self.variant, PolicyVariant::Full | PolicyVariant::B3NoImage)
    }

    pub fn validate(&self) -> Check {
        let f = "policy";
        positive(&format!("{f}.history_frames"), self.history_frames)?;
        positive(&format!("{f}.image_dim"), self.image_dim)?;
        positive(&format!("{f}.d_model"), self.d_model)?;
        positive(&format!("{f}.num_layers"), self.num_layers)?;
        heads_divide(f, self.d_model, self.num_heads, "d_model")?;
        positive(&format!("{f}.mlp_ratio"), self.mlp_ratio)?;
        positive(&format!("{f}.action_dim"), self.action_dim)?;
        if !self.log_std_init.is_finite() {
            return Err(ConfigError::new(
                format!("{f}.log_std_init"),
                "must be finite",
            ));
        }
        if !(self.speed_cap_mps.is_finite() && self.speed_cap_mps > 0.0) {
            return Err(ConfigError::new(
                format!("{f}.speed_cap_mps"),
                format!("must be finite and > 0, got {}", self.speed_cap_mps),
            ));
        }
        self.privileged
            .validate()
            .map_err(|e| ConfigError::new(format!("{f}.{}", e.field), e.message))?;
        let h = &self.future_horizons_s;
        if !h.is_empty() {
            if !self.uses_objects() {
                return Err(ConfigError::new(
                    format!("{f}.future_horizons_s"),
                    format!(
                        "variant `{}` takes no object tokens, so no future tokens",
                        self.variant.name()
                    ),
                ));
            }
            let ok = h.len() <= MAX_FUTURE_HORIZONS
                && h.iter().all(|x| x.is_finite() && *x > 0.0 && *x <= 10.0)
                && h.windows(2).all(|w| w[0] < w[1]);
            if !ok {
                return Err(ConfigError::new(
                    format!("{f}.future_horizons_s"),
                    format!(
                        "must be 1-{MAX_FUTURE_HORIZONS} increasing horizons in (0, 10] s, got {h:?}"
                    ),
                ));
            }
        }
        if self.privileged.token_dim != self.d_model {
            return Err(ConfigError::new(
                format!("{f}.privileged.token_dim"),
                format!(
                    "must equal d_model ({}), got {}",
                    self.d_model, self.privileged.token_dim
                ),
            ));
        }
        Ok(())
    }
}

/// How the dynamics loss assigns the projectile queries to the target slots.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Ordering {
    /// Query i predicts slot i of the simulator's nearest-first order.
    Canonical,
    /// Permutation-aware (DETR): the assignment of least total cost, found exactly by
    /// enumerating all P_max! assignments (the Hungarian optimum for small P_max).
    Matched,
}

/// Largest P_max the matched loss enumerates (6! = 720 assignments).
pub const MATCHED_MAX_P: i64 = 6;

/// The dynamics module (phase 2): DETR-style encoder-decoder over the last N
/// (image tokens, previous action) pairs predicting the privileged tokens.
///
/// Checkpoints written before `gate_weight` and `image_tokens` were retired
/// (the shipped `models/shipped/vision/dynamics.json` among them) carry those
/// keys; they read only at their neutral values (`gate_weight` 1,
/// `image_tokens` 0), which is how every shipped module was trained: any
/// other value is an error naming the key ([`DynamicsConfigOnDisk`]).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(try_from = "DynamicsConfigOnDisk")]
pub struct DynamicsConfig {
    /// N: (image, action) pairs in the input.
    pub history_frames: i64,
    /// Width of the incoming image tokens (the vision encoder's dim).
    pub image_dim: i64,
    pub d_model: i64,
    pub num_encoder_layers: i64,
    pub num_decoder_layers: i64,
    pub num_heads: i64,
    pub mlp_ratio: i64,
    pub action_dim: i64,
    /// P_max projectile queries (+ one gate query).
    pub p_max: i64,
    /// Width of the predicted tokens (= the policy's d_model).
    pub token_dim: i64,
    pub ordering: Ordering,
    /// Weight of the presence (binary cross-entropy) term of the loss.
    pub presence_weight: f64,
    /// The patch-token grid (rows, columns) of the image encoder it was trained
    /// with (as [`PolicyConfig::image_grid`]); absent in older checkpoints.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub image_grid: Option<[i64; 2]>,
}

/// [`DynamicsConfig`] as checkpoints hold it: the current keys plus the two
/// retired ones, accepted only at their neutral values.
#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct DynamicsConfigOnDisk {
    history_frames: i64,
    image_dim: i64,
    d_model: i64,
    num_encoder_layers: i64,
    num_decoder_layers: i64,
    num_heads: i64,
    mlp_ratio: i64,
    action_dim: i64,
    p_max: i64,
    token_dim: i64,
    ordering: Ordering,
    presence_weight: f64,
    #[serde(default)]
    image_grid: Option<[i64; 2]>,
    /// Retired: the gate token's loss weight (1 = the plain loss).
    #[serde(default)]
    gate_weight: Option<f64>,
    /// Retired: the module's own patch position embedding (0 = none).
    #[serde(default)]
    image_tokens: Option<i64>,
}

impl TryFrom<DynamicsConfigOnDisk> for DynamicsConfig {
    type Error = String;

    fn try_from(d: DynamicsConfigOnDisk) -> std::result::Result<Self, String> {
        if let Some(w) = d.gate_weight.filter(|w| *w != 1.0) {
            return Err(format!(
                "dynamics.gate_weight = {w}: retired (no shipped module uses it); only its \
                 neutral value 1 is accepted"
            ));
        }
        if let Some(n) = d.image_tokens.filter(|n| *n != 0) {
            return Err(format!(
                "dynamics.image_tokens = {n}: the module's own patch position embedding is \
                 retired (no shipped module uses it); only its neutral value 0 is accepted"
            ));
        }
        Ok(Self {
            history_frames: d.history_frames,
            image_dim: d.image_dim,
            d_model: d.d_model,
            num_encoder_layers: d.num_encoder_layers,
            num_decoder_layers: d.num_decoder_layers,
            num_heads: d.num_heads,
            mlp_ratio: d.mlp_ratio,
            action_dim: d.action_dim,
            p_max: d.p_max,
            token_dim: d.token_dim,
            ordering: d.ordering,
            presence_weight: d.presence_weight,
            image_grid: d.image_grid,
        })
    }
}

impl Default for DynamicsConfig {
    fn default() -> Self {
        Self {
            history_frames: 4,
            image_dim: 64,
            d_model: 64,
            num_encoder_layers: 2,
            num_decoder_layers: 2,
            num_heads: 4,
            mlp_ratio: 4,
            action_dim: 3,
            p_max: 3,
            token_dim: 64,
            ordering: Ordering::Matched,
            presence_weight: 1.0,
            image_grid: None,
        }
    }
}

impl DynamicsConfig {
    pub fn validate(&self) -> Check {
        let f = "dynamics";
        positive(&format!("{f}.history_frames"), self.history_frames)?;
        positive(&format!("{f}.image_dim"), self.image_dim)?;
        positive(&format!("{f}.d_model"), self.d_model)?;
        positive(&format!("{f}.num_encoder_layers"), self.num_encoder_layers)?;
        positive(&format!("{f}.num_decoder_layers"), self.num_decoder_layers)?;
        heads_divide(f, self.d_model, self.num_heads, "d_model")?;
        positive(&format!("{f}.mlp_ratio"), self.mlp_ratio)?;
        positive(&format!("{f}.action_dim"), self.action_dim)?;
        positive(&format!("{f}.p_max"), self.p_max)?;
        positive(&format!("{f}.token_dim"), self.token_dim)?;
        if self.ordering == Ordering::Matched && self.p_max > MATCHED_MAX_P {
            return Err(ConfigError::new(
                format!("{f}.ordering"),
                format!(
                    "`matched` supports p_max <= {MATCHED_MAX_P}, got p_max {}",
                    self.p_max
                ),
            ));
        }
        if !(self.presence_weight.is_finite() && self.presence_weight >= 0.0) {
            return Err(ConfigError::new(
                format!("{f}.presence_weight"),
                format!("must be finite and >= 0, got {}", self.presence_weight),
            ));
        }
        Ok(())
    }
}
