//! `train anticipation`: heads on an agent's dynamics module that say where
//! each projectile and the target gate are now and will be at the horizons
//! (issue 27), trained on flights the agent makes itself and scored on
//! held-out flights against ballistic extrapolation.
//!
//! The dynamics module stays frozen: the head ([`visdyn_models::Anticipation`])
//! reads its decoder's query outputs and the drone's last velocity command.
//!
//! Labels come from the simulator's truth of the same flight
//! ([`crate::rollout::StepView::track`]: ids and world positions), never from
//! anything a pilot sees. For step `t`, horizon `h` and the projectile of row
//! `j` (its id at `t`): its world position at `t + h` minus the drone's, both
//! interpolated linearly between the control steps around `t + h`, rotated
//! into the frame of the rows at `t` (the heading frame: by minus the rows'
//! yaw at `t`). The label exists only while that projectile is still in
//! flight at both steps and the episode has not ended: throws in flight. The
//! gate's: the target gate of `t` (fixed in the world) relative to the drone
//! at `t + h`.
//!
//! Queries are tied to rows the way the module's matched loss ties them: the
//! assignment of projectile queries to present projectile rows with the
//! smallest token error (the true tokens: the policy's privileged MLP on the
//! rows), the last query to the gate.
//!
//! Scores, per preset, on the projectiles inside the camera's view at `t`
//! (`visible`), per horizon: the median distance between the truth and
//! - `module`: the head's prediction;
//! - `extrapolation`: ballistic extrapolation ([`visdyn_models::anticipation::ballistic`])
//!   of the head's own present estimate (position and velocity now);
//! - `truth_extrapolation`: the same from the true present state (the floor);
//! - `hold_present`: the head's present position repeated (a stand-in that
//!   does not anticipate; it must score worse than extrapolation, or the
//!   errors do not come from the episodes' motion).

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use serde::Serialize;
use tch::{nn, nn::OptimizerConfig, Device, Kind, Tensor};
use visdyn_models::anticipation::{ballistic, STATE_WIDTH};
use visdyn_models::dynamics::permutations;
use visdyn_models::{
    Anticipation, AnticipationConfig, Checkpoint, TokenForecast, TokenForecastConfig,
};
use visdyn_nodes::learned::{LearnedPolicy, ObjectSource};

use crate::env_pool::{TRACK_HEAD, TRACK_WIDTH};
use crate::evaluate::{evaluate_observed, Ablation, EvalSpec, StepView};
use crate::rollout::DT_SECS;

/// Width of one privileged row (docs/sim.md).
const ROW: usize = 9;

/// What to train and score.
#[derive(Debug, Clone)]
pub struct AnticipationSpec {
    pub agent: PathBuf,
    /// `vision` or `b3`: a variant that flies on its dynamics module.
    pub variant: String,
    pub horizons_s: Vec<f64>,
    pub hidden: i64,
    /// Training flights: this many episodes per condition from `train_seed`.
    pub train_seed: u64,
    pub train_episodes: u64,
    /// Scoring flights (held out): this many per condition from `eval_seed`.
    pub eval_seed: u64,
    pub eval_episodes: u64,
    pub conditions: Vec<String>,
    pub epochs: usize,
    pub batch: i64,
    pub learning_rate: f64,
    /// Seeds the head's initialisation and the minibatch order.
    pub seed: i64,
    pub num_envs: usize,
    pub sim: serde_json::Value,
    pub dinov2_weights: Option<PathBuf>,
}

/// One control step as recorded for labelling.
#[derive(Debug, Clone)]
pub struct StepRec {
    pub rows: Vec<f32>,
    pub mask: Vec<f32>,
    pub track: Vec<f32>,
    pub queries: Vec<f32>,
    /// The module's predicted tokens, `(P_max + 1) * token_dim`.
    pub tokens: Vec<f32>,
    /// The privileged MLP's tokens of the true rows (for the matching only).
    pub true_tokens: Vec<f32>,
    pub last_action: [f32; 3],
    /// The frame's image tokens as the module reads them (`tokens * image_dim`).
    pub image_tokens: Vec<f32>,
}

/// Labelled samples in query order.
#[derive(Debug, Default)]
pub struct Samples {
    /// `(n, q, d)`
    pub queries: Vec<f32>,
    /// `(n, 3)`
    pub last_action: Vec<f32>,
    /// `(n, q, 6 + 3H)`: the truth now and at each horizon.
    pub labels: Vec<f32>,
    /// `(n, q, 1 + H)`: 1 where the present state / each horizon has a label.
    pub valid: Vec<f32>,
    /// `(n, q)`: 1 where the query's projectile is inside the camera's view at t.
    pub visible: Vec<f32>,
    pub n: usize,
}

/// Query i -> row `perm[i]` for the projectile queries: the smallest summed
/// token error over the present rows (the module's matched loss).
fn match_queries(s: &StepRec, p: usize, d: usize, perms: &[Vec<usize>]) -> Vec<usize> {
    let mse = |i: usize, j: usize| -> f64 {
        (0..d)
            .map(|k| f64::from(s.tokens[i * d + k] - s.true_tokens[j * d + k]).powi(2))
            .sum::<f64>()
    };
    let mut best = (f64::INFINITY, (0..p).collect::<Vec<_>>());
    for perm in perms {
        let cost: f64 = perm
            .iter()
            .enumerate()
            .filter(|(_, &j)| s.mask[j] > 0.5)
            .map(|(i, &j)| mse(i, j))
            .sum();
        if cost < best.0 {
            best = (cost, perm.clone());
        }
    }
    best.1
}

