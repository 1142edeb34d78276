"""Projectiles: ballistics against the closed form, launching, removal, hits."""

import math

import numpy as np
import pybullet as p
import pytest

from visdyn_bridge.sim import ProjectileConfig, SimConfig, World, with_overrides
from visdyn_bridge.sim.projectiles import (
    GRAVITY,
    LaunchPlan,
    ProjectileSet,
    ballistic_position,
    ballistic_velocity,
    plan_launch,
)

DT = 1.0 / 240.0


def test_a_sphere_flies_the_closed_form_ballistic_path():
    c = p.connect(p.DIRECT)
    try:
        p.setGravity(0, 0, -GRAVITY, physicsClientId=c)
        p.setPhysicsEngineParameter(fixedTimeStep=DT, physicsClientId=c)
        ps = ProjectileSet(c, ProjectileConfig(max_in_flight=1))
        ps.reset((1, 0, 0, 1))
        launch, aim, t_flight = (0.0, 0.0, 1.0), (4.0, 1.0, 2.0), 0.8
        v0 = ballistic_velocity(launch, aim, t_flight)
        ps.launch(LaunchPlan(launch, v0, t_flight, aim), 0.0)
        pr = ps.active[0]
        n_steps = int(round(t_flight / DT))
        for n in range(1, n_steps + 1):
            p.stepSimulation(physicsClientId=c)
            ps.refresh()
            t = n * DT
            # Bullet integrates semi-implicitly (v += g dt; x += v dt): exactly
            discrete = (
                launch[0] + v0[0] * t,
                launch[1] + v0[1] * t,
                launch[2] + v0[2] * t - GRAVITY * DT * DT * n * (n + 1) / 2,
            )
            assert pr.pos == pytest.approx(discrete, abs=1e-9)
            # and the continuous closed form within its O(dt) bound g dt t / 2
            exact = ballistic_position(launch, v0, t)
            assert math.dist(pr.pos, exact) <= 0.5 * GRAVITY * DT * t + 1e-9
            assert pr.vel[2] == pytest.approx(v0[2] - GRAVITY * t, abs=1e-9)
        assert math.dist(pr.pos, aim) < 0.5 * GRAVITY * DT * t_flight + 1e-9
    finally:
        p.disconnect(c)


def test_a_throw_aims_ballistically_at_the_drone_with_the_configured_warning():
    cfg = ProjectileConfig(aim_spread_m=0.0, predicted_aim_fraction=0.0)
    rng = np.random.default_rng(1)
    drone = (2.0, -1.0, 1.2)
    heading = 0.3
    for _ in range(200):
        plan = plan_launch(cfg, rng, drone, (0.0, 0.0, 0.0), heading)
        assert plan.aim == pytest.approx(drone)
        end = ballistic_position(plan.launch_pos, plan.launch_vel, plan.flight_time_s)
        assert end == pytest.approx(drone, abs=1e-9)
        dx, dy = plan.launch_pos[0] - drone[0], plan.launch_pos[1] - drone[1]
        bearing = math.atan2(dy, dx) - heading
        assert abs((bearing + math.pi) % (2 * math.pi) - math.pi) <= math.radians(40) + 1e-9
        assert 3.0 - 1e-9 <= math.hypot(dx, dy) <= 5.0 + 1e-9
        chord = math.dist(plan.launch_pos, drone)
        assert chord / 10.0 - 1e-9 <= plan.flight_time_s <= chord / 4.0 + 1e-9


def test_a_predicted_throw_leads_a_moving_drone():
    cfg = ProjectileConfig(aim_spread_m=0.0, predicted_aim_fraction=1.0)
    plan = plan_launch(cfg, np.random.default_rng(2), (0, 0, 1), (2.0, 0.0, 0.0), 0.0)
    assert plan.aim[0] == pytest.approx(2.0 * plan.flight_time_s, rel=1e-3)


def world_with(**overrides) -> World:
    return World(
        with_overrides(
            SimConfig(),
            {"camera.enabled": False, "control.yaw_mode": "fixed", **overrides},
        )
    )


def throw_at_drone(w: World, offset=(0.0, 0.0, 0.0), speed=6.0):
    launch = (w.pos[0] + 3.0, w.pos[1], w.pos[2] + 0.3)
    aim = (w.pos[0] + offset[0], w.pos[1] + offset[1], w.pos[2] + offset[2])
    t = math.dist(launch, aim) / speed
    return w.projectiles.launch(
        LaunchPlan(launch, ballistic_velocity(launch, aim, t), t, aim), w.time_s
    )


def test_a_sphere_that_touches_the_drone_is_a_hit_that_ends_the_episode():
    w = world_with(**{"projectiles.launch_rate_hz": 0.0})
    try:
        w.reset(0)
        throw_at_drone(w)
        for _ in range(60):
            r = w.step((0.0, 0.0, 0.0))
            if r.terminated:
                break
        assert "hit" in r.events
        assert r.info["episode"]["outcome"] == "hit" and r.info["hits"] == 1
        assert r.reward <= -w.config.reward.hit_penalty + 0.5
    finally:
        w.close()


