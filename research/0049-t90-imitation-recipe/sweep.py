"""research/0049: does the benchmark's imitation-then-PPO side (bench/ppo_time_to_90.py)
swing because it drops the reduced recipe's [imitation] settings (learning rate 5e-4,
4 epochs) for the trainer's defaults (1e-3)? Each setting from scratch, evaluated after
every iteration (512 env steps) on the benchmark's 20 phase1_eval episodes; env steps
and training seconds (evaluations taken out, as the benchmark).

  python research/0049-t90-imitation-recipe/sweep.py OUT.json TRAIN ITERATIONS SEED NAME=k:v,k:v ...
"""

import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import toml

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT / "bench"))
import ppo_time_to_90 as t90  # noqa: E402

sys.path.insert(0, str(ROOT / "research" / "0040-t90-imitation"))
from sweep import parse  # noqa: E402  (NAME=k:v,k:v, as research/0040's sweep)


def run(exe: Path, runs: Path, name: str, imitation: dict, iterations: int, seed: int) -> list:
    cfg = t90.ours_config(imitation=True)
    # the settings as run (2026-12-25): the trainer's defaults but for these
    cfg["imitation"] = {"iterations": t90.IMITATION_ITERATIONS, "beta_start": 1.0, **imitation}
    # the run must leave PPO iterations after imitation; stopped after `iterations`
    total = max(iterations, cfg["imitation"]["iterations"] + 1)
    cfg["run"].update(name=name, total_steps=total * 512, seed=seed)
    path = runs / f"{name}.toml"
    path.write_text(toml.dumps(cfg))
    proc = subprocess.Popen(
        [str(exe), "phase1", "--config", str(path), "--runs-dir", str(runs)]
        + ["--name", name, "--no-plot", "--log-every", "0"],
        stdout=subprocess.DEVNULL,
    )
    while proc.poll() is None and len(t90._rows(runs / name / "eval.csv")) < iterations:
        time.sleep(0.5)
    if proc.poll() is None:
        proc.kill()
    proc.wait()
    rows = t90._rows(runs / name / "eval.csv")[:iterations]
    if len(rows) < iterations:
        raise SystemExit(f"{name}: the run ended after {len(rows)} evaluations")
    wall = {r["iteration"]: float(r["time/wall_s"]) for r in t90._rows(runs / name / "metrics.csv")}
    out, eval_s = [], 0.0
    for r in rows:
        # [env steps, training wall seconds (evaluations taken out), success], as the benchmark
        train_s = wall[r["iteration"]] - eval_s
        eval_s += float(r["time/eval_s"])
        out.append([int(r["global_step"]), round(train_s, 1), float(r["success_rate"])])
    return out


if __name__ == "__main__":
    out, exe = Path(sys.argv[1]), Path(sys.argv[2])
    iterations, seed = int(sys.argv[3]), int(sys.argv[4])
    results = json.loads(out.read_text()) if out.exists() else {}
    with tempfile.TemporaryDirectory() as d:
        for spec in sys.argv[5:]:
            name, imitation = parse(spec)
            evals = run(exe, Path(d), name, imitation, iterations, seed)
            key = f"{name}/seed{seed}"
            results[key] = {"imitation": imitation, "seed": seed, "evals": evals}
            out.write_text(json.dumps(results, indent=1))
            print(key, imitation, [e[2] for e in evals], evals[-1][1], flush=True)
