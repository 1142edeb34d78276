"""The human pilot: fly the drone from its onboard camera, in real time.

A ROS 2 node (Cyclone DDS, like the bridge) that shows `/camera/image_raw`
enlarged in a window, reads the keyboard (and a gamepad where one is
plugged in) and publishes one velocity target per camera frame on
`/visdyn/velocity_target` (geometry_msgs/TwistStamped, world frame, stamped
with the frame's time), exactly where the policy node publishes its own; the
`cmd_vel_node` safety layer (clamp, acceleration limit, hover when stale)
sits between the pilot and the drone as it does for the policy.

The pilot sees what the policy sees: the camera image (nearest-neighbour
enlarged) and an on-screen display of what an FPV pilot's OSD shows (time,
gates passed, hits, the commanded speed, the slow-down factor); never the
privileged truth. Controls are body-relative (forward is where the camera
looks): the node turns them into the world frame with the drone's heading
from `/odom`, which stands in for the attitude estimate any flight
controller has on board.

Keyboard: W/S forward/back, A/D left/right, R/F (or Up/Down) climb/descend,
Shift for full speed, Space to stop, Esc/Q to quit. Gamepad: left stick
forward/back and left/right, right stick up/down, right shoulder for full
speed.

Every finished episode (the bridge's DONE event) is appended as one JSON line
to `run_log_path`: pilot, seed, condition, outcome, gates, hits, times, the
slow-down factor and the input device. The recorder node records the same
run as a bag (`visdyn_teleop.launch.yaml`); docs/human_baseline.md is the
protocol.

Tests fly it without a person: `input:=script` replays a JSON list of
``{"until_s": t, "keys": [...]}`` steps over each episode's sim time, and
``SDL_VIDEODRIVER=dummy`` gives a window nobody sees.

    python -m visdyn_bridge.teleop --ros-args -p pilot:=alice -p run_log_path:=runs/human.jsonl
"""

from __future__ import annotations

import json
import math
import os
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from visdyn_bridge import dds, topics
from visdyn_bridge.msgs import geometry_msgs, std_msgs, visdyn_msgs
from visdyn_bridge.rosargs import RosArgs, RosArgsError, node_params

#: The node's parameters and their defaults (types are checked).
DEFAULTS: dict[str, Any] = {
    "pilot": "anonymous",
    "input": "auto",  # auto | keyboard | gamepad | script
    "script_path": "",
    "speed_mps": 1.5,  # normal speed; Shift / the shoulder button gives max_speed_mps
    "max_speed_mps": topics.SPEED_CAP_MPS,  # the system's speed cap (msgs/topics.toml)
    "vertical_speed_mps": 1.0,
    "window_scale": 8,
    "realtime_factor": 1.0,  # what the bridge runs at: recorded with every run
    "run_log_path": "",
    "episodes": 0,  # quit after this many DONE events (0: when the window closes)
}
INPUTS = ("auto", "keyboard", "gamepad", "script")
DEADZONE = 0.15


class TeleopError(ValueError):
    """A bad parameter or script (named in the message)."""


@dataclass(frozen=True)
class PilotInput:
    """One reading of the pilot's controls, body frame, each in [-1, 1]."""

    forward: float = 0.0
    left: float = 0.0
    up: float = 0.0
    fast: bool = False
    stop: bool = False

    @classmethod
    def from_keys(cls, keys: set[str]) -> PilotInput:
        def axis(pos: set[str], neg: set[str]) -> float:
            return float(bool(keys & pos)) - float(bool(keys & neg))

        return cls(
            forward=axis({"w"}, {"s"}),
            left=axis({"a"}, {"d"}),
            up=axis({"r", "up"}, {"f", "down"}),
            fast="shift" in keys,
            stop="space" in keys,
        )


def _finite_unit(x: float) -> float:
    return min(1.0, max(-1.0, x)) if math.isfinite(x) else 0.0


