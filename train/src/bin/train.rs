//! `train phase1 --config train/configs/X.toml [--name N] [--resume runs/N] [--total-steps S]`,
//! `train phase2 --config train/configs/phase2_X.toml [--name N] [--resume runs/N]`
//! and `train plot runs/N` (docs/training.md).

use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;

use anyhow::Context;
use clap::{Parser, Subcommand};
use visdyn_train::config::Phase2Config;
use visdyn_train::phase1::{self, RunOptions};
use visdyn_train::phase2;
use visdyn_train::TrainConfig;

#[derive(Parser)]
#[command(
    name = "train",
    about = "visdyn trainer (phase 1 PPO; phase 2 dynamics from bags)"
)]
struct Cli {
    #[command(subcommand)]
    cmd: Cmd,
}

#[derive(Subcommand)]
enum Cmd {
    /// Phase 1: PPO with image tokens + privileged tokens + previous action.
    Phase1 {
        /// The TOML config (train/configs/*.toml); with --resume the run's own config.toml is used.
        #[arg(long)]
        config: Option<PathBuf>,
        /// Run folder name under runs/ (default: <run.name>__<seed>__<unix time>).
        #[arg(long)]
        name: Option<String>,
        /// Continue the run in this folder from its last checkpoint.
        #[arg(long)]
        resume: Option<PathBuf>,
        /// Override run.total_steps (with --resume: extend the run; the LR schedule follows).
        #[arg(long)]
        total_steps: Option<u64>,
        /// Override run.seed (new runs only).
        #[arg(long)]
        seed: Option<u64>,
        /// Folder that holds the run folders.
        #[arg(long, default_value = "runs")]
        runs_dir: PathBuf,
        /// Print a line every this many iterations.
        #[arg(long, default_value_t = 1)]
        log_every: u64,
        /// Skip the curves PNG at the end.
        #[arg(long)]
        no_plot: bool,
    },
    /// Phase 2: the dynamics module for a frozen phase-1 policy, from recorded bags
    /// plus on-policy rounds flown on its own predictions.
    Phase2 {
        /// The TOML config (train/configs/phase2_*.toml); with --resume the run's own.
        #[arg(long)]
        config: Option<PathBuf>,
        /// Run folder name under runs/ (default: the config's run.name).
        #[arg(long)]
        name: Option<String>,
        /// Continue the run in this folder from its last checkpoint.
        #[arg(long)]
        resume: Option<PathBuf>,
        /// Override run.rounds (with --resume: extend the run).
        #[arg(long)]
        rounds: Option<u64>,
        /// Folder that holds the run folders.
        #[arg(long, default_value = "runs")]
        runs_dir: PathBuf,
        /// Print a line per evaluation (0: none).
        #[arg(long, default_value_t = 1)]
        log_every: u64,
    },
    /// Fly a learned agent folder on seeded episodes with the nodes' own logic
    /// (no graph); one JSON line per episode to --out (the evaluation harness).
    Evaluate {
        /// The agent folder (policy.*, encoder.*, dynamics.*, dynamics_encoder.*).
        #[arg(long)]
        agent: PathBuf,
        /// privileged, vision, b1, b2 or b3.
        #[arg(long)]
        variant: String,
        /// Condition preset of every episode.
        #[arg(long, default_value = "nominal")]
        condition: String,
        #[arg(long, default_value_t = 100)]
        episodes: u64,
        /// First seed (episodes use seed0, seed0 + 1, ...).
        #[arg(long, default_value_t = 1000)]
        seed0: u64,
        #[arg(long, default_value_t = 2)]
        num_envs: usize,
        /// SimConfig overrides as JSON (default: the full task).
        #[arg(long, default_value = "{}")]
        sim: String,
        /// DINOv2 weights, for agents trained on DINOv2 features.
        #[arg(long)]
        dinov2_weights: Option<PathBuf>,
        /// Diagnostic ablation (vision, b3): give these object slots (gate or
        /// projectiles) the true tokens instead of the module's estimate.
        #[arg(long)]
        oracle: Option<String>,
        /// Diagnostic ablation (privileged, vision, b3): mask these object slots
        /// (gate or projectiles) absent.
        #[arg(long)]
        hide: Option<String>,
        /// Also write every control step (seed, step, velocity target, privileged
        /// rows) as JSON lines here: for comparing with a graph flight's bag.
        #[arg(long)]
        trace: Option<PathBuf>,
        /// The JSON-lines file to write.
        #[arg(long)]
        out: PathBuf,
    },
    /// Predicted vs true object tracks of an agent with a dynamics module (vision,
    /// b3): tracks.csv + tracks.json in --out (positions decoded by a linear probe
    /// fitted on probe episodes; see train/src/tracks.rs).
    Tracks {
        #[arg(long)]
        agent: PathBuf,
        /// vision or b3.
        #[arg(long, default_value = "vision")]
        variant: String,
        #[arg(long, default_value = "nominal")]
        condition: String,
        /// The tracked episode's seed (probe episodes: seed + 1, ...).
        #[arg(long, default_value_t = 1000)]
        seed: u64,
        #[arg(long, default_value_t = 5)]
        probe_episodes: u64,
        /// SimConfig overrides as JSON (default: the full task).
        #[arg(long, default_value = "{}")]
        sim: String,
        #[arg(long)]
        dinov2_weights: Option<PathBuf>,
        /// Output folder.
        #[arg(long)]
        out: PathBuf,
    },
    /// Anticipation heads on an agent's dynamics module (where each projectile
    /// and the gate will be at the horizons; train/src/anticipation.rs):
    /// trained on the agent's own flights, scored per preset on held-out ones
    /// against ballistic extrapolation; --out gets anticipation.{json,safetensors}
    /// and summary.json.
    Anticipation {
        #[arg(long)]
        agent: PathBuf,
        /// vision or b3.
        #[arg(long, default_value = "vision")]
        variant: String,
        /// Horizons, s, comma separated.
        #[arg(long, default_value = "0.25,0.5,1.0", value_delimiter = ',')]
        horizons: Vec<f64>,
        #[arg(long, default_value_t = 128)]
        hidden: i64,
        /// Training flights per condition, from --train-seed (seeds.toml
        /// `anticipation_train`).
        #[arg(long, default_value_t = 40)]
        train_episodes: u64,
        #[arg(long, default_value_t = 3_200_000)]
        train_seed: u64,
        /// Scoring flights per condition, from --eval-seed (seeds.toml `validation`).
        #[arg(long, default_value_t = 25)]
        eval_episodes: u64,
        #[arg(long, default_value_t = 5000)]
        eval_seed: u64,
        #[arg(
            long,
            default_value = "nominal,wind,lighting,scenery",
            value_delimiter = ','
        )]
        conditions: Vec<String>,
        #[arg(long, default_value_t = 40)]
        epochs: usize,
        #[arg(long, default_value_t = 256)]
        batch: i64,
        #[arg(long, default_value_t = 1e-3)]
        learning_rate: f64,
        #[arg(long, default_value_t = 1)]
        seed: i64,
        #[arg(long, default_value_t = 2)]
        num_envs: usize,
        /// SimConfig overrides as JSON (default: the full task).
        #[arg(long, default_value = "{}")]
        sim: String,
        #[arg(long)]
        dinov2_weights: Option<PathBuf>,
        /// Output folder.
        #[arg(long)]
        out: PathBuf,
    },
    /// Self-supervised pretraining of the vision encoder (DINO + iBOT on the
    /// simulator's frames; train/src/pretrain.rs): <run>/encoder.{json,safetensors}.
    Encoder {
        /// The TOML config (train/configs/encoder_*.toml); with --resume the run's own.
        #[arg(long)]
        config: Option<PathBuf>,
        /// Run folder name under runs/ (default: the config's run.name).
        #[arg(long)]
        name: Option<String>,
        /// Continue the run in this folder from its last checkpoint.
        #[arg(long)]
        resume: Option<PathBuf>,
        /// Override run.steps (with --resume: extend the run; the schedules follow).
        #[arg(long)]
        steps: Option<u64>,
        #[arg(long, default_value = "runs")]
        runs_dir: PathBuf,
        /// Skip the curves PNG at the end.
        #[arg(long)]
        no_plot: bool,
    },
    /// Linear probes of image encoders on a probes' frame dataset
    /// (train/src/probe.rs): gate bearing and distance, projectile presence and
    /// position, per preset; one JSON document to --out.
    Probe {
        /// The probes' dataset (python -m visdyn_bridge.frames --probe).
        #[arg(long)]
        frames: PathBuf,
        /// NAME=CHECKPOINT (a checkpoint base path, e.g. models/shipped/vision/encoder, or
        /// an encoder run folder: its latest teacher), or NAME=random:CHECKPOINT for a
        /// random initialisation of its architecture.
        #[arg(long = "encoder", required = true)]
        encoders: Vec<String>,
        /// Seed of the random initialisations.
        #[arg(long, default_value_t = 0)]
        seed: i64,
        #[arg(long, default_value_t = 2)]
        threads: i32,
        #[arg(long)]
        out: PathBuf,
    },
    /// Learning curves of a run to <run>/curves.png (train/plot_curves.py).
    Plot { run: PathBuf },
    /// The raw vectorized env rate: the config's EnvPool stepped with uniform random
    /// actions, no learning (bench/bench_ppo.py); prints one JSON line.
    EnvRate {
        #[arg(long)]
        config: PathBuf,
        /// Vectorized steps (each steps every env once).
        #[arg(long, default_value_t = 512)]
        steps: u64,
    },
}