fn lerp(a: [f64; 3], b: [f64; 3], w: f64) -> [f64; 3] {
    [
        a[0] + (b[0] - a[0]) * w,
        a[1] + (b[1] - a[1]) * w,
        a[2] + (b[2] - a[2]) * w,
    ]
}

fn v3(v: &[f32]) -> [f64; 3] {
    [f64::from(v[0]), f64::from(v[1]), f64::from(v[2])]
}

/// What a query's future is labelled from.
#[derive(Debug, Clone, Copy)]
enum Object {
    /// The target gate of the present step: its world position.
    Gate([f64; 3]),
    /// A projectile: its id.
    Projectile(f32),
}

/// The world position of projectile `id` in a track row, if it is listed.
fn find_id(track: &[f32], p: usize, id: f32) -> Option<[f64; 3]> {
    (0..p)
        .map(|m| &track[TRACK_HEAD + TRACK_WIDTH * m..TRACK_HEAD + TRACK_WIDTH * (m + 1)])
        .find(|e| e[0] >= 0.0 && e[0] == id)
        .map(|e| v3(&e[1..4]))
}

/// World-axes vector into the rows' frame at yaw `yaw` (rotation by -yaw).
fn to_frame(v: [f64; 3], yaw: f64) -> [f64; 3] {
    let (s, c) = yaw.sin_cos();
    [c * v[0] + s * v[1], -s * v[0] + c * v[1], v[2]]
}

/// Rows' frame at yaw `yaw` into world axes.
fn to_world(v: [f64; 3], yaw: f64) -> [f64; 3] {
    to_frame(v, -yaw)
}

/// Where a step's future is: the two control steps around `t + h` and the
/// weight of the later, or `None` past the episode's last step.
fn bracket(t: usize, h: f64, len: usize) -> Option<(usize, usize, f64)> {
    let s = t as f64 + h / DT_SECS;
    let s0 = s.floor();
    let w = s - s0;
    let s0 = s0 as usize;
    let s1 = if w > 1e-9 { s0 + 1 } else { s0 };
    (s1 < len).then_some((s0, s1, w))
}

/// Labels every step of one episode (steps in order) into `out`.
pub fn label_episode(
    steps: &[StepRec],
    p: usize,
    d: usize,
    token_dim: usize,
    horizons: &[f64],
    out: &mut Samples,
) {
    let q = p + 1;
    let width = STATE_WIDTH as usize + 3 * horizons.len();
    let perms = permutations(p);
    for (t, s) in steps.iter().enumerate() {
        let perm = match_queries(s, p, token_dim, &perms);
        let yaw = f64::from(s.track[3]);
        let drone_t = v3(&s.track[0..3]);
        for row in perm.iter().copied().chain(std::iter::once(p)) {
            let present = s.mask[row] > 0.5;
            let r = &s.rows[row * ROW..(row + 1) * ROW];
            let mut label = vec![0f32; width];
            let mut valid = vec![0f32; 1 + horizons.len()];
            let mut visible = 0f32;
            if present {
                label[..6].copy_from_slice(&r[..6]);
                valid[0] = 1.0;
                let object = if row < p {
                    let e = &s.track[TRACK_HEAD + TRACK_WIDTH * row..];
                    visible = e[4];
                    (e[0] >= 0.0).then_some(Object::Projectile(e[0]))
                } else {
                    let rel = to_world(v3(&r[0..3]), yaw);
                    Some(Object::Gate([
                        drone_t[0] + rel[0],
                        drone_t[1] + rel[1],
                        drone_t[2] + rel[2],
                    ]))
                };
                for (k, &h) in horizons.iter().enumerate() {
                    let (Some(object), Some((s0, s1, w))) = (object, bracket(t, h, steps.len()))
                    else {
                        continue;
                    };
                    let (a, b) = (&steps[s0].track, &steps[s1].track);
                    let world = match object {
                        Object::Gate(g) => g,
                        Object::Projectile(id) => match (find_id(a, p, id), find_id(b, p, id)) {
                            (Some(pa), Some(pb)) => lerp(pa, pb, w),
                            _ => continue, // landed, hit, or no longer among the rows
                        },
                    };
                    let drone = lerp(v3(&a[0..3]), v3(&b[0..3]), w);
                    let rel = to_frame(
                        [
                            world[0] - drone[0],
                            world[1] - drone[1],
                            world[2] - drone[2],
                        ],
                        yaw,
                    );
                    let o = STATE_WIDTH as usize + 3 * k;
                    for (c, v) in rel.iter().enumerate() {
                        label[o + c] = *v as f32;
                    }
                    valid[1 + k] = 1.0;
                }
            }
            out.labels.extend_from_slice(&label);
            out.valid.extend_from_slice(&valid);
            out.visible.push(visible);
        }
        out.queries.extend_from_slice(&s.queries[..q * d]);
        out.last_action.extend_from_slice(&s.last_action);
        out.n += 1;
    }
}

