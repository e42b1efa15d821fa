"""hvc: hierarchical visuomotor control of simulated humanoids.

MuJoCo reads MUJOCO_GL when it is first imported, so the backend is chosen here, before
any submodule imports mujoco.
"""
from hvc_core.sim.gl import choose_gl_backend

choose_gl_backend()
__version__ = "0.1.0"
