"""research/0041: where the next gate is at the moment the previous one is
passed, in flights under the command yaw (bags: /odom and
/visdyn/target_gate, truth, recorded): per pass, the new target's azimuth from
the camera axis, and whether its centre is inside the 60 deg view. A pilot
that sees only the camera cannot know where a gate outside the view is.

    python research/0041-retrain/next_gate_at_pass.py runs/rollouts/NAME/*/*.mcap
"""

import math
import sys

from mcap.reader import make_reader

from visdyn_bridge.msgs import nav_msgs, visdyn_msgs


def passes(path):
    r = make_reader(open(path, "rb"))
    odom, last = None, None
    out = []
    for _sch, ch, m in r.iter_messages(topics=["/odom", "/visdyn/target_gate"]):
        if ch.topic == "/odom":
            odom = nav_msgs.Odometry.deserialize(m.data)
            continue
        if odom is None:
            continue
        g = visdyn_msgs.Gate.deserialize(m.data)
        here = (round(g.pose.position.x, 3), round(g.pose.position.y, 3))
        changed = last is not None and here != last and not g.course_complete
        first_of_episode = last is None
        last = None if g.course_complete else here
        if not changed or first_of_episode:
            continue
        p, q = odom.pose.pose.position, odom.pose.pose.orientation
        yaw = math.atan2(2 * (q.w * q.z + q.x * q.y), 1 - 2 * (q.y * q.y + q.z * q.z))
        dx, dy = g.pose.position.x - p.x, g.pose.position.y - p.y
        fx = math.cos(yaw) * dx + math.sin(yaw) * dy
        fy = -math.sin(yaw) * dx + math.cos(yaw) * dy
        out.append(abs(math.degrees(math.atan2(fy, fx))))
    return out


allaz = []
for p in sys.argv[1:]:
    az = passes(p)
    allaz += az
    inv = sum(a < 30 for a in az)
    print(f"{'/'.join(p.split('/')[-3:-1])}: passes {len(az)}, next gate in view {inv}/{len(az)}")
allaz.sort()
n = len(allaz)
print(
    f"all: passes {n}, next gate in view {sum(a < 30 for a in allaz) / n:.2f}, "
    f"|az| median {allaz[n // 2]:.0f} deg, p90 {allaz[int(0.9 * n)]:.0f} deg, "
    f"within 45 deg {sum(a < 45 for a in allaz) / n:.2f}"
)
