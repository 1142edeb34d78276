"""Regenerates the small bags in bags/ (`make bags`): the lockstep graph
(bridge + policy_node + dynamics_node + cmd_vel_node) flown with a fixed seed
while recorder_node records every topic of the system. Run inside
scripts/isolated.sh with the Rust binaries built (the Makefile does both).

Each bag: <name>/<name>_0.mcap + metadata.yaml, 64x64 rgb8 camera, zstd
chunks. The flights are deterministic (lockstep, seeded); the log times are
receive times and differ from run to run."""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

#: name -> bridge parameters. Small: a few seconds of flight each.
BAGS = {
    # (the fake world took no time limit when this bag was recorded: its
    # episodes ran to their end, about 4 s each)
    "fake_seed3": ["fake_world:=true", "seed:=3", "episodes:=2"],
    "pybullet_seed3": ["seed:=3", "episodes:=1", "time_limit_s:=3.0"],
}


def bin_dir() -> Path:
    target = Path(os.environ.get("CARGO_TARGET_DIR", ROOT / "target"))
    return target / os.environ.get("VISDYN_CARGO_PROFILE", "debug")


def record(name: str, bridge_params: list[str], out_dir: Path, domain: int) -> dict:
    env = dict(os.environ, ROS_DOMAIN_ID=str(domain))
    bag = out_dir / name
    if bag.exists():
        shutil.rmtree(bag)
    logs = out_dir / f".{name}.logs"
    logs.mkdir(parents=True, exist_ok=True)
    procs = {}

    def start(key: str, args: list[str]) -> None:
        procs[key] = subprocess.Popen(
            args,
            env=env,
            stdout=(logs / f"{key}.out").open("w"),
            stderr=(logs / f"{key}.err").open("w"),
        )

    b = bin_dir()
    start("recorder_node", [str(b / "recorder_node"), "--ros-args", "-p", f"output:={bag}"])
    for node in ("cmd_vel_node", "policy_node", "dynamics_node"):
        start(node, [str(b / node), "--ros-args", "-p", "use_sim_time:=true"])
    time.sleep(2.0)  # discovery: the recorder must hear the first RESET
    bridge = [sys.executable, "-m", "visdyn_bridge.bridge_node", "--ros-args"]
    for p in ["lockstep_timeout_s:=2.0", *bridge_params]:
        bridge += ["-p", p]
    res = subprocess.run(bridge, env=env, capture_output=True, text=True, timeout=300)
    if res.returncode != 0:
        raise SystemExit(f"bridge failed for {name}:\n{res.stderr[-3000:]}")
    time.sleep(1.0)  # the last messages reach the recorder
    for key in ("cmd_vel_node", "policy_node", "dynamics_node", "recorder_node"):
        procs[key].terminate()
    codes = {k: p.wait(timeout=30) for k, p in procs.items()}
    if codes["recorder_node"] != 0:
        err = (logs / "recorder_node.err").read_text()[-3000:]
        raise SystemExit(f"recorder_node exited {codes['recorder_node']}:\n{err}")
    summary = json.loads((logs / "recorder_node.out").read_text().strip().splitlines()[-1])
    shutil.rmtree(logs)
    print(res.stdout.strip())
    print(f"{name}: {summary['messages']} messages, {summary['dropped']} dropped")
    return summary


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--out", type=Path, default=ROOT / "bags")
    ap.add_argument("--only", nargs="*", default=None, help="bag names (default: all)")
    ap.add_argument("--domain", type=int, default=77)
    args = ap.parse_args()
    for i, (name, params) in enumerate(BAGS.items()):
        if args.only and name not in args.only:
            continue
        record(name, params, args.out, args.domain + i)


if __name__ == "__main__":
    main()
