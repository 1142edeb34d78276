//! Phase 1: PPO on online episodes (CleanRL ppo_continuous_action.py, read top to
//! bottom). Policy + privileged encoder (+ the patch encoder) trained jointly.

use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use anyhow::Context;
use tch::{Device, Kind, Tensor};

use crate::agent::{Agent, Encoder, FrameHistory, NoiseProcess};
use crate::config::TrainConfig;
use crate::env_pool::{check_sim_config, default_python, EnvPool, EpisodeStats, PoolSpec};
use crate::ppo::{
    explained_variance, gae, gaussian_entropy, gaussian_log_prob, optimizer_step, ppo_loss, Adam,
    LossCoefs,
};
use crate::run::{
    checkpoint_tmp, fmt_f, latest_checkpoint, publish_checkpoint, write_atomic, CheckpointState,
    Csv, STATE_FORMAT, STATE_VERSION,
};

pub const METRICS_COLUMNS: [&str; 24] = [
    "iteration",
    "global_step",
    "charts/learning_rate",
    "charts/episodic_return",
    "charts/episodic_length",
    "charts/success_rate",
    "charts/episodes",
    "losses/value_loss",
    "losses/policy_loss",
    "losses/entropy",
    "losses/old_approx_kl",
    "losses/approx_kl",
    "losses/clipfrac",
    "losses/explained_variance",
    "losses/grad_norm",
    "charts/sps",
    "time/wall_s",
    "time/rollout_s",
    "time/update_s",
    "losses/imitation_loss",
    "charts/expert_beta",
    "charts/expert_dodge_frac",
    "losses/imitation_se_dodge",
    "losses/imitation_se_steer",
];
/// Columns that depend on the wall clock (excluded when runs are compared).
pub const WALL_CLOCK_COLUMNS: [&str; 5] = [
    "charts/sps",
    "time/wall_s",
    "time/rollout_s",
    "time/update_s",
    "time/eval_s",
];
pub const EPISODE_COLUMNS: [&str; 10] = [
    "global_step",
    "env",
    "seed",
    "condition",
    "outcome",
    "return",
    "length",
    "gates_passed",
    "gate_count",
    "hits",
];
pub const EVAL_COLUMNS: [&str; 9] = [
    "iteration",
    "global_step",
    "episodes",
    "success_rate",
    "gates_passed_mean",
    "hits_mean",
    "return_mean",
    "length_mean",
    "time/eval_s",
];
const KEEP_CHECKPOINTS: usize = 3;

/// How to run (what the CLI decides).
#[derive(Debug, Clone)]
pub struct RunOptions {
    pub run_dir: PathBuf,
    /// Continue from the run's last checkpoint.
    pub resume: bool,
    /// Draw the progress bar (stderr).
    pub progress: bool,
    /// Set by SIGINT: checkpoint at the end of the iteration and stop.
    pub stop: Arc<AtomicBool>,
    /// Print one line per this many iterations (0: never).
    pub log_every: u64,
}

/// What a finished run reports.
#[derive(Debug, Clone)]
pub struct Summary {
    pub iterations: u64,
    pub global_step: u64,
    pub wall_s: f64,
    /// Env steps per second over the whole run (including learning).
    pub steps_per_s: f64,
    pub last_eval_success: Option<f64>,
    pub stopped_early: bool,
}

/// torch's seed for iteration `it` of a run seeded `seed` (reseeding every
/// iteration makes a resumed run draw exactly what an unbroken one draws).
pub fn iteration_seed(seed: u64, it: u64) -> i64 {
    let mut x = seed ^ it.wrapping_mul(0x9E37_79B9_7F4A_7C15);
    x ^= x >> 33;
    x = x.wrapping_mul(0xFF51_AFD7_ED55_8CCD);
    x ^= x >> 33;
    (x >> 1) as i64
}

pub fn pool_spec(cfg: &TrainConfig, num_envs: usize) -> PoolSpec {
    let (height, width) = cfg.image_size();
    let weights = if cfg.env.condition_weights.is_empty() {
        vec![1.0; cfg.env.conditions.len()]
    } else {
        cfg.env.condition_weights.clone()
    };
    PoolSpec {
        num_envs,
        sim_config: cfg.sim_json(),
        height,
        width,
        p_max: cfg.p_max(),
        conditions: cfg.env.conditions.iter().cloned().zip(weights).collect(),
        python: python(cfg),
        step_timeout: Duration::from_secs_f64(cfg.env.step_timeout_s),
        start_timeout: Duration::from_secs(120),
        pin_workers: cfg.env.pin_workers,
        expert_labels: false,
    }
}

fn python(cfg: &TrainConfig) -> String {
    if cfg.env.python.is_empty() {
        default_python()
    } else {
        cfg.env.python.clone()
    }
}

/// The speed cap of the sim config (`control.speed_cap_mps`, default the
/// system's one cap, `visdyn_msgs::limits::SPEED_CAP_MPS`).
pub fn speed_cap(cfg: &TrainConfig) -> f32 {
    cfg.sim
        .get("control")
        .and_then(|c| c.as_table())
        .and_then(|c| c.get("speed_cap_mps"))
        .and_then(|v| v.as_float().or(v.as_integer().map(|i| i as f64)))
        .unwrap_or(visdyn_msgs::limits::SPEED_CAP_MPS) as f32
}

