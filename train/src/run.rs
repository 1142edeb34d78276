//! Run folders and checkpoints (reusable by phase 2).
//!
//! ```text
//! runs/<name>/
//!   config.toml            the full TrainConfig of the run
//!   metrics.csv            one row per iteration (CleanRL metric names)
//!   episodes.csv           one row per finished training episode
//!   eval.csv               one row per evaluation (fixed seeds, mean action)
//!   curves.png             learning curves (train/plot_curves.py)
//!   checkpoints/
//!     latest               name of the newest complete checkpoint (atomic rename)
//!     iter-000010/         policy.{safetensors,json}, encoder.{safetensors,json},
//!                          optimizer.safetensors, state.json, config.toml
//! ```
//!
//! A checkpoint is written into `checkpoints/.tmp-iter-N/`, every file fsynced, the
//! folder renamed to `iter-N`, then `latest` replaced (temp file + fsync + rename):
//! a crash at any point leaves the previous checkpoint complete and `latest` on it.

use std::fs::{File, OpenOptions};
use std::io::Write;
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

pub fn fsync_path(path: &Path) -> std::io::Result<()> {
    File::open(path)?.sync_all()
}

/// Writes `data` to `path` atomically (temp file + fsync + rename + dir fsync).
pub fn write_atomic(path: &Path, data: &[u8]) -> std::io::Result<()> {
    let tmp = path.with_extension("tmp-write");
    {
        let mut f = File::create(&tmp)?;
        f.write_all(data)?;
        f.sync_all()?;
    }
    std::fs::rename(&tmp, path)?;
    if let Some(dir) = path.parent() {
        let _ = fsync_path(dir);
    }
    Ok(())
}

/// An append-only CSV with a fixed header; its byte length goes into each checkpoint
/// so a resumed run truncates rows written after the checkpoint.
pub struct Csv {
    pub path: PathBuf,
    file: File,
    columns: usize,
}

impl Csv {
    /// Opens (creating with `header` when new or empty).
    pub fn open(path: &Path, header: &[&str]) -> std::io::Result<Self> {
        let mut file = OpenOptions::new().create(true).append(true).open(path)?;
        if file.metadata()?.len() == 0 {
            writeln!(file, "{}", header.join(","))?;
        } else {
            let mut first = String::new();
            std::io::BufRead::read_line(
                &mut std::io::BufReader::new(File::open(path)?),
                &mut first,
            )?;
            let first = first.trim_end();
            if first != header.join(",") {
                return Err(std::io::Error::new(
                    std::io::ErrorKind::InvalidData,
                    format!(
                        "{}: its columns ({first}) are not this trainer's ({}); \
                         a run written by another version cannot be continued",
                        path.display(),
                        header.join(",")
                    ),
                ));
            }
        }
        Ok(Self {
            path: path.to_path_buf(),
            file,
            columns: header.len(),
        })
    }

    pub fn row(&mut self, values: &[String]) -> std::io::Result<()> {
        assert_eq!(
            values.len(),
            self.columns,
            "{}: row width",
            self.path.display()
        );
        writeln!(self.file, "{}", values.join(","))
    }

    pub fn flush(&mut self) -> std::io::Result<u64> {
        self.file.flush()?;
        self.file.sync_data()?;
        Ok(self.file.metadata()?.len())
    }

    /// Cuts the file back to `len` bytes (resume).
    pub fn truncate(path: &Path, len: u64) -> std::io::Result<()> {
        let f = OpenOptions::new().write(true).open(path)?;
        f.set_len(len)?;
        f.sync_all()
    }
}

/// Formats a float for the CSVs: shortest exact round-trip text, empty for None.
pub fn fmt_f(v: Option<f64>) -> String {
    match v {
        Some(x) => format!("{x:?}"),
        None => String::new(),
    }
}

/// Counters of a checkpoint (`state.json`).
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CheckpointState {
    pub format: String,
    pub version: u32,
    /// Completed iterations.
    pub iteration: u64,
    pub global_step: u64,
    pub adam_step: i64,
    /// Byte length of each CSV at the checkpoint (file name -> bytes).
    pub csv_bytes: std::collections::BTreeMap<String, u64>,
    /// Each training env's episode stream position + actions since its reset.
    pub env_cursors: Vec<crate::env_pool::EnvCursor>,
    /// Wall-clock seconds of training so far (informational, not part of the result).
    pub wall_s: f64,
    /// `env.cmd_vel_safety`: each training env's last velocity target (the
    /// policy's `prev_action` input); empty otherwise.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub prev_targets: Vec<[f32; 3]>,
}

