"""ROS 2 command-line arguments for the Python nodes, as `ros2 run` passes
them (`--ros-args -p name:=value --params-file f.yaml -r from:=to
-r __node:=name -r __ns:=/ns`). The same rules as the Rust nodes'
`visdyn_ros::args`: values are YAML scalars or lists, a params file's
`/**` section applies to every node and the node's own section wins, and
`-p` on the command line wins over the file.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml


class RosArgsError(ValueError):
    """Bad ROS arguments: the message names the option, value or file."""


@dataclass
class RosArgs:
    params: dict[str, Any] = field(default_factory=dict)
    remaps: list[tuple[str, str]] = field(default_factory=list)
    node_name: str | None = None
    namespace: str | None = None
    log_level: str | None = None
    params_files: list[Path] = field(default_factory=list)
    _cli_params: dict[str, Any] = field(default_factory=dict)

    @classmethod
    def split(cls, argv: list[str]) -> tuple[list[str], RosArgs]:
        """Separates the application's arguments from the ROS arguments."""
        app: list[str] = []
        ros = cls()
        it = iter(argv)
        in_ros = False
        for arg in it:
            if not in_ros:
                if arg == "--ros-args":
                    in_ros = True
                else:
                    app.append(arg)
                continue

            def value(option: str) -> str:
                try:
                    return next(it)
                except StopIteration:
                    raise RosArgsError(f"--ros-args: {option} needs a value") from None

            if arg == "--":
                in_ros = False
            elif arg == "--ros-args":
                pass
            elif arg in ("-p", "--param"):
                name, text = _assignment("-p", value(arg))
                ros._cli_params[name] = parse_value(text)
            elif arg in ("-r", "--remap"):
                src, dst = _assignment("-r", value(arg))
                if src in ("__node", "__name"):
                    ros.node_name = dst
                elif src == "__ns":
                    ros.namespace = dst
                else:
                    ros.remaps.append((src, dst))
            elif arg == "--params-file":
                ros.params_files.append(Path(value(arg)))
            elif arg == "--log-level":
                ros.log_level = value(arg)
            elif arg in ("-e", "--enclave"):
                value(arg)
            elif arg.startswith("--") and arg.endswith("-logs"):
                pass
            else:
                raise RosArgsError(f"--ros-args: unknown option {arg!r}")
        ros.params = dict(ros._cli_params)
        return app, ros

    def resolve_params(self, node_fqn: str) -> None:
        """Applies the params files for this node, then `-p` on top."""
        params: dict[str, Any] = {}
        for path in self.params_files:
            params.update(read_params_file(path, node_fqn))
        params.update(self._cli_params)
        self.params = params

    def remap(self, topic: str) -> str:
        rel = topic.lstrip("/")
        for src, dst in self.remaps:
            if src == topic or src.lstrip("/") == rel:
                return dst
        return topic

    def check_known(self, node: str, known: set[str]) -> None:
        unknown = sorted(k for k in self.params if k not in known and k != "use_sim_time")
        if unknown:
            raise RosArgsError(
                f"unknown parameters for node {node}: {unknown} (known: {sorted(known)})"
            )


def _assignment(option: str, text: str) -> tuple[str, str]:
    name, sep, value = text.partition(":=")
    if not sep or not name:
        raise RosArgsError(f"--ros-args: {option} {text!r} is not of the form name:=value")
    return name, value


def parse_value(text: str) -> Any:
    """A parameter value as ROS 2 reads it: a YAML scalar or list."""
    try:
        v = yaml.safe_load(text) if text.strip() else ""
    except yaml.YAMLError as e:
        raise RosArgsError(f"parameter value {text!r}: {e}") from None
    if v is None:
        return ""
    if isinstance(v, (bool, int, float, str)) or (
        isinstance(v, list) and all(isinstance(x, (bool, int, float, str)) for x in v)
    ):
        return v
    raise RosArgsError(f"parameter value {text!r}: not a bool, integer, double, string or list")


def read_params_file(path: Path, node_fqn: str) -> dict[str, Any]:
    try:
        doc = yaml.safe_load(Path(path).read_text())
    except (OSError, yaml.YAMLError) as e:
        raise RosArgsError(f"params file {path}: {e}") from None
    if not isinstance(doc, dict):
        raise RosArgsError(f"params file {path}: expected a mapping of node names")
    base = node_fqn.rsplit("/", 1)[-1]
    sections = [
        k
        for k in doc
        if isinstance(k, str) and (k == "/**" or k == base or k.lstrip("/") == node_fqn.lstrip("/"))
    ]
    sections.sort(key=lambda k: k != "/**")
    out: dict[str, Any] = {}
    for k in sections:
        body = doc[k]
        if not isinstance(body, dict) or "ros__parameters" not in body:
            raise RosArgsError(f"params file {path}: section {k!r} has no ros__parameters")
        _flatten(body["ros__parameters"], "", out, f"params file {path}: {k}")
    return out


def _flatten(v: Any, prefix: str, out: dict[str, Any], where: str) -> None:
    if not isinstance(v, dict):
        raise RosArgsError(f"{where}: ros__parameters must be a mapping")
    for key, value in v.items():
        name = f"{prefix}.{key}" if prefix else str(key)
        if isinstance(value, dict):
            _flatten(value, name, out, where)
        else:
            out[name] = value


def typed(params: dict[str, Any], name: str, default: Any) -> Any:
    """`params[name]` checked against the type of `default` (int accepted for float)."""
    if name not in params:
        return default
    value = params[name]
    want = type(default)
    if want is float and isinstance(value, int) and not isinstance(value, bool):
        return float(value)
    if isinstance(value, bool) != (want is bool) or not isinstance(value, want):
        raise RosArgsError(
            f"parameter {name}: expected {want.__name__}, got {type(value).__name__} ({value!r})"
        )
    return value


def node_params(
    argv: list[str], default_name: str, defaults: dict[str, Any]
) -> tuple[RosArgs, str, str, dict[str, Any]]:
    """A Python node's start: its ROS args, name, namespace and parameters
    (each checked against the type of its default; unknown ones refused),
    from a ``--ros-args`` command line."""
    _, ros = RosArgs.split(argv)
    name = ros.node_name or default_name
    ns = ros.namespace or "/"
    ros.resolve_params(f"{ns.rstrip('/')}/{name}")
    ros.check_known(name, set(defaults))
    return ros, name, ns, {k: typed(ros.params, k, v) for k, v in defaults.items()}
