//! Checkpoints: save -> load round trips; missing, truncated, corrupt and NaN weight
//! files, unknown config fields, and checkpoints of another architecture or
//! configuration give clear errors naming the file and the tensor.

mod common;

use std::path::Path;

use common::{fixture, max_abs_diff};
use tch::{Device, Kind, Tensor};
use visdyn_models::{
    parameter_count, Checkpoint, CheckpointError, Dinov2, Dinov2Config, Dynamics, DynamicsConfig,
    ModelError, ObjectTokens, PatchEncoder, Policy, PolicyConfig, PolicyInput, PolicyVariant,
};

fn checkpoint_error(e: ModelError) -> CheckpointError {
    match e {
        ModelError::Checkpoint(c) => c,
        other => panic!("expected a checkpoint error, got {other}"),
    }
}

/// Copies a fixture checkpoint (both files) into `dir` under `name`.
fn copy_fixture(stem: &str, dir: &Path, name: &str) {
    for ext in ["safetensors", "json"] {
        std::fs::copy(
            fixture(&format!("{stem}.{ext}")),
            dir.join(format!("{name}.{ext}")),
        )
        .unwrap();
    }
}

/// Random inputs of the full policy, drawn once: libtorch's RNG is one per
/// process and the tests of a binary run in parallel, so drawing them again
/// for a second model would race with the other tests' draws.
struct FullInputs {
    features: Tensor,
    mask: Tensor,
    img: Tensor,
    pa: Tensor,
}

fn full_inputs(c: &PolicyConfig) -> FullInputs {
    let o = (Kind::Float, Device::Cpu);
    FullInputs {
        features: Tensor::randn([2, c.privileged.rows(), c.privileged.row_features], o),
        mask: Tensor::ones([2, c.privileged.rows()], o),
        img: Tensor::randn([2, 1, 5, c.image_dim], o),
        pa: Tensor::randn([2, c.action_dim], o),
    }
}

fn full_policy_output(policy: &Policy, x: &FullInputs) -> Tensor {
    let out = policy
        .forward(&PolicyInput {
            prev_action: &x.pa,
            image_tokens: Some(&x.img),
            objects: Some(ObjectTokens::Privileged {
                features: &x.features,
                mask: &x.mask,
            }),
            futures: None,
        })
        .unwrap();
    Tensor::cat(&[out.mean, out.value.unsqueeze(1)], 1)
}

#[test]
fn a_saved_policy_loads_back_with_identical_outputs_and_config() {
    tch::manual_seed(1);
    let ck = Checkpoint::<Policy>::new(&PolicyConfig::default(), Device::Cpu).unwrap();
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("policy");
    ck.save(&path).unwrap();
    assert!(path.with_extension("safetensors").exists() && path.with_extension("json").exists());
    let back =
        Checkpoint::<Policy>::load(&path.with_extension("safetensors"), Device::Cpu).unwrap();
    assert_eq!(back.model.config(), ck.model.config());
    let x = full_inputs(ck.model.config());
    assert_eq!(
        max_abs_diff(
            &full_policy_output(&ck.model, &x),
            &full_policy_output(&back.model, &x)
        ),
        0.0
    );
    assert_eq!(parameter_count(&back.vs), parameter_count(&ck.vs));
}

#[test]
fn a_saved_dynamics_module_and_patch_encoder_load_back_identically() {
    tch::manual_seed(2);
    let dir = tempfile::tempdir().unwrap();
    let dy = Checkpoint::<Dynamics>::new(&DynamicsConfig::default(), Device::Cpu).unwrap();
    dy.save(&dir.path().join("dynamics")).unwrap();
    let back =
        Checkpoint::<Dynamics>::load(&dir.path().join("dynamics.json"), Device::Cpu).unwrap();
    let o = (Kind::Float, Device::Cpu);
    let (tokens, actions) = (
        Tensor::randn([1, 4, 64, 64], o),
        Tensor::randn([1, 4, 3], o),
    );
    let a = dy.model.forward(&tokens, &actions, None).unwrap();
    let b = back.model.forward(&tokens, &actions, None).unwrap();
    assert_eq!(max_abs_diff(&a.tokens, &b.tokens), 0.0);
    let pe = Checkpoint::<PatchEncoder>::new(&Default::default(), Device::Cpu).unwrap();
    pe.save(&dir.path().join("enc")).unwrap();
    let back = Checkpoint::<PatchEncoder>::load(&dir.path().join("enc"), Device::Cpu).unwrap();
    let img = Tensor::rand([1, 3, 64, 64], o);
    assert_eq!(
        max_abs_diff(
            &pe.model.forward(&img).unwrap(),
            &back.model.forward(&img).unwrap()
        ),
        0.0
    );
}

