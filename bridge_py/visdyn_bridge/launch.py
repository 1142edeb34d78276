"""Runs a ROS 2 YAML launch file on a machine without ROS 2.

`ros2 launch visdyn_bringup visdyn_sim.launch.yaml seed:=3` on a ROS 2 host;
here the same file runs with

    python -m visdyn_bridge.launch ros_ws/src/visdyn_bringup/launch/visdyn_sim.launch.yaml seed:=3

The part of the YAML launch format the project's files use is supported:
`arg` (name, default), `node` (pkg, exec, name, namespace, param as
name/value or `from:` a params file, remap, respawn, respawn_delay,
`on_exit: shutdown`, `if` / `unless` conditions), and the substitutions `$(var name)`,
`$(env NAME)`, `$(env NAME default)` and `$(find-pkg-share pkg)`. Anything
else is an error that names it, not silently ignored.

Supervision, as `ros2 launch` does it: nodes start in file order, each
waited for until it shows up in the ROS graph (`ros_discovery_info`) before
the next starts; a node that exits is reported and respawned after its
`respawn_delay` when `respawn` is true; a node with `on_exit: shutdown`
ends the whole launch when it exits; SIGINT/SIGTERM end it too. Shutdown
sends SIGINT to every node (newest first), then SIGTERM, then SIGKILL, a few
seconds apart. Logs go to one file per node in the log directory.
"""

from __future__ import annotations

import argparse
import importlib
import os
import re
import signal
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml

ROOT = Path(__file__).resolve().parents[2]
#: Where `$(find-pkg-share pkg)` points for the project's packages here.
PACKAGE_SHARE = {
    "visdyn_bringup": ROOT / "ros_ws" / "src" / "visdyn_bringup",
    "visdyn_msgs": ROOT / "msgs" / "visdyn_msgs",
}
RUST_PACKAGES = {
    "visdyn_nodes": {"cmd_vel_node", "policy_node", "dynamics_node"},
    "visdyn_bag_tools": {"recorder_node", "player_node", "bag_eval"},
    "visdyn_view": {"view_node"},
}
PYTHON_EXECUTABLES = {
    ("visdyn_bridge", "bridge_node"): "visdyn_bridge.bridge_node",
    ("visdyn_bridge", "teleop"): "visdyn_bridge.teleop",
}
SUBST = re.compile(r"\$\(([a-z-]+)\s*([^)]*)\)")


class LaunchError(ValueError):
    """A launch file this launcher cannot run; the message names the part."""


@dataclass
class NodeSpec:
    pkg: str
    exec: str
    name: str
    namespace: str = "/"
    params: list[tuple[str, Any]] = field(default_factory=list)  # (name, value) or ("", file)
    remaps: list[tuple[str, str]] = field(default_factory=list)
    respawn: bool = False
    respawn_delay: float = 0.0
    shutdown_on_exit: bool = False
    #: "screen": stdout to the terminal (stderr still to the log); "log": both to the log.
    output: str = "log"

    @property
    def fqn(self) -> str:
        return f"{self.namespace.rstrip('/')}/{self.name}"


def substitute(text: Any, args: dict[str, str], where: str) -> Any:
    if not isinstance(text, str):
        return text

    def one(m: re.Match) -> str:
        kind, rest = m.group(1), m.group(2).strip()
        if kind == "var":
            if rest not in args:
                raise LaunchError(f"{where}: $(var {rest}): no such launch argument")
            return args[rest]
        if kind == "env":
            name, _, default = rest.partition(" ")
            value = os.environ.get(name, default if default else None)
            if value is None:
                raise LaunchError(f"{where}: $(env {name}) is not set")
            return value
        if kind == "find-pkg-share":
            if rest not in PACKAGE_SHARE:
                raise LaunchError(f"{where}: $(find-pkg-share {rest}): unknown package")
            return str(PACKAGE_SHARE[rest])
        raise LaunchError(f"{where}: unsupported substitution $({kind} ...)")

    return SUBST.sub(one, text)


def _bool(v: Any, where: str) -> bool:
    if isinstance(v, bool):
        return v
    if str(v).lower() in ("true", "false"):
        return str(v).lower() == "true"
    raise LaunchError(f"{where}: expected true or false, got {v!r}")


