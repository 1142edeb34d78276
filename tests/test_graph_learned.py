"""The learned models in the flying graph: policy_node with a learned policy
(vision-only: on the dynamics module's estimates, or privileged) and
dynamics_node with a learned module, in lockstep with the fake world. The
weights are random (written by the PyTorch twins of the models, which also
proves the nodes load what PyTorch writes); what is tested is the plumbing:
every frame gets its estimate and its target, nothing times out, and the same
seed flies the same trajectory twice."""

import json
import os
import subprocess
import sys
import time

import pytest
from conftest import ROOT, NodeProcess, bridge_cmd, sim_node_cmd

sys.path.insert(0, str(ROOT / "models" / "parity"))


@pytest.fixture(scope="module")
def agent_dir(tmp_path_factory):
    import gen_parity as gp
    import torch

    out = tmp_path_factory.mktemp("agent")
    gen = torch.Generator().manual_seed(11)
    parts = [
        ("policy", "policy", gp.policy_config()),
        ("encoder", "patch_encoder", gp.patch_encoder_config()),
        ("dynamics", "dynamics", gp.dynamics_config()),
        ("dynamics_encoder", "patch_encoder", gp.patch_encoder_config()),
    ]
    for name, kind, config in parts:
        module = gp.build(kind, config)
        gp.randomize_(module, gen, scale=0.1)
        gp.save_checkpoint(out, name, kind, config, module)
    return out


def fly(rust_bin, domain_id, tmp_path, agent_dir, objects: str) -> list[dict]:
    env = dict(os.environ, ROS_DOMAIN_ID=str(domain_id))
    nodes = [NodeProcess(sim_node_cmd(rust_bin("cmd_vel_node")), env)]
    if objects == "predicted":
        nodes.append(
            NodeProcess(
                sim_node_cmd(
                    rust_bin("dynamics_node"), "model:=learned", f"checkpoint:={agent_dir}"
                ),
                env,
            )
        )
    nodes.append(
        NodeProcess(
            sim_node_cmd(
                rust_bin("policy_node"),
                "policy:=learned",
                f"objects:={objects}",
                f"checkpoint:={agent_dir}",
            ),
            env,
        )
    )
    runs = []
    try:
        time.sleep(1.0)
        for k in range(2):
            board = tmp_path / f"board_{objects}_{k}.json"
            res = subprocess.run(
                bridge_cmd(
                    "fake_world:=true",
                    "seed:=4",
                    "time_limit_s:=2.0",
                    "lockstep_timeout_s:=6.0",
                    f"scoreboard_path:={board}",
                ),
                env=env,
                capture_output=True,
                text=True,
                timeout=120,
            )
            assert res.returncode == 0, res.stderr[-2000:]
            for n in nodes:
                assert n.proc.poll() is None, f"{n.args[0]} died:\n{n.log_text()[-2000:]}"
            runs.append(json.loads(board.read_text())[0])
    finally:
        logs = {n.args[0]: n.log_text() for n in nodes}
        codes = [n.stop() for n in nodes]
    assert codes == [0] * len(nodes), logs
    return runs


@pytest.mark.parametrize("objects", ["predicted", "privileged"])
def test_a_learned_policy_flies_every_frame_in_lockstep_and_repeats_itself(
    rust_bin, domain_id, tmp_path, agent_dir, objects
):
    first, second = fly(rust_bin, domain_id, tmp_path, agent_dir, objects)
    for run in (first, second):
        assert run["lockstep_timeouts"] == 0, "every frame got its estimate and target in time"
    # random weights fly nowhere in particular: the episode ends by the world's rules
    # (timeout after 60 steps, or a crash), with one command per step
    assert first["outcome"] in ("timeout", "crash", "done"), first["outcome"]
    assert first["steps"] == len(first["commands"]) >= 10, first["steps"]
    assert any(abs(v) > 1e-3 for c in first["commands"] for v in c), "the policy commands"
    assert first["trajectory"] == second["trajectory"], "same seed, same flight"
    assert first["commands"] == second["commands"]
