"""bench-ppo's time-to-competence keys (bench/bench_ppo.py time_to_90_keys):
which side is the headline, the faster SB3 policy as the reference, and the
budget bound where only SB3 ran out."""

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "bench"))
import bench_ppo  # noqa: E402


def side(t):
    return {"time_to_90_s": t, "env_steps": None, "evals": [], "budget_s": 600.0}


def keys(ours_im, ours_ppo, multi, cnn):
    t90 = {
        "ours_imitation_ppo": side(ours_im),
        "ours_ppo": side(ours_ppo),
        "sb3_multi_input": side(multi),
        "sb3_cnn": side(cnn),
    }
    return bench_ppo.time_to_90_keys(t90, 600.0)


def test_the_headline_is_the_recipe_and_the_reference_the_faster_sb3_policy():
    k = keys(10.0, 50.0, 120.0, 80.0)
    assert k["time_to_90_s"] == 10.0
    assert k["time_to_90_ppo_s"] == 50.0
    assert k["sb3_time_to_90_s"] == 80.0
    assert k["sb3_time_to_90_policy"] == "CnnPolicy"
    assert k["ratio_time_to_90_vs_sb3"] == 8.0
    assert k["ratio_time_to_90_ppo_vs_sb3"] == 1.6
    assert "ratio_time_to_90_vs_sb3_at_least" not in k


def test_a_side_out_of_budget_gives_null_and_sb3_out_of_budget_a_bound():
    k = keys(20.0, None, None, None)
    assert k["sb3_time_to_90_s"] is None and k["sb3_time_to_90_policy"] is None
    assert k["ratio_time_to_90_vs_sb3"] is None
    assert k["ratio_time_to_90_vs_sb3_at_least"] == 30.0
    assert k["ratio_time_to_90_ppo_vs_sb3"] is None
    assert "ratio_time_to_90_ppo_vs_sb3_at_least" not in k
    k = keys(None, None, 40.0, None)
    assert k["sb3_time_to_90_policy"] == "MultiInputPolicy"
    assert k["ratio_time_to_90_vs_sb3"] is None
    assert "ratio_time_to_90_vs_sb3_at_least" not in k


def test_no_time_to_90_run_gives_nulls():
    k = bench_ppo.time_to_90_keys(None, 0.0)
    assert k == {"time_to_90_s": None, "sb3_time_to_90_s": None, "ratio_time_to_90_vs_sb3": None}


def test_ppo_alone_runs_no_imitation_and_differs_from_the_recipe_only_there():
    # the reduced config's own [imitation] (the shipped recipe's DAgger) must
    # not leak into the PPO-alone side
    import ppo_time_to_90

    alone = ppo_time_to_90.ours_config(imitation=False)
    recipe = ppo_time_to_90.ours_config(imitation=True)
    assert ppo_time_to_90._reduced()["imitation"]["iterations"] > 0
    assert alone["imitation"] == {"iterations": 0}
    assert recipe["imitation"]["iterations"] == ppo_time_to_90.IMITATION_ITERATIONS > 0
    assert recipe["imitation"]["epochs"] == ppo_time_to_90.IMITATION_EPOCHS
    for cfg in (alone, recipe):
        cfg.pop("imitation")
        cfg["run"].pop("name")
    assert alone == recipe


def test_judge_times_the_first_crossing_and_the_first_confirmed_one():
    import ppo_time_to_90 as t

    # a 20-episode evaluation swings: 0.9 once, back to 0, then two in a row
    evals = [
        [512, 3.0, 0.1],
        [1024, 6.0, 0.9],
        [1536, 9.0, 0.0],
        [2048, 12.0, 0.95],
        [2560, 15.0, 0.9],
    ]
    j = t.judge(evals, 600.0)
    assert (j["time_to_90_s"], j["env_steps"]) == (6.0, 1024)
    assert (j["time_to_90_confirmed_s"], j["confirmed_env_steps"]) == (12.0, 2048)
    assert t.finished(evals, 600.0)
    assert not t.finished(evals[:4], 600.0)  # 2048's crossing waits for its next
    # a crossing past the budget is no time; none at all gives None twice
    j = t.judge(evals, 10.0)
    assert j["time_to_90_s"] == 6.0 and j["time_to_90_confirmed_s"] is None
    assert t.judge(evals[:1], 600.0) == {
        "time_to_90_s": None,
        "env_steps": None,
        "time_to_90_confirmed_s": None,
        "confirmed_env_steps": None,
    }


def test_finished_past_the_budget_waits_only_for_an_in_budget_crossing():
    import ppo_time_to_90 as t

    assert not t.finished([], 10.0)
    assert not t.finished([[512, 5.0, 0.0]], 10.0)  # inside the budget: go on
    assert t.finished([[512, 5.0, 0.0], [1024, 11.0, 0.95]], 10.0)  # out, no crossing inside
    crossing = [[512, 5.0, 0.0], [1024, 9.5, 0.9]]
    assert not t.finished(crossing, 10.0)  # inside, waiting for its next
    assert t.finished(crossing + [[1536, 12.0, 0.5]], 10.0)  # its next came: no
    confirmed = crossing + [[1536, 12.0, 0.9]]
    assert t.finished(confirmed, 10.0) and t.judge(confirmed, 10.0)["time_to_90_confirmed_s"] == 9.5


def test_confirmed_keys_take_the_faster_confirmed_sb3_policy():
    def s(first, confirmed):
        return {**side(first), "time_to_90_confirmed_s": confirmed}

    t90 = {
        "ours_imitation_ppo": s(10.0, 20.0),
        "ours_ppo": s(50.0, None),
        "sb3_multi_input": s(60.0, 90.0),
        "sb3_cnn": s(40.0, 120.0),
    }
    k = bench_ppo.time_to_90_keys(t90, 600.0)
    assert k["sb3_time_to_90_policy"] == "CnnPolicy" and k["ratio_time_to_90_vs_sb3"] == 4.0
    assert k["sb3_time_to_90_confirmed_policy"] == "MultiInputPolicy"
    assert k["time_to_90_confirmed_s"] == 20.0 and k["sb3_time_to_90_confirmed_s"] == 90.0
    assert k["ratio_time_to_90_confirmed_vs_sb3"] == 4.5
    assert k["ratio_time_to_90_ppo_confirmed_vs_sb3"] is None
    assert list(k)[-1] == "time_to_90_detail"


def test_sb3_evaluation_seeds_are_dealt_once_each_over_the_envs():
    import ppo_time_to_90 as t
    import pytest

    shares = t.eval_shares(1_000_000, 20, 2)
    assert shares == [list(range(1_000_000, 1_000_020, 2)), list(range(1_000_001, 1_000_020, 2))]
    # fewer episodes than envs: one env per episode; every seed exactly once
    assert t.eval_shares(5, 3, 8) == [[5], [6], [7]]
    flat = sorted(x for s in t.eval_shares(0, 21, 4) for x in s)
    assert flat == list(range(21))
    for bad in ((0, 0, 2), (0, 20, 0)):
        with pytest.raises(ValueError, match="must be >= 1"):
            t.eval_shares(*bad)
