//! The PPO pieces as small pure functions (CleanRL ppo_continuous_action.py
//! semantics), each unit-tested against a PyTorch reference on a fixed batch
//! (`train/parity/gen_ppo_fixture.py`, `train/tests/parity.rs`).

use tch::{Kind, Tensor};

/// GAE over a rollout of `t_steps` x `n_envs` (row-major: index `t * n_envs + e`).
///
/// - `rewards[t]`, `values[t]`: the reward of step t and V(obs_t);
/// - `ends[t]`: step t ended the episode (terminated or truncated);
/// - `truncated[t]` with `final_values[t]` = V(final obs of step t): a truncated
///   episode is bootstrapped from its final observation (`r + gamma * V(final)`),
///   a terminated one is not;
/// - `last_values`: V(obs after the last step), `n_envs` long.
///
/// This is CleanRL's loop with `nextnonterminal = 1 - ends[t]` (CleanRL stores the
/// flag on the next row) and the truncation bootstrap folded into the reward.
/// Returns (advantages, returns = advantages + values).
#[allow(clippy::too_many_arguments)]
pub fn gae(
    rewards: &[f32],
    values: &[f32],
    ends: &[bool],
    truncated: &[bool],
    final_values: &[f32],
    last_values: &[f32],
    n_envs: usize,
    gamma: f32,
    gae_lambda: f32,
) -> (Vec<f32>, Vec<f32>) {
    let len = rewards.len();
    assert!(
        n_envs > 0 && len.is_multiple_of(n_envs),
        "gae: ragged rollout"
    );
    for (name, l) in [
        ("values", values.len()),
        ("ends", ends.len()),
        ("truncated", truncated.len()),
        ("final_values", final_values.len()),
    ] {
        assert_eq!(l, len, "gae: {name} has {l} entries, rewards {len}");
    }
    assert_eq!(last_values.len(), n_envs, "gae: last_values");
    let t_steps = len / n_envs;
    let mut adv = vec![0.0f32; len];
    let mut last = vec![0.0f32; n_envs];
    for t in (0..t_steps).rev() {
        for e in 0..n_envs {
            let i = t * n_envs + e;
            let next_value = if t + 1 == t_steps {
                last_values[e]
            } else {
                values[i + n_envs]
            };
            let nonterminal = if ends[i] { 0.0 } else { 1.0 };
            let reward = if truncated[i] {
                rewards[i] + gamma * final_values[i]
            } else {
                rewards[i]
            };
            let delta = reward + gamma * next_value * nonterminal - values[i];
            last[e] = delta + gamma * gae_lambda * nonterminal * last[e];
            adv[i] = last[e];
        }
    }
    let returns = adv.iter().zip(values).map(|(a, v)| a + v).collect();
    (adv, returns)
}

/// The parts of the PPO loss of one minibatch (scalars) and its diagnostics.
#[derive(Debug)]
pub struct LossParts {
    /// `pg_loss - ent_coef * entropy + vf_coef * v_loss` (what is minimized).
    pub loss: Tensor,
    pub pg_loss: Tensor,
    pub v_loss: Tensor,
    pub entropy: Tensor,
    /// `((ratio - 1) - log ratio).mean()` (Schulman's k3 estimator, as CleanRL).
    pub approx_kl: Tensor,
    pub old_approx_kl: Tensor,
    /// Fraction of samples whose ratio was clipped.
    pub clipfrac: Tensor,
}

/// Coefficients of [`ppo_loss`].
#[derive(Debug, Clone, Copy)]
pub struct LossCoefs {
    pub clip_coef: f64,
    pub clip_vloss: bool,
    pub ent_coef: f64,
    pub vf_coef: f64,
    pub norm_adv: bool,
}

