//! The encoder's image datasets (`python -m visdyn_bridge.frames`): camera
//! frames recorded once from the simulator, with the labels the probes read.
//!
//! A dataset is a folder with `frames.json` (what the tensors are) and
//! `frames.safetensors` (`images` uint8 `(N, H, W, 3)` rgb8; `privileged` float32
//! `(N, (P + 1) * 9)` and `privileged_mask` `(N, P + 1)`, the heading-frame rows of
//! phase 1, projectiles nearest first and the target gate last; `condition`,
//! `seed`, `step` int64 `(N,)`). [`FrameSet::open`] checks every shape, dtype
//! and the encoding against the JSON, and against the image size the caller's
//! encoder takes, before any work: a mismatch names both shapes.

use std::path::{Path, PathBuf};

use anyhow::{bail, Context};
use serde::Deserialize;
use tch::{Kind, Tensor};

pub const FORMAT: &str = "visdyn-frames";
pub const VERSION: u32 = 1;
/// Width of one privileged row (`TOKEN_WIDTH` of the simulator).
pub const TOKEN_WIDTH: i64 = 9;

/// `frames.json` (the fields the trainer reads; the rest is provenance).
#[derive(Debug, Clone, Deserialize)]
pub struct FramesMeta {
    pub format: String,
    pub version: u32,
    pub encoding: String,
    pub height: i64,
    pub width: i64,
    pub count: i64,
    pub split: String,
    pub conditions: Vec<String>,
    pub p_max: i64,
    pub token_width: i64,
    pub frame: String,
    #[serde(default)]
    pub probe_train_episodes: i64,
}

/// A loaded dataset.
#[derive(Debug)]
pub struct FrameSet {
    pub dir: PathBuf,
    pub meta: FramesMeta,
    /// uint8 `(N, H, W, 3)`.
    pub images: Tensor,
    /// float32 `(N, (P + 1) * 9)`.
    pub privileged: Tensor,
    /// float32 `(N, P + 1)`.
    pub privileged_mask: Tensor,
    /// int64 `(N,)`: index into `meta.conditions`.
    pub condition: Tensor,
    /// int64 `(N,)`.
    pub seed: Tensor,
}

impl FrameSet {
    /// Opens `dir`, checking it against the encoder's input size `expect`
    /// `(height, width)` (`None`: any size, for encoders that resize).
    pub fn open(dir: &Path, expect: Option<(i64, i64)>) -> anyhow::Result<Self> {
        let json = dir.join("frames.json");
        let text = std::fs::read_to_string(&json).with_context(|| {
            format!(
                "{}: no frame dataset here (record one: python -m visdyn_bridge.frames)",
                json.display()
            )
        })?;
        let meta: FramesMeta =
            serde_json::from_str(&text).with_context(|| format!("{}", json.display()))?;
        if meta.format != FORMAT || meta.version != VERSION {
            bail!(
                "{}: format {:?} version {}, expected {FORMAT:?} version {VERSION}",
                json.display(),
                meta.format,
                meta.version
            );
        }
        if meta.encoding != "rgb8" {
            bail!(
                "{}: frames are {:?}, the encoders take rgb8 (H x W x 3 bytes)",
                json.display(),
                meta.encoding
            );
        }
        if meta.token_width != TOKEN_WIDTH || meta.frame != "heading" {
            bail!(
                "{}: labels are {} wide in the {:?} frame, expected {TOKEN_WIDTH} in \"heading\"",
                json.display(),
                meta.token_width,
                meta.frame
            );
        }
        if let Some((h, w)) = expect {
            if (meta.height, meta.width) != (h, w) {
                bail!(
                    "{}: frames are {}x{} rgb8, the encoder takes {h}x{w}",
                    dir.display(),
                    meta.height,
                    meta.width
                );
            }
        }
        let file = dir.join("frames.safetensors");
        let mut tensors: std::collections::HashMap<String, Tensor> =
            Tensor::read_safetensors(&file)
                .with_context(|| format!("{}: unreadable (truncated?)", file.display()))?
                .into_iter()
                .collect();
        let mut take = |name: &str, kind: Kind, shape: Vec<i64>| -> anyhow::Result<Tensor> {
            let t = tensors
                .remove(name)
                .with_context(|| format!("{}: no tensor {name:?}", file.display()))?;
            if t.kind() != kind || t.size() != shape {
                bail!(
                    "{}: {name} is {:?} {:?}, frames.json says {:?} {:?}",
                    file.display(),
                    t.kind(),
                    t.size(),
                    kind,
                    shape
                );
            }
            Ok(t)
        };
        let n = meta.count;
        let slots = meta.p_max + 1;
        let images = take("images", Kind::Uint8, vec![n, meta.height, meta.width, 3])?;
        let privileged = take("privileged", Kind::Float, vec![n, slots * TOKEN_WIDTH])?;
        let privileged_mask = take("privileged_mask", Kind::Float, vec![n, slots])?;
        let condition = take("condition", Kind::Int64, vec![n])?;
        let seed = take("seed", Kind::Int64, vec![n])?;
        if n < 1 {
            bail!("{}: the dataset holds no frames", dir.display());
        }
        let k = meta.conditions.len() as i64;
        let (lo, hi) = (
            condition.min().int64_value(&[]),
            condition.max().int64_value(&[]),
        );
        if lo < 0 || hi >= k {
            bail!(
                "{}: condition index {lo}..{hi} outside the {k} named",
                file.display()
            );
        }
        Ok(Self {
            dir: dir.to_path_buf(),
            meta,
            images,
            privileged,
            privileged_mask,
            condition,
            seed,
        })
    }

    pub fn len(&self) -> i64 {
        self.meta.count
    }

    pub fn is_empty(&self) -> bool {
        self.meta.count == 0
    }

    /// float32 `(batch, 3, H, W)` in [0, 1] of the frames at `index` (int64).
    pub fn images_at(&self, index: &Tensor) -> Tensor {
        self.images
            .index_select(0, index)
            .permute([0, 3, 1, 2])
            .to_kind(Kind::Float)
            / 255.0
    }

    /// The target gate's row `(N, 9)`: (x, y, z) m in the heading frame, ..., distance.
    pub fn gate_rows(&self) -> Tensor {
        self.privileged
            .narrow(1, self.meta.p_max * TOKEN_WIDTH, TOKEN_WIDTH)
    }

    /// Projectile slot `i` (nearest first): rows `(N, 9)` and presence `(N,)`.
    pub fn projectile_rows(&self, i: i64) -> (Tensor, Tensor) {
        (
            self.privileged.narrow(1, i * TOKEN_WIDTH, TOKEN_WIDTH),
            self.privileged_mask.select(1, i),
        )
    }

    /// Indices (int64) of the frames under condition `name` (empty if none).
    pub fn indices_of(&self, name: &str) -> Tensor {
        match self.meta.conditions.iter().position(|c| c == name) {
            Some(k) => self.condition.eq(k as i64).nonzero().squeeze_dim(1),
            None => Tensor::zeros([0], (Kind::Int64, tch::Device::Cpu)),
        }
    }
}
