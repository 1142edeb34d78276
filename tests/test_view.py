"""The live view (view_node, bag_view) read by an independent Foxglove
WebSocket client (visdyn_bridge.foxglove_client: websockets + the advertised
schemas, protobuf / ros2msg / json), against the bag of the same flight read
by PyPI mcap: poses, gates, projectiles, images and the score say what the
bag says. A slow viewer and one that vanishes mid-stream leave the lockstep
flight bit-identical to one without a view; a port in use, a non-loopback
bind and a client sending garbage give clear messages and the graph flies
on."""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

from visdyn_bridge.foxglove_client import FoxgloveClient

ROOT = Path(__file__).resolve().parents[1]
LAUNCH = ROOT / "ros_ws/src/visdyn_bringup/launch/visdyn_sim.launch.yaml"
LAYOUT = ROOT / "ros_ws/src/visdyn_bringup/foxglove/visdyn.layout.json"
VIEW_TOPICS = ["/view/scene", "/view/tf", "/view/camera", "/view/score", "/view/events"]


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def launch(domain_id, tmp_path, *args) -> subprocess.Popen:
    env = dict(os.environ, ROS_DOMAIN_ID=str(domain_id))
    return subprocess.Popen(
        [sys.executable, "-m", "visdyn_bridge.launch", str(LAUNCH), *args,
         "--log-dir", str(tmp_path / "logs")],
        env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
    )  # fmt: skip


def finish(p: subprocess.Popen, timeout: float = 120) -> str:
    """The launch's output once it ended by itself: exit code 0, the view
    node stopped cleanly."""
    out, _ = p.communicate(timeout=timeout)
    assert p.returncode == 0, out[-3000:]
    assert "/view_node stopped (code 0)" in out, out[-3000:]
    return out


def connect(port: int, deadline_s: float = 30.0, **kw) -> FoxgloveClient:
    """The first client that gets through (the node may still be starting)."""
    deadline = time.monotonic() + deadline_s
    while True:
        try:
            return FoxgloveClient(f"ws://127.0.0.1:{port}", open_timeout_s=5, **kw).connect()
        except OSError:
            if time.monotonic() > deadline:
                raise
            time.sleep(0.05)


def bag_messages(bag: Path) -> dict[str, list]:
    """Topic -> [(header stamp ns or None, decoded, raw bytes)] with PyPI mcap."""
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    out: dict[str, list] = {}
    for f in sorted(bag.glob("*.mcap")):
        with f.open("rb") as fh:
            reader = make_reader(fh, decoder_factories=[DecoderFactory()])
            for _s, ch, m, value in reader.iter_decoded_messages(log_time_order=True):
                h = getattr(value, "header", None)
                t = h.stamp.sec * 1_000_000_000 + h.stamp.nanosec if h is not None else None
                out.setdefault(ch.topic, []).append((t, value, bytes(m.data)))
    return out


def ts_ns(ts) -> int:
    return ts.seconds * 1_000_000_000 + ts.nanos


def collect(client: FoxgloveClient, topics: list[str], until, slow_s: float = 0.0) -> list:
    client.subscribe(topics)
    got = []
    for m in client.messages(timeout_s=180, idle_s=5.0):
        got.append(m)
        if slow_s:
            time.sleep(slow_s)
        if until():
            break
    return got


