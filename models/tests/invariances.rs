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
fn gate_weight_scales_only_the_gate_term_and_old_configs_read_as_one() {
    tch::manual_seed(6);
    let config = DynamicsConfig::default();
    assert_eq!(config.gate_weight, 1.0);
    let (out, targets, mask) = random_prediction(&config);
    let loss = |w: f64, t: &Tensor| {
        let c = DynamicsConfig {
            gate_weight: w,
            ..config.clone()
        };
        dynamics_loss(&c, None, &out, t, &mask).double_value(&[])
    };
    // the gate term by itself: the batch mean of the gate token's MSE
    let gate = (out.tokens.select(1, 3) - targets.select(1, 3))
        .square()
        .mean(Kind::Float)
        .double_value(&[]);
    let (l1, l4, l0) = (
        loss(1.0, &targets),
        loss(4.0, &targets),
        loss(0.0, &targets),
    );
    assert!(
        (l4 - l1 - 3.0 * gate).abs() < 1e-5,
        "{l4} vs {l1} + 3 * {gate}"
    );
    assert!((l1 - l0 - gate).abs() < 1e-5);
    // with the gate predicted exactly, the weight changes nothing
    let exact_gate = targets.copy();
    exact_gate.select(1, 3).copy_(&out.tokens.select(1, 3));
    assert!((loss(4.0, &exact_gate) - loss(1.0, &exact_gate)).abs() < 1e-6);

    // a module saved before gate_weight existed reads as 1; negative is refused
    let mut json = serde_json::to_value(&config).unwrap();
    json.as_object_mut().unwrap().remove("gate_weight");
    let old: DynamicsConfig = serde_json::from_value(json).unwrap();
    assert_eq!(old, config);
    let bad = DynamicsConfig {
        gate_weight: -1.0,
        ..config
    };
    assert!(bad
        .validate()
        .unwrap_err()
        .to_string()
        .contains("gate_weight"));
}

#[test]
fn patch_embed_makes_the_module_see_where_a_patch_is() {
    tch::manual_seed(7);
    let tokens = Tensor::randn([2, 4, 16, 64], F32);
    let actions = Tensor::randn([2, 4, 3], F32);
    // the same permutation of the 16 patches in every frame
    let order: Vec<i64> = (0..16).map(|i| (i * 5 + 3) % 16).collect();
    let shuffled = tokens.index_select(2, &Tensor::from_slice(&order));
    let gate = |d: &Checkpoint<Dynamics>, t: &Tensor| {
        d.model
            .forward(t, &actions, None)
            .unwrap()
            .tokens
            .select(1, 3)
    };

    // without it the module is blind to patch order: a set of patches per frame
    let blind = Checkpoint::<Dynamics>::new(&DynamicsConfig::default(), Device::Cpu).unwrap();
    assert!(!blind.vs.variables().contains_key("patch_embed.weight"));
    assert!(max_diff(&gate(&blind, &tokens), &gate(&blind, &shuffled)) < 1e-5);

    // with it, moving the patches moves the estimate
    let config = DynamicsConfig {
        image_tokens: 16,
        ..DynamicsConfig::default()
    };
    let seeing = Checkpoint::<Dynamics>::new(&config, Device::Cpu).unwrap();
    assert_eq!(
        seeing.vs.variables()["patch_embed.weight"].size(),
        vec![16, 64]
    );
    assert!(max_diff(&gate(&seeing, &tokens), &gate(&seeing, &shuffled)) > 1e-3);

    // a window with another token count is refused, naming the input
    let err = seeing
        .model
        .forward(&Tensor::randn([2, 4, 9, 64], F32), &actions, None)
        .unwrap_err()
        .to_string();
    assert!(
        err.contains("image_tokens") && err.contains("tokens=16"),
        "{err}"
    );

    // modules saved before the field existed read as 0; negative is refused
    let mut json = serde_json::to_value(&config).unwrap();
    json.as_object_mut().unwrap().remove("image_tokens");
    let old: DynamicsConfig = serde_json::from_value(json).unwrap();
    assert_eq!(old, DynamicsConfig::default());
    let bad = DynamicsConfig {
        image_tokens: -1,
        ..config
    };
    assert!(bad
        .validate()
        .unwrap_err()
        .to_string()
        .contains("image_tokens"));
}
