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
  latency is reported too;
- loaded: the transport again under a CPU co-load on every core at normal
  priority (`stress-ng --cpu N` if installed, else Python busy loops):
  `loaded_transport_p99_ms`, `loaded_dropped`;
- view: the transport again with `view_node` and one connected viewer
  (a Foxglove WebSocket client subscribed to every channel, decoding all),
  right after each plain run: `view_transport_p99_ms`, and
  `view_transport_p99_ratio` (with / without, median over the pairs);
- flights: every learned variant's graph (`--flight-variants`: vision, rma
  and b3 with the learned dynamics_node, privileged, b1 and b2 on the policy
  alone) on `--flights` validation seeds in lockstep and in real time, with
  the default (debug) build: `lockstep_gate_rate` [95% CI],
  `realtime_gate_rate`, frames acted on and superseded per node; the
  vision-only agent's at the top level, each variant's under `variants`.

Release builds of the nodes for the transport (built here if needed).
Prints lines, ends with ONE JSON line, writes bench/results/latency.json.
Usage: python bench/bench_latency.py [--seconds 60] [--profile release]
       [--loaded-seconds 30] [--flights 20]
"""

from __future__ import annotations

import argparse
import json
import os
import re
import shutil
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


def free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def run_graph(
    policy: str,
    seconds: float,
    profile: str,
    domain: int,
    rt_priority: int = 0,
    view: bool = False,
) -> dict:
    """One real-time run of the null (or expert) graph; with `view`, the
    view node and one viewer (a Foxglove client decoding every channel)
    beside it."""
    target = Path(os.environ.get("CARGO_TARGET_DIR", ROOT / "target")) / profile
    env = dict(os.environ, ROS_DOMAIN_ID=str(domain))
    if rt_priority:
        env["VISDYN_RT_PRIORITY"] = str(rt_priority)  # every node and the bridge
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
    viewers = []
    if view:
        port = free_port()
        viewers.append(
            subprocess.Popen(
                [str(target / "view_node"), *sim, "-p", f"port:={port}"],
                env=env,
                stdout=subprocess.DEVNULL,
                stderr=open(f"{logs}/view.log", "w"),
            )
        )
        client_out = open(f"{logs}/viewer.out", "w+")
        viewers.append(
            subprocess.Popen(
                [
                    sys.executable,
                    "-m",
                    "visdyn_bridge.foxglove_client",
                    f"ws://127.0.0.1:{port}",
                    "--seconds",
                    str(seconds + 30),
                ],
                env=env,
                stdout=client_out,
                stderr=open(f"{logs}/viewer.log", "w"),
            )  # fmt: skip
        )
    lat_path = Path(logs) / "latency.json"
    time.sleep(3.0 if view else 1.0)  # let the nodes join the domain (and the viewer connect)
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
        # SIGINT as Ctrl-C even when this benchmark runs as a background job
        # (which starts its children with SIGINT ignored): it stops the bridge
        preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL),
    )
    time.sleep(seconds)
    bridge.send_signal(signal.SIGINT)
    bridge.wait(timeout=30)
    for p in (pol, cmd_vel, *viewers[:1]):
        p.terminate()
    for p in (pol, cmd_vel, *viewers[:1]):
        p.wait(timeout=10)
    viewer = {}
    if view:
        viewers[1].wait(timeout=60)  # the server went: the client reports and ends
        client_out.seek(0)
        lines = [ln for ln in client_out if ln.startswith("{")]
        viewer = json.loads(lines[-1]) if lines else {}
        if not viewer.get("messages"):
            raise RuntimeError(f"the viewer received nothing; logs in {logs}")
    policy_out.seek(0)
    stats = [json.loads(ln) for ln in policy_out if ln.startswith('{"event":"policy_stats"')]
    lat = json.loads(lat_path.read_text())
    return {"latency": lat, "policy_stats": stats[-1] if stats else {}, "viewer": viewer}


#: How each learned variant's graph is wired: with the dynamics module in
#: the loop (the policy on its predictions), or the policy alone (on the
#: privileged truth for `privileged`, on images only for B1 / B2).
ON_THE_MODULE = {"vision", "rma", "b3"}
VARIANTS = ("vision", "rma", "privileged", "b1", "b2", "b3")


def fly_agent(
    agent: Path,
    mode: str,
    seed0: int,
    episodes: int,
    profile: str,
    domain: int,
    variant: str = "vision",
) -> dict:
    """A learned variant's graph (policy_node, with the learned dynamics_node
    for the variants on the module, + cmd_vel_node) flying ``episodes``
    seeded episodes with the bridge in ``mode`` (realtime / lockstep): gate
    rate from the bridge's scoreboard, frames acted on per node from their
    exit reports."""
    target = Path(os.environ.get("CARGO_TARGET_DIR", ROOT / "target")) / profile
    env = dict(os.environ, ROS_DOMAIN_ID=str(domain))
    sim = ["--ros-args", "-p", "use_sim_time:=true"]
    # the nodes' exit reports (frames estimated, superseded) are info lines
    env["RUST_LOG"] = env.get("RUST_LOG", "warn") + ",dynamics_node=info,policy_node=info"
    logs = Path(tempfile.mkdtemp(prefix=f"visdyn_flight_{mode}_"))
    frame = json.loads((agent / "policy.json").read_text())["config"].get("frame", "world")
    module = variant in ON_THE_MODULE
    nodes = [
        ([str(target / "cmd_vel_node"), *sim], "cmd_vel"),
        (
            [str(target / "dynamics_node"), *sim, "-p", "model:=learned",
             "-p", f"checkpoint:={agent}"],
            "dynamics",
        ),
        (
            [str(target / "policy_node"), *sim, "-p", "policy:=learned",
             "-p", f"objects:={'predicted' if module else 'privileged'}",
             "-p", f"checkpoint:={agent}", "-p", f"command_frame:={frame}"],
            "policy",
        ),
    ]  # fmt: skip
    if not module:  # no dynamics module in this variant's loop
        del nodes[1]
    procs = {}
    for cmd, name in nodes:
        out = open(logs / f"{name}.out", "w+")
        err = open(logs / f"{name}.log", "w+")
        procs[name] = (subprocess.Popen(cmd, env=env, stdout=out, stderr=err), out, err)
    board = logs / "scoreboard.json"
    time.sleep(2.0)  # the models load, the nodes join the domain
    bridge = subprocess.run(
        [sys.executable, "-m", "visdyn_bridge.bridge_node", "--ros-args",
         "-p", f"mode:={mode}", "-p", f"seed:={seed0}", "-p", f"episodes:={episodes}",
         "-p", f"command_frame:={frame}", "-p", f"scoreboard_path:={board}",
         "-p", "lockstep_timeout_s:=2.0"],
        env=env, stdout=subprocess.DEVNULL, stderr=open(logs / "bridge.log", "w"),
        timeout=60 + 40 * episodes,
    )  # fmt: skip
    for p, _, _ in procs.values():
        p.send_signal(signal.SIGINT)
    for p, _, _ in procs.values():
        try:
            p.wait(timeout=15)
        except subprocess.TimeoutExpired:
            p.kill()
    records = json.loads(board.read_text()) if board.exists() else []
    if bridge.returncode != 0 or len(records) != episodes:
        raise RuntimeError(f"{mode} flight failed (rc {bridge.returncode}); logs in {logs}")
    _, pout, _ = procs["policy"]
    pout.seek(0)
    stats = [json.loads(ln) for ln in pout if ln.startswith('{"event":"policy_stats"')]
    dyn = {}
    derr = procs["dynamics"][2] if "dynamics" in procs else None
    if derr is not None:
        derr.seek(0)
    for ln in derr or []:
        if "dynamics node done" in ln:
            for key in ("published", "superseded", "action_timeouts"):
                m = re.search(rf"{key}=(\d+)", ln)
                if m:
                    dyn[key] = int(m.group(1))
    steps = sum(r["steps"] for r in records)
    gates = sum(r["gates_passed"] for r in records)
    total = sum(r["gate_count"] for r in records)
    ps = stats[-1] if stats else {}
    return {
        "variant": variant,
        "mode": mode,
        "episodes": episodes,
        "seeds": [seed0, seed0 + episodes - 1],
        "gate_rate": gates / max(total, 1),
        "per_episode_gate_rate": [r["gates_passed"] / r["gate_count"] for r in records],
        "hit_rate": sum(r["hits"] > 0 for r in records) / episodes,
        "frames": steps,
        "policy_acted": ps.get("frames"),
        "policy_superseded": ps.get("superseded"),
        "policy_act_p50_ms": ps.get("act_p50_ms"),
        "policy_act_p99_ms": ps.get("act_p99_ms"),
        "dynamics": dyn,
        "logs": str(logs),
    }


def start_coload() -> tuple[list[subprocess.Popen], str]:
    """A CPU hog on every core at normal priority: `stress-ng --cpu N` when
    installed, else one Python busy loop per core."""
    n = os.cpu_count() or 1
    if shutil.which("stress-ng"):
        cmd = ["stress-ng", "--cpu", str(n), "--quiet"]
        return [subprocess.Popen(cmd, stdout=subprocess.DEVNULL)], f"stress-ng --cpu {n}"
    spin = [sys.executable, "-c", "while True: pass"]
    return [subprocess.Popen(spin) for _ in range(n)], f"{n} Python busy loops"


def transport_keys(run: dict) -> dict:
    """The JSON keys of one null-policy transport run."""
    t = [s * 1e3 for s in run["latency"]["samples_s"]]
    return {
        "transport_p50_ms": round(pct(t, 0.5), 4),
        "transport_p99_ms": round(pct(t, 0.99), 4),
        "transport_max_ms": round(max(t), 4) if t else None,
        "transport_mean_ms": round(statistics.fmean(t), 4) if t else None,
        "frames": run["latency"]["frames"],
        "dropped": run["latency"]["dropped"],
    }


def loaded_keys(loaded: dict) -> dict:
    """The JSON keys of the transport run under the co-load."""
    return {f"loaded_{k}": v for k, v in transport_keys(loaded).items()}


def variant_keys(flights: dict) -> dict:
    """One variant's real-time vs lockstep keys."""
    lock, real = flights["lockstep"], flights["realtime"]
    lo, hi = gate_rate_ci(lock["per_episode_gate_rate"])
    return {
        "lockstep_gate_rate": round(lock["gate_rate"], 4),
        "lockstep_gate_rate_ci": [round(lo, 4), round(hi, 4)],
        "realtime_gate_rate": round(real["gate_rate"], 4),
        "realtime_inside_lockstep_ci": lo <= real["gate_rate"] <= hi,
        "flights": {
            m: {k: v for k, v in f.items() if k != "per_episode_gate_rate"}
            for m, f in flights.items()
        },
    }