fn plot(run: &std::path::Path) -> anyhow::Result<()> {
    let script = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("plot_curves.py");
    let python = visdyn_train::env_pool::default_python();
    let st = std::process::Command::new(python)
        .arg(&script)
        .arg(run)
        .status()
        .context("running plot_curves.py")?;
    anyhow::ensure!(st.success(), "plot_curves.py failed ({st})");
    Ok(())
}

fn env_rate(config: &std::path::Path, steps: u64) -> anyhow::Result<()> {
    let cfg = TrainConfig::load(config)?;
    phase1::check_config(&cfg)?;
    let mut pool = visdyn_train::EnvPool::new(phase1::pool_spec(&cfg, cfg.env.num_envs))?;
    pool.reset(cfg.run.seed)?;
    let n = pool.num_envs();
    let mut state = cfg
        .run
        .seed
        .wrapping_mul(6364136223846793005)
        .wrapping_add(1);
    let mut uniform = || {
        state = state
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        ((state >> 40) as f32 / (1u64 << 24) as f32) * 6.0 - 3.0
    };
    let t0 = std::time::Instant::now();
    let mut episodes = 0;
    for _ in 0..steps {
        let actions: Vec<[f32; 3]> = (0..n).map(|_| [uniform(), uniform(), uniform()]).collect();
        let out = pool.step(&actions)?;
        // what the trainer reads per step: the observation blocks as tensors
        let _ = (&out.obs.image, &out.obs.privileged);
        episodes += out.episodes.len();
    }
    let wall = t0.elapsed().as_secs_f64();
    pool.close();
    println!(
        "{}",
        serde_json::json!({
            "env_steps": steps * n as u64,
            "wall_s": wall,
            "steps_per_s": (steps * n as u64) as f64 / wall,
            "episodes": episodes,
            "num_envs": n,
        })
    );
    Ok(())
}

