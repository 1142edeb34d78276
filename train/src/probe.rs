//! Linear probes: what an image encoder's patch tokens say about the scene
//! (`train probe`, results/encoder/probes.json).
//!
//! The probes' dataset (`python -m visdyn_bridge.frames --probe`) holds nominal
//! training frames (its first `probe_train_episodes` flights) and test frames:
//! the same seeds flown under every preset. Each encoder's tokens of a frame,
//! flattened (every token, as the policy sees them) and standardised with the
//! training frames' mean and spread, feed ridge regressions:
//! - the target gate's bearing (as cos, sin; the error is the wrapped angle
//!   between the prediction's atan2 and the truth, degrees) and distance (m);
//! - each projectile slot's presence (0/1; accuracy at 0.5, beside the
//!   majority-class rate) and its position (x, y, z) on frames where the slot is
//!   filled (nMSE: mean over axes of MSE / the test frames' variance).
//!
//! The ridge strength of each target is chosen on the training frames alone
//! (the last fifth of their flights held out, a grid of 11 strengths from
//! 1e-4 to 1e4 per feature), then the
//! probe is refit on all training frames; test frames are never used for a
//! choice. Labels come from the recorded truth (phase 1's privileged rows):
//! they score the encoder, never feed it.

use std::path::Path;

use anyhow::{bail, Context};
use serde::Serialize;
use tch::{Device, Kind, Tensor};
use visdyn_models::{checkpoint, Checkpoint, Dinov2, PatchEncoder};

use crate::frames::FrameSet;

/// An encoder under probe.
pub enum ProbeEncoder<'a> {
    Patch(&'a PatchEncoder),
    Vit(&'a Dinov2),
}

impl<'a> ProbeEncoder<'a> {
    pub fn vit(m: &'a Dinov2) -> Self {
        Self::Vit(m)
    }

    /// float32 images `(b, 3, h, w)` in [0, 1] -> tokens `(b, n, d)`.
    pub fn tokens(&self, x: &Tensor) -> anyhow::Result<Tensor> {
        tch::no_grad(|| match self {
            Self::Patch(m) => Ok(m.forward(x)?),
            Self::Vit(m) => Ok(m.patch_tokens(x)?),
        })
    }

    /// The input size it takes (`None`: it resizes).
    pub fn image_size(&self) -> Option<(i64, i64)> {
        match self {
            Self::Patch(m) => Some((m.config().image_height, m.config().image_width)),
            Self::Vit(m) => Some((m.config().image_size, m.config().image_size)),
        }
    }
}

/// An encoder loaded for probing: a checkpoint (`patch_encoder` or `dinov2`
/// kind) or a randomly initialised copy of one's architecture.
pub enum LoadedEncoder {
    Patch(Checkpoint<PatchEncoder>),
    Vit(Checkpoint<Dinov2>),
}

impl LoadedEncoder {
    /// `path` is a checkpoint's base name (`dir/encoder` for `encoder.{json,safetensors}`)
    /// or an encoder run's folder (its latest checkpoint's teacher); `random`:
    /// the same architecture, initialised from `seed`, weights not read.
    pub fn load(path: &Path, random: bool, seed: i64) -> anyhow::Result<Self> {
        if path.join("checkpoints").join("latest").exists() {
            // an encoder run (finished or not): its latest teacher
            anyhow::ensure!(!random, "random: takes a checkpoint, not a run folder");
            return Ok(Self::Vit(crate::pretrain::latest_teacher(path)?));
        }
        let kind = checkpoint::kind_of(path)?;
        let (_, json) = checkpoint::paths(path);
        Ok(match kind.as_str() {
            "patch_encoder" => {
                if random {
                    let c = checkpoint::read_config::<PatchEncoder>(&json)?;
                    tch::manual_seed(seed);
                    Self::Patch(Checkpoint::new(&c, Device::Cpu)?)
                } else {
                    Self::Patch(Checkpoint::load(path, Device::Cpu)?)
                }
            }
            "dinov2" => {
                if random {
                    let c = checkpoint::read_config::<Dinov2>(&json)?;
                    tch::manual_seed(seed);
                    Self::Vit(Checkpoint::new(&c, Device::Cpu)?)
                } else {
                    Self::Vit(Checkpoint::load(path, Device::Cpu)?)
                }
            }
            other => bail!(
                "{}: a {other:?} checkpoint, not an image encoder (patch_encoder or dinov2)",
                json.display()
            ),
        })
    }

    pub fn probe(&self) -> ProbeEncoder<'_> {
        match self {
            Self::Patch(c) => ProbeEncoder::Patch(&c.model),
            Self::Vit(c) => ProbeEncoder::Vit(&c.model),
        }
    }

    pub fn describe(&self) -> serde_json::Value {
        match self {
            Self::Patch(c) => {
                serde_json::json!({"kind": "patch_encoder", "config": c.model.config()})
            }
            Self::Vit(c) => serde_json::json!({"kind": "dinov2", "config": c.model.config()}),
        }
    }
}

