"""The evaluation harness end to end on a few episodes: its numbers are
recomputed here from the episodes it flew, and a variant without weights or
a pilot who has not flown never gets a number."""

import csv
import json
from pathlib import Path

import pytest

from visdyn_bridge.evaluation import (
    Episode,
    EvaluationError,
    evaluate,
    family_paired_rows,
    gate_rate_interval,
    main,
    paired,
    paired_groups,
    paired_rows,
    read_human_runs,
    seed_spreads,
    summarize,
    wilson_interval,
    write_outputs,
)


def test_wilson_interval_matches_the_textbook_values():
    lo, hi = wilson_interval(8, 10)
    assert (round(lo, 4), round(hi, 4)) == (0.4902, 0.9433)
    assert wilson_interval(0, 20)[0] == 0.0 and wilson_interval(20, 20)[1] == 1.0


def test_the_gate_rate_interval_resamples_episodes_and_is_deterministic():
    passed, total = [5, 5, 0, 3, 5, 4], [5] * 6
    lo, hi = gate_rate_interval(passed, total)
    assert lo < sum(passed) / sum(total) < hi
    assert (lo, hi) == gate_rate_interval(passed, total)
    assert gate_rate_interval([5] * 4, [5] * 4) == (1.0, 1.0)


def test_the_harness_reports_what_the_episodes_show(tmp_path):
    human = tmp_path / "human"
    human.mkdir()
    # a run log as the teleop node writes it (its own test flies one for real)
    runs = [
        {"pilot": "p1", "seed": 1000, "condition": "nominal", "outcome": "success",
         "gates_passed": 5, "hits": 0, "time_s": 14.0, "mean_time_between_gates_s": 2.8,
         "realtime_factor": 0.5, "input": "keyboard"},
        {"pilot": "p1", "seed": 1001, "condition": "nominal", "outcome": "crash",
         "gates_passed": 2, "hits": 1, "time_s": 6.0, "mean_time_between_gates_s": 3.0,
         "realtime_factor": 0.5, "input": "keyboard"},
    ]  # fmt: skip
    (human / "p1.jsonl").write_text("".join(json.dumps(r) + "\n" for r in runs))
    seeds = [1000, 1001, 1002]
    eps, rows, text = evaluate(
        ["expert", "privileged", "human"],
        ["nominal", "wind"],
        seeds,
        tmp_path / "out",
        workers=1,
        human_dir=human,
        weights_dir=tmp_path / "no_weights",
        overrides={"course.num_gates": 2, "time_limit_s": 8.0},
    )
    expert = [e for e in eps if e.variant == "expert"]
    assert sorted((e.condition, e.seed) for e in expert) == sorted(
        (c, s) for c in ("nominal", "wind") for s in seeds
    )
    for c in ("nominal", "wind"):
        mine = [e for e in expert if e.condition == c]
        s = rows[("expert", c)]
        assert s.episodes == 3
        assert s.gate_success_rate == sum(e.gates_passed for e in mine) / sum(
            e.gate_count for e in mine
        )
        assert s.crash_rate == sum(e.outcome == "crash" for e in mine) / 3
        assert s.gate_success_ci[0] <= s.gate_success_rate <= s.gate_success_ci[1]
    assert rows[("privileged", "nominal")] == "not trained"
    assert rows[("human", "wind")] == "not measured"
    h = rows[("human", "nominal")]
    assert (h.episodes, h.gate_success_rate, h.hit_rate, h.crash_rate) == (2, 0.7, 0.5, 0.5)
    assert "x0.5 speed" in h.source
    # the files hold the same numbers
    with open(tmp_path / "out" / "episodes.csv") as f:
        assert len(list(csv.DictReader(f))) == len(eps) == 6 + 2
    with open(tmp_path / "out" / "summary.csv") as f:
        summary = {(r["variant"], r["condition"]): r for r in csv.DictReader(f)}
    assert float(summary[("expert", "wind")]["gate_success_rate"]) == pytest.approx(
        rows[("expert", "wind")].gate_success_rate, abs=1e-4
    )
    assert "not trained" in text and "not measured" in text
    assert (tmp_path / "out" / "bars.png").stat().st_size > 1000
    assert (tmp_path / "out" / "trajectories.png").stat().st_size > 1000
    small = {"course.num_gates": 2, "time_limit_s": 8.0}
    again = evaluate(["expert"], ["wind"], seeds, tmp_path / "b", workers=1, overrides=small)
    assert [e.gates_passed for e in again[0]] == [
        e.gates_passed for e in expert if e.condition == "wind"
    ], "seeded episodes repeat"


