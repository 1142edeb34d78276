//! Self-supervised pretraining of the vision encoder (`train encoder`): a small
//! ViT with DINOv2's architecture ([`visdyn_models::Dinov2`], so the result loads
//! through the same interface as the published weights), trained by DINO's
//! student-teacher self-distillation with iBOT's masked-patch objective on the
//! simulator's frames ([`crate::frames`]). Frozen afterwards (docs/training.md).
//!
//! One step, batch B of source frames:
//! - two global crops (random resized, `dino.global_scale` of the area, to the
//!   encoder's `image_size`) and `dino.local_crops` local ones (`local_scale`, to
//!   `local_size`), each with its own photometric jitter (brightness, contrast,
//!   saturation, a colour tint, grayscale): the lighting preset's changes are
//!   what the features should ignore; no flips (the gate's bearing is signal);
//! - the teacher (EMA of the student, no gradients) encodes the global crops;
//!   its CLS and patch outputs go through its head, are centred (a running mean,
//!   `center_momentum`) and sharpened (softmax at `teacher_temp`, warmed up to
//!   `teacher_temp_final`);
//! - the student encodes every crop, its global crops with random patches
//!   replaced by the mask token (`mask_prob` of the images, `mask_ratio` of
//!   their patches); DINO loss: cross-entropy of each teacher global view
//!   against every other student view's CLS (softmax at `student_temp`); iBOT
//!   loss: the same between the teacher's and the student's patch outputs on the
//!   masked patches of the same view (one head shared by CLS and patches);
//! - AdamW (decoupled weight decay, cosine `weight_decay` -> `weight_decay_final`,
//!   none on biases and norms), learning rate linear warm-up then cosine to
//!   `min_lr`, per-parameter gradient-norm clip, the head's last layer frozen the
//!   first `freeze_last_layer_steps`; then the teacher moves to `m * teacher +
//!   (1 - m) * student` with m from `ema_start` to 1 (cosine).
//!
//! Every random draw of step k comes from libtorch's generator seeded with
//! `iteration_seed(run.seed, k)` (the batch from a per-epoch permutation seeded
//! the same way), so a `--resume` from a checkpoint continues bit-exact: the
//! checkpoint holds student, teacher, both heads, Adam's moments, the centres
//! and the CSV lengths. The run writes `metrics.csv` (loss terms, schedules,
//! the teacher's entropy and feature spread: collapse shows as a loss stuck at
//! ln(out_dim) or features with no spread), `probe.csv` (the gate-bearing probe
//! of [`crate::probe`] every `run.probe_every` steps) and, at the end,
//! `encoder.{json,safetensors}`: the teacher's backbone as a `dinov2`
//! checkpoint.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering as AtomicOrdering};
use std::sync::Arc;
use std::time::Instant;

use anyhow::{bail, Context};
use serde::{Deserialize, Serialize};
use tch::{nn, Device, Kind, Tensor};
use visdyn_models::{imagenet_normalize, Checkpoint, Dinov2, Dinov2Config};

use crate::config::{load_toml, parse_toml, ConfigError};
use crate::frames::FrameSet;
use crate::phase1::iteration_seed;
use crate::ppo::Adam;
use crate::run::{self, CheckpointState, Csv};

/// `train/configs/encoder_*.toml`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PretrainConfig {
    pub run: PretrainRun,
    pub data: PretrainData,
    /// The ViT (DINOv2's architecture and names).
    pub model: Dinov2Config,
    pub dino: DinoConfig,
    #[serde(default)]
    pub augment: AugmentConfig,
    pub optim: PretrainOptim,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PretrainRun {
    pub name: String,
    pub seed: u64,
    /// Optimizer steps in all.
    pub steps: u64,
    /// Source frames per step.
    pub batch_size: i64,
    pub torch_threads: i32,
    /// Checkpoint every this many steps (and at the end).
    pub checkpoint_every: u64,
    /// A metrics.csv row every this many steps.
    #[serde(default = "twenty")]
    pub log_every: u64,
    /// The gate-bearing probe every this many steps (0: never; needs data.probe).
    #[serde(default)]
    pub probe_every: u64,
    #[serde(default = "three")]
    pub keep_checkpoints: usize,
}

