"""Direct evaluation (`train evaluate`: the nodes' own logic on the simulator's
arrays) flies a learned agent exactly as the lockstep ROS 2 graph does: the
committed reduced-task policy, the same seeds, both ways; every episode ends
at the same step with the same outcome. This is what lets the evaluation
harness report learned variants without the graph's transport."""

import json
import os
import subprocess
import time

from conftest import ROOT, NodeProcess, bridge_cmd, rust_bin_dir, sim_node_cmd

AGENT = ROOT / "train" / "results" / "reduced"
SIM = {"course": {"num_gates": 1}, "projectiles": {"enabled": False}, "time_limit_s": 8.0}
SEEDS = (100, 101, 102)


def test_direct_evaluation_matches_the_graph_episode_for_episode(rust_bin, domain_id, tmp_path):
    env = dict(os.environ, ROS_DOMAIN_ID=str(domain_id))
    nodes = [
        NodeProcess(sim_node_cmd(rust_bin("cmd_vel_node")), env),
        NodeProcess(
            sim_node_cmd(
                rust_bin("policy_node"),
                "policy:=learned",
                "objects:=privileged",
                f"checkpoint:={AGENT}",
            ),
            env,
        ),
    ]
    board = tmp_path / "board.json"
    try:
        time.sleep(1.0)
        res = subprocess.run(
            bridge_cmd(
                f"seed:={SEEDS[0]}",
                f"episodes:={len(SEEDS)}",
                "gates:=1",
                "projectiles:=false",
                "time_limit_s:=8.0",
                "lockstep_timeout_s:=6.0",
                f"scoreboard_path:={board}",
            ),
            env=env,
            capture_output=True,
            text=True,
            timeout=180,
        )
        assert res.returncode == 0, res.stderr[-2000:]
    finally:
        for n in nodes:
            n.stop()
    graph = json.loads(board.read_text())
    assert all(r["lockstep_timeouts"] == 0 for r in graph)
    out = tmp_path / "direct.jsonl"
    train = rust_bin_dir() / "train"
    res = subprocess.run(
        [
            str(train),
            "evaluate",
            "--agent",
            str(AGENT),
            "--variant",
            "privileged",
            "--episodes",
            str(len(SEEDS)),
            "--seed0",
            str(SEEDS[0]),
            "--sim",
            json.dumps(SIM),
            "--out",
            str(out),
        ],
        env=env,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert res.returncode == 0, res.stderr[-2000:]
    direct = [json.loads(line) for line in out.read_text().splitlines()]
    got = [(d["seed"], d["outcome"], d["gates_passed"], round(d["time_s"], 6)) for d in direct]
    want = [(g["seed"], g["outcome"], g["gates_passed"], round(g["time_s"], 6)) for g in graph]
    assert got == want
    assert all(d["outcome"] == "success" for d in direct), "the reduced-task policy flies"
