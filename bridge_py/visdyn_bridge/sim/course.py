"""The seeded gate course: geometry, generation, the pass rule, the bodies.

A gate is a square frame standing upright. Its local frame: +x is the
direction of passage (the normal of the opening), +y lateral (left), +z up;
``yaw`` turns it about world z. The opening is ``opening_width_m`` by
``opening_height_m`` inside four bars of ``bar_thickness_m`` (and
``bar_depth_m`` along +x); an optional post holds it from the ground.

Pass rule (evaluated on the drone centre's path between consecutive control
steps, linearly interpolated): the segment crosses the gate plane from the
-x side to the +x side, and at the crossing point the centre lies inside the
opening (|lateral| <= w/2, |vertical| <= h/2). Gates count only in order; a
crossing of the target gate's plane in the right direction outside the
opening but within ``miss_radius_m`` of it is a miss (recorded; the target
stays). Touching a frame or post is a crash (contact, see world.py).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pybullet as p

from .config import CourseConfig


@dataclass(frozen=True)
class Gate:
    index: int
    centre: tuple[float, float, float]
    yaw: float
    width_m: float
    height_m: float
    bar_thickness_m: float
    bar_depth_m: float

    @property
    def normal(self) -> tuple[float, float, float]:
        return (math.cos(self.yaw), math.sin(self.yaw), 0.0)

    @property
    def lateral(self) -> tuple[float, float, float]:
        return (-math.sin(self.yaw), math.cos(self.yaw), 0.0)

    @property
    def quaternion(self) -> tuple[float, float, float, float]:
        return (0.0, 0.0, math.sin(self.yaw / 2.0), math.cos(self.yaw / 2.0))

    def to_local(self, point: tuple[float, float, float]) -> tuple[float, float, float]:
        """(along normal, lateral, vertical) of a world point relative to the centre."""
        dx = point[0] - self.centre[0]
        dy = point[1] - self.centre[1]
        dz = point[2] - self.centre[2]
        c, s = math.cos(self.yaw), math.sin(self.yaw)
        return (c * dx + s * dy, -s * dx + c * dy, dz)

    def to_world(self, local: tuple[float, float, float]) -> tuple[float, float, float]:
        c, s = math.cos(self.yaw), math.sin(self.yaw)
        a, b, z = local
        return (
            self.centre[0] + c * a - s * b,
            self.centre[1] + s * a + c * b,
            self.centre[2] + z,
        )


#: Results of :func:`crossing`.
PASS = "pass"
MISS = "miss"
WRONG_WAY = "wrong_way"


def crossing(
    gate: Gate,
    p0: tuple[float, float, float],
    p1: tuple[float, float, float],
    miss_radius_m: float,
) -> str | None:
    """What the move p0 -> p1 of the drone centre does at ``gate``'s plane."""
    a0 = gate.to_local(p0)
    a1 = gate.to_local(p1)
    s0, s1 = a0[0], a1[0]
    forward = s0 < 0.0 <= s1
    backward = s0 >= 0.0 > s1
    if not (forward or backward):
        return None
    alpha = s0 / (s0 - s1)
    lat = a0[1] + alpha * (a1[1] - a0[1])
    ver = a0[2] + alpha * (a1[2] - a0[2])
    hw, hh = gate.width_m / 2.0, gate.height_m / 2.0
    inside = abs(lat) <= hw and abs(ver) <= hh
    if backward:
        return WRONG_WAY if inside else None
    if inside:
        return PASS
    if abs(lat) <= hw + miss_radius_m and abs(ver) <= hh + miss_radius_m:
        return MISS
    return None