pub const STATE_FORMAT: &str = "visdyn-train/checkpoint";
pub const STATE_VERSION: u32 = 1;

pub fn checkpoint_dir(run: &Path, iteration: u64) -> PathBuf {
    run.join("checkpoints").join(format!("iter-{iteration:06}"))
}

/// An empty temporary folder for checkpoint `iteration` of `run` (publish it with
/// [`publish_checkpoint`]), and the folder it becomes.
pub fn checkpoint_tmp(run: &Path, iteration: u64) -> std::io::Result<(PathBuf, PathBuf)> {
    let tmp = run
        .join("checkpoints")
        .join(format!(".tmp-iter-{iteration:06}"));
    if tmp.exists() {
        std::fs::remove_dir_all(&tmp)?;
    }
    std::fs::create_dir_all(&tmp)?;
    Ok((tmp, checkpoint_dir(run, iteration)))
}

/// The newest complete checkpoint of a run (from `checkpoints/latest`).
pub fn latest_checkpoint(run: &Path) -> anyhow::Result<Option<PathBuf>> {
    let latest = run.join("checkpoints").join("latest");
    match std::fs::read_to_string(&latest) {
        Ok(name) => {
            let dir = run.join("checkpoints").join(name.trim());
            anyhow::ensure!(
                dir.join("state.json").exists(),
                "{}: names {} which is incomplete",
                latest.display(),
                dir.display()
            );
            Ok(Some(dir))
        }
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(None),
        Err(e) => Err(anyhow::anyhow!("{}: {e}", latest.display())),
    }
}

/// Publishes a checkpoint written into `tmp` as `final_dir` and points `latest` at it;
/// keeps the newest `keep` checkpoints.
pub fn publish_checkpoint(tmp: &Path, final_dir: &Path, keep: usize) -> std::io::Result<()> {
    for entry in std::fs::read_dir(tmp)? {
        fsync_path(&entry?.path())?;
    }
    fsync_path(tmp)?;
    if final_dir.exists() {
        std::fs::remove_dir_all(final_dir)?;
    }
    std::fs::rename(tmp, final_dir)?;
    let parent = final_dir.parent().expect("checkpoints dir");
    fsync_path(parent)?;
    let name = final_dir.file_name().unwrap().to_string_lossy().to_string();
    write_atomic(&parent.join("latest"), name.as_bytes())?;
    let mut all: Vec<PathBuf> = std::fs::read_dir(parent)?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| {
            p.is_dir()
                && p.file_name()
                    .map(|n| n.to_string_lossy().starts_with("iter-"))
                    .unwrap_or(false)
        })
        .collect();
    all.sort();
    while all.len() > keep {
        let old = all.remove(0);
        let _ = std::fs::remove_dir_all(old);
    }
    Ok(())
}

/// The run folder at the start of a run, both phases: a resumed run's latest
/// checkpoint (`Some`), or a new run's folder made with its `config.toml`
/// written and the `csvs` of an earlier attempt removed (`None`; a folder that
/// already holds a checkpoint is refused).
pub fn open_run(
    run_dir: &Path,
    resume: bool,
    config_toml: &str,
    csvs: &[&str],
) -> anyhow::Result<Option<PathBuf>> {
    if resume {
        let ck = latest_checkpoint(run_dir)?
            .ok_or_else(|| anyhow::anyhow!("--resume {}: no checkpoint yet", run_dir.display()))?;
        return Ok(Some(ck));
    }
    anyhow::ensure!(
        latest_checkpoint(run_dir)?.is_none(),
        "{} already holds a run; use --resume or another --name",
        run_dir.display()
    );
    std::fs::create_dir_all(run_dir.join("checkpoints"))?;
    for f in csvs {
        let _ = std::fs::remove_file(run_dir.join(f));
    }
    write_atomic(&run_dir.join("config.toml"), config_toml.as_bytes())?;
    Ok(None)
}

/// A progress bar on stderr (`show`), or a hidden one.
pub fn progress_bar(show: bool, total: u64, pos: u64, template: &str) -> indicatif::ProgressBar {
    if !show {
        return indicatif::ProgressBar::hidden();
    }
    let bar = indicatif::ProgressBar::new(total);
    bar.set_style(
        indicatif::ProgressStyle::with_template(template)
            .expect("a valid template")
            .progress_chars("=> "),
    );
    bar.set_position(pos);
    bar
}

