//! Future-position tokens (issue 27, item 6; `PolicyConfig::future_horizons_s`):
//! from privileged rows the policy extrapolates them itself, ballistically,
//! exactly as if they had been given beside predicted tokens; they follow
//! their object's mask; inputs that do not fit are refused, naming why.

use tch::{Device, Kind, Tensor};
use visdyn_models::{Checkpoint, ObjectTokens, Policy, PolicyConfig, PolicyInput, PolicyVariant};

const F32: (Kind, Device) = (Kind::Float, Device::Cpu);
const HORIZONS: [f64; 3] = [0.25, 0.5, 1.0];

fn config() -> PolicyConfig {
    PolicyConfig {
        variant: PolicyVariant::B3NoImage,
        future_horizons_s: HORIZONS.to_vec(),
        ..PolicyConfig::default()
    }
}

/// Two samples of 3 projectile rows and the gate row (9 features each).
fn rows() -> (Tensor, Tensor) {
    let _guard = tch::no_grad_guard();
    tch::manual_seed(7);
    let f = Tensor::randn([2, 4, 9], F32);
    let mask = Tensor::from_slice(&[1f32, 1., 0., 1., 1., 0., 0., 1.]).view([2, 4]);
    (f, mask)
}

/// The rows' tokens (the policy's privileged MLP) and their ballistic futures:
/// what a module and its heads would give if they were exact.
fn tokens_and_futures(p: &Policy, f: &Tensor, mask: &Tensor) -> (Tensor, Tensor) {
    let tokens = p.privileged_encoder().unwrap().forward(f, mask).unwrap();
    (tokens, p.privileged_futures(f).unwrap())
}

fn max_diff(a: &Tensor, b: &Tensor) -> f64 {
    (a - b).abs().max().double_value(&[])
}

#[test]
fn ballistic_futures_move_with_the_relative_velocity_and_only_projectiles_fall() {
    // one projectile 2 m ahead closing at 4 m/s, absent rows, the gate 3 m ahead
    let mut v = vec![0f32; 4 * 9];
    v[..6].copy_from_slice(&[2.0, 0.0, 1.0, -4.0, 0.0, 0.0]);
    v[27..33].copy_from_slice(&[3.0, 0.0, 0.0, -1.0, 0.0, 0.0]);
    let f = Tensor::from_slice(&v).view([1, 4, 9]);
    let p = Checkpoint::<Policy>::new(&config(), Device::Cpu).unwrap();
    let out = p.model.privileged_futures(&f).unwrap();
    assert_eq!(out.size(), vec![1, 4, 9]);
    let got = Vec::<f32>::try_from(&out.view([-1])).unwrap();
    for (k, h) in HORIZONS.iter().enumerate() {
        let p = &got[3 * k..3 * k + 3];
        let want =
            visdyn_models::anticipation::ballistic([2.0, 0.0, 1.0], [-4.0, 0.0, 0.0], *h, true);
        for i in 0..3 {
            assert!(
                (f64::from(p[i]) - want[i]).abs() < 1e-5,
                "{h}: {p:?} vs {want:?}"
            );
        }
        let g = &got[27 + 3 * k..27 + 3 * k + 3];
        assert!(
            (f64::from(g[0]) - (3.0 - h)).abs() < 1e-6 && g[2] == 0.0,
            "gate {g:?}"
        );
    }
}

