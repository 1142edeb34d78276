"""recorder_node and player_node on real DDS (a test domain of their own,
loopback): record -> play -> record gives the same messages; a recorder
killed with SIGKILL leaves a bag that still opens and yields every complete
chunk; truncated and corrupted bags give a clear error, never a panic or a
hang; a full disk (file size limit) is reported by the recorder, not ignored.

What a round trip can and cannot preserve: the message bytes, their order
per topic, the header stamps inside them and the order of a step's truth
before its image are compared exactly. Log times are receive times (rosbag2
semantics), so a re-recording has new ones; at rate 2 their spacing must
follow the original's within a tolerance. `/clock` is not compared: the
player publishes its own /clock from the bag time (as `ros2 bag play
--clock` does) instead of replaying the recorded one."""

from __future__ import annotations

import json
import os
import random
import resource
import signal
import subprocess
import time
from pathlib import Path

import pytest
from conftest import NodeProcess

ROOT = Path(__file__).resolve().parents[1]
BAG = ROOT / "bags" / "fake_seed3"


def messages(bag: Path) -> list[tuple[str, int, bytes]]:
    """(topic, log time, bytes) in file order, with PyPI mcap (an outside reader)."""
    from mcap.reader import make_reader

    out = []
    for f in sorted(bag.glob("*.mcap")):
        with f.open("rb") as fh:
            for _s, ch, m in make_reader(fh).iter_messages(log_time_order=True):
                out.append((ch.topic, m.log_time, bytes(m.data)))
    return out


def recorder(rust_bin, env, out: Path, *params: str, **popen) -> subprocess.Popen:
    args = [str(rust_bin("recorder_node")), "--ros-args", "-p", f"output:={out}"]
    for p in params:
        args += ["-p", p]
    return subprocess.Popen(
        args, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, **popen
    )


def play(rust_bin, env, *params: str, timeout=60) -> dict:
    args = [str(rust_bin("player_node")), "--ros-args", "-p", f"bag:={BAG}"]
    for p in params:
        args += ["-p", p]
    res = subprocess.run(args, env=env, capture_output=True, text=True, timeout=timeout)
    assert res.returncode == 0, res.stderr[-2000:]
    return json.loads(res.stdout.strip().splitlines()[-1])


@pytest.fixture
def env(domain_id):
    return dict(os.environ, ROS_DOMAIN_ID=str(domain_id))


def test_record_play_record_gives_the_same_messages_in_the_same_order(rust_bin, env, tmp_path):
    out = tmp_path / "again"
    rec = recorder(rust_bin, env, out)
    time.sleep(1.5)  # discovery before the first message
    report = play(rust_bin, env, "rate:=2.0", "delay:=1.0")
    rec.send_signal(signal.SIGINT)
    stdout, stderr = rec.communicate(timeout=20)
    assert rec.returncode == 0, stderr[-2000:]
    summary = json.loads(stdout.strip().splitlines()[-1])
    assert summary["dropped"] == 0

    original = [m for m in messages(BAG) if m[0] != "/clock"]
    again = [m for m in messages(out) if m[0] != "/clock"]
    assert report["published"] == len(original)
    best_effort = {"/camera/image_raw", "/camera/camera_info"}
    for topic in {m[0] for m in original}:
        sent = [d for t, _, d in original if t == topic]
        got = [d for t, _, d in again if t == topic]
        if topic in best_effort and summary["lost_in_transport"] > 0:
            # Best effort may lose a sample under load (counted by the
            # recorder); what arrives is the original, in order.
            it = iter(sent)
            assert all(any(g == s for s in it) for g in got), topic
            assert len(got) >= 0.97 * len(sent), (topic, len(got), len(sent))
        else:
            assert got == sent, f"{topic}: same bytes in the same order"
    # Across topics: each frame's truth still comes before the frame.
    order = [(t, d[4:12]) for t, _, d in again if t in ("/visdyn/projectiles", "/camera/image_raw")]
    seen = set()
    for topic, stamp in order:
        if topic == "/visdyn/projectiles":
            seen.add(stamp)
        else:
            assert stamp in seen, "truth of a frame before the frame"
    # /clock was published from the bag time.
    clocks = [d for t, _, d in messages(out) if t == "/clock"]
    assert len(clocks) > 100
    # Timing: the re-recorded spacing of the frames is the original's / 2.
    t0 = [lt for t, lt, _ in original if t == "/camera/image_raw"]
    t1 = [lt for t, lt, _ in again if t == "/camera/image_raw"]
    if len(t0) != len(t1):
        return  # a lost frame shifts the pairing; the timing is checked without loss
    errs = sorted(abs((b - t1[0]) - (a - t0[0]) / 2) * 1e-9 for a, b in zip(t0, t1, strict=True))
    assert errs[int(0.95 * len(errs))] < 0.02, f"p95 timing error {errs[int(0.95 * len(errs))]} s"


