//! Transformer building blocks shared by the policy and the dynamics module.
//!
//! Pre-LN blocks; attention through libtorch's `scaled_dot_product_attention`; the
//! variable names are those of the PyTorch reference (models/parity/gen_parity.py).

use tch::{nn, Tensor};

/// LayerNorm epsilon of our own models (PyTorch's default).
pub(crate) const LN_EPS: f64 = 1e-5;

pub(crate) fn layer_norm(p: nn::Path, dim: i64, eps: f64) -> nn::LayerNorm {
    nn::layer_norm(
        p,
        vec![dim],
        nn::LayerNormConfig {
            eps,
            ..Default::default()
        },
    )
}

/// fc1 -> GELU (exact) -> fc2.
#[derive(Debug)]
pub(crate) struct Mlp {
    fc1: nn::Linear,
    fc2: nn::Linear,
}

impl Mlp {
    pub(crate) fn new(p: nn::Path, dim: i64, hidden: i64, out: i64) -> Self {
        let fc1 = nn::linear(&p / "fc1", dim, hidden, Default::default());
        let fc2 = nn::linear(&p / "fc2", hidden, out, Default::default());
        Self { fc1, fc2 }
    }

    pub(crate) fn forward(&self, x: &Tensor) -> Tensor {
        x.apply(&self.fc1).gelu("none").apply(&self.fc2)
    }
}

/// A key mask `(batch, keys)` bool (true = attend) as sdpa wants it: `(batch, 1, 1, keys)`.
pub(crate) fn attention_mask(keep: &Tensor) -> Tensor {
    keep.unsqueeze(1).unsqueeze(1)
}

/// Scaled dot-product attention, `(batch, heads, queries | keys, head_dim)`,
/// no dropout, not causal; `mask` from [`attention_mask`].
fn attend(q: &Tensor, k: &Tensor, v: &Tensor, mask: Option<&Tensor>) -> Tensor {
    Tensor::scaled_dot_product_attention(q, k, v, mask, 0.0, false, None, false)
}

/// Multi-head self-attention with a fused `qkv` projection.
#[derive(Debug)]
pub(crate) struct SelfAttention {
    qkv: nn::Linear,
    proj: nn::Linear,
    heads: i64,
}

impl SelfAttention {
    pub(crate) fn new(p: nn::Path, dim: i64, heads: i64) -> Self {
        let qkv = nn::linear(&p / "qkv", dim, 3 * dim, Default::default());
        let proj = nn::linear(&p / "proj", dim, dim, Default::default());
        Self { qkv, proj, heads }
    }

    /// x `(batch, tokens, dim)`, mask from [`attention_mask`].
    pub(crate) fn forward(&self, x: &Tensor, mask: Option<&Tensor>) -> Tensor {
        let s = x.size();
        let (b, t, d) = (s[0], s[1], s[2]);
        // (3, batch, heads, tokens, head_dim)
        let qkv = x
            .apply(&self.qkv)
            .reshape([b, t, 3, self.heads, d / self.heads])
            .permute([2, 0, 3, 1, 4]);
        let o = attend(&qkv.get(0), &qkv.get(1), &qkv.get(2), mask); // (batch, heads, tokens, head_dim)
        o.transpose(1, 2).reshape([b, t, d]).apply(&self.proj)
    }

    /// [`Self::forward`]'s output for the first token only, `(batch, 1, dim)`:
    /// its query against every token's key and value. The same function for
    /// that row (the fused `qkv` weight split into its q and kv rows); rounding
    /// differs, matmul shapes do.
    pub(crate) fn forward_first(&self, x: &Tensor, mask: Option<&Tensor>) -> Tensor {
        let s = x.size();
        let (b, t, d) = (s[0], s[1], s[2]);
        let hd = d / self.heads;
        let (w, bias) = (&self.qkv.ws, self.qkv.bs.as_ref());
        // (batch, heads, 1, head_dim)
        let q = x
            .narrow(1, 0, 1)
            .linear(&w.narrow(0, 0, d), bias.map(|b| b.narrow(0, 0, d)))
            .reshape([b, 1, self.heads, hd])
            .transpose(1, 2);
        // (2, batch, heads, tokens, head_dim)
        let kv = x
            .linear(&w.narrow(0, d, 2 * d), bias.map(|b| b.narrow(0, d, 2 * d)))
            .reshape([b, t, 2, self.heads, hd])
            .permute([2, 0, 3, 1, 4]);
        let o = attend(&q, &kv.get(0), &kv.get(1), mask); // (batch, heads, 1, head_dim)
        o.transpose(1, 2).reshape([b, 1, d]).apply(&self.proj)
    }
}

/// Multi-head cross-attention: queries from `x`, keys/values from `memory`.
#[derive(Debug)]
pub(crate) struct CrossAttention {
    q: nn::Linear,
    kv: nn::Linear,
    proj: nn::Linear,
    heads: i64,
}

impl CrossAttention {
    pub(crate) fn new(p: nn::Path, dim: i64, heads: i64) -> Self {
        let q = nn::linear(&p / "q", dim, dim, Default::default());
        let kv = nn::linear(&p / "kv", dim, 2 * dim, Default::default());
        let proj = nn::linear(&p / "proj", dim, dim, Default::default());
        Self { q, kv, proj, heads }
    }

