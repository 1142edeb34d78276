//! The learned policy and dynamics module behind the node traits, on
//! checkpoint folders written here from freshly initialized models (the
//! trained ones are loaded the same way).
#![cfg(feature = "learned")]

use std::path::Path;

use tch::Device;
use visdyn_models::{
    Checkpoint, CommandFrame, Dinov2, Dinov2Config, Dynamics, DynamicsConfig, PatchEncoder,
    PatchEncoderConfig, Policy, PolicyConfig, PolicyVariant,
};
use visdyn_msgs::{
    builtin_interfaces::Time, geometry_msgs, msg, sensor_msgs, std_msgs, RosMessage,
};
use visdyn_nodes::dynamics::DynamicsNode;
use visdyn_nodes::learned::{
    check_speed_cap, Frame, LearnedDynamics, LearnedPolicy, LoadError, ObjectSource,
};
use visdyn_nodes::policy::{Policy as _, PolicyError, PolicyNode};

/// A scratch agent folder of this test process (`tempfile`: removed when
/// dropped, so the suite leaves nothing in the temp folder).
fn folder(name: &str) -> tempfile::TempDir {
    tempfile::Builder::new()
        .prefix(&format!("visdyn-learned-{name}-"))
        .tempdir()
        .unwrap()
}

fn write_agent(dir: &Path, variant: PolicyVariant, with_dynamics: bool) {
    write_agent_in(dir, variant, with_dynamics, CommandFrame::World)
}

fn write_agent_in(dir: &Path, variant: PolicyVariant, with_dynamics: bool, frame: CommandFrame) {
    tch::manual_seed(7);
    let pc = PolicyConfig {
        frame,
        ..PolicyConfig::for_variant(variant)
    };
    Checkpoint::<Policy>::new(&pc, Device::Cpu)
        .unwrap()
        .save(&dir.join("policy"))
        .unwrap();
    let enc = Checkpoint::<PatchEncoder>::new(&PatchEncoderConfig::default(), Device::Cpu).unwrap();
    if pc.image_frames() > 0 {
        enc.save(&dir.join("encoder")).unwrap();
    }
    if with_dynamics {
        enc.save(&dir.join("dynamics_encoder")).unwrap();
        Checkpoint::<Dynamics>::new(&DynamicsConfig::default(), Device::Cpu)
            .unwrap()
            .save(&dir.join("dynamics"))
            .unwrap();
    }
}

fn header(sec: i32) -> std_msgs::Header {
    std_msgs::Header {
        stamp: Time { sec, nanosec: 0 },
        frame_id: "camera_link".into(),
    }
}

fn image(sec: i32, size: u32) -> sensor_msgs::Image {
    sensor_msgs::Image {
        header: header(sec),
        height: size,
        width: size,
        encoding: "rgb8".into(),
        step: 3 * size,
        data: (0..size * size * 3)
            .map(|i| ((i * 7 + sec as u32) % 251) as u8)
            .collect(),
        ..Default::default()
    }
}

fn target(sec: i32, vx: f64) -> geometry_msgs::TwistStamped {
    let mut t = geometry_msgs::TwistStamped {
        header: header(sec),
        ..Default::default()
    };
    t.twist.linear.x = vx;
    t
}

fn truth(sec: i32) -> (msg::ProjectileArray, msg::Gate) {
    let mut g = msg::Gate {
        header: header(sec),
        distance: 3.0,
        gate_count: 5,
        ..Default::default()
    };
    g.relative_position = geometry_msgs::Vector3 {
        x: 3.0,
        y: 0.5,
        z: 0.0,
    };
    g.pose.orientation.w = 1.0;
    let p = msg::Projectile {
        relative_position: geometry_msgs::Vector3 {
            x: 2.0,
            y: -1.0,
            z: 0.3,
        },
        relative_velocity: geometry_msgs::Vector3 {
            x: -5.0,
            y: 1.0,
            z: 0.0,
        },
        distance: 2.26,
        ..Default::default()
    };
    let arr = msg::ProjectileArray {
        header: header(sec),
        max_projectiles: 3,
        projectiles: vec![p],
    };
    (arr, g)
}

