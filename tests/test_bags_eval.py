"""bag_eval on the recorded bags: replayed through the nodes' dynamics and
policy logic, the scripted expert agrees exactly with the expert that flew
the bag, the hover policy does not, and the privileged pass-through has zero
error against the recorded truth (it copies it: zero is the correct result,
not a model's quality). CSV and plots come out."""

from __future__ import annotations

import csv
import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def bag_eval(rust_bin, bag: str, policy: str, out: Path) -> dict:
    res = subprocess.run(
        [
            str(rust_bin("bag_eval")),
            str(ROOT / "bags" / bag),
            "--policy",
            policy,
            "--out",
            str(out),
        ],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert res.returncode == 0, res.stderr
    return json.loads(res.stdout)["summary"]


@pytest.mark.parametrize("bag", ["fake_seed3", "pybullet_seed3"])
def test_the_expert_replayed_agrees_exactly_and_hover_does_not(rust_bin, tmp_path, bag):
    expert = bag_eval(rust_bin, bag, "scripted_expert", tmp_path / "expert")
    assert expert["frames"] >= 60 and expert["frames_compared"] == expert["frames"]
    assert expert["actions_identical"] == expert["frames"]
    assert expert["action_l2_mps"]["max"] == 0.0
    assert expert["action_cosine"]["mean"] == pytest.approx(1.0)
    assert expert["dynamics_failures"] == 0
    assert expert["position_error_m"]["count"] >= expert["frames"]  # gate + projectiles
    assert expert["position_error_m"]["max"] == 0.0  # pass-through: zero by construction

    hover = bag_eval(rust_bin, bag, "hover", tmp_path / "hover")
    assert hover["actions_identical"] == 0
    assert hover["action_l2_mps"]["mean"] > 0.5

    with (tmp_path / "hover" / "frames.csv").open() as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == hover["frames"]
    assert float(rows[10]["action_l2_mps"]) > 0
    subprocess.run(
        [sys.executable, str(ROOT / "bench" / "plot_bag_eval.py"), str(tmp_path / "hover")],
        check=True,
        timeout=60,
    )
    assert (tmp_path / "hover" / "actions.png").stat().st_size > 10_000
