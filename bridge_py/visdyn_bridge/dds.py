"""Speaking ROS 2 through Cyclone DDS, without a ROS 2 install.

What rclpy would do for a ROS 2 node, done here on PyPI's `cyclonedds`:

- topic names: ROS topic `/a/b` is DDS topic `rt/a/b`; type names come from
  the generated messages (`sensor_msgs::msg::dds_::Image_`);
- the QoS profiles of `msgs/topics.toml`;
- the domain id from `ROS_DOMAIN_ID`;
- loopback only by default: `CYCLONEDDS_URI` is pointed at the packaged
  loopback config unless the user set one;
- the node's name announced on `ros_discovery_info`
  (`rmw_dds_common/msg/ParticipantEntitiesInfo`), so `ros2 node list` on a
  ROS 2 host, and ros2-client nodes here, see it; and the names of the
  other nodes read from there.
"""

from __future__ import annotations

import os
import threading
from dataclasses import dataclass
from importlib import resources

from visdyn_bridge.msgs import rmw_dds_common
from visdyn_bridge.topics import QosSpec, TopicSpec

#: The largest domain id ROS 2 allows.
MAX_DOMAIN_ID = 232

#: QoS of `ros_discovery_info` writers: reliable, transient local, keep last 1.
DISCOVERY_QOS = QosSpec(reliable=True, transient_local=True, depth=1)
#: Its readers keep more: the topic is keyless, so with depth 1 one
#: participant's announcement (our own included) would displace another's
#: before it is read.
DISCOVERY_READER_QOS = QosSpec(reliable=True, transient_local=True, depth=256)


class DdsConfigError(ValueError):
    """A bad `ROS_DOMAIN_ID` or DDS configuration."""


def loopback_config_uri() -> str:
    """`file://` URI of the packaged Cyclone config that keeps DDS on `lo`."""
    path = resources.files("visdyn_bridge") / "data" / "cyclonedds-loopback.xml"
    return f"file://{path}"


def ensure_loopback_default() -> str:
    """Points `CYCLONEDDS_URI` at the loopback config unless the user chose one.

    Must run before the first participant is created (Cyclone reads the
    variable once). Returns the URI in force.
    """
    return os.environ.setdefault("CYCLONEDDS_URI", loopback_config_uri())


def parse_domain_id(value: str | None) -> int:
    """A `ROS_DOMAIN_ID` value as a domain id; unset or empty means 0."""
    if value is None or not value.strip():
        return 0
    text = value.strip()
    if not text.isdigit() or int(text) > MAX_DOMAIN_ID:
        raise DdsConfigError(
            f"ROS_DOMAIN_ID={text!r} is not a domain id (an integer in 0..={MAX_DOMAIN_ID})"
        )
    return int(text)


def domain_id_from_env() -> int:
    """The domain id from `ROS_DOMAIN_ID` (0 when unset)."""
    return parse_domain_id(os.environ.get("ROS_DOMAIN_ID"))


def make_qos(spec: QosSpec):
    """A Cyclone `Qos` for one of the system's profiles."""
    from cyclonedds.core import Policy, Qos
    from cyclonedds.util import duration

    reliability = (
        Policy.Reliability.Reliable(duration(milliseconds=100))
        if spec.reliable
        else Policy.Reliability.BestEffort
    )
    durability = (
        Policy.Durability.TransientLocal if spec.transient_local else Policy.Durability.Volatile
    )
    return Qos(reliability, durability, Policy.History.KeepLast(spec.depth))


#: Asks for SCHED_FIFO at this priority (1..99) for a node and its threads,
#: as the Rust nodes read it (visdyn_ros::sched).
RT_PRIORITY_ENV = "VISDYN_RT_PRIORITY"


def realtime_from_env() -> int | None:
    """SCHED_FIFO for this process's thread (and the DDS threads it starts
    later) at ``$VISDYN_RT_PRIORITY``, where the OS allows it (CAP_SYS_NICE
    or an rtprio limit); otherwise a warning and normal scheduling."""
    import sys

    value = os.environ.get(RT_PRIORITY_ENV)
    if value is None:
        return None
    try:
        prio = int(value)
        if not 1 <= prio <= 99:
            raise ValueError
    except ValueError:
        print(f"{RT_PRIORITY_ENV}={value!r}: expected 1..99; normal scheduling", file=sys.stderr)
        return None
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(prio))
    except OSError as e:
        print(
            f"{RT_PRIORITY_ENV}={prio}: the OS refused SCHED_FIFO ({e}; needs CAP_SYS_NICE or"
            " an rtprio limit); normal scheduling",
            file=sys.stderr,
        )
        return None
    return prio


def _gid(entity) -> rmw_dds_common.Gid:
    return rmw_dds_common.Gid(data=entity.get_guid().bytes)


@dataclass
class _Endpoint:
    topic_name: str
    entity: object