def generate_course(
    cfg: CourseConfig,
    rng: np.random.Generator,
    start: tuple[float, float] = (0.0, 0.0),
) -> list[Gate]:
    """K gates along a seeded random path from ``start`` heading +x.

    Each gate is ``spacing`` further along a heading that turns by up to
    ``turn_max_deg`` per gate; its yaw is the heading plus up to
    ``yaw_offset_max_deg``; its height is uniform in ``height_range_m``.
    """
    gates: list[Gate] = []
    x, y = start
    heading = 0.0
    turn = math.radians(cfg.turn_max_deg)
    yaw_off = math.radians(cfg.yaw_offset_max_deg)
    for k in range(cfg.num_gates):
        spacing = float(rng.uniform(*cfg.spacing_range_m))
        if k > 0:
            heading += float(rng.uniform(-turn, turn))
        x += spacing * math.cos(heading)
        y += spacing * math.sin(heading)
        z = float(rng.uniform(*cfg.height_range_m))
        yaw = heading + float(rng.uniform(-yaw_off, yaw_off))
        gates.append(
            Gate(
                index=k,
                centre=(x, y, z),
                yaw=yaw,
                width_m=cfg.opening_width_m,
                height_m=cfg.opening_height_m,
                bar_thickness_m=cfg.bar_thickness_m,
                bar_depth_m=cfg.bar_depth_m,
            )
        )
    return gates


def gate_boxes(gate: Gate, post: bool) -> list[tuple[tuple[float, ...], tuple[float, ...]]]:
    """(half extents, centre in the gate frame) of each box of the frame."""
    hw, hh = gate.width_m / 2.0, gate.height_m / 2.0
    t, d = gate.bar_thickness_m, gate.bar_depth_m
    boxes = [
        ((d / 2, hw + t, t / 2), (0.0, 0.0, hh + t / 2)),  # top
        ((d / 2, hw + t, t / 2), (0.0, 0.0, -(hh + t / 2))),  # bottom
        ((d / 2, t / 2, hh), (0.0, hw + t / 2, 0.0)),  # left
        ((d / 2, t / 2, hh), (0.0, -(hw + t / 2), 0.0)),  # right
    ]
    if post:
        bottom = gate.centre[2] - hh - t
        if bottom > 1e-3:
            boxes.append(((d / 2, t / 2, bottom / 2), (0.0, 0.0, -(hh + t) - bottom / 2)))
    return boxes


def build_gate(client: int, gate: Gate, post: bool, rgba: tuple[float, float, float, float]) -> int:
    """Create the gate as one static multibody (one shape per box)."""
    boxes = gate_boxes(gate, post)
    n = len(boxes)
    half = [list(b[0]) for b in boxes]
    pos = [list(b[1]) for b in boxes]
    col = p.createCollisionShapeArray(
        [p.GEOM_BOX] * n, halfExtents=half, collisionFramePositions=pos, physicsClientId=client
    )
    vis = p.createVisualShapeArray(
        [p.GEOM_BOX] * n, halfExtents=half, visualFramePositions=pos, physicsClientId=client
    )
    body = p.createMultiBody(
        baseMass=0.0,
        baseCollisionShapeIndex=col,
        baseVisualShapeIndex=vis,
        basePosition=gate.centre,
        baseOrientation=gate.quaternion,
        physicsClientId=client,
    )
    p.changeVisualShape(body, -1, rgbaColor=list(rgba), physicsClientId=client)
    return body


def course_bounds(
    gates: list[Gate], start: tuple[float, float], margin_m: float
) -> tuple[float, float, float, float]:
    """(x_min, x_max, y_min, y_max) of start and gates, grown by margin."""
    xs = [start[0]] + [g.centre[0] for g in gates]
    ys = [start[1]] + [g.centre[1] for g in gates]
    return (min(xs) - margin_m, max(xs) + margin_m, min(ys) - margin_m, max(ys) + margin_m)


def path_points(gates: list[Gate], start: tuple[float, float, float]) -> np.ndarray:
    """Polyline start -> gate centres, (K + 1, 3)."""
    return np.array([start] + [g.centre for g in gates], dtype=np.float64)


def distance_to_path(points: np.ndarray, xy: np.ndarray) -> float:
    """Horizontal distance from ``xy`` to the polyline ``points``."""
    best = math.inf
    for a, b in zip(points[:-1, :2], points[1:, :2], strict=True):
        ab = b - a
        t = float(np.clip(np.dot(xy - a, ab) / max(np.dot(ab, ab), 1e-12), 0.0, 1.0))
        best = min(best, float(np.linalg.norm(xy - (a + t * ab))))
    return best
