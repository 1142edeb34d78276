"""The project launcher runs the bringup launch file as `ros2 launch` would:
start order and readiness, on_exit shutdown, respawn of a killed node, clean
stop; and it refuses what it cannot run, naming it."""

import json
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from visdyn_bridge.launch import LaunchError, command, parse_launch

ROOT = Path(__file__).resolve().parents[1]
LAUNCH = ROOT / "ros_ws/src/visdyn_bringup/launch/visdyn_sim.launch.yaml"


def test_the_launch_file_parses_into_the_graph_with_arguments_applied():
    nodes = parse_launch(LAUNCH, {"seed": "7", "fake_world": "true"})
    assert [n.name for n in nodes] == [
        "cmd_vel_node",
        "dynamics_node",
        "policy_node",
        "visdyn_bridge",
    ]
    bridge = nodes[-1]
    assert bridge.shutdown_on_exit and not bridge.respawn
    assert ("seed", "7") in bridge.params and ("fake_world", "true") in bridge.params
    assert all(n.respawn for n in nodes[:3])
    cmd = command(nodes[0])
    assert cmd[-2:] == ["-p", "use_sim_time:=true"] and "--params-file" in cmd


def test_if_conditions_choose_nodes_and_the_policy_arguments_reach_the_nodes():
    names = [n.name for n in parse_launch(LAUNCH, {"record": "true", "bag": "/tmp/b"})]
    assert names[0] == "recorder_node", "the recorder starts first, so it misses nothing"
    nodes = {n.name: n for n in parse_launch(LAUNCH, {"policy": "learned", "checkpoint": "ck"})}
    assert "recorder_node" not in nodes
    assert ("policy", "learned") in nodes["policy_node"].params
    assert ("checkpoint", "ck") in nodes["dynamics_node"].params
    with pytest.raises(LaunchError, match="expected true or false"):
        parse_launch(LAUNCH, {"record": "maybe"})
    teleop = ROOT / "ros_ws/src/visdyn_bringup/launch/visdyn_teleop.launch.yaml"
    tn = {n.name: n for n in parse_launch(teleop, {"pilot": "ann", "seed": "1000"})}
    assert list(tn) == ["cmd_vel_node", "recorder_node", "teleop", "visdyn_bridge"]
    assert ("run_log_path", "runs/human/ann.jsonl") in tn["teleop"].params
    assert tn["visdyn_bridge"].shutdown_on_exit
    for n in tn.values():
        command(n)  # every executable resolves


@pytest.mark.parametrize(
    ("text", "match"),
    [
        ("launch:\n- group: {}\n", "unsupported action 'group'"),
        ("launch:\n- node: {pkg: visdyn_nodes, exec: policy_node, when: x}\n", "unsupported node"),
        ("launch:\n- node: {pkg: visdyn_nodes, exec: policy_node, name: $(var nope)}\n", "nope"),
        ("launch: 3\n", "top-level"),
    ],
)
def test_what_the_launcher_cannot_run_is_an_error_naming_it(tmp_path, text, match):
    f = tmp_path / "bad.launch.yaml"
    f.write_text(text)
    with pytest.raises(LaunchError, match=match):
        parse_launch(f, {})


def test_unknown_launch_arguments_and_executables_are_refused():
    with pytest.raises(LaunchError, match="unknown launch arguments"):
        parse_launch(LAUNCH, {"sed": "1"})
    spec = parse_launch(LAUNCH, {})[0]
    spec.exec = "no_such_node"
    with pytest.raises(LaunchError, match="no executable no_such_node"):
        command(spec)


