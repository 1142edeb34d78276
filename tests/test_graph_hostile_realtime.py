"""The vision-only graph in real time under every attack at once (issue 23):
while it flies, a hostile participant floods /cmd_vel with NaN, 1e308 and
huge Twists, publishes a forged /clock, and sends junk CDR on every topic.
The nodes stay up, nothing outside the clamp reaches the physics, every
refusal is counted, and the logs stay short."""

import json
import math
import os
import subprocess
import time

from conftest import ROOT, NodeProcess, bridge_cmd, sim_node_cmd
from cyclonedds.domain import DomainParticipant
from test_graph_malformed import rogue_writer

from visdyn_bridge import dds, topics
from visdyn_bridge.msgs import builtin_interfaces, geometry_msgs, rosgraph_msgs
from visdyn_bridge.topics import SPEED_CAP_MPS

AGENT = ROOT / "models" / "shipped" / "vision"
#: what a person reading a node's log under attack may be asked to skim
MAX_LOG_LINES_PER_S = 10


def wait_matched(writers: dict, nodes: dict, timeout_s: float = 90.0) -> None:
    """Waits until each writer has at least its count of matched subscribers."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if all(dds.RosNode.matched_count(w) >= n for w, n in writers.values()):
            return
        for name, p in nodes.items():
            assert p.proc.poll() is None, f"{name} died while starting:\n{p.log_text()[-2000:]}"
        time.sleep(0.05)
    got = {k: dds.RosNode.matched_count(w) for k, (w, _) in writers.items()}
    raise AssertionError(f"the nodes never all subscribed within {timeout_s} s: {got}")


def test_the_vision_graph_in_real_time_survives_every_attack_at_once(rust_bin, domain_id, tmp_path):
    env = dict(os.environ, ROS_DOMAIN_ID=str(domain_id))
    nodes = {
        "cmd_vel_node": NodeProcess(sim_node_cmd(rust_bin("cmd_vel_node")), env),
        "dynamics_node": NodeProcess(
            sim_node_cmd(rust_bin("dynamics_node"), "model:=learned", f"checkpoint:={AGENT}"), env
        ),
        "policy_node": NodeProcess(
            sim_node_cmd(rust_bin("policy_node"), "policy:=learned", "objects:=predicted",
                         f"checkpoint:={AGENT}", "command_frame:=heading"),
            env,
        ),
    }  # fmt: skip
    board = tmp_path / "board.json"
    hostile = dds.RosNode("attacker", domain_id=domain_id)
    cmd = hostile.create_writer(topics.CMD_VEL)
    clock = hostile.create_writer(topics.CLOCK)
    sim_clock = hostile.create_reader(topics.CLOCK)
    rogue = DomainParticipant(domain_id)
    junk = [
        rogue_writer(rogue, spec)
        for spec in (topics.CMD_VEL, topics.VELOCITY_TARGET, topics.CAMERA_IMAGE,
                     topics.PROJECTILES, topics.TARGET_GATE, topics.EPISODE, topics.CLOCK,
                     topics.DYNAMICS, topics.ODOM)
    ]  # fmt: skip
    bad_twists = [
        geometry_msgs.Twist(linear=geometry_msgs.Vector3(x=v, y=v, z=v))
        for v in (math.nan, 1e308, -1e38, 1e6)
    ]
    forged = [
        rosgraph_msgs.Clock(clock=builtin_interfaces.Time(sec=s, nanosec=0)) for s in (0, 10_000)
    ]
    sent = 0
    try:
        # Attack only once every node listens: each subscribes after loading
        # its model, which under a loaded machine can take many seconds.
        # Images are read by the policy and the dynamics node, episodes by all.
        wait_matched({"camera image": (junk[2][0], 2), "episode": (junk[5][0], 3)}, nodes)
        bridge = subprocess.Popen(
            bridge_cmd("fake_world:=true", "mode:=realtime", "episodes:=2", "time_limit_s:=4.0",
                       "command_frame:=heading", f"scoreboard_path:={board}"),
            env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
        )  # fmt: skip
        deadline = time.monotonic() + 60
        while not sim_clock.take(N=1) and time.monotonic() < deadline:
            time.sleep(0.005)
        started = time.monotonic()
        while bridge.poll() is None and time.monotonic() < deadline:
            for m in bad_twists:
                cmd.write(m)
            for m in forged:
                clock.write(m)
            for writer, cls in junk:
                writer.write(cls(text="x" * 64))
            sent += 1
            time.sleep(0.01)
        attacked_s = time.monotonic() - started
        out, err = bridge.communicate(timeout=30)
        for name, p in nodes.items():
            assert p.proc.poll() is None, f"{name} died under attack:\n{p.log_text()[-2000:]}"
    finally:
        logs = {}
        for name, p in nodes.items():
            p.stop()
            logs[name] = p.log_text()
        hostile.close()
    assert bridge.returncode == 0, err[-2000:]
    assert sent > 100 and attacked_s > 4.0
    episodes = json.loads(board.read_text())
    assert len(episodes) == 2
    # nothing outside the clamp (or not finite) reached the physics
    for e in episodes:
        assert e["steps"] > 50
        for c in e["commands"]:
            assert all(math.isfinite(x) and abs(x) <= SPEED_CAP_MPS + 1e-9 for x in c), c
    # every refusal counted: the attacker's /cmd_vel by the bridge, the forged
    # clock and the junk by each node
    assert sum(e["foreign_commands"] for e in episodes) > 100, episodes[0]
    for name, text in logs.items():
        assert "dropped a message" in text, f"{name}:\n{text[-1500:]}"
        assert "/clock refused" in text, f"{name}:\n{text[-1500:]}"
        lines = len(text.splitlines())
        assert lines <= MAX_LOG_LINES_PER_S * (attacked_s + 10), (name, lines, text[-1500:])
    assert len(err.splitlines()) <= MAX_LOG_LINES_PER_S * (attacked_s + 10), err[-1500:]
