"""``make bench-ppo``: phase-1 PPO env steps per second, learning included.

In the same run, interleaved, ``BENCH_REPS`` (default 3) repetitions of:

* ours, from scratch: the Rust trainer (``train phase1``, release build) on
  ``train/configs/bench_ppo.toml``: the image task (nominal world, 5 gates,
  projectiles, 64x64 camera), the full method with 16 image tokens (16-pixel
  patches), the patch encoder trained, 2 envs, n_steps 256, 4 minibatches of
  128, 4 epochs, 8,192 env steps (16 iterations: the first and the last, a
  checkpoint, never overlap, so a shorter window weighs them over a training
  run's steady state); env steps / wall time of the training loop (rollouts +
  updates + the final checkpoint; worker start-up excluded): ``scratch_*``;
* ours, as the shipped recipe's PPO phase runs (the headline
  ``steps_per_s``): the same on ``bench/ppo_finetune.toml``, from the
  from-scratch side's last checkpoint, the encoder frozen and its tokens
  cached in the rollout buffer, the KL to the start policy;
* raw: the same EnvPool with uniform random actions and no learning
  (``train env-rate``), the ceiling the trainer can reach;
* SB3: stable-baselines3 PPO, ``CnnPolicy``, the same env wrapped to
  image-only observations (64x64), ``SubprocVecEnv`` with the same number of
  envs, the same n_steps / batch size / epochs / learning rate / env steps;
  run with 1 torch thread and with one per core (torch's default), the faster of
  the two medians is the reference; env steps / wall time of ``learn()``
  (start-up excluded). SB3 trains its CNN: the headline compares a frozen
  encoder's PPO to it, ``scratch_ratio_vs_sb3`` a trained one.

Then, once each (``ppo_time_to_90.py``; ``BENCH_T90_BUDGET_S``, default 600,
0 skips it): wall time of training from scratch to 90% success on the reduced
task, ours (imitation then PPO, the shipped recipe: ``time_to_90_s``; PPO
alone: ``time_to_90_ppo_s``) and SB3 (``MultiInputPolicy`` on image +
privileged vector, ``CnnPolicy`` on the image; ``sb3_time_to_90_s`` is the
faster of the two, named in ``sb3_time_to_90_policy``);
``ratio_time_to_90_vs_sb3`` = SB3 / ours, null where the budget ran out
(``..._at_least`` then bounds it). The same with each side's confirmed time
(two evaluations in a row >= 0.9, ``ppo_time_to_90.judge``):
``time_to_90_confirmed_s``, ``sb3_time_to_90_confirmed_s``,
``ratio_time_to_90_confirmed_vs_sb3``.

Ours runs rollouts with ``run.torch_threads`` (the env workers need the other
core) and the update with ``run.update_threads`` (the workers are idle then);
with ``ppo.overlap`` (both configs) each PPO update runs on one thread beside
the next iteration's rollout (docs/training.md, "Overlapped updates").

Prints human lines, then ONE JSON line (also ``bench/results/ppo.json``):
medians, ``overhead_vs_raw_env = 1 - steps_per_s / raw_env_steps_per_s``,
``ratio_vs_sb3 = steps_per_s / sb3_steps_per_s``, the machine load.
"""

from __future__ import annotations

import csv
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
import tomllib
from pathlib import Path

import toml

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "bench"))
import ppo_time_to_90  # noqa: E402

CONFIG = ROOT / "train" / "configs" / "bench_ppo.toml"
FINETUNE_TEMPLATE = ROOT / "bench" / "ppo_finetune.toml"
RESULT = ROOT / "bench" / "results" / "ppo.json"


def build() -> Path:
    print("building the trainer (cargo build --release) ...", flush=True)
    cmd = [
        "cargo",
        "build",
        "--release",
        "--locked",
        "-p",
        "visdyn-train",
        "--bin",
        "train",
        "--message-format=json",
    ]
    proc = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True)
    if proc.returncode != 0:
        raise SystemExit(f"cargo build failed:\n{proc.stderr[-4000:]}")
    for line in proc.stdout.splitlines():
        msg = json.loads(line)
        if msg.get("reason") == "compiler-artifact" and msg.get("executable"):
            if msg["target"]["name"] == "train":
                return Path(msg["executable"])
    raise SystemExit("cargo did not report the train executable")


