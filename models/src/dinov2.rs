//! DINOv2 (ViT-S/14, ViT-B/14 by config), frozen, as Hugging Face `transformers`'
//! `Dinov2Model` computes it.
//!
//! Variable names are the `Dinov2Model` state_dict keys of transformers 5
//! (`embeddings.cls_token`, `encoder.layer.{i}.attention.q_proj.weight`, ...). Written
//! here rather than on `tch::vision::dinov2`, whose names follow the torch hub
//! (`blocks.{i}.attn.qkv`), which panics on bad input and has no `mask_token` (so a HF
//! file would not load strictly). [`Dinov2::load`] also reads the two other published
//! layouts, renaming on the fly: the HF hub files (`facebook/dinov2-small`: names
//! `attention.attention.query`, `attention.output.dense`, optional `dinov2.` prefix)
//! and torch hub exports (`blocks.{i}.attn.qkv` split into q/k/v, `ls1.gamma`, ...).
//!
//! Preprocessing ([`Dinov2::patch_tokens`]): images `(batch, 3, h, w)` float32 in
//! [0, 1] are resized (bicubic, antialiased) to `image_size` (a multiple of 14) when
//! their size differs, then ImageNet-normalized. Position embeddings trained at
//! `pretrained_image_size` are interpolated (bicubic) to the patch grid, as HF does.

use std::collections::HashMap;
use std::path::Path;

use tch::{nn, Device, Tensor};

use crate::check::{self, Dim};
use crate::checkpoint::{self, read_tensors};
use crate::config::Dinov2Config;
use crate::error::{CheckpointError, ModelError, Result};
use crate::layers::{imagenet_normalize, layer_norm};

#[derive(Debug)]
struct Layer {
    norm1: nn::LayerNorm,
    q_proj: nn::Linear,
    k_proj: nn::Linear,
    v_proj: nn::Linear,
    o_proj: nn::Linear,
    layer_scale1: Tensor,
    norm2: nn::LayerNorm,
    fc1: nn::Linear,
    fc2: nn::Linear,
    layer_scale2: Tensor,
}

impl Layer {
    fn new(p: nn::Path, c: &Dinov2Config) -> Self {
        let d = c.hidden_size;
        let a = &p / "attention";
        let lin = |q: nn::Path, i, o| nn::linear(q, i, o, Default::default());
        Self {
            norm1: layer_norm(&p / "norm1", d, c.layer_norm_eps),
            q_proj: lin(&a / "q_proj", d, d),
            k_proj: lin(&a / "k_proj", d, d),
            v_proj: lin(&a / "v_proj", d, d),
            o_proj: lin(&a / "o_proj", d, d),
            layer_scale1: (&p / "layer_scale1").var("lambda1", &[d], nn::Init::Const(1.0)),
            norm2: layer_norm(&p / "norm2", d, c.layer_norm_eps),
            fc1: lin(&p / "mlp" / "fc1", d, d * c.mlp_ratio),
            fc2: lin(&p / "mlp" / "fc2", d * c.mlp_ratio, d),
            layer_scale2: (&p / "layer_scale2").var("lambda1", &[d], nn::Init::Const(1.0)),
        }
    }

    fn forward(&self, x: &Tensor, heads: i64) -> Tensor {
        let s = x.size();
        let (b, t, d) = (s[0], s[1], s[2]);
        let hd = d / heads;
        let h = x.apply(&self.norm1);
        let split = |l: &nn::Linear| h.apply(l).view([b, t, heads, hd]).transpose(1, 2);
        let (q, k, v) = (
            split(&self.q_proj),
            split(&self.k_proj),
            split(&self.v_proj),
        );
        let scale = (hd as f64).powf(-0.5);
        let o = Tensor::scaled_dot_product_attention::<Tensor>(
            &q, &k, &v, None, 0.0, false, scale, false,
        );
        // (batch, heads, tokens, head_dim) -> (batch, tokens, d)
        let o = o.transpose(1, 2).reshape([b, t, d]).apply(&self.o_proj);
        let x = o * &self.layer_scale1 + x;
        let m = x
            .apply(&self.norm2)
            .apply(&self.fc1)
            .gelu("none")
            .apply(&self.fc2);
        m * &self.layer_scale2 + x
    }
}

#[derive(Debug)]
pub struct Dinov2 {
    config: Dinov2Config,
    cls_token: Tensor,
    mask_token: Tensor,
    position_embeddings: Tensor,
    projection: nn::Conv2D,
    layers: Vec<Layer>,
    layernorm: nn::LayerNorm,
}

