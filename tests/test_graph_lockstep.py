"""The flying graph in lockstep on a test-only domain: the Python bridge
(fake world, then the real PyBullet world), the Rust policy_node (scripted
expert) and cmd_vel_node. The drone passes the gates, and the same seed gives
the same trajectory twice."""

import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

import pytest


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
