"""Closed-loop learnability of the scripted expert's dodge: DAgger with an MLP.

``dodge_probe.py`` scores a fit per step; this flies it. A small MLP policy
(the policy's non-image inputs: privileged rows, mask, previous action ->
velocity command; no image, like B3 in phase 1) is trained by DAgger on one
expert variant (``--dodge-rule``, ``--dodge-band``), then flies ``--eval``
seeded episodes (seeds from ``--eval-seed0``, nominal, heading frame, camera
off) on its own. Iteration 0 is the expert with N(0, ``--noise``) on the flown
action; iterations 1.. fly the learner (labels: the expert's action on the
learner's states; all data aggregated; the MLP refitted from its last weights).
Prints one JSON line: the expert's and the learner's gate success rate, share
of episodes with a hit, crash rate, and the learner's on-policy squared
error on dodge / steering steps.

    python scripts/dodge_dagger.py [--dodge-rule search] [--dodge-band 0.0]
        [--episodes 30] [--iterations 5] [--eval 100]
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np
import torch

from visdyn_bridge.sim import Expert, SimConfig, World, fly_expert, with_overrides


def features(obs) -> np.ndarray:
    return np.r_[obs.privileged, obs.privileged_mask, obs.prev_action].astype(np.float32)


class Learner:
    def __init__(self, dim: int, seed: int) -> None:
        torch.manual_seed(seed)
        self.net = torch.nn.Sequential(
            torch.nn.Linear(dim, 256),
            torch.nn.GELU(),
            torch.nn.Linear(256, 256),
            torch.nn.GELU(),
            torch.nn.Linear(256, 3),
        )
        self.opt = torch.optim.Adam(self.net.parameters(), lr=1e-3)
        self.mu = np.zeros(dim, np.float32)
        self.sd = np.ones(dim, np.float32)
        self.gen = torch.Generator().manual_seed(seed)

    def fit(self, x: np.ndarray, y: np.ndarray, w: np.ndarray, steps: int) -> None:
        self.mu, self.sd = x.mean(0), x.std(0) + 1e-6
        xt = torch.from_numpy((x - self.mu) / self.sd)
        yt, wt = torch.from_numpy(y), torch.from_numpy(w)
        for g in self.opt.param_groups:
            g["lr"] = 1e-3
        sched = torch.optim.lr_scheduler.CosineAnnealingLR(self.opt, steps)
        for _ in range(steps):
            idx = torch.randint(len(xt), (256,), generator=self.gen)
            se = ((self.net(xt[idx]) - yt[idx]) ** 2).sum(1)
            loss = (se * wt[idx]).sum() / wt[idx].sum()
            self.opt.zero_grad()
            loss.backward()
            self.opt.step()
            sched.step()

    def act(self, f: np.ndarray) -> np.ndarray:
        with torch.no_grad():
            x = torch.from_numpy(((f - self.mu) / self.sd)[None])
            return self.net(x)[0].numpy()


class RateLimit:
    """cmd_vel_node's acceleration limit (``visdyn_nodes::cmd_vel``): the
    command changes by at most ``max_accel * dt`` per tick; 0: off."""

    def __init__(self, max_accel_mps2: float, rate_hz: float) -> None:
        self.step = max_accel_mps2 / rate_hz
        self.last = np.zeros(3)

    def __call__(self, v: np.ndarray) -> np.ndarray:
        if self.step <= 0.0:
            return v
        d = v - self.last
        n = float(np.linalg.norm(d))
        if n > self.step:
            v = self.last + d * (self.step / n)
        self.last = np.asarray(v, np.float64)
        return v


def fly_learner(
    world: World, expert: Expert, learner: Learner, seed: int, cap: float, accel: float = 0.0
):
    """One episode on the learner; yields (features, expert label, dodge flag, flown)."""
    obs = world.reset(seed)
    limit = RateLimit(accel, 30.0)
    while True:
        f = features(obs)
        label = expert.act(world.truth())
        a = learner.act(f)
        n = float(np.linalg.norm(a))
        if n > cap:
            a = a * (cap / n)
        a = limit(a)
        res = world.step(np.asarray(a, np.float32))
        yield f, label, expert.dodging, a, res
        obs = res.observation
        if res.terminated or res.truncated:
            return


def fly_expert_limited(world: World, expert: Expert, seed: int, accel: float) -> dict:
    """One episode of the expert, its commands through the rate limit; its stats."""
    world.reset(seed)
    limit = RateLimit(accel, 30.0)
    while True:
        res = world.step(np.asarray(limit(expert.act(world.truth())), np.float32))
        if res.terminated or res.truncated:
            return res.info["episode"]


def score(infos: list[dict]) -> dict:
    n = len(infos)
    return {
        "gates": round(
            sum(e["gates_passed"] for e in infos) / sum(e["gate_count"] for e in infos), 3
        ),
        "hit": round(sum(e["hits"] > 0 for e in infos) / n, 3),
        "crash": round(sum(e["outcome"] == "crash" for e in infos) / n, 3),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--dodge-rule", choices=("search", "escape", "up", "steer"), default="search")
    ap.add_argument("--dodge-band", type=float, default=0.0)
    ap.add_argument("--episodes", type=int, default=30, help="episodes per DAgger iteration")
    ap.add_argument("--iterations", type=int, default=5, help="DAgger iterations after the first")
    ap.add_argument("--seed0", type=int, default=7000)
    ap.add_argument("--noise", type=float, default=0.5)
    ap.add_argument("--dodge-weight", type=float, default=4.0)
    ap.add_argument("--steps", type=int, default=3000, help="Adam steps per fit")
    ap.add_argument("--eval", type=int, default=100)
    ap.add_argument("--eval-seed0", type=int, default=5000)
    ap.add_argument(
        "--accel-limit",
        type=float,
        default=0.0,
        help="m/s^2: cmd_vel_node's rate limit (15 in the graph) on the evaluation flights of"
        " the learner and the expert (and, with --train-accel-limit, on the learner's"
        " training flights); 0: off",
    )
    ap.add_argument("--train-accel-limit", action="store_true")
    args = ap.parse_args()
    torch.set_num_threads(1)
    t0 = time.time()
    cfg = with_overrides(SimConfig(), {"camera.enabled": False, "control.command_frame": "heading"})
    cap = cfg.control.speed_cap_mps
    world = World(cfg)
    expert = Expert(cfg, dodge_rule=args.dodge_rule, dodge_band_m=args.dodge_band)
    rng = np.random.default_rng(args.seed0)
    xs, ys, ds = [], [], []
    seed = args.seed0
    try:
        for _ in range(args.episodes):
            for st in fly_expert(world, expert, seed, noise_mps=args.noise, rng=rng):
                xs.append(features(st.observation))
                ys.append(st.action)
                ds.append(st.dodging)
            seed += 1
        learner = Learner(len(xs[0]), args.seed0)
        on_policy = {}
        for it in range(args.iterations + 1):
            x, y, d = np.asarray(xs), np.asarray(ys, np.float32), np.asarray(ds)
            w = np.where(d, args.dodge_weight, 1.0).astype(np.float32)
            learner.fit(x, y, w, args.steps)
            if it == args.iterations:
                break
            se_d, se_s = [], []
            for _ in range(args.episodes):
                train_accel = args.accel_limit if args.train_accel_limit else 0.0
                for f, label, dodging, a, _res in fly_learner(
                    world, expert, learner, seed, cap, train_accel
                ):
                    xs.append(f)
                    ys.append(label)
                    ds.append(dodging)
                    (se_d if dodging else se_s).append(float(((a - label) ** 2).sum()))
                seed += 1
            on_policy = {
                "se_dodge": round(float(np.mean(se_d)), 3) if se_d else None,
                "se_steer": round(float(np.mean(se_s)), 3),
            }
        learned, flown_by_expert = [], []
        for s in range(args.eval_seed0, args.eval_seed0 + args.eval):
            *_, last = fly_learner(world, expert, learner, s, cap, args.accel_limit)
            learned.append(last[-1].info["episode"])
            flown_by_expert.append(fly_expert_limited(world, expert, s, args.accel_limit))
    finally:
        world.close()
    print(
        json.dumps(
            {
                "dodge_rule": args.dodge_rule,
                "dodge_band_m": args.dodge_band,
                "accel_limit_mps2": args.accel_limit,
                "train_accel_limit": args.train_accel_limit,
                "episodes_per_iteration": args.episodes,
                "iterations": args.iterations,
                "samples": len(xs),
                "dodge_frac": round(float(np.mean(ds)), 4),
                "expert": score(flown_by_expert),
                "learner": score(learned),
                "learner_last_iteration": on_policy,
                "eval_seeds": [args.eval_seed0, args.eval_seed0 + args.eval - 1],
                "wall_s": round(time.time() - t0, 1),
            }
        )
    )


if __name__ == "__main__":
    main()
