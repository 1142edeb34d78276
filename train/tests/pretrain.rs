//! The encoder's self-supervised pretraining (`train encoder`): a tiny ViT on a
//! few recorded frames learns (the loss falls), its teacher is the EMA of the
//! student, a `--resume` after kill -9 continues bit-exact, and bad datasets are
//! refused before any work, naming both shapes.

mod common;

use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::Duration;

use visdyn_train::pretrain::{schedules, PretrainConfig};

/// Records a small frame dataset once per test process (2 flights, every 4th frame).
fn frames(dir: &Path) -> PathBuf {
    let out = dir.join("frames");
    let st = Command::new(common::python())
        .args([
            "-m",
            "visdyn_bridge.frames",
            "--episodes",
            "2",
            "--every",
            "4",
        ])
        .args(["--workers", "1", "--out"])
        .arg(&out)
        .output()
        .unwrap();
    assert!(
        st.status.success(),
        "{}",
        String::from_utf8_lossy(&st.stderr)
    );
    out
}

fn tiny_config(frames: &Path, steps: u64) -> PretrainConfig {
    let text = std::fs::read_to_string(common::repo_root().join("train/configs/encoder_dino.toml"))
        .unwrap();
    let mut cfg = PretrainConfig::from_toml(&text, "encoder_dino.toml").unwrap();
    cfg.run.steps = steps;
    cfg.run.batch_size = 8;
    cfg.run.torch_threads = 1;
    cfg.run.checkpoint_every = 1;
    cfg.run.log_every = 1;
    cfg.run.probe_every = 0;
    cfg.data.frames = frames.to_path_buf();
    cfg.data.probe = None;
    cfg.model.hidden_size = 32;
    cfg.model.num_hidden_layers = 2;
    cfg.model.num_attention_heads = 2;
    cfg.model.mlp_ratio = 2;
    cfg.dino.out_dim = 64;
    cfg.dino.head_hidden = 64;
    cfg.dino.head_bottleneck = 32;
    cfg.dino.local_crops = 2;
    cfg.dino.teacher_temp_warmup_steps = 0;
    cfg.dino.freeze_last_layer_steps = 0;
    cfg.optim.warmup_steps = 2;
    cfg.optim.learning_rate = 2e-3;
    cfg
}

fn train_bin() -> Command {
    common::python();
    Command::new(env!("CARGO_BIN_EXE_train"))
}

fn run(cfg_path: &Path, runs: &Path, name: &str) -> Command {
    let mut c = train_bin();
    c.args(["encoder", "--no-plot", "--config"])
        .arg(cfg_path)
        .arg("--runs-dir")
        .arg(runs)
        .args(["--name", name]);
    c
}

fn column(path: &Path, name: &str) -> Vec<f64> {
    common::csv_column(path, name)
        .iter()
        .map(|v| v.parse().unwrap())
        .collect()
}

/// metrics.csv without its wall-clock columns.
fn deterministic_rows(path: &Path) -> Vec<String> {
    let text = std::fs::read_to_string(path).unwrap();
    let header: Vec<&str> = text.lines().next().unwrap().split(',').collect();
    let keep: Vec<usize> = (0..header.len())
        .filter(|&k| !["images_per_s", "wall_s"].contains(&header[k]))
        .collect();
    text.lines()
        .map(|l| {
            let cells: Vec<&str> = l.split(',').collect();
            keep.iter().map(|&k| cells[k]).collect::<Vec<_>>().join(",")
        })
        .collect()
}