/// The policy's target for frame 1's image and `rows`, previous action 0 (what a
/// fresh node acts on).
fn act_on_rows(
    policy: &mut LearnedPolicy,
    rows: &visdyn_msgs::privileged::PrivilegedRows,
) -> [f32; 3] {
    policy
        .act_frame(&Frame {
            image: &image(1, 64).data,
            height: 64,
            width: 64,
            privileged: Some((&rows.rows, &rows.mask)),
            predicted: None,
            futures: None,
            prev_action: [0.0; 3],
        })
        .unwrap()
}

#[test]
fn the_privileged_policy_acts_within_the_cap_and_the_same_through_messages_and_arrays() {
    let scratch = folder("privileged");
    let dir = scratch.path().to_path_buf();
    write_agent(&dir, PolicyVariant::Full, false);
    let mut a = LearnedPolicy::load(&dir, ObjectSource::Privileged, None, 0.05).unwrap();
    assert!(a.needs_truth() && !a.needs_dynamics());
    let (arr, gate) = truth(1);
    let img = image(1, 64);
    let rows = visdyn_msgs::privileged::privileged_rows(&arr, &gate, 3);
    let direct = a
        .act_frame(&Frame {
            image: &img.data,
            height: 64,
            width: 64,
            privileged: Some((&rows.rows, &rows.mask)),
            predicted: None,
            futures: None,
            prev_action: [0.1, 0.0, 0.0],
        })
        .unwrap();
    assert!(
        direct.iter().all(|v| v.abs() <= 0.05),
        "{direct:?} clamped to the cap"
    );
    let mut node = PolicyNode::new(a, 0.5);
    node.on_projectiles(arr);
    node.on_gate(gate);
    node.on_image(img, 0.0);
    // the node's previous action starts at 0, so act once more on arrays with 0
    let t = node.poll(0.0).unwrap().unwrap();
    let mut b = LearnedPolicy::load(&dir, ObjectSource::Privileged, None, 0.05).unwrap();
    let (arr, gate) = truth(1);
    let rows = visdyn_msgs::privileged::privileged_rows(&arr, &gate, 3);
    let again = act_on_rows(&mut b, &rows);
    assert_eq!(
        [t.twist.linear.x, t.twist.linear.y, t.twist.linear.z],
        again.map(f64::from),
        "the node runs exactly the array path"
    );
}

#[test]
fn a_policy_flies_with_the_speed_cap_its_checkpoint_carries() {
    let scratch = folder("speedcap");
    let dir = scratch.path().to_path_buf();
    tch::manual_seed(7);
    let pc = PolicyConfig {
        speed_cap_mps: 0.05, // trained with a tiny cap, so the clamp shows
        ..PolicyConfig::for_variant(PolicyVariant::Full)
    };
    Checkpoint::<Policy>::new(&pc, Device::Cpu)
        .unwrap()
        .save(&dir.join("policy"))
        .unwrap();
    Checkpoint::<PatchEncoder>::new(&PatchEncoderConfig::default(), Device::Cpu)
        .unwrap()
        .save(&dir.join("encoder"))
        .unwrap();
    let json = std::fs::read_to_string(dir.join("policy.json")).unwrap();
    assert!(json.contains("\"speed_cap_mps\": 0.05"), "{json}");
    let mut a = LearnedPolicy::load_trained(&dir, ObjectSource::Privileged, None).unwrap();
    assert_eq!(
        (a.trained_speed_cap_mps(), a.speed_cap_mps()),
        (0.05, 0.05f32 as f64)
    );
    let (arr, gate) = truth(1);
    let v = act_on_rows(
        &mut a,
        &visdyn_msgs::privileged::privileged_rows(&arr, &gate, 3),
    );
    assert!(v.iter().all(|x| x.abs() <= 0.05), "{v:?}");
    assert!(v.iter().any(|x| x.abs() == 0.05), "{v:?}: the clamp bites");
    // policy_node's parameter may repeat the trained cap, not change it
    check_speed_cap(a.trained_speed_cap_mps(), a.trained_speed_cap_mps()).unwrap();
    let err = check_speed_cap(3.0, a.trained_speed_cap_mps()).unwrap_err();
    assert!(
        err.contains("3 m/s") && err.contains("trained with 0.05 m/s"),
        "{err}"
    );
    assert!(check_speed_cap(f64::NAN, 3.0).is_err());
}