def test_bad_inputs_are_named(tmp_path):
    with pytest.raises(EvaluationError, match="unknown variants"):
        evaluate(["nope"], ["nominal"], [0], tmp_path)
    with pytest.raises(EvaluationError, match="unknown conditions"):
        evaluate(["expert"], ["fog"], [0], tmp_path)
    (tmp_path / "bad.jsonl").write_text('{"pilot": "x"}\n')
    with pytest.raises(EvaluationError, match=r"bad.jsonl:1: missing keys"):
        read_human_runs(tmp_path, 5)
    assert main(["--episodes", "0"]) == 2


def _ep(variant, seed, gates, hits=0, outcome=None, time_s=10.0, condition="nominal"):
    outcome = outcome or ("success" if gates == 5 else "crash")
    return Episode(variant, condition, seed, outcome, gates, 5, hits, time_s)


def test_paired_differences_are_per_seed_with_bootstrap_cis_and_fair_times():
    va = [(1, 5, 0, 12.0), (2, 5, 1, 11.0), (3, 2, 0, 9.0), (4, 5, 0, 13.0), (5, 0, 1, 3.0)]
    vb = [(1, 5, 0, 10.0), (2, 3, 1, 9.0), (3, 2, 1, 9.0), (4, 5, 0, 12.0), (9, 5, 0, 1.0)]
    a = [_ep("vision", s, g, h, time_s=t) for s, g, h, t in va]
    b = [_ep("b2", s, g, h, time_s=t) for s, g, h, t in vb]
    p = paired(a, b, "vision", "b2", "nominal")
    assert p.seeds == 4, "only the seeds both flew"
    assert p.gate_diff == pytest.approx((0 + 0.4 + 0 + 0) / 4)
    assert p.hit_diff == pytest.approx(-0.25)
    assert p.gate_ci[0] <= p.gate_diff <= p.gate_ci[1]
    assert p == paired(a, b, "vision", "b2", "nominal"), "deterministic"
    # course time only over seeds both completed (1 and 4): +2 and +1 s
    assert (p.both_completed, p.course_time_diff_s) == (2, pytest.approx(1.5))
    assert p.course_time_ci_s is None, "no CI from fewer than 5 pairs"
    rows = paired_rows(a + b, [("vision", "b2"), ("vision", "b1")], ["nominal", "wind"])
    assert [(r.a, r.b, r.condition) for r in rows] == [("vision", "b2", "nominal")]


def test_the_oracle_yaw_is_flown_only_as_its_named_ablation(tmp_path):
    with pytest.raises(EvaluationError, match=r"control.yaw_mode"):
        evaluate(
            ["expert"], ["nominal"], [0], tmp_path, overrides={"control.yaw_mode": "face_gate"}
        )
    with pytest.raises(EvaluationError, match=r"the one named ablation is 'oracle_yaw'"):
        evaluate(["expert"], ["nominal"], [0], tmp_path, ablation="peek")
    small = {"course.num_gates": 2, "time_limit_s": 6.0}
    ref_dir = tmp_path / "ref"
    ref, _, _ = evaluate(["expert"], ["nominal"], [3, 4], ref_dir, workers=1, overrides=small,
                         plots=False)  # fmt: skip
    eps, _, text = evaluate(["expert"], ["nominal"], [3, 4], tmp_path / "abl", workers=1,
                            overrides=small, plots=False, ablation="oracle_yaw",
                            reference=ref_dir)  # fmt: skip
    cfg = json.loads((tmp_path / "abl" / "eval.json").read_text())["config"]
    assert cfg["ablation"] == "oracle_yaw"
    assert cfg["overrides"]["control.yaw_mode"] == "face_gate"
    with open(tmp_path / "abl" / "paired.csv") as f:
        (row,) = list(csv.DictReader(f))
    assert (row["a"], row["b"], row["seeds"]) == ("expert (oracle_yaw)", "expert", "2")
    want = sum(x.gates_passed - y.gates_passed for x, y in zip(eps, ref, strict=True)) / 10
    assert float(row["gate_success_diff"]) == pytest.approx(want)
    assert "`expert (oracle_yaw)` - `expert`" in text


