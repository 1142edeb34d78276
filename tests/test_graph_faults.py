"""Fault tests on the real-time graph (fake world, wall clock): kill the
policy node mid-flight and the drone hovers within the timeout while the
bridge keeps running; restart it and the flight resumes."""

import os
import time

from conftest import REALTIME_FAKE_BRIDGE, NodeProcess, bridge_cmd, sim_node_cmd

from visdyn_bridge import dds, topics


def test_killing_the_policy_makes_the_drone_hover_and_a_restart_resumes(rust_bin, domain_id):
    env = dict(os.environ, ROS_DOMAIN_ID=str(domain_id))
    bridge = NodeProcess(bridge_cmd(*REALTIME_FAKE_BRIDGE), env)
    cmd_vel = NodeProcess(sim_node_cmd(rust_bin("cmd_vel_node")), env)
    policy = NodeProcess(sim_node_cmd(rust_bin("policy_node")), env)
    node = dds.RosNode("fault_observer", domain_id=domain_id)
    cmds = node.create_reader(topics.CMD_VEL)

    def watch(seconds, until=None):
        """Commands for `seconds`, or until one satisfies `until` (startup and
        discovery take longer on a loaded machine: that is not what is tested)."""
        out, end = [], time.monotonic() + seconds
        while time.monotonic() < end:
            new = [(time.monotonic(), c.linear.x) for c in cmds.take(N=100)]
            out += new
            if until is not None and any(until(vx) for _, vx in new):
                break
            time.sleep(0.005)
        return out

    def forward(vx):
        return vx > 0.5

    try:
        flying = watch(30.0, until=forward)
        assert any(forward(vx) for _, vx in flying), "the expert flies forward"
        policy.proc.kill()
        policy.proc.wait()
        killed_at = time.monotonic()
        after = watch(1.0)
        hover = [t for t, vx in after if vx == 0.0]
        assert hover, "hover after the policy died"
        # Timeout 0.1 s, one 30 Hz tick, the rate limit down from <= 3 m/s at 15 m/s^2
        # (0.2 s): commands reach zero well within 0.5 s.
        assert hover[0] - killed_at < 0.5, hover[0] - killed_at
        assert all(vx == 0.0 for t, vx in after if t > hover[0])
        assert bridge.proc.poll() is None, "the bridge keeps running"
        policy = NodeProcess(sim_node_cmd(rust_bin("policy_node")), env)
        resumed = watch(30.0, until=forward)
        assert any(forward(vx) for _, vx in resumed), (
            f"the flight resumes after a restart: {resumed[-5:]}\n{policy.log_text()[-1500:]}"
        )
    finally:
        codes = {
            n: p.stop() for n, p in (("policy", policy), ("cmd_vel", cmd_vel), ("bridge", bridge))
        }
        node.close()
    assert codes["cmd_vel"] == 0
