"""bench-demo: how long `make demo` takes on this machine (issue 6: "under a
few minutes").

Runs the demo script exactly as `make demo` does (scripts/demo.sh: the
idempotent set-up check, the Rust build check, the seeded flight through the
full ROS 2 graph in lockstep with the shipped vision-only agent, the recorded
bag's summary and the GIF), ``--reps`` times, into a temporary output folder
(``VISDYN_DEMO_OUT``) so runs/demo is left alone. Each repetition's output is
streamed and time-stamped, so the wall time splits into the demo's phases
(the lines it prints starting with ``==>``).

References, measured in the same run:

* ``budget_s``: "a few minutes", taken as 180 s; ``ratio_vs_budget`` =
  median demo wall time / 180 s (< 1 means within it);
* the flight's simulated duration (the scoreboard's ``time_s``):
  ``flight_wall_per_sim_s`` = wall time of the flight phase / simulated
  seconds (lockstep runs as fast as the graph allows; 1.0 would be real
  time).

This measures the demo with the set-up already done (venv, libtorch and the
Rust build cached): a fresh machine first pays the one-time set-up, which the
test command pays too (README). Medians over the repetitions; prints lines,
ends with ONE JSON line, writes bench/results/demo.json.
Usage: python bench/bench_demo.py [--reps N]
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from report import Stamp

ROOT = Path(__file__).resolve().parents[1]
BUDGET_S = 180.0


def run_once(out: Path, seed: int) -> dict:
    """One `scripts/demo.sh` run; returns its wall time, per-phase times and
    the scoreboard. Raises with the demo's output on failure."""
    env = dict(os.environ, VISDYN_DEMO_OUT=str(out), VISDYN_DEMO_SEED=str(seed))
    t0 = time.perf_counter()
    marks: list[tuple[str, float]] = [("set-up check", t0)]
    lines: list[str] = []
    proc = subprocess.Popen(
        ["scripts/demo.sh"],
        cwd=ROOT,
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        bufsize=1,
    )
    assert proc.stdout is not None
    for line in proc.stdout:
        now = time.perf_counter()
        lines.append(line)
        if line.startswith("==> "):
            name = line[4:].strip()
            if name.startswith("demo:"):
                name = "flight"
            marks.append((name, now))
    rc = proc.wait()
    t1 = time.perf_counter()
    if rc != 0:
        sys.stdout.write("".join(lines[-40:]))
        raise SystemExit(f"bench-demo: scripts/demo.sh failed (rc {rc})")
    marks.append(("end", t1))
    phases = {marks[i][0]: marks[i + 1][1] - marks[i][1] for i in range(len(marks) - 1)}
    board = json.loads((out / "scoreboard.json").read_text())
    gif = out / "flight.gif"
    if not gif.is_file() or gif.stat().st_size == 0:
        raise SystemExit(f"bench-demo: the demo wrote no GIF at {gif}")
    policy = next((ln.strip() for ln in lines if ln.strip().startswith("policy:")), "")
    return {
        "wall_s": t1 - t0,
        "phases": phases,
        "sim_s": sum(float(e["time_s"]) for e in board),
        "steps": sum(int(e["steps"]) for e in board),
        "gates_passed": [int(e["gates_passed"]) for e in board],
        "outcomes": [e["outcome"] for e in board],
        "policy": policy,
        "gif_bytes": gif.stat().st_size,
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--reps", type=int, default=3)
    ap.add_argument("--seed", type=int, default=3, help="the demo's seed (its default)")
    args = ap.parse_args()
    if args.reps < 1:
        raise SystemExit("bench-demo: --reps must be >= 1")
    stamp = Stamp()
    print(
        f"bench-demo: scripts/demo.sh x{args.reps}, seed {args.seed}, "
        f"load {stamp.load_1min_start:.2f} (1 min avg), {os.cpu_count()} cpus"
    )
    runs = []
    tmp = Path(tempfile.mkdtemp(prefix="visdyn_bench_demo_"))
    try:
        for r in range(args.reps):
            res = run_once(tmp / f"rep{r}", args.seed)
            runs.append(res)
            parts = ", ".join(f"{k} {v:.1f} s" for k, v in res["phases"].items())
            print(
                f"  rep {r}: {res['wall_s']:.1f} s ({parts}); flew {res['sim_s']:.1f} s "
                f"simulated, gates {res['gates_passed']}, {res['outcomes']}"
            )
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    # the same seed must fly the same episode every time (lockstep, seeded)
    first = runs[0]
    same = all(r["steps"] == first["steps"] and r["outcomes"] == first["outcomes"] for r in runs)
    wall = statistics.median(r["wall_s"] for r in runs)
    phases = {
        n: round(statistics.median(r["phases"].get(n, 0.0) for r in runs), 2)
        for n in first["phases"]
    }
    flight, sim_s = phases["flight"], first["sim_s"]
    print(first["policy"])
    print(
        f"median {wall:.1f} s per demo = {wall / BUDGET_S:.2f} x the {BUDGET_S:.0f} s budget; "
        f"the flight {flight:.1f} s wall for {sim_s:.1f} s simulated "
        f"({flight / sim_s:.2f} s wall per simulated s); same episode every rep: {same}"
    )
    result = {
        "demo_wall_s": round(wall, 2),
        "budget_s": BUDGET_S,
        "ratio_vs_budget": round(wall / BUDGET_S, 3),
        "flight_wall_s": flight,
        "flight_sim_s": round(sim_s, 2),
        "flight_wall_per_sim_s": round(flight / sim_s, 3),
        "phases_s": phases,
        "per_rep_wall_s": [round(r["wall_s"], 2) for r in runs],
        "episode": {
            "seed": args.seed,
            "steps": first["steps"],
            "gates_passed": first["gates_passed"],
            "outcomes": first["outcomes"],
            "identical_across_reps": same,
        },
        "policy": first["policy"].removeprefix("policy: "),
        "gif_bytes": first["gif_bytes"],
        "setup": "warm (venv, libtorch and the Rust build already in place)",
        "reps": args.reps,
    }
    stamp.finish("demo", result)


if __name__ == "__main__":
    main()