def world_velocity(
    inp: PilotInput, yaw_rad: float, speed_mps: float, vertical_mps: float, cap_mps: float
) -> tuple[float, float, float]:
    """The pilot's body-frame input as a world-frame (ENU) velocity, m/s.

    Horizontal speed is limited to ``cap_mps`` in any direction (diagonals are
    not faster), vertical to ``vertical_mps``; non-finite inputs count as 0,
    so the result is always finite."""
    if inp.stop:
        return (0.0, 0.0, 0.0)
    fwd, left, up = (_finite_unit(v) for v in (inp.forward, inp.left, inp.up))
    yaw = yaw_rad if math.isfinite(yaw_rad) else 0.0
    c, s = math.cos(yaw), math.sin(yaw)
    # world_from_body for a rotation about z: x_w = c*x_b - s*y_b, y_w = s*x_b + c*y_b
    vx, vy = c * fwd - s * left, s * fwd + c * left
    speed = cap_mps if inp.fast else min(speed_mps, cap_mps)
    norm = math.hypot(vx, vy)
    scale = speed / norm if norm > 1.0 else speed
    return (vx * scale, vy * scale, min(vertical_mps, cap_mps) * up)


def yaw_of(q) -> float:
    """Heading (rad) of a geometry_msgs Quaternion."""
    return math.atan2(2.0 * (q.w * q.z + q.x * q.y), 1.0 - 2.0 * (q.y * q.y + q.z * q.z))


class ScriptedInput:
    """Scripted keys over an episode's sim time: ``[{"until_s": t, "keys": [...]}, ...]``
    (steps in increasing ``until_s``; after the last step, no keys)."""

    KEYS = {"w", "a", "s", "d", "r", "f", "up", "down", "shift", "space"}

    def __init__(self, steps: list[dict[str, Any]]):
        if not isinstance(steps, list) or not steps:
            raise TeleopError("script: expected a non-empty JSON list of steps")
        last = -math.inf
        self.steps: list[tuple[float, set[str]]] = []
        for i, step in enumerate(steps):
            if not isinstance(step, dict) or set(step) != {"until_s", "keys"}:
                raise TeleopError(f"script[{i}]: expected {{'until_s': s, 'keys': [...]}}")
            until = step["until_s"]
            if not isinstance(until, (int, float)) or not math.isfinite(until) or until <= last:
                raise TeleopError(f"script[{i}].until_s: must be finite and increasing")
            keys = set(step["keys"])
            unknown = keys - self.KEYS
            if unknown:
                raise TeleopError(f"script[{i}].keys: unknown keys {sorted(unknown)}")
            self.steps.append((float(until), keys))
            last = until

    @classmethod
    def load(cls, path: str) -> ScriptedInput:
        try:
            return cls(json.loads(Path(path).read_text()))
        except (OSError, json.JSONDecodeError) as e:
            raise TeleopError(f"script_path {path!r}: {e}") from e

    def keys_at(self, episode_time_s: float) -> set[str]:
        for until, keys in self.steps:
            if episode_time_s < until:
                return keys
        return set()


@dataclass
class EpisodeTally:
    """What the OSD shows and the run log keeps, from /visdyn/episode."""

    seed: int = -1
    condition: str = ""
    start_s: float | None = None
    gates_passed: int = 0
    hits: int = 0
    gate_times_s: list[float] = field(default_factory=list)


def _secs(t) -> float:
    return float(t.sec) + float(t.nanosec) * 1e-9


class Window:
    """The pilot's view: the frame enlarged, and the OSD."""

    def __init__(self, scale: int, want_gamepad: bool):
        os.environ.setdefault("PYGAME_HIDE_SUPPORT_PROMPT", "1")
        import pygame

        self.pg = pygame
        pygame.display.init()
        pygame.font.init()
        self.scale = scale
        self.screen = None
        self.font = pygame.font.Font(None, 22)
        self.gamepad = None
        if want_gamepad:
            pygame.joystick.init()
            if pygame.joystick.get_count() > 0:
                self.gamepad = pygame.joystick.Joystick(0)
        pygame.display.set_caption("visdyn: human pilot")
        self.quit = False

    def keys(self) -> set[str]:
        pg = self.pg
        for ev in pg.event.get():
            if ev.type == pg.QUIT or (ev.type == pg.KEYDOWN and ev.key in (pg.K_ESCAPE, pg.K_q)):
                self.quit = True
        pressed = pg.key.get_pressed()
        names = {
            "w": pg.K_w,
            "a": pg.K_a,
            "s": pg.K_s,
            "d": pg.K_d,
            "r": pg.K_r,
            "f": pg.K_f,
            "up": pg.K_UP,
            "down": pg.K_DOWN,
            "space": pg.K_SPACE,
        }
        keys = {k for k, code in names.items() if pressed[code]}
        if pressed[pg.K_LSHIFT] or pressed[pg.K_RSHIFT]:
            keys.add("shift")
        return keys

    def gamepad_input(self) -> PilotInput | None:
        js = self.gamepad
        if js is None:
            return None

        def axis(i: int) -> float:
            v = js.get_axis(i) if i < js.get_numaxes() else 0.0
            return 0.0 if abs(v) < DEADZONE else v

        fast = js.get_numbuttons() > 5 and bool(js.get_button(5))
        # SDL: axis 1 down is +, axis 0 right is +, axis 4 (right stick y) down is +
        return PilotInput(forward=-axis(1), left=-axis(0), up=-axis(4), fast=fast)

    def draw(self, image: np.ndarray | None, lines: list[str]) -> None:
        pg = self.pg
        if image is not None:
            h, w, _ = image.shape
            size = (w * self.scale, h * self.scale + 60)
            if self.screen is None or self.screen.get_size() != size:
                self.screen = pg.display.set_mode(size)
            surf = pg.surfarray.make_surface(np.ascontiguousarray(image.swapaxes(0, 1)))
            self.screen.fill((0, 0, 0))
            self.screen.blit(pg.transform.scale(surf, (w * self.scale, h * self.scale)), (0, 0))
            y = h * self.scale + 4
            for line in lines:
                self.screen.blit(self.font.render(line, True, (230, 230, 230)), (6, y))
                y += 18
            pg.display.flip()

    def close(self) -> None:
        self.pg.display.quit()


