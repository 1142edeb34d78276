"""The human pilot's node (bridge_py/visdyn_bridge/teleop.py): its control
mapping, and a scripted "pilot" flying the fake world in real time through
cmd_vel_node with a window nobody sees (SDL's dummy video driver)."""

import json
import math
import os
import subprocess
import sys
import time

import pytest
from conftest import REALTIME_FAKE_BRIDGE, NodeProcess, bridge_cmd, sim_node_cmd, teleop_cmd

from visdyn_bridge.teleop import (
    PilotInput,
    ScriptedInput,
    TeleopError,
    parse_params,
    world_velocity,
)


def test_forward_is_where_the_camera_looks_and_diagonals_are_not_faster():
    fwd = world_velocity(PilotInput(forward=1.0), math.pi / 2, 1.5, 1.0, 3.0)
    assert fwd == pytest.approx((0.0, 1.5, 0.0), abs=1e-12)
    diag = world_velocity(PilotInput(forward=1.0, left=1.0, fast=True), 0.0, 1.5, 1.0, 3.0)
    assert math.hypot(diag[0], diag[1]) == pytest.approx(3.0)
    assert diag[0] > 0 and diag[1] > 0  # forward and to the left (ENU, yaw 0 = +x)
    up = world_velocity(PilotInput(up=-1.0), 0.0, 1.5, 1.0, 3.0)
    assert up == (0.0, 0.0, -1.0)


def test_bad_controller_values_never_make_a_non_finite_or_oversized_command():
    for inp in (
        PilotInput(forward=float("nan"), left=float("inf"), up=-float("inf")),
        PilotInput(forward=7.0, left=-9.0, up=3.0, fast=True),
    ):
        v = world_velocity(inp, float("nan"), 1.5, 1.0, 3.0)
        assert all(math.isfinite(x) for x in v)
        assert math.hypot(v[0], v[1]) <= 3.0 + 1e-9 and abs(v[2]) <= 1.0
    assert world_velocity(PilotInput(forward=1.0, stop=True), 0.0, 1.5, 1.0, 3.0) == (0, 0, 0)


def test_keys_map_to_axes():
    inp = PilotInput.from_keys({"w", "d", "up", "shift"})
    assert (inp.forward, inp.left, inp.up, inp.fast) == (1.0, -1.0, 1.0, True)
    assert PilotInput.from_keys({"w", "s"}).forward == 0.0


def test_a_script_is_checked_and_replays_keys_over_episode_time():
    s = ScriptedInput([{"until_s": 1.0, "keys": ["w"]}, {"until_s": 2.0, "keys": ["a"]}])
    assert s.keys_at(0.5) == {"w"} and s.keys_at(1.5) == {"a"} and s.keys_at(9.0) == set()
    with pytest.raises(TeleopError, match=r"script\[1\].until_s"):
        ScriptedInput([{"until_s": 1.0, "keys": []}, {"until_s": 1.0, "keys": []}])
    with pytest.raises(TeleopError, match=r"unknown keys \['x'\]"):
        ScriptedInput([{"until_s": 1.0, "keys": ["x"]}])


def test_bad_parameters_are_named():
    with pytest.raises(ValueError, match="parameter input"):
        parse_params(["--ros-args", "-p", "input:=joystick"])
    with pytest.raises(ValueError, match="parameter speed_mps"):
        parse_params(["--ros-args", "-p", "speed_mps:=-1.0"])
    with pytest.raises(ValueError, match="script_path"):
        parse_params(["--ros-args", "-p", "input:=script"])


