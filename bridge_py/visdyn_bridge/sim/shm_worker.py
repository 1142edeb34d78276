"""One :class:`VisdynEnv` in a process of its own, driven through shared memory.

The Rust trainer (``train/src/env_pool.rs``, ``EnvPool``) creates a file under
``/dev/shm``, writes its header, and starts one worker per env::

    python -m visdyn_bridge.sim.shm_worker --shm /dev/shm/visdyn-pool-... --index i \
        --config sim.json [--conditions conditions.json] [--pin-cpu c] [--expert]

Observations, actions, rewards, flags and episode statistics are read and
written in place; the only per-step handshake is a futex on two 32-bit
sequence words of the env's control record (``seq_cmd`` written by the
trainer, ``seq_done`` by the worker). No pipes, no pickling.

Layout (all little-endian, offsets from the file start; the header is
checked field by field, a mismatch is an error naming the field):

header (4096 bytes)::

    0   8s   magic b"VDSHM\\0\\0\\1"
    8   u32  version (4)
    12  u32  num_envs
    16  u32  image height, 20 u32 image width
    24  u32  privileged length ((P_max + 1) * 9), 28 u32 mask length (P_max + 1)
    32  u32  action dim (3), 36 u32 record size (256)
    40  u64  offsets: records, actions, image, privileged, mask, prev_action,
             final image, final privileged, final mask, final prev_action, errors
    128 u64  total size

per env record (256 bytes, at records + i * 256)::

    0   u32 seq_cmd   (trainer: bumped after writing a command)
    64  u32 seq_done  (worker: set to seq_cmd when the command is done)
    68  u32 cmd       (1 reset, 2 step, 3 close)
    72  u32 status    (0 starting, 1 ready, 2 error; error text at errors + i * 4096)
    80  u64 reset_first_seed   88 u64 reset_skip
    96  f64 reward    104 u8 terminated  105 u8 truncated
    112 i64 episode seed of the current episode   120 i64 its index in the stream
    128 f64 finished episode: return   136 i64 length   144 i32 outcome index
    148 i32 gates passed   152 i32 hits   156 i32 gate count   160 i64 seed
    168 32s condition name (NUL padded)   200 i64 actions clamped
    208 f64 episode time, s   216 f64 mean time between gates, s (NaN: no gate passed)
    224 3f32 the scripted expert's action for the current observation (``--expert``;
             NaN without it): the label of imitation (DAgger) iterations
    236 f32  1.0 when that action is a dodge (the expert saw a projectile threat),
             0.0 when it is gate steering only; NaN without ``--expert``

Reset ``(first_seed, skip)``: the episode seed stream of a ``VisdynEnv``
reset with ``seed=first_seed``, advanced ``skip`` episodes (``skip = 0`` is
``first_seed`` itself; episode k > 0 is the k-th ``next_seed`` draw). Step:
``env.step(action)``; when the episode ends (SAME_STEP autoreset) the last
observation goes to the final-observation arrays, the statistics to the
record, and the next episode of the stream starts at once. The condition of
each episode (``--conditions``: names and weights) is drawn from the episode
seed alone, so a replay from (stream, skip, actions) repeats it exactly.

The worker exits when the trainer asks, or when its parent is gone (it
checks while waiting: a killed trainer never leaves workers behind).
"""

from __future__ import annotations

import argparse
import ctypes
import json
import mmap
import os
import signal
import struct
import sys
import traceback
import warnings

import numpy as np

MAGIC = b"VDSHM\x00\x00\x01"
VERSION = 4  # 2: episode time and mean time between gates; 3: the expert's action;
# 4: the expert's dodge flag
HEADER_BYTES = 4096
RECORD_BYTES = 256
ERROR_BYTES = 4096
OFFSET_NAMES = (
    "records",
    "actions",
    "image",
    "privileged",
    "mask",
    "prev_action",
    "final_image",
    "final_privileged",
    "final_mask",
    "final_prev_action",
    "errors",
)
CMD_RESET, CMD_STEP, CMD_CLOSE = 1, 2, 3
STATUS_STARTING, STATUS_READY, STATUS_ERROR = 0, 1, 2
#: Outcome codes in the record (index into world.OUTCOMES, -1 = none).
CONDITION_SALT = 0xC0D1  # the condition draw's own stream of the episode seed

