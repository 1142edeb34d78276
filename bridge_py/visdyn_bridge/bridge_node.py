"""The simulator bridge node: runs the world and speaks ROS 2.

Publishes `/clock`, `/camera/image_raw` (+ `/camera/camera_info`),
`/visdyn/projectiles`, `/visdyn/target_gate`, `/odom`, `/visdyn/episode`;
subscribes `/cmd_vel` (linear velocity, world frame, m/s).

Transport: Cyclone DDS (`transport:=cyclonedds`, the default, no ROS 2
install needed) or rclpy where a ROS 2 install provides it
(`transport:=rclpy`): same topics, types, QoS and behaviour.

Modes:
- `lockstep`: after publishing the state of control step k the world waits
  for the next `/cmd_vel` (or `lockstep_timeout_s`, then hovers for that
  step) and advances one step with it, so a run is deterministic and as fast
  as the nodes allow; before the first step it waits (`peer_wait_s`) for a
  subscriber to the camera and a `/cmd_vel` publisher, so a bridge started
  before the other nodes loses no frame;
- `realtime`: the world advances at wall-clock speed times
  `realtime_factor` (1.0; 0.5 is half speed, for a human pilot), applying
  the latest command (none yet: hover).

The bridge is the clock of the graph in both modes: it publishes `/clock`
(sim time, monotonic across episodes) and stamps everything with it, so the
other nodes run with `use_sim_time:=true`, as with any ROS 2 simulator.

Per control step the order is `/clock`, privileged truth and `/odom`, then
the image: a node that acts on the image has everything of that step. The
final state of an episode is published without an image (nothing acts on
it), then the DONE event. A lockstep run is deterministic when it had no
timeouts (the scoreboard counts them).

    python -m visdyn_bridge.bridge_node --ros-args -p seed:=7 -p mode:=lockstep
"""

from __future__ import annotations

import json
import math
import signal
import sys
import time
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np

from visdyn_bridge import dds, topics
from visdyn_bridge.msgs import (
    builtin_interfaces,
    geometry_msgs,
    nav_msgs,
    rosgraph_msgs,
    sensor_msgs,
    std_msgs,
    visdyn_msgs,
)
from visdyn_bridge.rosargs import RosArgs, RosArgsError, node_params

EVENT_CODES = {
    "gate_passed": visdyn_msgs.EpisodeEvent.GATE_PASSED,
    "hit": visdyn_msgs.EpisodeEvent.HIT,
    "crash": visdyn_msgs.EpisodeEvent.CRASH,
    "done": visdyn_msgs.EpisodeEvent.DONE,
}

#: The node's parameters and their defaults (types are checked).
DEFAULTS: dict[str, Any] = {
    "mode": "lockstep",
    "realtime_factor": 1.0,
    "seed": 0,
    "episodes": 1,
    "condition": "nominal",
    "lockstep_timeout_s": 1.0,
    #: lockstep: wait up to this long before the first step for a subscriber to
    #: the camera and a /cmd_vel publisher (0: do not wait); see wait_for_peers
    "peer_wait_s": 10.0,
    "camera_width": 64,
    "camera_height": 64,
    "gates": 5,
    "max_projectiles": 3,
    "projectiles": True,  # false: no throws (the reduced task)
    "time_limit_s": 20.0,
    #: The frame /cmd_vel is flown in: "world" (ENU) or "heading" (the drone's
    #: yaw frame, the sim's control.command_frame); the policy node checks its
    #: policy against the same launch argument.
    "command_frame": "world",
    #: The yaw rule (the sim's control.yaw_mode): "command" (the default),
    #: "velocity" or "fixed"; "face_gate", the oracle, only with
    #: ablation:=oracle_yaw (docs/sim.md).
    "yaw_mode": "command",
    #: The named ablation this graph flies ("" = none; "oracle_yaw").
    "ablation": "",
    #: The node whose /cmd_vel the drone flies (fully qualified): once it is in
    #: the graph, commands from any other writer are refused and counted
    #: (foreign_commands). "" accepts every writer.
    "command_node": "/cmd_vel_node",
    "fake_world": False,
    "scoreboard_path": "",
    "latency_path": "",
    "transport": "cyclonedds",
}