impl Dinov2 {
    /// Variables under `p`: the HF `Dinov2Model` state_dict keys.
    pub fn new(p: &nn::Path, config: &Dinov2Config) -> Result<Self> {
        config.validate()?;
        let c = config;
        let d = c.hidden_size;
        let e = p / "embeddings";
        let init = nn::Init::Randn {
            mean: 0.0,
            stdev: 0.02,
        };
        let g = c.pretrained_image_size / c.patch_size;
        let projection = nn::conv2d(
            &e / "patch_embeddings" / "projection",
            3,
            d,
            c.patch_size,
            nn::ConvConfig {
                stride: c.patch_size,
                ..Default::default()
            },
        );
        Ok(Self {
            config: config.clone(),
            cls_token: e.var("cls_token", &[1, 1, d], init),
            mask_token: e.var("mask_token", &[1, d], nn::Init::Const(0.0)),
            position_embeddings: e.var("position_embeddings", &[1, g * g + 1, d], init),
            projection,
            layers: (0..c.num_hidden_layers)
                .map(|i| Layer::new(p / "encoder" / "layer" / i, c))
                .collect(),
            layernorm: layer_norm(p / "layernorm", d, c.layer_norm_eps),
        })
    }

    /// A frozen DINOv2 from a safetensors file in any of the three layouts (module
    /// docs), checked tensor by tensor against `config`; returns the var store (frozen)
    /// with the model.
    pub fn load(
        path: &Path,
        config: &Dinov2Config,
        device: Device,
    ) -> Result<(nn::VarStore, Self)> {
        let mut vs = nn::VarStore::new(device);
        let model = Self::new(&vs.root(), config)?;
        let tensors = canonical_names(read_tensors(path)?, path)?;
        checkpoint::copy_into(&vs, tensors, path, IGNORED_PREFIXES)?;
        vs.freeze();
        Ok((vs, model))
    }

    pub fn config(&self) -> &Dinov2Config {
        &self.config
    }

    /// The model itself: pixel_values `(batch, 3, h, w)` (normalized; h, w multiples of
    /// patch_size) -> last_hidden_state `(batch, 1 + (h / 14) * (w / 14), hidden)`
    /// (CLS token first), as HF `Dinov2Model(pixel_values).last_hidden_state`.
    pub fn forward_pixels(&self, pixel_values: &Tensor) -> Result<Tensor> {
        let s = check::float_input(
            "pixel_values",
            pixel_values,
            &[
                ("batch", Dim::Any),
                ("channels", Dim::Is(3)),
                ("height", Dim::Any),
                ("width", Dim::Any),
            ],
        )?;
        let ps = self.config.patch_size;
        if s[2] % ps != 0 || s[3] % ps != 0 {
            return Err(ModelError::Input {
                input: "pixel_values",
                message: format!(
                    "height and width must be multiples of {ps}, got {}x{}",
                    s[2], s[3]
                ),
            });
        }
        Ok(tch::no_grad(|| self.forward_pixels_unchecked(pixel_values)))
    }

    fn forward_pixels_unchecked(&self, pixel_values: &Tensor) -> Tensor {
        self.forward_masked(pixel_values, None)
    }

    /// The model with gradients, for self-supervised pretraining: normalized
    /// pixel_values `(batch, 3, h, w)` (h, w multiples of patch_size; not checked)
    /// -> `(batch, 1 + patches, hidden)`, CLS first. `mask` `(batch, patches)` bool:
    /// the patch embeddings where it is true are replaced by the learned
    /// `mask_token` (iBOT / DINOv2's masked-patch objective).
    pub fn forward_masked(&self, pixel_values: &Tensor, mask: Option<&Tensor>) -> Tensor {
        let s = pixel_values.size();
        let (b, h, w) = (s[0], s[2], s[3]);
        let emb = pixel_values
            .apply(&self.projection)
            .flatten(2, -1)
            .transpose(1, 2); // (b, n, d)
        let emb = match mask {
            Some(m) => self
                .mask_token
                .unsqueeze(0)
                .expand_as(&emb)
                .where_self(&m.unsqueeze(-1), &emb),
            None => emb,
        };
        let x = Tensor::cat(&[self.cls_token.expand([b, -1, -1], false), emb], 1);
        let mut x = &x + self.interpolate_pos_encoding(x.size()[1] - 1, h, w);
        for layer in &self.layers {
            x = layer.forward(&x, self.config.num_attention_heads);
        }
        x.apply(&self.layernorm)
    }

    fn interpolate_pos_encoding(&self, num_patches: i64, h: i64, w: i64) -> Tensor {
        let pos = &self.position_embeddings;
        let num_positions = pos.size()[1] - 1;
        if num_patches == num_positions && h == w {
            return pos.shallow_clone();
        }
        let d = self.config.hidden_size;
        let ps = self.config.patch_size;
        let side = (num_positions as f64).sqrt() as i64;
        let class_pos = pos.narrow(1, 0, 1);
        let patch_pos = pos
            .narrow(1, 1, num_positions)
            .reshape([1, side, side, d])
            .permute([0, 3, 1, 2]);
        let patch_pos = patch_pos.upsample_bicubic2d([h / ps, w / ps], false, None, None);
        let patch_pos = patch_pos.permute([0, 2, 3, 1]).reshape([1, -1, d]);
        Tensor::cat(&[class_pos, patch_pos], 1)
    }

