//! `Policy::forward_readout` (the trainer's path: the last block for the
//! readout token only) is `Policy::forward_unchecked` (the nodes'), to float
//! rounding: outputs and gradients, every variant, privileged and predicted
//! object tokens, absent projectiles, future tokens.

use tch::{nn, Device, Kind, Tensor};
use visdyn_models::{ObjectTokens, Policy, PolicyConfig, PolicyInput, PolicyVariant};

const F32: (Kind, Device) = (Kind::Float, Device::Cpu);

fn max_diff(a: &Tensor, b: &Tensor) -> f64 {
    (a - b).abs().max().double_value(&[])
}

/// `a` and `b` agree to `1e-5 (1 + max |b|)` (float rounding, on the scale
/// of the tensor: the perturbed weights make outputs of ~1-10 and gradients
/// of ~10-100, of which single elements may cancel to ~0).
fn assert_close(label: &str, a: &Tensor, b: &Tensor) {
    assert_eq!(a.size(), b.size(), "{label}");
    let scale = b.abs().max().double_value(&[]);
    let off = max_diff(a, b);
    assert!(
        off <= 1e-5 * (1.0 + scale),
        "{label}: off by {off} on a scale of {scale}"
    );
}

#[test]
fn the_readout_path_is_the_full_forward_pass() {
    tch::manual_seed(11);
    let variants = [
        (PolicyVariant::Full, vec![]),
        (PolicyVariant::Full, vec![0.25, 0.5]),
        (PolicyVariant::B1CurrentImage, vec![]),
        (PolicyVariant::B2ImageHistory, vec![]),
        (PolicyVariant::B3NoImage, vec![]),
    ];
    for (variant, horizons) in variants {
        for layers in [1, 2, 3] {
            let c = PolicyConfig {
                variant,
                num_layers: layers,
                future_horizons_s: horizons.clone(),
                ..PolicyConfig::default()
            };
            let vs = nn::VarStore::new(Device::Cpu);
            let p = Policy::new(&vs.root(), &c).unwrap();
            // spread the weights (some start at zero)
            tch::no_grad(|| {
                for (_, t) in vs.variables() {
                    let _ = t.shallow_clone().g_add_(&(t.randn_like() * 0.2));
                }
            });
            let (b, rows) = (5, c.privileged.rows());
            let img = Tensor::randn([b, c.image_frames(), 16, c.image_dim], F32);
            let features = Tensor::randn([b, rows, c.privileged.row_features], F32);
            // 3, 2, 1, 0 and 3 projectiles present; the gate always
            let mask = Tensor::from_slice(&[
                1f32, 1., 1., 1., 1., 1., 0., 1., 1., 0., 0., 1., 0., 0., 0., 1., 1., 1., 1., 1.,
            ])
            .view([b, rows]);
            let tokens = Tensor::randn([b, rows, c.d_model], F32);
            let futures = Tensor::randn([b, rows, 3 * horizons.len() as i64], F32);
            let prev = Tensor::randn([b, c.action_dim], F32);
            let predicted = ObjectTokens::Predicted {
                tokens: &tokens,
                mask: &mask,
            };
            let privileged = ObjectTokens::Privileged {
                features: &features,
                mask: &mask,
            };
            let sources = if c.uses_objects() {
                vec![Some(privileged), Some(predicted)]
            } else {
                vec![None]
            };
            for objects in sources {
                let predicted = matches!(objects, Some(ObjectTokens::Predicted { .. }));
                let input = PolicyInput {
                    prev_action: &prev,
                    image_tokens: (c.image_frames() > 0).then_some(&img),
                    objects,
                    futures: (predicted && !horizons.is_empty()).then_some(&futures),
                };
                p.forward(&input).expect("valid inputs");
                let label = format!(
                    "{variant:?}, {layers} layers, horizons {horizons:?}, predicted {predicted}"
                );
                let grads = |readout: bool| {
                    for (_, v) in vs.variables() {
                        let mut g = v.grad();
                        if g.defined() {
                            let _ = g.zero_();
                        }
                    }
                    let out = if readout {
                        p.forward_readout(&input)
                    } else {
                        p.forward_unchecked(&input)
                    };
                    (out.mean.square().sum(Kind::Float) + out.value.sum(Kind::Float)).backward();
                    let mut g: Vec<(String, Tensor)> = vs
                        .variables()
                        .into_iter()
                        .map(|(k, v)| {
                            let g = v.grad();
                            (k, if g.defined() { g.copy() } else { g })
                        })
                        .collect();
                    g.sort_by(|a, b| a.0.cmp(&b.0));
                    (out, g)
                };
                let (full, g_full) = grads(false);
                let (readout, g_readout) = grads(true);
                assert_close(&format!("{label}: mean"), &readout.mean, &full.mean);
                assert_close(&format!("{label}: value"), &readout.value, &full.value);
                assert_eq!(max_diff(&readout.log_std, &full.log_std), 0.0);
                for ((name, a), (_, b)) in g_readout.iter().zip(&g_full) {
                    if b.defined() && b.numel() > 0 {
                        assert_close(&format!("{label}: d/d {name}"), a, b);
                    }
                }
            }
        }
    }
}
