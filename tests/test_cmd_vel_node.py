"""cmd_vel_node against real DDS on loopback: clamping, NaN never reaching
/cmd_vel, hover on stale input, malformed messages dropped while the node
keeps running, parameters by ROS args, and simulated time from a standard
rosgraph_msgs/Clock."""

import math
import os
import re
import subprocess
import tempfile
import time
from dataclasses import dataclass

import pytest
from cyclonedds.idl import IdlStruct

from visdyn_bridge import dds, topics
from visdyn_bridge.msgs import builtin_interfaces, geometry_msgs, rosgraph_msgs, std_msgs


def stamp(secs: float) -> builtin_interfaces.Time:
    whole = math.floor(secs)
    return builtin_interfaces.Time(sec=int(whole), nanosec=int(round((secs - whole) * 1e9)))


def target(vx, vy, vz, secs) -> geometry_msgs.TwistStamped:
    return geometry_msgs.TwistStamped(
        header=std_msgs.Header(stamp=stamp(secs), frame_id="world"),
        twist=geometry_msgs.Twist(linear=geometry_msgs.Vector3(vx, vy, vz)),
    )


@dataclass
class NotATwist(IdlStruct, typename="geometry_msgs::msg::dds_::TwistStamped_"):
    """Same DDS type name as TwistStamped, other content: undecodable for the node."""

    text: str = ""


class Harness:
    def __init__(self, rust_bin, domain_id, *params):
        self.node = dds.RosNode("cmd_vel_test", domain_id=domain_id)
        self.targets = self.node.create_writer(topics.VELOCITY_TARGET)
        self.cmds = self.node.create_reader(topics.CMD_VEL)
        self.clock = self.node.create_writer(topics.CLOCK)
        args = [str(rust_bin("cmd_vel_node")), "--ros-args"]
        for p in params:
            args += ["-p", p]
        env = {"ROS_DOMAIN_ID": str(domain_id)}
        # The log goes to a file: a pipe nobody reads fills up and blocks the node.
        self.log = tempfile.TemporaryFile(mode="w+")
        self.proc = subprocess.Popen(
            args, env=dict(os.environ, **env), stdout=subprocess.DEVNULL, stderr=self.log, text=True
        )

    def log_text(self) -> str:
        self.log.seek(0)
        return self.log.read()

    def wait_for(self, pred, timeout=8.0, publish=None):
        """Commands received until pred(cmd) holds; fails on timeout."""
        deadline = time.monotonic() + timeout
        seen = []
        while time.monotonic() < deadline:
            assert self.proc.poll() is None, f"cmd_vel_node died:\n{self.log_text()[-2000:]}"
            if publish:
                publish()
            for c in self.cmds.take(N=100):
                v = (c.linear.x, c.linear.y, c.linear.z)
                seen.append(v)
                if pred(v):
                    return seen
            time.sleep(0.01)
        pytest.fail(f"condition not met in {timeout}s; last commands {seen[-5:]}")

    def close(self) -> str:
        """Stops the node (SIGTERM); returns its log. A clean stop is required."""
        self.proc.terminate()
        try:
            self.proc.wait(timeout=5)
        finally:
            if self.proc.poll() is None:
                self.proc.kill()
            self.node.close()
        err = self.log_text()
        assert self.proc.returncode == 0, f"unclean exit {self.proc.returncode}:\n{err[-2000:]}"
        return err


@pytest.fixture
def harness(rust_bin, domain_id):
    made = []

    def make(*params):
        h = Harness(rust_bin, domain_id, *params)
        made.append(h)
        return h

    yield make
    for h in made:
        if h.proc.returncode is None:
            h.close()


def now() -> float:
    return time.time()


def test_targets_are_clamped_and_nan_never_reaches_cmd_vel(harness):
    h = harness("max_speed_mps:=2.0", "max_accel_mps2:=1000.0")
    seen = h.wait_for(
        lambda v: abs(math.hypot(v[0], v[1]) - 2.0) < 1e-9,
        publish=lambda: h.targets.write(target(30.0, 40.0, 0.0, now())),
    )
    assert all(math.hypot(v[0], v[1]) <= 2.0 + 1e-9 for v in seen)
    # NaN and inf targets are dropped: the commands stay finite and hover follows.
    seen = h.wait_for(
        lambda v: v == (0.0, 0.0, 0.0),
        publish=lambda: h.targets.write(target(float("nan"), float("inf"), 0.0, now())),
    )
    assert all(all(math.isfinite(x) for x in v) for v in seen)


