"""Time to competence for ``make bench-ppo``: wall seconds of training from
scratch until 90% episode success on the reduced task (one gate, no
projectiles: ``train/configs/phase1_reduced.toml``'s world), stopped at a stated
budget.

Every side is judged the same way: every ``EVAL_EVERY_STEPS`` env steps, the
policy's deterministic action on ``EVAL_EPISODES`` fixed episodes (seeds of the
``phase1_eval`` block, validation data; the same seeds for every side); the
time is the training wall clock at the first evaluation with success >= 0.9,
the evaluations' own time taken out. None when the budget ran out first.
A 20-episode evaluation swings (0.85 -> 0 -> 0.9 in one run, research/0043),
so each side also gets a confirmed time: the first evaluation >= 0.9 whose next
evaluation (512 env steps on) is >= 0.9 too, timed at the first of the two;
every side runs on until it has one or its budget is out (``judge``).

* ours, PPO alone: ``train phase1`` on the reduced config from scratch, with
  ``bench_ppo.toml``'s model (16 image tokens);
* ours, imitation then PPO: the same with ``imitation.iterations`` DAgger
  iterations on the scripted expert first (the expert is the teacher: its
  labels are training labels, never a flight input);
* SB3 PPO ``MultiInputPolicy`` on image + the privileged vector (the same
  inputs as ours) and ``CnnPolicy`` on the image alone, the same env,
  ``SubprocVecEnv`` with the same number of envs and the same PPO
  hyperparameters.

Our evaluation flies the policy as the nodes do (the mean action through
``cmd_vel``'s safety: speed clamp and acceleration limit); SB3's sends its
deterministic action to the env (which clamps to the speed cap). Both deal
the episodes over ``num_envs`` env processes (ours: the trainer's evaluation
pool; SB3's: ``sb3_env.fly``, one batched predict a step), so an evaluation
costs each side about the same wall time; it is not counted as training.
"""

from __future__ import annotations

import csv
import json
import os
import signal
import subprocess
import sys
import tempfile
import time
import tomllib
from pathlib import Path

import toml

ROOT = Path(__file__).resolve().parents[1]
REDUCED = ROOT / "train" / "configs" / "phase1_reduced.toml"
BENCH = ROOT / "train" / "configs" / "bench_ppo.toml"
EVAL_EPISODES = 20
# Every iteration (x 512 env steps), for every side: at every 4 (2,048 steps),
# a side at 90% after 1,024 steps was timed at 4,096 (research/0040).
EVAL_EVERY_ITERATIONS = 1
EVAL_SEED = 1_000_000  # seeds.toml "phase1_eval"
IMITATION_ITERATIONS = 20
# 8 epochs over the aggregated data per DAgger iteration, not ppo.update_epochs'
# 4: two in a row >= 0.9 by iteration 5 in 3 of 3 training seeds, against 1 of
# 3 by iteration 10 at 4 (research/0049)
IMITATION_EPOCHS = 8


def judge(evals: list, budget_s: float) -> dict:
    """A side's times from its evaluations ``[env_steps, train_s, success]``,
    in order: the first >= 0.9 (``time_to_90_s``) and the first >= 0.9 that the
    next evaluation confirms (``time_to_90_confirmed_s``, timed at the first of
    the two); None where that came after ``budget_s`` of training or never."""
    out = {"time_to_90_s": None, "env_steps": None}
    out.update({"time_to_90_confirmed_s": None, "confirmed_env_steps": None})
    for i, (steps, t, s) in enumerate(evals):
        if t > budget_s:
            break
        if s < 0.9:
            continue
        if out["time_to_90_s"] is None:
            out["time_to_90_s"], out["env_steps"] = t, steps
        if i + 1 < len(evals) and evals[i + 1][2] >= 0.9:
            out["time_to_90_confirmed_s"], out["confirmed_env_steps"] = t, steps
            break
    return out


def finished(evals: list, budget_s: float) -> bool:
    """Whether a side can stop: it has a confirmed time, or its last evaluation
    is past the budget (which is the confirming one of any crossing before)."""
    if judge(evals, budget_s)["time_to_90_confirmed_s"] is not None:
        return True
    return bool(evals) and evals[-1][1] > budget_s


def eval_shares(first_seed: int, episodes: int, num_envs: int) -> list[list[int]]:
    """The evaluation's seeds ``first_seed .. first_seed + episodes - 1`` dealt
    round-robin to ``min(num_envs, episodes)`` envs (SB3's evaluation processes)."""
    if episodes < 1 or num_envs < 1:
        raise ValueError(f"episodes {episodes} and num_envs {num_envs} must be >= 1")
    n = min(num_envs, episodes)
    return [list(range(first_seed + i, first_seed + episodes, n)) for i in range(n)]


def _reduced() -> dict:
    return tomllib.loads(REDUCED.read_text())


