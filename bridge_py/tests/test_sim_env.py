"""The Gymnasium environment: API conformance, bad actions, seeding, infos."""

import math
import warnings

import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from visdyn_bridge.sim import ActionClampWarning, SimConfig, VisdynEnv, with_overrides


@pytest.fixture
def env():
    e = VisdynEnv(with_overrides(SimConfig(), {"projectiles.first_launch_s": 0.2}))
    yield e
    e.close()


def test_gymnasium_env_checker_passes(env):
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no checker warnings either, except:
        # the action is a velocity in m/s on purpose (the ROS /cmd_vel unit), not [-1, 1]
        warnings.filterwarnings("ignore", message=".*symmetric and normalized space.*")
        # built directly, not through gymnasium.make (that path is the next test)
        warnings.filterwarnings("ignore", message=".*not having a spec.*")
        check_env(env, skip_render_check=False)


def test_the_env_is_registered_with_gymnasium_and_passes_the_checker_through_make():
    import gymnasium as gym

    e = gym.make("visdyn/VisdynSim-v0", render_mode="rgb_array")
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("error")
            warnings.filterwarnings("ignore", message=".*symmetric and normalized space.*")
            check_env(e.unwrapped)
        obs, _ = e.reset(seed=0)
        assert e.observation_space.contains(obs)
    finally:
        e.close()


def test_observations_have_the_documented_layout(env):
    obs, info = env.reset(seed=0)
    assert env.observation_space.contains(obs)
    assert obs["image"].shape == (64, 64, 3) and obs["image"].dtype == np.uint8
    assert obs["privileged"].shape == (4 * 9,) and obs["privileged"].dtype == np.float32
    assert obs["privileged_mask"].tolist() == [0.0, 0.0, 0.0, 1.0]
    gate = env.world.gates[0]
    row = obs["privileged"].reshape(4, 9)[3]
    assert row[:3] == pytest.approx(np.subtract(gate.centre, env.world.pos), abs=1e-5)
    assert row[6] == pytest.approx(math.dist(gate.centre, env.world.pos), abs=1e-5)
    assert row[7:] == pytest.approx((math.cos(gate.yaw), math.sin(gate.yaw)), abs=1e-6)
    assert info["seed"] == 0 and info["condition"] == "nominal"
    assert info["config"]["camera"]["width"] == 64


@pytest.mark.parametrize(
    "bad",
    [
        (np.nan, 0.0, 0.0),
        (np.inf, -np.inf, 1.0),
        (50.0, 0.0, -50.0),
    ],
)
def test_bad_actions_are_clamped_with_a_warning_and_never_reach_the_physics(env, bad):
    env.reset(seed=1)
    with pytest.warns(ActionClampWarning):
        obs, reward, term, trunc, info = env.step(np.array(bad, dtype=np.float32))
    cap = env.config.control.speed_cap_mps
    applied = obs["prev_action"]
    assert np.all(np.isfinite(applied)) and np.linalg.norm(applied) <= cap + 1e-6
    for x in (*env.world.pos, *env.world.vel, *env.world.ang_vel, reward):
        assert math.isfinite(x)
    assert np.all(np.isfinite(obs["privileged"]))
    if np.isnan(bad[0]):
        assert applied[0] == 0.0
    assert env.world.stats.actions_clamped == 1


def test_in_range_actions_pass_unchanged_without_a_warning(env):
    env.reset(seed=1)
    with warnings.catch_warnings():
        warnings.simplefilter("error", ActionClampWarning)
        obs, *_ = env.step(np.array([1.0, -0.5, 0.25], dtype=np.float32))
    assert obs["prev_action"].tolist() == [1.0, -0.5, 0.25]


def test_a_wrongly_shaped_action_is_rejected(env):
    env.reset(seed=1)
    with pytest.raises(ValueError, match="3 elements"):
        env.step(np.zeros(4))


def test_reset_without_a_seed_continues_a_reproducible_seed_stream():
    a = VisdynEnv(SimConfig())
    b = VisdynEnv(SimConfig())
    try:
        seeds_a = [a.reset(seed=42)[1]["seed"]] + [a.reset()[1]["seed"] for _ in range(3)]
        seeds_b = [b.reset(seed=42)[1]["seed"]] + [b.reset()[1]["seed"] for _ in range(3)]
        assert seeds_a == seeds_b and len(set(seeds_a)) == 4
        # a seed from the stream replays its episode exactly
        obs_stream, _ = a.reset()
        seed = a.world.seed
        obs_direct, _ = b.reset(seed=seed)
        assert np.array_equal(obs_stream["image"], obs_direct["image"])
    finally:
        a.close()
        b.close()


def test_the_condition_can_be_chosen_per_episode_and_unknown_options_fail(env):
    _, info = env.reset(seed=3, options={"condition": "lighting"})
    assert info["condition"] == "lighting"
    with pytest.raises(ValueError, match="unknown options"):
        env.reset(seed=3, options={"weather": "rain"})


def test_the_final_info_carries_the_episode_statistics():
    e = VisdynEnv(with_overrides(SimConfig(), {"time_limit_s": 0.5}))
    try:
        e.reset(seed=8)
        for _ in range(15):
            _, _, term, trunc, info = e.step(np.zeros(3, np.float32))
        assert trunc and not term
        ep = info["episode"]
        for key in (
            "outcome",
            "gates_passed",
            "time_between_gates_s",
            "mean_time_between_gates_s",
            "hits",
            "seed",
            "condition",
            "config",
            "return",
        ):
            assert key in ep
        assert ep["outcome"] == "timeout" and ep["seed"] == 8 and ep["steps"] == 15
    finally:
        e.close()


def test_render_returns_the_onboard_frame():
    e = VisdynEnv(render_mode="rgb_array")
    try:
        obs, _ = e.reset(seed=0)
        assert np.array_equal(e.render(), obs["image"])
    finally:
        e.close()
    with pytest.raises(ValueError, match="render_mode"):
        VisdynEnv(render_mode="human")