/// CleanRL's PPO loss for one minibatch (all `(batch,)`; `entropy` per sample).
/// `weights`: per-sample weights of the clipped surrogate (decoupled PPO's
/// pi_prox / pi_behaviour, with `old_logprob` the proximal policy's); none:
/// CleanRL's, every weight 1.
#[allow(clippy::too_many_arguments)]
pub fn ppo_loss(
    new_logprob: &Tensor,
    old_logprob: &Tensor,
    advantages: &Tensor,
    new_value: &Tensor,
    old_value: &Tensor,
    returns: &Tensor,
    entropy: &Tensor,
    weights: Option<&Tensor>,
    c: LossCoefs,
) -> LossParts {
    let logratio = new_logprob - old_logprob;
    let ratio = logratio.exp();
    let (old_approx_kl, approx_kl, clipfrac) = tch::no_grad(|| {
        let old = (-&logratio).mean(Kind::Float);
        let kl = ((&ratio - 1.0) - &logratio).mean(Kind::Float);
        let cf = (&ratio - 1.0)
            .abs()
            .gt(c.clip_coef)
            .to_kind(Kind::Float)
            .mean(Kind::Float);
        (old, kl, cf)
    });
    let adv = if c.norm_adv {
        (advantages - advantages.mean(Kind::Float)) / (advantages.std(true) + 1e-8)
    } else {
        advantages.shallow_clone()
    };
    let pg1 = -&adv * &ratio;
    let pg2 = -&adv * ratio.clamp(1.0 - c.clip_coef, 1.0 + c.clip_coef);
    let pg = pg1.maximum(&pg2);
    let pg_loss = match weights {
        Some(w) => (pg * w).mean(Kind::Float),
        None => pg.mean(Kind::Float),
    };
    let v_loss = if c.clip_vloss {
        let unclipped = (new_value - returns).square();
        let clipped = old_value + (new_value - old_value).clamp(-c.clip_coef, c.clip_coef);
        let clipped = (clipped - returns).square();
        unclipped.maximum(&clipped).mean(Kind::Float) * 0.5
    } else {
        (new_value - returns).square().mean(Kind::Float) * 0.5
    };
    let entropy = entropy.mean(Kind::Float);
    let loss = &pg_loss - &entropy * c.ent_coef + &v_loss * c.vf_coef;
    LossParts {
        loss,
        pg_loss,
        v_loss,
        entropy,
        approx_kl,
        old_approx_kl,
        clipfrac,
    }
}

const HALF_LOG_2PI: f64 = 0.918_938_533_204_672_8;

/// log N(action; mean, exp(log_std)) summed over the action dims: `(batch,)`.
pub fn gaussian_log_prob(action: &Tensor, mean: &Tensor, log_std: &Tensor) -> Tensor {
    let var = (log_std * 2.0).exp();
    let lp = -(action - mean).square() / (var * 2.0) - log_std - HALF_LOG_2PI;
    lp.sum_dim_intlist(-1, false, Kind::Float)
}

/// KL(N(mean, std) || N(ref_mean, ref_std)) of diagonal Gaussians, summed over
/// the action dims: `(batch,)` (the fine-tune's regulariser to the policy PPO
/// started from).
pub fn gaussian_kl(
    mean: &Tensor,
    log_std: &Tensor,
    ref_mean: &Tensor,
    ref_log_std: &Tensor,
) -> Tensor {
    let var = (log_std * 2.0).exp();
    let ref_var = (ref_log_std * 2.0).exp();
    let kl = ref_log_std - log_std + (var + (mean - ref_mean).square()) / (ref_var * 2.0) - 0.5;
    kl.sum_dim_intlist(-1, false, Kind::Float)
}

/// Entropy of the diagonal Gaussian summed over the action dims: `(batch,)`.
pub fn gaussian_entropy(log_std: &Tensor) -> Tensor {
    (log_std + 0.5 + HALF_LOG_2PI).sum_dim_intlist(-1, false, Kind::Float)
}

/// 1 - Var[y - y_pred] / Var[y] (NaN when Var[y] = 0, as CleanRL).
pub fn explained_variance(y_pred: &[f32], y_true: &[f32]) -> f64 {
    let n = y_true.len() as f64;
    let mean = |v: &[f64]| v.iter().sum::<f64>() / n;
    let var = |v: &[f64]| {
        let m = mean(v);
        v.iter().map(|x| (x - m) * (x - m)).sum::<f64>() / n
    };
    let yt: Vec<f64> = y_true.iter().map(|&x| x as f64).collect();
    let diff: Vec<f64> = y_true
        .iter()
        .zip(y_pred)
        .map(|(a, b)| (*a - *b) as f64)
        .collect();
    let vy = var(&yt);
    if vy == 0.0 {
        f64::NAN
    } else {
        1.0 - var(&diff) / vy
    }
}

/// Adam over a fixed list of parameters, with its state in plain tensors so a
/// checkpoint can hold it (tch's optimizer state is not exportable). Same update as
/// `torch.optim.Adam` (not AdamW; no weight decay; no amsgrad).
///
/// Each parameter keeps its own step count for the bias correction (as
/// `torch.optim.Adam`'s per-parameter `state["step"]`), so a part that joins
/// late ([`Self::step_scaled`] with scale 0 until then: a fine-tune's frozen
/// actor) starts with Adam's first-step size, not an uncorrected one.
#[derive(Debug)]
pub struct Adam {
    pub beta1: f64,
    pub beta2: f64,
    pub eps: f64,
    /// Calls of [`Self::step`] / [`Self::step_scaled`].
    pub step: i64,
    /// Updates each parameter has had.
    pub steps: Vec<i64>,
    pub exp_avg: Vec<Tensor>,
    pub exp_avg_sq: Vec<Tensor>,
    /// Parameters whose step count was not in the loaded moments (an older
    /// checkpoint): they take [`Self::restore_step`]'s.
    missing_steps: Vec<bool>,
}