def ours_config(imitation: bool) -> dict:
    """Our side's config: the reduced task's, run until the budget stops it,
    ``bench_ppo.toml``'s model, and ``IMITATION_ITERATIONS`` DAgger iterations
    (``IMITATION_EPOCHS`` epochs each) first or none (PPO alone: the reduced
    config's own ``[imitation]``, the shipped recipe's 40 iterations, replaced
    too)."""
    cfg = _reduced()
    name = "t90_imitation_ppo" if imitation else "t90_ppo"
    cfg["run"]["name"] = name
    cfg["run"]["total_steps"] = 10_000_000  # the budget stops it
    cfg["run"]["update_threads"] = 2
    cfg["run"]["checkpoint_every"] = 1_000_000
    # each PPO update beside the next rollout, as bench_ppo.toml's
    cfg["ppo"]["overlap"] = tomllib.loads(BENCH.read_text())["ppo"].get("overlap", False)
    cfg["eval"] = {"every": EVAL_EVERY_ITERATIONS, "episodes": EVAL_EPISODES, "seed": EVAL_SEED}
    # the model of the benchmark's image task (bench_ppo.toml: 16 image tokens)
    cfg["model"] = tomllib.loads(BENCH.read_text())["model"]
    if imitation:
        cfg["imitation"] = {
            "iterations": IMITATION_ITERATIONS,
            "beta_start": 1.0,
            "epochs": IMITATION_EPOCHS,
        }
    else:
        cfg["imitation"] = {"iterations": 0}
    return cfg


def ours(exe: Path, runs: Path, budget_s: float, imitation: bool) -> dict:
    """Our trainer on the reduced task; its eval.csv judged as it is written."""
    cfg = ours_config(imitation)
    name = cfg["run"]["name"]
    path = runs / f"{name}.toml"
    path.write_text(toml.dumps(cfg))
    run_dir = runs / name
    proc = subprocess.Popen(
        [str(exe), "phase1", "--config", str(path), "--runs-dir", str(runs)]
        + ["--name", name, "--no-plot", "--log-every", "0"],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
    )
    t0 = time.perf_counter()
    result = {"evals": []}
    try:
        while True:
            time.sleep(0.5)
            rows = _rows(run_dir / "eval.csv")
            metrics = {r["iteration"]: r for r in _rows(run_dir / "metrics.csv")}
            eval_s = 0.0
            result["evals"] = []
            for r in rows:
                eval_s += float(r["time/eval_s"])
                m = metrics.get(r["iteration"])
                if m is None:
                    continue
                # the training wall clock at this evaluation, evaluations taken out
                train_s = float(m["time/wall_s"]) - (eval_s - float(r["time/eval_s"]))
                succ = float(r["success_rate"])
                result["evals"].append([int(r["global_step"]), round(train_s, 1), succ])
            if finished(result["evals"], budget_s):
                break
            if proc.poll() is not None:
                raise SystemExit(f"train phase1 ({name}) ended:\n{proc.stderr.read()[-4000:]}")
            # the budget is training time: the evaluations' own time is added
            if time.perf_counter() - t0 > budget_s + eval_s + 60:
                break
    finally:
        if proc.poll() is None:
            proc.send_signal(signal.SIGKILL)
            proc.wait()
    return {**judge(result["evals"], budget_s), **result, "budget_s": budget_s}


def _rows(path: Path) -> list[dict]:
    if not path.exists():
        return []
    with path.open() as f:
        rows = list(csv.DictReader(f))
    # a row being written has fewer fields than the header: left out
    return [r for r in rows if None not in r.values()]


SB3_CHILD = r"""
import json, sys, time
import torch
cfg = json.loads(sys.argv[1])
torch.set_num_threads(cfg["threads"])
sys.path.insert(0, cfg["bench_dir"])
import sb3_env
from ppo_time_to_90 import eval_shares, finished
from stable_baselines3 import PPO
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.vec_env import SubprocVecEnv

def make(i):
    def f():
        from stable_baselines3.common.monitor import Monitor
        return Monitor(sb3_env.env(cfg["sim"], cfg["image_only"]))
    return f

class Judge(BaseCallback):
    # the evaluation episodes dealt over num_envs processes, as ours are (each
    # episode is its seed's: the same episodes as flown one by one)
    def __init__(self):
        super().__init__()
        self.shares = eval_shares(cfg["eval_seed"], cfg["eval_episodes"], cfg["num_envs"])
        self.eval_env = SubprocVecEnv(
            [sb3_env.eval_env_factory(cfg["sim"], cfg["image_only"], s) for s in self.shares],
            start_method="spawn")
        self.next_eval = cfg["eval_every"]
        self.eval_s = 0.0
        self.t0 = time.perf_counter()
        self.evals = []
    def success(self):
        flown = sb3_env.fly(self.model, self.eval_env, self.shares)
        return sum(e["outcome"] == "success" for e in flown.values()) / cfg["eval_episodes"]
    def _on_step(self):
        if self.num_timesteps < self.next_eval:
            return True
        self.next_eval += cfg["eval_every"]
        t = time.perf_counter()
        s = self.success()
        self.eval_s += time.perf_counter() - t
        train_s = time.perf_counter() - self.t0 - self.eval_s
        self.evals.append([self.num_timesteps, round(train_s, 1), s])
        # the parent judges (ppo_time_to_90.judge): stop by the same rule
        return not finished(self.evals, cfg["budget_s"])

if __name__ == "__main__":
    venv = SubprocVecEnv([make(i) for i in range(cfg["num_envs"])], start_method="spawn")
    venv.seed(cfg["seed"])
    policy = "CnnPolicy" if cfg["image_only"] else "MultiInputPolicy"
    model = PPO(policy, venv, n_steps=cfg["n_steps"], batch_size=cfg["batch_size"],
                n_epochs=cfg["epochs"], learning_rate=cfg["lr"], gamma=cfg["gamma"],
                gae_lambda=cfg["gae_lambda"], clip_range=cfg["clip"], ent_coef=0.0,
                vf_coef=0.5, max_grad_norm=0.5, device="cpu", seed=cfg["seed"], verbose=0)
    if cfg.get("mode") == "throughput":
        # bench_ppo's reference: env steps / wall of learn(), start-up excluded
        t0 = time.perf_counter()
        model.learn(total_timesteps=cfg["total_steps"])
        wall = time.perf_counter() - t0
        venv.close()
        print(json.dumps({"steps_per_s": model.num_timesteps / wall}))
        sys.exit(0)
    judge = Judge()
    model.learn(total_timesteps=10_000_000, callback=judge)
    venv.close()
    judge.eval_env.close()
    print(json.dumps({"evals": judge.evals}))
"""