#[test]
fn checkpoints_older_than_the_speed_cap_field_load_with_the_cap_they_were_trained_with() {
    // the shipped privileged policy as a trainer before the field wrote it:
    // the same weights, its policy.json without config.speed_cap_mps
    let shipped = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../models/shipped/privileged");
    let dir = folder("before_speed_cap");
    for f in ["policy.safetensors", "encoder.json", "encoder.safetensors"] {
        std::fs::copy(shipped.join(f), dir.path().join(f)).unwrap();
    }
    let mut json: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(shipped.join("policy.json")).unwrap())
            .unwrap();
    let config = json["config"].as_object_mut().unwrap();
    assert_eq!(config.remove("speed_cap_mps"), Some(serde_json::json!(3.0)));
    std::fs::write(dir.path().join("policy.json"), json.to_string()).unwrap();
    let a = LearnedPolicy::load_trained(dir.path(), ObjectSource::Privileged, None).unwrap();
    assert_eq!(
        a.trained_speed_cap_mps(),
        visdyn_models::SPEED_CAP_BEFORE_FIELD_MPS
    );
    assert_eq!(a.speed_cap_mps(), 3.0);
}

#[test]
fn a_heading_frame_policy_takes_heading_rows_from_the_messages_and_says_its_frame() {
    let scratch = folder("heading");
    let dir = scratch.path().to_path_buf();
    write_agent_in(&dir, PolicyVariant::Full, false, CommandFrame::Heading);
    let a = LearnedPolicy::load(&dir, ObjectSource::Privileged, None, 3.0).unwrap();
    assert_eq!(a.frame(), CommandFrame::Heading);
    let (arr, mut gate) = truth(1);
    gate.relative_yaw = 0.7; // a drone yaw other than the gate's
    let rows = visdyn_msgs::privileged::privileged_rows_in(
        &arr,
        &gate,
        3,
        visdyn_msgs::privileged::RowFrame::Heading,
    );
    assert_ne!(
        rows,
        visdyn_msgs::privileged::privileged_rows(&arr, &gate, 3)
    );
    let mut b = LearnedPolicy::load(&dir, ObjectSource::Privileged, None, 3.0).unwrap();
    let direct = act_on_rows(&mut b, &rows);
    let mut node = PolicyNode::new(a, 0.5);
    node.on_projectiles(arr);
    node.on_gate(gate);
    node.on_image(image(1, 64), 0.0);
    let t = node.poll(0.0).unwrap().unwrap();
    assert_eq!(t.header.frame_id, "heading");
    assert_eq!(
        [t.twist.linear.x, t.twist.linear.y, t.twist.linear.z],
        direct.map(f64::from),
        "the node rotates the message rows into the heading frame"
    );
    // a world-frame agent still says world
    let w_scratch = folder("heading-world");
    let w = w_scratch.path().to_path_buf();
    write_agent(&w, PolicyVariant::Full, false);
    let a = LearnedPolicy::load(&w, ObjectSource::Privileged, None, 3.0).unwrap();
    assert_eq!(visdyn_nodes::policy::Policy::frame(&a), "world");
}

#[test]
fn a_wrong_image_size_or_encoding_is_a_clear_error_not_a_panic() {
    let scratch = folder("badimage");
    let dir = scratch.path().to_path_buf();
    write_agent(&dir, PolicyVariant::Full, false);
    let a = LearnedPolicy::load(&dir, ObjectSource::Privileged, None, 3.0).unwrap();
    let mut node = PolicyNode::new(a, 0.5);
    let (arr, gate) = truth(2);
    node.on_projectiles(arr);
    node.on_gate(gate);
    node.on_image(image(2, 32), 0.0);
    let err = node.poll(0.0).unwrap().unwrap_err();
    assert!(
        matches!(&err, PolicyError::Model { message, .. } if message.contains("32x32") && message.contains("64x64")),
        "{err}"
    );
    let mut bgr = image(3, 64);
    bgr.encoding = "bgr8".into();
    let (arr, gate) = truth(3);
    node.on_projectiles(arr);
    node.on_gate(gate);
    node.on_image(bgr, 0.0);
    let err = node.poll(0.0).unwrap().unwrap_err();
    assert!(err.to_string().contains("bgr8"), "{err}");
}

