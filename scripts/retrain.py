"""Rebuild every shipped agent from scratch, in order, resumably (issue 22).

    python scripts/retrain.py list              # the steps, their runs, and which are done
    python scripts/retrain.py run [STEP ...]    # run the steps not done yet (all by default),
                                                # each with the steps it needs first
    python scripts/retrain.py ship [STEP ...]   # copy the finished agents (all by default)
                                                # into models/shipped

Every step is a command of the project (``train phase1``, ``train phase2``,
``scripts/record_rollouts.sh``, ``train anticipation``) on a config built from
the product config in ``train/configs/`` with only the run's name, seed and the
paths of what it starts from replaced (written to ``runs/retrain/<step>.toml``
and kept in the run folder as ``config.toml``). A step is done when its run
has its last checkpoint (the config's iterations or rounds), its bags have their
scoreboards, or its heads their summary; a step whose run folder exists but is
not done is continued with ``--resume`` (bit-exact, docs/training.md), so a
killed ``run`` loses at most one checkpoint interval. Nothing here chooses: the
recipes and their seeds are fixed below, and what was chosen on validation seeds
is in research/ (each recipe names its entry).

The runs go to ``runs/`` (``--runs-dir``); ``--jobs 2`` runs two independent
steps at once (two cores: each training is then about half as fast).
"""

from __future__ import annotations

import argparse
import json
import math
import shutil
import subprocess
import sys
import time
import tomllib
from dataclasses import dataclass, field
from pathlib import Path

import toml

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "bridge_py"))
from visdyn_bridge import seeds  # noqa: E402
from visdyn_bridge.evaluation import train_binary  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
CONFIGS = ROOT / "train" / "configs"
CONDITIONS = ("nominal", "wind", "lighting", "scenery")
#: Training seeds: the vision-only agent and B2 (the closest baseline) are trained
#: three times (issue 22), every other agent once; seed 1 ships as the agent,
#: seeds 2 and 3 as <agent>_s2, <agent>_s3 (the table's training-seed rows).
SEEDS_3 = (1, 2, 3)
#: Recorded phase-2 bags: episodes per preset and the first seed (seeds.toml "rollouts").
BAG_EPISODES, BAG_SEED = 10, 100
#: The reduced task, as the graph's launch arguments (phase1_reduced.toml's [sim]).
REDUCED_LAUNCH = ("gates:=1", "projectiles:=false", "time_limit_s:=8.0")


@dataclass
class Step:
    name: str
    kind: str  # phase1 | phase2 | record | anticipation | tracks
    needs: list[str] = field(default_factory=list)
    config: str | None = None  # product config (train/configs/<config>.toml)
    seed: int = 1
    overrides: dict = field(default_factory=dict)  # dotted key -> value
    # record: the checkpoint to fly; anticipation: the agent folder
    source: str | None = None
    ship: tuple[str, str] | None = None  # (models/shipped/<dest>, checkpoint name or "")
    # files other steps made that go into the shipped folder too: (step, file names)
    extras: list[tuple[str, list[str]]] = field(default_factory=list)
    # record: the graph's launch arguments besides the policy's (the task's size)
    launch: list[str] = field(default_factory=list)


