//! PPO fine-tuning of an imitation policy (issue 26, `[finetune]`): the value
//! warm-up trains the critic alone, the actor joins on a ramped learning rate,
//! the KL to the policy PPO started from follows its schedule, the reference
//! and `provenance.json` are kept, and a killed fine-tune resumes bit for bit
//! (with the frozen encoder's tokens cached in the rollout buffer).

mod common;

use std::sync::atomic::AtomicBool;
use std::sync::Arc;
use std::time::Duration;

use visdyn_train::phase1::{self, RunOptions, IMITATION_FINAL, REFERENCE};
use visdyn_train::run::{latest_checkpoint, Provenance};
use visdyn_train::TrainConfig;

/// The smoke config, `iterations` long: 2 DAgger iterations, then PPO with
/// every part of the fine-tune on, the patch encoder frozen (cached tokens).
fn finetune_cfg(iterations: u64) -> TrainConfig {
    let mut cfg = common::smoke_with_imitation(iterations);
    cfg.imitation.beta_start = 1.0;
    cfg.model.freeze = vec!["encoder".into()];
    let f = &mut cfg.finetune;
    f.value_warmup_iterations = 2;
    f.actor_lr_warmup_iterations = 2;
    f.kl_coef = 1.0;
    f.kl_coef_end = Some(0.1);
    f.kl_anneal_iterations = 4;
    f.init_log_std = Some(-1.0);
    cfg
}

fn opts(run_dir: std::path::PathBuf) -> RunOptions {
    RunOptions {
        run_dir,
        resume: false,
        progress: false,
        stop: Arc::new(AtomicBool::new(false)),
        log_every: 0,
    }
}

fn column(path: &std::path::Path, name: &str) -> Vec<f64> {
    common::csv_column(path, name)
        .iter()
        .map(|v| {
            if v.is_empty() {
                f64::NAN
            } else {
                v.parse().unwrap()
            }
        })
        .collect()
}

#[test]
fn the_finetune_warms_up_the_critic_then_anneals_its_kl_and_keeps_its_provenance() {
    common::python();
    let _serial = common::serial();
    let cfg = finetune_cfg(10);
    let tmp = tempfile::tempdir().unwrap();
    let run = tmp.path().join("ft");
    phase1::train(&cfg, &opts(run.clone())).unwrap();

    // the schedule, PPO iterations j = 1..8 (iterations 3..10)
    let metrics = run.join("metrics.csv");
    let lr_frac = column(&metrics, "charts/actor_lr_frac");
    let kl_coef = column(&metrics, "charts/kl_coef");
    let kl = column(&metrics, "losses/kl_ref");
    assert!(
        lr_frac[..2].iter().all(|x| x.is_nan()),
        "imitation rows: {lr_frac:?}"
    );
    assert_eq!(&lr_frac[2..], &[0.0, 0.0, 0.5, 1.0, 1.0, 1.0, 1.0, 1.0]);
    let want_kl = [1.0, 1.0, 1.0, 0.775, 0.55, 0.325, 0.1, 0.1];
    for (got, want) in kl_coef[2..].iter().zip(want_kl) {
        assert!((got - want).abs() < 1e-9, "{kl_coef:?}");
    }
    // KL(pi || pi_ref): 0 while the actor is frozen, then >= 0 and finite
    assert!(kl[2..4].iter().all(|&x| x.abs() < 1e-6), "{kl:?}");
    assert!(kl[4..].iter().all(|&x| x.is_finite() && x >= 0.0), "{kl:?}");
    assert!(
        kl[4..].iter().any(|&x| x > 0.0),
        "the actor never moved: {kl:?}"
    );

    // the reference: the imitation's policy with finetune.init_log_std set
    let im = common::read_tensors(
        &run.join("checkpoints")
            .join(IMITATION_FINAL)
            .join("policy.safetensors"),
    );
    let reference = common::read_tensors(&run.join(REFERENCE).join("policy.safetensors"));
    assert_eq!(im.len(), reference.len());
    for (name, t) in &reference {
        if name == "log_std" {
            assert!(t.eq(-1.0).all().int64_value(&[]) == 1, "{t}");
        } else {
            assert!(t.equal(&im[name]), "{name} differs from the imitation's");
        }
    }

    // the critic-only phase: the actor's parameters had exactly 2 iterations
    // x 2 epochs x 2 minibatches fewer updates than the critic's
    let last = latest_checkpoint(&run).unwrap().unwrap();
    let opt = common::read_tensors(&last.join("optimizer.safetensors"));
    let steps = |name: &str| opt[&format!("step/policy/{name}")].int64_value(&[0]);
    let critic = steps("critic.weight");
    assert_eq!(critic, 10 * 2 * 2);
    for name in ["actor_mean.weight", "log_std", "norm.weight"] {
        assert_eq!(steps(name), critic - 2 * 2 * 2, "{name}");
    }
    // the frozen encoder trains nowhere
    assert!(
        !opt.keys().any(|k| k.contains("encoder/")),
        "{:?}",
        opt.keys()
    );

    // provenance of the imitation's end and of the last checkpoint
    let p_im = Provenance::read(&run.join("checkpoints").join(IMITATION_FINAL))
        .unwrap()
        .unwrap();
    assert_eq!(
        (
            p_im.imitation_iterations,
            p_im.ppo_iterations,
            p_im.env_steps
        ),
        (2, 0, 64)
    );
    let p = Provenance::read(&last).unwrap().unwrap();
    assert_eq!(
        (p.imitation_iterations, p.ppo_iterations, p.env_steps),
        (2, 8, 320)
    );
    assert_eq!(p.checkpoint, "iter-000010");
    assert_eq!(p.seed, cfg.run.seed);

    // a fine-tune from that start (model.init_from): PPO only, the start's
    // training carried in the counts, the start's provenance nested
    let mut cfg2 = finetune_cfg(4);
    cfg2.imitation.iterations = 0;
    cfg2.model.init_from = Some(run.join("checkpoints").join(IMITATION_FINAL));
    cfg2.finetune.value_warmup_iterations = 1;
    cfg2.finetune.actor_lr_warmup_iterations = 0;
    cfg2.finetune.kl_anneal_iterations = 3;
    let run2 = tmp.path().join("ft2");
    phase1::train(&cfg2, &opts(run2.clone())).unwrap();
    let p2 = Provenance::read(&latest_checkpoint(&run2).unwrap().unwrap())
        .unwrap()
        .unwrap();
    assert_eq!(
        (p2.imitation_iterations, p2.ppo_iterations, p2.env_steps),
        (2, 4, 64 + 4 * 32)
    );
    assert_eq!(p2.from.as_deref(), Some(&p_im));
    // its reference is the start's policy (log std set)
    let r2 = common::read_tensors(&run2.join(REFERENCE).join("policy.safetensors"));
    assert!(r2["actor_mean.weight"].equal(&im["actor_mean.weight"]));
}