impl Adam {
    pub fn new(params: &[Tensor], eps: f64) -> Self {
        Self {
            beta1: 0.9,
            beta2: 0.999,
            eps,
            step: 0,
            steps: vec![0; params.len()],
            exp_avg: params.iter().map(|p| p.zeros_like()).collect(),
            exp_avg_sq: params.iter().map(|p| p.zeros_like()).collect(),
            missing_steps: vec![false; params.len()],
        }
    }

    /// A resumed run's step count (the checkpoint's `adam_step`); parameters
    /// whose own count the moments file did not hold take it too.
    pub fn restore_step(&mut self, step: i64) {
        self.step = step;
        for (s, m) in self.steps.iter_mut().zip(&self.missing_steps) {
            if *m {
                *s = step;
            }
        }
    }

    /// Writes the moments as `exp_avg/<name>`, `exp_avg_sq/<name>` (a checkpoint's
    /// `optimizer.safetensors`); `named` are the parameters in the optimizer's order.
    pub fn write_moments(
        &self,
        named: &[(String, Tensor)],
        path: &std::path::Path,
    ) -> Result<(), tch::TchError> {
        let mut opt: Vec<(String, Tensor)> = Vec::new();
        for (k, (name, _)) in named.iter().enumerate() {
            opt.push((format!("exp_avg/{name}"), self.exp_avg[k].shallow_clone()));
            opt.push((
                format!("exp_avg_sq/{name}"),
                self.exp_avg_sq[k].shallow_clone(),
            ));
            opt.push((format!("step/{name}"), Tensor::from_slice(&[self.steps[k]])));
        }
        Tensor::write_safetensors(&opt, path)
    }

    /// Reads the moments [`Self::write_moments`] wrote (names and shapes checked).
    pub fn load_moments(
        &mut self,
        named: &[(String, Tensor)],
        path: &std::path::Path,
    ) -> anyhow::Result<()> {
        use anyhow::Context;
        let file: std::collections::HashMap<String, Tensor> =
            Tensor::read_safetensors(path)?.into_iter().collect();
        for (k, (name, p)) in named.iter().enumerate() {
            for (key, dst) in [
                (format!("exp_avg/{name}"), &mut self.exp_avg[k]),
                (format!("exp_avg_sq/{name}"), &mut self.exp_avg_sq[k]),
            ] {
                let t = file
                    .get(&key)
                    .with_context(|| format!("{}: no tensor {key}", path.display()))?;
                anyhow::ensure!(
                    t.size() == p.size(),
                    "{}: {key} has shape {:?}, the parameter {:?}",
                    path.display(),
                    t.size(),
                    p.size()
                );
                *dst = t.to_kind(p.kind());
            }
            match file.get(&format!("step/{name}")) {
                Some(t) => {
                    self.steps[k] = t.int64_value(&[0]);
                    self.missing_steps[k] = false;
                }
                None => self.missing_steps[k] = true,
            }
        }
        Ok(())
    }

    /// One update with learning rate `lr` from the parameters' `.grad()`.
    pub fn step(&mut self, params: &[Tensor], lr: f64) {
        self.step_scaled(params, lr, None)
    }

    /// [`Self::step`] with parameter k's learning rate `lr * scale[k]`; a
    /// parameter of scale 0 is left alone (no update, its moments and step
    /// count untouched).
    pub fn step_scaled(&mut self, params: &[Tensor], lr: f64, scale: Option<&[f64]>) {
        self.step += 1;
        tch::no_grad(|| {
            for (k, p) in params.iter().enumerate() {
                let g = p.grad();
                let s = scale.map_or(1.0, |s| s[k]);
                if !g.defined() || s == 0.0 {
                    continue;
                }
                self.steps[k] += 1;
                let n = self.steps[k] as i32;
                let bc1 = 1.0 - self.beta1.powi(n);
                let bc2 = 1.0 - self.beta2.powi(n);
                let lr = lr * s;
                let m = &mut self.exp_avg[k];
                let v = &mut self.exp_avg_sq[k];
                let _ = m.g_mul_scalar_(self.beta1);
                let _ = m.g_add_(&(&g * (1.0 - self.beta1)));
                let _ = v.g_mul_scalar_(self.beta2);
                let _ = v.g_add_(&(&g * &g * (1.0 - self.beta2)));
                let denom = v.sqrt() / bc2.sqrt() + self.eps;
                let mut p = p.shallow_clone();
                let _ = p.g_sub_(&(&*m / &denom * (lr / bc1)));
            }
        });
    }
}

