//! `--resume` after kill -9 gives exactly the unbroken run (weights, optimizer,
//! metrics/episodes/eval rows bit for bit; wall-clock columns excluded); a NaN
//! loss stops the run with a clear error and the last good checkpoint kept; the
//! smoke config trains end to end.

mod common;

use std::path::PathBuf;
use std::process::Command;
use std::sync::atomic::AtomicBool;
use std::sync::Arc;
use std::time::{Duration, Instant};

use visdyn_train::phase1::{self, RunOptions};
use visdyn_train::run::latest_checkpoint;
use visdyn_train::TrainConfig;

fn smoke(iterations: u64) -> TrainConfig {
    let path = common::repo_root().join("train/configs/smoke.toml");
    let mut cfg = TrainConfig::load(&path).unwrap();
    cfg.run.total_steps = iterations * cfg.batch_size() as u64;
    cfg
}

fn train_bin() -> Command {
    common::python(); // sets VIRTUAL_ENV / PYTHONPATH for the workers
    Command::new(env!("CARGO_BIN_EXE_train"))
}

#[test]
fn resume_after_kill_9_is_bit_exact() {
    let iterations = 8;
    let tmp = tempfile::tempdir().unwrap();
    let cfg_path = tmp.path().join("cfg.toml");
    // 4 imitation (DAgger) iterations, then PPO: the kill lands at or after
    // iteration 2, so the resumed run crosses the switch (and its pool change),
    // and when it lands during imitation, it reloads DAgger's aggregated data
    let mut cfg = smoke(iterations);
    cfg.imitation.iterations = 4;
    cfg.imitation.beta_start = 1.0;
    cfg.imitation.token_noise = 0.5; // and the noise on the student's object tokens,
    cfg.imitation.token_noise_corr = 0.9; // correlated over the rollout's steps
    std::fs::write(&cfg_path, cfg.to_toml()).unwrap();
    let runs = tmp.path().join("runs");
    common::run_ok(&mut common::phase1_command(&cfg_path, &runs, "unbroken"));
    let (broken, killed_at) =
        common::start_and_kill(&cfg_path, &runs, "broken", 2, Duration::from_secs(60));
    let after_kill = latest_checkpoint(&broken).unwrap().unwrap();
    if killed_at < 4 {
        assert!(broken.join("imitation_data.bin").exists());
    }
    assert!(killed_at < iterations, "the run finished before the kill");
    eprintln!("killed after checkpoint {}", after_kill.display());
    common::resume_to_end(&broken);
    common::assert_same_runs(
        &runs.join("unbroken"),
        &broken,
        &["metrics.csv", "episodes.csv", "eval.csv"],
        &format!("iter-{iterations:06}"),
        &[
            "policy.safetensors",
            "encoder.safetensors",
            "optimizer.safetensors",
        ],
    );
}

#[test]
fn nan_loss_stops_the_run_and_keeps_the_last_good_checkpoint() {
    common::python();
    let mut cfg = smoke(4);
    cfg.debug.inject_nan_at_iteration = Some(3);
    cfg.eval.every = 0;
    let tmp = tempfile::tempdir().unwrap();
    let run_dir: PathBuf = tmp.path().join("nan");
    let opts = RunOptions {
        run_dir: run_dir.clone(),
        resume: false,
        progress: false,
        stop: Arc::new(AtomicBool::new(false)),
        log_every: 0,
    };
    let err = phase1::train(&cfg, &opts).unwrap_err().to_string();
    assert!(
        err.contains("non-finite loss") && err.contains("iteration 3"),
        "{err}"
    );
    assert!(err.contains("iter-000002"), "{err}");
    let latest = latest_checkpoint(&run_dir).unwrap().unwrap();
    assert!(latest.ends_with("iter-000002"));
    // the kept checkpoint is whole and loads
    let agent = visdyn_train::agent::Agent::new(&cfg, tch::Device::Cpu).unwrap();
    phase1::load_weights(&agent, &latest).unwrap();
    // metrics stop at iteration 2
    let rows = std::fs::read_to_string(run_dir.join("metrics.csv")).unwrap();
    assert_eq!(rows.lines().count(), 1 + 2);
}

