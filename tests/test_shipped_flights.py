"""The shipped agents fly the README table's episodes: a few of the table's
seeds are flown again, from the shipped weights, by the code of this checkout
(the harness's own entry points: the Python expert on World, `train evaluate`
for the learned agents), and each episode must end exactly as the committed
`results/eval/episodes.csv` says (the reduced task's agents:
`results/eval_reduced/episodes.csv`): outcome, gates passed, hits and the time
to the step. (`results/eval_oracle_yaw` is the flights of the agents of
2026-12-21, trained with the oracle yaw and no longer shipped: a record, not
re-flown here.) A change that was meant to change no flight (a refactor, a new
layer) cannot pass unnoticed, and a change that does change flights says so
here until the table is flown again (`make evaluate`).

Flights are bit-exact per machine, not across CPUs (docs/evaluation.md): the
table is made on the machine CI runs on."""

import csv

import pytest
from conftest import ROOT

from visdyn_bridge import seeds
from visdyn_bridge.evaluation import LEARNED, run_expert, run_learned

TABLE = ROOT / "results" / "eval" / "episodes.csv"
REDUCED_TABLE = ROOT / "results" / "eval_reduced" / "episodes.csv"
#: The reduced task, as the README's reduced table flew it (its eval.json overrides).
REDUCED = {"course.num_gates": 1, "projectiles.enabled": False, "time_limit_s": 8.0}
SHIPPED = ROOT / "models" / "shipped"
#: The table's first seeds (the test block); nominal and wind (wind changes the physics).
SEEDS = tuple(seeds.block("test").seeds[:2])
CONDITIONS = ("nominal", "wind")


def table_rows(variant: str, table=TABLE) -> dict[tuple[str, int], dict[str, str]]:
    with open(table) as f:
        rows = [r for r in csv.DictReader(f) if r["variant"] == variant]
    return {(r["condition"], int(r["seed"])): r for r in rows}


def check(variant: str, episodes, table=TABLE) -> None:
    table = table_rows(variant, table)
    assert len(episodes) == len(SEEDS) * len(CONDITIONS)
    for e in episodes:
        want = table[(e.condition, e.seed)]
        got = {
            "outcome": e.outcome,
            "gates_passed": str(e.gates_passed),
            "hits": str(e.hits),
            "time_s": f"{e.time_s:.4f}",
        }
        assert got == {k: want[k] for k in got}, (variant, e.condition, e.seed)


def test_the_expert_flies_the_tables_episodes():
    check("expert", run_expert(CONDITIONS, SEEDS, 1, {}))


@pytest.mark.parametrize("variant", LEARNED)
def test_a_shipped_agent_flies_the_tables_episodes(variant, tmp_path):
    eps = run_learned(variant, SHIPPED / variant, CONDITIONS, SEEDS, 2, {}, tmp_path)
    check(variant, eps)


@pytest.mark.parametrize("variant", ["privileged", "rma"])
def test_a_shipped_reduced_task_agent_flies_its_tables_episodes(variant, tmp_path):
    import json

    config = json.loads((REDUCED_TABLE.parent / "eval.json").read_text())["config"]
    assert config["overrides"] == REDUCED
    agent = SHIPPED / "reduced" / variant
    eps = run_learned(variant, agent, CONDITIONS, SEEDS, 2, REDUCED, tmp_path)
    check(variant, eps, REDUCED_TABLE)
