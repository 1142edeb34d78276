"""Gates: the pass rule, misses, crashes and the other terminations, on
scripted trajectories."""

import math

import numpy as np
import pybullet as p
import pytest

from visdyn_bridge.sim import CourseConfig, SimConfig, World, with_overrides
from visdyn_bridge.sim.course import MISS, PASS, WRONG_WAY, Gate, crossing, generate_course


def gate(yaw: float = 0.0) -> Gate:
    return Gate(0, (5.0, 1.0, 1.2), yaw, 0.8, 0.8, 0.1, 0.1)


@pytest.mark.parametrize(
    ("p0", "p1", "expected"),
    [
        ((4.9, 1.0, 1.2), (5.1, 1.0, 1.2), PASS),  # through the centre
        ((4.9, 1.35, 0.85), (5.1, 1.35, 0.85), PASS),  # near the corner, inside
        ((4.9, 1.5, 1.2), (5.1, 1.5, 1.2), MISS),  # beside the opening
        ((4.9, 1.0, 2.0), (5.1, 1.0, 2.0), MISS),  # above it
        ((4.9, 9.0, 1.2), (5.1, 9.0, 1.2), None),  # far away: not about this gate
        ((5.1, 1.0, 1.2), (4.9, 1.0, 1.2), WRONG_WAY),  # backwards through it
        ((4.0, 1.0, 1.2), (4.99, 1.0, 1.2), None),  # not yet at the plane
        ((5.0, 1.0, 1.2), (5.2, 1.0, 1.2), None),  # started on the plane: already crossed
    ],
)
def test_the_pass_rule_needs_a_forward_crossing_inside_the_opening(p0, p1, expected):
    assert crossing(gate(), p0, p1, miss_radius_m=2.0) == expected


def test_the_crossing_point_is_interpolated_between_control_steps():
    # a diagonal move that is outside the opening at both ends, inside at the plane
    assert crossing(gate(), (4.5, 0.2, 1.2), (5.5, 1.8, 1.2), 2.0) == PASS
    assert crossing(gate(), (4.5, 0.2, 1.2), (5.5, 3.0, 1.2), 2.0) == MISS


def test_a_yawed_gate_is_passed_along_its_own_normal():
    g = gate(yaw=math.pi / 2)  # passage towards +y
    assert crossing(g, (5.0, 0.9, 1.2), (5.0, 1.1, 1.2), 2.0) == PASS
    assert crossing(g, (4.9, 0.9, 1.2), (5.1, 0.9, 1.2), 2.0) is None  # along the plane
    assert crossing(g, (5.0, 1.1, 1.2), (5.0, 0.9, 1.2), 2.0) == WRONG_WAY


def test_the_course_generator_is_seeded_and_respects_its_ranges():
    cfg = CourseConfig(num_gates=8)
    a = generate_course(cfg, np.random.default_rng(7))
    b = generate_course(cfg, np.random.default_rng(7))
    c = generate_course(cfg, np.random.default_rng(8))
    assert a == b and a != c
    prev = (0.0, 0.0)
    for g in a:
        assert cfg.height_range_m[0] <= g.centre[2] <= cfg.height_range_m[1]
        spacing = math.dist(prev, g.centre[:2])
        assert cfg.spacing_range_m[0] - 1e-9 <= spacing <= cfg.spacing_range_m[1] + 1e-9
        # each gate faces away from where the drone comes from
        assert g.to_local((*prev, g.centre[2]))[0] < 0.0
        prev = g.centre[:2]


# ---------------------------------------------------------------- scripted flight


def lab(**extra) -> World:
    cfg = with_overrides(
        SimConfig(),
        {"projectiles.enabled": False, "camera.enabled": False, "time_limit_s": 15.0, **extra},
    )
    return World(cfg)


def fly_through(world: World, g: Gate, lateral: float = 0.0, vertical: float = 0.0, steps=240):
    """Carrot on the line parallel to the gate axis at (lateral, vertical) offset."""
    results = []
    for _ in range(steps):
        s, _, _ = g.to_local(world.pos)
        aim = g.to_world((s + 1.0, lateral, vertical))
        d = np.subtract(aim, world.pos)
        v = 1.5 * d / max(np.linalg.norm(d), 1e-9)
        r = world.step(v)
        results.append(r)
        if r.terminated or r.truncated or "gate_passed" in r.events or "gate_missed" in r.events:
            break
    return results