class WorldLike(Protocol):
    """What the bridge needs of a world (the PyBullet `World`, or `FakeWorld`)."""

    dt_s: float
    p_max: int

    def reset(self, seed: int, condition: str | None = None) -> Any: ...
    def step(self, action) -> Any: ...
    def truth(self) -> Any: ...


def stamp(secs: float) -> builtin_interfaces.Time:
    whole = math.floor(secs)
    nanos = int(round((secs - whole) * 1e9))
    if nanos >= 1_000_000_000:
        whole, nanos = whole + 1, nanos - 1_000_000_000
    return builtin_interfaces.Time(sec=int(whole), nanosec=nanos)


def _vec(v) -> geometry_msgs.Vector3:
    return geometry_msgs.Vector3(float(v[0]), float(v[1]), float(v[2]))


def _wrap(a: float) -> float:
    return (a + math.pi) % (2.0 * math.pi) - math.pi


def image_msg(image: np.ndarray, t: builtin_interfaces.Time) -> sensor_msgs.Image:
    h, w, _ = image.shape
    return sensor_msgs.Image(
        header=std_msgs.Header(stamp=t, frame_id="camera_link"),
        height=h,
        width=w,
        encoding="rgb8",
        is_bigendian=0,
        step=w * 3,
        data=np.ascontiguousarray(image, dtype=np.uint8).tobytes(),
    )


def camera_info_msg(width: int, height: int, fov_deg: float, t) -> sensor_msgs.CameraInfo:
    """Pinhole intrinsics of the onboard camera (fov is vertical, square pixels)."""
    fy = (height / 2.0) / math.tan(math.radians(fov_deg) / 2.0)
    fx = fy
    cx, cy = width / 2.0, height / 2.0
    return sensor_msgs.CameraInfo(
        header=std_msgs.Header(stamp=t, frame_id="camera_link"),
        height=height,
        width=width,
        distortion_model="plumb_bob",
        d=[0.0] * 5,
        k=[fx, 0.0, cx, 0.0, fy, cy, 0.0, 0.0, 1.0],
        r=[1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0],
        p=[fx, 0.0, cx, 0.0, 0.0, fy, cy, 0.0, 0.0, 0.0, 1.0, 0.0],
    )


def projectiles_msg(truth, p_max: int, t) -> visdyn_msgs.ProjectileArray:
    dp, dv = truth.drone_position, truth.drone_velocity
    items = []
    for pr in truth.projectiles[:p_max]:
        rel = [pr.position[i] - dp[i] for i in range(3)]
        items.append(
            visdyn_msgs.Projectile(
                projectile_id=int(pr.projectile_id),
                position=geometry_msgs.Point(*map(float, pr.position)),
                velocity=_vec(pr.velocity),
                relative_position=_vec(rel),
                relative_velocity=_vec([pr.velocity[i] - dv[i] for i in range(3)]),
                distance=math.sqrt(sum(x * x for x in rel)),
                radius=float(pr.radius_m),
            )
        )
    return visdyn_msgs.ProjectileArray(
        header=std_msgs.Header(stamp=t, frame_id="world"), max_projectiles=p_max, projectiles=items
    )


def gate_msg(truth, t) -> visdyn_msgs.Gate:
    g, dp = truth.gate, truth.drone_position
    rel = [g.centre[i] - dp[i] for i in range(3)]
    qx, qy, qz, qw = g.quaternion
    return visdyn_msgs.Gate(
        header=std_msgs.Header(stamp=t, frame_id="world"),
        gate_index=int(truth.gate_index),
        gate_count=int(truth.gate_count),
        course_complete=bool(truth.course_complete),
        pose=geometry_msgs.Pose(
            position=geometry_msgs.Point(*map(float, g.centre)),
            orientation=geometry_msgs.Quaternion(qx, qy, qz, qw),
        ),
        relative_position=_vec(rel),
        relative_velocity=_vec([-x for x in truth.drone_velocity]),
        relative_yaw=_wrap(g.yaw - truth.drone_yaw),
        distance=math.sqrt(sum(x * x for x in rel)),
        opening_width=float(g.width_m),
        opening_height=float(g.height_m),
    )