def run_sb3_child(child: dict, timeout_s: float) -> dict:
    """The SB3 side in its own process (``SB3_CHILD``); its JSON line."""
    with tempfile.NamedTemporaryFile("w", suffix=".py", delete=False) as f:
        f.write(SB3_CHILD)
        script = f.name
    try:
        proc = subprocess.run(
            # bench_dir: the child stops by this module's finished()
            [
                sys.executable,
                script,
                json.dumps({**child, "bench_dir": str(Path(__file__).parent)}),
            ],
            capture_output=True,
            text=True,
            timeout=timeout_s,
        )
    finally:
        os.unlink(script)
    if proc.returncode != 0:
        raise SystemExit(f"SB3 run failed:\n{proc.stderr[-4000:]}")
    return json.loads(proc.stdout.strip().splitlines()[-1])


def sb3_settings(cfg: dict) -> dict:
    """SB3's PPO settings from one of our configs (the same world, envs and
    hyperparameters)."""
    ppo, env, run = cfg["ppo"], cfg["env"], cfg["run"]
    batch = env["num_envs"] * ppo["num_steps"]
    return {
        "sim": cfg.get("sim", {}),
        "num_envs": env["num_envs"],
        "n_steps": ppo["num_steps"],
        "batch_size": batch // ppo["num_minibatches"],
        "epochs": ppo["update_epochs"],
        "lr": ppo["learning_rate"],
        "gamma": ppo["gamma"],
        "gae_lambda": ppo["gae_lambda"],
        "clip": ppo["clip_coef"],
        "seed": run["seed"],
        "total_steps": run["total_steps"],
    }


def sb3(budget_s: float, image_only: bool, threads: int) -> dict:
    cfg = _reduced()
    batch = cfg["env"]["num_envs"] * cfg["ppo"]["num_steps"]
    child = {
        **sb3_settings(cfg),
        "threads": threads,
        "image_only": image_only,
        "eval_every": EVAL_EVERY_ITERATIONS * batch,
        "eval_episodes": EVAL_EPISODES,
        "eval_seed": EVAL_SEED,
        "budget_s": budget_s,
    }
    # a guard against a hung child only: the child stops itself at the budget
    # of training time, but its evaluations come on top (a side that never
    # confirms runs all of its budget: the 04:25 run's CnnPolicy side passed
    # the old budget x 3 + 300 s in its evaluations and the run was lost)
    out = run_sb3_child(child, budget_s * 8 + 1800)
    return {**judge(out["evals"], budget_s), **out, "budget_s": budget_s}


def run_all(exe: Path, budget_s: float, sb3_threads: int) -> dict:
    """Every side once, in turn; the JSON block of the benchmark."""
    with tempfile.TemporaryDirectory() as d:
        runs = Path(d)
        res = {
            "ours_ppo": ours(exe, runs, budget_s, imitation=False),
            "ours_imitation_ppo": ours(exe, runs, budget_s, imitation=True),
        }
    res["sb3_multi_input"] = sb3(budget_s, image_only=False, threads=sb3_threads)
    res["sb3_cnn"] = sb3(budget_s, image_only=True, threads=sb3_threads)
    for k, v in res.items():
        t, c = v["time_to_90_s"], v["time_to_90_confirmed_s"]
        print(
            f"time to 90%: {k} {t if t is not None else f'> {budget_s:.0f}'} s, "
            f"confirmed {c if c is not None else f'> {budget_s:.0f}'} s",
            flush=True,
        )
    return res
