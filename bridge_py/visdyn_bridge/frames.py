"""The encoder's image datasets: camera frames the simulator renders, recorded once.

``python -m visdyn_bridge.frames --block encoder_pretrain --out data/encoder/pretrain``
flies the scripted expert (with a seeded Ornstein-Uhlenbeck perturbation of its
command, so the views are not only the expert's) on consecutive seeds of a
``seeds.toml`` block, cycling the condition presets (nominal, wind, lighting,
scenery, all), and keeps every ``--every``-th camera frame. It writes

- ``frames.safetensors``: ``images`` uint8 ``(N, H, W, 3)`` (rgb8, row-major, as
  ``sensor_msgs/Image``), and the labels the probes use (never an encoder's
  input): ``privileged`` float32 ``(N, (P + 1) * 9)`` and ``privileged_mask``
  ``(N, P + 1)`` (the phase-1 rows in the heading frame: projectiles nearest
  first, the target gate last), ``condition`` int64 (index into
  ``frames.json``'s ``conditions``), ``seed`` and ``step`` int64;
- ``frames.json``: what the tensors are (format, encoding, height, width,
  count), the seeds, presets, perturbation and the simulator config.

``--probe`` records the probes' split instead: ``--train-episodes`` nominal
episodes (the probes' training frames) from the block's first seed, then
``--episodes`` seeds from the block's middle flown once under every preset
(paired test frames: the same courses and throws, only the conditions differ).
Writing is atomic (a temporary name, then a rename); an existing dataset is
refused unless ``--force``.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import os
import sys
import time
from pathlib import Path

import numpy as np

FORMAT = "visdyn-frames"
VERSION = 1
PRESETS = ("nominal", "wind", "lighting", "scenery", "all")
#: The OU perturbation of the expert's command: stationary std (m/s) and time constant (s).
NOISE_STD_MPS = 0.6
NOISE_TAU_S = 0.5


def _flight(args: tuple[int, str, int, float, dict]) -> dict[str, np.ndarray]:
    seed, condition, every, noise_std, overrides = args
    from visdyn_bridge.sim import Expert, SimConfig, World, with_overrides

    cfg = with_overrides(SimConfig(), overrides)
    world = World(cfg)
    expert = Expert(cfg)
    rng = np.random.default_rng([seed, 0x5EED_F4A3])
    dt = 1.0 / cfg.control_hz
    a = np.exp(-dt / NOISE_TAU_S)
    noise = np.zeros(3)
    cap = cfg.control.speed_cap_mps
    keep: dict[str, list] = {"images": [], "privileged": [], "privileged_mask": [], "step": []}
    try:
        obs = world.reset(seed, condition=condition)
        step = 0
        while True:
            if step % every == 0:
                keep["images"].append(obs.image.copy())
                keep["privileged"].append(obs.privileged.copy())
                keep["privileged_mask"].append(obs.privileged_mask.copy())
                keep["step"].append(step)
            noise = a * noise + np.sqrt(1.0 - a * a) * noise_std * rng.standard_normal(3)
            noise[2] *= 0.3  # less vertical: the course's gates span 0.8-1.6 m
            cmd = np.clip(expert.act(world.truth()) + noise.astype(np.float32), -cap, cap)
            r = world.step(cmd)
            obs = r.observation
            step += 1
            if r.terminated or r.truncated:
                break
    finally:
        world.close()
    n = len(keep["step"])
    return {
        "images": np.stack(keep["images"]) if n else np.zeros((0, *obs.image.shape), np.uint8),
        "privileged": np.stack(keep["privileged"]).astype(np.float32),
        "privileged_mask": np.stack(keep["privileged_mask"]).astype(np.float32),
        "step": np.asarray(keep["step"], np.int64),
        "seed": np.full(n, seed, np.int64),
        "condition": np.full(n, PRESETS.index(condition), np.int64),
    }


def plan(block: str, episodes: int, probe: bool, train_episodes: int) -> list[tuple[int, str]]:
    """(seed, preset) of every flight, in the dataset's order."""
    from visdyn_bridge.seeds import block as seed_block

    b = seed_block(block)
    if probe:
        mid = b.first + b.count // 2
        need_ok = train_episodes <= b.count // 2 and episodes <= b.count - b.count // 2
        flights = [(b.first + i, "nominal") for i in range(train_episodes)]
        flights += [(mid + i, p) for p in PRESETS for i in range(episodes)]
    else:
        need_ok = episodes <= b.count
        flights = [(b.first + i, PRESETS[i % len(PRESETS)]) for i in range(episodes)]
    if not need_ok:
        raise SystemExit(f"frames: block {block!r} holds {b.count} seeds, too few for this plan")
    return flights