/// SIGINT/SIGTERM: checkpoint at the end of the current iteration and stop.
fn stop_flag() -> anyhow::Result<Arc<AtomicBool>> {
    let stop = Arc::new(AtomicBool::new(false));
    let flag = stop.clone();
    ctrlc::set_handler(move || {
        if flag.swap(true, Ordering::SeqCst) {
            eprintln!("second interrupt: exiting now");
            std::process::exit(130);
        }
        eprintln!("interrupt: checkpointing at the end of this iteration");
    })?;
    Ok(stop)
}

/// A run's TOML config as `train phase2` and `train encoder` resolve it.
trait RunConfigFile: Sized {
    fn load_file(path: &std::path::Path) -> anyhow::Result<Self>;
    fn run_name(&self) -> String;
    fn toml_text(&self) -> String;
}

impl RunConfigFile for Phase2Config {
    fn load_file(path: &std::path::Path) -> anyhow::Result<Self> {
        Self::load(path)
    }
    fn run_name(&self) -> String {
        self.run.name.clone()
    }
    fn toml_text(&self) -> String {
        self.to_toml()
    }
}

impl RunConfigFile for visdyn_train::pretrain::PretrainConfig {
    fn load_file(path: &std::path::Path) -> anyhow::Result<Self> {
        Self::load(path)
    }
    fn run_name(&self) -> String {
        self.run.name.clone()
    }
    fn toml_text(&self) -> String {
        self.to_toml()
    }
}