/// The probes' frames, split.
pub struct ProbeData {
    pub set: FrameSet,
    /// Indices of the nominal training frames, and which of them the λ choice holds out.
    pub train: Tensor,
    pub fit: Tensor,
    pub holdout: Tensor,
}

impl ProbeData {
    pub fn open(dir: &Path, expect: Option<(i64, i64)>) -> anyhow::Result<Self> {
        let set = FrameSet::open(dir, expect)?;
        if set.meta.split != "probe" || set.meta.probe_train_episodes < 2 {
            bail!(
                "{}: not a probes' dataset (record it with python -m visdyn_bridge.frames --probe --train-episodes N)",
                dir.display()
            );
        }
        let seeds: Vec<i64> = Vec::<i64>::try_from(&set.seed)?;
        let mut distinct: Vec<i64> = seeds.clone();
        distinct.dedup(); // flights are stored in order
        let k = set.meta.probe_train_episodes as usize;
        let train_seeds = &distinct[..k.min(distinct.len())];
        let first_holdout = train_seeds[train_seeds.len() - (train_seeds.len() / 5).max(1)];
        let nominal = set
            .meta
            .conditions
            .iter()
            .position(|c| c == "nominal")
            .unwrap_or(0) as i64;
        let conds: Vec<i64> = Vec::<i64>::try_from(&set.condition)?;
        let (mut train, mut fit, mut holdout) = (vec![], vec![], vec![]);
        for (i, (&s, &c)) in seeds.iter().zip(&conds).enumerate() {
            if c == nominal && train_seeds.contains(&s) {
                train.push(i as i64);
                if s >= first_holdout {
                    holdout.push(i as i64);
                } else {
                    fit.push(i as i64);
                }
            }
        }
        let t = |v: Vec<i64>| Tensor::from_slice(&v);
        Ok(Self {
            set,
            train: t(train),
            fit: t(fit),
            holdout: t(holdout),
        })
    }

    /// The test frames of preset `name` (the flights after the training ones).
    pub fn test_of(&self, name: &str) -> Tensor {
        let idx = self.set.indices_of(name);
        let train: Vec<i64> = Vec::<i64>::try_from(&self.train).unwrap_or_default();
        let v: Vec<i64> = Vec::<i64>::try_from(&idx)
            .unwrap_or_default()
            .into_iter()
            .filter(|i| train.binary_search(i).is_err())
            .collect();
        Tensor::from_slice(&v)
    }

    /// Flattened tokens `(len(index), n * d)` of the frames at `index`.
    pub fn features(&self, enc: &ProbeEncoder, index: &Tensor) -> anyhow::Result<Tensor> {
        let n = index.size()[0];
        let mut out = Vec::new();
        let chunk = 256;
        let mut i = 0;
        while i < n {
            let m = chunk.min(n - i);
            let x = self.set.images_at(&index.narrow(0, i, m));
            out.push(enc.tokens(&x)?.flatten(1, -1));
            i += m;
        }
        Ok(Tensor::cat(&out, 0))
    }

