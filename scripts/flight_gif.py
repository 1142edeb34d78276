"""A flight from a recorded bag as an animated GIF: the onboard camera view
(what the policy saw, enlarged) beside a top-down plot of the trajectory
over the course (gates from /visdyn/target_gate, path from /odom), with the
projectiles in flight and the episode's score. When the dynamics module
anticipated (`/visdyn/dynamics` with `horizons_s`: an agent folder with
anticipation heads), its predicted tracks of the projectiles it believes
present (orange: now, then each horizon) are drawn beside their true paths
over the next second (faint red).

    python scripts/flight_gif.py bags/pybullet_seed3 docs/img/flight.gif [--every 2] [--scale 4]
        [--frame heading|world]   (the frame of the module's rows: the policy's)

Reads the bag with PyPI `mcap` + `mcap-ros2-support` and the schemas the bag
carries (an outside reader, as any ROS 2 user would read it).
"""

from __future__ import annotations

import argparse
import math
import sys
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

TOPICS = {
    "/camera/image_raw",
    "/odom",
    "/visdyn/target_gate",
    "/visdyn/episode",
    "/visdyn/projectiles",
    "/visdyn/dynamics",
}
#: A projectile row counts as believed present above this probability.
PRESENT = 0.5


@dataclass
class Flight:
    """What the GIF shows, per camera frame."""

    frames: list[np.ndarray] = field(default_factory=list)
    frame_stamps: list[int] = field(default_factory=list)
    path: list[tuple[int, float, float]] = field(default_factory=list)  # (stamp, x, y)
    gates: dict[int, tuple[float, float, float]] = field(default_factory=dict)  # idx -> x, y, yaw
    #: (stamp, x, y) of every projectile in flight, per truth message
    projectiles: list[tuple[int, float, float]] = field(default_factory=list)
    events: list[tuple[int, str]] = field(default_factory=list)
    #: (stamp, gates passed, hits): the running totals every episode event carries
    totals: list[tuple[int, int, int]] = field(default_factory=list)
    #: the module's anticipation: (stamp, per believed-present projectile row,
    #: its world (x, y) now and at each horizon)
    predictions: list[tuple[int, list[list[tuple[float, float]]]]] = field(default_factory=list)
    horizons_s: list[float] = field(default_factory=list)

    def score_at(self, stamp: int) -> tuple[int, int]:
        """Gates passed and hits by ``stamp``, from the events' running totals
        (a DONE event whose outcome is "hit" is not another hit)."""
        done = [(g, h) for s, g, h in self.totals if s <= stamp]
        return done[-1] if done else (0, 0)


def _ns(t) -> int:
    return int(t.sec) * 1_000_000_000 + int(t.nanosec)


def _yaw(q) -> float:
    return math.atan2(2.0 * (q.w * q.z + q.x * q.y), 1.0 - 2.0 * (q.y * q.y + q.z * q.z))


