"""Renderers: the fast agent camera (64×64 egocentric RGB) and a third-person video camera.

On CPU Mesa, shadows, reflections and the skybox dominate the cost of a small frame; the
agent camera turns them off (SPEC §1). The walker's own invisible-group geoms are hidden
from the egocentric view, as dm_control does.
"""
from __future__ import annotations

import contextlib

import mujoco
import numpy as np



WALKER_INVISIBLE_GROUP = 1  # dm_control's CMU humanoid puts head geoms the camera sees through here


# The agent camera's GL context is built with no multisampling and coarser tessellation of
# the built-in capsules/spheres: at 64×64 the frames look the same (see the README), and on
# llvmpipe MSAA and fine meshes cost ~4× the frame time.
FAST_QUALITY = {"offsamples": 0, "numslices": 12, "numstacks": 8}


@contextlib.contextmanager
def _visual_quality(model: mujoco.MjModel, **values):
    """Temporarily change model.vis.quality (read when a GL context is built)."""
    q = model.vis.quality
    old = {k: getattr(q, k) for k in values}
    try:
        for k, v in values.items():
            setattr(q, k, v)
        yield
    finally:
        for k, v in old.items():
            setattr(q, k, v)


class Camera:
    """One offscreen renderer bound to one camera of a model."""

    def __init__(self, model: mujoco.MjModel, camera: int | str, width: int = 64, height: int = 64,
                 fast: bool = True, hide_groups: tuple[int, ...] = (), quality: dict | None = None):
        self.model = model
        if quality is None:
            quality = FAST_QUALITY if fast else {}
        with _visual_quality(model, **quality):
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
            # mujoco's Renderer frees its GL objects in whatever context is current, which
            # breaks another live renderer; make ours current first.
            gl = getattr(self.renderer, "_gl_context", None)
            if gl is not None:
                gl.make_current()
            self.renderer.close()
            self.renderer = None

    def __del__(self):
        try:
            self.close()
        except Exception:  # interpreter shutdown: GL may already be gone
            pass


def egocentric_camera(model: mujoco.MjModel, camera_id: int, size: int = 64, fast: bool = True,
                      quality: dict | None = None) -> Camera:
    """The agent's 64×64 view from `walker/egocentric` (fast path unless fast=False)."""
    return Camera(model, camera_id, size, size, fast=fast, hide_groups=(WALKER_INVISIBLE_GROUP,),
                  quality=quality)


def tracking_camera(model: mujoco.MjModel, width: int = 320, height: int = 240) -> Camera:
    """Third-person camera for videos, with the default (pretty) scene options."""
    cam = mujoco.MjvCamera()
    cam.type = mujoco.mjtCamera.mjCAMERA_TRACKING
    cam.trackbodyid = 1
    cam.distance, cam.elevation, cam.azimuth = 4.0, -15.0, 135.0
    return Camera(model, cam, width, height, fast=False)