#[test]
fn a_missing_or_mismatched_file_names_itself() {
    let scratch = folder("missing");
    let dir = scratch.path().to_path_buf();
    write_agent(&dir, PolicyVariant::Full, false);
    std::fs::remove_file(dir.join("encoder.safetensors")).unwrap();
    let err = LearnedPolicy::load(&dir, ObjectSource::Privileged, None, 3.0)
        .err()
        .unwrap();
    assert!(
        matches!(&err, LoadError::Missing { file, .. } if file == "encoder.safetensors"),
        "{err}"
    );
    let err = LearnedDynamics::load(&dir, None).err().unwrap();
    assert!(err.to_string().contains("dynamics.safetensors"), "{err}");
    let b1_scratch = folder("b1");
    let b1 = b1_scratch.path().to_path_buf();
    write_agent(&b1, PolicyVariant::B1CurrentImage, false);
    let err = LearnedPolicy::load(&b1, ObjectSource::Predicted, None, 3.0)
        .err()
        .unwrap();
    assert!(
        err.to_string().contains("cannot fly on predictions"),
        "{err}"
    );
    // a corrupt weights file is an error naming it
    let bad_scratch = folder("corrupt");
    let bad = bad_scratch.path().to_path_buf();
    write_agent(&bad, PolicyVariant::Full, false);
    std::fs::write(bad.join("policy.safetensors"), b"not a safetensors file").unwrap();
    let err = LearnedPolicy::load(&bad, ObjectSource::Privileged, None, 3.0)
        .err()
        .unwrap();
    assert!(err.to_string().contains("policy.safetensors"), "{err}");
}

/// A small ViT in DINOv2's architecture at 64 px: patch 8 (an 8 x 8 grid), or 16 (4 x 4).
fn vit(patch_size: i64) -> Dinov2Config {
    Dinov2Config {
        hidden_size: 32,
        num_hidden_layers: 1,
        num_attention_heads: 2,
        mlp_ratio: 2,
        patch_size,
        pretrained_image_size: 64,
        image_size: 64,
        layer_norm_eps: 1e-6,
        token_pool: 1,
    }
}

#[test]
fn an_agent_on_a_frozen_vit_loads_from_its_folder_and_a_patch_grid_mismatch_is_refused() {
    tch::manual_seed(3);
    let scratch = folder("vit");
    let dir = scratch.path().to_path_buf();
    let pc = PolicyConfig {
        image_dim: 32,
        image_grid: Some([8, 8]),
        ..PolicyConfig::for_variant(PolicyVariant::Full)
    };
    Checkpoint::<Policy>::new(&pc, Device::Cpu)
        .unwrap()
        .save(&dir.join("policy"))
        .unwrap();
    // the encoder.json of a dinov2 checkpoint: the folder flies on its own
    Checkpoint::<Dinov2>::new(&vit(8), Device::Cpu)
        .unwrap()
        .save(&dir.join("encoder"))
        .unwrap();
    let mut p = LearnedPolicy::load(&dir, ObjectSource::Privileged, None, 3.0).unwrap();
    let (rows, mask) = (vec![0.0f32; 36], vec![0.0f32, 0.0, 0.0, 1.0]);
    let img = vec![128u8; 64 * 64 * 3];
    let a = p
        .act_frame(&Frame {
            image: &img,
            height: 64,
            width: 64,
            privileged: Some((&rows, &mask)),
            predicted: None,
            futures: None,
            prev_action: [0.0; 3],
        })
        .unwrap();
    assert!(a.iter().all(|v| v.is_finite() && v.abs() <= 3.0), "{a:?}");

    // the same width on another grid (patch 16: 4 x 4 tokens): refused, both shapes named
    Checkpoint::<Dinov2>::new(&vit(16), Device::Cpu)
        .unwrap()
        .save(&dir.join("encoder"))
        .unwrap();
    let err = LearnedPolicy::load(&dir, ObjectSource::Privileged, None, 3.0)
        .err()
        .unwrap()
        .to_string();
    assert!(err.contains("4x4") && err.contains("8x8"), "{err}");
    // and for the dynamics module
    let dc = DynamicsConfig {
        image_dim: 32,
        image_grid: Some([8, 8]),
        ..DynamicsConfig::default()
    };
    Checkpoint::<Dynamics>::new(&dc, Device::Cpu)
        .unwrap()
        .save(&dir.join("dynamics"))
        .unwrap();
    Checkpoint::<Dinov2>::new(&vit(16), Device::Cpu)
        .unwrap()
        .save(&dir.join("dynamics_encoder"))
        .unwrap();
    let err = LearnedDynamics::load(&dir, None).err().unwrap().to_string();
    assert!(err.contains("4x4") && err.contains("8x8"), "{err}");
    Checkpoint::<Dinov2>::new(&vit(8), Device::Cpu)
        .unwrap()
        .save(&dir.join("dynamics_encoder"))
        .unwrap();
    assert!(LearnedDynamics::load(&dir, None).is_ok());
}