    /// The encoder interface: images `(batch, 3, h, w)` float32 in [0, 1] (any size) ->
    /// patch tokens `(batch, num_tokens, hidden)` (CLS dropped, pooled by `token_pool`).
    pub fn patch_tokens(&self, images: &Tensor) -> Result<Tensor> {
        check::float_input(
            "images",
            images,
            &[
                ("batch", Dim::Any),
                ("channels", Dim::Is(3)),
                ("height", Dim::Any),
                ("width", Dim::Any),
            ],
        )?;
        check::in_range(
            "images",
            images,
            0.0,
            1.0,
            " (images are float32 in [0, 1])",
        )?;
        Ok(tch::no_grad(|| {
            let x = self.forward_pixels_unchecked(&self.preprocess(images));
            let x = x.narrow(1, 1, x.size()[1] - 1);
            let k = self.config.token_pool;
            if k == 1 {
                return x;
            }
            let s = x.size();
            let (b, d, g) = (s[0], s[2], self.config.grid());
            let grid = x.transpose(1, 2).reshape([b, d, g, g]);
            grid.avg_pool2d([k, k], [k, k], [0, 0], false, true, None)
                .flatten(2, -1)
                .transpose(1, 2)
        }))
    }

    /// Resize to `image_size` (bicubic, antialiased) and ImageNet-normalize.
    pub fn preprocess(&self, images: &Tensor) -> Tensor {
        let s = self.config.image_size;
        let size = images.size();
        let images = if size[2] != s || size[3] != s {
            images.internal_upsample_bicubic2d_aa([s, s], false, None, None)
        } else {
            images.shallow_clone()
        };
        imagenet_normalize(&images)
    }
}

/// Tensors of published checkpoints that the backbone does not use.
pub(crate) const IGNORED_PREFIXES: &[&str] = &["head.", "linear_head.", "classifier."];

/// Renames the HF hub and torch hub layouts to the transformers 5 names.
pub(crate) fn canonical_names(
    tensors: Vec<(String, Tensor)>,
    path: &Path,
) -> Result<Vec<(String, Tensor)>, CheckpointError> {
    let map: HashMap<String, Tensor> = tensors
        .into_iter()
        .map(|(k, v)| {
            (
                k.strip_prefix("dinov2.").map(str::to_string).unwrap_or(k),
                v,
            )
        })
        .collect();
    if map.contains_key("pos_embed") || map.keys().any(|k| k.starts_with("blocks.")) {
        return from_torch_hub(map, path);
    }
    Ok(map
        .into_iter()
        .map(|(k, v)| {
            let k = k
                .replace("attention.attention.query", "attention.q_proj")
                .replace("attention.attention.key", "attention.k_proj")
                .replace("attention.attention.value", "attention.v_proj")
                .replace("attention.output.dense", "attention.o_proj");
            (k, v)
        })
        .collect())
}

fn from_torch_hub(
    map: HashMap<String, Tensor>,
    path: &Path,
) -> Result<Vec<(String, Tensor)>, CheckpointError> {
    let mut out = Vec::with_capacity(map.len() + 32);
    for (k, v) in map {
        let top = match k.as_str() {
            "cls_token" => Some("embeddings.cls_token".to_string()),
            "mask_token" => Some("embeddings.mask_token".to_string()),
            "pos_embed" => Some("embeddings.position_embeddings".to_string()),
            "patch_embed.proj.weight" => {
                Some("embeddings.patch_embeddings.projection.weight".to_string())
            }
            "patch_embed.proj.bias" => {
                Some("embeddings.patch_embeddings.projection.bias".to_string())
            }
            "norm.weight" => Some("layernorm.weight".to_string()),
            "norm.bias" => Some("layernorm.bias".to_string()),
            _ => None,
        };
        if let Some(name) = top {
            out.push((name, v));
            continue;
        }
        let Some(rest) = k.strip_prefix("blocks.") else {
            out.push((k, v)); // reported as unexpected (e.g. register_tokens) unless ignored
            continue;
        };
        let Some((idx, field)) = rest.split_once('.') else {
            out.push((k, v));
            continue;
        };
        let layer = format!("encoder.layer.{idx}.");
        if let Some(wb) = field.strip_prefix("attn.qkv.") {
            let parts = v.f_chunk(3, 0).map_err(|source| CheckpointError::Torch {
                path: path.to_path_buf(),
                name: k.clone(),
                source,
            })?;
            if parts.len() != 3 {
                return Err(CheckpointError::ShapeMismatch {
                    path: path.to_path_buf(),
                    name: k.clone(),
                    expected: vec![-1],
                    got: v.size(),
                });
            }
            for (n, t) in ["q", "k", "v"].iter().zip(parts) {
                out.push((format!("{layer}attention.{n}_proj.{wb}"), t.contiguous()));
            }
            continue;
        }
        let renamed = if let Some(wb) = field.strip_prefix("attn.proj.") {
            format!("attention.o_proj.{wb}")
        } else if field == "ls1.gamma" {
            "layer_scale1.lambda1".to_string()
        } else if field == "ls2.gamma" {
            "layer_scale2.lambda1".to_string()
        } else {
            field.to_string() // norm1, norm2, mlp.fc1, mlp.fc2 keep their names
        };
        out.push((format!("{layer}{renamed}"), v));
    }
    Ok(out)
}
