"""Direct evaluation (`train evaluate`: the nodes' own logic on the simulator's
arrays) flies a learned agent exactly as the lockstep ROS 2 graph does, both
ways on the same seeds; every episode ends at the same step with the same
outcome. This is what lets the evaluation harness report learned variants
without the graph's transport. Two agents: the shipped reduced-task policy
(world frame), and the shipped full-task privileged policy (heading frame:
the graph rotates the message rows by the yaw and the bridge flies /cmd_vel
in the heading frame, the direct path takes the simulator's rows)."""

import json
import os
import subprocess
import time

import pytest
from conftest import ROOT, NodeProcess, bridge_cmd, rust_bin_dir, sim_node_cmd

REDUCED = ROOT / "models" / "shipped" / "reduced" / "privileged"
HEADING = ROOT / "models" / "shipped" / "privileged"

CASES = {
    "reduced-world": (
        REDUCED,
        {"course": {"num_gates": 1}, "projectiles": {"enabled": False}, "time_limit_s": 8.0},
        ("gates:=1", "projectiles:=false", "time_limit_s:=8.0", "command_frame:=world"),
        (100, 101, 102),
    ),
    # the full task: 5 gates, projectiles, 20 s
    "full-heading": (HEADING, {}, ("command_frame:=heading",), (1000, 1001)),
}


def fly_graph(rust_bin, env, agent, launch, seeds, board):
    nodes = [
        NodeProcess(sim_node_cmd(rust_bin("cmd_vel_node")), env),
        NodeProcess(
            sim_node_cmd(
                rust_bin("policy_node"),
                "policy:=learned",
                "objects:=privileged",
                f"checkpoint:={agent}",
                *[a for a in launch if a.startswith("command_frame")],
            ),
            env,
        ),
    ]
    try:
        time.sleep(1.0)
        res = subprocess.run(
            bridge_cmd(
                f"seed:={seeds[0]}",
                f"episodes:={len(seeds)}",
                *launch,
                "lockstep_timeout_s:=6.0",
                f"scoreboard_path:={board}",
            ),
            env=env,
            capture_output=True,
            text=True,
            timeout=240,
        )
        assert res.returncode == 0, res.stderr[-2000:] + nodes[1].log_text()[-2000:]
    finally:
        for n in nodes:
            n.stop()
    return json.loads(board.read_text())


@pytest.mark.parametrize("case", sorted(CASES))
def test_direct_evaluation_matches_the_graph_episode_for_episode(
    case, rust_bin, domain_id, tmp_path
):
    agent, sim, launch, seeds = CASES[case]
    env = dict(os.environ, ROS_DOMAIN_ID=str(domain_id))
    graph = fly_graph(rust_bin, env, agent, launch, seeds, tmp_path / "board.json")
    assert all(r["lockstep_timeouts"] == 0 for r in graph)
    out = tmp_path / "direct.jsonl"
    res = subprocess.run(
        [
            str(rust_bin_dir() / "train"),
            "evaluate",
            "--agent",
            str(agent),
            "--variant",
            "privileged",
            "--episodes",
            str(len(seeds)),
            "--seed0",
            str(seeds[0]),
            "--sim",
            json.dumps(sim),
            "--out",
            str(out),
        ],
        env=env,
        capture_output=True,
        text=True,
        timeout=180,
    )
    assert res.returncode == 0, res.stderr[-2000:]
    direct = [json.loads(line) for line in out.read_text().splitlines()]
    got = [(d["seed"], d["outcome"], d["gates_passed"], round(d["time_s"], 6)) for d in direct]
    want = [(g["seed"], g["outcome"], g["gates_passed"], round(g["time_s"], 6)) for g in graph]
    assert got == want
    assert sum(d["gates_passed"] for d in direct) >= len(seeds), "the policies fly"
    if case == "reduced-world":
        assert all(d["outcome"] == "success" for d in direct), "the reduced-task policy flies"


def test_a_policy_in_another_frame_than_the_drone_is_refused_at_start(rust_bin, domain_id):
    env = dict(os.environ, ROS_DOMAIN_ID=str(domain_id))
    res = subprocess.run(
        sim_node_cmd(
            rust_bin("policy_node"),
            "policy:=learned",
            "objects:=privileged",
            f"checkpoint:={HEADING}",
            "command_frame:=world",
        ),
        env=env,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert res.returncode != 0
    assert "command_frame" in res.stderr and "heading" in res.stderr, res.stderr[-1000:]


def test_the_bridge_refuses_an_unknown_command_frame(domain_id):
    env = dict(os.environ, ROS_DOMAIN_ID=str(domain_id))
    res = subprocess.run(
        bridge_cmd("command_frame:=body"), env=env, capture_output=True, text=True, timeout=60
    )
    assert res.returncode != 0
    assert "parameter command_frame" in res.stderr and "'body'" in res.stderr, res.stderr[-1000:]
