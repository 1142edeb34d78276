//! The dynamics module in PPO's loop (`finetune.dynamics`, the A-RMA step):
//! the policy's object tokens during the fine-tune's rollouts are the frozen
//! module's estimate from the episode's last N (frame, previous action) pairs,
//! as `dynamics_node` computes it ([`LearnedDynamics::estimate_window`]), not
//! its privileged MLP on the simulator's truth. The estimate goes into the
//! rollout buffer, so the update's forward passes see what the rollout saw.
//!
//! The previous action of a pair is the env's `prev_action` (the action the
//! env was sent before the frame: PPO's clipped sample), so a resumed run
//! rebuilds every window from the observations the env pool replays.

use std::path::{Path, PathBuf};

use anyhow::Context;
use tch::{Kind, Tensor};
use visdyn_nodes::learned::LearnedDynamics;

use crate::env_pool::Obs;

/// The frozen module and one window per env.
pub struct InLoop {
    pub dir: PathBuf,
    module: LearnedDynamics,
    windows: Vec<Vec<(Tensor, [f32; 3])>>,
    rows: i64,
}

/// One step's estimate for every env: tokens `(n, rows, d)`, presence `(n, rows)`.
pub struct Estimate {
    pub tokens: Tensor,
    pub presence: Tensor,
}

fn prev_of(obs: &Obs, i: i64) -> anyhow::Result<[f32; 3]> {
    let v = Vec::<f32>::try_from(&obs.prev_action.get(i).to_kind(Kind::Float).contiguous())?;
    anyhow::ensure!(v.len() == 3, "prev_action has {} values", v.len());
    Ok([v[0], v[1], v[2]])
}

impl InLoop {
    /// The module of agent folder `dir` (`dynamics.*`, `dynamics_encoder.*`), for
    /// `num_envs` envs whose rows are `p_max + 1`; its token width must be the
    /// policy's `d_model`.
    pub fn load(dir: &Path, num_envs: usize, p_max: usize, d_model: i64) -> anyhow::Result<Self> {
        let module = LearnedDynamics::load(dir, None)
            .map_err(|e| anyhow::anyhow!("finetune.dynamics {}: {e}", dir.display()))?;
        anyhow::ensure!(
            module.token_dim() as i64 == d_model,
            "finetune.dynamics {}: the module predicts {}-wide tokens, the policy's are {d_model}",
            dir.display(),
            module.token_dim()
        );
        Ok(Self {
            dir: dir.to_path_buf(),
            module,
            windows: (0..num_envs).map(|_| Vec::new()).collect(),
            rows: p_max as i64 + 1,
        })
    }

    fn encode(&self, obs: &Obs, i: i64) -> anyhow::Result<Tensor> {
        let img = obs.image.get(i);
        let s = img.size();
        let bytes = Vec::<u8>::try_from(&img.contiguous().view(-1))?;
        self.module
            .encode(&bytes, s[0] as usize, s[1] as usize)
            .map_err(anyhow::Error::msg)
    }

    /// The estimate on `obs` (every env's window plus this frame); `keep`:
    /// the frame stays in the windows (a rollout step), else it is only looked
    /// at (a value bootstrap on a final or next observation).
    pub fn estimate(&mut self, obs: &Obs, keep: bool) -> anyhow::Result<Estimate> {
        let n = self.windows.len();
        let (mut tokens, mut presence) = (Vec::with_capacity(n), Vec::with_capacity(n));
        for i in 0..n {
            let pair = (self.encode(obs, i as i64)?, prev_of(obs, i as i64)?);
            let window = &mut self.windows[i];
            window.push(pair);
            let (t, p) = self
                .module
                .estimate_window(window)
                .map_err(anyhow::Error::msg)
                .with_context(|| format!("the dynamics module on env {i}"))?;
            if !keep {
                window.pop();
            } else if window.len() > self.module.history_frames() {
                drop(window.remove(0));
            }
            tokens.push(Tensor::from_slice(&t).view([self.rows, -1]));
            presence.push(Tensor::from_slice(&p));
        }
        Ok(Estimate {
            tokens: Tensor::stack(&tokens, 0),
            presence: Tensor::stack(&presence, 0),
        })
    }

    /// Envs whose episode ended start an empty window.
    pub fn restart(&mut self, ended: &[bool]) {
        for (w, &e) in self.windows.iter_mut().zip(ended) {
            if e {
                w.clear();
            }
        }
    }

    /// A resumed run: env i's window from the observations its replay gave
    /// (the last is the current observation, which the next step adds).
    pub fn restore(&mut self, seen: &[Vec<Obs>]) -> anyhow::Result<()> {
        for (i, rows) in seen.iter().enumerate() {
            self.windows[i].clear();
            for o in &rows[..rows.len().saturating_sub(1)] {
                let pair = (self.encode(o, 0)?, prev_of(o, 0)?);
                self.windows[i].push(pair);
                if self.windows[i].len() > self.module.history_frames() {
                    drop(self.windows[i].remove(0));
                }
            }
        }
        Ok(())
    }
}

/// The module's files, copied into every checkpoint of a fine-tune with it in
/// the loop (the checkpoint is then a complete vision-only agent).
pub const MODULE_FILES: [&str; 4] = [
    "dynamics.json",
    "dynamics.safetensors",
    "dynamics_encoder.json",
    "dynamics_encoder.safetensors",
];

/// `policy/privileged.*` of the fine-tune's start and of the module's agent
/// must be the same tensors: the module predicts that MLP's tokens.
pub fn check_token_space(start: &Path, module_agent: &Path) -> anyhow::Result<()> {
    use visdyn_models::checkpoint::read_tensors;
    let map = |p: PathBuf| -> anyhow::Result<std::collections::HashMap<String, Tensor>> {
        Ok(read_tensors(&p)?.into_iter().collect())
    };
    let a = map(start.join("policy.safetensors"))?;
    let b = map(module_agent.join("policy.safetensors"))?;
    let names: Vec<&String> = a.keys().filter(|k| k.starts_with("privileged.")).collect();
    anyhow::ensure!(!names.is_empty(), "{}: no privileged MLP", start.display());
    let differ: Vec<&str> = names
        .iter()
        .filter(|k| b.get(**k).is_none_or(|t| !t.equal(&a[**k])))
        .map(|k| k.as_str())
        .collect();
    anyhow::ensure!(
        differ.is_empty(),
        "finetune.dynamics {}: its module predicts the tokens of another privileged MLP than \
         model.init_from {} has ({} differ: {})",
        module_agent.display(),
        start.display(),
        differ.len(),
        differ.join(", ")
    );
    Ok(())
}
