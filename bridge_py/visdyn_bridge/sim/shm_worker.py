"""One :class:`VisdynEnv` in a process of its own, driven through shared memory.

The Rust trainer (``train/src/env_pool.rs``, ``EnvPool``) creates a file under
``/dev/shm``, writes its header, and starts one worker per env::

    python -m visdyn_bridge.sim.shm_worker --shm /dev/shm/visdyn-pool-... --index i \
        --config sim.json [--conditions conditions.json] [--pin-cpu c] [--expert]

Observations, actions, rewards, flags and episode statistics are read and
written in place; the only per-step handshake is a futex on two 32-bit
sequence words of the env's control record (``seq_cmd`` written by the
trainer, ``seq_done`` by the worker). No pipes, no pickling.

The layout (header, one control record per env, struct-of-arrays blocks) is
``train/shm_layout.toml``; ``train/codegen/gen_shm_layout.py`` generates the
named constants of both sides from it (:mod:`.shm_layout` here,
``train/src/shm_layout.rs`` in the trainer). The header is checked field by
field, a mismatch is an error naming the field.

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
import errno
import json
import mmap
import os
import platform
import signal
import struct
import sys
import traceback
import warnings

import numpy as np

from .shm_layout import (
    BLOCKS,
    CMD_CLOSE,
    CMD_RESET,
    CMD_STEP,
    ERROR_BYTES,
    HEADER_BYTES,
    HEADER_FIELDS,
    MAGIC,
    REC_SEQ_CMD,
    REC_SEQ_DONE,
    RECORD_BYTES,
    RECORD_FIELDS,
    STATUS_ERROR,
    STATUS_READY,
    VERSION,
)

#: Outcome codes in the record (index into world.OUTCOMES, -1 = none).
CONDITION_SALT = 0xC0D1  # the condition draw's own stream of the episode seed

#: The futex syscall's number per machine (``platform.machine()``): the
#: numbers differ between architectures (on aarch64 202 is ``accept``).
FUTEX_SYSCALLS = {"x86_64": 202, "aarch64": 98}
_FUTEX_WAIT, _FUTEX_WAKE = 0, 1
#: What a FUTEX_WAIT may answer in normal operation: the word already changed,
#: the timeout passed, a signal came.
_WAIT_ERRNOS = (errno.EAGAIN, errno.ETIMEDOUT, errno.EINTR)
_libc = ctypes.CDLL(None, use_errno=True)
_libc.syscall.restype = ctypes.c_long
_sys_futex: int | None = None


class _Timespec(ctypes.Structure):
    _fields_ = [("tv_sec", ctypes.c_long), ("tv_nsec", ctypes.c_long)]


def futex_syscall_number(machine: str | None = None) -> int:
    """The futex syscall's number on ``machine`` (default: this one); a
    machine without a known number is refused (a wrong number would call some
    other syscall and the workers would spin or worse)."""
    m = platform.machine() if machine is None else machine
    try:
        return FUTEX_SYSCALLS[m]
    except KeyError:
        known = ", ".join(f"{k} ({v})" for k, v in FUTEX_SYSCALLS.items())
        raise OSError(
            f"shm_worker: no futex syscall number for machine {m!r} (known: {known});"
            " add it to FUTEX_SYSCALLS in visdyn_bridge/sim/shm_worker.py"
        ) from None


def _futex(addr: int, op: int, val: int, timeout) -> int:
    global _sys_futex
    if _sys_futex is None:
        _sys_futex = futex_syscall_number()
    ctypes.set_errno(0)
    ret = _libc.syscall(
        _sys_futex, ctypes.c_void_p(addr), op, ctypes.c_uint32(val), timeout, None, 0
    )
    if ret == -1:
        err = ctypes.get_errno()
        if op == _FUTEX_WAIT and err in _WAIT_ERRNOS:
            return -1
        what = "FUTEX_WAIT" if op == _FUTEX_WAIT else "FUTEX_WAKE"
        raise OSError(err, f"futex {what} (syscall {_sys_futex}) failed: {os.strerror(err)}")
    return ret


def futex_wait(addr: int, expected: int, timeout_s: float) -> None:
    """Sleeps while the u32 at ``addr`` is ``expected`` (at most ``timeout_s``);
    an error other than a changed word, the timeout or a signal raises."""
    ts = _Timespec(int(timeout_s), int((timeout_s % 1.0) * 1e9))
    _futex(addr, _FUTEX_WAIT, expected, ctypes.byref(ts))


def futex_wake(addr: int) -> int:
    """Wakes every waiter on the u32 at ``addr``; the number woken (an error raises)."""
    return _futex(addr, _FUTEX_WAKE, 2**31 - 1, None)


class HeaderError(ValueError):
    pass


def read_header(buf) -> dict:
    if len(buf) < HEADER_BYTES:
        raise HeaderError(f"shm header: the file has {len(buf)} bytes, the header {HEADER_BYTES}")

    def get(name: str):
        off, fmt = HEADER_FIELDS[name]
        v = struct.unpack_from(fmt, buf, off)
        return v[0] if len(v) == 1 else v

    magic = get("magic")
    if magic != MAGIC:
        raise HeaderError(f"shm header.magic: expected {MAGIC!r}, got {magic!r}")
    version = get("version")
    if version != VERSION:
        raise HeaderError(f"shm header.version: expected {VERSION}, got {version}")
    rec = get("record_size")
    if rec != RECORD_BYTES:
        raise HeaderError(f"shm header.record_size: expected {RECORD_BYTES}, got {rec}")
    total = get("total_size")
    if total != len(buf):
        raise HeaderError(f"shm header.total_size: {total} but the file has {len(buf)} bytes")
    return {
        **{k: get(k) for k in ("num_envs", "height", "width", "priv_len", "mask_len")},
        "action_dim": get("action_dim"),
        **dict(zip(BLOCKS, get("offsets"), strict=True)),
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
        from .world import OUTCOMES, TRACK_HEAD, TRACK_WIDTH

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
        track_len = TRACK_HEAD + TRACK_WIDTH * (hdr["mask_len"] - 1)
        self.track = arr("track", np.float32, (track_len,))
        self.rec = hdr["records"] + index * RECORD_BYTES
        self.err = hdr["errors"] + index * ERROR_BYTES
        base = ctypes.addressof(ctypes.c_char.from_buffer(buf))
        self.seq_cmd_addr = base + self.rec + REC_SEQ_CMD
        self.seq_done_addr = base + self.rec + REC_SEQ_DONE
        self.seq_cmd = ctypes.c_uint32.from_buffer(buf, self.rec + REC_SEQ_CMD)
        self.seq_done = ctypes.c_uint32.from_buffer(buf, self.rec + REC_SEQ_DONE)
        self.env = VisdynEnv(config)
        #: The scripted expert labels every observation when asked (imitation).
        self.expert = Expert(config) if expert else None
        self._put("expert_action", *([float("nan")] * 3))
        self._put("expert_dodging", float("nan"))
        self.seed_rng: np.random.Generator | None = None
        self.episode_index = 0

    # -------------------------------------------------------------- helpers
    def _put(self, field: str, *values) -> None:
        """Writes a field of this env's record (``train/shm_layout.toml``)."""
        off, fmt = RECORD_FIELDS[field]
        struct.pack_into(fmt, self.buf, self.rec + off, *values)

    def _get(self, field: str):
        off, fmt = RECORD_FIELDS[field]
        v = struct.unpack_from(fmt, self.buf, self.rec + off)
        return v[0] if len(v) == 1 else v

    def set_status(self, status: int) -> None:
        self._put("status", status)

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
        self.track[...] = self.env.world.track_row()
        self._put("episode_seed", seed)
        self._put("episode_index", self.episode_index)
        self._label()

    def _label(self) -> None:
        """The expert's action for the observation now in the shared arrays."""
        if self.expert is not None:
            a = self.expert.act(self.env.world.truth())
            dodge = 1.0 if self.expert.dodging else 0.0
            self._put("expert_action", float(a[0]), float(a[1]), float(a[2]))
            self._put("expert_dodging", dodge)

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
        self._put("reward", float(reward))
        self._put("terminated", bool(term))
        self._put("truncated", bool(trunc))
        if term or trunc:
            for k, v in obs.items():
                self.final[k][...] = v
            ep = info["episode"]
            cond = str(ep["condition"]).encode()[:31].ljust(32, b"\0")
            outcome = self.outcomes.index(ep["outcome"]) if ep["outcome"] in self.outcomes else -1
            tbg = ep.get("mean_time_between_gates_s")
            for field, value in (
                ("ep_return", float(ep["return"])),
                ("ep_length", int(ep["steps"])),
                ("ep_outcome", outcome),
                ("ep_gates_passed", int(ep["gates_passed"])),
                ("ep_hits", int(ep["hits"])),
                ("ep_gate_count", int(ep["gate_count"])),
                ("ep_seed", int(ep["seed"])),
                ("ep_condition", cond),
                ("ep_actions_clamped", int(ep["actions_clamped"])),
                ("ep_time_s", float(ep["time_s"])),
                ("ep_mean_time_between_gates_s", float("nan") if tbg is None else float(tbg)),
            ):
                self._put(field, value)
            self.episode_index += 1
            self._start_episode(next_seed(self.seed_rng))
        else:
            for k, v in obs.items():
                self.obs[k][...] = v
            self.track[...] = self.env.world.track_row()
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
            cmd = self._get("cmd")
            if cmd == CMD_STEP:
                self.step()
            elif cmd == CMD_RESET:
                first, skip = self._get("reset_first_seed"), self._get("reset_skip")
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
    global _sys_futex
    try:  # before anything else: on an unknown machine no worker starts
        _sys_futex = futex_syscall_number()
    except OSError as err:
        print(err, file=sys.stderr)
        return 2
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
            off, fmt = RECORD_FIELDS["status"]
            struct.pack_into(fmt, buf, rec + off, STATUS_ERROR)
            base = ctypes.addressof(ctypes.c_char.from_buffer(buf))
            futex_wake(base + rec + REC_SEQ_DONE)
        except Exception:
            pass
        print(text, file=sys.stderr)
        return 1
    finally:
        if worker is not None:
            worker.env.close()


if __name__ == "__main__":
    sys.exit(main())
