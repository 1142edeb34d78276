//! Bad input gives a typed error, never a panic.

use proptest::prelude::*;
use visdyn_msgs::cdr::{self, DecodeError};
use visdyn_msgs::{
    builtin_interfaces::Time, dispatch_message_type, geometry_msgs, msg, sensor_msgs, std_msgs,
    RosMessage, ALL_TYPES,
};

fn image(h: u32, w: u32, encoding: &str, data_len: usize) -> sensor_msgs::Image {
    sensor_msgs::Image {
        header: std_msgs::Header {
            stamp: Time { sec: 1, nanosec: 2 },
            frame_id: "camera_link".into(),
        },
        height: h,
        width: w,
        encoding: encoding.into(),
        is_bigendian: 0,
        step: w * 3,
        data: vec![7; data_len],
    }
}

fn golden(name: &str) -> Vec<u8> {
    std::fs::read(format!(
        "{}/tests/golden/{name}.cdr",
        env!("CARGO_MANIFEST_DIR")
    ))
    .unwrap()
}

#[test]
fn a_buffer_shorter_than_the_header_is_missing_header() {
    for len in 0..4 {
        let err = cdr::decode::<geometry_msgs::Twist>(&vec![0; len]).unwrap_err();
        assert_eq!(
            err,
            DecodeError::MissingHeader {
                type_name: "geometry_msgs/msg/Twist",
                len
            }
        );
    }
}

#[test]
fn every_truncation_of_a_valid_message_is_truncated_not_a_panic() {
    let wire = golden("sensor_msgs__CameraInfo__typical");
    for cut in 4..wire.len() {
        let err = cdr::decode::<sensor_msgs::CameraInfo>(&wire[..cut]).unwrap_err();
        assert!(
            matches!(err, DecodeError::Truncated { .. }),
            "cut at {cut}: {err:?}"
        );
    }
}

#[test]
fn xcdr2_and_parameter_list_encapsulations_are_refused_by_name() {
    let mut wire = cdr::encode(&geometry_msgs::Twist::default()).unwrap();
    for (kind, needle) in [
        (0x07, "XCDR2"),
        (0x09, "@appendable"),
        (0x03, "PL_CDR"),
        (0x42, "not a known"),
    ] {
        wire[1] = kind;
        let err = cdr::decode::<geometry_msgs::Twist>(&wire).unwrap_err();
        assert!(
            matches!(err, DecodeError::UnsupportedEncapsulation { .. }),
            "{err:?}"
        );
        assert!(err.to_string().contains(needle), "{err}");
    }
}

#[test]
fn big_endian_cdr_is_accepted() {
    // Twist in big-endian CDR: header 00 00, then six doubles.
    let mut wire = vec![0, 0, 0, 0];
    for v in [1.5f64, -2.0, 0.25, 0.0, 0.0, 3.0] {
        wire.extend_from_slice(&v.to_be_bytes());
    }
    let t: geometry_msgs::Twist = cdr::decode(&wire).unwrap();
    assert_eq!((t.linear.x, t.linear.y, t.angular.z), (1.5, -2.0, 3.0));
}

#[test]
fn an_image_whose_data_disagrees_with_height_times_step_is_invalid() {
    let wire = cdr::encode_unchecked(&image(4, 4, "rgb8", 47)).unwrap();
    let err = cdr::decode::<sensor_msgs::Image>(&wire).unwrap_err();
    match &err {
        DecodeError::Invalid(v) => {
            assert_eq!((v.type_name, v.field), ("sensor_msgs/msg/Image", "data"));
            assert!(v.reason.contains("47") && v.reason.contains("48"), "{err}");
        }
        other => panic!("expected Invalid, got {other:?}"),
    }
    // The same bytes decode when the caller asks for structure only.
    assert!(cdr::decode_unvalidated::<sensor_msgs::Image>(&wire).is_ok());
}

