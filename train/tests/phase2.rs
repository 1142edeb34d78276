//! Phase 2 end to end on a small budget: the dynamics module trains from a
//! recorded bag plus on-policy episodes flown on its own predictions, reports
//! the held-out nMSE, writes a checkpoint folder the nodes load as a
//! vision-only agent, resumes bit for bit, and stops on a NaN loss with the
//! last good checkpoint kept.

mod common;

use std::path::{Path, PathBuf};
use std::sync::atomic::AtomicBool;
use std::sync::Arc;

use tch::Device;
use visdyn_train::agent::{Agent, Encoder};
use visdyn_train::config::Phase2Config;
use visdyn_train::phase1::RunOptions;
use visdyn_train::phase2;
use visdyn_train::run::latest_checkpoint;
use visdyn_train::TrainConfig;

// libtorch's RNG is one per process: the tests of this file take turns
// (`common::serial`), so a run's initialization is its own.
use common::serial;

/// A phase-1 checkpoint folder of the smoke config's (untrained) agent.
fn phase1_folder(dir: &Path) -> PathBuf {
    let cfg = TrainConfig::load(&common::repo_root().join("train/configs/smoke.toml")).unwrap();
    tch::manual_seed(3);
    let agent = Agent::new(&cfg, Device::Cpu).unwrap();
    let ck = dir.join("phase1");
    std::fs::create_dir_all(&ck).unwrap();
    agent.policy.save(&ck.join("policy")).unwrap();
    if let Encoder::Patch(e) = &agent.encoder {
        e.save(&ck.join("encoder")).unwrap();
    }
    std::fs::write(ck.join("config.toml"), cfg.to_toml()).unwrap();
    ck
}

fn config(ck: &Path, rounds: u64) -> Phase2Config {
    let root = common::repo_root();
    let text = format!(
        r#"
[run]
name = "phase2_test"
seed = 5
rounds = {rounds}
checkpoint_every = 1

[policy]
checkpoint = "{ck}"

[data]
bags = ["{bag}"]
heldout_every = 4          # the bag's seed-4 episode is held out, seed 3 trains
onpolicy_steps = 16

[env]
num_envs = 2

[optim]
learning_rate = 1e-3
batch_size = 16
updates_per_round = 3

[eval]
every = 1
episodes = 2
seed = 2_000_000
"#,
        ck = ck.display(),
        bag = root.join("bags/fake_seed3").display(),
    );
    Phase2Config::from_toml(&text, "test").unwrap()
}

fn opts(run_dir: &Path, resume: bool) -> RunOptions {
    common::python();
    RunOptions {
        run_dir: run_dir.to_path_buf(),
        resume,
        progress: false,
        stop: Arc::new(AtomicBool::new(false)),
        log_every: 0,
    }
}

#[test]
fn phase2_trains_reports_held_out_nmse_writes_an_agent_and_resumes_exactly() {
    let _serial = serial();
    let tmp = tempfile::tempdir().unwrap();
    let ck1 = phase1_folder(tmp.path());
    // unbroken: 2 rounds
    let a = tmp.path().join("a");
    let summary = phase2::train(&config(&ck1, 2), &opts(&a, false)).unwrap();
    assert_eq!(summary.rounds, 2);
    let metrics = common::csv_without_wall_clock(&a.join("metrics.csv"));
    assert_eq!(metrics.len(), 2);
    let last = |name: &str| -> f64 {
        let col = common::csv_column(&a.join("eval.csv"), name);
        col.last().unwrap().parse().unwrap()
    };
    let nmse = last("nmse_heldout_bags");
    assert!(nmse.is_finite() && nmse > 0.0, "held-out nMSE {nmse}");
    let nmse_eps = last("nmse_heldout_episodes");
    assert!(nmse_eps.is_finite() && nmse_eps > 0.0);
    let (bags, eps, flight) = summary.last_eval.clone().unwrap();
    assert!(bags.is_some() && eps.is_some());
    assert_eq!(flight.episodes, 2, "the evaluation episodes were flown");

    // the checkpoint folder is a vision-only agent the nodes load
    let ck = latest_checkpoint(&a).unwrap().unwrap();
    assert_eq!(agent_folder(&ck).history_frames(), 4);
    // where its weights came from: this run's rounds on a policy without a
    // provenance (a folder written by hand here)
    let p = visdyn_train::run::Provenance::read(&ck).unwrap().unwrap();
    assert_eq!((p.phase.as_str(), p.phase2_rounds), ("phase2", Some(2)));
    assert_eq!(p.checkpoint, "iter-000002");
    assert!(
        p.from.is_none()
            && p.from_path
                .as_deref()
                .is_some_and(|f| f.ends_with("phase1"))
    );

    // broken: 1 round, then --resume to 2: the same rows and weights
    let b = tmp.path().join("b");
    phase2::train(&config(&ck1, 1), &opts(&b, false)).unwrap();
    phase2::train(&config(&ck1, 2), &opts(&b, true)).unwrap();
    assert_eq!(
        common::csv_without_wall_clock(&b.join("metrics.csv")),
        metrics
    );
    assert_eq!(
        common::csv_without_wall_clock(&b.join("eval.csv")),
        common::csv_without_wall_clock(&a.join("eval.csv"))
    );
    let kb = latest_checkpoint(&b).unwrap().unwrap();
    common::assert_same_files(
        &ck,
        &kb,
        &["trainable.safetensors", "optimizer.safetensors"],
    );
}

