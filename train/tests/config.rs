//! Config errors fail before any work starts and name the key.

mod common;

use visdyn_models::CommandFrame;
use visdyn_train::phase1::check_config;
use visdyn_train::TrainConfig;

fn base() -> String {
    std::fs::read_to_string(common::repo_root().join("train/configs/smoke.toml")).unwrap()
}

fn error_of(text: &str) -> String {
    match TrainConfig::from_toml(text, "test.toml") {
        Ok(cfg) => {
            common::python();
            check_config(&cfg).expect_err("must fail").to_string()
        }
        Err(e) => e.to_string(),
    }
}

#[test]
fn every_committed_config_is_valid() {
    common::python();
    // paths inside the configs are relative to the repository root, where the commands run
    std::env::set_current_dir(common::repo_root()).unwrap();
    let dir = common::repo_root().join("train/configs");
    let mut n = 0;
    for entry in std::fs::read_dir(dir).unwrap() {
        let p = entry.unwrap().path();
        let phase2 = p
            .file_name()
            .is_some_and(|n| n.to_string_lossy().starts_with("phase2"));
        // phase-2 configs are another type (train/src/phase2.rs, tested there)
        if p.extension().is_some_and(|e| e == "toml") && !phase2 {
            let cfg = TrainConfig::load(&p).unwrap_or_else(|e| panic!("{}: {e}", p.display()));
            check_config(&cfg).unwrap_or_else(|e| panic!("{}: {e}", p.display()));
            n += 1;
        }
    }
    assert!(n >= 6, "{n} configs");
}

#[test]
fn the_policy_acts_in_the_sim_configs_command_frame() {
    let heading = TrainConfig::load(
        &common::repo_root().join("train/configs/phase1_privileged_heading.toml"),
    )
    .unwrap();
    assert_eq!(heading.policy_config().frame, CommandFrame::Heading);
    // the reduced task's policy (models/shipped/reduced) predates the heading frame
    let world =
        TrainConfig::load(&common::repo_root().join("train/configs/phase1_reduced.toml")).unwrap();
    assert_eq!(world.policy_config().frame, CommandFrame::World);
}

#[test]
fn unknown_keys_name_the_key() {
    let e = error_of(&base().replace("learning_rate =", "lerning_rate ="));
    assert!(e.contains("lerning_rate"), "{e}");
    let e = error_of(&format!("{}\n[extra]\nx = 1\n", base()));
    assert!(e.contains("extra"), "{e}");
    let e = error_of(&base().replace("[sim.course]\nnum_gates", "[sim.course]\nnum_gatez"));
    assert!(e.contains("SimConfig.course.num_gatez"), "{e}");
}

#[test]
fn impossible_values_name_the_key() {
    for (from, to, key) in [
        ("clip_coef = 0.2", "clip_coef = -1.0", "ppo.clip_coef"),
        ("gamma = 0.99", "gamma = 1.5", "ppo.gamma"),
        (
            "num_minibatches = 2",
            "num_minibatches = 5",
            "ppo.num_minibatches",
        ),
        ("num_envs = 2", "num_envs = 0", "env.num_envs"),
        ("total_steps = 64", "total_steps = 3", "run.total_steps"),
        ("variant = \"full\"", "variant = \"b9\"", "variant"),
        (
            "[sim.course]\nnum_gates = 1",
            "[sim.course]\nnum_gates = 0",
            "SimConfig.course.num_gates",
        ),
    ] {
        let text = base().replace(from, to);
        assert_ne!(text, base(), "{from}");
        let e = error_of(&text);
        assert!(e.contains(key), "{key}: {e}");
    }
    let e = error_of(&base().replace("[model]\n", "[model]\npolicy = { variant = \"full\", history_frames = 4, image_dim = 64, d_model = 64, num_layers = 2, num_heads = 5, mlp_ratio = 4, action_dim = 3, log_std_init = -0.5, privileged = { p_max = 3, row_features = 9, hidden = 64, token_dim = 64 } }\n"));
    assert!(e.contains("model.policy.num_heads"), "{e}");
    let e = error_of(&base().replace("[env]\n", "[env]\nconditions = [\"windy\"]\n"));
    assert!(e.contains("env.conditions"), "{e}");
    for (freeze, key) in [
        ("[\"decoder\"]", "unknown part"),
        ("[\"encoder\", \"encoder\"]", "named twice"),
    ] {
        let e = error_of(&base().replace("[model]\n", &format!("[model]\nfreeze = {freeze}\n")));
        assert!(e.contains("model.freeze") && e.contains(key), "{e}");
    }
    let e = error_of(&base().replace(
        "variant = \"full\"",
        "variant = \"b1_current_image\"\nfreeze = [\"privileged\"]",
    ));
    assert!(
        e.contains("model.freeze") && e.contains("no trainable privileged"),
        "{e}"
    );
    // B1 has no object tokens to put noise on
    let e = error_of(&format!(
        "{}\n[imitation]\niterations = 1\ntoken_noise = 0.5\n",
        base().replace("variant = \"full\"", "variant = \"b1_current_image\"")
    ));
    assert!(
        e.contains("imitation.token_noise") && e.contains("no object tokens"),
        "{e}"
    );
    for (table, key) in [
        (
            "[imitation]\niterations = 2\nbeta_start = 1.5\n",
            "imitation.beta_start",
        ),
        (
            "[imitation]\niterations = 2\nlearning_rate = -1.0\n",
            "imitation.learning_rate",
        ),
        (
            "[imitation]\niterations = 2\ndodge_weight = 0.0\n",
            "imitation.dodge_weight",
        ),
        (
            "[imitation]\niterations = 2\ndodge_weight = nan\n",
            "imitation.dodge_weight",
        ),
        (
            "[imitation]\niterations = 2\nepochs = 0\n",
            "imitation.epochs",
        ),
        (
            "[imitation]\niterations = 2\ntoken_noise = -0.1\n",
            "imitation.token_noise",
        ),
        (
            "[imitation]\niterations = 2\ntoken_noise = nan\n",
            "imitation.token_noise",
        ),
        (
            "[imitation]\niterations = 2\ntoken_noise = 0.5\ntoken_noise_corr = 1.0\n",
            "imitation.token_noise_corr",
        ),
        (
            "[imitation]\niterations = 2\ntoken_noise = 0.5\ntoken_noise_corr = -0.5\n",
            "imitation.token_noise_corr",
        ),
        // correlation without noise would silently do nothing
        (
            "[imitation]\niterations = 2\ntoken_noise_corr = 0.9\n",
            "imitation.token_noise_corr",
        ),
        // 64 steps / 32 per batch = 2 iterations: imitation must leave PPO some
        ("[imitation]\niterations = 2\n", "imitation.iterations"),
        ("[imitation]\niteratons = 2\n", "iteratons"),
    ] {
        let e = error_of(&format!("{}\n{table}", base()));
        assert!(e.contains(key), "{key}: {e}");
    }
}