def test_a_near_miss_is_not_a_hit():
    w = world_with(**{"projectiles.launch_rate_hz": 0.0})
    try:
        w.reset(0)
        throw_at_drone(w, offset=(0.0, 0.0, 0.35))  # passes 0.35 m above the centre
        for _ in range(45):
            r = w.step((0.0, 0.0, 0.0))
            assert "hit" not in r.events and not r.terminated
        assert not w.projectiles.active  # passed and removed
    finally:
        w.close()


def test_in_penalize_mode_a_hit_costs_the_penalty_once_and_the_flight_goes_on():
    w = world_with(**{"projectiles.launch_rate_hz": 0.0, "reward.on_hit": "penalize"})
    try:
        w.reset(0)
        throw_at_drone(w)
        for _ in range(40):
            r = w.step((0.0, 0.0, 0.0))
            if "hit" in r.events:
                break
        assert "hit" in r.events and not r.terminated
        assert r.reward <= -w.config.reward.hit_penalty + 0.5
        assert not w.projectiles.active  # the sphere that hit was removed
        # the knock may well bring the drone down later (it is a 27 g drone),
        # but the hit itself is counted once and does not end the episode
        for _ in range(3):
            r = w.step((0.0, 0.0, 0.0))
            assert "hit" not in r.events
        assert w.stats.hits == 1
    finally:
        w.close()


def test_never_more_than_p_max_in_flight_and_spent_spheres_are_removed():
    w = world_with(
        **{
            "projectiles.launch_rate_hz": 50.0,
            "projectiles.first_launch_s": 0.0,
            "reward.on_hit": "penalize",
        }
    )
    try:
        w.reset(1)
        counts = []
        for _ in range(150):
            r = w.step((0.0, 0.0, 0.0))
            counts.append(len(w.projectiles.active))
            mask = r.observation.privileged_mask
            assert mask[:3].sum() == counts[-1] and mask[3] == 1.0
            if r.terminated:
                break
        assert max(counts) == 3
        assert w.stats.projectiles_launched > 6  # spheres keep being recycled
    finally:
        w.close()


def test_the_privileged_rows_hold_the_spheres_nearest_first_relative_to_the_drone():
    w = world_with(**{"projectiles.launch_rate_hz": 0.0})
    try:
        w.reset(0)
        throw_at_drone(w, offset=(0.0, 1.0, 0.0))
        launch_far = (w.pos[0] + 5.0, w.pos[1] - 2.0, 2.0)
        w.projectiles.launch(LaunchPlan(launch_far, (-1.0, 0.0, 3.0), 1.0, w.pos), w.time_s)
        r = w.step((0.0, 0.0, 0.0))
        rows = r.observation.privileged.reshape(-1, 9)
        assert r.observation.privileged_mask.tolist() == [1.0, 1.0, 0.0, 1.0]
        assert rows[0, 6] < rows[1, 6]
        for row in rows[:2]:
            pr = min(w.projectiles.active, key=lambda q: abs(math.dist(q.pos, w.pos) - row[6]))
            assert row[:3] == pytest.approx(np.subtract(pr.pos, w.pos), abs=1e-5)
            assert row[3:6] == pytest.approx(np.subtract(pr.vel, w.vel), abs=1e-5)
            assert row[6] == pytest.approx(np.linalg.norm(row[:3]), abs=1e-5)
        assert np.all(rows[2] == 0.0)
    finally:
        w.close()


def test_the_track_row_lists_the_observations_projectiles_by_id_in_row_order():
    """World.track_row (anticipation labels) names the projectile behind each
    privileged row: same order, its id and world position, whether the camera
    sees it; the drone's position and the rows' frame yaw first."""
    from visdyn_bridge.sim.world import TRACK_HEAD, TRACK_WIDTH

    cfg = with_overrides(
        SimConfig(),
        {"control.command_frame": "heading", "projectiles.launch_rate_hz": 3.0},
    )
    with World(cfg) as w:
        obs = w.reset(seed=11)
        seen = 0
        for _ in range(150):
            res = w.step((1.0, 0.0, 0.0))
            obs = res.observation
            row = w.track_row()
            assert len(row) == TRACK_HEAD + TRACK_WIDTH * w.p_max
            assert row[:3] == pytest.approx(w.pos) and row[3] == pytest.approx(w.yaw)
            by_id = {pr.projectile_id: pr for pr in w.projectiles.active}
            for j in range(w.p_max):
                e = row[TRACK_HEAD + TRACK_WIDTH * j : TRACK_HEAD + TRACK_WIDTH * (j + 1)]
                present = obs.privileged_mask[j] > 0.5
                assert (e[0] >= 0) == present
                if not present:
                    continue
                pr = by_id[int(e[0])]
                assert e[1:4] == pytest.approx(pr.pos)
                rel = np.array(pr.pos) - np.array(w.pos)
                dist = obs.privileged[9 * j + 6]
                assert float(np.linalg.norm(rel)) == pytest.approx(dist, abs=1e-4)
                assert e[4] == float(w.camera.in_view(w.pos, w.rot, pr.pos))
                seen += 1
            if res.terminated or res.truncated:
                break
        assert seen > 0, "no projectile was in flight: the check checked nothing"
