"""Body and simulation: the CMU humanoid, the fast step path and the renderers (SPEC §1)."""