/// Flies `episodes` of `condition` from `first_seed` and returns each
/// episode's steps, by seed.
fn record(
    spec: &AnticipationSpec,
    truth_tokens: &LearnedPolicy,
    condition: &str,
    first_seed: u64,
    episodes: u64,
) -> anyhow::Result<BTreeMap<i64, Vec<StepRec>>> {
    let mut by_seed: BTreeMap<i64, Vec<StepRec>> = BTreeMap::new();
    let eval = EvalSpec {
        agent: &spec.agent,
        variant: &spec.variant,
        condition,
        first_seed,
        episodes,
        num_envs: spec.num_envs,
        sim: spec.sim.clone(),
        dinov2_weights: spec.dinov2_weights.as_deref(),
        ablation: Ablation::none(),
    };
    evaluate_observed(&eval, &mut |v: &StepView<'_>| {
        let (Some((tokens, _)), Some(queries), Some(image_tokens)) =
            (v.estimate, v.queries, v.image_tokens)
        else {
            anyhow::bail!("anticipation: the flight has no dynamics module estimate");
        };
        let true_tokens = truth_tokens
            .privileged_tokens(v.rows, v.mask)
            .map_err(anyhow::Error::msg)?;
        let steps = by_seed.entry(v.seed).or_default();
        anyhow::ensure!(
            steps.len() as u64 == v.step,
            "anticipation: episode {} step {} arrived out of order",
            v.seed,
            v.step
        );
        steps.push(StepRec {
            rows: v.rows.to_vec(),
            mask: v.mask.to_vec(),
            track: v.track.to_vec(),
            queries: queries.to_vec(),
            tokens: tokens.clone(),
            true_tokens,
            last_action: v.prev_target,
            image_tokens: Vec::<f32>::try_from(&image_tokens.contiguous().view([-1]))?,
        });
        Ok(())
    })?;
    Ok(by_seed)
}

/// `agent`'s module config (the heads' sizes).
fn module_config(agent: &Path) -> anyhow::Result<visdyn_models::DynamicsConfig> {
    visdyn_models::checkpoint::read_config::<visdyn_models::Dynamics>(&agent.join("dynamics.json"))
        .map_err(|e| anyhow::anyhow!("{}: {e}", agent.display()))
}

fn tensor(v: &[f32], shape: &[i64]) -> Tensor {
    Tensor::from_slice(v).view(shape)
}

impl Samples {
    fn tensors(&self, q: i64, d: i64, width: i64, h: i64) -> [Tensor; 4] {
        let n = self.n as i64;
        [
            tensor(&self.queries, &[n, q, d]),
            tensor(&self.last_action, &[n, 3]),
            tensor(&self.labels, &[n, q, width]),
            tensor(&self.valid, &[n, q, 1 + h]),
        ]
    }
}

/// Column mask `(n, q, 6 + 3H)` from the per-block validity `(n, q, 1 + H)`.
fn column_mask(valid: &Tensor) -> Tensor {
    let s = valid.size();
    let present = valid
        .narrow(2, 0, 1)
        .expand([s[0], s[1], STATE_WIDTH], false);
    let future = valid
        .narrow(2, 1, s[2] - 1)
        .unsqueeze(3)
        .expand([s[0], s[1], s[2] - 1, 3], false)
        .reshape([s[0], s[1], 3 * (s[2] - 1)]);
    Tensor::cat(&[present, future], 2)
}

/// Trains a head on `train`; returns it and the loss per epoch.
pub fn fit(
    config: &AnticipationConfig,
    train: &Samples,
    epochs: usize,
    batch: i64,
    learning_rate: f64,
    seed: i64,
) -> anyhow::Result<(Checkpoint<Anticipation>, Vec<f64>)> {
    anyhow::ensure!(train.n > 0, "anticipation: no training samples");
    tch::manual_seed(seed);
    let head = Checkpoint::<Anticipation>::new(config, Device::Cpu)?;
    let q = config.p_max + 1;
    let h = config.horizons_s.len() as i64;
    let [x, a, y, v] = train.tensors(q, config.d_model, config.out_width(), h);
    let m = column_mask(&v);
    let mut opt = nn::Adam::default().build(&head.vs, learning_rate)?;
    let n = train.n as i64;
    let mut curve = Vec::with_capacity(epochs);
    for _ in 0..epochs {
        let order = Tensor::randperm(n, (Kind::Int64, Device::Cpu));
        let (mut sum, mut count) = (0.0, 0usize);
        let mut start = 0;
        while start < n {
            let idx = order.narrow(0, start, batch.min(n - start));
            let pred = head
                .model
                .forward_unchecked(&x.index_select(0, &idx), &a.index_select(0, &idx));
            let mb = m.index_select(0, &idx);
            let err = pred.smooth_l1_loss(&y.index_select(0, &idx), tch::Reduction::None, 1.0);
            let loss = (err * &mb).sum(Kind::Float) / mb.sum(Kind::Float).clamp_min(1.0);
            opt.backward_step(&loss);
            sum += loss.double_value(&[]);
            count += 1;
            start += batch;
        }
        let epoch_loss = sum / count.max(1) as f64;
        anyhow::ensure!(
            epoch_loss.is_finite(),
            "anticipation: the loss is not finite"
        );
        curve.push(epoch_loss);
    }
    Ok((head, curve))
}

/// Fewer scored pairs than this at a horizon give no median (`null`): a
/// handful of throws is no score.
pub const MIN_SAMPLES: usize = 20;

