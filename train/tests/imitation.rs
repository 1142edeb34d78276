//! The imitation (DAgger) loss, and the on-policy error split by the expert's
//! dodge flag: small pure functions, checked against sums done by hand.

mod common;

use tch::{Kind, Tensor};
use visdyn_train::config::ImitationLoss;
use visdyn_train::phase1::{imitation_loss_parts, OnPolicyError};

fn t(v: &[f32], shape: &[i64]) -> Tensor {
    Tensor::from_slice(v).view(shape)
}

fn batch() -> (Tensor, Tensor, Tensor, Tensor, Tensor, Tensor) {
    let mean = t(
        &[0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 2.0, 0.0, 0.5, 0.5, 0.5],
        &[4, 3],
    );
    let expert = t(
        &[1.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.5, 0.5, 1.5],
        &[4, 3],
    );
    let log_std = t(&[-0.5, -0.5, -0.5], &[3]);
    let value = t(&[0.0, 1.0, 2.0, 3.0], &[4, 1]);
    let returns = t(&[1.0, 1.0, 1.0, 1.0], &[4]);
    // samples 2 and 3 are dodges
    let dodge = t(&[0.0, 0.0, 1.0, 1.0], &[4]);
    (mean, expert, log_std, value, returns, dodge)
}

/// The smoke config's agent (seed 5) and a batch of 2 random inputs for it:
/// frames, privileged rows, mask, previous action.
fn smoke_agent_and_inputs() -> (visdyn_train::agent::Agent, Tensor, Tensor, Tensor, Tensor) {
    let cfg =
        visdyn_train::TrainConfig::load(&common::repo_root().join("train/configs/smoke.toml"))
            .unwrap();
    tch::manual_seed(5);
    let agent = visdyn_train::agent::Agent::new(&cfg, tch::Device::Cpu).unwrap();
    let opts = (Kind::Float, tch::Device::Cpu);
    let rows = cfg.policy_config().privileged.rows();
    let frames = Tensor::randint(255, [2, 1, 64, 64, 3], (Kind::Uint8, tch::Device::Cpu));
    let privileged = Tensor::randn([2, rows * 9], opts);
    let mask = Tensor::ones([2, rows], opts);
    let prev = Tensor::randn([2, 3], opts);
    (agent, frames, privileged, mask, prev)
}

fn scalar(x: &Tensor) -> f64 {
    x.double_value(&[])
}

#[test]
fn the_imitation_loss_is_the_mean_of_the_per_sample_losses_plus_the_value_loss() {
    let (mean, expert, log_std, value, returns, _) = batch();
    let vf = 0.5;
    let loss = |kind: ImitationLoss| {
        imitation_loss_parts(&mean, &log_std, &expert, &value, &returns, vf, kind)
    };
    // per-sample squared errors: 1, 0, 4, 1 (mean 1.5); value loss 0.5 * mean((v-R)^2)
    // = 0.5 * (1 + 0 + 1 + 4) / 4 = 0.75
    let se = [1.0, 0.0, 4.0, 1.0];
    let v_loss = 0.75;
    let (mse, se_logged) = loss(ImitationLoss::Mse);
    assert!((se_logged - 1.5).abs() < 1e-6);
    assert!((scalar(&mse) - (1.5 + vf * v_loss)).abs() < 1e-6);

    // nll: per-sample -log N(expert; mean, std), std = e^-0.5 per dim
    let var = (-1.0f64).exp();
    let c = 3.0 * (-0.5 + 0.5 * (2.0 * std::f64::consts::PI).ln());
    let nll: f64 = se.iter().map(|e| e / (2.0 * var) + c).sum::<f64>() / 4.0;
    let (got, se_nll) = loss(ImitationLoss::Nll);
    assert!(
        (scalar(&got) - (nll + vf * v_loss)).abs() < 1e-5,
        "{} vs {}",
        scalar(&got),
        nll + vf * v_loss
    );
    // the logged squared error is the same whichever loss trains
    assert!((se_nll - 1.5).abs() < 1e-6);
}

#[test]
fn on_policy_error_splits_the_squared_error_by_the_dodge_flag() {
    let (mean, expert, _, _, _, dodge) = batch();
    let e = OnPolicyError::of(&mean, &expert, &dodge);
    assert_eq!(e.dodge_frac, Some(0.5));
    assert!((e.se_dodge.unwrap() - 2.5).abs() < 1e-9); // (4 + 1) / 2
    assert!((e.se_steer.unwrap() - 0.5).abs() < 1e-9); // (1 + 0) / 2
                                                       // no dodge in the batch: no dodge error (not a zero)
    let none = Tensor::zeros([4], (Kind::Float, tch::Device::Cpu));
    let e = OnPolicyError::of(&mean, &expert, &none);
    assert_eq!(e.dodge_frac, Some(0.0));
    assert_eq!(e.se_dodge, None);
    assert!((e.se_steer.unwrap() - 1.5).abs() < 1e-9);
}

#[test]
fn token_noise_is_relative_to_each_tokens_rms_and_leaves_the_gradient_clean() {
    let _serial = common::serial(); // seeds and draws from the one libtorch RNG
    use visdyn_train::agent::noisy_object_tokens;
    tch::manual_seed(11);
    // tokens of very different scales: the noise follows each token's own RMS
    let scale = Tensor::from_slice(&[0.01f32, 1.0, 100.0]).reshape([1, 3, 1]);
    let tokens = (Tensor::randn([4000, 3, 64], (Kind::Float, tch::Device::Cpu)) * &scale)
        .set_requires_grad(true);
    assert!(noisy_object_tokens(&tokens, 0.0).equal(&tokens));
    let noisy = noisy_object_tokens(&tokens, 0.5);
    let rms = |x: &Tensor| {
        x.square()
            .mean_dim([0i64, 2].as_slice(), false, Kind::Float)
            .sqrt()
    };
    let ratio =
        Vec::<f32>::try_from(rms(&(&noisy - &tokens).detach()) / rms(&tokens.detach())).unwrap();
    for r in ratio {
        assert!((r - 0.5).abs() < 0.01, "noise / token RMS {r}");
    }
    // d(sum noisy)/d tokens = 1: the scale is detached, the MLP learns as without
    noisy.sum(Kind::Float).backward();
    let g = tokens.grad();
    assert!(g.equal(&g.ones_like()));
}

