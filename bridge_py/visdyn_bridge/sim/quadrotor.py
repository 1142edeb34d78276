"""The Crazyflie 2.x quadrotor: constants, URDF, motor forces and torques.

Numbers are the published Crazyflie 2.x figures in
``../shared/design/sim-facts.md`` (the gym-pybullet-drones "PYB" model).
The body frame is FLU (x forward, y left, z up); propellers in the "X"
layout, numbered as in the DSL mixer:

    prop 0 at (+0.028, -0.028)  front right   (yaw torque sign -)
    prop 1 at (-0.028, -0.028)  rear right    (+)
    prop 2 at (-0.028, +0.028)  rear left     (-)
    prop 3 at (+0.028, +0.028)  front left    (+)

The four thrusts act at the propellers; applied at the centre of mass as one
force plus the equivalent torque (the same rigid-body wrench), this costs two
pybullet calls per physics step instead of five.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

ASSET_DIR = Path(__file__).resolve().parent / "assets"
URDF_PATH = ASSET_DIR / "cf2x.urdf"


@dataclass(frozen=True)
class Airframe:
    mass_kg: float = 0.027
    arm_m: float = 0.0397
    ixx: float = 1.4e-5
    iyy: float = 1.4e-5
    izz: float = 2.17e-5
    kf: float = 3.16e-10  # N / rpm^2
    km: float = 7.94e-12  # N m / rpm^2
    thrust_to_weight: float = 2.25
    prop_radius_m: float = 0.0231348
    prop_xy_m: float = 0.028
    collision_radius_m: float = 0.06
    collision_length_m: float = 0.025
    drag_xy: float = 9.1785e-7
    drag_z: float = 10.311e-7
    ground_effect_coeff: float = 11.36859
    ground_effect_min_h_m: float = 0.0378
    max_speed_kmh: float = 30.0
    g: float = 9.8

    @property
    def weight_n(self) -> float:
        return self.mass_kg * self.g

    @property
    def hover_rpm(self) -> float:
        return math.sqrt(self.weight_n / (4.0 * self.kf))

    @property
    def max_rpm(self) -> float:
        return math.sqrt(self.thrust_to_weight * self.weight_n / (4.0 * self.kf))

    @property
    def max_thrust_n(self) -> float:
        return 4.0 * self.kf * self.max_rpm**2


CF2X = Airframe()

#: Propeller positions (x, y) in the body frame, and yaw-torque signs.
PROP_XY = (
    (CF2X.prop_xy_m, -CF2X.prop_xy_m),
    (-CF2X.prop_xy_m, -CF2X.prop_xy_m),
    (-CF2X.prop_xy_m, CF2X.prop_xy_m),
    (CF2X.prop_xy_m, CF2X.prop_xy_m),
)
YAW_SIGN = (-1.0, 1.0, -1.0, 1.0)

_TWO_PI_OVER_60 = 2.0 * math.pi / 60.0


def body_wrench(
    rpm: tuple[float, float, float, float],
    world_from_body: tuple[float, ...],
    vel_world: tuple[float, float, float],
    height_m: float,
    wind_world: tuple[float, float, float] | None,
    drag: bool,
    ground_effect: bool,
    af: Airframe = CF2X,
) -> tuple[tuple[float, float, float], tuple[float, float, float]]:
    """Force and torque on the body in the body frame (at the centre of mass).

    ``world_from_body`` is the row-major 3x3 rotation (pybullet's
    ``getMatrixFromQuaternion``). Plain floats: this runs every attitude
    update and tiny numpy arrays would cost more than the arithmetic.
    """
    r0, r1, r2, r3 = rpm
    s0, s1, s2, s3 = r0 * r0, r1 * r1, r2 * r2, r3 * r3
    kf = af.kf
    f0, f1, f2, f3 = kf * s0, kf * s1, kf * s2, kf * s3
    fz = f0 + f1 + f2 + f3
    a = af.prop_xy_m
    tx = a * (-f0 - f1 + f2 + f3)
    ty = -a * (f0 - f1 - f2 + f3)
    tz = af.km * (-s0 + s1 - s2 + s3)
    fx = fy = 0.0
    m = world_from_body
    if ground_effect and m[8] > 0.0:
        # per propeller, at its own height (tilt moves the props up and down)
        k = af.ground_effect_coeff * (af.prop_radius_m / 4.0) ** 2
        hmin = af.ground_effect_min_h_m
        for fi, (px, py) in zip((f0, f1, f2, f3), PROP_XY, strict=True):
            h = height_m + m[6] * px + m[7] * py
            if h < hmin:
                h = hmin
            fz += fi * k / (h * h)
    if drag:
        vx, vy, vz = vel_world
        # body velocity = R^T v
        bx = m[0] * vx + m[3] * vy + m[6] * vz
        by = m[1] * vx + m[4] * vy + m[7] * vz
        bz = m[2] * vx + m[5] * vy + m[8] * vz
        omega_sum = (r0 + r1 + r2 + r3) * _TWO_PI_OVER_60
        fx -= af.drag_xy * omega_sum * bx
        fy -= af.drag_xy * omega_sum * by
        fz -= af.drag_z * omega_sum * bz
    if wind_world is not None:
        wx, wy, wz = wind_world
        fx += m[0] * wx + m[3] * wy + m[6] * wz
        fy += m[1] * wx + m[4] * wy + m[7] * wz
        fz += m[2] * wx + m[5] * wy + m[8] * wz
    return (fx, fy, fz), (tx, ty, tz)


def cf2x_urdf_text(af: Airframe = CF2X) -> str:
    """The URDF of the Crazyflie 2.x, written from the published numbers.

    One link: the inertial block carries mass and inertia (load with
    ``URDF_USE_INERTIA_FROM_FILE``), the collision shape is the published
    cylinder, the visuals are a body, two arms and four propeller discs
    (front pair red so the heading shows in pictures).
    """
    arm_len = 2.0 * af.arm_m + 0.01
    lines = [
        '<?xml version="1.0"?>',
        "<!-- Crazyflie 2.x (X layout), written from the published figures: see",
        "     visdyn_bridge/sim/quadrotor.py (cf2x_urdf_text) and docs/sim.md. -->",
        '<robot name="cf2x">',
        '  <material name="body"><color rgba="0.15 0.15 0.17 1"/></material>',
        '  <material name="front"><color rgba="0.85 0.1 0.1 1"/></material>',
        '  <material name="rear"><color rgba="0.1 0.1 0.1 1"/></material>',
        '  <link name="base_link">',
        "    <inertial>",
        '      <origin xyz="0 0 0" rpy="0 0 0"/>',
        f'      <mass value="{af.mass_kg}"/>',
        f'      <inertia ixx="{af.ixx}" ixy="0" ixz="0" iyy="{af.iyy}" iyz="0" izz="{af.izz}"/>',
        "    </inertial>",
        "    <visual>",
        '      <origin xyz="0 0 0" rpy="0 0 0"/>',
        '      <geometry><box size="0.04 0.03 0.012"/></geometry>',
        '      <material name="body"/>',
        "    </visual>",
    ]
    for yaw in (math.pi / 4.0, -math.pi / 4.0):
        lines += [
            "    <visual>",
            f'      <origin xyz="0 0 0" rpy="0 0 {yaw:.6f}"/>',
            f'      <geometry><box size="{arm_len:.4f} 0.006 0.004"/></geometry>',
            '      <material name="body"/>',
            "    </visual>",
        ]
    for px, py in PROP_XY:
        mat = "front" if px > 0 else "rear"
        lines += [
            "    <visual>",
            f'      <origin xyz="{px} {py} 0.008" rpy="0 0 0"/>',
            f'      <geometry><cylinder radius="{af.prop_radius_m}" length="0.002"/></geometry>',
            f'      <material name="{mat}"/>',
            "    </visual>",
        ]
    lines += [
        "    <collision>",
        '      <origin xyz="0 0 0" rpy="0 0 0"/>',
        f'      <geometry><cylinder radius="{af.collision_radius_m}" '
        f'length="{af.collision_length_m}"/></geometry>',
        "    </collision>",
        "  </link>",
        "</robot>",
        "",
    ]
    return "\n".join(lines)


def write_urdf(path: Path = URDF_PATH) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(cf2x_urdf_text())
    return path


if __name__ == "__main__":  # regenerate the shipped asset
    print(write_urdf())