def test_a_viewer_of_a_flying_graph_sees_what_its_bag_holds(rust_bin, domain_id, tmp_path):
    rust_bin("view_node")
    port, bag, board = free_port(), tmp_path / "bag", tmp_path / "board.json"
    p = launch(domain_id, tmp_path, "seed:=3", "record:=true", f"bag:={bag}", "view:=true",
               f"view_port:={port}", f"scoreboard_path:={board}")  # fmt: skip
    try:
        client = connect(port)
        topics = [*VIEW_TOPICS, "/odom", "/camera/image_raw", "/visdyn/projectiles"]
        got = collect(client, topics, until=lambda: p.poll() is not None)
        client.close()
        out = finish(p)
    finally:
        p.kill()
    assert f"view_node: serving on ws://127.0.0.1:{port}" in out, out[-3000:]
    truth = bag_messages(bag)
    by = {}
    for m in got:
        by.setdefault(m.topic, []).append(m)
    odom = {t: v for t, v, _ in truth["/odom"]}
    # the client connects while the bridge waits for its peers: it sees (almost) all
    assert len(by["/view/tf"]) >= 0.8 * len(odom), (len(by["/view/tf"]), len(odom))

    for m in by["/view/tf"]:  # base_link follows /odom, at the stamp of the pose
        tf = {(t.parent_frame_id, t.child_frame_id): t for t in m.value.transforms}
        assert set(tf) == {("map", "world"), ("map", "odom"), ("odom", "base_link")}
        base = tf[("odom", "base_link")]
        o = odom[ts_ns(base.timestamp)].pose.pose
        assert (base.translation.x, base.translation.y, base.translation.z) == (
            o.position.x, o.position.y, o.position.z)  # fmt: skip
        assert (base.rotation.x, base.rotation.y, base.rotation.z, base.rotation.w) == (
            pytest.approx((o.orientation.x, o.orientation.y, o.orientation.z, o.orientation.w),
                          abs=1e-12))  # fmt: skip

    images = {t: raw for t, _v, raw in truth["/camera/image_raw"]}
    bag_images = {t: v for t, v, _ in truth["/camera/image_raw"]}
    assert len(by["/view/camera"]) >= 0.8 * len(images)
    for m in by["/view/camera"]:  # foxglove.RawImage: the pixels of the bag's frame
        img = m.value
        ref = bag_images[ts_ns(img.timestamp)]
        assert (img.width, img.height, img.encoding, img.step) == (
            ref.width, ref.height, ref.encoding, ref.step)  # fmt: skip
        assert img.data == bytes(ref.data)
    for m in by["/camera/image_raw"]:  # the forwarded ROS topic: the very bytes
        t = m.value.header.stamp.sec * 1_000_000_000 + m.value.header.stamp.nanosec
        assert m.data == images[t]

    gates = {}
    for t, v, _ in truth["/visdyn/target_gate"]:
        gates[(t, v.gate_index)] = v
    projectiles = {t: v for t, v, _ in truth["/visdyn/projectiles"]}
    seen_projectiles = 0
    for m in by["/view/scene"]:
        ents = {e.id: e for e in m.value.entities}
        assert len(m.value.deletions) == 1  # each update replaces the whole scene
        for eid, e in ents.items():
            if eid.startswith("gate/"):
                idx = int(eid.split("/")[1])
                g = gates[(ts_ns(e.timestamp), idx)].pose.position
                # the four bars are symmetric about the gate's centre
                cx = sum(c.pose.position.x for c in e.cubes) / 4
                cy = sum(c.pose.position.y for c in e.cubes) / 4
                cz = sum(c.pose.position.z for c in e.cubes) / 4
                assert (cx, cy, cz) == pytest.approx((g.x, g.y, g.z), abs=1e-9)
        pe = ents["projectiles/truth"]
        t = ts_ns(pe.timestamp)
        if t in projectiles:
            want = sorted((q.position.x, q.position.y, q.position.z, 2 * q.radius)
                          for q in projectiles[t].projectiles)  # fmt: skip
            have = sorted((s.pose.position.x, s.pose.position.y, s.pose.position.z, s.size.x)
                          for s in pe.spheres)  # fmt: skip
            assert have == want
            seen_projectiles += len(have)
    assert seen_projectiles > 0, "the flight had projectiles in view"
    last_event = truth["/visdyn/episode"][-1][1]
    score = by["/view/score"][-1].value
    assert (score["gates_passed"], score["hits"], score["episode_seed"]) == (
        last_event.gates_passed, last_event.hits, last_event.episode_seed)  # fmt: skip
    assert json.loads(board.read_text())[0]["gates_passed"] == score["gates_passed"]
    assert any("done" in m.value.message for m in by["/view/events"])


def flight(domain_id, tmp_path, name, *extra) -> tuple[Path, subprocess.Popen]:
    bag = tmp_path / name
    p = launch(domain_id, tmp_path, "seed:=11", "record:=true", f"bag:={bag}", *extra)
    return bag, p


