//! The properties the dynamics loss design rests on (docs/models.md): the policy does
//! not depend on the order of the projectile tokens; the matched loss does not depend
//! on the order of the target slots (the canonical one does); masks remove absent
//! projectiles from the policy's attention.

use tch::{Device, Kind, Tensor};
use visdyn_models::dynamics::{dynamics_loss, permutation_matrices};
use visdyn_models::{
    Checkpoint, Dynamics, DynamicsConfig, DynamicsOutput, ObjectTokens, Ordering, Policy,
    PolicyConfig, PolicyInput,
};

const F32: (Kind, Device) = (Kind::Float, Device::Cpu);

/// Reorders the projectile rows 0..3 of `(batch, 4, ...)` by `order`, keeping the gate.
fn reorder(t: &Tensor, order: [i64; 3]) -> Tensor {
    let idx = Tensor::from_slice(&[order[0], order[1], order[2], 3]);
    t.index_select(1, &idx)
}

/// A fresh module's prediction for 3 random windows, random target tokens, and a
/// mask with 3, 2 and 0 projectiles present (the gate always).
fn random_prediction(config: &DynamicsConfig) -> (DynamicsOutput, Tensor, Tensor) {
    let d = Checkpoint::<Dynamics>::new(config, Device::Cpu).unwrap();
    let out = d
        .model
        .forward(
            &Tensor::randn([3, 4, 16, 64], F32),
            &Tensor::randn([3, 4, 3], F32),
            None,
        )
        .unwrap();
    let targets = Tensor::randn([3, 4, 64], F32);
    let mask = Tensor::from_slice(&[1f32, 1., 1., 1., 1., 0., 1., 1., 0., 0., 0., 1.]).view([3, 4]);
    (out, targets, mask)
}

fn max_diff(a: &Tensor, b: &Tensor) -> f64 {
    (a - b).abs().max().double_value(&[])
}

#[test]
fn permutation_matrices_enumerate_every_assignment_once() {
    let m = permutation_matrices(3);
    assert_eq!(m.size(), vec![6, 3, 3]);
    // each is a permutation matrix
    assert_eq!(
        m.sum_dim_intlist(2, false, Kind::Float),
        Tensor::ones([6, 3], F32)
    );
    assert_eq!(
        m.sum_dim_intlist(1, false, Kind::Float),
        Tensor::ones([6, 3], F32)
    );
    // all distinct
    let flat = m.view([6, 9]);
    for i in 0..6 {
        for j in (i + 1)..6 {
            assert!(max_diff(&flat.get(i), &flat.get(j)) > 0.0, "{i} == {j}");
        }
    }
    assert_eq!(permutation_matrices(1).size(), vec![1, 1, 1]);
}

#[test]
fn the_policy_output_does_not_depend_on_the_order_of_projectile_tokens() {
    tch::manual_seed(3);
    let ck = Checkpoint::<Policy>::new(&PolicyConfig::default(), Device::Cpu).unwrap();
    let features = Tensor::randn([2, 4, 9], F32);
    let mask = Tensor::from_slice(&[1f32, 1., 0., 1., 1., 1., 1., 1.]).view([2, 4]);
    let features = &features * mask.unsqueeze(2);
    let img = Tensor::randn([2, 1, 64, 64], F32);
    let pa = Tensor::randn([2, 3], F32);
    let run = |f: &Tensor, m: &Tensor| {
        let out = ck
            .model
            .forward(&PolicyInput {
                prev_action: &pa,
                image_tokens: Some(&img),
                objects: Some(ObjectTokens::Privileged {
                    features: f,
                    mask: m,
                }),
                futures: None,
            })
            .unwrap();
        Tensor::cat(&[out.mean, out.value.unsqueeze(1)], 1)
    };
    let base = run(&features, &mask);
    let swapped = run(&reorder(&features, [2, 0, 1]), &reorder(&mask, [2, 0, 1]));
    assert!(
        max_diff(&base, &swapped) < 1e-5,
        "{}",
        max_diff(&base, &swapped)
    );
    // an absent projectile's features do not matter
    let noisy = features.copy();
    noisy.get(0).get(2).copy_(&Tensor::full([9], 50.0, F32));
    assert!(max_diff(&base, &run(&noisy, &mask)) < 1e-5);
    // but a present one's do
    noisy.get(0).get(0).copy_(&Tensor::full([9], 50.0, F32));
    assert!(max_diff(&base, &run(&noisy, &mask)) > 1e-3);
}

