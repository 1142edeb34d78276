"""The shared-memory worker's own checks (the Rust side is train/tests/env_pool.rs)."""

import json
import mmap
import struct
import subprocess
import sys

import numpy as np
import pytest

from visdyn_bridge.sim import shm_worker


def test_check_config_names_the_bad_key(tmp_path):
    bad = tmp_path / "sim.json"
    bad.write_text(json.dumps({"course": {"num_gatez": 1}}))
    proc = subprocess.run(
        [sys.executable, "-m", "visdyn_bridge.sim.shm_worker", "--check-config", str(bad)],
        capture_output=True,
        text=True,
    )
    assert proc.returncode == 2
    assert "SimConfig.course.num_gatez" in proc.stderr
    good = tmp_path / "ok.json"
    good.write_text(json.dumps({"course": {"num_gates": 1}}))
    proc = subprocess.run(
        [sys.executable, "-m", "visdyn_bridge.sim.shm_worker", "--check-config", str(good)],
        capture_output=True,
        text=True,
    )
    assert proc.returncode == 0, proc.stderr
    assert json.loads(proc.stdout)["p_max"] == 3


def _header(total: int, magic=shm_worker.MAGIC, version=shm_worker.VERSION) -> bytearray:
    buf = bytearray(total)
    buf[0:8] = magic
    struct.pack_into("<8I", buf, 8, version, 1, 64, 64, 36, 4, 3, shm_worker.RECORD_BYTES)
    struct.pack_into("<Q", buf, 128, total)
    return buf


def test_header_is_checked_field_by_field():
    total = 8192
    hdr = shm_worker.read_header(_header(total))
    assert (hdr["num_envs"], hdr["height"], hdr["priv_len"]) == (1, 64, 36)
    with pytest.raises(shm_worker.HeaderError, match="magic"):
        shm_worker.read_header(_header(total, magic=b"XXXXXXXX"))
    with pytest.raises(shm_worker.HeaderError, match="version"):
        shm_worker.read_header(_header(total, version=99))
    short = _header(total)[:4096]
    with pytest.raises(shm_worker.HeaderError, match="total_size"):
        shm_worker.read_header(short)


def test_condition_draw_depends_on_the_seed_only():
    names, weights = ["nominal", "wind"], [0.5, 0.5]
    draws = [shm_worker.choose_condition(s, names, weights) for s in range(200)]
    assert draws == [shm_worker.choose_condition(s, names, weights) for s in range(200)]
    assert set(draws) == {"nominal", "wind"}
    assert shm_worker.choose_condition(5, ["wind"], [1.0]) == "wind"
    assert shm_worker.choose_condition(5, [], []) is None


def test_futex_wait_times_out():
    mm = mmap.mmap(-1, 4096)
    word = np.frombuffer(mm, dtype=np.uint32, count=1)
    import ctypes

    addr = ctypes.addressof(ctypes.c_char.from_buffer(mm))
    word[0] = 7
    shm_worker.futex_wait(addr, 7, 0.05)  # returns after the timeout, no hang
    shm_worker.futex_wake(addr)
    del word
