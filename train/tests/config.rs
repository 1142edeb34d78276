//! Config errors fail before any work starts and name the key.

mod common;

use visdyn_models::CommandFrame;
use visdyn_train::config::{load_toml, Phase2Config, RETIRED_PHASE2};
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

/// Every file in `train/configs/` and every run config of a shipped agent
/// (`models/shipped/**/phase{1,2}_config.toml`), by name: `phase2_*` is a
/// phase-2 config, `encoder_*` a pretraining one, everything else in
/// `train/configs/` a phase-1 one.
fn committed_configs() -> Vec<(std::path::PathBuf, u8)> {
    let root = common::repo_root();
    let mut out = Vec::new();
    for entry in std::fs::read_dir(root.join("train/configs")).unwrap() {
        let p = entry.unwrap().path();
        let name = p.file_name().unwrap().to_string_lossy().to_string();
        assert!(
            name.ends_with(".toml"),
            "{}: train/configs holds configs only",
            p.display()
        );
        // 0: the encoder's pretraining (encoder_*), 2: phase 2, 1: phase 1
        let phase = if name.starts_with("phase2") {
            2
        } else if name.starts_with("encoder_") {
            0
        } else {
            1
        };
        out.push((p, phase));
    }
    fn shipped(dir: &std::path::Path, out: &mut Vec<(std::path::PathBuf, u8)>) {
        for entry in std::fs::read_dir(dir).unwrap() {
            let p = entry.unwrap().path();
            match p.file_name().unwrap().to_str().unwrap() {
                _ if p.is_dir() => shipped(&p, out),
                "phase1_config.toml" => out.push((p, 1)),
                "phase2_config.toml" => out.push((p, 2)),
                "pretrain_config.toml" => out.push((p, 0)),
                _ => {}
            }
        }
    }
    shipped(&root.join("models/shipped"), &mut out);
    out.sort();
    out
}

#[test]
fn every_committed_and_shipped_config_parses_with_its_phases_parser() {
    common::python();
    // paths inside the configs are relative to the repository root, where the commands run
    std::env::set_current_dir(common::repo_root()).unwrap();
    let configs = committed_configs();
    let mut phase2 = 0;
    for (p, phase) in &configs {
        let name = p.display();
        if *phase == 0 {
            visdyn_train::pretrain::PretrainConfig::load(p)
                .unwrap_or_else(|e| panic!("{name}: {e}"));
        } else if *phase == 1 {
            // phase 1: everything, the sim table by the simulator too
            let mut cfg: TrainConfig = load_toml(
                p,
                visdyn_train::config::RETIRED_PHASE1,
                |_: &TrainConfig| Ok(()),
            )
            .unwrap_or_else(|e| panic!("{name}: {e}"));
            // a start in a run folder (a fine-tune of a run's imitation-final)
            // exists once that run is done: a policy of the config's own
            // variant and sizes stands in for it
            let _start = match &cfg.model.init_from {
                Some(d) if d.starts_with("runs") && !d.exists() => {
                    let tmp = tempfile::tempdir().unwrap();
                    visdyn_models::Checkpoint::<visdyn_models::Policy>::new(
                        &cfg.policy_config(),
                        tch::Device::Cpu,
                    )
                    .unwrap()
                    .save(&tmp.path().join("policy"))
                    .unwrap();
                    cfg.model.init_from = Some(tmp.path().to_path_buf());
                    Some(tmp)
                }
                _ => None,
            };
            check_config(&cfg).unwrap_or_else(|e| panic!("{name}: {e}"));
        } else {
            // phase 2: the values (the paths name run folders that exist once
            // phase 1 and its rollouts are done)
            let cfg = load_toml(p, RETIRED_PHASE2, Phase2Config::validate_values)
                .unwrap_or_else(|e| panic!("{name}: {e}"));
            assert!(!cfg.data.bags.is_empty(), "{name}: trains from bags");
            phase2 += 1;
        }
    }
    let shipped = configs
        .iter()
        .filter(|(p, _)| p.starts_with(common::repo_root().join("models/shipped")))
        .count();
    assert!(shipped >= 9, "{shipped} shipped run configs");
    assert!(phase2 >= 4, "{phase2} phase-2 configs");
}

#[test]
fn the_policy_acts_in_the_sim_configs_command_frame() {
    let heading = TrainConfig::load(
        &common::repo_root().join("train/configs/phase1_privileged_heading.toml"),
    )
    .unwrap();
    assert_eq!(heading.policy_config().frame, CommandFrame::Heading);
    // the reduced task's policy (models/shipped/reduced) flies the world frame
    let world =
        TrainConfig::load(&common::repo_root().join("train/configs/phase1_reduced.toml")).unwrap();
    assert_eq!(world.policy_config().frame, CommandFrame::World);
}

