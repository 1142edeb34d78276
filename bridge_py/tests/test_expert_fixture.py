"""The Python side of the expert fixture shared with the Rust port
(nodes/visdyn_nodes/tests/fixtures/expert_situations.json; the Rust side is
nodes/visdyn_nodes/tests/expert_fixture.rs): the committed situations ->
actions are this expert's, exactly (float64), and where the port's narrower
view (the target gate only) changes the answer, the reason is a second gate
near a dodge."""

import importlib.util
import json
import math
import subprocess
import sys
from pathlib import Path

import pytest

from visdyn_bridge.sim import Expert
from visdyn_bridge.sim.course import Gate
from visdyn_bridge.sim.world import ProjectileTruth, Truth

FIXTURES = Path(__file__).resolve().parents[2] / "nodes" / "visdyn_nodes" / "tests" / "fixtures"
GENERATOR = FIXTURES / "gen_expert_fixture.py"


def generator():
    spec = importlib.util.spec_from_file_location("gen_expert_fixture", GENERATOR)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


DATA = json.loads((FIXTURES / "expert_situations.json").read_text())
CFG = generator().sim_config()


def gate(i: int, g: dict) -> Gate:
    c = CFG.course
    return Gate(
        i,
        tuple(g["centre"]),
        g["yaw"],
        g["width_m"],
        g["height_m"],
        c.bar_thickness_m,
        c.bar_depth_m,
    )


def truth(s: dict, whole_course: bool = True) -> Truth:
    course = [gate(i, g) for i, g in enumerate(DATA["courses"][str(s["seed"])])]
    target = course[s["gate_index"]]
    assert gate(s["gate_index"], s["gate"]) == target
    return Truth(
        time_s=0.0,
        drone_position=tuple(s["drone_position"]),
        drone_velocity=tuple(s["drone_velocity"]),
        drone_yaw=0.0,  # world frame: the yaw does not enter
        gate=target,
        gate_index=s["gate_index"],
        gate_count=len(course),
        course_complete=False,
        projectiles=tuple(
            ProjectileTruth(k, tuple(p["position"]), tuple(p["velocity"]), p["radius_m"])
            for k, p in enumerate(s["projectiles"])
        ),
        gates=tuple(course) if whole_course else (target,),
        post=CFG.course.post,
    )


def test_the_fixture_is_this_experts_answers_exactly():
    assert CFG.control.command_frame == "world"
    situations = DATA["situations"]
    assert len(situations) >= 200 and sum(s["dodging"] for s in situations) >= 50
    for s in situations:
        e = Expert(CFG)
        assert list(e.command(truth(s))) == s["action"], (s["seed"], s["step"])
        assert e.dodging == s["dodging"]
        assert list(e.command(truth(s, whole_course=False))) == s["action_target_gate_only"]
        assert e.dodging == s["dodging_target_gate_only"]


def test_the_target_gate_only_view_differs_only_in_dodges_next_to_a_second_gate():
    differs = [s for s in DATA["situations"] if s["differs"]]
    assert differs, "the fixture has no such situation"
    for s in DATA["situations"]:
        t = truth(s)
        near_other = [
            g
            for g in t.gates
            if g is not t.gate and math.dist(g.centre, t.drone_position) < 3.0 + g.width_m
        ]
        if s["differs"]:
            assert s["dodging"] and near_other, (s["seed"], s["step"])


def test_the_fixture_is_current_with_the_constants_it_records():
    c = DATA["config"]
    assert c["speed_cap_mps"] == CFG.control.speed_cap_mps
    assert (c["ceiling_m"], c["bar_thickness_m"], c["post"]) == (
        CFG.course.ceiling_m,
        CFG.course.bar_thickness_m,
        CFG.course.post,
    )


@pytest.mark.slow
def test_the_generator_reproduces_the_committed_fixture():
    # flies the expert again (about 10 s): the fixture is what the simulator
    # and the expert give today
    proc = subprocess.run(
        [sys.executable, str(GENERATOR), "--check"], capture_output=True, text=True
    )
    assert proc.returncode == 0, proc.stderr
