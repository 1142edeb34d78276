"""control.command_frame = "heading": the action and the privileged rows in the
drone's yaw frame, the same flight as the world frame."""

import math

import pytest

from visdyn_bridge.sim import Expert, SimConfig, World, with_overrides
from visdyn_bridge.sim.world import TOKEN_WIDTH


def config(frame: str) -> SimConfig:
    return with_overrides(SimConfig(), {"camera.enabled": False, "control.command_frame": frame})


def rotate(x: float, y: float, yaw: float) -> tuple[float, float]:
    c, s = math.cos(yaw), math.sin(yaw)
    return (c * x - s * y, s * x + c * y)


def test_the_expert_flies_the_same_course_in_either_frame_and_the_rows_rotate():
    flights = {}
    for frame in ("world", "heading"):
        cfg = config(frame)
        world, expert = World(cfg), Expert(cfg)
        try:
            obs = world.reset(7)
            log = []
            for _ in range(150):
                truth = world.truth()
                action = expert.act(truth)
                log.append((truth.drone_yaw, obs.privileged.copy(), action.copy(), world.pos))
                res = world.step(action)
                obs = res.observation
                if res.terminated or res.truncated:
                    break
            flights[frame] = (log, world.stats.gates_passed)
        finally:
            world.close()
    (wlog, wgates), (hlog, hgates) = flights["world"], flights["heading"]
    assert len(wlog) == len(hlog) and wgates == hgates and wgates >= 1
    yaws = [y for y, *_ in wlog]
    assert max(yaws) - min(yaws) > 0.5, "the course turns: the frames differ"
    for (yaw, wrows, wact, wpos), (hyaw, hrows, hact, hpos) in zip(wlog, hlog, strict=True):
        assert hpos == pytest.approx(wpos, abs=1e-4)
        assert hyaw == pytest.approx(yaw, abs=1e-5)
        # the heading-frame action, rotated by the yaw, is the world-frame one
        assert rotate(hact[0], hact[1], yaw) == pytest.approx(tuple(wact[:2]), abs=1e-4)
        assert hact[2] == pytest.approx(wact[2], abs=1e-5)
        w = wrows.reshape(-1, TOKEN_WIDTH)
        h = hrows.reshape(-1, TOKEN_WIDTH)
        for wr, hr in zip(w, h, strict=True):
            for a, b in ((0, 1), (3, 4)):
                assert rotate(hr[a], hr[b], yaw) == pytest.approx((wr[a], wr[b]), abs=1e-3)
            assert hr[[2, 5, 6]] == pytest.approx(wr[[2, 5, 6]], abs=1e-3)
        # gate yaw relative to the heading
        gw, gh = math.atan2(w[-1, 8], w[-1, 7]), math.atan2(h[-1, 8], h[-1, 7])
        d = (gw - yaw - gh + math.pi) % (2 * math.pi) - math.pi
        assert abs(d) < 1e-3


def test_heading_is_in_front_when_the_camera_faces_the_gate():
    cfg = config("heading")
    world = World(cfg)
    try:
        obs = world.reset(3)
        gate = obs.privileged.reshape(-1, TOKEN_WIDTH)[-1]
        # the start faces gate 0: it is straight ahead (+x), not to the side
        assert gate[0] > 1.0 and abs(gate[1]) < 0.05 * gate[0]
    finally:
        world.close()


def test_an_unknown_frame_is_refused_by_name():
    with pytest.raises(ValueError, match="control.command_frame"):
        with_overrides(SimConfig(), {"control.command_frame": "body"})


def test_world_is_the_default():
    assert SimConfig().control.command_frame == "world"