def last_json(text: str) -> dict:
    for line in reversed(text.strip().splitlines()):
        if line.startswith("{"):
            return json.loads(line)
    raise ValueError(f"no JSON line in:\n{text[-2000:]}")


def finetune_config(runs: Path, start: Path) -> Path:
    """``bench/ppo_finetune.toml`` with ``model.init_from`` = ``start``."""
    cfg = tomllib.loads(FINETUNE_TEMPLATE.read_text())
    cfg["model"]["init_from"] = str(start)
    path = runs / "bench_ppo_finetune.toml"
    path.write_text(toml.dumps(cfg))
    return path


def ours(exe: Path, runs: Path, rep: int, config: Path = CONFIG) -> tuple[float, float, float]:
    """(env steps/s of the training loop, env steps/s during rollouts, update s/iteration);
    the run is ``runs/<config stem>_rep<rep>``."""
    name = f"{config.stem}_rep{rep}"
    proc = subprocess.run(
        [str(exe), "phase1", "--config", str(config), "--runs-dir", str(runs)]
        + ["--name", name, "--no-plot", "--log-every", "0"],
        capture_output=True,
        text=True,
        cwd=ROOT,
    )
    if proc.returncode != 0:
        raise SystemExit(f"train phase1 failed:\n{proc.stderr[-4000:]}")
    rows = list(csv.DictReader((runs / name / "metrics.csv").open()))
    steps = [int(r["global_step"]) for r in rows]
    per_it = steps[0]
    rollout = statistics.median(per_it / float(r["time/rollout_s"]) for r in rows)
    update = statistics.median(float(r["time/update_s"]) for r in rows)
    return float(last_json(proc.stdout)["steps_per_s"]), rollout, update


def trainer_sides(exe: Path, runs: Path, rep: int) -> tuple[tuple, tuple]:
    """``ours`` from scratch (``CONFIG``), then the fine-tune
    (``FINETUNE_TEMPLATE``) from that run's last checkpoint."""
    scratch = ours(exe, runs, rep)
    ckpts = runs / f"{CONFIG.stem}_rep{rep}" / "checkpoints"
    start = ckpts / (ckpts / "latest").read_text().strip()
    return scratch, ours(exe, runs, rep, finetune_config(runs, start))


def raw(exe: Path, steps: int) -> float:
    proc = subprocess.run(
        [str(exe), "env-rate", "--config", str(CONFIG), "--steps", str(steps)],
        capture_output=True,
        text=True,
    )
    if proc.returncode != 0:
        raise SystemExit(f"train env-rate failed:\n{proc.stderr[-4000:]}")
    return float(last_json(proc.stdout)["steps_per_s"])


def sb3(cfg: dict) -> float:
    """SB3 PPO CnnPolicy on the image, ``ppo_time_to_90``'s child in its
    throughput mode (the same env wrappers)."""
    child = {**cfg, "mode": "throughput", "image_only": True}
    return float(ppo_time_to_90.run_sb3_child(child, 3600)["steps_per_s"])


def _ratio(sb3_t: float | None, ours_t: float | None, budget: float) -> dict:
    """SB3 / ours, null where either ran out of budget; when only SB3 did, the
    lower bound budget / ours (``at_least``)."""
    out = {"ratio": round(sb3_t / ours_t, 3) if ours_t and sb3_t else None}
    if ours_t and sb3_t is None:
        out["at_least"] = round(budget / ours_t, 3)
    return out