#[test]
fn retired_options_parse_only_at_their_neutral_value() {
    // phase 1: imitation.dodge_weight (old run folders carry 1.0)
    let old = format!("{}\n[imitation]\ndodge_weight = 1.0\n", base());
    let cfg = TrainConfig::from_toml(&old, "old.toml").unwrap();
    assert_eq!(cfg, TrainConfig::from_toml(&base(), "base.toml").unwrap());
    assert!(!cfg.to_toml().contains("dodge_weight"));
    let e = error_of(&format!("{}\n[imitation]\ndodge_weight = 4.0\n", base()));
    assert!(
        e.contains("imitation.dodge_weight") && e.contains("retired"),
        "{e}"
    );
    // phase 2: each retired key at its neutral value reads as without it
    let p2 = phase2_base();
    let plain = Phase2Config::from_toml(&p2, "t").unwrap();
    for (table, neutral, other) in [
        ("data", "photometric = 0.0", "photometric = 0.4"),
        ("data", "onpolicy_keep = 0", "onpolicy_keep = 4096"),
        ("dynamics", "gate_weight = 1.0", "gate_weight = 4.0"),
        (
            "dynamics",
            "patch_positions = false",
            "patch_positions = true",
        ),
    ] {
        let with = |line: &str| {
            if p2.contains(&format!("[{table}]\n")) {
                p2.replace(&format!("[{table}]\n"), &format!("[{table}]\n{line}\n"))
            } else {
                format!("{p2}[{table}]\n{line}\n")
            }
        };
        assert_eq!(Phase2Config::from_toml(&with(neutral), "t").unwrap(), plain);
        let e = Phase2Config::from_toml(&with(other), "t")
            .unwrap_err()
            .to_string();
        let key = format!("{table}.{}", neutral.split(' ').next().unwrap());
        assert!(e.contains(&key) && e.contains("retired"), "{e}");
    }
}

fn phase2_base() -> String {
    format!(
        "[run]\nname = \"x\"\nseed = 1\nrounds = 2\n[policy]\ncheckpoint = \"{}\"\n\
         [data]\nonpolicy_steps = 10\n[env]\nnum_envs = 1\n\
         [optim]\nlearning_rate = 0.001\nbatch_size = 4\nupdates_per_round = 1\n",
        std::env::temp_dir().display()
    )
}