def parse_launch(path: Path, overrides: dict[str, str]) -> list[NodeSpec]:
    """The nodes of a YAML launch file with its arguments applied."""
    try:
        doc = yaml.safe_load(Path(path).read_text())
    except (OSError, yaml.YAMLError) as e:
        raise LaunchError(f"{path}: {e}") from None
    if not isinstance(doc, dict) or not isinstance(doc.get("launch"), list):
        raise LaunchError(f"{path}: expected a top-level 'launch:' list")
    args: dict[str, str] = {}
    declared: set[str] = set()
    nodes: list[NodeSpec] = []
    for i, entry in enumerate(doc["launch"]):
        where = f"{path.name}: launch[{i}]"
        if not isinstance(entry, dict) or len(entry) != 1:
            raise LaunchError(f"{where}: expected one action per entry")
        ((kind, body),) = entry.items()
        if kind == "arg":
            name = body["name"]
            declared.add(name)
            if name in overrides:
                args[name] = overrides[name]
            elif "default" in body:
                args[name] = substitute(str(body["default"]), args, where)
            else:
                raise LaunchError(f"{where}: argument {name!r} has no default and was not given")
        elif kind == "node":
            known = {
                "pkg",
                "exec",
                "name",
                "namespace",
                "param",
                "remap",
                "respawn",
                "respawn_delay",
                "on_exit",
                "output",
                "if",
                "unless",
            }
            unknown = set(body) - known
            if unknown:
                raise LaunchError(f"{where}: unsupported node attributes {sorted(unknown)}")
            # `if` / `unless` (ROS 2 launch): the node only when the condition holds
            if "if" in body and not _bool(substitute(str(body["if"]), args, where), where):
                continue
            if "unless" in body and _bool(substitute(str(body["unless"]), args, where), where):
                continue
            spec = NodeSpec(
                pkg=body["pkg"],
                exec=body["exec"],
                name=substitute(body.get("name", body["exec"]), args, where),
                namespace=substitute(body.get("namespace", "/"), args, where),
                respawn=_bool(substitute(body.get("respawn", False), args, where), where),
                respawn_delay=float(body.get("respawn_delay", 0.0)),
            )
            on_exit = body.get("on_exit")
            if on_exit not in (None, "shutdown"):
                raise LaunchError(f"{where}: on_exit {on_exit!r}: only 'shutdown' is supported")
            spec.shutdown_on_exit = on_exit == "shutdown"
            spec.output = body.get("output", "log")
            if spec.output not in ("log", "screen", "both"):
                raise LaunchError(f"{where}: output {spec.output!r}: expected log, screen or both")
            for p in body.get("param", []):
                if "from" in p:
                    spec.params.append(("", substitute(p["from"], args, where)))
                else:
                    spec.params.append((p["name"], substitute(p["value"], args, where)))
            for r in body.get("remap", []):
                spec.remaps.append((r["from"], r["to"]))
            nodes.append(spec)
        else:
            raise LaunchError(f"{where}: unsupported action {kind!r}")
    extra = set(overrides) - declared
    if extra:
        raise LaunchError(f"{path.name}: unknown launch arguments {sorted(extra)}")
    return nodes


def command(spec: NodeSpec) -> list[str]:
    """The command line `ros2 run` would build for a node."""
    if spec.pkg in RUST_PACKAGES:
        if spec.exec not in RUST_PACKAGES[spec.pkg]:
            raise LaunchError(f"package {spec.pkg} has no executable {spec.exec}")
        target = Path(os.environ.get("CARGO_TARGET_DIR", ROOT / "target"))
        exe = [str(target / os.environ.get("VISDYN_CARGO_PROFILE", "debug") / spec.exec)]
    elif (spec.pkg, spec.exec) in PYTHON_EXECUTABLES:
        exe = [sys.executable, "-m", PYTHON_EXECUTABLES[(spec.pkg, spec.exec)]]
    else:
        raise LaunchError(f"unknown executable {spec.pkg}/{spec.exec}")
    ros = ["--ros-args", "-r", f"__node:={spec.name}", "-r", f"__ns:={spec.namespace}"]
    for name, value in spec.params:
        if name == "":
            ros += ["--params-file", str(value)]
        else:
            text = ("true" if value else "false") if isinstance(value, bool) else str(value)
            ros += ["-p", f"{name}:={text}"]
    for src, dst in spec.remaps:
        ros += ["-r", f"{src}:={dst}"]
    return exe + ros


def check_params(spec: NodeSpec, cmd: list[str]) -> None:
    """A Python node's parameters, checked by the node's own parser (its
    ``parse_params``) before anything starts: a bad value (the bridge's
    yaw_mode:=face_gate outside its ablation, say) fails the launch naming
    the parameter, not one node after the others are up."""
    module = PYTHON_EXECUTABLES.get((spec.pkg, spec.exec))
    if module is None:
        return
    parse = getattr(importlib.import_module(module), "parse_params", None)
    if parse is None:
        return
    try:
        parse(cmd[3:])  # after [python, -m, module]
    except ValueError as e:
        raise LaunchError(f"node {spec.name}: {e}") from e


@dataclass
class Running:
    spec: NodeSpec
    proc: subprocess.Popen
    log: Any
    started: float