/// Validation before any work: the config itself and the sim table through the
/// simulator's `SimConfig.from_dict`.
pub fn check_config(cfg: &TrainConfig) -> anyhow::Result<()> {
    cfg.validate()?;
    check_sim_config(&python(cfg), &cfg.sim_json())
}

fn to_vec_f32(t: &Tensor) -> Vec<f32> {
    let t = t.to_kind(Kind::Float).contiguous().view(-1);
    Vec::<f32>::try_from(&t).expect("float tensor")
}

fn actions_of(t: &Tensor) -> Vec<[f32; 3]> {
    to_vec_f32(t)
        .chunks(3)
        .map(|c| [c[0], c[1], c[2]])
        .collect()
}

fn mean(v: &[f64]) -> Option<f64> {
    (!v.is_empty()).then(|| v.iter().sum::<f64>() / v.len() as f64)
}

/// Deterministic evaluation (mean action) on `episodes` fixed seeds.
pub struct EvalResult {
    pub episodes: Vec<EpisodeStats>,
}

impl EvalResult {
    pub fn success_rate(&self) -> f64 {
        let n = self.episodes.len().max(1) as f64;
        self.episodes
            .iter()
            .filter(|e| e.outcome == "success")
            .count() as f64
            / n
    }
}

pub fn evaluate(
    agent: &Agent,
    pool: &mut EnvPool,
    first_seed: u64,
    episodes: u64,
    cap: f32,
) -> anyhow::Result<EvalResult> {
    let n = pool.num_envs();
    let mut next = 0u64;
    let mut active = vec![false; n];
    for (i, a) in active.iter_mut().enumerate() {
        if next < episodes {
            pool.reset_one(i, first_seed + next)?;
            next += 1;
            *a = true;
        }
        let _ = i;
    }
    let mut hist = FrameHistory::new(agent.frames);
    let obs = pool.observations();
    hist.reset_all(agent.frame_rep(&obs.image).as_ref());
    let mut obs = obs;
    let mut done = Vec::new();
    while active.iter().any(|&a| a) {
        let out = tch::no_grad(|| {
            agent.forward(
                hist.hist.as_ref(),
                &obs.privileged,
                &obs.mask,
                &obs.prev_action,
            )
        });
        let actions = actions_of(&out.mean.clamp(-cap as f64, cap as f64));
        let res = pool.step_active(&active, &actions)?;
        let mut fresh = vec![false; n];
        for (i, r) in res.into_iter().enumerate() {
            if let Some((_, _, _, Some(stats))) = r {
                done.push(stats);
                fresh[i] = true;
                if next < episodes {
                    pool.reset_one(i, first_seed + next)?;
                    next += 1;
                } else {
                    active[i] = false;
                }
            }
        }
        obs = pool.observations();
        hist.push(agent.frame_rep(&obs.image).as_ref(), &fresh);
    }
    done.sort_by_key(|e| e.seed);
    Ok(EvalResult { episodes: done })
}