    /// The gate probe on the nominal test frames: (bearing error deg, distance error m).
    pub fn gate_probe(&self, enc: &ProbeEncoder) -> anyhow::Result<(f64, f64)> {
        let fx = Features::new(self, enc)?;
        let test = self.test_of("nominal");
        let xt = fx.standardise(&self.features(enc, &test)?);
        let g = gate_targets(&self.set, &self.train);
        let gt = gate_targets(&self.set, &test);
        let r = fx.ridge(&g)?;
        let pred = r.predict(&xt);
        Ok((bearing_err_deg(&pred, &gt), distance_err_m(&pred, &gt)))
    }
}

/// Targets `(n, 3)`: cos, sin of the gate's bearing, its distance (m).
fn gate_targets(set: &FrameSet, index: &Tensor) -> Tensor {
    let rows = set.gate_rows().index_select(0, index);
    let (x, y) = (rows.select(1, 0), rows.select(1, 1));
    let bearing = y.atan2(&x);
    Tensor::stack(&[bearing.cos(), bearing.sin(), rows.select(1, 6)], 1)
}

fn bearing_err_deg(pred: &Tensor, truth: &Tensor) -> f64 {
    let p = pred.select(1, 1).atan2(&pred.select(1, 0));
    let t = truth.select(1, 1).atan2(&truth.select(1, 0));
    let d = (&p - &t + std::f64::consts::PI).remainder(2.0 * std::f64::consts::PI)
        - std::f64::consts::PI;
    d.abs().mean(Kind::Float).double_value(&[]).to_degrees()
}

fn distance_err_m(pred: &Tensor, truth: &Tensor) -> f64 {
    (pred.select(1, 2) - truth.select(1, 2))
        .abs()
        .mean(Kind::Float)
        .double_value(&[])
}

/// Standardised training features and the spectral decomposition the ridge
/// solutions share.
struct Features {
    mean: Tensor,
    std: Tensor,
    /// Standardised features of the fit / holdout / all training frames.
    x_fit: Tensor,
    x_hold: Tensor,
    x_train: Tensor,
    fit: Tensor,
    holdout: Tensor,
}

/// A fitted ridge regression (one strength per target column).
pub struct Ridge {
    w: Tensor,
    b: Tensor,
    pub lambdas: Vec<f64>,
}

impl Ridge {
    pub fn predict(&self, x: &Tensor) -> Tensor {
        x.matmul(&self.w) + &self.b
    }
}

/// Ridge solutions `(d, k)` for several strengths from one eigendecomposition:
/// of the kernel (dual form) when there are fewer samples than features.
/// Strengths are per feature (scaled by the feature count).
fn ridge_solutions(x: &Tensor, y: &Tensor, lambdas: &[f64]) -> (Vec<Tensor>, Tensor) {
    let b = y.mean_dim([0i64].as_slice(), true, Kind::Double);
    let yc = y.to_kind(Kind::Double) - &b;
    let x = x.to_kind(Kind::Double);
    let (n, d) = (x.size()[0], x.size()[1]);
    let scale = (d as f64).max(1.0);
    let ws = if n < d {
        let (s, u) = x.matmul(&x.tr()).linalg_eigh("L");
        let uty = u.tr().matmul(&yc);
        lambdas
            .iter()
            .map(|&l| {
                let alpha = u.matmul(&(&uty / (s.unsqueeze(1) + l * scale)));
                x.tr().matmul(&alpha).to_kind(Kind::Float)
            })
            .collect()
    } else {
        let (s, v) = x.tr().matmul(&x).linalg_eigh("L");
        let vtxy = v.tr().matmul(&x.tr().matmul(&yc));
        lambdas
            .iter()
            .map(|&l| {
                v.matmul(&(&vtxy / (s.unsqueeze(1) + l * scale)))
                    .to_kind(Kind::Float)
            })
            .collect()
    };
    (ws, b.to_kind(Kind::Float))
}

