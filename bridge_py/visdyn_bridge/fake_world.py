"""A deterministic fake world for fake-hardware tests: no physics engine.

Like image_tools' burger mode, it stands in for the real simulator with a
scripted, exactly reproducible world that has the same interface as
`visdyn_bridge.sim.world.World` (`reset`, `step`, `truth`, `dt_s`, `p_max`):

- the drone is a point that follows the commanded velocity with a
  first-order lag (tau = 0.1 s), clamped to 3 m/s;
- the course is `gates` square gates (0.8 m openings) 3 m apart along +x at
  1 m height, facing +x; passing = crossing a gate's plane inside its
  opening, in order; crossing outside it is a miss (the episode goes on);
- projectiles are scripted: one every 2 s from t = 1 s, launched from 4 m
  ahead and 2 m to the side at 6 m/s towards where the drone is, ballistic;
  a projectile within 0.1 m of the drone is a hit;
- the camera image is a deterministic rendering of the next gate as a
  bright square seen through a pinhole camera looking along +x (plus a
  dot per projectile in view), so images change with the flight.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from .topics import SPEED_CAP_MPS  # the system's one cap (msgs/topics.toml)

GRAVITY = 9.81
SPACING_M = 3.0
OPENING_M = 0.8
HEIGHT_M = 1.0
TAU_S = 0.1
HIT_RADIUS_M = 0.1


@dataclass(frozen=True)
class FakeGate:
    index: int
    centre: tuple[float, float, float]
    yaw: float = 0.0
    width_m: float = OPENING_M
    height_m: float = OPENING_M

    @property
    def quaternion(self) -> tuple[float, float, float, float]:
        return (0.0, 0.0, math.sin(self.yaw / 2.0), math.cos(self.yaw / 2.0))


@dataclass(frozen=True)
class FakeProjectile:
    projectile_id: int
    position: tuple[float, float, float]
    velocity: tuple[float, float, float]
    radius_m: float = 0.05


@dataclass(frozen=True)
class FakeTruth:
    time_s: float
    drone_position: tuple[float, float, float]
    drone_velocity: tuple[float, float, float]
    drone_yaw: float
    gate: FakeGate
    gate_index: int
    gate_count: int
    course_complete: bool
    projectiles: tuple[FakeProjectile, ...]


@dataclass
class FakeObservation:
    image: np.ndarray


@dataclass
class FakeStep:
    observation: FakeObservation
    reward: float
    terminated: bool
    truncated: bool
    events: tuple[str, ...]
    info: dict[str, Any]


class FakeWorld:
    def __init__(
        self,
        width: int = 64,
        height: int = 64,
        p_max: int = 3,
        gates: int = 3,
        control_hz: int = 30,
        time_limit_s: float = 20.0,
    ):
        self.width, self.height, self.p_max = width, height, p_max
        self.gate_count = gates
        self.dt_s = 1.0 / control_hz
        self.time_limit_s = time_limit_s
        self.quat = (0.0, 0.0, 0.0, 1.0)
        self.ang_vel = (0.0, 0.0, 0.0)

    def reset(self, seed: int, condition: str | None = None) -> FakeObservation:
        self.seed = int(seed)
        # The seed shifts the course sideways and up, deterministically.
        rng = np.random.default_rng(self.seed)
        self.gates = [
            FakeGate(
                i,
                (
                    SPACING_M * (i + 1),
                    float(rng.uniform(-0.5, 0.5)),
                    HEIGHT_M + float(rng.uniform(-0.2, 0.2)),
                ),
            )
            for i in range(self.gate_count)
        ]
        self.pos = [0.0, 0.0, HEIGHT_M]
        self.vel = [0.0, 0.0, 0.0]
        self.t = 0.0
        self.steps = 0
        self.target = 0
        self.gates_passed = 0
        self.gate_times: list[float] = []
        self.hits = 0
        self.projectiles: list[list] = []  # [id, pos, vel]
        self.next_launch = 1.0
        self.next_id = 0
        return self._observation()

    # -- state

    def truth(self) -> FakeTruth:
        k = min(self.target, self.gate_count - 1)
        by_distance = sorted(self.projectiles, key=lambda p: math.dist(p[1], self.pos))
        return FakeTruth(
            time_s=self.t,
            drone_position=tuple(self.pos),
            drone_velocity=tuple(self.vel),
            drone_yaw=0.0,
            gate=self.gates[k],
            gate_index=k,
            gate_count=self.gate_count,
            course_complete=self.target >= self.gate_count,
            projectiles=tuple(FakeProjectile(i, tuple(p), tuple(v)) for i, p, v in by_distance),
        )

    def _observation(self) -> FakeObservation:
        img = np.full((self.height, self.width, 3), (40, 60, 90), dtype=np.uint8)
        img[self.height // 2 :, :] = (60, 90, 40)  # ground below the horizon
        f = (self.height / 2) / math.tan(math.radians(30.0))
        if self.target < self.gate_count:
            g = self.gates[self.target]
            depth = g.centre[0] - self.pos[0]
            if depth > 0.05:
                half = 0.5 * OPENING_M * f / depth
                u = self.width / 2 - (g.centre[1] - self.pos[1]) * f / depth
                v = self.height / 2 - (g.centre[2] - self.pos[2]) * f / depth
                u0, u1 = int(max(0, u - half)), int(min(self.width, u + half))
                v0, v1 = int(max(0, v - half)), int(min(self.height, v + half))
                if u0 < u1 and v0 < v1:
                    img[v0:v1, u0:u1] = (230, 120, 30)
        for _, p, _ in self.projectiles:
            depth = p[0] - self.pos[0]
            if depth > 0.05:
                u = int(self.width / 2 - (p[1] - self.pos[1]) * f / depth)
                v = int(self.height / 2 - (p[2] - self.pos[2]) * f / depth)
                if 0 <= u < self.width and 0 <= v < self.height:
                    img[max(0, v - 1) : v + 2, max(0, u - 1) : u + 2] = (250, 250, 250)
        return FakeObservation(img)

    # -- dynamics

    def step(self, action) -> FakeStep:
        a = [float(x) if math.isfinite(float(x)) else 0.0 for x in np.asarray(action).reshape(3)]
        n = math.hypot(a[0], a[1])
        if n > SPEED_CAP_MPS:
            a[0], a[1] = a[0] * SPEED_CAP_MPS / n, a[1] * SPEED_CAP_MPS / n
        a[2] = max(-SPEED_CAP_MPS, min(SPEED_CAP_MPS, a[2]))
        dt = self.dt_s
        k = dt / (TAU_S + dt)
        prev = list(self.pos)
        for i in range(3):
            self.vel[i] += (a[i] - self.vel[i]) * k
            self.pos[i] += self.vel[i] * dt
        self.t += dt
        self.steps += 1
        events: list[str] = []
        # Gate crossing between prev and pos.
        if self.target < self.gate_count:
            g = self.gates[self.target]
            if prev[0] < g.centre[0] <= self.pos[0]:
                s = (g.centre[0] - prev[0]) / (self.pos[0] - prev[0])
                y = prev[1] + s * (self.pos[1] - prev[1]) - g.centre[1]
                z = prev[2] + s * (self.pos[2] - prev[2]) - g.centre[2]
                if abs(y) <= OPENING_M / 2 and abs(z) <= OPENING_M / 2:
                    events.append("gate_passed")
                    self.gates_passed += 1
                    self.gate_times.append(self.t)
                else:
                    events.append("gate_missed")
                self.target += 1
        # Scripted projectiles.
        if self.t >= self.next_launch and len(self.projectiles) < self.p_max:
            start = [self.pos[0] + 4.0, self.pos[1] + (2.0 if self.next_id % 2 == 0 else -2.0), 1.5]
            d = [self.pos[i] - start[i] for i in range(3)]
            dist = math.sqrt(sum(x * x for x in d))
            flight = dist / 6.0
            vel = [d[0] / flight, d[1] / flight, d[2] / flight + 0.5 * GRAVITY * flight]
            self.projectiles.append([self.next_id, start, vel])
            self.next_id += 1
            self.next_launch += 2.0
        alive = []
        for pid, p, v in self.projectiles:
            v[2] -= GRAVITY * dt
            for i in range(3):
                p[i] += v[i] * dt
            if math.dist(p, self.pos) < HIT_RADIUS_M:
                events.append("hit")
                self.hits += 1
            elif p[2] > 0.0 and p[0] > self.pos[0] - 2.0:
                alive.append([pid, p, v])
        self.projectiles = alive
        done = self.target >= self.gate_count
        crashed = self.pos[2] <= 0.0
        truncated = not done and not crashed and self.t >= self.time_limit_s
        terminated = done or crashed
        info: dict[str, Any] = {
            "step": self.steps,
            "time_s": self.t,
            "gate_index": min(self.target, self.gate_count - 1),
            "gates_passed": self.gates_passed,
            "hits": self.hits,
        }
        if crashed:
            events.append("crash")
        if terminated or truncated:
            events.append("done")
            outcome = (
                "crash"
                if crashed
                else "success"
                if self.gates_passed == self.gate_count
                else "done"
                if done
                else "timeout"
            )
            iv = np.diff([0.0, *self.gate_times]).tolist()
            info["episode"] = {
                "outcome": outcome,
                "time_s": self.t,
                "mean_time_between_gates_s": (sum(iv) / len(iv)) if iv else None,
            }
        return FakeStep(self._observation(), 0.0, terminated, truncated, tuple(events), info)
