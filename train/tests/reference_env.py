"""Reference for train/tests/env_pool.rs: a plain VisdynEnv per seed, stepped with
the given actions, printing what the EnvPool must reproduce (JSON on stdout).

usage: reference_env.py SIM_JSON SEED0 NUM_ENVS STEPS
"experts": the scripted expert's action for the observation after each step (the
next episode's first where one ended), "first_expert" for the first; the labels of
an EnvPool started with expert_labels; "dodges" / "first_dodge": whether that
action was a dodge (the expert's flag, the pool's expert_dodging).
Actions: env i at step t gets (0.5 * sin(0.1 t + i), 0.3, 0.1 * cos(0.2 t)).
"""

import json
import math
import sys

import numpy as np

from visdyn_bridge.sim.config import SimConfig
from visdyn_bridge.sim.env import VisdynEnv
from visdyn_bridge.sim.expert import Expert


def action(i: int, t: int) -> list[float]:
    return [0.5 * math.sin(0.1 * t + i), 0.3, 0.1 * math.cos(0.2 * t)]


def main() -> None:
    sim, seed0, n, steps = (
        json.loads(sys.argv[1]),
        int(sys.argv[2]),
        int(sys.argv[3]),
        int(sys.argv[4]),
    )
    out = []
    for i in range(n):
        cfg = SimConfig.from_dict(sim)
        env = VisdynEnv(cfg)
        expert = Expert(cfg)
        obs, info = env.reset(seed=seed0 + i)
        rec = {
            "first_privileged": obs["privileged"].tolist(),
            "first_image_sum": int(obs["image"].astype(np.int64).sum()),
            "rewards": [],
            "ends": [],
            "episodes": [],
            "final_privileged": [],
            "next_first_privileged": [],
            "last_image_sum": 0,
            "first_expert": expert.act(env.world.truth()).tolist(),
            "first_dodge": expert.dodging,
            "experts": [],
            "dodges": [],
        }
        for t in range(steps):
            obs, r, term, trunc, info = env.step(np.array(action(i, t), np.float32))
            rec["rewards"].append(float(r))
            rec["ends"].append(bool(term or trunc))
            if term or trunc:
                ep = info["episode"]
                rec["episodes"].append(
                    {
                        "seed": ep["seed"],
                        "outcome": ep["outcome"],
                        "return": ep["return"],
                        "steps": ep["steps"],
                    }
                )
                rec["final_privileged"].append(obs["privileged"].tolist())
                obs, _ = env.reset()
                rec["next_first_privileged"].append(obs["privileged"].tolist())
            rec["experts"].append(expert.act(env.world.truth()).tolist())
            rec["dodges"].append(expert.dodging)
        rec["last_image_sum"] = int(obs["image"].astype(np.int64).sum())
        rec["last_privileged"] = obs["privileged"].tolist()
        env.close()
        out.append(rec)
    print(json.dumps(out))


if __name__ == "__main__":
    main()
