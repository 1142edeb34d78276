"""The simulator as stable-baselines3 sees it in ``make bench-ppo`` (the SB3
sides of ``ppo_time_to_90`` and the throughput reference), and the SB3 sides'
evaluation: the fixed evaluation episodes dealt over a few env processes and
flown with the policy's deterministic action. Needs gymnasium and
stable-baselines3 (the bench's extras), so ``ppo_time_to_90`` imports it only
in its SB3 child."""

from __future__ import annotations

import warnings

import gymnasium as gym


class ImageOnly(gym.ObservationWrapper):
    """The camera image alone (SB3's CnnPolicy)."""

    def __init__(self, env):
        super().__init__(env)
        self.observation_space = env.observation_space["image"]

    def observation(self, obs):
        return obs["image"]


class KeepStats(gym.Wrapper):
    """SB3's Monitor owns ``info["episode"]``: the simulator's goes to
    ``info["visdyn_episode"]``."""

    def step(self, action):
        obs, r, term, trunc, info = self.env.step(action)
        if "episode" in info:
            info = dict(info)
            info["visdyn_episode"] = info.pop("episode")
        return obs, r, term, trunc, info


def env(sim: dict, image_only: bool) -> gym.Env:
    """The simulator on the ``[sim]`` table ``sim``."""
    warnings.simplefilter("ignore")
    from visdyn_bridge.sim.config import SimConfig
    from visdyn_bridge.sim.env import VisdynEnv

    e = KeepStats(VisdynEnv(SimConfig.from_dict(sim)))
    return ImageOnly(e) if image_only else e


class SeedList(gym.Wrapper):
    """An evaluation env's share of the episodes: every reset (a VecEnv's
    auto-reset too) starts the next of its seeds, the last one again past the
    end; ``restart`` rewinds the list."""

    def __init__(self, env, seeds):
        if not seeds:
            raise ValueError("an evaluation env needs at least one seed")
        super().__init__(env)
        self.seeds, self.next = list(seeds), 0

    def restart(self):
        self.next = 0

    def reset(self, **kwargs):
        seed = self.seeds[min(self.next, len(self.seeds) - 1)]
        self.next += 1
        return self.env.reset(seed=seed)


def eval_env_factory(sim: dict, image_only: bool, seeds: list[int]):
    """A picklable constructor of one evaluation env (for ``SubprocVecEnv``)."""

    def f():
        return SeedList(env(sim, image_only), seeds)

    return f


def fly(model, vec_env, shares: list[list[int]]) -> dict[int, dict]:
    """Every seed of ``shares`` flown once on ``vec_env`` (env ``i`` built on
    ``shares[i]``), all envs stepping together on one batched
    ``model.predict(obs, deterministic=True)``; ``{seed: the simulator's
    episode record}``. An env past its share flies on uncounted until the
    others finish."""
    if vec_env.num_envs != len(shares):
        raise ValueError(f"{vec_env.num_envs} envs for {len(shares)} shares of seeds")
    vec_env.env_method("restart")
    obs = vec_env.reset()
    done = [0] * len(shares)
    out: dict[int, dict] = {}
    while any(d < len(s) for d, s in zip(done, shares, strict=True)):
        a, _ = model.predict(obs, deterministic=True)
        obs, _, dones, infos = vec_env.step(a)
        for i, d in enumerate(dones):
            if d and done[i] < len(shares[i]):
                out[shares[i][done[i]]] = infos[i]["visdyn_episode"]
                done[i] += 1
    return out
