"""research/0048: does `ppo.overlap` (decoupled PPO on a batch one update
behind) learn as on-policy PPO does? PPO alone from scratch on the reduced
task (train/configs/phase1_reduced.toml's world, bench_ppo.toml's model: the
time-to-90 benchmark's PPO-alone side), overlap off and on, training seeds
1-3, the same env-step budget.

    source scripts/env.sh
    python research/0048-overlap-learning/run.py [--steps 32768] [--runs-dir runs/0048]

A finished run (its summary in summary.json) is not flown again, so the
command continues where a stopped one left off. Prints one JSON line per run
and writes research/0048-overlap-learning/summary.json.
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import shutil
import subprocess
import tomllib
from pathlib import Path

import toml

ROOT = Path(__file__).resolve().parents[2]
HERE = Path(__file__).resolve().parent
REDUCED = ROOT / "train" / "configs" / "phase1_reduced.toml"
BENCH = ROOT / "train" / "configs" / "bench_ppo.toml"
SEEDS = (1, 2, 3)


def config(seed: int, overlap: bool, steps: int) -> dict:
    cfg = tomllib.loads(REDUCED.read_text())
    cfg["run"].update(
        name=f"overlap{int(overlap)}_s{seed}",
        seed=seed,
        total_steps=steps,
        update_threads=2,
        checkpoint_every=1_000_000,
    )
    cfg["imitation"] = {"iterations": 0}
    cfg["ppo"]["overlap"] = overlap
    cfg["model"] = tomllib.loads(BENCH.read_text())["model"]
    cfg["eval"] = {"every": 16, "episodes": 20, "seed": 1_000_000}
    return cfg


def summarise(run: Path, last_steps: int) -> dict:
    eps = list(csv.DictReader((run / "episodes.csv").open()))
    end = max(int(e["global_step"]) for e in eps)
    tail = [e for e in eps if int(e["global_step"]) > end - last_steps]
    evals = list(csv.DictReader((run / "eval.csv").open()))
    metrics = list(csv.DictReader((run / "metrics.csv").open()))
    return {
        "episodes": len(eps),
        "tail_episodes": len(tail),
        "tail_return_mean": sum(float(e["return"]) for e in tail) / len(tail),
        "tail_success": sum(e["outcome"] == "success" for e in tail) / len(tail),
        "eval_success": [[int(r["global_step"]), float(r["success_rate"])] for r in evals],
        "wall_s": float(metrics[-1]["time/wall_s"]),
    }


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--steps", type=int, default=32_768)
    ap.add_argument("--last-steps", type=int, default=8_192)
    ap.add_argument("--runs-dir", type=Path, default=ROOT / "runs" / "0048")
    args = ap.parse_args()
    exe = Path(os.environ["CARGO_TARGET_DIR"]) / "release" / "train"
    args.runs_dir.mkdir(parents=True, exist_ok=True)
    out_path = HERE / "summary.json"
    done = json.loads(out_path.read_text()) if out_path.exists() else {}
    for seed in SEEDS:
        for overlap in (False, True):
            cfg = config(seed, overlap, args.steps)
            name = cfg["run"]["name"]
            if name in done:
                continue
            path = args.runs_dir / f"{name}.toml"
            path.write_text(toml.dumps(cfg))
            run_dir = args.runs_dir / name
            if (run_dir / "checkpoints").is_dir():
                # stopped by SIGINT (a checkpoint then): continue it bit for bit
                where = ["--resume", str(run_dir)]
            else:
                # killed before any checkpoint: nothing to keep
                shutil.rmtree(run_dir, ignore_errors=True)
                where = ["--config", str(path), "--runs-dir", str(args.runs_dir), "--name", name]
            subprocess.run(
                [str(exe), "phase1", *where, "--no-plot", "--log-every", "0"],
                check=True,
                stdout=subprocess.DEVNULL,
            )
            done[name] = {
                "seed": seed,
                "overlap": overlap,
                "steps": args.steps,
                **summarise(args.runs_dir / name, args.last_steps),
            }
            print(json.dumps({name: done[name]}), flush=True)
            out_path.write_text(json.dumps(done, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
