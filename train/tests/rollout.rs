//! One controller everywhere: phase 1's training-time evaluation flies the
//! episodes `train evaluate` flies from the agent's folder (the same seeds,
//! outcomes, gates, hits and times), both through `visdyn_train::rollout` on
//! the nodes' logic.

mod common;

use tch::Device;
use visdyn_train::agent::Agent;
use visdyn_train::env_pool::EnvPool;
use visdyn_train::evaluate::{evaluate, Ablation, EvalSpec};
use visdyn_train::phase1;
use visdyn_train::TrainConfig;

/// The shipped privileged agent, as a trainer's config and agent in memory.
fn shipped_privileged() -> (TrainConfig, Agent, std::path::PathBuf) {
    let dir = common::repo_root().join("models/shipped/privileged");
    let mut cfg = TrainConfig::load(&dir.join("phase1_config.toml")).unwrap();
    cfg.env.conditions = vec!["nominal".into()];
    cfg.env.condition_weights = Vec::new();
    let agent = Agent::new(&cfg, Device::Cpu).unwrap();
    phase1::load_weights(&agent, &dir).unwrap();
    (cfg, agent, dir)
}

#[test]
fn phase1_evaluation_flies_the_episodes_train_evaluate_flies_from_the_folder() {
    common::python();
    // paths inside the config (model.init_from) are relative to the repository root
    std::env::set_current_dir(common::repo_root()).unwrap();
    let (cfg, agent, dir) = shipped_privileged();
    let (first_seed, episodes) = (1000, 2);
    let mut pool = EnvPool::new(phase1::pool_spec(&cfg, 1)).unwrap();
    let trained = phase1::evaluate(&cfg, &agent, &mut pool, first_seed, episodes).unwrap();
    pool.close();
    let direct = evaluate(&EvalSpec {
        agent: &dir,
        variant: "privileged",
        condition: "nominal",
        first_seed,
        episodes,
        num_envs: 1,
        sim: cfg.sim_json(),
        dinov2_weights: None,
        ablation: Ablation::none(),
    })
    .unwrap();

    assert_eq!(trained.episodes.len(), episodes as usize);
    assert_eq!(direct.len(), episodes as usize);
    for (t, d) in trained.episodes.iter().zip(&direct) {
        assert_eq!(
            (t.seed, &t.outcome, t.gates_passed, t.hits, t.time_s),
            (d.seed, &d.outcome, d.gates_passed, d.hits, d.time_s),
            "seed {}",
            t.seed
        );
    }
    // flights that went somewhere: the agent passes gates on these seeds
    assert!(direct.iter().any(|d| d.gates_passed >= 2), "{direct:?}");
}
