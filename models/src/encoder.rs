//! One interface over the vision encoders: images -> patch tokens
//! `(batch, tokens, dim)`.

use tch::{Kind, Tensor};

use crate::dinov2::Dinov2;
use crate::error::{ModelError, Result};
use crate::patch_encoder::PatchEncoder;

/// A vision encoder: the small trainable patch encoder (CPU default) or a frozen
/// DINOv2.
#[derive(Debug)]
pub enum VisionEncoder {
    Patch(PatchEncoder),
    Dinov2(Dinov2),
}

impl VisionEncoder {
    /// images `(batch, 3, h, w)` float32 in [0, 1] -> `(batch, num_tokens, dim)`.
    /// The patch encoder needs its configured size; DINOv2 resizes.
    pub fn encode(&self, images: &Tensor) -> Result<Tensor> {
        match self {
            Self::Patch(m) => m.forward(images),
            Self::Dinov2(m) => m.patch_tokens(images),
        }
    }

    /// Token width.
    pub fn dim(&self) -> i64 {
        match self {
            Self::Patch(m) => m.config().dim,
            Self::Dinov2(m) => m.config().hidden_size,
        }
    }

    /// Tokens per image.
    pub fn num_tokens(&self) -> i64 {
        match self {
            Self::Patch(m) => m.config().num_tokens(),
            Self::Dinov2(m) => m.config().num_tokens(),
        }
    }

    /// Whether the encoder is trained with the policy (DINOv2 stays frozen).
    pub fn is_trainable(&self) -> bool {
        matches!(self, Self::Patch(_))
    }
}

/// One rgb8 image (row-major `height x width x 3` bytes, as sensor_msgs/Image `rgb8`
/// with step = 3 * width) -> `(1, 3, height, width)` float32 in [0, 1].
pub fn images_from_rgb8(data: &[u8], height: i64, width: i64) -> Result<Tensor> {
    let expected = height.max(0) * width.max(0) * 3;
    if height <= 0 || width <= 0 || data.len() as i64 != expected {
        return Err(ModelError::Input {
            input: "rgb8",
            message: format!(
                "{} bytes for a {height}x{width} rgb8 image (expected {expected})",
                data.len()
            ),
        });
    }
    let t = Tensor::from_slice(data).view([1, height, width, 3]);
    images_from_hwc_u8(&t)
}

/// `(batch, h, w, 3)` uint8 -> `(batch, 3, h, w)` float32 in [0, 1].
pub fn images_from_hwc_u8(images: &Tensor) -> Result<Tensor> {
    let s = images.size();
    if s.len() != 4 || s[3] != 3 || s.iter().any(|&d| d <= 0) {
        return Err(ModelError::Shape {
            input: "images",
            expected: "(batch, height, width, 3)".into(),
            got: s,
        });
    }
    if images.kind() != Kind::Uint8 {
        return Err(ModelError::Dtype {
            input: "images",
            expected: Kind::Uint8,
            got: images.kind(),
            hint: "",
        });
    }
    Ok(images
        .f_permute([0, 3, 1, 2])?
        .f_to_kind(Kind::Float)?
        .f_div_scalar(255.0)?
        .f_contiguous()?)
}
