"""Choose MuJoCo's OpenGL backend before anything imports a renderer.

EGL (GPU or Mesa) is preferred; OSMesa is the fallback. An explicit MUJOCO_GL is respected.
"""
from __future__ import annotations

import os
import subprocess
import sys

_PROBE = "from mujoco.egl import GLContext; c = GLContext(8, 8); c.make_current(); c.free()"


def choose_gl_backend() -> str:
    """Set MUJOCO_GL (and PYOPENGL_PLATFORM) if unset; return the backend in use."""
    if "MUJOCO_GL" in os.environ:
        return os.environ["MUJOCO_GL"]
    backend = "osmesa"
    try:
        env = dict(os.environ, MUJOCO_GL="egl", PYOPENGL_PLATFORM="egl")
        ok = subprocess.run([sys.executable, "-c", _PROBE], env=env, capture_output=True, timeout=30)
        if ok.returncode == 0:
            backend = "egl"
    except (OSError, subprocess.TimeoutExpired):
        pass
    os.environ["MUJOCO_GL"] = backend
    os.environ.setdefault("PYOPENGL_PLATFORM", backend)
    return backend
