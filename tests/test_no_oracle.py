"""No oracle in the loop (issue 22): nothing a vision-only pilot flies with
reads the course's or the projectiles' truth.

- The flight controller (`World`): the true gates are moved where the
  controller would see them, what the camera renders is kept; under every
  yaw rule but the oracle ablation the flight (poses, frames) is unchanged
  to the bit, and under "face_gate" it is not (the test can tell).
- The graph: a vision-only `policy_node`, a learned `dynamics_node`,
  `cmd_vel_node` and the human's teleop hold no DDS subscription to the
  privileged topics (`/visdyn/projectiles`, `/visdyn/target_gate`), so
  nothing published there can reach them; the privileged policy does
  subscribe (the check can tell). In-process, a model that does not declare
  the truth is never handed it (`policy.rs` / `dynamics.rs` unit tests), and
  `train evaluate` hands the rows only to the privileged variant
  (`train/src/rollout.rs`)."""

import dataclasses
import os
import time

import numpy as np
import pytest
from conftest import ROOT, NodeProcess, sim_node_cmd, teleop_cmd
from cyclonedds.builtin import BuiltinDataReader, BuiltinTopicDcpsSubscription

from visdyn_bridge import dds, topics
from visdyn_bridge.sim import SimConfig, World, with_overrides
from visdyn_bridge.sim.config import ORACLE_YAW_OVERRIDES

SHIPPED = ROOT / "models" / "shipped"


def fly_open_loop(overrides: dict, move_gates: bool, steps: int = 45):
    """A fixed command sequence (no pilot: nothing reads anything), with the
    true gates optionally moved after the course was built and rendered."""
    cfg = with_overrides(
        SimConfig(),
        {"camera.width": 32, "camera.height": 32, "control.command_frame": "heading", **overrides},
    )
    with World(cfg) as w:
        w.reset(7)
        if move_gates:
            # the truth the controller could read; the gate bodies (what the
            # camera sees) stay where they were built
            w.gates = [
                dataclasses.replace(g, centre=(g.centre[0] - 2.0, g.centre[1] + 3.0, g.centre[2]))
                for g in w.gates
            ]
        poses, frames = [], []
        for k in range(steps):
            a = (2.0, 1.5 * np.sin(k / 6.0), 0.3 * np.cos(k / 9.0))
            r = w.step(a)
            poses.append((*w.pos, w.yaw))
            frames.append(r.observation.image.copy())
            if r.terminated or r.truncated:
                break
    return np.array(poses), np.stack(frames)


@pytest.mark.parametrize("mode", ["command", "velocity", "fixed"])
def test_the_controller_flies_the_same_when_the_true_gates_move(mode):
    poses, frames = fly_open_loop({"control.yaw_mode": mode}, move_gates=False)
    moved_poses, moved_frames = fly_open_loop({"control.yaw_mode": mode}, move_gates=True)
    assert poses.shape == moved_poses.shape and len(poses) > 30
    assert np.array_equal(poses, moved_poses), f"yaw rule {mode} reads the gates"
    assert np.array_equal(frames, moved_frames)
    if mode != "fixed":
        assert np.ptp(poses[:, 3]) > 0.2, "the yaw followed the commands"


def test_the_oracle_ablation_is_seen_by_the_same_check():
    poses, _ = fly_open_loop(ORACLE_YAW_OVERRIDES, move_gates=False)
    moved, _ = fly_open_loop(ORACLE_YAW_OVERRIDES, move_gates=True)
    assert not np.array_equal(poses[:, 3], moved[:, 3]), "face_gate must read the gates"


def test_the_oracle_yaw_is_refused_outside_its_named_ablation():
    with pytest.raises(ValueError, match=r"control.yaw_mode.*oracle_yaw"):
        with_overrides(SimConfig(), {"control.yaw_mode": "face_gate"})
    with pytest.raises(ValueError, match=r"control.yaw_mode"):
        with_overrides(SimConfig(), {"control.ablation": "oracle_yaw"})
    with pytest.raises(ValueError, match=r"control.ablation"):
        with_overrides(SimConfig(), {"control.ablation": "peek"})
    assert SimConfig().control.yaw_mode == "command"


def subscribed_topics(domain_id: int, procs: list[NodeProcess], want: set[str]) -> set[str]:
    """Every topic some participant of the domain (but ours) subscribes to,
    once `want` (ROS node names) are all up and their readers announced."""
    node = dds.RosNode("oracle_inspector", domain_id=domain_id)
    subs = BuiltinDataReader(node.participant, BuiltinTopicDcpsSubscription)
    ours = node.participant.guid
    seen: set[str] = set()
    nodes: set[str] = set()
    try:
        deadline = time.monotonic() + 30
        settled = None
        while time.monotonic() < deadline:
            for s in subs.take(N=500):
                if s.participant_key != ours:
                    seen.add(s.topic_name)
            nodes |= node.discovered_nodes()
            for p in procs:
                assert p.proc.poll() is None, p.log_text()
            if want <= nodes and settled is None:
                settled = time.monotonic() + 2.0  # their readers are announced after the node
            if settled is not None and time.monotonic() > settled:
                break
            time.sleep(0.1)
    finally:
        node.close()
    assert want <= nodes, nodes
    return seen


PRIVILEGED = {"rt" + topics.PROJECTILES.name, "rt" + topics.TARGET_GATE.name}


def test_the_vision_graph_and_the_teleop_do_not_subscribe_to_the_truth(
    rust_bin, domain_id, tmp_path
):
    env = dict(
        os.environ, ROS_DOMAIN_ID=str(domain_id), SDL_VIDEODRIVER="dummy", SDL_AUDIODRIVER="dummy"
    )
    script = tmp_path / "pilot.json"
    script.write_text('[{"until_s": 5.0, "keys": ["w"]}]')
    agent = SHIPPED / "vision"
    procs = [
        NodeProcess(sim_node_cmd(rust_bin("cmd_vel_node")), env),
        NodeProcess(
            sim_node_cmd(rust_bin("dynamics_node"), "model:=learned", f"checkpoint:={agent}"),
            env,
        ),
        NodeProcess(
            sim_node_cmd(
                rust_bin("policy_node"),
                "policy:=learned",
                "objects:=predicted",
                f"checkpoint:={agent}",
                "command_frame:=heading",
            ),
            env,
        ),
        NodeProcess(
            teleop_cmd(
                "input:=script",
                f"script_path:={script}",
                f"run_log_path:={tmp_path / 'human.jsonl'}",
            ),
            env,
        ),
    ]
    try:
        seen = subscribed_topics(
            domain_id, procs, {"/cmd_vel_node", "/dynamics_node", "/policy_node", "/teleop"}
        )
    finally:
        for p in procs:
            p.stop()
    assert "rt" + topics.CAMERA_IMAGE.name in seen, seen  # the check sees their readers
    assert not seen & PRIVILEGED, sorted(seen)


def test_the_privileged_policy_does_subscribe_to_the_truth(rust_bin, domain_id):
    env = dict(os.environ, ROS_DOMAIN_ID=str(domain_id))
    p = NodeProcess(
        sim_node_cmd(
            rust_bin("policy_node"),
            "policy:=learned",
            "objects:=privileged",
            f"checkpoint:={SHIPPED / 'privileged'}",
            "command_frame:=heading",
        ),
        env,
    )
    try:
        seen = subscribed_topics(domain_id, [p], {"/policy_node"})
    finally:
        p.stop()
    assert PRIVILEGED <= seen, sorted(seen)
