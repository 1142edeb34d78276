"""Evaluate the scripted expert: 100 seeded episodes per condition preset.

Writes a Markdown table into docs/sim.md (between the expert-table markers)
and bench/results/expert.json. Seeds 0..N-1 under every preset, so rows are
paired: the same courses and throws, only the conditions differ.

The expert flies from privileged truth, so the camera is off by default
(``--camera`` renders anyway); lighting then cannot change its flight and
that row equals nominal by construction.
Every episode also says what the camera could have seen (a measurement from
truth, not an input of the expert): the share of steps with the target
gate's centre in the image, and of steps with an incoming projectile within
3 m, the share in the image.

``--yaw-modes command,velocity,fixed,face_gate`` flies the rows under each
yaw rule (``control.yaw_mode``; "face_gate" as the named ablation
``oracle_yaw``) on ``--seed0`` (use the validation block, seeds.toml) and
writes bench/results/yaw_rules.json instead of the docs table: the
measurement behind research/0026-yaw-rule.md.
Usage: python bench/expert_eval.py [--episodes N] [--workers N] [--camera]
       [--seed0 S] [--yaw-modes M,M] [--conditions C,C]
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import os
import statistics
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
DOC = ROOT / "docs" / "sim.md"
START = "<!-- expert-table:start -->"
END = "<!-- expert-table:end -->"


NO_DODGE = " (steering only, no dodging)"


INCOMING_RANGE_M = 3.0


def view_counts(world, truth) -> tuple[bool, int, int]:
    """(target gate centre in the image, incoming projectiles within
    INCOMING_RANGE_M, how many of them are in the image)."""
    cam, pos, rot = world.camera, world.pos, world.rot
    gate_seen = not truth.course_complete and cam.in_view(pos, rot, truth.gate.centre)
    incoming = seen = 0
    vel = truth.drone_velocity
    for pr in truth.projectiles:
        d = [pr.position[i] - pos[i] for i in range(3)]
        if sum(v * v for v in d) > INCOMING_RANGE_M**2:
            continue
        if sum(d[i] * (pr.velocity[i] - vel[i]) for i in range(3)) >= 0.0:
            continue  # moving away
        incoming += 1
        seen += cam.in_view(pos, rot, pr.position)
    return gate_seen, incoming, seen


def run_chunk(args: tuple[str, list[int], bool, str, dict]) -> list[dict]:
    label, seeds, camera, yaw_mode, extra = args
    from visdyn_bridge.sim import Expert, SimConfig, World, with_overrides
    from visdyn_bridge.sim.config import ORACLE_YAW_OVERRIDES

    condition = label.removesuffix(NO_DODGE)
    over = {"camera.enabled": camera, "control.yaw_mode": yaw_mode}
    if yaw_mode == "face_gate":  # the named ablation, as the agents flew it before
        over.update(ORACLE_YAW_OVERRIDES)
    over.update(extra)
    cfg = with_overrides(SimConfig(), over)
    world = World(cfg)
    expert = Expert(cfg, dodge=not label.endswith(NO_DODGE))
    out = []
    try:
        for seed in seeds:
            world.reset(seed, condition=condition)
            dodges = gate_seen = incoming = incoming_seen = 0
            while True:
                r = world.step(expert.act(world.truth()))
                dodges += expert.dodging
                g, n, k = view_counts(world, world.truth())
                gate_seen += g
                incoming += n
                incoming_seen += k
                if r.terminated or r.truncated:
                    break
            ep = dict(r.info["episode"])
            ep["dodge_steps"] = dodges
            ep["gate_in_view_steps"] = gate_seen
            ep["incoming_projectile_steps"] = incoming
            ep["incoming_projectile_in_view_steps"] = incoming_seen
            ep["yaw_mode"] = yaw_mode
            out.append(ep)
    finally:
        world.close()
    return out


def summarize(eps: list[dict]) -> dict:
    n = len(eps)
    gaps = [g for e in eps for g in e["time_between_gates_s"]]
    outcomes = [e["outcome"] for e in eps]
    return {
        "episodes": n,
        "success_rate": sum(o == "success" for o in outcomes) / n,
        "mean_gates_passed": statistics.fmean(e["gates_passed"] for e in eps),
        "gate_count": eps[0]["gate_count"],
        "hit_rate": sum(e["hits"] > 0 for e in eps) / n,
        "crash_rate": sum(o == "crash" for o in outcomes) / n,
        "out_of_bounds_rate": sum(o == "out_of_bounds" for o in outcomes) / n,
        "timeout_rate": sum(o == "timeout" for o in outcomes) / n,
        "mean_time_between_gates_s": statistics.fmean(gaps) if gaps else None,
        "projectiles_per_episode": statistics.fmean(e["projectiles_launched"] for e in eps),
        "crash_with": sorted({e["crash_with"] for e in eps if e["crash_with"]}),
        "gate_in_view": sum(e["gate_in_view_steps"] for e in eps) / sum(e["steps"] for e in eps),
        "incoming_projectile_in_view": (
            sum(e["incoming_projectile_in_view_steps"] for e in eps)
            / max(1, sum(e["incoming_projectile_steps"] for e in eps))
        ),
    }


def table(rows: dict[str, dict]) -> str:
    lines = [
        "| condition | episodes | success | mean gates passed | hit rate | crash rate |"
        " out of bounds / timeout | mean time between gates (s) |"
        " target gate in view | incoming projectiles in view |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for name, s in rows.items():
        t = s["mean_time_between_gates_s"]
        lines.append(
            f"| {name} | {s['episodes']} | {100 * s['success_rate']:.0f}% |"
            f" {s['mean_gates_passed']:.2f} / {s['gate_count']} | {100 * s['hit_rate']:.0f}% |"
            f" {100 * s['crash_rate']:.0f}% |"
            f" {100 * s['out_of_bounds_rate']:.0f}% / {100 * s['timeout_rate']:.0f}% |"
            f" {'-' if t is None else f'{t:.2f}'} |"
            f" {100 * s['gate_in_view']:.0f}% | {100 * s['incoming_projectile_in_view']:.0f}% |"
        )
    return "\n".join(lines)


def write_doc(md: str) -> None:
    if not DOC.exists():
        print(f"expert_eval: {DOC} missing; table not written", file=sys.stderr)
        return
    text = DOC.read_text()
    if START not in text or END not in text:
        print(f"expert_eval: markers missing in {DOC}; table not written", file=sys.stderr)
        return
    head, rest = text.split(START, 1)
    _, tail = rest.split(END, 1)
    DOC.write_text(f"{head}{START}\n{md}\n{END}{tail}")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--episodes", type=int, default=100)
    ap.add_argument("--workers", type=int, default=min(2, os.cpu_count() or 1))
    ap.add_argument("--camera", action="store_true", help="render frames too (slower)")
    ap.add_argument("--conditions", default="nominal,wind,lighting,scenery,all")
    ap.add_argument("--no-doc", action="store_true", help="do not touch docs/sim.md")
    ap.add_argument("--seed0", type=int, default=0, help="first seed (seeds.toml: expert block)")
    ap.add_argument(
        "--yaw-modes",
        default="",
        help="compare yaw rules (comma list of control.yaw_mode) -> bench/results/yaw_rules.json",
    )
    ap.add_argument(
        "--set", action="append", default=[], metavar="KEY=JSON", help="SimConfig override"
    )
    args = ap.parse_args()
    extra = {k: json.loads(v) for k, v in (a.split("=", 1) for a in args.set)}
    t0 = time.perf_counter()
    names = args.conditions.split(",")
    modes = [m for m in args.yaw_modes.split(",") if m]
    compare = bool(modes)
    if not compare:
        modes = ["command"]
        if "nominal" in names:
            names.append("nominal" + NO_DODGE)  # the ablation row: what dodging buys
    seeds = list(range(args.seed0, args.seed0 + args.episodes))
    per = max(1, len(seeds) // (2 * args.workers))
    jobs = [
        (c, seeds[i : i + per], args.camera, m, extra)
        for m in modes
        for c in names
        for i in range(0, len(seeds), per)
    ]
    ctx = mp.get_context("spawn")
    with ctx.Pool(args.workers) as pool:
        parts = pool.map(run_chunk, jobs)
    by_cond: dict[str, list[dict]] = {}
    for (c, _, _, m, _), eps in zip(jobs, parts, strict=True):
        by_cond.setdefault(f"{c}, yaw {m}" if compare else c, []).extend(eps)
    rows = {c: summarize(sorted(eps, key=lambda e: e["seed"])) for c, eps in by_cond.items()}
    md = table(rows)
    print(md)
    result = {
        "bench": "expert",
        "episodes_per_condition": args.episodes,
        "seeds": [seeds[0], seeds[-1]],
        "yaw_modes": modes,
        "overrides": extra,
        "camera": args.camera,
        "conditions": rows,
        "loadavg": [round(v, 2) for v in os.getloadavg()],
        "wall_s": round(time.perf_counter() - t0, 1),
    }
    out = ROOT / "bench" / "results" / ("yaw_rules.json" if compare else "expert.json")
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(result, indent=2) + "\n")
    if not args.no_doc and not compare:
        write_doc(md)
    print(json.dumps({k: result[k] for k in ("bench", "episodes_per_condition", "wall_s")}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