#[test]
fn the_matched_loss_ignores_the_order_of_target_slots_and_the_canonical_does_not() {
    tch::manual_seed(4);
    let config = DynamicsConfig::default();
    let (out, targets, mask) = random_prediction(&config);
    let loss = |ordering, t: &Tensor, m: &Tensor| {
        let c = DynamicsConfig {
            ordering,
            ..config.clone()
        };
        dynamics_loss(&c, None, &out, t, m).double_value(&[])
    };
    let order = [1, 2, 0];
    let (t2, m2) = (reorder(&targets, order), reorder(&mask, order));
    let matched = loss(Ordering::Matched, &targets, &mask);
    assert!((matched - loss(Ordering::Matched, &t2, &m2)).abs() < 1e-5);
    let canonical = loss(Ordering::Canonical, &targets, &mask);
    assert!((canonical - loss(Ordering::Canonical, &t2, &m2)).abs() > 1e-4);
    assert!(matched <= canonical + 1e-7);
    // a perfect prediction in another order costs nothing for the token terms
    let perfect = DynamicsOutput {
        tokens: reorder(&targets, order),
        presence_logits: (reorder(&mask, order).narrow(1, 0, 3) - 0.5) * 200.0,
        mask: reorder(&mask, order),
        queries: Tensor::zeros([2, 4, 8], (Kind::Float, Device::Cpu)),
    };
    let c = DynamicsConfig {
        ordering: Ordering::Matched,
        ..config
    };
    let l = dynamics_loss(&c, None, &perfect, &targets, &mask).double_value(&[]);
    assert!(l < 1e-6, "{l}");
}

#[test]
fn the_loss_backpropagates_into_the_dynamics_module() {
    tch::manual_seed(5);
    let d = Checkpoint::<Dynamics>::new(&DynamicsConfig::default(), Device::Cpu).unwrap();
    let out = d
        .model
        .forward(
            &Tensor::randn([2, 4, 8, 64], F32),
            &Tensor::randn([2, 4, 3], F32),
            None,
        )
        .unwrap();
    let loss = d
        .model
        .loss(
            &out,
            &Tensor::randn([2, 4, 64], F32),
            &Tensor::ones([2, 4], F32),
        )
        .unwrap();
    loss.backward();
    let vars = d.vs.variables();
    let grad = vars["query_embed.weight"].grad();
    assert!(grad.defined() && grad.abs().sum(Kind::Float).double_value(&[]) > 0.0);
}

#[test]
fn retired_keys_of_old_checkpoints_read_only_at_their_neutral_values() {
    // modules saved before gate_weight and image_tokens were retired carry them
    // (models/shipped/vision/dynamics.json does): 1 and 0 read as today's config
    let config = DynamicsConfig::default();
    let mut json = serde_json::to_value(&config).unwrap();
    json["gate_weight"] = serde_json::json!(1.0);
    json["image_tokens"] = serde_json::json!(0);
    let old: DynamicsConfig = serde_json::from_value(json.clone()).unwrap();
    assert_eq!(old, config);
    // and written back without them
    let written = serde_json::to_value(&old).unwrap();
    assert!(written.get("gate_weight").is_none() && written.get("image_tokens").is_none());
    // any other value is refused, naming the key
    for (key, value) in [
        ("gate_weight", serde_json::json!(4.0)),
        ("image_tokens", serde_json::json!(16)),
    ] {
        let mut j = json.clone();
        j[key] = value;
        let err = serde_json::from_value::<DynamicsConfig>(j)
            .unwrap_err()
            .to_string();
        assert!(err.contains(key) && err.contains("retired"), "{err}");
    }
    // unknown keys stay errors
    let mut j = json;
    j["colour"] = serde_json::json!(1);
    let err = serde_json::from_value::<DynamicsConfig>(j)
        .unwrap_err()
        .to_string();
    assert!(err.contains("colour"), "{err}");
}
