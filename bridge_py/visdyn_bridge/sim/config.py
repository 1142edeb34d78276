"""Typed, validated configuration of the simulated world.

Every config is a frozen dataclass that checks itself at construction and
names the bad field in its error, e.g.
``ValueError("SimConfig.camera.width: must be > 0, got -3")``.
Nested configs built through :meth:`SimConfig.from_dict` (or
:func:`with_overrides`) report the full path from ``SimConfig``; a config
built on its own reports its own class name (``CameraConfig.width: ...``).

Units are SI (m, s, kg, N, rad unless a name says ``_deg``); frames follow
REP 103 (world ENU, body FLU).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

from ..topics import SPEED_CAP_MPS

#: The yaw rules (``control.yaw_mode``); the first three read only the
#: drone's own commands and state, "face_gate" reads the course's truth.
YAW_MODES = ("command", "velocity", "fixed", "face_gate")
#: The one named ablation that may fly the oracle yaw ("face_gate").
YAW_ORACLE_ABLATION = "oracle_yaw"
#: The ablation's overrides: the yaw every agent flew before 2026-12-21
#: (face_gate, slewed at 2.5 rad/s), for the row that puts the leak on record.
ORACLE_YAW_OVERRIDES = {
    "control.yaw_mode": "face_gate",
    "control.ablation": YAW_ORACLE_ABLATION,
    "control.yaw_rate_max_rps": 2.5,
}

# --------------------------------------------------------------------------
# validation helpers


def _fail(path: str, message: str, value: Any) -> None:
    raise ValueError(f"{path}: {message}, got {value!r}")


def _number(path: str, value: Any) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float):
        _fail(path, "must be a number", value)
    if not math.isfinite(value):
        _fail(path, "must be finite", value)
    return float(value)


def _positive(path: str, value: Any) -> None:
    if _number(path, value) <= 0.0:
        _fail(path, "must be > 0", value)


def _non_negative(path: str, value: Any) -> None:
    if _number(path, value) < 0.0:
        _fail(path, "must be >= 0", value)


def _in_range(path: str, value: Any, low: float, high: float) -> None:
    v = _number(path, value)
    if not low <= v <= high:
        _fail(path, f"must be in [{low}, {high}]", value)


def _positive_int(path: str, value: Any) -> None:
    if isinstance(value, bool) or not isinstance(value, int):
        _fail(path, "must be an integer", value)
    if value <= 0:
        _fail(path, "must be > 0", value)


def _non_negative_int(path: str, value: Any) -> None:
    if isinstance(value, bool) or not isinstance(value, int):
        _fail(path, "must be an integer", value)
    if value < 0:
        _fail(path, "must be >= 0", value)


def _bool(path: str, value: Any) -> None:
    if not isinstance(value, bool):
        _fail(path, "must be a bool", value)


def _choice(path: str, value: Any, choices: tuple[str, ...]) -> None:
    if value not in choices:
        _fail(path, f"must be one of {choices}", value)


def _interval(path: str, value: Any, low: float = -math.inf, high: float = math.inf) -> None:
    """A (min, max) pair with low <= min <= max <= high."""
    if not isinstance(value, tuple | list) or len(value) != 2:
        _fail(path, "must be a (min, max) pair", value)
    a = _number(path, value[0])
    b = _number(path, value[1])
    if a > b:
        _fail(path, "min must be <= max", value)
    if a < low or b > high:
        _fail(path, f"must lie in [{low}, {high}]", value)


def _rgb_interval(path: str, value: Any) -> None:
    """A ((r, g, b) low, (r, g, b) high) pair of colours in [0, 1]."""
    if not isinstance(value, tuple | list) or len(value) != 2:
        _fail(path, "must be a (low_rgb, high_rgb) pair", value)
    for part in value:
        if not isinstance(part, tuple | list) or len(part) != 3:
            _fail(path, "each colour must be (r, g, b)", value)
        for c in part:
            _in_range(path, c, 0.0, 1.0)
    for lo, hi in zip(value[0], value[1], strict=True):
        if lo > hi:
            _fail(path, "low colour must be <= high colour channel-wise", value)


class _Config:
    """Mixin: ``_check(path)`` validates; construction validates with the class name."""

    def __post_init__(self) -> None:
        self._check(type(self).__name__)

    def _check(self, path: str) -> None:  # pragma: no cover - overridden
        raise NotImplementedError

    def to_dict(self) -> dict[str, Any]:
        return _to_plain(self)


def _to_plain(obj: Any) -> Any:
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return {f.name: _to_plain(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
    if isinstance(obj, tuple | list):
        return [_to_plain(v) for v in obj]
    return obj


# --------------------------------------------------------------------------
# the configs


@dataclass(frozen=True)
class DroneConfig(_Config):
    """The Crazyflie 2.x model (its constants live in ``quadrotor.CF2X``)."""

    #: Body drag, F = -C_drag * sum(2 pi rpm / 60) * v_body (sim-facts "drag").
    drag: bool = True
    #: Ground effect per propeller, kf rpm^2 C_gnd (r_prop / 4h)^2.
    ground_effect: bool = True
    #: Start height of the drone above the ground, m (it starts hovering).
    start_height_m: float = 1.0

    def _check(self, path: str) -> None:
        _bool(f"{path}.drag", self.drag)
        _bool(f"{path}.ground_effect", self.ground_effect)
        _in_range(f"{path}.start_height_m", self.start_height_m, 0.2, 5.0)


@dataclass(frozen=True)
class ControlConfig(_Config):
    """The DSL PID velocity cascade and the action limits."""

    #: Speed cap, m/s: the action (vx, vy, vz) is clipped per axis to
    #: +-speed_cap_mps and its norm to speed_cap_mps. See docs/sim.md. The
    #: default is the system's one cap (``msgs/topics.toml`` ``[limits]``).
    speed_cap_mps: float = SPEED_CAP_MPS
    #: Minimum attitude-loop rate, Hz: the loop runs every d physics steps, d
    #: the largest divisor of the sub-step count that gives at least this
    #: rate (240 / 2 = 120 Hz by default; rpm held in between). None = once
    #: per control step, as gym-pybullet-drones does (a 2 m/s step then
    #: overshoots ~40% instead of ~15%, see docs/sim.md).
    attitude_hz: int | None = 120
    #: Yaw rule, i.e. where the body (and the camera) points. "command": the
    #: direction of the commanded horizontal velocity; "velocity": of the
    #: measured one; "fixed": the start yaw. These read only the drone's own
    #: commands and state. "face_gate" turns towards the true target gate: it
    #: reads the course's truth, an oracle for any camera-based pilot, kept
    #: only as the named ablation ``oracle_yaw`` (YAW_ORACLE_ABLATION; see
    #: research/0026-yaw-rule.md for the measurement that chose "command").
    yaw_mode: str = "command"
    #: Slew-rate limit of the yaw set-point, rad/s (1.0 kept the target gate
    #: in view longest under "command", research/0026-yaw-rule.md; the oracle
    #: ablation flies the 2.5 it had, ORACLE_YAW_OVERRIDES).
    yaw_rate_max_rps: float = 1.0
    #: "command" / "velocity": under this horizontal speed, m/s, the yaw
    #: set-point holds (the direction of a near-zero vector is noise).
    yaw_min_speed_mps: float = 0.5
    #: The named ablation this flight is ("" = none). "oracle_yaw" is the only
    #: one, and the only way to fly yaw_mode "face_gate".
    ablation: str = ""
    #: Frame of the action and of the privileged rows. "world": ENU (x east,
    #: y north). "heading": the drone's yaw frame (x forward along the body's
    #: heading, y left, z up: FLU without roll and pitch): the action is
    #: rotated by the drone's measured yaw into ENU before the velocity loop,
    #: and the rows' relative positions and velocities are rotated by minus
    #: the yaw, the gate yaw taken relative to it. Only the heading frame is
    #: observable from the body-fixed camera (research/0004-heading-frame.md).
    command_frame: str = "world"

    def _check(self, path: str) -> None:
        _in_range(f"{path}.speed_cap_mps", self.speed_cap_mps, 0.1, 8.3)
        if self.attitude_hz is not None:
            _positive_int(f"{path}.attitude_hz", self.attitude_hz)
        _choice(f"{path}.yaw_mode", self.yaw_mode, YAW_MODES)
        _choice(f"{path}.ablation", self.ablation, ("", YAW_ORACLE_ABLATION))
        if (self.yaw_mode == "face_gate") != (self.ablation == YAW_ORACLE_ABLATION):
            _fail(
                f"{path}.yaw_mode",
                '"face_gate" turns the camera towards the true target gate (an oracle for '
                f"a camera-based pilot): allowed only in the named ablation, {path}.ablation"
                f' = "{YAW_ORACLE_ABLATION}", which in turn needs yaw_mode "face_gate"; '
                f"got ablation {self.ablation!r} and yaw_mode",
                self.yaw_mode,
            )
        _positive(f"{path}.yaw_rate_max_rps", self.yaw_rate_max_rps)
        _in_range(f"{path}.yaw_min_speed_mps", self.yaw_min_speed_mps, 0.0, 8.3)
        _choice(f"{path}.command_frame", self.command_frame, ("world", "heading"))


@dataclass(frozen=True)
class CameraConfig(_Config):
    """The onboard RGB camera (pinhole, body-fixed, rolls with the drone)."""

    #: Render frames at all; off, the observation image is zeros.
    enabled: bool = True
    width: int = 64
    height: int = 64
    #: Vertical field of view, degrees (aspect = width / height).
    fov_deg: float = 60.0
    near_m: float = 0.0397
    far_m: float = 100.0
    #: Mount: optical centre in the body frame (FLU), m, and the pitch of the
    #: optical axis above body +x, degrees (positive looks up).
    mount_xyz_m: tuple[float, float, float] = (0.0, 0.0, 0.0397)
    mount_pitch_deg: float = 0.0
    #: Frame rate, Hz; None = the control rate. The frame interval must divide
    #: the control period (rate a multiple of control_hz) and be a whole
    #: number of physics steps, so every observation holds a fresh frame.
    rate_hz: int | None = None
    #: "tiny" (CPU TinyRenderer, always there) or "egl" (hardware OpenGL via
    #: pybullet's eglRendererPlugin; falls back to "tiny" with a warning when
    #: no EGL driver loads).
    renderer: str = "tiny"

    def _check(self, path: str) -> None:
        _bool(f"{path}.enabled", self.enabled)
        _positive_int(f"{path}.width", self.width)
        _positive_int(f"{path}.height", self.height)
        if self.width > 1024:
            _fail(f"{path}.width", "must be <= 1024", self.width)
        if self.height > 1024:
            _fail(f"{path}.height", "must be <= 1024", self.height)
        _in_range(f"{path}.fov_deg", self.fov_deg, 1.0, 170.0)
        _positive(f"{path}.near_m", self.near_m)
        _positive(f"{path}.far_m", self.far_m)
        if self.far_m <= self.near_m:
            _fail(f"{path}.far_m", f"must be > near_m ({self.near_m})", self.far_m)
        if not isinstance(self.mount_xyz_m, tuple | list) or len(self.mount_xyz_m) != 3:
            _fail(f"{path}.mount_xyz_m", "must be (x, y, z)", self.mount_xyz_m)
        for v in self.mount_xyz_m:
            _in_range(f"{path}.mount_xyz_m", v, -0.5, 0.5)
        _in_range(f"{path}.mount_pitch_deg", self.mount_pitch_deg, -90.0, 90.0)
        if self.rate_hz is not None:
            _positive_int(f"{path}.rate_hz", self.rate_hz)
        _choice(f"{path}.renderer", self.renderer, ("tiny", "egl"))


@dataclass(frozen=True)
class CourseConfig(_Config):
    """The seeded gate course."""

    num_gates: int = 5
    #: Inner opening of a gate, m.
    opening_width_m: float = 0.8
    opening_height_m: float = 0.8
    #: Frame bar cross-section (thickness in the gate plane, depth along the
    #: passage direction), m.
    bar_thickness_m: float = 0.1
    bar_depth_m: float = 0.1
    #: A post from the ground to the bottom bar (touching it is a crash).
    post: bool = True
    #: Distance between consecutive gates (and start -> first gate), m.
    spacing_range_m: tuple[float, float] = (3.0, 5.0)
    #: Change of path heading per gate, +- degrees.
    turn_max_deg: float = 30.0
    #: Gate yaw offset from the path heading, +- degrees.
    yaw_offset_max_deg: float = 15.0
    #: Height of the gate centre, m.
    height_range_m: tuple[float, float] = (0.8, 1.6)
    #: Out-of-bounds margin around the course's bounding box, m; the ceiling.
    bounds_margin_m: float = 3.0
    ceiling_m: float = 4.0
    #: A crossing of the target gate's plane in the right direction that
    #: misses the opening by less than this is recorded as a miss, m.
    miss_radius_m: float = 2.0

    def _check(self, path: str) -> None:
        _positive_int(f"{path}.num_gates", self.num_gates)
        if self.num_gates > 50:
            _fail(f"{path}.num_gates", "must be <= 50", self.num_gates)
        _in_range(f"{path}.opening_width_m", self.opening_width_m, 0.15, 5.0)
        _in_range(f"{path}.opening_height_m", self.opening_height_m, 0.15, 5.0)
        _in_range(f"{path}.bar_thickness_m", self.bar_thickness_m, 0.01, 1.0)
        _in_range(f"{path}.bar_depth_m", self.bar_depth_m, 0.01, 1.0)
        _bool(f"{path}.post", self.post)
        _interval(f"{path}.spacing_range_m", self.spacing_range_m, 0.5, 50.0)
        _in_range(f"{path}.turn_max_deg", self.turn_max_deg, 0.0, 90.0)
        _in_range(f"{path}.yaw_offset_max_deg", self.yaw_offset_max_deg, 0.0, 60.0)
        _interval(f"{path}.height_range_m", self.height_range_m, 0.1, 10.0)
        lowest_bottom = self.height_range_m[0] - self.opening_height_m / 2 - self.bar_thickness_m
        if lowest_bottom <= 0.0:
            _fail(
                f"{path}.height_range_m",
                "the lowest gate's frame would reach into the ground",
                self.height_range_m,
            )
        _positive(f"{path}.bounds_margin_m", self.bounds_margin_m)
        _positive(f"{path}.ceiling_m", self.ceiling_m)
        top = self.height_range_m[1] + self.opening_height_m / 2 + self.bar_thickness_m
        if self.ceiling_m <= top:
            _fail(
                f"{path}.ceiling_m",
                f"must be above the highest gate top ({top:.2f})",
                self.ceiling_m,
            )
        _positive(f"{path}.miss_radius_m", self.miss_radius_m)


@dataclass(frozen=True)
class ProjectileConfig(_Config):
    """Ballistic spheres thrown at the drone."""

    enabled: bool = True
    #: P_max: at most this many in flight; the privileged input's capacity.
    max_in_flight: int = 3
    radius_m: float = 0.05
    mass_kg: float = 0.005  # a 10 cm foam ball
    #: Mean launch rate (a Poisson process sampled per control step), 1/s.
    launch_rate_hz: float = 0.8
    #: No launch before this time, s.
    first_launch_s: float = 1.0
    #: Mean speed along the chord from launch point to aim point, m/s; the
    #: flight time is chord / speed (the "warning").
    speed_range_mps: tuple[float, float] = (4.0, 10.0)
    #: Horizontal distance of the launch point from the drone, m.
    launch_distance_range_m: tuple[float, float] = (3.0, 5.0)
    #: Height of the launch point above the ground, m.
    launch_height_range_m: tuple[float, float] = (0.3, 2.0)
    #: Launch bearing within +- this of the drone's heading (camera axis), deg.
    launch_bearing_max_deg: float = 40.0
    #: Fraction of throws aimed at the predicted (constant-velocity) position
    #: at arrival; the rest aim at the current position.
    predicted_aim_fraction: float = 0.5
    #: Standard deviation of the aim point per axis, m (seeded spread).
    aim_spread_m: float = 0.1
    #: Removed once moving away from the drone and farther than this, m.
    pass_distance_m: float = 1.0

    def _check(self, path: str) -> None:
        _bool(f"{path}.enabled", self.enabled)
        _positive_int(f"{path}.max_in_flight", self.max_in_flight)
        if self.max_in_flight > 16:
            _fail(f"{path}.max_in_flight", "must be <= 16", self.max_in_flight)
        _in_range(f"{path}.radius_m", self.radius_m, 0.005, 0.5)
        _positive(f"{path}.mass_kg", self.mass_kg)
        _non_negative(f"{path}.launch_rate_hz", self.launch_rate_hz)
        _non_negative(f"{path}.first_launch_s", self.first_launch_s)
        _interval(f"{path}.speed_range_mps", self.speed_range_mps, 0.1, 50.0)
        _interval(f"{path}.launch_distance_range_m", self.launch_distance_range_m, 0.5, 30.0)
        _interval(f"{path}.launch_height_range_m", self.launch_height_range_m, 0.0, 10.0)
        _in_range(f"{path}.launch_bearing_max_deg", self.launch_bearing_max_deg, 0.0, 180.0)
        _in_range(f"{path}.predicted_aim_fraction", self.predicted_aim_fraction, 0.0, 1.0)
        _non_negative(f"{path}.aim_spread_m", self.aim_spread_m)
        _positive(f"{path}.pass_distance_m", self.pass_distance_m)


@dataclass(frozen=True)
class RewardConfig(_Config):
    """Reward terms (the method's three, plus an optional crash penalty)."""

    gate_bonus: float = 10.0
    hit_penalty: float = 10.0
    #: Reward per metre of progress towards the target gate centre (negative
    #: when moving away).
    progress_scale: float = 1.0
    #: Not in the method; a crash already forfeits the remaining bonuses.
    #: Set to 0 for the method's reward exactly.
    crash_penalty: float = 5.0
    #: "end": a hit terminates the episode (outcome "hit"); "penalize": the
    #: penalty is paid, the projectile is removed, the episode goes on.
    on_hit: str = "end"

    def _check(self, path: str) -> None:
        _non_negative(f"{path}.gate_bonus", self.gate_bonus)
        _non_negative(f"{path}.hit_penalty", self.hit_penalty)
        _non_negative(f"{path}.progress_scale", self.progress_scale)
        _non_negative(f"{path}.crash_penalty", self.crash_penalty)
        _choice(f"{path}.on_hit", self.on_hit, ("end", "penalize"))


@dataclass(frozen=True)
class WindConfig(_Config):
    """Steady wind plus gusts, as fractions of the drone's weight (m g)."""

    #: Steady horizontal force magnitude drawn per episode, fraction of weight.
    steady_frac_range: tuple[float, float] = (0.0, 0.0)
    #: Peak gust force drawn per gust, fraction of weight.
    gust_frac_range: tuple[float, float] = (0.0, 0.0)
    #: Mean gust rate (Poisson), 1/s; duration of one gust (1 - cos shape), s.
    gust_rate_hz: float = 0.0
    gust_duration_range_s: tuple[float, float] = (0.5, 1.5)
    #: The total wind force is clipped to this fraction of the weight.
    max_frac: float = 1.0 / 3.0

    def _check(self, path: str) -> None:
        _interval(f"{path}.steady_frac_range", self.steady_frac_range, 0.0, 1.0)
        _interval(f"{path}.gust_frac_range", self.gust_frac_range, 0.0, 1.0)
        _non_negative(f"{path}.gust_rate_hz", self.gust_rate_hz)
        _interval(f"{path}.gust_duration_range_s", self.gust_duration_range_s, 0.05, 10.0)
        _in_range(f"{path}.max_frac", self.max_frac, 0.0, 1.0)

    @property
    def active(self) -> bool:
        return self.steady_frac_range[1] > 0.0 or (
            self.gust_rate_hz > 0.0 and self.gust_frac_range[1] > 0.0
        )


@dataclass(frozen=True)
class LightingConfig(_Config):
    """TinyRenderer lighting, drawn per episode from these ranges."""

    #: Light direction: azimuth (from +x, counter-clockwise) and elevation, deg.
    azimuth_range_deg: tuple[float, float] = (225.0, 225.0)
    elevation_range_deg: tuple[float, float] = (60.0, 60.0)
    color_range: tuple[tuple[float, float, float], tuple[float, float, float]] = (
        (1.0, 1.0, 1.0),
        (1.0, 1.0, 1.0),
    )
    ambient_range: tuple[float, float] = (0.6, 0.6)
    diffuse_range: tuple[float, float] = (0.35, 0.35)
    specular_range: tuple[float, float] = (0.05, 0.05)
    #: Shadows roughly double the render cost; off in nominal.
    shadows: bool = False

    def _check(self, path: str) -> None:
        _interval(f"{path}.azimuth_range_deg", self.azimuth_range_deg, -360.0, 720.0)
        _interval(f"{path}.elevation_range_deg", self.elevation_range_deg, 1.0, 90.0)
        _rgb_interval(f"{path}.color_range", self.color_range)
        _interval(f"{path}.ambient_range", self.ambient_range, 0.0, 1.0)
        _interval(f"{path}.diffuse_range", self.diffuse_range, 0.0, 1.0)
        _interval(f"{path}.specular_range", self.specular_range, 0.0, 1.0)
        _bool(f"{path}.shadows", self.shadows)


@dataclass(frozen=True)
class SceneryConfig(_Config):
    """Ground, background and distractor objects, drawn per episode."""

    #: Ground look: "plain" colour, "checker" or "noise" texture, or "random"
    #: (one of the three per episode).
    ground: str = "plain"
    ground_color_range: tuple[tuple[float, float, float], tuple[float, float, float]] = (
        (0.42, 0.48, 0.40),
        (0.42, 0.48, 0.40),
    )
    #: Background walls around the course: "none" (the renderer's white),
    #: "plain" colour, "stripes" texture, or "random" (plain or stripes).
    background: str = "plain"
    background_color_range: tuple[tuple[float, float, float], tuple[float, float, float]] = (
        (0.62, 0.74, 0.86),
        (0.62, 0.74, 0.86),
    )
    #: Gate frame colour.
    gate_color_range: tuple[tuple[float, float, float], tuple[float, float, float]] = (
        (0.95, 0.45, 0.05),
        (0.95, 0.45, 0.05),
    )
    #: Static distractor objects (boxes, cylinders, spheres) kept this far
    #: from the flight path; touching one is a crash.
    distractors_range: tuple[int, int] = (0, 0)
    distractor_clearance_m: float = 1.2

    def _check(self, path: str) -> None:
        _choice(f"{path}.ground", self.ground, ("plain", "checker", "noise", "random"))
        _rgb_interval(f"{path}.ground_color_range", self.ground_color_range)
        _choice(f"{path}.background", self.background, ("none", "plain", "stripes", "random"))
        _rgb_interval(f"{path}.background_color_range", self.background_color_range)
        _rgb_interval(f"{path}.gate_color_range", self.gate_color_range)
        r = self.distractors_range
        if not isinstance(r, tuple | list) or len(r) != 2:
            _fail(f"{path}.distractors_range", "must be a (min, max) pair", r)
        _non_negative_int(f"{path}.distractors_range", r[0])
        _non_negative_int(f"{path}.distractors_range", r[1])
        if r[0] > r[1] or r[1] > 64:
            _fail(f"{path}.distractors_range", "must satisfy 0 <= min <= max <= 64", r)
        _positive(f"{path}.distractor_clearance_m", self.distractor_clearance_m)


@dataclass(frozen=True)
class ConditionsConfig(_Config):
    """One named condition: wind, lighting and scenery (see conditions.py)."""

    name: str = "nominal"
    wind: WindConfig = field(default_factory=WindConfig)
    lighting: LightingConfig = field(default_factory=LightingConfig)
    scenery: SceneryConfig = field(default_factory=SceneryConfig)

    def _check(self, path: str) -> None:
        if not isinstance(self.name, str) or not self.name:
            _fail(f"{path}.name", "must be a non-empty string", self.name)
        _typed(f"{path}.wind", self.wind, WindConfig)
        _typed(f"{path}.lighting", self.lighting, LightingConfig)
        _typed(f"{path}.scenery", self.scenery, SceneryConfig)
        self.wind._check(f"{path}.wind")
        self.lighting._check(f"{path}.lighting")
        self.scenery._check(f"{path}.scenery")


def _typed(path: str, value: Any, cls: type) -> None:
    if not isinstance(value, cls):
        _fail(path, f"must be a {cls.__name__}", type(value).__name__)


@dataclass(frozen=True)
class SimConfig(_Config):
    """Everything that defines the simulated task."""

    physics_hz: int = 240
    control_hz: int = 30
    #: Episode time limit, s (truncation).
    time_limit_s: float = 20.0
    drone: DroneConfig = field(default_factory=DroneConfig)
    control: ControlConfig = field(default_factory=ControlConfig)
    camera: CameraConfig = field(default_factory=CameraConfig)
    course: CourseConfig = field(default_factory=CourseConfig)
    projectiles: ProjectileConfig = field(default_factory=ProjectileConfig)
    reward: RewardConfig = field(default_factory=RewardConfig)
    conditions: ConditionsConfig = field(default_factory=ConditionsConfig)
    #: Training randomization: when non-empty, each episode draws one preset
    #: name from this pool (seeded) instead of using ``conditions``.
    condition_pool: tuple[str, ...] = ()

    def _check(self, path: str) -> None:
        _positive_int(f"{path}.physics_hz", self.physics_hz)
        _positive_int(f"{path}.control_hz", self.control_hz)
        if self.physics_hz % self.control_hz != 0:
            _fail(
                f"{path}.control_hz",
                f"physics_hz ({self.physics_hz}) must be a multiple of it",
                self.control_hz,
            )
        _positive(f"{path}.time_limit_s", self.time_limit_s)
        for name, cls in (
            ("drone", DroneConfig),
            ("control", ControlConfig),
            ("camera", CameraConfig),
            ("course", CourseConfig),
            ("projectiles", ProjectileConfig),
            ("reward", RewardConfig),
            ("conditions", ConditionsConfig),
        ):
            sub = getattr(self, name)
            _typed(f"{path}.{name}", sub, cls)
            sub._check(f"{path}.{name}")
        att = self.control.attitude_hz
        if att is not None and att > self.physics_hz:
            _fail(f"{path}.control.attitude_hz", f"must be <= physics_hz ({self.physics_hz})", att)
        cam = self.camera.rate_hz
        if cam is not None and (cam % self.control_hz != 0 or self.physics_hz % cam != 0):
            _fail(
                f"{path}.camera.rate_hz",
                f"the frame interval must divide the control period: must be a multiple "
                f"of control_hz ({self.control_hz}) that divides physics_hz "
                f"({self.physics_hz})",
                cam,
            )
        if not isinstance(self.condition_pool, tuple):
            _fail(f"{path}.condition_pool", "must be a tuple of preset names", self.condition_pool)
        if self.condition_pool:
            from .conditions import PRESET_NAMES  # local: conditions imports config

            for name in self.condition_pool:
                if name not in PRESET_NAMES:
                    _fail(f"{path}.condition_pool", f"unknown preset (known: {PRESET_NAMES})", name)

    # -- derived -----------------------------------------------------------
    @property
    def substeps(self) -> int:
        """Physics steps per control step."""
        return self.physics_hz // self.control_hz

    @property
    def attitude_every(self) -> int:
        """Physics steps per attitude-loop update (a divisor of substeps)."""
        att = self.control.attitude_hz
        if att is None:
            return self.substeps
        best = 1
        for d in range(1, self.substeps + 1):
            if self.substeps % d == 0 and self.physics_hz / d >= att:
                best = d
        return best

    @property
    def frames_per_step(self) -> int:
        """Camera frames rendered per control step (the last is observed)."""
        return (self.camera.rate_hz or self.control_hz) // self.control_hz

    @property
    def max_steps(self) -> int:
        return int(math.ceil(self.time_limit_s * self.control_hz - 1e-9))

    @property
    def p_max(self) -> int:
        return self.projectiles.max_in_flight

    # -- construction from plain data ---------------------------------------
    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> SimConfig:
        """Build from nested plain data (e.g. JSON); errors carry the full path."""
        return _build(cls, data, "SimConfig")


_NESTED: dict[type, dict[str, type]] = {
    SimConfig: {
        "drone": DroneConfig,
        "control": ControlConfig,
        "camera": CameraConfig,
        "course": CourseConfig,
        "projectiles": ProjectileConfig,
        "reward": RewardConfig,
        "conditions": ConditionsConfig,
    },
    ConditionsConfig: {
        "wind": WindConfig,
        "lighting": LightingConfig,
        "scenery": SceneryConfig,
    },
}


def _freeze(value: Any) -> Any:
    if isinstance(value, list):
        return tuple(_freeze(v) for v in value)
    return value


def _build(cls: type, data: Any, path: str) -> Any:
    if isinstance(data, cls):
        data._check(path)
        return data
    if not isinstance(data, Mapping):
        _fail(path, f"must be a mapping for {cls.__name__}", type(data).__name__)
    names = {f.name for f in dataclasses.fields(cls)}
    kwargs: dict[str, Any] = {}
    for key, value in data.items():
        if key not in names:
            _fail(f"{path}.{key}", f"unknown field of {cls.__name__}", value)
        sub = _NESTED.get(cls, {}).get(key)
        kwargs[key] = _build(sub, value, f"{path}.{key}") if sub else _freeze(value)
    try:
        obj = cls(**kwargs)
    except ValueError as err:
        msg = str(err)
        prefix = cls.__name__
        if msg.startswith(prefix + ".") or msg.startswith(prefix + ":"):
            msg = path + msg[len(prefix) :]
        raise ValueError(msg) from None
    return obj


def with_overrides(config: SimConfig, overrides: Mapping[str, Any]) -> SimConfig:
    """A copy of ``config`` with dotted-path overrides, e.g.
    ``{"camera.width": 96, "projectiles.enabled": False}``; validated."""
    data = config.to_dict()
    for dotted, value in overrides.items():
        node = data
        parts = dotted.split(".")
        for part in parts[:-1]:
            if not isinstance(node, dict) or part not in node:
                _fail(f"SimConfig.{dotted}", "no such field", value)
            node = node[part]
        if not isinstance(node, dict) or parts[-1] not in node:
            _fail(f"SimConfig.{dotted}", "no such field", value)
        node[parts[-1]] = value
    return SimConfig.from_dict(data)
