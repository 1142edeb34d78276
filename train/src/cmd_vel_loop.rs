//! Training through `cmd_vel_node`'s safety layer (`env.cmd_vel_safety`).
//!
//! The nodes fly a policy's velocity target through [`CmdVelSafety`] (the speed
//! clamp and the acceleration limit) and so does every evaluation
//! ([`crate::rollout`]); without this, training sends the target to the
//! simulator raw, and a policy learns on dynamics it never flies. With it, each
//! training env's target goes through its own safety layer, as the nodes'
//! does, and the policy's `prev_action` input is its own previous target (what
//! `policy_node` feeds back), not the limited command the simulator got.
//!
//! Exact resume: the layer's only state between ticks is the last command it
//! sent, which is the last action of the env's cursor (the pool records what
//! it sent), so every tick starts from that command ([`CmdVelSafety::resume_from`])
//! and a resumed run ticks exactly as the uninterrupted one. The previous
//! targets are kept in the checkpoint ([`crate::run::CheckpointState::prev_targets`]).
use tch::Tensor;
use visdyn_nodes::cmd_vel::{CmdVelConfig, CmdVelSafety};

use crate::env_pool::EnvCursor;
use crate::rollout::DT_SECS;

/// One safety layer per training env, with the default limits (those of
/// `visdyn.params.yaml`, as the evaluation uses).
pub struct CmdVelLoop {
    safety: Vec<CmdVelSafety>,
    /// The command each env flew last (zeros at an episode's start).
    last_sent: Vec<[f32; 3]>,
    /// The policy's (or DAgger's expert's) target of each env's last step.
    prev_targets: Vec<[f32; 3]>,
    /// Steps into each env's episode (the targets' stamps).
    steps: Vec<u64>,
}

impl CmdVelLoop {
    pub fn new(num_envs: usize) -> anyhow::Result<Self> {
        let safety = (0..num_envs)
            .map(|_| CmdVelSafety::new(CmdVelConfig::default()))
            .collect::<Result<Vec<_>, _>>()?;
        Ok(Self {
            safety,
            last_sent: vec![[0.0; 3]; num_envs],
            prev_targets: vec![[0.0; 3]; num_envs],
            steps: vec![0; num_envs],
        })
    }

    /// A resumed run's layers: each env's last command from its cursor (the
    /// actions replayed since its episode's reset), its last target from the
    /// checkpoint.
    pub fn restore(
        &mut self,
        cursors: &[EnvCursor],
        prev_targets: &[[f32; 3]],
    ) -> anyhow::Result<()> {
        let n = self.safety.len();
        anyhow::ensure!(
            cursors.len() == n && prev_targets.len() == n,
            "the checkpoint has {} env cursors and {} previous targets (env.cmd_vel_safety); \
             this run has {n} envs",
            cursors.len(),
            prev_targets.len()
        );
        for (i, c) in cursors.iter().enumerate() {
            self.last_sent[i] = c.actions.last().copied().unwrap_or([0.0; 3]);
            self.steps[i] = c.actions.len() as u64;
        }
        self.prev_targets = prev_targets.to_vec();
        Ok(())
    }

    /// The commands the simulator flies for these targets (one per env).
    pub fn filter(&mut self, targets: &[[f32; 3]]) -> anyhow::Result<Vec<[f32; 3]>> {
        anyhow::ensure!(
            targets.len() == self.safety.len(),
            "{} targets for {} envs",
            targets.len(),
            self.safety.len()
        );
        let mut sent = Vec::with_capacity(targets.len());
        for (i, target) in targets.iter().enumerate() {
            let s = &mut self.safety[i];
            s.resume_from(self.last_sent[i].map(f64::from));
            let t = self.steps[i] as f64 * DT_SECS;
            s.on_target(&crate::evaluate::twist(*target, t), t)
                .map_err(|e| anyhow::anyhow!("env {i}: {e}"))?;
            let (cmd, _) = s.tick(t);
            let cmd = [
                cmd.linear.x as f32,
                cmd.linear.y as f32,
                cmd.linear.z as f32,
            ];
            self.last_sent[i] = cmd;
            self.prev_targets[i] = *target;
            self.steps[i] += 1;
            sent.push(cmd);
        }
        Ok(sent)
    }

    /// Envs whose episode ended start the next one at rest, with no previous target.
    pub fn restart(&mut self, ends: &[bool]) {
        for (i, &end) in ends.iter().enumerate() {
            if end {
                self.last_sent[i] = [0.0; 3];
                self.prev_targets[i] = [0.0; 3];
                self.steps[i] = 0;
            }
        }
    }

    /// The policy's `prev_action` input, `(num_envs, 3)`.
    pub fn prev_actions(&self) -> Tensor {
        let flat: Vec<f32> = self.prev_targets.iter().flatten().copied().collect();
        Tensor::from_slice(&flat).reshape([self.prev_targets.len() as i64, 3])
    }

    /// For the checkpoint.
    pub fn prev_targets(&self) -> &[[f32; 3]] {
        &self.prev_targets
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn cursor(actions: Vec<[f32; 3]>) -> EnvCursor {
        EnvCursor {
            first_seed: 0,
            episode_index: 0,
            episode_seed: 0,
            actions,
        }
    }

    #[test]
    fn a_restored_loop_ticks_as_the_uninterrupted_one() {
        let targets = [[3.0, 0.0, 0.0], [-3.0, 1.0, 0.5]];
        let mut flown = CmdVelLoop::new(2).unwrap();
        let mut sent = vec![Vec::new(), Vec::new()];
        for _ in 0..5 {
            for (i, c) in flown.filter(&targets).unwrap().into_iter().enumerate() {
                sent[i].push(c);
            }
        }
        // the limit acted: 0.5 m/s per tick from rest
        assert!((sent[0][0][0] - 0.5).abs() < 1e-6, "{:?}", sent[0][0]);
        let cursors: Vec<_> = sent.into_iter().map(cursor).collect();
        let mut resumed = CmdVelLoop::new(2).unwrap();
        resumed.restore(&cursors, flown.prev_targets()).unwrap();
        assert!(resumed.prev_actions().equal(&flown.prev_actions()));
        let next = [[0.0, 2.0, 0.0], [1.0, 1.0, 1.0]];
        assert_eq!(resumed.filter(&next).unwrap(), flown.filter(&next).unwrap());
        // an ended episode starts at rest, with no previous target
        flown.restart(&[true, false]);
        assert_eq!(flown.prev_targets()[0], [0.0; 3]);
        assert_eq!(flown.prev_targets()[1], next[1]);
    }

    #[test]
    fn wrong_counts_and_non_finite_targets_are_refused() {
        let mut l = CmdVelLoop::new(2).unwrap();
        let e = l.filter(&[[0.0; 3]]).unwrap_err().to_string();
        assert!(e.contains("1 targets for 2 envs"), "{e}");
        let e = l
            .restore(&[cursor(vec![])], &[[0.0; 3]])
            .unwrap_err()
            .to_string();
        assert!(e.contains("1 env cursors") && e.contains("2 envs"), "{e}");
        let e = l
            .filter(&[[0.0; 3], [f32::NAN, 0.0, 0.0]])
            .unwrap_err()
            .to_string();
        assert!(e.contains("env 1") && e.contains("non-finite"), "{e}");
    }
}
