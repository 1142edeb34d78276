#![allow(dead_code)]
use std::path::PathBuf;
use std::time::Duration;

use visdyn_train::env_pool::{default_python, PoolSpec};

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