#[test]
fn privileged_rows_give_the_same_action_as_their_tokens_with_their_futures() {
    let _guard = tch::no_grad_guard();
    let p = Checkpoint::<Policy>::new(&config(), Device::Cpu).unwrap();
    let (f, mask) = rows();
    let prev = Tensor::randn([2, 3], F32);
    let own = p
        .model
        .forward(&PolicyInput {
            prev_action: &prev,
            image_tokens: None,
            objects: Some(ObjectTokens::Privileged {
                features: &f,
                mask: &mask,
            }),
            futures: None,
        })
        .unwrap();
    let (tokens, fut) = tokens_and_futures(&p.model, &f, &mask);
    // the policy on the rows' tokens with these futures
    let on_tokens = |futures: &Tensor| {
        p.model
            .forward(&PolicyInput {
                prev_action: &prev,
                image_tokens: None,
                objects: Some(ObjectTokens::Predicted {
                    tokens: &tokens,
                    mask: &mask,
                }),
                futures: Some(futures),
            })
            .unwrap()
    };
    let given = on_tokens(&fut);
    assert!(max_diff(&own.mean, &given.mean) < 1e-5);
    assert!(max_diff(&own.value, &given.value) < 1e-5);
    // the futures are read: other futures, another action
    let other = on_tokens(&(&fut + 3.0));
    assert!(max_diff(&own.mean, &other.mean) > 1e-4);
    // an absent row's futures are masked out with its token
    let mut hidden = Vec::<f32>::try_from(&fut.contiguous().view([-1])).unwrap();
    for x in &mut hidden[2 * 9..3 * 9] {
        *x += 50.0; // sample 0, row 2: absent
    }
    let masked = on_tokens(&Tensor::from_slice(&hidden).view([2, 4, 9]));
    assert!(max_diff(&own.mean, &masked.mean) < 1e-5);
}

#[test]
fn future_inputs_that_do_not_fit_are_refused_naming_why() {
    let _guard = tch::no_grad_guard();
    let (f, mask) = rows();
    let prev = Tensor::zeros([2, 3], F32);
    let with = Checkpoint::<Policy>::new(&config(), Device::Cpu).unwrap();
    let without = Checkpoint::<Policy>::new(
        &PolicyConfig::for_variant(PolicyVariant::B3NoImage),
        Device::Cpu,
    )
    .unwrap();
    let (tokens, fut) = tokens_and_futures(&with.model, &f, &mask);
    assert!(without.model.privileged_futures(&f).is_none());
    let run = |p: &Policy, predicted: bool, futures: Option<&Tensor>| {
        let objects = if predicted {
            ObjectTokens::Predicted {
                tokens: &tokens,
                mask: &mask,
            }
        } else {
            ObjectTokens::Privileged {
                features: &f,
                mask: &mask,
            }
        };
        p.forward(&PolicyInput {
            prev_action: &prev,
            image_tokens: None,
            objects: Some(objects),
            futures,
        })
        .unwrap_err()
        .to_string()
    };
    let e = run(&without.model, true, Some(&fut));
    assert!(e.contains("no future tokens"), "{e}");
    let e = run(&with.model, false, Some(&fut));
    assert!(e.contains("extrapolates"), "{e}");
    let e = run(&with.model, true, None);
    assert!(
        e.contains("[0.25, 0.5, 1.0]") && e.contains("anticipation"),
        "{e}"
    );
    let e = run(&with.model, true, Some(&fut.narrow(2, 0, 6)));
    assert!(e.contains("3 x horizons") && e.contains('9'), "{e}");
    let nan = &fut * f64::NAN;
    let e = run(&with.model, true, Some(&nan));
    assert!(e.contains("futures"), "{e}");

    // configs
    for bad in [vec![0.5, 0.25], vec![0.0], vec![f64::NAN], vec![0.1; 9]] {
        let c = PolicyConfig {
            future_horizons_s: bad.clone(),
            ..config()
        };
        let e = c.validate().unwrap_err().to_string();
        assert!(e.contains("future_horizons_s"), "{bad:?}: {e}");
    }
    let c = PolicyConfig {
        variant: PolicyVariant::B1CurrentImage,
        ..config()
    };
    let e = c.validate().unwrap_err().to_string();
    assert!(e.contains("no object tokens"), "{e}");
    // a checkpoint without the field reads as no future tokens
    let json = serde_json::to_value(PolicyConfig::default()).unwrap();
    assert!(json.get("future_horizons_s").is_none());
}
