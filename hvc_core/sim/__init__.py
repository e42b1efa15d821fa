"""Body and simulation: the CMU humanoid, the fast step path and the renderers (SPEC §1)."""
from hvc_core.sim.gl import choose_gl_backend

choose_gl_backend()
