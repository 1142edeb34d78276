//! Golden parity: the Rust forward passes match the PyTorch reference
//! (models/parity/gen_parity.py; HF transformers for DINOv2) within 1e-4 in float32,
//! for every model and policy variant, loading the fixtures through the checkpoint
//! loader (the Python -> Rust direction of weight exchange).

mod common;

use common::{assert_outputs, fixture, outputs, read_cases, run_dinov2, run_dynamics, run_policy};
use tch::Device;
use visdyn_models::{
    Checkpoint, Dinov2, Dynamics, PatchEncoder, Policy, PolicyVariant, PrivilegedEncoder,
};

#[test]
fn the_patch_encoder_matches_pytorch() {
    let ck = Checkpoint::<PatchEncoder>::load(&fixture("patch_encoder"), Device::Cpu).unwrap();
    for (name, case) in read_cases(&fixture("patch_encoder_io.safetensors")) {
        let tokens = ck.model.forward(case.input("images")).unwrap();
        assert_outputs(&name, &case, &outputs(vec![("tokens", tokens)]));
    }
}

#[test]
fn the_privileged_encoder_matches_pytorch() {
    let ck = Checkpoint::<PrivilegedEncoder>::load(&fixture("privileged"), Device::Cpu).unwrap();
    for (name, case) in read_cases(&fixture("privileged_io.safetensors")) {
        let tokens = ck
            .model
            .forward(case.input("features"), case.input("mask"))
            .unwrap();
        assert_outputs(&name, &case, &outputs(vec![("tokens", tokens)]));
    }
}

#[test]
fn every_policy_variant_matches_pytorch() {
    let mut compared = 0;
    for variant in PolicyVariant::ALL {
        let name = format!("policy_{}", variant.name());
        let ck = Checkpoint::<Policy>::load(&fixture(&name), Device::Cpu).unwrap();
        assert_eq!(ck.model.variant(), variant);
        let cases = read_cases(&fixture(&format!("{name}_io.safetensors")));
        if ck.model.config().uses_objects() {
            assert!(
                cases.contains_key("predicted"),
                "{name}: no predicted-token case"
            );
        }
        for (case_name, case) in cases {
            compared += assert_outputs(
                &format!("{name}/{case_name}"),
                &case,
                &run_policy(&ck.model, &case),
            );
        }
    }
    // 4 variants x 2 batch cases x 3 outputs + predicted cases of full and b3
    assert_eq!(compared, 4 * 2 * 3 + 2 * 3);
}

#[test]
fn the_dynamics_module_and_both_losses_match_pytorch() {
    let ck = Checkpoint::<Dynamics>::load(&fixture("dynamics"), Device::Cpu).unwrap();
    let cases = read_cases(&fixture("dynamics_io.safetensors"));
    let batch3 = &cases["batch3"];
    assert!(
        batch3.outputs.contains_key("loss_canonical")
            && batch3.outputs.contains_key("loss_matched")
    );
    // matching can only lower the loss
    assert!(
        batch3.outputs["loss_matched"].double_value(&[0])
            <= batch3.outputs["loss_canonical"].double_value(&[0])
    );
    for (name, case) in &cases {
        assert_outputs(name, case, &run_dynamics(&ck.model, case));
    }
}

#[test]
fn dinov2_matches_hugging_face_transformers() {
    let ck = Checkpoint::<Dinov2>::load(&fixture("dinov2"), Device::Cpu).unwrap();
    let cases = read_cases(&fixture("dinov2_io.safetensors"));
    // non-square interpolated grid, the native grid, and the resize + normalize path
    assert_eq!(cases.len(), 3);
    for (name, case) in &cases {
        assert_outputs(name, case, &run_dinov2(&ck.model, case));
    }
}

#[test]
fn dinov2_loads_the_hf_hub_and_torch_hub_layouts_to_the_same_model() {
    let config = visdyn_models::checkpoint::read_config::<Dinov2>(&fixture("dinov2.json")).unwrap();
    let cases = read_cases(&fixture("dinov2_io.safetensors"));
    for file in [
        "dinov2_hf_legacy.safetensors",
        "dinov2_hub.safetensors",
        "dinov2.safetensors",
    ] {
        let (vs, model) = Dinov2::load(&fixture(file), &config, Device::Cpu).unwrap();
        assert!(
            vs.variables().values().all(|t| !t.requires_grad()),
            "{file}: DINOv2 must be frozen"
        );
        for (name, case) in &cases {
            assert_outputs(&format!("{file}/{name}"), case, &run_dinov2(&model, case));
        }
    }
}