_SYS_FUTEX = 202  # x86_64
_FUTEX_WAIT, _FUTEX_WAKE = 0, 1
_libc = ctypes.CDLL(None, use_errno=True)
_libc.syscall.restype = ctypes.c_long


class _Timespec(ctypes.Structure):
    _fields_ = [("tv_sec", ctypes.c_long), ("tv_nsec", ctypes.c_long)]


def futex_wait(addr: int, expected: int, timeout_s: float) -> None:
    ts = _Timespec(int(timeout_s), int((timeout_s % 1.0) * 1e9))
    _libc.syscall(
        _SYS_FUTEX,
        ctypes.c_void_p(addr),
        _FUTEX_WAIT,
        ctypes.c_uint32(expected),
        ctypes.byref(ts),
        None,
        0,
    )


def futex_wake(addr: int) -> None:
    _libc.syscall(_SYS_FUTEX, ctypes.c_void_p(addr), _FUTEX_WAKE, 2**31 - 1, None, None, 0)


class HeaderError(ValueError):
    pass


def read_header(buf) -> dict:
    magic = bytes(buf[0:8])
    if magic != MAGIC:
        raise HeaderError(f"shm header.magic: expected {MAGIC!r}, got {magic!r}")
    version, n, h, w, plen, mlen, adim, rec = struct.unpack_from("<8I", buf, 8)
    if version != VERSION:
        raise HeaderError(f"shm header.version: expected {VERSION}, got {version}")
    if rec != RECORD_BYTES:
        raise HeaderError(f"shm header.record_size: expected {RECORD_BYTES}, got {rec}")
    offsets = struct.unpack_from(f"<{len(OFFSET_NAMES)}Q", buf, 40)
    (total,) = struct.unpack_from("<Q", buf, 128)
    if total != len(buf):
        raise HeaderError(f"shm header.total_size: {total} but the file has {len(buf)} bytes")
    return {
        "num_envs": n,
        "height": h,
        "width": w,
        "priv_len": plen,
        "mask_len": mlen,
        "action_dim": adim,
        **dict(zip(OFFSET_NAMES, offsets, strict=True)),
    }


def check_shapes(hdr: dict, config) -> None:
    """The header's sizes against the env's spaces (error names the field)."""
    want = {
        "height": config.camera.height,
        "width": config.camera.width,
        "priv_len": (config.p_max + 1) * 9,
        "mask_len": config.p_max + 1,
        "action_dim": 3,
    }
    for key, value in want.items():
        if hdr[key] != value:
            raise HeaderError(
                f"shm header.{key}: the sim config gives {value}, the header {hdr[key]}"
            )


def choose_condition(episode_seed: int, names: list[str], weights: list[float]) -> str | None:
    """The condition preset of an episode: a weighted draw from the seed alone."""
    if not names:
        return None
    rng = np.random.default_rng([episode_seed, CONDITION_SALT])
    p = np.asarray(weights, dtype=np.float64)
    return names[int(rng.choice(len(names), p=p / p.sum()))]


