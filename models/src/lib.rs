//! visdyn's learned models in tch (libtorch 2.13): vision encoders (a small
//! trainable patch encoder, the CPU default, and frozen DINOv2), the privileged
//! encoder, the transformer policy with its baseline variants, the DETR-style dynamics
//! module, and safetensors checkpoints whose tensor names are the PyTorch state_dict
//! keys of the reference in `models/parity/gen_parity.py`. See docs/models.md.
//!
//! Conventions: float32; shapes `(batch, ...)`; images `(batch, 3, h, w)` in [0, 1];
//! every public `forward` checks its inputs (shape, dtype, finiteness) and returns a
//! [`ModelError`] instead of letting libtorch panic; `forward_unchecked` skips the
//! checks. Gradients are on unless the caller wraps the call in `tch::no_grad`
//! (DINOv2 always runs without).

pub mod anticipation;
pub(crate) mod check;
pub mod checkpoint;
pub mod config;
pub mod dinov2;
pub mod dynamics;
pub mod encoder;
pub mod error;
pub(crate) mod layers;
pub mod patch_encoder;
pub mod policy;
pub mod privileged;

pub use anticipation::{Anticipation, AnticipationConfig, TokenForecast, TokenForecastConfig};
pub use checkpoint::{Checkpoint, Model};
pub use config::{
    CommandFrame, Dinov2Config, DynamicsConfig, Ordering, PatchEncoderConfig, PolicyConfig,
    PolicyVariant, PrivilegedConfig, SPEED_CAP_BEFORE_FIELD_MPS,
};
pub use dinov2::Dinov2;
pub use dynamics::{Dynamics, DynamicsOutput};
pub use encoder::{images_from_hwc_u8, images_from_rgb8, VisionEncoder};
pub use error::{CheckpointError, ConfigError, ModelError, Result};
pub use layers::{imagenet_normalize, IMAGENET_MEAN, IMAGENET_STD};
pub use patch_encoder::PatchEncoder;
pub use policy::{ObjectTokens, Policy, PolicyInput, PolicyOutput};
pub use privileged::PrivilegedEncoder;

/// Number of trainable parameters (elements) in a var store.
pub fn parameter_count(vs: &tch::nn::VarStore) -> i64 {
    vs.variables().values().map(|t| t.numel() as i64).sum()
}