#[test]
fn the_b2_history_starts_with_the_first_frame_and_a_reset_forgets_it() {
    let scratch = folder("b2");
    let dir = scratch.path().to_path_buf();
    write_agent(&dir, PolicyVariant::B2ImageHistory, false);
    let mut a = LearnedPolicy::load(&dir, ObjectSource::Privileged, None, 3.0).unwrap();
    assert!(!a.needs_truth(), "B2 takes no privileged input");
    let act = |a: &mut LearnedPolicy, sec: i32| {
        a.act_frame(&Frame {
            image: &image(sec, 64).data,
            height: 64,
            width: 64,
            privileged: None,
            predicted: None,
            futures: None,
            prev_action: [0.0; 3],
        })
        .unwrap()
    };
    let first = act(&mut a, 1);
    let second = act(&mut a, 2);
    a.reset_history();
    assert_eq!(
        act(&mut a, 1),
        first,
        "after a reset the history starts over"
    );
    assert_ne!(
        act(&mut a, 2),
        act(&mut a, 2),
        "the history moves with every frame"
    );
    let _ = second;
}

#[test]
fn the_vision_only_policy_flies_on_the_dynamics_modules_estimate_of_the_same_frame() {
    let scratch = folder("vision");
    let dir = scratch.path().to_path_buf();
    write_agent(&dir, PolicyVariant::Full, true);
    let dynamics = LearnedDynamics::load(&dir, None).unwrap();
    assert_eq!(dynamics.history_frames(), 4);
    let mut dnode = DynamicsNode::new(dynamics, 4, 0.5);
    let policy = LearnedPolicy::load(&dir, ObjectSource::Predicted, None, 3.0).unwrap();
    assert!(!policy.needs_truth() && policy.needs_dynamics());
    let mut pnode = PolicyNode::new(policy, 0.5);
    for sec in 1..=6 {
        dnode.on_image(image(sec, 64), 0.0);
        pnode.on_image(image(sec, 64), 0.0);
        assert!(
            pnode.poll(0.0).is_none(),
            "waits for the estimate of frame {sec}"
        );
        let est = dnode.poll(0.0).unwrap().unwrap();
        est.validate().unwrap();
        assert_eq!((est.token_count, est.token_dim), (4, 64));
        assert_eq!(est.window_length as i32, sec.min(4));
        assert_eq!(
            *est.token_presence.last().unwrap(),
            1.0,
            "the gate is always there"
        );
        assert!(est.token_presence.iter().all(|p| (0.0..=1.0).contains(p)));
        pnode.on_dynamics(est);
        let t = pnode.poll(0.0).unwrap().unwrap();
        assert_eq!(t.header.stamp.sec, sec);
        dnode.on_action(&t);
    }
}

