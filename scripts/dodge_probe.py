"""How learnable the scripted expert's dodge is from what the policy reads.

The expert flies ``--episodes`` seeded episodes of the full task (camera off,
heading frame) with Gaussian noise on the flown action (``--noise`` m/s, so
that the states are DAgger-like rather than the expert's own line), and every
step records the policy's non-image inputs (privileged rows, mask, previous
action), the expert's action and its dodge flag. An MLP (rows + mask +
previous action -> action; weighted MSE, dodge steps x ``--dodge-weight``) is
fitted on 3/4 of the episodes and scored on the rest: the squared error (m/s,
summed over vx, vy, vz) on the held-out dodge steps and gate-steering steps
apart, the numbers phase 1 logs as ``losses/imitation_se_dodge`` /
``losses/imitation_se_steer`` on its own batches. With ``--threat-features``
the MLP also gets, per projectile, the expert's own threat test (closest
approach distance minus the safety radius, and its time): if that closes the
gap, computing the threat is what is hard to learn; if not, the dodge
direction is. Prints one JSON line.

    python scripts/dodge_probe.py [--episodes 60] [--seed0 7000] [--threat-features]
        [--dodge-rule search|escape]
"""

from __future__ import annotations

import argparse
import json
import math
import time

import numpy as np
import torch

from visdyn_bridge.sim import Expert, SimConfig, World, fly_expert, with_overrides


def threat_features(expert: Expert, truth, p_max: int) -> list[float]:
    """Per projectile slot (nearest first, as the rows): the expert's closest
    approach within its horizon minus its safety radius (m), and its time (s)."""
    pd = truth.drone_position
    prs = sorted(truth.projectiles, key=lambda pr: math.dist(pr.position, pd))[:p_max]
    out = [0.0] * (2 * p_max)
    for i, pr in enumerate(prs):
        dist, t = expert.closest_approach(pr, truth)
        out[2 * i : 2 * i + 2] = (dist - expert.safety_radius(pr), t)
    return out


def collect(args) -> dict[str, np.ndarray]:
    cfg = with_overrides(SimConfig(), {"camera.enabled": False, "control.command_frame": "heading"})
    world = World(cfg)
    expert = Expert(cfg, dodge_rule=args.dodge_rule, dodge_band_m=args.dodge_band)
    rng = np.random.default_rng(args.seed0)
    rows, labels, dodges, episode, threats = [], [], [], [], []
    p_max = cfg.projectiles.max_in_flight
    try:
        for k, seed in enumerate(range(args.seed0, args.seed0 + args.episodes)):
            for st in fly_expert(world, expert, seed, noise_mps=args.noise, rng=rng):
                obs = st.observation
                rows.append(np.r_[obs.privileged, obs.privileged_mask, obs.prev_action])
                labels.append(st.action)
                dodges.append(st.dodging)
                episode.append(k)
                threats.append(threat_features(expert, st.truth, p_max))
    finally:
        world.close()
    return {
        "x": np.asarray(rows, np.float32),
        "y": np.asarray(labels, np.float32),
        "dodge": np.asarray(dodges, bool),
        "episode": np.asarray(episode),
        "threat": np.asarray(threats, np.float32),
    }


def fit(x_tr, y_tr, w_tr, x_te, steps: int, seed: int) -> np.ndarray:
    torch.manual_seed(seed)
    mu, sd = x_tr.mean(0), x_tr.std(0) + 1e-6
    xt = torch.from_numpy((x_tr - mu) / sd)
    yt, wt = torch.from_numpy(y_tr), torch.from_numpy(w_tr)
    net = torch.nn.Sequential(
        torch.nn.Linear(x_tr.shape[1], 256),
        torch.nn.GELU(),
        torch.nn.Linear(256, 256),
        torch.nn.GELU(),
        torch.nn.Linear(256, 3),
    )
    opt = torch.optim.Adam(net.parameters(), lr=1e-3)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, steps)
    g = torch.Generator().manual_seed(seed)
    for _ in range(steps):
        idx = torch.randint(len(xt), (256,), generator=g)
        se = ((net(xt[idx]) - yt[idx]) ** 2).sum(1)
        loss = (se * wt[idx]).sum() / wt[idx].sum()
        opt.zero_grad()
        loss.backward()
        opt.step()
        sched.step()
    with torch.no_grad():
        return net(torch.from_numpy((x_te - mu) / sd)).numpy()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--episodes", type=int, default=60)
    ap.add_argument("--seed0", type=int, default=7000)
    ap.add_argument("--noise", type=float, default=0.5)
    ap.add_argument("--dodge-weight", type=float, default=4.0)
    ap.add_argument("--steps", type=int, default=6000)
    ap.add_argument("--threat-features", action="store_true")
    ap.add_argument("--dodge-band", type=float, default=0.0)
    ap.add_argument("--dodge-rule", choices=("search", "escape", "up", "steer"), default="search")
    args = ap.parse_args()
    torch.set_num_threads(1)
    t0 = time.time()
    d = collect(args)
    t_collect = time.time() - t0
    x = np.c_[d["x"], d["threat"]] if args.threat_features else d["x"]
    test = d["episode"] >= args.episodes * 3 // 4
    w = np.where(d["dodge"], args.dodge_weight, 1.0).astype(np.float32)
    pred = fit(x[~test], d["y"][~test], w[~test], x[test], args.steps, args.seed0)
    se = ((pred - d["y"][test]) ** 2).sum(1)
    dt = d["dodge"][test]
    mean_dodge = d["y"][~test][d["dodge"][~test]].mean(0)
    print(
        json.dumps(
            {
                "episodes": args.episodes,
                "seed0": args.seed0,
                "noise_mps": args.noise,
                "dodge_weight": args.dodge_weight,
                "threat_features": args.threat_features,
                "dodge_rule": args.dodge_rule,
                "dodge_band_m": args.dodge_band,
                "steps_train": int((~test).sum()),
                "steps_test": int(test.sum()),
                "dodge_frac": round(float(d["dodge"].mean()), 4),
                "se_dodge": round(float(se[dt].mean()), 3),
                "se_steer": round(float(se[~dt].mean()), 3),
                # what predicting the mean dodge action on every dodge step scores
                "se_dodge_of_mean_dodge": round(
                    float(((d["y"][test][dt] - mean_dodge) ** 2).sum(1).mean()), 3
                ),
                "collect_s": round(t_collect, 1),
                "wall_s": round(time.time() - t0, 1),
            }
        )
    )


if __name__ == "__main__":
    main()
