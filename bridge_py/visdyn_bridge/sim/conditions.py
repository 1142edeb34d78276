"""Conditions: named, seeded, composable presets of wind, lighting and scenery.

A preset is a :class:`ConditionsConfig` (distributions); each episode draws
its concrete conditions from the episode's own conditions stream, so a seed
gives the same course and projectiles under every preset, and the same
preset + seed gives the same conditions. Presets:

* ``nominal``: no wind, fixed soft white light, no shadows, plain ground and
  sky-blue walls, no distractors;
* ``wind``: a steady horizontal force of 5-15% of the weight plus gusts
  (1 - cos bumps of 10-25%, 0.5-1.5 s, ~0.5 per s), total clipped to 1/3 of
  the weight;
* ``lighting``: light from any azimuth and 15-80 deg elevation, tinted
  colour, ambient 0.2-0.8, diffuse 0.2-0.8, specular 0-0.4, shadows on;
* ``scenery``: textured ground (checker / noise, random colours), striped or
  plain walls of random colours, 4-10 static distractor objects (boxes,
  cylinders, spheres; some gate-coloured) kept 1.2 m from the flight path;
* ``all``: wind + lighting + scenery.

``compose("wind", "lighting")`` (or the name ``"wind+lighting"``) merges
presets component-wise.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field

import numpy as np
import pybullet as p

from . import textures
from .camera import Lighting
from .config import (
    ConditionsConfig,
    LightingConfig,
    SceneryConfig,
    WindConfig,
)
from .course import Gate, course_bounds, distance_to_path, path_points

_NOMINAL = ConditionsConfig()

_PRESETS: dict[str, ConditionsConfig] = {
    "nominal": _NOMINAL,
    "wind": ConditionsConfig(
        name="wind",
        wind=WindConfig(
            steady_frac_range=(0.05, 0.15),
            gust_frac_range=(0.10, 0.25),
            gust_rate_hz=0.5,
            gust_duration_range_s=(0.5, 1.5),
            max_frac=1.0 / 3.0,
        ),
    ),
    "lighting": ConditionsConfig(
        name="lighting",
        lighting=LightingConfig(
            azimuth_range_deg=(0.0, 360.0),
            elevation_range_deg=(15.0, 80.0),
            color_range=((0.75, 0.6, 0.45), (1.0, 1.0, 1.0)),
            ambient_range=(0.2, 0.8),
            diffuse_range=(0.2, 0.8),
            specular_range=(0.0, 0.4),
            shadows=True,
        ),
    ),
    "scenery": ConditionsConfig(
        name="scenery",
        scenery=SceneryConfig(
            ground="random",
            ground_color_range=((0.15, 0.15, 0.1), (0.8, 0.75, 0.65)),
            background="random",
            background_color_range=((0.1, 0.1, 0.15), (0.95, 0.95, 0.95)),
            distractors_range=(4, 10),
        ),
    ),
}

PRESET_NAMES: tuple[str, ...] = ("nominal", "wind", "lighting", "scenery", "all")


def compose(*names: str) -> ConditionsConfig:
    """Merge presets component-wise (wind, lighting, scenery)."""
    if not names:
        raise ValueError("compose: give at least one preset name")
    parts: dict[str, object] = {}
    for name in names:
        base = _PRESETS.get(name)
        if base is None:
            raise ValueError(f"conditions: unknown preset {name!r} (known: {PRESET_NAMES})")
        for comp in ("wind", "lighting", "scenery"):
            value = getattr(base, comp)
            if value == getattr(_NOMINAL, comp):
                continue
            if comp in parts and parts[comp] != value:
                raise ValueError(f"compose: presets disagree on {comp} ({names})")
            parts[comp] = value
    label = "+".join(n for n in names if n != "nominal") or "nominal"
    return dataclasses.replace(_NOMINAL, name=label, **parts)


def preset(name: str) -> ConditionsConfig:
    """A named preset; ``"all"`` and ``"a+b"`` names compose."""
    if name == "all":
        return dataclasses.replace(compose("wind", "lighting", "scenery"), name="all")
    return compose(*name.split("+"))


# --------------------------------------------------------------------------
# one episode's concrete conditions


@dataclass(frozen=True)
class Gust:
    start_s: float
    duration_s: float
    peak: tuple[float, float, float]  # N


@dataclass(frozen=True)
class WindField:
    steady: tuple[float, float, float] = (0.0, 0.0, 0.0)
    gusts: tuple[Gust, ...] = ()
    max_force_n: float = 0.0

    def force(self, t_s: float) -> tuple[float, float, float]:
        fx, fy, fz = self.steady
        for g in self.gusts:
            if g.start_s <= t_s < g.start_s + g.duration_s:
                w = 0.5 * (1.0 - math.cos(2.0 * math.pi * (t_s - g.start_s) / g.duration_s))
                fx += w * g.peak[0]
                fy += w * g.peak[1]
                fz += w * g.peak[2]
        n = math.sqrt(fx * fx + fy * fy + fz * fz)
        if n > self.max_force_n > 0.0:
            s = self.max_force_n / n
            fx, fy, fz = fx * s, fy * s, fz * s
        return (fx, fy, fz)


@dataclass(frozen=True)
class Distractor:
    shape: str  # "box" | "cylinder" | "sphere"
    position: tuple[float, float, float]
    size: tuple[float, float, float]  # half extents / (radius, radius, half height) / radius
    yaw: float
    rgba: tuple[float, float, float, float]


@dataclass(frozen=True)
class SampledConditions:
    name: str
    wind: WindField | None
    lighting: Lighting
    ground: str
    ground_colors: tuple[tuple[float, float, float], tuple[float, float, float]]
    background: str
    background_colors: tuple[tuple[float, float, float], tuple[float, float, float]]
    gate_rgba: tuple[float, float, float, float]
    distractors: tuple[Distractor, ...] = field(default=())
    texture_seed: int = 0


def _uniform(rng: np.random.Generator, r: tuple[float, float]) -> float:
    return float(r[0] + rng.uniform() * (r[1] - r[0]))


def _color(rng: np.random.Generator, r) -> tuple[float, float, float]:
    lo, hi = r
    u = rng.uniform(size=3)
    return tuple(float(lo[i] + u[i] * (hi[i] - lo[i])) for i in range(3))


def sample_conditions(
    cfg: ConditionsConfig,
    seed_seq: np.random.SeedSequence,
    gates: list[Gate],
    start: tuple[float, float, float],
    time_limit_s: float,
    weight_n: float,
) -> SampledConditions:
    """Draw one episode's conditions (a fixed order of draws per component)."""
    # each component has its own child stream: changing one never shifts another
    r_wind, r_light, r_scene = (np.random.default_rng(s) for s in seed_seq.spawn(3))
    # ---- wind
    w = cfg.wind
    wind = None
    if w.active:
        mag = _uniform(r_wind, w.steady_frac_range) * weight_n
        az = float(r_wind.uniform(0.0, 2.0 * math.pi))
        steady = (mag * math.cos(az), mag * math.sin(az), 0.0)
        gusts = []
        t = 0.0
        if w.gust_rate_hz > 0.0:
            while True:
                t += float(r_wind.exponential(1.0 / w.gust_rate_hz))
                if t >= time_limit_s:
                    break
                peak = _uniform(r_wind, w.gust_frac_range) * weight_n
                gaz = float(r_wind.uniform(0.0, 2.0 * math.pi))
                gel = float(r_wind.uniform(-0.2, 0.2))
                dur = _uniform(r_wind, w.gust_duration_range_s)
                gusts.append(
                    Gust(
                        t,
                        dur,
                        (
                            peak * math.cos(gel) * math.cos(gaz),
                            peak * math.cos(gel) * math.sin(gaz),
                            peak * math.sin(gel),
                        ),
                    )
                )
        wind = WindField(steady, tuple(gusts), w.max_frac * weight_n)
    # ---- lighting
    lc = cfg.lighting
    az = math.radians(_uniform(r_light, lc.azimuth_range_deg))
    el = math.radians(_uniform(r_light, lc.elevation_range_deg))
    lighting = Lighting(
        direction=(math.cos(el) * math.cos(az), math.cos(el) * math.sin(az), math.sin(el)),
        color=_color(r_light, lc.color_range),
        ambient=_uniform(r_light, lc.ambient_range),
        diffuse=_uniform(r_light, lc.diffuse_range),
        specular=_uniform(r_light, lc.specular_range),
        shadows=lc.shadows,
    )
    # ---- scenery
    sc = cfg.scenery
    ground = sc.ground
    if ground == "random":
        ground = ("plain", "checker", "noise")[int(r_scene.integers(3))]
    g1 = _color(r_scene, sc.ground_color_range)
    g2 = _color(r_scene, sc.ground_color_range)
    background = sc.background
    if background == "random":
        background = ("plain", "stripes")[int(r_scene.integers(2))]
    b1 = _color(r_scene, sc.background_color_range)
    b2 = _color(r_scene, sc.background_color_range)
    gate_rgb = _color(r_scene, sc.gate_color_range)
    n_dis = int(r_scene.integers(sc.distractors_range[0], sc.distractors_range[1] + 1))
    distractors = _place_distractors(r_scene, n_dis, gates, start, sc, gate_rgb)
    return SampledConditions(
        name=cfg.name,
        wind=wind,
        lighting=lighting,
        ground=ground,
        ground_colors=(g1, g2),
        background=background,
        background_colors=(b1, b2),
        gate_rgba=(*gate_rgb, 1.0),
        distractors=distractors,
        texture_seed=int(r_scene.integers(2**31)),
    )


