#![allow(dead_code)]
use std::path::PathBuf;
use std::time::Duration;

use visdyn_train::env_pool::{default_python, PoolSpec};

/// libtorch's RNG is one per process: tests that seed it and draw from it take
/// turns (`let _serial = common::serial();`), so their draws are their own.
static SERIAL: std::sync::Mutex<()> = std::sync::Mutex::new(());

pub fn serial() -> std::sync::MutexGuard<'static, ()> {
    SERIAL.lock().unwrap_or_else(|e| e.into_inner())
}

pub fn repo_root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .parent()
        .unwrap()
        .to_path_buf()
}

/// The venv's python with the bridge package importable (as scripts/env.sh sets it).
pub fn python() -> String {
    if std::env::var("VIRTUAL_ENV").is_err() {
        std::env::set_var("VIRTUAL_ENV", repo_root().join(".venv"));
    }
    let bridge = repo_root().join("bridge_py");
    let pp = std::env::var("PYTHONPATH").unwrap_or_default();
    if !pp.split(':').any(|p| p == bridge.to_str().unwrap()) {
        std::env::set_var("PYTHONPATH", format!("{}:{pp}", bridge.display()));
    }
    default_python()
}

/// A small fast world: one gate, no projectiles, short episodes.
pub fn small_sim(time_limit_s: f64) -> serde_json::Value {
    serde_json::json!({
        "time_limit_s": time_limit_s,
        "course": {"num_gates": 1},
        "projectiles": {"enabled": false},
    })
}

pub fn spec(num_envs: usize, sim: serde_json::Value) -> PoolSpec {
    PoolSpec {
        num_envs,
        sim_config: sim,
        height: 64,
        width: 64,
        p_max: 3,
        conditions: vec![],
        python: python(),
        step_timeout: Duration::from_secs(30),
        start_timeout: Duration::from_secs(60),
        pin_workers: false,
        expert_labels: false,
    }
}

pub fn action(i: usize, t: usize) -> [f32; 3] {
    let (i, t) = (i as f64, t as f64);
    [
        (0.5 * (0.1 * t + i).sin()) as f32,
        0.3,
        (0.1 * (0.2 * t).cos()) as f32,
    ]
}

/// A run's CSV (metrics, episodes, eval) without the wall-clock columns, the
/// part two runs of the same seed and config must agree on.
pub fn csv_without_wall_clock(path: &std::path::Path) -> Vec<Vec<String>> {
    let text = std::fs::read_to_string(path).unwrap();
    let mut lines = text.lines();
    let header: Vec<&str> = lines.next().unwrap().split(',').collect();
    let keep: Vec<usize> = (0..header.len())
        .filter(|&k| !visdyn_train::phase1::WALL_CLOCK_COLUMNS.contains(&header[k]))
        .collect();
    lines
        .map(|l| {
            let cells: Vec<&str> = l.split(',').collect();
            keep.iter().map(|&k| cells[k].to_string()).collect()
        })
        .collect()
}

/// One column of a run's CSV, row by row (panics naming a missing column).
pub fn csv_column(path: &std::path::Path, name: &str) -> Vec<String> {
    let text = std::fs::read_to_string(path).unwrap();
    let mut lines = text.lines();
    let header: Vec<&str> = lines.next().unwrap().split(',').collect();
    let k = header
        .iter()
        .position(|h| *h == name)
        .unwrap_or_else(|| panic!("{}: no column {name}", path.display()));
    lines
        .map(|l| l.split(',').nth(k).unwrap().to_string())
        .collect()
}

/// A safetensors file's tensors by name.
pub fn read_tensors(path: &std::path::Path) -> std::collections::HashMap<String, tch::Tensor> {
    tch::Tensor::read_safetensors(path)
        .unwrap_or_else(|e| panic!("{}: {e}", path.display()))
        .into_iter()
        .collect()
}

