//! The heading-frame rows from messages are the simulator's own, bit for bit:
//! `privileged_rows_in(.., RowFrame::Heading)` on the bridge's message fields
//! of a seeded flight (tests/heading_rows/heading_rows.json, written by its
//! generate.py from the PyBullet world) gives the f32 rows the world computed.

use serde_json::Value;
use visdyn_msgs::geometry_msgs::{Quaternion, Vector3};
use visdyn_msgs::privileged::{privileged_rows_in, RowFrame};
use visdyn_msgs::visdyn_msgs::{Gate, Projectile, ProjectileArray};

fn vec3(v: &Value) -> Vector3 {
    let a: Vec<f64> = serde_json::from_value(v.clone()).unwrap();
    Vector3 {
        x: a[0],
        y: a[1],
        z: a[2],
    }
}

fn f32s(v: &Value) -> Vec<f32> {
    let a: Vec<f64> = serde_json::from_value(v.clone()).unwrap();
    a.into_iter().map(|x| x as f32).collect()
}

#[test]
fn heading_rows_from_messages_match_the_simulator_bit_for_bit() {
    let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("tests/heading_rows/heading_rows.json");
    let data: Value = serde_json::from_str(&std::fs::read_to_string(path).unwrap()).unwrap();
    let p_max = data["p_max"].as_u64().unwrap() as usize;
    let frames = data["frames"].as_array().unwrap();
    assert!(frames.len() > 100);
    let mut with_projectiles = 0;
    for (k, f) in frames.iter().enumerate() {
        let g = &f["gate"];
        let q: Vec<f64> = serde_json::from_value(g["orientation"].clone()).unwrap();
        let gate = Gate {
            pose: visdyn_msgs::geometry_msgs::Pose {
                orientation: Quaternion {
                    x: q[0],
                    y: q[1],
                    z: q[2],
                    w: q[3],
                },
                ..Default::default()
            },
            relative_position: vec3(&g["relative_position"]),
            relative_velocity: vec3(&g["relative_velocity"]),
            relative_yaw: g["relative_yaw"].as_f64().unwrap(),
            distance: g["distance"].as_f64().unwrap(),
            ..Default::default()
        };
        let projectiles = f["projectiles"]
            .as_array()
            .unwrap()
            .iter()
            .map(|p| Projectile {
                relative_position: vec3(&p["relative_position"]),
                relative_velocity: vec3(&p["relative_velocity"]),
                distance: p["distance"].as_f64().unwrap(),
                ..Default::default()
            })
            .collect::<Vec<_>>();
        with_projectiles += usize::from(!projectiles.is_empty());
        let arr = ProjectileArray {
            max_projectiles: p_max as u32,
            projectiles,
            ..Default::default()
        };
        let rows = privileged_rows_in(&arr, &gate, p_max, RowFrame::Heading);
        let (want, mask) = (f32s(&f["rows"]), f32s(&f["mask"]));
        assert_eq!(rows.mask, mask, "frame {k}: mask");
        for (i, (a, b)) in rows.rows.iter().zip(&want).enumerate() {
            assert_eq!(
                a.to_bits(),
                b.to_bits(),
                "frame {k}, value {i}: {a} from the messages, {b} from the simulator"
            );
        }
    }
    assert!(with_projectiles > 10, "the flight has projectiles");
}