def steps() -> dict[str, Step]:
    s: list[Step] = []
    # the privileged policy (research/0032: 16-pixel patches; 0031: PPO did not
    # beat imitation, so the agent is imitation-final)
    s.append(
        Step(
            "privileged",
            "phase1",
            config="phase1_privileged_heading",
            ship=("privileged", "imitation-final"),
        )
    )
    priv = "privileged/checkpoints/imitation-final"
    # RMA as written: the policy frozen, the module trained to its tokens (0036)
    s += rma("privileged", "bags_privileged", "rma", "phase2_vision_heading", "rma")
    # the vision-only agent: RMA + the noise-tolerant fine-tune (0017, 0019), x3
    for k in SEEDS_3:
        tol, bag, vis = f"tolerant_s{k}", f"bags_tolerant_s{k}", f"vision_s{k}"
        s.append(
            Step(
                tol,
                "phase1",
                ["privileged"],
                config="phase1_privileged_tolerant1c",
                seed=k,
                overrides={"model.init_from": priv},
            )
        )
        s.append(Step(bag, "record", [tol], source=f"{tol}/checkpoints/imitation-final"))
        s.append(
            Step(
                vis,
                "phase2",
                [tol, bag, "rma"],
                config="phase2_vision_tolerant1c",
                seed=k,
                overrides={
                    "policy.checkpoint": f"{tol}/checkpoints/imitation-final",
                    "data.bags": bags(bag),
                    "dynamics.init": "rma/checkpoints/latest",
                },
                ship=("vision" if k == 1 else vis, ""),
                extras=[
                    ("heads_s1", ["anticipation.json", "anticipation.safetensors"]),
                    ("tracks_s1", ["decoder.json"]),
                ]
                if k == 1
                else [],
            )
        )
    # the shipped vision agent's anticipation heads (research/0035) and the view's
    # token decoder (docs/view.md); seeds 2 and 3 fly the table only
    s.append(Step("heads_s1", "anticipation", ["vision_s1"], source="vision_s1"))
    s.append(Step("tracks_s1", "tracks", ["vision_s1"], source="vision_s1"))
    # the baselines: B1 once, B2 x3, B3 (phase 1 on truth without images, then its module)
    s.append(Step("b1", "phase1", config="phase1_b1_heading", ship=("b1", "imitation-final")))
    for k in SEEDS_3:
        s.append(
            Step(
                f"b2_s{k}",
                "phase1",
                config="phase1_b2_heading",
                seed=k,
                ship=("b2" if k == 1 else f"b2_s{k}", "imitation-final"),
            )
        )
    s.append(Step("b3_policy", "phase1", config="phase1_b3_heading"))
    b3p = "b3_policy/checkpoints/imitation-final"
    s.append(Step("bags_b3", "record", ["b3_policy"], source=b3p))
    s.append(
        Step(
            "b3",
            "phase2",
            ["b3_policy", "bags_b3", "privileged"],
            config="phase2_b3_heading",
            overrides={
                "policy.checkpoint": b3p,
                "data.bags": bags("bags_b3"),
                "dynamics.encoder_init": priv,
            },
            ship=("b3", ""),
        )
    )
    # the reduced task (one gate, no projectiles): its privileged policy and,
    # RMA as written, its vision-only agent
    s.append(
        Step(
            "reduced_privileged",
            "phase1",
            config="phase1_reduced",
            ship=("reduced/privileged", "imitation-final"),
        )
    )
    s += rma(
        "reduced_privileged",
        "bags_reduced",
        "reduced_rma",
        "phase2_reduced",
        "reduced/rma",
        REDUCED_LAUNCH,
    )
    return {x.name: x for x in s}


def rma(
    policy: str, bag: str, name: str, config: str, dest: str, launch: tuple[str, ...] = ()
) -> list[Step]:
    """RMA as written for a phase-1 step's ``imitation-final``: the graph records
    bags flying it (``bag``), then a module is trained to its tokens (``name``,
    shipped as ``dest``); ``launch``: the graph's task arguments."""
    ck = f"{policy}/checkpoints/imitation-final"
    return [
        Step(bag, "record", [policy], source=ck, launch=list(launch)),
        Step(
            name,
            "phase2",
            [policy, bag],
            config=config,
            overrides={"policy.checkpoint": ck, "data.bags": bags(bag)},
            ship=(dest, ""),
        ),
    ]


def bags(step: str) -> list[str]:
    return [f"@rollouts/{step}/{c}_seed{BAG_SEED}" for c in CONDITIONS]