class Worker:
    def __init__(
        self,
        buf,
        index: int,
        config,
        names: list[str],
        weights: list[float],
        expert: bool = False,
    ):
        from .env import VisdynEnv
        from .expert import Expert
        from .world import OUTCOMES

        self.outcomes = OUTCOMES
        self.buf = buf
        self.index = index
        hdr = read_header(buf)
        if not 0 <= index < hdr["num_envs"]:
            raise HeaderError(f"--index {index}: the pool has {hdr['num_envs']} envs")
        check_shapes(hdr, config)
        self.hdr = hdr
        self.names, self.weights = names, weights
        n = hdr["num_envs"]
        h, w = hdr["height"], hdr["width"]

        def arr(key, dtype, shape):
            a = np.frombuffer(buf, dtype=dtype, count=n * int(np.prod(shape)), offset=hdr[key])
            return a.reshape((n, *shape))[index]

        self.action = arr("actions", np.float32, (3,))
        self.obs = {
            "image": arr("image", np.uint8, (h, w, 3)),
            "privileged": arr("privileged", np.float32, (hdr["priv_len"],)),
            "privileged_mask": arr("mask", np.float32, (hdr["mask_len"],)),
            "prev_action": arr("prev_action", np.float32, (3,)),
        }
        self.final = {
            "image": arr("final_image", np.uint8, (h, w, 3)),
            "privileged": arr("final_privileged", np.float32, (hdr["priv_len"],)),
            "privileged_mask": arr("final_mask", np.float32, (hdr["mask_len"],)),
            "prev_action": arr("final_prev_action", np.float32, (3,)),
        }
        self.rec = hdr["records"] + index * RECORD_BYTES
        self.err = hdr["errors"] + index * ERROR_BYTES
        base = ctypes.addressof(ctypes.c_char.from_buffer(buf))
        self.seq_cmd_addr = base + self.rec
        self.seq_done_addr = base + self.rec + 64
        self.seq_cmd = ctypes.c_uint32.from_buffer(buf, self.rec)
        self.seq_done = ctypes.c_uint32.from_buffer(buf, self.rec + 64)
        self.env = VisdynEnv(config)
        #: The scripted expert labels every observation when asked (imitation).
        self.expert = Expert(config) if expert else None
        self._put("<4f", 224, *([float("nan")] * 4))
        self.seed_rng: np.random.Generator | None = None
        self.episode_index = 0

    # -------------------------------------------------------------- helpers
    def _put(self, fmt: str, off: int, *values) -> None:
        struct.pack_into(fmt, self.buf, self.rec + off, *values)

    def _get(self, fmt: str, off: int):
        return struct.unpack_from(fmt, self.buf, self.rec + off)

    def set_status(self, status: int) -> None:
        self._put("<I", 72, status)

    def write_error(self, text: str) -> None:
        data = text.encode("utf-8", "replace")[: ERROR_BYTES - 1]
        self.buf[self.err : self.err + len(data)] = data
        self.buf[self.err + len(data)] = 0
        self.set_status(STATUS_ERROR)

    def _start_episode(self, seed: int) -> None:
        from .env import next_seed  # noqa: F401  (the stream rule lives in env.py)

        cond = choose_condition(seed, self.names, self.weights)
        obs, _info = self.env.reset(seed=seed, options={"condition": cond} if cond else None)
        for k, v in obs.items():
            self.obs[k][...] = v
        self._put("<qq", 112, seed, self.episode_index)
        self._label()

    def _label(self) -> None:
        """The expert's action for the observation now in the shared arrays."""
        if self.expert is not None:
            a = self.expert.act(self.env.world.truth())
            dodge = 1.0 if self.expert.dodging else 0.0
            self._put("<4f", 224, float(a[0]), float(a[1]), float(a[2]), dodge)

    def reset(self, first_seed: int, skip: int) -> None:
        from .env import next_seed

        self.seed_rng = np.random.default_rng(first_seed)
        seed = first_seed
        for _ in range(skip):
            seed = next_seed(self.seed_rng)
        self.episode_index = skip
        self._start_episode(seed)

    def step(self) -> None:
        from .env import next_seed

        obs, reward, term, trunc, info = self.env.step(self.action)
        self._put("<dBB", 96, float(reward), bool(term), bool(trunc))
        if term or trunc:
            for k, v in obs.items():
                self.final[k][...] = v
            ep = info["episode"]
            cond = str(ep["condition"]).encode()[:31].ljust(32, b"\0")
            outcome = self.outcomes.index(ep["outcome"]) if ep["outcome"] in self.outcomes else -1
            tbg = ep.get("mean_time_between_gates_s")
            self._put(
                "<dqiiiiq32sqdd",
                128,
                float(ep["return"]),
                int(ep["steps"]),
                outcome,
                int(ep["gates_passed"]),
                int(ep["hits"]),
                int(ep["gate_count"]),
                int(ep["seed"]),
                cond,
                int(ep["actions_clamped"]),
                float(ep["time_s"]),
                float("nan") if tbg is None else float(tbg),
            )
            self.episode_index += 1
            self._start_episode(next_seed(self.seed_rng))
        else:
            for k, v in obs.items():
                self.obs[k][...] = v
            self._label()

    def serve(self, parent_pid: int) -> None:
        # The command sequence number is taken before READY is published: the
        # trainer sends its first command once it sees READY, and a command
        # that came in between would otherwise be counted as done unrun (a
        # reset skipped: stale observation, no expert label).
        last = self.seq_cmd.value
        self.seq_done.value = last
        self.set_status(STATUS_READY)
        futex_wake(self.seq_done_addr)
        while True:
            seq = self.seq_cmd.value
            if seq == last:
                futex_wait(self.seq_cmd_addr, last, 1.0)
                if os.getppid() != parent_pid:
                    return  # the trainer is gone
                continue
            last = seq
            (cmd,) = self._get("<I", 68)
            if cmd == CMD_STEP:
                self.step()
            elif cmd == CMD_RESET:
                first, skip = self._get("<QQ", 80)
                self.reset(int(first), int(skip))
            elif cmd == CMD_CLOSE:
                self.seq_done.value = seq
                futex_wake(self.seq_done_addr)
                return
            else:
                raise ValueError(f"unknown command {cmd}")
            self.seq_done.value = seq
            futex_wake(self.seq_done_addr)