class RosNode:
    """A ROS 2 node on one Cyclone participant: typed endpoints and the graph.

    >>> node = RosNode("bridge", namespace="/", domain_id=0)   # doctest: +SKIP
    >>> pub = node.create_writer(topics.CAMERA_IMAGE)           # doctest: +SKIP
    """

    def __init__(self, name: str, namespace: str = "/", domain_id: int | None = None):
        ensure_loopback_default()
        from cyclonedds.domain import DomainParticipant

        self.name = name
        self.namespace = namespace if namespace.startswith("/") else "/" + namespace
        self.domain_id = domain_id_from_env() if domain_id is None else int(domain_id)
        if not 0 <= self.domain_id <= MAX_DOMAIN_ID:
            raise DdsConfigError(f"domain id {self.domain_id} is not in 0..={MAX_DOMAIN_ID}")
        self.participant = DomainParticipant(self.domain_id)
        self._topics: dict[str, object] = {}
        self._readers: list[_Endpoint] = []
        self._writers: list[_Endpoint] = []
        self._lock = threading.Lock()
        self._discovery_topic = self._topic(
            "ros_discovery_info", rmw_dds_common.ParticipantEntitiesInfo
        )
        from cyclonedds.pub import DataWriter
        from cyclonedds.sub import DataReader

        self._discovery_writer = DataWriter(
            self.participant, self._discovery_topic, qos=make_qos(DISCOVERY_QOS)
        )
        self._discovery_reader = DataReader(
            self.participant, self._discovery_topic, qos=make_qos(DISCOVERY_READER_QOS)
        )
        self._peers: dict[bytes, list[str]] = {}
        #: per peer participant: (node name, the GUIDs of its writers)
        self._peer_writers: dict[bytes, list[tuple[str, frozenset[bytes]]]] = {}
        self.announce()

    # -- endpoints

    def _topic(self, dds_name: str, cls: type):
        from cyclonedds.topic import Topic

        topic = self._topics.get(dds_name)
        if topic is None:
            topic = Topic(self.participant, dds_name, cls)
            self._topics[dds_name] = topic
        return topic

    @staticmethod
    def _resolve(spec: TopicSpec, name: str | None, cls: type | None) -> tuple[str, type]:
        from visdyn_bridge.msgs import ALL_TYPES

        expected = ALL_TYPES[spec.type_name]
        if cls is not None and cls is not expected:
            raise TypeError(f"topic {spec.name} carries {spec.type_name}, not {cls.__name__}")
        ros_name = name or spec.name
        if not ros_name.startswith("/"):
            raise ValueError(f"topic name {ros_name!r} must be absolute")
        return ros_name, expected

    def create_writer(self, spec: TopicSpec, name: str | None = None, cls: type | None = None):
        """A DataWriter for topic `spec` (or `name`, a remap) with its QoS."""
        from cyclonedds.pub import DataWriter

        ros_name, cls = self._resolve(spec, name, cls)
        writer = DataWriter(
            self.participant, self._topic("rt" + ros_name, cls), qos=make_qos(spec.qos)
        )
        with self._lock:
            self._writers.append(_Endpoint(ros_name, writer))
        self.announce()
        return writer

    def create_reader(self, spec: TopicSpec, name: str | None = None, cls: type | None = None):
        """A DataReader for topic `spec` (or `name`, a remap) with its QoS."""
        from cyclonedds.sub import DataReader

        ros_name, cls = self._resolve(spec, name, cls)
        reader = DataReader(
            self.participant, self._topic("rt" + ros_name, cls), qos=make_qos(spec.qos)
        )
        with self._lock:
            self._readers.append(_Endpoint(ros_name, reader))
        self.announce()
        return reader

    @staticmethod
    def matched_count(endpoint) -> int:
        """How many remote endpoints a writer (its subscribers) or a reader (its
        publishers) of this node is matched with."""
        from cyclonedds.pub import DataWriter

        if isinstance(endpoint, DataWriter):
            return len(endpoint.get_matched_subscriptions())
        return len(endpoint.get_matched_publications())

    # -- graph

    def entities_info(self) -> rmw_dds_common.ParticipantEntitiesInfo:
        """This participant's ROS graph entry: its node and the node's endpoints."""
        with self._lock:
            node = rmw_dds_common.NodeEntitiesInfo(
                node_namespace=self.namespace,
                node_name=self.name,
                reader_gid_seq=[_gid(e.entity) for e in self._readers],
                writer_gid_seq=[_gid(e.entity) for e in self._writers],
            )
        return rmw_dds_common.ParticipantEntitiesInfo(
            gid=_gid(self.participant), node_entities_info_seq=[node]
        )

    def announce(self) -> None:
        """Publishes this node's graph entry on `ros_discovery_info` (latched)."""
        self._discovery_writer.write(self.entities_info())

    def discovered_nodes(self) -> set[str]:
        """Fully qualified names of the nodes other participants announce."""
        own = self.participant.get_guid().bytes
        for sample in self._discovery_reader.take(N=256):
            if not isinstance(sample, rmw_dds_common.ParticipantEntitiesInfo):
                continue  # an invalid-data sample (writer disposed or gone)
            key = bytes(sample.gid.data)
            if key == own:
                continue
            self._peers[key] = [
                (n.node_namespace.rstrip("/") + "/" + n.node_name)
                for n in sample.node_entities_info_seq
            ]
            self._peer_writers[key] = [
                (
                    n.node_namespace.rstrip("/") + "/" + n.node_name,
                    frozenset(bytes(g.data)[:16] for g in n.writer_gid_seq),
                )
                for n in sample.node_entities_info_seq
            ]
        return {name for names in self._peers.values() for name in names}

    def writers_of(self, node: str) -> frozenset[bytes]:
        """The writer GUIDs (16 bytes) that the node named `node` (fully
        qualified) announces on ros_discovery_info; empty while unknown."""
        self.discovered_nodes()
        return frozenset(
            g for peers in self._peer_writers.values() for n, gs in peers if n == node for g in gs
        )

    def node_of_writer(self, guid: bytes) -> str | None:
        """The announced node that owns writer `guid`, if any does."""
        for peers in self._peer_writers.values():
            for n, gs in peers:
                if guid[:16] in gs:
                    return n
        return None

    def close(self) -> None:
        """Leaves the graph: announces no nodes, then deletes the participant."""
        try:
            self._discovery_writer.write(
                rmw_dds_common.ParticipantEntitiesInfo(
                    gid=_gid(self.participant), node_entities_info_seq=[]
                )
            )
        finally:
            self.participant = None
            self._topics.clear()
            self._readers.clear()
            self._writers.clear()

    def __enter__(self) -> RosNode:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