#[test]
fn an_image_with_an_unknown_encoding_or_short_step_is_invalid() {
    let wire = cdr::encode_unchecked(&image(2, 2, "yuv_weird", 12)).unwrap();
    let err = cdr::decode::<sensor_msgs::Image>(&wire).unwrap_err();
    assert!(err.to_string().contains("unknown encoding"), "{err}");

    let mut img = image(2, 2, "rgb8", 8);
    img.step = 4; // less than 2 px x 3 bytes
    let wire = cdr::encode_unchecked(&img).unwrap();
    let err = cdr::decode::<sensor_msgs::Image>(&wire).unwrap_err();
    assert!(err.to_string().contains("step"), "{err}");
}

#[test]
fn invalid_messages_are_not_encoded() {
    let err = cdr::encode(&image(4, 4, "rgb8", 3)).unwrap_err();
    assert!(err.to_string().contains("sensor_msgs/msg/Image"), "{err}");
}

#[test]
fn a_message_of_another_type_leaves_trailing_bytes() {
    let wire = cdr::encode(&geometry_msgs::Twist::default()).unwrap();
    let err = cdr::decode::<geometry_msgs::Vector3>(&wire).unwrap_err();
    assert!(
        matches!(err, DecodeError::TrailingBytes { extra: 24, .. }),
        "{err:?}"
    );
}

#[test]
fn garbled_strings_and_bools_are_malformed() {
    let h = std_msgs::Header {
        frame_id: "ab".into(),
        ..Default::default()
    };
    let mut wire = cdr::encode(&h).unwrap();
    let n = wire.len();
    wire[n - 3] = 0xff; // invalid UTF-8 inside frame_id
    let err = cdr::decode::<std_msgs::Header>(&wire).unwrap_err();
    assert!(matches!(err, DecodeError::Malformed { .. }), "{err:?}");

    let mut wire = cdr::encode(&sensor_msgs::RegionOfInterest::default()).unwrap();
    *wire.last_mut().unwrap() = 7; // do_rectify is neither 0 nor 1
    let err = cdr::decode::<sensor_msgs::RegionOfInterest>(&wire).unwrap_err();
    assert!(matches!(err, DecodeError::Malformed { .. }), "{err:?}");
}

#[test]
fn a_huge_sequence_length_is_truncated_without_allocating_it() {
    // ProjectileArray: header (stamp 8, frame_id "" = 4 + 1, pad 3), max 4, then the count.
    let mut wire = cdr::encode(&msg::ProjectileArray::default()).unwrap();
    let n = wire.len();
    wire[n - 4..].copy_from_slice(&u32::MAX.to_le_bytes());
    let err = cdr::decode::<msg::ProjectileArray>(&wire).unwrap_err();
    assert!(matches!(err, DecodeError::Truncated { .. }), "{err:?}");
}

#[test]
fn too_many_projectiles_for_max_projectiles_is_invalid() {
    let arr = msg::ProjectileArray {
        max_projectiles: 1,
        projectiles: vec![msg::Projectile::default(); 2],
        ..Default::default()
    };
    let err =
        cdr::decode::<msg::ProjectileArray>(&cdr::encode_unchecked(&arr).unwrap()).unwrap_err();
    assert!(err.to_string().contains("max_projectiles"), "{err}");
}

#[test]
fn a_dynamics_estimate_with_a_ragged_token_matrix_is_invalid() {
    let est = msg::DynamicsEstimate {
        token_count: 4,
        token_dim: 8,
        tokens: vec![0.0; 31],
        token_presence: vec![1.0; 4],
        ..Default::default()
    };
    let err =
        cdr::decode::<msg::DynamicsEstimate>(&cdr::encode_unchecked(&est).unwrap()).unwrap_err();
    assert!(err.to_string().contains("tokens"), "{err}");
}