def _place_distractors(
    rng: np.random.Generator,
    count: int,
    gates: list[Gate],
    start: tuple[float, float, float],
    sc: SceneryConfig,
    gate_rgb: tuple[float, float, float],
) -> tuple[Distractor, ...]:
    if count == 0:
        return ()
    x0, x1, y0, y1 = course_bounds(gates, (start[0], start[1]), 2.5)
    path = path_points(gates, start)
    out: list[Distractor] = []
    for _ in range(count * 20):  # bounded rejection sampling
        if len(out) == count:
            break
        u = rng.uniform(size=8)
        kind = ("box", "cylinder", "sphere")[int(u[0] * 3) % 3]
        x = x0 + u[1] * (x1 - x0)
        y = y0 + u[2] * (y1 - y0)
        size = 0.15 + u[3] * 0.45
        if kind == "box":
            dims = (size, 0.15 + u[4] * 0.45, 0.2 + u[5] * 1.0)
            z = dims[2]
            reach = math.hypot(dims[0], dims[1])
        elif kind == "cylinder":
            dims = (size, size, 0.3 + u[5] * 1.2)
            z = dims[2]
            reach = size
        else:
            dims = (size, size, size)
            z = size + u[5] * 1.5
            reach = size
        if distance_to_path(path, np.array([x, y])) < sc.distractor_clearance_m + reach:
            continue
        if u[6] < 0.25:
            rgb = gate_rgb  # look-alikes of the gates
        else:
            rgb = tuple(float(c) for c in rng.uniform(0.05, 0.95, size=3))
        out.append(Distractor(kind, (x, y, z), dims, float(u[7] * math.pi), (*rgb, 1.0)))
    return tuple(out)


