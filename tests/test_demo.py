"""The first README command: `make demo` (scripts/demo.sh) end to end, into a
folder of the test's own (VISDYN_DEMO_OUT). It flies the seeded course with
the shipped vision-only agent through the whole graph and must leave a
scoreboard, a readable bag with the graph's topics and an animated GIF; the
episode must be a whole one of the full task."""

from __future__ import annotations

import json
import os
import subprocess

from conftest import ROOT
from PIL import Image

from visdyn_bridge.sim.world import OUTCOMES


def test_demo_flies_records_and_renders(tmp_path, domain_id, rust_bin):
    out = tmp_path / "demo"
    env = dict(
        os.environ,
        VISDYN_DEMO_OUT=str(out),
        VISDYN_DEMO_SEED="3",
        ROS_DOMAIN_ID=str(domain_id),
    )
    env.pop("VISDYN_DEMO_POLICY", None)
    env.pop("VISDYN_DEMO_TASK", None)
    res = subprocess.run(
        ["scripts/demo.sh"], cwd=ROOT, env=env, capture_output=True, text=True, timeout=600
    )
    assert res.returncode == 0, res.stdout[-3000:] + res.stderr[-3000:]
    assert "the shipped vision-only agent of the full task" in res.stdout
    board = json.loads((out / "scoreboard.json").read_text())
    assert len(board) == 1
    ep = board[0]
    assert ep["seed"] == 3 and ep["mode"] == "lockstep" and ep["lockstep_timeouts"] == 0
    # a whole episode of the full task (README: on this machine seed 3 passes four gates,
    # then a hit; flights are bit-exact per machine, not across CPUs, so that is not pinned)
    assert ep["gate_count"] == 5 and 0 <= ep["gates_passed"] <= 5
    assert ep["outcome"] in OUTCOMES, ep["outcome"]
    assert (ep["outcome"] == "success") == (ep["gates_passed"] == 5)
    assert (ep["outcome"] == "hit") <= (ep["hits"] >= 1)
    assert len(ep["trajectory"]) >= ep["steps"]

    info = subprocess.run(
        [str(rust_bin("bag_info")), str(out / "bag")], capture_output=True, text=True, check=True
    )
    summary = json.loads(info.stdout.strip().splitlines()[-1])
    assert summary["complete"] and summary["undecodable"] == 0 and summary["unknown_type"] == 0
    topics = summary["topics"]
    # one frame, one estimate of the dynamics module and one command per control step
    for t in ("/camera/image_raw", "/visdyn/dynamics", "/cmd_vel"):
        assert topics.get(t, 0) == ep["steps"], f"{t}: {topics}"
    assert topics.get("/visdyn/episode", 0) >= 2 and topics.get("/visdyn/projectiles", 0) > 0

    with Image.open(out / "flight.gif") as gif:
        assert gif.is_animated and gif.n_frames > 10
        assert gif.size[0] > gif.size[1] > 0  # onboard view beside the top-down plot

    # the flight as a Foxglove scene file, and where to watch it
    from mcap.reader import make_reader

    with (out / "scene.mcap").open("rb") as fh:
        scene = [m for _s, ch, m in make_reader(fh).iter_messages() if ch.topic == "/view/scene"]
    assert len(scene) >= ep["steps"]
    assert "scene.mcap" in res.stdout and "ws://127.0.0.1:8765" in res.stdout
