//! Phase 1: PPO on online episodes (CleanRL ppo_continuous_action.py, read top to
//! bottom). Policy + privileged encoder (+ the patch encoder) trained jointly.

use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use anyhow::Context;
use tch::{Device, Kind, Tensor};

use crate::agent::{Agent, Encoder, FrameHistory, NoiseProcess};
use crate::cmd_vel_loop::CmdVelLoop;
use crate::config::FinetunePhase;
use crate::config::TrainConfig;
use crate::env_pool::{check_sim_config, default_python, EnvPool, EpisodeStats, Obs, PoolSpec};
use crate::in_loop::{InLoop, MODULE_FILES};
use crate::ppo::{
    explained_variance, gae, gaussian_entropy, gaussian_kl, gaussian_log_prob,
    optimizer_step_scaled, ppo_loss, Adam, LossCoefs,
};
use crate::rollout::{Ablation, Budget, Models};
use crate::run::{
    checkpoint_tmp, ensure_finite, fmt_f, open_run, progress_bar, publish_checkpoint, say,
    CheckpointState, Csv, Provenance, STATE_FORMAT, STATE_VERSION,
};
use visdyn_nodes::learned::ObjectSource;

pub const METRICS_COLUMNS: [&str; 30] = [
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
    "losses/kl_ref",
    "charts/kl_coef",
    "charts/actor_lr_frac",
    // ppo.overlap: 1 where the batch was collected by the policy from before
    // the last update; then the mean and max of pi_prox / pi_behaviour
    "ppo/lagged",
    "ppo/behaviour_weight_mean",
    "ppo/behaviour_weight_max",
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
pub const EVAL_COLUMNS: [&str; 11] = [
    "iteration",
    "global_step",
    "episodes",
    "success_rate",
    "gates_passed_mean",
    "hits_mean",
    "return_mean",
    "length_mean",
    "time/eval_s",
    "hit_rate",
    "crash_rate",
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

/// The episodes of an evaluation, in seed order.
pub struct EvalResult {
    pub episodes: Vec<EpisodeStats>,
}

impl EvalResult {
    fn rate(&self, f: impl Fn(&EpisodeStats) -> bool) -> f64 {
        let n = self.episodes.len().max(1) as f64;
        self.episodes.iter().filter(|e| f(e)).count() as f64 / n
    }

    pub fn success_rate(&self) -> f64 {
        self.rate(|e| e.outcome == "success")
    }

    /// Episodes with at least one projectile hit.
    pub fn hit_rate(&self) -> f64 {
        self.rate(|e| e.hits > 0)
    }

    /// Episodes ended by a collision or leaving the arena.
    pub fn crash_rate(&self) -> f64 {
        self.rate(|e| e.outcome == "crash" || e.outcome == "out_of_bounds")
    }
}

/// `episodes` fixed-seed episodes (seeds `first_seed`, ...) flown by the agent
/// as the nodes fly it ([`crate::rollout`]: the policy's mean action on the
/// privileged truth, through `cmd_vel`'s safety), on copies of its weights.
pub fn evaluate(
    cfg: &TrainConfig,
    agent: &Agent,
    pool: &mut EnvPool,
    first_seed: u64,
    episodes: u64,
) -> anyhow::Result<EvalResult> {
    // a fine-tune with the module in the loop flies on it, as the vision
    // agent it makes does
    let (source, dynamics) = match &cfg.finetune.dynamics {
        Some(d) => (
            ObjectSource::Predicted,
            Some(
                visdyn_nodes::learned::LearnedDynamics::load(d, None)
                    .map_err(|e| anyhow::anyhow!("finetune.dynamics {}: {e}", d.display()))?,
            ),
        ),
        None => (ObjectSource::Privileged, None),
    };
    let mut models = Models::from_agent(agent, source, speed_cap(cfg), pool.num_envs())?;
    models.dynamics = dynamics;
    let budget = Budget::Episodes {
        first_seed,
        count: episodes,
    };
    let mut done = crate::rollout::fly(pool, models, budget, Ablation::none(), &mut |_| Ok(()))?;
    done.sort_by_key(|e| e.seed);
    Ok(EvalResult { episodes: done })
}

/// Trains phase 1 as `cfg` says into `opts.run_dir` (new, or resumed from its last
/// checkpoint). Errors (config, workers, a non-finite loss) stop the run; the last
/// good checkpoint stays.
///
/// Each iteration: reseed, [`Schedule`], [`collect`] a batch (PPO's stochastic
/// rollout, or DAgger's mixture with the expert), [`imitation_update`] or
/// [`ppo_update`], a `metrics.csv` row, now and then [`evaluate`] (the nodes'
/// controller, [`crate::rollout`]) and a checkpoint.
pub fn train(cfg: &TrainConfig, opts: &RunOptions) -> anyhow::Result<Summary> {
    // ---- config check, before any work --------------------------------------
    check_config(cfg)?;
    let run_dir = &opts.run_dir;
    let batch_size = cfg.batch_size();
    let num_iterations = cfg.num_iterations();
    let k_im = cfg.imitation.iterations;

    // ---- seeding ------------------------------------------------------------
    tch::set_num_threads(cfg.run.torch_threads);
    tch::manual_seed(cfg.run.seed as i64);

    // ---- run folder, agent, optimizer (a resumed run: its checkpoint's) -------
    let resume_from = open_run(
        run_dir,
        opts.resume,
        &cfg.to_toml(),
        &["metrics.csv", "episodes.csv", "eval.csv"],
    )?;
    if let (Some(d), Some(init)) = (&cfg.finetune.dynamics, &cfg.model.init_from) {
        crate::in_loop::check_token_space(init, d)?;
    }
    let mut agent = Agent::new(cfg, Device::Cpu)?;
    if let (Some(init), None) = (&cfg.model.init_from, &resume_from) {
        load_weights(&agent, init)
            .with_context(|| format!("model.init_from {}", init.display()))?;
    }
    let named = agent.trained_parameters(&cfg.model.freeze);
    let mut params: Vec<Tensor> = named.iter().map(|(_, t)| t.shallow_clone()).collect();
    let mut adam = Adam::new(&params, cfg.ppo.adam_eps);
    let state = match &resume_from {
        Some(ck) => Some(resume(ck, run_dir, &agent, &named, &mut adam)?),
        None => None,
    };
    let iteration0 = state.as_ref().map_or(0, |s| s.iteration);
    let mut global_step = state.as_ref().map_or(0, |s| s.global_step);
    let wall_before = state.as_ref().map_or(0.0, |s| s.wall_s);
    let mut logs = Logs::open(run_dir)?;

    // ---- envs, and DAgger's aggregated data (imitation iterations to run) -----
    let mut envs = Envs::start(cfg, &agent, state.as_ref(), iteration0 < k_im)?;
    let mut im_data = imitation_data(cfg, run_dir, &envs, state.as_ref(), iteration0)?;
    let mut eval_pool: Option<EnvPool> = None;
    let mut reference: Option<Agent> = None;
    // ppo.overlap: the rollout's copy of the policy (made before any
    // iteration's seed: its initialisation draws from libtorch's generator),
    // and the batch it collected during the last update
    let actor = if cfg.ppo.overlap {
        Some(Agent::new(cfg, Device::Cpu)?)
    } else {
        None
    };
    let mut prefetched: Option<Prefetched> = None;

    let bar = progress_bar(
        opts.progress,
        num_iterations * batch_size as u64,
        global_step,
        "{elapsed_precise} [{bar:30}] {pos}/{len} steps {per_sec} ETA {eta}",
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

    // a run from a pre-trained start (model.init_from): the start itself
    // evaluated first, on the same seeds, so the curves begin where PPO does
    if iteration0 == 0 && cfg.model.init_from.is_some() && cfg.eval.every > 0 {
        let (_, line) = eval_row(cfg, &agent, &mut eval_pool, &mut logs, 0, 0)?;
        say(&bar, format!("eval of the start: {line}"));
    }

    for iteration in (iteration0 + 1)..=num_iterations {
        let it_start = Instant::now();
        let schedule = Schedule::of(cfg, iteration);
        // fine-tuning: its phase in PPO iteration j = iteration - k_im; the
        // policy PPO starts from, kept (made at PPO's first iteration; before
        // the iteration's seed, as its initialisation draws from libtorch's
        // generator: a resumed run loads it at another iteration)
        let finetune = schedule.finetune;
        if finetune.is_some() && cfg.finetune.active() && reference.is_none() {
            reference = Some(start_finetune(cfg, run_dir, &agent)?);
        }
        // a batch collected during the last update (ppo.overlap) was seeded then
        if prefetched.is_none() {
            tch::manual_seed(iteration_seed(cfg.run.seed, iteration));
        }
        if !schedule.imitating {
            envs.drop_expert_labels(cfg)?;
        }
        let lr_scale: Option<Vec<f64>> = finetune.map(|ph| {
            named
                .iter()
                .map(|(name, t)| {
                    let critic = name.starts_with("policy/critic.");
                    // the frozen actor builds no graph in the critic-only phase
                    let _ = t
                        .shallow_clone()
                        .set_requires_grad(critic || !ph.critic_only);
                    if critic {
                        1.0
                    } else {
                        ph.actor_lr_frac
                    }
                })
                .collect()
        });

        // ---- rollout ---------------------------------------------------------
        let (mut batch, rollout_s) = match prefetched.take() {
            Some(p) => {
                global_step = p.global_step;
                (p.batch, p.rollout_s)
            }
            None => {
                let b = collect(
                    cfg,
                    &agent,
                    &mut envs,
                    &schedule,
                    &mut global_step,
                    &mut logs.episodes,
                    None,
                )?;
                (b, it_start.elapsed().as_secs_f64())
            }
        };
        let update_start = Instant::now();

        // ---- optimize the policy and value network ----------------------------
        // ppo.overlap: the next iteration's rollout runs beside this update,
        // on a copy of the policy as it is before it (see PpoConfig::overlap)
        let overlap = match &actor {
            Some(a) if overlaps(cfg, iteration) && !opts.stop.load(Ordering::SeqCst) => Some(a),
            _ => None,
        };
        let update = if schedule.imitating {
            tch::set_num_threads(cfg.run.update_threads.unwrap_or(cfg.run.torch_threads));
            let mut step = |loss: &Tensor| {
                optimizer_step_scaled(
                    &params,
                    &mut adam,
                    loss,
                    cfg.ppo.max_grad_norm,
                    schedule.lr,
                    lr_scale.as_deref(),
                )
            };
            let u = imitation_update(
                cfg,
                &agent,
                &batch,
                im_data.as_mut(),
                iteration,
                run_dir,
                &mut step,
            )?;
            tch::set_num_threads(cfg.run.torch_threads);
            u
        } else {
            let update_in = UpdateIn {
                cfg,
                agent: &mut agent,
                batch: &mut batch,
                reference: reference.as_mut(),
                params: &mut params,
                adam: &mut adam,
                iteration,
                run_dir,
                lr: schedule.lr,
                lr_scale: lr_scale.as_deref(),
                finetune: finetune.expect("a PPO iteration"),
            };
            match overlap {
                Some(actor) => {
                    let (update, next) = overlapped_update(
                        update_in,
                        actor,
                        &mut envs,
                        global_step,
                        &mut logs.episodes,
                    )?;
                    prefetched = Some(next);
                    update
                }
                None => {
                    tch::set_num_threads(cfg.run.update_threads.unwrap_or(cfg.run.torch_threads));
                    let u = update_in.run()?;
                    tch::set_num_threads(cfg.run.torch_threads);
                    u
                }
            }
        };
        let update_s = update_start.elapsed().as_secs_f64();

        // ---- record -----------------------------------------------------------
        let wall = wall_before + start.elapsed().as_secs_f64();
        let sps = batch_size as f64 / it_start.elapsed().as_secs_f64();
        let times = [sps, wall, rollout_s, update_s];
        let line = logs.metrics_row(iteration, global_step, &schedule, &batch, &update, times)?;
        bar.set_position(global_step);
        if opts.log_every > 0 && (iteration % opts.log_every == 0 || iteration == num_iterations) {
            say(
                &bar,
                format!("iter {iteration}/{num_iterations} step {global_step} {line}"),
            );
        }

        // ---- periodic evaluation (fixed seeds, the nodes' controller) -----------
        let stop = opts.stop.load(Ordering::SeqCst);
        let last_iter = iteration == num_iterations;
        let switch_iter = k_im > 0 && iteration == k_im; // the last imitation iteration
        if cfg.eval.every > 0 && (iteration % cfg.eval.every == 0 || last_iter || switch_iter) {
            let (success, line) = eval_row(
                cfg,
                &agent,
                &mut eval_pool,
                &mut logs,
                iteration,
                global_step,
            )?;
            summary.last_eval_success = Some(success);
            say(&bar, format!("eval iter {iteration}: {line}"));
        }

        // ---- checkpoint ---------------------------------------------------------
        summary.iterations = iteration;
        summary.global_step = global_step;
        // a stop with the next batch already collected waits for its update
        // (the checkpoint's env cursors are past it)
        let stop = stop && prefetched.is_none();
        debug_assert!(
            prefetched.is_none()
                || !(iteration % cfg.run.checkpoint_every == 0 || last_iter || switch_iter),
            "no overlap into a checkpoint"
        );
        if iteration % cfg.run.checkpoint_every == 0 || last_iter || stop || switch_iter {
            let mut csv_bytes = logs.flush()?;
            if let (Some(d), true) = (im_data.as_mut(), schedule.imitating) {
                csv_bytes.insert(crate::imitation::FILE_NAME.to_string(), d.sync()?);
            }
            let state = CheckpointState {
                format: STATE_FORMAT.into(),
                version: STATE_VERSION,
                iteration,
                global_step,
                adam_step: adam.step,
                csv_bytes,
                env_cursors: envs.pool.cursors().to_vec(),
                wall_s: wall,
                prev_targets: envs
                    .cmd_vel
                    .as_ref()
                    .map(|c| c.prev_targets().to_vec())
                    .unwrap_or_default(),
            };
            save_checkpoint(cfg, run_dir, &agent, &named, &adam, &state)?;
            if switch_iter {
                // the imitation's result, kept beside the rolling checkpoints
                keep_copy(run_dir, iteration, IMITATION_FINAL)?;
            }
            if !schedule.imitating {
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
                    "stopped at iteration {iteration} (checkpoint written); continue with \
                     --resume {}",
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
    envs.pool.close();
    if let Some(mut p) = eval_pool {
        p.close();
    }
    Ok(summary)
}

/// `ppo.overlap`: iteration `it`'s update (`update_in`) on a thread of its own
/// (one libtorch thread) while `actor`, a copy of the policy as it is before
/// the update, collects iteration `it + 1`'s batch on `envs` (its seed and its
/// action noise drawn first: the update draws from libtorch's generator too).
/// The batch comes back lagged, with its rollout time and the env steps
/// counted once it is in; libtorch's threads are reset to `run.torch_threads`.
fn overlapped_update(
    update_in: UpdateIn<'_>,
    actor: &Agent,
    envs: &mut Envs,
    global_step: u64,
    episodes_csv: &mut Csv,
) -> anyhow::Result<(UpdateStats, Prefetched)> {
    let cfg = update_in.cfg;
    let next = update_in.iteration + 1;
    actor.copy_weights_from(update_in.agent);
    tch::manual_seed(iteration_seed(cfg.run.seed, next));
    let noise = Tensor::randn(
        [cfg.ppo.num_steps as i64, cfg.env.num_envs as i64, 3],
        (Kind::Float, Device::Cpu),
    );
    let next_schedule = Schedule::of(cfg, next);
    let mut next_step = global_step;
    let (update, collected) = std::thread::scope(|s| {
        let worker = s.spawn(move || {
            // one thread each: the cores are the env workers', the
            // rollout's and this update's
            tch::set_num_threads(1);
            update_in.run()
        });
        let t0 = Instant::now();
        let b = collect(
            cfg,
            actor,
            envs,
            &next_schedule,
            &mut next_step,
            episodes_csv,
            Some(&noise),
        );
        let secs = t0.elapsed().as_secs_f64();
        let u = worker.join().expect("the update thread panicked");
        (u, b.map(|b| (b, secs)))
    });
    // the worker's setting may be process-wide (libtorch's own pool)
    tch::set_num_threads(cfg.run.torch_threads);
    let (mut batch, rollout_s) = collected?;
    batch.lagged = true;
    Ok((
        update?,
        Prefetched {
            batch,
            rollout_s,
            global_step: next_step,
        },
    ))
}

/// A batch collected during the last iteration's update (`ppo.overlap`).
struct Prefetched {
    batch: Batch,
    rollout_s: f64,
    /// The env steps counted once it is in.
    global_step: u64,
}

/// Whether iteration `it`'s update overlaps iteration `it + 1`'s rollout
/// (`ppo.overlap`): both are PPO iterations and `it` ends in no checkpoint (a
/// checkpoint holds no batch in flight). An evaluation after `it` flies the
/// updated policy on its own pool once the update is done, the next batch
/// waiting. A function of the config and the iteration alone, so a resumed
/// run overlaps where the unbroken one did.
pub fn overlaps(cfg: &TrainConfig, it: u64) -> bool {
    let k_im = cfg.imitation.iterations;
    cfg.ppo.overlap
        && it > k_im
        && it < cfg.num_iterations()
        && !it.is_multiple_of(cfg.run.checkpoint_every)
}

/// One PPO update's inputs, movable to the thread it runs on beside an
/// overlapped rollout (libtorch's tensors are `Send`, not `Sync`: the thread
/// holds them by `&mut`).
struct UpdateIn<'a> {
    cfg: &'a TrainConfig,
    agent: &'a mut Agent,
    batch: &'a mut Batch,
    reference: Option<&'a mut Agent>,
    params: &'a mut Vec<Tensor>,
    adam: &'a mut Adam,
    iteration: u64,
    run_dir: &'a Path,
    lr: f64,
    lr_scale: Option<&'a [f64]>,
    finetune: FinetunePhase,
}

impl UpdateIn<'_> {
    fn run(self) -> anyhow::Result<UpdateStats> {
        let (cfg, ph) = (self.cfg, self.finetune);
        let params: &[Tensor] = self.params;
        let adam = self.adam;
        let mut step = |loss: &Tensor| {
            optimizer_step_scaled(
                params,
                adam,
                loss,
                cfg.ppo.max_grad_norm,
                self.lr,
                self.lr_scale,
            )
        };
        let reg = match &self.reference {
            Some(r) if ph.kl_coef > 0.0 => {
                Some((reference_outputs(cfg, r, self.batch), ph.kl_coef))
            }
            _ => None,
        };
        ppo_update(
            cfg,
            self.agent,
            self.batch,
            self.iteration,
            self.run_dir,
            ph,
            reg,
            &mut step,
        )
    }
}

/// The in-run evaluation (`eval.*` seeds, on `pool`, made at the first one)
/// and its `eval.csv` row; its success rate and log line.
fn eval_row(
    cfg: &TrainConfig,
    agent: &Agent,
    pool: &mut Option<EnvPool>,
    logs: &mut Logs,
    iteration: u64,
    global_step: u64,
) -> anyhow::Result<(f64, String)> {
    let t0 = Instant::now();
    let pool = match pool {
        Some(p) => p,
        None => {
            let k = (cfg.eval.episodes as usize).min(cfg.env.num_envs).max(1);
            pool.insert(EnvPool::new(pool_spec(cfg, k))?)
        }
    };
    let res = evaluate(cfg, agent, pool, cfg.eval.seed, cfg.eval.episodes)?;
    let line = logs.eval_row(iteration, global_step, &res, t0.elapsed().as_secs_f64())?;
    Ok((res.success_rate(), line))
}

/// A resumed run: its checkpoint's weights and Adam moments into `agent` and
/// `adam`, the CSVs cut back to what the checkpoint saw; the counters.
fn resume(
    ck: &Path,
    run_dir: &Path,
    agent: &Agent,
    named: &[(String, Tensor)],
    adam: &mut Adam,
) -> anyhow::Result<CheckpointState> {
    let state: CheckpointState = serde_json::from_slice(&std::fs::read(ck.join("state.json"))?)
        .with_context(|| format!("{}/state.json", ck.display()))?;
    anyhow::ensure!(
        state.format == STATE_FORMAT && state.version == STATE_VERSION,
        "{}: not a visdyn-train checkpoint v{STATE_VERSION}",
        ck.display()
    );
    load_weights(agent, ck)?;
    adam.load_moments(named, &ck.join("optimizer.safetensors"))?;
    adam.restore_step(state.adam_step);
    for (name, len) in &state.csv_bytes {
        Csv::truncate(&run_dir.join(name), *len)?;
    }
    Ok(state)
}

/// An iteration's learning rate and expert share: the imitation (DAgger)
/// iterations first, then PPO, whose linear annealing spans its own iterations.
#[derive(Debug, Clone, Copy)]
pub struct Schedule {
    pub imitating: bool,
    /// PPO iterations: the fine-tune's phase ([`crate::config::FinetuneConfig`]).
    pub finetune: Option<FinetunePhase>,
    /// The probability that an env flies the expert's action (0 under PPO).
    pub beta: f64,
    pub lr: f64,
}

impl Schedule {
    pub fn of(cfg: &TrainConfig, iteration: u64) -> Self {
        let k_im = cfg.imitation.iterations;
        let num_iterations = cfg.num_iterations();
        let imitating = iteration <= k_im;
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
        Self {
            imitating,
            finetune: (!imitating).then(|| cfg.finetune.phase(iteration - k_im)),
            beta,
            lr,
        }
    }
}

/// The run's CSVs: `metrics.csv` (a row per iteration), `episodes.csv` (a row
/// per finished training episode), `eval.csv` (a row per evaluation).
struct Logs {
    metrics: Csv,
    episodes: Csv,
    eval: Csv,
}

impl Logs {
    fn open(run_dir: &Path) -> anyhow::Result<Self> {
        Ok(Self {
            metrics: Csv::open(&run_dir.join("metrics.csv"), &METRICS_COLUMNS)?,
            episodes: Csv::open(&run_dir.join("episodes.csv"), &EPISODE_COLUMNS)?,
            eval: Csv::open(&run_dir.join("eval.csv"), &EVAL_COLUMNS)?,
        })
    }

    /// The iteration's row; returns the log line's summary.
    fn metrics_row(
        &mut self,
        iteration: u64,
        global_step: u64,
        schedule: &Schedule,
        batch: &Batch,
        u: &UpdateStats,
        [sps, wall, rollout_s, update_s]: [f64; 4],
    ) -> anyhow::Result<String> {
        let finished = &batch.finished;
        let rets: Vec<f64> = finished.iter().map(|e| e.episode_return).collect();
        let lens: Vec<f64> = finished.iter().map(|e| e.length as f64).collect();
        let succ: Vec<f64> = finished
            .iter()
            .map(|e| (e.outcome == "success") as u8 as f64)
            .collect();
        let last = u.last.as_ref();
        self.metrics.row(&[
            iteration.to_string(),
            global_step.to_string(),
            fmt_f(Some(schedule.lr)),
            fmt_f(mean(&rets)),
            fmt_f(mean(&lens)),
            fmt_f(mean(&succ)),
            finished.len().to_string(),
            fmt_f(last.map(|l| l.v_loss.double_value(&[]))),
            fmt_f(last.map(|l| l.pg_loss.double_value(&[]))),
            fmt_f(
                last.map(|l| l.entropy.double_value(&[]))
                    .or(u.imitation_entropy),
            ),
            fmt_f(last.map(|l| l.old_approx_kl.double_value(&[]))),
            fmt_f(last.map(|l| l.approx_kl.double_value(&[]))),
            fmt_f(mean(&u.clipfracs)),
            fmt_f(Some(explained_variance(&batch.values, &batch.returns))),
            fmt_f(Some(u.grad_norm)),
            fmt_f(Some(sps)),
            fmt_f(Some(wall)),
            fmt_f(Some(rollout_s)),
            fmt_f(Some(update_s)),
            fmt_f(u.imitation_loss),
            fmt_f(Some(schedule.beta)),
            fmt_f(u.on_policy.dodge_frac),
            fmt_f(u.on_policy.se_dodge),
            fmt_f(u.on_policy.se_steer),
            fmt_f(mean(&u.kl_ref)),
            fmt_f(schedule.finetune.map(|f| f.kl_coef)),
            fmt_f(schedule.finetune.map(|f| f.actor_lr_frac)),
            (batch.lagged as u8).to_string(),
            fmt_f(u.behaviour_weight.map(|w| w.0)),
            fmt_f(u.behaviour_weight.map(|w| w.1)),
        ])?;
        Ok(format!(
            "return {} success {} episodes {} sps {sps:.0} wall {wall:.0}s",
            mean(&rets).map(|x| format!("{x:.2}")).unwrap_or("-".into()),
            mean(&succ).map(|x| format!("{x:.2}")).unwrap_or("-".into()),
            finished.len()
        ))
    }

    /// An evaluation's row; returns the log line's summary.
    fn eval_row(
        &mut self,
        iteration: u64,
        global_step: u64,
        res: &EvalResult,
        eval_s: f64,
    ) -> anyhow::Result<String> {
        let e = &res.episodes;
        let f = |g: &dyn Fn(&EpisodeStats) -> f64| mean(&e.iter().map(g).collect::<Vec<_>>());
        self.eval.row(&[
            iteration.to_string(),
            global_step.to_string(),
            e.len().to_string(),
            fmt_f(Some(res.success_rate())),
            fmt_f(f(&|x| x.gates_passed as f64)),
            fmt_f(f(&|x| x.hits as f64)),
            fmt_f(f(&|x| x.episode_return)),
            fmt_f(f(&|x| x.length as f64)),
            fmt_f(Some(eval_s)),
            fmt_f(Some(res.hit_rate())),
            fmt_f(Some(res.crash_rate())),
        ])?;
        Ok(format!(
            "success {:.2} hit {:.2} crash {:.2} gates {:.2} return {:.2} ({} episodes)",
            res.success_rate(),
            res.hit_rate(),
            res.crash_rate(),
            f(&|x| x.gates_passed as f64).unwrap_or(0.0),
            f(&|x| x.episode_return).unwrap_or(0.0),
            e.len()
        ))
    }

    /// Flushes the CSVs; their lengths, for the checkpoint.
    fn flush(&mut self) -> anyhow::Result<std::collections::BTreeMap<String, u64>> {
        let mut csv_bytes = std::collections::BTreeMap::new();
        csv_bytes.insert("metrics.csv".to_string(), self.metrics.flush()?);
        csv_bytes.insert("episodes.csv".to_string(), self.episodes.flush()?);
        csv_bytes.insert("eval.csv".to_string(), self.eval.flush()?);
        Ok(csv_bytes)
    }
}

/// The training envs: the pool, each env's frame history, the observation.
struct Envs {
    pool: EnvPool,
    history: FrameHistory,
    obs: Obs,
    /// `finetune.dynamics`: the module whose estimate the policy flies on.
    in_loop: Option<InLoop>,
    /// `env.cmd_vel_safety`: the safety layers the targets fly through.
    cmd_vel: Option<CmdVelLoop>,
}

impl Envs {
    /// A new run's envs (seeds `run.seed + i`), or a resumed run's restored to
    /// the checkpoint's cursors; `expert_labels` while imitation iterations remain.
    fn start(
        cfg: &TrainConfig,
        agent: &Agent,
        state: Option<&CheckpointState>,
        expert_labels: bool,
    ) -> anyhow::Result<Self> {
        let mut pool = EnvPool::new(PoolSpec {
            expert_labels,
            ..pool_spec(cfg, cfg.env.num_envs)
        })?;
        let mut history = FrameHistory::new(agent.frames);
        let mut in_loop = match &cfg.finetune.dynamics {
            Some(d) => Some(InLoop::load(
                d,
                cfg.env.num_envs,
                cfg.p_max(),
                agent.policy.model.config().d_model,
            )?),
            None => None,
        };
        let mut cmd_vel = if cfg.env.cmd_vel_safety {
            Some(CmdVelLoop::new(cfg.env.num_envs)?)
        } else {
            None
        };
        let mut obs = match state {
            None => {
                let o = pool.reset(cfg.run.seed)?;
                history.reset_all(agent.frame_rep(&o.image).as_ref());
                o
            }
            Some(s) => {
                let seen = pool.restore(&s.env_cursors)?;
                if let Some(m) = in_loop.as_mut() {
                    m.restore(&seen)?;
                }
                if let Some(c) = cmd_vel.as_mut() {
                    c.restore(&s.env_cursors, &s.prev_targets)?;
                }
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
        if let Some(c) = &cmd_vel {
            obs.prev_action = c.prev_actions();
        }
        Ok(Self {
            pool,
            history,
            obs,
            in_loop,
            cmd_vel,
        })
    }

    /// PPO from here on: the expert's labels cost its time, so a pool without
    /// them, at the same cursors.
    fn drop_expert_labels(&mut self, cfg: &TrainConfig) -> anyhow::Result<()> {
        if self.pool.spec().expert_labels {
            let cursors = self.pool.cursors().to_vec();
            self.pool.close();
            self.pool = EnvPool::new(pool_spec(cfg, cfg.env.num_envs))?;
            self.pool.restore(&cursors)?;
        }
        Ok(())
    }
}

/// DAgger's aggregated data set while imitation iterations remain (resumed
/// from the run folder's `imitation_data.bin`).
fn imitation_data(
    cfg: &TrainConfig,
    run_dir: &Path,
    envs: &Envs,
    state: Option<&CheckpointState>,
    iteration0: u64,
) -> anyhow::Result<Option<crate::imitation::ImitationData>> {
    let k_im = cfg.imitation.iterations;
    if !(cfg.imitation.aggregate && iteration0 < k_im) {
        return Ok(None);
    }
    let batch_size = cfg.batch_size();
    let fields = crate::imitation::Fields {
        hist: envs
            .history
            .hist
            .as_ref()
            .map(|h| (h.size()[1..].to_vec(), h.kind())),
        privileged: envs.obs.privileged.size()[1],
        mask: envs.obs.mask.size()[1],
    };
    let capacity = (k_im as usize * batch_size) as i64;
    Ok(Some(match state {
        Some(s) => crate::imitation::ImitationData::resume(
            run_dir,
            fields,
            capacity,
            batch_size as i64,
            s.csv_bytes
                .get(crate::imitation::FILE_NAME)
                .copied()
                .unwrap_or(0),
        )?,
        None => crate::imitation::ImitationData::create(run_dir, fields, capacity)?,
    }))
}

/// One iteration's batch, flattened to `(num_steps * num_envs, ...)`.
pub struct Batch {
    hist: Option<Tensor>,
    privileged: Tensor,
    mask: Tensor,
    /// `finetune.dynamics`: the module's tokens `(b, rows, d)` and presence
    /// `(b, rows)` the policy flew on (instead of its MLP on `privileged`).
    predicted: Option<(Tensor, Tensor)>,
    prev: Tensor,
    actions: Tensor,
    logp: Tensor,
    advantages: Tensor,
    returns_t: Tensor,
    values_t: Tensor,
    /// Imitation iterations: the expert's labels, dodge flags, the policy's means.
    expert: Option<(Tensor, Tensor, Tensor)>,
    values: Vec<f32>,
    returns: Vec<f32>,
    finished: Vec<EpisodeStats>,
    /// Collected by the policy from before the last update (`ppo.overlap`):
    /// the update takes the decoupled objective.
    lagged: bool,
}

/// `num_steps` steps of every env: PPO's rollout (the policy's Gaussian
/// sampled, its clipped sample sent) or, imitating, DAgger's (each env flies
/// the expert with probability beta, every visited observation labelled, the
/// student on noisy object tokens where `imitation.token_noise` says); GAE on
/// the rewards.
/// `noise` `(num_steps, envs, 3)`: the standard-normal draws of the action
/// samples, drawn before (an overlapped rollout: the update beside it draws
/// from libtorch's generator too); none: one `randn_like` per step.
#[allow(clippy::too_many_arguments)]
fn collect(
    cfg: &TrainConfig,
    agent: &Agent,
    envs: &mut Envs,
    schedule: &Schedule,
    global_step: &mut u64,
    episodes_csv: &mut Csv,
    noise: Option<&Tensor>,
) -> anyhow::Result<Batch> {
    let num_envs = cfg.env.num_envs;
    let num_steps = cfg.ppo.num_steps;
    let batch_size = cfg.batch_size();
    let cap = speed_cap(cfg);
    let imitating = schedule.imitating;
    let n = num_envs as i64;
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
    let mut b_pred = Vec::new();
    let mut b_pres = Vec::new();
    let Envs {
        pool,
        history,
        obs,
        in_loop,
        cmd_vel,
    } = envs;
    for step in 0..num_steps {
        *global_step += num_envs as u64;
        if let Some(h) = &history.hist {
            b_hist.push(h.shallow_clone());
        }
        b_priv.push(obs.privileged.shallow_clone());
        b_mask.push(obs.mask.shallow_clone());
        b_prev.push(obs.prev_action.shallow_clone());
        let estimate = match in_loop.as_mut() {
            Some(m) => Some(m.estimate(obs, true)?),
            None => None,
        };
        let (action, logp, value, policy_mean) = tch::no_grad(|| {
            // DAgger's student flies on noisy object tokens (imitation.token_noise)
            let out = match &estimate {
                Some(e) => agent.forward_predicted(
                    history.hist.as_ref(),
                    &e.tokens,
                    &e.presence,
                    &obs.prev_action,
                    None, // no future tokens in the loop (validated)
                ),
                None => agent.forward_with_token_noise(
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
                ),
            };
            let std = out.log_std.exp();
            let z = match noise {
                Some(z) => z.get(step as i64),
                None => out.mean.randn_like(),
            };
            let action = &out.mean + &std * z;
            let logp = gaussian_log_prob(&action, &out.mean, &out.log_std);
            (action, logp, out.value, out.mean)
        });
        values.extend(to_vec_f32(&value));
        // the unclipped sample is what PPO's ratio uses; the env gets it clipped
        let mut sent = actions_of(&action.clamp(-cap as f64, cap as f64));
        if imitating {
            // DAgger: label the visited observation; fly the expert with prob. beta
            let expert = pool.expert_actions()?;
            let fly_expert = Vec::<f32>::try_from(&Tensor::rand([n], (Kind::Float, Device::Cpu)))
                .expect("float tensor");
            for (i, e) in actions_of(&expert.clamp(-cap as f64, cap as f64))
                .into_iter()
                .enumerate()
            {
                if (fly_expert[i] as f64) < schedule.beta {
                    sent[i] = e;
                }
            }
            b_expert.push(expert);
            b_dodge.push(pool.expert_dodging()?);
            b_mean.push(policy_mean);
        }
        if let Some(e) = estimate {
            b_pred.push(e.tokens);
            b_pres.push(e.presence);
        }
        b_act.push(action);
        b_logp.push(logp);
        let mut out = match cmd_vel.as_mut() {
            Some(c) => pool.step(&c.filter(&sent)?)?,
            None => pool.step(&sent)?,
        };
        let scale = cfg.env.reward_scale as f32;
        rewards.extend(out.reward.iter().map(|&r| r as f32 * scale));
        let step_ends: Vec<bool> = (0..num_envs)
            .map(|i| out.terminated[i] || out.truncated[i])
            .collect();
        ends.extend(&step_ends);
        token_noise.restart(&step_ends);
        if let Some(c) = cmd_vel.as_mut() {
            // the policy's own last target is its prev_action (policy_node's)
            if let Some(fo) = out.final_obs.as_mut() {
                fo.prev_action = c.prev_actions();
            }
            c.restart(&step_ends);
            out.obs.prev_action = c.prev_actions();
        }
        truncs.extend(&out.truncated);
        // a truncated episode is bootstrapped from the value of its final observation
        let mut fv = vec![0.0f32; num_envs];
        if out.truncated.iter().any(|&t| t) {
            let fo = out
                .final_obs
                .as_ref()
                .expect("final obs when an episode ends");
            let fhist = history.peek_push(agent.frame_rep(&fo.image).as_ref());
            let v = to_vec_f32(&value_of(agent, in_loop.as_mut(), fhist.as_ref(), fo)?);
            for i in 0..num_envs {
                if out.truncated[i] {
                    fv[i] = v[i];
                }
            }
        }
        final_values.extend(fv);
        if let Some(m) = in_loop.as_mut() {
            m.restart(&step_ends);
        }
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
        *obs = out.obs;
        history.push(agent.frame_rep(&obs.image).as_ref(), &step_ends);
    }
    let last_values = value_of(agent, in_loop.as_mut(), history.hist.as_ref(), obs)?;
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
    // (steps, envs, ...) -> (steps * envs, ...)
    let flat = |v: &[Tensor]| -> Tensor {
        let t = Tensor::stack(v, 0);
        let mut s = t.size();
        s.remove(0);
        s[0] = -1;
        t.reshape(&s)
    };
    Ok(Batch {
        hist: (!b_hist.is_empty()).then(|| flat(&b_hist)),
        privileged: flat(&b_priv),
        mask: flat(&b_mask),
        predicted: (!b_pred.is_empty()).then(|| (flat(&b_pred), flat(&b_pres))),
        prev: flat(&b_prev),
        actions: flat(&b_act),
        logp: flat(&b_logp),
        advantages: Tensor::from_slice(&advantages),
        returns_t: Tensor::from_slice(&returns),
        values_t: Tensor::from_slice(&values),
        expert: imitating.then(|| (flat(&b_expert), flat(&b_dodge), flat(&b_mean))),
        values,
        returns,
        finished,
        lagged: false,
    })
}

/// V(obs) with the frame history `hist`, on the object tokens the rollout
/// flies on: the module's estimate (looked at, not kept in its windows) or
/// the privileged rows.
fn value_of(
    agent: &Agent,
    in_loop: Option<&mut InLoop>,
    hist: Option<&Tensor>,
    obs: &Obs,
) -> anyhow::Result<Tensor> {
    let estimate = match in_loop {
        Some(m) => Some(m.estimate(obs, false)?),
        None => None,
    };
    Ok(tch::no_grad(|| {
        match &estimate {
            Some(e) => {
                agent.forward_predicted(hist, &e.tokens, &e.presence, &obs.prev_action, None)
            }
            None => agent.forward(hist, &obs.privileged, &obs.mask, &obs.prev_action),
        }
        .value
    }))
}

impl Batch {
    /// `agent` on the samples `idx` of the batch, on the object tokens the
    /// rollout flew on (the privileged rows through its MLP, or the module's
    /// estimate).
    fn forward(&self, agent: &Agent, idx: &Tensor) -> visdyn_models::PolicyOutput {
        let hist = self.hist.as_ref().map(|h| h.index_select(0, idx));
        let prev = self.prev.index_select(0, idx);
        match &self.predicted {
            Some((tokens, presence)) => agent.forward_predicted(
                hist.as_ref(),
                &tokens.index_select(0, idx),
                &presence.index_select(0, idx),
                &prev,
                None,
            ),
            None => agent.forward(
                hist.as_ref(),
                &self.privileged.index_select(0, idx),
                &self.mask.index_select(0, idx),
                &prev,
            ),
        }
    }
}

/// What an update reports for `metrics.csv`.
#[derive(Default)]
struct UpdateStats {
    /// PPO: the last minibatch's loss parts.
    last: Option<crate::ppo::LossParts>,
    clipfracs: Vec<f64>,
    grad_norm: f64,
    imitation_loss: Option<f64>,
    imitation_entropy: Option<f64>,
    on_policy: OnPolicyError,
    /// Fine-tuning: KL(pi || pi_ref) of each minibatch.
    kl_ref: Vec<f64>,
    /// A lagged batch: the mean and max of pi_prox / pi_behaviour over it.
    behaviour_weight: Option<(f64, f64)>,
}

/// The imitation iterations' update: the policy's mean fitted to the expert's
/// labels (and the value head to the returns) on this batch or, aggregating,
/// on minibatches of every labelled observation so far.
fn imitation_update(
    cfg: &TrainConfig,
    agent: &Agent,
    b: &Batch,
    mut im_data: Option<&mut crate::imitation::ImitationData>,
    iteration: u64,
    run_dir: &Path,
    step: &mut dyn FnMut(&Tensor) -> f64,
) -> anyhow::Result<UpdateStats> {
    let batch_size = cfg.batch_size();
    let minibatch_size = cfg.minibatch_size();
    let (b_expert, b_dodge, b_mean) = b.expert.as_ref().expect("an imitation batch");
    let mut stats = UpdateStats {
        on_policy: OnPolicyError::of(b_mean, b_expert, b_dodge),
        ..UpdateStats::default()
    };
    if let Some(d) = im_data.as_deref_mut() {
        d.push(&crate::imitation::Minibatch {
            hist: b.hist.as_ref().map(|h| h.shallow_clone()),
            privileged: b.privileged.shallow_clone(),
            mask: b.mask.shallow_clone(),
            prev: b.prev.shallow_clone(),
            label: b_expert.shallow_clone(),
            ret: b.returns_t.shallow_clone(),
            dodge: b_dodge.shallow_clone(),
        })?;
    }
    let epochs = cfg.imitation.epochs.unwrap_or(cfg.ppo.update_epochs);
    for epoch in 0..epochs {
        let perm = Tensor::randperm(batch_size as i64, (Kind::Int64, Device::Cpu));
        for (mb, start_i) in (0..batch_size).step_by(minibatch_size).enumerate() {
            // the whole aggregated set (DAgger) or this iteration's batch
            let mb_data = match &im_data {
                Some(d) => d.sample(minibatch_size as i64),
                None => {
                    let idx = perm.narrow(0, start_i as i64, minibatch_size as i64);
                    crate::imitation::Minibatch {
                        hist: b.hist.as_ref().map(|h| h.index_select(0, &idx)),
                        privileged: b.privileged.index_select(0, &idx),
                        mask: b.mask.index_select(0, &idx),
                        prev: b.prev.index_select(0, &idx),
                        label: b_expert.index_select(0, &idx),
                        ret: b.returns_t.index_select(0, &idx),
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
            let (mut loss, se) = imitation_loss_parts(
                &out.mean,
                &out.log_std,
                &mb_data.label,
                &out.value,
                &mb_data.ret,
                cfg.ppo.vf_coef,
                cfg.imitation.loss,
            );
            if cfg.debug.inject_nan_at_iteration == Some(iteration) {
                loss = &loss * f64::NAN;
            }
            ensure_finite(
                loss.double_value(&[]),
                "imitation loss",
                &format!("iteration {iteration}, epoch {epoch}, minibatch {mb}"),
                run_dir,
            )?;
            stats.grad_norm = step(&loss);
            stats.imitation_loss = Some(se);
            stats.imitation_entropy = Some(
                gaussian_entropy(&out.log_std)
                    .mean(Kind::Float)
                    .double_value(&[]),
            );
        }
    }
    Ok(stats)
}

/// PPO's update (CleanRL's): `update_epochs` epochs of shuffled minibatches of
/// the clipped surrogate + value + entropy loss, stopping early past `target_kl`.
///
/// Fine-tuning ([`FinetunePhase`]): in the critic-only phase the loss is the
/// value term alone; `reg` = (pi_ref's mean and log std on the batch, coef)
/// adds `coef * KL(pi || pi_ref)`.
#[allow(clippy::too_many_arguments)]
fn ppo_update(
    cfg: &TrainConfig,
    agent: &Agent,
    b: &Batch,
    iteration: u64,
    run_dir: &Path,
    phase: FinetunePhase,
    reg: Option<((Tensor, Tensor), f64)>,
    step: &mut dyn FnMut(&Tensor) -> f64,
) -> anyhow::Result<UpdateStats> {
    let batch_size = cfg.batch_size();
    let minibatch_size = cfg.minibatch_size();
    let coefs = LossCoefs {
        clip_coef: cfg.ppo.clip_coef,
        clip_vloss: cfg.ppo.clip_vloss,
        ent_coef: cfg.ppo.ent_coef,
        vf_coef: cfg.ppo.vf_coef,
        norm_adv: cfg.ppo.norm_adv,
    };
    let mut stats = UpdateStats::default();
    // a lagged batch (ppo.overlap): the clip is around the policy as it is now
    // (proximal), each sample weighted by pi_prox / pi_behaviour (Hilton et
    // al. 2022, decoupled PPO); an on-policy batch: pi_prox is pi_behaviour
    let (old_logp, weights) = if b.lagged {
        let prox = proximal_log_prob(cfg, agent, b);
        let w = (&prox - &b.logp).exp();
        stats.behaviour_weight = Some((
            w.mean(Kind::Float).double_value(&[]),
            w.max().double_value(&[]),
        ));
        (prox, Some(w))
    } else {
        (b.logp.shallow_clone(), None)
    };
    'epochs: for epoch in 0..cfg.ppo.update_epochs {
        let perm = Tensor::randperm(batch_size as i64, (Kind::Int64, Device::Cpu));
        for (mb, start_i) in (0..batch_size).step_by(minibatch_size).enumerate() {
            let idx = perm.narrow(0, start_i as i64, minibatch_size as i64);
            let out = b.forward(agent, &idx);
            let new_logp =
                gaussian_log_prob(&b.actions.index_select(0, &idx), &out.mean, &out.log_std);
            let entropy = gaussian_entropy(&out.log_std);
            let mut parts = ppo_loss(
                &new_logp,
                &old_logp.index_select(0, &idx),
                &b.advantages.index_select(0, &idx),
                &out.value,
                &b.values_t.index_select(0, &idx),
                &b.returns_t.index_select(0, &idx),
                &entropy,
                weights.as_ref().map(|w| w.index_select(0, &idx)).as_ref(),
                coefs,
            );
            if phase.critic_only {
                parts.loss = &parts.v_loss * coefs.vf_coef;
            }
            if let Some(((ref_mean, ref_log_std), coef)) = &reg {
                let kl = gaussian_kl(
                    &out.mean,
                    &out.log_std,
                    &ref_mean.index_select(0, &idx),
                    &ref_log_std.index_select(0, &idx),
                )
                .mean(Kind::Float);
                stats.kl_ref.push(kl.double_value(&[]));
                if !phase.critic_only {
                    parts.loss = &parts.loss + &kl * *coef;
                }
            }
            if cfg.debug.inject_nan_at_iteration == Some(iteration) {
                parts.loss = &parts.loss * f64::NAN;
            }
            ensure_finite(
                parts.loss.double_value(&[]),
                "loss",
                &format!(
                    "iteration {iteration}, epoch {epoch}, minibatch {mb} (policy {}, \
                     value {}, entropy {})",
                    parts.pg_loss.double_value(&[]),
                    parts.v_loss.double_value(&[]),
                    parts.entropy.double_value(&[])
                ),
                run_dir,
            )?;
            stats.grad_norm = step(&parts.loss);
            stats.clipfracs.push(parts.clipfrac.double_value(&[]));
            let kl = parts.approx_kl.double_value(&[]);
            stats.last = Some(parts);
            if cfg.ppo.target_kl.is_some_and(|t| kl > t) {
                break 'epochs;
            }
        }
    }
    Ok(stats)
}

/// Fine-tuning starts (PPO's first iteration): `finetune.init_log_std` set,
/// then the policy as it is now kept in `<run>/reference/` (PPO's start,
/// pi_ref of the regulariser), and loaded as a frozen agent. A resumed run
/// finds the folder and loads it as it was.
fn start_finetune(cfg: &TrainConfig, run_dir: &Path, agent: &Agent) -> anyhow::Result<Agent> {
    let dir = run_dir.join(REFERENCE);
    if !dir.join("policy.safetensors").exists() {
        if let Some(v) = cfg.finetune.init_log_std {
            tch::no_grad(|| {
                let vars = agent.policy.vs.variables();
                let t = vars.get("log_std").expect("the policy's log_std");
                let _ = t.shallow_clone().fill_(v);
            });
        }
        let tmp = run_dir.join(format!(".tmp-{REFERENCE}"));
        let _ = std::fs::remove_dir_all(&tmp);
        std::fs::create_dir_all(&tmp)?;
        agent.policy.save(&tmp.join("policy"))?;
        if let Encoder::Patch(e) = &agent.encoder {
            e.save(&tmp.join("encoder"))?;
        }
        std::fs::rename(&tmp, &dir)
            .with_context(|| format!("keeping the fine-tune's reference in {}", dir.display()))?;
    }
    let r = Agent::new(cfg, Device::Cpu)?;
    load_weights(&r, &dir)
        .with_context(|| format!("the fine-tune's reference {}", dir.display()))?;
    r.policy.vs.variables().values().for_each(|t| {
        let _ = t.shallow_clone().set_requires_grad(false);
    });
    Ok(r)
}

/// `<run>/reference/`: the policy PPO started from (fine-tuning's pi_ref).
pub const REFERENCE: &str = "reference";

/// log pi(action) of every sample of the batch under `agent` as it is now (no
/// gradient), in minibatch-sized chunks: the proximal policy of a lagged
/// batch's update.
fn proximal_log_prob(cfg: &TrainConfig, agent: &Agent, b: &Batch) -> Tensor {
    let n = b.actions.size()[0];
    let chunk = cfg.minibatch_size() as i64;
    let mut out = Vec::new();
    tch::no_grad(|| {
        for start in (0..n).step_by(chunk as usize) {
            let len = chunk.min(n - start);
            let idx = Tensor::arange_start(start, start + len, (Kind::Int64, Device::Cpu));
            let o = b.forward(agent, &idx);
            out.push(gaussian_log_prob(
                &b.actions.index_select(0, &idx),
                &o.mean,
                &o.log_std,
            ));
        }
    });
    Tensor::cat(&out, 0)
}

/// pi_ref's mean and log std on every sample of the batch (no gradient), in
/// minibatch-sized chunks.
fn reference_outputs(cfg: &TrainConfig, r: &Agent, b: &Batch) -> (Tensor, Tensor) {
    let n = b.actions.size()[0];
    let chunk = cfg.minibatch_size() as i64;
    let (mut means, mut stds) = (Vec::new(), Vec::new());
    tch::no_grad(|| {
        for start in (0..n).step_by(chunk as usize) {
            let len = chunk.min(n - start);
            let idx = Tensor::arange_start(start, start + len, (Kind::Int64, Device::Cpu));
            let out = b.forward(r, &idx);
            means.push(out.mean);
            stds.push(out.log_std);
        }
    });
    (Tensor::cat(&means, 0), Tensor::cat(&stds, 0))
}

/// The imitation loss of a minibatch: `(total, squared error)`. The policy part is
/// the Gaussian's negative log-likelihood of the expert's action (`nll`) or the
/// squared error of its mean (`mse`), averaged over the samples; the value head
/// learns the returns beside it (`vf_coef * 0.5 * (v - R)^2`, as in PPO). The
/// second value, logged as `losses/imitation_loss` either way, is the squared
/// error of the mean against the expert's action (m/s, summed over vx, vy, vz,
/// averaged over the batch).
pub fn imitation_loss_parts(
    mean: &Tensor,
    log_std: &Tensor,
    expert: &Tensor,
    value: &Tensor,
    returns: &Tensor,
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
    let policy = per_sample.mean(Kind::Float);
    let v = (value.view(-1) - returns).square().mean(Kind::Float) * 0.5;
    (policy + v * vf_coef, se_value)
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
    match &agent.encoder {
        Encoder::Patch(e) => e.save(&tmp.join("encoder"))?,
        // the frozen ViT goes with the agent, so the folder flies on its own
        Encoder::Dinov2(e) => e.save(&tmp.join("encoder"))?,
        Encoder::None => {}
    }
    adam.write_moments(named, &tmp.join("optimizer.safetensors"))?;
    if let Some(d) = &cfg.finetune.dynamics {
        // the module it flew on: the checkpoint is a complete vision-only agent
        for f in MODULE_FILES {
            if d.join(f).exists() {
                std::fs::copy(d.join(f), tmp.join(f))
                    .with_context(|| format!("copying {}", d.join(f).display()))?;
            }
        }
    }
    std::fs::write(tmp.join("state.json"), serde_json::to_vec_pretty(state)?)?;
    std::fs::write(tmp.join("config.toml"), cfg.to_toml())?;
    provenance(cfg, run_dir, state)?.write(&tmp)?;
    publish_checkpoint(&tmp, &final_dir, KEEP_CHECKPOINTS)?;
    Ok(())
}

/// The checkpoint's [`Provenance`]: this run's imitation and PPO iterations
/// and env steps up to `state`, on top of those of `model.init_from`.
pub fn provenance(
    cfg: &TrainConfig,
    run_dir: &Path,
    state: &CheckpointState,
) -> anyhow::Result<Provenance> {
    let mut p = Provenance::starting_from(
        "phase1",
        run_dir,
        state.iteration,
        cfg.run.seed,
        cfg.model.init_from.as_deref(),
    )?;
    let im = state.iteration.min(cfg.imitation.iterations);
    p.imitation_iterations += im;
    p.ppo_iterations += state.iteration - im;
    p.env_steps += state.global_step;
    Ok(p)
}

/// Loads a checkpoint's weights into the agent (names and shapes checked).
pub fn load_weights(agent: &Agent, ck: &Path) -> anyhow::Result<()> {
    use visdyn_models::checkpoint::{copy_into, read_tensors};
    let p = ck.join("policy.safetensors");
    let mut tensors = read_tensors(&p)?;
    // a start without future tokens (model.future_horizons_s): their
    // projection and type embedding start as this run initialised them
    if !agent.policy.model.config().future_horizons_s.is_empty()
        && !tensors.iter().any(|(k, _)| k.starts_with("future_"))
    {
        for (k, v) in agent.policy.vs.variables() {
            if k.starts_with("future_") {
                tensors.push((k, v.detach().copy()));
            }
        }
    }
    copy_into(&agent.policy.vs, tensors, &p, &[])?;
    if let Encoder::Patch(e) = &agent.encoder {
        let p = ck.join("encoder.safetensors");
        copy_into(&e.vs, read_tensors(&p)?, &p, &[])?;
    }
    Ok(())
}