#[test]
#[allow(clippy::zombie_processes)] // every path waits or panics the test
fn tiny_pretraining_learns_keeps_an_ema_teacher_and_resumes_bit_exact() {
    let tmp = tempfile::tempdir().unwrap();
    let data = frames(tmp.path());
    let steps = 32;
    let cfg = tiny_config(&data, steps);
    let cfg_path = tmp.path().join("cfg.toml");
    std::fs::write(&cfg_path, cfg.to_toml()).unwrap();
    let runs = tmp.path().join("runs");

    let st = run(&cfg_path, &runs, "unbroken").output().unwrap();
    assert!(
        st.status.success(),
        "{}",
        String::from_utf8_lossy(&st.stderr)
    );
    let unbroken = runs.join("unbroken");

    // the loss falls: its distillation part, the cross-entropy less the
    // teacher's own entropy (the KL from the teacher's sharpened output to the
    // student's, what the student minimises; the entropy itself moves with the
    // centring and the temperature), last quarter against first quarter
    let dino = column(&unbroken.join("metrics.csv"), "dino_loss");
    let ent = column(&unbroken.join("metrics.csv"), "teacher_entropy");
    let loss = column(&unbroken.join("metrics.csv"), "loss");
    assert_eq!(loss.len(), steps as usize);
    let kl: Vec<f64> = dino.iter().zip(&ent).map(|(d, e)| d - e).collect();
    assert!(
        kl.iter().all(|&k| k > -1e-4),
        "cross-entropy below the entropy: {kl:?}"
    );
    let q = kl.len() / 4;
    let first: f64 = kl[..q].iter().sum::<f64>() / q as f64;
    let last: f64 = kl[kl.len() - q..].iter().sum::<f64>() / q as f64;
    assert!(
        last < 0.7 * first,
        "the distillation loss did not fall: {first:.4} -> {last:.4} ({kl:?})"
    );
    // not collapsed: the teacher's output is neither uniform nor one-hot
    let ln_k = (cfg.dino.out_dim as f64).ln();
    assert!(ent.iter().all(|&e| e > 0.05 && e < ln_k - 1e-3), "{ent:?}");

    // the teacher is the EMA of the student: teacher_k = m * teacher_{k-1} + (1 - m) * student_k
    let ck = |k: u64| unbroken.join("checkpoints").join(format!("iter-{k:06}"));
    let (k0, k1) = (steps - 1, steps);
    let t0 = common::read_tensors(&ck(k0).join("teacher.safetensors"));
    let t1 = common::read_tensors(&ck(k1).join("teacher.safetensors"));
    let s1 = common::read_tensors(&ck(k1).join("student.safetensors"));
    let (_, _, m, _) = schedules(&cfg, k0);
    assert!(m < 1.0 && m > 0.99, "momentum {m}");
    let mut moved = 0.0f64;
    for (name, t) in &t1 {
        let want = &t0[name] * m + &s1[name] * (1.0 - m);
        let err = (t - &want).abs().max().double_value(&[]);
        assert!(
            err < 1e-6,
            "{name}: teacher is not the EMA (max error {err})"
        );
        moved = moved.max((t - &t0[name]).abs().max().double_value(&[]));
    }
    assert!(moved > 0.0, "the teacher did not move");
    // the student and the teacher differ (the teacher is not a copy)
    assert!(common::max_abs_diff(&t1, &s1) > 1e-4);
    // the end product: the teacher's backbone as a dinov2 checkpoint
    let enc = visdyn_models::Checkpoint::<visdyn_models::Dinov2>::load(
        &unbroken.join("encoder"),
        tch::Device::Cpu,
    )
    .unwrap();
    let saved = enc.vs.variables();
    for (name, t) in &saved {
        let want = &t1[&format!("backbone/{name}")];
        assert_eq!((t - want).abs().max().double_value(&[]), 0.0, "{name}");
    }

    // kill -9 mid-run, resume, compare with the unbroken run
    let mut child = run(&cfg_path, &runs, "broken")
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::null())
        .spawn()
        .unwrap();
    let broken = runs.join("broken");
    let killed_at = common::kill_after_checkpoint(&mut child, &broken, 5, Duration::from_secs(120));
    assert!(killed_at < steps, "the run finished before the kill");
    let st = train_bin()
        .args(["encoder", "--no-plot", "--resume"])
        .arg(&broken)
        .output()
        .unwrap();
    assert!(
        st.status.success(),
        "{}",
        String::from_utf8_lossy(&st.stderr)
    );
    assert_eq!(
        deterministic_rows(&unbroken.join("metrics.csv")),
        deterministic_rows(&broken.join("metrics.csv")),
        "metrics.csv differs between the unbroken and the resumed run (killed after {killed_at})"
    );
    let last = format!("iter-{steps:06}");
    common::assert_same_files(
        &unbroken.join("checkpoints").join(&last),
        &broken.join("checkpoints").join(&last),
        &[
            "student.safetensors",
            "teacher.safetensors",
            "optimizer.safetensors",
            "center.safetensors",
        ],
    );
    common::assert_same_files(&unbroken, &broken, &["encoder.safetensors"]);
}

/// Rewrites a dataset's JSON field (a dataset recorded at another size / encoding).
fn with_meta(src: &Path, dst: &Path, key: &str, value: serde_json::Value) {
    std::fs::create_dir_all(dst).unwrap();
    let mut meta: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(src.join("frames.json")).unwrap()).unwrap();
    meta[key] = value;
    std::fs::write(dst.join("frames.json"), meta.to_string()).unwrap();
    std::fs::copy(
        src.join("frames.safetensors"),
        dst.join("frames.safetensors"),
    )
    .unwrap();
}