/// A log line: above the progress bar on a terminal, plain stderr otherwise (nohup logs).
pub fn say(bar: &indicatif::ProgressBar, line: impl AsRef<str>) {
    if bar.is_hidden() {
        eprintln!("{}", line.as_ref());
    } else {
        bar.println(line);
    }
}

/// A loss that is not finite stops the run before the update it would make;
/// the message names where (`at`) and the run's last good checkpoint.
pub fn ensure_finite(value: f64, what: &str, at: &str, run_dir: &Path) -> anyhow::Result<()> {
    if value.is_finite() {
        return Ok(());
    }
    let kept = latest_checkpoint(run_dir)?
        .map(|p| p.display().to_string())
        .unwrap_or_else(|| "none (no checkpoint yet)".into());
    anyhow::bail!(
        "non-finite {what} ({value}) at {at}; the run stopped before the update; \
         last good checkpoint: {kept}"
    )
}

/// `provenance.json` of a checkpoint (and of a shipped agent folder): where its
/// weights came from and how much training is in them, counted from scratch
/// through every start it was trained from (`from`: an `init_from` policy, a
/// phase-2 run's frozen policy). Written by the trainer with each checkpoint;
/// `scripts/ship_model.sh` adds `shipped`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Provenance {
    pub format: String,
    pub version: u32,
    /// `phase1` or `phase2`.
    pub phase: String,
    /// The run folder, as the trainer was given it.
    pub run: String,
    /// The checkpoint folder's name (`iter-000150`, `round-0010`).
    pub checkpoint: String,
    pub seed: u64,
    /// DAgger iterations, PPO iterations and env steps of phase 1 in these
    /// weights, including those of `from`.
    pub imitation_iterations: u64,
    pub ppo_iterations: u64,
    pub env_steps: u64,
    /// Phase 2: the dynamics module's rounds.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub phase2_rounds: Option<u64>,
    /// The provenance of the weights this run started from (none: from scratch,
    /// or a start without a provenance: `from_path` says which).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub from: Option<Box<Provenance>>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub from_path: Option<String>,
}

pub const PROVENANCE_FORMAT: &str = "visdyn-train/provenance";
pub const PROVENANCE_FILE: &str = "provenance.json";

impl Provenance {
    /// The provenance a checkpoint folder holds (None: it has none, e.g. one
    /// written before provenance existed).
    pub fn read(dir: &Path) -> anyhow::Result<Option<Self>> {
        use anyhow::Context;
        let p = dir.join(PROVENANCE_FILE);
        if !p.exists() {
            return Ok(None);
        }
        let v: Self = serde_json::from_slice(&std::fs::read(&p)?)
            .with_context(|| format!("{}", p.display()))?;
        anyhow::ensure!(
            v.format == PROVENANCE_FORMAT && v.version == 1,
            "{}: not a {PROVENANCE_FORMAT} v1 file",
            p.display()
        );
        Ok(Some(v))
    }

    /// The provenance of checkpoint `iteration` of `run_dir` before this run's
    /// own training is added: the counts of `start` (the folder its weights
    /// began from, nested as `from`; zeros when none or it has no provenance).
    pub fn starting_from(
        phase: &str,
        run_dir: &Path,
        iteration: u64,
        seed: u64,
        start: Option<&Path>,
    ) -> anyhow::Result<Self> {
        let from = match start {
            Some(d) => Self::read(d)?.map(Box::new),
            None => None,
        };
        let (im, ppo, steps) = from.as_ref().map_or((0, 0, 0), |f| {
            (f.imitation_iterations, f.ppo_iterations, f.env_steps)
        });
        Ok(Self {
            format: PROVENANCE_FORMAT.into(),
            version: 1,
            phase: phase.into(),
            run: run_dir.display().to_string(),
            checkpoint: format!("iter-{iteration:06}"),
            seed,
            imitation_iterations: im,
            ppo_iterations: ppo,
            env_steps: steps,
            phase2_rounds: None,
            from,
            from_path: start.map(|d| d.display().to_string()),
        })
    }

    pub fn write(&self, dir: &Path) -> std::io::Result<()> {
        let mut bytes = serde_json::to_vec_pretty(self).expect("provenance serializes");
        bytes.push(b'\n');
        std::fs::write(dir.join(PROVENANCE_FILE), bytes)
    }
}