#[test]
fn the_dynamics_module_gives_the_same_estimate_with_cached_and_fresh_tokens() {
    let scratch = folder("cache");
    let dir = scratch.path().to_path_buf();
    write_agent(&dir, PolicyVariant::Full, true);
    let mut cached = DynamicsNode::new(LearnedDynamics::load(&dir, None).unwrap(), 4, 0.5);
    let mut last = None;
    for sec in 1..=6 {
        cached.on_image(image(sec, 64), 0.0);
        last = Some(cached.poll(0.0).unwrap().unwrap());
        cached.on_action(&target(sec, 0.1 * f64::from(sec)));
    }
    // a fresh module that sees only the last 4 frames
    let mut fresh = DynamicsNode::new(LearnedDynamics::load(&dir, None).unwrap(), 4, 0.5);
    let mut f = None;
    for sec in 3..=6 {
        if sec > 3 {
            fresh.on_action(&target(sec - 1, 0.1 * f64::from(sec - 1)));
        } else {
            fresh.on_action(&target(2, 0.2));
        }
        fresh.on_image(image(sec, 64), 0.0);
        f = fresh.poll(0.0).map(|r| r.unwrap());
    }
    let f = f.unwrap();
    let c = last.unwrap();
    assert_eq!(c.tokens, f.tokens);
    assert_eq!(c.token_presence, f.token_presence);
}

#[test]
fn anticipation_heads_beside_the_module_are_published_and_a_mismatched_pair_is_refused() {
    use visdyn_models::{Anticipation, AnticipationConfig};
    let scratch = folder("anticipation");
    let dir = scratch.path().to_path_buf();
    write_agent(&dir, PolicyVariant::Full, true);
    let d = DynamicsConfig::default();
    let head = |d_model: i64| {
        Checkpoint::<Anticipation>::new(
            &AnticipationConfig {
                horizons_s: vec![0.25, 0.5],
                d_model,
                action_dim: d.action_dim,
                p_max: d.p_max,
                hidden: 8,
            },
            Device::Cpu,
        )
        .unwrap()
    };
    head(d.d_model).save(&dir.join("anticipation")).unwrap();
    let mut m = LearnedDynamics::load(&dir, None).unwrap();
    assert_eq!(m.horizons_s(), vec![0.25, 0.5]);
    let mut node = DynamicsNode::new(m, 4, 0.0);
    node.on_image(image(1, 64), 0.0);
    let est = node.poll(0.0).unwrap().unwrap();
    assert_eq!(est.horizons_s, vec![0.25, 0.5]);
    let rows = (d.p_max + 1) as usize;
    assert_eq!(est.predicted_positions.len(), rows * 3 * 3);
    assert!(est.validate().is_ok());
    // without the heads: the same estimate, no predictions
    std::fs::remove_file(dir.join("anticipation.json")).unwrap();
    m = LearnedDynamics::load(&dir, None).unwrap();
    assert!(m.horizons_s().is_empty());
    // heads made for another module are refused at load, naming both
    head(d.d_model / 2).save(&dir.join("anticipation")).unwrap();
    let err = LearnedDynamics::load(&dir, None).err().unwrap().to_string();
    assert!(err.contains("anticipation heads read d_model 32"), "{err}");
}

