"""Render a course overview and a strip of onboard frames for every condition
preset, as PNG files in docs/img/ (referenced from docs/sim.md).

The scripted expert flies seed ``--seed`` under each preset; the overview is
taken from a fixed camera above and behind the course at the moment of the
middle strip frame (projectiles in flight show as red balls), the strip holds
onboard 64x64 frames (shown at 2x) every ``--every`` control steps.
Usage: python scripts/render_conditions.py [--seed N] [--out docs/img]
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

import numpy as np
import pybullet as p

from visdyn_bridge.sim import PRESET_NAMES, Expert, SimConfig, World
from visdyn_bridge.sim.textures import write_png

ROOT = Path(__file__).resolve().parents[1]


def overview(world: World, width: int = 480, height: int = 270) -> np.ndarray:
    xs = [world.start[0]] + [g.centre[0] for g in world.gates]
    ys = [world.start[1]] + [g.centre[1] for g in world.gates]
    cx, cy = (min(xs) + max(xs)) / 2.0, (min(ys) + max(ys)) / 2.0
    span = max(max(xs) - min(xs), max(ys) - min(ys), 4.0)
    # look along the course from behind-left, high up
    heading = math.atan2(world.gates[-1].centre[1] - ys[0], world.gates[-1].centre[0] - xs[0])
    back = heading + math.pi + 0.6
    eye = (cx + 0.75 * span * math.cos(back), cy + 0.75 * span * math.sin(back), 0.45 * span)
    view = p.computeViewMatrix(eye, (cx, cy, 0.8), (0, 0, 1), physicsClientId=world.client)
    proj = p.computeProjectionMatrixFOV(
        50.0, width / height, 0.1, 200.0, physicsClientId=world.client
    )
    return world.camera.render_view(view, width=width, height=height, projection=proj)


def upscale(img: np.ndarray, k: int) -> np.ndarray:
    return img.repeat(k, axis=0).repeat(k, axis=1)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seed", type=int, default=3)
    ap.add_argument("--frames", type=int, default=8)
    ap.add_argument("--every", type=int, default=12, help="control steps between strip frames")
    ap.add_argument("--out", default=str(ROOT / "docs" / "img"))
    args = ap.parse_args()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    cfg = SimConfig()
    world = World(cfg)
    try:
        for name in PRESET_NAMES:
            obs = world.reset(args.seed, condition=name)
            expert = Expert(cfg)
            strip = [obs.image]
            over = None
            step = 0
            while len(strip) < args.frames:
                r = world.step(expert.act(world.truth()))
                step += 1
                if step % args.every == 0:
                    strip.append(r.observation.image)
                    if len(strip) == args.frames // 2 + 1:
                        over = overview(world)
                if r.terminated or r.truncated:
                    break
            if over is None:
                over = overview(world)
            while len(strip) < args.frames:  # episode ended early: repeat the last
                strip.append(strip[-1])
            gap = np.full((128, 4, 3), 255, np.uint8)
            tiles = []
            for img in strip:
                tiles += [upscale(img, 2), gap]
            f_course = write_png(out / f"course_{name}.png", over)
            f_strip = write_png(out / f"onboard_{name}.png", np.concatenate(tiles[:-1], axis=1))
            for f in (f_course, f_strip):
                print(
                    f"{f.relative_to(ROOT) if f.is_relative_to(ROOT) else f}: "
                    f"{f.stat().st_size / 1024:.0f} KB"
                )
    finally:
        world.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