#[test]
fn imitation_iterations_fit_the_expert_then_ppo_takes_over() {
    common::python();
    let mut cfg = smoke(14);
    cfg.ppo.num_steps = 64; // batches of 128 observations
    cfg.run.total_steps = 14 * cfg.batch_size() as u64;
    cfg.imitation.iterations = 12;
    cfg.imitation.beta_start = 1.0;
    cfg.imitation.learning_rate = 1e-3;
    cfg.eval.every = 0;
    cfg.sim
        .insert("time_limit_s".into(), toml::Value::Float(4.0));
    let tmp = tempfile::tempdir().unwrap();
    let opts = RunOptions {
        run_dir: tmp.path().join("im"),
        resume: false,
        progress: false,
        stop: Arc::new(AtomicBool::new(false)),
        log_every: 0,
    };
    phase1::train(&cfg, &opts).unwrap();
    let text = std::fs::read_to_string(opts.run_dir.join("metrics.csv")).unwrap();
    let mut lines = text.lines();
    let header: Vec<&str> = lines.next().unwrap().split(',').collect();
    let col = |name: &str| header.iter().position(|h| *h == name).unwrap();
    let rows: Vec<Vec<String>> = lines
        .map(|l| l.split(',').map(String::from).collect())
        .collect();
    assert_eq!(rows.len(), 14);
    let (im, beta, pg) = (
        col("losses/imitation_loss"),
        col("charts/expert_beta"),
        col("losses/policy_loss"),
    );
    let loss: Vec<f64> = rows[..12].iter().map(|r| r[im].parse().unwrap()).collect();
    let betas: Vec<f64> = rows.iter().map(|r| r[beta].parse().unwrap()).collect();
    // beta anneals 1 -> 0 over the imitation iterations; PPO rows have beta 0,
    // a policy loss and no imitation loss
    assert_eq!(betas[0], 1.0);
    assert!(betas.windows(2).all(|w| w[1] <= w[0]), "{betas:?}");
    assert!(rows[12..]
        .iter()
        .all(|r| r[im].is_empty() && !r[pg].is_empty()));
    assert!(rows[..12].iter().all(|r| r[pg].is_empty()));
    // the on-policy error columns: imitation rows only, a share in [0, 1] and the
    // error of the steps of each kind the batch held
    let (frac, se_d, se_s) = (
        col("charts/expert_dodge_frac"),
        col("losses/imitation_se_dodge"),
        col("losses/imitation_se_steer"),
    );
    for r in &rows[..12] {
        let f: f64 = r[frac].parse().unwrap();
        assert!((0.0..=1.0).contains(&f), "{f}");
        assert_eq!(r[se_s].is_empty(), f == 1.0);
        assert_eq!(r[se_d].is_empty(), f == 0.0);
        for c in [se_d, se_s] {
            if !r[c].is_empty() {
                let v: f64 = r[c].parse().unwrap();
                assert!(v.is_finite() && v >= 0.0, "{v}");
            }
        }
    }
    assert!(rows[12..]
        .iter()
        .all(|r| r[frac].is_empty() && r[se_d].is_empty() && r[se_s].is_empty()));
    // nll: log_std is fitted too (it moves off its initial -0.5 per dim, entropy
    // 3 * (-0.5 + 0.5 + ln(2 pi) / 2) = 2.757; on 48 Adam steps by a little)
    let ent = col("losses/entropy");
    let e: Vec<f64> = rows[..12].iter().map(|r| r[ent].parse().unwrap()).collect();
    assert!(e.iter().all(|x| (x - 2.7568).abs() > 1e-4), "entropy {e:?}");
    // DAgger's aggregated data is gone once PPO has a checkpoint of its own
    assert!(!opts.run_dir.join("imitation_data.bin").exists());
    // the imitation's result is kept beside the rolling checkpoints, and evaluated
    let kept = opts.run_dir.join("checkpoints/imitation-final");
    let st: serde_json::Value =
        serde_json::from_slice(&std::fs::read(kept.join("state.json")).unwrap()).unwrap();
    assert_eq!(st["iteration"], 12);
    assert!(kept.join("policy.safetensors").exists());
    // the policy learns the expert: the squared error falls well below the start
    let first = loss[0];
    let last = (loss[10] + loss[11]) / 2.0;
    assert!(last < 0.5 * first, "imitation loss {loss:?}");
}

