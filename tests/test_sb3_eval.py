"""bench-ppo's SB3 evaluation (bench/sb3_env.py ``fly``): the fixed episodes
dealt over env processes and flown on one batched predict are the episodes
flown one by one, each its own seed's.

SB3 runs in a child process, as in the benchmark: torch's import (triton's
through torch._dynamo) crashed in the suite's pytest process beside the
modules loaded before it."""

import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "bench"))

import sb3_env  # noqa: E402

CHILD = r"""
import json, sys, tomllib
sys.path.insert(0, sys.argv[1] + "/bench")
import torch
torch.set_num_threads(1)
import ppo_time_to_90, sb3_env
from stable_baselines3 import PPO
from stable_baselines3.common.vec_env import SubprocVecEnv

if __name__ == "__main__":
    sim = tomllib.loads(open(sys.argv[1] + "/train/configs/phase1_reduced.toml").read())["sim"]
    sim["time_limit_s"] = 3.0  # short episodes: the test is about which ones
    one = sb3_env.env(sim, image_only=True)
    model = PPO("CnnPolicy", one, n_steps=64, device="cpu", seed=3, verbose=0)
    seeds = list(range(1_000_000, 1_000_005))
    by_one = {}
    for s in seeds:
        obs, _ = one.reset(seed=s)
        while True:
            a, _ = model.predict(obs, deterministic=True)
            obs, _, term, trunc, info = one.step(a)
            if term or trunc:
                by_one[s] = info["visdyn_episode"]
                break
    shares = ppo_time_to_90.eval_shares(seeds[0], len(seeds), 2)
    venv = SubprocVecEnv(
        [sb3_env.eval_env_factory(sim, True, s) for s in shares], start_method="spawn"
    )
    try:
        dealt = sb3_env.fly(model, venv, shares)
        again = sb3_env.fly(model, venv, shares)  # restart() rewinds each env's list
        try:
            sb3_env.fly(model, venv, shares[:1])
            wrong = None
        except ValueError as e:
            wrong = str(e)
    finally:
        venv.close()
    print(json.dumps({"by_one": by_one, "dealt": dealt, "again": again, "wrong": wrong}))
"""

KEYS = ("seed", "outcome", "steps", "gates_passed", "time_s")


@pytest.mark.slow
def test_dealt_episodes_are_the_one_by_one_episodes():
    pytest.importorskip("stable_baselines3")
    proc = subprocess.run(
        [sys.executable, "-c", CHILD, str(ROOT)], capture_output=True, text=True, timeout=300
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    r = json.loads(proc.stdout.strip().splitlines()[-1])
    by_one, dealt, again = r["by_one"], r["dealt"], r["again"]
    seeds = [str(s) for s in range(1_000_000, 1_000_005)]
    assert sorted(dealt) == sorted(again) == sorted(by_one) == seeds
    for s in seeds:
        assert dealt[s]["seed"] == int(s)
        for k in KEYS:
            assert dealt[s][k] == by_one[s][k] == again[s][k], (s, k)
        # a batch of 2 through the CNN rounds differently from a batch of 1
        assert dealt[s]["return"] == pytest.approx(by_one[s]["return"], rel=1e-4, abs=1e-6)
        assert again[s]["return"] == dealt[s]["return"]
    assert r["wrong"] == "2 envs for 1 shares of seeds"


def test_an_evaluation_env_needs_a_seed():
    with pytest.raises(ValueError, match="at least one seed"):
        sb3_env.SeedList(None, [])
