"""How much of the world-frame gate position a camera-only estimator can know.

The expert flies ``--episodes`` seeded nominal episodes (camera off). Per frame
it takes the target-gate row in the drone's heading frame (what the body-fixed
camera can see: relative position, distance, gate yaw relative to the
heading) and asks a 10-nearest-neighbour regressor (fitted on 3/4 of the
frames, scored on the rest) for the world-frame (ENU) relative position
(gx, gy) the world-frame policy's gate token carries: without the drone's
yaw, and with it. nMSE = squared error / squared deviation from the mean
(1 = no better than the mean). Prints one JSON line.

    python scripts/heading_probe.py [--episodes 40] [--seed0 5000]
"""

from __future__ import annotations

import argparse
import json
import math

import numpy as np

from visdyn_bridge.sim import Expert, SimConfig, World, fly_expert, with_overrides
from visdyn_bridge.sim.world import TOKEN_WIDTH


def knn_nmse(x_tr, y_tr, x_te, y_te, k: int = 10) -> float:
    mu, sd = x_tr.mean(0), x_tr.std(0) + 1e-9
    a, b = (x_tr - mu) / sd, (x_te - mu) / sd
    pred = np.empty_like(y_te)
    for i, q in enumerate(b):
        nn = np.argpartition(((a - q) ** 2).sum(1), k)[:k]
        pred[i] = y_tr[nn].mean(0)
    return float(((pred - y_te) ** 2).sum() / ((y_te - y_tr.mean(0)) ** 2).sum())


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--episodes", type=int, default=40)
    ap.add_argument("--seed0", type=int, default=5000)
    args = ap.parse_args()
    cfg = with_overrides(SimConfig(), {"camera.enabled": False, "control.command_frame": "heading"})
    world, expert = World(cfg), Expert(cfg)
    feats, target, yaws = [], [], []
    try:
        for seed in range(args.seed0, args.seed0 + args.episodes):
            for st in fly_expert(world, expert, seed):
                g = st.observation.privileged.reshape(-1, TOKEN_WIDTH)[-1]
                y = st.truth.drone_yaw
                c, s = math.cos(y), math.sin(y)
                feats.append([g[0], g[1], g[2], g[6], g[7], g[8]])
                target.append([c * g[0] - s * g[1], s * g[0] + c * g[1]])
                yaws.append(y)
    finally:
        world.close()
    x, t, yaw = np.asarray(feats), np.asarray(target), np.asarray(yaws)
    idx = np.random.default_rng(0).permutation(len(t))
    tr, te = idx[: len(t) * 3 // 4], idx[len(t) * 3 // 4 :]
    xy = np.c_[x, np.cos(yaw), np.sin(yaw)]
    print(
        json.dumps(
            {
                "frames": len(t),
                "episodes": args.episodes,
                "seed0": args.seed0,
                "yaw_sd_deg": round(float(np.degrees(yaw.std())), 1),
                "yaw_range_deg": [round(float(np.degrees(v)), 1) for v in (yaw.min(), yaw.max())],
                "nmse_world_gate_xy_without_yaw": round(knn_nmse(x[tr], t[tr], x[te], t[te]), 3),
                "nmse_world_gate_xy_with_yaw": round(knn_nmse(xy[tr], t[tr], xy[te], t[te]), 3),
            }
        )
    )


if __name__ == "__main__":
    main()
