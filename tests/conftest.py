"""Shared fixtures for the integration tests: the Rust binaries and a
domain id of each test's own."""

from __future__ import annotations

import itertools
import os
import signal
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
_domains = itertools.count()

# Run as a background job (`cmd &` without job control, as CI wrappers and
# detached runs do), this process starts with SIGINT ignored, and every node
# it starts inherits that: the tests' Ctrl-C would reach no one. A handler
# here is reset to the default in each child at exec, so SIGINT stops them.
if signal.getsignal(signal.SIGINT) == signal.SIG_IGN:
    signal.signal(signal.SIGINT, signal.default_int_handler)


def rust_bin_dir() -> Path:
    """Where `cargo build` put the binaries (scripts/env.sh sets CARGO_TARGET_DIR)."""
    target = Path(os.environ.get("CARGO_TARGET_DIR", ROOT / "target"))
    return target / os.environ.get("VISDYN_CARGO_PROFILE", "debug")


@pytest.fixture
def rust_bin():
    """Path to a Rust binary of the workspace; fails (not skips) when missing."""

    def find(name: str) -> Path:
        path = rust_bin_dir() / name
        if not path.exists():
            pytest.fail(f"{path} not found: build the workspace first (make test does)")
        return path

    return find


@pytest.fixture
def domain_id() -> int:
    """A DDS domain for this test alone: 100..199, by process and test order,
    so parallel runs and tests do not cross-talk."""
    return 100 + (os.getpid() * 7 + next(_domains)) % 100


class NodeProcess:
    """A node of the graph under test: its log goes to a file (a pipe nobody
    reads fills up and blocks the node)."""

    def __init__(self, args: list[str], env: dict):
        import subprocess
        import tempfile

        self.args = args
        self.log = tempfile.TemporaryFile(mode="w+")
        self.proc = subprocess.Popen(args, env=env, stdout=subprocess.DEVNULL, stderr=self.log)

    def log_text(self) -> str:
        self.log.seek(0)
        return self.log.read()

    def stop(self, timeout: float = 10.0) -> int | None:
        """SIGTERM, then SIGKILL if it does not exit; returns the exit code."""
        import subprocess

        if self.proc.poll() is None:
            self.proc.terminate()
        try:
            self.proc.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()
        return self.proc.returncode


def bridge_cmd(*params: str) -> list[str]:
    """`python -m visdyn_bridge.bridge_node --ros-args -p <param> ...`."""
    import sys

    args = [sys.executable, "-m", "visdyn_bridge.bridge_node", "--ros-args"]
    for p in params:
        args += ["-p", p]
    return args


#: The real-time fake-world bridge the fault and visibility tests fly.
def teleop_cmd(*params: str) -> list[str]:
    """`python -m visdyn_bridge.teleop --ros-args -p <param> ...`."""
    import sys

    args = [sys.executable, "-m", "visdyn_bridge.teleop", "--ros-args"]
    for p in params:
        args += ["-p", p]
    return args


REALTIME_FAKE_BRIDGE = ("fake_world:=true", "mode:=realtime", "time_limit_s:=60.0")


def sim_node_cmd(path, *params: str) -> list[str]:
    """A Rust node under `use_sim_time` (the bridge publishes /clock)."""
    args = [str(path), "--ros-args", "-p", "use_sim_time:=true"]
    for p in params:
        args += ["-p", p]
    return args