/// The config and run folder: a resumed run's own `config.toml`, or
/// `--config` with the folder `runs_dir/NAME` (`--name`, else the config's run
/// name). `edit` applies the command's overrides and says whether it changed
/// anything; a resumed run's `config.toml` is then rewritten.
fn resolve_run<C: RunConfigFile>(
    what: &str,
    config: Option<PathBuf>,
    name: Option<String>,
    resume: Option<&std::path::Path>,
    runs_dir: PathBuf,
    edit: impl FnOnce(&mut C) -> anyhow::Result<bool>,
) -> anyhow::Result<(C, PathBuf)> {
    let (mut cfg, run_dir) = match (resume, &config) {
        (Some(dir), _) => (C::load_file(&dir.join("config.toml"))?, dir.to_path_buf()),
        (None, Some(path)) => {
            let cfg = C::load_file(path)?;
            let name = name.unwrap_or_else(|| cfg.run_name());
            (cfg, runs_dir.join(name))
        }
        (None, None) => anyhow::bail!("{what}: give --config FILE or --resume runs/NAME"),
    };
    if edit(&mut cfg)? && resume.is_some() {
        visdyn_train::run::write_atomic(&run_dir.join("config.toml"), cfg.toml_text().as_bytes())?;
    }
    Ok((cfg, run_dir))
}

fn run_phase2(
    config: Option<PathBuf>,
    name: Option<String>,
    resume: Option<PathBuf>,
    rounds: Option<u64>,
    runs_dir: PathBuf,
    log_every: u64,
) -> anyhow::Result<()> {
    let (cfg, run_dir) = resolve_run(
        "phase2",
        config,
        name,
        resume.as_deref(),
        runs_dir,
        |c: &mut Phase2Config| {
            if let Some(r) = rounds {
                c.run.rounds = r;
            }
            Ok(rounds.is_some())
        },
    )?;
    let opts = RunOptions {
        run_dir: run_dir.clone(),
        resume: resume.is_some(),
        progress: true,
        stop: stop_flag()?,
        log_every,
    };
    eprintln!("run folder: {}", run_dir.display());
    let s = phase2::train(&cfg, &opts)?;
    let (bags, episodes, flight) = s.last_eval.clone().unwrap_or_default();
    println!(
        "{}",
        serde_json::json!({
            "run_dir": run_dir.display().to_string(),
            "rounds": s.rounds,
            "wall_s": s.wall_s,
            "stopped_early": s.stopped_early,
            "nmse_heldout_bags": bags.map(|n| n.all),
            "nmse_heldout_episodes": episodes.map(|n| n.all),
            "success_rate_predicted": flight.success_rate(),
        })
    );
    Ok(())
}

fn run_encoder(
    config: Option<PathBuf>,
    name: Option<String>,
    resume: Option<PathBuf>,
    steps: Option<u64>,
    runs_dir: PathBuf,
    no_plot: bool,
) -> anyhow::Result<()> {
    use visdyn_train::pretrain::{self, PretrainConfig, PretrainOptions};
    let (cfg, run_dir) = resolve_run(
        "encoder",
        config,
        name,
        resume.as_deref(),
        runs_dir,
        |c: &mut PretrainConfig| {
            if let Some(n) = steps {
                c.run.steps = n;
                c.validate()?;
            }
            Ok(steps.is_some())
        },
    )?;
    let opts = PretrainOptions {
        run_dir: run_dir.clone(),
        resume: resume.is_some(),
        progress: true,
        stop: stop_flag()?,
    };
    eprintln!("run folder: {}", run_dir.display());
    let r = pretrain::train(&cfg, &opts)?;
    if !no_plot && r.encoder.is_some() {
        if let Err(e) = plot(&run_dir) {
            eprintln!("curves not drawn: {e:#}");
        }
    }
    println!(
        "{}",
        serde_json::json!({
            "run_dir": run_dir.display().to_string(),
            "steps": r.steps_done,
            "final_loss": r.final_loss,
            "encoder": r.encoder.map(|p| p.display().to_string()),
            "stopped_early": r.stopped,
        })
    );
    Ok(())
}