def test_two_earlier_outputs_are_paired_without_flying(tmp_path):
    """--episodes-from: the oracle's worth as trained agents against retrained
    ones (issue 22 item 5) pairs two recorded outputs; a missing or repeated
    episode is an error, and nothing is flown to fill it."""
    small = {"course.num_gates": 2, "time_limit_s": 6.0}
    a_dir, b_dir = tmp_path / "a", tmp_path / "b"
    a, _, _ = evaluate(["expert"], ["nominal"], [3, 4], a_dir, workers=1, overrides=small,
                       plots=False, ablation="oracle_yaw")  # fmt: skip
    b, _, _ = evaluate(["expert"], ["nominal"], [3, 4], b_dir, workers=1, overrides=small,
                       plots=False)  # fmt: skip
    eps, _, text = evaluate(["expert"], ["nominal"], [3, 4], tmp_path / "ab", plots=False,
                            episodes_from=a_dir, reference=b_dir,
                            label="trained with face_gate")  # fmt: skip
    assert [(e.seed, e.gates_passed, e.hits) for e in eps] == [
        (e.seed, e.gates_passed, e.hits) for e in a
    ]
    cfg = json.loads((tmp_path / "ab" / "eval.json").read_text())["config"]
    assert (cfg["episodes_from"], cfg["reference"]) == (str(a_dir), str(b_dir))
    with open(tmp_path / "ab" / "paired.csv") as f:
        (row,) = list(csv.DictReader(f))
    assert (row["a"], row["b"]) == ("expert (trained with face_gate)", "expert")
    want = sum(x.gates_passed - y.gates_passed for x, y in zip(a, b, strict=True)) / 10
    assert float(row["gate_success_diff"]) == pytest.approx(want)
    assert "each row trained with face_gate minus the same agent in" in text
    with pytest.raises(
        EvaluationError, match=r"lacks 1 of expert's episodes \(first: nominal, seed 5\)"
    ):
        evaluate(["expert"], ["nominal"], [3, 4, 5], tmp_path / "x", plots=False,
                 episodes_from=a_dir)  # fmt: skip
    rows = (a_dir / "episodes.csv").read_text().splitlines()
    (a_dir / "episodes.csv").write_text("\n".join([*rows, rows[-1]]) + "\n")
    with pytest.raises(EvaluationError, match="repeats expert's episodes"):
        evaluate(["expert"], ["nominal"], [3, 4], tmp_path / "x", plots=False,
                 episodes_from=a_dir)  # fmt: skip
    assert not (tmp_path / "x").exists(), "nothing written on an error"


def test_a_learned_agent_is_flown_by_the_rust_evaluator_and_counted_the_same_way(tmp_path):
    import shutil
    from pathlib import Path

    root = Path(__file__).resolve().parents[2]
    weights = tmp_path / "weights"
    reduced = root / "models" / "shipped" / "reduced"
    shutil.copytree(reduced / "privileged", weights / "privileged")
    small = {"course.num_gates": 1, "projectiles.enabled": False, "time_limit_s": 8.0}
    eps, rows, text = evaluate(
        ["privileged", "b1"],
        ["nominal"],
        [1000, 1001],
        tmp_path / "out",
        workers=2,
        weights_dir=weights,
        overrides=small,
        plots=False,
    )
    assert [(e.variant, e.seed) for e in eps] == [("privileged", 1000), ("privileged", 1001)]
    s = rows[("privileged", "nominal")]
    assert s.gate_success_rate == sum(e.gates_passed for e in eps) / 2
    assert "nodes' logic" in s.source
    assert rows[("b1", "nominal")] == "not trained"