def test_a_slow_and_a_vanishing_viewer_leave_the_lockstep_flight_bit_identical(
    rust_bin, domain_id, tmp_path
):
    rust_bin("view_node")
    bag_a, p = flight(domain_id, tmp_path, "without")
    out_a, _ = p.communicate(timeout=300)
    assert p.returncode == 0, out_a[-3000:]

    port = free_port()
    bag_b, p = flight(domain_id, tmp_path, "with", "view:=true", f"view_port:={port}")
    try:
        # a small socket buffer: the server's per-viewer queue fills at once
        slow, gone = connect(port, recv_buffer_bytes=4096), connect(port)
        gone.subscribe(VIEW_TOPICS + ["/odom"])
        for _ in gone.messages(timeout_s=30):
            break  # one message, then the socket goes without a close frame
        gone.ws.socket.close()
        # a viewer that takes 100 ms per message, far slower than the lockstep graph
        collect(slow, VIEW_TOPICS, until=lambda: p.poll() is not None, slow_s=0.1)
        slow.close()
        finish(p, timeout=300)
    finally:
        p.kill()
    # the server says it drops for the slow viewer
    log = (tmp_path / "logs" / "view_node.log").read_text()
    assert "outbox for client" in log and "full" in log, log[-3000:]
    a, b = bag_messages(bag_a), bag_messages(bag_b)
    for topic in ("/cmd_vel", "/odom", "/visdyn/episode", "/visdyn/projectiles"):
        assert [raw for _t, _v, raw in a[topic]] == [raw for _t, _v, raw in b[topic]], topic


def test_a_port_in_use_is_reported_and_the_graph_flies(rust_bin, domain_id, tmp_path):
    rust_bin("view_node")
    with socket.socket() as held:
        held.bind(("127.0.0.1", 0))
        held.listen()
        port = held.getsockname()[1]
        board = tmp_path / "board.json"
        p = launch(domain_id, tmp_path, "fake_world:=true", "seed:=3", "view:=true",
                   f"view_port:={port}", f"scoreboard_path:={board}")  # fmt: skip
        out, _ = p.communicate(timeout=120)
    assert p.returncode == 0, out[-3000:]
    assert f"view_node: cannot listen on 127.0.0.1:{port}" in out, out[-3000:]
    assert "the graph is not affected" in out
    assert json.loads(board.read_text())[0]["outcome"] == "success"


@pytest.mark.parametrize("host", ["0.0.0.0", "192.0.2.7"])
def test_a_non_loopback_bind_needs_the_explicit_option(rust_bin, domain_id, host):
    env = dict(os.environ, ROS_DOMAIN_ID=str(domain_id))
    res = subprocess.run(
        [str(rust_bin("view_node")), "--ros-args", "-p", f"host:={host}"],
        env=env, capture_output=True, text=True, timeout=60,
    )  # fmt: skip
    assert res.returncode == 2, res.stderr
    assert f"host {host!r}".replace("'", '"') in res.stderr, res.stderr
    assert "allow_remote:=true" in res.stderr
    res = subprocess.run(
        [str(rust_bin("bag_view")), str(ROOT / "bags/fake_seed3"), "--host", host],
        capture_output=True, text=True, timeout=60,
    )  # fmt: skip
    assert res.returncode == 2 and "allow_remote" in res.stderr, res.stderr


def test_a_client_sending_garbage_gets_an_error_and_the_graph_flies_on(
    rust_bin, domain_id, tmp_path
):
    rust_bin("view_node")
    port, board = free_port(), tmp_path / "board.json"
    p = launch(domain_id, tmp_path, "fake_world:=true", "mode:=realtime", "seed:=3",
               "time_limit_s:=6.0", "view:=true", f"view_port:={port}",
               f"scoreboard_path:={board}")  # fmt: skip
    try:
        bad = connect(port)
        for junk in ("not json", '{"op": "subscribe", "subscriptions": "x"}', '{"op": "nope"}'):
            bad.ws.send(junk)
        bad.ws.send(b"\xff\x00\x01garbage")
        deadline = time.monotonic() + 10
        while len(bad.statuses) < 2 and time.monotonic() < deadline:
            for _ in bad.messages(timeout_s=0.5):
                pass
        assert any(s["level"] == 2 for s in bad.statuses), bad.statuses  # error level
        # the server still serves: a new viewer gets the scene
        good = connect(port)
        good.subscribe(["/view/scene"])
        first = next(iter(good.messages(timeout_s=15)))
        assert first.topic == "/view/scene" and first.value.entities
        good.close()
        bad.close()
        finish(p)
    finally:
        p.kill()
    assert "Invalid message" in (tmp_path / "logs" / "view_node.log").read_text()
    assert json.loads(board.read_text())[0]["outcome"]


