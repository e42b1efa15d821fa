"""Renderers: the fast agent camera (64×64 egocentric RGB) and a third-person video camera.

On CPU Mesa, shadows, reflections and the skybox dominate the cost of a small frame; the
agent camera turns them off (SPEC §1). The walker's own invisible-group geoms are hidden
from the egocentric view, as dm_control does.
"""
from __future__ import annotations

import mujoco
import numpy as np



WALKER_INVISIBLE_GROUP = 1  # dm_control's CMU humanoid puts head geoms the camera sees through here


class Camera:
    """One offscreen renderer bound to one camera of a model."""

    def __init__(self, model: mujoco.MjModel, camera: int | str, width: int = 64, height: int = 64,
                 fast: bool = True, hide_groups: tuple[int, ...] = ()):
        self.model = model
        self.renderer = mujoco.Renderer(model, height=height, width=width)
        self.camera = camera
        self.option = mujoco.MjvOption()
        for g in hide_groups:
            self.option.geomgroup[g] = 0
        self.fast = fast

    def render(self, data: mujoco.MjData, out: np.ndarray | None = None) -> np.ndarray:
        """(height, width, 3) uint8 frame of the current state."""
        self.renderer.update_scene(data, camera=self.camera, scene_option=self.option)
        if self.fast:
            flags = self.renderer.scene.flags
            flags[mujoco.mjtRndFlag.mjRND_SHADOW] = 0
            flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = 0
            flags[mujoco.mjtRndFlag.mjRND_SKYBOX] = 0
        return self.renderer.render(out=out)

    def close(self) -> None:
        if self.renderer is not None:
            self.renderer.close()
            self.renderer = None

    def __del__(self):
        try:
            self.close()
        except Exception:  # interpreter shutdown: GL may already be gone
            pass


def egocentric_camera(model: mujoco.MjModel, camera_id: int, size: int = 64, fast: bool = True) -> Camera:
    """The agent's 64×64 view from `walker/egocentric` (fast path unless fast=False)."""
    return Camera(model, camera_id, size, size, fast=fast, hide_groups=(WALKER_INVISIBLE_GROUP,))


def tracking_camera(model: mujoco.MjModel, width: int = 320, height: int = 240) -> Camera:
    """Third-person camera for videos, with the default (pretty) scene options."""
    cam = mujoco.MjvCamera()
    cam.type = mujoco.mjtCamera.mjCAMERA_TRACKING
    cam.trackbodyid = 1
    cam.distance, cam.elevation, cam.azimuth = 4.0, -15.0, 135.0
    return Camera(model, cam, width, height, fast=False)