@pytest.mark.parametrize("launch_file", ["visdyn_sim.launch.yaml", "visdyn_teleop.launch.yaml"])
@pytest.mark.parametrize("args", [["yaw_mode:=face_gate"], ["ablation:=oracle_yaw"]])
def test_the_oracle_yaw_outside_its_ablation_is_refused_before_any_node_starts(
    tmp_path, launch_file, args
):
    path = LAUNCH.parent / launch_file
    r = subprocess.run(
        [sys.executable, "-m", "visdyn_bridge.launch", str(path), *args,
         "--log-dir", str(tmp_path / "logs")],
        capture_output=True, text=True, timeout=60,
    )  # fmt: skip
    assert r.returncode == 2, r.stdout + r.stderr
    assert "node visdyn_bridge: parameter yaw_mode" in r.stderr, r.stderr
    assert "ablation:=oracle_yaw" in r.stderr
    assert not (tmp_path / "logs").exists(), "nothing was started"
    nodes = parse_launch(path, {"yaw_mode": "face_gate", "ablation": "oracle_yaw"})
    assert ("yaw_mode", "face_gate") in nodes[-1].params, "the named ablation parses"


def launch(domain_id, tmp_path, *args):
    env = dict(os.environ, ROS_DOMAIN_ID=str(domain_id))
    return subprocess.Popen(
        [
            sys.executable,
            "-m",
            "visdyn_bridge.launch",
            str(LAUNCH),
            *args,
            "--log-dir",
            str(tmp_path / "logs"),
        ],
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )


def test_the_graph_flies_from_the_launch_file_and_stops_cleanly(rust_bin, domain_id, tmp_path):
    rust_bin("policy_node")  # built
    board = tmp_path / "board.json"
    p = launch(domain_id, tmp_path, "fake_world:=true", "seed:=3", f"scoreboard_path:={board}")
    out, _ = p.communicate(timeout=120)
    assert p.returncode == 0, out
    starts = re.findall(r"started (/\w+)", out)
    assert starts == ["/cmd_vel_node", "/dynamics_node", "/policy_node", "/visdyn_bridge"]
    assert "ends the launch (on_exit: shutdown)" in out
    for name in ("cmd_vel_node", "dynamics_node", "policy_node"):
        assert f"/{name} stopped (code 0)" in out, out
    assert json.loads(board.read_text())[0]["outcome"] == "success"


def test_a_killed_node_is_reported_and_respawned(rust_bin, domain_id, tmp_path):
    rust_bin("policy_node")
    p = launch(domain_id, tmp_path, "fake_world:=true", "mode:=realtime", "episodes:=2")
    lines = []
    deadline = time.monotonic() + 60
    killed = False
    while time.monotonic() < deadline:
        line = p.stdout.readline()
        if not line:
            break
        lines.append(line)
        m = re.search(r"started /visdyn_bridge", line)
        if m and not killed:
            pid = int(re.search(r"started /policy_node \(pid (\d+)\)", "".join(lines)).group(1))
            time.sleep(1.0)
            os.kill(pid, signal.SIGKILL)
            killed = True
    p.wait(timeout=60)
    out = "".join(lines)
    assert killed, out
    assert "/policy_node exited with code -9" in out, out
    assert "respawning /policy_node" in out, out
    assert len(re.findall(r"started /policy_node", out)) == 2, out
    assert p.returncode == 0, out


def test_ctrl_c_mid_run_keeps_the_scoreboard_and_a_complete_bag(rust_bin, domain_id, tmp_path):
    rust_bin("recorder_node")
    board, bag = tmp_path / "board.json", tmp_path / "bag"
    p = launch(domain_id, tmp_path, "fake_world:=true", "mode:=realtime", "episodes:=1000",
               "time_limit_s:=0.5", "record:=true", f"bag:={bag}",
               f"scoreboard_path:={board}")  # fmt: skip
    try:
        time.sleep(8.0)  # the nodes start, a few 0.5 s episodes are flown
        assert p.poll() is None, p.communicate()[0][-3000:]
        p.send_signal(signal.SIGINT)
        out, _ = p.communicate(timeout=60)
    finally:
        if p.poll() is None:
            p.kill()
    episodes = json.loads(board.read_text())
    assert len(episodes) >= 2, out[-3000:]
    assert all(e["outcome"] for e in episodes)
    info = subprocess.run(
        [str(rust_bin("bag_info")), str(bag)], capture_output=True, text=True, timeout=30
    )
    assert info.returncode == 0, info.stderr
    summary = json.loads(info.stdout)
    assert summary["complete"], summary
    assert summary["topics"]["/visdyn/episode"] >= 2 * len(episodes) - 1, summary
