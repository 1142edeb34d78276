//! Weights move Rust -> PyTorch: checkpoints saved by Rust load strictly into the
//! PyTorch reference (HF `Dinov2Model` for DINOv2), which reproduces Rust's outputs;
//! and a full-size ViT-S/14 made by transformers loads into Rust and matches at 224 px.
//! Runs the project venv's Python (`VIRTUAL_ENV` or ../.venv).

mod common;

use std::collections::HashMap;
use std::path::Path;
use std::process::Command;

use common::{
    assert_outputs, fixture, gen_parity, python, read_cases, run_dinov2, run_dynamics, run_policy,
    write_cases, Case,
};
use tch::{Device, Tensor};
use visdyn_models::checkpoint::read_config;
use visdyn_models::{
    Checkpoint, Dinov2, Dynamics, Model, PatchEncoder, Policy, PolicyVariant, PrivilegedEncoder,
};

/// Saves a freshly initialized model with the fixture's config as `dir/name`, with an io
/// file holding the fixture's inputs and Rust's outputs; returns the number of outputs.
fn save_with_outputs<M: Model>(
    fixture_name: &str,
    dir: &Path,
    seed: i64,
    run: impl Fn(&M, &Case) -> HashMap<String, Tensor>,
) -> usize {
    tch::manual_seed(seed);
    let config = read_config::<M>(&fixture(&format!("{fixture_name}.json"))).unwrap();
    let ck = Checkpoint::<M>::new(&config, Device::Cpu).unwrap();
    ck.save(&dir.join(fixture_name)).unwrap();
    let cases = read_cases(&fixture(&format!("{fixture_name}_io.safetensors")));
    let mut rows = Vec::new();
    let mut n = 0;
    for (name, case) in &cases {
        let got = tch::no_grad(|| run(&ck.model, case));
        let ins = case
            .inputs
            .iter()
            .map(|(k, v)| (k.clone(), v.shallow_clone()))
            .collect();
        n += got.len();
        rows.push((name.clone(), ins, got.into_iter().collect()));
    }
    write_cases(&dir.join(format!("{fixture_name}_io.safetensors")), &rows);
    n
}

#[test]
fn pytorch_loads_checkpoints_that_rust_saved_and_reproduces_their_outputs() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let mut expected = 0;
    expected += save_with_outputs::<PatchEncoder>("patch_encoder", d, 1, |m, c| {
        HashMap::from([("tokens".to_string(), m.forward(c.input("images")).unwrap())])
    });
    expected += save_with_outputs::<PrivilegedEncoder>("privileged", d, 2, |m, c| {
        HashMap::from([(
            "tokens".to_string(),
            m.forward(c.input("features"), c.input("mask")).unwrap(),
        )])
    });
    for (i, variant) in PolicyVariant::ALL.iter().enumerate() {
        expected += save_with_outputs::<Policy>(
            &format!("policy_{}", variant.name()),
            d,
            10 + i as i64,
            run_policy,
        );
    }
    expected += save_with_outputs::<Dynamics>("dynamics", d, 20, run_dynamics);
    expected += save_with_outputs::<Dinov2>("dinov2", d, 30, run_dinov2);
    let out = Command::new(python())
        .arg(gen_parity())
        .arg("--check-rust")
        .arg(d)
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(
        out.status.success(),
        "gen_parity.py --check-rust failed:\n{stdout}\n{stderr}"
    );
    let ok_lines = stdout.lines().filter(|l| l.ends_with(" ok")).count();
    assert_eq!(ok_lines, expected, "{stdout}");
}

#[test]
fn a_full_size_vit_s14_made_by_transformers_loads_and_matches_at_224_px() {
    let dir = tempfile::tempdir().unwrap();
    let out = Command::new(python())
        .arg(gen_parity())
        .arg("--write-vits14")
        .arg(dir.path())
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let ck = Checkpoint::<Dinov2>::load(&dir.path().join("dinov2_vits14"), Device::Cpu).unwrap();
    assert_eq!(
        ck.model.config(),
        &visdyn_models::Dinov2Config::vit_small_14()
    );
    let cases = read_cases(&dir.path().join("dinov2_vits14_io.safetensors"));
    let case = &cases["img224"];
    assert_eq!(case.outputs["patch_tokens"].size(), vec![1, 256, 384]);
    assert_outputs("vits14/img224", case, &run_dinov2(&ck.model, case));
}
