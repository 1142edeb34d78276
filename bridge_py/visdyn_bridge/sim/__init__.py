"""visdyn's simulated world (PyBullet, DIRECT mode, headless).

Public API::

    from visdyn_bridge.sim import SimConfig, World, VisdynEnv, make_vec_env, Expert

    world = World(SimConfig())
    obs = world.reset(seed=0)
    result = world.step((1.0, 0.0, 0.0))        # velocity target, m/s, world ENU

    env = VisdynEnv()                            # gymnasium.Env, Dict observations
    venv = make_vec_env(2, SimConfig(), seed=0)  # worker processes, batched arrays

See docs/sim.md for the model, the rules and the observation layout.
"""

from .conditions import PRESET_NAMES, compose, preset
from .config import (
    CameraConfig,
    ConditionsConfig,
    ControlConfig,
    CourseConfig,
    DroneConfig,
    LightingConfig,
    ProjectileConfig,
    RewardConfig,
    SceneryConfig,
    SimConfig,
    WindConfig,
    with_overrides,
)
from .env import VisdynEnv
from .expert import Expert, ExpertStep, fly_expert
from .vec_env import VisdynVecEnv, WorkerDiedError, make_vec_env
from .world import TOKEN_WIDTH, ActionClampWarning, Observation, StepResult, Truth, World

__all__ = [
    "PRESET_NAMES",
    "TOKEN_WIDTH",
    "ActionClampWarning",
    "CameraConfig",
    "ConditionsConfig",
    "ControlConfig",
    "CourseConfig",
    "DroneConfig",
    "Expert",
    "ExpertStep",
    "LightingConfig",
    "Observation",
    "ProjectileConfig",
    "RewardConfig",
    "SceneryConfig",
    "SimConfig",
    "StepResult",
    "Truth",
    "VisdynEnv",
    "VisdynVecEnv",
    "WindConfig",
    "World",
    "WorkerDiedError",
    "compose",
    "fly_expert",
    "make_vec_env",
    "preset",
    "with_overrides",
]