#[test]
fn forward_without_token_noise_is_the_plain_forward_and_draws_nothing() {
    let _serial = common::serial(); // seeds and draws from the one libtorch RNG
    let opts = (Kind::Float, tch::Device::Cpu);
    let (agent, frames, privileged, mask, prev) = smoke_agent_and_inputs();
    let plain = tch::no_grad(|| agent.forward(Some(&frames), &privileged, &mask, &prev));
    tch::manual_seed(9);
    let zero = tch::no_grad(|| {
        agent.forward_with_token_noise(Some(&frames), &privileged, &mask, &prev, 0.0, None)
    });
    let after_zero = Tensor::randn([4], opts);
    tch::manual_seed(9);
    let fresh = Tensor::randn([4], opts);
    assert!(zero.mean.equal(&plain.mean) && zero.value.equal(&plain.value));
    assert!(after_zero.equal(&fresh), "noise 0 drew from the generator");
    let noisy = tch::no_grad(|| {
        agent.forward_with_token_noise(Some(&frames), &privileged, &mask, &prev, 0.5, None)
    });
    let moved = (&noisy.mean - &plain.mean).abs().max().double_value(&[]);
    assert!(moved > 1e-4, "the noise did not reach the action ({moved})");
}

#[test]
fn noise_process_is_an_ar1_of_independent_draws_restarted_per_env() {
    let _serial = common::serial(); // seeds and draws from the one libtorch RNG
    use visdyn_train::agent::NoiseProcess;
    let like = Tensor::zeros([2, 4, 8], (Kind::Float, tch::Device::Cpu));
    let rho = 0.9f64;
    let mut p = NoiseProcess::new(rho);
    tch::manual_seed(7);
    let z1 = p.draw(&like);
    p.restart(&[true, false]); // env 0's episode ended
    let z2 = p.draw(&like);
    let z3 = p.draw(&like);
    tch::manual_seed(7);
    let (e1, e2, e3) = (like.randn_like(), like.randn_like(), like.randn_like());
    let c = (1.0 - rho * rho).sqrt();
    assert!(z1.equal(&e1), "the first draw is an independent one");
    assert!(z2.get(0).equal(&e2.get(0)), "a restarted env draws afresh");
    let cont = e1.get(1) * rho + e2.get(1) * c;
    assert!(z2.get(1).allclose(&cont, 1e-6, 1e-6, false));
    // the restart is used once: env 0 continues from its fresh draw
    let cont0 = e2.get(0) * rho + e3.get(0) * c;
    assert!(z3.get(0).allclose(&cont0, 1e-6, 1e-6, false));

    // rho 0: one independent draw per call, exactly what randn_like gives
    let mut p0 = NoiseProcess::new(0.0);
    tch::manual_seed(3);
    let a = (p0.draw(&like), p0.draw(&like));
    tch::manual_seed(3);
    assert!(a.0.equal(&like.randn_like()) && a.1.equal(&like.randn_like()));

    // stationary N(0, 1) with lag-1 correlation rho
    let big = Tensor::zeros([1, 4, 64], (Kind::Float, tch::Device::Cpu));
    let mut p = NoiseProcess::new(rho);
    tch::manual_seed(13);
    let draws: Vec<Tensor> = (0..3000).map(|_| p.draw(&big).view(-1)).collect();
    let z = Tensor::stack(&draws, 0); // (steps, 256)
    let var = z.square().mean(Kind::Float).double_value(&[]);
    let lag1 = (z.narrow(0, 1, 2999) * z.narrow(0, 0, 2999))
        .mean(Kind::Float)
        .double_value(&[]);
    assert!((var - 1.0).abs() < 0.05, "variance {var}");
    assert!((lag1 - rho).abs() < 0.02, "lag-1 correlation {lag1}");
}

#[test]
fn forward_with_an_uncorrelated_noise_process_is_forward_with_token_noise() {
    let _serial = common::serial(); // seeds and draws from the one libtorch RNG
    use visdyn_train::agent::NoiseProcess;
    let (agent, frames, privileged, mask, prev) = smoke_agent_and_inputs();
    let steps = |process: Option<f64>| -> Vec<Tensor> {
        tch::manual_seed(17);
        let mut p = process.map(NoiseProcess::new);
        (0..3)
            .map(|_| {
                tch::no_grad(|| {
                    agent.forward_with_token_noise(
                        Some(&frames),
                        &privileged,
                        &mask,
                        &prev,
                        0.5,
                        p.as_mut(),
                    )
                })
                .mean
            })
            .collect()
    };
    let (plain, rho0, rho9) = (steps(None), steps(Some(0.0)), steps(Some(0.9)));
    for (a, b) in plain.iter().zip(&rho0) {
        let d = (a - b).abs().max().double_value(&[]);
        assert!(
            a.equal(b),
            "rho 0 is the independent noise, bit for bit ({d})"
        );
    }
    // correlated: the first step is the same draw, the later ones are not
    assert!(rho9[0].equal(&plain[0]));
    assert!(!rho9[1].equal(&plain[1]) && !rho9[2].equal(&plain[2]));
}
