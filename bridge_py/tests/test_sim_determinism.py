"""Exact determinism: the same seed and actions give bit-identical episodes."""

import hashlib

import numpy as np

from visdyn_bridge.sim import SimConfig, World, with_overrides

ACTIONS = [
    (1.5 + np.sin(0.1 * t), 0.8 * np.sin(0.07 * t), 0.4 * np.cos(0.05 * t)) for t in range(90)
]


def busy_config() -> SimConfig:
    # everything random switched on: projectiles often, wind, lighting, scenery
    return with_overrides(
        SimConfig(),
        {
            "projectiles.launch_rate_hz": 6.0,
            "projectiles.first_launch_s": 0.2,
            "reward.on_hit": "penalize",
            "condition_pool": ["nominal", "wind", "lighting", "scenery", "all"],
        },
    )


def run(world: World, seed: int) -> tuple[str, list[float]]:
    h = hashlib.sha256()
    obs = world.reset(seed)
    rewards = []
    for k in (obs.image, obs.privileged, obs.privileged_mask, obs.prev_action):
        h.update(k.tobytes())
    for a in ACTIONS:
        r = world.step(a)
        o = r.observation
        for k in (o.image, o.privileged, o.privileged_mask, o.prev_action):
            h.update(k.tobytes())
        rewards.append(r.reward)
        if r.terminated or r.truncated:
            break
    return h.hexdigest(), rewards


def test_same_seed_and_actions_give_bit_identical_observations_and_rewards():
    w = World(busy_config())
    try:
        first = run(w, 11)
        run(w, 12)  # something else in between must not matter
        again = run(w, 11)
        assert first == again
        assert len(first[1]) > 10
    finally:
        w.close()


def test_two_worlds_in_one_process_agree_bit_for_bit():
    a, b = World(busy_config()), World(busy_config())
    try:
        ha = run(a, 5)
        hb = run(b, 5)
        assert ha == hb
    finally:
        a.close()
        b.close()


def test_different_seeds_give_different_episodes():
    w = World(busy_config())
    try:
        assert run(w, 1)[0] != run(w, 2)[0]
    finally:
        w.close()


def test_the_course_does_not_depend_on_the_condition_preset():
    w = World(SimConfig())
    try:
        w.reset(9, condition="nominal")
        nominal = list(w.gates)
        w.reset(9, condition="all")
        assert w.gates == nominal
    finally:
        w.close()
