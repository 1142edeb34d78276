"""Invalid configurations fail at construction, naming the bad field."""

import pytest

from visdyn_bridge.sim import (
    CameraConfig,
    ProjectileConfig,
    SimConfig,
    World,
    preset,
    with_overrides,
)


def test_defaults_construct_and_describe_the_issue_setup():
    cfg = SimConfig()
    assert cfg.physics_hz == 240 and cfg.control_hz == 30 and cfg.substeps == 8
    assert cfg.camera.width == 64 and cfg.camera.height == 64
    assert cfg.course.num_gates == 5 and cfg.p_max == 3
    assert 2.0 <= cfg.control.speed_cap_mps <= 3.0
    assert cfg.physics_hz / cfg.attitude_every == 120
    assert cfg.frames_per_step == 1


def test_a_negative_camera_width_names_the_field_with_its_full_path():
    with pytest.raises(ValueError, match=r"^SimConfig\.camera\.width: must be > 0, got -3$"):
        SimConfig.from_dict({"camera": {"width": -3}})


def test_a_config_built_on_its_own_names_its_own_class():
    with pytest.raises(ValueError, match=r"^CameraConfig\.width: must be > 0, got -3$"):
        CameraConfig(width=-3)


@pytest.mark.parametrize(
    ("overrides", "field"),
    [
        ({"control_hz": 7}, "SimConfig.control_hz"),
        ({"physics_hz": 0}, "SimConfig.physics_hz"),
        ({"time_limit_s": float("nan")}, "SimConfig.time_limit_s"),
        ({"camera.rate_hz": 45}, "SimConfig.camera.rate_hz"),
        ({"camera.fov_deg": 0.0}, "SimConfig.camera.fov_deg"),
        ({"camera.far_m": 0.01}, "SimConfig.camera.far_m"),
        ({"camera.renderer": "vulkan"}, "SimConfig.camera.renderer"),
        ({"control.speed_cap_mps": -1.0}, "SimConfig.control.speed_cap_mps"),
        ({"control.attitude_hz": 1000}, "SimConfig.control.attitude_hz"),
        ({"control.yaw_mode": "spin"}, "SimConfig.control.yaw_mode"),
        ({"course.num_gates": 0}, "SimConfig.course.num_gates"),
        ({"course.spacing_range_m": [5.0, 3.0]}, "SimConfig.course.spacing_range_m"),
        ({"course.height_range_m": [0.2, 0.4]}, "SimConfig.course.height_range_m"),
        ({"projectiles.max_in_flight": True}, "SimConfig.projectiles.max_in_flight"),
        ({"projectiles.speed_range_mps": [4.0]}, "SimConfig.projectiles.speed_range_mps"),
        ({"reward.on_hit": "ignore"}, "SimConfig.reward.on_hit"),
        ({"reward.gate_bonus": "ten"}, "SimConfig.reward.gate_bonus"),
        ({"conditions.wind.max_frac": 2.0}, "SimConfig.conditions.wind.max_frac"),
        (
            {"conditions.lighting.color_range": [[1, 1, 1], [0, 0, 0]]},
            "SimConfig.conditions.lighting.color_range",
        ),
        ({"conditions.scenery.ground": "lava"}, "SimConfig.conditions.scenery.ground"),
        ({"condition_pool": ["nominal", "fog"]}, "SimConfig.condition_pool"),
        ({"camera.no_such_field": 1}, "SimConfig.camera.no_such_field"),
    ],
)
def test_every_invalid_value_fails_naming_its_field(overrides, field):
    with pytest.raises(ValueError) as err:
        with_overrides(SimConfig(), overrides)
    assert str(err.value).startswith(field + ":"), str(err.value)


def test_camera_rate_must_be_a_multiple_of_the_control_rate_so_frames_are_never_stale():
    ok = with_overrides(SimConfig(), {"camera.rate_hz": 60})
    assert ok.frames_per_step == 2
    with pytest.raises(ValueError, match="frame interval must divide the control period"):
        with_overrides(SimConfig(), {"camera.rate_hz": 40})


def test_the_attitude_loop_rate_adapts_to_any_control_rate():
    cfg48 = with_overrides(SimConfig(), {"control_hz": 48})
    assert cfg48.substeps == 5 and cfg48.attitude_every == 1
    once = with_overrides(SimConfig(), {"control.attitude_hz": None})
    assert once.attitude_every == once.substeps


def test_configs_round_trip_through_plain_data():
    cfg = SimConfig(projectiles=ProjectileConfig(max_in_flight=5), conditions=preset("wind"))
    again = SimConfig.from_dict(cfg.to_dict())
    assert again == cfg


def test_the_world_rejects_a_config_of_the_wrong_type_and_a_bad_seed():
    with pytest.raises(TypeError, match="SimConfig"):
        World({"camera": {}})  # type: ignore[arg-type]
    w = World(SimConfig())
    try:
        with pytest.raises(ValueError, match="seed"):
            w.reset(-1)
        with pytest.raises(RuntimeError, match="reset"):
            w.step((0.0, 0.0, 0.0))
    finally:
        w.close()
