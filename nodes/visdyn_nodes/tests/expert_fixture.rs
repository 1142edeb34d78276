//! The Rust scripted expert against the Python one on a shared fixture of
//! situations (`tests/fixtures/expert_situations.json`, written from
//! `bridge_py/visdyn_bridge/sim/expert.py` by `tests/fixtures/gen_expert_fixture.py`;
//! `bridge_py/tests/test_expert_fixture.py` checks the Python side).
//!
//! The port sees what the ROS topics carry: the target gate, not the whole
//! course. So it must give the Python expert's answer on the truth with only
//! the target gate (`action_target_gate_only`) in every situation, within
//! [`TOLERANCE_MPS`] per axis (float64 both sides; the tolerance covers
//! rounding order, e.g. `hypot`), with the same dodge flag; and the Python
//! expert's full answer (`action`) wherever the fixture says the other gates
//! did not matter (`differs` false). Where they did (a dodge with a second
//! gate within 3 m + its width), the two differ, and only there.

use std::path::Path;

use serde_json::Value;
use visdyn_nodes::expert::{Expert, ExpertConfig, GateView, ProjectileView, Situation};

/// Largest difference per axis allowed between the two experts, m/s.
const TOLERANCE_MPS: f64 = 1e-9;

fn fixture() -> Value {
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/expert_situations.json");
    let text = std::fs::read_to_string(&path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    serde_json::from_str(&text).expect("the fixture is JSON")
}

fn v3(v: &Value) -> [f64; 3] {
    let a = v.as_array().expect("a 3-vector");
    assert_eq!(a.len(), 3);
    [0, 1, 2].map(|i| a[i].as_f64().expect("a number"))
}

fn num(v: &Value, key: &str) -> f64 {
    v[key]
        .as_f64()
        .unwrap_or_else(|| panic!("{key}: not a number"))
}

fn situation(s: &Value) -> Situation {
    let g = &s["gate"];
    Situation {
        drone_position: v3(&s["drone_position"]),
        drone_velocity: v3(&s["drone_velocity"]),
        gate: GateView {
            centre: v3(&g["centre"]),
            yaw: num(g, "yaw"),
            width_m: num(g, "width_m"),
            height_m: num(g, "height_m"),
        },
        projectiles: s["projectiles"]
            .as_array()
            .expect("projectiles")
            .iter()
            .map(|p| ProjectileView {
                position: v3(&p["position"]),
                velocity: v3(&p["velocity"]),
                radius_m: num(p, "radius_m"),
            })
            .collect(),
    }
}

fn max_diff(a: [f64; 3], b: [f64; 3]) -> f64 {
    (0..3).map(|i| (a[i] - b[i]).abs()).fold(0.0, f64::max)
}

fn label(s: &Value) -> String {
    format!("seed {} step {}", s["seed"], s["step"])
}

#[test]
fn the_experts_share_their_constants() {
    let f = fixture();
    let c = &f["config"];
    let d = ExpertConfig::default();
    assert_eq!(d.speed_cap_mps, num(c, "speed_cap_mps"));
    assert_eq!(d.ceiling_m, num(c, "ceiling_m"));
    assert_eq!(d.bar_thickness_m, num(c, "bar_thickness_m"));
    assert_eq!(d.bar_depth_m, num(c, "bar_depth_m"));
    assert_eq!(d.drone_radius_m, num(c, "drone_radius_m"));
    // the port always keeps off the gate's post
    assert_eq!(c["post"], Value::Bool(true));
}

#[test]
fn the_rust_expert_answers_as_the_python_expert_in_every_situation() {
    let f = fixture();
    let situations = f["situations"].as_array().expect("situations");
    let dodges = situations.iter().filter(|s| s["dodging"] == true).count();
    assert!(
        situations.len() >= 200 && dodges >= 50,
        "{} situations, {dodges} dodging",
        situations.len()
    );
    let mut worst = 0.0f64;
    let mut wrong = Vec::new();
    for s in situations {
        let mut e = Expert::new(ExpertConfig::default());
        let got = e.act(&situation(s));
        let want = v3(&s["action_target_gate_only"]);
        let diff = max_diff(got, want);
        worst = worst.max(diff);
        let dodging = s["dodging_target_gate_only"] == true;
        if diff > TOLERANCE_MPS || e.dodging != dodging {
            wrong.push(format!(
                "{}: rust {got:?} (dodging {}), python {want:?} (dodging {dodging}), diff {diff:e}",
                label(s),
                e.dodging
            ));
        }
        if s["differs"] == false {
            // the whole-course answer is the same one
            assert_eq!(v3(&s["action"]), want, "{}", label(s));
            assert_eq!(s["dodging"], s["dodging_target_gate_only"], "{}", label(s));
        }
    }
    assert!(
        wrong.is_empty(),
        "{} of {} situations disagree:\n{}",
        wrong.len(),
        situations.len(),
        wrong.join("\n")
    );
    eprintln!(
        "{} situations ({dodges} dodging): largest difference {worst:e} m/s",
        situations.len()
    );
}

#[test]
fn the_experts_differ_only_in_dodges_next_to_a_second_gate() {
    let f = fixture();
    let situations = f["situations"].as_array().expect("situations");
    let differs: Vec<&Value> = situations.iter().filter(|s| s["differs"] == true).collect();
    assert!(!differs.is_empty(), "the fixture has no such situation");
    for s in differs {
        assert_eq!(s["dodging"], true, "{}: not a dodge", label(s));
        let mut e = Expert::new(ExpertConfig::default());
        let got = e.act(&situation(s));
        assert!(
            max_diff(got, v3(&s["action"])) > TOLERANCE_MPS,
            "{}: marked as differing but the port gives the whole-course answer",
            label(s)
        );
    }
}
