"""The bridge's transport on rclpy, where a ROS 2 install provides it.

Same API as `visdyn_bridge.dds.RosNode` (`create_writer(spec, name)` with
`.write(msg)`, `create_reader(spec, name)` with `.take(N)`,
`discovered_nodes()`, `close()`), same topics and QoS (`visdyn_bridge.topics`),
and the same message values: the bridge keeps building the generated Cyclone
dataclasses, converted to and from the rclpy message classes field by field
through their plain-data view (`msgs._convert`). Selected with the bridge's
`transport:=rclpy` parameter. Its test (tests/test_rclpy_transport.py) runs
where `rclpy` imports and is reported as skipped elsewhere.
"""

from __future__ import annotations

import array
import base64
import collections
import threading
from typing import Any

from visdyn_bridge.msgs import ALL_TYPES
from visdyn_bridge.msgs._convert import from_plain, to_plain
from visdyn_bridge.topics import QosSpec, TopicSpec


def _qos(spec: QosSpec):
    from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

    return QoSProfile(
        history=HistoryPolicy.KEEP_LAST,
        depth=spec.depth,
        reliability=ReliabilityPolicy.RELIABLE if spec.reliable else ReliabilityPolicy.BEST_EFFORT,
        durability=DurabilityPolicy.TRANSIENT_LOCAL
        if spec.transient_local
        else DurabilityPolicy.VOLATILE,
    )


def _plain_for_ros(value: Any) -> Any:
    """to_plain's view with `{"$base64": ...}` turned back into bytes."""
    if isinstance(value, dict):
        if set(value) == {"$base64"}:
            return base64.b64decode(value["$base64"])
        return {k: _plain_for_ros(v) for k, v in value.items()}
    if isinstance(value, list):
        return [_plain_for_ros(v) for v in value]
    return value


def _ros_to_plain(msg: Any) -> Any:
    """An rclpy message as to_plain's view (uint8 arrays as `$base64`)."""
    if hasattr(msg, "get_fields_and_field_types"):
        return {f: _ros_to_plain(getattr(msg, f)) for f in msg.get_fields_and_field_types()}
    if isinstance(msg, (bytes, bytearray)) or (
        isinstance(msg, array.array) and msg.typecode == "B"
    ):
        return {"$base64": base64.b64encode(bytes(msg)).decode("ascii")}
    if isinstance(msg, (list, tuple, array.array)) or type(msg).__name__ == "ndarray":
        return [_ros_to_plain(v) for v in list(msg)]
    return msg


class _Writer:
    def __init__(self, publisher, ros_cls):
        self._pub, self._ros_cls = publisher, ros_cls

    def write(self, msg) -> None:
        from rosidl_runtime_py.set_message import set_message_fields

        ros_msg = self._ros_cls()
        set_message_fields(ros_msg, _plain_for_ros(to_plain(msg)))
        self._pub.publish(ros_msg)

    def matched_count(self) -> int:
        return self._pub.get_subscription_count()


class _Reader:
    def __init__(self, cls, depth: int):
        self._cls = cls
        self._queue: collections.deque = collections.deque(maxlen=max(depth, 64))
        self._lock = threading.Lock()
        #: Called (in the executor thread) as each sample arrives.
        self.on_arrival = None
        self.subscription = None  # set by RclpyNode.create_reader

    def matched_count(self) -> int:
        return self.subscription.get_publisher_count() if self.subscription else 0

    def _callback(self, ros_msg) -> None:
        if self.on_arrival is not None:
            self.on_arrival()
        with self._lock:
            self._queue.append(ros_msg)

    def take(self, N: int = 1) -> list:  # noqa: N803 (the Cyclone reader's signature)
        out = []
        with self._lock:
            while self._queue and len(out) < N:
                out.append(from_plain(self._cls, _ros_to_plain(self._queue.popleft())))
        return out


class RclpyNode:
    """A ROS 2 node on rclpy with `dds.RosNode`'s API."""

    def __init__(self, name: str, namespace: str = "/", domain_id: int | None = None):
        import rclpy
        from rclpy.context import Context
        from rclpy.executors import SingleThreadedExecutor

        self.name = name
        self.namespace = namespace if namespace.startswith("/") else "/" + namespace
        self._context = Context()
        rclpy.init(context=self._context, domain_id=domain_id)
        self._node = rclpy.create_node(name, namespace=self.namespace, context=self._context)
        self._executor = SingleThreadedExecutor(context=self._context)
        self._executor.add_node(self._node)
        self._thread = threading.Thread(target=self._executor.spin, name="rclpy-spin", daemon=True)
        self._thread.start()

    @staticmethod
    def _ros_class(spec: TopicSpec):
        from rosidl_runtime_py.utilities import get_message

        return get_message(spec.type_name)

    def create_writer(self, spec: TopicSpec, name: str | None = None, cls: type | None = None):
        if cls is not None and cls is not ALL_TYPES[spec.type_name]:
            raise TypeError(f"topic {spec.name} carries {spec.type_name}, not {cls.__name__}")
        ros_cls = self._ros_class(spec)
        pub = self._node.create_publisher(ros_cls, name or spec.name, _qos(spec.qos))
        return _Writer(pub, ros_cls)

    def create_reader(self, spec: TopicSpec, name: str | None = None, cls: type | None = None):
        if cls is not None and cls is not ALL_TYPES[spec.type_name]:
            raise TypeError(f"topic {spec.name} carries {spec.type_name}, not {cls.__name__}")
        reader = _Reader(ALL_TYPES[spec.type_name], spec.qos.depth)
        reader.subscription = self._node.create_subscription(
            self._ros_class(spec), name or spec.name, reader._callback, _qos(spec.qos)
        )
        return reader

    @staticmethod
    def matched_count(endpoint) -> int:
        """`dds.RosNode.matched_count` for this transport's writers and readers."""
        return endpoint.matched_count()

    def discovered_nodes(self) -> set[str]:
        own = f"{self.namespace.rstrip('/')}/{self.name}"
        names = self._node.get_node_names_and_namespaces()
        return {f"{ns.rstrip('/')}/{n}" for n, ns in names} - {own}

    def close(self) -> None:
        self._executor.shutdown()
        self._node.destroy_node()
        self._context.try_shutdown()
