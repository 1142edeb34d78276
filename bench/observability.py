"""What the onboard camera can see of a projectile (issue 27, item 1).

A measurement from the simulator's truth, never an input of a pilot. The
scripted expert flies the course with its dodging off (gate steering only,
``Expert(dodge=False)``: the throws, aimed from the drone's heading, then hit
as they would hit a policy that does not dodge), and at every step each
projectile in flight is rendered into a segmentation mask (PyBullet's
``getCameraImage``, the same view matrix and renderer as the camera) for each
camera variant: its pixel count, against its distance. Per projectile that
hits the drone, looking back from the impact:

* whether, and for how long, it was visible (>= 1 pixel) before impact;
* at lead times 0.25 / 0.5 s before impact, how many of the last N frames
  (N = 2, 4, 8, 16 at 30 Hz: the dynamics module's history) showed it: with
  fewer than 2 a window holds no velocity to extrapolate.

Usage: python bench/observability.py [--episodes 40] [--seed0 5000]
       [--conditions nominal,wind] [--variants 64x60,96x60,128x60,64x90,128x90]
Writes results/anticipation/observability.json (and prints its summary).
Seeds default to the validation block (seeds.toml).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import statistics
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
OUT = ROOT / "results" / "anticipation" / "observability.json"
DT_S = 1.0 / 30.0
#: Distance bins for the pixel counts, m.
BINS = (0.5, 1.0, 1.5, 2.0, 3.0, 4.0, 6.0, 8.0, 12.0)
HISTORIES = (2, 4, 8, 16)
LEADS_S = (0.25, 0.5)
#: Looking back from an impact at most this long, s.
LOOKBACK_S = 2.0


def parse_variant(text: str) -> tuple[int, float]:
    """``"64x60"`` -> (64 px square, 60 degrees vertical field of view)."""
    try:
        px, fov = text.lower().split("x")
        out = int(px), float(fov)
    except ValueError:
        raise SystemExit(f"--variants: {text!r} is not PIXELSxFOV (e.g. 64x60)") from None
    if not (8 <= out[0] <= 512 and 10.0 <= out[1] <= 150.0):
        raise SystemExit(f"--variants: {text!r} outside 8-512 px, 10-150 degrees")
    return out


def pixels(world, variants, projection, bodies: dict[int, int]) -> dict[int, list[int]]:
    """projectile id -> its pixel count in each variant's segmentation mask."""
    import numpy as np
    import pybullet as p

    cam = world.camera
    view = cam.view_matrix(world.pos, world.rot)
    counts = {pid: [] for pid in bodies}
    for v in variants:
        seg = p.getCameraImage(
            v[0],
            v[0],
            viewMatrix=view,
            projectionMatrix=projection[v],
            renderer=cam.renderer,
            physicsClientId=world.client,
        )[4]
        seg = np.asarray(seg, dtype=np.int64).reshape(-1)
        # object id in the low 24 bits (link index above) for OBJECT_AND_LINKINDEX;
        # the default mask holds the object id itself
        ids, n = np.unique(seg, return_counts=True)
        by_id = dict(zip(ids.tolist(), n.tolist(), strict=True))
        for pid, body in bodies.items():
            counts[pid].append(int(by_id.get(body, 0)))
    return counts


def fly(args: tuple[str, list[int], list[tuple[int, float]]]) -> list[dict]:
    """Every step's (projectile, distance, pixels per variant) and the hits."""
    condition, seeds, variants = args
    import pybullet as p

    from visdyn_bridge.sim import Expert, SimConfig, World, with_overrides

    cfg = with_overrides(SimConfig(), {"camera.enabled": True})
    world = World(cfg)
    expert = Expert(cfg, dodge=False)
    cam_cfg = cfg.camera
    projection = {
        v: p.computeProjectionMatrixFOV(
            fov=v[1],
            aspect=1.0,
            nearVal=cam_cfg.near_m,
            farVal=cam_cfg.far_m,
            physicsClientId=world.client,
        )
        for v in variants
    }
    out = []
    try:
        for seed in seeds:
            world.reset(seed, condition=condition)
            tracks: dict[int, list[tuple[int, float, list[int]]]] = {}
            hits: list[dict] = []
            step = 0
            while True:
                truth = world.truth()
                pos = truth.drone_position
                bodies = {pr.projectile_id: body for body, pr in world.projectiles.by_body.items()}
                seen = pixels(world, variants, projection, bodies) if bodies else {}
                dist = {}
                for pr in truth.projectiles:
                    d = math.dist(pr.position, pos)
                    dist[pr.projectile_id] = d
                    if pr.projectile_id in seen:
                        tracks.setdefault(pr.projectile_id, []).append(
                            (step, d, seen[pr.projectile_id])
                        )
                r = world.step(expert.act(truth))
                step += 1
                if "hit" in r.events:
                    after = {pr.projectile_id for pr in world.truth().projectiles}
                    for pid, d in dist.items():
                        # the hit ones are removed at the impact; pruned ones are far
                        if pid not in after and d < 1.0:
                            hits.append({"projectile": pid, "impact_step": step})
                if r.terminated or r.truncated:
                    break
            out.append({"seed": seed, "condition": condition, "tracks": tracks, "hits": hits})
    finally:
        world.close()
    return out


def bin_of(d: float) -> str | None:
    lo = 0.0
    for hi in BINS:
        if lo <= d < hi:
            return f"{lo:g}-{hi:g}"
        lo = hi
    return None