def odom_msg(truth, quat, ang_vel, t) -> nav_msgs.Odometry:
    return nav_msgs.Odometry(
        header=std_msgs.Header(stamp=t, frame_id="world"),
        child_frame_id="base_link",
        pose=geometry_msgs.PoseWithCovariance(
            pose=geometry_msgs.Pose(
                position=geometry_msgs.Point(*map(float, truth.drone_position)),
                orientation=geometry_msgs.Quaternion(*map(float, quat)),
            )
        ),
        twist=geometry_msgs.TwistWithCovariance(
            # Linear velocity in the world frame here (the truth the evaluator wants).
            twist=geometry_msgs.Twist(linear=_vec(truth.drone_velocity), angular=_vec(ang_vel))
        ),
    )


class LatencyProbe:
    """Image publication -> first /cmd_vel arrival, wall clock, per frame."""

    def __init__(self) -> None:
        import threading

        self._lock = threading.Lock()
        self._pending: float | None = None
        self.samples_s: list[float] = []
        self.frames = 0
        self.answered = 0

    def published(self) -> None:
        with self._lock:
            self.frames += 1
            self._pending = time.perf_counter()

    def arrived(self) -> None:
        now = time.perf_counter()
        with self._lock:
            if self._pending is not None:
                self.samples_s.append(now - self._pending)
                self.answered += 1
                self._pending = None

    @property
    def dropped(self) -> int:
        """Frames that no command answered before the next frame."""
        return self.frames - self.answered


@dataclass
class EpisodeRecord:
    seed: int
    condition: str
    outcome: str | None = None
    gates_passed: int = 0
    gate_count: int = 0
    hits: int = 0
    time_s: float = 0.0
    mean_time_between_gates_s: float | None = None
    steps: int = 0
    lockstep_timeouts: int = 0
    #: /cmd_vel samples refused during the episode: not finite as the float32
    #: the physics takes (NaN, inf, 1e308); they never reach the world.
    rejected_commands: int = 0
    #: /cmd_vel samples from a writer other than `command_node`'s, refused.
    foreign_commands: int = 0
    mode: str = "lockstep"
    realtime_factor: float = 1.0
    trajectory: list[tuple[float, float, float]] = field(default_factory=list)
    commands: list[tuple[float, float, float]] = field(default_factory=list)


class LogThrottle:
    """At most one log line a second for a per-message event: ``hit()`` is
    the number of events the line reports (0: stay quiet), those since the
    last line included."""

    def __init__(self, period_s: float = 1.0) -> None:
        self.period_s = period_s
        self._at: float | None = None
        self._since = 0

    def hit(self) -> int:
        self._since += 1
        now = time.monotonic()
        if self._at is not None and now - self._at < self.period_s:
            return 0
        n, self._at, self._since = self._since, now, 0
        return n