/// The largest absolute difference between same-named tensors (`b` has all of `a`'s).
pub fn max_abs_diff(
    a: &std::collections::HashMap<String, tch::Tensor>,
    b: &std::collections::HashMap<String, tch::Tensor>,
) -> f64 {
    a.iter()
        .map(|(k, t)| {
            let u = b.get(k).unwrap_or_else(|| panic!("no tensor {k}"));
            (t - u).abs().max().double_value(&[])
        })
        .fold(0.0, f64::max)
}

/// The named files of two checkpoint folders are byte for byte the same.
pub fn assert_same_files(a: &std::path::Path, b: &std::path::Path, files: &[&str]) {
    for f in files {
        let (x, y) = (
            std::fs::read(a.join(f)).unwrap(),
            std::fs::read(b.join(f)).unwrap(),
        );
        assert!(!x.is_empty(), "{f} is empty");
        assert!(
            x == y,
            "{f} differs between {} and {}",
            a.display(),
            b.display()
        );
    }
}

/// A tiny random DINOv2 (2 layers, 32 wide, 56 px, 4 x 4 tokens) written as
/// safetensors into `dir`: its config and the weights file.
pub fn tiny_dinov2(dir: &std::path::Path) -> (visdyn_models::Dinov2Config, PathBuf) {
    let dcfg = visdyn_models::Dinov2Config {
        hidden_size: 32,
        num_hidden_layers: 2,
        num_attention_heads: 2,
        mlp_ratio: 4,
        patch_size: 14,
        pretrained_image_size: 518,
        image_size: 56,
        layer_norm_eps: 1e-6,
        token_pool: 1,
    };
    let weights = dir.join("dinov2_tiny.safetensors");
    let vs = tch::nn::VarStore::new(tch::Device::Cpu);
    visdyn_models::Dinov2::new(&vs.root(), &dcfg).unwrap();
    vs.save(&weights).unwrap();
    (dcfg, weights)
}

/// Waits for `run_dir`'s latest checkpoint to reach iteration `at_least`, then
/// SIGKILLs `child`; returns the iteration it was killed after (panics after
/// `within`).
/// A trainer killed with SIGKILL cannot remove its env pools' folders
/// (`visdyn-pool-<pid>-*` in the temp folder: configs, worker logs, textures):
/// the test that killed it does.
pub fn remove_pool_folders(pid: u32) {
    let prefix = format!("visdyn-pool-{pid}-");
    if let Ok(entries) = std::fs::read_dir(std::env::temp_dir()) {
        for e in entries.flatten() {
            if e.file_name().to_string_lossy().starts_with(&prefix) {
                let _ = std::fs::remove_dir_all(e.path());
            }
        }
    }
}

pub fn kill_after_checkpoint(
    child: &mut std::process::Child,
    run_dir: &std::path::Path,
    at_least: u64,
    within: Duration,
) -> u64 {
    let t0 = std::time::Instant::now();
    loop {
        if let Ok(Some(ck)) = visdyn_train::run::latest_checkpoint(run_dir) {
            let name = ck.file_name().unwrap().to_string_lossy().to_string();
            let it: u64 = name.trim_start_matches("iter-").parse().unwrap();
            if it >= at_least {
                child.kill().unwrap(); // SIGKILL
                child.wait().unwrap();
                remove_pool_folders(child.id());
                return it;
            }
        }
        if t0.elapsed() > within {
            let _ = child.kill();
            let _ = child.wait();
            remove_pool_folders(child.id());
            panic!("no checkpoint {at_least} within {within:?}");
        }
        std::thread::sleep(Duration::from_millis(5));
    }
}

/// `train phase1 --no-plot --config CFG --runs-dir RUNS --name NAME`, the
/// workers' Python set.
pub fn phase1_command(
    cfg: &std::path::Path,
    runs: &std::path::Path,
    name: &str,
) -> std::process::Command {
    python();
    let mut c = std::process::Command::new(env!("CARGO_BIN_EXE_train"));
    c.args(["phase1", "--no-plot", "--config"])
        .arg(cfg)
        .arg("--runs-dir")
        .arg(runs)
        .args(["--name", name]);
    c
}