#[test]
fn a_policy_with_future_tokens_flies_on_the_heads_predictions_and_names_what_it_misses() {
    use visdyn_models::{Anticipation, AnticipationConfig};
    use visdyn_nodes::learned::futures_for;
    let scratch = folder("futures");
    let dir = scratch.path().to_path_buf();
    write_agent(&dir, PolicyVariant::Full, true);
    // the same agent's policy with future tokens at 0.25 / 0.5 s
    tch::manual_seed(7);
    let pc = PolicyConfig {
        future_horizons_s: vec![0.25, 0.5],
        ..PolicyConfig::for_variant(PolicyVariant::Full)
    };
    Checkpoint::<Policy>::new(&pc, Device::Cpu)
        .unwrap()
        .save(&dir.join("policy"))
        .unwrap();
    let d = DynamicsConfig::default();
    let heads = |horizons_s: Vec<f64>| {
        Checkpoint::<Anticipation>::new(
            &AnticipationConfig {
                horizons_s,
                d_model: d.d_model,
                action_dim: d.action_dim,
                p_max: d.p_max,
                hidden: 8,
            },
            Device::Cpu,
        )
        .unwrap()
        .save(&dir.join("anticipation"))
        .unwrap()
    };
    heads(vec![0.25, 0.5]);
    let policy = LearnedPolicy::load(&dir, ObjectSource::Predicted, None, 3.0).unwrap();
    assert!(policy.needs_futures());
    assert_eq!(policy.future_horizons_s(), &[0.25, 0.5]);
    let mut dnode = DynamicsNode::new(LearnedDynamics::load(&dir, None).unwrap(), 4, 0.5);
    let mut pnode = PolicyNode::new(policy, 0.5);
    let mut targets = Vec::new();
    for sec in 1..=3 {
        dnode.on_image(image(sec, 64), 0.0);
        pnode.on_image(image(sec, 64), 0.0);
        let est = dnode.poll(0.0).unwrap().unwrap();
        let mut moved = est.clone();
        pnode.on_dynamics(est);
        let t = pnode.poll(0.0).unwrap().unwrap();
        targets.push(t.twist.linear.x);
        dnode.on_action(&t);
        // the futures are read: the same estimate with its predictions moved acts otherwise
        for v in &mut moved.predicted_positions {
            *v += 2.0;
        }
        let mut other = PolicyNode::new(
            LearnedPolicy::load(&dir, ObjectSource::Predicted, None, 3.0).unwrap(),
            0.5,
        );
        other.on_image(image(sec, 64), 0.0);
        other.on_dynamics(moved);
        let o = other.poll(0.0).unwrap().unwrap();
        if sec == 1 {
            assert!(
                (o.twist.linear.x - t.twist.linear.x).abs()
                    + (o.twist.linear.y - t.twist.linear.y).abs()
                    > 1e-6,
                "future tokens ignored"
            );
        }
    }
    assert!(targets.iter().all(|v| v.is_finite()));

    // without heads the estimate carries no predictions: refused, naming them
    std::fs::remove_file(dir.join("anticipation.json")).unwrap();
    let mut dnode = DynamicsNode::new(LearnedDynamics::load(&dir, None).unwrap(), 4, 0.5);
    let mut policy = LearnedPolicy::load(&dir, ObjectSource::Predicted, None, 3.0).unwrap();
    dnode.on_image(image(1, 64), 0.0);
    let est = dnode.poll(0.0).unwrap().unwrap();
    let err = policy
        .act_frame(&Frame {
            image: &image(1, 64).data,
            height: 64,
            width: 64,
            privileged: None,
            predicted: Some((&est.tokens, &est.token_presence)),
            futures: None,
            prev_action: [0.0; 3],
        })
        .unwrap_err();
    assert!(
        err.contains("future tokens at [0.25, 0.5]") && err.contains("anticipation"),
        "{err}"
    );
    // heads of other horizons, and positions of the wrong size, are refused
    let e = futures_for(&[0.25, 0.5], &[0.25, 1.0], &[0.0; 36], 4).unwrap_err();
    assert!(
        e.contains("[0.25, 0.5]") && e.contains("[0.25, 1.0]"),
        "{e}"
    );
    let e = futures_for(&[0.25, 0.5], &[0.25, 0.5], &[0.0; 35], 4).unwrap_err();
    assert!(e.contains("expected 4 rows"), "{e}");
    let e = futures_for(&[0.25, 0.5], &[0.25, 0.5], &[f32::NAN; 36], 4).unwrap_err();
    assert!(e.contains("not finite"), "{e}");
    // the layout: the present position dropped, the horizons kept
    let pos: Vec<f32> = (0..36).map(|i| i as f32).collect();
    let f = futures_for(&[0.25, 0.5], &[0.25, 0.5], &pos, 4).unwrap();
    assert_eq!(&f[..6], &[3., 4., 5., 6., 7., 8.]);
    assert_eq!(f.len(), 24);
}
