"""The Gymnasium environment around :class:`World`.

Observation (``gymnasium.spaces.Dict``):

* ``image``: (H, W, 3) uint8, the onboard RGB frame (fresh every step);
* ``privileged``: ((P_max + 1) * 9,) float32, P_max projectile rows then the
  target-gate row (layout in world.py / docs/sim.md);
* ``privileged_mask``: (P_max + 1,) float32, 1 where a row is present;
* ``prev_action``: (3,) float32, the clamped previous velocity target.

Action: (vx, vy, vz) m/s, world ENU, Box(-cap, cap); non-finite or
out-of-range values are clamped with an :class:`ActionClampWarning` and never
reach the physics.

Seeding: ``reset(seed=s)`` runs the episode seed s and re-seeds the episode
seed stream; a later ``reset()`` runs the next seed of that stream, so a
sequence of episodes is reproducible from the first seed (the vector env uses
the same rule). ``reset(options={"condition": "wind"})`` overrides the
condition preset for that episode. ``info`` carries the seed and condition;
at reset also the config, at the end of an episode ``info["episode"]`` (the
statistics: outcome, gates passed, time between gates, hits, ... and the
config).
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from .config import SimConfig
from .world import TOKEN_WIDTH, World

SEED_SPAN = 2**62
PRIV_POS_M = 1000.0
PRIV_VEL_MPS = 200.0


def spaces_for(config: SimConfig) -> tuple[spaces.Dict, spaces.Box]:
    """(observation space, action space) of one env with ``config``."""
    cam = config.camera
    n_rows = config.p_max + 1
    cap = float(config.control.speed_cap_mps)
    # generous finite bounds per column: rel. position, rel. velocity, distance, normal
    row_low = [-PRIV_POS_M] * 3 + [-PRIV_VEL_MPS] * 3 + [0.0, -1.0, -1.0]
    row_high = [PRIV_POS_M] * 3 + [PRIV_VEL_MPS] * 3 + [2.0 * PRIV_POS_M, 1.0, 1.0]
    low = np.array(row_low * n_rows, dtype=np.float32)
    high = np.array(row_high * n_rows, dtype=np.float32)
    assert low.shape == (n_rows * TOKEN_WIDTH,)
    obs = spaces.Dict(
        {
            "image": spaces.Box(0, 255, (cam.height, cam.width, 3), np.uint8),
            "privileged": spaces.Box(low, high, dtype=np.float32),
            "privileged_mask": spaces.Box(0.0, 1.0, (n_rows,), np.float32),
            "prev_action": spaces.Box(-cap, cap, (3,), np.float32),
        }
    )
    return obs, spaces.Box(-cap, cap, (3,), np.float32)


def next_seed(seed_rng: np.random.Generator) -> int:
    """The next episode seed of a stream (shared with the vector env)."""
    return int(seed_rng.integers(0, SEED_SPAN))


class VisdynEnv(gym.Env):
    metadata = {"render_modes": ["rgb_array"], "render_fps": 30}

    def __init__(self, config: SimConfig | None = None, render_mode: str | None = None) -> None:
        super().__init__()
        self.config = config if config is not None else SimConfig()
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(
                f"VisdynEnv.render_mode: must be one of {self.metadata['render_modes']} or None,"
                f" got {render_mode!r}"
            )
        self.render_mode = render_mode
        self.metadata = {**self.metadata, "render_fps": self.config.control_hz}
        self.world = World(self.config)
        self.observation_space, self.action_space = spaces_for(self.config)
        self._seed_rng: np.random.Generator | None = None
        self._last_image: np.ndarray | None = None

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
        super().reset(seed=seed)
        if seed is not None:
            episode_seed = int(seed)
            self._seed_rng = np.random.default_rng(episode_seed)
        else:
            if self._seed_rng is None:
                self._seed_rng = np.random.default_rng(self.np_random.integers(0, SEED_SPAN))
            episode_seed = next_seed(self._seed_rng)
        condition = None
        if options:
            unknown = set(options) - {"condition"}
            if unknown:
                raise ValueError(f"VisdynEnv.reset: unknown options {sorted(unknown)}")
            condition = options.get("condition")
        obs = self.world.reset(episode_seed, condition=condition)
        self._last_image = obs.image
        info = {
            "seed": episode_seed,
            "condition": self.world.stats.condition,
            "config": self.config.to_dict(),
        }
        return obs.as_dict(), info

    def step(self, action):
        result = self.world.step(action)
        self._last_image = result.observation.image
        return (
            result.observation.as_dict(),
            result.reward,
            result.terminated,
            result.truncated,
            result.info,
        )

    def render(self) -> np.ndarray | None:
        if self.render_mode == "rgb_array":
            return self._last_image
        return None

    def close(self) -> None:
        self.world.close()
        super().close()


ENV_ID = "visdyn/VisdynSim-v0"
if ENV_ID not in gym.registry:
    # gymnasium.make("visdyn/VisdynSim-v0", config=SimConfig(...)); no TimeLimit wrapper:
    # the world truncates at SimConfig.time_limit_s itself
    gym.register(id=ENV_ID, entry_point="visdyn_bridge.sim.env:VisdynEnv")