def _compared(t90: dict, tag: str, budget: float) -> dict:
    """One way of timing (``tag``: "" the first crossing, "_confirmed" the
    confirmed one; each side's ``time_to_90{tag}_s``) turned into keys: ours
    both ways, the faster SB3 policy and the ratios."""
    side_key = f"time_to_90{tag}_s"
    ours_t = t90["ours_imitation_ppo"].get(side_key)
    ppo_t = t90["ours_ppo"].get(side_key)
    sb3_sides = {"MultiInputPolicy": t90["sb3_multi_input"], "CnnPolicy": t90["sb3_cnn"]}
    reached = {k: v[side_key] for k, v in sb3_sides.items() if v.get(side_key)}
    sb3_policy = min(reached, key=reached.get) if reached else None
    sb3_t = reached.get(sb3_policy)
    main, alone = _ratio(sb3_t, ours_t, budget), _ratio(sb3_t, ppo_t, budget)
    out = {
        f"time_to_90{tag}_s": ours_t,
        f"time_to_90_ppo{tag}_s": ppo_t,
        f"sb3_time_to_90{tag}_s": sb3_t,
        f"sb3_time_to_90{tag}_policy": sb3_policy,
        f"ratio_time_to_90{tag}_vs_sb3": main["ratio"],
        f"ratio_time_to_90_ppo{tag}_vs_sb3": alone["ratio"],
    }
    if "at_least" in main:
        out[f"ratio_time_to_90{tag}_vs_sb3_at_least"] = main["at_least"]
    if "at_least" in alone:
        out[f"ratio_time_to_90_ppo{tag}_vs_sb3_at_least"] = alone["at_least"]
    return out


def time_to_90_keys(t90: dict | None, budget: float) -> dict:
    """The time-to-competence keys. Ours = imitation then PPO (the shipped
    recipe; the scripted expert is its teacher) and, apart, PPO alone; SB3 =
    the faster of its two policies (MultiInput on our inputs, Cnn on the
    image; the one that got there, or the earlier); ratio = SB3 / ours
    (> 1: ours faster). The same again with each side's confirmed time."""
    if t90 is None:
        return {"time_to_90_s": None, "sb3_time_to_90_s": None, "ratio_time_to_90_vs_sb3": None}
    return {
        **_compared(t90, "", budget),
        "sb3_multi_input_time_to_90_s": t90["sb3_multi_input"]["time_to_90_s"],
        "sb3_cnn_time_to_90_s": t90["sb3_cnn"]["time_to_90_s"],
        **_compared(t90, "_confirmed", budget),
        "time_to_90_budget_s": budget,
        "time_to_90_detail": t90,  # last: the long part
    }


