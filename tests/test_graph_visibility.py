"""What `ros2 node list` / `ros2 topic list -t` would show on a ROS 2 host:
every node of the graph under its ROS name (ros_discovery_info) and every
topic under its ROS 2 DDS name and type (DDS builtin topics), as
`cyclonedds ls` reports them."""

import os
import time

from conftest import REALTIME_FAKE_BRIDGE, NodeProcess, bridge_cmd, sim_node_cmd
from cyclonedds.builtin import (
    BuiltinDataReader,
    BuiltinTopicDcpsPublication,
    BuiltinTopicDcpsSubscription,
)

from visdyn_bridge import dds, topics


def test_every_node_and_topic_is_visible_under_its_ros2_name_and_type(rust_bin, domain_id):
    env = dict(os.environ, ROS_DOMAIN_ID=str(domain_id))
    procs = [NodeProcess(bridge_cmd(*REALTIME_FAKE_BRIDGE), env)] + [
        NodeProcess(sim_node_cmd(rust_bin(n)), env)
        for n in ("cmd_vel_node", "policy_node", "dynamics_node")
    ]
    node = dds.RosNode("graph_inspector", domain_id=domain_id)
    estimates = node.create_reader(topics.DYNAMICS)
    gates = node.create_reader(topics.TARGET_GATE)
    got_estimates, got_gates = [], {}
    pubs = BuiltinDataReader(node.participant, BuiltinTopicDcpsPublication)
    subs = BuiltinDataReader(node.participant, BuiltinTopicDcpsSubscription)
    writers: set[tuple[str, str]] = set()
    readers: set[tuple[str, str]] = set()
    nodes: set[str] = set()
    try:
        deadline = time.monotonic() + 15
        want = {"/visdyn_bridge", "/cmd_vel_node", "/policy_node", "/dynamics_node"}
        while time.monotonic() < deadline:
            got_estimates += estimates.take(N=100)
            got_gates |= {
                (g.header.stamp.sec, g.header.stamp.nanosec): g for g in gates.take(N=100)
            }
            writers |= {(s.topic_name, s.type_name) for s in pubs.take(N=500)}
            readers |= {(s.topic_name, s.type_name) for s in subs.take(N=500)}
            nodes |= node.discovered_nodes()
            if want <= nodes and len(writers) >= 10 and len(got_estimates) > 5:
                break
            time.sleep(0.1)
        time.sleep(0.5)
        writers |= {(s.topic_name, s.type_name) for s in pubs.take(N=500)}
        readers |= {(s.topic_name, s.type_name) for s in subs.take(N=500)}
    finally:
        for p in procs:
            p.stop()
        node.close()
    assert want <= nodes, nodes

    def dds_type(t):
        pkg, _, name = t.type_name.split("/")
        return f"{pkg}::msg::dds_::{name}_"

    published = {
        topics.CLOCK,
        topics.CAMERA_IMAGE,
        topics.CAMERA_INFO,
        topics.PROJECTILES,
        topics.TARGET_GATE,
        topics.ODOM,
        topics.EPISODE,
        topics.VELOCITY_TARGET,
        topics.CMD_VEL,
    }
    for t in published:
        assert (t.dds_name, dds_type(t)) in writers, f"no writer of {t.name} [{t.type_name}]"
    for t in (topics.CMD_VEL, topics.VELOCITY_TARGET, topics.CAMERA_IMAGE, topics.TARGET_GATE):
        assert (t.dds_name, dds_type(t)) in readers, f"no reader of {t.name} [{t.type_name}]"
    # No endpoint of ours speaks a type other than its topic's.
    ours = {t.dds_name: dds_type(t) for t in topics.ALL}
    wrong = {(n, ty) for n, ty in writers | readers if n in ours and ty != ours[n]}
    # ros2-client's spinner subscribes /clock as builtin_interfaces/Time (a
    # known defect, see ros2-wire.md); everything else must match.
    assert wrong <= {("rt/clock", "builtin_interfaces::msg::dds_::Time_")}, wrong

    # The pass-through estimate of a frame is that frame's truth, row for row.
    matched = 0
    for est in got_estimates:
        g = got_gates.get((est.header.stamp.sec, est.header.stamp.nanosec))
        if g is None:
            continue
        assert est.model_id == "passthrough" and est.token_dim == 9 and est.token_count == 4
        gate_row = est.tokens[27:36]
        rel = (g.relative_position.x, g.relative_position.y, g.relative_position.z)
        assert all(abs(a - b) < 1e-5 for a, b in zip(gate_row[:3], rel, strict=True))
        assert abs(gate_row[6] - g.distance) < 1e-5
        matched += 1
    assert matched > 0, f"{len(got_estimates)} estimates, none matched a gate message"