fn median(v: &mut [f64]) -> Option<f64> {
    if v.len() < MIN_SAMPLES {
        return None;
    }
    v.sort_by(|a, b| a.total_cmp(b));
    let k = v.len() / 2;
    Some(if v.len() % 2 == 1 {
        v[k]
    } else {
        0.5 * (v[k - 1] + v[k])
    })
}

fn dist(a: [f64; 3], b: [f64; 3]) -> f64 {
    ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2) + (a[2] - b[2]).powi(2)).sqrt()
}

/// Medians per horizon of one kind of object (`None`: fewer than
/// [`MIN_SAMPLES`] pairs).
#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct Errors {
    pub module_error_m: Vec<Option<f64>>,
    pub extrapolation_error_m: Vec<Option<f64>>,
    pub truth_extrapolation_error_m: Vec<Option<f64>>,
    pub hold_present_error_m: Vec<Option<f64>>,
    /// The head's present-position error (median, m).
    pub present_error_m: Option<f64>,
    /// Labelled (object, step) pairs scored per horizon.
    pub samples: Vec<usize>,
}

/// Scores `preds` `(n, q, 6 + 3H)` against `s`: visible projectiles, and the gate.
pub fn score(preds: &Tensor, s: &Samples, config: &AnticipationConfig) -> (Errors, Errors) {
    let q = (config.p_max + 1) as usize;
    let hz = &config.horizons_s;
    let width = config.out_width() as usize;
    let flat = Vec::<f32>::try_from(&preds.contiguous().view([-1])).expect("float predictions");
    let mut out = Vec::new();
    for gate in [false, true] {
        let mut e: [Vec<Vec<f64>>; 4] = std::array::from_fn(|_| vec![Vec::new(); hz.len()]);
        let mut present = Vec::new();
        for n in 0..s.n {
            for i in 0..q {
                if (i == q - 1) != gate {
                    continue;
                }
                let k0 = (n * q + i) * (1 + hz.len());
                if s.valid[k0] < 0.5 || (!gate && s.visible[n * q + i] < 0.5) {
                    continue;
                }
                let o = (n * q + i) * width;
                let (pr, lb) = (&flat[o..o + width], &s.labels[o..o + width]);
                let (pp, pv) = (v3(&pr[0..3]), v3(&pr[3..6]));
                let (tp, tv) = (v3(&lb[0..3]), v3(&lb[3..6]));
                present.push(dist(pp, tp));
                for (k, &h) in hz.iter().enumerate() {
                    if s.valid[k0 + 1 + k] < 0.5 {
                        continue;
                    }
                    let c = STATE_WIDTH as usize + 3 * k;
                    let truth = v3(&lb[c..c + 3]);
                    e[0][k].push(dist(v3(&pr[c..c + 3]), truth));
                    e[1][k].push(dist(ballistic(pp, pv, h, !gate), truth));
                    e[2][k].push(dist(ballistic(tp, tv, h, !gate), truth));
                    e[3][k].push(dist(pp, truth));
                }
            }
        }
        let samples = e[0].iter().map(Vec::len).collect();
        let [mut m, mut x, mut t, mut hp] = e;
        out.push(Errors {
            module_error_m: m.iter_mut().map(|v| median(v)).collect(),
            extrapolation_error_m: x.iter_mut().map(|v| median(v)).collect(),
            truth_extrapolation_error_m: t.iter_mut().map(|v| median(v)).collect(),
            hold_present_error_m: hp.iter_mut().map(|v| median(v)).collect(),
            present_error_m: median(&mut present),
            samples,
        });
    }
    let gate = out.pop().expect("two kinds");
    (out.pop().expect("two kinds"), gate)
}

/// The scores of one preset.
#[derive(Debug, Clone, Serialize)]
pub struct PresetScore {
    pub episodes: u64,
    pub steps: usize,
    pub projectiles: Errors,
    pub gate: Errors,
}

/// `summary.json`.
#[derive(Debug, Clone, Serialize)]
pub struct Summary {
    pub agent: String,
    pub variant: String,
    pub horizons_s: Vec<f64>,
    /// Per preset, per horizon: the visible projectiles' median error (m).
    pub module_error_m: BTreeMap<String, Vec<Option<f64>>>,
    pub extrapolation_error_m: BTreeMap<String, Vec<Option<f64>>>,
    pub truth_extrapolation_error_m: BTreeMap<String, Vec<Option<f64>>>,
    pub hold_present_error_m: BTreeMap<String, Vec<Option<f64>>>,
    pub presets: BTreeMap<String, PresetScore>,
    pub train_seed: u64,
    pub train_episodes_per_condition: u64,
    pub train_samples: usize,
    pub eval_seed: u64,
    pub eval_episodes_per_condition: u64,
    pub epochs: usize,
    pub loss_curve: Vec<f64>,
    pub head: AnticipationConfig,
    /// Image tokens k steps ahead, per preset: the forecaster's and "the
    /// next frame looks like this one"'s error (MSE / the tokens' variance).
    pub token_forecast: TokenForecastConfig,
    pub token_nmse_module: BTreeMap<String, Vec<Option<f64>>>,
    pub token_nmse_copy: BTreeMap<String, Vec<Option<f64>>>,
    pub token_forecast_loss_curve: Vec<f64>,
    pub seed: i64,
}