class TeleopNode:
    """Reads the camera, /odom heading and episode events; publishes the
    pilot's velocity target once per camera frame."""

    def __init__(self, node: dds.RosNode, args: RosArgs, params: dict[str, Any]):
        self.node, self.params = node, params
        r = lambda spec: node.create_reader(spec, args.remap(spec.name))  # noqa: E731
        self.sub_image = r(topics.CAMERA_IMAGE)
        self.sub_odom = r(topics.ODOM)
        self.sub_episode = r(topics.EPISODE)
        self.pub_target = node.create_writer(
            topics.VELOCITY_TARGET, args.remap(topics.VELOCITY_TARGET.name)
        )
        self.script = (
            ScriptedInput.load(params["script_path"]) if params["input"] == "script" else None
        )
        self.window = Window(int(params["window_scale"]), params["input"] in ("auto", "gamepad"))
        if params["input"] == "gamepad" and self.window.gamepad is None:
            raise TeleopError("input:=gamepad but no gamepad is connected")
        self.device = (
            "script"
            if self.script
            else ("gamepad" if self.window.gamepad is not None else "keyboard")
        )
        self.yaw_rad = 0.0
        self.image: np.ndarray | None = None
        self.image_secs = 0.0
        self.tally = EpisodeTally()
        self.done_episodes = 0
        self.published = 0
        self.command = (0.0, 0.0, 0.0)

    def _log_episode(self, ev) -> None:
        t = self.tally
        tbg = [b - a for a, b in zip(t.gate_times_s, t.gate_times_s[1:], strict=False)]
        first = t.gate_times_s[0] - t.start_s if t.gate_times_s and t.start_s is not None else None
        intervals = ([first] if first is not None else []) + tbg
        record = {
            "pilot": self.params["pilot"],
            "seed": int(ev.episode_seed),
            "condition": ev.condition,
            "outcome": ev.outcome,
            "gates_passed": int(ev.gates_passed),
            "hits": int(ev.hits),
            "time_s": (_secs(ev.header.stamp) - t.start_s) if t.start_s is not None else None,
            "mean_time_between_gates_s": (sum(intervals) / len(intervals)) if intervals else None,
            "realtime_factor": float(self.params["realtime_factor"]),
            "input": self.device,
            "wall_unix_s": time.time(),
        }
        path = self.params["run_log_path"]
        if path:
            Path(path).parent.mkdir(parents=True, exist_ok=True)
            with open(path, "a") as f:
                f.write(json.dumps(record) + "\n")
        print(f"teleop: episode done: {json.dumps(record)}", file=sys.stderr)

    def _events(self) -> None:
        for ev in self.sub_episode.take(N=64):
            now = _secs(ev.header.stamp)
            if ev.event == visdyn_msgs.EpisodeEvent.RESET:
                self.tally = EpisodeTally(seed=ev.episode_seed, condition=ev.condition, start_s=now)
            elif ev.event == visdyn_msgs.EpisodeEvent.GATE_PASSED:
                self.tally.gate_times_s.append(now)
            if ev.event in (visdyn_msgs.EpisodeEvent.GATE_PASSED, visdyn_msgs.EpisodeEvent.HIT):
                self.tally.gates_passed, self.tally.hits = int(ev.gates_passed), int(ev.hits)
            if ev.event == visdyn_msgs.EpisodeEvent.DONE:
                self._log_episode(ev)
                self.done_episodes += 1

    def _pilot_input(self, episode_time_s: float) -> PilotInput:
        keys = self.window.keys()  # also pumps the window's events
        if self.script is not None:
            return PilotInput.from_keys(self.script.keys_at(episode_time_s))
        pad = self.window.gamepad_input()
        return pad if pad is not None else PilotInput.from_keys(keys)

    def spin_once(self) -> bool:
        """One pass; False when the pilot quit or the episodes are flown."""
        self._events()
        for odom in self.sub_odom.take(N=64):
            self.yaw_rad = yaw_of(odom.pose.pose.orientation)
        frames = self.sub_image.take(N=8)
        start = self.tally.start_s
        p = self.params
        if frames:
            img = frames[-1]
            if img.encoding != "rgb8" or len(img.data) != img.height * img.width * 3:
                print(
                    f"teleop: dropped an image ({img.encoding}, {len(img.data)} B)", file=sys.stderr
                )
            else:
                self.image = np.frombuffer(bytes(img.data), np.uint8).reshape(
                    img.height, img.width, 3
                )
                self.image_secs = _secs(img.header.stamp)
                inp = self._pilot_input(self.image_secs - (start or self.image_secs))
                self.command = world_velocity(
                    inp,
                    self.yaw_rad,
                    float(p["speed_mps"]),
                    float(p["vertical_speed_mps"]),
                    float(p["max_speed_mps"]),
                )
                self.pub_target.write(
                    geometry_msgs.TwistStamped(
                        header=std_msgs.Header(stamp=img.header.stamp, frame_id="world"),
                        twist=geometry_msgs.Twist(
                            linear=geometry_msgs.Vector3(*self.command),
                            angular=geometry_msgs.Vector3(0.0, 0.0, 0.0),
                        ),
                    )
                )
                self.published += 1
        else:
            self.window.keys()
        t = self.image_secs - start if start is not None else 0.0
        speed = math.sqrt(sum(v * v for v in self.command))
        self.window.draw(
            self.image,
            [
                f"t {t:5.1f} s   gates {self.tally.gates_passed}   hits {self.tally.hits}"
                f"   x{float(p['realtime_factor']):.2f} speed",
                f"cmd {speed:4.2f} m/s   pilot {p['pilot']}   input {self.device}",
            ],
        )
        episodes = int(p["episodes"])
        return not self.window.quit and not (episodes and self.done_episodes >= episodes)


