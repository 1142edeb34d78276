"""bench-sim: the simulated world's speed (see ../shared/design/benchmarks.md).

One env, onboard camera 64x64 rendered fresh at every 30 Hz control step,
3 projectiles in flight, 5 gates:

* ``frames_per_s``: control steps (= fresh frames) per second of
  ``VisdynEnv.step`` (resets excluded; ``frames_per_s_with_resets`` counts
  them);
* ``overhead_ratio``: env step time / bare PyBullet time for the same work in
  the same world (8 ``stepSimulation`` + 1 ``getCameraImage`` with the same
  image size, matrices and light settings), measured side by side;
* ``vec_speedup``: the vector env with 2 workers over 1 worker (env steps/s).

Medians over repetitions, subject and reference interleaved. Prints lines,
ends with ONE JSON line, writes bench/results/sim.json.
Usage: python bench/bench_sim.py [--reps N] [--steps N] [--quick]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import sys
import time
import warnings
from pathlib import Path

import numpy as np
import pybullet as p

from visdyn_bridge.sim import SimConfig, VisdynEnv, make_vec_env, with_overrides
from visdyn_bridge.sim.world import ActionClampWarning

ROOT = Path(__file__).resolve().parents[1]
#: A peer's figure that this benchmark does NOT measure: gym-pybullet-drones'
#: RGB env (camera frames/s) as issue 21 reports it measured on this machine by
#: the session that filed it (the issue is from after commit fe2d18e,
#: 2026-12-18). Reported apart from the measurements, labelled as such.
PEER_REFERENCE = {
    "what": "gym-pybullet-drones RGB env, camera frames/s",
    "frames_per_s": 131.0,
    "frames_per_s_range": [117.0, 157.0],
    "source": "issue 21 (measured by the session that filed it, not by this run)",
    "date": "2026-12 (after commit fe2d18e of 2026-12-18)",
}


def peer_reference(frames_per_s: float, ref: dict = PEER_REFERENCE) -> tuple[str, dict]:
    """The peer comparison as (a printed line, the ``reference_not_measured``
    JSON entry): the peer's figure with its source and date, and this run's
    frames/s over it, marked as not measured in this run."""
    lo, hi = ref["frames_per_s_range"]
    ratio = frames_per_s / ref["frames_per_s"]
    entry = {
        **ref,
        "measured_in_this_run": False,
        "this_run_frames_per_s_over_it": round(ratio, 2),
    }
    line = (
        f"reference, NOT measured in this run: {ref['what']} {ref['frames_per_s']:.0f}"
        f" ({lo:.0f}-{hi:.0f}; {ref['source']}, {ref['date']}): this run is"
        f" {ratio:.1f}x that figure"
    )
    return line, entry


def bench_config(extra: dict | None = None) -> SimConfig:
    return with_overrides(
        SimConfig(),
        {
            **(extra or {}),
            "time_limit_s": 60.0,
            # keep 3 spheres in flight nearly all the time
            "projectiles.launch_rate_hz": 30.0,
            "projectiles.first_launch_s": 0.0,
            # wider aim spread: most throws miss, so the drone is not knocked
            # down every second (that would time crash-and-reset, not flight)
            "projectiles.aim_spread_m": 0.6,
            "reward.on_hit": "penalize",
        },
    )


def policy(t: int) -> np.ndarray:
    """A cheap deterministic wander (not the expert: its cost is not the env's)."""
    return np.array(
        [0.6 + 0.4 * np.sin(0.05 * t), 0.8 * np.sin(0.031 * t), 0.3 * np.sin(0.043 * t)],
        dtype=np.float32,
    )


def time_env(
    env: VisdynEnv, steps: int, seed: int, views: list | None = None
) -> tuple[float, float, int]:
    """(seconds in step(), seconds in reset(), resets) for ``steps`` steps;
    the camera view of every step is appended to ``views`` (untimed)."""
    t_step = 0.0
    t_reset = 0.0
    resets = 0
    env.reset(seed=seed)
    for _ in range(20):  # get the spheres in the air first
        env.step(policy(0))
    acts = [policy(t) for t in range(steps)]
    for a in acts:
        t0 = time.perf_counter()
        _, _, term, trunc, _ = env.step(a)
        t1 = time.perf_counter()
        t_step += t1 - t0
        if views is not None:
            views.append(env.world.camera.view_matrix(env.world.pos, env.world.rot))
        if term or trunc:
            env.reset()
            t_reset += time.perf_counter() - t1
            resets += 1
    return t_step, t_reset, resets


def time_bare(env: VisdynEnv, steps: int, seed: int, views: list) -> tuple[float, int]:
    """8 stepSimulation + 1 getCameraImage per step in the same world.

    The world is the env's own after a reset and the same 20 warm-up steps
    (so the same bodies and spheres in flight); the frames are rendered from
    the env run's own camera poses (``views``: the render cost depends on
    what is in view); the state is restored every 30 steps so the drone (no
    motor forces here) does not just lie on the ground. Restores are not
    timed.
    """
    env.reset(seed=seed)
    for _ in range(20):
        env.step(policy(0))
    world = env.world
    c = world.client
    cam = world.camera
    lt = cam.lighting
    proj = cam.projection
    w, h = cam.width, cam.height
    sub = world.substeps
    state = p.saveState(physicsClientId=c)
    n_spheres = len(world.projectiles.active)
    total = 0.0
    done = 0
    while done < steps:
        p.restoreState(stateId=state, physicsClientId=c)
        chunk = min(30, steps - done)
        t0 = time.perf_counter()
        for k in range(chunk):
            view = views[(done + k) % len(views)]
            for _ in range(sub):
                p.stepSimulation(physicsClientId=c)
            img = p.getCameraImage(
                w,
                h,
                viewMatrix=view,
                projectionMatrix=proj,
                lightDirection=lt.direction,
                lightColor=lt.color,
                lightAmbientCoeff=lt.ambient,
                lightDiffuseCoeff=lt.diffuse,
                lightSpecularCoeff=lt.specular,
                shadow=0,
                renderer=p.ER_TINY_RENDERER,
                flags=p.ER_NO_SEGMENTATION_MASK,
                physicsClientId=c,
            )
            _ = img[2]
        total += time.perf_counter() - t0
        done += chunk
    p.removeState(state, physicsClientId=c)
    return total, n_spheres


def time_vec(n: int, config: SimConfig, steps: int, reps: int) -> list[float]:
    """Env steps per second of the vector env with n workers (reps runs)."""
    venv = make_vec_env(n, config, seed=100)
    try:
        venv.reset()
        acts = np.stack([policy(0)] * n)
        for _ in range(20):
            venv.step(acts)
        rates = []
        for _ in range(reps):
            t0 = time.perf_counter()
            for t in range(steps):
                venv.step(np.stack([policy(t)] * n))
            rates.append(n * steps / (time.perf_counter() - t0))
        return rates
    finally:
        venv.close()


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--reps", type=int, default=9)
    ap.add_argument("--steps", type=int, default=400)
    ap.add_argument("--vec-steps", type=int, default=400)
    ap.add_argument("--quick", action="store_true", help="few reps (smoke test)")
    ap.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="KEY=JSON",
        help="config override, e.g. --set control.attitude_hz=240",
    )
    ap.add_argument("--out", default=str(ROOT / "bench" / "results" / "sim.json"))
    args = ap.parse_args()
    if args.quick:
        args.reps, args.steps, args.vec_steps = 2, 60, 60
    warnings.simplefilter("ignore", ActionClampWarning)
    t_start = time.perf_counter()
    load_before = os.getloadavg()
    extra = {}
    for item in args.set:
        key, _, value = item.partition("=")
        extra[key] = json.loads(value)
    cfg = bench_config(extra)
    print(
        f"bench-sim: {cfg.course.num_gates} gates, camera {cfg.camera.width}x"
        f"{cfg.camera.height} every {cfg.control_hz} Hz step, physics {cfg.physics_hz} Hz, "
        f"P_max {cfg.p_max}, reps {args.reps} x {args.steps} steps"
    )
    env = VisdynEnv(cfg)
    env_step_s, env_reset_s, bare_s, ratios, spheres = [], [], [], [], []
    resets = 0
    for r in range(args.reps):
        seed = 1000 + r
        # interleave subject and reference; alternate which goes first
        # (bare renders the camera poses of the env run of the same rep)
        if r % 2 == 0:
            views: list = []
            ts, tr, nr = time_env(env, args.steps, seed, views)
            tb, ns = time_bare(env, args.steps, seed, views)
        else:
            views_next: list = []
            tb, ns = time_bare(env, args.steps, seed, views)  # previous rep's poses
            ts, tr, nr = time_env(env, args.steps, seed, views_next)
            views = views_next
        env_step_s.append(ts / args.steps)
        env_reset_s.append((ts + tr) / args.steps)
        bare_s.append(tb / args.steps)
        ratios.append(ts / tb)
        spheres.append(ns)
        resets += nr
        print(
            f"  rep {r}: env {1e3 * ts / args.steps:.3f} ms/step, bare {1e3 * tb / args.steps:.3f}"
            f" ms/step, ratio {ts / tb:.3f}, spheres in flight {ns}, resets {nr}"
        )
    env.close()
    frames_per_s = 1.0 / statistics.median(env_step_s)
    frames_with_resets = 1.0 / statistics.median(env_reset_s)
    bare_per_s = 1.0 / statistics.median(bare_s)
    overhead = statistics.median(ratios)
    print(
        f"env: {frames_per_s:.0f} control steps (fresh 64x64 frames)/s "
        f"({frames_with_resets:.0f}/s with resets); bare PyBullet: {bare_per_s:.0f}/s; "
        f"overhead ratio {overhead:.3f} (target <= 1.3)"
    )

    vec_reps = max(2, args.reps // 2)
    r1, r2 = [], []
    for _ in range(2):  # alternate 1 and 2 workers
        r1 += time_vec(1, cfg, args.vec_steps, vec_reps)
        r2 += time_vec(2, cfg, args.vec_steps, vec_reps)
    v1, v2 = statistics.median(r1), statistics.median(r2)
    speedup = v2 / v1
    print(
        f"vec env: 1 worker {v1:.0f} env steps/s, 2 workers {v2:.0f} env steps/s, "
        f"speed-up {speedup:.2f}x (target >= 1.7x on 2 cores)"
    )
    ref_line, ref_entry = peer_reference(frames_per_s)
    print(ref_line)
    result = {
        "bench": "sim",
        "frames_per_s": round(frames_per_s, 1),
        "frames_per_s_with_resets": round(frames_with_resets, 1),
        "bare_pybullet_steps_per_s": round(bare_per_s, 1),
        "overhead_ratio": round(overhead, 4),
        "vec_speedup": round(speedup, 3),
        "vec_1_worker_steps_per_s": round(v1, 1),
        "vec_2_workers_steps_per_s": round(v2, 1),
        "targets": {"overhead_ratio_max": 1.3, "vec_speedup_min": 1.7, "frames_per_s_min": 450},
        "targets_met": {
            "overhead_ratio": overhead <= 1.3,
            "vec_speedup": speedup >= 1.7,
            "frames_per_s": frames_per_s >= 450,
        },
        "env_ms_per_step_reps": [round(1e3 * v, 4) for v in env_step_s],
        "bare_ms_per_step_reps": [round(1e3 * v, 4) for v in bare_s],
        "ratio_reps": [round(v, 4) for v in ratios],
        "vec_1_reps": [round(v, 1) for v in r1],
        "vec_2_reps": [round(v, 1) for v in r2],
        "spheres_in_flight_reps": spheres,
        "resets": resets,
        "repetitions": args.reps,
        "steps_per_rep": args.steps,
        "vec_steps_per_rep": args.vec_steps,
        "reference_not_measured": ref_entry,
        "config": {
            "camera_px": [cfg.camera.width, cfg.camera.height],
            "renderer": cfg.camera.renderer,
            "shadows": cfg.conditions.lighting.shadows,
            "control_hz": cfg.control_hz,
            "physics_hz": cfg.physics_hz,
            "attitude_hz": cfg.physics_hz / cfg.attitude_every,
            "gates": cfg.course.num_gates,
            "p_max": cfg.p_max,
            "launch_rate_hz": cfg.projectiles.launch_rate_hz,
            "aim_spread_m": cfg.projectiles.aim_spread_m,
            "drag": cfg.drone.drag,
            "ground_effect": cfg.drone.ground_effect,
        },
        "machine": {
            "loadavg_before": [round(v, 2) for v in load_before],
            "loadavg_after": [round(v, 2) for v in os.getloadavg()],
            "cpus": os.cpu_count(),
            "python": platform.python_version(),
            "pybullet_api": p.getAPIVersion(),
        },
        "wall_s": round(time.perf_counter() - t_start, 1),
    }
    line = json.dumps(result, sort_keys=False)
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(result, indent=2) + "\n")
    print(line)
    return 0


if __name__ == "__main__":
    sys.exit(main())
