//! GAE, the PPO loss, the Gaussian, Adam and gradient clipping against the PyTorch
//! reference with CleanRL's formulas (train/parity/gen_ppo_fixture.py writes
//! tests/fixtures/ppo_parity.json; `--verify` checks it is current).

use serde_json::Value;
use tch::{Kind, Tensor};
use visdyn_train::ppo::{
    clip_grad_norm, gae, gaussian_entropy, gaussian_log_prob, ppo_loss, Adam, LossCoefs,
};

fn fixture() -> Value {
    let path = concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/tests/fixtures/ppo_parity.json"
    );
    serde_json::from_str(&std::fs::read_to_string(path).unwrap()).unwrap()
}

fn f32s(v: &Value) -> Vec<f32> {
    v.as_array()
        .unwrap()
        .iter()
        .map(|x| x.as_f64().unwrap() as f32)
        .collect()
}

fn bools(v: &Value) -> Vec<bool> {
    v.as_array()
        .unwrap()
        .iter()
        .map(|x| x.as_bool().unwrap())
        .collect()
}

fn close(name: &str, got: &[f32], want: &[f32], tol: f32) {
    assert_eq!(got.len(), want.len(), "{name}: length");
    for (i, (g, w)) in got.iter().zip(want).enumerate() {
        assert!(
            (g - w).abs() <= tol * (1.0 + w.abs()),
            "{name}[{i}]: got {g}, PyTorch {w}"
        );
    }
}

fn vec_of(t: &Tensor) -> Vec<f32> {
    Vec::<f32>::try_from(&t.to_kind(Kind::Float).contiguous().view(-1)).unwrap()
}

#[test]
fn gae_matches_cleanrl_with_truncation_bootstrap() {
    let f = fixture();
    let c = &f["gae"];
    let (adv, ret) = gae(
        &f32s(&c["rewards"]),
        &f32s(&c["values"]),
        &bools(&c["ends"]),
        &bools(&c["truncated"]),
        &f32s(&c["final_values"]),
        &f32s(&c["last_values"]),
        c["n_envs"].as_u64().unwrap() as usize,
        c["gamma"].as_f64().unwrap() as f32,
        c["gae_lambda"].as_f64().unwrap() as f32,
    );
    // the fixture has terminated and truncated ends, so both paths are covered
    let ends = bools(&c["ends"]);
    let tr = bools(&c["truncated"]);
    assert!(tr.iter().any(|&t| t));
    assert!(ends.iter().zip(&tr).any(|(&e, &t)| e && !t));
    close("advantages", &adv, &f32s(&c["advantages"]), 1e-5);
    close("returns", &ret, &f32s(&c["returns"]), 1e-5);
}