def record(
    out: Path,
    block: str,
    episodes: int,
    every: int,
    workers: int,
    probe: bool = False,
    train_episodes: int = 0,
    noise_std: float = NOISE_STD_MPS,
    force: bool = False,
    overrides: dict | None = None,
) -> dict:
    from safetensors.numpy import save_file

    from visdyn_bridge.sim import SimConfig, with_overrides

    if every < 1 or episodes < 1:
        raise SystemExit("frames: --every and --episodes must be >= 1")
    if not (np.isfinite(noise_std) and noise_std >= 0.0):
        raise SystemExit(f"frames: --noise must be finite and >= 0, got {noise_std}")
    target = out / "frames.safetensors"
    if target.exists() and not force:
        raise SystemExit(f"frames: {target} exists (use --force to re-record)")
    over = {"control.command_frame": "heading", **(overrides or {})}
    cfg = with_overrides(SimConfig(), over)
    flights = plan(block, episodes, probe, train_episodes)
    jobs = [(s, c, every, noise_std, over) for s, c in flights]
    t0 = time.monotonic()
    with mp.get_context("spawn").Pool(max(1, workers)) as pool:
        parts = []
        for k, part in enumerate(pool.imap(_flight, jobs, chunksize=1)):
            parts.append(part)
            done = sum(len(p["step"]) for p in parts)
            print(
                f"\rframes: {k + 1}/{len(jobs)} flights, {done} frames",
                end="",
                file=sys.stderr,
                flush=True,
            )
    print(file=sys.stderr)
    tensors = {k: np.ascontiguousarray(np.concatenate([p[k] for p in parts])) for k in parts[0]}
    n = int(tensors["images"].shape[0])
    h, w = int(tensors["images"].shape[1]), int(tensors["images"].shape[2])
    meta = {
        "format": FORMAT,
        "version": VERSION,
        "encoding": "rgb8",
        "height": h,
        "width": w,
        "count": n,
        "split": "probe" if probe else "pretrain",
        "block": block,
        "flights": len(flights),
        "probe_train_episodes": train_episodes if probe else 0,
        "every": every,
        "conditions": list(PRESETS),
        "noise_std_mps": noise_std,
        "noise_tau_s": NOISE_TAU_S,
        "p_max": cfg.p_max,
        "token_width": 9,
        "frame": "heading",
        "sim_overrides": over,
        "sim": cfg.to_dict(),
        "record_s": round(time.monotonic() - t0, 1),
    }
    out.mkdir(parents=True, exist_ok=True)
    tmp = out / ".frames.safetensors.tmp"
    save_file(tensors, str(tmp), metadata={"visdyn": json.dumps({"format": FORMAT, "count": n})})
    os.replace(tmp, target)
    (out / "frames.json").write_text(json.dumps(meta, indent=1) + "\n")
    return meta


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--block", default="encoder_pretrain", help="a seeds.toml block")
    ap.add_argument("--episodes", type=int, default=250)
    ap.add_argument("--every", type=int, default=3, help="keep every k-th control step's frame")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--probe", action="store_true", help="the probes' split (module docs)")
    ap.add_argument("--train-episodes", type=int, default=0)
    ap.add_argument("--noise", type=float, default=NOISE_STD_MPS, help="OU std, m/s")
    ap.add_argument("--force", action="store_true")
    a = ap.parse_args(argv)
    meta = record(
        a.out, a.block, a.episodes, a.every, a.workers, a.probe, a.train_episodes, a.noise, a.force
    )
    print(json.dumps({k: meta[k] for k in ("split", "count", "height", "width", "record_s")}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
