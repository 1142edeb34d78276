//! Helpers shared by the integration tests.
#![allow(dead_code)]

use std::collections::{BTreeMap, HashMap};
use std::path::{Path, PathBuf};

use tch::Tensor;
use visdyn_models::checkpoint::read_tensors;
use visdyn_models::{Dinov2, Dynamics, ObjectTokens, Policy, PolicyInput};

/// Float32 parity tolerance (absolute), as in models/parity/gen_parity.py.
pub const TOLERANCE: f64 = 1e-4;

pub fn fixtures() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("tests")
        .join("fixtures")
}

pub fn fixture(name: &str) -> PathBuf {
    fixtures().join(name)
}

/// One io case: named inputs and expected outputs.
#[derive(Debug, Default)]
pub struct Case {
    pub inputs: HashMap<String, Tensor>,
    pub outputs: HashMap<String, Tensor>,
}

impl Case {
    pub fn input(&self, name: &str) -> &Tensor {
        self.inputs
            .get(name)
            .unwrap_or_else(|| panic!("io case has no input `{name}`"))
    }
}

/// `NAME_io.safetensors`: tensors `CASE/in/NAME` and `CASE/out/NAME`.
pub fn read_cases(path: &Path) -> BTreeMap<String, Case> {
    let mut cases: BTreeMap<String, Case> = BTreeMap::new();
    for (key, t) in read_tensors(path).expect("io file readable") {
        let mut parts = key.splitn(3, '/');
        let (case, io, name) = (
            parts.next().unwrap(),
            parts.next().unwrap(),
            parts.next().unwrap(),
        );
        let c = cases.entry(case.to_string()).or_default();
        match io {
            "in" => c.inputs.insert(name.to_string(), t),
            "out" => c.outputs.insert(name.to_string(), t),
            other => panic!("bad io key {key} ({other})"),
        };
    }
    assert!(!cases.is_empty(), "{} holds no cases", path.display());
    cases
}

pub fn max_abs_diff(a: &Tensor, b: &Tensor) -> f64 {
    assert_eq!(a.size(), b.size(), "shapes differ");
    if a.numel() == 0 {
        return 0.0;
    }
    (a.to_kind(tch::Kind::Double) - b.to_kind(tch::Kind::Double))
        .abs()
        .max()
        .double_value(&[])
}

/// Asserts every expected output is matched by `got` within [`TOLERANCE`]; returns the
/// number of tensors compared.
pub fn assert_outputs(label: &str, case: &Case, got: &HashMap<String, Tensor>) -> usize {
    assert!(!case.outputs.is_empty(), "{label}: no expected outputs");
    for (name, want) in &case.outputs {
        let have = got
            .get(name)
            .unwrap_or_else(|| panic!("{label}: no output `{name}`"));
        let d = max_abs_diff(have, want);
        assert!(
            d <= TOLERANCE,
            "{label}/{name}: max |rust - pytorch| = {d:e} > {TOLERANCE:e}"
        );
    }
    case.outputs.len()
}

/// Writes cases in the io format (for Python to check Rust's outputs).
pub type NamedTensors = Vec<(String, Tensor)>;

pub fn write_cases(path: &Path, cases: &[(String, NamedTensors, NamedTensors)]) {
    let mut named: Vec<(String, Tensor)> = Vec::new();
    for (case, ins, outs) in cases {
        for (n, t) in ins {
            named.push((format!("{case}/in/{n}"), t.contiguous()));
        }
        for (n, t) in outs {
            named.push((format!("{case}/out/{n}"), t.contiguous()));
        }
    }
    Tensor::write_safetensors(&named, path).expect("write io file");
}

/// The project's Python (the venv that also provides libtorch).
pub fn python() -> PathBuf {
    if let Some(venv) = std::env::var_os("VIRTUAL_ENV") {
        let p = Path::new(&venv).join("bin").join("python");
        if p.exists() {
            return p;
        }
    }
    let p = Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("..")
        .join(".venv")
        .join("bin")
        .join("python");
    assert!(
        p.exists(),
        "the project venv is missing ({}); run scripts/setup.sh",
        p.display()
    );
    p
}

pub fn gen_parity() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("parity")
        .join("gen_parity.py")
}

pub fn outputs(pairs: Vec<(&str, Tensor)>) -> HashMap<String, Tensor> {
    pairs.into_iter().map(|(k, v)| (k.to_string(), v)).collect()
}

/// Runs a policy io case (privileged features, predicted tokens or neither).
pub fn run_policy(policy: &Policy, case: &Case) -> HashMap<String, Tensor> {
    let objects = match (case.inputs.get("features"), case.inputs.get("tokens")) {
        (Some(features), _) => Some(ObjectTokens::Privileged {
            features,
            mask: case.input("mask"),
        }),
        (None, Some(tokens)) => Some(ObjectTokens::Predicted {
            tokens,
            mask: case.input("mask"),
        }),
        (None, None) => None,
    };
    let input = PolicyInput {
        prev_action: case.input("prev_action"),
        image_tokens: case.inputs.get("image_tokens"),
        objects,
        futures: None,
    };
    let out = policy.forward(&input).unwrap();
    outputs(vec![
        ("mean", out.mean),
        ("log_std", out.log_std),
        ("value", out.value),
    ])
}

/// Runs a dynamics io case, with both losses when it has targets.
pub fn run_dynamics(model: &Dynamics, case: &Case) -> HashMap<String, Tensor> {
    let out = model
        .forward(
            case.input("image_tokens"),
            case.input("actions"),
            case.inputs.get("history_mask"),
        )
        .unwrap();
    let mut got = HashMap::new();
    if let (Some(tt), Some(tm)) = (
        case.inputs.get("target_tokens"),
        case.inputs.get("target_mask"),
    ) {
        for ordering in [
            visdyn_models::Ordering::Canonical,
            visdyn_models::Ordering::Matched,
        ] {
            let config = visdyn_models::DynamicsConfig {
                ordering,
                ..model.config().clone()
            };
            let loss = visdyn_models::dynamics::dynamics_loss(&config, None, &out, tt, tm);
            let key = match ordering {
                visdyn_models::Ordering::Canonical => "loss_canonical",
                visdyn_models::Ordering::Matched => "loss_matched",
            };
            got.insert(key.to_string(), loss.reshape([1]));
        }
        // the model's own loss uses its configured ordering (matched)
        let own = model.loss(&out, tt, tm).unwrap();
        assert!((own.double_value(&[]) - got["loss_matched"].double_value(&[0])).abs() < 1e-6);
    }
    got.insert("tokens".into(), out.tokens);
    got.insert("presence_logits".into(), out.presence_logits);
    got.insert("mask".into(), out.mask);
    got
}

/// Runs a DINOv2 io case (pixel_values and/or images).
pub fn run_dinov2(model: &Dinov2, case: &Case) -> HashMap<String, Tensor> {
    let mut got = HashMap::new();
    if let Some(px) = case.inputs.get("pixel_values") {
        got.insert(
            "last_hidden_state".into(),
            model.forward_pixels(px).unwrap(),
        );
    }
    if let Some(images) = case.inputs.get("images") {
        got.insert("patch_tokens".into(), model.patch_tokens(images).unwrap());
    }
    got
}
