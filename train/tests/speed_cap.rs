//! The speed cap a policy is trained with goes into its checkpoint: the sim
//! config's `control.speed_cap_mps`, by default the system's one cap
//! (`visdyn_msgs::limits::SPEED_CAP_MPS`, from `msgs/topics.toml`).

mod common;

use visdyn_train::phase1::speed_cap;
use visdyn_train::TrainConfig;

fn smoke() -> String {
    std::fs::read_to_string(common::repo_root().join("train/configs/smoke.toml")).unwrap()
}

#[test]
fn the_policy_config_carries_the_sim_configs_speed_cap() {
    let default = TrainConfig::from_toml(&smoke(), "smoke.toml").unwrap();
    assert_eq!(
        default.policy_config().speed_cap_mps,
        visdyn_msgs::limits::SPEED_CAP_MPS
    );
    let slower = smoke().replace("[sim]\n", "[sim]\ncontrol = { speed_cap_mps = 2.0 }\n");
    let slower = TrainConfig::from_toml(&slower, "slower.toml").unwrap();
    assert_eq!(speed_cap(&slower), 2.0);
    assert_eq!(slower.policy_config().speed_cap_mps, 2.0);
}
