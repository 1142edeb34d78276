"""The evaluation harness: variants x condition presets -> results table.

For every variant and preset it flies the same seeded episodes (seeds
``seed0 .. seed0 + episodes - 1``, so rows are paired: the same courses and
throws, only the pilot and the conditions differ) and reports

* gate success rate: gates passed / gates on the course, over all episodes,
  with a 95% confidence interval (percentile bootstrap over episodes, since
  the gates of one episode are not independent; fixed bootstrap seed);
* episode success rate (every gate passed, no crash), with a Wilson 95% CI;
* mean time between gates (s; the first interval counts from the start);
* projectile hit rate: the share of episodes with at least one hit;
* crash rate: the share of episodes that ended in a crash.

Where each variant's episodes come from (the table says it too):

* ``expert``: the scripted expert (``visdyn_bridge.sim.expert``) flown
  directly on ``World`` in lockstep (no ROS graph; the graph's Rust port of the
  expert is held to its actions by a shared fixture, see docs/sim.md);
* ``human``: every episode a person flew with ``visdyn_bridge.teleop``, read
  from its run logs (``*.jsonl`` under ``--human``), one line per episode as the
  teleop node wrote it from the bridge's episode events; until a person has
  flown, the row says "not measured";
* the learned variants (``privileged``, ``vision``, ``b1``, ``b2``, ``b3``): the
  agent folder ``--weights/<variant>`` flown by ``train evaluate`` (the Rust
  trainer's binary): the nodes' own logic (learned models, the cmd_vel safety
  layer) on the simulator's arrays, frame by frame what the lockstep graph
  computes (``tests/test_evaluation_learned.py`` flies seeds both ways and
  compares); a variant without weights is reported as "not trained", never
  with a number.

Outputs under ``--out``: ``episodes.csv`` (one row per episode), ``summary.csv``,
``results.md`` (the README table), ``eval.json`` (config, seeds, summary) and
PNG plots: ``bars.png`` (gate success per variant x condition, with CIs) and
``trajectories.png`` (example flights over the course, top-down).

    python -m visdyn_bridge.evaluation --variants expert,human --episodes 100 --out results/eval
"""

from __future__ import annotations

import argparse
import csv
import functools
import json
import math
import multiprocessing as mp
import os
import statistics
import sys
import time
from collections.abc import Iterable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

CONDITIONS = ("nominal", "wind", "lighting", "scenery")
#: Agents trained more than once (issue 22): the family's own folder is its
#: training seed 1, the others fly from ``<weights>/<family>_s<k>``.
TRAINING_SEEDS = {"vision": ("vision_s2", "vision_s3"), "b2": ("b2_s2", "b2_s3")}
SEED_VARIANTS = tuple(v for members in TRAINING_SEEDS.values() for v in members)
LEARNED = ("privileged", "rma", "vision", "b1", "b2", "b3", *SEED_VARIANTS)
VARIANTS = ("expert", *LEARNED, "human")
#: How ``train evaluate`` flies a variant whose folder name is not a variant
#: of its own: the RMA agent is a vision-only agent (policy + module), and a
#: training seed flies as its family.
TRAIN_VARIANT = {"rma": "vision", **{v: f for f, vs in TRAINING_SEEDS.items() for v in vs}}
LABELS = {
    "expert": "scripted expert",
    "privileged": "privileged policy (phase 1)",
    "rma": "RMA: privileged policy frozen, on the dynamics module",
    "vision": "vision-only: RMA + policy fine-tuned on noisy tokens",
    "b1": "B1: current RGB only",
    "b2": "B2: last N RGB frames",
    "b3": "B3: predicted privileged, no RGB",
    "human": "human pilot",
    "vision_s2": "vision-only, training seed 2",
    "vision_s3": "vision-only, training seed 3",
    "b2_s2": "B2, training seed 2",
    "b2_s3": "B2, training seed 3",
}
BOOTSTRAP_SEED = 20261213
BOOTSTRAP_SAMPLES = 2000


@dataclass
class Episode:
    """One flown episode, whatever flew it."""

    variant: str
    condition: str
    seed: int
    outcome: str
    gates_passed: int
    gate_count: int
    hits: int
    time_s: float
    time_between_gates_s: list[float] = field(default_factory=list)
    source: str = ""
    #: Top-down path (x, y) every few steps, for the plots; not in the CSV.
    path_xy: list[tuple[float, float]] = field(default_factory=list)
    #: The course (x, y, yaw) of each gate, for the plots.
    gates_xyyaw: list[tuple[float, float, float]] = field(default_factory=list)

    @classmethod
    def from_stats(cls, variant: str, stats: dict[str, Any], source: str) -> Episode:
        """From the simulator's episode statistics (``info["episode"]``)."""
        return cls(
            variant=variant,
            condition=str(stats["condition"]),
            seed=int(stats["seed"]),
            outcome=str(stats["outcome"]),
            gates_passed=int(stats["gates_passed"]),
            gate_count=int(stats["gate_count"]),
            hits=int(stats["hits"]),
            time_s=float(stats["time_s"]),
            time_between_gates_s=[float(t) for t in stats.get("time_between_gates_s") or []],
            source=source,
        )


def episode_from_record(variant: str, rec: dict[str, Any]) -> Episode:
    """An episode from a flat record (a ``train evaluate`` JSON line, or an
    ``episodes.csv`` row: numbers as text): the mean time between gates,
    when given, stands for each gate's."""
    tbg = rec.get("mean_time_between_gates_s")
    passed = int(rec["gates_passed"])
    return Episode(
        variant=variant,
        condition=rec["condition"],
        seed=int(rec["seed"]),
        outcome=rec["outcome"],
        gates_passed=passed,
        gate_count=int(rec["gate_count"]),
        hits=int(rec["hits"]),
        time_s=float(rec["time_s"]),
        time_between_gates_s=[float(tbg)] * passed if tbg not in (None, "") else [],
        source=rec["source"],
    )


class EvaluationError(ValueError):
    """Bad arguments or unreadable inputs (the message names them)."""


# -- statistics


def wilson_interval(successes: int, n: int, z: float = 1.959964) -> tuple[float, float]:
    """Wilson score 95% interval of a binomial proportion."""
    if n <= 0:
        return (math.nan, math.nan)
    p = successes / n
    denom = 1.0 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denom
    return (max(0.0, centre - half), min(1.0, centre + half))