#[test]
fn a_nan_loss_stops_phase2_with_the_last_good_checkpoint_kept() {
    let _serial = serial();
    let tmp = tempfile::tempdir().unwrap();
    let ck1 = phase1_folder(tmp.path());
    let mut cfg = config(&ck1, 3);
    cfg.data.bags.clear(); // on-policy windows only
    cfg.eval.episodes = 0;
    cfg.debug.inject_nan_at_iteration = Some(2);
    let run = tmp.path().join("nan");
    let err = phase2::train(&cfg, &opts(&run, false)).unwrap_err();
    assert!(
        err.to_string().contains("non-finite dynamics loss"),
        "{err}"
    );
    assert!(err.to_string().contains("round 2"), "{err}");
    let ck = latest_checkpoint(&run).unwrap().unwrap();
    assert!(ck.ends_with("iter-000001"), "{}", ck.display());
}

#[test]
fn phase2_refuses_a_policy_without_object_tokens_before_any_work() {
    let _serial = serial();
    let tmp = tempfile::tempdir().unwrap();
    let mut cfg = TrainConfig::load(&common::repo_root().join("train/configs/smoke.toml")).unwrap();
    cfg.model.variant = visdyn_models::PolicyVariant::B1CurrentImage;
    let agent = Agent::new(&cfg, Device::Cpu).unwrap();
    let ck = tmp.path().join("b1");
    std::fs::create_dir_all(&ck).unwrap();
    agent.policy.save(&ck.join("policy")).unwrap();
    if let Encoder::Patch(e) = &agent.encoder {
        e.save(&ck.join("encoder")).unwrap();
    }
    std::fs::write(ck.join("config.toml"), cfg.to_toml()).unwrap();
    let err = phase2::train(&config(&ck, 1), &opts(&tmp.path().join("r"), false)).unwrap_err();
    assert!(err.to_string().contains("no object tokens"), "{err}");
}