def test_the_drone_hovers_when_targets_stop(harness):
    h = harness("max_accel_mps2:=1000.0", "target_timeout_secs:=0.1")
    h.wait_for(
        lambda v: v == (1.0, 0.0, 0.5), publish=lambda: h.targets.write(target(1.0, 0, 0.5, now()))
    )
    t0 = time.monotonic()
    h.wait_for(lambda v: v == (0.0, 0.0, 0.0))
    assert time.monotonic() - t0 < 0.5, "hover must follow within the timeout plus a tick"


def test_malformed_messages_are_dropped_and_the_node_keeps_running(harness):
    h = harness("max_accel_mps2:=1000.0")
    from cyclonedds.domain import DomainParticipant
    from cyclonedds.pub import DataWriter
    from cyclonedds.topic import Topic

    # A participant of its own: one participant has one type per topic name.
    rogue = DomainParticipant(h.node.domain_id)
    bad_topic = Topic(rogue, "rt" + topics.VELOCITY_TARGET.name, NotATwist)
    bad = DataWriter(rogue, bad_topic, qos=dds.make_qos(topics.VELOCITY_TARGET.qos))
    for _ in range(20):
        bad.write(NotATwist(text="garbage" * 50))
    time.sleep(0.3)
    h.wait_for(
        lambda v: v == (0.5, 0.25, 0.0),
        publish=lambda: h.targets.write(target(0.5, 0.25, 0, now())),
    )


def test_the_node_follows_a_standard_clock_under_use_sim_time(harness):
    h = harness("use_sim_time:=true", "max_accel_mps2:=1000.0", "target_timeout_secs:=0.1")

    def at(secs, *v):
        def publish():
            h.clock.write(rosgraph_msgs.Clock(clock=stamp(secs)))
            if v:
                h.targets.write(target(*v, secs))

        return publish

    # Sim time 100 s: a target stamped 100 s is fresh, though wall time is far ahead.
    h.wait_for(lambda v: v == (0.75, 0.0, 0.0), publish=at(100.0, 0.75, 0.0, 0.0))
    # Sim time moves 0.5 s on with no new target: stale, hover.
    h.wait_for(lambda v: v == (0.0, 0.0, 0.0), publish=at(100.5))


def test_an_unknown_parameter_stops_the_node_with_a_message(rust_bin, domain_id):
    res = subprocess.run(
        [str(rust_bin("cmd_vel_node")), "--ros-args", "-p", "max_sped_mps:=2.0"],
        env=dict(os.environ, ROS_DOMAIN_ID=str(domain_id)),
        capture_output=True,
        text=True,
        timeout=20,
    )
    assert res.returncode != 0
    assert "max_sped_mps" in res.stderr


def test_a_flood_of_rejected_targets_logs_a_line_a_second_with_the_count(harness):
    """Issue 23 (logs under attack): each rejected target is counted, but the
    log gets at most one line a second, saying how many it left out."""
    h = harness()
    sent = 0
    t_end = time.monotonic() + 3.0
    while time.monotonic() < t_end:
        for _ in range(20):
            h.targets.write(target(float("nan"), 0.0, 0.0, now()))
            sent += 1
        time.sleep(0.01)
    time.sleep(0.5)
    err = h.close()
    plain = re.sub(r"\x1b\[[0-9;]*m", "", err)
    lines = [ln for ln in plain.splitlines() if " WARN " in ln and "non-finite component" in ln]
    assert 1 <= len(lines) <= 5, (sent, lines)
    # the lines after the first say how many they left out, and the counts add up
    left_out = [int(re.search(r"left_out=(\d+)", ln).group(1)) for ln in lines]
    totals = [int(re.search(r"total=(\d+)", ln).group(1)) for ln in lines]
    assert totals[-1] == len(lines) + sum(left_out), (lines, totals)
    assert sum(left_out) > 0 and totals[-1] > 10 * len(lines)