def gate_rate_interval(
    passed: Sequence[int], total: Sequence[int], samples: int = BOOTSTRAP_SAMPLES
) -> tuple[float, float]:
    """95% percentile-bootstrap interval of sum(passed) / sum(total),
    resampling whole episodes (deterministic: fixed seed)."""
    n = len(passed)
    if n == 0:
        return (math.nan, math.nan)
    p = np.asarray(passed, dtype=np.float64)
    t = np.asarray(total, dtype=np.float64)
    rng = np.random.default_rng(BOOTSTRAP_SEED)
    idx = rng.integers(0, n, size=(samples, n))
    rates = p[idx].sum(axis=1) / np.maximum(t[idx].sum(axis=1), 1.0)
    lo, hi = np.percentile(rates, [2.5, 97.5])
    return (float(lo), float(hi))


@dataclass
class Summary:
    variant: str
    condition: str
    episodes: int
    gate_success_rate: float
    gate_success_ci: tuple[float, float]
    episode_success_rate: float
    episode_success_ci: tuple[float, float]
    mean_time_between_gates_s: float | None
    hit_rate: float
    crash_rate: float
    source: str
    #: Episodes that passed every gate, and their mean course time, s: a time
    #: that does not favour a pilot that crashes early (None: none completed).
    completed: int = 0
    course_time_s: float | None = None


def summarize(variant: str, condition: str, eps: Sequence[Episode]) -> Summary:
    if not eps:
        raise EvaluationError(f"no episodes for {variant} / {condition}")
    n = len(eps)
    passed = [e.gates_passed for e in eps]
    total = [e.gate_count for e in eps]
    ok = sum(e.outcome == "success" for e in eps)
    gaps = [g for e in eps for g in e.time_between_gates_s]
    return Summary(
        variant=variant,
        condition=condition,
        episodes=n,
        gate_success_rate=sum(passed) / max(sum(total), 1),
        gate_success_ci=gate_rate_interval(passed, total),
        episode_success_rate=ok / n,
        episode_success_ci=wilson_interval(ok, n),
        mean_time_between_gates_s=statistics.fmean(gaps) if gaps else None,
        hit_rate=sum(e.hits > 0 for e in eps) / n,
        crash_rate=sum(e.outcome == "crash" for e in eps) / n,
        source=sorted({e.source for e in eps})[0] if len({e.source for e in eps}) == 1 else "mixed",
        completed=ok,
        course_time_s=statistics.fmean(e.time_s for e in eps if e.outcome == "success")
        if ok
        else None,
    )


#: The comparisons the targets name: the proposed method minus each.
COMPARISONS = tuple(("vision", b) for b in ("privileged", "rma", "b1", "b2", "b3"))


@dataclass
class Paired:
    """``a`` minus ``b`` on the seeds both flew under one condition: gate
    success rate and hit rate in points, with 95% percentile-bootstrap CIs
    over seeds (fixed seed), and the course time over the seeds both
    completed."""

    a: str
    b: str
    condition: str
    seeds: int
    gate_diff: float
    gate_ci: tuple[float, float]
    hit_diff: float
    hit_ci: tuple[float, float]
    both_completed: int
    course_time_diff_s: float | None
    course_time_ci_s: tuple[float, float] | None


def _bootstrap_mean_ci(d: np.ndarray, samples: int = BOOTSTRAP_SAMPLES) -> tuple[float, float]:
    rng = np.random.default_rng(BOOTSTRAP_SEED)
    means = d[rng.integers(0, len(d), size=(samples, len(d)))].mean(axis=1)
    lo, hi = np.percentile(means, [2.5, 97.5])
    return (float(lo), float(hi))


def paired(
    a: Sequence[Episode], b: Sequence[Episode], a_name: str, b_name: str, condition: str
) -> Paired | None:
    """The paired difference ``a - b`` over the seeds both have (None: none)."""
    return paired_groups([a], [b], a_name, b_name, condition)


def paired_groups(
    a: Sequence[Sequence[Episode]],
    b: Sequence[Sequence[Episode]],
    a_name: str,
    b_name: str,
    condition: str,
) -> Paired | None:
    """``paired`` for agents trained more than once: each side is the mean over
    its training seeds (one episode list per seed) on every episode seed that
    all of them flew, so the CI is over episode seeds for the seed-averaged
    agents (the spread between training seeds is reported beside it:
    ``seed_spreads``). The course time is over the episode seeds every run on
    both sides completed. One list per side is ``paired``."""
    sides = [[{e.seed: e for e in eps} for eps in side] for side in (a, b)]
    common = set.intersection(*(set(m) for side in sides for m in side))
    order = [e.seed for e in a[0] if e.seed in common]
    if not order:
        return None

    def mean(side, f) -> np.ndarray:
        return np.array([np.mean([f(m[k]) for m in side]) for k in order])

    def frac(e: Episode) -> float:
        return e.gates_passed / e.gate_count

    def hit(e: Episode) -> float:
        return float(e.hits > 0)

    g = mean(sides[0], frac) - mean(sides[1], frac)
    h = mean(sides[0], hit) - mean(sides[1], hit)
    done = [k for k in order if all(m[k].outcome == "success" for side in sides for m in side)]
    t = np.array(
        [
            np.mean([m[k].time_s for m in sides[0]]) - np.mean([m[k].time_s for m in sides[1]])
            for k in done
        ]
    )
    return Paired(
        a=a_name,
        b=b_name,
        condition=condition,
        seeds=len(order),
        gate_diff=float(g.mean()),
        gate_ci=_bootstrap_mean_ci(g),
        hit_diff=float(h.mean()),
        hit_ci=_bootstrap_mean_ci(h),
        both_completed=len(done),
        course_time_diff_s=float(t.mean()) if len(t) else None,
        course_time_ci_s=_bootstrap_mean_ci(t) if len(t) >= 5 else None,
    )


def family(variant: str) -> list[str]:
    """The training seeds of a variant: itself and its ``TRAINING_SEEDS``."""
    return [variant, *TRAINING_SEEDS.get(variant, ())]


@dataclass
class SeedSpread:
    """One agent's training seeds under one condition: the gate success and
    hit rates of each seed, their mean and their range."""

    variant: str
    condition: str
    seeds: list[str]
    gate_success: list[float]
    hit_rate: list[float]

    def gate_mean(self) -> float:
        return float(np.mean(self.gate_success))

    def hit_mean(self) -> float:
        return float(np.mean(self.hit_rate))