def test_a_scripted_pilot_flies_the_fake_course_in_real_time_and_each_run_is_logged(
    rust_bin, domain_id, tmp_path
):
    env = dict(
        os.environ, ROS_DOMAIN_ID=str(domain_id), SDL_VIDEODRIVER="dummy", SDL_AUDIODRIVER="dummy"
    )
    script = tmp_path / "pilot.json"
    # full speed straight ahead along +x: seed 15's three fake gates sit 0.19, -0.16 and
    # 0.07 m to the side of that line, inside their 0.4 m half-openings
    script.write_text(json.dumps([{"until_s": 30.0, "keys": ["w", "shift"]}]))
    run_log = tmp_path / "human.jsonl"
    board = tmp_path / "board.json"
    cmd_vel = NodeProcess(sim_node_cmd(rust_bin("cmd_vel_node")), env)
    teleop = NodeProcess(
        teleop_cmd(
            "input:=script",
            f"script_path:={script}",
            f"run_log_path:={run_log}",
            "pilot:=test_script",
            "realtime_factor:=2.0",
            "episodes:=1",
        ),
        env,
    )
    try:
        time.sleep(1.5)  # discovery
        params = [p for p in REALTIME_FAKE_BRIDGE if not p.startswith("time_limit_s")]
        bridge = subprocess.run(
            bridge_cmd(
                *params,
                "time_limit_s:=12.0",
                "realtime_factor:=2.0",
                "seed:=15",
                f"scoreboard_path:={board}",
            ),
            env=env,
            capture_output=True,
            text=True,
            timeout=60,
        )
        assert bridge.returncode == 0, bridge.stderr[-2000:]
        deadline = time.monotonic() + 10
        while teleop.proc.poll() is None and time.monotonic() < deadline:
            time.sleep(0.1)
        assert teleop.proc.poll() == 0, teleop.log_text()[-2000:]
    finally:
        teleop.stop()
        cmd_vel.stop()
    [record] = json.loads(board.read_text())
    assert record["realtime_factor"] == 2.0 and record["mode"] == "realtime"
    assert record["outcome"] == "success", record
    assert record["gates_passed"] == record["gate_count"] == 3
    [run] = [json.loads(line) for line in run_log.read_text().splitlines()]
    assert run["pilot"] == "test_script" and run["input"] == "script"
    assert run["seed"] == 15 and run["outcome"] == "success" and run["gates_passed"] == 3
    assert run["realtime_factor"] == 2.0
    assert run["time_s"] == pytest.approx(record["time_s"], abs=0.1)
    assert run["mean_time_between_gates_s"] > 0


def test_the_teleop_launch_records_every_run_as_a_bag_and_logs_it(domain_id, tmp_path):
    """visdyn_teleop.launch.yaml end to end: cmd_vel_node, recorder, the scripted
    pilot and the real-time fake-world bridge; the run is in the pilot's run log
    and in a bag whose episode events and velocity targets an outside reader reads."""
    from conftest import ROOT

    env = dict(
        os.environ, ROS_DOMAIN_ID=str(domain_id), SDL_VIDEODRIVER="dummy", SDL_AUDIODRIVER="dummy"
    )
    script = tmp_path / "pilot.json"
    script.write_text(json.dumps([{"until_s": 30.0, "keys": ["w", "shift"]}]))
    run_dir = tmp_path / "human"
    res = subprocess.run(
        [
            sys.executable,
            "-m",
            "visdyn_bridge.launch",
            str(ROOT / "ros_ws/src/visdyn_bringup/launch/visdyn_teleop.launch.yaml"),
            "pilot:=robot",
            "seed:=15",
            "episodes:=1",
            "realtime_factor:=2.0",
            "input:=script",
            f"script_path:={script}",
            f"run_dir:={run_dir}",
            "fake_world:=true",
        ],
        env=env,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert res.returncode == 0, res.stdout[-3000:] + res.stderr[-3000:]
    [run] = [json.loads(line) for line in (run_dir / "robot.jsonl").read_text().splitlines()]
    assert (run["seed"], run["outcome"], run["realtime_factor"]) == (15, "success", 2.0)
    [bag] = list((run_dir / "bags").iterdir())
    assert bag.name == "robot_nominal_seed15_x2.0"
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    events, targets = [], 0
    for path in sorted(bag.glob("*.mcap")):
        with open(path, "rb") as f:
            reader = make_reader(f, decoder_factories=[DecoderFactory()])
            for _s, ch, _m, msg in reader.iter_decoded_messages(
                topics=["/visdyn/episode", "/visdyn/velocity_target"]
            ):
                if ch.topic == "/visdyn/episode":
                    events.append((msg.event, msg.outcome))
                else:
                    targets += 1
    assert events[0][0] == 0 and events[-1] == (4, "success"), events
    assert targets > 20, "the pilot's targets are in the bag"
