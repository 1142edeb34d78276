"""Physics sanity: the Crazyflie model, hover, and the velocity loop."""

import math

import numpy as np
import pybullet as p
import pytest

from visdyn_bridge.sim import SimConfig, World, with_overrides
from visdyn_bridge.sim.quadrotor import (
    CF2X,
    PROP_XY,
    URDF_PATH,
    YAW_SIGN,
    body_wrench,
    cf2x_urdf_text,
)

LEVEL = (1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0)


def quiet_config(**extra) -> SimConfig:
    """No projectiles, no camera, large bounds, yaw held: a clean flight lab."""
    return with_overrides(
        SimConfig(),
        {
            "projectiles.enabled": False,
            "camera.enabled": False,
            "course.bounds_margin_m": 20.0,
            "control.yaw_mode": "fixed",
            **extra,
        },
    )


def test_the_derived_figures_match_the_published_crazyflie_numbers():
    assert CF2X.hover_rpm == pytest.approx(14468, abs=2)
    assert CF2X.max_rpm == pytest.approx(21703, abs=3)
    assert CF2X.max_thrust_n == pytest.approx(0.595, abs=0.001)
    assert math.hypot(*PROP_XY[0]) == pytest.approx(CF2X.arm_m, abs=2e-4)


def test_the_shipped_urdf_is_the_generated_one_and_loads_with_its_inertia():
    assert URDF_PATH.read_text() == cf2x_urdf_text()
    c = p.connect(p.DIRECT)
    try:
        body = p.loadURDF(
            str(URDF_PATH),
            flags=p.URDF_USE_INERTIA_FROM_FILE | p.URDF_USE_IMPLICIT_CYLINDER,
            physicsClientId=c,
        )
        info = p.getDynamicsInfo(body, -1, physicsClientId=c)
        assert info[0] == pytest.approx(CF2X.mass_kg)
        assert info[2] == pytest.approx((CF2X.ixx, CF2X.iyy, CF2X.izz))
        shape = p.getCollisionShapeData(body, -1, physicsClientId=c)[0]
        assert shape[2] == p.GEOM_CYLINDER
        assert shape[3][:2] == pytest.approx((CF2X.collision_length_m, CF2X.collision_radius_m))
    finally:
        p.disconnect(c)


def test_the_centre_of_mass_wrench_equals_the_four_propeller_forces():
    rpm = (15000.0, 14000.0, 16000.0, 13500.0)
    force, torque = body_wrench(rpm, LEVEL, (0.0, 0.0, 0.0), 2.0, None, False, False)
    thrusts = [CF2X.kf * r * r for r in rpm]
    # torque = sum r_i x F_i with F_i = (0, 0, f_i) at (x_i, y_i, 0), plus the drag torques
    tx = sum(y * f for (_, y), f in zip(PROP_XY, thrusts, strict=True))
    ty = sum(-x * f for (x, _), f in zip(PROP_XY, thrusts, strict=True))
    tz = sum(s * CF2X.km * r * r for s, r in zip(YAW_SIGN, rpm, strict=True))
    assert force == pytest.approx((0.0, 0.0, sum(thrusts)))
    assert torque == pytest.approx((tx, ty, tz))
    # more thrust on the left props (y > 0) rolls right-side up: +x torque
    _, t_left = body_wrench((14000, 14000, 15000, 15000), LEVEL, (0, 0, 0), 2.0, None, False, False)
    assert t_left[0] > 0.0


def test_drag_opposes_body_velocity_with_the_published_coefficients():
    rpm = (CF2X.hover_rpm,) * 4
    force, _ = body_wrench(rpm, LEVEL, (2.0, 0.0, -1.0), 2.0, None, True, False)
    omega = 4 * CF2X.hover_rpm * 2 * math.pi / 60
    assert force[0] == pytest.approx(-CF2X.drag_xy * omega * 2.0)
    assert force[2] == pytest.approx(CF2X.weight_n + CF2X.drag_z * omega * 1.0)