def test_predicted_vs_true_tracks_are_plotted_and_their_errors_recomputed(tmp_path, monkeypatch):
    """The vision-only agent's dynamics module, decoded to metres: the summary's
    errors are the CSV's, and the probe (fitted on other episodes) is accurate
    on the true tokens, so the plotted prediction error is the module's. A
    refusal names its reason even when RUST_BACKTRACE makes anyhow append a
    long stack backtrace."""
    import math
    import statistics
    from pathlib import Path

    from visdyn_bridge.evaluation import run_tracks

    root = Path(__file__).resolve().parents[2]
    small = {"course.num_gates": 1, "projectiles.enabled": False, "time_limit_s": 8.0}
    agent = root / "models" / "shipped" / "reduced" / "rma"
    summary = run_tracks("vision", agent, 1000, small, tmp_path, probe_episodes=3)
    assert (tmp_path / "tracks_vision.png").stat().st_size > 10_000
    rows = list(csv.DictReader((tmp_path / "tracks_vision" / "tracks.csv").open()))
    gate = [r for r in rows if r["kind"] == "gate"]
    assert len(gate) == summary["steps"] > 10
    err = statistics.fmean(
        math.dist([float(r[f"true_{a}"]) for a in "xyz"], [float(r[f"pred_{a}"]) for a in "xyz"])
        for r in gate
    )
    assert math.isclose(err, summary["predicted_error_m_gate"], rel_tol=1e-4)
    assert summary["probe_error_m_gate"] < 0.1 < summary["predicted_error_m_gate"] < 1.5
    assert min(summary["probe_r2_gate"]) > 0.8
    monkeypatch.setenv("RUST_BACKTRACE", "1")
    with pytest.raises(EvaluationError, match="no dynamics module") as refused:
        run_tracks("privileged", agent, 1000, small, tmp_path)
    assert "std::rt::lang_start" not in str(refused.value)


def test_reuse_takes_cached_flights_only_for_the_same_key(tmp_path, monkeypatch):
    """--reuse: a second run with the same weights, seeds, conditions and
    overrides takes the episodes from the cache (the expert is not flown
    again); other seeds or overrides fly anew."""
    import visdyn_bridge.evaluation as ev

    small = {"course.num_gates": 1, "projectiles.enabled": False, "time_limit_s": 4.0}
    out = tmp_path / "out"
    first, rows1, _ = ev.evaluate(["expert"], ["nominal"], [7, 8], out, workers=1,
                                  overrides=small, plots=False, reuse=True)  # fmt: skip
    flown = []
    real = ev.run_expert

    def counting(*a, **k):
        flown.append(a[1])
        return real(*a, **k)

    monkeypatch.setattr(ev, "run_expert", counting)
    again, rows2, _ = ev.evaluate(["expert"], ["nominal"], [7, 8], out, workers=1,
                                  overrides=small, plots=False, reuse=True)  # fmt: skip
    assert flown == [] and again == first
    assert rows2[("expert", "nominal")] == rows1[("expert", "nominal")]
    ev.evaluate(["expert"], ["nominal"], [7, 9], out, workers=1, overrides=small,
                plots=False, reuse=True)  # fmt: skip
    ev.evaluate(["expert"], ["nominal"], [7, 8], out, workers=1,
                overrides={**small, "time_limit_s": 3.0}, plots=False, reuse=True)  # fmt: skip
    assert flown == [[7, 9], [7, 8]]


def test_the_cache_key_covers_the_simulator_the_packages_and_the_flying_binary(
    tmp_path, monkeypatch
):
    """--reuse is keyed on everything that changes a flight, not on the weights
    only: every simulator source, the pinned packages, the agent's files and
    the train binary; changing any one of them changes the key."""
    import visdyn_bridge.evaluation as ev

    agent = tmp_path / "agent"
    agent.mkdir()
    (agent / "policy.json").write_text("{}")
    (agent / "policy.safetensors").write_bytes(b"w")
    fake_train = tmp_path / "train"
    fake_train.write_bytes(b"binary v1")
    monkeypatch.setattr(ev, "train_binary", lambda: fake_train)
    names = [n for n, _ in ev.flight_inputs(agent)]
    sim = Path(ev.__file__).resolve().parent / "sim"
    for f in sim.rglob("*.py"):  # and the assets
        assert f.relative_to(sim.parent).as_posix() in names, f
    for n in ("sim/world.py", "sim/expert.py", "sim/shm_worker.py", "sim/assets/cf2x.urdf",
              "requirements.lock",
              "agent/policy.json", "agent/policy.safetensors", "train"):  # fmt: skip
        assert n in names, n
    assert "train" not in [n for n, _ in ev.flight_inputs(None)]

    # Each input counts: a copy of the inputs, changed one file at a time.
    copies = []
    for i, (n, f) in enumerate(ev.flight_inputs(agent)):
        c = tmp_path / "copies" / f"{i}"
        c.parent.mkdir(exist_ok=True)
        c.write_bytes(f.read_bytes())
        copies.append((n, c))
    monkeypatch.setattr(ev, "flight_inputs", lambda a: copies)
    base = ev.fingerprint("vision", agent)
    assert ev.fingerprint("vision", agent) == base
    for n, c in copies:
        old = c.read_bytes()
        c.write_bytes(old + b"#")
        assert ev.fingerprint("vision", agent) != base, n
        c.write_bytes(old)
    assert ev.fingerprint("b1", agent) != base