/// Runs `cmd` to its end; panics with its stderr when it fails.
pub fn run_ok(cmd: &mut std::process::Command) {
    let st = cmd.output().unwrap();
    assert!(
        st.status.success(),
        "{}",
        String::from_utf8_lossy(&st.stderr)
    );
}

/// `train phase1 --no-plot --resume RUN` to its end.
pub fn resume_to_end(run: &std::path::Path) {
    python();
    run_ok(
        std::process::Command::new(env!("CARGO_BIN_EXE_train"))
            .args(["phase1", "--no-plot", "--resume"])
            .arg(run),
    );
}

/// Two runs ended alike: the CSVs `csvs` row for row (wall-clock columns
/// out) and `files` of checkpoint `checkpoint` byte for byte.
pub fn assert_same_runs(
    a: &std::path::Path,
    b: &std::path::Path,
    csvs: &[&str],
    checkpoint: &str,
    files: &[&str],
) {
    for f in csvs {
        let x = csv_without_wall_clock(&a.join(f));
        assert!(!x.is_empty(), "{f} empty");
        assert_eq!(
            x,
            csv_without_wall_clock(&b.join(f)),
            "{f} differs between the runs"
        );
    }
    assert_same_files(
        &a.join("checkpoints").join(checkpoint),
        &b.join("checkpoints").join(checkpoint),
        files,
    );
}

/// Starts run `name` of `cfg` and SIGKILLs it once its latest checkpoint
/// reaches `at_least` ([`kill_after_checkpoint`]); its folder and the
/// iteration it was killed after.
#[allow(clippy::zombie_processes)] // kill_after_checkpoint waits or panics
pub fn start_and_kill(
    cfg: &std::path::Path,
    runs: &std::path::Path,
    name: &str,
    at_least: u64,
    within: Duration,
) -> (PathBuf, u64) {
    let mut child = phase1_command(cfg, runs, name)
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::null())
        .spawn()
        .unwrap();
    let dir = runs.join(name);
    let killed_at = kill_after_checkpoint(&mut child, &dir, at_least, within);
    (dir, killed_at)
}

/// Runs `cfg` to its end (`runs/unbroken`) and again killed with SIGKILL once
/// its checkpoint `kill_at_least` is written, then resumed (`runs/broken`);
/// asserts both ended alike: `metrics.csv` and `episodes.csv` row for row,
/// `files` of the last checkpoint byte for byte. The temp folder holding
/// `runs/` is returned for further checks.
pub fn assert_resumes_bit_exact(
    cfg: &visdyn_train::TrainConfig,
    kill_at_least: u64,
    files: &[&str],
) -> tempfile::TempDir {
    let iterations = cfg.run.total_steps / cfg.batch_size() as u64;
    let tmp = tempfile::tempdir().unwrap();
    let cfg_path = tmp.path().join("cfg.toml");
    std::fs::write(&cfg_path, cfg.to_toml()).unwrap();
    let runs = tmp.path().join("runs");
    run_ok(&mut phase1_command(&cfg_path, &runs, "unbroken"));
    let (broken, killed_at) = start_and_kill(
        &cfg_path,
        &runs,
        "broken",
        kill_at_least,
        Duration::from_secs(90),
    );
    assert!(killed_at < iterations, "the run finished before the kill");
    resume_to_end(&broken);
    assert_same_runs(
        &runs.join("unbroken"),
        &broken,
        &["metrics.csv", "episodes.csv"],
        &format!("iter-{iterations:06}"),
        files,
    );
    tmp
}

/// `train/configs/smoke.toml`, `iterations` long, a checkpoint every
/// iteration, no evaluation, the first 2 iterations DAgger.
pub fn smoke_with_imitation(iterations: u64) -> visdyn_train::TrainConfig {
    let path = repo_root().join("train/configs/smoke.toml");
    let mut cfg = visdyn_train::TrainConfig::load(&path).unwrap();
    cfg.run.total_steps = iterations * cfg.batch_size() as u64;
    cfg.run.checkpoint_every = 1;
    cfg.eval.every = 0;
    cfg.imitation.iterations = 2;
    cfg
}