def main() -> int:
    reps = int(os.environ.get("BENCH_REPS", "3"))
    t_start = time.time()
    exe = build()
    tc = tomllib.loads(CONFIG.read_text())
    ppo, env, run = tc["ppo"], tc["env"], tc["run"]
    batch = env["num_envs"] * ppo["num_steps"]
    sb3_cfg = ppo_time_to_90.sb3_settings(tc)
    sb3_threads = sorted({1, os.cpu_count() or 1})
    load_start = os.getloadavg()
    per = {"scratch": [], "raw": [], "scratch_rollout": [], "scratch_update_s": []}
    per.update({"ours": [], "ours_rollout": [], "ours_update_s": []})
    per.update({f"sb3_threads{t}": [] for t in sb3_threads})
    with tempfile.TemporaryDirectory() as runs:
        for r in range(reps):
            per["raw"].append(raw(exe, run["total_steps"] // env["num_envs"]))
            (total, rollout, update), finetune = trainer_sides(exe, Path(runs), r)
            per["scratch"].append(total)
            per["scratch_rollout"].append(rollout)
            per["scratch_update_s"].append(update)
            total, rollout, update = finetune
            per["ours"].append(total)
            per["ours_rollout"].append(rollout)
            per["ours_update_s"].append(update)
            for t in sb3_threads:
                per[f"sb3_threads{t}"].append(sb3({**sb3_cfg, "threads": t}))
            sb3_line = ", ".join(f"{t} thr {per[f'sb3_threads{t}'][-1]:.1f}" for t in sb3_threads)
            print(
                f"rep {r + 1}/{reps}: ours {per['ours'][-1]:.1f} steps/s (from scratch "
                f"{per['scratch'][-1]:.1f}), raw env "
                f"{per['raw'][-1]:.1f} steps/s, SB3 {sb3_line} steps/s "
                f"(load {os.getloadavg()[0]:.2f})",
                flush=True,
            )
    med = {k: statistics.median(v) for k, v in per.items()}
    best_t = max(sb3_threads, key=lambda t: med[f"sb3_threads{t}"])
    med["sb3"] = med[f"sb3_threads{best_t}"]
    # time to competence on the reduced task (ours x2, SB3 x2), one run each
    budget = float(os.environ.get("BENCH_T90_BUDGET_S", "600"))
    t90 = ppo_time_to_90.run_all(exe, budget, best_t) if budget > 0 else None
    load_end = os.getloadavg()
    enc = tc["model"]["patch_encoder"]
    result = {
        "steps_per_s": round(med["ours"], 2),
        "raw_env_steps_per_s": round(med["raw"], 2),
        "overhead_vs_raw_env": round(1.0 - med["ours"] / med["raw"], 4),
        "sb3_steps_per_s": round(med["sb3"], 2),
        "sb3_torch_threads": best_t,
        "ratio_vs_sb3": round(med["ours"] / med["sb3"], 3),
        # where the trainer's time goes: env steps/s while collecting (EnvPool +
        # batch-2 policy inference) and seconds per PPO update (4 epochs x 4 x 128)
        "rollout_steps_per_s": round(med["ours_rollout"], 2),
        "update_s_per_iteration": round(med["ours_update_s"], 3),
        # PPO from scratch, the patch encoder trained (bench_ppo.toml)
        "scratch_steps_per_s": round(med["scratch"], 2),
        "scratch_ratio_vs_sb3": round(med["scratch"] / med["sb3"], 3),
        "scratch_overhead_vs_raw_env": round(1.0 - med["scratch"] / med["raw"], 4),
        "scratch_rollout_steps_per_s": round(med["scratch_rollout"], 2),
        "scratch_update_s_per_iteration": round(med["scratch_update_s"], 3),
        **time_to_90_keys(t90, budget),
        "env_steps_per_iteration": batch,
        "reps": reps,
        "per_rep_steps_per_s": {k: [round(x, 2) for x in v] for k, v in per.items()},
        "load_1m_start": round(load_start[0], 2),
        "load_1m_end": round(load_end[0], 2),
        "cpus": os.cpu_count(),
        "config": {
            "file": str(FINETUNE_TEMPLATE.relative_to(ROOT)),
            "scratch_file": str(CONFIG.relative_to(ROOT)),
            "image_tokens": (enc["image_height"] // enc["patch_size"])
            * (enc["image_width"] // enc["patch_size"]),
            "variant": tc["model"]["variant"],
            "image": f"{enc['image_width']}x{enc['image_height']}",
            "num_envs": env["num_envs"],
            "n_steps": ppo["num_steps"],
            "minibatch": batch // ppo["num_minibatches"],
            "epochs": ppo["update_epochs"],
            "env_steps_per_rep": run["total_steps"],
            "torch_threads": run["torch_threads"],
            "update_threads": run.get("update_threads", run["torch_threads"]),
            "overlap": ppo.get("overlap", False),
        },
        "targets": {
            "overhead_vs_raw_env_max": 0.5,
            "ratio_vs_sb3_min": 1.5,
            "ratio_time_to_90_vs_sb3_min": 5.0,
        },
        "wall_s": round(time.time() - t_start, 1),
    }
    print(
        f"median: ours {result['steps_per_s']} steps/s, raw env {result['raw_env_steps_per_s']}"
        f" (overhead {result['overhead_vs_raw_env']:.1%}), SB3 {result['sb3_steps_per_s']}"
        f" (ratio {result['ratio_vs_sb3']:.2f}x); load {load_start[0]:.2f} -> {load_end[0]:.2f}"
    )
    RESULT.parent.mkdir(parents=True, exist_ok=True)
    RESULT.write_text(json.dumps(result, indent=1) + "\n")
    print(json.dumps(result))
    return 0


if __name__ == "__main__":
    sys.exit(main())