#[test]
fn a_missing_weights_file_names_the_path() {
    let dir = tempfile::tempdir().unwrap();
    std::fs::copy(fixture("policy_full.json"), dir.path().join("p.json")).unwrap();
    let err = checkpoint_error(
        Checkpoint::<Policy>::load(&dir.path().join("p"), Device::Cpu).unwrap_err(),
    );
    assert!(matches!(err, CheckpointError::Io { .. }), "{err}");
    let msg = err.to_string();
    assert!(
        msg.contains("cannot read weights") && msg.contains("p.safetensors"),
        "{msg}"
    );
    let err = checkpoint_error(
        Checkpoint::<Policy>::load(&dir.path().join("nothing"), Device::Cpu).unwrap_err(),
    );
    assert!(
        err.to_string().contains("cannot read checkpoint config"),
        "{err}"
    );
}

#[test]
fn a_truncated_weights_file_is_reported_as_corrupt() {
    let dir = tempfile::tempdir().unwrap();
    copy_fixture("policy_full", dir.path(), "p");
    let w = dir.path().join("p.safetensors");
    let bytes = std::fs::read(&w).unwrap();
    std::fs::write(&w, &bytes[..bytes.len() / 2]).unwrap();
    let err = checkpoint_error(Checkpoint::<Policy>::load(&w, Device::Cpu).unwrap_err());
    assert!(matches!(err, CheckpointError::Corrupt { .. }), "{err}");
    assert!(err.to_string().contains("truncated or corrupt"), "{err}");
}

#[test]
fn a_garbage_weights_file_is_reported_as_corrupt() {
    let dir = tempfile::tempdir().unwrap();
    copy_fixture("policy_full", dir.path(), "p");
    let w = dir.path().join("p.safetensors");
    std::fs::write(&w, b"\x10\x00\x00\x00\x00\x00\x00\x00{not json at all").unwrap();
    let err = checkpoint_error(Checkpoint::<Policy>::load(&w, Device::Cpu).unwrap_err());
    assert!(matches!(err, CheckpointError::Corrupt { .. }), "{err}");
    std::fs::write(&w, b"").unwrap();
    let err = checkpoint_error(Checkpoint::<Policy>::load(&w, Device::Cpu).unwrap_err());
    assert!(matches!(err, CheckpointError::Corrupt { .. }), "{err}");
}

#[test]
fn a_weights_file_with_nan_names_the_tensor() {
    let dir = tempfile::tempdir().unwrap();
    copy_fixture("privileged", dir.path(), "p");
    let w = dir.path().join("p.safetensors");
    let mut tensors = visdyn_models::checkpoint::read_tensors(&w).unwrap();
    for (name, t) in tensors.iter_mut() {
        if name == "mlp.fc2.bias" {
            let _ = t.get(0).fill_(f64::NAN);
        }
    }
    Tensor::write_safetensors(&tensors, &w).unwrap();
    let err = checkpoint_error(
        Checkpoint::<visdyn_models::PrivilegedEncoder>::load(&w, Device::Cpu).unwrap_err(),
    );
    assert!(
        matches!(err, CheckpointError::NonFinite { ref name, .. } if name == "mlp.fc2.bias"),
        "{err}"
    );
}

#[test]
fn a_checkpoint_of_another_kind_is_rejected_by_kind() {
    let err = checkpoint_error(
        Checkpoint::<Dynamics>::load(&fixture("policy_full"), Device::Cpu).unwrap_err(),
    );
    assert_eq!(
        err.to_string(),
        format!(
            "{}: the checkpoint holds a `policy` model, expected a `dynamics` model",
            fixture("policy_full.json").display()
        )
    );
}

#[test]
fn weights_of_another_variant_name_the_missing_tensor() {
    // b1 weights (no privileged encoder) under a `full` config
    let dir = tempfile::tempdir().unwrap();
    std::fs::copy(fixture("policy_full.json"), dir.path().join("p.json")).unwrap();
    std::fs::copy(
        fixture("policy_b1_current_image.safetensors"),
        dir.path().join("p.safetensors"),
    )
    .unwrap();
    let err = checkpoint_error(
        Checkpoint::<Policy>::load(&dir.path().join("p"), Device::Cpu).unwrap_err(),
    );
    match &err {
        CheckpointError::MissingTensor { name, expected, .. } => {
            assert_eq!(name, "privileged.mlp.fc1.bias");
            assert_eq!(expected, &vec![24]);
        }
        other => panic!("expected a missing tensor, got {other}"),
    }
    // and the other way round: extra tensors the model lacks
    std::fs::copy(
        fixture("policy_b1_current_image.json"),
        dir.path().join("q.json"),
    )
    .unwrap();
    std::fs::copy(
        fixture("policy_full.safetensors"),
        dir.path().join("q.safetensors"),
    )
    .unwrap();
    let err = checkpoint_error(
        Checkpoint::<Policy>::load(&dir.path().join("q"), Device::Cpu).unwrap_err(),
    );
    match &err {
        CheckpointError::UnexpectedTensors { names, .. } => {
            assert!(
                names.iter().all(|n| n.starts_with("privileged.")),
                "{names:?}"
            )
        }
        other => panic!("expected unexpected tensors, got {other}"),
    }
    assert!(err.to_string().contains("another architecture"), "{err}");
}