#[test]
fn dynamics_init_warm_starts_from_a_phase2_run_and_anneal_lr_lowers_the_rate_per_round() {
    let _serial = serial();
    let tmp = tempfile::tempdir().unwrap();
    let ck1 = phase1_folder(tmp.path());
    let mut base = config(&ck1, 1);
    base.eval.episodes = 0;
    base.data.onpolicy_steps = 0;
    let a = tmp.path().join("a");
    phase2::train(&base, &opts(&a, false)).unwrap();
    let read = |run: &Path| {
        let ck = latest_checkpoint(run).unwrap().unwrap();
        common::read_tensors(&ck.join("trainable.safetensors"))
    };
    let wa = read(&a);
    let max_diff = common::max_abs_diff;

    // warm start with a vanishing learning rate: the weights stay a's; annealed
    // over 2 rounds the rate goes from lr to lr / 10
    let mut warm = config(&ck1, 2);
    warm.eval.episodes = 0;
    warm.data.onpolicy_steps = 0;
    warm.run.seed = 99;
    warm.optim.learning_rate = 1e-12;
    warm.optim.anneal_lr = true;
    warm.dynamics.init = Some(a.clone());
    let c = tmp.path().join("c");
    phase2::train(&warm, &opts(&c, false)).unwrap();
    let d = max_diff(&read(&c), &wa);
    assert!(d < 1e-6, "warm-started weights moved by {d}");
    let lrs: Vec<f64> = common::csv_column(&c.join("metrics.csv"), "charts/learning_rate")
        .iter()
        .map(|v| v.parse().unwrap())
        .collect();
    assert_eq!(lrs.len(), 2);
    assert!(
        (lrs[0] - 1e-12).abs() < 1e-20 && (lrs[1] - 1e-13).abs() < 1e-20,
        "{lrs:?}"
    );

    // an agent folder as scripts/ship_model.sh writes it (no trainable.safetensors)
    // warm-starts the same weights
    let agent = tmp.path().join("agent");
    std::fs::create_dir_all(&agent).unwrap();
    let ck_a = latest_checkpoint(&a).unwrap().unwrap();
    for f in std::fs::read_dir(&ck_a).unwrap() {
        let f = f.unwrap().path();
        let name = f.file_name().unwrap().to_string_lossy().to_string();
        if name.starts_with("policy.")
            || name.starts_with("encoder.")
            || name.starts_with("dynamics")
        {
            std::fs::copy(&f, agent.join(&name)).unwrap();
        }
    }
    std::fs::copy(ck1.join("config.toml"), agent.join("phase1_config.toml")).unwrap();
    assert!(!agent.join("trainable.safetensors").exists());
    warm.dynamics.init = Some(agent.clone());
    let g = tmp.path().join("g");
    phase2::train(&warm, &opts(&g, false)).unwrap();
    let d = max_diff(&read(&g), &wa);
    assert!(
        d < 1e-6,
        "warm-started from the agent folder, weights moved by {d}"
    );

    // the same run without init starts elsewhere
    warm.dynamics.init = None;
    let e = tmp.path().join("e");
    phase2::train(&warm, &opts(&e, false)).unwrap();
    assert!(
        max_diff(&read(&e), &wa) > 1e-3,
        "a fresh init equals a's weights"
    );

    // an init of another shape is refused, naming the key
    let mut bad = warm.clone();
    bad.dynamics.init = Some(a.clone());
    bad.dynamics.d_model = 32;
    let err = phase2::train(&bad, &opts(&tmp.path().join("f"), false)).unwrap_err();
    assert!(format!("{err:#}").contains("dynamics.init"), "{err:#}");
}

#[test]
fn encoder_init_starts_a_trainable_encoder_from_an_agents_patch_encoder() {
    let _serial = serial();
    let tmp = tempfile::tempdir().unwrap();
    let ck1 = phase1_folder(tmp.path());
    // the source: another agent's encoder (a different seed than ck1's)
    let src = tmp.path().join("src");
    std::fs::create_dir_all(&src).unwrap();
    let cfg1 = TrainConfig::load(&common::repo_root().join("train/configs/smoke.toml")).unwrap();
    tch::manual_seed(11);
    let other = Agent::new(&cfg1, Device::Cpu).unwrap();
    let Encoder::Patch(e) = &other.encoder else {
        panic!("the smoke agent has a patch encoder")
    };
    e.save(&src.join("encoder")).unwrap();
    let source = common::read_tensors(&src.join("encoder.safetensors"));

    let mut cfg = config(&ck1, 1);
    cfg.eval.episodes = 0;
    cfg.data.onpolicy_steps = 0;
    cfg.optim.learning_rate = 1e-12; // the weights stay where they started
    cfg.dynamics.encoder = "trainable".into();
    cfg.dynamics.encoder_init = Some(src.clone());
    let run = tmp.path().join("run");
    phase2::train(&cfg, &opts(&run, false)).unwrap();
    let ck = latest_checkpoint(&run).unwrap().unwrap();
    let saved = common::read_tensors(&ck.join("dynamics_encoder.safetensors"));
    assert_eq!(saved.len(), source.len());
    let d = common::max_abs_diff(&source, &saved);
    assert!(d < 1e-6, "the encoder moved by {d}");

    // without it the encoder starts fresh: not the source's weights
    cfg.dynamics.encoder_init = None;
    let fresh = tmp.path().join("fresh");
    phase2::train(&cfg, &opts(&fresh, false)).unwrap();
    let ck = latest_checkpoint(&fresh).unwrap().unwrap();
    let saved = common::read_tensors(&ck.join("dynamics_encoder.safetensors"));
    let far = common::max_abs_diff(&saved, &source);
    assert!(far > 1e-3, "a fresh encoder equals the source ({far})");

    // an encoder of another shape is refused, naming the key, before any round
    let odd = tmp.path().join("odd");
    std::fs::create_dir_all(&odd).unwrap();
    let mut pc = cfg1.patch_config();
    pc.dim = 32;
    visdyn_models::Checkpoint::<visdyn_models::PatchEncoder>::new(&pc, Device::Cpu)
        .unwrap()
        .save(&odd.join("encoder"))
        .unwrap();
    cfg.dynamics.encoder_init = Some(odd);
    let e = phase2::train(&cfg, &opts(&tmp.path().join("odd_run"), false)).unwrap_err();
    assert!(e.to_string().contains("dynamics.encoder_init"), "{e}");
    assert!(latest_checkpoint(&tmp.path().join("odd_run"))
        .unwrap()
        .is_none());
}

