"""The vectorized env: matches single envs bit for bit, batches, fails clearly."""

import os
import signal
import time

import numpy as np
import pytest

from visdyn_bridge.sim import SimConfig, VisdynEnv, WorkerDiedError, make_vec_env, with_overrides

# short episodes so an autoreset happens within the test
CFG = with_overrides(
    SimConfig(),
    {
        "time_limit_s": 0.5,
        "projectiles.first_launch_s": 0.0,
        "projectiles.launch_rate_hz": 4.0,
        "reward.on_hit": "penalize",
    },
)
STEPS = 40  # > 2 episodes of 15 steps


def actions(t: int, n: int) -> np.ndarray:
    return np.array(
        [[0.8 * np.sin(0.2 * t + i), 0.5 * np.cos(0.1 * t + i), 0.2] for i in range(n)],
        dtype=np.float32,
    )


def single_rollout(seed: int, index: int, n: int):
    env = VisdynEnv(CFG)
    try:
        obs, _ = env.reset(seed=seed)
        out = [obs]
        rewards, dones = [], []
        for t in range(STEPS):
            o, r, term, trunc, _ = env.step(actions(t, n)[index])
            rewards.append(r)
            dones.append(term or trunc)
            if term or trunc:
                o, _ = env.reset()
            out.append(o)
        return out, rewards, dones
    finally:
        env.close()


def test_the_vector_env_matches_single_envs_for_the_same_seeds_across_autoresets():
    n = 2
    venv = make_vec_env(n, CFG, seed=100)
    try:
        obs, infos = venv.reset()
        assert obs["image"].shape == (n, 64, 64, 3)
        assert list(infos["seed"]) == [100, 101]
        batches = [obs]
        rewards, dones, final_infos = [], [], []
        for t in range(STEPS):
            o, r, term, trunc, info = venv.step(actions(t, n))
            batches.append(o)
            rewards.append(r)
            dones.append(term | trunc)
            if "final_info" in info:
                final_infos.append(info)
        assert venv.observation_space.contains(batches[-1])
    finally:
        venv.close()
    assert final_infos, "expected an autoreset"
    for i in range(n):
        ref_obs, ref_rew, ref_done = single_rollout(100 + i, i, n)
        for t, ref in enumerate(ref_obs):
            for key in ref:
                assert np.array_equal(batches[t][key][i], ref[key]), (i, t, key)
        assert [float(r[i]) for r in rewards] == ref_rew
        assert [bool(d[i]) for d in dones] == ref_done
    # the finished episode's last observation and statistics come with the autoreset
    info = final_infos[0]
    i = int(np.flatnonzero(info["_final_info"])[0])
    assert info["final_obs"][i]["image"].shape == (64, 64, 3)
    assert info["final_info"]["episode"]["outcome"][i] == "timeout"


def test_a_dead_worker_is_a_clear_error_and_closes_the_rest():
    venv = make_vec_env(2, CFG, seed=0)
    try:
        venv.reset()
        victim = venv._procs[1]
        os.kill(victim.pid, signal.SIGKILL)
        victim.join(timeout=5)
        with pytest.raises(WorkerDiedError, match=r"worker 1 \(pid \d+\) died"):
            venv.step(actions(0, 2))
        assert venv.closed
    finally:
        venv.close()


def test_close_stops_every_worker():
    venv = make_vec_env(2, CFG, seed=0)
    venv.reset()
    procs = list(venv._procs)
    venv.close()
    deadline = time.monotonic() + 5
    while any(p.is_alive() for p in procs) and time.monotonic() < deadline:
        time.sleep(0.05)
    assert not any(p.is_alive() for p in procs)
    with pytest.raises(RuntimeError, match="closed"):
        venv.step(actions(0, 2))


def test_a_wrongly_shaped_batch_of_actions_is_rejected():
    venv = make_vec_env(1, CFG, seed=0)
    try:
        venv.reset()
        with pytest.raises(ValueError, match=r"shape \(1, 3\)"):
            venv.step(np.zeros((2, 3), np.float32))
    finally:
        venv.close()
