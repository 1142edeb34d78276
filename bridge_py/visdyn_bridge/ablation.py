"""Summaries of the object-token ablations (``scripts/ablation.sh``).

Each ``<condition>-<name>.jsonl`` in a folder is one ``train evaluate`` run
(optionally with ``--oracle`` / ``--hide``, recorded in every episode's
``source``); this writes ``summary.csv`` and ``summary.md`` beside them, with
the same statistics as the results table (``visdyn_bridge.evaluation``):
gate success rate with its 95% bootstrap interval, episode success, hit rate,
crash rate, and the paired difference to a reference row on the same seeds.

    python -m visdyn_bridge.ablation runs/ablation --reference nominal-vision
"""

from __future__ import annotations

import argparse
import csv
import sys
from pathlib import Path

import numpy as np

from visdyn_bridge.evaluation import (
    BOOTSTRAP_SAMPLES,
    BOOTSTRAP_SEED,
    Episode,
    EvaluationError,
    Summary,
    read_learned_records,
    summarize,
)


def paired_gate_difference(
    a: list[Episode], b: list[Episode], samples: int = BOOTSTRAP_SAMPLES
) -> tuple[float, float, float]:
    """Gate success rate of ``a`` minus that of ``b`` on the seeds both flew, and
    its 95% percentile-bootstrap interval (resampling seeds, pairs kept)."""
    by_seed = {e.seed: e for e in b}
    pairs = [(e, by_seed[e.seed]) for e in a if e.seed in by_seed]
    if not pairs:
        raise EvaluationError("the two rows share no seeds")
    pa = np.array([x.gates_passed for x, _ in pairs], dtype=np.float64)
    ta = np.array([x.gate_count for x, _ in pairs], dtype=np.float64)
    pb = np.array([y.gates_passed for _, y in pairs], dtype=np.float64)
    tb = np.array([y.gate_count for _, y in pairs], dtype=np.float64)
    diff = pa.sum() / max(ta.sum(), 1.0) - pb.sum() / max(tb.sum(), 1.0)
    rng = np.random.default_rng(BOOTSTRAP_SEED)
    idx = rng.integers(0, len(pairs), size=(samples, len(pairs)))
    d = pa[idx].sum(1) / np.maximum(ta[idx].sum(1), 1.0) - pb[idx].sum(1) / np.maximum(
        tb[idx].sum(1), 1.0
    )
    lo, hi = np.percentile(d, [2.5, 97.5])
    return float(diff), float(lo), float(hi)


def paired_rate_difference(
    a: list[Episode], b: list[Episode], hit, samples: int = BOOTSTRAP_SAMPLES
) -> tuple[float, float, float]:
    """The share of episodes with ``hit(episode)`` of ``a`` minus that of ``b`` on
    the seeds both flew (e.g. the hit rate), with its 95% paired bootstrap
    interval (resampling seeds, pairs kept)."""
    by_seed = {e.seed: e for e in b}
    pairs = [(e, by_seed[e.seed]) for e in a if e.seed in by_seed]
    if not pairs:
        raise EvaluationError("the two rows share no seeds")
    d = np.array([float(hit(x)) - float(hit(y)) for x, y in pairs])
    rng = np.random.default_rng(BOOTSTRAP_SEED)
    idx = rng.integers(0, len(pairs), size=(samples, len(pairs)))
    lo, hi = np.percentile(d[idx].mean(1), [2.5, 97.5])
    return float(d.mean()), float(lo), float(hi)


def read_rows(folder: Path) -> dict[str, list[Episode]]:
    """``{name: episodes}`` for every ``*.jsonl`` in ``folder`` (sorted by name)."""
    files = sorted(folder.glob("*.jsonl"), key=lambda f: f.stem)
    if not files:
        raise EvaluationError(f"{folder}: no *.jsonl ablation runs")
    return {f.stem: read_learned_records(f.stem, f) for f in files}


def ablation_of(eps: list[Episode]) -> str:
    src = eps[0].source if eps else ""
    if "[ablation: " in src:
        return src.split("[ablation: ", 1)[1].rstrip("]")
    return "none"


def write_summary(folder: Path, reference: str | None) -> list[Summary]:
    rows = read_rows(folder)
    if reference is not None and reference not in rows:
        raise EvaluationError(f"reference row {reference!r} not in {sorted(rows)}")
    summaries = []
    lines = [
        "| row | ablation | gate success [95% CI] | episode success | hit rate | crash rate"
        + (
            f" | gates vs {reference} [95% CI, paired] | hit rate vs {reference} [95% CI, paired]"
            if reference
            else ""
        )
        + " |",
        "|---|---|---|---|---|---|" + ("---|---|" if reference else ""),
    ]
    with open(folder / "summary.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(
            [
                "row",
                "ablation",
                "condition",
                "episodes",
                "seed_first",
                "seed_last",
                "gate_success_rate",
                "gate_success_ci_low",
                "gate_success_ci_high",
                "episode_success_rate",
                "hit_rate",
                "crash_rate",
                "gate_difference_vs_reference",
                "difference_ci_low",
                "difference_ci_high",
                "hit_rate_difference_vs_reference",
                "hit_difference_ci_low",
                "hit_difference_ci_high",
            ]
        )
        for name, eps in rows.items():
            conds = sorted({e.condition for e in eps})
            s = summarize(name, ",".join(conds), eps)
            summaries.append(s)
            d = (
                paired_gate_difference(eps, rows[reference])
                if reference and name != reference
                else None
            )
            dh = (
                paired_rate_difference(eps, rows[reference], lambda e: e.hits > 0)
                if reference and name != reference
                else None
            )
            seeds = [e.seed for e in eps]
            w.writerow(
                [
                    name,
                    ablation_of(eps),
                    s.condition,
                    s.episodes,
                    min(seeds),
                    max(seeds),
                    f"{s.gate_success_rate:.4f}",
                    f"{s.gate_success_ci[0]:.4f}",
                    f"{s.gate_success_ci[1]:.4f}",
                    f"{s.episode_success_rate:.4f}",
                    f"{s.hit_rate:.4f}",
                    f"{s.crash_rate:.4f}",
                    *([f"{v:.4f}" for v in d] if d else ["", "", ""]),
                    *([f"{v:.4f}" for v in dh] if dh else ["", "", ""]),
                ]
            )
            cell = (
                f"{s.gate_success_rate:.0%} [{s.gate_success_ci[0]:.0%}-{s.gate_success_ci[1]:.0%}]"
            )
            extra = ""
            if reference:
                extra = (
                    f" | {d[0]:+.0%} [{d[1]:+.0%}, {d[2]:+.0%}]"
                    f" | {dh[0]:+.0%} [{dh[1]:+.0%}, {dh[2]:+.0%}]"
                    if d and dh
                    else " | (reference) | (reference)"
                )
            lines.append(
                f"| {name} | {ablation_of(eps)} | {cell} | {s.episode_success_rate:.0%}"
                f" | {s.hit_rate:.0%} | {s.crash_rate:.0%}{extra} |"
            )
    (folder / "summary.md").write_text("\n".join(lines) + "\n")
    return summaries


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("folder", type=Path)
    ap.add_argument("--reference", help="row name the paired differences are taken against")
    args = ap.parse_args(argv)
    try:
        write_summary(args.folder, args.reference)
    except EvaluationError as e:
        print(f"ablation: {e}", file=sys.stderr)
        return 2
    print((args.folder / "summary.md").read_text(), end="")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
