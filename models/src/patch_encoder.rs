//! The small trainable patch encoder: the CPU default vision encoder.
//!
//! ImageNet normalization, conv1 (3 -> stem_channels, 3x3, stride 2, pad 1), GELU,
//! conv2 (stem_channels -> dim, kernel = stride = patch_size / 2), flatten to tokens,
//! learned position embedding, LayerNorm. One token per `patch_size` x `patch_size`
//! pixels. PyTorch reference: `PatchEncoder` in models/parity/gen_parity.py.

use tch::{nn, Tensor};

use crate::check::{self, Dim};
use crate::config::PatchEncoderConfig;
use crate::error::Result;
use crate::layers::{imagenet_normalize, layer_norm, LN_EPS};

#[derive(Debug)]
pub struct PatchEncoder {
    config: PatchEncoderConfig,
    conv1: nn::Conv2D,
    conv2: nn::Conv2D,
    pos_embed: Tensor,
    norm: nn::LayerNorm,
}

impl PatchEncoder {
    /// Variables under `p`: `conv1.{weight,bias}`, `conv2.{weight,bias}`, `pos_embed`,
    /// `norm.{weight,bias}`.
    pub fn new(p: &nn::Path, config: &PatchEncoderConfig) -> Result<Self> {
        config.validate()?;
        let c = config;
        let conv1 = nn::conv2d(
            p / "conv1",
            3,
            c.stem_channels,
            3,
            nn::ConvConfig {
                stride: 2,
                padding: 1,
                ..Default::default()
            },
        );
        let half = c.patch_size / 2;
        let conv2 = nn::conv2d(
            p / "conv2",
            c.stem_channels,
            c.dim,
            half,
            nn::ConvConfig {
                stride: half,
                ..Default::default()
            },
        );
        let pos_embed = p.var(
            "pos_embed",
            &[1, c.num_tokens(), c.dim],
            nn::Init::Randn {
                mean: 0.0,
                stdev: 0.02,
            },
        );
        let norm = layer_norm(p / "norm", c.dim, LN_EPS);
        Ok(Self {
            config: config.clone(),
            conv1,
            conv2,
            pos_embed,
            norm,
        })
    }

    pub fn config(&self) -> &PatchEncoderConfig {
        &self.config
    }

    /// images `(batch, 3, image_height, image_width)` float32 in [0, 1] ->
    /// tokens `(batch, num_tokens, dim)`.
    pub fn forward(&self, images: &Tensor) -> Result<Tensor> {
        let c = &self.config;
        check::float_input(
            "images",
            images,
            &[
                ("batch", Dim::Any),
                ("channels", Dim::Is(3)),
                ("height", Dim::Is(c.image_height)),
                ("width", Dim::Is(c.image_width)),
            ],
        )?;
        check::in_range(
            "images",
            images,
            0.0,
            1.0,
            " (images are float32 in [0, 1])",
        )?;
        Ok(self.forward_unchecked(images))
    }

    /// [`Self::forward`] without the input checks (for training loops whose inputs are
    /// known good).
    pub fn forward_unchecked(&self, images: &Tensor) -> Tensor {
        let x = imagenet_normalize(images).apply(&self.conv1).gelu("none");
        let x = self.conv2_as_matmul(&x) + &self.pos_embed;
        x.apply(&self.norm)
    }

    /// conv2 (kernel = stride = k, no padding: non-overlapping patches) as one
    /// matmul over the flattened patches, straight into token order:
    /// `(batch, stem, h', w')` -> `(batch, tokens, dim)`, tokens row-major as
    /// the conv's `flatten(2).transpose(1, 2)` gives them. The same function
    /// of the same `conv2.*` weights (to float rounding); libtorch's CPU conv
    /// took 4x longer for this shape (issue 26: 2.5 ms against 0.6 ms for a
    /// batch of 2 at 16-pixel patches).
    fn conv2_as_matmul(&self, x: &Tensor) -> Tensor {
        let s = x.size(); // (b, c, h', w')
        let k = self.config.patch_size / 2;
        let (gh, gw) = (s[2] / k, s[3] / k);
        let patches = x
            .view([s[0], s[1], gh, k, gw, k])
            .permute([0, 2, 4, 1, 3, 5])
            .reshape([s[0], gh * gw, s[1] * k * k]);
        let w = self.conv2.ws.view([self.config.dim, -1]); // (dim, c k k)
        let y = patches.matmul(&w.tr());
        match &self.conv2.bs {
            Some(b) => y + b,
            None => y,
        }
    }
}