const LAMBDAS: [f64; 11] = [1e-4, 1e-3, 1e-2, 3e-2, 0.1, 0.3, 1.0, 10.0, 100.0, 1e3, 1e4];

impl Features {
    fn new(data: &ProbeData, enc: &ProbeEncoder) -> anyhow::Result<Self> {
        let raw = data.features(enc, &data.train)?;
        let mean = raw.mean_dim([0i64].as_slice(), true, Kind::Float);
        let std = raw.std_dim([0i64].as_slice(), true, true).clamp_min(1e-6);
        let x_train = (&raw - &mean) / &std;
        // positions of fit / holdout inside train (train is sorted)
        let train: Vec<i64> = Vec::<i64>::try_from(&data.train)?;
        let pos = |idx: &Tensor| -> anyhow::Result<Tensor> {
            let v: Vec<i64> = Vec::<i64>::try_from(idx)?;
            Ok(Tensor::from_slice(
                &v.iter()
                    .map(|i| train.binary_search(i).map(|p| p as i64))
                    .collect::<Result<Vec<_>, _>>()
                    .map_err(|_| anyhow::anyhow!("a holdout frame outside the training frames"))?,
            ))
        };
        let fit = pos(&data.fit)?;
        let holdout = pos(&data.holdout)?;
        Ok(Self {
            x_fit: x_train.index_select(0, &fit),
            x_hold: x_train.index_select(0, &holdout),
            mean,
            std,
            x_train,
            fit,
            holdout,
        })
    }

    fn standardise(&self, raw: &Tensor) -> Tensor {
        (raw - &self.mean) / &self.std
    }

    /// Ridge for targets `y` of the training frames (rows in `train` order):
    /// strength chosen on the holdout flights by mean squared error, refit on all.
    fn ridge(&self, y: &Tensor) -> anyhow::Result<Ridge> {
        self.ridge_rows(y, None)?.ok_or_else(|| {
            anyhow::anyhow!(
                "too few training frames for a probe ({} fit, {} held out)",
                self.x_fit.size()[0],
                self.x_hold.size()[0]
            )
        })
    }

    /// As [`Self::ridge`], on the training rows `rows` only (positions in train);
    /// `None` when they leave fewer than 2 frames to fit or none to hold out.
    fn ridge_rows(&self, y: &Tensor, rows: Option<&Tensor>) -> anyhow::Result<Option<Ridge>> {
        let (xf, yf, xh, yh, xa, ya) = match rows {
            None => (
                self.x_fit.shallow_clone(),
                y.index_select(0, &self.fit),
                self.x_hold.shallow_clone(),
                y.index_select(0, &self.holdout),
                self.x_train.shallow_clone(),
                y.shallow_clone(),
            ),
            Some(r) => {
                let rv: Vec<i64> = Vec::<i64>::try_from(r)?;
                let fitv: Vec<i64> = Vec::<i64>::try_from(&self.fit)?;
                let split = |keep: &dyn Fn(i64) -> bool| {
                    let sel: Vec<i64> = (0..rv.len() as i64)
                        .filter(|&k| keep(rv[k as usize]))
                        .collect();
                    Tensor::from_slice(&sel)
                };
                let in_fit = split(&|p| fitv.binary_search(&p).is_ok());
                let in_hold = split(&|p| fitv.binary_search(&p).is_err());
                let xa = self.x_train.index_select(0, r);
                (
                    xa.index_select(0, &in_fit),
                    y.index_select(0, &in_fit),
                    xa.index_select(0, &in_hold),
                    y.index_select(0, &in_hold),
                    xa,
                    y.shallow_clone(),
                )
            }
        };
        if xf.size()[0] < 2 || xh.size()[0] < 1 {
            return Ok(None);
        }
        // each target column's strength: the lowest held-out nMSE
        let (ws, b) = ridge_solutions(&xf, &yf, &LAMBDAS);
        let var = yh.var_dim([0i64].as_slice(), false, true).clamp_min(1e-9);
        let errs: Vec<Vec<f64>> = ws
            .iter()
            .map(|w| {
                let e = (xh.matmul(w) + &b - &yh).square().mean_dim(
                    [0i64].as_slice(),
                    false,
                    Kind::Float,
                ) / var.squeeze_dim(0);
                Vec::<f64>::try_from(&e.to_kind(Kind::Double)).unwrap_or_default()
            })
            .collect();
        let k = y.size()[1] as usize;
        let chosen: Vec<usize> = (0..k)
            .map(|c| {
                (0..LAMBDAS.len())
                    .min_by(|&i, &j| errs[i][c].total_cmp(&errs[j][c]))
                    .unwrap_or(0)
            })
            .collect();
        let mut distinct = chosen.clone();
        distinct.sort_unstable();
        distinct.dedup();
        let lams: Vec<f64> = distinct.iter().map(|&i| LAMBDAS[i]).collect();
        let (full, b) = ridge_solutions(&xa, &ya, &lams);
        let cols: Vec<Tensor> = chosen
            .iter()
            .enumerate()
            .map(|(c, i)| {
                let at = distinct.binary_search(i).unwrap_or(0);
                full[at].narrow(1, c as i64, 1)
            })
            .collect();
        Ok(Some(Ridge {
            w: Tensor::cat(&cols, 1),
            b,
            lambdas: chosen.iter().map(|&i| LAMBDAS[i]).collect(),
        }))
    }
}