def _open_loop_hover(ground_effect: bool, height: float, seconds: float) -> list[float]:
    c = p.connect(p.DIRECT)
    try:
        p.setGravity(0, 0, -CF2X.g, physicsClientId=c)
        p.setTimeStep(1 / 240, physicsClientId=c)
        body = p.loadURDF(
            str(URDF_PATH), (0, 0, height), flags=p.URDF_USE_INERTIA_FROM_FILE, physicsClientId=c
        )
        p.changeDynamics(body, -1, linearDamping=0, angularDamping=0, physicsClientId=c)
        rpm = (CF2X.hover_rpm,) * 4
        zs = []
        for _ in range(int(seconds * 240)):
            pos, q = p.getBasePositionAndOrientation(body, physicsClientId=c)
            vel, _ = p.getBaseVelocity(body, physicsClientId=c)
            m = p.getMatrixFromQuaternion(q)
            f, t = body_wrench(rpm, m, vel, pos[2], None, True, ground_effect)
            p.applyExternalForce(body, -1, f, (0, 0, 0), p.LINK_FRAME, physicsClientId=c)
            p.applyExternalTorque(body, -1, t, p.LINK_FRAME, physicsClientId=c)
            p.stepSimulation(physicsClientId=c)
            zs.append(p.getBasePositionAndOrientation(body, physicsClientId=c)[0][2])
        return zs
    finally:
        p.disconnect(c)


def test_hover_rpm_on_all_four_motors_holds_altitude_exactly_without_ground_effect():
    zs = _open_loop_hover(ground_effect=False, height=1.0, seconds=2.0)
    assert max(abs(z - 1.0) for z in zs) < 1e-6


def test_ground_effect_lifts_a_hovering_drone_near_the_ground_but_not_at_one_metre():
    high = _open_loop_hover(ground_effect=True, height=1.0, seconds=1.0)
    low = _open_loop_hover(ground_effect=True, height=0.06, seconds=1.0)
    assert abs(high[-1] - 1.0) < 0.005
    assert low[-1] - 0.06 > 0.05  # a real cushion close to the ground


def _fly(world: World, commands) -> list[tuple]:
    states = []
    for cmd in commands:
        r = world.step(cmd)
        states.append((world.pos, world.vel, world.rot))
        assert not r.terminated, r.info
    return states


def test_the_closed_loop_hovers_in_place_for_five_seconds():
    w = World(quiet_config())
    try:
        w.reset(0)
        start = w.pos
        states = _fly(w, [(0.0, 0.0, 0.0)] * 150)
        dev = [math.dist(s[0], start) for s in states]
        assert max(dev) < 0.02
        assert abs(states[-1][0][2] - start[2]) < 0.01
    finally:
        w.close()


STEP_SETTLE_S = 1.0  # stated: within +-10% of the command by 1.0 s after the step
STEP_OVERSHOOT = 0.20  # stated: at most 20% overshoot (measured ~14.5%)


def test_a_two_metre_per_second_step_settles_within_a_second_with_under_20_percent_overshoot():
    w = World(quiet_config())
    try:
        w.reset(0)
        cmd = 2.0
        states = _fly(w, [(0.0, cmd, 0.0)] * 75)  # lateral: away from the course
        vy = np.array([s[1][1] for s in states])
        overshoot = (vy.max() - cmd) / cmd
        outside = np.nonzero(np.abs(vy - cmd) > 0.10 * cmd)[0]
        settle_s = (outside[-1] + 1) / 30.0
        assert 0.0 < overshoot <= STEP_OVERSHOOT, overshoot
        assert settle_s <= STEP_SETTLE_S, settle_s
        # steady state a few % low: body drag, and the DSL velocity mode has no integral
        assert abs(vy[-15:].mean() - cmd) < 0.05 * cmd
        z = np.array([s[0][2] for s in states])
        assert np.abs(z - 1.0).max() < 0.05  # altitude held while accelerating
    finally:
        w.close()


def test_a_vertical_step_is_faster_than_a_horizontal_one():
    w = World(quiet_config())
    try:
        w.reset(0)
        states = _fly(w, [(0.0, 0.0, 1.0)] * 30)
        vz = np.array([s[1][2] for s in states])
        outside = np.nonzero(np.abs(vz - 1.0) > 0.05)[0]
        assert (outside[-1] + 1) / 30.0 <= 0.5
        assert vz.max() <= 1.2
    finally:
        w.close()


def test_the_speed_cap_bounds_the_flown_speed():
    w = World(quiet_config())
    try:
        w.reset(0)
        cap = w.config.control.speed_cap_mps
        states = _fly(w, [(-cap, cap, 0.0)] * 60)  # norm 4.2 m/s asked, capped to 3
        speeds = [math.hypot(*s[1]) for s in states]
        assert max(speeds) < cap * 1.25
        assert speeds[-1] == pytest.approx(cap, rel=0.08)
    finally:
        w.close()


def test_a_world_used_as_a_context_manager_disconnects_its_client_on_exit():
    with World(quiet_config()) as w:
        w.reset(0)
        client = w.client
        assert p.isConnected(physicsClientId=client)
    assert w.client == -1 and not p.isConnected(physicsClientId=client)
    w.close()  # closing twice is harmless