fn twenty() -> u64 {
    20
}
fn three() -> usize {
    3
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PretrainData {
    /// The pretraining frames (python -m visdyn_bridge.frames).
    pub frames: PathBuf,
    /// The probes' split (`--probe`), for the probe tracked during training.
    #[serde(default)]
    pub probe: Option<PathBuf>,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DinoConfig {
    pub out_dim: i64,
    pub head_hidden: i64,
    pub head_bottleneck: i64,
    pub global_scale: [f64; 2],
    pub local_crops: i64,
    pub local_size: i64,
    pub local_scale: [f64; 2],
    pub student_temp: f64,
    pub teacher_temp: f64,
    pub teacher_temp_final: f64,
    pub teacher_temp_warmup_steps: u64,
    pub center_momentum: f64,
    pub ema_start: f64,
    /// Weight of the iBOT masked-patch loss (0: DINO only, no masking).
    pub ibot_weight: f64,
    pub mask_prob: f64,
    pub mask_ratio: [f64; 2],
    pub freeze_last_layer_steps: u64,
    /// The student's global crops get a photometric jitter of their own: the
    /// teacher's patch targets (iBOT) then come from the same crop under
    /// another colouring, so the patch tokens learn to ignore it. Off: the
    /// student and the teacher see the same pixels (iBOT as published).
    #[serde(default)]
    pub rejitter_student: bool,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct AugmentConfig {
    /// Probability that an image gets the colour jitter.
    pub jitter_prob: f64,
    /// Factors drawn in [1 - x, 1 + x].
    pub brightness: f64,
    pub contrast: f64,
    pub saturation: f64,
    /// Per-channel gain in [1 - x, 1 + x] (the lighting preset's light colour).
    pub tint: f64,
    pub grayscale_prob: f64,
}

impl Default for AugmentConfig {
    fn default() -> Self {
        Self {
            jitter_prob: 0.8,
            brightness: 0.4,
            contrast: 0.4,
            saturation: 0.4,
            tint: 0.15,
            grayscale_prob: 0.2,
        }
    }
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PretrainOptim {
    pub learning_rate: f64,
    pub min_lr: f64,
    pub warmup_steps: u64,
    pub weight_decay: f64,
    pub weight_decay_final: f64,
    /// Per-parameter gradient-norm clip (0: none).
    pub clip_grad: f64,
}

fn cerr(key: &str, message: impl Into<String>) -> ConfigError {
    ConfigError {
        key: key.into(),
        message: message.into(),
    }
}

impl PretrainConfig {
    pub fn from_toml(text: &str, origin: &str) -> anyhow::Result<Self> {
        parse_toml(text, origin, &[], Self::validate)
    }

    pub fn load(path: &Path) -> anyhow::Result<Self> {
        load_toml(path, &[], Self::validate)
    }

    pub fn to_toml(&self) -> String {
        toml::to_string_pretty(self).expect("a PretrainConfig serializes")
    }

    pub fn validate(&self) -> Result<(), ConfigError> {
        let r = &self.run;
        if r.steps < 1 || r.batch_size < 2 || r.torch_threads < 1 || r.checkpoint_every < 1 {
            return Err(cerr(
                "run",
                "steps, checkpoint_every, torch_threads must be >= 1 and batch_size >= 2",
            ));
        }
        if r.log_every < 1 {
            return Err(cerr("run.log_every", "must be >= 1"));
        }
        if r.probe_every > 0 && self.data.probe.is_none() {
            return Err(cerr(
                "run.probe_every",
                "needs data.probe (the probes' frames)",
            ));
        }
        self.model.validate().map_err(|e| {
            cerr(
                &format!("model.{}", e.field.trim_start_matches("dinov2.")),
                e.message,
            )
        })?;
        if self.model.token_pool != 1 {
            return Err(cerr(
                "model.token_pool",
                "pretraining uses every patch token (1)",
            ));
        }
        if self.model.pretrained_image_size != self.model.image_size {
            return Err(cerr(
                "model.pretrained_image_size",
                format!(
                    "must equal image_size ({}) for a model trained here",
                    self.model.image_size
                ),
            ));
        }
        let d = &self.dino;
        for (k, v) in [
            ("out_dim", d.out_dim),
            ("head_hidden", d.head_hidden),
            ("head_bottleneck", d.head_bottleneck),
            ("local_size", d.local_size),
        ] {
            if v < 1 {
                return Err(cerr(&format!("dino.{k}"), format!("must be >= 1, got {v}")));
            }
        }
        if d.local_crops < 0 {
            return Err(cerr("dino.local_crops", "must be >= 0"));
        }
        if d.local_size % self.model.patch_size != 0 {
            return Err(cerr(
                "dino.local_size",
                format!(
                    "must be a multiple of model.patch_size ({}), got {}",
                    self.model.patch_size, d.local_size
                ),
            ));
        }
        for (k, [lo, hi]) in [
            ("global_scale", d.global_scale),
            ("local_scale", d.local_scale),
            ("mask_ratio", d.mask_ratio),
        ] {
            if !(lo > 0.0 && lo <= hi && hi <= 1.0) {
                return Err(cerr(
                    &format!("dino.{k}"),
                    format!("must be 0 < lo <= hi <= 1, got [{lo}, {hi}]"),
                ));
            }
        }
        for (k, v) in [
            ("student_temp", d.student_temp),
            ("teacher_temp", d.teacher_temp),
            ("teacher_temp_final", d.teacher_temp_final),
        ] {
            if !(v.is_finite() && v > 0.0) {
                return Err(cerr(&format!("dino.{k}"), format!("must be > 0, got {v}")));
            }
        }
        for (k, v) in [
            ("center_momentum", d.center_momentum),
            ("ema_start", d.ema_start),
            ("mask_prob", d.mask_prob),
        ] {
            if !(0.0..=1.0).contains(&v) {
                return Err(cerr(
                    &format!("dino.{k}"),
                    format!("must be in [0, 1], got {v}"),
                ));
            }
        }
        if !(d.ibot_weight.is_finite() && d.ibot_weight >= 0.0) {
            return Err(cerr("dino.ibot_weight", "must be >= 0"));
        }
        let a = &self.augment;
        for (k, v, hi) in [
            ("jitter_prob", a.jitter_prob, 1.0),
            ("brightness", a.brightness, 0.9),
            ("contrast", a.contrast, 0.9),
            ("saturation", a.saturation, 0.9),
            ("tint", a.tint, 0.9),
            ("grayscale_prob", a.grayscale_prob, 1.0),
        ] {
            if !(0.0..=hi).contains(&v) {
                return Err(cerr(
                    &format!("augment.{k}"),
                    format!("must be in [0, {hi}], got {v}"),
                ));
            }
        }
        let o = &self.optim;
        for (k, v) in [
            ("learning_rate", o.learning_rate),
            ("min_lr", o.min_lr),
            ("weight_decay", o.weight_decay),
            ("weight_decay_final", o.weight_decay_final),
            ("clip_grad", o.clip_grad),
        ] {
            if !(v.is_finite() && v >= 0.0) {
                return Err(cerr(
                    &format!("optim.{k}"),
                    format!("must be >= 0, got {v}"),
                ));
            }
        }
        Ok(())
    }
}

/// DINO's projection head: MLP (GELU) -> bottleneck -> L2 norm -> weight-normalised
/// linear to `out_dim` (the norm's gain trained: `norm_last_layer` off, as small-scale
/// recipes do).
#[derive(Debug)]
struct Head {
    fc1: nn::Linear,
    fc2: nn::Linear,
    fc3: nn::Linear,
    last_v: Tensor,
    last_g: Tensor,
}

impl Head {
    fn new(p: &nn::Path, dim: i64, c: &DinoConfig) -> Self {
        let init = nn::LinearConfig {
            ws_init: nn::Init::Randn {
                mean: 0.0,
                stdev: 0.02,
            },
            bs_init: Some(nn::Init::Const(0.0)),
            bias: true,
        };
        Self {
            fc1: nn::linear(p / "mlp" / "0", dim, c.head_hidden, init),
            fc2: nn::linear(p / "mlp" / "2", c.head_hidden, c.head_hidden, init),
            fc3: nn::linear(p / "mlp" / "4", c.head_hidden, c.head_bottleneck, init),
            last_v: (p / "last_layer").var(
                "weight_v",
                &[c.out_dim, c.head_bottleneck],
                nn::Init::Randn {
                    mean: 0.0,
                    stdev: 0.02,
                },
            ),
            last_g: (p / "last_layer").var("weight_g", &[c.out_dim, 1], nn::Init::Const(1.0)),
        }
    }

    fn forward(&self, x: &Tensor) -> Tensor {
        let h = x
            .apply(&self.fc1)
            .gelu("none")
            .apply(&self.fc2)
            .gelu("none")
            .apply(&self.fc3);
        let h = &h / h.norm_scalaropt_dim(2.0, [-1], true).clamp_min(1e-12);
        let w = &self.last_g * &self.last_v
            / self
                .last_v
                .norm_scalaropt_dim(2.0, [1], true)
                .clamp_min(1e-12);
        h.matmul(&w.tr())
    }
}

/// Student or teacher: backbone and head, each in a var store of its own (the
/// backbone's names are the HF `Dinov2Model` keys, so it saves as a `dinov2`
/// checkpoint).
struct Net {
    backbone: Checkpoint<Dinov2>,
    head_vs: nn::VarStore,
    head: Head,
}

impl Net {
    fn new(cfg: &PretrainConfig) -> anyhow::Result<Self> {
        let backbone = Checkpoint::<Dinov2>::new(&cfg.model, Device::Cpu)?;
        let head_vs = nn::VarStore::new(Device::Cpu);
        let head = Head::new(&head_vs.root(), cfg.model.hidden_size, &cfg.dino);
        Ok(Self {
            backbone,
            head_vs,
            head,
        })
    }

    /// Sorted `(backbone/..., head/...)` variables.
    fn named(&self) -> Vec<(String, Tensor)> {
        let mut out: Vec<(String, Tensor)> = self
            .backbone
            .vs
            .variables()
            .into_iter()
            .map(|(k, v)| (format!("backbone/{k}"), v))
            .chain(
                self.head_vs
                    .variables()
                    .into_iter()
                    .map(|(k, v)| (format!("head/{k}"), v)),
            )
            .collect();
        out.sort_by(|a, b| a.0.cmp(&b.0));
        out
    }

    /// Normalized crops -> (CLS logits `(b, K)`, patch logits `(b, n, K)`, CLS features).
    fn forward(
        &self,
        x: &Tensor,
        mask: Option<&Tensor>,
        patches: bool,
    ) -> (Tensor, Option<Tensor>, Tensor) {
        let h = self.backbone.model.forward_masked(x, mask);
        let cls = h.select(1, 0);
        let cls_logits = self.head.forward(&cls);
        let patch_logits = patches.then(|| {
            let n = h.size()[1] - 1;
            self.head.forward(&h.narrow(1, 1, n))
        });
        (cls_logits, patch_logits, cls)
    }
}

fn write_named(named: &[(String, Tensor)], path: &Path) -> anyhow::Result<()> {
    Tensor::write_safetensors(named, path).with_context(|| format!("{}", path.display()))
}

fn read_named_into(named: &[(String, Tensor)], path: &Path) -> anyhow::Result<()> {
    let file: std::collections::HashMap<String, Tensor> = Tensor::read_safetensors(path)
        .with_context(|| format!("{}", path.display()))?
        .into_iter()
        .collect();
    tch::no_grad(|| -> anyhow::Result<()> {
        for (name, dst) in named {
            let src = file
                .get(name)
                .with_context(|| format!("{}: no tensor {name}", path.display()))?;
            anyhow::ensure!(
                src.size() == dst.size(),
                "{}: {name} has shape {:?}, the model {:?}",
                path.display(),
                src.size(),
                dst.size()
            );
            dst.shallow_clone().copy_(src);
        }
        Ok(())
    })
}

/// What a finished (or stopped) run reports.
#[derive(Debug, Clone)]
pub struct PretrainReport {
    pub steps_done: u64,
    pub final_loss: f64,
    pub encoder: Option<PathBuf>,
    pub stopped: bool,
}

pub struct PretrainOptions {
    pub run_dir: PathBuf,
    pub resume: bool,
    pub progress: bool,
    pub stop: Arc<AtomicBool>,
}

const METRICS: &str = "metrics.csv";
const PROBE: &str = "probe.csv";
const METRICS_HEADER: &[&str] = &[
    "step",
    "epoch",
    "loss",
    "dino_loss",
    "ibot_loss",
    "lr",
    "weight_decay",
    "momentum",
    "teacher_temp",
    "teacher_entropy",
    "feature_std",
    "images_per_s",
    "wall_s",
];
const PROBE_HEADER: &[&str] = &[
    "step",
    "gate_bearing_err_deg",
    "gate_distance_err_m",
    "wall_s",
];
const STATE_FORMAT: &str = "visdyn-train/encoder-checkpoint";

fn cosine(start: f64, end: f64, k: u64, total: u64) -> f64 {
    let t = (k as f64 / total.max(1) as f64).min(1.0);
    end + (start - end) * 0.5 * (1.0 + (std::f64::consts::PI * t).cos())
}

/// The schedules at step k (0-based): (lr, weight decay, teacher momentum, teacher temp).
pub fn schedules(cfg: &PretrainConfig, k: u64) -> (f64, f64, f64, f64) {
    let o = &cfg.optim;
    let n = cfg.run.steps;
    let lr = if k < o.warmup_steps {
        o.learning_rate * (k + 1) as f64 / o.warmup_steps as f64
    } else {
        cosine(
            o.learning_rate,
            o.min_lr,
            k - o.warmup_steps,
            n.saturating_sub(o.warmup_steps),
        )
    };
    let wd = cosine(o.weight_decay, o.weight_decay_final, k, n);
    let m = cosine(cfg.dino.ema_start, 1.0, k, n);
    let d = &cfg.dino;
    let tt = if k < d.teacher_temp_warmup_steps {
        d.teacher_temp
            + (d.teacher_temp_final - d.teacher_temp) * k as f64
                / d.teacher_temp_warmup_steps as f64
    } else {
        d.teacher_temp_final
    };
    (lr, wd, m, tt)
}

/// Random resized crops of `x` `(b, 3, h, w)` to `size`: area fraction in `scale`,
/// aspect ratio in [3/4, 4/3], bilinear (one batched grid sample).
pub fn random_resized_crop(x: &Tensor, size: i64, scale: [f64; 2]) -> Tensor {
    let b = x.size()[0];
    let opts = (Kind::Float, Device::Cpu);
    let s = Tensor::rand([b], opts) * (scale[1] - scale[0]) + scale[0];
    let (lo, hi) = ((3.0f64 / 4.0).ln(), (4.0f64 / 3.0).ln());
    let r = (Tensor::rand([b], opts) * (hi - lo) + lo).exp();
    let sw = (&s * &r).sqrt().clamp_max(1.0);
    let sh = (&s / &r).sqrt().clamp_max(1.0);
    let cx = (Tensor::rand([b], opts) * 2.0 - 1.0) * (1.0 - &sw);
    let cy = (Tensor::rand([b], opts) * 2.0 - 1.0) * (1.0 - &sh);
    let zero = Tensor::zeros([b], opts);
    let theta = Tensor::stack(
        &[
            Tensor::stack(&[&sw, &zero, &cx], 1),
            Tensor::stack(&[&zero, &sh, &cy], 1),
        ],
        1,
    ); // (b, 2, 3)
    let grid = Tensor::affine_grid_generator(&theta, [b, 3, size, size], false);
    x.grid_sampler(&grid, 0, 1, false) // bilinear, border padding
}

/// Photometric jitter per image (module docs); images stay in [0, 1].
pub fn color_jitter(x: &Tensor, a: &AugmentConfig) -> Tensor {
    let b = x.size()[0];
    let opts = (Kind::Float, Device::Cpu);
    let u = |lo: f64, hi: f64| Tensor::rand([b, 1, 1, 1], opts) * (hi - lo) + lo;
    let on = Tensor::rand([b, 1, 1, 1], opts)
        .lt(a.jitter_prob)
        .to_kind(Kind::Float);
    let pick = |f: Tensor| &on * (f - 1.0) + 1.0; // factor 1 where off
    let gray = |t: &Tensor| {
        (t.select(1, 0) * 0.299 + t.select(1, 1) * 0.587 + t.select(1, 2) * 0.114).unsqueeze(1)
    };
    let mut y = x * pick(u(1.0 - a.brightness, 1.0 + a.brightness));
    let c = pick(u(1.0 - a.contrast, 1.0 + a.contrast));
    let mean = gray(&y).mean_dim([1i64, 2, 3].as_slice(), true, Kind::Float);
    y = (&y - &mean) * c + &mean;
    let s = pick(u(1.0 - a.saturation, 1.0 + a.saturation));
    let g = gray(&y);
    y = (&y - &g) * s + &g;
    let tint = Tensor::rand([b, 3, 1, 1], opts) * (2.0 * a.tint) + (1.0 - a.tint);
    y = &y * (&on * (tint - 1.0) + 1.0);
    y = y.clamp(0.0, 1.0);
    let to_gray = Tensor::rand([b, 1, 1, 1], opts).lt(a.grayscale_prob);
    gray(&y).expand_as(&y).where_self(&to_gray, &y)
}

/// Random patch masks `(b, n)` bool: `mask_prob` of the images, each with a
/// ratio drawn in `mask_ratio` of its n patches (at least one).
pub fn patch_masks(b: i64, n: i64, prob: f64, ratio: [f64; 2]) -> Tensor {
    let opts = (Kind::Float, Device::Cpu);
    let masked = Tensor::rand([b, 1], opts).lt(prob);
    let r = Tensor::rand([b, 1], opts) * (ratio[1] - ratio[0]) + ratio[0];
    let k = (r * n as f64).ceil().clamp_min(1.0); // patches to mask per image
                                                  // rank of each patch in a random order; mask the k lowest
    let order = Tensor::rand([b, n], opts)
        .argsort(1, false)
        .argsort(1, false);
    order
        .to_kind(Kind::Float)
        .lt_tensor(&k)
        .logical_and(&masked)
}

fn entropy(p: &Tensor) -> f64 {
    tch::no_grad(|| {
        (-(p * p.clamp_min(1e-12).log()).sum_dim_intlist([-1i64].as_slice(), false, Kind::Float))
            .mean(Kind::Float)
            .double_value(&[])
    })
}

/// Pretrains (or resumes) the encoder run in `opts.run_dir`.
pub fn train(cfg: &PretrainConfig, opts: &PretrainOptions) -> anyhow::Result<PretrainReport> {
    tch::set_num_threads(cfg.run.torch_threads);
    tch::set_num_interop_threads(1);
    let data = FrameSet::open(
        &cfg.data.frames,
        Some((cfg.model.image_size, cfg.model.image_size)),
    )
    .with_context(|| format!("data.frames ({})", cfg.data.frames.display()))?;
    let probe_data = match &cfg.data.probe {
        Some(p) if cfg.run.probe_every > 0 => Some(
            crate::probe::ProbeData::open(p, Some((cfg.model.image_size, cfg.model.image_size)))
                .with_context(|| format!("data.probe ({})", p.display()))?,
        ),
        _ => None,
    };
    let run_dir = &opts.run_dir;
    let resume_from = run::open_run(run_dir, opts.resume, &cfg.to_toml(), &[METRICS, PROBE])?;

    tch::manual_seed(cfg.run.seed as i64);
    let student = Net::new(cfg)?;
    let teacher = Net::new(cfg)?;
    let s_named = student.named();
    let t_named = teacher.named();
    tch::no_grad(|| {
        for ((_, t), (_, s)) in t_named.iter().zip(&s_named) {
            t.shallow_clone().copy_(s);
        }
    });
    for (_, t) in &t_named {
        let _ = t.shallow_clone().set_requires_grad(false);
    }
    let params: Vec<Tensor> = s_named.iter().map(|(_, t)| t.shallow_clone()).collect();
    let decay: Vec<bool> = s_named
        .iter()
        .map(|(name, t)| !(name.ends_with(".bias") || t.dim() == 1))
        .collect();
    let last_layer: Vec<bool> = s_named
        .iter()
        .map(|(name, _)| name.starts_with("head/last_layer"))
        .collect();
    let mut adam = Adam::new(&params, 1e-8);
    let k_out = cfg.dino.out_dim;
    let mut center = Tensor::zeros([1, k_out], (Kind::Float, Device::Cpu));
    let mut center2 = Tensor::zeros([1, 1, k_out], (Kind::Float, Device::Cpu));

    let mut step: u64 = 0;
    let mut wall_before = 0.0;
    if let Some(ck) = &resume_from {
        let state: CheckpointState =
            serde_json::from_str(&std::fs::read_to_string(ck.join("state.json"))?)
                .with_context(|| format!("{}", ck.join("state.json").display()))?;
        if state.format != STATE_FORMAT {
            bail!(
                "{}: a {:?} checkpoint, not an encoder run's",
                ck.display(),
                state.format
            );
        }
        read_named_into(&s_named, &ck.join("student.safetensors"))?;
        read_named_into(&t_named, &ck.join("teacher.safetensors"))?;
        adam.load_moments(&s_named, &ck.join("optimizer.safetensors"))?;
        adam.restore_step(state.adam_step);
        let c: std::collections::HashMap<String, Tensor> =
            Tensor::read_safetensors(ck.join("center.safetensors"))?
                .into_iter()
                .collect();
        center = c
            .get("center")
            .context("center.safetensors: no center")?
            .copy();
        center2 = c
            .get("center2")
            .context("center.safetensors: no center2")?
            .copy();
        step = state.iteration;
        wall_before = state.wall_s;
        for f in [METRICS, PROBE] {
            let len = state.csv_bytes.get(f).copied().unwrap_or(0);
            if run_dir.join(f).exists() {
                Csv::truncate(&run_dir.join(f), len)?;
            }
        }
    }
    let mut metrics = Csv::open(&run_dir.join(METRICS), METRICS_HEADER)?;
    let mut probe_csv = Csv::open(&run_dir.join(PROBE), PROBE_HEADER)?;

    let n = data.len();
    let b = cfg.run.batch_size.min(n);
    let steps_per_epoch = (n / b).max(1) as u64;
    let total = cfg.run.steps;
    let bar = run::progress_bar(
        opts.progress,
        total,
        step,
        "encoder {bar:30} {pos}/{len} steps {msg} [{elapsed_precise} < {eta_precise}]",
    );
    let t0 = Instant::now();
    let mut window_t = Instant::now();
    let mut window_imgs = 0i64;
    let mut last_loss = f64::NAN;
    let mut perm_epoch = u64::MAX;
    let mut perm = Tensor::zeros([0], (Kind::Int64, Device::Cpu));
    let d = &cfg.dino;
    let g = cfg.model.image_size;
    let n_patches = cfg.model.num_tokens();
    let mut stopped = false;
    while step < total {
        let epoch = step / steps_per_epoch;
        if epoch != perm_epoch {
            tch::manual_seed(iteration_seed(cfg.run.seed ^ 0xE90C_u64, epoch));
            perm = Tensor::randperm(n, (Kind::Int64, Device::Cpu));
            perm_epoch = epoch;
        }
        tch::manual_seed(iteration_seed(cfg.run.seed, step));
        let (lr, wd, momentum, tt) = schedules(cfg, step);
        let idx = perm.narrow(0, ((step % steps_per_epoch) as i64) * b, b);
        let x = data.images_at(&idx);
        let aug = |t: &Tensor| imagenet_normalize(&color_jitter(t, &cfg.augment));
        let crops: Vec<Tensor> = (0..2)
            .map(|_| random_resized_crop(&x, g, d.global_scale))
            .collect();
        let globals: Vec<Tensor> = crops.iter().map(aug).collect();
        let student_globals: Option<Vec<Tensor>> =
            d.rejitter_student.then(|| crops.iter().map(aug).collect());
        let locals: Vec<Tensor> = (0..d.local_crops)
            .map(|_| aug(&random_resized_crop(&x, d.local_size, d.local_scale)))
            .collect();
        let gcat = Tensor::cat(&globals, 0);
        let use_ibot = d.ibot_weight > 0.0;
        let mask = use_ibot.then(|| patch_masks(2 * b, n_patches, d.mask_prob, d.mask_ratio));

        // teacher
        let (t_cls, t_patch, t_feat) = tch::no_grad(|| teacher.forward(&gcat, None, use_ibot));
        let t_probs = ((&t_cls - &center) / tt).softmax(-1, Kind::Float);
        let t_patch_probs = t_patch
            .as_ref()
            .map(|tp| ((tp - &center2) / tt).softmax(-1, Kind::Float));

        // student
        let s_gcat = student_globals.map(|v| Tensor::cat(&v, 0));
        let (s_cls, s_patch, _) =
            student.forward(s_gcat.as_ref().unwrap_or(&gcat), mask.as_ref(), use_ibot);
        let mut s_views: Vec<Tensor> = s_cls.chunk(2, 0);
        if d.local_crops > 0 {
            let lcat = Tensor::cat(&locals, 0);
            let (l_cls, _, _) = student.forward(&lcat, None, false);
            s_views.extend(l_cls.chunk(d.local_crops, 0));
        }
        let s_logp: Vec<Tensor> = s_views
            .iter()
            .map(|v| (v / d.student_temp).log_softmax(-1, Kind::Float))
            .collect();
        let t_views = t_probs.chunk(2, 0);
        let mut dino = Tensor::zeros([], (Kind::Float, Device::Cpu));
        let mut pairs = 0.0;
        for (iq, q) in t_views.iter().enumerate() {
            for (v, lp) in s_logp.iter().enumerate() {
                if v == iq {
                    continue;
                }
                dino += (-(q * lp).sum_dim_intlist([-1i64].as_slice(), false, Kind::Float))
                    .mean(Kind::Float);
                pairs += 1.0;
            }
        }
        let dino = dino / pairs;
        let ibot = match (&s_patch, &t_patch_probs, &mask) {
            (Some(sp), Some(tp), Some(m)) => {
                let lp = (sp / d.student_temp).log_softmax(-1, Kind::Float);
                let per_patch = -(tp * lp).sum_dim_intlist([-1i64].as_slice(), false, Kind::Float); // (2b, n)
                let mf = m.to_kind(Kind::Float);
                let per_image =
                    (&per_patch * &mf).sum_dim_intlist([1i64].as_slice(), false, Kind::Float)
                        / mf.sum_dim_intlist([1i64].as_slice(), false, Kind::Float)
                            .clamp_min(1.0);
                per_image.mean(Kind::Float)
            }
            _ => Tensor::zeros([], (Kind::Float, Device::Cpu)),
        };
        let loss = &dino + &ibot * d.ibot_weight;
        let loss_v = loss.double_value(&[]);
        run::ensure_finite(loss_v, "loss", &format!("step {}", step + 1), run_dir)?;

        for p in &params {
            let mut gr = p.grad();
            if gr.defined() {
                let _ = gr.zero_();
            }
        }
        loss.backward();
        tch::no_grad(|| {
            for (k, p) in params.iter().enumerate() {
                let mut gr = p.grad();
                if !gr.defined() {
                    continue;
                }
                if last_layer[k] && step < d.freeze_last_layer_steps {
                    let _ = gr.zero_();
                    continue;
                }
                if cfg.optim.clip_grad > 0.0 {
                    let norm = gr.norm().double_value(&[]);
                    let c = cfg.optim.clip_grad / (norm + 1e-6);
                    if c < 1.0 {
                        let _ = gr.g_mul_scalar_(c);
                    }
                }
                if decay[k] && wd > 0.0 {
                    let _ = p.shallow_clone().g_mul_scalar_(1.0 - lr * wd);
                }
            }
        });
        adam.step(&params, lr);
        tch::no_grad(|| {
            for ((_, t), (_, s)) in t_named.iter().zip(&s_named) {
                let mut t = t.shallow_clone();
                let _ = t.g_mul_scalar_(momentum);
                let _ = t.g_add_(&(s * (1.0 - momentum)));
            }
            let m = d.center_momentum;
            center = &center * m + t_cls.mean_dim([0i64].as_slice(), true, Kind::Float) * (1.0 - m);
            if let Some(tp) = &t_patch {
                center2 =
                    &center2 * m + tp.mean_dim([0i64, 1].as_slice(), true, Kind::Float) * (1.0 - m);
            }
        });
        step += 1;
        last_loss = loss_v;
        window_imgs += b;
        bar.set_position(step);
        if step.is_multiple_of(cfg.run.log_every) || step == total {
            let ips = window_imgs as f64 / window_t.elapsed().as_secs_f64().max(1e-9);
            window_t = Instant::now();
            window_imgs = 0;
            let feat_std = tch::no_grad(|| {
                let f = &t_feat / t_feat.norm_scalaropt_dim(2.0, [-1], true).clamp_min(1e-12);
                f.std_dim([0i64].as_slice(), true, false)
                    .mean(Kind::Float)
                    .double_value(&[])
            });
            let ibot_v = ibot.double_value(&[]);
            bar.set_message(format!("loss {loss_v:.3} ({ips:.0} img/s)"));
            metrics.row(&[
                step.to_string(),
                epoch.to_string(),
                format!("{loss_v:?}"),
                format!("{:?}", dino.double_value(&[])),
                format!("{ibot_v:?}"),
                format!("{lr:?}"),
                format!("{wd:?}"),
                format!("{momentum:?}"),
                format!("{tt:?}"),
                format!("{:?}", entropy(&t_probs)),
                format!("{feat_std:?}"),
                format!("{ips:.1}"),
                format!("{:.1}", wall_before + t0.elapsed().as_secs_f64()),
            ])?;
        }
        if let Some(pd) = &probe_data {
            if step.is_multiple_of(cfg.run.probe_every) || step == total {
                let r = tch::no_grad(|| {
                    pd.gate_probe(&crate::probe::ProbeEncoder::vit(&teacher.backbone.model))
                })?;
                run::say(
                    &bar,
                    format!(
                        "step {step}: loss {loss_v:.4}, gate probe (nominal) bearing {:.2} deg, distance {:.3} m",
                        r.0, r.1
                    ),
                );
                probe_csv.row(&[
                    step.to_string(),
                    format!("{:?}", r.0),
                    format!("{:?}", r.1),
                    format!("{:.1}", wall_before + t0.elapsed().as_secs_f64()),
                ])?;
            }
        }
        let stop_now = opts.stop.load(AtomicOrdering::SeqCst);
        if step.is_multiple_of(cfg.run.checkpoint_every) || step == total || stop_now {
            let mut csv_bytes = BTreeMap::new();
            csv_bytes.insert(METRICS.to_string(), metrics.flush()?);
            csv_bytes.insert(PROBE.to_string(), probe_csv.flush()?);
            let (tmp, fin) = run::checkpoint_tmp(run_dir, step)?;
            write_named(&s_named, &tmp.join("student.safetensors"))?;
            write_named(&t_named, &tmp.join("teacher.safetensors"))?;
            adam.write_moments(&s_named, &tmp.join("optimizer.safetensors"))?;
            Tensor::write_safetensors(
                &[
                    ("center", center.shallow_clone()),
                    ("center2", center2.shallow_clone()),
                ],
                tmp.join("center.safetensors"),
            )?;
            let state = CheckpointState {
                format: STATE_FORMAT.to_string(),
                version: 1,
                iteration: step,
                global_step: step * b as u64,
                adam_step: adam.step,
                csv_bytes,
                env_cursors: Vec::new(),
                wall_s: wall_before + t0.elapsed().as_secs_f64(),
                prev_targets: Vec::new(),
            };
            run::write_atomic(
                &tmp.join("state.json"),
                serde_json::to_string_pretty(&state)?.as_bytes(),
            )?;
            std::fs::write(tmp.join("config.toml"), cfg.to_toml())?;
            run::publish_checkpoint(&tmp, &fin, cfg.run.keep_checkpoints)?;
        }
        if stop_now && step < total {
            stopped = true;
            break;
        }
    }
    bar.finish_and_clear();
    let encoder = if step >= total {
        let path = run_dir.join("encoder");
        teacher.backbone.save(&path)?;
        Some(path)
    } else {
        None
    };
    Ok(PretrainReport {
        steps_done: step,
        final_loss: last_loss,
        encoder,
        stopped,
    })
}

/// The teacher's backbone of a run's latest checkpoint, as a frozen encoder
/// (for probes of a run still training).
pub fn latest_teacher(run_dir: &Path) -> anyhow::Result<Checkpoint<Dinov2>> {
    let ck = run::latest_checkpoint(run_dir)?
        .with_context(|| format!("{}: no checkpoint yet", run_dir.display()))?;
    let cfg = PretrainConfig::load(&ck.join("config.toml"))?;
    let net = Net::new(&cfg)?;
    read_named_into(&net.named(), &ck.join("teacher.safetensors"))?;
    let mut backbone = net.backbone;
    backbone.vs.freeze();
    Ok(backbone)
}