# --------------------------------------------------------------------------
# building the static scene in pybullet


def _quad_mesh(client: int, half: float, tiles: float, rgba) -> int:
    return p.createVisualShape(
        p.GEOM_MESH,
        fileName=textures.quad_obj(round(half, 1), round(tiles, 1)),
        rgbaColor=list(rgba),
        physicsClientId=client,
    )


def build_scene(
    client: int,
    sampled: SampledConditions,
    gates: list[Gate],
    start: tuple[float, float, float],
) -> tuple[int, list[int]]:
    """Ground (and its collision plane), walls and distractors.

    Returns (ground body id, distractor body ids).
    """
    x0, x1, y0, y1 = course_bounds(gates, (start[0], start[1]), 14.0)
    cx, cy = (x0 + x1) / 2.0, (y0 + y1) / 2.0
    half = max(x1 - x0, y1 - y0) / 2.0
    ground_col = p.createCollisionShape(p.GEOM_PLANE, physicsClientId=client)
    tex_rng = np.random.default_rng(sampled.texture_seed)
    g1, g2 = sampled.ground_colors
    if sampled.ground == "plain":
        vis = _quad_mesh(client, half, 1.0, (*g1, 1.0))
        tex = None
    else:
        vis = _quad_mesh(client, half, half / 1.0, (1.0, 1.0, 1.0, 1.0))
        if sampled.ground == "checker":
            tex = textures.checker(g1, g2, size=64, squares=2)  # 1 m squares (2 per tile)
        else:
            tex = textures.noise(g1, tex_rng, size=64)
    ground = p.createMultiBody(
        0.0, ground_col, vis, basePosition=(cx, cy, 0.0), physicsClientId=client
    )
    if tex is not None:
        tid = p.loadTexture(textures.texture_file(tex), physicsClientId=client)
        p.changeVisualShape(ground, -1, textureUniqueId=tid, physicsClientId=client)
    # walls (visual only)
    if sampled.background != "none":
        b1, b2 = sampled.background_colors
        height = 10.0
        tid = -1
        if sampled.background == "stripes":
            tid = p.loadTexture(
                textures.texture_file(textures.stripes(b1, b2, size=64, bands=8)),
                physicsClientId=client,
            )
        for wx, wy, hx, hy in (
            (x0, cy, 0.1, (y1 - y0) / 2.0),
            (x1, cy, 0.1, (y1 - y0) / 2.0),
            (cx, y0, (x1 - x0) / 2.0, 0.1),
            (cx, y1, (x1 - x0) / 2.0, 0.1),
        ):
            wv = p.createVisualShape(
                p.GEOM_BOX,
                halfExtents=[hx, hy, height / 2.0],
                rgbaColor=[*b1, 1.0] if tid < 0 else [1.0, 1.0, 1.0, 1.0],
                physicsClientId=client,
            )
            wall = p.createMultiBody(
                0.0, -1, wv, basePosition=(wx, wy, height / 2.0), physicsClientId=client
            )
            if tid >= 0:
                p.changeVisualShape(wall, -1, textureUniqueId=tid, physicsClientId=client)
    bodies = []
    for d in sampled.distractors:
        if d.shape == "box":
            col = p.createCollisionShape(p.GEOM_BOX, halfExtents=d.size, physicsClientId=client)
            vis = p.createVisualShape(
                p.GEOM_BOX, halfExtents=d.size, rgbaColor=d.rgba, physicsClientId=client
            )
        elif d.shape == "cylinder":
            col = p.createCollisionShape(
                p.GEOM_CYLINDER, radius=d.size[0], height=2 * d.size[2], physicsClientId=client
            )
            vis = p.createVisualShape(
                p.GEOM_CYLINDER,
                radius=d.size[0],
                length=2 * d.size[2],
                rgbaColor=d.rgba,
                physicsClientId=client,
            )
        else:
            col = p.createCollisionShape(p.GEOM_SPHERE, radius=d.size[0], physicsClientId=client)
            vis = p.createVisualShape(
                p.GEOM_SPHERE, radius=d.size[0], rgbaColor=d.rgba, physicsClientId=client
            )
        q = (0.0, 0.0, math.sin(d.yaw / 2.0), math.cos(d.yaw / 2.0))
        bodies.append(
            p.createMultiBody(
                0.0, col, vis, basePosition=d.position, baseOrientation=q, physicsClientId=client
            )
        )
    return ground, bodies