class Runner:
    @property
    def exe(self) -> Path:
        """The trainer: ``$VISDYN_TRAIN_BIN``, else this target folder's (the
        evaluation harness's rule, ``train_binary``)."""
        return train_binary()

    def __init__(self, runs: Path, prefix: str):
        self.runs = runs
        self.prefix = prefix

    # where a step's output lives
    def run_dir(self, st: Step) -> Path:
        if st.kind == "record":
            return self.runs / "rollouts" / f"{self.prefix}{st.name}"
        if st.kind in ("anticipation", "tracks"):
            return self.runs / "agents" / f"{self.prefix}{st.name}"
        return self.runs / f"{self.prefix}{st.name}"

    def path(self, ref: str) -> str:
        """A step-relative path (``STEP/...``, ``@rollouts/STEP/...``) made concrete."""
        if ref.startswith("@rollouts/"):
            step, _, rest = ref[len("@rollouts/") :].partition("/")
            return str(self.runs / "rollouts" / f"{self.prefix}{step}" / rest)
        step, _, rest = ref.partition("/")
        if rest.endswith("checkpoints/latest"):
            d = self.runs / f"{self.prefix}{step}" / "checkpoints"
            return str(d / (d / "latest").read_text().strip())
        return str(self.runs / f"{self.prefix}{step}" / rest)

    def config(self, st: Step) -> tuple[Path, dict]:
        cfg = tomllib.loads((CONFIGS / f"{st.config}.toml").read_text())
        cfg["run"]["name"] = f"{self.prefix}{st.name}"
        cfg["run"]["seed"] = st.seed
        for key, value in st.overrides.items():
            *parents, last = key.split(".")
            node = cfg
            for p in parents:
                node = node.setdefault(p, {})
            if isinstance(value, list):
                value = [self.path(v) for v in value]
            elif isinstance(value, str):
                value = self.path(value)
            node[last] = value
        out = self.runs / "retrain" / f"{self.prefix}{st.name}.toml"
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(toml.dumps(cfg))
        return out, cfg

    def target(self, st: Step, cfg: dict) -> int:
        if st.kind == "phase2":
            return int(cfg["run"]["rounds"])
        per = int(cfg["env"]["num_envs"]) * int(cfg.get("ppo", {}).get("num_steps", 256))
        return math.ceil(int(cfg["run"]["total_steps"]) / per)

    def done(self, st: Step) -> bool:
        d = self.run_dir(st)
        if st.kind == "record":
            return all((d / f"{c}_seed{BAG_SEED}.scoreboard.json").exists() for c in CONDITIONS)
        if st.kind == "anticipation":
            return (d / "summary.json").exists()
        if st.kind == "tracks":
            return (d / "decoder.json").exists()
        latest = d / "checkpoints" / "latest"
        if not latest.exists():
            return False
        state = json.loads(
            (d / "checkpoints" / latest.read_text().strip() / "state.json").read_text()
        )
        cfg = tomllib.loads((d / "config.toml").read_text())
        have = state["round"] if st.kind == "phase2" else state["iteration"]
        return have >= self.target(st, cfg)

    def command(self, st: Step) -> list[str]:
        d = self.run_dir(st)
        if st.kind == "record":
            return [
                str(ROOT / "scripts" / "record_rollouts.sh"),
                self.path(st.source),
                str(d),
                str(BAG_EPISODES),
                str(BAG_SEED),
                ",".join(CONDITIONS),
                *st.launch,
            ]
        if st.kind == "anticipation":
            return [
                str(self.exe),
                "anticipation",
                "--agent",
                self.agent_dir(st.source),
                "--out",
                str(d),
            ]
        if st.kind == "tracks":
            return [
                str(self.exe),
                "tracks",
                "--agent",
                self.agent_dir(st.source),
                "--seed",
                str(seeds.block("validation").first),
                "--probe-episodes",
                "20",
                "--out",
                str(d),
            ]
        phase = st.kind
        common = ["--runs-dir", str(self.runs)]
        if (d / "checkpoints" / "latest").exists():
            return [str(self.exe), phase, "--resume", str(d), *common]
        path, _ = self.config(st)
        return [str(self.exe), phase, "--config", str(path), "--name", d.name, *common]

    def shown(self, p: Path) -> str:
        """``p`` relative to the repository root when it is under its runs/
        folder (a symlink there included), else as it is."""
        for base, name in ((ROOT.resolve(), ""), ((ROOT / "runs").resolve(), "runs")):
            try:
                return str(Path(name) / p.resolve().relative_to(base))
            except ValueError:
                continue
        return str(p)

    def agent_dir(self, step: str) -> str:
        return self.path(f"{step}/checkpoints/latest")


def order(all_steps: dict[str, Step], wanted: list[str]) -> list[Step]:
    seen: list[str] = []

    def visit(n: str) -> None:
        if n not in all_steps:
            raise SystemExit(f"retrain: no step {n!r} (see `retrain.py list`)")
        for m in all_steps[n].needs:
            visit(m)
        if n not in seen:
            seen.append(n)

    for n in wanted:
        visit(n)
    return [all_steps[n] for n in seen]