#[test]
fn weights_of_another_size_name_the_tensor_and_both_shapes() {
    let dir = tempfile::tempdir().unwrap();
    copy_fixture("policy_full", dir.path(), "p");
    let json = dir.path().join("p.json");
    let text = std::fs::read_to_string(&json)
        .unwrap()
        .replace("\"mlp_ratio\": 2", "\"mlp_ratio\": 4");
    std::fs::write(&json, text).unwrap();
    let err = checkpoint_error(Checkpoint::<Policy>::load(&json, Device::Cpu).unwrap_err());
    match &err {
        CheckpointError::ShapeMismatch {
            name,
            expected,
            got,
            ..
        } => {
            assert_eq!(name, "blocks.0.mlp.fc1.bias");
            assert_eq!((expected.clone(), got.clone()), (vec![128], vec![64]));
        }
        other => panic!("expected a shape mismatch, got {other}"),
    }
}

#[test]
fn a_config_with_an_unknown_or_invalid_field_is_rejected() {
    let dir = tempfile::tempdir().unwrap();
    copy_fixture("policy_full", dir.path(), "p");
    let json = dir.path().join("p.json");
    let original = std::fs::read_to_string(&json).unwrap();
    std::fs::write(&json, original.replace("\"num_heads\"", "\"n_heads\"")).unwrap();
    let err = checkpoint_error(Checkpoint::<Policy>::load(&json, Device::Cpu).unwrap_err());
    assert!(err.to_string().contains("unknown field `n_heads`"), "{err}");
    std::fs::write(
        &json,
        original.replace("\"num_heads\": 4", "\"num_heads\": 3"),
    )
    .unwrap();
    let err = checkpoint_error(Checkpoint::<Policy>::load(&json, Device::Cpu).unwrap_err());
    assert!(
        err.to_string()
            .contains("`policy.num_heads` must divide d_model (32), got 3"),
        "{err}"
    );
    std::fs::write(
        &json,
        original.replace("visdyn-models/checkpoint", "something-else"),
    )
    .unwrap();
    let err = checkpoint_error(Checkpoint::<Policy>::load(&json, Device::Cpu).unwrap_err());
    assert!(matches!(err, CheckpointError::Format { .. }), "{err}");
}

#[test]
fn dinov2_weights_of_the_wrong_size_name_the_tensor() {
    // the tiny fixture under the ViT-S/14 config
    let err = Dinov2::load(
        &fixture("dinov2.safetensors"),
        &Dinov2Config::vit_small_14(),
        Device::Cpu,
    )
    .unwrap_err();
    let msg = err.to_string();
    assert!(
        msg.contains("embeddings.cls_token")
            && msg.contains("[1, 1, 384]")
            && msg.contains("[1, 1, 32]"),
        "{msg}"
    );
}

#[test]
fn default_models_have_the_documented_sizes_and_output_shapes() {
    let o = (Kind::Float, Device::Cpu);
    let enc = Checkpoint::<PatchEncoder>::new(&Default::default(), Device::Cpu).unwrap();
    let tokens = enc.model.forward(&Tensor::rand([2, 3, 64, 64], o)).unwrap();
    assert_eq!(tokens.size(), vec![2, 64, 64]);
    let mut counts = vec![("patch_encoder", parameter_count(&enc.vs))];
    for variant in PolicyVariant::ALL {
        let ck =
            Checkpoint::<Policy>::new(&PolicyConfig::for_variant(variant), Device::Cpu).unwrap();
        counts.push((variant.name(), parameter_count(&ck.vs)));
    }
    let dy = Checkpoint::<Dynamics>::new(&Default::default(), Device::Cpu).unwrap();
    let out = dy
        .model
        .forward(
            &tokens.unsqueeze(1).expand([2, 4, 64, 64], false),
            &Tensor::zeros([2, 4, 3], o),
            None,
        )
        .unwrap();
    assert_eq!(out.tokens.size(), vec![2, 4, 64]);
    assert_eq!(out.presence_logits.size(), vec![2, 3]);
    assert_eq!(out.mask.size(), vec![2, 4]);
    counts.push(("dynamics", parameter_count(&dy.vs)));
    // the numbers docs/models.md quotes
    assert_eq!(
        counts,
        vec![
            ("patch_encoder", 37_952),
            ("full", 109_959),
            ("b1_current_image", 105_159),
            ("b2_image_history", 105_351),
            ("b3_no_image", 105_735),
            ("dynamics", 243_137),
        ]
    );
}

#[test]
fn dinov2_vit_s14_and_vit_b14_have_the_published_parameter_counts() {
    let s = Checkpoint::<Dinov2>::new(&Dinov2Config::vit_small_14(), Device::Cpu).unwrap();
    let b = Checkpoint::<Dinov2>::new(&Dinov2Config::vit_base_14(), Device::Cpu).unwrap();
    // HF Dinov2Model(facebook/dinov2-small / -base) state_dict, incl. mask_token
    assert_eq!(parameter_count(&s.vs), 22_056_576);
    assert_eq!(parameter_count(&b.vs), 86_580_480);
    let img = Tensor::rand([1, 3, 64, 48], (Kind::Float, Device::Cpu));
    assert_eq!(
        s.model.patch_tokens(&img).unwrap().size(),
        vec![1, 256, 384]
    );
}