#[test]
fn a_killed_finetune_resumes_bit_exact() {
    let _serial = common::serial();
    // killed after the switch: the resumed run finds its reference and its warm-up
    let tmp = common::assert_resumes_bit_exact(
        &finetune_cfg(8),
        3,
        &[
            "policy.safetensors",
            "encoder.safetensors",
            "optimizer.safetensors",
        ],
    );
    let runs = tmp.path().join("runs");
    common::assert_same_files(
        &runs.join("unbroken").join(REFERENCE),
        &runs.join("broken").join(REFERENCE),
        &["policy.safetensors"],
    );
}

/// A start policy and a dynamics module for it (random weights: the plumbing,
/// not the skill): `start/` (policy, encoder) and `module/` (the same policy,
/// `dynamics.*`, `dynamics_encoder.*`: an agent folder as phase 2 writes it).
fn start_and_module(
    cfg: &TrainConfig,
    dir: &std::path::Path,
) -> (std::path::PathBuf, std::path::PathBuf) {
    use visdyn_models::{Checkpoint, Dynamics, DynamicsConfig};
    use visdyn_train::agent::{Agent, Encoder};
    let agent = Agent::new(cfg, tch::Device::Cpu).unwrap();
    let pc = agent.policy.model.config().clone();
    let (start, module) = (dir.join("start"), dir.join("module"));
    for d in [&start, &module] {
        std::fs::create_dir_all(d).unwrap();
        agent.policy.save(&d.join("policy")).unwrap();
        if let Encoder::Patch(e) = &agent.encoder {
            e.save(&d.join("encoder")).unwrap();
            if d == &module {
                e.save(&d.join("dynamics_encoder")).unwrap();
            }
        }
    }
    let dc = DynamicsConfig {
        history_frames: 2,
        image_dim: pc.image_dim,
        p_max: pc.privileged.p_max,
        token_dim: pc.d_model,
        image_grid: pc.image_grid,
        ..DynamicsConfig::default()
    };
    Checkpoint::<Dynamics>::new(&dc, tch::Device::Cpu)
        .unwrap()
        .save(&module.join("dynamics"))
        .unwrap();
    (start, module)
}