class BridgeNode:
    """The bridge: one world, one ROS node."""

    def __init__(self, world: WorldLike, node: dds.RosNode, args: RosArgs, params: dict[str, Any]):
        self.world, self.node, self.args, self.params = world, node, args, params
        w = lambda spec: node.create_writer(spec, args.remap(spec.name))  # noqa: E731
        self.pub_clock = w(topics.CLOCK)
        self.pub_image = w(topics.CAMERA_IMAGE)
        self.pub_info = w(topics.CAMERA_INFO)
        self.pub_projectiles = w(topics.PROJECTILES)
        self.pub_gate = w(topics.TARGET_GATE)
        self.pub_odom = w(topics.ODOM)
        self.pub_episode = w(topics.EPISODE)
        self.sub_cmd = node.create_reader(topics.CMD_VEL, args.remap(topics.CMD_VEL.name))
        # Latency: wall time of each image publication, and of the first
        # /cmd_vel that arrives after it (stamped by a listener in Cyclone's
        # receive thread, so the bridge's own loop does not add to it).
        self.latency = LatencyProbe()
        from cyclonedds.core import Listener

        if hasattr(self.sub_cmd, "set_listener"):  # Cyclone DDS
            self._cmd_listener = Listener(on_data_available=lambda _r: self.latency.arrived())
            self.sub_cmd.set_listener(self._cmd_listener)
        else:  # rclpy: the subscription callback stamps arrivals
            self.sub_cmd.on_arrival = self.latency.arrived
        self.clock_offset_s = 0.0  # /clock stays monotonic across episodes
        self.last_cmd = (0.0, 0.0, 0.0)
        self.rejected_cmds = 0
        self._rejected_log = LogThrottle()
        self.command_node = str(params.get("command_node", ""))
        self.foreign_cmds = 0
        self._foreign_log = LogThrottle()
        self._writer_guids: dict[int, bytes] = {}
        self._legit: frozenset[bytes] = frozenset()
        self._legit_at = -math.inf
        #: The episodes finished so far (what a stopped run still reports).
        self.records: list[EpisodeRecord] = []
        self._record: EpisodeRecord | None = None

    # -- publishing

    def _now(self) -> float:
        return self.clock_offset_s + float(self.world.truth().time_s)

    def publish_step(self, obs, record: EpisodeRecord, image: bool = True) -> None:
        truth = self.world.truth()
        t = stamp(self.clock_offset_s + float(truth.time_s))
        self.pub_clock.write(rosgraph_msgs.Clock(clock=t))
        self.pub_projectiles.write(projectiles_msg(truth, self.world.p_max, t))
        self.pub_gate.write(gate_msg(truth, t))
        quat = getattr(
            self.world,
            "quat",
            (0.0, 0.0, math.sin(truth.drone_yaw / 2), math.cos(truth.drone_yaw / 2)),
        )
        self.pub_odom.write(
            odom_msg(truth, quat, getattr(self.world, "ang_vel", (0.0, 0.0, 0.0)), t)
        )
        h, wd, _ = obs.image.shape
        self.pub_info.write(camera_info_msg(wd, h, self.params.get("fov_deg", 60.0), t))
        if image:
            msg = image_msg(obs.image, t)
            self.latency.published()
            self.pub_image.write(msg)
        record.trajectory.append(tuple(float(x) for x in truth.drone_position))

    def publish_event(
        self,
        code: int,
        record: EpisodeRecord,
        index: int,
        step: int,
        gate: int,
        outcome: str = "",
        detail: str = "",
        at_s: float | None = None,
    ) -> None:
        t = self._now() if at_s is None else at_s
        self.pub_episode.write(
            visdyn_msgs.EpisodeEvent(
                header=std_msgs.Header(stamp=stamp(t), frame_id="world"),
                event=code,
                episode_seed=record.seed,
                episode_index=index,
                step=step,
                gate_index=gate,
                gates_passed=record.gates_passed,
                hits=record.hits,
                condition=record.condition,
                outcome=outcome,
                detail=detail,
            )
        )

    # -- commands

    def _take_commands(self) -> bool:
        """Takes /cmd_vel samples; True when a valid one arrived. A command is
        valid when it is finite as the float32 the physics takes (1e308 is a
        finite float64 but inf in float32): the others are refused, counted
        (the run's and the episode's scoreboard) and logged at most once a
        second, and never reach the world."""
        got = False
        for c in self.sub_cmd.take(N=64):
            if not self._from_command_node(c):
                continue
            v = (c.linear.x, c.linear.y, c.linear.z)
            if not bool(np.all(np.isfinite(np.asarray(v, dtype=np.float64).astype(np.float32)))):
                self._reject(v)
                continue
            self.last_cmd = v
            got = True
        return got

    def _from_command_node(self, sample) -> bool:
        """Whether a /cmd_vel sample comes from `command_node`'s writer (its
        ros_discovery_info entry). Until that node is in the graph, or
        without writer identities (rclpy transport), every writer is taken;
        a sample from another writer is refused, counted and logged at most
        once a second, naming the node that announced the writer."""
        info = getattr(sample, "sample_info", None)
        writers_of = getattr(self.node, "writers_of", None)
        if not self.command_node or info is None or writers_of is None:
            return True
        # the graph's writers, re-read from discovery at most twice a second
        # (not once per sample: a flood must not make each one cost a take)
        now = time.monotonic()
        if now - self._legit_at >= 0.5:
            self._legit, self._legit_at = writers_of(self.command_node), now
        legit = self._legit
        if not legit:
            return True
        handle = info.publication_handle
        guid = self._writer_guids.get(handle)
        if guid is None:
            ep = self.sub_cmd.get_matched_publication_data(handle)
            guid = ep.key.bytes if ep is not None else b""
            self._writer_guids[handle] = guid
        if guid in legit:
            return True
        self.foreign_cmds += 1
        if self._record is not None:
            self._record.foreign_commands += 1
        n = self._foreign_log.hit()
        if n:
            who = self.node.node_of_writer(guid) or f"an unannounced writer {guid.hex()}"
            print(
                f"visdyn_bridge: refused {n} /cmd_vel sample(s) from a second publisher ({who};"
                f" the drone flies {self.command_node}'s); {self.foreign_cmds} in all",
                file=sys.stderr,
            )
        return False

    def _reject(self, v: tuple[float, float, float]) -> None:
        self.rejected_cmds += 1
        if self._record is not None:
            self._record.rejected_commands += 1
        n = self._rejected_log.hit()
        if n:
            print(
                f"visdyn_bridge: refused {n} /cmd_vel sample(s) not finite as float32"
                f" (last {v}); {self.rejected_cmds} in all",
                file=sys.stderr,
            )

    def _wait_for_command(self, timeout_s: float) -> bool:
        deadline = time.monotonic() + timeout_s
        while True:
            if self._take_commands():
                return True
            if time.monotonic() >= deadline:
                return False
            time.sleep(0.0002)

    # -- the run

    def run_episode(self, index: int, seed: int) -> EpisodeRecord:
        condition = self.params["condition"]
        lockstep = self.params["mode"] == "lockstep"
        factor = float(self.params["realtime_factor"])
        record = EpisodeRecord(
            seed=seed,
            condition=condition,
            mode=self.params["mode"],
            realtime_factor=1.0 if lockstep else factor,
        )
        self._record = record
        # RESET first, stamped with the new episode's start (its first frame's
        # stamp), then the world's reset: the event gets a head start over the
        # first frame on the other topics (the nodes also take it in any order)
        self.publish_event(
            visdyn_msgs.EpisodeEvent.RESET, record, index, 0, 0, at_s=self.clock_offset_s
        )
        obs = self.world.reset(seed, condition)
        record.gate_count = self.world.truth().gate_count
        self.last_cmd = (0.0, 0.0, 0.0)
        self._take_commands()  # drop commands made for the previous episode
        self.last_cmd = (0.0, 0.0, 0.0)
        self.publish_step(obs, record)
        timeout = float(self.params["lockstep_timeout_s"])
        next_wall = time.monotonic()
        dt = float(self.world.dt_s)
        while True:
            if lockstep:
                if not self._wait_for_command(timeout):
                    record.lockstep_timeouts += 1
                    self.last_cmd = (0.0, 0.0, 0.0)  # no command for this step: hover
            else:
                next_wall += dt / factor
                delay = next_wall - time.monotonic()
                if delay > 0:
                    time.sleep(delay)
                self._take_commands()
            record.commands.append(tuple(float(x) for x in self.last_cmd))
            res = self.world.step(np.asarray(self.last_cmd, dtype=np.float32))
            info = res.info
            record.steps = int(info["step"])
            record.gates_passed = int(info["gates_passed"])
            record.hits = int(info["hits"])
            for ev in res.events:
                if ev in EVENT_CODES and ev != "done":
                    self.publish_event(
                        EVENT_CODES[ev],
                        record,
                        index,
                        record.steps,
                        int(info["gate_index"]),
                        detail=ev,
                    )
            over = res.terminated or res.truncated
            # No image for the final state: nothing must act on it, so no
            # stray command can reach the next episode's first step.
            self.publish_step(res.observation, record, image=not over)
            if over:
                ep = info.get("episode", {})
                record.outcome = ep.get("outcome") or ("timeout" if res.truncated else "done")
                record.time_s = float(ep.get("time_s", info["time_s"]))
                record.mean_time_between_gates_s = ep.get("mean_time_between_gates_s")
                self.publish_event(
                    visdyn_msgs.EpisodeEvent.DONE,
                    record,
                    index,
                    record.steps,
                    int(info["gate_index"]),
                    outcome=record.outcome,
                )
                self.clock_offset_s = self._now() + dt
                return record

    def wait_for_peers(self, timeout_s: float, settle_s: float = 0.3) -> bool:
        """Lockstep's start: the camera is best effort, so a frame published
        before the nodes that act on it have matched the bridge's writer is
        lost, and the step times out (and hovers: not reproducible). Waits
        until the camera writer has a subscriber and the /cmd_vel reader a
        publisher, then until the match counts have been unchanged for
        `settle_s` (the other nodes of the graph match within that, and the
        remote side's own matching completes). False, with a warning, when
        they do not show up within `timeout_s`; the run then goes on."""
        since = time.monotonic()
        deadline = since + timeout_s
        last = None
        while True:
            counts = tuple(self.node.matched_count(e) for e in (self.pub_image, self.sub_cmd))
            now = time.monotonic()
            if counts != last:
                last, since = counts, now
            if min(counts) >= 1 and now - since >= settle_s:
                return True
            if now >= deadline:
                missing = []
                if counts[0] < 1:
                    missing.append(f"no subscriber to {topics.CAMERA_IMAGE.name}")
                if counts[1] < 1:
                    missing.append(f"no publisher of {topics.CMD_VEL.name}")
                what = ", ".join(missing) or "match counts still changing"
                print(
                    f"visdyn_bridge: {what} after {timeout_s:g} s (peer_wait_s); flying anyway,"
                    " steps without a command time out and hover",
                    file=sys.stderr,
                )
                return False
            time.sleep(0.01)

    def run(self) -> list[EpisodeRecord]:
        if self.params["mode"] == "lockstep" and float(self.params["peer_wait_s"]) > 0:
            self.wait_for_peers(float(self.params["peer_wait_s"]))
        seed0 = int(self.params["seed"])
        for i in range(int(self.params["episodes"])):
            self.records.append(self.run_episode(i, seed0 + i))
        return self.records


