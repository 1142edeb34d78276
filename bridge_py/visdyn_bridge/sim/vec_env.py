"""Several :class:`VisdynEnv` in worker processes, batched numpy arrays.

``make_vec_env(n, config, seed)`` starts n workers (``spawn`` by default: a
clean interpreter per worker, no inherited pybullet state). Observations go
through shared memory (one ``RawArray`` per observation key, written in
place by the workers); actions, rewards, flags and infos through one pipe per
worker. A ``gymnasium.vector.VectorEnv`` with SAME_STEP autoreset: when a
sub-env ends, its worker resets it at once (next seed of that env's seed
stream, as ``VisdynEnv.reset()`` does), the returned observation is the new
episode's first, and ``infos["final_obs"]`` / ``infos["final_info"]`` hold
the finished episode's last observation and info (``info["episode"]`` has
its statistics).

Seeding: env i starts with seed ``seed + i``; a sequence of episodes is then
exactly what a single ``VisdynEnv`` would produce from the same first seed.
A worker that dies raises :class:`WorkerDiedError` naming it (and closes the
rest); ``close()`` stops the workers (joined, then terminated if stuck).
"""

from __future__ import annotations

import multiprocessing as mp
import os
import traceback
from typing import Any

import numpy as np
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space

from .config import SimConfig
from .env import spaces_for

_POLL_S = 0.2
#: Per-step info keys sent back from the workers (the env's own info has them).
STEP_INFO_KEYS = (
    "step",
    "time_s",
    "gate_index",
    "gates_passed",
    "hits",
    "seed",
    "condition",
    "events",
)
STEP_INFO_DTYPES = {
    "step": np.int64,
    "time_s": np.float64,
    "gate_index": np.int64,
    "gates_passed": np.int64,
    "hits": np.int64,
    "seed": np.int64,
    "condition": object,
    "events": object,
}


def _objects(values: list) -> np.ndarray:
    out = np.empty(len(values), dtype=object)
    for i, v in enumerate(values):
        out[i] = v
    return out


class WorkerDiedError(RuntimeError):
    """A worker process of the vector env exited or broke its pipe."""


def _views(buffers: dict[str, Any], shapes: dict[str, tuple], dtypes: dict[str, str], n: int):
    return {k: np.frombuffer(buffers[k], dtype=dtypes[k]).reshape((n, *shapes[k])) for k in buffers}


def _pin(index: int, n: int) -> None:
    """One core per worker when there are cores enough: the scheduler then
    never migrates a worker mid-step or stacks two on one core."""
    if not hasattr(os, "sched_getaffinity"):
        return
    cpus = sorted(os.sched_getaffinity(0))
    if n <= len(cpus):
        os.sched_setaffinity(0, {cpus[index]})


def _worker(
    index: int,
    conn,
    config_dict: dict,
    buffers: dict[str, Any],
    shapes: dict[str, tuple],
    dtypes: dict[str, str],
    n: int,
) -> None:
    import warnings

    from .env import VisdynEnv
    from .world import ActionClampWarning

    warnings.simplefilter("ignore", ActionClampWarning)  # counted in the episode stats
    _pin(index, n)
    env = None
    try:
        env = VisdynEnv(SimConfig.from_dict(config_dict))
        views = _views(buffers, shapes, dtypes, n)

        def put(obs: dict[str, np.ndarray]) -> None:
            for k, v in obs.items():
                views[k][index] = v

        while True:
            try:
                cmd, data = conn.recv()
            except EOFError:
                break
            if cmd == "reset":
                seed, options = data
                obs, info = env.reset(seed=seed, options=options)
                put(obs)
                conn.send(("ok", info))
            elif cmd == "step":
                obs, reward, term, trunc, info = env.step(data)
                final = None
                if term or trunc:
                    obs_final = obs
                    obs, reset_info = env.reset()
                    final = (obs_final, {**info, "reset_seed": reset_info["seed"]})
                put(obs)
                # a flat tuple pickles several times faster than the info dict
                lean = tuple(info[k] for k in STEP_INFO_KEYS)
                conn.send(("ok", (reward, term, trunc, lean, final)))
            elif cmd == "close":
                conn.send(("ok", None))
                break
            else:
                conn.send(("error", f"unknown command {cmd!r}"))
    except KeyboardInterrupt:
        pass
    except BaseException:  # report, then exit
        try:
            conn.send(("error", traceback.format_exc()))
        except (BrokenPipeError, OSError):
            pass
    finally:
        if env is not None:
            env.close()
        conn.close()


