"""research/0040: how many env steps the reduced task's imitation-then-PPO
recipe (bench/ppo_time_to_90.py's "ours, imitation then PPO") needs to reach
90% success, per imitation setting; evaluated every iteration (512 steps) on
the 20 phase1_eval episodes the benchmark uses. Env steps, not wall time, so
it can run beside other work.

  python research/0040-t90-imitation/sweep.py OUT.json NAME=k:v,k:v ...
"""

import json
import subprocess
import sys
import tempfile
import tomllib
from pathlib import Path

import toml

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT / "bench"))
import ppo_time_to_90 as t90  # noqa: E402


def run(exe: Path, runs: Path, name: str, imitation: dict, iterations: int) -> list:
    cfg = tomllib.loads(t90.REDUCED.read_text())
    cfg["run"].update(
        name=name, total_steps=iterations * 512, update_threads=2, checkpoint_every=1_000_000
    )
    cfg["eval"] = {"every": 1, "episodes": t90.EVAL_EPISODES, "seed": t90.EVAL_SEED}
    cfg["model"] = tomllib.loads(t90.BENCH.read_text())["model"]
    cfg["imitation"] = {"iterations": t90.IMITATION_ITERATIONS, "beta_start": 1.0, **imitation}
    path = runs / f"{name}.toml"
    path.write_text(toml.dumps(cfg))
    subprocess.run(
        [
            str(exe),
            "phase1",
            "--config",
            str(path),
            "--runs-dir",
            str(runs),
            "--name",
            name,
            "--no-plot",
            "--log-every",
            "0",
        ],
        check=True,
        stdout=subprocess.DEVNULL,
    )
    rows = t90._rows(runs / name / "eval.csv")
    return [[int(r["global_step"]), float(r["success_rate"])] for r in rows]


def parse(spec: str) -> tuple[str, dict]:
    name, _, kv = spec.partition("=")
    out = {}
    for item in filter(None, kv.split(",")):
        k, v = item.split(":")
        out[k] = int(v) if v.isdigit() else float(v)
    return name, out


if __name__ == "__main__":
    out = Path(sys.argv[1])
    exe = Path(sys.argv[2])
    results = json.loads(out.read_text()) if out.exists() else {}
    with tempfile.TemporaryDirectory() as d:
        for spec in sys.argv[3:]:
            name, imitation = parse(spec)
            evals = run(exe, Path(d), name, imitation, t90.IMITATION_ITERATIONS + 1)
            results[name] = {"imitation": imitation, "evals": evals}
            out.write_text(json.dumps(results, indent=1))
            print(name, imitation, [s for _, s in evals], flush=True)
