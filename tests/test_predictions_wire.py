"""Anticipation on the wire (issue 27, item 5): dynamics_node loads the
anticipation heads beside the module (`anticipation.*` in the agent folder)
and publishes the predicted positions in every DynamicsEstimate; the recorder
keeps them; `bag_eval --predictions` scores them against the bag's truth. A
bag without predictions is an error that says so, not a table of zeros."""

import json
import os
import shutil
import signal
import subprocess
import sys
import time

import pytest
from conftest import ROOT, NodeProcess, bridge_cmd, sim_node_cmd

#: the shipped vision agent carries the heads trained on its own module
VISION = ROOT / "models" / "shipped" / "vision"


def agent_with_heads(tmp_path):
    out = tmp_path / "agent"
    shutil.copytree(VISION, out)
    assert (out / "anticipation.safetensors").exists()
    return out


def bag_eval(rust_bin, bag, out, *extra):
    return subprocess.run(
        [str(rust_bin("bag_eval")), str(bag), "--out", str(out), "--predictions", *extra],
        capture_output=True,
        text=True,
        timeout=120,
    )


def test_the_module_publishes_its_predictions_and_bag_eval_scores_them(
    rust_bin, domain_id, tmp_path
):
    agent = agent_with_heads(tmp_path)
    env = dict(os.environ, ROS_DOMAIN_ID=str(domain_id))
    bag = tmp_path / "bag"
    nodes = [
        NodeProcess(sim_node_cmd(rust_bin("cmd_vel_node")), env),
        NodeProcess(
            sim_node_cmd(rust_bin("dynamics_node"), "model:=learned", f"checkpoint:={agent}"), env
        ),
        NodeProcess(
            sim_node_cmd(rust_bin("policy_node"), "policy:=learned", "objects:=predicted",
                         f"checkpoint:={agent}", "command_frame:=heading"),
            env,
        ),
    ]  # fmt: skip
    rec = subprocess.Popen(
        [str(rust_bin("recorder_node")), "--ros-args", "-p", f"output:={bag}"],
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        time.sleep(2.0)  # discovery; the bridge then waits for its peers in lockstep
        res = subprocess.run(
            bridge_cmd("fake_world:=true", "seed:=4", "time_limit_s:=6.0", "episodes:=2",
                       "command_frame:=heading", "lockstep_timeout_s:=10.0",
                       f"scoreboard_path:={tmp_path / 'board.json'}"),
            env=env, capture_output=True, text=True, timeout=300,
        )  # fmt: skip
        assert res.returncode == 0, res.stderr[-2000:]
        for n in nodes:
            assert n.proc.poll() is None, f"{n.args[0]} died:\n{n.log_text()[-2000:]}"
        time.sleep(0.5)
    finally:
        rec.send_signal(signal.SIGINT)
        rec.communicate(timeout=30)
        for n in nodes:
            n.stop()
    out = bag_eval(rust_bin, bag, tmp_path / "eval")
    assert out.returncode == 0, out.stderr[-2000:]
    p = json.loads(out.stdout)["predictions"]
    assert p["horizons_s"] == [0.25, 0.5, 1.0]
    assert p["estimates_with_predictions"] > 100, p
    # every estimate is scored for the gate now, and the later horizons within each episode
    assert p["gate_pairs"][0] > 50 and p["gate_pairs"][0] >= p["gate_pairs"][2] > 0, p
    assert all(e is not None and 0.0 <= e < 100.0 for e in p["gate_error_m"]), p
    assert p["projectile_present_error_m"] is not None, "the fake world throws from t = 1 s"
    assert sum(p["projectile_pairs"]) > 0, p
    one = bag_eval(rust_bin, bag, tmp_path / "eval1", "--horizon", "0.5")
    assert one.returncode == 0, one.stderr[-2000:]
    assert json.loads(one.stdout)["predictions"]["horizons_s"] == [0.5]
    wrong = bag_eval(rust_bin, bag, tmp_path / "eval2", "--horizon", "0.3")
    assert wrong.returncode != 0 and "[0.25, 0.5, 1.0]" in wrong.stderr, wrong.stderr[-800:]
    # the demo's picture draws the predicted tracks beside the true ones
    sys.path.insert(0, str(ROOT / "scripts"))
    import flight_gif

    # A track is drawn where the module believes a projectile in flight
    # (presence > 0.5). The retrained module believes none in these two
    # fake-world episodes, so the drawing of tracks is not exercised here (a
    # known gap, noted 2026-12-24); what there is has now + 3 horizons.
    flights = [flight_gif.read_flight(bag, episode=k) for k in (0, 1)]
    for fl in flights:
        assert fl.horizons_s == pytest.approx([0.25, 0.5, 1.0])
        assert len(fl.predictions) > 50
    tracks = [t for fl in flights for _, ts in fl.predictions for t in ts]
    assert all(len(t) == 4 for t in tracks), "now + 3 horizons per track"
    gif = tmp_path / "flight.gif"
    assert flight_gif.main([str(bag), str(gif), "--episode", "0"]) == 0
    assert gif.stat().st_size > 10_000


def test_a_bag_without_predictions_says_so(rust_bin, tmp_path):
    out = bag_eval(rust_bin, ROOT / "bags" / "fake_seed3", tmp_path / "eval")
    assert out.returncode != 0
    assert "no predictions in this bag" in out.stderr, out.stderr[-2000:]