/// Trains phase 1 as `cfg` says into `opts.run_dir` (new, or resumed from its last
/// checkpoint). Errors (config, workers, a non-finite loss) stop the run; the last
/// good checkpoint stays.
pub fn train(cfg: &TrainConfig, opts: &RunOptions) -> anyhow::Result<Summary> {
    // ---- config check, before any work --------------------------------------
    check_config(cfg)?;
    let run_dir = &opts.run_dir;
    let num_envs = cfg.env.num_envs;
    let num_steps = cfg.ppo.num_steps;
    let batch_size = cfg.batch_size();
    let minibatch_size = cfg.minibatch_size();
    let num_iterations = cfg.num_iterations();
    let cap = speed_cap(cfg);
    let device = Device::Cpu;

    // ---- seeding ------------------------------------------------------------
    tch::set_num_threads(cfg.run.torch_threads);
    tch::manual_seed(cfg.run.seed as i64);

    // ---- run folder ---------------------------------------------------------
    let resume_from = if opts.resume {
        let ck = latest_checkpoint(run_dir)?
            .with_context(|| format!("--resume {}: no checkpoint yet", run_dir.display()))?;
        Some(ck)
    } else {
        anyhow::ensure!(
            latest_checkpoint(run_dir)?.is_none(),
            "{} already holds a run; use --resume or another --name",
            run_dir.display()
        );
        std::fs::create_dir_all(run_dir.join("checkpoints"))?;
        for f in ["metrics.csv", "episodes.csv", "eval.csv"] {
            let _ = std::fs::remove_file(run_dir.join(f));
        }
        write_atomic(&run_dir.join("config.toml"), cfg.to_toml().as_bytes())?;
        None
    };

    // ---- agent + optimizer --------------------------------------------------
    let agent = Agent::new(cfg, device)?;
    if let (Some(init), None) = (&cfg.model.init_from, &resume_from) {
        load_weights(&agent, init)
            .with_context(|| format!("model.init_from {}", init.display()))?;
    }
    let named = agent.trained_parameters(&cfg.model.freeze);
    let params: Vec<Tensor> = named.iter().map(|(_, t)| t.shallow_clone()).collect();
    let mut adam = Adam::new(&params, cfg.ppo.adam_eps);
    let mut iteration0 = 0u64;
    let mut global_step = 0u64;
    let mut wall_before = 0.0;
    let mut cursors = None;
    let mut imitation_bytes = 0u64;
    if let Some(ck) = &resume_from {
        let state: CheckpointState = serde_json::from_slice(&std::fs::read(ck.join("state.json"))?)
            .with_context(|| format!("{}/state.json", ck.display()))?;
        anyhow::ensure!(
            state.format == STATE_FORMAT && state.version == STATE_VERSION,
            "{}: not a visdyn-train checkpoint v{STATE_VERSION}",
            ck.display()
        );
        load_weights(&agent, ck)?;
        adam.load_moments(&named, &ck.join("optimizer.safetensors"))?;
        adam.step = state.adam_step;
        iteration0 = state.iteration;
        global_step = state.global_step;
        wall_before = state.wall_s;
        for (name, len) in &state.csv_bytes {
            Csv::truncate(&run_dir.join(name), *len)?;
        }
        imitation_bytes = state
            .csv_bytes
            .get(crate::imitation::FILE_NAME)
            .copied()
            .unwrap_or(0);
        cursors = Some(state.env_cursors);
    }
    let mut metrics = Csv::open(&run_dir.join("metrics.csv"), &METRICS_COLUMNS)?;
    let mut episodes_csv = Csv::open(&run_dir.join("episodes.csv"), &EPISODE_COLUMNS)?;
    let mut eval_csv = Csv::open(&run_dir.join("eval.csv"), &EVAL_COLUMNS)?;

    // ---- envs ---------------------------------------------------------------
    let imitation_left = cfg.imitation.iterations > iteration0;
    let mut pool = EnvPool::new(PoolSpec {
        expert_labels: imitation_left,
        ..pool_spec(cfg, num_envs)
    })?;
    let mut history = FrameHistory::new(agent.frames);
    let mut obs = match &cursors {
        None => {
            let o = pool.reset(cfg.run.seed)?;
            history.reset_all(agent.frame_rep(&o.image).as_ref());
            o
        }
        Some(c) => {
            let seen = pool.restore(c)?;
            let o = pool.observations();
            history.reset_all(agent.frame_rep(&o.image).as_ref());
            for (i, rows) in seen.iter().enumerate() {
                if let Some(reps) = rows
                    .iter()
                    .map(|r| agent.frame_rep(&r.image))
                    .collect::<Option<Vec<_>>>()
                {
                    history.set_row(i as i64, &reps);
                }
            }
            o
        }
    };
    let mut eval_pool: Option<EnvPool> = None;

    // ---- DAgger's aggregated data (imitation iterations still to run) ---------
    let k_im = cfg.imitation.iterations;
    let mut im_data = if cfg.imitation.aggregate && iteration0 < k_im {
        let fields = crate::imitation::Fields {
            hist: history
                .hist
                .as_ref()
                .map(|h| (h.size()[1..].to_vec(), h.kind())),
            privileged: obs.privileged.size()[1],
            mask: obs.mask.size()[1],
        };
        let capacity = (k_im as usize * batch_size) as i64;
        Some(match &resume_from {
            Some(_) => crate::imitation::ImitationData::resume(
                run_dir,
                fields,
                capacity,
                batch_size as i64,
                imitation_bytes,
            )?,
            None => crate::imitation::ImitationData::create(run_dir, fields, capacity)?,
        })
    } else {
        None
    };

    let bar = progress_bar(
        opts.progress,
        num_iterations * batch_size as u64,
        global_step,
    );
    let start = Instant::now();
    let mut summary = Summary {
        iterations: iteration0,
        global_step,
        wall_s: 0.0,
        steps_per_s: 0.0,
        last_eval_success: None,
        stopped_early: false,
    };
    let coefs = LossCoefs {
        clip_coef: cfg.ppo.clip_coef,
        clip_vloss: cfg.ppo.clip_vloss,
        ent_coef: cfg.ppo.ent_coef,
        vf_coef: cfg.ppo.vf_coef,
        norm_adv: cfg.ppo.norm_adv,
    };
    let n = num_envs as i64;

    for iteration in (iteration0 + 1)..=num_iterations {
        let it_start = Instant::now();
        tch::manual_seed(iteration_seed(cfg.run.seed, iteration));
        // ---- learning rate annealing ----------------------------------------
        // imitation (DAgger) iterations first, then PPO; PPO's schedule spans its own
        let imitating = iteration <= k_im;
        if !imitating && pool.spec().expert_labels {
            // the labels cost the expert's time: a pool without them from here on
            let cursors = pool.cursors().to_vec();
            pool.close();
            pool = EnvPool::new(pool_spec(cfg, num_envs))?;
            pool.restore(&cursors)?;
        }
        let beta = if imitating {
            cfg.imitation.beta_start * (1.0 - (iteration - 1) as f64 / k_im as f64)
        } else {
            0.0
        };
        let frac =
            1.0 - (iteration - 1 - k_im.min(iteration - 1)) as f64 / (num_iterations - k_im) as f64;
        let lr = if imitating && cfg.imitation.anneal_lr {
            let f = (iteration - 1) as f64 / k_im.max(1) as f64;
            cfg.imitation.learning_rate * (1.0 - 0.9 * f)
        } else if imitating {
            cfg.imitation.learning_rate
        } else if cfg.ppo.anneal_lr {
            frac * cfg.ppo.learning_rate
        } else {
            cfg.ppo.learning_rate
        };

        // ---- rollout ---------------------------------------------------------
        let mut b_hist = Vec::with_capacity(num_steps);
        let mut b_priv = Vec::with_capacity(num_steps);
        let mut b_mask = Vec::with_capacity(num_steps);
        let mut b_prev = Vec::with_capacity(num_steps);
        let mut b_act = Vec::with_capacity(num_steps);
        let mut b_logp = Vec::with_capacity(num_steps);
        let mut b_expert = Vec::with_capacity(if imitating { num_steps } else { 0 });
        let mut b_dodge = Vec::with_capacity(if imitating { num_steps } else { 0 });
        let mut b_mean = Vec::with_capacity(if imitating { num_steps } else { 0 });
        let mut values: Vec<f32> = Vec::with_capacity(batch_size);
        let mut rewards: Vec<f32> = Vec::with_capacity(batch_size);
        let mut ends: Vec<bool> = Vec::with_capacity(batch_size);
        let mut truncs: Vec<bool> = Vec::with_capacity(batch_size);
        let mut final_values: Vec<f32> = Vec::with_capacity(batch_size);
        let mut finished: Vec<EpisodeStats> = Vec::new();
        // the student's token noise, restarted every iteration (resumes repeat)
        let mut token_noise = NoiseProcess::new(cfg.imitation.token_noise_corr);
        for _step in 0..num_steps {
            global_step += num_envs as u64;
            if let Some(h) = &history.hist {
                b_hist.push(h.shallow_clone());
            }
            b_priv.push(obs.privileged.shallow_clone());
            b_mask.push(obs.mask.shallow_clone());
            b_prev.push(obs.prev_action.shallow_clone());
            let (action, logp, value, policy_mean) = tch::no_grad(|| {
                // DAgger's student flies on noisy object tokens (imitation.token_noise)
                let out = agent.forward_with_token_noise(
                    history.hist.as_ref(),
                    &obs.privileged,
                    &obs.mask,
                    &obs.prev_action,
                    if imitating {
                        cfg.imitation.token_noise
                    } else {
                        0.0
                    },
                    Some(&mut token_noise),
                );
                let std = out.log_std.exp();
                let action = &out.mean + &std * out.mean.randn_like();
                let logp = gaussian_log_prob(&action, &out.mean, &out.log_std);
                (action, logp, out.value, out.mean)
            });
            values.extend(to_vec_f32(&value));
            // the unclipped sample is what PPO's ratio uses; the env gets it clipped
            let mut sent = actions_of(&action.clamp(-cap as f64, cap as f64));
            if imitating {
                // DAgger: label the visited observation; fly the expert with prob. beta
                let expert = pool.expert_actions()?;
                let fly_expert = Vec::<f32>::try_from(&Tensor::rand([n], (Kind::Float, device)))
                    .expect("float tensor");
                for (i, e) in actions_of(&expert.clamp(-cap as f64, cap as f64))
                    .into_iter()
                    .enumerate()
                {
                    if (fly_expert[i] as f64) < beta {
                        sent[i] = e;
                    }
                }
                b_expert.push(expert);
                b_dodge.push(pool.expert_dodging()?);
                b_mean.push(policy_mean);
            }
            b_act.push(action);
            b_logp.push(logp);
            let out = pool.step(&sent)?;
            let scale = cfg.env.reward_scale as f32;
            rewards.extend(out.reward.iter().map(|&r| r as f32 * scale));
            let step_ends: Vec<bool> = (0..num_envs)
                .map(|i| out.terminated[i] || out.truncated[i])
                .collect();
            ends.extend(&step_ends);
            token_noise.restart(&step_ends);
            truncs.extend(&out.truncated);
            // a truncated episode is bootstrapped from the value of its final observation
            let mut fv = vec![0.0f32; num_envs];
            if out.truncated.iter().any(|&t| t) {
                let fo = out
                    .final_obs
                    .as_ref()
                    .expect("final obs when an episode ends");
                let fhist = history.peek_push(agent.frame_rep(&fo.image).as_ref());
                let v = tch::no_grad(|| {
                    agent
                        .forward(fhist.as_ref(), &fo.privileged, &fo.mask, &fo.prev_action)
                        .value
                });
                let v = to_vec_f32(&v);
                for i in 0..num_envs {
                    if out.truncated[i] {
                        fv[i] = v[i];
                    }
                }
            }
            final_values.extend(fv);
            for e in &out.episodes {
                episodes_csv.row(&[
                    global_step.to_string(),
                    e.env_index.to_string(),
                    e.seed.to_string(),
                    e.condition.clone(),
                    e.outcome.clone(),
                    fmt_f(Some(e.episode_return)),
                    e.length.to_string(),
                    e.gates_passed.to_string(),
                    e.gate_count.to_string(),
                    e.hits.to_string(),
                ])?;
            }
            finished.extend(out.episodes);
            obs = out.obs;
            history.push(agent.frame_rep(&obs.image).as_ref(), &step_ends);
        }
        let last_values = tch::no_grad(|| {
            agent
                .forward(
                    history.hist.as_ref(),
                    &obs.privileged,
                    &obs.mask,
                    &obs.prev_action,
                )
                .value
        });
        let (advantages, returns) = gae(
            &rewards,
            &values,
            &ends,
            &truncs,
            &final_values,
            &to_vec_f32(&last_values),
            num_envs,
            cfg.ppo.gamma as f32,
            cfg.ppo.gae_lambda as f32,
        );

        // ---- flatten the batch ------------------------------------------------
        let flat = |v: &[Tensor]| -> Tensor {
            let t = Tensor::stack(v, 0); // (steps, envs, ...)
            let mut s = t.size();
            s.remove(0);
            s[0] = -1;
            t.reshape(&s)
        };
        let b_hist = (!b_hist.is_empty()).then(|| flat(&b_hist));
        let b_priv = flat(&b_priv);
        let b_mask = flat(&b_mask);
        let b_prev = flat(&b_prev);
        let b_act = flat(&b_act);
        let b_logp = flat(&b_logp);
        let b_adv = Tensor::from_slice(&advantages);
        let b_ret = Tensor::from_slice(&returns);
        let b_val = Tensor::from_slice(&values);
        let _ = n;

        // ---- optimize the policy and value network ----------------------------
        let rollout_s = it_start.elapsed().as_secs_f64();
        let mut clipfracs = Vec::new();
        let mut last = None;
        let mut grad_norm = 0.0;
        let update_threads = cfg.run.update_threads.unwrap_or(cfg.run.torch_threads);
        tch::set_num_threads(update_threads);
        let mut imitation_loss = None;
        let mut imitation_entropy = None;
        let mut on_policy = OnPolicyError::default();
        if imitating {
            let b_expert = flat(&b_expert);
            let b_dodge = flat(&b_dodge);
            on_policy = OnPolicyError::of(&flat(&b_mean), &b_expert, &b_dodge);
            if let Some(d) = im_data.as_mut() {
                d.push(&crate::imitation::Minibatch {
                    hist: b_hist.as_ref().map(|h| h.shallow_clone()),
                    privileged: b_priv.shallow_clone(),
                    mask: b_mask.shallow_clone(),
                    prev: b_prev.shallow_clone(),
                    label: b_expert.shallow_clone(),
                    ret: b_ret.shallow_clone(),
                    dodge: b_dodge.shallow_clone(),
                })?;
            }
            let epochs = cfg.imitation.epochs.unwrap_or(cfg.ppo.update_epochs);
            for epoch in 0..epochs {
                let perm = Tensor::randperm(batch_size as i64, (Kind::Int64, device));
                for (mb, start_i) in (0..batch_size).step_by(minibatch_size).enumerate() {
                    // the whole aggregated set (DAgger) or this iteration's batch
                    let mb_data = match &im_data {
                        Some(d) => d.sample(minibatch_size as i64),
                        None => {
                            let idx = perm.narrow(0, start_i as i64, minibatch_size as i64);
                            crate::imitation::Minibatch {
                                hist: b_hist.as_ref().map(|h| h.index_select(0, &idx)),
                                privileged: b_priv.index_select(0, &idx),
                                mask: b_mask.index_select(0, &idx),
                                prev: b_prev.index_select(0, &idx),
                                label: b_expert.index_select(0, &idx),
                                ret: b_ret.index_select(0, &idx),
                                dodge: b_dodge.index_select(0, &idx),
                            }
                        }
                    };
                    let out = agent.forward_with_token_noise(
                        mb_data.hist.as_ref(),
                        &mb_data.privileged,
                        &mb_data.mask,
                        &mb_data.prev,
                        cfg.imitation.token_noise,
                        None,
                    );
                    let weights = dodge_weights(&mb_data.dodge, cfg.imitation.dodge_weight);
                    let parts = imitation_loss_parts(
                        &out.mean,
                        &out.log_std,
                        &mb_data.label,
                        &out.value,
                        &mb_data.ret,
                        weights.as_ref(),
                        cfg.ppo.vf_coef,
                        cfg.imitation.loss,
                    );
                    let mut loss = parts.0;
                    if cfg.debug.inject_nan_at_iteration == Some(iteration) {
                        loss = &loss * f64::NAN;
                    }
                    let loss_value = loss.double_value(&[]);
                    if !loss_value.is_finite() {
                        let kept = last_good_checkpoint(run_dir)?;
                        anyhow::bail!(
                            "non-finite imitation loss ({loss_value}) at iteration {iteration}, \
                             epoch {epoch}, minibatch {mb}; the run stopped before the update; \
                             last good checkpoint: {kept}"
                        );
                    }
                    grad_norm =
                        optimizer_step(&params, &mut adam, &loss, cfg.ppo.max_grad_norm, lr);
                    imitation_loss = Some(parts.1);
                    imitation_entropy = Some(
                        gaussian_entropy(&out.log_std)
                            .mean(Kind::Float)
                            .double_value(&[]),
                    );
                }
            }
        }
        'epochs: for epoch in 0..(if imitating { 0 } else { cfg.ppo.update_epochs }) {
            let perm = Tensor::randperm(batch_size as i64, (Kind::Int64, device));
            for (mb, start_i) in (0..batch_size).step_by(minibatch_size).enumerate() {
                let idx = perm.narrow(0, start_i as i64, minibatch_size as i64);
                let hist_mb = b_hist.as_ref().map(|h| h.index_select(0, &idx));
                let out = agent.forward(
                    hist_mb.as_ref(),
                    &b_priv.index_select(0, &idx),
                    &b_mask.index_select(0, &idx),
                    &b_prev.index_select(0, &idx),
                );
                let new_logp =
                    gaussian_log_prob(&b_act.index_select(0, &idx), &out.mean, &out.log_std);
                let entropy = gaussian_entropy(&out.log_std);
                let mut parts = ppo_loss(
                    &new_logp,
                    &b_logp.index_select(0, &idx),
                    &b_adv.index_select(0, &idx),
                    &out.value,
                    &b_val.index_select(0, &idx),
                    &b_ret.index_select(0, &idx),
                    &entropy,
                    coefs,
                );
                if cfg.debug.inject_nan_at_iteration == Some(iteration) {
                    parts.loss = &parts.loss * f64::NAN;
                }
                let loss_value = parts.loss.double_value(&[]);
                if !loss_value.is_finite() {
                    let kept = last_good_checkpoint(run_dir)?;
                    anyhow::bail!(
                        "non-finite loss ({loss_value}) at iteration {iteration}, epoch {epoch}, \
                         minibatch {mb} (policy {}, value {}, entropy {}); the run stopped before \
                         the update; last good checkpoint: {kept}",
                        parts.pg_loss.double_value(&[]),
                        parts.v_loss.double_value(&[]),
                        parts.entropy.double_value(&[])
                    );
                }
                grad_norm =
                    optimizer_step(&params, &mut adam, &parts.loss, cfg.ppo.max_grad_norm, lr);
                clipfracs.push(parts.clipfrac.double_value(&[]));
                let kl = parts.approx_kl.double_value(&[]);
                last = Some(parts);
                if let Some(t) = cfg.ppo.target_kl {
                    if kl > t {
                        break 'epochs;
                    }
                }
            }
        }
        tch::set_num_threads(cfg.run.torch_threads);
        let ev = explained_variance(&values, &returns);
        let update_s = it_start.elapsed().as_secs_f64() - rollout_s;

        // ---- record -----------------------------------------------------------
        let wall = wall_before + start.elapsed().as_secs_f64();
        let sps = batch_size as f64 / it_start.elapsed().as_secs_f64();
        let rets: Vec<f64> = finished.iter().map(|e| e.episode_return).collect();
        let lens: Vec<f64> = finished.iter().map(|e| e.length as f64).collect();
        let succ: Vec<f64> = finished
            .iter()
            .map(|e| (e.outcome == "success") as u8 as f64)
            .collect();
        metrics.row(&[
            iteration.to_string(),
            global_step.to_string(),
            fmt_f(Some(lr)),
            fmt_f(mean(&rets)),
            fmt_f(mean(&lens)),
            fmt_f(mean(&succ)),
            finished.len().to_string(),
            fmt_f(last.as_ref().map(|l| l.v_loss.double_value(&[]))),
            fmt_f(last.as_ref().map(|l| l.pg_loss.double_value(&[]))),
            fmt_f(
                last.as_ref()
                    .map(|l| l.entropy.double_value(&[]))
                    .or(imitation_entropy),
            ),
            fmt_f(last.as_ref().map(|l| l.old_approx_kl.double_value(&[]))),
            fmt_f(last.as_ref().map(|l| l.approx_kl.double_value(&[]))),
            fmt_f(mean(&clipfracs)),
            fmt_f(Some(ev)),
            fmt_f(Some(grad_norm)),
            fmt_f(Some(sps)),
            fmt_f(Some(wall)),
            fmt_f(Some(rollout_s)),
            fmt_f(Some(update_s)),
            fmt_f(imitation_loss),
            fmt_f(Some(beta)),
            fmt_f(on_policy.dodge_frac),
            fmt_f(on_policy.se_dodge),
            fmt_f(on_policy.se_steer),
        ])?;
        bar.set_position(global_step);
        if opts.log_every > 0 && (iteration % opts.log_every == 0 || iteration == num_iterations) {
            let line = format!(
                "iter {iteration}/{num_iterations} step {global_step} return {} success {} \
                 episodes {} sps {sps:.0} wall {wall:.0}s",
                mean(&rets).map(|x| format!("{x:.2}")).unwrap_or("-".into()),
                mean(&succ).map(|x| format!("{x:.2}")).unwrap_or("-".into()),
                finished.len()
            );
            say(&bar, line);
        }

        // ---- periodic evaluation (fixed seeds, mean action) --------------------
        let stop = opts.stop.load(Ordering::SeqCst);
        let last_iter = iteration == num_iterations;
        let switch_iter = k_im > 0 && iteration == k_im; // the last imitation iteration
        if cfg.eval.every > 0 && (iteration % cfg.eval.every == 0 || last_iter || switch_iter) {
            let t0 = Instant::now();
            if eval_pool.is_none() {
                let k = (cfg.eval.episodes as usize).min(num_envs).max(1);
                eval_pool = Some(EnvPool::new(pool_spec(cfg, k))?);
            }
            let res = evaluate(
                &agent,
                eval_pool.as_mut().unwrap(),
                cfg.eval.seed,
                cfg.eval.episodes,
                cap,
            )?;
            let e = &res.episodes;
            let f = |g: &dyn Fn(&EpisodeStats) -> f64| mean(&e.iter().map(g).collect::<Vec<_>>());
            summary.last_eval_success = Some(res.success_rate());
            eval_csv.row(&[
                iteration.to_string(),
                global_step.to_string(),
                e.len().to_string(),
                fmt_f(Some(res.success_rate())),
                fmt_f(f(&|x| x.gates_passed as f64)),
                fmt_f(f(&|x| x.hits as f64)),
                fmt_f(f(&|x| x.episode_return)),
                fmt_f(f(&|x| x.length as f64)),
                fmt_f(Some(t0.elapsed().as_secs_f64())),
            ])?;
            say(
                &bar,
                format!(
                    "eval iter {iteration}: success {:.2} gates {:.2} return {:.2} ({} episodes)",
                    res.success_rate(),
                    f(&|x| x.gates_passed as f64).unwrap_or(0.0),
                    f(&|x| x.episode_return).unwrap_or(0.0),
                    e.len()
                ),
            );
        }

        // ---- checkpoint ---------------------------------------------------------
        summary.iterations = iteration;
        summary.global_step = global_step;
        if iteration % cfg.run.checkpoint_every == 0 || last_iter || stop || switch_iter {
            let mut csv_bytes = std::collections::BTreeMap::new();
            csv_bytes.insert("metrics.csv".to_string(), metrics.flush()?);
            csv_bytes.insert("episodes.csv".to_string(), episodes_csv.flush()?);
            csv_bytes.insert("eval.csv".to_string(), eval_csv.flush()?);
            if let (Some(d), true) = (im_data.as_mut(), imitating) {
                csv_bytes.insert(crate::imitation::FILE_NAME.to_string(), d.sync()?);
            }
            let state = CheckpointState {
                format: STATE_FORMAT.into(),
                version: STATE_VERSION,
                iteration,
                global_step,
                adam_step: adam.step,
                csv_bytes,
                env_cursors: pool.cursors().to_vec(),
                wall_s: wall,
            };
            save_checkpoint(cfg, run_dir, &agent, &named, &adam, &state)?;
            if switch_iter {
                // the imitation's result, kept beside the rolling checkpoints
                keep_copy(run_dir, iteration, IMITATION_FINAL)?;
            }
            if !imitating {
                // a checkpoint after the switch exists: the imitation data is done with
                if let Some(d) = im_data.take() {
                    d.remove()?;
                }
            }
        }
        if stop && !last_iter {
            say(
                &bar,
                format!(
                "stopped at iteration {iteration} (checkpoint written); continue with --resume {}",
                run_dir.display()
            ),
            );
            summary.stopped_early = true;
            break;
        }
    }
    bar.finish_and_clear();
    summary.wall_s = start.elapsed().as_secs_f64();
    let steps_done = summary.global_step - (iteration0 * batch_size as u64);
    summary.steps_per_s = steps_done as f64 / summary.wall_s.max(1e-9);
    pool.close();
    if let Some(mut p) = eval_pool {
        p.close();
    }
    Ok(summary)
}