class VisdynVecEnv(VectorEnv):
    metadata = {"autoreset_mode": AutoresetMode.SAME_STEP, "render_modes": []}

    def __init__(
        self,
        num_envs: int,
        config: SimConfig | None = None,
        seed: int | None = 0,
        start_method: str = "spawn",
    ) -> None:
        if isinstance(num_envs, bool) or not isinstance(num_envs, int) or num_envs < 1:
            raise ValueError(f"VisdynVecEnv.num_envs: must be an integer >= 1, got {num_envs!r}")
        self.config = config if config is not None else SimConfig()
        single_obs, single_act = spaces_for(self.config)
        self.num_envs = num_envs
        self.single_observation_space = single_obs
        self.single_action_space = single_act
        self.observation_space = batch_space(single_obs, num_envs)
        self.action_space = batch_space(single_act, num_envs)
        self.render_mode = None
        self.closed = False
        self._seed = seed
        self._first_reset = True
        ctx = mp.get_context(start_method)
        self._shapes = {k: tuple(s.shape) for k, s in single_obs.spaces.items()}
        self._dtypes = {k: np.dtype(s.dtype).str for k, s in single_obs.spaces.items()}
        self._buffers = {
            k: ctx.RawArray(
                "B", int(np.prod(shape)) * np.dtype(self._dtypes[k]).itemsize * num_envs
            )
            for k, shape in self._shapes.items()
        }
        self._views = _views(self._buffers, self._shapes, self._dtypes, num_envs)
        self._conns = []
        self._procs = []
        cfg_dict = self.config.to_dict()
        try:
            for i in range(num_envs):
                parent, child = ctx.Pipe()
                proc = ctx.Process(
                    target=_worker,
                    name=f"visdyn-vec-worker-{i}",
                    args=(i, child, cfg_dict, self._buffers, self._shapes, self._dtypes, num_envs),
                    daemon=True,
                )
                proc.start()
                child.close()
                self._conns.append(parent)
                self._procs.append(proc)
        except BaseException:
            self.close()
            raise

    # ------------------------------------------------------------- helpers
    def _send(self, i: int, msg) -> None:
        try:
            self._conns[i].send(msg)
        except (BrokenPipeError, OSError) as err:
            self._died(i, err)

    def _recv(self, i: int):
        conn, proc = self._conns[i], self._procs[i]
        try:
            while not conn.poll(_POLL_S):
                if not proc.is_alive():
                    self._died(i, None)
            status, payload = conn.recv()
        except (EOFError, BrokenPipeError, OSError, ConnectionResetError) as err:
            self._died(i, err)
        if status == "error":
            self.close(terminate=True)
            raise RuntimeError(f"VisdynVecEnv: worker {i} raised:\n{payload}")
        return payload

    def _died(self, i: int, err: BaseException | None) -> None:
        proc = self._procs[i]
        proc.join(timeout=1.0)
        code = proc.exitcode
        self.close(terminate=True)
        raise WorkerDiedError(
            f"VisdynVecEnv: worker {i} (pid {proc.pid}) died"
            f" (exit code {code}{'' if err is None else f', {type(err).__name__}'});"
            " the vector env is closed"
        )

    def _obs(self) -> dict[str, np.ndarray]:
        return {k: v.copy() for k, v in self._views.items()}

    # ----------------------------------------------------------------- API
    def reset(
        self,
        *,
        seed: int | list[int | None] | None = None,
        options: dict[str, Any] | None = None,
    ):
        if self.closed:
            raise RuntimeError("VisdynVecEnv.reset: the vector env is closed")
        if seed is None and self._first_reset and self._seed is not None:
            seed = self._seed
        self._first_reset = False
        if seed is None:
            seeds: list[int | None] = [None] * self.num_envs
        elif isinstance(seed, int):
            seeds = [seed + i for i in range(self.num_envs)]
        else:
            seeds = list(seed)
            if len(seeds) != self.num_envs:
                raise ValueError(f"VisdynVecEnv.reset: {len(seeds)} seeds for {self.num_envs} envs")
        for i in range(self.num_envs):
            self._send(i, ("reset", (seeds[i], options)))
        infos: dict[str, Any] = {}
        for i in range(self.num_envs):
            info = self._recv(i)
            info = {k: v for k, v in info.items() if k != "config"}
            infos = self._add_info(infos, info, i)
        return self._obs(), infos

    def step(self, actions):
        if self.closed:
            raise RuntimeError("VisdynVecEnv.step: the vector env is closed")
        acts = np.asarray(actions, dtype=np.float32)
        if acts.shape != (self.num_envs, 3):
            raise ValueError(
                f"VisdynVecEnv.step: actions must have shape ({self.num_envs}, 3), got {acts.shape}"
            )
        for i in range(self.num_envs):
            self._send(i, ("step", acts[i]))
        n = self.num_envs
        rewards = np.zeros(n, np.float64)
        terms = np.zeros(n, bool)
        truncs = np.zeros(n, bool)
        columns = [[None] * n for _ in STEP_INFO_KEYS]
        finals = []
        for i in range(n):
            reward, term, trunc, lean, final = self._recv(i)
            rewards[i], terms[i], truncs[i] = reward, term, trunc
            for col, value in zip(columns, lean, strict=True):
                col[i] = value
            if final is not None:
                finals.append((i, final))
        # the gymnasium vector-info layout: key -> array, "_key" -> mask
        present = np.ones(n, bool)
        infos: dict[str, Any] = {}
        for key, col in zip(STEP_INFO_KEYS, columns, strict=True):
            dtype = STEP_INFO_DTYPES[key]
            infos[key] = np.array(col, dtype=dtype) if dtype is not object else _objects(col)
            infos["_" + key] = present
        for i, (obs_final, info_final) in finals:
            infos = self._add_info(infos, {"final_obs": obs_final, "final_info": info_final}, i)
        return self._obs(), rewards, terms, truncs, infos

    def close_extras(self, terminate: bool = False, **kwargs: Any) -> None:
        for i, conn in enumerate(self._conns):
            proc = self._procs[i]
            if not terminate and proc.is_alive():
                try:
                    conn.send(("close", None))
                    if conn.poll(2.0):
                        conn.recv()
                except (BrokenPipeError, EOFError, OSError):
                    pass
        for proc in self._procs:
            proc.join(timeout=0.5 if terminate else 3.0)
            if proc.is_alive():
                proc.terminate()
                proc.join(timeout=2.0)
        for conn in self._conns:
            conn.close()
        self._conns = []
        self._procs = []

    def close(self, **kwargs: Any) -> None:
        if self.closed:
            return
        self.closed = True
        self.close_extras(**kwargs)

    def __del__(self) -> None:
        try:
            if not getattr(self, "closed", True):
                self.close(terminate=True)
        except Exception:
            pass


def make_vec_env(
    num_envs: int,
    config: SimConfig | None = None,
    seed: int | None = 0,
    start_method: str = "spawn",
) -> VisdynVecEnv:
    """n VisdynEnv in worker processes; env i's first episode has seed ``seed + i``."""
    return VisdynVecEnv(num_envs, config, seed=seed, start_method=start_method)