fn label_all(
    eps: &BTreeMap<i64, Vec<StepRec>>,
    sizes: (usize, usize, usize),
    horizons: &[f64],
) -> Samples {
    let (p, d, td) = sizes;
    let mut s = Samples::default();
    for steps in eps.values() {
        label_episode(steps, p, d, td, horizons, &mut s);
    }
    s
}

/// Trains the head on the training flights, scores it on the held-out ones
/// per condition, writes `out/anticipation.{json,safetensors}` and
/// `out/summary.json`.
pub fn run(spec: &AnticipationSpec, out: &Path) -> anyhow::Result<Summary> {
    anyhow::ensure!(
        matches!(spec.variant.as_str(), "vision" | "b3"),
        "anticipation: variant {:?} has no dynamics module (vision or b3)",
        spec.variant
    );
    anyhow::ensure!(
        spec.train_episodes > 0 && spec.eval_episodes > 0 && !spec.conditions.is_empty(),
        "anticipation: train_episodes, eval_episodes and conditions must not be empty"
    );
    let module = module_config(&spec.agent)?;
    let sizes = (
        module.p_max as usize,
        module.d_model as usize,
        module.token_dim as usize,
    );
    let forecast_config = TokenForecastConfig {
        horizons_steps: spec
            .horizons_s
            .iter()
            .map(|h| (h / DT_SECS).round() as i64)
            .collect(),
        image_dim: module.image_dim,
        d_model: module.d_model,
        action_dim: 3,
        hidden: spec.hidden,
    };
    forecast_config.validate()?;
    let config = AnticipationConfig {
        horizons_s: spec.horizons_s.clone(),
        d_model: sizes.1 as i64,
        action_dim: 3,
        p_max: sizes.0 as i64,
        hidden: spec.hidden,
    };
    config.validate()?;
    let truth_tokens = LearnedPolicy::load(
        &spec.agent,
        ObjectSource::Predicted,
        spec.dinov2_weights.as_deref(),
        3.0,
    )
    .map_err(|e| anyhow::anyhow!("{}: {e}", spec.agent.display()))?;
    let mut train = BTreeMap::new();
    for (c, cond) in spec.conditions.iter().enumerate() {
        let first = spec.train_seed + c as u64 * spec.train_episodes;
        eprintln!(
            "anticipation: training flights, {cond}: {} episodes",
            spec.train_episodes
        );
        train.extend(record(
            spec,
            &truth_tokens,
            cond,
            first,
            spec.train_episodes,
        )?);
    }
    let q = module.p_max + 1;
    let token_data = TokenData::new(
        &train,
        q,
        module.d_model,
        module.image_dim,
        &forecast_config.horizons_steps,
    );
    let train = label_all(&train, sizes, &spec.horizons_s);
    eprintln!("anticipation: {} training steps", train.n);
    let (forecast, forecast_curve) = fit_forecast(
        &forecast_config,
        &token_data,
        spec.epochs,
        spec.batch,
        spec.learning_rate,
        spec.seed,
    )?;
    drop(token_data);
    let (head, curve) = fit(
        &config,
        &train,
        spec.epochs,
        spec.batch,
        spec.learning_rate,
        spec.seed,
    )?;
    std::fs::create_dir_all(out)?;
    head.save(&out.join("anticipation"))?;
    forecast.save(&out.join("token_forecast"))?;
    let mut summary = Summary {
        agent: spec.agent.display().to_string(),
        variant: spec.variant.clone(),
        horizons_s: spec.horizons_s.clone(),
        module_error_m: BTreeMap::new(),
        extrapolation_error_m: BTreeMap::new(),
        truth_extrapolation_error_m: BTreeMap::new(),
        hold_present_error_m: BTreeMap::new(),
        presets: BTreeMap::new(),
        train_seed: spec.train_seed,
        train_episodes_per_condition: spec.train_episodes,
        train_samples: train.n,
        eval_seed: spec.eval_seed,
        eval_episodes_per_condition: spec.eval_episodes,
        epochs: spec.epochs,
        loss_curve: curve,
        head: config.clone(),
        token_forecast: forecast_config.clone(),
        token_nmse_module: BTreeMap::new(),
        token_nmse_copy: BTreeMap::new(),
        token_forecast_loss_curve: forecast_curve,
        seed: spec.seed,
    };
    drop(train);
    for (c, cond) in spec.conditions.iter().enumerate() {
        let first = spec.eval_seed + c as u64 * spec.eval_episodes;
        eprintln!(
            "anticipation: scoring flights, {cond}: {} episodes",
            spec.eval_episodes
        );
        let eps = record(spec, &truth_tokens, cond, first, spec.eval_episodes)?;
        let tokens = TokenData::new(
            &eps,
            q,
            module.d_model,
            module.image_dim,
            &forecast_config.horizons_steps,
        );
        let (tm, tc): (Vec<_>, Vec<_>) = score_forecast(&forecast.model, &tokens)?
            .into_iter()
            .unzip();
        summary.token_nmse_module.insert(cond.clone(), tm);
        summary.token_nmse_copy.insert(cond.clone(), tc);
        drop(tokens);
        let s = label_all(&eps, sizes, &spec.horizons_s);
        let h = config.horizons_s.len() as i64;
        let [x, a, _, _] = s.tensors(q, config.d_model, config.out_width(), h);
        let preds = tch::no_grad(|| head.model.forward(&x, &a))?;
        let (proj, gate) = score(&preds, &s, &config);
        summary
            .module_error_m
            .insert(cond.clone(), proj.module_error_m.clone());
        summary
            .extrapolation_error_m
            .insert(cond.clone(), proj.extrapolation_error_m.clone());
        summary
            .truth_extrapolation_error_m
            .insert(cond.clone(), proj.truth_extrapolation_error_m.clone());
        summary
            .hold_present_error_m
            .insert(cond.clone(), proj.hold_present_error_m.clone());
        summary.presets.insert(
            cond.clone(),
            PresetScore {
                episodes: spec.eval_episodes,
                steps: s.n,
                projectiles: proj,
                gate,
            },
        );
    }
    crate::run::write_atomic(
        &out.join("summary.json"),
        serde_json::to_string_pretty(&summary)?.as_bytes(),
    )?;
    Ok(summary)
}