#[test]
fn bad_datasets_are_refused_before_any_work_naming_both_shapes() {
    let tmp = tempfile::tempdir().unwrap();
    let data = frames(tmp.path());
    let runs = tmp.path().join("runs");
    let refuse = |cfg: &PretrainConfig, name: &str| -> String {
        let path = tmp.path().join(format!("{name}.toml"));
        std::fs::write(&path, cfg.to_toml()).unwrap();
        let st = run(&path, &runs, name).output().unwrap();
        assert!(!st.status.success(), "{name}: the run was not refused");
        assert!(
            !runs.join(name).join("checkpoints").exists(),
            "{name}: a run folder was made before the refusal"
        );
        String::from_utf8_lossy(&st.stderr).to_string()
    };

    // frames of another size than the encoder takes: both shapes named
    let mut cfg = tiny_config(&data, 2);
    cfg.model.image_size = 96;
    cfg.model.pretrained_image_size = 96;
    let err = refuse(&cfg, "size");
    assert!(err.contains("64x64") && err.contains("96x96"), "{err}");

    // a dataset whose JSON says another size than its tensors hold
    let lying = tmp.path().join("lying");
    with_meta(&data, &lying, "height", 48.into());
    let cfg = tiny_config(&lying, 2);
    let err = refuse(&cfg, "lying");
    assert!(err.contains("48x64") && err.contains("64x64"), "{err}");

    // another encoding
    let bgr = tmp.path().join("bgr");
    with_meta(&data, &bgr, "encoding", "bgr8".into());
    let err = refuse(&tiny_config(&bgr, 2), "bgr");
    assert!(err.contains("bgr8") && err.contains("rgb8"), "{err}");

    // a truncated tensor file
    let cut = tmp.path().join("cut");
    with_meta(&data, &cut, "split", "pretrain".into());
    let f = cut.join("frames.safetensors");
    let len = std::fs::metadata(&f).unwrap().len();
    std::fs::OpenOptions::new()
        .write(true)
        .open(&f)
        .unwrap()
        .set_len(len / 2)
        .unwrap();
    let err = refuse(&tiny_config(&cut, 2), "cut");
    assert!(err.contains("frames.safetensors"), "{err}");

    // no dataset at all
    let err = refuse(&tiny_config(&tmp.path().join("nothing"), 2), "none");
    assert!(err.contains("visdyn_bridge.frames"), "{err}");
}

#[test]
fn the_probes_score_every_preset_and_refuse_a_pretraining_set() {
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("probe");
    let st = Command::new(common::python())
        .args([
            "-m",
            "visdyn_bridge.frames",
            "--probe",
            "--block",
            "encoder_probe",
        ])
        .args([
            "--train-episodes",
            "5",
            "--episodes",
            "1",
            "--every",
            "4",
            "--workers",
            "1",
        ])
        .arg("--out")
        .arg(&out)
        .output()
        .unwrap();
    assert!(
        st.status.success(),
        "{}",
        String::from_utf8_lossy(&st.stderr)
    );
    let enc = tmp.path().join("patch");
    tch::manual_seed(0);
    visdyn_models::Checkpoint::<visdyn_models::PatchEncoder>::new(
        &Default::default(),
        tch::Device::Cpu,
    )
    .unwrap()
    .save(&enc)
    .unwrap();
    let doc = visdyn_train::probe::run(&out, &[("patch".into(), enc.clone(), false)], 0).unwrap();
    let presets = &doc["encoders"]["patch"]["presets"];
    for p in visdyn_bridge_presets() {
        let s = &presets[p];
        let bearing = s["gate_bearing_err_deg"].as_f64().unwrap_or(f64::NAN);
        assert!((0.0..=180.0).contains(&bearing), "{p}: {s}");
        assert!(
            s["gate_distance_err_m"].as_f64().unwrap() >= 0.0,
            "{p}: {s}"
        );
        assert!(s["frames"].as_i64().unwrap() > 0, "{p}: {s}");
    }
    // a pretraining set is not a probes' one
    let pre = frames(tmp.path());
    let err = visdyn_train::probe::run(&pre, &[("patch".into(), enc, false)], 0)
        .err()
        .unwrap()
        .to_string();
    assert!(err.contains("not a probes' dataset"), "{err}");
}

fn visdyn_bridge_presets() -> [&'static str; 5] {
    ["nominal", "wind", "lighting", "scenery", "all"]
}