/// One encoder's probe results under one preset.
#[derive(Debug, Clone, Serialize)]
pub struct PresetScores {
    pub frames: i64,
    pub gate_bearing_err_deg: f64,
    pub gate_distance_err_m: f64,
    /// Mean over the projectile slots with enough filled test frames.
    pub projectile_nmse: Option<f64>,
    pub projectile_presence_acc: f64,
    /// What always guessing each slot's majority class scores.
    pub projectile_presence_majority: f64,
    pub projectile_nmse_per_slot: Vec<Option<f64>>,
}

/// Every probe of one encoder, on every preset of the dataset.
pub fn probe_encoder(
    data: &ProbeData,
    enc: &ProbeEncoder,
) -> anyhow::Result<(
    std::collections::BTreeMap<String, PresetScores>,
    serde_json::Value,
)> {
    if let (Some(want), h, w) = (enc.image_size(), data.set.meta.height, data.set.meta.width) {
        if want != (h, w) {
            bail!(
                "{}: frames are {h}x{w} rgb8, the encoder takes {}x{}",
                data.set.dir.display(),
                want.0,
                want.1
            );
        }
    }
    let fx = Features::new(data, enc)?;
    let set = &data.set;
    let p = set.meta.p_max;
    // the gate's 3 targets and every slot's presence share one fit (all training frames)
    let mut shared = vec![gate_targets(set, &data.train)];
    for slot in 0..p {
        let (_, m) = set.projectile_rows(slot);
        shared.push(m.index_select(0, &data.train).unsqueeze(1));
    }
    let shared = fx.ridge(&Tensor::cat(&shared, 1))?;
    let mut position = Vec::new();
    for slot in 0..p {
        let (rows, m) = set.projectile_rows(slot);
        let m_train = m.index_select(0, &data.train);
        let filled = m_train.gt(0.5).nonzero().squeeze_dim(1);
        let pos_train = rows.index_select(0, &data.train).narrow(1, 0, 3);
        position.push(if filled.size()[0] >= 20 {
            // None where the filled frames leave none to hold out (nMSE null)
            fx.ridge_rows(&pos_train.index_select(0, &filled), Some(&filled))?
        } else {
            None
        });
    }
    let mut out = std::collections::BTreeMap::new();
    for name in &set.meta.conditions {
        let test = data.test_of(name);
        if test.size()[0] == 0 {
            continue;
        }
        let xt = fx.standardise(&data.features(enc, &test)?);
        let gt = gate_targets(set, &test);
        let sp = shared.predict(&xt);
        let gp = sp.narrow(1, 0, 3);
        let (mut nmse, mut acc, mut maj) = (Vec::new(), 0.0, 0.0);
        for slot in 0..p {
            let (rows, m) = set.projectile_rows(slot);
            let mt = m.index_select(0, &test);
            let pres = sp.select(1, 3 + slot).gt(0.5);
            acc += pres
                .eq_tensor(&mt.gt(0.5))
                .to_kind(Kind::Float)
                .mean(Kind::Float)
                .double_value(&[]);
            let rate = mt.mean(Kind::Float).double_value(&[]);
            maj += rate.max(1.0 - rate);
            let filled = mt.gt(0.5).nonzero().squeeze_dim(1);
            nmse.push(match &position[slot as usize] {
                Some(r) if filled.size()[0] >= 10 => {
                    let truth = rows
                        .index_select(0, &test)
                        .narrow(1, 0, 3)
                        .index_select(0, &filled);
                    let pred = r.predict(&xt.index_select(0, &filled));
                    let var = truth
                        .var_dim([0i64].as_slice(), false, true)
                        .clamp_min(1e-9);
                    Some(
                        ((pred - &truth)
                            .square()
                            .mean_dim([0i64].as_slice(), true, Kind::Float)
                            / var)
                            .mean(Kind::Float)
                            .double_value(&[]),
                    )
                }
                _ => None,
            });
        }
        let known: Vec<f64> = nmse.iter().flatten().copied().collect();
        out.insert(
            name.clone(),
            PresetScores {
                frames: test.size()[0],
                gate_bearing_err_deg: bearing_err_deg(&gp, &gt),
                gate_distance_err_m: distance_err_m(&gp, &gt),
                projectile_nmse: (!known.is_empty())
                    .then(|| known.iter().sum::<f64>() / known.len() as f64),
                projectile_presence_acc: acc / p as f64,
                projectile_presence_majority: maj / p as f64,
                projectile_nmse_per_slot: nmse,
            },
        );
    }
    let lambdas = serde_json::json!({
        "gate_cos_sin_distance": &shared.lambdas[..3],
        "presence": &shared.lambdas[3..],
        "position": position.iter().map(|r| r.as_ref().map(|r| r.lambdas.clone())).collect::<Vec<_>>(),
    });
    Ok((out, lambdas))
}