def scoreboard(records: list[EpisodeRecord]) -> str:
    lines = ["episode  seed  condition   outcome        gates   hits  time_s  s/gate  timeouts"]
    for i, r in enumerate(records):
        tbg = f"{r.mean_time_between_gates_s:6.2f}" if r.mean_time_between_gates_s else "     -"
        lines.append(
            f"{i:7d}  {r.seed:4d}  {r.condition:10s}  {str(r.outcome):13s}  "
            f"{r.gates_passed}/{r.gate_count:<3d}  {r.hits:4d}  {r.time_s:6.2f}  {tbg}  "
            f"{r.lockstep_timeouts:8d}"
        )
    ok = sum(r.outcome == "success" for r in records)
    gates = sum(r.gates_passed for r in records)
    total = sum(r.gate_count for r in records)
    lines.append(
        f"success {ok}/{len(records)}, gates {gates}/{total}, hits {sum(r.hits for r in records)},"
        f" refused commands {sum(r.rejected_commands for r in records)},"
        f" foreign commands {sum(r.foreign_commands for r in records)}"
    )
    return "\n".join(lines)


def make_world(params: dict[str, Any]) -> WorldLike:
    if params["fake_world"]:
        from visdyn_bridge.fake_world import FakeWorld

        return FakeWorld(
            width=params["camera_width"],
            height=params["camera_height"],
            p_max=params["max_projectiles"],
            time_limit_s=params["time_limit_s"],
        )
    from visdyn_bridge.sim.world import World

    return World(sim_config(params))


