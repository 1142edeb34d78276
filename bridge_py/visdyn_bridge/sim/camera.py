"""The onboard RGB camera.

A pinhole camera fixed to the body: the optical centre at ``mount_xyz_m`` in
the body frame (FLU; default 0.0397 m above the centre, as
gym-pybullet-drones), looking along body +x pitched up by
``mount_pitch_deg``, with the body's "up" as the image up, so the picture
rolls and pitches with the drone like a real onboard camera. The vertical
field of view is ``fov_deg`` and the aspect ratio width / height (square
pixels; gym-pybullet-drones passes 1.0 for a 64x48 image, a bug).

Rendering: pybullet's CPU TinyRenderer in DIRECT mode (always available), or
the EGL hardware renderer through ``eglRendererPlugin`` when
``renderer="egl"`` and a driver loads (otherwise a warning and TinyRenderer).
The segmentation mask is not computed (ER_NO_SEGMENTATION_MASK).
"""

from __future__ import annotations

import importlib.util
import math
import warnings
from dataclasses import dataclass

import numpy as np
import pybullet as p

from .config import CameraConfig


@dataclass(frozen=True)
class Lighting:
    """Concrete lighting of one episode (see conditions.py)."""

    direction: tuple[float, float, float] = (-0.35, -0.35, 0.87)
    color: tuple[float, float, float] = (1.0, 1.0, 1.0)
    ambient: float = 0.6
    diffuse: float = 0.35
    specular: float = 0.05
    shadows: bool = False


def _try_egl(client: int) -> bool:
    try:
        spec = importlib.util.find_spec("eglRenderer")
        if spec is None or spec.origin is None:
            return False
        plugin = p.loadPlugin(spec.origin, "_eglRendererPlugin", physicsClientId=client)
        return plugin >= 0
    except Exception:  # any failure means "no EGL here"
        return False


class OnboardCamera:
    def __init__(self, client: int, cfg: CameraConfig) -> None:
        self.client = client
        self.cfg = cfg
        self.width = cfg.width
        self.height = cfg.height
        self.projection = p.computeProjectionMatrixFOV(
            fov=cfg.fov_deg,
            aspect=cfg.width / cfg.height,
            nearVal=cfg.near_m,
            farVal=cfg.far_m,
            physicsClientId=client,
        )
        pitch = math.radians(cfg.mount_pitch_deg)
        self._fwd = (math.cos(pitch), 0.0, math.sin(pitch))
        self._up = (-math.sin(pitch), 0.0, math.cos(pitch))
        self._mount = tuple(float(v) for v in cfg.mount_xyz_m)
        self.renderer = p.ER_TINY_RENDERER
        self.using_egl = False
        if cfg.enabled and cfg.renderer == "egl":
            if _try_egl(client):
                self.renderer = p.ER_BULLET_HARDWARE_OPENGL
                self.using_egl = True
            else:
                warnings.warn(
                    "CameraConfig.renderer='egl': no EGL driver could be loaded; "
                    "using TinyRenderer",
                    RuntimeWarning,
                    stacklevel=2,
                )
        self.lighting = Lighting()
        self._gather: dict[tuple[int, int], np.ndarray] = {}

    def view_matrix(
        self, pos: tuple[float, float, float], world_from_body: tuple[float, ...]
    ) -> tuple[float, ...]:
        m = world_from_body
        mx, my, mz = self._mount
        eye = (
            pos[0] + m[0] * mx + m[1] * my + m[2] * mz,
            pos[1] + m[3] * mx + m[4] * my + m[5] * mz,
            pos[2] + m[6] * mx + m[7] * my + m[8] * mz,
        )
        f, u = self._fwd, self._up
        fwd = (
            m[0] * f[0] + m[2] * f[2],
            m[3] * f[0] + m[5] * f[2],
            m[6] * f[0] + m[8] * f[2],
        )
        up = (
            m[0] * u[0] + m[2] * u[2],
            m[3] * u[0] + m[5] * u[2],
            m[6] * u[0] + m[8] * u[2],
        )
        target = (eye[0] + fwd[0], eye[1] + fwd[1], eye[2] + fwd[2])
        return p.computeViewMatrix(eye, target, up, physicsClientId=self.client)

    def in_view(
        self,
        pos: tuple[float, float, float],
        world_from_body: tuple[float, ...],
        point: tuple[float, float, float],
    ) -> bool:
        """Whether ``point`` (world frame) projects inside the image, in front
        of the near plane, for the camera at the body pose (``pos``, the
        row-major body-to-world rotation): the same pose :meth:`view_matrix`
        renders from. A measurement (what the camera could see), never an
        input of a pilot."""
        m = world_from_body
        mx, my, mz = self._mount
        d = (
            point[0] - (pos[0] + m[0] * mx + m[1] * my + m[2] * mz),
            point[1] - (pos[1] + m[3] * mx + m[4] * my + m[5] * mz),
            point[2] - (pos[2] + m[6] * mx + m[7] * my + m[8] * mz),
        )
        # body coordinates (FLU), then the camera's (forward, left, up)
        b = (
            m[0] * d[0] + m[3] * d[1] + m[6] * d[2],
            m[1] * d[0] + m[4] * d[1] + m[7] * d[2],
            m[2] * d[0] + m[5] * d[1] + m[8] * d[2],
        )
        f, u = self._fwd, self._up
        fwd = f[0] * b[0] + f[2] * b[2]
        if fwd <= self.cfg.near_m:
            return False
        up = u[0] * b[0] + u[2] * b[2]
        tv = math.tan(math.radians(self.cfg.fov_deg) / 2.0)
        th = tv * self.width / self.height
        return abs(b[1]) <= th * fwd and abs(up) <= tv * fwd

    def render(
        self,
        pos: tuple[float, float, float],
        world_from_body: tuple[float, ...],
        out: np.ndarray | None = None,
    ) -> np.ndarray:
        """An (H, W, 3) uint8 frame from the drone pose (written into ``out``)."""
        return self.render_view(self.view_matrix(pos, world_from_body), out=out)

    def render_view(
        self,
        view: tuple[float, ...],
        out: np.ndarray | None = None,
        width: int | None = None,
        height: int | None = None,
        projection: tuple[float, ...] | None = None,
    ) -> np.ndarray:
        lt = self.lighting
        w = width or self.width
        h = height or self.height
        img = p.getCameraImage(
            w,
            h,
            viewMatrix=view,
            projectionMatrix=projection or self.projection,
            lightDirection=lt.direction,
            lightColor=lt.color,
            lightAmbientCoeff=lt.ambient,
            lightDiffuseCoeff=lt.diffuse,
            lightSpecularCoeff=lt.specular,
            shadow=1 if lt.shadows else 0,
            renderer=self.renderer,
            flags=p.ER_NO_SEGMENTATION_MASK,
            physicsClientId=self.client,
        )[2]
        flat = np.asarray(img, dtype=np.uint8).reshape(-1)
        # dropping alpha with a cached gather is ~3x faster than a strided copy
        rgb = flat[self._rgb_index(w, h)].reshape(h, w, 3)
        if out is None:
            return rgb
        np.copyto(out, rgb)
        return out

    def _rgb_index(self, w: int, h: int) -> np.ndarray:
        key = (w, h)
        idx = self._gather.get(key)
        if idx is None:
            idx = np.arange(w * h * 4, dtype=np.intp).reshape(-1, 4)[:, :3].reshape(-1)
            self._gather[key] = idx
        return idx