#[test]
fn nanoseconds_of_a_second_or_more_are_invalid_anywhere_in_a_message() {
    let mut t = geometry_msgs::TwistStamped::default();
    t.header.stamp.nanosec = 1_000_000_000;
    let err = cdr::decode::<geometry_msgs::TwistStamped>(&cdr::encode_unchecked(&t).unwrap())
        .unwrap_err();
    assert!(err.to_string().contains("nanosec"), "{err}");
}

fn decode_any<M: RosMessage>(bytes: &[u8]) -> bool {
    cdr::decode::<M>(bytes).is_ok()
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(256))]

    #[test]
    fn random_bytes_never_panic_the_decoder_of_any_type(body in proptest::collection::vec(any::<u8>(), 0..512)) {
        let mut wire = vec![0x00, 0x01, 0x00, 0x00];
        wire.extend_from_slice(&body);
        for name in ALL_TYPES {
            dispatch_message_type!(*name, decode_any, &wire).unwrap();
            dispatch_message_type!(*name, decode_any, &body).unwrap();
        }
    }

    #[test]
    fn mutated_golden_messages_never_panic(flips in proptest::collection::vec((any::<prop::sample::Index>(), any::<u8>()), 1..8)) {
        for name in ["sensor_msgs__CameraInfo__typical", "visdyn_msgs__ProjectileArray__full",
                     "nav_msgs__Odometry__typical", "visdyn_msgs__EpisodeEvent__typical"] {
            let mut wire = golden(name);
            for (i, b) in &flips {
                let at = i.index(wire.len());
                wire[at] ^= b;
            }
            let type_name = format!("{}/msg/{}", name.split("__").next().unwrap(), name.split("__").nth(1).unwrap());
            dispatch_message_type!(type_name.as_str(), decode_any, &wire).unwrap();
        }
    }

    #[test]
    fn twists_round_trip_bit_exactly(v in proptest::array::uniform6(any::<f64>())) {
        let t = geometry_msgs::Twist {
            linear: geometry_msgs::Vector3 { x: v[0], y: v[1], z: v[2] },
            angular: geometry_msgs::Vector3 { x: v[3], y: v[4], z: v[5] },
        };
        let back: geometry_msgs::Twist = cdr::decode(&cdr::encode(&t).unwrap()).unwrap();
        for (a, b) in [back.linear.x, back.linear.y, back.linear.z, back.angular.x, back.angular.y, back.angular.z].iter().zip(v) {
            prop_assert_eq!(a.to_bits(), b.to_bits());
        }
    }

    #[test]
    fn episode_events_round_trip(event in 0u8..5, seed in any::<u64>(), condition in "\\PC{0,40}", detail in "\\PC{0,80}") {
        let e = msg::EpisodeEvent { event, episode_seed: seed, condition, detail, ..Default::default() };
        let back: msg::EpisodeEvent = cdr::decode(&cdr::encode(&e).unwrap()).unwrap();
        prop_assert_eq!(back, e);
    }
}

#[test]
fn a_dynamics_estimate_whose_predictions_do_not_fit_its_rows_is_invalid() {
    let ok = msg::DynamicsEstimate {
        token_count: 2,
        token_dim: 1,
        tokens: vec![0.0; 2],
        token_presence: vec![1.0; 2],
        horizons_s: vec![0.25, 0.5],
        predicted_positions: vec![0.0; 2 * 3 * 3],
        ..Default::default()
    };
    assert!(ok.validate().is_ok());
    let short = msg::DynamicsEstimate {
        predicted_positions: vec![0.0; 17],
        ..ok.clone()
    };
    let err = short.validate().unwrap_err().to_string();
    assert!(
        err.contains("predicted_positions") && err.contains("= 18"),
        "{err}"
    );
    let unordered = msg::DynamicsEstimate {
        horizons_s: vec![0.5, 0.25],
        ..ok.clone()
    };
    assert!(unordered
        .validate()
        .unwrap_err()
        .to_string()
        .contains("horizons_s"));
    let orphan = msg::DynamicsEstimate {
        horizons_s: vec![],
        ..ok
    };
    assert!(orphan.validate().is_err());
}