/// `--sim`: SimConfig overrides as a JSON object, checked by the simulator itself.
fn parse_sim(text: &str) -> anyhow::Result<serde_json::Value> {
    let sim: serde_json::Value = serde_json::from_str(text).context("--sim: not a JSON object")?;
    anyhow::ensure!(sim.is_object(), "--sim: expected a JSON object");
    visdyn_train::env_pool::check_sim_config(&visdyn_train::env_pool::default_python(), &sim)?;
    Ok(sim)
}

fn main() -> anyhow::Result<()> {
    // freed minibatch tensors stay in the heap instead of mmap/munmap each time
    visdyn_train::memory::keep_freed_memory();
    let cli = Cli::parse();
    match cli.cmd {
        Cmd::Evaluate {
            agent,
            variant,
            condition,
            episodes,
            seed0,
            num_envs,
            sim,
            dinov2_weights,
            oracle,
            hide,
            trace,
            out,
        } => {
            let sim = parse_sim(&sim)?;
            let slots = |s: Option<String>| {
                s.as_deref()
                    .map(visdyn_train::evaluate::Slots::parse)
                    .transpose()
            };
            let ablation = visdyn_train::evaluate::Ablation {
                oracle: slots(oracle)?,
                hide: slots(hide)?,
            };
            tch::set_num_threads(1);
            let mut steps = String::new();
            let mut observe = |v: &visdyn_train::evaluate::StepView<'_>| -> anyhow::Result<()> {
                if trace.is_some() {
                    steps.push_str(&serde_json::to_string(&serde_json::json!({
                        "seed": v.seed,
                        "step": v.step,
                        "target": v.target,
                        "rows": v.rows,
                        "mask": v.mask,
                    }))?);
                    steps.push('\n');
                }
                Ok(())
            };
            let records = visdyn_train::evaluate::evaluate_observed(
                &visdyn_train::evaluate::EvalSpec {
                    agent: &agent,
                    variant: &variant,
                    condition: &condition,
                    first_seed: seed0,
                    episodes,
                    num_envs,
                    sim,
                    dinov2_weights: dinov2_weights.as_deref(),
                    ablation,
                },
                &mut observe,
            )?;
            if let Some(path) = &trace {
                visdyn_train::run::write_atomic(path, steps.as_bytes())?;
            }
            let mut text = String::new();
            for r in &records {
                text.push_str(&serde_json::to_string(r)?);
                text.push('\n');
            }
            visdyn_train::run::write_atomic(&out, text.as_bytes())?;
            eprintln!("evaluate: {} episodes -> {}", records.len(), out.display());
            Ok(())
        }
        Cmd::Tracks {
            agent,
            variant,
            condition,
            seed,
            probe_episodes,
            sim,
            dinov2_weights,
            out,
        } => {
            let sim = parse_sim(&sim)?;
            tch::set_num_threads(1);
            let summary = visdyn_train::tracks::tracks(
                &visdyn_train::tracks::TracksSpec {
                    agent: &agent,
                    variant: &variant,
                    condition: &condition,
                    seed,
                    probe_episodes,
                    sim,
                    dinov2_weights: dinov2_weights.as_deref(),
                },
                &out,
            )?;
            println!("{}", serde_json::to_string(&summary)?);
            Ok(())
        }
        Cmd::Anticipation {
            agent,
            variant,
            horizons,
            hidden,
            train_episodes,
            train_seed,
            eval_episodes,
            eval_seed,
            conditions,
            epochs,
            batch,
            learning_rate,
            seed,
            num_envs,
            sim,
            dinov2_weights,
            out,
        } => {
            let sim = parse_sim(&sim)?;
            tch::set_num_threads(1);
            let summary = visdyn_train::anticipation::run(
                &visdyn_train::anticipation::AnticipationSpec {
                    agent,
                    variant,
                    horizons_s: horizons,
                    hidden,
                    train_seed,
                    train_episodes,
                    eval_seed,
                    eval_episodes,
                    conditions,
                    epochs,
                    batch,
                    learning_rate,
                    seed,
                    num_envs,
                    sim,
                    dinov2_weights,
                },
                &out,
            )?;
            let line = serde_json::json!({
                "horizons_s": summary.horizons_s,
                "module_error_m": summary.module_error_m,
                "extrapolation_error_m": summary.extrapolation_error_m,
                "truth_extrapolation_error_m": summary.truth_extrapolation_error_m,
                "token_nmse_module": summary.token_nmse_module,
                "token_nmse_copy": summary.token_nmse_copy,
            });
            println!("{line}");
            Ok(())
        }
        Cmd::Phase2 {
            config,
            name,
            resume,
            rounds,
            runs_dir,
            log_every,
        } => run_phase2(config, name, resume, rounds, runs_dir, log_every),
        Cmd::Encoder {
            config,
            name,
            resume,
            steps,
            runs_dir,
            no_plot,
        } => run_encoder(config, name, resume, steps, runs_dir, no_plot),
        Cmd::Probe {
            frames,
            encoders,
            seed,
            threads,
            out,
        } => {
            tch::set_num_threads(threads);
            let parsed = encoders
                .iter()
                .map(|e| {
                    let (name, path) = e
                        .split_once('=')
                        .with_context(|| format!("--encoder {e:?}: expected NAME=CHECKPOINT"))?;
                    let (random, path) = match path.strip_prefix("random:") {
                        Some(p) => (true, p),
                        None => (false, path),
                    };
                    Ok((name.to_string(), PathBuf::from(path), random))
                })
                .collect::<anyhow::Result<Vec<_>>>()?;
            let doc = visdyn_train::probe::run(&frames, &parsed, seed)?;
            if let Some(dir) = out.parent() {
                std::fs::create_dir_all(dir)?;
            }
            visdyn_train::run::write_atomic(
                &out,
                format!("{}\n", serde_json::to_string_pretty(&doc)?).as_bytes(),
            )?;
            eprintln!("probe: -> {}", out.display());
            Ok(())
        }
        Cmd::Plot { run } => plot(&run),
        Cmd::EnvRate { config, steps } => env_rate(&config, steps),
        Cmd::Phase1 {
            config,
            name,
            resume,
            total_steps,
            seed,
            runs_dir,
            log_every,
            no_plot,
        } => {
            let (mut cfg, run_dir) = match (&resume, &config) {
                (Some(dir), _) => {
                    let cfg = TrainConfig::load(&dir.join("config.toml"))?;
                    anyhow::ensure!(seed.is_none(), "--seed cannot change a resumed run");
                    (cfg, dir.clone())
                }
                (None, Some(path)) => {
                    let mut cfg = TrainConfig::load(path)?;
                    if let Some(s) = seed {
                        cfg.run.seed = s;
                    }
                    let name = name.unwrap_or_else(|| {
                        let unix = std::time::SystemTime::now()
                            .duration_since(std::time::UNIX_EPOCH)
                            .map(|d| d.as_secs())
                            .unwrap_or(0);
                        format!("{}__{}__{unix}", cfg.run.name, cfg.run.seed)
                    });
                    (cfg, runs_dir.join(name))
                }
                (None, None) => anyhow::bail!("phase1: give --config FILE or --resume runs/NAME"),
            };
            if let Some(s) = total_steps {
                cfg.run.total_steps = s;
            }
            let stop = stop_flag()?;
            let opts = RunOptions {
                run_dir: run_dir.clone(),
                resume: resume.is_some(),
                progress: true,
                stop,
                log_every,
            };
            if resume.is_some() && total_steps.is_some() {
                // the extended budget is part of the run's config from now on
                visdyn_train::run::write_atomic(
                    &run_dir.join("config.toml"),
                    cfg.to_toml().as_bytes(),
                )?;
            }
            eprintln!("run folder: {}", run_dir.display());
            let s = phase1::train(&cfg, &opts)?;
            eprintln!(
                "done: {} iterations, {} env steps, {:.1} s, {:.1} steps/s, last eval success {}",
                s.iterations,
                s.global_step,
                s.wall_s,
                s.steps_per_s,
                s.last_eval_success
                    .map(|x| format!("{x:.2}"))
                    .unwrap_or("-".into())
            );
            println!(
                "{}",
                serde_json::json!({
                    "run_dir": run_dir.display().to_string(),
                    "iterations": s.iterations,
                    "global_step": s.global_step,
                    "wall_s": s.wall_s,
                    "steps_per_s": s.steps_per_s,
                    "last_eval_success": s.last_eval_success,
                    "stopped_early": s.stopped_early,
                })
            );
            if !no_plot && !s.stopped_early {
                if let Err(e) = plot(&run_dir) {
                    eprintln!("plot: {e:#}");
                }
            }
            Ok(())
        }
    }
}