/// What a NaN-stop message names as kept: the run's latest checkpoint, if any.
fn last_good_checkpoint(run_dir: &Path) -> anyhow::Result<String> {
    Ok(latest_checkpoint(run_dir)?
        .map(|p| p.display().to_string())
        .unwrap_or_else(|| "none (no checkpoint yet)".into()))
}

/// The imitation loss of a minibatch: `(total, squared error)`. The policy part is
/// the Gaussian's negative log-likelihood of the expert's action (`nll`) or the
/// squared error of its mean (`mse`), averaged over the samples with `weights`
/// where given (`sum(w * l) / sum(w)`; None: the plain mean); the value head
/// learns the returns beside it (`vf_coef * 0.5 * (v - R)^2`, as in PPO,
/// unweighted). The second value, logged as `losses/imitation_loss` either way,
/// is the unweighted squared error of the mean against the expert's action (m/s,
/// summed over vx, vy, vz, averaged over the batch).
#[allow(clippy::too_many_arguments)]
pub fn imitation_loss_parts(
    mean: &Tensor,
    log_std: &Tensor,
    expert: &Tensor,
    value: &Tensor,
    returns: &Tensor,
    weights: Option<&Tensor>,
    vf_coef: f64,
    kind: crate::config::ImitationLoss,
) -> (Tensor, f64) {
    let se = (mean - expert)
        .square()
        .sum_dim_intlist(-1, false, Kind::Float);
    let se_value = se.mean(Kind::Float).double_value(&[]);
    let per_sample = match kind {
        crate::config::ImitationLoss::Mse => se,
        crate::config::ImitationLoss::Nll => -gaussian_log_prob(expert, mean, log_std),
    };
    let policy = match weights {
        None => per_sample.mean(Kind::Float),
        Some(w) => (per_sample * w).sum(Kind::Float) / w.sum(Kind::Float),
    };
    let v = (value.view(-1) - returns).square().mean(Kind::Float) * 0.5;
    (policy + v * vf_coef, se_value)
}

