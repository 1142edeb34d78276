"""The shared-memory worker's own checks (the Rust side is train/tests/env_pool.rs),
the layout spec's generator and the futex syscall per machine."""

import ctypes
import errno
import importlib.util
import json
import mmap
import struct
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from visdyn_bridge.sim import shm_layout, shm_worker

ROOT = Path(__file__).resolve().parents[1]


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


def _header(total: int, magic=shm_layout.MAGIC, version=shm_layout.VERSION) -> bytearray:
    buf = bytearray(total)
    values = {
        "magic": magic,
        "version": version,
        "num_envs": 1,
        "height": 64,
        "width": 64,
        "priv_len": 36,
        "mask_len": 4,
        "action_dim": 3,
        "record_size": shm_layout.RECORD_BYTES,
        "total_size": total,
    }
    for name, value in values.items():
        off, fmt = shm_layout.HEADER_FIELDS[name]
        struct.pack_into(fmt, buf, off, value)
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
    t0 = time.monotonic()
    shm_worker.futex_wait(addr, 7, 0.05)  # returns after the timeout, no hang
    assert 0.04 < time.monotonic() - t0 < 1.0
    shm_worker.futex_wait(addr, 8, 5.0)  # the word is not 8: returns at once (EAGAIN)
    assert time.monotonic() - t0 < 1.0
    assert shm_worker.futex_wake(addr) == 0  # nobody waits
    del word


def test_the_futex_syscall_number_is_the_machines():
    assert shm_worker.futex_syscall_number("x86_64") == 202
    assert shm_worker.futex_syscall_number("aarch64") == 98
    with pytest.raises(OSError, match=r"no futex syscall number for machine 'riscv64'.*x86_64"):
        shm_worker.futex_syscall_number("riscv64")


def test_an_unknown_machine_is_refused_at_start(monkeypatch, capsys):
    monkeypatch.setattr(shm_worker.platform, "machine", lambda: "sparc64")
    monkeypatch.setattr(shm_worker, "_sys_futex", None)
    code = shm_worker.main(["--shm", "/nonexistent", "--index", "0", "--config", "x.json"])
    assert code == 2
    err = capsys.readouterr().err
    assert "no futex syscall number for machine 'sparc64'" in err, err
    assert "FUTEX_SYSCALLS" in err


def test_futex_errors_are_raised_not_ignored():
    with pytest.raises(OSError) as bad_addr:
        shm_worker.futex_wait(8, 0, 0.01)  # an unmapped address
    assert bad_addr.value.errno == errno.EFAULT and "FUTEX_WAIT" in str(bad_addr.value)
    mm = mmap.mmap(-1, 4096)
    addr = ctypes.addressof(ctypes.c_char.from_buffer(mm))
    with pytest.raises(OSError) as unaligned:
        shm_worker.futex_wake(addr + 1)
    assert unaligned.value.errno == errno.EINVAL and "FUTEX_WAKE" in str(unaligned.value)


def _generator():
    path = ROOT / "train" / "codegen" / "gen_shm_layout.py"
    spec = importlib.util.spec_from_file_location("gen_shm_layout", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_both_sides_constants_are_generated_from_the_spec():
    proc = subprocess.run(
        [sys.executable, str(ROOT / "train" / "codegen" / "gen_shm_layout.py"), "--check"],
        capture_output=True,
        text=True,
    )
    assert proc.returncode == 0, proc.stderr
    gen = _generator()
    spec = gen.load(gen.SPEC.read_text())
    assert spec["version"] == shm_layout.VERSION == shm_worker.VERSION
    assert tuple(spec["blocks"]) == shm_layout.BLOCKS
    # the Python side's formats are the spec's fields, byte for byte
    for f in spec["record"]:
        off, fmt = shm_layout.RECORD_FIELDS[f["name"]]
        assert off == f["offset"] == getattr(shm_layout, "REC_" + f["name"].upper())
        assert struct.calcsize(fmt) == f["bytes"]
    rust = (ROOT / "train" / "src" / "shm_layout.rs").read_text()
    assert "pub const EXPERT_DODGING: usize = 236;" in rust


SPEC_TEXT = (ROOT / "train" / "shm_layout.toml").read_text()


@pytest.mark.parametrize(
    "old, new, message",
    [
        (
            'name = "cmd"\noffset = 68',
            'name = "cmd"\noffset = 64',
            r"record.cmd: offset 64 overlaps seq_done",
        ),
        (
            'name = "reward"\noffset = 96',
            'name = "reward"\noffset = 100',
            r"record.reward: offset 100 is not 8-aligned for f64",
        ),
        (
            'name = "expert_dodging"\noffset = 236',
            'name = "expert_dodging"\noffset = 256',
            r"record.expert_dodging: bytes 256..260 pass the end \(256\)",
        ),
        ('"errors",             #', "#", r"header.offsets: u64 with count = 11"),
        ('type = "f64"', 'type = "f16"', r"type 'f16' is not one of"),
    ],
)
def test_a_bad_layout_spec_is_refused_naming_the_field(old, new, message):
    gen = _generator()
    assert old in SPEC_TEXT
    with pytest.raises(gen.SpecError, match=message):
        gen.load(SPEC_TEXT.replace(old, new, 1))