def run(r: Runner, todo: list[Step], jobs: int, log_dir: Path) -> None:
    log_dir.mkdir(parents=True, exist_ok=True)
    pending = [st for st in todo if not r.done(st)]
    running: dict[str, subprocess.Popen] = {}
    finished = {st.name for st in todo if r.done(st)}
    while pending or running:
        for name, proc in list(running.items()):
            rc = proc.poll()
            if rc is None:
                continue
            del running[name]
            st = next(x for x in todo if x.name == name)
            if rc != 0 or not r.done(st):
                for p in running.values():
                    p.terminate()
                why = f"failed (rc {rc})" if rc != 0 else "stopped before its last checkpoint"
                raise SystemExit(
                    f"retrain: step {name} {why}: {log_dir / name}.log"
                    " (`retrain.py run` continues it)"
                )
            finished.add(name)
            print(f"retrain: {name} done", flush=True)
        ready = [st for st in pending if all(n in finished for n in st.needs)]
        while ready and len(running) < jobs:
            st = ready.pop(0)
            pending.remove(st)
            cmd = r.command(st)
            print(f"retrain: {st.name}: {' '.join(cmd)}", flush=True)
            log = open(log_dir / f"{st.name}.log", "a")
            running[st.name] = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, cwd=ROOT)
        if not running and pending:
            raise SystemExit(f"retrain: cannot start {[s.name for s in pending]}")
        time.sleep(2)


def ship(
    r: Runner,
    all_steps: dict[str, Step],
    names: list[str] | None,
    dest_root: Path,
) -> list[str]:
    """Copies the finished agents into ``dest_root`` (models/shipped) with
    ship_model.sh: every shipped step, or only the named ones (step names, as
    ``list`` shows them). Nothing is copied while any of them, or a step whose
    files go into one (the vision agent's heads and decoder), is unfinished.
    Returns the agent folders written."""
    if names:
        unknown = [n for n in names if n not in all_steps or all_steps[n].ship is None]
        if unknown:
            agents = [n for n, st in all_steps.items() if st.ship is not None]
            raise SystemExit(f"retrain: {unknown} ship nothing; the shipped steps: {agents}")
        shipped = [all_steps[n] for n in names]
    else:
        shipped = [st for st in all_steps.values() if st.ship is not None]
    for st in shipped:
        for n in [st.name, *(e for e, _ in st.extras)]:
            if not r.done(all_steps[n]):
                raise SystemExit(f"retrain: {n} is not done, nothing shipped")
    written = []
    for st in shipped:
        dest, ck = st.ship
        args = [
            str(ROOT / "scripts" / "ship_model.sh"),
            r.shown(r.run_dir(st)),
            str(dest_root / dest),
        ]
        # from the repository root, so that provenance.json names runs/... not this machine's path
        subprocess.run(args + ([ck] if ck else []), check=True, cwd=ROOT)
        for step, files in st.extras:
            src = r.run_dir(all_steps[step])
            for f in files:
                shutil.copy(src / f, dest_root / dest / f)
        # the shipped record names runs/NAME, not this machine's runs folder
        for f in [*(dest_root / dest).glob("*.toml"), dest_root / dest / "provenance.json"]:
            text = f.read_text()
            f.write_text(text.replace(f"{r.runs}/", "runs/"))
        written.append(dest)
    return written


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("command", choices=["list", "run", "ship"])
    ap.add_argument("steps", nargs="*")
    ap.add_argument("--runs-dir", type=Path, default=ROOT / "runs")
    ap.add_argument("--prefix", default="retrain_", help="run folder prefix (default retrain_)")
    ap.add_argument("--jobs", type=int, default=1)
    ap.add_argument(
        "--shipped-dir",
        type=Path,
        default=ROOT / "models" / "shipped",
        help="where `ship` copies the agents (default models/shipped)",
    )
    a = ap.parse_intermixed_args(argv)
    all_steps = steps()
    r = Runner(a.runs_dir.resolve(), a.prefix)
    todo = order(all_steps, a.steps or list(all_steps))
    if a.command == "list":
        for st in todo:
            state = "done" if r.done(st) else ("started" if r.run_dir(st).exists() else "-")
            print(f"{st.name:18s} {st.kind:12s} {state:8s} {r.run_dir(st)}")
        return 0
    if a.command == "run":
        if a.jobs < 1:
            raise SystemExit("retrain: --jobs must be >= 1")
        run(r, todo, a.jobs, r.runs / "retrain" / "logs")
        return 0
    for dest in ship(r, all_steps, a.steps, a.shipped_dir):
        print(f"retrain: shipped {a.shipped_dir / dest}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
