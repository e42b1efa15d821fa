"""Renderers: the fast agent camera (64×64 egocentric RGB) and a third-person video camera.

On CPU Mesa, shadows, reflections and the skybox dominate the cost of a small frame; the
agent camera turns them off (SPEC §1). The walker's own invisible-group geoms are hidden
from the egocentric view, as dm_control does.
"""
from __future__ import annotations

import atexit
import contextlib
import weakref

import mujoco
import numpy as np



WALKER_INVISIBLE_GROUP = 1  # dm_control's CMU humanoid puts head geoms the camera sees through here


# The agent camera's GL context is built with no multisampling and coarser tessellation of
# the built-in capsules/spheres: at 64×64 the frames look the same (see the README), and on
# llvmpipe MSAA and fine meshes cost ~4× the frame time. Its shadows are off, so its shadow
# map is never drawn: a small one saves 0.05 s of every new context (4096² by default).
FAST_QUALITY = {"offsamples": 0, "numslices": 12, "numstacks": 8, "shadowsize": 128}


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


_LIVE: "weakref.WeakSet[Camera]" = weakref.WeakSet()


def _close_all() -> None:
    """Free every live renderer while EGL/OSMesa still exist (at interpreter exit their
    finalisers would run after the GL library is torn down, and fail noisily)."""
    for cam in list(_LIVE):
        try:
            cam.close()
        except Exception:
            pass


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
        if not _LIVE:  # registered after the GL backend's own exit hook, so it runs before it
            atexit.unregister(_close_all)
            atexit.register(_close_all)
        _LIVE.add(self)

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


def _texture_signature(model: mujoco.MjModel) -> tuple:
    """What a GL context holds of a model: its textures (sizes and a checksum), meshes and
    the grid of every plane geom (mjr_makeContext builds one display list per plane)."""
    import zlib
    planes = model.geom_type == mujoco.mjtGeom.mjGEOM_PLANE
    return (zlib.crc32(np.ascontiguousarray(model.geom_size[planes]).tobytes()), int(planes.sum()),model.ntex, tuple(model.tex_width), tuple(model.tex_height), tuple(model.tex_adr),
            zlib.crc32(np.ascontiguousarray(model.tex_data[::997]).tobytes()),
            model.nmesh, model.nmeshvert, model.nhfield, model.nskin)


def _rebind(self, model: mujoco.MjModel, camera: int | str | None = None) -> None:
    """Point this camera at another compiled model of the same scene assets (a new arena
    layout): the GL context is kept, and its textures too when the model's are the same, so
    that a new episode's layout costs no texture upload (forage: 0.8 s otherwise)."""
    r = self.renderer
    old_sig = getattr(self, "_signature", None) or _texture_signature(self.model)
    new_sig = _texture_signature(model)
    self._signature = new_sig
    old = self.model
    self.model = model
    r._model = model
    if (model.nskin, model.nflex) != (0, 0) or (old.nskin, old.nflex) != (0, 0):
        r._scene = mujoco.MjvScene(model=model, maxgeom=r._scene.maxgeom)  # else the scene is model-free
    if camera is not None:
        self.camera = camera
    if new_sig != old_sig:
        r._gl_context.make_current()
        with _visual_quality(model, **(FAST_QUALITY if self.fast else {})):
            r._mjr_context.free()
            r._mjr_context = mujoco.MjrContext(model, mujoco.mjtFontScale.mjFONTSCALE_150.value)
        mujoco.mjr_setBuffer(mujoco.mjtFramebuffer.mjFB_OFFSCREEN, r._mjr_context)


def _render_depth(self, data: mujoco.MjData) -> np.ndarray:
    """(height, width) float32 metric depth (distance along the optical axis, metres)."""
    r = self.renderer
    r.enable_depth_rendering()
    try:
        return self.render(data)
    finally:
        r.disable_depth_rendering()


def _upload_textures(self, texture_ids) -> None:
    """Send changed textures of the bound model to the GL context."""
    r = self.renderer
    r._gl_context.make_current()
    for t in texture_ids:
        mujoco.mjr_uploadTexture(self.model, r._mjr_context, int(t))
    self._signature = _texture_signature(self.model)


Camera.rebind = _rebind
Camera.upload_textures = _upload_textures
Camera.render_depth = _render_depth


def camera_intrinsics(model: mujoco.MjModel, camera: int, width: int, height: int) -> dict:
    """Pinhole intrinsics of a MuJoCo camera at an image size: fx = fy = (h/2)/tan(fovy/2),
    principal point at the image centre (pixel centres at i + 0.5)."""
    fovy = np.deg2rad(model.cam_fovy[camera])
    f = 0.5 * height / np.tan(0.5 * fovy)
    return {"fx": float(f), "fy": float(f), "cx": width / 2.0, "cy": height / 2.0, "width": width, "height": height,
            "fovy_deg": float(model.cam_fovy[camera])}


def camera_pose(data: mujoco.MjData, camera: int) -> dict:
    """World position and rotation (columns: camera x right, y up, z backwards; it looks
    along −z) of a camera now."""
    return {"position": data.cam_xpos[camera].copy(), "rotation": data.cam_xmat[camera].reshape(3, 3).copy()}


def depth_to_points(depth: np.ndarray, intrinsics: dict, position: np.ndarray, rotation: np.ndarray) -> np.ndarray:
    """Back-project a metric depth image to world points (h·w, 3), row-major, image row 0 at
    the top."""
    h, w = depth.shape
    u, v = np.meshgrid(np.arange(w) + 0.5, np.arange(h) + 0.5)
    x = (u - intrinsics["cx"]) / intrinsics["fx"] * depth
    y = -(v - intrinsics["cy"]) / intrinsics["fy"] * depth
    cam = np.stack([x, y, -depth], axis=-1).reshape(-1, 3)
    return cam @ rotation.T + position
