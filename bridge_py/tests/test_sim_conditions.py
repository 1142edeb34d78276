"""Condition presets: each renders, differs from nominal, is seeded, composes."""

import math

import numpy as np
import pytest

from visdyn_bridge.sim import PRESET_NAMES, SimConfig, World, compose, preset, with_overrides
from visdyn_bridge.sim.conditions import sample_conditions
from visdyn_bridge.sim.course import generate_course
from visdyn_bridge.sim.quadrotor import CF2X

HOVER = (0.0, 0.0, 0.0)


@pytest.fixture(scope="module")
def world():
    w = World(with_overrides(SimConfig(), {"projectiles.enabled": False}))
    yield w
    w.close()


def frames(world: World, condition: str, seed: int = 4, steps: int = 20):
    obs = world.reset(seed, condition=condition)
    out = [obs.image]
    for _ in range(steps):
        out.append(world.step(HOVER).observation.image)
    return np.stack(out), world.pos


def test_every_preset_renders_a_real_picture(world):
    for name in PRESET_NAMES:
        imgs, _ = frames(world, name, steps=2)
        assert imgs.dtype == np.uint8 and imgs.shape == (3, 64, 64, 3)
        # not blank: walls, ground and the gate make several distinct colours
        img = imgs[-1].astype(int)
        assert len(np.unique(img.reshape(-1, 3), axis=0)) > 5, name
        assert img.std() > 10.0, name
        # the first gate is in view: orange-ish pixels (r high, b low)
        orange = (img[..., 0] > img[..., 1] + 40) & (img[..., 0] > img[..., 2] + 80)
        assert orange.sum() > 10, name


@pytest.mark.parametrize("name", [n for n in PRESET_NAMES if n != "nominal"])
def test_every_preset_differs_from_nominal(world, name):
    nominal, nominal_pos = frames(world, "nominal")
    other, other_pos = frames(world, name)
    diff = np.abs(nominal.astype(int) - other.astype(int)).mean()
    assert diff > 1.0, f"{name}: mean pixel difference {diff}"
    if name in ("wind", "all"):
        # the wind pushes a hovering drone off its spot
        assert math.dist(nominal_pos, other_pos) > 0.01


def test_lighting_and_scenery_change_the_picture_from_the_first_frame(world):
    nominal, _ = frames(world, "nominal", steps=0)
    for name in ("lighting", "scenery"):
        other, _ = frames(world, name, steps=0)
        assert np.abs(nominal.astype(int) - other.astype(int)).mean() > 5.0, name


def test_the_wind_stays_within_a_third_of_the_weight_and_gusts():
    gates = generate_course(SimConfig().course, np.random.default_rng(0))
    for seed in range(20):
        s = sample_conditions(
            preset("wind"), np.random.SeedSequence(seed), gates, (0, 0, 1), 20.0, CF2X.weight_n
        )
        forces = [math.hypot(*s.wind.force(t)) for t in np.arange(0.0, 20.0, 0.05)]
        assert max(forces) <= CF2X.weight_n / 3 + 1e-12
        assert min(forces) > 0.0 and max(forces) > min(forces)  # steady + gusts
        assert s.wind.gusts


def test_presets_are_seeded():
    gates = generate_course(SimConfig().course, np.random.default_rng(0))

    def draw(seed):
        return sample_conditions(
            preset("all"), np.random.SeedSequence(seed), gates, (0, 0, 1), 20.0, CF2X.weight_n
        )

    assert draw(3) == draw(3)
    assert draw(3) != draw(4)


def test_distractors_keep_clear_of_the_flight_path(world):
    for seed in range(5):
        world.reset(seed, condition="scenery")
        for d in world.conditions.distractors:
            from visdyn_bridge.sim.course import distance_to_path, path_points

            path = path_points(world.gates, world.start)
            assert distance_to_path(path, np.array(d.position[:2])) >= 1.2


def test_presets_compose_component_wise_and_unknown_names_fail():
    both = compose("wind", "lighting")
    assert both.wind == preset("wind").wind
    assert both.lighting == preset("lighting").lighting
    assert both.scenery == preset("nominal").scenery
    assert preset("wind+lighting") == both
    assert preset("all").name == "all"
    with pytest.raises(ValueError, match="unknown preset 'fog'"):
        preset("fog")