def read_flight(bag: Path, episode: int = 0, frame: str = "heading") -> Flight:
    """The `episode`-th episode of a bag (folder with metadata.yaml, or one .mcap);
    `frame`: the frame of the module's rows and predictions (heading or world)."""
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    files = sorted(bag.glob("*.mcap")) if bag.is_dir() else [bag]
    if not files:
        raise SystemExit(f"flight_gif: no .mcap files in {bag}")
    fl = Flight()
    current = -1
    poses: dict[int, tuple[float, float, float]] = {}  # odom stamp -> x, y, yaw
    estimates = []  # (stamp, token_count, presence, horizons, positions)
    for path in files:
        with open(path, "rb") as f:
            reader = make_reader(f, decoder_factories=[DecoderFactory()])
            for _schema, channel, _message, msg in reader.iter_decoded_messages(topics=TOPICS):
                topic = channel.topic
                if topic == "/visdyn/episode":
                    if msg.event == 0:  # RESET
                        current += 1
                    if current == episode:
                        what = (
                            msg.outcome
                            or msg.detail
                            or ["reset", "gate", "hit", "crash", "done"][min(msg.event, 4)]
                        )
                        fl.events.append((_ns(msg.header.stamp), what))
                        fl.totals.append(
                            (_ns(msg.header.stamp), int(msg.gates_passed), int(msg.hits))
                        )
                    continue
                if current != episode:
                    continue
                if topic == "/camera/image_raw":
                    if msg.encoding != "rgb8":
                        continue
                    img = np.frombuffer(bytes(msg.data), np.uint8).reshape(msg.height, msg.width, 3)
                    fl.frames.append(img)
                    fl.frame_stamps.append(_ns(msg.header.stamp))
                elif topic == "/odom":
                    p = msg.pose.pose.position
                    fl.path.append((_ns(msg.header.stamp), p.x, p.y))
                    poses[_ns(msg.header.stamp)] = (p.x, p.y, _yaw(msg.pose.pose.orientation))
                elif topic == "/visdyn/dynamics":
                    if getattr(msg, "horizons_s", None):
                        estimates.append(
                            (_ns(msg.header.stamp), int(msg.token_count),
                             list(msg.token_presence), list(msg.horizons_s),
                             list(msg.predicted_positions))
                        )  # fmt: skip
                elif topic == "/visdyn/target_gate":
                    c = msg.pose.position
                    fl.gates.setdefault(msg.gate_index, (c.x, c.y, _yaw(msg.pose.orientation)))
                elif topic == "/visdyn/projectiles":
                    for pr in msg.projectiles:
                        fl.projectiles.append((_ns(msg.header.stamp), pr.position.x, pr.position.y))
    if not fl.frames:
        raise SystemExit(f"flight_gif: episode {episode} of {bag} has no rgb8 camera frames")
    stamps = sorted(poses)
    for stamp, rows, presence, horizons, pos in estimates:
        # the drone's pose of the frame (the odometry at or just before it)
        before = [s for s in stamps if s <= stamp]
        if not before:
            continue
        x, y, yaw = poses[before[-1]]
        c, s_ = (math.cos(yaw), math.sin(yaw)) if frame == "heading" else (1.0, 0.0)
        per = (1 + len(horizons)) * 3
        tracks = []
        for r in range(rows - 1):  # the last row is the gate
            if presence[r] <= PRESENT:
                continue
            pts = pos[r * per : (r + 1) * per]
            tracks.append(
                [(x + c * pts[i] - s_ * pts[i + 1], y + s_ * pts[i] + c * pts[i + 1])
                 for i in range(0, per, 3)]
            )  # fmt: skip
        fl.predictions.append((stamp, tracks))
        fl.horizons_s = horizons
    return fl


