"""scripts/dodge_dagger.py: the closed-loop dodge learnability measurement."""

import json
import subprocess
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT / "scripts"))

from dodge_dagger import RateLimit  # noqa: E402


def test_the_rate_limit_moves_the_command_at_most_max_accel_dt_per_tick():
    lim = RateLimit(15.0, 30.0)  # cmd_vel_node's defaults: 0.5 m/s per tick
    out = lim(np.array([3.0, 0.0, 0.0]))
    assert np.allclose(out, [0.5, 0.0, 0.0])
    out = lim(np.array([3.0, 0.0, 0.0]))
    assert np.allclose(out, [1.0, 0.0, 0.0])
    # a small change passes unchanged
    assert np.allclose(lim(np.array([1.2, 0.1, 0.0])), [1.2, 0.1, 0.0])
    # off: the command as it is
    assert np.array_equal(RateLimit(0.0, 30.0)(np.array([3.0, -3.0, 1.0])), [3.0, -3.0, 1.0])


def test_a_tiny_run_trains_flies_and_reports_both_pilots():
    out = subprocess.run(
        [
            sys.executable,
            str(ROOT / "scripts" / "dodge_dagger.py"),
            "--episodes",
            "2",
            "--iterations",
            "1",
            "--eval",
            "2",
            "--steps",
            "20",
            "--dodge-rule",
            "up",
        ],
        capture_output=True,
        text=True,
        timeout=300,
        check=True,
    )
    r = json.loads(out.stdout.strip().splitlines()[-1])
    assert r["dodge_rule"] == "up" and r["eval_seeds"] == [5000, 5001]
    # 2 expert episodes plus 2 flown by the learner, every step labelled
    assert r["samples"] > 100 and 0.0 <= r["dodge_frac"] < 1.0
    for pilot in ("expert", "learner"):
        assert 0.0 <= r[pilot]["gates"] <= 1.0
        assert 0.0 <= r[pilot]["hit"] <= 1.0 and 0.0 <= r[pilot]["crash"] <= 1.0
    assert r["learner_last_iteration"]["se_steer"] >= 0.0