#[test]
fn frozen_parts_stay_as_init_from_gave_them_while_the_rest_learns_on_noisy_tokens() {
    common::python();
    let tmp = tempfile::tempdir().unwrap();
    // the init: an untrained smoke agent, saved as a phase-1 checkpoint folder
    let init = tmp.path().join("init");
    std::fs::create_dir_all(&init).unwrap();
    {
        tch::manual_seed(21);
        let agent = visdyn_train::agent::Agent::new(&smoke(1), tch::Device::Cpu).unwrap();
        agent.policy.save(&init.join("policy")).unwrap();
        if let visdyn_train::agent::Encoder::Patch(e) = &agent.encoder {
            e.save(&init.join("encoder")).unwrap();
        }
    }
    let mut cfg = smoke(3);
    cfg.imitation.iterations = 2;
    cfg.imitation.token_noise = 0.5;
    cfg.model.init_from = Some(init.clone());
    cfg.model.freeze = vec!["encoder".into(), "privileged".into()];
    cfg.eval.every = 0;
    let opts = RunOptions {
        run_dir: tmp.path().join("run"),
        resume: false,
        progress: false,
        stop: Arc::new(AtomicBool::new(false)),
        log_every: 0,
    };
    phase1::train(&cfg, &opts).unwrap();
    let ck = latest_checkpoint(&opts.run_dir).unwrap().unwrap();
    let (a, b) = (
        common::read_tensors(&init.join("policy.safetensors")),
        common::read_tensors(&ck.join("policy.safetensors")),
    );
    let mut moved = 0;
    for (name, t) in &a {
        let same = t.equal(&b[name]);
        if name.starts_with("privileged.") {
            assert!(same, "{name} is frozen but changed");
        } else if !same {
            moved += 1;
        }
    }
    assert!(moved > 10, "only {moved} policy tensors learned");
    common::assert_same_files(&init, &ck, &["encoder.safetensors"]);
    // the optimizer holds moments for the trained tensors only
    let moments = common::read_tensors(&ck.join("optimizer.safetensors"));
    assert!(!moments.is_empty());
    assert!(
        moments
            .keys()
            .all(|k| !k.contains("encoder/") && !k.contains("policy/privileged.")),
        "{:?}",
        moments.keys().collect::<Vec<_>>()
    );
}

#[test]
fn smoke_variants_train_end_to_end() {
    common::python();
    for variant in ["b3_no_image", "b2_image_history"] {
        let mut cfg = smoke(1);
        cfg.model.variant = serde_json::from_value(serde_json::json!(variant)).unwrap();
        cfg.eval.every = 1;
        cfg.eval.episodes = 1;
        let tmp = tempfile::tempdir().unwrap();
        let opts = RunOptions {
            run_dir: tmp.path().join(variant),
            resume: false,
            progress: false,
            stop: Arc::new(AtomicBool::new(false)),
            log_every: 0,
        };
        let s = phase1::train(&cfg, &opts).unwrap();
        assert_eq!(s.iterations, 1, "{variant}");
        assert!(latest_checkpoint(&opts.run_dir).unwrap().is_some());
    }
}