/// One optimizer update (phase 1's imitation and PPO losses, phase 2's module):
/// zero the gradients, backpropagate, clip the gradient norm, step Adam; returns
/// the norm before clipping.
pub fn optimizer_step(
    params: &[Tensor],
    adam: &mut Adam,
    loss: &Tensor,
    max_norm: f64,
    lr: f64,
) -> f64 {
    optimizer_step_scaled(params, adam, loss, max_norm, lr, None)
}

/// [`optimizer_step`] with per-parameter learning-rate scales
/// ([`Adam::step_scaled`]; 0 leaves a parameter as it is).
pub fn optimizer_step_scaled(
    params: &[Tensor],
    adam: &mut Adam,
    loss: &Tensor,
    max_norm: f64,
    lr: f64,
    scale: Option<&[f64]>,
) -> f64 {
    for p in params {
        let mut g = p.grad();
        if g.defined() {
            let _ = g.zero_();
        }
    }
    loss.backward();
    let norm = clip_grad_norm(params, max_norm);
    adam.step_scaled(params, lr, scale);
    norm
}

/// Scales the gradients so their global L2 norm is at most `max_norm` (as
/// `torch.nn.utils.clip_grad_norm_`); returns the norm before clipping.
///
/// Only the parameters that take a gradient now count: a parameter frozen for
/// this step (`requires_grad` off: the actor in a fine-tune's critic-only
/// phase) keeps the zeroed gradient of an earlier step in a run that went on,
/// and none in a resumed one. Its zeros change no sum, but a longer vector of
/// norms rounds differently, and `--resume` must be bit-exact.
pub fn clip_grad_norm(params: &[Tensor], max_norm: f64) -> f64 {
    tch::no_grad(|| {
        let grads: Vec<Tensor> = params
            .iter()
            .filter(|p| p.requires_grad())
            .map(|p| p.grad())
            .filter(|g| g.defined())
            .collect();
        if grads.is_empty() {
            return 0.0;
        }
        let norms: Vec<Tensor> = grads.iter().map(|g| g.norm()).collect();
        let total = Tensor::stack(&norms, 0).norm();
        let coef = (max_norm / (total.double_value(&[]) + 1e-6)).min(1.0);
        if coef < 1.0 {
            for g in &grads {
                let mut g = g.shallow_clone();
                let _ = g.g_mul_scalar_(coef);
            }
        }
        total.double_value(&[])
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    /// `a.grad += ga`, `b.grad += gb` (a backward of `sum(a * ga) + sum(b * gb)`).
    fn grads(a: &Tensor, b: &Tensor, ga: &[f32], gb: &[f32]) {
        let loss = (a * Tensor::from_slice(ga)).sum(Kind::Float)
            + (b * Tensor::from_slice(gb)).sum(Kind::Float);
        loss.backward();
    }

    #[test]
    fn a_frozen_parameter_counts_in_no_norm_whatever_its_old_gradient() {
        let a = Tensor::zeros([3], (Kind::Float, tch::Device::Cpu)).set_requires_grad(true);
        let b = Tensor::zeros([2], (Kind::Float, tch::Device::Cpu)).set_requires_grad(true);
        // a step with both trained leaves b a gradient
        grads(&a, &b, &[0.0, 3.0, 4.0], &[100.0, 0.0]);
        let params = [a.shallow_clone(), b.shallow_clone()];
        assert!((clip_grad_norm(&params, 1e9) - 10_025.0f64.sqrt()).abs() < 1e-3);
        // b frozen (a critic-only phase), its stale gradient kept: a's alone
        let _ = a.grad().zero_();
        let _ = b.shallow_clone().set_requires_grad(false);
        (&a * Tensor::from_slice(&[0.0f32, 3.0, 4.0]))
            .sum(Kind::Float)
            .backward();
        assert!(b.grad().defined());
        assert_eq!(clip_grad_norm(&params, 1e9), 5.0);
        // the same as a fresh process whose b never had one (a resumed run)
        let a2 = Tensor::zeros([3], (Kind::Float, tch::Device::Cpu)).set_requires_grad(true);
        let b2 = Tensor::zeros([2], (Kind::Float, tch::Device::Cpu));
        (&a2 * Tensor::from_slice(&[0.0f32, 3.0, 4.0]))
            .sum(Kind::Float)
            .backward();
        assert!(!b2.grad().defined());
        assert_eq!(clip_grad_norm(&[a2, b2], 1e9), 5.0);
        // clipping scales the counted gradients and leaves the frozen one
        let n = clip_grad_norm(&params, 1.0);
        assert_eq!(n, 5.0);
        let g = a.grad();
        assert!((g.norm().double_value(&[]) - 1.0).abs() < 1e-5);
        assert_eq!(b.grad().double_value(&[0]), 100.0);
    }
}