def check_config(path: str) -> int:
    """``--check-config FILE``: validate a SimConfig dict (JSON) and print it
    back normalized; exit 2 with the error (naming the key) when invalid."""
    from .config import SimConfig

    try:
        with open(path) as f:
            data = json.load(f)
        cfg = SimConfig.from_dict(data)
    except (ValueError, TypeError, OSError, json.JSONDecodeError) as err:
        print(f"invalid sim config: {err}", file=sys.stderr)
        return 2
    print(json.dumps({"p_max": cfg.p_max, "height": cfg.camera.height, "width": cfg.camera.width}))
    return 0


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--shm")
    ap.add_argument("--index", type=int)
    ap.add_argument("--config", help="SimConfig as JSON (file)")
    ap.add_argument("--conditions", help='JSON {"names": [...], "weights": [...]}')
    ap.add_argument("--pin-cpu", type=int, default=-1)
    ap.add_argument(
        "--expert", action="store_true", help="label each observation with the expert's action"
    )
    ap.add_argument("--check-config", metavar="FILE")
    args = ap.parse_args(argv)
    if args.check_config:
        return check_config(args.check_config)
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the trainer stops us
    try:  # die with the trainer (PR_SET_PDEATHSIG)
        _libc.prctl(1, signal.SIGTERM, 0, 0, 0)
    except (AttributeError, OSError):
        pass
    parent = os.getppid()
    if args.pin_cpu >= 0 and hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, {args.pin_cpu})
    from .config import SimConfig
    from .world import ActionClampWarning

    warnings.simplefilter("ignore", ActionClampWarning)  # counted in the episode stats
    fd = os.open(args.shm, os.O_RDWR)
    buf = mmap.mmap(fd, 0)
    os.close(fd)
    worker = None
    try:
        with open(args.config) as f:
            config = SimConfig.from_dict(json.load(f))
        names, weights = [], []
        if args.conditions:
            with open(args.conditions) as f:
                c = json.load(f)
            names, weights = list(c["names"]), list(c["weights"])
        worker = Worker(buf, args.index, config, names, weights, expert=args.expert)
        worker.serve(parent)
        return 0
    except BaseException:
        text = traceback.format_exc()
        try:
            rec = read_header(buf)["records"] + args.index * RECORD_BYTES
            err = read_header(buf)["errors"] + args.index * ERROR_BYTES
            data = text.encode("utf-8", "replace")[: ERROR_BYTES - 1]
            buf[err : err + len(data)] = data
            buf[err + len(data)] = 0
            struct.pack_into("<I", buf, rec + 72, STATUS_ERROR)
            base = ctypes.addressof(ctypes.c_char.from_buffer(buf))
            futex_wake(base + rec + 64)
        except Exception:
            pass
        print(text, file=sys.stderr)
        return 1
    finally:
        if worker is not None:
            worker.env.close()


if __name__ == "__main__":
    sys.exit(main())