/// Per-sample imitation weights from the expert's dodge flags (1.0 dodge, 0.0
/// gate steering): `dodge_weight` for a dodge, 1 otherwise; None when
/// `dodge_weight` is 1 (the plain mean, bit for bit what an unweighted run does).
pub fn dodge_weights(dodge: &Tensor, dodge_weight: f64) -> Option<Tensor> {
    (dodge_weight != 1.0).then(|| dodge * (dodge_weight - 1.0) + 1.0)
}

/// DAgger's on-policy error: the squared error (m/s, summed over vx, vy, vz) of the
/// policy's mean action against the expert's label on the observations the batch
/// visited, before the update sees them, over the expert's dodge steps and its
/// gate-steering steps apart (`charts/expert_dodge_frac`,
/// `losses/imitation_se_dodge`, `losses/imitation_se_steer`). None where the
/// batch has no step of that kind.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct OnPolicyError {
    pub dodge_frac: Option<f64>,
    pub se_dodge: Option<f64>,
    pub se_steer: Option<f64>,
}

impl OnPolicyError {
    pub fn of(mean: &Tensor, expert: &Tensor, dodge: &Tensor) -> Self {
        let se = Vec::<f32>::try_from(
            &(mean - expert)
                .square()
                .sum_dim_intlist(-1, false, Kind::Float)
                .contiguous(),
        )
        .expect("float tensor");
        let dodge =
            Vec::<f32>::try_from(&dodge.to_kind(Kind::Float).contiguous()).expect("float tensor");
        let avg = |sel: bool| {
            let v: Vec<f64> = se
                .iter()
                .zip(&dodge)
                .filter(|(_, d)| (**d == 1.0) == sel)
                .map(|(e, _)| *e as f64)
                .collect();
            (!v.is_empty()).then(|| v.iter().sum::<f64>() / v.len() as f64)
        };
        let n = dodge.len().max(1) as f64;
        Self {
            dodge_frac: (!dodge.is_empty())
                .then(|| dodge.iter().filter(|d| **d == 1.0).count() as f64 / n),
            se_dodge: avg(true),
            se_steer: avg(false),
        }
    }
}

