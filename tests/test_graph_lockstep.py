"""The flying graph in lockstep on a test-only domain: the Python bridge
(fake world, then the real PyBullet world), the Rust policy_node (scripted
expert) and cmd_vel_node. The drone passes the gates, and the same seed gives
the same trajectory twice."""

import contextlib
import io
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import pytest

from visdyn_bridge import dds
from visdyn_bridge.bridge_node import DEFAULTS, BridgeNode
from visdyn_bridge.fake_world import FakeWorld
from visdyn_bridge.rosargs import RosArgs


class Graph:
    """cmd_vel_node + policy_node under use_sim_time, logs to files."""

    def __init__(self, rust_bin, domain_id):
        self.env = dict(os.environ, ROS_DOMAIN_ID=str(domain_id))
        self.logs = {}
        self.procs = {}
        for name in ("cmd_vel_node", "policy_node"):
            log = tempfile.TemporaryFile(mode="w+")
            self.logs[name] = log
            self.procs[name] = subprocess.Popen(
                [str(rust_bin(name)), "--ros-args", "-p", "use_sim_time:=true"],
                env=self.env,
                stdout=subprocess.DEVNULL,
                stderr=log,
                text=True,
            )

    def fly(self, tmp: Path, *params: str, timeout=240) -> list[dict]:
        out = tmp / f"scoreboard_{len(list(tmp.iterdir()))}.json"
        args = [
            sys.executable,
            "-m",
            "visdyn_bridge.bridge_node",
            "--ros-args",
            "-p",
            f"scoreboard_path:={out}",
            "-p",
            "lockstep_timeout_s:=6.0",
        ]
        for p in params:
            args += ["-p", p]
        res = subprocess.run(args, env=self.env, capture_output=True, text=True, timeout=timeout)
        for name, proc in self.procs.items():
            assert proc.poll() is None, f"{name} died:\n{self.log(name)[-2000:]}"
        assert res.returncode == 0, res.stderr[-3000:]
        print(res.stdout)
        return json.loads(out.read_text())

    def log(self, name):
        self.logs[name].seek(0)
        return self.logs[name].read()

    def close(self):
        for proc in self.procs.values():
            proc.terminate()
        for name, proc in self.procs.items():
            proc.wait(timeout=10)
            assert proc.returncode == 0, (
                f"{name} exited {proc.returncode}:\n{self.log(name)[-2000:]}"
            )


@pytest.fixture
def graph(rust_bin, domain_id):
    g = Graph(rust_bin, domain_id)
    yield g
    g.close()


def test_the_graph_flies_the_fake_world_through_every_gate_deterministically(graph, tmp_path):
    first = graph.fly(tmp_path, "fake_world:=true", "seed:=3", "episodes:=2")
    assert [r["outcome"] for r in first] == ["success", "success"]
    assert all(r["gates_passed"] == r["gate_count"] == 3 for r in first)
    assert all(r["lockstep_timeouts"] == 0 for r in first)
    second = graph.fly(tmp_path, "fake_world:=true", "seed:=3", "episodes:=2")
    assert [r["trajectory"] for r in second] == [r["trajectory"] for r in first]


def test_the_graph_flies_the_pybullet_world_and_repeats_itself(graph, tmp_path):
    first = graph.fly(tmp_path, "seed:=3", "episodes:=1")
    r = first[0]
    assert r["outcome"] == "success", r["outcome"]
    assert r["gates_passed"] == 5 and r["hits"] == 0
    assert r["lockstep_timeouts"] == 0
    second = graph.fly(tmp_path, "seed:=3", "episodes:=1")
    assert second[0]["trajectory"] == r["trajectory"], "same seed, same trajectory"


def test_a_bridge_started_before_its_peers_waits_for_them_and_loses_no_frame(
    rust_bin, domain_id, tmp_path
):
    """The camera is best effort: a frame published before the nodes matched
    the bridge's writer would be lost and its step time out. The bridge waits
    for a camera subscriber and a /cmd_vel publisher (peer_wait_s) first."""
    env = dict(os.environ, ROS_DOMAIN_ID=str(domain_id))
    out = tmp_path / "scoreboard.json"
    bridge_log = tempfile.TemporaryFile(mode="w+")
    bridge = subprocess.Popen(
        [sys.executable, "-m", "visdyn_bridge.bridge_node", "--ros-args"]
        + ["-p", f"scoreboard_path:={out}", "-p", "lockstep_timeout_s:=6.0"]
        + ["-p", "fake_world:=true", "-p", "seed:=3", "-p", "peer_wait_s:=30.0"],
        env=env,
        stdout=bridge_log,
        stderr=subprocess.STDOUT,
        text=True,
    )
    time.sleep(2.0)  # the bridge is up and waiting; nobody listens yet
    assert bridge.poll() is None, "the bridge must wait for its peers, not fly alone"
    graph = Graph(rust_bin, domain_id)
    try:
        bridge.wait(timeout=120)
    finally:
        graph.close()
    bridge_log.seek(0)
    log = bridge_log.read()
    assert bridge.returncode == 0, log[-3000:]
    (r,) = json.loads(out.read_text())
    assert r["outcome"] == "success" and r["lockstep_timeouts"] == 0, log[-3000:]


def test_without_peers_the_bridge_says_so_and_flies_on(domain_id):
    """No node at all: after peer_wait_s a warning names what is missing and
    the run goes on (its steps time out and hover)."""
    _, ros = RosArgs.split(["--ros-args"])
    with dds.RosNode("lonely_bridge", domain_id=domain_id) as node:
        bridge = BridgeNode(FakeWorld(), node, ros, dict(DEFAULTS, fake_world=True))
        t0 = time.monotonic()
        err = io.StringIO()
        with contextlib.redirect_stderr(err):
            assert bridge.wait_for_peers(0.5) is False
        assert 0.5 <= time.monotonic() - t0 < 5.0
    msg = err.getvalue()
    assert "no subscriber to /camera/image_raw" in msg and "no publisher of /cmd_vel" in msg
    assert "flying anyway" in msg


@pytest.mark.parametrize(
    ("param", "message"),
    [
        ("peer_wait_s:=-1.0", "parameter peer_wait_s: must be in [0, 600]"),
        ("peer_wait_s:=1000.0", "parameter peer_wait_s: must be in [0, 600]"),
        ("peer_wait_s:=nan", "parameter peer_wait_s: expected float"),
        ("mode:=sometimes", "parameter mode: expected lockstep or realtime"),
        ("realtime_factor:=0.0", "parameter realtime_factor: must be in [0.05, 10]"),
    ],
)
def test_a_bad_bridge_parameter_is_refused_before_anything_starts(param, message, capsys):
    from visdyn_bridge.bridge_node import main

    assert main(["--ros-args", "-p", param]) == 2
    assert message in capsys.readouterr().err
