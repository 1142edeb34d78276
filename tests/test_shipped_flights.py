"""The shipped agents fly the README table's episodes: a few of the table's
seeds are flown again, from the shipped weights, by the code of this checkout
(the harness's own entry points: the Python expert on World, `train evaluate`
for the learned agents), and each episode must end exactly as the committed
`results/eval/episodes.csv` says (and, for the oracle-yaw ablation,
`results/eval_oracle_yaw/episodes.csv`): outcome, gates passed, hits and the
time to the step. A change that was meant to change no flight (a refactor, a new
layer) cannot pass unnoticed, and a change that does change flights says so
here until the table is flown again (`make evaluate`).

Flights are bit-exact per machine, not across CPUs (docs/evaluation.md): the
table is made on the machine CI runs on."""

import csv

import pytest
from conftest import ROOT

from visdyn_bridge import seeds
from visdyn_bridge.evaluation import run_expert, run_learned
from visdyn_bridge.sim.config import ORACLE_YAW_OVERRIDES

TABLE = ROOT / "results" / "eval" / "episodes.csv"
ORACLE_TABLE = ROOT / "results" / "eval_oracle_yaw" / "episodes.csv"
SHIPPED = ROOT / "models" / "shipped"
#: The table's first seeds (the test block); nominal and wind (wind changes the physics).
SEEDS = tuple(seeds.block("test").seeds[:2])
CONDITIONS = ("nominal", "wind")


def table_rows(variant: str, table=TABLE) -> dict[tuple[str, int], dict[str, str]]:
    with open(table) as f:
        rows = [r for r in csv.DictReader(f) if r["variant"] == variant]
    return {(r["condition"], int(r["seed"])): r for r in rows}


def check(variant: str, episodes, table_path=TABLE) -> None:
    table = table_rows(variant, table_path)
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


@pytest.mark.parametrize("variant", ["privileged", "rma", "vision", "b1", "b2", "b3"])
def test_a_shipped_agent_flies_the_tables_episodes(variant, tmp_path):
    eps = run_learned(variant, SHIPPED / variant, CONDITIONS, SEEDS, 2, {}, tmp_path)
    check(variant, eps)


@pytest.mark.parametrize("variant", ["privileged", "vision"])
def test_the_oracle_yaw_ablation_flies_its_tables_episodes(variant, tmp_path):
    eps = run_learned(
        variant, SHIPPED / variant, CONDITIONS, SEEDS, 2, dict(ORACLE_YAW_OVERRIDES), tmp_path
    )
    check(variant, eps, ORACLE_TABLE)