/// Image tokens of a set of flights, for the forecaster: every step's
/// tokens, queries and last command, and per step and horizon the index of
/// the step `k` ahead in the same episode (`-1`: past its end).
pub struct TokenData {
    /// `(steps, tokens, image_dim)`
    pub tokens: Tensor,
    /// `(steps, q, d_model)`
    pub queries: Tensor,
    /// `(steps, 3)`
    pub actions: Tensor,
    /// `(steps, horizons)` int64
    pub ahead: Tensor,
}

impl TokenData {
    pub fn new(
        eps: &BTreeMap<i64, Vec<StepRec>>,
        q: i64,
        d: i64,
        image_dim: i64,
        horizons_steps: &[i64],
    ) -> Self {
        let (mut tok, mut qs, mut acts) = (Vec::new(), Vec::new(), Vec::new());
        let mut ahead: Vec<i64> = Vec::new();
        let mut offset = 0i64;
        for steps in eps.values() {
            let len = steps.len() as i64;
            for (t, s) in steps.iter().enumerate() {
                tok.extend_from_slice(&s.image_tokens);
                qs.extend_from_slice(&s.queries);
                acts.extend_from_slice(&s.last_action);
                for &k in horizons_steps {
                    let dst = t as i64 + k;
                    ahead.push(if dst < len { offset + dst } else { -1 });
                }
            }
            offset += len;
        }
        let n = offset;
        Self {
            tokens: Tensor::from_slice(&tok).view([n, -1, image_dim]),
            queries: Tensor::from_slice(&qs).view([n, q, d]),
            actions: Tensor::from_slice(&acts).view([n, 3]),
            ahead: Tensor::from_slice(&ahead).view([n, horizons_steps.len() as i64]),
        }
    }

    pub fn len(&self) -> i64 {
        self.queries.size()[0]
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// The targets of `idx` `(b, H, n, di)` and their mask `(b, H)`.
    fn targets(&self, idx: &Tensor) -> (Tensor, Tensor) {
        let ahead = self.ahead.index_select(0, idx); // (b, H)
        let mask = ahead.ge(0).to_kind(Kind::Float);
        let s = ahead.size();
        let flat = ahead.clamp_min(0).view([-1]);
        let t = self.tokens.index_select(0, &flat);
        let ts = t.size();
        (t.view([s[0], s[1], ts[1], ts[2]]), mask)
    }
}

/// Trains the token forecaster; returns it and the loss per epoch.
pub fn fit_forecast(
    config: &TokenForecastConfig,
    data: &TokenData,
    epochs: usize,
    batch: i64,
    learning_rate: f64,
    seed: i64,
) -> anyhow::Result<(Checkpoint<TokenForecast>, Vec<f64>)> {
    anyhow::ensure!(!data.is_empty(), "token forecast: no training steps");
    tch::manual_seed(seed);
    let head = Checkpoint::<TokenForecast>::new(config, Device::Cpu)?;
    let mut opt = nn::Adam::default().build(&head.vs, learning_rate)?;
    let n = data.len();
    let mut curve = Vec::with_capacity(epochs);
    for _ in 0..epochs {
        let order = Tensor::randperm(n, (Kind::Int64, Device::Cpu));
        let (mut sum, mut count) = (0.0, 0usize);
        let mut start = 0;
        while start < n {
            let idx = order.narrow(0, start, batch.min(n - start));
            let (target, mask) = data.targets(&idx);
            let pred = head.model.forward_unchecked(
                &data.tokens.index_select(0, &idx),
                &data.queries.index_select(0, &idx),
                &data.actions.index_select(0, &idx),
            );
            let se = (pred - target)
                .square()
                .mean_dim([2i64, 3].as_slice(), false, Kind::Float);
            let loss = (se * &mask).sum(Kind::Float) / mask.sum(Kind::Float).clamp_min(1.0);
            opt.backward_step(&loss);
            sum += loss.double_value(&[]);
            count += 1;
            start += batch;
        }
        let l = sum / count.max(1) as f64;
        anyhow::ensure!(l.is_finite(), "token forecast: the loss is not finite");
        curve.push(l);
    }
    Ok((head, curve))
}

/// Per horizon: (the forecaster's, the copy's) MSE over the tokens'
/// variance, on `data` (`None`: fewer than [`MIN_SAMPLES`] steps have that future).
pub fn score_forecast(
    head: &TokenForecast,
    data: &TokenData,
) -> anyhow::Result<Vec<(Option<f64>, Option<f64>)>> {
    let h = head.config().horizons_steps.len() as i64;
    if data.is_empty() {
        return Ok(vec![(None, None); h as usize]);
    }
    let var = data
        .tokens
        .var_dim(0, false, false)
        .mean(Kind::Float)
        .double_value(&[])
        .max(1e-12);
    let (mut se_m, mut se_c, mut cnt) = (
        vec![0.0; h as usize],
        vec![0.0; h as usize],
        vec![0.0; h as usize],
    );
    let n = data.len();
    let mut start = 0;
    while start < n {
        let len = 512.min(n - start);
        let idx = Tensor::arange_start(start, start + len, (Kind::Int64, Device::Cpu));
        let (target, mask) = data.targets(&idx);
        let x = data.tokens.index_select(0, &idx);
        let pred = tch::no_grad(|| {
            head.forward(
                &x,
                &data.queries.index_select(0, &idx),
                &data.actions.index_select(0, &idx),
            )
        })?;
        let m = (pred - &target)
            .square()
            .mean_dim([2i64, 3].as_slice(), false, Kind::Float);
        let c =
            (x.unsqueeze(1) - &target)
                .square()
                .mean_dim([2i64, 3].as_slice(), false, Kind::Float);
        for j in 0..h {
            let mj = mask.select(1, j);
            se_m[j as usize] += (m.select(1, j) * &mj).sum(Kind::Float).double_value(&[]);
            se_c[j as usize] += (c.select(1, j) * &mj).sum(Kind::Float).double_value(&[]);
            cnt[j as usize] += mj.sum(Kind::Float).double_value(&[]);
        }
        start += len;
    }
    Ok((0..h as usize)
        .map(|j| {
            if cnt[j] < MIN_SAMPLES as f64 {
                (None, None)
            } else {
                (Some(se_m[j] / cnt[j] / var), Some(se_c[j] / cnt[j] / var))
            }
        })
        .collect())
}

#[cfg(test)]
mod tests {
    use super::*;