def flight_keys(by_variant: dict) -> dict:
    """The JSON keys of the real-time vs lockstep flights: the vision-only
    agent's at the top level (the issue's keys), every variant's under
    `variants`."""
    if not by_variant:
        return {}
    out = dict(variant_keys(by_variant["vision"])) if "vision" in by_variant else {}
    out["variants"] = {v: variant_keys(f) for v, f in by_variant.items()}
    out["every_variant_realtime_inside_lockstep_ci"] = all(
        k["realtime_inside_lockstep_ci"] for k in out["variants"].values()
    )
    return out


def gate_rate_ci(per_episode: list[float]) -> tuple[float, float]:
    """95% percentile-bootstrap CI of the mean per-episode gate rate."""
    import numpy as np

    x = np.asarray(per_episode)
    rng = np.random.default_rng(20261213)
    means = x[rng.integers(0, len(x), size=(2000, len(x)))].mean(axis=1)
    lo, hi = np.percentile(means, [2.5, 97.5])
    return float(lo), float(hi)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=60.0)
    ap.add_argument("--profile", default="release", choices=["release", "debug"])
    ap.add_argument("--out", default=str(ROOT / "bench" / "results" / "latency.json"))
    ap.add_argument(
        "--flights", type=int, default=20, help="episodes per mode for the gate rates (0: none)"
    )
    ap.add_argument(
        "--flight-profile",
        default="debug",
        choices=["release", "debug"],
        help="the build the flights use (debug: what make demo builds, the default one)",
    )
    ap.add_argument(
        "--loaded-seconds",
        type=float,
        default=30.0,
        help="the null-policy transport again under a CPU co-load on every core (0: skip)",
    )
    ap.add_argument("--repeats", type=int, default=3, help="transport runs (medians reported)")
    ap.add_argument(
        "--view-seconds",
        type=float,
        default=60.0,
        help="the null-policy transport again with view_node and one connected viewer (0: skip)",
    )
    ap.add_argument(
        "--rt-priority",
        type=int,
        default=50,
        help="also the loaded run with VISDYN_RT_PRIORITY (SCHED_FIFO) for the graph (0: skip)",
    )
    ap.add_argument("--agent", type=Path, default=ROOT / "models" / "shipped" / "vision")
    ap.add_argument(
        "--flight-variants",
        type=lambda t: [v.strip() for v in t.split(",") if v.strip()],
        default=list(VARIANTS),
        help="the learned variants flown (their agents beside --agent: models/shipped/<variant>)",
    )
    ap.add_argument("--flight-seed0", type=int, default=5000, help="validation block (seeds.toml)")
    args = ap.parse_args()
    build = [
        "cargo",
        "build",
        "--locked",
        "-q",
        "-p",
        "visdyn_nodes",
        "-p",
        "visdyn_view",
        "--bins",
    ]
    if args.profile == "release":
        build.append("--release")
    print(f"building the nodes ({args.profile}) ...", flush=True)
    subprocess.run(build, cwd=ROOT, check=True)
    load_before = os.getloadavg()
    started = time.monotonic()
    # every run below uses domain + an offset of at most 53 (repeats x 20 + 13): <= 232
    domain = 150 + os.getpid() % 20
    runs = []
    coload_tool = None
    for rep in range(args.repeats):
        d = domain + 20 * rep
        print(
            f"[{rep + 1}/{args.repeats}] transport: {args.seconds:.0f} s real time at 30 Hz,"
            " policy:=hover ...",
            flush=True,
        )
        keys = transport_keys(run_graph("hover", args.seconds, args.profile, d))
        if args.view_seconds > 0:
            print(
                f"  with the view node and one viewer ({args.view_seconds:.0f} s) ...", flush=True
            )
            viewed = run_graph("hover", args.view_seconds, args.profile, d + 11, view=True)
            keys.update({f"view_{k}": v for k, v in transport_keys(viewed).items()})
            keys["view_client_messages"] = viewed["viewer"]["messages"]
        if args.loaded_seconds > 0:
            coload, coload_tool = start_coload()
            try:
                print(f"  under a CPU co-load ({coload_tool}) ...", flush=True)
                loaded = run_graph("hover", args.loaded_seconds, args.profile, d + 9)
                keys.update(loaded_keys(loaded))
                if args.rt_priority:
                    print(f"  ... and with SCHED_FIFO {args.rt_priority}", flush=True)
                    rt = run_graph(
                        "hover", args.loaded_seconds, args.profile, d + 10, args.rt_priority
                    )
                    keys.update({f"rt_{k}": v for k, v in loaded_keys(rt).items()})
            finally:
                for c in coload:
                    c.kill()
                    c.wait()
        keys["loadavg"] = [round(x, 2) for x in os.getloadavg()]
        runs.append(keys)
    print("model: the scripted expert, 20 s ...", flush=True)
    expert = run_graph("scripted_expert", 20.0, args.profile, domain + 1)
    flights = {}
    if args.flights > 0:
        if args.flight_profile != args.profile:
            fb = ["cargo", "build", "--locked", "-q", "-p", "visdyn_nodes", "--bins"]
            subprocess.run(
                fb + (["--release"] if args.flight_profile == "release" else []),
                cwd=ROOT,
                check=True,
            )
        for j, variant in enumerate(args.flight_variants):
            agent = args.agent if variant == "vision" else args.agent.parent / variant
            flights[variant] = {}
            for k, mode in enumerate(("lockstep", "realtime")):
                print(f"flights: {variant} ({agent.name}), {args.flights} episodes, {mode} ...",
                      flush=True)  # fmt: skip
                flights[variant][mode] = fly_agent(
                    agent,
                    mode,
                    args.flight_seed0,
                    args.flights,
                    args.flight_profile,
                    domain + 2 + 2 * j + k,
                    variant,
                )
    e = [s * 1e3 for s in expert["latency"]["samples_s"]]
    medians = {
        k: statistics.median(r[k] for r in runs)
        for k in runs[0]
        if isinstance(runs[0][k], int | float)
    }
    view_ratio = {}
    if args.view_seconds > 0:
        # the view's cost: p99 with it / without it, per repeat (each pair
        # run back to back), the median of those ratios
        view_ratio = {
            "view_transport_p99_ratio": round(
                statistics.median(r["view_transport_p99_ms"] / r["transport_p99_ms"] for r in runs),
                3,
            ),
            "view_transport_p50_ratio": round(
                statistics.median(r["view_transport_p50_ms"] / r["transport_p50_ms"] for r in runs),
                3,
            ),
        }
    result = {
        "bench": "latency",
        # every transport figure: the median of the repeats (each in "repeats")
        **medians,
        **view_ratio,
        "repeats": runs,
        "model_p50_ms": expert["policy_stats"].get("act_p50_ms"),
        "model_p99_ms": expert["policy_stats"].get("act_p99_ms"),
        "expert_end_to_end_p50_ms": round(pct(e, 0.5), 4),
        "expert_end_to_end_p99_ms": round(pct(e, 0.99), 4),
        "expert_dropped": expert["latency"]["dropped"],
        "targets": {"transport_p99_ms_max": 3.0, "dropped_max": 0},
        **flight_keys(flights),
        "loaded_targets": {"transport_p99_ms_max": 10.0, "dropped_max_share": 0.005},
        "config": {
            "seconds": args.seconds,
            "profile": args.profile,
            "control_hz": 30,
            "camera_px": [64, 64],
            "world": "pybullet",
            "transport": "cyclonedds<->rustdds, lo",
            "loaded_seconds": args.loaded_seconds,
            "coload": coload_tool,
            "rt_priority": args.rt_priority,
            "view_seconds": args.view_seconds,
            "view": "view_node (same profile) + one viewer decoding every channel"
            " (visdyn_bridge.foxglove_client)",
            "flights": {
                "agent": str(args.agent.relative_to(ROOT))
                if args.agent.is_relative_to(ROOT)
                else str(args.agent),
                "variants": args.flight_variants,
                "episodes_per_mode": args.flights,
                "seed0": args.flight_seed0,
                "profile": args.flight_profile,
            },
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
        f"p99 {result['transport_p99_ms']} ms over {result['frames']} frames,"
        f" dropped {result['dropped']} (medians of {len(runs)} runs)"
    )
    if view_ratio:
        print(
            f"with the view node + one viewer: p99 {result['view_transport_p99_ms']} ms,"
            f" dropped {result['view_dropped']}; p99 ratio with/without"
            f" {view_ratio['view_transport_p99_ratio']} (median of {len(runs)} pairs)"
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