def sim_config(params: dict[str, Any]):
    """The simulator's config for these parameters (validated: a bad value
    is a RosArgsError naming the parameter)."""
    from visdyn_bridge.sim.config import (
        ORACLE_YAW_OVERRIDES,
        YAW_MODES,
        YAW_ORACLE_ABLATION,
        CameraConfig,
        ControlConfig,
        CourseConfig,
        ProjectileConfig,
        SimConfig,
    )

    yaw, ablation = params["yaw_mode"], params["ablation"]
    if yaw not in YAW_MODES:
        raise RosArgsError(f"parameter yaw_mode: expected one of {YAW_MODES}, got {yaw!r}")
    if ablation not in ("", YAW_ORACLE_ABLATION):
        raise RosArgsError(
            f"parameter ablation: expected '' or {YAW_ORACLE_ABLATION!r}, got {ablation!r}"
        )
    if (yaw == "face_gate") != (ablation == YAW_ORACLE_ABLATION):
        raise RosArgsError(
            "parameter yaw_mode: 'face_gate' turns the camera towards the true gate (an oracle"
            f" for a camera-based pilot): only with ablation:={YAW_ORACLE_ABLATION}, which in"
            f" turn needs yaw_mode:=face_gate; got yaw_mode {yaw!r}, ablation {ablation!r}"
        )
    control = {"command_frame": params["command_frame"], "yaw_mode": yaw}
    if ablation == YAW_ORACLE_ABLATION:
        control.update({k.split(".", 1)[1]: v for k, v in ORACLE_YAW_OVERRIDES.items()})
    try:
        return SimConfig(
            time_limit_s=params["time_limit_s"],
            control=ControlConfig(**control),
            camera=CameraConfig(width=params["camera_width"], height=params["camera_height"]),
            course=CourseConfig(num_gates=params["gates"]),
            projectiles=ProjectileConfig(
                enabled=params["projectiles"], max_in_flight=params["max_projectiles"]
            ),
        )
    except ValueError as e:
        raise RosArgsError(f"parameters: {e}") from e