    /// x `(batch, queries, dim)`, memory `(batch, keys, dim)`.
    pub(crate) fn forward(&self, x: &Tensor, memory: &Tensor, mask: Option<&Tensor>) -> Tensor {
        let s = x.size();
        let (b, t, d) = (s[0], s[1], s[2]);
        let keys = memory.size()[1];
        let hd = d / self.heads;
        let q = x
            .apply(&self.q)
            .reshape([b, t, self.heads, hd])
            .transpose(1, 2);
        // (2, batch, heads, keys, head_dim)
        let kv = memory
            .apply(&self.kv)
            .reshape([b, keys, 2, self.heads, hd])
            .permute([2, 0, 3, 1, 4]);
        let o = attend(&q, &kv.get(0), &kv.get(1), mask);
        o.transpose(1, 2).reshape([b, t, d]).apply(&self.proj)
    }
}

/// Pre-LN encoder block: x + attn(norm1(x)); x + mlp(norm2(x)).
#[derive(Debug)]
pub(crate) struct Block {
    norm1: nn::LayerNorm,
    attn: SelfAttention,
    norm2: nn::LayerNorm,
    mlp: Mlp,
}

impl Block {
    pub(crate) fn new(p: nn::Path, dim: i64, heads: i64, mlp_ratio: i64) -> Self {
        Self {
            norm1: layer_norm(&p / "norm1", dim, LN_EPS),
            attn: SelfAttention::new(&p / "attn", dim, heads),
            norm2: layer_norm(&p / "norm2", dim, LN_EPS),
            mlp: Mlp::new(&p / "mlp", dim, dim * mlp_ratio, dim),
        }
    }

    /// `(batch, tokens, dim)` -> same.
    pub(crate) fn forward(&self, x: &Tensor, mask: Option<&Tensor>) -> Tensor {
        let x = x + self.attn.forward(&x.apply(&self.norm1), mask);
        &x + self.mlp.forward(&x.apply(&self.norm2))
    }

    /// [`Self::forward`]'s first token only, `(batch, 1, dim)`: what a readout
    /// of the last block's first token needs (its attention over every token,
    /// its residual and MLP), ~1/tokens of the block's query, projection and
    /// MLP work.
    pub(crate) fn forward_first(&self, x: &Tensor, mask: Option<&Tensor>) -> Tensor {
        let x0 = x.narrow(1, 0, 1) + self.attn.forward_first(&x.apply(&self.norm1), mask);
        &x0 + self.mlp.forward(&x0.apply(&self.norm2))
    }
}

/// Pre-LN DETR-style decoder block: query self-attention, cross-attention to the
/// memory, MLP.
#[derive(Debug)]
pub(crate) struct DecoderBlock {
    norm1: nn::LayerNorm,
    self_attn: SelfAttention,
    norm2: nn::LayerNorm,
    cross_attn: CrossAttention,
    norm3: nn::LayerNorm,
    mlp: Mlp,
}

impl DecoderBlock {
    pub(crate) fn new(p: nn::Path, dim: i64, heads: i64, mlp_ratio: i64) -> Self {
        Self {
            norm1: layer_norm(&p / "norm1", dim, LN_EPS),
            self_attn: SelfAttention::new(&p / "self_attn", dim, heads),
            norm2: layer_norm(&p / "norm2", dim, LN_EPS),
            cross_attn: CrossAttention::new(&p / "cross_attn", dim, heads),
            norm3: layer_norm(&p / "norm3", dim, LN_EPS),
            mlp: Mlp::new(&p / "mlp", dim, dim * mlp_ratio, dim),
        }
    }

    /// x `(batch, queries, dim)`, memory `(batch, keys, dim)` -> `(batch, queries, dim)`.
    pub(crate) fn forward(&self, x: &Tensor, memory: &Tensor, mask: Option<&Tensor>) -> Tensor {
        let x = x + self.self_attn.forward(&x.apply(&self.norm1), None);
        let x = &x + self.cross_attn.forward(&x.apply(&self.norm2), memory, mask);
        &x + self.mlp.forward(&x.apply(&self.norm3))
    }
}

/// ImageNet mean/std normalization of `(batch, 3, h, w)` images in [0, 1].
pub fn imagenet_normalize(images: &Tensor) -> Tensor {
    let opts = (tch::Kind::Float, images.device());
    let mean = Tensor::from_slice(&IMAGENET_MEAN)
        .to_device(opts.1)
        .view([1, 3, 1, 1]);
    let std = Tensor::from_slice(&IMAGENET_STD)
        .to_device(opts.1)
        .view([1, 3, 1, 1]);
    (images - mean) / std
}

/// ImageNet channel means (RGB), as DINOv2 and torchvision use.
pub const IMAGENET_MEAN: [f32; 3] = [0.485, 0.456, 0.406];
/// ImageNet channel standard deviations (RGB).
pub const IMAGENET_STD: [f32; 3] = [0.229, 0.224, 0.225];
