"""The onboard camera: size, square pixels, fresh frames, the mount, EGL."""

import math
import warnings

import numpy as np
import pytest

from visdyn_bridge.sim import SimConfig, World, with_overrides


def test_the_projection_uses_aspect_width_over_height_for_square_pixels():
    w = World(with_overrides(SimConfig(), {"camera.width": 96, "camera.height": 48}))
    try:
        proj = w.camera.projection  # column-major 4x4
        # P[0][0] / P[1][1] = 1 / aspect = h / w
        assert proj[0] / proj[5] == pytest.approx(48 / 96)
        assert w.reset(0).image.shape == (48, 96, 3)
    finally:
        w.close()


def test_every_step_brings_a_fresh_frame_and_faster_cameras_add_frames_within_the_step():
    cfg = with_overrides(SimConfig(), {"camera.rate_hz": 60, "projectiles.enabled": False})
    w = World(cfg)
    try:
        prev = w.reset(0).image
        for _ in range(10):
            r = w.step((2.0, 0.0, 0.0))
            assert len(r.extra_frames) == 1
            t_mid, mid = r.extra_frames[0]
            assert t_mid == pytest.approx(w.time_s - 1 / 60)
            assert not np.array_equal(r.observation.image, prev)  # the drone moved: new frame
            prev = r.observation.image
    finally:
        w.close()


def test_the_camera_looks_along_the_body_x_axis_towards_the_first_gate():
    w = World(with_overrides(SimConfig(), {"projectiles.enabled": False}))
    try:
        img = w.reset(0).image.astype(int)
        orange = (img[..., 0] > img[..., 1] + 40) & (img[..., 0] > img[..., 2] + 80)
        ys, xs = np.nonzero(orange)
        assert len(xs) > 10
        # the drone faces the gate: its frame is around the image centre
        assert abs(xs.mean() - 32) < 8
        g = w.gates[0]
        up = math.atan2(g.centre[2] - w.pos[2] - 0.0397, math.dist(g.centre[:2], w.pos[:2]))
        expected_row = 32 - math.tan(up) / math.tan(math.radians(30)) * 32
        assert abs(ys.mean() - expected_row) < 6
    finally:
        w.close()


def test_the_egl_option_renders_or_falls_back_to_tinyrenderer_with_a_warning():
    cfg = with_overrides(SimConfig(), {"camera.renderer": "egl", "projectiles.enabled": False})
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        w = World(cfg)
    try:
        if not w.camera.using_egl:
            assert any("TinyRenderer" in str(c.message) for c in caught)
        img = w.reset(0).image
        assert img.shape == (64, 64, 3) and img.std() > 10
    finally:
        w.close()