#[test]
fn phase2_takes_a_shipped_agent_folder_and_names_a_missing_phase1_config() {
    let _serial = serial();
    let tmp = tempfile::tempdir().unwrap();
    let ck1 = phase1_folder(tmp.path());
    // the layout of models/shipped/<variant>: the weights, and the phase-1
    // config as phase1_config.toml
    let shipped = tmp.path().join("shipped");
    std::fs::create_dir_all(&shipped).unwrap();
    for entry in std::fs::read_dir(&ck1).unwrap() {
        let p = entry.unwrap().path();
        if p.file_name().unwrap() != "config.toml" {
            std::fs::copy(&p, shipped.join(p.file_name().unwrap())).unwrap();
        }
    }
    let mut cfg = config(&shipped, 1);
    cfg.data.onpolicy_steps = 0;
    cfg.eval.episodes = 0;
    let err = phase2::train(&cfg, &opts(&tmp.path().join("none"), false)).unwrap_err();
    let msg = format!("{err:#}");
    assert!(
        msg.contains("the phase-1 config beside") && msg.contains("shipped"),
        "{msg}"
    );

    std::fs::copy(ck1.join("config.toml"), shipped.join("phase1_config.toml")).unwrap();
    assert_eq!(
        phase2::phase1_config_path(&shipped),
        shipped.join("phase1_config.toml")
    );
    assert_eq!(phase2::phase1_config_path(&ck1), ck1.join("config.toml"));
    let run = tmp.path().join("run");
    let summary = phase2::train(&cfg, &opts(&run, false)).unwrap();
    assert_eq!(summary.rounds, 1);
    let (bags, _, _) = summary.last_eval.unwrap();
    assert!(bags.unwrap().all.is_finite(), "held-out nMSE of the bag");
    let ck = latest_checkpoint(&run).unwrap().unwrap();
    assert!(ck.join("dynamics.safetensors").exists());
}

/// A phase-2 run on a policy with a frozen ViT (`model.dinov2_weights`)
/// writes checkpoints that are whole agent folders: the ViT as `encoder.*`
/// and, the module reading the policy's encoder, as `dynamics_encoder.*`.
#[test]
fn a_phase2_checkpoint_on_a_frozen_vit_is_an_agent_folder() {
    let _serial = serial();
    let tmp = tempfile::tempdir().unwrap();
    let (dcfg, weights) = common::tiny_dinov2(tmp.path());
    let mut cfg = TrainConfig::load(&common::repo_root().join("train/configs/smoke.toml")).unwrap();
    cfg.model.dinov2_weights = Some(weights);
    cfg.model.dinov2 = Some(dcfg);
    tch::manual_seed(3);
    let agent = Agent::new(&cfg, Device::Cpu).unwrap();
    let ck1 = tmp.path().join("phase1");
    std::fs::create_dir_all(&ck1).unwrap();
    agent.policy.save(&ck1.join("policy")).unwrap();
    match &agent.encoder {
        Encoder::Dinov2(e) => e.save(&ck1.join("encoder")).unwrap(),
        _ => panic!("not a ViT agent"),
    }
    std::fs::write(ck1.join("config.toml"), cfg.to_toml()).unwrap();
    let run = tmp.path().join("vit");
    phase2::train(&config(&ck1, 1), &opts(&run, false)).unwrap();
    agent_folder(&latest_checkpoint(&run).unwrap().unwrap());
}

/// `ck` holds a whole vision-only agent, which the nodes load: its module.
fn agent_folder(ck: &Path) -> visdyn_nodes::learned::LearnedDynamics {
    for f in ["policy", "encoder", "dynamics", "dynamics_encoder"] {
        assert!(ck.join(format!("{f}.safetensors")).exists(), "{f}");
    }
    visdyn_nodes::learned::LearnedPolicy::load(
        ck,
        visdyn_nodes::learned::ObjectSource::Predicted,
        None,
        3.0,
    )
    .unwrap();
    visdyn_nodes::learned::LearnedDynamics::load(ck, None).unwrap()
}