#[test]
fn a_phase2_config_with_an_unknown_key_or_an_impossible_value_names_the_key() {
    let dir = std::env::temp_dir();
    let base = phase2_base();
    Phase2Config::from_toml(&base, "t").unwrap();
    let e = Phase2Config::from_toml(&format!("{base}colour = 1\n"), "t").unwrap_err();
    assert!(e.to_string().contains("colour"), "{e}");
    let e = Phase2Config::from_toml(&base.replace("rounds = 2", "rounds = 0"), "t").unwrap_err();
    assert!(e.to_string().contains("run.rounds"), "{e}");
    let e =
        Phase2Config::from_toml(&format!("{base}[dynamics]\nnum_heads = 5\n"), "t").unwrap_err();
    assert!(e.to_string().contains("num_heads"), "{e}");
    let e = Phase2Config::from_toml(&format!("{base}[dynamics]\nencoder = \"dino\"\n"), "t")
        .unwrap_err();
    assert!(e.to_string().contains("dynamics.encoder"), "{e}");
    let e = Phase2Config::from_toml(
        &base.replace(&dir.display().to_string(), "/nonexistent/ck"),
        "t",
    )
    .unwrap_err();
    assert!(e.to_string().contains("policy.checkpoint"), "{e}");
    let e = Phase2Config::from_toml(
        &format!("{base}[dynamics]\ninit = \"/nonexistent/run\"\n"),
        "t",
    )
    .unwrap_err();
    assert!(e.to_string().contains("dynamics.init"), "{e}");
    // encoder_init: only for a trainable encoder, and the folder must hold one
    let e = Phase2Config::from_toml(
        &format!("{base}[dynamics]\nencoder_init = \"{}\"\n", dir.display()),
        "t",
    )
    .unwrap_err();
    assert!(e.to_string().contains("dynamics.encoder_init"), "{e}");
    let e = Phase2Config::from_toml(
        &format!(
            "{base}[dynamics]\nencoder = \"trainable\"\nencoder_init = \"/nonexistent/agent\"\n"
        ),
        "t",
    )
    .unwrap_err();
    assert!(e.to_string().contains("encoder.safetensors"), "{e}");
    let e = Phase2Config::from_toml(&format!("{base}anneal_lr = \"yes\"\n"), "t").unwrap_err();
    assert!(e.to_string().contains("anneal_lr"), "{e}");
}
#[test]
fn unknown_keys_name_the_key() {
    let e = error_of(&base().replace("learning_rate =", "lerning_rate ="));
    assert!(e.contains("lerning_rate"), "{e}");
    let e = error_of(&format!("{}\n[extra]\nx = 1\n", base()));
    assert!(e.contains("extra"), "{e}");
    let e = error_of(&base().replace("[sim.course]\nnum_gates", "[sim.course]\nnum_gatez"));
    assert!(e.contains("SimConfig.course.num_gatez"), "{e}");
    // a switch that is not a bool (`ppo.overlap = "yes"`)
    let text = base().replace("clip_coef = 0.2", "clip_coef = 0.2\noverlap = \"yes\"");
    assert_ne!(text, base());
    let e = error_of(&text);
    assert!(e.contains("overlap") && e.contains("bool"), "{e}");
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
        // the oracle yaw outside its named ablation (docs/sim.md)
        (
            "[sim.course]\n",
            "[sim.control]\nyaw_mode = \"face_gate\"\n[sim.course]\n",
            "SimConfig.control.yaw_mode",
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

#[test]
fn a_frozen_vit_takes_its_architecture_from_its_checkpoint_and_a_grid_mismatch_is_refused() {
    use visdyn_models::{Checkpoint, Dinov2, Dinov2Config, Policy, PolicyConfig, PolicyVariant};
    let tmp = tempfile::tempdir().unwrap();
    let vit = |patch_size| Dinov2Config {
        hidden_size: 32,
        num_hidden_layers: 1,
        num_attention_heads: 2,
        mlp_ratio: 2,
        patch_size,
        pretrained_image_size: 64,
        image_size: 64,
        layer_norm_eps: 1e-6,
        token_pool: 1,
    };
    // a pretrained-here ViT (patch 16: a 4 x 4 grid), as `train encoder` writes it
    let enc = tmp.path().join("encoder");
    Checkpoint::<Dinov2>::new(&vit(16), tch::Device::Cpu)
        .unwrap()
        .save(&enc)
        .unwrap();
    let weights = enc.with_extension("safetensors");
    let with = |extra: &str| {
        base().replace(
            "variant = \"full\"",
            &format!(
                "variant = \"full\"\ndinov2_weights = {:?}\n{extra}",
                weights.display()
            ),
        )
    };
    let cfg = TrainConfig::from_toml(&with(""), "vit.toml").unwrap();
    assert_eq!(
        cfg.dinov2_config(),
        vit(16),
        "the architecture from the JSON beside"
    );
    assert_eq!(cfg.image_grid(), [4, 4]);
    assert_eq!(cfg.policy_config().image_grid, Some([4, 4]));
    assert_eq!(cfg.policy_config().image_dim, 32);

    // a [model.dinov2] table that disagrees with the checkpoint
    let table =
        "[model.dinov2]\nhidden_size = 32\nnum_hidden_layers = 1\nnum_attention_heads = 2\n\
                 mlp_ratio = 2\npatch_size = 8\npretrained_image_size = 64\nimage_size = 64\n\
                 layer_norm_eps = 1e-6\ntoken_pool = 1\n";
    let text = with("").replace("[eval]", &format!("{table}\n[eval]"));
    let err = error_of(&text);
    assert!(
        err.contains("model.dinov2") && err.contains("4x4") && err.contains("8x8"),
        "{err}"
    );

    // init_from a policy trained on another grid: refused before any work, both named
    let init = tmp.path().join("init");
    std::fs::create_dir_all(&init).unwrap();
    let pc = PolicyConfig {
        image_dim: 32,
        image_grid: Some([8, 8]),
        ..PolicyConfig::for_variant(PolicyVariant::Full)
    };
    Checkpoint::<Policy>::new(&pc, tch::Device::Cpu)
        .unwrap()
        .save(&init.join("policy"))
        .unwrap();
    let err = error_of(&with(&format!("init_from = {:?}", init.display())));
    assert!(
        err.contains("model.init_from") && err.contains("8x8") && err.contains("4x4"),
        "{err}"
    );
}

/// `[finetune]` (issue 26): an impossible regulariser, warm-up or schedule
/// fails before any work, naming the key; so does a fine-tune with nothing
/// pre-trained to start from.
#[test]
fn an_impossible_finetune_names_the_key() {
    // 320 steps / 32 per batch = 10 iterations: 2 imitation, 8 PPO
    let ten = base().replace("total_steps = 64", "total_steps = 320");
    let with = |table: &str| format!("{ten}\n[imitation]\niterations = 2\n\n[finetune]\n{table}");
    // the good one parses and checks
    let ok = with(
        "value_warmup_iterations = 2\nactor_lr_warmup_iterations = 2\nkl_coef = 1.0\n\
         kl_coef_end = 0.1\nkl_anneal_iterations = 6\ninit_log_std = -1.0\n",
    );
    let cfg = TrainConfig::from_toml(&ok, "ok.toml").unwrap();
    common::python();
    check_config(&cfg).unwrap();
    for (table, key, why) in [
        ("kl_coef = -0.5\n", "finetune.kl_coef", ">= 0"),
        ("kl_coef = nan\n", "finetune.kl_coef", ">= 0"),
        ("kl_coef = inf\n", "finetune.kl_coef", ">= 0"),
        (
            "kl_coef = 1.0\nkl_coef_end = -1.0\n",
            "finetune.kl_coef_end",
            ">= 0",
        ),
        ("init_log_std = nan\n", "finetune.init_log_std", "finite"),
        ("init_log_std = 5.0\n", "finetune.init_log_std", "[-10, 2]"),
        // 8 PPO iterations: a warm-up of 8 would never train the actor
        (
            "value_warmup_iterations = 8\n",
            "finetune.value_warmup_iterations",
            "8 PPO",
        ),
        (
            "value_warmup_iterations = 20\n",
            "finetune.value_warmup_iterations",
            "shorter",
        ),
        (
            "value_warmup_iterations = 4\nactor_lr_warmup_iterations = 5\n",
            "finetune.actor_lr_warmup_iterations",
            "4 PPO iterations after",
        ),
        (
            "kl_coef = 1.0\nkl_coef_end = 0.0\nkl_anneal_iterations = 9\n",
            "finetune.kl_anneal_iterations",
            "fit",
        ),
        (
            "kl_coef = 1.0\nkl_anneal_iterations = 4\n",
            "finetune.kl_anneal_iterations",
            "kl_coef_end",
        ),
        (
            "dynamics = \"/nonexistent/agent\"\n",
            "finetune.dynamics",
            "no dynamics.safetensors",
        ),
        (
            "value_warmup_iterations = -1\n",
            "value_warmup_iterations",
            "",
        ),
        ("kl_cof = 1.0\n", "kl_cof", ""),
    ] {
        let e = error_of(&with(table));
        assert!(
            e.contains(key) && e.contains(why),
            "{table:?} -> {key} ({why}): {e}"
        );
    }
    // the module in the loop and training through cmd_vel, not together yet
    let e = error_of(
        &with("dynamics = \"/nonexistent/agent\"\n")
            .replace("[env]\n", "[env]\ncmd_vel_safety = true\n"),
    );
    assert!(
        e.contains("finetune.dynamics") && e.contains("env.cmd_vel_safety"),
        "{e}"
    );
    // nothing pre-trained: no imitation iterations, no init_from
    let e = error_of(&format!("{ten}\n[finetune]\nkl_coef = 1.0\n"));
    assert!(e.contains("`finetune`") && e.contains("init_from"), "{e}");
}

/// A start (`model.init_from`) whose variant, frame or object rows are not
/// the run's env's is refused before any work, both named.
#[test]
fn an_init_from_policy_of_another_frame_variant_or_rows_is_refused() {
    use visdyn_models::{Checkpoint, Policy, PolicyConfig, PolicyVariant};
    let tmp = tempfile::tempdir().unwrap();
    let cfg = TrainConfig::from_toml(&base(), "smoke.toml").unwrap();
    let mine = cfg.policy_config();
    let frame_other = if mine.frame == CommandFrame::Heading {
        CommandFrame::World
    } else {
        CommandFrame::Heading
    };
    let mut rows = mine.clone();
    rows.privileged.p_max += 2;
    for (name, pc, want) in [
        (
            "frame",
            PolicyConfig {
                frame: frame_other,
                ..mine.clone()
            },
            "frame",
        ),
        (
            "variant",
            PolicyConfig::for_variant(PolicyVariant::B3NoImage),
            "b3_no_image policy",
        ),
        ("rows", rows, "projectile rows"),
    ] {
        let init = tmp.path().join(name);
        std::fs::create_dir_all(&init).unwrap();
        Checkpoint::<Policy>::new(&pc, tch::Device::Cpu)
            .unwrap()
            .save(&init.join("policy"))
            .unwrap();
        let text = base().replace(
            "[model]\n",
            &format!("[model]\ninit_from = {:?}\n", init.display()),
        );
        let e = error_of(&text);
        assert!(
            e.contains("model.init_from") && e.contains(want),
            "{name}: {e}"
        );
    }
}