def parse_params(argv: list[str]) -> tuple[RosArgs, dict[str, Any], str, str]:
    ros, name, ns, params = node_params(argv, "teleop", DEFAULTS)
    if params["input"] not in INPUTS:
        raise RosArgsError(f"parameter input: expected one of {INPUTS}, got {params['input']!r}")
    if params["input"] == "script" and not params["script_path"]:
        raise RosArgsError("parameter script_path: required with input:=script")
    for key in ("speed_mps", "max_speed_mps", "vertical_speed_mps", "realtime_factor"):
        v = float(params[key])
        if not (math.isfinite(v) and v > 0):
            raise RosArgsError(f"parameter {key}: must be finite and > 0, got {params[key]!r}")
    if int(params["window_scale"]) < 1:
        raise RosArgsError(f"parameter window_scale: must be >= 1, got {params['window_scale']}")
    return ros, params, name, ns


def main(argv: list[str] | None = None) -> int:
    try:
        ros, params, name, ns = parse_params(sys.argv[1:] if argv is None else argv)
    except RosArgsError as e:
        print(f"teleop: {e}", file=sys.stderr)
        return 2
    node = dds.RosNode(name, namespace=ns)
    try:
        teleop = TeleopNode(node, ros, params)
    except TeleopError as e:
        node.close()
        print(f"teleop: {e}", file=sys.stderr)
        return 2
    try:
        while teleop.spin_once():
            time.sleep(0.002)
    except KeyboardInterrupt:
        pass
    finally:
        teleop.window.close()
        node.close()
    print(f"teleop: {teleop.published} targets, {teleop.done_episodes} episodes", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
