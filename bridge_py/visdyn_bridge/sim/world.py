"""The simulated world, stepped at the control rate.

``World(config).reset(seed) -> Observation`` builds an episode from the seed
alone; ``World.step(action) -> StepResult`` applies one velocity target for
one control period (``physics_hz / control_hz`` physics steps, motor forces
and torques applied at every one), renders the onboard frame, and scores it.
See docs/sim.md for frames, units, the privileged layout and the rules.

Determinism: every random draw comes from ``numpy.random.SeedSequence(seed)``
split into independent streams (course, projectiles, conditions, preset
pool), the pybullet world is rebuilt from scratch at every reset
(``resetSimulation``, deterministic overlapping pairs), and nothing reads a
clock: the same seed and actions give bit-identical observations and
rewards, whatever ran before in the process.
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import pybullet as p

from .camera import OnboardCamera
from .conditions import SampledConditions, build_scene, preset, sample_conditions
from .config import SimConfig
from .control import DSLPIDController, clamp_velocity
from .course import (
    MISS,
    PASS,
    WRONG_WAY,
    Gate,
    build_gate,
    course_bounds,
    crossing,
    generate_course,
)
from .projectiles import Projectile, ProjectileSet, plan_launch
from .quadrotor import CF2X, URDF_PATH, body_wrench

#: Width of one privileged token row (see docs/sim.md):
#: 0-2 relative position (world axes, m), 3-5 relative velocity (m/s),
#: 6 distance (m), 7-8 gate normal (cos, sin of gate yaw; 0 for projectiles).
TOKEN_WIDTH = 9
#: ``World.track_row``: drone x, y, z (world, m) and the rows' frame yaw (rad),
#: then per projectile row: id (-1 none), world x, y, z (m), in camera view.
TRACK_HEAD = 4
TRACK_WIDTH = 5
PROJECTILE_RGBA = (0.9, 0.08, 0.08, 1.0)

OUTCOMES = ("success", "crash", "hit", "out_of_bounds", "timeout")


class ActionClampWarning(UserWarning):
    """An action was non-finite or outside the speed cap and was clamped."""


def _wrap(a: float) -> float:
    """Wrap to [-pi, pi)."""
    return (a + math.pi) % (2.0 * math.pi) - math.pi


@dataclass
class Observation:
    image: np.ndarray  # (H, W, 3) uint8
    privileged: np.ndarray  # ((P_max + 1) * TOKEN_WIDTH,) float32
    privileged_mask: np.ndarray  # (P_max + 1,) float32, 1 = slot present
    prev_action: np.ndarray  # (3,) float32, the clamped previous action

    def as_dict(self) -> dict[str, np.ndarray]:
        return {
            "image": self.image,
            "privileged": self.privileged,
            "privileged_mask": self.privileged_mask,
            "prev_action": self.prev_action,
        }


@dataclass
class StepResult:
    observation: Observation
    reward: float
    terminated: bool
    truncated: bool
    events: tuple[str, ...]
    info: dict[str, Any]
    #: Earlier frames of this control step when the camera runs faster than
    #: the control rate: (time_s, image) pairs; the observation holds the last.
    extra_frames: tuple[tuple[float, np.ndarray], ...] = ()


@dataclass(frozen=True)
class ProjectileTruth:
    projectile_id: int
    position: tuple[float, float, float]
    velocity: tuple[float, float, float]
    radius_m: float


@dataclass(frozen=True)
class Truth:
    """Privileged ground truth at one control step (world frame, SI)."""

    time_s: float
    drone_position: tuple[float, float, float]
    drone_velocity: tuple[float, float, float]
    drone_yaw: float
    gate: Gate
    gate_index: int
    gate_count: int
    course_complete: bool
    projectiles: tuple[ProjectileTruth, ...]
    #: The whole (static) course, for obstacle clearance.
    gates: tuple[Gate, ...] = ()
    post: bool = True


@dataclass
class EpisodeStats:
    seed: int
    condition: str
    gate_count: int
    gates_passed: int = 0
    gate_times_s: list[float] = field(default_factory=list)
    misses: int = 0
    hits: int = 0
    crash_with: str = ""
    outcome: str | None = None
    steps: int = 0
    time_s: float = 0.0
    episode_return: float = 0.0
    actions_clamped: int = 0
    projectiles_launched: int = 0

    def intervals_s(self) -> list[float]:
        prev = 0.0
        out = []
        for t in self.gate_times_s:
            out.append(t - prev)
            prev = t
        return out

    def to_dict(self) -> dict[str, Any]:
        iv = self.intervals_s()
        return {
            "seed": self.seed,
            "condition": self.condition,
            "outcome": self.outcome,
            "gates_passed": self.gates_passed,
            "gate_count": self.gate_count,
            "gate_times_s": list(self.gate_times_s),
            "time_between_gates_s": iv,
            "mean_time_between_gates_s": (sum(iv) / len(iv)) if iv else None,
            "misses": self.misses,
            "hits": self.hits,
            "crash_with": self.crash_with,
            "steps": self.steps,
            "time_s": self.time_s,
            "return": self.episode_return,
            "actions_clamped": self.actions_clamped,
            "projectiles_launched": self.projectiles_launched,
        }


class World:
    """One drone, one course, its projectiles and conditions, in a DIRECT
    pybullet client of its own."""

    def __init__(self, config: SimConfig | None = None) -> None:
        self.config = config if config is not None else SimConfig()
        if not isinstance(self.config, SimConfig):
            raise TypeError(f"World: config must be a SimConfig, got {type(config).__name__}")
        self.client = p.connect(p.DIRECT)
        if self.client < 0:
            raise RuntimeError("World: pybullet could not start a DIRECT client")
        cfg = self.config
        self.dt_s = 1.0 / cfg.control_hz
        self.physics_dt_s = 1.0 / cfg.physics_hz
        self.substeps = cfg.substeps
        self.attitude_every = cfg.attitude_every
        self.frames_per_step = cfg.frames_per_step
        self.p_max = cfg.p_max
        self.camera = OnboardCamera(self.client, cfg.camera)
        self.controller = DSLPIDController(CF2X)
        self.projectiles = ProjectileSet(self.client, cfg.projectiles)
        self._image_shape = (cfg.camera.height, cfg.camera.width, 3)
        self._episode_active = False
        self.seed: int | None = None
        self.gates: list[Gate] = []
        self.stats: EpisodeStats | None = None
        self.conditions: SampledConditions | None = None

    # ------------------------------------------------------------------ API
    def reset(self, seed: int, condition: str | None = None) -> Observation:
        """Start the episode that ``seed`` defines (``condition``: a preset
        name overriding the config's conditions for this episode)."""
        if isinstance(seed, bool) or not isinstance(seed, int | np.integer) or seed < 0:
            raise ValueError(f"World.reset: seed must be a non-negative integer, got {seed!r}")
        seed = int(seed)
        cfg = self.config
        c = self.client
        ss = np.random.SeedSequence(seed)
        s_course, s_proj, s_cond, s_pool = ss.spawn(4)
        cond_cfg = cfg.conditions
        if condition is not None:
            cond_cfg = preset(condition)
        elif cfg.condition_pool:
            pool_rng = np.random.default_rng(s_pool)
            cond_cfg = preset(cfg.condition_pool[int(pool_rng.integers(len(cfg.condition_pool)))])

        p.resetSimulation(physicsClientId=c)
        p.setPhysicsEngineParameter(
            fixedTimeStep=self.physics_dt_s,
            deterministicOverlappingPairs=1,
            physicsClientId=c,
        )
        p.setGravity(0.0, 0.0, -CF2X.g, physicsClientId=c)

        self.seed = seed
        self._proj_rng = np.random.default_rng(s_proj)
        self.start = (0.0, 0.0, cfg.drone.start_height_m)
        self.gates = generate_course(cfg.course, np.random.default_rng(s_course), self.start[:2])
        self.bounds = course_bounds(self.gates, self.start[:2], cfg.course.bounds_margin_m)
        self.conditions = sample_conditions(
            cond_cfg,
            s_cond,
            self.gates,
            self.start,
            cfg.time_limit_s,
            CF2X.weight_n,
        )
        self.camera.lighting = self.conditions.lighting
        self.ground, distractors = build_scene(c, self.conditions, self.gates, self.start)
        self._kind: dict[int, str] = {self.ground: "ground"}
        for b in distractors:
            self._kind[b] = "distractor"
        self.gate_bodies = []
        for g in self.gates:
            body = build_gate(c, g, cfg.course.post, self.conditions.gate_rgba)
            self.gate_bodies.append(body)
            self._kind[body] = f"gate {g.index}"
        g0 = self.gates[0]
        yaw0 = math.atan2(g0.centre[1] - self.start[1], g0.centre[0] - self.start[0])
        self.drone = p.loadURDF(
            str(URDF_PATH),
            self.start,
            (0.0, 0.0, math.sin(yaw0 / 2.0), math.cos(yaw0 / 2.0)),
            flags=p.URDF_USE_INERTIA_FROM_FILE | p.URDF_USE_IMPLICIT_CYLINDER,
            physicsClientId=c,
        )
        p.changeDynamics(self.drone, -1, linearDamping=0.0, angularDamping=0.0, physicsClientId=c)
        self.projectiles.reset(PROJECTILE_RGBA)
        self.controller.reset()
        self.wind = self.conditions.wind
        self.yaw_setpoint = yaw0
        self.step_count = 0
        self.physics_steps = 0
        self.time_s = 0.0
        self.target = 0
        self.prev_action = (0.0, 0.0, 0.0)
        self.stats = EpisodeStats(seed=seed, condition=cond_cfg.name, gate_count=len(self.gates))
        self._read_drone()
        self._target_dist = self._dist_to_gate(self.gates[0])
        self._episode_active = True
        return self._observation()

    def step(self, action) -> StepResult:
        """Fly one control period with the velocity target ``action``
        (vx, vy, vz) m/s, in ``control.command_frame`` (world ENU by default;
        "heading": rotated by the drone's yaw into ENU here); clamped (see
        control.clamp_velocity) in that frame."""
        if not self._episode_active:
            raise RuntimeError("World.step: no episode running; call reset(seed) first")
        cfg = self.config
        c = self.client
        stats = self.stats
        vx, vy, vz = self._sanitize(action)
        self.prev_action = (vx, vy, vz)

        # ---- velocity target in ENU, then the yaw set-point (slew-rate limited)
        prev_pos = self.pos
        if cfg.control.command_frame == "heading":
            cy, sy = math.cos(self.yaw), math.sin(self.yaw)
            target_vel = (cy * vx - sy * vy, sy * vx + cy * vy, vz)
        else:
            target_vel = (vx, vy, vz)
        self.yaw_setpoint = self._next_yaw_setpoint(target_vel)

        # ---- physics sub-steps
        drag = cfg.drone.drag
        gnd = cfg.drone.ground_effect
        att_dt = self.attitude_every * self.physics_dt_s
        wind = self.wind
        drone = self.drone
        kind = self._kind
        by_body = self.projectiles.by_body
        hit_bodies: set[int] = set()
        crash_with = ""
        extra_frames = []
        frame_every = self.substeps // self.frames_per_step
        applyForce = p.applyExternalForce
        applyTorque = p.applyExternalTorque
        stepSim = p.stepSimulation
        contacts_of = p.getContactPoints
        link = p.LINK_FRAME
        origin = (0.0, 0.0, 0.0)
        force = torque = origin
        k = 0
        terminal_contact = False
        for k in range(self.substeps):
            if k % self.attitude_every == 0:
                if k:
                    self._read_drone()
                pos, m = self.pos, self.rot
                rpm = self.controller.compute(
                    att_dt, pos, m, self.vel, self.ang_vel, pos, target_vel, self.yaw_setpoint
                )
                w = wind.force(self.time_s + k * self.physics_dt_s) if wind else None
                force, torque = body_wrench(rpm, m, self.vel, pos[2], w, drag, gnd)
            applyForce(drone, -1, force, origin, link, physicsClientId=c)
            applyTorque(drone, -1, torque, link, physicsClientId=c)
            stepSim(physicsClientId=c)
            contacts = contacts_of(bodyA=drone, physicsClientId=c)
            if contacts:
                for ct in contacts:
                    if ct[8] > 0.0:  # within the contact margin, not touching
                        continue
                    other = ct[2]
                    if other in by_body:
                        hit_bodies.add(other)
                    elif not crash_with:
                        crash_with = kind.get(other, "object")
                if crash_with or (hit_bodies and cfg.reward.on_hit == "end"):
                    terminal_contact = True
            if self.frames_per_step > 1 and (k + 1) % frame_every == 0 and k + 1 < self.substeps:
                self._read_drone()
                t_frame = self.time_s + (k + 1) * self.physics_dt_s
                extra_frames.append((t_frame, self._render()))
            if terminal_contact:
                break
        n_done = k + 1
        self.physics_steps += n_done
        self.step_count += 1
        self.time_s = self.physics_steps * self.physics_dt_s
        self._read_drone()
        pos = self.pos

        events: list[str] = []
        reward = 0.0
        rc = cfg.reward

        # ---- gates
        gate = self.gates[self.target]
        result = crossing(gate, prev_pos, pos, cfg.course.miss_radius_m)
        d_now = self._dist_to_gate(gate)
        reward += rc.progress_scale * (self._target_dist - d_now)
        if result == PASS:
            reward += rc.gate_bonus
            stats.gates_passed += 1
            stats.gate_times_s.append(self.time_s)
            events.append("gate_passed")
            self.target += 1
            if self.target < len(self.gates):
                d_now = self._dist_to_gate(self.gates[self.target])
        elif result == MISS:
            stats.misses += 1
            events.append("gate_missed")
        elif result == WRONG_WAY:
            events.append("gate_wrong_way")
        self._target_dist = d_now

        # ---- projectiles
        proj = self.projectiles
        proj.refresh()
        if hit_bodies:
            n_hits = len(hit_bodies)
            stats.hits += n_hits
            reward -= rc.hit_penalty * n_hits
            events.append("hit")
            for b in sorted(hit_bodies):
                if b in proj.by_body:
                    proj.remove(proj.by_body[b])
        proj.prune(self.time_s, pos, self.vel)
        self._maybe_launch()

        # ---- termination
        terminated = False
        truncated = False
        outcome = None
        if crash_with:
            reward -= rc.crash_penalty
            stats.crash_with = crash_with
            events.append("crash")
            terminated, outcome = True, "crash"
        elif hit_bodies and rc.on_hit == "end":
            terminated, outcome = True, "hit"
        elif self.target >= len(self.gates):
            terminated, outcome = True, "success"
        elif not self._in_bounds(pos):
            terminated, outcome = True, "out_of_bounds"
            events.append("out_of_bounds")
        elif self.step_count >= cfg.max_steps:
            truncated, outcome = True, "timeout"

        stats.steps = self.step_count
        stats.time_s = self.time_s
        stats.episode_return += reward
        info: dict[str, Any] = {
            "step": self.step_count,
            "time_s": self.time_s,
            "gate_index": min(self.target, len(self.gates) - 1),
            "gates_passed": stats.gates_passed,
            "hits": stats.hits,
            "events": tuple(events),
            "seed": self.seed,
            "condition": stats.condition,
        }
        if terminated or truncated:
            stats.outcome = outcome
            events.append("done")
            info["events"] = tuple(events)
            ep = stats.to_dict()
            ep["config"] = cfg.to_dict()
            info["episode"] = ep
            self._episode_active = False
        return StepResult(
            observation=self._observation(),
            reward=float(reward),
            terminated=terminated,
            truncated=truncated,
            events=tuple(events),
            info=info,
            extra_frames=tuple(extra_frames),
        )

    def truth(self) -> Truth:
        """The privileged ground truth now (what the expert flies from)."""
        k = min(self.target, len(self.gates) - 1)
        return Truth(
            time_s=self.time_s,
            drone_position=self.pos,
            drone_velocity=self.vel,
            drone_yaw=self.yaw,
            gate=self.gates[k],
            gate_index=k,
            gate_count=len(self.gates),
            gates=tuple(self.gates),
            post=self.config.course.post,
            course_complete=self.target >= len(self.gates),
            projectiles=tuple(
                ProjectileTruth(pr.projectile_id, pr.pos, pr.vel, pr.radius_m)
                for pr in self._projectiles_by_distance()
            ),
        )

    @property
    def episode_active(self) -> bool:
        return self._episode_active

    def close(self) -> None:
        if self.client >= 0:
            try:
                p.disconnect(physicsClientId=self.client)
            except p.error:
                pass
            self.client = -1

    def __enter__(self) -> World:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def __del__(self) -> None:  # best effort; close() (or `with World(...)`) is the API
        try:
            self.close()
        except Exception:
            pass

    # ------------------------------------------------------------ internals
    def _sanitize(self, action) -> tuple[float, float, float]:
        try:
            a = np.asarray(action, dtype=np.float64).reshape(-1)
        except (TypeError, ValueError) as err:
            raise ValueError(
                f"World.step: action must be 3 numbers (vx, vy, vz), got {action!r}"
            ) from err
        if a.shape != (3,):
            raise ValueError(
                f"World.step: action must have 3 elements (vx, vy, vz), got shape {a.shape}"
            )
        cap = self.config.control.speed_cap_mps
        vx, vy, vz, non_finite, out_of_box = clamp_velocity(
            float(a[0]), float(a[1]), float(a[2]), cap
        )
        if non_finite or out_of_box:
            self.stats.actions_clamped += 1
            if non_finite:
                warnings.warn(
                    "visdyn World.step: non-finite action components (NaN/inf) replaced by 0",
                    ActionClampWarning,
                    stacklevel=3,
                )
            if out_of_box:
                warnings.warn(
                    f"visdyn World.step: action components outside +-{cap} m/s clipped",
                    ActionClampWarning,
                    stacklevel=3,
                )
        return vx, vy, vz

    def _next_yaw_setpoint(self, target_vel: tuple[float, float, float]) -> float:
        """The yaw set-point of this control step (``control.yaw_mode``).

        "command" and "velocity" read only the drone's own state: the
        commanded (ENU) or measured horizontal velocity, held while it is
        under ``yaw_min_speed_mps``. "face_gate" reads the course's truth
        (the target gate's position): the oracle ablation, never a default
        (research/0026-yaw-rule.md). All modes are slew-limited to
        ``yaw_rate_max_rps``."""
        ctl = self.config.control
        mode = ctl.yaw_mode
        if mode == "fixed":
            return self.yaw_setpoint
        if mode == "face_gate":  # the oracle ablation
            g = self.gates[min(self.target, len(self.gates) - 1)]
            dx = g.centre[0] - self.pos[0]
            dy = g.centre[1] - self.pos[1]
            want = math.atan2(dy, dx) if dx * dx + dy * dy > 0.5625 else g.yaw
        else:
            hx, hy = (target_vel[0], target_vel[1]) if mode == "command" else self.vel[:2]
            if hx * hx + hy * hy < ctl.yaw_min_speed_mps**2:
                return self.yaw_setpoint
            want = math.atan2(hy, hx)
        err = _wrap(want - self.yaw_setpoint)
        lim = ctl.yaw_rate_max_rps * self.dt_s
        err = lim if err > lim else -lim if err < -lim else err
        return _wrap(self.yaw_setpoint + err)

    def _read_drone(self) -> None:
        c = self.client
        pos, quat = p.getBasePositionAndOrientation(self.drone, physicsClientId=c)
        vel, ang = p.getBaseVelocity(self.drone, physicsClientId=c)
        self.pos = pos
        self.quat = quat
        self.vel = vel
        self.ang_vel = ang
        self.rot = p.getMatrixFromQuaternion(quat, physicsClientId=c)
        self.yaw = math.atan2(self.rot[3], self.rot[0])

    def _dist_to_gate(self, g: Gate) -> float:
        return math.dist(self.pos, g.centre)

    def _in_bounds(self, pos) -> bool:
        x0, x1, y0, y1 = self.bounds
        return x0 <= pos[0] <= x1 and y0 <= pos[1] <= y1 and pos[2] <= self.config.course.ceiling_m

    def _maybe_launch(self) -> None:
        cfg = self.config.projectiles
        rng = self._proj_rng
        u = rng.uniform()  # one draw per step, always: streams stay aligned
        if not cfg.enabled or cfg.launch_rate_hz <= 0.0:
            return
        if self.time_s < cfg.first_launch_s or len(self.projectiles.active) >= cfg.max_in_flight:
            return
        if u >= 1.0 - math.exp(-cfg.launch_rate_hz * self.dt_s):
            return
        plan = plan_launch(cfg, rng, self.pos, self.vel, self.yaw)
        self.projectiles.launch(plan, self.time_s)
        self.stats.projectiles_launched += 1

    def track_row(self) -> list[float]:
        """Where things are now, for labelling the future (anticipation):
        never an input of a pilot. ``TRACK_HEAD`` values (the drone's world
        position, and the yaw its privileged rows are rotated by: the yaw in
        the heading frame, 0 in the world frame), then per projectile row of
        the observation (nearest first, ``p_max`` rows) ``TRACK_WIDTH``
        values: its id (-1: no projectile), world position, and 1.0 when it
        is inside the camera's view (``OnboardCamera.in_view``), else 0.0."""
        px, py, pz = self.pos
        heading = self.config.control.command_frame == "heading"
        out = [px, py, pz, self.yaw if heading else 0.0]
        rows = self._projectiles_by_distance()[: self.p_max]
        for pr in rows:
            seen = self.config.camera.enabled and self.camera.in_view(self.pos, self.rot, pr.pos)
            out += [float(pr.projectile_id), *pr.pos, 1.0 if seen else 0.0]
        out += [-1.0, 0.0, 0.0, 0.0, 0.0] * (self.p_max - len(rows))
        return out

    def _projectiles_by_distance(self) -> list[Projectile]:
        pos = self.pos
        return sorted(
            self.projectiles.active, key=lambda pr: (math.dist(pr.pos, pos), pr.projectile_id)
        )

    def _render(self) -> np.ndarray:
        if not self.config.camera.enabled:
            return np.zeros(self._image_shape, np.uint8)
        return self.camera.render(self.pos, self.rot)

    def _observation(self) -> Observation:
        pos, vel = self.pos, self.vel
        px, py, pz = pos
        vx, vy, vz = vel
        g = self.gates[min(self.target, len(self.gates) - 1)]
        heading = self.config.control.command_frame == "heading"
        if heading:
            # The rows in the heading frame (ENU vectors rotated by minus the
            # yaw), with the arithmetic of visdyn_msgs::privileged_rows_in on the
            # bridge's messages: the yaw is the gate quaternion's yaw minus the
            # wrapped relative yaw (= self.yaw to ~1e-16), so that the graph and
            # the direct evaluation feed a policy bit-identical rows.
            rel_yaw = _wrap(g.yaw - self.yaw)
            qx, qy, qz, qw = g.quaternion
            yaw = math.atan2(2.0 * (qw * qz + qx * qy), 1.0 - 2.0 * (qy * qy + qz * qz)) - rel_yaw
            cy, sy = math.cos(yaw), math.sin(yaw)

            def rot(x: float, y: float) -> tuple[float, float]:
                return (cy * x + sy * y, -sy * x + cy * y)

        P = self.p_max
        row = [0.0] * ((P + 1) * TOKEN_WIDTH)
        mask = [0.0] * (P + 1)
        for i, pr in enumerate(self._projectiles_by_distance()[:P]):
            rx, ry, rz = pr.pos[0] - px, pr.pos[1] - py, pr.pos[2] - pz
            wx, wy = pr.vel[0] - vx, pr.vel[1] - vy
            dist = math.sqrt(rx * rx + ry * ry + rz * rz)
            if heading:
                rx, ry = rot(rx, ry)
                wx, wy = rot(wx, wy)
            o = i * TOKEN_WIDTH
            row[o : o + 7] = (rx, ry, rz, wx, wy, pr.vel[2] - vz, dist)
            mask[i] = 1.0
        gx, gy, gz = g.centre[0] - px, g.centre[1] - py, g.centre[2] - pz
        dist = math.sqrt(gx * gx + gy * gy + gz * gz)
        ux, uy = -vx, -vy
        gc, gs = math.cos(g.yaw), math.sin(g.yaw)
        if heading:
            gx, gy = rot(gx, gy)
            ux, uy = rot(ux, uy)
            gc, gs = math.cos(rel_yaw), math.sin(rel_yaw)
        o = P * TOKEN_WIDTH
        row[o : o + 9] = (gx, gy, gz, ux, uy, -vz, dist, gc, gs)
        mask[P] = 1.0
        return Observation(
            image=self._render(),
            privileged=np.array(row, dtype=np.float32),
            privileged_mask=np.array(mask, dtype=np.float32),
            prev_action=np.array(self.prev_action, dtype=np.float32),
        )