def parse_params(argv: list[str]) -> tuple[str, str, dict[str, Any], RosArgs]:
    """(node name, namespace, typed parameters, the ROS args) from a ``--ros-args`` command
    line, every value checked (RosArgsError naming the parameter): what the
    node runs with, and what the launcher checks before it starts anything."""
    ros, name, ns, params = node_params(argv, "visdyn_bridge", DEFAULTS)
    if params["transport"] not in ("cyclonedds", "rclpy"):
        raise RosArgsError(
            f"parameter transport: expected cyclonedds or rclpy, got {params['transport']!r}"
        )
    if params["command_frame"] not in ("world", "heading"):
        raise RosArgsError(
            f"parameter command_frame: expected world or heading, got {params['command_frame']!r}"
        )
    if params["mode"] not in ("lockstep", "realtime"):
        raise RosArgsError(f"parameter mode: expected lockstep or realtime, got {params['mode']!r}")
    wait = float(params["peer_wait_s"])
    if not (math.isfinite(wait) and 0.0 <= wait <= 600.0):
        raise RosArgsError(f"parameter peer_wait_s: must be in [0, 600], got {wait!r}")
    factor = float(params["realtime_factor"])
    if not (math.isfinite(factor) and 0.05 <= factor <= 10.0):
        raise RosArgsError(
            f"parameter realtime_factor: must be in [0.05, 10], got {params['realtime_factor']!r}"
        )
    sim_config(params)  # the yaw rule and the rest, also for the fake world
    return name, ns, params, ros


def main(argv: list[str] | None = None) -> int:
    try:
        name, ns, params, ros = parse_params(sys.argv[1:] if argv is None else argv)
    except RosArgsError as e:
        print(f"visdyn_bridge: {e}", file=sys.stderr)
        return 2
    dds.realtime_from_env()  # before the DDS threads start: they inherit it
    world = make_world(params)
    if params["transport"] == "rclpy":
        from visdyn_bridge.rclpy_transport import RclpyNode

        node = RclpyNode(name, namespace=ns, domain_id=dds.domain_id_from_env())
    else:
        node = dds.RosNode(name, namespace=ns)
    bridge = BridgeNode(world, node, ros, params)

    def on_sigterm(_sig, _frame):
        raise KeyboardInterrupt  # the same clean stop as Ctrl-C

    previous = signal.signal(signal.SIGTERM, on_sigterm)
    try:
        records = bridge.run()
    except KeyboardInterrupt:
        # Stopped mid-run: the scoreboard keeps every finished episode.
        records = bridge.records
        print(f"visdyn_bridge: stopped; {len(records)} finished episode(s) kept", file=sys.stderr)
    finally:
        signal.signal(signal.SIGTERM, previous)
        node.close()
    print(scoreboard(records))
    if params["scoreboard_path"]:
        with open(params["scoreboard_path"], "w") as f:
            json.dump([r.__dict__ for r in records], f)
    if params["latency_path"]:
        with open(params["latency_path"], "w") as f:
            lat = bridge.latency
            json.dump({"samples_s": lat.samples_s, "frames": lat.frames, "dropped": lat.dropped}, f)
    return 0


if __name__ == "__main__":
    sys.exit(main())
