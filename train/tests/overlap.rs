//! `ppo.overlap`: each PPO update beside the next iteration's rollout, which
//! flies a copy of the policy from before the update. The overlapped
//! iterations are those `phase1::overlaps` names (none into a checkpoint, the
//! imitation iterations or the switch; evaluations between), their batches are
//! marked lagged and weighted (decoupled PPO: the weights differ from 1, so
//! the rollout flew the policy from before the update), every env step is
//! counted once, and a run killed with SIGKILL resumes bit for bit.

mod common;

use visdyn_train::phase1::overlaps;

fn overlapped(iterations: u64) -> visdyn_train::TrainConfig {
    let mut cfg = common::smoke_with_imitation(iterations);
    cfg.ppo.overlap = true;
    cfg.run.checkpoint_every = 3;
    cfg.eval.every = 5;
    cfg
}

#[test]
fn overlapped_iterations_are_the_named_ones_and_their_batches_are_lagged() {
    let iterations = 11;
    let cfg = overlapped(iterations);
    // imitation 1-2; checkpoints at 3, 6, 9, 11; evaluations at 5, 10, 11
    let want: Vec<u64> = (1..=iterations).filter(|&it| overlaps(&cfg, it)).collect();
    assert_eq!(want, vec![4, 5, 7, 8, 10]);
    let mut off = cfg.clone();
    off.ppo.overlap = false;
    assert!((1..=iterations).all(|it| !overlaps(&off, it)));

    let tmp =
        common::assert_resumes_bit_exact(&cfg, 4, &["policy.safetensors", "optimizer.safetensors"]);
    let metrics = tmp.path().join("runs/unbroken/metrics.csv");
    let lagged = common::csv_column(&metrics, "ppo/lagged");
    let weight = common::csv_column(&metrics, "ppo/behaviour_weight_max");
    for it in 1..=iterations {
        let i = (it - 1) as usize;
        // the batch of iteration it was collected during update it - 1
        let is_lagged = it > 1 && overlaps(&cfg, it - 1);
        assert_eq!(
            lagged[i],
            if is_lagged { "1" } else { "0" },
            "iteration {it}"
        );
        if is_lagged {
            // pi_prox / pi_behaviour: the update moved the policy, so some weight differs from 1
            let w: f64 = weight[i].parse().unwrap();
            assert!(w.is_finite() && w > 1.0, "iteration {it}: max weight {w}");
        } else {
            assert_eq!(weight[i], "", "iteration {it}");
        }
    }
    // every step counted once, in order
    let steps: Vec<u64> = common::csv_column(&metrics, "global_step")
        .iter()
        .map(|v| v.parse().unwrap())
        .collect();
    let per = cfg.batch_size() as u64;
    assert_eq!(
        steps,
        (1..=iterations).map(|it| it * per).collect::<Vec<_>>()
    );
}
