"""A live ROS 2 interop check: this process (Cyclone DDS) and the Rust node
`visdyn_wire_probe` (ros2-client) exchange a 224x224 rgb8 Image and a Twist
both ways on one domain, check every byte, and look for each other's node
name in the ROS graph. Used by `tests/test_ros2_wire_live.py` and the demo.

    python -m visdyn_bridge.wire_check --probe PATH [--domain N]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field

from visdyn_bridge import dds, topics
from visdyn_bridge.msgs import geometry_msgs, sensor_msgs, std_msgs

NAMESPACE = "/visdyn_test"
PEER = "py_wire_peer"
PROBE = "visdyn_wire_probe"
SIZE = 224


def peer_image() -> sensor_msgs.Image:
    """The image this side sends: byte i is (7 i + 3) mod 256."""
    data = bytes((i * 7 + 3) % 256 for i in range(SIZE * SIZE * 3))
    return sensor_msgs.Image(
        header=std_msgs.Header(frame_id="camera_link"),
        height=SIZE,
        width=SIZE,
        encoding="rgb8",
        is_bigendian=0,
        step=SIZE * 3,
        data=data,
    )


PEER_TWIST = geometry_msgs.Twist(
    linear=geometry_msgs.Vector3(0.5, -1.0, 2.0), angular=geometry_msgs.Vector3(0.0, 0.0, 0.25)
)
PROBE_IMAGE_BYTES = bytes((i * 13 + 1) % 256 for i in range(SIZE * SIZE * 3))
PROBE_TWIST = (1.5, -0.25, 0.125, -0.5)  # linear x, y, z and angular z


@dataclass
class ExchangeResult:
    """What each side received and saw."""

    images_ok: int = 0
    twists_ok: int = 0
    errors: list[str] = field(default_factory=list)
    saw_probe: bool = False
    probe_summary: dict = field(default_factory=dict)
    probe_returncode: int | None = None
    probe_stderr: str = ""
    elapsed_s: float = 0.0

    @property
    def ok(self) -> bool:
        return (
            self.images_ok > 0
            and self.twists_ok > 0
            and self.saw_probe
            and not self.errors
            and self.probe_returncode == 0
            and bool(self.probe_summary.get("ok"))
        )


def run_exchange(probe_path: str, domain_id: int, timeout_s: float = 25.0) -> ExchangeResult:
    """Runs the probe on `domain_id` and the exchange from this side."""
    env = dict(os.environ, ROS_DOMAIN_ID=str(domain_id))
    start = time.monotonic()
    # Logs go to a file: a pipe read only at the end can fill up and block the probe.
    log = tempfile.TemporaryFile(mode="w+")
    probe = subprocess.Popen(
        [
            probe_path,
            "--peer-node",
            PEER,
            "--namespace",
            NAMESPACE,
            "--timeout-secs",
            str(timeout_s),
        ],
        stdout=subprocess.PIPE,
        stderr=log,
        text=True,
        env=env,
    )
    result = ExchangeResult()
    node = dds.RosNode(PEER, namespace=NAMESPACE, domain_id=domain_id)
    try:
        image_out = node.create_writer(topics.CAMERA_IMAGE, f"{NAMESPACE}/image_py_to_rust")
        twist_out = node.create_writer(topics.CMD_VEL, f"{NAMESPACE}/twist_py_to_rust")
        image_in = node.create_reader(topics.CAMERA_IMAGE, f"{NAMESPACE}/image_rust_to_py")
        twist_in = node.create_reader(topics.CMD_VEL, f"{NAMESPACE}/twist_rust_to_py")
        image = peer_image()
        # Publish until the probe is done (it lingers after it got ours).
        while time.monotonic() - start < timeout_s and probe.poll() is None:
            image_out.write(image)
            twist_out.write(PEER_TWIST)
            for img in image_in.take(N=10):
                shape = (img.height, img.width, img.encoding, img.step)
                if shape != (SIZE, SIZE, "rgb8", SIZE * 3) or img.data != PROBE_IMAGE_BYTES:
                    result.errors.append(f"image from the probe differs: {shape}")
                else:
                    result.images_ok += 1
            for t in twist_in.take(N=10):
                got = (t.linear.x, t.linear.y, t.linear.z, t.angular.z)
                if got != PROBE_TWIST:
                    result.errors.append(f"twist from the probe differs: {got}")
                else:
                    result.twists_ok += 1
            if not result.saw_probe:
                result.saw_probe = f"{NAMESPACE}/{PROBE}" in node.discovered_nodes()
            time.sleep(0.1)
        out, _ = probe.communicate(timeout=15)
    finally:
        if probe.poll() is None:
            probe.kill()
            probe.communicate()
        node.close()
    lines = [json.loads(ln) for ln in out.splitlines() if ln.startswith("{")]
    result.probe_summary = lines[-1] if lines and lines[-1].get("event") == "summary" else {}
    result.probe_returncode = probe.returncode
    log.seek(0)
    result.probe_stderr = log.read()
    result.elapsed_s = time.monotonic() - start
    return result


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--probe", required=True, help="path to the visdyn_wire_probe binary")
    ap.add_argument("--domain", type=int, default=None, help="DDS domain (default ROS_DOMAIN_ID)")
    ap.add_argument("--timeout", type=float, default=25.0)
    args = ap.parse_args()
    domain = dds.domain_id_from_env() if args.domain is None else args.domain
    r = run_exchange(args.probe, domain, args.timeout)
    s = r.probe_summary
    print(f"ROS 2 wire check on domain {domain} (loopback only), {r.elapsed_s:.1f} s:")
    print(
        f"  Python (Cyclone DDS) received {r.images_ok} valid 224x224 images, {r.twists_ok} twists"
    )
    print(f"  Rust (ros2-client) received image: {s.get('got_image')}, twist: {s.get('got_twist')}")
    print(f"  Python saw node {NAMESPACE}/{PROBE}: {r.saw_probe}")
    print(f"  Rust saw nodes: {', '.join(s.get('nodes', [])) or 'none'}")
    for e in r.errors[:5]:
        print(f"  error: {e}")
    print("  result:", "OK" if r.ok else "FAILED")
    if not r.ok and r.probe_stderr:
        print(r.probe_stderr[-2000:], file=sys.stderr)
    return 0 if r.ok else 1


if __name__ == "__main__":
    sys.exit(main())