    const P: usize = 2;
    const D: usize = 2; // query width
    const TD: usize = 2; // token width

    /// A flight of `len` steps: the drone flies +x at 3 m/s with yaw 90 deg
    /// (its frame's x is the world's y); projectile 7 falls from (10, 0, 5)
    /// with velocity (-2, 0, 0) and is gone from step `gone`; the gate sits at
    /// world (0, 20, 2).
    fn flight(len: usize, gone: usize) -> Vec<StepRec> {
        let yaw = std::f64::consts::FRAC_PI_2;
        (0..len)
            .map(|t| {
                let time = t as f64 * DT_SECS;
                let drone = [3.0 * time, 0.0, 2.0];
                let proj = [10.0 - 2.0 * time, 0.0, 5.0 - 0.5 * 9.8 * time * time];
                let mut rows = vec![0f32; (P + 1) * ROW];
                let mut mask = vec![0f32; P + 1];
                let mut track = vec![
                    drone[0] as f32,
                    drone[1] as f32,
                    drone[2] as f32,
                    yaw as f32,
                ];
                let rel = |w: [f64; 3]| {
                    to_frame([w[0] - drone[0], w[1] - drone[1], w[2] - drone[2]], yaw)
                };
                if t < gone {
                    let r = rel(proj);
                    let v = to_frame([-2.0 - 3.0, 0.0, -9.8 * time], yaw);
                    rows[..6]
                        .copy_from_slice(&[r[0], r[1], r[2], v[0], v[1], v[2]].map(|x| x as f32));
                    mask[0] = 1.0;
                    track.extend([7.0, proj[0] as f32, proj[1] as f32, proj[2] as f32, 1.0]);
                } else {
                    track.extend([-1.0, 0.0, 0.0, 0.0, 0.0]);
                }
                track.extend([-1.0, 0.0, 0.0, 0.0, 0.0]);
                let g = rel([0.0, 20.0, 2.0]);
                let gv = to_frame([-3.0, 0.0, 0.0], yaw);
                rows[P * ROW..P * ROW + 6]
                    .copy_from_slice(&[g[0], g[1], g[2], gv[0], gv[1], gv[2]].map(|x| x as f32));
                mask[P] = 1.0;
                StepRec {
                    rows,
                    mask,
                    track,
                    queries: vec![t as f32; (P + 1) * D],
                    // query 1 predicts row 0's token: the matching sends it there
                    tokens: vec![0.0, 0.0, 1.0, 1.0, 0.0, 0.0],
                    true_tokens: vec![1.0, 1.0, 0.0, 0.0, 0.0, 0.0],
                    last_action: [3.0, 0.0, 0.0],
                    image_tokens: vec![t as f32; 4],
                }
            })
            .collect()
    }