def render(fl: Flight, every: int = 2, scale: int = 4, hold: int = 8) -> list[np.ndarray]:
    """One RGB array per shown frame: onboard view | top-down plot; the last
    `hold` frames show the end of the episode (final score)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    side = fl.frames[0].shape[0] * scale
    dpi = 100
    fig, ax = plt.subplots(figsize=(side / dpi, side / dpi), dpi=dpi)
    xs = [x for _, x, _ in fl.path] + [g[0] for g in fl.gates.values()]
    ys = [y for _, _, y in fl.path] + [g[1] for g in fl.gates.values()]
    pad = 1.5
    span = max(max(xs) - min(xs), max(ys) - min(ys)) / 2 + pad
    cx, cy = (max(xs) + min(xs)) / 2, (max(ys) + min(ys)) / 2
    path = np.array([(s, x, y) for s, x, y in fl.path])
    shown = [(k, fl.frame_stamps[k]) for k in range(0, len(fl.frames), every)]
    # the episode's end comes after its last image (no image for the final state):
    # hold the last view with the final score for a moment
    end = max([s for s, _ in fl.events] + [s for s, _, _ in fl.path])
    shown += [(len(fl.frames) - 1, end)] * hold
    # the static part (gates, axes, layout) is laid out once; per frame only the
    # path, the drone, the projectiles and the title are drawn over it (blitting)
    for gx, gy, yaw in fl.gates.values():
        dx, dy = -math.sin(yaw) * 0.4, math.cos(yaw) * 0.4
        ax.plot([gx - dx, gx + dx], [gy - dy, gy + dy], "k-", lw=3)
    (trail,) = ax.plot([], [], "b-", lw=1.5, animated=True)
    (drone,) = ax.plot([], [], "bo", ms=5, animated=True)
    # the last 0.1 s of each projectile in flight
    (shots,) = ax.plot([], [], "r.", ms=4, animated=True)
    # anticipation: the module's predicted tracks, and the true next second
    (future,) = ax.plot([], [], ".", color="r", alpha=0.25, ms=2, animated=True)
    (tracks,) = ax.plot([], [], "-x", color="orange", lw=1, ms=3, animated=True)
    pred_s = np.array([s for s, _ in fl.predictions], dtype=np.int64)
    title = ax.set_title("t 00.0 s  gates 0  hits 0", fontsize=8, animated=True)
    ax.set_xlim(cx - span, cx + span)
    ax.set_ylim(cy - span, cy + span)
    ax.set_aspect("equal")
    ax.tick_params(labelsize=6)
    fig.tight_layout(pad=0.3)
    fig.canvas.draw()
    static = fig.canvas.copy_from_bbox(fig.bbox)  # everything not animated, drawn once
    shot_s = np.array([s for s, _, _ in fl.projectiles], dtype=np.int64)
    shot_xy = np.array([(x, y) for _, x, y in fl.projectiles], dtype=float).reshape(-1, 2)
    out = []
    for k, stamp in shown:
        upto = path[path[:, 0] <= stamp]
        trail.set_data(upto[:, 1], upto[:, 2])
        drone.set_data(upto[-1:, 1], upto[-1:, 2])
        near = shot_xy[(shot_s >= stamp - 100_000_000) & (shot_s <= stamp)]
        shots.set_data(near[:, 0], near[:, 1])
        animated = [trail, drone, shots, title]
        if len(pred_s):
            ahead = shot_xy[(shot_s > stamp) & (shot_s <= stamp + 1_000_000_000)]
            future.set_data(ahead[:, 0], ahead[:, 1])
            i = np.searchsorted(pred_s, stamp, side="right") - 1
            xs, ys = [], []
            for track in fl.predictions[i][1] if i >= 0 else []:
                xs += [p[0] for p in track] + [np.nan]
                ys += [p[1] for p in track] + [np.nan]
            tracks.set_data(xs, ys)
            animated += [future, tracks]
        gates, hits = fl.score_at(stamp)
        t = (stamp - fl.frame_stamps[0]) * 1e-9
        title.set_text(f"t {t:4.1f} s  gates {gates}  hits {hits}")
        fig.canvas.restore_region(static)
        for artist in animated:
            ax.draw_artist(artist)
        plot = np.asarray(fig.canvas.buffer_rgba())[..., :3]
        view = np.repeat(np.repeat(fl.frames[k], scale, axis=0), scale, axis=1)
        h = min(view.shape[0], plot.shape[0])
        out.append(np.concatenate([view[:h], plot[:h]], axis=1))
    plt.close(fig)
    return out


def write_gif(frames: list[np.ndarray], path: Path, fps: float) -> None:
    import imageio.v2 as imageio

    path.parent.mkdir(parents=True, exist_ok=True)
    imageio.mimsave(path, frames, duration=1.0 / fps, loop=0)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("bag", type=Path)
    ap.add_argument("out", type=Path)
    ap.add_argument("--episode", type=int, default=0)
    ap.add_argument("--every", type=int, default=2, help="show every n-th camera frame")
    ap.add_argument("--scale", type=int, default=4, help="onboard view enlargement")
    ap.add_argument("--control-hz", type=float, default=30.0)
    ap.add_argument(
        "--frame",
        choices=("heading", "world"),
        default="heading",
        help="the frame of the module's rows (the policy's command frame)",
    )
    args = ap.parse_args(argv)
    if args.every < 1 or args.scale < 1:
        print("flight_gif: --every and --scale must be >= 1", file=sys.stderr)
        return 2
    fl = read_flight(args.bag, args.episode, args.frame)
    frames = render(fl, args.every, args.scale)
    write_gif(frames, args.out, fps=args.control_hz / args.every)
    print(f"flight_gif: {len(frames)} frames -> {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