class Launcher:
    def __init__(self, nodes: list[NodeSpec], log_dir: Path, ready_timeout_s: float = 15.0):
        self.nodes, self.log_dir, self.ready_timeout_s = nodes, log_dir, ready_timeout_s
        self.running: dict[str, Running] = {}
        self.stopping = False
        self.exit_code = 0
        self.respawns: dict[str, int] = {}
        log_dir.mkdir(parents=True, exist_ok=True)

    def say(self, text: str) -> None:
        print(f"[launch] {text}", flush=True)

    def start(self, spec: NodeSpec) -> None:
        log = open(self.log_dir / f"{spec.name}.log", "a")  # noqa: SIM115 (kept open while it runs)
        screen = spec.output in ("screen", "both")
        proc = subprocess.Popen(
            command(spec),
            stdout=None if screen else log,
            stderr=log,
            start_new_session=True,
        )
        self.running[spec.name] = Running(spec, proc, log, time.monotonic())
        self.say(f"started {spec.fqn} (pid {proc.pid})")

    def wait_ready(self, spec: NodeSpec, graph) -> None:
        deadline = time.monotonic() + self.ready_timeout_s
        while time.monotonic() < deadline:
            if spec.fqn in graph.discovered_nodes():
                return
            r = self.running[spec.name]
            if r.proc.poll() is not None:
                raise LaunchError(
                    f"{spec.fqn} exited with code {r.proc.returncode} while starting "
                    f"(log: {self.log_dir / (spec.name + '.log')})"
                )
            time.sleep(0.05)
        raise LaunchError(
            f"{spec.fqn} did not appear in the ROS graph within {self.ready_timeout_s} s"
        )

    def supervise_once(self) -> None:
        for name, r in list(self.running.items()):
            code = r.proc.poll()
            if code is None:
                continue
            r.log.close()
            del self.running[name]
            if self.stopping:
                continue
            self.say(f"{r.spec.fqn} exited with code {code}")
            if r.spec.shutdown_on_exit:
                self.exit_code = code
                self.say(f"{r.spec.fqn} ends the launch (on_exit: shutdown)")
                self.stopping = True
            elif r.spec.respawn:
                self.respawns[name] = self.respawns.get(name, 0) + 1
                self.say(f"respawning {r.spec.fqn} in {r.spec.respawn_delay} s")
                time.sleep(r.spec.respawn_delay)
                self.start(r.spec)

    def shutdown(self) -> None:
        self.stopping = True
        for sig, grace in ((signal.SIGINT, 5.0), (signal.SIGTERM, 5.0), (signal.SIGKILL, 2.0)):
            alive = [r for r in reversed(list(self.running.values())) if r.proc.poll() is None]
            if not alive:
                break
            for r in alive:
                r.proc.send_signal(sig)
            deadline = time.monotonic() + grace
            while time.monotonic() < deadline and any(r.proc.poll() is None for r in alive):
                time.sleep(0.05)
        for r in self.running.values():
            self.say(f"{r.spec.fqn} stopped (code {r.proc.returncode})")
            r.log.close()
        self.running.clear()

    def run(self) -> int:
        from visdyn_bridge import dds

        def on_signal(signum, frame):
            self.stopping = True

        old = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
        graph = dds.RosNode("visdyn_launch")
        try:
            for spec in self.nodes:
                if self.stopping:
                    break
                self.start(spec)
                self.wait_ready(spec, graph)
            while not self.stopping and self.running:
                self.supervise_once()
                time.sleep(0.05)
        except LaunchError as e:
            self.say(f"error: {e}")
            self.exit_code = 1
        finally:
            self.shutdown()
            graph.close()
            for s, h in old.items():
                signal.signal(s, h)
        self.say(f"done (exit code {self.exit_code})")
        return self.exit_code


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description="run a ROS 2 YAML launch file without ROS 2")
    ap.add_argument("launch_file", type=Path)
    ap.add_argument("args", nargs="*", help="launch arguments name:=value")
    ap.add_argument("--log-dir", type=Path, default=None)
    ns = ap.parse_args(argv)
    overrides = {}
    for a in ns.args:
        name, sep, value = a.partition(":=")
        if not sep:
            print(f"launch: argument {a!r} is not name:=value", file=sys.stderr)
            return 2
        overrides[name] = value
    try:
        nodes = parse_launch(ns.launch_file, overrides)
        for n in nodes:
            check_params(n, command(n))  # unknown executables, bad parameters: before any start
    except LaunchError as e:
        print(f"launch: {e}", file=sys.stderr)
        return 2
    log_dir = ns.log_dir or Path(os.environ.get("VISDYN_LOG_DIR", "/tmp/visdyn_launch")) / str(
        int(time.time())
    )
    print(f"[launch] logs in {log_dir}", flush=True)
    return Launcher(nodes, log_dir).run()


if __name__ == "__main__":
    sys.exit(main())