    #[test]
    fn labels_follow_the_projectile_by_id_in_the_present_frame() {
        let h = [0.25, 0.5];
        let steps = flight(30, 20);
        let mut s = Samples::default();
        label_episode(&steps, P, D, TD, &h, &mut s);
        assert_eq!(s.n, 30);
        let q = P + 1;
        let width = 6 + 3 * h.len();
        let at = |n: usize, i: usize| &s.labels[(n * q + i) * width..(n * q + i + 1) * width];
        let valid = |n: usize, i: usize| &s.valid[(n * q + i) * 3..(n * q + i + 1) * 3];
        // query 1 holds the projectile (matched by tokens), query 0 nothing
        assert_eq!(valid(0, 0), &[0.0, 0.0, 0.0]);
        assert_eq!(valid(0, 1), &[1.0, 1.0, 1.0]);
        assert_eq!(s.visible[1], 1.0);
        // step 0, 0.25 s (7.5 steps, interpolated): analytic relative position,
        // world (10 - 0.5 - 0.75, 0, 5 - 0.30625 - 2) in the frame of yaw 90 deg
        let tau: f64 = 0.25;
        let world = [
            10.0 - 2.0 * tau - 3.0 * tau,
            0.0,
            5.0 - 0.5 * 9.8 * tau * tau - 2.0,
        ];
        let want = to_frame(world, std::f64::consts::FRAC_PI_2);
        let got = &at(0, 1)[6..9];
        // linear interpolation of the fall between steps 7 and 8: within 1 cm
        for c in 0..3 {
            assert!(
                (f64::from(got[c]) - want[c]).abs() < 0.01,
                "{got:?} vs {want:?}"
            );
        }
        // from step 5 the 0.5 s future (step 20) has no projectile 7: no label
        assert_eq!(valid(4, 1)[2], 1.0);
        assert_eq!(valid(5, 1)[2], 0.0);
        // past the episode's end: none either, for the gate too
        assert_eq!(valid(29, 2), &[1.0, 0.0, 0.0]);
        // the gate: fixed in the world, the drone moves 1.5 m in x in 0.5 s
        let g = &at(0, 2)[9..12];
        let want = to_frame([-1.5, 20.0, 0.0], std::f64::consts::FRAC_PI_2);
        for c in 0..3 {
            assert!(
                (f64::from(g[c]) - want[c]).abs() < 1e-4,
                "{g:?} vs {want:?}"
            );
        }
    }

    #[test]
    fn extrapolation_from_truth_is_exact_here_and_holding_still_is_not() {
        let h = vec![0.25, 0.5];
        let steps = flight(40, 40);
        let mut s = Samples::default();
        label_episode(&steps, P, D, TD, &h, &mut s);
        let config = AnticipationConfig {
            horizons_s: h,
            d_model: D as i64,
            action_dim: 3,
            p_max: P as i64,
            hidden: 4,
        };
        // predictions: the true labels themselves (a perfect head)
        let n = s.n as i64;
        let preds = Tensor::from_slice(&s.labels).view([n, (P + 1) as i64, 12]);
        let (proj, gate) = score(&preds, &s, &config);
        for k in 0..2 {
            assert!(proj.module_error_m[k].unwrap() < 1e-6);
            // the drone and the projectile move ballistically: extrapolation
            // from the true state is exact up to the labels' interpolation
            assert!(proj.truth_extrapolation_error_m[k].unwrap() < 0.01);
            assert!(proj.hold_present_error_m[k].unwrap() > 1.0, "{proj:?}");
            assert!(gate.hold_present_error_m[k].unwrap() > 0.5, "{gate:?}");
        }
        assert!(
            proj.samples[1] < proj.samples[0],
            "fewer steps have a 0.5 s future"
        );
    }

    #[test]
    fn a_head_fits_the_labels() {
        let h = vec![0.25];
        let steps = flight(40, 40);
        let mut s = Samples::default();
        label_episode(&steps, P, D, TD, &h, &mut s);
        let config = AnticipationConfig {
            horizons_s: h,
            d_model: D as i64,
            action_dim: 3,
            p_max: P as i64,
            hidden: 16,
        };
        let (_, curve) = fit(&config, &s, 60, 16, 3e-3, 0).unwrap();
        assert!(curve.last().unwrap() < &(curve[0] * 0.5), "{curve:?}");
    }

    #[test]
    fn token_futures_stay_in_their_episode_and_the_forecaster_beats_copying_a_drift() {
        // two episodes; every token of step t is t (it drifts: copying lags)
        let mut eps = BTreeMap::new();
        for (seed, len) in [(1i64, 5usize), (2, 40)] {
            let mut f = flight(len, len);
            for (t, s) in f.iter_mut().enumerate() {
                s.image_tokens = vec![t as f32 * 0.1; 4];
            }
            eps.insert(seed, f);
        }
        let data = TokenData::new(&eps, (P + 1) as i64, D as i64, 2, &[2]);
        assert_eq!(data.len(), 45);
        let ahead = Vec::<i64>::try_from(&data.ahead.view([-1])).unwrap();
        assert_eq!(&ahead[..6], &[2, 3, 4, -1, -1, 7]);
        let config = TokenForecastConfig {
            horizons_steps: vec![2],
            image_dim: 2,
            d_model: D as i64,
            action_dim: 3,
            hidden: 16,
        };
        let (head, curve) = fit_forecast(&config, &data, 200, 16, 3e-3, 0).unwrap();
        assert!(curve.last().unwrap() < &curve[0]);
        let scores = score_forecast(&head.model, &data).unwrap();
        let (module, copy) = (scores[0].0.unwrap(), scores[0].1.unwrap());
        assert!(module < copy, "module {module} copy {copy}");
    }
}
