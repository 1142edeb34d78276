"""The bridge's rclpy transport (where a ROS 2 install provides rclpy): it
speaks the same topics, types and QoS as the Cyclone DDS transport, so the
two exchange messages with identical values. Skipped where rclpy does not
import (this project's machines have no ROS 2)."""

import time

import pytest

rclpy = pytest.importorskip("rclpy", reason="rclpy needs a ROS 2 install")

from visdyn_bridge import dds, topics  # noqa: E402
from visdyn_bridge.msgs import geometry_msgs, sensor_msgs, std_msgs  # noqa: E402
from visdyn_bridge.rclpy_transport import RclpyNode  # noqa: E402


def test_rclpy_and_cyclone_transports_exchange_identical_messages(domain_id):
    a = RclpyNode("rclpy_side", domain_id=domain_id)
    b = dds.RosNode("cyclone_side", domain_id=domain_id)
    try:
        img_out = a.create_writer(topics.CAMERA_IMAGE)
        img_in = b.create_reader(topics.CAMERA_IMAGE)
        cmd_out = b.create_writer(topics.CMD_VEL)
        cmd_in = a.create_reader(topics.CMD_VEL)
        image = sensor_msgs.Image(
            header=std_msgs.Header(frame_id="camera_link"),
            height=2,
            width=2,
            encoding="rgb8",
            step=6,
            data=bytes(range(12)),
        )
        twist = geometry_msgs.Twist(linear=geometry_msgs.Vector3(1.0, -0.5, 0.25))
        got_img, got_cmd = [], []
        deadline = time.monotonic() + 10
        while time.monotonic() < deadline and not (got_img and got_cmd):
            img_out.write(image)
            cmd_out.write(twist)
            got_img += img_in.take(N=10)
            got_cmd += cmd_in.take(N=10)
            time.sleep(0.05)
        assert got_img and got_img[0] == image
        assert got_cmd and got_cmd[0] == twist
        assert "/cyclone_side" in a.discovered_nodes()
        assert "/rclpy_side" in b.discovered_nodes()
    finally:
        a.close()
        b.close()