/// `train probe`: every encoder of `encoders` (name, checkpoint, random?) on the
/// probes' dataset `dir`; the JSON document.
pub fn run(
    dir: &Path,
    encoders: &[(String, std::path::PathBuf, bool)],
    seed: i64,
) -> anyhow::Result<serde_json::Value> {
    let data = ProbeData::open(dir, None)?;
    let mut results = serde_json::Map::new();
    for (name, path, random) in encoders {
        let t0 = std::time::Instant::now();
        let enc = LoadedEncoder::load(path, *random, seed)
            .with_context(|| format!("encoder {name} ({})", path.display()))?;
        let (scores, lambdas) = probe_encoder(&data, &enc.probe())
            .with_context(|| format!("encoder {name} ({})", path.display()))?;
        eprintln!("probe {name}: {:.1} s", t0.elapsed().as_secs_f64());
        results.insert(
            name.clone(),
            serde_json::json!({
                "checkpoint": path.display().to_string(),
                "random_init": random,
                "encoder": enc.describe(),
                "ridge_lambda": lambdas,
                "presets": scores,
            }),
        );
    }
    Ok(serde_json::json!({
        "dataset": dir.display().to_string(),
        "frames": data.set.len(),
        "train_frames": data.train.size()[0],
        "train_condition": "nominal",
        "features": "every patch token, flattened, standardised on the training frames",
        "encoders": results,
    }))
}