/// A log line: above the progress bar on a terminal, plain stderr otherwise (nohup logs).
fn say(bar: &indicatif::ProgressBar, line: impl AsRef<str>) {
    if bar.is_hidden() {
        eprintln!("{}", line.as_ref());
    } else {
        bar.println(line);
    }
}

fn progress_bar(show: bool, total: u64, pos: u64) -> indicatif::ProgressBar {
    if !show {
        return indicatif::ProgressBar::hidden();
    }
    let bar = indicatif::ProgressBar::new(total);
    bar.set_style(
        indicatif::ProgressStyle::with_template(
            "{elapsed_precise} [{bar:30}] {pos}/{len} steps {per_sec} ETA {eta}",
        )
        .unwrap()
        .progress_chars("=> "),
    );
    bar.set_position(pos);
    bar
}

/// `checkpoints/imitation-final/`: the checkpoint at the end of the imitation
/// iterations (never pruned, never `latest`).
pub const IMITATION_FINAL: &str = "imitation-final";

fn keep_copy(run_dir: &Path, iteration: u64, name: &str) -> anyhow::Result<()> {
    let dir = run_dir.join("checkpoints");
    let src = dir.join(format!("iter-{iteration:06}"));
    let tmp = dir.join(format!(".tmp-{name}"));
    let _ = std::fs::remove_dir_all(&tmp);
    std::fs::create_dir_all(&tmp)?;
    for entry in std::fs::read_dir(&src)? {
        let p = entry?.path();
        std::fs::copy(&p, tmp.join(p.file_name().expect("file")))?;
    }
    let dst = dir.join(name);
    let _ = std::fs::remove_dir_all(&dst);
    std::fs::rename(&tmp, &dst)?;
    Ok(())
}

