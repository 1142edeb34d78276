"""research/0036: where the target gate is in the teacher's flights (the
bags phase 2 trains on): per bag, the share of steps the gate's centre is in
the 60 deg view, and the median / 90th percentile of its bearing |azimuth|
from the camera axis, from /odom and /visdyn/target_gate (truth, recorded).

    python research/0036-retrain/gate_in_view.py runs/rollouts/NAME/*/*.mcap
"""

import math
import sys

from mcap.reader import make_reader

from visdyn_bridge.msgs import nav_msgs, visdyn_msgs


def run(path):
    r = make_reader(open(path, "rb"))
    odom = None
    n = 0
    inv = 0
    bear = []
    for _sch, ch, m in r.iter_messages(topics=["/odom", "/visdyn/target_gate"]):
        if ch.topic == "/odom":
            odom = nav_msgs.Odometry.deserialize(m.data)
        elif odom is not None:
            g = visdyn_msgs.Gate.deserialize(m.data)
            if g.course_complete:
                continue
            p = odom.pose.pose.position
            q = odom.pose.pose.orientation
            yaw = math.atan2(2 * (q.w * q.z + q.x * q.y), 1 - 2 * (q.y * q.y + q.z * q.z))
            dx = g.pose.position.x - p.x
            dy = g.pose.position.y - p.y
            dz = g.pose.position.z - p.z
            fx = math.cos(yaw) * dx + math.sin(yaw) * dy
            fy = -math.sin(yaw) * dx + math.cos(yaw) * dy
            az = math.degrees(math.atan2(fy, fx))
            el = math.degrees(math.atan2(dz, math.hypot(fx, fy)))
            n += 1
            bear.append(abs(az))
            if fx > 0 and abs(az) < 30 and abs(el) < 30:
                inv += 1
    bear.sort()
    name = "/".join(path.split("/")[-3:-1])
    az = f"|az| median {bear[n // 2]:.1f} p90 {bear[int(n * 0.9)]:.1f}"
    print(f"{name}: steps {n}, gate in view {inv / n:.2f}, {az}")


for p in sys.argv[1:]:
    run(p)