def test_flying_through_the_opening_passes_the_gate_and_pays_the_bonus():
    w = lab()
    try:
        w.reset(3)
        g0 = w.gates[0]
        results = fly_through(w, g0)
        last = results[-1]
        assert last.events == ("gate_passed",)
        assert last.reward > w.config.reward.gate_bonus - 1.0
        assert last.info["gates_passed"] == 1 and last.info["gate_index"] == 1
        assert w.stats.gate_times_s == [pytest.approx(w.time_s)]
        assert not last.terminated
        # the privileged gate row now describes gate 1
        row = last.observation.privileged.reshape(-1, 9)[-1]
        assert row[:3] == pytest.approx(np.subtract(w.gates[1].centre, w.pos), abs=1e-5)
    finally:
        w.close()


def test_flying_beside_the_gate_is_a_miss_and_the_target_stays():
    w = lab()
    try:
        w.reset(3)
        g0 = w.gates[0]
        results = fly_through(w, g0, lateral=1.0)  # clear of the frame (outer half width 0.5)
        assert results[-1].events == ("gate_missed",)
        assert w.stats.misses == 1 and w.stats.gates_passed == 0
        assert results[-1].info["gate_index"] == 0
        assert not results[-1].terminated
    finally:
        w.close()


def test_touching_the_frame_is_a_crash_that_ends_the_episode():
    w = lab()
    try:
        w.reset(3)
        g0 = w.gates[0]
        top_bar = g0.height_m / 2 + g0.bar_thickness_m / 2
        results = fly_through(w, g0, vertical=top_bar)
        last = results[-1]
        assert last.terminated and "crash" in last.events
        assert last.info["episode"]["outcome"] == "crash"
        assert last.info["episode"]["crash_with"] == "gate 0"
        assert w.stats.gates_passed == 0
        with pytest.raises(RuntimeError):
            w.step((0.0, 0.0, 0.0))
    finally:
        w.close()


def test_the_ground_is_a_crash_too():
    w = lab()
    try:
        w.reset(3)
        for _ in range(120):
            r = w.step((0.0, 0.0, -1.5))
            if r.terminated:
                break
        assert r.info["episode"]["outcome"] == "crash"
        assert r.info["episode"]["crash_with"] == "ground"
    finally:
        w.close()


def test_gates_count_only_in_order():
    w = lab()
    try:
        w.reset(3)
        g1 = w.gates[1]
        # put the drone 1.5 m before gate 1, hovering
        start = g1.to_world((-1.5, 0.0, 0.0))
        p.resetBasePositionAndOrientation(w.drone, start, w.quat, physicsClientId=w.client)
        p.resetBaseVelocity(w.drone, (0, 0, 0), (0, 0, 0), physicsClientId=w.client)
        w._read_drone()
        results = fly_through(w, g1, steps=60)
        assert all("gate_passed" not in r.events for r in results)
        assert w.stats.gates_passed == 0 and results[-1].info["gate_index"] == 0
        assert g1.to_local(w.pos)[0] > 0.0  # it did fly through gate 1
    finally:
        w.close()


def test_leaving_the_course_area_ends_the_episode_out_of_bounds():
    w = lab()
    try:
        w.reset(3)
        for _ in range(200):
            r = w.step((-3.0, 0.0, 0.0))
            if r.terminated:
                break
        assert r.info["episode"]["outcome"] == "out_of_bounds"
        assert w.pos[0] < w.bounds[0] + 0.2
    finally:
        w.close()


def test_the_time_limit_truncates_with_outcome_timeout():
    w = lab(time_limit_s=1.0)
    try:
        w.reset(3)
        for i in range(30):
            r = w.step((0.0, 0.0, 0.0))
            assert r.truncated == (i == 29) and not r.terminated
        assert r.info["episode"]["outcome"] == "timeout"
        assert r.info["episode"]["steps"] == 30
    finally:
        w.close()


def test_passing_every_gate_is_a_success_with_episode_statistics():
    w = lab(**{"course.num_gates": 2})
    try:
        w.reset(5)
        for g in w.gates:
            results = fly_through(w, g)
            assert "gate_passed" in results[-1].events
        last = results[-1]
        assert last.terminated and not last.truncated
        ep = last.info["episode"]
        assert ep["outcome"] == "success" and ep["gates_passed"] == 2
        assert len(ep["time_between_gates_s"]) == 2
        assert ep["mean_time_between_gates_s"] == pytest.approx(ep["gate_times_s"][-1] / 2)
        assert ep["seed"] == 5 and ep["config"]["course"]["num_gates"] == 2
    finally:
        w.close()
