"""scripts/retrain.py: the recipe that rebuilds every shipped agent. Its steps
come in an order that runs what each needs first, its configs are the product
configs with only the run's name, seed and inputs replaced, a step is done only
at its last checkpoint, and nothing is shipped while any shipped step is
unfinished."""

from __future__ import annotations

import importlib.util
import json
import sys
import tomllib

import pytest
from conftest import ROOT

spec = importlib.util.spec_from_file_location("retrain", ROOT / "scripts" / "retrain.py")
retrain = importlib.util.module_from_spec(spec)
sys.modules["retrain"] = retrain
spec.loader.exec_module(retrain)

from visdyn_bridge.evaluation import LEARNED  # noqa: E402


def test_every_evaluated_agent_is_rebuilt_and_the_seeded_ones_three_times():
    steps = retrain.steps()
    # every learned row of the table, each training seed included
    shipped = [st.ship[0] for st in steps.values() if st.ship]
    full = [d for d in shipped if not d.startswith("reduced/")]
    assert sorted(full) == sorted(LEARNED)
    # the reduced task's agents too (models/shipped/reduced)
    assert sorted(set(shipped) - set(full)) == ["reduced/privileged", "reduced/rma"]
    for family in ("vision_s", "b2_s", "tolerant_s"):
        seeds = sorted(st.seed for n, st in steps.items() if n.startswith(family))
        assert seeds == [1, 2, 3], family


def test_the_order_runs_what_a_step_needs_before_it():
    steps = retrain.steps()
    todo = retrain.order(steps, list(steps))
    assert len(todo) == len(steps)
    pos = {st.name: i for i, st in enumerate(todo)}
    for st in todo:
        for need in st.needs:
            assert pos[need] < pos[st.name], (need, st.name)
    # asking for one step brings exactly its ancestors
    names = [st.name for st in retrain.order(steps, ["vision_s2"])]
    assert names[-1] == "vision_s2"
    assert set(names) == {
        "privileged",
        "bags_privileged",
        "rma",
        "tolerant_s2",
        "bags_tolerant_s2",
        "vision_s2",
    }
    with pytest.raises(SystemExit, match="no step 'nope'"):
        retrain.order(steps, ["nope"])


def _fake_checkpoint(run, name, state: dict, config: dict):
    ck = run / "checkpoints" / name
    ck.mkdir(parents=True)
    (ck / "state.json").write_text(json.dumps(state))
    (run / "checkpoints" / "latest").write_text(name)
    import toml

    (run / "config.toml").write_text(toml.dumps(config))


def test_configs_are_the_product_configs_with_names_seeds_and_inputs_only(tmp_path):
    r = retrain.Runner(tmp_path, "retrain_")
    steps = retrain.steps()
    # the RMA module the vision agents start from: a finished run
    rma_cfg = tomllib.loads((retrain.CONFIGS / "phase2_vision_heading.toml").read_text())
    _fake_checkpoint(tmp_path / "retrain_rma", "iter-000030", {"round": 30}, rma_cfg)
    for st in steps.values():
        if st.kind not in ("phase1", "phase2"):
            continue
        path, cfg = r.config(st)
        assert path.parent == tmp_path / "retrain"
        product = tomllib.loads((retrain.CONFIGS / f"{st.config}.toml").read_text())
        assert cfg["run"]["name"] == f"retrain_{st.name}"
        assert cfg["run"]["seed"] == st.seed
        changed = {"run.name", "run.seed", *st.overrides}
        flat_got, flat_want = _flat(cfg), _flat(product)
        for key in set(flat_got) | set(flat_want):
            if key not in changed:
                assert flat_got.get(key) == flat_want.get(key), (st.name, key)
        # every input is the output of a step it needs, in this runs folder
        for key in st.overrides:
            values = flat_got[key] if isinstance(flat_got[key], list) else [flat_got[key]]
            for v in values:
                assert v.startswith(str(tmp_path)), (st.name, key, v)
                assert any(f"retrain_{n}" in v for n in st.needs), (st.name, key, v)
    vision = tomllib.loads(r.config(steps["vision_s2"])[0].read_text())
    assert vision["dynamics"]["init"] == str(
        tmp_path / "retrain_rma" / "checkpoints" / "iter-000030"
    )
    assert vision["policy"]["checkpoint"].endswith(
        "retrain_tolerant_s2/checkpoints/imitation-final"
    )


