//! Bad inputs give clear errors (never a libtorch panic): wrong image size or dtype,
//! NaN, wrong shapes and batch sizes, missing inputs for a variant, bad masks.

mod common;

use common::fixture;
use tch::{Device, Kind, Tensor};
use visdyn_models::{
    images_from_hwc_u8, images_from_rgb8, Checkpoint, Dinov2, Dynamics, ModelError, ObjectTokens,
    PatchEncoder, PatchEncoderConfig, Policy, PolicyConfig, PolicyInput, PolicyVariant,
};

fn cpu() -> (Kind, Device) {
    (Kind::Float, Device::Cpu)
}

fn message(e: ModelError) -> String {
    e.to_string()
}

fn patch_encoder() -> PatchEncoder {
    Checkpoint::<PatchEncoder>::new(&PatchEncoderConfig::default(), Device::Cpu)
        .unwrap()
        .model
}

#[test]
fn an_image_of_the_wrong_size_is_rejected_with_the_expected_shape() {
    let enc = patch_encoder();
    let err = enc
        .forward(&Tensor::rand([1, 3, 48, 64], cpu()))
        .unwrap_err();
    let msg = message(err);
    assert!(
        msg.contains("images") && msg.contains("height=64") && msg.contains("[1, 3, 48, 64]"),
        "{msg}"
    );
}

#[test]
fn an_hwc_image_is_rejected_as_the_wrong_shape() {
    let err = patch_encoder()
        .forward(&Tensor::rand([1, 64, 64, 3], cpu()))
        .unwrap_err();
    assert!(
        matches!(
            err,
            ModelError::Shape {
                input: "images",
                ..
            }
        ),
        "{err}"
    );
}

#[test]
fn a_uint8_image_is_rejected_with_a_hint_to_convert_it() {
    let img = Tensor::zeros([1, 3, 64, 64], (Kind::Uint8, Device::Cpu));
    let msg = message(patch_encoder().forward(&img).unwrap_err());
    assert!(
        msg.contains("dtype") && msg.contains("Uint8") && msg.contains("images_from_rgb8"),
        "{msg}"
    );
}

#[test]
fn a_nan_pixel_is_rejected() {
    let img = Tensor::rand([2, 3, 64, 64], cpu());
    let _ = img.get(1).get(0).get(5).get(7).fill_(f64::NAN);
    let err = patch_encoder().forward(&img).unwrap_err();
    assert!(
        matches!(err, ModelError::NonFinite { input: "images" }),
        "{err}"
    );
    assert!(err.to_string().contains("NaN"));
}

#[test]
fn pixels_in_0_to_255_are_rejected_as_out_of_range() {
    let img = Tensor::rand([1, 3, 64, 64], cpu()) * 255.0;
    let msg = message(patch_encoder().forward(&img).unwrap_err());
    assert!(msg.contains("[0, 1]"), "{msg}");
}

#[test]
fn rgb8_bytes_become_a_float_image_and_a_short_buffer_is_rejected() {
    let bytes: Vec<u8> = (0..64 * 64 * 3).map(|i| (i % 256) as u8).collect();
    let img = images_from_rgb8(&bytes, 64, 64).unwrap();
    assert_eq!(img.size(), vec![1, 3, 64, 64]);
    assert_eq!(img.kind(), Kind::Float);
    // pixel (0, 1) green = byte 4
    assert!((img.double_value(&[0, 1, 0, 1]) - 4.0 / 255.0).abs() < 1e-7);
    assert_eq!(
        patch_encoder().forward(&img).unwrap().size(),
        vec![1, 64, 64]
    );
    let err = images_from_rgb8(&bytes[..100], 64, 64).unwrap_err();
    assert!(err.to_string().contains("100 bytes"), "{err}");
    let err = images_from_hwc_u8(&Tensor::zeros([1, 8, 8, 3], cpu())).unwrap_err();
    assert!(matches!(err, ModelError::Dtype { .. }), "{err}");
}

#[test]
fn dinov2_rejects_pixels_that_are_not_a_multiple_of_the_patch_size() {
    let ck = Checkpoint::<Dinov2>::load(&fixture("dinov2"), Device::Cpu).unwrap();
    let msg = message(
        ck.model
            .forward_pixels(&Tensor::rand([1, 3, 40, 42], cpu()))
            .unwrap_err(),
    );
    assert!(
        msg.contains("multiples of 14") && msg.contains("40x42"),
        "{msg}"
    );
    let msg = message(
        ck.model
            .patch_tokens(&Tensor::rand([1, 4, 42, 42], cpu()))
            .unwrap_err(),
    );
    assert!(msg.contains("channels=3"), "{msg}");
    // any image size is resized for the encoder interface
    assert_eq!(
        ck.model
            .patch_tokens(&Tensor::rand([1, 3, 17, 90], cpu()))
            .unwrap()
            .size(),
        vec![1, 9, 32]
    );
}

fn policy(variant: PolicyVariant) -> Policy {
    Checkpoint::<Policy>::new(&PolicyConfig::for_variant(variant), Device::Cpu)
        .unwrap()
        .model
}