def test_bag_view_serves_a_bag_and_writes_a_scene_file(rust_bin, tmp_path):
    bag = ROOT / "bags/pybullet_seed3"
    port = free_port()
    p = subprocess.Popen(
        [str(rust_bin("bag_view")), str(bag), "--port", str(port), "--then", "exit", "--rate", "8"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    got = []
    try:
        client = connect(port)
        client.subscribe([*VIEW_TOPICS, "/odom"])
        got = list(client.messages(timeout_s=60, idle_s=5))
        out, err = p.communicate(timeout=60)
    finally:
        if p.poll() is None:
            p.kill()
    assert p.returncode == 0, err
    truth = bag_messages(bag)
    n_tf = sum(m.topic == "/view/tf" for m in got)
    assert n_tf == len(truth["/odom"]), "bag_view waits for its viewer: nothing is missed"
    assert json.loads(out.strip().splitlines()[-1])["view"]["undecodable"] == 0

    # the same channels as an MCAP file the Foxglove app opens
    scene = tmp_path / "scene.mcap"
    res = subprocess.run([str(rust_bin("bag_view")), str(bag), "--scene-out", str(scene)],
                         capture_output=True, text=True, timeout=60)  # fmt: skip
    assert res.returncode == 0, res.stderr
    from mcap.reader import make_reader

    with scene.open("rb") as fh:
        kinds = {(ch.topic, s.name) for s, ch, _m in make_reader(fh).iter_messages()}
    assert {
        ("/view/scene", "foxglove.SceneUpdate"),
        ("/view/tf", "foxglove.FrameTransforms"),
        ("/view/camera", "foxglove.RawImage"),
        ("/odom", "nav_msgs/msg/Odometry"),
    } <= kinds

    # a truncated bag: shown up to the break, which is reported
    cut = tmp_path / "cut"
    cut.mkdir()
    src = sorted(bag.glob("*.mcap"))[0]
    data = src.read_bytes()
    (cut / src.name).write_bytes(data[: len(data) * 4 // 5])
    res = subprocess.run(
        [str(rust_bin("bag_view")), str(cut), "--scene-out", str(tmp_path / "c.mcap")],
        capture_output=True, text=True, timeout=60,
    )  # fmt: skip
    assert res.returncode == 0, res.stderr
    assert "the bag breaks after" in res.stderr, res.stderr
    summary = json.loads(res.stdout.strip().splitlines()[-1])
    assert summary["truncated"] and summary["view"]["undecodable"] == 0


@pytest.mark.parametrize("launch_file", ["visdyn_sim.launch.yaml", "visdyn_teleop.launch.yaml"])
def test_view_true_adds_the_view_node_to_either_launch(launch_file):
    from visdyn_bridge.launch import command, parse_launch

    path = LAUNCH.parent / launch_file
    assert "view_node" not in [n.name for n in parse_launch(path, {})]
    nodes = {n.name: n for n in parse_launch(path, {"view": "true", "view_port": "9001"})}
    cmd = command(nodes["view_node"])
    assert cmd[0].endswith("/view_node") and "port:=9001" in cmd and "use_sim_time:=true" in cmd


def test_the_shipped_layout_names_only_served_channels():
    """The layout's panels read channels the view serves (its topics or
    forwarded ROS topics), so it opens with data, not empty panels."""
    layout = json.loads(LAYOUT.read_text())
    from visdyn_bridge import topics as T

    served = set(VIEW_TOPICS) | {t.name for t in T.ALL}
    used = set()
    for cfg in layout["configById"].values():
        used |= set(cfg.get("topics", {}))
        if "imageMode" in cfg:
            used.add(cfg["imageMode"]["imageTopic"])
        for path in cfg.get("paths", []):
            used.add("/" + path["value"].lstrip("/").split(".")[0])
        if "topicToRender" in cfg:
            used.add(cfg["topicToRender"])
    assert used and used <= served, used - served

    def panels(node):
        return [node] if isinstance(node, str) else panels(node["first"]) + panels(node["second"])

    assert sorted(panels(layout["layout"])) == sorted(layout["configById"])