def bag_info(rust_bin, path: Path, timeout=20) -> subprocess.CompletedProcess:
    return subprocess.run(
        [str(rust_bin("bag_info")), str(path)], capture_output=True, text=True, timeout=timeout
    )


def test_a_recorder_killed_mid_recording_leaves_a_readable_bag(rust_bin, env, tmp_path):
    out = tmp_path / "killed"
    rec = recorder(rust_bin, env, out, "chunk_size_bytes:=65536", "compression:=lz4")
    time.sleep(1.5)
    player = NodeProcess(
        [str(rust_bin("player_node")), "--ros-args", "-p", f"bag:={BAG}", "-p", "loop:=true"],
        env,
    )
    time.sleep(4.0)
    rec.send_signal(signal.SIGKILL)
    rec.wait(timeout=10)
    player.stop()
    assert not (out / "metadata.yaml").exists()
    res = bag_info(rust_bin, out)
    assert res.returncode == 0, res.stderr
    info = json.loads(res.stdout)
    assert info["messages"] > 200, info
    assert info["undecodable"] == 0 and info["out_of_order"] == 0
    assert info["topics"]["/camera/image_raw"] > 50
    (end,) = [f["end"] for f in info["files"]]
    assert isinstance(end, dict) and "truncated_at" in end, end


def test_truncated_and_corrupted_bags_give_a_clear_error_never_a_panic_or_a_hang(
    rust_bin, tmp_path
):
    src = (BAG / "fake_seed3_0.mcap").read_bytes()
    rng = random.Random(5)
    outcomes = {"ok": 0, "error": 0}
    for case in range(24):
        data = bytearray(src)
        if case % 2 == 0:
            data = data[: rng.randrange(0, len(data))]
        else:
            for _ in range(rng.randrange(1, 6)):
                data[rng.randrange(len(data))] ^= rng.randrange(1, 256)
        path = tmp_path / f"case{case}.mcap"
        path.write_bytes(bytes(data))
        res = bag_info(rust_bin, path, timeout=20)  # a hang fails here
        assert res.returncode in (0, 1), f"case {case}: exit {res.returncode}\n{res.stderr}"
        assert "panicked" not in res.stderr, res.stderr
        if res.returncode == 1:
            assert "error" in res.stderr.lower() and "mcap" in res.stderr.lower(), res.stderr
            outcomes["error"] += 1
        else:
            info = json.loads(res.stdout)
            assert info["undecodable"] == 0
            outcomes["ok"] += 1
    assert outcomes["error"] > 0 and outcomes["ok"] > 0, outcomes


def test_a_full_disk_is_reported_by_the_recorder(rust_bin, env, tmp_path):
    out = tmp_path / "full"

    def limit_file_size():
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)  # writes fail with EFBIG instead
        resource.setrlimit(resource.RLIMIT_FSIZE, (200_000, 200_000))

    rec = recorder(
        rust_bin,
        env,
        out,
        "chunk_size_bytes:=32768",
        "compression:=none",
        preexec_fn=limit_file_size,
    )
    time.sleep(1.5)
    player = NodeProcess(
        [str(rust_bin("player_node")), "--ros-args", "-p", f"bag:={BAG}", "-p", "rate:=4.0"],
        env,
    )
    try:
        _, stderr = rec.communicate(timeout=20)
    finally:
        player.stop()
    assert rec.returncode == 1, stderr[-2000:]
    assert "File too large" in stderr, stderr[-2000:]