def seed_spreads(
    rows: dict[tuple[str, str], Summary | str], conditions: Sequence[str]
) -> list[SeedSpread]:
    """Every agent with more than one training seed, under every condition
    where all of its seeds were flown."""
    out = []
    for v in TRAINING_SEEDS:
        members = family(v)
        for c in conditions:
            got = [rows.get((m, c)) for m in members]
            if all(isinstance(x, Summary) for x in got):
                out.append(
                    SeedSpread(
                        v, c, members, [x.gate_success_rate for x in got], [x.hit_rate for x in got]
                    )
                )
    return out


def family_paired_rows(episodes: Sequence[Episode], conditions: Sequence[str]) -> list[Paired]:
    """The comparisons the targets name with each agent that has training seeds
    taken as the mean over them (``vision*``, ``b2*``); only where every seed
    of both sides was flown."""
    out = []
    for c in conditions:
        mine = [e for e in episodes if e.condition == c]
        for va, vb in COMPARISONS:
            if va not in TRAINING_SEEDS and vb not in TRAINING_SEEDS:
                continue
            groups = [[[e for e in mine if e.variant == m] for m in family(v)] for v in (va, vb)]
            if any(not g for side in groups for g in side):
                continue
            name = [f"{v}*" if v in TRAINING_SEEDS else v for v in (va, vb)]
            p = paired_groups(groups[0], groups[1], name[0], name[1], c)
            if p is not None:
                out.append(p)
    return out


def seeds_markdown(spreads: Sequence[SeedSpread]) -> str:
    if not spreads:
        return ""
    lines = [
        "Training seeds (`x*` above is the mean over them): gate success and share of"
        " episodes with a hit, mean [lowest, highest seed]:",
        "",
        "| agent | condition | seeds | gate success | hits |",
        "|---|---|---|---|---|",
    ]
    for s in spreads:
        lines.append(
            f"| {LABELS.get(s.variant, s.variant)} | {s.condition} | {', '.join(s.seeds)} |"
            f" {_pct(s.gate_mean())} [{_pct(min(s.gate_success))}, {_pct(max(s.gate_success))}] |"
            f" {_pct(s.hit_mean())} [{_pct(min(s.hit_rate))}, {_pct(max(s.hit_rate))}] |"
        )
    return "\n".join(lines)


def write_seeds_csv(path: Path, spreads: Sequence[SeedSpread]) -> None:
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(
            [
                "variant",
                "condition",
                "seeds",
                "gate_success_rates",
                "gate_success_mean",
                "hit_rates",
                "hit_rate_mean",
            ]
        )
        for s in spreads:
            w.writerow(
                [
                    s.variant,
                    s.condition,
                    " ".join(s.seeds),
                    " ".join(f"{x:.4f}" for x in s.gate_success),
                    f"{s.gate_mean():.4f}",
                    " ".join(f"{x:.4f}" for x in s.hit_rate),
                    f"{s.hit_mean():.4f}",
                ]
            )


def paired_rows(
    episodes: Sequence[Episode],
    comparisons: Sequence[tuple[str, str]],
    conditions: Sequence[str],
    reference: Sequence[Episode] | None = None,
    a_suffix: str = "",
) -> list[Paired]:
    """Every comparison under every condition: ``(a, b)`` pairs of variants
    of ``episodes``, or with ``reference``, each variant against the same
    variant in ``reference`` (an ablation against the table)."""
    out = []
    for c in conditions:
        mine = [e for e in episodes if e.condition == c]
        ref = [e for e in (reference or episodes) if e.condition == c]
        for va, vb in comparisons:
            xa = [e for e in mine if e.variant == va]
            xb = [e for e in ref if e.variant == vb]
            p = paired(xa, xb, va + a_suffix, vb, c)
            if p is not None:
                out.append(p)
    return out


def _pts(x: float) -> str:
    return f"{100 * x:+.0f}"


def paired_markdown(rows: Sequence[Paired], title: str) -> str:
    """The paired differences as a Markdown table (points, [95% CI])."""
    if not rows:
        return ""
    lines = [
        title,
        "",
        "| comparison | condition | seeds | gate success (points) [95% CI] |"
        " hit rate (points) [95% CI] | course time, both completed (s) [95% CI] |",
        "|---|---|---|---|---|---|",
    ]
    for r in rows:
        if r.course_time_diff_s is None:
            t = f"- (n={r.both_completed})"
        elif r.course_time_ci_s is None:
            t = f"{r.course_time_diff_s:+.2f} (n={r.both_completed})"
        else:
            lo, hi = r.course_time_ci_s
            t = f"{r.course_time_diff_s:+.2f} [{lo:+.2f}, {hi:+.2f}] (n={r.both_completed})"
        lines.append(
            f"| `{r.a}` - `{r.b}` | {r.condition} | {r.seeds} |"
            f" {_pts(r.gate_diff)} [{_pts(r.gate_ci[0])}, {_pts(r.gate_ci[1])}] |"
            f" {_pts(r.hit_diff)} [{_pts(r.hit_ci[0])}, {_pts(r.hit_ci[1])}] | {t} |"
        )
    return "\n".join(lines)


def write_paired_csv(path: Path, rows: Sequence[Paired]) -> None:
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(
            [
                "a",
                "b",
                "condition",
                "seeds",
                "gate_success_diff",
                "gate_success_diff_ci_low",
                "gate_success_diff_ci_high",
                "hit_rate_diff",
                "hit_rate_diff_ci_low",
                "hit_rate_diff_ci_high",
                "both_completed",
                "course_time_diff_s",
                "course_time_diff_ci_low_s",
                "course_time_diff_ci_high_s",
            ]
        )
        for r in rows:
            ct = r.course_time_ci_s
            w.writerow(
                [
                    r.a,
                    r.b,
                    r.condition,
                    r.seeds,
                    f"{r.gate_diff:.4f}",
                    f"{r.gate_ci[0]:.4f}",
                    f"{r.gate_ci[1]:.4f}",
                    f"{r.hit_diff:.4f}",
                    f"{r.hit_ci[0]:.4f}",
                    f"{r.hit_ci[1]:.4f}",
                    r.both_completed,
                    "" if r.course_time_diff_s is None else f"{r.course_time_diff_s:.4f}",
                    "" if ct is None else f"{ct[0]:.4f}",
                    "" if ct is None else f"{ct[1]:.4f}",
                ]
            )


# -- runners


