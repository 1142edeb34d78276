"""The seed registry (seeds.toml): blocks that do not overlap, and every
default in the tree that picks episode seeds picks them from the block made
for its use. The test block is what the README table flies; nothing that
trains, validates or chooses may reach it."""

import re
import tomllib

import pytest
from conftest import ROOT

from visdyn_bridge import seeds
from visdyn_bridge.evaluation import main as evaluation_main


def test_the_blocks_are_named_once_and_do_not_overlap():
    blocks = seeds.blocks()
    assert {"test", "validation", "phase1_eval", "phase2_eval", "rollouts"} <= set(blocks)
    spans = sorted((b.first, b.first + b.count, b.name) for b in blocks.values())
    for (_, end, a), (start, _, b) in zip(spans, spans[1:], strict=False):
        assert end <= start, f"{a} and {b} overlap"
    assert all(b.use for b in blocks.values()), "every block says what it is for"


def default_of(path: str, pattern: str) -> int:
    m = re.search(pattern, (ROOT / path).read_text())
    assert m, f"{path}: no default matching {pattern}"
    return int(m.group(1).replace("_", ""))


@pytest.mark.parametrize(
    ("path", "pattern", "block", "count"),
    [
        ("scripts/validate.sh", r"seed0=\$\{5:-(\d+)\}", "validation", 100),
        ("scripts/ablation.sh", r"seed0=\$\{5:-(\d+)\}", "validation", 100),
        ("scripts/record_rollouts.sh", r"seed=\$\{4:-(\d+)\}", "rollouts", 100),
        (
            "ros_ws/src/visdyn_bringup/launch/visdyn_teleop.launch.yaml",
            r'name: seed, default: "(\d+)"',
            "test",
            20,
        ),
        ("bench/expert_eval.py", r'"--seed0", type=int, default=(\d+)', "examples", 100),
        # train anticipation: 4 presets x 40 training / 25 scoring episodes
        ("train/src/bin/train.rs", r"default_value_t = (3_200_000)", "anticipation_train", 160),
        (
            "train/src/bin/train.rs",
            r"Scoring flights per condition, from --eval-seed \(seeds.toml `validation`\).\n"
            r"\s+#\[arg\(long, default_value_t = 25\)\]\n\s+eval_episodes: u64,\n"
            r"\s+#\[arg\(long, default_value_t = (\d+)\)\]",
            "validation",
            100,
        ),
    ],
)
def test_each_default_takes_its_seeds_from_its_block(path, pattern, block, count):
    first = default_of(path, pattern)
    assert seeds.block(block).holds(first, count), (path, first, block)


def test_the_evaluation_flies_the_test_block_by_default(monkeypatch):
    seen = {}

    def fake_evaluate(variants, conditions, s, out, **kw):
        seen["seeds"] = list(s)
        return [], {}, ""

    monkeypatch.setattr("visdyn_bridge.evaluation.evaluate", fake_evaluate)
    assert evaluation_main(["--variants", "expert", "--no-plots"]) == 0
    assert seen["seeds"] == list(seeds.block("test").seeds)


def test_no_training_or_in_run_evaluation_seed_reaches_the_test_block():
    test = seeds.block("test")
    for path in sorted((ROOT / "train" / "configs").glob("*.toml")):
        cfg = tomllib.loads(path.read_text())
        run, ev = cfg.get("run", {}), cfg.get("eval", {})
        phase2 = "rounds" in run
        eval_first = ev.get("seed", 2_000_000 if phase2 else 1_000_000)
        eval_block = seeds.block("phase2_eval" if phase2 else "phase1_eval")
        assert eval_block.holds(eval_first, ev.get("episodes", 20)), path.name
        envs = cfg.get("env", {}).get("num_envs", 2) + 8  # some margin for more workers
        starts = [run.get("seed", 0) + i for i in range(envs)]
        if phase2:  # the on-policy rounds' stream starts (train/src/phase2.rs)
            starts += [
                run.get("seed", 0) + r * 1_000_003 + i for r in range(1, 1001) for i in range(envs)
            ]
        hit = [s for s in starts if test.holds(s)]
        assert not hit, f"{path.name}: training seeds {hit[:3]} in the test block"