#[test]
fn a_policy_reports_the_inputs_its_variant_needs() {
    let pa = Tensor::zeros([1, 3], cpu());
    let img = Tensor::zeros([1, 1, 64, 64], cpu());
    let err = policy(PolicyVariant::Full)
        .forward(&PolicyInput {
            prev_action: &pa,
            image_tokens: Some(&img),
            objects: None,
            futures: None,
        })
        .unwrap_err();
    assert!(
        err.to_string()
            .contains("needs privileged or predicted object tokens"),
        "{err}"
    );
    let err = policy(PolicyVariant::B3NoImage)
        .forward(&PolicyInput {
            prev_action: &pa,
            image_tokens: Some(&img),
            objects: None,
            futures: None,
        })
        .unwrap_err();
    assert!(err.to_string().contains("takes no image tokens"), "{err}");
    let err = policy(PolicyVariant::B2ImageHistory)
        .forward(&PolicyInput {
            prev_action: &pa,
            image_tokens: Some(&img),
            objects: None,
            futures: None,
        })
        .unwrap_err();
    assert!(err.to_string().contains("frames=4"), "{err}");
}

#[test]
fn a_policy_rejects_bad_masks_batch_mismatches_and_nan_actions() {
    let p = policy(PolicyVariant::B3NoImage);
    let features = Tensor::zeros([2, 4, 9], cpu());
    let half_mask = Tensor::full([2, 4], 0.5, cpu());
    let err = p
        .forward(&PolicyInput {
            prev_action: &Tensor::zeros([2, 3], cpu()),
            image_tokens: None,
            objects: Some(ObjectTokens::Privileged {
                features: &features,
                mask: &half_mask,
            }),
            futures: None,
        })
        .unwrap_err();
    assert!(
        err.to_string().contains("0 (absent) or 1 (present)"),
        "{err}"
    );
    let mask = Tensor::ones([2, 4], cpu());
    let err = p
        .forward(&PolicyInput {
            prev_action: &Tensor::zeros([3, 3], cpu()),
            image_tokens: None,
            objects: Some(ObjectTokens::Privileged {
                features: &features,
                mask: &mask,
            }),
            futures: None,
        })
        .unwrap_err();
    assert!(
        err.to_string()
            .contains("batch size 2 differs from `prev_action` (3)"),
        "{err}"
    );
    let nan_action = Tensor::full([2, 3], f64::NAN, cpu());
    let err = p
        .forward(&PolicyInput {
            prev_action: &nan_action,
            image_tokens: None,
            objects: Some(ObjectTokens::Privileged {
                features: &features,
                mask: &mask,
            }),
            futures: None,
        })
        .unwrap_err();
    assert!(
        matches!(
            err,
            ModelError::NonFinite {
                input: "prev_action"
            }
        ),
        "{err}"
    );
    let wide = Tensor::zeros([2, 4, 7], cpu());
    let err = p
        .forward(&PolicyInput {
            prev_action: &Tensor::zeros([2, 3], cpu()),
            image_tokens: None,
            objects: Some(ObjectTokens::Privileged {
                features: &wide,
                mask: &mask,
            }),
            futures: None,
        })
        .unwrap_err();
    assert!(err.to_string().contains("row_features=9"), "{err}");
}

#[test]
fn the_dynamics_module_rejects_an_empty_history_and_a_short_one() {
    let d = Checkpoint::<Dynamics>::new(&Default::default(), Device::Cpu)
        .unwrap()
        .model;
    let tokens = Tensor::zeros([1, 4, 64, 64], cpu());
    let actions = Tensor::zeros([1, 4, 3], cpu());
    let err = d
        .forward(&tokens, &actions, Some(&Tensor::zeros([1, 4], cpu())))
        .unwrap_err();
    assert!(
        err.to_string().contains("at least one valid frame"),
        "{err}"
    );
    let err = d
        .forward(&tokens.narrow(1, 0, 3), &actions, None)
        .unwrap_err();
    assert!(err.to_string().contains("history_frames=4"), "{err}");
    let ok = d
        .forward(
            &tokens,
            &actions,
            Some(&Tensor::from_slice(&[0f32, 0., 1., 1.]).view([1, 4])),
        )
        .unwrap();
    assert_eq!(ok.tokens.size(), vec![1, 4, 64]);
}

#[test]
fn an_invalid_config_names_the_field() {
    let config = PolicyConfig {
        num_heads: 5,
        ..Default::default()
    };
    let err = Checkpoint::<Policy>::new(&config, Device::Cpu).unwrap_err();
    assert_eq!(
        err.to_string(),
        "invalid config: `policy.num_heads` must divide d_model (64), got 5"
    );
    let config = PatchEncoderConfig {
        image_width: 60,
        ..Default::default()
    };
    let err = Checkpoint::<PatchEncoder>::new(&config, Device::Cpu).unwrap_err();
    assert!(
        err.to_string()
            .contains("`patch_encoder.image_width` must be a multiple of patch_size (8)"),
        "{err}"
    );
}