def summarize(episodes: list[dict], variants: list[tuple[int, float]]) -> dict:
    names = [f"{px}px_{fov:g}deg" for px, fov in variants]
    by_bin: dict[str, list[list[int]]] = {}
    for ep in episodes:
        for track in ep["tracks"].values():
            for _, d, counts in track:
                b = bin_of(d)
                if b is not None:
                    by_bin.setdefault(b, []).append(counts)
    pixels_vs_distance = {}
    for b, rows in by_bin.items():
        cells = {}
        for k, n in enumerate(names):
            on = [r[k] for r in rows if r[k] > 0]
            cells[n] = {
                # the size where it is in the image, and how often it is
                "median_px_when_visible": statistics.median(on) if on else 0,
                "visible_share": len(on) / len(rows),
            }
        pixels_vs_distance[b] = {"samples": len(rows), **cells}
    lookback = round(LOOKBACK_S / DT_S)
    per_variant = {}
    n_hits = sum(len(ep["hits"]) for ep in episodes)
    # how long before its impact each hit was thrown (its track's length):
    # before that nothing could see it
    flights = [
        h["impact_step"] - min(s for s, _, _ in ep["tracks"][h["projectile"]])
        for ep in episodes
        for h in ep["hits"]
        if ep["tracks"].get(h["projectile"])
    ]
    in_flight = (
        {
            f"lead_{lead:g}s": sum(f * DT_S >= lead for f in flights) / len(flights)
            for lead in LEADS_S
        }
        if flights
        else {}
    )
    for k, n in enumerate(names):
        visible_any, visible_s, window = 0, [], {}
        for ep in episodes:
            for h in ep["hits"]:
                track = {s: c[k] for s, _, c in ep["tracks"].get(h["projectile"], [])}
                impact = h["impact_step"]
                steps = range(impact - lookback, impact)
                vis = [track.get(s, 0) > 0 for s in steps]
                visible_any += any(vis)
                # the longest visible stretch ending within 0.2 s of the impact
                run = best = 0
                for s, v in zip(steps, vis, strict=True):
                    run = run + 1 if v else 0
                    if impact - s <= round(0.2 / DT_S) + 1:
                        best = max(best, run)
                visible_s.append(best * DT_S)
                for lead in LEADS_S:
                    end = impact - round(lead / DT_S)
                    for hist in HISTORIES:
                        frames = sum(track.get(s, 0) > 0 for s in range(end - hist + 1, end + 1))
                        window.setdefault(f"lead_{lead:g}s_history_{hist}", []).append(frames)
        per_variant[n] = {
            "hits": n_hits,
            "visible_before_impact_share": visible_any / n_hits if n_hits else None,
            "visible_until_impact_median_s": statistics.median(visible_s) if visible_s else None,
            "velocity_observable_share": {
                key: sum(f >= 2 for f in v) / len(v) for key, v in sorted(window.items())
            },
        }
    return {
        "pixels_vs_distance": pixels_vs_distance,
        "hit_flight_time_median_s": statistics.median(flights) * DT_S if flights else None,
        "hits_in_flight_at_lead_share": in_flight,
        "hits": per_variant,
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--episodes", type=int, default=40)
    ap.add_argument("--seed0", type=int, default=5000)
    ap.add_argument("--conditions", default="nominal,wind")
    ap.add_argument("--variants", default="64x60,96x60,128x60,64x90,128x90")
    ap.add_argument("--workers", type=int, default=os.cpu_count() or 1)
    ap.add_argument("--out", type=Path, default=OUT)
    a = ap.parse_args()
    if a.episodes < 1:
        raise SystemExit("--episodes must be >= 1")
    variants = [parse_variant(v) for v in a.variants.split(",") if v]
    if not variants:
        raise SystemExit("--variants: none given")
    conditions = [c for c in a.conditions.split(",") if c]
    seeds = list(range(a.seed0, a.seed0 + a.episodes))
    chunks = [(c, seeds[i :: a.workers], variants) for c in conditions for i in range(a.workers)]
    chunks = [ch for ch in chunks if ch[1]]
    t0 = time.time()
    load0 = os.getloadavg()[0]
    if a.workers > 1:
        import multiprocessing as mp

        with mp.get_context("spawn").Pool(a.workers) as pool:
            parts = pool.map(fly, chunks)
    else:
        parts = [fly(ch) for ch in chunks]
    result = {
        "what": "onboard-camera observability of projectiles (a measurement from truth)",
        "flown_by": "scripted expert, dodging off",
        "episodes_per_condition": a.episodes,
        "seeds": [seeds[0], seeds[-1]],
        "variants": [f"{px}px_{fov:g}deg" for px, fov in variants],
        "per_condition": {},
        "load_1m": [round(load0, 2), round(os.getloadavg()[0], 2)],
        "wall_s": 0.0,
    }
    for c in conditions:
        eps = [ep for part in parts for ep in part if ep["condition"] == c]
        result["per_condition"][c] = summarize(eps, variants)
    result["wall_s"] = round(time.time() - t0, 1)
    a.out.parent.mkdir(parents=True, exist_ok=True)
    a.out.write_text(json.dumps(result, indent=1) + "\n")
    print(json.dumps(result))
    return 0


if __name__ == "__main__":
    sys.exit(main())
