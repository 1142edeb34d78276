"""Fault tests on the real-time graph (fake world, wall clock): kill the
policy node mid-flight and the drone hovers within the timeout while the
bridge keeps running; restart it and the flight resumes."""

import os
import subprocess
import sys
import tempfile
import time

from visdyn_bridge import dds, topics


def start(args, env):
    log = tempfile.TemporaryFile(mode="w+")
    return subprocess.Popen(args, env=env, stdout=subprocess.DEVNULL, stderr=log, text=True), log


def test_killing_the_policy_makes_the_drone_hover_and_a_restart_resumes(rust_bin, domain_id):
    env = dict(os.environ, ROS_DOMAIN_ID=str(domain_id))
    bridge, bridge_log = start(
        [
            sys.executable,
            "-m",
            "visdyn_bridge.bridge_node",
            "--ros-args",
            "-p",
            "fake_world:=true",
            "-p",
            "mode:=realtime",
            "-p",
            "time_limit_s:=60.0",
        ],
        env,
    )
    sim = ["--ros-args", "-p", "use_sim_time:=true"]  # the bridge publishes /clock
    cmd_vel, _ = start([str(rust_bin("cmd_vel_node")), *sim], env)
    policy, _ = start([str(rust_bin("policy_node")), *sim], env)
    node = dds.RosNode("fault_observer", domain_id=domain_id)
    cmds = node.create_reader(topics.CMD_VEL)

    def watch(seconds):
        out, end = [], time.monotonic() + seconds
        while time.monotonic() < end:
            out += [(time.monotonic(), c.linear.x) for c in cmds.take(N=100)]
            time.sleep(0.005)
        return out

    try:
        flying = watch(2.0)
        assert any(vx > 0.5 for _, vx in flying), "the expert flies forward"
        policy.kill()
        policy.wait()
        killed_at = time.monotonic()
        after = watch(1.0)
        hover = [t for t, vx in after if vx == 0.0]
        assert hover, "hover after the policy died"
        # Timeout 0.1 s, one 30 Hz tick, the rate limit down from <= 3 m/s at 15 m/s^2
        # (0.2 s): commands reach zero well within 0.5 s.
        assert hover[0] - killed_at < 0.5, hover[0] - killed_at
        assert all(vx == 0.0 for t, vx in after if t > hover[0])
        assert bridge.poll() is None, "the bridge keeps running"
        policy, policy_log = start([str(rust_bin("policy_node")), *sim], env)
        resumed = watch(3.0)
        policy_log.seek(0)
        assert any(vx > 0.5 for _, vx in resumed), (
            f"the flight resumes after a restart: {resumed[-5:]}\n{policy_log.read()[-1500:]}"
        )
    finally:
        for p in (policy, cmd_vel, bridge):
            if p.poll() is None:
                p.terminate()
        for p in (policy, cmd_vel, bridge):
            try:
                p.wait(timeout=10)
            except subprocess.TimeoutExpired:
                p.kill()
        node.close()
    assert cmd_vel.returncode == 0