#[test]
fn ppo_loss_matches_cleanrl() {
    let f = fixture();
    let c = &f["loss"];
    let (b, a) = (
        c["batch"].as_i64().unwrap(),
        c["action_dim"].as_i64().unwrap(),
    );
    let t = |k: &str| Tensor::from_slice(&f32s(&c[k]));
    let actions = t("actions").reshape([b, a]);
    let mean_new = t("mean_new").reshape([b, a]);
    let log_std_new = t("log_std_new").expand([b, a], false);
    let mean_old = t("mean_old").reshape([b, a]);
    let log_std_old = t("log_std_old").expand([b, a], false);
    let new_lp = gaussian_log_prob(&actions, &mean_new, &log_std_new);
    let old_lp = gaussian_log_prob(&actions, &mean_old, &log_std_old);
    let ent = gaussian_entropy(&log_std_new);
    close(
        "new_logprob",
        &vec_of(&new_lp),
        &f32s(&c["new_logprob"]),
        1e-5,
    );
    close(
        "old_logprob",
        &vec_of(&old_lp),
        &f32s(&c["old_logprob"]),
        1e-5,
    );
    close("entropy", &vec_of(&ent), &f32s(&c["entropy"]), 1e-5);
    for case in c["cases"].as_array().unwrap() {
        let k = &case["coefs"];
        let coefs = LossCoefs {
            clip_coef: k["clip_coef"].as_f64().unwrap(),
            clip_vloss: k["clip_vloss"].as_bool().unwrap(),
            ent_coef: k["ent_coef"].as_f64().unwrap(),
            vf_coef: k["vf_coef"].as_f64().unwrap(),
            norm_adv: k["norm_adv"].as_bool().unwrap(),
        };
        let loss = |weights: Option<&Tensor>| {
            ppo_loss(
                &new_lp,
                &old_lp,
                &t("advantages"),
                &t("new_value"),
                &t("old_value"),
                &t("returns"),
                &ent,
                weights,
                coefs,
            )
        };
        let p = loss(None);
        // decoupled PPO's weights: all 1 is CleanRL's loss; 2 doubles the surrogate
        let ones = Tensor::ones_like(&new_lp);
        let (w1, w2) = (loss(Some(&ones)), loss(Some(&(&ones * 2.0))));
        assert_eq!(w1.pg_loss.double_value(&[]), p.pg_loss.double_value(&[]));
        assert_eq!(w1.loss.double_value(&[]), p.loss.double_value(&[]));
        let (pg, pg2) = (p.pg_loss.double_value(&[]), w2.pg_loss.double_value(&[]));
        assert!(
            (pg2 - 2.0 * pg).abs() <= 1e-6 * (1.0 + pg.abs()),
            "{pg2} vs 2 x {pg}"
        );
        assert_eq!(w2.v_loss.double_value(&[]), p.v_loss.double_value(&[]));
        let e = &case["expected"];
        for (name, got) in [
            ("loss", &p.loss),
            ("pg_loss", &p.pg_loss),
            ("v_loss", &p.v_loss),
            ("entropy", &p.entropy),
            ("approx_kl", &p.approx_kl),
            ("old_approx_kl", &p.old_approx_kl),
            ("clipfrac", &p.clipfrac),
        ] {
            let g = got.double_value(&[]) as f32;
            let w = e[name].as_f64().unwrap() as f32;
            assert!(
                (g - w).abs() <= 1e-5 * (1.0 + w.abs()),
                "{name} ({k}): got {g}, PyTorch {w}"
            );
        }
    }
}

#[test]
fn adam_and_grad_clipping_match_torch() {
    let f = fixture();
    let c = &f["adam"];
    let p0 = Tensor::from_slice(&f32s(&c["p0"]))
        .reshape([4, 3])
        .set_requires_grad(true);
    let p1 = Tensor::from_slice(&f32s(&c["p1"])).set_requires_grad(true);
    let params = [p0.shallow_clone(), p1.shallow_clone()];
    let mut adam = Adam::new(&params, c["eps"].as_f64().unwrap());
    let lr = c["lr"].as_f64().unwrap();
    let norms = f32s(&c["norms"]);
    let g0s = c["grads0"].as_array().unwrap();
    let g1s = c["grads1"].as_array().unwrap();
    for k in 0..g0s.len() {
        // set .grad by a backward of sum(p * g)
        for p in &params {
            let mut g = p.grad();
            if g.defined() {
                let _ = g.zero_();
            }
        }
        let g0 = Tensor::from_slice(&f32s(&g0s[k])).reshape([4, 3]);
        let g1 = Tensor::from_slice(&f32s(&g1s[k]));
        ((&p0 * &g0).sum(Kind::Float) + (&p1 * &g1).sum(Kind::Float)).backward();
        let norm = clip_grad_norm(&params, c["max_grad_norm"].as_f64().unwrap());
        assert!(
            (norm as f32 - norms[k]).abs() < 1e-5 * (1.0 + norms[k]),
            "norm {k}"
        );
        adam.step(&params, lr);
    }
    close("p0", &vec_of(&p0), &f32s(&c["final_p0"]), 1e-5);
    close("p1", &vec_of(&p1), &f32s(&c["final_p1"]), 1e-5);
}
