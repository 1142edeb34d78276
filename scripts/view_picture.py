"""A picture of the live view's scene, drawn from what the view serves.

Reads a scene file written by `bag_view BAG --scene-out FILE.mcap` (the same
channels, made by the same code, as `view_node` serves over WebSocket),
decodes the Foxglove messages by the protobuf schemas stored in it, takes
the scene at a moment (`--at`: a fraction of the flight), and draws it with
matplotlib beside the onboard camera frame of that moment: the gates (the
target green), the drone and its path, the projectiles (truth) and the
dynamics module's estimates (with `bag_view --estimate-decoder`), the
velocity target and /cmd_vel arrows. This is our drawing of the served data, not a
screenshot of the Foxglove app.

    python scripts/view_picture.py runs/demo/scene.mcap docs/img/view_scene.png --at 0.6
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path


def load(path: Path) -> dict[str, list]:
    from google.protobuf import descriptor_pb2, descriptor_pool, message_factory
    from mcap.reader import make_reader

    classes: dict[int, object] = {}
    out: dict[str, list] = {}
    with path.open("rb") as fh:
        for schema, ch, m in make_reader(fh).iter_messages(log_time_order=True):
            if schema is None or schema.encoding != "protobuf":
                continue
            cls = classes.get(schema.id)
            if cls is None:
                fds = descriptor_pb2.FileDescriptorSet.FromString(schema.data)
                pool = descriptor_pool.DescriptorPool()
                for f in fds.file:
                    pool.Add(f)
                cls = message_factory.GetMessageClass(pool.FindMessageTypeByName(schema.name))
                classes[schema.id] = cls
            out.setdefault(ch.topic, []).append((m.log_time, cls.FromString(m.data)))
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("scene", type=Path, help="an MCAP file from bag_view --scene-out")
    ap.add_argument("out", type=Path)
    ap.add_argument("--at", type=float, default=0.6, help="moment, as a fraction of the flight")
    ap.add_argument("--time", type=float, help="moment, as the scene's stamp in s (overrides --at)")
    args = ap.parse_args(argv)
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    data = load(args.scene)
    scenes = [s for s in data.get("/view/scene", []) if any(e.id == "drone" for e in s[1].entities)]
    if not scenes:
        print(f"{args.scene}: no scene with the drone in it", file=sys.stderr)
        return 1
    if args.time is not None:
        t, scene = min(scenes, key=lambda s: abs(s[0] / 1e9 - args.time))
    else:
        t, scene = scenes[min(len(scenes) - 1, int(args.at * len(scenes)))]
    tfs = [m for ts, m in data.get("/view/tf", []) if ts <= t]
    images = [(ts, m) for ts, m in data.get("/view/camera", []) if ts <= t]

    fig = plt.figure(figsize=(11, 5))
    ax = fig.add_subplot(1, 2, 1, projection="3d")
    ents = {e.id: e for e in scene.entities}
    for eid, e in ents.items():
        if eid.startswith("gate/"):
            for c in e.cubes:
                col = (c.color.r, c.color.g, c.color.b)
                p, s, q = c.pose.position, c.size, c.pose.orientation
                # the bar's long axis, rotated by the gate's yaw
                yaw = 2 * np.arctan2(q.z, q.w)
                r = np.array(
                    [[np.cos(yaw), -np.sin(yaw), 0], [np.sin(yaw), np.cos(yaw), 0], [0, 0, 1]]
                )
                if s.z > s.y:  # a post: vertical
                    a, b = np.array([p.x, p.y, p.z - s.z / 2]), np.array([p.x, p.y, p.z + s.z / 2])
                else:  # a bar: along the opening's width
                    w = r @ np.array([0, s.y / 2, 0])
                    a, b = np.array([p.x, p.y, p.z]) - w, np.array([p.x, p.y, p.z]) + w
                ax.plot(*zip(a, b, strict=True), color=col, lw=3)
            for tx in e.texts:
                p = tx.pose.position
                ax.text(
                    p.x, p.y, p.z, tx.text, color=(tx.color.r, tx.color.g, tx.color.b), fontsize=7
                )
    if "path" in ents:
        pts = np.array([[q.x, q.y, q.z] for q in ents["path"].lines[0].points])
        ax.plot(pts[:, 0], pts[:, 1], pts[:, 2], color=(0.2, 0.4, 1.0), lw=1.2, label="path")
    base = None
    if tfs:
        for tr in tfs[-1].transforms:
            if tr.child_frame_id == "base_link":
                base = np.array([tr.translation.x, tr.translation.y, tr.translation.z])
    if base is not None:
        ax.scatter(*base, color=(0.2, 0.4, 1.0), s=40, marker="s", label="drone (base_link)")
    if "projectiles/truth" in ents:
        for sp in ents["projectiles/truth"].spheres:
            p = sp.pose.position
            ax.scatter(p.x, p.y, p.z, color=(1, 0.15, 0.15), s=30, label="projectile (truth)")
    if "estimates" in ents:
        est = ents["estimates"].spheres
        for k, sp in enumerate(est):
            p = sp.pose.position
            gate = k == len(est) - 1  # the last sphere is the gate's estimate
            ax.scatter(p.x, p.y, p.z, facecolors="none", s=80 if gate else 50,
                       edgecolors=(0.1, 0.8, 0.2) if gate else (1.0, 0.5, 0.1), linewidths=1.5,
                       label="gate, module's estimate" if gate else (
                           "projectile, module's estimate" if k == 0 else None))  # fmt: skip
    if "commands" in ents:
        for arrow, name in zip(
            ents["commands"].arrows, ("velocity target", "/cmd_vel"), strict=False
        ):
            p, q = arrow.pose.position, arrow.pose.orientation
            # +x rotated by the arrow's orientation
            x = np.array(
                [
                    1 - 2 * (q.y**2 + q.z**2),
                    2 * (q.x * q.y + q.w * q.z),
                    2 * (q.x * q.z - q.w * q.y),
                ]
            )
            n = arrow.shaft_length + arrow.head_length
            col = (arrow.color.r, arrow.color.g, arrow.color.b)
            ax.quiver(p.x, p.y, p.z, *(x * n), color=col, label=name)
        for tx in ents["commands"].texts:
            ax.set_title(tx.text, fontsize=9)
    ax.set_xlabel("x (m, map)")
    ax.set_ylabel("y (m)")
    ax.set_zlabel("z (m)")
    ax.legend(loc="upper left", fontsize=7)
    ax.view_init(elev=35, azim=-120)

    ax2 = fig.add_subplot(1, 2, 2)
    if images:
        ts, img = images[-1]
        arr = np.frombuffer(img.data, dtype=np.uint8).reshape(img.height, img.step)
        arr = arr[:, : img.width * 3].reshape(img.height, img.width, 3)
        ax2.imshow(arr, interpolation="nearest")
        ax2.set_title(
            f"/view/camera ({img.width}x{img.height} {img.encoding}) at t = {ts / 1e9:.2f} s",
            fontsize=9,
        )
    ax2.axis("off")
    fig.suptitle(
        f"{args.scene.name}: /view/scene + /view/tf + /view/camera at t = {t / 1e9:.2f} s",
        fontsize=10,
    )
    fig.tight_layout()
    args.out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(args.out, dpi=110)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