def _flat(d: dict, prefix: str = "") -> dict:
    out = {}
    for k, v in d.items():
        if isinstance(v, dict):
            out.update(_flat(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = v
    return out


def test_a_step_is_done_only_at_its_last_checkpoint_and_resumes_before(tmp_path):
    r = retrain.Runner(tmp_path, "retrain_")
    st = retrain.steps()["b1"]
    assert not r.done(st)
    _, cfg = r.config(st)
    last = r.target(st, cfg)
    assert last == 151  # 77,312 steps of 2 envs x 256
    run = tmp_path / "retrain_b1"
    _fake_checkpoint(run, "iter-000150", {"iteration": 150}, cfg)
    assert not r.done(st)
    assert r.command(st)[1:4] == ["phase1", "--resume", str(run)]
    (run / "checkpoints" / "latest").write_text("iter-000151")
    (run / "checkpoints" / "iter-000151").mkdir()
    (run / "checkpoints" / "iter-000151" / "state.json").write_text(json.dumps({"iteration": 151}))
    assert r.done(st)
    bags = retrain.steps()["bags_b3"]
    d = r.run_dir(bags)
    d.mkdir(parents=True)
    for c in retrain.CONDITIONS[:-1]:
        (d / f"{c}_seed{retrain.BAG_SEED}.scoreboard.json").write_text("{}")
    assert not r.done(bags)
    (d / f"scenery_seed{retrain.BAG_SEED}.scoreboard.json").write_text("{}")
    assert r.done(bags)


def test_nothing_is_shipped_while_a_shipped_step_is_unfinished(tmp_path, monkeypatch):
    calls = []
    monkeypatch.setattr(retrain.subprocess, "run", lambda *a, **k: calls.append(a))
    r = retrain.Runner(tmp_path, "retrain_")
    with pytest.raises(SystemExit, match="is not done, nothing shipped"):
        retrain.ship(r, retrain.steps(), None, tmp_path / "shipped")
    assert calls == []


def test_ship_copies_only_the_named_finished_agents(tmp_path):
    # a finished B1 run: its last checkpoint and the imitation-final it ships
    r = retrain.Runner(tmp_path / "runs", "retrain_")
    steps = retrain.steps()
    _, cfg = r.config(steps["b1"])
    run = tmp_path / "runs" / "retrain_b1"
    _fake_checkpoint(run, "iter-000151", {"iteration": 151}, cfg)
    ck = run / "checkpoints" / "imitation-final"
    ck.mkdir()
    (ck / "policy.safetensors").write_bytes(b"weights")
    (ck / "policy.json").write_text("{}")
    (ck / "provenance.json").write_text(json.dumps({"run": str(run), "seed": 1}))
    shipped = tmp_path / "shipped"
    # a step that ships nothing, and one whose extras (the heads) are not done
    with pytest.raises(SystemExit, match=r"\['bags_b3'\] ship nothing"):
        retrain.ship(r, steps, ["bags_b3"], shipped)
    with pytest.raises(SystemExit, match="vision_s1 is not done, nothing shipped"):
        retrain.ship(r, steps, ["b1", "vision_s1"], shipped)
    assert not shipped.exists()
    assert retrain.ship(r, steps, ["b1"], shipped) == ["b1"]
    assert (shipped / "b1" / "policy.safetensors").read_bytes() == b"weights"
    prov = json.loads((shipped / "b1" / "provenance.json").read_text())
    assert prov["seed"] == 1
    # the record names the runs folder as runs/, not where it lies on this machine
    assert prov["run"] == "runs/retrain_b1"
    assert prov["shipped"]["checkpoint_dir"] == "runs/retrain_b1/checkpoints/imitation-final"
    assert str(tmp_path) not in (shipped / "b1" / "phase1_config.toml").read_text()
    assert sorted(p.name for p in shipped.iterdir()) == ["b1"]
    # under the repository's runs/ the record names runs/..., not this machine's path
    assert r.shown(retrain.ROOT / "runs" / "no_such_run") == "runs/no_such_run"


def test_a_failed_step_stops_the_run_naming_its_log(tmp_path, monkeypatch):
    r = retrain.Runner(tmp_path, "retrain_")
    st = retrain.steps()["b1"]
    monkeypatch.setattr(r, "command", lambda s: ["false"])
    with pytest.raises(SystemExit, match=r"step b1 failed \(rc 1\).*b1\.log"):
        retrain.run(r, [st], 1, tmp_path / "logs")


def test_options_and_step_names_mix_on_the_command_line(tmp_path, capsys):
    assert retrain.main(["list", "--runs-dir", str(tmp_path), "b1", "--prefix", "x_"]) == 0
    out = capsys.readouterr().out.splitlines()
    assert len(out) == 1 and out[0].split()[:3] == ["b1", "phase1", "-"]
    assert str(tmp_path / "x_b1") in out[0]


def test_the_reduced_bags_fly_the_reduced_task_its_policy_was_trained_on(tmp_path):
    r = retrain.Runner(tmp_path, "retrain_")
    steps = retrain.steps()
    cmd = r.command(steps["bags_reduced"])
    assert cmd[-len(retrain.REDUCED_LAUNCH) :] == list(retrain.REDUCED_LAUNCH)
    assert cmd[5] == ",".join(retrain.CONDITIONS)
    launch = dict(a.split(":=") for a in retrain.REDUCED_LAUNCH)
    sim = tomllib.loads((retrain.CONFIGS / "phase1_reduced.toml").read_text())["sim"]
    assert int(launch["gates"]) == sim["course"]["num_gates"]
    assert (launch["projectiles"] == "true") == sim["projectiles"]["enabled"]
    assert float(launch["time_limit_s"]) == sim["time_limit_s"]