def _expert_chunk(job: tuple[str, list[int], dict[str, Any]]) -> list[dict[str, Any]]:
    condition, seeds, overrides = job
    from visdyn_bridge.sim import Expert, SimConfig, World, fly_expert, with_overrides

    cfg = with_overrides(SimConfig(), {"camera.enabled": False, **overrides})
    world = World(cfg)
    expert = Expert(cfg)
    out = []
    try:
        for seed in seeds:
            path: list[tuple[float, float]] = []
            for st in fly_expert(world, expert, seed, condition=condition):
                if not path:
                    gates = [(g.centre[0], g.centre[1], g.yaw) for g in st.truth.gates]
                    path.append(tuple(st.truth.drone_position[:2]))
                r = st.result
                if r.info["step"] % 5 == 0:
                    path.append(tuple(world.truth().drone_position[:2]))
            path.append(tuple(world.truth().drone_position[:2]))
            out.append({"stats": r.info["episode"], "path": path, "gates": gates})
    finally:
        world.close()
    return out


def run_expert(
    conditions: Sequence[str], seeds: Sequence[int], workers: int, overrides: dict[str, Any]
) -> list[Episode]:
    """The scripted expert, flown directly on World (camera off: it flies from
    truth, so lighting cannot change its flight)."""
    per = max(1, len(seeds) // (2 * max(workers, 1)))
    jobs = [
        (c, list(seeds[i : i + per]), overrides)
        for c in conditions
        for i in range(0, len(seeds), per)
    ]
    if workers > 1:
        with mp.get_context("spawn").Pool(workers) as pool:
            parts = pool.map(_expert_chunk, jobs)
    else:
        parts = [_expert_chunk(j) for j in jobs]
    eps = []
    for part in parts:
        for rec in part:
            e = Episode.from_stats("expert", rec["stats"], "direct: Python expert on World")
            e.path_xy, e.gates_xyyaw = rec["path"], rec["gates"]
            eps.append(e)
    return eps


def train_binary() -> Path:
    """The Rust trainer's binary: ``$VISDYN_TRAIN_BIN`` when set (the test
    suite and ``make evaluate`` set it to the binary they have just built from
    this checkout: the cargo target folder is shared between checkouts, so a
    binary found there may be another tree's), else release if built, else
    debug."""
    named = os.environ.get("VISDYN_TRAIN_BIN")
    if named:
        if not Path(named).is_file():
            raise EvaluationError(f"VISDYN_TRAIN_BIN={named}: no such file")
        return Path(named)
    target = Path(
        os.environ.get("CARGO_TARGET_DIR", Path(__file__).resolve().parents[2] / "target")
    )
    for profile in ("release", "debug"):
        if (target / profile / "train").exists():
            return target / profile / "train"
    raise EvaluationError(f"no train binary under {target}: cargo build -p visdyn-train --bins")


def _sim_dict(overrides: dict[str, Any]) -> dict[str, Any]:
    """The overrides (validated) as nested plain data, the rest left to the
    defaults (``{}``: the full task); ``train evaluate`` adds the policy's
    command frame."""
    from visdyn_bridge.sim import SimConfig, with_overrides

    with_overrides(SimConfig(), overrides)
    nested: dict[str, Any] = {}
    for dotted, value in overrides.items():
        node = nested
        *parents, leaf = dotted.split(".")
        for part in parents:
            node = node.setdefault(part, {})
        node[leaf] = value
    return nested


def _train_error(stderr: str) -> str:
    """The error in a failed ``train``'s stderr: its tail, less the stack
    backtrace that anyhow appends when RUST_BACKTRACE is set (that would push
    the error itself out of the tail)."""
    head, sep, _ = stderr.partition("\nStack backtrace:")
    return head[-2000:] + ("\n(stack backtrace left out)" if sep else "")


def _run_train(cmd: list[str], what: str) -> None:
    """Runs the ``train`` binary; a failure is an EvaluationError with its stderr."""
    import subprocess

    res = subprocess.run(cmd, capture_output=True, text=True)
    if res.returncode != 0:
        raise EvaluationError(f"{what} failed:\n{_train_error(res.stderr)}")


def run_learned(
    variant: str,
    agent: Path,
    conditions: Sequence[str],
    seeds: Sequence[int],
    workers: int,
    overrides: dict[str, Any],
    out_dir: Path,
) -> list[Episode]:
    """A learned agent folder flown by ``train evaluate`` (one run per condition)."""
    sim = _sim_dict(overrides)
    eps: list[Episode] = []
    for c in conditions:
        path = out_dir / f".{variant}_{c}.jsonl"
        cmd = [
            str(train_binary()),
            "evaluate",
            "--agent",
            str(agent),
            "--variant",
            TRAIN_VARIANT.get(variant, variant),
            "--condition",
            c,
            "--episodes",
            str(len(seeds)),
            "--seed0",
            str(seeds[0]),
            "--num-envs",
            str(max(1, workers)),
            "--sim",
            json.dumps(sim),
            "--out",
            str(path),
        ]
        _run_train(cmd, f"{variant} / {c}: train evaluate")
        eps.extend(read_learned_records(variant, path))
        path.unlink()
    return eps


def read_learned_records(variant: str, path: Path) -> list[Episode]:
    """The episodes of one ``train evaluate --out`` file (JSON lines)."""
    eps: list[Episode] = []
    for lineno, line in enumerate(path.read_text().splitlines(), 1):
        try:
            eps.append(episode_from_record(variant, json.loads(line)))
        except (ValueError, KeyError, TypeError) as e:
            raise EvaluationError(f"{path}:{lineno}: not an episode record ({e})") from e
    return eps


HUMAN_KEYS = {"pilot", "seed", "condition", "outcome", "gates_passed", "hits", "time_s"}


def read_human_runs(root: Path, gate_count: int) -> list[Episode]:
    """Every episode in the teleop run logs under ``root`` (``*.jsonl``)."""
    eps: list[Episode] = []
    if not root.exists():
        return eps
    for path in sorted(root.rglob("*.jsonl")):
        for lineno, line in enumerate(path.read_text().splitlines(), 1):
            if not line.strip():
                continue
            try:
                rec = json.loads(line)
            except json.JSONDecodeError as e:
                raise EvaluationError(f"{path}:{lineno}: not JSON: {e}") from e
            missing = HUMAN_KEYS - set(rec)
            if missing:
                raise EvaluationError(f"{path}:{lineno}: missing keys {sorted(missing)}")
            mean_tbg = rec.get("mean_time_between_gates_s")
            gaps = [float(mean_tbg)] * int(rec["gates_passed"]) if mean_tbg else []
            factor = float(rec.get("realtime_factor", 1.0))
            eps.append(
                Episode(
                    variant="human",
                    condition=str(rec["condition"]),
                    seed=int(rec["seed"]),
                    outcome=str(rec["outcome"]),
                    gates_passed=int(rec["gates_passed"]),
                    gate_count=int(rec.get("gate_count", gate_count)),
                    hits=int(rec["hits"]),
                    time_s=float(rec["time_s"] or 0.0),
                    time_between_gates_s=gaps,
                    source=f"teleop run log, pilot {rec['pilot']}, x{factor:g} speed",
                )
            )
    return eps


# -- outputs


def _pct(x: float) -> str:
    return "-" if x is None or math.isnan(x) else f"{100 * x:.0f}%"


def markdown_table(
    rows: dict[tuple[str, str], Summary | str], variants: Sequence[str], conditions: Sequence[str]
) -> str:
    """One row per variant, one column group per condition: gate success [CI], hits."""
    head = "| variant | " + " | ".join(conditions) + " |"
    sep = "|---|" + "---|" * len(conditions)
    lines = [
        head,
        sep,
    ]
    for v in variants:
        cells = []
        for c in conditions:
            s = rows.get((v, c))
            if isinstance(s, Summary):
                lo, hi = s.gate_success_ci
                ct = s.course_time_s
                cells.append(
                    f"{_pct(s.gate_success_rate)} [{_pct(lo)}-{_pct(hi)}], hits {_pct(s.hit_rate)},"
                    f" crash {_pct(s.crash_rate)}, course {'-' if ct is None else f'{ct:.1f} s'}"
                    f" ({s.completed}/{s.episodes} completed)"
                )
            else:
                cells.append(s or "not run")
        lines.append(f"| {LABELS.get(v, v)} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def write_outputs(
    out: Path,
    episodes: list[Episode],
    rows: dict[tuple[str, str], Summary | str],
    variants: Sequence[str],
    conditions: Sequence[str],
    config: dict[str, Any],
    plots: bool = True,
) -> str:
    out.mkdir(parents=True, exist_ok=True)
    ep_fields = [
        "variant",
        "condition",
        "seed",
        "outcome",
        "gates_passed",
        "gate_count",
        "hits",
        "time_s",
        "mean_time_between_gates_s",
        "source",
    ]
    with open(out / "episodes.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(ep_fields)
        for e in episodes:
            gaps = e.time_between_gates_s
            w.writerow(
                [
                    e.variant,
                    e.condition,
                    e.seed,
                    e.outcome,
                    e.gates_passed,
                    e.gate_count,
                    e.hits,
                    f"{e.time_s:.4f}",
                    f"{statistics.fmean(gaps):.4f}" if gaps else "",
                    e.source,
                ]
            )
    summaries = [s for s in rows.values() if isinstance(s, Summary)]
    with open(out / "summary.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(
            [
                "variant",
                "condition",
                "episodes",
                "gate_success_rate",
                "gate_success_ci_low",
                "gate_success_ci_high",
                "episode_success_rate",
                "episode_success_ci_low",
                "episode_success_ci_high",
                "mean_time_between_gates_s",
                "hit_rate",
                "crash_rate",
                "source",
                "completed",
                "course_time_s",
            ]
        )
        for s in summaries:
            w.writerow(
                [
                    s.variant,
                    s.condition,
                    s.episodes,
                    f"{s.gate_success_rate:.4f}",
                    f"{s.gate_success_ci[0]:.4f}",
                    f"{s.gate_success_ci[1]:.4f}",
                    f"{s.episode_success_rate:.4f}",
                    f"{s.episode_success_ci[0]:.4f}",
                    f"{s.episode_success_ci[1]:.4f}",
                    ""
                    if s.mean_time_between_gates_s is None
                    else f"{s.mean_time_between_gates_s:.4f}",
                    f"{s.hit_rate:.4f}",
                    f"{s.crash_rate:.4f}",
                    s.source,
                    s.completed,
                    "" if s.course_time_s is None else f"{s.course_time_s:.4f}",
                ]
            )
    md = markdown_table(rows, variants, conditions)
    sources = sorted({f"{LABELS.get(s.variant, s.variant)}: {s.source}" for s in summaries})
    block = config.get("seed_block") or "no registered block"
    note = (
        "\n\nCells: gate success rate [95% CI], share of episodes with a hit, crash rate,"
        " mean course time over the episodes that passed every gate (completed / episodes)."
        f" Seeds {config['seeds'][0]}..{config['seeds'][-1]} per condition ({block},"
        " seeds.toml), the same for every row. Sources: " + "; ".join(sources) + "."
    )
    pairs = paired_rows(
        episodes,
        config.get("comparisons", COMPARISONS),
        conditions,
        reference=config.get("reference_episodes"),
        a_suffix=config.get("a_suffix", ""),
    )
    if config.get("reference_episodes") is None:
        pairs += family_paired_rows(episodes, conditions)
    write_paired_csv(out / "paired.csv", pairs)
    pmd = paired_markdown(pairs, config.get("paired_title", "Paired differences:"))
    if pmd:
        note += "\n\n" + pmd
    spreads = seed_spreads(rows, conditions)
    if spreads:
        write_seeds_csv(out / "seeds.csv", spreads)
        note += "\n\n" + seeds_markdown(spreads)
    (out / "results.md").write_text(md + note + "\n")
    (out / "eval.json").write_text(
        json.dumps(
            {
                "config": {
                    k: v
                    for k, v in config.items()
                    if k not in ("tracks", "reference_episodes", "comparisons")
                },
                "summary": [asdict(s) for s in summaries],
                "tracks": config.get("tracks", {}),
                "not_available": {
                    f"{v}/{c}": r for (v, c), r in rows.items() if isinstance(r, str)
                },
            },
            indent=2,
        )
        + "\n"
    )
    if plots and summaries:
        plot_bars(out / "bars.png", summaries, variants, conditions)
        plot_trajectories(out / "trajectories.png", episodes, conditions)
    return md + note


def plot_bars(
    path: Path, summaries: list[Summary], variants: Sequence[str], conditions: Sequence[str]
) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    by = {(s.variant, s.condition): s for s in summaries}
    shown = [v for v in variants if any((v, c) in by for c in conditions)]
    fig, ax = plt.subplots(figsize=(max(6, 0.5 * len(conditions) * max(1, len(shown))) + 3, 4))
    width = 0.8 / max(1, len(shown))
    for i, v in enumerate(shown):
        xs, ys, err = [], [], [[], []]
        for j, c in enumerate(conditions):
            s = by.get((v, c))
            if s is None:
                continue
            xs.append(j + i * width)
            ys.append(100 * s.gate_success_rate)
            err[0].append(100 * (s.gate_success_rate - s.gate_success_ci[0]))
            err[1].append(100 * (s.gate_success_ci[1] - s.gate_success_rate))
        ax.bar(xs, ys, width, yerr=err, capsize=3, label=LABELS.get(v, v))
    ax.set_xticks([j + width * (len(shown) - 1) / 2 for j in range(len(conditions))])
    ax.set_xticklabels(conditions)
    ax.set_ylabel("gates passed (%)")
    ax.set_ylim(0, 105)
    # beside the axes: inside, it hides the bars of the first condition
    ax.legend(fontsize=8, loc="upper left", bbox_to_anchor=(1.01, 1.0))
    ax.set_title("gate success rate per variant and condition (95% CI)")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def plot_trajectories(path: Path, episodes: list[Episode], conditions: Sequence[str]) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    with_path = [e for e in episodes if e.path_xy and e.gates_xyyaw]
    if not with_path:
        return
    seed = min(e.seed for e in with_path)
    fig, axes = plt.subplots(1, len(conditions), figsize=(4 * len(conditions), 4), squeeze=False)
    for ax, c in zip(axes[0], conditions, strict=True):
        eps = [e for e in with_path if e.seed == seed and e.condition == c]
        for e in eps:
            xs, ys = zip(*e.path_xy, strict=True)
            ax.plot(xs, ys, label=f"{LABELS.get(e.variant, e.variant)}: {e.outcome}")
        if eps:
            for gx, gy, yaw in eps[0].gates_xyyaw:
                dx, dy = -math.sin(yaw) * 0.4, math.cos(yaw) * 0.4
                ax.plot([gx - dx, gx + dx], [gy - dy, gy + dy], "k-", lw=3)
        ax.set_title(f"{c}, seed {seed}")
        ax.set_aspect("equal", adjustable="datalim")
        ax.set_xlabel("x (m)")
        ax.legend(fontsize=7)
    axes[0][0].set_ylabel("y (m)")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def run_tracks(
    variant: str,
    agent: Path,
    seed: int,
    overrides: dict[str, Any],
    out_dir: Path,
    probe_episodes: int = 5,
) -> dict[str, Any]:
    """``train tracks`` for an agent with a dynamics module: the tracked episode's
    predicted vs true gate and projectile positions (decoded from tokens by a
    linear probe fitted on ``probe_episodes`` other episodes), plotted to
    ``tracks_<variant>.png``; returns the summary (``tracks.json``)."""
    sim = _sim_dict(overrides)
    where = out_dir / f"tracks_{variant}"
    cmd = [
        str(train_binary()),
        "tracks",
        "--agent",
        str(agent),
        "--variant",
        variant,
        "--seed",
        str(seed),
        "--probe-episodes",
        str(probe_episodes),
        "--sim",
        json.dumps(sim),
        "--out",
        str(where),
    ]
    _run_train(cmd, f"{variant}: train tracks")
    summary = json.loads((where / "tracks.json").read_text())
    summary["frame"] = policy_frame(agent)
    plot_tracks(out_dir / f"tracks_{variant}.png", where / "tracks.csv", summary)
    return summary


def policy_frame(agent: Path) -> str:
    """The frame of an agent's action and rows: ``world`` or ``heading``
    (``policy.json`` ``config.frame``; world for checkpoints that predate it)."""
    cfg = json.loads((agent / "policy.json").read_text())["config"]
    return str(cfg.get("frame", "world"))


def plot_tracks(path: Path, tracks_csv: Path, summary: dict[str, Any]) -> None:
    """Relative x / y / z (m, in the policy's frame: world or heading axes,
    object minus drone) over time: the truth
    as lines, the dynamics module's decoded prediction as dots, per object."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = list(csv.DictReader(tracks_csv.open()))
    fig, axes = plt.subplots(3, 1, figsize=(9, 7), sharex=True)
    kinds = [("gate", "k"), ("projectile", "tab:red")]
    for ax, axis in zip(axes, "xyz", strict=True):
        for kind, colour in kinds:
            mine = [r for r in rows if r["kind"] == kind]
            truth = [(float(r["t_s"]), float(r[f"true_{axis}"])) for r in mine if r[f"true_{axis}"]]
            pred = [(float(r["t_s"]), float(r[f"pred_{axis}"])) for r in mine if r[f"pred_{axis}"]]
            if kind == "gate" and truth:
                t, v = zip(*truth, strict=True)
                ax.plot(t, v, "-", color=colour, lw=1.5, label="gate: truth")
            elif truth:
                t, v = zip(*truth, strict=True)
                ax.plot(t, v, ".", color=colour, ms=3, label="projectiles: truth")
            if pred:
                t, v = zip(*pred, strict=True)
                ax.plot(
                    t,
                    v,
                    "x" if kind == "gate" else "o",
                    color="tab:blue" if kind == "gate" else "tab:orange",
                    ms=3,
                    mfc="none",
                    label=f"{kind}: predicted",
                )
        ax.set_ylabel(f"relative {axis} (m, {summary.get('frame', 'world')})")
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=7, ncol=2, loc="upper right")
    axes[-1].set_xlabel("time (s)")
    err_g = summary.get("predicted_error_m_gate")
    err_p = summary.get("predicted_error_m_projectile")
    fig.suptitle(
        f"{LABELS.get(summary['variant'], summary['variant'])}: predicted vs true objects, "
        f"{summary['condition']} seed {summary['seed']} ({summary['outcome']})\nmean error "
        f"gate {err_g:.2f} m"
        + (f", projectiles {err_p:.2f} m" if err_p is not None else "")
        + " (decoded by a linear probe)",
        fontsize=9,
    )
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


# -- the command


def evaluate(
    variants: Sequence[str],
    conditions: Sequence[str],
    seeds: Sequence[int],
    out: Path,
    workers: int = 2,
    human_dir: Path | None = None,
    weights_dir: Path | None = None,
    overrides: dict[str, Any] | None = None,
    plots: bool = True,
    reuse: bool = False,
    ablation: str = "",
    reference: Path | None = None,
    episodes_from: Path | None = None,
    label: str = "",
) -> tuple[list[Episode], dict[tuple[str, str], Summary | str], str]:
    """Flies (or, with ``reuse``, takes from ``out/.cache`` what an earlier run
    flew for the same weights, seeds, conditions and overrides) and writes the
    outputs. ``ablation`` = "oracle_yaw" flies the named ablation (the yaw
    towards the true gate, ORACLE_YAW_OVERRIDES); with ``reference`` (an
    earlier output folder on the same seeds) the paired differences are each
    variant against itself there, else the comparisons the targets name.
    ``episodes_from`` (an earlier output folder) flies nothing: every variant's
    episodes come from its ``episodes.csv`` (with ``reference``: two earlier
    outputs paired, ``label`` naming this side's rows)."""
    unknown = [v for v in variants if v not in VARIANTS]
    if unknown:
        raise EvaluationError(f"unknown variants {unknown}; known: {list(VARIANTS)}")
    from visdyn_bridge.sim import PRESET_NAMES, SimConfig

    bad = [c for c in conditions if c not in PRESET_NAMES]
    if bad:
        raise EvaluationError(f"unknown conditions {bad}; known: {list(PRESET_NAMES)}")
    overrides = dict(overrides or {})
    if ablation:
        from visdyn_bridge.sim.config import ORACLE_YAW_OVERRIDES, YAW_ORACLE_ABLATION

        if ablation != YAW_ORACLE_ABLATION:
            raise EvaluationError(
                f"--ablation: the one named ablation is {YAW_ORACLE_ABLATION!r}, got {ablation!r}"
            )
        overrides.update(ORACLE_YAW_OVERRIDES)
    try:
        with_overrides_check(overrides)
    except ValueError as e:
        raise EvaluationError(f"--set: {e}") from e
    ref_eps = read_episodes_csv(reference / "episodes.csv") if reference else None
    from_eps = (
        read_episodes_csv(episodes_from / "episodes.csv", "--episodes-from")
        if episodes_from
        else None
    )
    episodes: list[Episode] = []
    rows: dict[tuple[str, str], Summary | str] = {}
    tracks: dict[str, dict[str, Any]] = {}

    def key(v: str, agent: Path | None) -> dict[str, Any]:
        return {
            "variant": v,
            "fingerprint": fingerprint(v, agent),
            "conditions": list(conditions),
            "seeds": [int(x) for x in seeds],
            "overrides": overrides,
        }

    for v in variants:
        if from_eps is not None:
            eps = recorded_episodes(from_eps, v, conditions, seeds, episodes_from)
        elif v == "expert":
            k = key(v, None)
            eps = cached_episodes(out, v, k) if reuse else None
            if eps is None:
                eps = run_expert(conditions, seeds, workers, overrides)
                store_episodes(out, v, k, eps)
        elif v == "human":
            eps = read_human_runs(human_dir or Path("runs/human"), SimConfig().course.num_gates)
        else:
            ckpt = (weights_dir or Path("models/shipped")) / v
            if not (ckpt / "policy.safetensors").exists():
                for c in conditions:
                    rows[(v, c)] = "not trained"
                continue
            out.mkdir(parents=True, exist_ok=True)
            k = key(v, ckpt)
            eps = cached_episodes(out, v, k) if reuse else None
            if eps is None:
                eps = run_learned(v, ckpt, conditions, seeds, workers, overrides, out)
                store_episodes(out, v, k, eps)
            if plots and v in ("vision", "b3"):
                tracks[v] = run_tracks(v, ckpt, int(seeds[0]), overrides, out)
        episodes.extend(eps)
        for c in conditions:
            mine = [e for e in eps if e.condition == c]
            if mine:
                rows[(v, c)] = summarize(v, c, mine)
            else:
                rows[(v, c)] = "not measured" if v == "human" else "no episodes"
    config = {
        "variants": list(variants),
        "conditions": list(conditions),
        "seeds": [int(seeds[0]), int(seeds[-1])],
        "episodes_per_condition": len(seeds),
        "overrides": overrides,
        "human_dir": str(human_dir) if human_dir else None,
        "tracks": tracks,
        "unix_s": int(time.time()),
        "ablation": ablation,
        "seed_block": _seed_block(seeds),
    }
    if episodes_from is not None:
        config["episodes_from"] = str(episodes_from)
    if ref_eps is not None:
        config["reference"] = str(reference)
        config["reference_episodes"] = ref_eps
        config["comparisons"] = [(v, v) for v in variants if v not in ("human",)]
        config["a_suffix"] = f" ({label or ablation or 'this run'})"
        if label:
            config["label"] = label
        config["paired_title"] = (
            f"Paired differences, each row {label or ablation or 'here'} minus the same agent in"
            f" `{reference}` (same seeds):"
        )
    else:
        config["paired_title"] = (
            "Paired differences, `vision` (the proposed method) minus each agent (the variant"
            " names of `summary.csv`), on the same seeds, 95% CIs by bootstrap over seeds:"
        )
    text = write_outputs(out, episodes, rows, variants, conditions, config, plots=plots)
    return episodes, rows, text


def with_overrides_check(overrides: dict[str, Any]) -> None:
    """The overrides make a valid SimConfig (the oracle yaw outside its
    ablation is refused here, naming control.yaw_mode, before any flight)."""
    from visdyn_bridge.sim import SimConfig, with_overrides

    with_overrides(SimConfig(), overrides)


def _seed_block(seeds: Sequence[int]) -> str | None:
    from visdyn_bridge import seeds as registry

    b = registry.block_of(int(seeds[0]), len(seeds))
    return None if b is None else f"the {b.name!r} block"


def read_episodes_csv(path: Path, what: str = "--reference") -> list[Episode]:
    """The episodes of an earlier output's ``episodes.csv``."""
    try:
        with open(path, newline="") as f:
            rows = list(csv.DictReader(f))
    except OSError as e:
        raise EvaluationError(f"{what}: {path} unreadable: {e}") from e
    try:
        return [episode_from_record(r["variant"], r) for r in rows]
    except (KeyError, ValueError) as e:
        raise EvaluationError(f"{what}: {path}: not an episodes.csv ({e})") from e


def recorded_episodes(
    recorded: Sequence[Episode],
    variant: str,
    conditions: Sequence[str],
    seeds: Sequence[int],
    source: Path | None,
) -> list[Episode]:
    """``variant``'s episodes among ``recorded``, one per condition and seed:
    an EvaluationError names what is missing (nothing is flown to fill it)."""
    want = {(c, int(s)) for c in conditions for s in seeds}
    eps = [e for e in recorded if e.variant == variant and (e.condition, e.seed) in want]
    missing = want - {(e.condition, e.seed) for e in eps}
    if len(eps) != len(want) and not missing:
        raise EvaluationError(
            f"--episodes-from: {source}/episodes.csv repeats {variant}'s episodes"
        )
    if missing:
        c, s = min(missing)
        raise EvaluationError(
            f"--episodes-from: {source}/episodes.csv lacks {len(missing)} of {variant}'s"
            f" episodes (first: {c}, seed {s})"
        )
    rank = {c: i for i, c in enumerate(conditions)}
    return sorted(eps, key=lambda e: (rank[e.condition], e.seed))


def flight_inputs(agent: Path | None) -> list[tuple[str, Path]]:
    """Everything besides seeds, conditions and overrides that can change a
    variant's flights, as (name, file): the simulator's sources (every
    ``visdyn_bridge/sim`` file: physics, controller, course, expert, the env
    workers, the drone's URDF), the pinned Python packages (``python/requirements.lock``: pybullet,
    numpy, torch's libtorch), and for a learned variant its agent folder's files
    and the ``train`` binary that flies it (its bytes carry the nodes' logic,
    the models and the trainer's rollout)."""
    pkg = Path(__file__).resolve().parent
    files = [
        (f.relative_to(pkg).as_posix(), f)
        for f in sorted((pkg / "sim").rglob("*"))
        if f.is_file() and "__pycache__" not in f.parts
    ]
    lock = pkg.parents[1] / "python" / "requirements.lock"
    if lock.exists():
        files.append(("requirements.lock", lock))
    if agent is not None:
        for f in sorted(p for p in agent.iterdir() if p.suffix in (".safetensors", ".json")):
            files.append((f"agent/{f.name}", f))
        files.append(("train", train_binary()))
    return files


def fingerprint(variant: str, agent: Path | None) -> str:
    """The sha256 of the variant and of its :func:`flight_inputs`: a change to
    any of them flies the variant anew under ``--reuse``."""
    import hashlib

    h = hashlib.sha256(variant.encode())
    for name, f in flight_inputs(agent):
        h.update(name.encode())
        st = f.stat()
        h.update(_file_digest(f, st.st_size, st.st_mtime_ns).encode())
    return h.hexdigest()


@functools.lru_cache(maxsize=256)
def _file_digest(path: Path, size: int, mtime_ns: int) -> str:
    """A file's sha256, read once per (path, size, mtime) in a process: the
    train binary (hundreds of MB) is an input of every learned variant."""
    import hashlib

    with open(path, "rb") as f:
        return hashlib.file_digest(f, "sha256").hexdigest()


def cached_episodes(out: Path, variant: str, key: dict[str, Any]) -> list[Episode] | None:
    """The episodes a previous run with ``--reuse`` flew for exactly this key
    (variant, fingerprint, conditions, seeds, overrides), else None."""
    path = out / ".cache" / f"{variant}.json"
    try:
        data = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError):
        return None
    if data.get("key") != key:
        return None
    eps = []
    for e in data["episodes"]:
        e["path_xy"] = [tuple(p) for p in e.get("path_xy", [])]
        e["gates_xyyaw"] = [tuple(g) for g in e.get("gates_xyyaw", [])]
        eps.append(Episode(**e))
    return eps


def store_episodes(out: Path, variant: str, key: dict[str, Any], eps: list[Episode]) -> None:
    d = out / ".cache"
    d.mkdir(parents=True, exist_ok=True)
    tmp = d / f".{variant}.json.tmp"
    tmp.write_text(json.dumps({"key": key, "episodes": [asdict(e) for e in eps]}))
    tmp.replace(d / f"{variant}.json")


def _overrides(items: Iterable[str]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep:
            raise EvaluationError(f"--set {item!r}: expected key=value (e.g. course.num_gates=3)")
        out[key] = json.loads(value)
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--variants", default=",".join(VARIANTS))
    ap.add_argument("--conditions", default=",".join(CONDITIONS))
    ap.add_argument("--episodes", type=int, default=100)
    from visdyn_bridge import seeds as registry

    test = registry.block("test")
    ap.add_argument(
        "--seed0",
        type=int,
        default=test.first,
        help=f"first seed (default: the test block of seeds.toml, {test.first})",
    )
    ap.add_argument(
        "--ablation",
        default="",
        help="fly the named ablation: oracle_yaw (the yaw towards the true gate)",
    )
    ap.add_argument(
        "--reference",
        type=Path,
        default=None,
        help="an earlier output folder on the same seeds: paired differences against it",
    )
    ap.add_argument(
        "--episodes-from",
        type=Path,
        default=None,
        help="fly nothing: take every variant's episodes from this earlier output folder"
        " (with --reference, two earlier outputs paired)",
    )
    ap.add_argument("--label", default="", help="this side's name in the paired rows")
    ap.add_argument("--workers", type=int, default=min(2, os.cpu_count() or 1))
    ap.add_argument("--out", type=Path, default=Path("results/eval"))
    ap.add_argument("--human", type=Path, default=Path("runs/human"), help="teleop run logs")
    ap.add_argument("--weights", type=Path, default=Path("models/shipped"))
    ap.add_argument("--set", action="append", default=[], help="SimConfig override key=json")
    ap.add_argument("--no-plots", action="store_true")
    ap.add_argument(
        "--reuse",
        action="store_true",
        help="take a variant's episodes from OUT/.cache when an earlier run flew the same"
        " weights, seeds, conditions and overrides (the flights are deterministic)",
    )
    args = ap.parse_args(argv)
    try:
        if args.episodes < 1:
            raise EvaluationError(f"--episodes: must be >= 1, got {args.episodes}")
        t0 = time.perf_counter()
        seeds = list(range(args.seed0, args.seed0 + args.episodes))
        _, _, text = evaluate(
            [v for v in args.variants.split(",") if v],
            [c for c in args.conditions.split(",") if c],
            seeds,
            args.out,
            workers=args.workers,
            human_dir=args.human,
            weights_dir=args.weights,
            overrides=_overrides(args.set),
            plots=not args.no_plots,
            reuse=args.reuse,
            ablation=args.ablation,
            reference=args.reference,
            episodes_from=args.episodes_from,
            label=args.label,
        )
    except EvaluationError as e:
        print(f"evaluation: {e}", file=sys.stderr)
        return 2
    print(text)
    print(f"evaluation: wrote {args.out} in {time.perf_counter() - t0:.0f} s", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