#[test]
fn frozen_dinov2_tokens_are_stored_and_the_run_trains() {
    common::python();
    let tmp = tempfile::tempdir().unwrap();
    // a tiny random DINOv2 (2 layers, 32 wide) written as safetensors
    let (dcfg, weights) = common::tiny_dinov2(tmp.path());
    let mut cfg = smoke(2);
    cfg.model.dinov2_weights = Some(weights.clone());
    cfg.model.dinov2 = Some(dcfg.clone());
    let opts = RunOptions {
        run_dir: tmp.path().join("dino"),
        resume: false,
        progress: false,
        stop: Arc::new(AtomicBool::new(false)),
        log_every: 0,
    };
    // what the rollout buffer stores per frame: DINOv2 tokens (4 x 4 grid, 32 wide)
    let agent = visdyn_train::agent::Agent::new(&cfg, tch::Device::Cpu).unwrap();
    let frames = tch::Tensor::zeros([2, 64, 64, 3], (tch::Kind::Uint8, tch::Device::Cpu));
    let rep = agent.frame_rep(&frames).unwrap();
    assert_eq!(rep.size(), vec![2, 16, 32]);
    assert_eq!(rep.kind(), tch::Kind::Float);
    let s = phase1::train(&cfg, &opts).unwrap();
    assert_eq!(s.iterations, 2);
    let ck = latest_checkpoint(&opts.run_dir).unwrap().unwrap();
    assert!(ck.join("policy.safetensors").exists());
    // frozen, and saved with the agent (a dinov2 checkpoint: the folder flies on
    // its own), its weights the file's
    let saved = visdyn_models::Checkpoint::<visdyn_models::Dinov2>::load(
        &ck.join("encoder"),
        tch::Device::Cpu,
    )
    .unwrap();
    assert_eq!(saved.model.config(), &dcfg);
    let file = common::read_tensors(&weights);
    let ours: std::collections::HashMap<String, tch::Tensor> =
        saved.vs.variables().into_iter().collect();
    assert_eq!(
        common::max_abs_diff(&ours, &file),
        0.0,
        "the frozen weights moved"
    );
    let policy: visdyn_models::PolicyConfig = serde_json::from_value(
        serde_json::from_str::<serde_json::Value>(
            &std::fs::read_to_string(ck.join("policy.json")).unwrap(),
        )
        .unwrap()["config"]
            .clone(),
    )
    .unwrap();
    assert_eq!(policy.image_dim, 32);
    assert_eq!(policy.image_grid, Some([4, 4]));
}

#[test]
fn sigint_checkpoints_stops_and_leaves_no_workers() {
    let tmp = tempfile::tempdir().unwrap();
    let cfg_path = tmp.path().join("cfg.toml");
    std::fs::write(&cfg_path, smoke(200).to_toml()).unwrap();
    let run_dir = tmp.path().join("runs").join("int");
    let mut child = train_bin()
        .args(["phase1", "--no-plot", "--config"])
        .arg(&cfg_path)
        .arg("--runs-dir")
        .arg(tmp.path().join("runs"))
        .args(["--name", "int"])
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    let t0 = Instant::now();
    while latest_checkpoint(&run_dir).ok().flatten().is_none() {
        if t0.elapsed() > Duration::from_secs(60) {
            let _ = child.kill();
            let _ = child.wait();
            panic!("no checkpoint within 60 s");
        }
        std::thread::sleep(Duration::from_millis(10));
    }
    // SAFETY: signalling our own child.
    unsafe {
        libc::kill(child.id() as i32, libc::SIGINT);
    }
    let trainer_pid = child.id();
    let out = child.wait_with_output().unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{stderr}");
    assert!(stderr.contains("continue with --resume"), "{stderr}");
    let summary: serde_json::Value =
        serde_json::from_str(String::from_utf8_lossy(&out.stdout).trim()).unwrap();
    assert_eq!(summary["stopped_early"], true);
    let it = summary["iterations"].as_u64().unwrap();
    assert!(it < 200);
    let latest = latest_checkpoint(&run_dir).unwrap().unwrap();
    assert!(latest.ends_with(format!("iter-{it:06}")));
    // no shm_worker of this trainer is left (their --shm path names the trainer's pid)
    if let Ok(ps) = Command::new("pgrep")
        .args(["-f", &format!("visdyn-pool-{trainer_pid}-")])
        .output()
    {
        assert!(
            ps.stdout.is_empty(),
            "workers left: {}",
            String::from_utf8_lossy(&ps.stdout)
        );
    }
}