def test_training_seeds_are_averaged_per_episode_and_their_spread_reported(tmp_path):
    # three training seeds of vision, three of b2, one b1; episode seeds 1-4
    # (b2_s3 did not fly seed 4: only the seeds every run flew count)
    gates = {
        "vision": [5, 5, 0, 5],
        "vision_s2": [5, 0, 0, 5],
        "vision_s3": [5, 5, 5, 0],
        "b2": [0, 0, 0, 5],
        "b2_s2": [5, 0, 0, 0],
        "b2_s3": [0, 0, 5],
        "b1": [0, 5, 0, 0],
    }
    eps = [_ep(v, s + 1, g) for v, gs in gates.items() for s, g in enumerate(gs)]
    one = paired_groups(
        [[e for e in eps if e.variant == "vision"]],
        [[e for e in eps if e.variant == "b1"]],
        "vision",
        "b1",
        "nominal",
    )
    assert one == paired(
        [e for e in eps if e.variant == "vision"],
        [e for e in eps if e.variant == "b1"],
        "vision",
        "b1",
        "nominal",
    )
    rows = family_paired_rows(eps, ["nominal"])
    by = {(p.a, p.b): p for p in rows}
    assert set(by) == {("vision*", "b1"), ("vision*", "b2*")}, "only agents that flew"
    p = by[("vision*", "b2*")]
    assert p.seeds == 3
    # per episode seed: vision mean of fractions minus b2's
    want = [(1 - 1 / 3), (2 / 3 - 0), (1 / 3 - 1 / 3)]
    assert p.gate_diff == pytest.approx(sum(want) / 3)
    assert p.gate_ci[0] <= p.gate_diff <= p.gate_ci[1]
    assert by[("vision*", "b1")].seeds == 4
    assert by[("vision*", "b1")].both_completed == 0, "course time only where every run completed"
    summaries = {(v, "nominal"): summarize(v, "nominal", [e for e in eps if e.variant == v])
                 for v in gates}  # fmt: skip
    (spread_v, spread_b) = seed_spreads(summaries, ["nominal"])
    assert spread_v.seeds == ["vision", "vision_s2", "vision_s3"]
    assert spread_v.gate_success == [0.75, 0.5, 0.75]
    assert spread_v.gate_mean() == pytest.approx(2 / 3)
    assert spread_b.gate_success == pytest.approx([0.25, 0.25, 1 / 3])
    del summaries[("b2_s3", "nominal")]
    assert [s.variant for s in seed_spreads(summaries, ["nominal"])] == ["vision"]
    # the harness's outputs: summary.csv keeps its columns, one row per seed
    text = write_outputs(tmp_path, eps, summaries, list(gates), ["nominal"],
                         {"seeds": [1, 4]}, plots=False)  # fmt: skip
    assert "`vision*` - `b2*`" in text
    assert "Training seeds" in text and "vision-only, training seed 2" in text
    with open(tmp_path / "summary.csv") as f:
        r = csv.DictReader(f)
        assert r.fieldnames[:4] == ["variant", "condition", "episodes", "gate_success_rate"]
        assert {x["variant"] for x in r} == set(gates) - {"b2_s3"}
    with open(tmp_path / "seeds.csv") as f:
        (row,) = list(csv.DictReader(f))
    assert row["variant"] == "vision" and row["gate_success_rates"] == "0.7500 0.5000 0.7500"
