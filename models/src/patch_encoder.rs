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
        let x = imagenet_normalize(images).apply(&self.conv1);
        // The GELU after the patch gather, not before: elementwise, so the same
        // function (the nodes' contiguous input: the same tokens bit for bit; the
        // trainer's channels-last frames: to float rounding,
        // `tests::gelu_after_the_gather_keeps_the_nodes_tokens`), and its
        // backward gets the matmul's contiguous gradient (libtorch's vectorized
        // kernel) instead of the gather's strided one, which ran its scalar loop
        // (one libm erff per element: ~19% of a DAgger iteration's trainer
        // samples, research/0050).
        let x = self.conv2_on_patches(&Self::patches(&x, self.config.patch_size).gelu("none"));
        (x + &self.pos_embed).apply(&self.norm)
    }

    /// conv2 (kernel = stride = k, no padding: non-overlapping patches) as one
    /// matmul over the flattened patches, straight into token order. The same
    /// function of the same `conv2.*` weights (to float rounding); libtorch's
    /// CPU conv took 4x longer for this shape (issue 26: 2.5 ms against 0.6 ms
    /// for a batch of 2 at 16-pixel patches). First the gather:
    /// `(batch, stem, h', w')` -> `(batch, tokens, stem k k)`, tokens row-major
    /// as the conv's `flatten(2).transpose(1, 2)` gives them (a contiguous copy).
    fn patches(x: &Tensor, patch_size: i64) -> Tensor {
        let s = x.size(); // (b, c, h', w')
        let k = patch_size / 2;
        let (gh, gw) = (s[2] / k, s[3] / k);
        x.view([s[0], s[1], gh, k, gw, k])
            .permute([0, 2, 4, 1, 3, 5])
            .reshape([s[0], gh * gw, s[1] * k * k])
    }

    /// Then the matmul: `(batch, tokens, stem k k)` -> `(batch, tokens, dim)`.
    fn conv2_on_patches(&self, patches: &Tensor) -> Tensor {
        let w = self.conv2.ws.view([self.config.dim, -1]); // (dim, c k k)
        let y = patches.matmul(&w.tr());
        match &self.conv2.bs {
            Some(b) => y + b,
            None => y,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use tch::{nn::VarStore, Device, Kind};

    fn encoder(vs: &VarStore) -> PatchEncoder {
        encoder_p(vs, 16)
    }

    fn encoder_p(vs: &VarStore, patch_size: i64) -> PatchEncoder {
        let c = PatchEncoderConfig {
            image_height: 64,
            image_width: 64,
            patch_size,
            stem_channels: 32,
            dim: 64,
        };
        PatchEncoder::new(&vs.root(), &c).unwrap()
    }

    /// The order before research/0050: GELU on conv1's output, then the gather.
    fn forward_gelu_first(e: &PatchEncoder, images: &Tensor) -> Tensor {
        let x = imagenet_normalize(images).apply(&e.conv1).gelu("none");
        let x = e.conv2_on_patches(&PatchEncoder::patches(&x, e.config.patch_size));
        (x + &e.pos_embed).apply(&e.norm)
    }

    /// The nodes' input (`images_from_rgb8`: contiguous NCHW) gives the same
    /// tokens as before the move, bit for bit. The trainer's (HWC bytes
    /// permuted: channels-last) rounds differently: libtorch's GELU on a
    /// channels-last tensor is not the kernel it runs on the contiguous patches
    /// (and conv1 already rounds by layout: trainer and nodes never agreed bit
    /// for bit).
    #[test]
    fn gelu_after_the_gather_keeps_the_nodes_tokens() {
        tch::manual_seed(7);
        for threads in [1, 2] {
            tch::set_num_threads(threads);
            for p in [16, 8] {
                let vs = VarStore::new(Device::Cpu);
                let e = encoder_p(&vs, p);
                // the nodes' batch (1), the rollout's (2), odd, and a minibatch (128)
                for b in [1, 2, 3, 128] {
                    let hwc = Tensor::rand([b, 64, 64, 3], (Kind::Float, Device::Cpu));
                    let channels_last = hwc.permute([0, 3, 1, 2]);
                    let nchw = channels_last.contiguous();
                    let [new, old, new_cl, old_cl] = tch::no_grad(|| {
                        [
                            e.forward_unchecked(&nchw),
                            forward_gelu_first(&e, &nchw),
                            e.forward_unchecked(&channels_last),
                            forward_gelu_first(&e, &channels_last),
                        ]
                    });
                    let at = format!("{threads} threads, patch {p}, batch {b}");
                    assert_eq!(new.size(), [b, (64 / p) * (64 / p), 64]);
                    assert!(new.equal(&old), "{at}: the nodes' tokens changed");
                    let diff = (&new_cl - &old_cl).abs().max().double_value(&[]);
                    assert!(diff < 1e-5, "{at}: the trainer's tokens moved by {diff}");
                }
            }
        }
    }

    #[test]
    fn gelu_after_the_gather_has_the_same_gradient() {
        tch::manual_seed(8);
        let vs = VarStore::new(Device::Cpu);
        let e = encoder(&vs);
        let images = Tensor::rand([16, 3, 64, 64], (Kind::Float, Device::Cpu));
        // d(sum of squares)/d(conv1's weight), without touching any stored grad
        let grads = |f: &dyn Fn() -> Tensor| {
            let loss = f().square().sum(Kind::Float);
            Tensor::run_backward(&[loss], &[&e.conv1.ws], false, false).remove(0)
        };
        let new = grads(&|| e.forward_unchecked(&images));
        let old = grads(&|| forward_gelu_first(&e, &images));
        // the two backward kernels round erf differently: equal to float rounding
        let scale = old.abs().max().double_value(&[]);
        let diff = (&new - &old).abs().max().double_value(&[]);
        assert!(
            scale > 0.0 && diff <= 1e-4 * scale,
            "diff {diff} of scale {scale}"
        );
    }
}
