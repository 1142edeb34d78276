"""A clean run logs nothing alarming: the Rust nodes of a lockstep flight
(fake world) and the recorder and the view node beside them start, fly, and stop on SIGTERM with
exit code 0 and without one ERROR or WARN line in their logs (the DDS stack's
known false alarms, `visdyn_ros::logging::KNOWN_NOISE`, are left out; the
shutdown order of `NodeRuntime::stop` avoids the others). A user can then
tell a clean run from a broken one by the log alone."""

import json
import os
import re
import subprocess
import sys
import time

from conftest import NodeProcess, sim_node_cmd


def test_a_clean_flight_and_exit_log_no_error_or_warning(rust_bin, domain_id, tmp_path):
    env = dict(os.environ, ROS_DOMAIN_ID=str(domain_id))
    env.pop("RUST_LOG", None)  # the nodes' own default filter, as a user runs them
    nodes = {
        "cmd_vel_node": NodeProcess(sim_node_cmd(rust_bin("cmd_vel_node")), env),
        "policy_node": NodeProcess(sim_node_cmd(rust_bin("policy_node")), env),
        "recorder_node": NodeProcess(
            sim_node_cmd(rust_bin("recorder_node"), f"output:={tmp_path / 'bag'}"), env
        ),
        # the live view with nobody watching (port 0: any free one)
        "view_node": NodeProcess(sim_node_cmd(rust_bin("view_node"), "port:=0"), env),
    }
    board = tmp_path / "board.json"
    try:
        time.sleep(1.0)
        res = subprocess.run(
            [sys.executable, "-m", "visdyn_bridge.bridge_node", "--ros-args",
             "-p", "fake_world:=true", "-p", "seed:=3", "-p", "episodes:=1",
             "-p", "lockstep_timeout_s:=6.0", "-p", f"scoreboard_path:={board}"],
            env=env, capture_output=True, text=True, timeout=120,
        )  # fmt: skip
        assert res.returncode == 0, res.stderr[-3000:]
        assert json.loads(board.read_text())[0]["steps"] > 0
    finally:
        codes = {name: n.stop() for name, n in nodes.items()}
    for name, n in nodes.items():
        log = re.sub(r"\x1b\[[0-9;]*m", "", n.log_text())  # colours, if any
        assert codes[name] == 0, f"{name} exited {codes[name]}:\n{log[-3000:]}"
        bad = [line for line in log.splitlines() if " ERROR " in line or " WARN " in line]
        assert bad == [], f"{name} logged:\n" + "\n".join(bad[:20])
