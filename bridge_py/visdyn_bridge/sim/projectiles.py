"""Projectiles: ballistic spheres thrown at the drone.

Launch (a seeded Poisson process sampled per control step, at most P_max in
flight, none before ``first_launch_s``): the launch point lies at a
horizontal distance d in ``launch_distance_range_m`` from the drone, at a
bearing within +-``launch_bearing_max_deg`` of the drone's heading (so the
camera can see it coming) and a height in ``launch_height_range_m``. The aim
point is the drone's current position or, for a ``predicted_aim_fraction``
of throws, its constant-velocity prediction at arrival, plus Gaussian spread
(``aim_spread_m`` per axis). With chord c = |aim - launch| and speed s drawn
from ``speed_range_mps`` the flight time is T = c / s and the launch
velocity the exact ballistic solution

    v0 = (aim - launch) / T - g T / 2,   g = (0, 0, -9.8),

so an unperturbed sphere reaches the aim point at T (the warning time).
Spheres fly under gravity alone (Bullet damping set to 0); they are removed
when they land (touch the ground), when they pass (moving away from the
drone and farther than ``pass_distance_m``), or after T + 3 s.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pybullet as p

from .config import ProjectileConfig

GRAVITY = 9.8


def ballistic_velocity(
    launch: tuple[float, float, float],
    aim: tuple[float, float, float],
    flight_time_s: float,
    g: float = GRAVITY,
) -> tuple[float, float, float]:
    """Launch velocity that reaches ``aim`` after ``flight_time_s`` under gravity."""
    t = flight_time_s
    return (
        (aim[0] - launch[0]) / t,
        (aim[1] - launch[1]) / t,
        (aim[2] - launch[2]) / t + 0.5 * g * t,
    )


def ballistic_position(
    launch: tuple[float, float, float],
    velocity: tuple[float, float, float],
    t_s: float,
    g: float = GRAVITY,
) -> tuple[float, float, float]:
    """Closed-form position at time ``t_s`` after launch."""
    return (
        launch[0] + velocity[0] * t_s,
        launch[1] + velocity[1] * t_s,
        launch[2] + velocity[2] * t_s - 0.5 * g * t_s * t_s,
    )


def intercept_time(
    launch: tuple[float, float, float],
    target: tuple[float, float, float],
    target_vel: tuple[float, float, float],
    speed: float,
) -> float:
    """Smallest t > 0 with |target + target_vel t - launch| = speed t (the chord
    flown at ``speed`` meets the constant-velocity target); falls back to the
    current chord / speed when the target outruns the throw."""
    dx, dy, dz = (target[0] - launch[0], target[1] - launch[1], target[2] - launch[2])
    vx, vy, vz = target_vel
    a = vx * vx + vy * vy + vz * vz - speed * speed
    b = 2.0 * (dx * vx + dy * vy + dz * vz)
    c = dx * dx + dy * dy + dz * dz
    chord_t = math.sqrt(c) / speed
    if abs(a) < 1e-12:
        return -c / b if b < 0.0 else chord_t
    disc = b * b - 4.0 * a * c
    if disc < 0.0:
        return chord_t
    roots = [(-b - math.sqrt(disc)) / (2.0 * a), (-b + math.sqrt(disc)) / (2.0 * a)]
    positive = [r for r in roots if r > 1e-6]
    return min(positive) if positive else chord_t


@dataclass
class Projectile:
    projectile_id: int
    body: int
    launch_time_s: float
    launch_pos: tuple[float, float, float]
    launch_vel: tuple[float, float, float]
    flight_time_s: float
    aim: tuple[float, float, float]
    radius_m: float
    pos: tuple[float, float, float] = (0.0, 0.0, 0.0)
    vel: tuple[float, float, float] = (0.0, 0.0, 0.0)


@dataclass(frozen=True)
class LaunchPlan:
    launch_pos: tuple[float, float, float]
    launch_vel: tuple[float, float, float]
    flight_time_s: float
    aim: tuple[float, float, float]


def plan_launch(
    cfg: ProjectileConfig,
    rng: np.random.Generator,
    drone_pos: tuple[float, float, float],
    drone_vel: tuple[float, float, float],
    heading: float,
) -> LaunchPlan:
    """Draw one throw (always the same number of draws: deterministic streams)."""
    u = rng.uniform(size=6)
    spread = rng.normal(0.0, 1.0, size=3) * cfg.aim_spread_m
    b = math.radians(cfg.launch_bearing_max_deg)
    bearing = heading + (2.0 * u[0] - 1.0) * b
    d = cfg.launch_distance_range_m[0] + u[1] * (
        cfg.launch_distance_range_m[1] - cfg.launch_distance_range_m[0]
    )
    z = cfg.launch_height_range_m[0] + u[2] * (
        cfg.launch_height_range_m[1] - cfg.launch_height_range_m[0]
    )
    speed = cfg.speed_range_mps[0] + u[3] * (cfg.speed_range_mps[1] - cfg.speed_range_mps[0])
    predicted = u[4] < cfg.predicted_aim_fraction
    launch = (drone_pos[0] + d * math.cos(bearing), drone_pos[1] + d * math.sin(bearing), z)
    aim = drone_pos
    if predicted:
        t = intercept_time(launch, drone_pos, drone_vel, speed)
        aim = (
            drone_pos[0] + drone_vel[0] * t,
            drone_pos[1] + drone_vel[1] * t,
            drone_pos[2] + drone_vel[2] * t,
        )
    aim = (aim[0] + spread[0], aim[1] + spread[1], max(0.05, aim[2] + spread[2]))
    t = max(math.dist(aim, launch) / speed, 0.05)
    return LaunchPlan(launch, ballistic_velocity(launch, aim, t), t, aim)


class ProjectileSet:
    """The spheres of one pybullet world: a pool of P_max bodies.

    Creating a body costs ~0.4 ms, so the P_max spheres are made once per
    episode and parked (static, far outside the scene) when not in flight;
    a launch makes one dynamic again and places it, a removal parks it.
    """

    PARK = (1.0e4, 1.0e4, 100.0)

    def __init__(self, client: int, cfg: ProjectileConfig) -> None:
        self.client = client
        self.cfg = cfg
        self.active: list[Projectile] = []
        self.launched = 0
        self.by_body: dict[int, Projectile] = {}
        self._free: list[int] = []

    def reset(self, rgba: tuple[float, float, float, float]) -> None:
        """After a pybullet resetSimulation: make the pool anew."""
        c = self.client
        cfg = self.cfg
        self.active = []
        self.by_body = {}
        self.launched = 0
        self._free = []
        if not cfg.enabled:
            return
        col = p.createCollisionShape(p.GEOM_SPHERE, radius=cfg.radius_m, physicsClientId=c)
        vis = p.createVisualShape(
            p.GEOM_SPHERE, radius=cfg.radius_m, rgbaColor=list(rgba), physicsClientId=c
        )
        for i in range(cfg.max_in_flight):
            body = p.createMultiBody(
                baseMass=cfg.mass_kg,
                baseCollisionShapeIndex=col,
                baseVisualShapeIndex=vis,
                basePosition=self._park_spot(i),
                physicsClientId=c,
            )
            p.changeDynamics(
                body, -1, mass=0.0, linearDamping=0.0, angularDamping=0.0, physicsClientId=c
            )
            self._free.append(body)
        self._pool = list(self._free)

    def _park_spot(self, i: int) -> tuple[float, float, float]:
        return (self.PARK[0] + 10.0 * i, self.PARK[1], self.PARK[2])

    @property
    def capacity_left(self) -> int:
        return len(self._free)

    def launch(self, plan: LaunchPlan, now_s: float) -> Projectile:
        if not self._free:
            raise RuntimeError("ProjectileSet.launch: P_max spheres already in flight")
        c = self.client
        body = self._free.pop(0)
        p.changeDynamics(body, -1, mass=self.cfg.mass_kg, physicsClientId=c)
        p.resetBasePositionAndOrientation(
            body, plan.launch_pos, (0.0, 0.0, 0.0, 1.0), physicsClientId=c
        )
        p.resetBaseVelocity(body, plan.launch_vel, (0.0, 0.0, 0.0), physicsClientId=c)
        proj = Projectile(
            projectile_id=self.launched,
            body=body,
            launch_time_s=now_s,
            launch_pos=plan.launch_pos,
            launch_vel=plan.launch_vel,
            flight_time_s=plan.flight_time_s,
            aim=plan.aim,
            radius_m=self.cfg.radius_m,
            pos=plan.launch_pos,
            vel=plan.launch_vel,
        )
        self.launched += 1
        self.active.append(proj)
        self.by_body[proj.body] = proj
        return proj

    def refresh(self) -> None:
        """Read every sphere's state from the simulator."""
        c = self.client
        for pr in self.active:
            pr.pos = p.getBasePositionAndOrientation(pr.body, physicsClientId=c)[0]
            pr.vel = p.getBaseVelocity(pr.body, physicsClientId=c)[0]

    def is_projectile(self, body: int) -> bool:
        return body in self.by_body

    def remove(self, pr: Projectile) -> None:
        c = self.client
        body = pr.body
        p.changeDynamics(body, -1, mass=0.0, physicsClientId=c)
        p.resetBasePositionAndOrientation(
            body, self._park_spot(self._pool.index(body)), (0.0, 0.0, 0.0, 1.0), physicsClientId=c
        )
        p.resetBaseVelocity(body, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0), physicsClientId=c)
        self.active.remove(pr)
        del self.by_body[body]
        self._free.append(body)
        self._free.sort()

    def prune(
        self,
        now_s: float,
        drone_pos: tuple[float, float, float],
        drone_vel: tuple[float, float, float],
    ) -> list[tuple[Projectile, str]]:
        """Remove landed / passed / expired spheres; returns (sphere, why)."""
        gone = []
        for pr in list(self.active):
            rx = pr.pos[0] - drone_pos[0]
            ry = pr.pos[1] - drone_pos[1]
            rz = pr.pos[2] - drone_pos[2]
            vx = pr.vel[0] - drone_vel[0]
            vy = pr.vel[1] - drone_vel[1]
            vz = pr.vel[2] - drone_vel[2]
            why = None
            if pr.pos[2] <= pr.radius_m + 0.005:
                why = "landed"
            elif (
                rx * vx + ry * vy + rz * vz > 0.0
                and rx * rx + ry * ry + rz * rz > self.cfg.pass_distance_m**2
            ):
                why = "passed"
            elif now_s - pr.launch_time_s > pr.flight_time_s + 3.0:
                why = "expired"
            if why is not None:
                self.remove(pr)
                gone.append((pr, why))
        return gone
