//! Training through `cmd_vel_node`'s safety layer (`env.cmd_vel_safety`): the
//! simulator flies the limited command (no step in the recorded commands is
//! larger than the acceleration limit allows, where the raw targets jump
//! more), the policy's `prev_action` is its own target, and a killed run
//! resumes bit for bit.

mod common;

use std::sync::atomic::AtomicBool;
use std::sync::Arc;

use visdyn_train::phase1::{self, RunOptions};
use visdyn_train::run::{latest_checkpoint, CheckpointState};
use visdyn_train::TrainConfig;

/// 0.5 m/s per 1/30 s tick: the default 15 m/s^2 of `cmd_vel_node`.
const MAX_STEP: f32 = 15.0 / 30.0;

/// The smoke config, `iterations` long: 2 DAgger iterations (the expert flies
/// some steps), then PPO.
fn cfg(iterations: u64, through_cmd_vel: bool) -> TrainConfig {
    let mut cfg = common::smoke_with_imitation(iterations);
    cfg.imitation.beta_start = 0.5;
    cfg.env.cmd_vel_safety = through_cmd_vel;
    cfg
}

fn train(cfg: &TrainConfig, run_dir: std::path::PathBuf) -> CheckpointState {
    phase1::train(
        cfg,
        &RunOptions {
            run_dir: run_dir.clone(),
            resume: false,
            progress: false,
            stop: Arc::new(AtomicBool::new(false)),
            log_every: 0,
        },
    )
    .unwrap();
    let ck = latest_checkpoint(&run_dir).unwrap().unwrap();
    serde_json::from_str(&std::fs::read_to_string(ck.join("state.json")).unwrap()).unwrap()
}

/// The largest change between consecutive commands of each env's current
/// episode (from rest at its start).
fn largest_step(state: &CheckpointState) -> f32 {
    let mut worst = 0.0f32;
    for c in &state.env_cursors {
        let mut last = [0.0f32; 3];
        for a in &c.actions {
            let d = (0..3).map(|k| (a[k] - last[k]).powi(2)).sum::<f32>().sqrt();
            worst = worst.max(d);
            last = *a;
        }
    }
    worst
}

#[test]
fn the_simulator_flies_the_limited_command_and_the_policy_sees_its_target() {
    common::python();
    let _serial = common::serial();
    let tmp = tempfile::tempdir().unwrap();
    let mut with = cfg(4, true);
    // episodes (up to 4 s) longer than the run's 64 steps per env: the
    // cursors hold the commands of whole stretches of flight
    with.sim
        .insert("time_limit_s".into(), toml::Value::Float(4.0));
    let mut without = with.clone();
    without.env.cmd_vel_safety = false;
    let raw = train(&without, tmp.path().join("raw"));
    let limited = train(&with, tmp.path().join("limited"));
    let steps: usize = limited.env_cursors.iter().map(|c| c.actions.len()).sum();
    assert!(steps >= 40, "too few commands recorded: {steps}");
    assert!(
        largest_step(&raw) > MAX_STEP * 1.5,
        "the raw targets never jump: {}",
        largest_step(&raw)
    );
    assert!(
        largest_step(&limited) <= MAX_STEP + 1e-5,
        "a command changed by {} m/s in one tick",
        largest_step(&limited)
    );
    assert!(raw.prev_targets.is_empty());
    assert_eq!(limited.prev_targets.len(), with.env.num_envs);
    // the fed-back target is not the limited command (the limit acted)
    assert!(
        limited
            .env_cursors
            .iter()
            .zip(&limited.prev_targets)
            .any(|(c, t)| c.actions.last().is_some_and(|a| a != t)),
        "every previous target equals the command flown"
    );
}

#[test]
fn a_killed_run_through_cmd_vel_resumes_bit_exact() {
    let _serial = common::serial();
    common::assert_resumes_bit_exact(
        &cfg(6, true),
        1,
        &[
            "policy.safetensors",
            "encoder.safetensors",
            "optimizer.safetensors",
        ],
    );
}
