"""The bridge under hostile commands and stops (issue 23, items 3 and 5, in
part): a /cmd_vel that is finite as float64 but not as the float32 the physics
takes (1e308) is refused and counted like NaN, and never reaches the world;
Ctrl-C or SIGTERM mid-run keeps the scoreboard of the finished episodes."""

import json
import math
import os
import signal
import subprocess
import time

from conftest import NodeProcess, bridge_cmd, sim_node_cmd

from visdyn_bridge import dds, topics
from visdyn_bridge.msgs import builtin_interfaces, geometry_msgs, rosgraph_msgs
from visdyn_bridge.topics import SPEED_CAP_MPS

FAKE_REALTIME = ("fake_world:=true", "mode:=realtime")


def test_commands_not_finite_as_float32_are_refused_counted_and_never_flown(domain_id, tmp_path):
    env = dict(os.environ, ROS_DOMAIN_ID=str(domain_id))
    board = tmp_path / "board.json"
    hostile = dds.RosNode("hostile_cmd_vel", domain_id=domain_id)
    pub = hostile.create_writer(topics.CMD_VEL)
    bridge = subprocess.Popen(
        bridge_cmd(*FAKE_REALTIME, "time_limit_s:=3.0", "episodes:=1",
                   f"scoreboard_path:={board}"),
        env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    sent_bad = 0
    try:
        deadline = time.monotonic() + 30
        while bridge.poll() is None and time.monotonic() < deadline:
            # a steady, valid forward command and, between them, junk
            pub.write(geometry_msgs.Twist(linear=geometry_msgs.Vector3(x=1.0)))
            for bad in (1e308, -1e300, math.nan, math.inf):
                pub.write(geometry_msgs.Twist(linear=geometry_msgs.Vector3(x=bad, y=bad)))
                sent_bad += 1
            time.sleep(0.02)
        out, err = bridge.communicate(timeout=30)
    finally:
        if bridge.poll() is None:
            bridge.kill()
        hostile.close()
    assert bridge.returncode == 0, err[-2000:]
    [ep] = json.loads(board.read_text())
    assert ep["steps"] > 0 and sent_bad > 0
    # refused and counted, in the scoreboard (episode and text) and the log
    assert ep["rejected_commands"] > 0, ep
    assert f"refused commands {ep['rejected_commands']}" in out
    assert "refused" in err and "not finite as float32" in err
    # the log stays short under the flood: at most one line a second
    assert err.count("visdyn_bridge: refused") <= ep["time_s"] + 2
    # what the physics got: only the valid command (or the hover before it)
    flown = {tuple(c) for c in ep["commands"]}
    assert flown <= {(0.0, 0.0, 0.0), (1.0, 0.0, 0.0)}, flown
    assert (1.0, 0.0, 0.0) in flown
    assert all(abs(x) <= SPEED_CAP_MPS for c in ep["commands"] for x in c)


def test_a_stopped_run_keeps_the_scoreboard_of_its_finished_episodes(domain_id, tmp_path):
    env = dict(os.environ, ROS_DOMAIN_ID=str(domain_id))
    for sig in (signal.SIGINT, signal.SIGTERM):
        board = tmp_path / f"board_{sig.name}.json"
        node = NodeProcess(
            bridge_cmd(*FAKE_REALTIME, "time_limit_s:=0.5", "episodes:=1000",
                       f"scoreboard_path:={board}"),
            env,
        )  # fmt: skip
        try:
            deadline = time.monotonic() + 60
            # wait until a few 0.5 s episodes (hovering: no command) are over
            time.sleep(4.0)
            assert node.proc.poll() is None, node.log_text()[-2000:]
            node.proc.send_signal(sig)
            code = node.proc.wait(timeout=max(1.0, deadline - time.monotonic()))
        finally:
            node.stop()
        log = node.log_text()
        assert code == 0, (sig, log[-2000:])
        episodes = json.loads(board.read_text())
        assert len(episodes) >= 2, (sig, log[-2000:])
        assert all(e["outcome"] == "timeout" for e in episodes), episodes
        assert f"{len(episodes)} finished episode(s) kept" in log


def fly_lockstep(rust_bin, domain_id, tmp_path, name, intruder: str | None):
    """The fake world in lockstep flown by the scripted expert through
    cmd_vel_node, optionally with an intruder the whole time: "cmd_vel", a
    second /cmd_vel publisher flooding full-speed-backwards commands;
    "clock", a second /clock publisher flooding forged times (far ahead,
    back at zero)."""
    env = dict(os.environ, ROS_DOMAIN_ID=str(domain_id))
    nodes = [
        NodeProcess(sim_node_cmd(rust_bin("cmd_vel_node")), env),
        NodeProcess(sim_node_cmd(rust_bin("policy_node"), "policy:=scripted_expert"), env),
    ]
    board = tmp_path / f"board_{name}.json"
    hostile = dds.RosNode("intruder", domain_id=domain_id) if intruder else None
    spec = topics.CLOCK if intruder == "clock" else topics.CMD_VEL
    pub = hostile.create_writer(spec) if hostile else None
    forged = [
        geometry_msgs.Twist(linear=geometry_msgs.Vector3(x=-SPEED_CAP_MPS)),
    ]
    if intruder == "clock":
        forged = [
            rosgraph_msgs.Clock(clock=builtin_interfaces.Time(sec=1000, nanosec=0)),
            rosgraph_msgs.Clock(clock=builtin_interfaces.Time(sec=0, nanosec=0)),
        ]
    try:
        time.sleep(1.0)
        bridge = subprocess.Popen(
            bridge_cmd("fake_world:=true", "mode:=lockstep", "seed:=15", "episodes:=1",
                       "time_limit_s:=6.0", f"scoreboard_path:={board}"),
            env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
        )  # fmt: skip
        deadline = time.monotonic() + 90
        if intruder == "clock":
            # the attack comes during the run (the nodes follow the first /clock
            # writer they hear: the simulator, once it is up)
            sim_clock = hostile.create_reader(topics.CLOCK)
            while not sim_clock.take(N=1) and time.monotonic() < deadline:
                time.sleep(0.005)
        while bridge.poll() is None and time.monotonic() < deadline:
            if pub is not None:
                for m in forged:
                    pub.write(m)
            time.sleep(0.002)
        out, err = bridge.communicate(timeout=30)
    finally:
        logs = []
        for n in nodes:
            n.stop()
            logs.append(n.log_text())
        if hostile is not None:
            hostile.close()
    assert bridge.returncode == 0, err[-2000:]
    [ep] = json.loads(board.read_text())
    return ep, out, err, logs


def test_a_second_cmd_vel_publisher_is_refused_counted_and_changes_nothing(
    rust_bin, domain_id, tmp_path
):
    clean, _, _, _ = fly_lockstep(rust_bin, domain_id, tmp_path, "clean", None)
    attacked, out, err, _ = fly_lockstep(rust_bin, domain_id, tmp_path, "attacked", "cmd_vel")
    assert clean["foreign_commands"] == 0 and clean["gates_passed"] > 0, clean
    assert attacked["foreign_commands"] > 50, attacked
    # the lockstep flight is the same, command for command
    assert attacked["commands"] == clean["commands"]
    assert (attacked["outcome"], attacked["gates_passed"]) == (
        clean["outcome"],
        clean["gates_passed"],
    )
    assert f"foreign commands {attacked['foreign_commands']}" in out
    assert "second publisher (/intruder;" in err, err[-2000:]
    assert err.count("second publisher") <= attacked["time_s"] * 2 + 3, "rate limited"


def test_a_forged_clock_is_refused_logged_and_changes_nothing(rust_bin, domain_id, tmp_path):
    clean, _, _, _ = fly_lockstep(rust_bin, domain_id, tmp_path, "clean", None)
    attacked, _, _, logs = fly_lockstep(rust_bin, domain_id, tmp_path, "forged", "clock")
    assert attacked["commands"] == clean["commands"], "the nodes kept the simulator's time"
    assert attacked["outcome"] == clean["outcome"]
    for log in logs:  # cmd_vel_node, policy_node
        assert "/clock refused: SecondPublisher" in log, log[-2000:]
        assert log.count("/clock refused") <= attacked["time_s"] * 2 + 5, "rate limited"