/// The A-RMA step (`finetune.dynamics`): the fine-tune flies on the module's
/// estimate, its checkpoints are complete vision-only agents, the frozen MLP
/// stays as it was, and a killed run resumes bit for bit (the module's
/// windows rebuilt from the replayed observations).
#[test]
fn a_finetune_with_the_module_in_the_loop_flies_on_it_and_resumes_bit_exact() {
    let _serial = common::serial();
    common::python();
    let tmp = tempfile::tempdir().unwrap();
    let mut cfg = finetune_cfg(6);
    cfg.imitation.iterations = 0;
    cfg.eval.every = 3;
    cfg.eval.episodes = 2;
    let (start, module) = start_and_module(&cfg, tmp.path());
    cfg.model.init_from = Some(start.clone());
    cfg.model.freeze = vec!["encoder".into(), "privileged".into()];
    let f = &mut cfg.finetune;
    f.value_warmup_iterations = 1;
    f.actor_lr_warmup_iterations = 1;
    f.kl_anneal_iterations = 3;
    f.dynamics = Some(module.clone());

    // the MLP must stay the module's: without "privileged" frozen, refused
    let mut loose = cfg.clone();
    loose.model.freeze = vec!["encoder".into()];
    let e = phase1::check_config(&loose).unwrap_err().to_string();
    assert!(
        e.contains("finetune.dynamics") && e.contains("privileged"),
        "{e}"
    );

    let cfg_path = tmp.path().join("cfg.toml");
    std::fs::write(&cfg_path, cfg.to_toml()).unwrap();
    let runs = tmp.path().join("runs");
    common::run_ok(&mut common::phase1_command(&cfg_path, &runs, "unbroken"));
    let unbroken = runs.join("unbroken");
    let last = latest_checkpoint(&unbroken).unwrap().unwrap();
    for f in visdyn_train::in_loop::MODULE_FILES {
        assert!(last.join(f).exists(), "{f} not in the checkpoint");
    }
    assert_eq!(
        common::csv_column(&unbroken.join("eval.csv"), "iteration"),
        ["0", "3", "6"],
        "evaluations of the start and at iterations 3 and 6"
    );
    let a = common::read_tensors(&start.join("policy.safetensors"));
    let b = common::read_tensors(&last.join("policy.safetensors"));
    for (name, t) in &a {
        if name.starts_with("privileged.") {
            assert!(t.equal(&b[name]), "{name} trained");
        }
    }
    assert!(
        !a["actor_mean.weight"].equal(&b["actor_mean.weight"]),
        "the actor never moved"
    );

    let (broken, killed_at) =
        common::start_and_kill(&cfg_path, &runs, "broken", 2, Duration::from_secs(90));
    assert!(killed_at < 6, "the run finished before the kill");
    common::resume_to_end(&broken);
    common::assert_same_runs(
        &unbroken,
        &broken,
        &["metrics.csv", "episodes.csv", "eval.csv"],
        "iter-000006",
        &["policy.safetensors", "optimizer.safetensors"],
    );

    // a module trained for another privileged MLP is refused at the start
    tch::manual_seed(99);
    let (_, other) = start_and_module(&cfg, &tmp.path().join("other"));
    let mut wrong = cfg.clone();
    wrong.finetune.dynamics = Some(other);
    let e = phase1::train(&wrong, &opts(tmp.path().join("wrong")))
        .expect_err("refused")
        .to_string();
    assert!(e.contains("another privileged MLP"), "{e}");
}

/// Issue 27, item 6: a policy given future tokens (`model.future_horizons_s`)
/// starts from one without them: the start's weights are kept, the future
/// projection starts fresh and trains, its checkpoints carry the horizons;
/// the fine-tune in the loop (no anticipation heads there) refuses them.
#[test]
fn future_tokens_start_fresh_on_a_start_without_them_and_the_loop_refuses_them() {
    let _serial = common::serial();
    common::python();
    let tmp = tempfile::tempdir().unwrap();
    let mut cfg = common::smoke_with_imitation(3);
    cfg.model.freeze = vec!["encoder".into(), "privileged".into()];
    let (start, module) = start_and_module(&cfg, tmp.path());
    cfg.model.init_from = Some(start.clone());
    cfg.model.future_horizons_s = vec![0.25, 0.5, 1.0];
    // the student on noisy tokens (the tolerant recipe) with the rows' futures
    cfg.imitation.token_noise = 0.5;
    let run = tmp.path().join("futures");
    phase1::train(&cfg, &opts(run.clone())).unwrap();
    let last = latest_checkpoint(&run).unwrap().unwrap();
    let json: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(last.join("policy.json")).unwrap()).unwrap();
    assert_eq!(
        json["config"]["future_horizons_s"],
        serde_json::json!([0.25, 0.5, 1.0]),
        "{json}"
    );
    let got = common::read_tensors(&last.join("policy.safetensors"));
    let was = common::read_tensors(&start.join("policy.safetensors"));
    for (name, t) in &was {
        if name.starts_with("privileged.") {
            assert!(t.equal(&got[name]), "{name}: frozen, yet moved");
        }
    }
    assert!(got.contains_key("future_proj.weight") && got.contains_key("future_type"));
    assert!(!was.contains_key("future_proj.weight"));
    let first = common::read_tensors(&run.join("checkpoints/iter-000001/policy.safetensors"));
    assert!(
        !first["future_proj.weight"].equal(&got["future_proj.weight"]),
        "the future projection did not train"
    );

    // in the loop: refused, naming the key
    let mut looped = cfg.clone();
    looped.imitation.iterations = 0;
    looped.finetune.dynamics = Some(module);
    let e = phase1::check_config(&looped).unwrap_err().to_string();
    assert!(
        e.contains("finetune.dynamics") && e.contains("future_horizons_s"),
        "{e}"
    );
    // bad horizons: refused, naming the run's key
    let mut bad = cfg.clone();
    bad.model.future_horizons_s = vec![0.5, 0.25];
    let e = phase1::check_config(&bad).unwrap_err().to_string();
    assert!(e.contains("model.future_horizons_s"), "{e}");
}
