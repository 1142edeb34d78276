//! `train anticipation` end to end on the shipped vision-only agent: heads
//! trained on a few of its own flights, scored on held-out ones. The errors
//! must come from the episodes' motion: a stand-in that repeats its present
//! estimate at every horizon scores worse than the heads and than
//! extrapolation from the truth, and the truth's extrapolation is the floor.

mod common;

use visdyn_models::{Anticipation, Checkpoint};
use visdyn_train::anticipation::{run, AnticipationSpec};

#[test]
fn heads_on_a_few_flights_beat_holding_still_and_the_files_say_what_was_run() {
    common::python();
    let _serial = common::serial();
    let out = tempfile::tempdir().unwrap();
    let spec = AnticipationSpec {
        agent: common::repo_root().join("models/shipped/vision"),
        variant: "vision".into(),
        horizons_s: vec![0.25, 0.5],
        hidden: 64,
        train_seed: 3_200_000,
        train_episodes: 20,
        eval_seed: 5000,
        eval_episodes: 6,
        conditions: vec!["nominal".into()],
        epochs: 30,
        batch: 128,
        learning_rate: 1e-3,
        seed: 3,
        num_envs: 2,
        sim: serde_json::json!({"projectiles": {"launch_rate_hz": 2.0}}),
        dinov2_weights: None,
    };
    let s = run(&spec, out.path()).unwrap();
    let p = &s.presets["nominal"].projectiles;
    assert!(
        p.samples[0] > 20,
        "too few visible projectiles to score: {p:?}"
    );
    for k in 0..2 {
        let (m, x, t, h) = (
            p.module_error_m[k].unwrap(),
            p.extrapolation_error_m[k].unwrap(),
            p.truth_extrapolation_error_m[k].unwrap(),
            p.hold_present_error_m[k].unwrap(),
        );
        assert!(
            t < x && t < m,
            "the truth's extrapolation is the floor: {p:?}"
        );
        assert!(
            h > m,
            "holding the present estimate must score worse: {p:?}"
        );
    }
    assert!(s.loss_curve.last().unwrap() < &s.loss_curve[0]);
    // image tokens 8 and 15 steps ahead: both scores there, finite
    for key in [&s.token_nmse_module, &s.token_nmse_copy] {
        let v = &key["nominal"];
        assert!(v.iter().all(|x| x.is_some_and(f64::is_finite)), "{v:?}");
    }
    assert_eq!(s.token_forecast.horizons_steps, vec![8, 15]);
    assert!(out.path().join("token_forecast.safetensors").exists());
    // the head is a checkpoint the node side can load, and it knows its horizons
    let head = Checkpoint::<Anticipation>::load(&out.path().join("anticipation"), tch::Device::Cpu)
        .unwrap();
    let e = head
        .model
        .config()
        .horizon_index(1.0)
        .unwrap_err()
        .to_string();
    assert!(e.contains("[0.25, 0.5]"), "{e}");
    let json: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.path().join("summary.json")).unwrap())
            .unwrap();
    for key in [
        "horizons_s",
        "module_error_m",
        "extrapolation_error_m",
        "truth_extrapolation_error_m",
    ] {
        assert!(json.get(key).is_some(), "summary.json lacks {key}");
    }
    assert_eq!(json["train_seed"], 3_200_000);
    assert_eq!(json["eval_seed"], 5000);
}

#[test]
fn an_agent_without_a_dynamics_module_is_refused() {
    let spec = AnticipationSpec {
        agent: common::repo_root().join("models/shipped/privileged"),
        variant: "privileged".into(),
        horizons_s: vec![0.5],
        hidden: 8,
        train_seed: 3_200_000,
        train_episodes: 1,
        eval_seed: 5000,
        eval_episodes: 1,
        conditions: vec!["nominal".into()],
        epochs: 1,
        batch: 8,
        learning_rate: 1e-3,
        seed: 0,
        num_envs: 1,
        sim: serde_json::json!({}),
        dinov2_weights: None,
    };
    let e = run(&spec, std::path::Path::new("/nonexistent")).unwrap_err();
    assert!(e.to_string().contains("no dynamics module"), "{e}");
}
