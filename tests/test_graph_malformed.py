"""Malformed and invalid messages on the graph's inputs are logged and
dropped; every node keeps running and the flight goes on."""

import os
import time
from dataclasses import dataclass

from conftest import REALTIME_FAKE_BRIDGE, NodeProcess, bridge_cmd, sim_node_cmd
from cyclonedds.domain import DomainParticipant
from cyclonedds.idl import IdlStruct
from cyclonedds.pub import DataWriter
from cyclonedds.topic import Topic

from visdyn_bridge import dds, topics
from visdyn_bridge.msgs import sensor_msgs, std_msgs, visdyn_msgs


def rogue_writer(dp, spec):
    """A writer that claims the topic's type but sends a Garbage payload."""

    @dataclass
    class Impostor(IdlStruct, typename=spec.type_name.replace("/msg/", "::msg::dds_::") + "_"):
        text: str = ""

    return DataWriter(dp, Topic(dp, spec.dds_name, Impostor), qos=dds.make_qos(spec.qos)), Impostor


def test_garbage_on_every_input_topic_is_dropped_and_the_graph_keeps_flying(rust_bin, domain_id):
    env = dict(os.environ, ROS_DOMAIN_ID=str(domain_id))
    procs = {
        "bridge": NodeProcess(bridge_cmd(*REALTIME_FAKE_BRIDGE, "episodes:=1000"), env),
        **{
            n: NodeProcess(sim_node_cmd(rust_bin(n)), env)
            for n in ("cmd_vel_node", "policy_node", "dynamics_node")
        },
    }
    observer = dds.RosNode("malformed_observer", domain_id=domain_id)
    cmds = observer.create_reader(topics.CMD_VEL)
    rogue = DomainParticipant(domain_id)
    attacks = [
        rogue_writer(rogue, spec)
        for spec in (
            topics.CMD_VEL,
            topics.VELOCITY_TARGET,
            topics.CAMERA_IMAGE,
            topics.PROJECTILES,
            topics.TARGET_GATE,
            topics.EPISODE,
            topics.CLOCK,
        )
    ]
    # A well-formed image whose data disagrees with height x step (invalid),
    # and an oversize projectile array: 5000 entries where max_projectiles is 3.
    bad_image = observer.create_writer(topics.CAMERA_IMAGE)
    bad_projectiles = observer.create_writer(topics.PROJECTILES)
    oversize = visdyn_msgs.ProjectileArray(
        header=std_msgs.Header(frame_id="world"),
        max_projectiles=3,
        projectiles=[visdyn_msgs.Projectile(projectile_id=i) for i in range(5000)],
    )
    try:
        time.sleep(2.0)
        end = time.monotonic() + 3.0
        while time.monotonic() < end:
            for writer, cls in attacks:
                writer.write(cls(text="x" * 100))
            bad_projectiles.write(oversize)
            bad_image.write(
                sensor_msgs.Image(
                    header=std_msgs.Header(),
                    height=64,
                    width=64,
                    encoding="rgb8",
                    step=192,
                    data=b"\x00" * 10,
                )
            )
            time.sleep(0.05)
        moving = []
        end = time.monotonic() + 3.0
        while time.monotonic() < end and not moving:
            moving = [c for c in cmds.take(N=100) if c.linear.x > 0.5]
            time.sleep(0.05)
        for name, p in procs.items():
            assert p.proc.poll() is None, f"{name} died:\n{p.log_text()[-2000:]}"
        assert moving, "the expert still flies after the garbage"
    finally:
        for p in procs.values():
            p.stop()
        observer.close()
    for name in ("cmd_vel_node", "policy_node", "dynamics_node"):
        text = procs[name].log_text()
        assert "dropped a message" in text, f"{name}:\n{text[-1500:]}"