/// Writes the checkpoint of `state.iteration` atomically (see [`crate::run`]).
pub fn save_checkpoint(
    cfg: &TrainConfig,
    run_dir: &Path,
    agent: &Agent,
    named: &[(String, Tensor)],
    adam: &Adam,
    state: &CheckpointState,
) -> anyhow::Result<()> {
    let (tmp, final_dir) = checkpoint_tmp(run_dir, state.iteration)?;
    agent.policy.save(&tmp.join("policy"))?;
    if let Encoder::Patch(e) = &agent.encoder {
        e.save(&tmp.join("encoder"))?;
    }
    adam.write_moments(named, &tmp.join("optimizer.safetensors"))?;
    std::fs::write(tmp.join("state.json"), serde_json::to_vec_pretty(state)?)?;
    std::fs::write(tmp.join("config.toml"), cfg.to_toml())?;
    publish_checkpoint(&tmp, &final_dir, KEEP_CHECKPOINTS)?;
    Ok(())
}

/// Loads a checkpoint's weights into the agent (names and shapes checked).
pub fn load_weights(agent: &Agent, ck: &Path) -> anyhow::Result<()> {
    use visdyn_models::checkpoint::{copy_into, read_tensors};
    let p = ck.join("policy.safetensors");
    copy_into(&agent.policy.vs, read_tensors(&p)?, &p, &[])?;
    if let Encoder::Patch(e) = &agent.encoder {
        let p = ck.join("encoder.safetensors");
        copy_into(&e.vs, read_tensors(&p)?, &p, &[])?;
    }
    Ok(())
}
