"""bench-latency: camera publish -> /cmd_vel receipt through the ROS 2 graph.

The bridge runs the PyBullet world in real time (30 Hz, 64x64 camera) and
stamps, on the wall clock, each image it publishes and the first /cmd_vel
that arrives after it (a Cyclone listener, so the bridge's own loop adds
nothing). Between them: DDS to the Rust policy_node, the policy, DDS to
cmd_vel_node, DDS back.

- transport: the graph with the null policy (`policy:=hover`, no model
  time): p50 / p99 over every frame of a `--seconds` run; `dropped` counts
  frames no command answered before the next frame;
- model: the scripted expert's own time per frame in policy_node
  (`act_p50_ms`), from a second run with the expert, whose end-to-end
  latency is reported too.

Release builds of the nodes (built here if needed). Prints lines, ends with
ONE JSON line, writes bench/results/latency.json.
Usage: python bench/bench_latency.py [--seconds 60] [--profile release]
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def pct(xs: list[float], q: float) -> float:
    s = sorted(xs)
    return s[min(len(s) - 1, max(0, round((len(s) - 1) * q)))] if s else float("nan")


def run_graph(policy: str, seconds: float, profile: str, domain: int) -> dict:
    target = Path(os.environ.get("CARGO_TARGET_DIR", ROOT / "target")) / profile
    env = dict(os.environ, ROS_DOMAIN_ID=str(domain))
    sim = ["--ros-args", "-p", "use_sim_time:=true"]
    logs = tempfile.mkdtemp(prefix="visdyn_latency_")
    cmd_vel = subprocess.Popen(
        [str(target / "cmd_vel_node"), *sim],
        env=env,
        stdout=subprocess.DEVNULL,
        stderr=open(f"{logs}/cmd_vel.log", "w"),
    )
    policy_out = open(f"{logs}/policy.out", "w+")
    pol = subprocess.Popen(
        [str(target / "policy_node"), *sim, "-p", f"policy:={policy}"],
        env=env,
        stdout=policy_out,
        stderr=open(f"{logs}/policy.log", "w"),
    )
    lat_path = Path(logs) / "latency.json"
    time.sleep(1.0)  # let the nodes join the domain
    # Episodes follow one another (a hovering drone is soon hit) until the
    # wall-clock budget is spent; SIGINT stops the bridge, which still
    # writes its latency record.
    bridge = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "visdyn_bridge.bridge_node",
            "--ros-args",
            "-p",
            "mode:=realtime",
            "-p",
            "episodes:=100000",
            "-p",
            f"latency_path:={lat_path}",
            "-p",
            "seed:=0",
        ],
        env=env,
        stdout=subprocess.DEVNULL,
        stderr=open(f"{logs}/bridge.log", "w"),
    )
    time.sleep(seconds)
    bridge.send_signal(signal.SIGINT)
    bridge.wait(timeout=30)
    for p in (pol, cmd_vel):
        p.terminate()
    for p in (pol, cmd_vel):
        p.wait(timeout=10)
    policy_out.seek(0)
    stats = [json.loads(ln) for ln in policy_out if ln.startswith('{"event":"policy_stats"')]
    lat = json.loads(lat_path.read_text())
    return {"latency": lat, "policy_stats": stats[-1] if stats else {}}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=60.0)
    ap.add_argument("--profile", default="release", choices=["release", "debug"])
    ap.add_argument("--out", default=str(ROOT / "bench" / "results" / "latency.json"))
    args = ap.parse_args()
    build = ["cargo", "build", "--locked", "-q", "-p", "visdyn_nodes", "--bins"]
    if args.profile == "release":
        build.append("--release")
    print(f"building the nodes ({args.profile}) ...", flush=True)
    subprocess.run(build, cwd=ROOT, check=True)
    load_before = os.getloadavg()
    started = time.monotonic()
    domain = 150 + os.getpid() % 50
    print(f"transport: {args.seconds:.0f} s real time at 30 Hz, policy:=hover ...", flush=True)
    hover = run_graph("hover", args.seconds, args.profile, domain)
    print("model: the scripted expert, 20 s ...", flush=True)
    expert = run_graph("scripted_expert", 20.0, args.profile, domain + 1)
    t = [s * 1e3 for s in hover["latency"]["samples_s"]]
    e = [s * 1e3 for s in expert["latency"]["samples_s"]]
    result = {
        "bench": "latency",
        "transport_p50_ms": round(pct(t, 0.5), 4),
        "transport_p99_ms": round(pct(t, 0.99), 4),
        "transport_max_ms": round(max(t), 4) if t else None,
        "transport_mean_ms": round(statistics.fmean(t), 4) if t else None,
        "frames": hover["latency"]["frames"],
        "dropped": hover["latency"]["dropped"],
        "model_p50_ms": expert["policy_stats"].get("act_p50_ms"),
        "model_p99_ms": expert["policy_stats"].get("act_p99_ms"),
        "expert_end_to_end_p50_ms": round(pct(e, 0.5), 4),
        "expert_end_to_end_p99_ms": round(pct(e, 0.99), 4),
        "expert_dropped": expert["latency"]["dropped"],
        "targets": {"transport_p99_ms_max": 3.0, "dropped_max": 0},
        "config": {
            "seconds": args.seconds,
            "profile": args.profile,
            "control_hz": 30,
            "camera_px": [64, 64],
            "world": "pybullet",
            "transport": "cyclonedds<->rustdds, lo",
        },
        "machine": {
            "loadavg_before": load_before,
            "loadavg_after": os.getloadavg(),
            "cpus": os.cpu_count(),
        },
        "wall_s": round(time.monotonic() - started, 1),
    }
    print(
        f"transport (null policy): p50 {result['transport_p50_ms']} ms, "
        f"p99 {result['transport_p99_ms']} ms over {len(t)} frames, dropped {result['dropped']}"
    )
    print(
        f"model (scripted expert act): p50 {result['model_p50_ms']} ms; "
        f"expert end to end p50 {result['expert_end_to_end_p50_ms']} ms"
    )
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(result) + "\n")
    print(json.dumps(result))
    return 0


if __name__ == "__main__":
    sys.exit(main())
